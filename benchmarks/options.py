"""Benchmarks of the option learners (hypothesis evaluation, paper Sec. III.C).

    python -m benchmarks.options                     # Pusher, 1/8/64 learners
    python -m benchmarks.options --env CartPole-v1   # gymnax CartPole instead
    python -m benchmarks.options --learners 1,8 --updates 2 --repeats 1   # quick

PPO throughput: environment steps per second (all learners together, after
compilation, wall clock of the whole jitted training run: rollouts, GAE and
updates) of ``hypejax.ppo`` for 1, 8 and 64 learners vmapped over seeds,
against a compact PureJaxRL-style flat PPO written independently below
(``peer_make_train``: one file, done = terminated | truncated, no truncation
bootstrap, per-transition info stacked in the output as PureJaxRL does) on the
same env with the same network and the same rollout/minibatch settings, in the
same run. Prints a Markdown table with ratios.

Targets: one hypejax learner >= 1x the peer's steps/s; 64 vmapped learners
>= 16x the throughput of one.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from hypejax.initializers import orthogonal  # LAPACK-free: flax's QR-based one deadlocks batched under jit here
from hypejax.ppo import PPOConfig, make_train


class ActorCritic(nn.Module):
    """2x64 tanh actor and critic, shared by both implementations."""

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32) / 84.0  # Pusher pixel coordinates -> ~[0, 1]
        init = orthogonal(np.sqrt(2))
        a = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(x))
        a = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(a))
        logits = nn.Dense(self.num_actions, kernel_init=orthogonal(0.01))(a)
        c = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(x))
        c = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(c))
        v = nn.Dense(1, kernel_init=orthogonal(1.0))(c)
        return logits, jnp.squeeze(v, axis=-1)


# --------------------------------------------------------------- the peer
def peer_make_train(cfg: PPOConfig, env: Any, env_params: Any, network: nn.Module):
    """A flat, single-function PPO in the style of PureJaxRL's ppo.py.

    Batched network calls (no vmap), a transition tuple per step, GAE on
    ``done = terminated | truncated`` (no truncation bootstrap), epochs of
    shuffled minibatches, and the per-step rewards and dones of every update
    returned as metrics (PureJaxRL returns its per-step info the same way).
    """
    num_updates = cfg.num_updates
    mb_size = cfg.batch_size // cfg.num_minibatches

    def linear_schedule(count):
        frac = 1.0 - (count // (cfg.num_minibatches * cfg.update_epochs)) / num_updates
        return cfg.lr * frac

    tx = optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.adam(learning_rate=linear_schedule if cfg.anneal_lr else cfg.lr, eps=1e-5),
    )

    def train(rng):
        rng, _rng = jax.random.split(rng)
        obsv, env_state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(_rng, cfg.num_envs), env_params)
        rng, _rng = jax.random.split(rng)
        net_params = network.init(_rng, obsv)
        opt_state = tx.init(net_params)

        def _update_step(runner_state, unused):
            def _env_step(runner_state, unused):
                net_params, opt_state, env_state, last_obs, rng = runner_state
                rng, _rng = jax.random.split(rng)
                logits, value = network.apply(net_params, last_obs)
                action = jax.random.categorical(_rng, logits)
                log_prob = jnp.take_along_axis(
                    jax.nn.log_softmax(logits), action[:, None], axis=-1)[:, 0]
                rng, _rng = jax.random.split(rng)
                obsv, env_state, reward, term, trunc, info = jax.vmap(
                    env.step, in_axes=(0, 0, 0, None))(
                    jax.random.split(_rng, cfg.num_envs), env_state, action, env_params)
                done = jnp.logical_or(term, trunc)
                transition = (done, action, value, reward, log_prob, last_obs)
                return (net_params, opt_state, env_state, obsv, rng), transition

            runner_state, traj = jax.lax.scan(_env_step, runner_state, None, cfg.num_steps)
            net_params, opt_state, env_state, last_obs, rng = runner_state
            _, last_val = network.apply(net_params, last_obs)
            done, action, value, reward, log_prob, obs = traj

            def _get_advantages(carry, transition):
                gae, next_value = carry
                d, v, r = transition
                delta = r + cfg.gamma * next_value * (1 - d) - v
                gae = delta + cfg.gamma * cfg.gae_lambda * (1 - d) * gae
                return (gae, v), gae

            _, advantages = jax.lax.scan(
                _get_advantages, (jnp.zeros_like(last_val), last_val),
                (done, value, reward), reverse=True, unroll=16)
            targets = advantages + value

            def _update_minibatch(state, batch):
                net_params, opt_state = state
                (a, v_old, lp_old, o), gae, tgt = batch

                def _loss_fn(p):
                    logits, v = network.apply(p, o)
                    logp_all = jax.nn.log_softmax(logits)
                    lp = jnp.take_along_axis(logp_all, a[:, None], axis=-1)[:, 0]
                    v_clip = v_old + (v - v_old).clip(-cfg.clip_eps, cfg.clip_eps)
                    v_loss = 0.5 * jnp.maximum(jnp.square(v - tgt), jnp.square(v_clip - tgt)).mean()
                    ratio = jnp.exp(lp - lp_old)
                    g = (gae - gae.mean()) / (gae.std() + 1e-8)
                    a_loss = -jnp.minimum(
                        ratio * g, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * g).mean()
                    ent = -(jnp.exp(logp_all) * logp_all).sum(-1).mean()
                    return a_loss + cfg.vf_coef * v_loss - cfg.ent_coef * ent

                grads = jax.grad(_loss_fn)(net_params)
                updates, opt_state = tx.update(grads, opt_state)
                return (optax.apply_updates(net_params, updates), opt_state), None

            def _update_epoch(state, unused):
                net_params, opt_state, rng = state
                rng, _rng = jax.random.split(rng)
                perm = jax.random.permutation(_rng, cfg.batch_size)
                batch = ((action, value, log_prob, obs), advantages, targets)
                batch = jax.tree.map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), batch)
                shuffled = jax.tree.map(lambda x: jnp.take(x, perm, axis=0), batch)
                mbs = jax.tree.map(
                    lambda x: x.reshape((cfg.num_minibatches, mb_size) + x.shape[1:]), shuffled)
                (net_params, opt_state), _ = jax.lax.scan(
                    _update_minibatch, (net_params, opt_state), mbs)
                return (net_params, opt_state, rng), None

            (net_params, opt_state, rng), _ = jax.lax.scan(
                _update_epoch, (net_params, opt_state, rng), None, cfg.update_epochs)
            return (net_params, opt_state, env_state, last_obs, rng), (reward, done)

        runner_state = (net_params, opt_state, env_state, obsv, rng)
        runner_state, metrics = jax.lax.scan(_update_step, runner_state, None, num_updates)
        return runner_state[0], metrics

    return train


# ----------------------------------------------------------------- timing
def _time(fn, args, repeats: int) -> tuple[float, float]:
    """(compile seconds, best run seconds) of ``jax.jit(fn)(*args)``."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return t_compile, best


def make_env(name: str):
    if name == "Pusher":
        import envs

        return envs.make("Pusher")
    import gymnax

    return gymnax.make(name)


def bench_ppo(env_name: str, learners: list[int], updates: int, num_envs: int,
              num_steps: int, repeats: int) -> list[dict[str, Any]]:
    env, env_params = make_env(env_name)
    n_act = int(env.action_space(env_params).n)
    net = ActorCritic(n_act)
    cfg = PPOConfig(num_envs=num_envs, num_steps=num_steps,
                    total_timesteps=updates * num_envs * num_steps,
                    update_epochs=4, num_minibatches=4)
    steps = cfg.num_updates * cfg.batch_size
    rows = []
    tc, tr = _time(peer_make_train(cfg, env, env_params, net), (jax.random.PRNGKey(0),), repeats)
    rows.append(dict(impl="peer (PureJaxRL-style flat PPO)", learners=1, compile=tc, run=tr,
                     sps=steps / tr))
    ours = make_train(cfg, env, env_params, net)
    for n in learners:
        keys = jax.random.split(jax.random.PRNGKey(1), n)
        tc, tr = _time(jax.vmap(ours), (keys,), repeats)
        rows.append(dict(impl="hypejax.ppo (vmap over seeds)", learners=n, compile=tc, run=tr,
                         sps=n * steps / tr))
    return rows, cfg


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="Pusher", help="Pusher or a gymnax id, e.g. CartPole-v1")
    ap.add_argument("--learners", default="1,8,64")
    ap.add_argument("--updates", type=int, default=4, help="PPO updates per learner")
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--num-steps", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    learners = [int(x) for x in args.learners.split(",")]
    rows, cfg = bench_ppo(args.env, learners, args.updates, args.num_envs, args.num_steps,
                          args.repeats)
    peer = rows[0]["sps"]
    one = next((r["sps"] for r in rows[1:] if r["learners"] == 1), None)
    dev = jax.devices()[0]
    print(f"## PPO option learner throughput: {args.env} ({dev.platform}: "
          f"{getattr(dev, 'device_kind', '')}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, jax {jax.__version__})\n")
    print(f"Per learner: {cfg.num_envs} envs x {cfg.num_steps} steps x {cfg.num_updates} updates "
          f"= {cfg.num_updates * cfg.batch_size} env steps, {cfg.update_epochs} epochs x "
          f"{cfg.num_minibatches} minibatches, 2x64 tanh actor + critic. Best of {args.repeats} "
          "runs after compilation; steps/s counts all learners.\n")
    print("| implementation | learners | compile s | run s | env steps/s | x peer | x one hypejax learner |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        x1 = f"{r['sps'] / one:.1f}x" if one and r["impl"].startswith("hypejax") else "-"
        print(f"| {r['impl']} | {r['learners']} | {r['compile']:.1f} | {r['run']:.2f} | "
              f"{r['sps']:,.0f} | {r['sps'] / peer:.2f}x | {x1} |")
    print("\nTargets: one hypejax learner >= 1x peer; 64 vmapped learners >= 16x one learner.")


if __name__ == "__main__":
    main()
