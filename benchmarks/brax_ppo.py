"""hypejax.ppo against brax's PPO on the same env, network and sizes: ``python -m benchmarks.brax_ppo``.

Both train flat PPO on Breakout's scaled true state (``experiments.baselines.state_env``;
brax through ``envs.brax_env.BraxEnv``) with 2x64 tanh actor and critic MLPs, 8 envs
x 128-step rollouts per update, 4 epochs x 4 minibatches. Throughput is env steps per
second of training after compilation:

* hypejax.ppo: ``jit(make_train(...))`` compiled once, then the best of ``--repeats``
  timed calls of ``--updates`` updates;
* brax: ``ppo.train`` with ``num_evals = --repeats + 1``; brax times every training
  epoch itself (``training/sps``, evaluation excluded); the first epoch includes
  compilation, so the best of the others is taken. An epoch is ``--updates`` updates;
* two floors both share: the env alone (random actions) and the rollout with the
  actor's forward pass, no learning: what is left for a PPO to be faster in.

Needs the ``brax`` extra.
"""

from __future__ import annotations

import argparse
import functools
import platform
import time

import jax
import numpy as np

from experiments import cli
from experiments.baselines import state_env
from hypejax.networks import MLPPolicy
from hypejax.ppo import PPOConfig, make_train

NUM_ENVS, NUM_STEPS, EPOCHS, MINIBATCHES = 8, 128, 4, 4


def bench_hypejax(updates: int, repeats: int) -> dict:
    env, params = state_env("breakout", 5000)
    cfg = PPOConfig(num_envs=NUM_ENVS, num_steps=NUM_STEPS, total_timesteps=updates * NUM_ENVS * NUM_STEPS,
                    update_epochs=EPOCHS, num_minibatches=MINIBATCHES, lr=2.5e-4, ent_coef=0.01)
    train = jax.jit(make_train(cfg, env, params, MLPPolicy(env.num_actions)))
    return _timed("hypejax.ppo", train, cfg.num_updates * cfg.batch_size, repeats)


def _timed(name: str, f, steps: int, repeats: int) -> dict:
    """A row for jitted ``f(key)``: its first call (compilation included) and
    the best of ``repeats`` later calls, ``steps`` env steps each."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(jax.random.PRNGKey(0)))
    first = time.perf_counter() - t0
    runs = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(jax.random.PRNGKey(r + 1)))
        runs.append(time.perf_counter() - t0)
    return {"impl": name, "steps": steps, "first_s": first, "best_s": min(runs), "sps": steps / min(runs)}


def bench_floor(updates: int, repeats: int) -> list[dict]:
    """What both trainers share: the env stepped alone (random actions), and
    the rollout with the actor's forward pass (no learning), same sizes.
    Their cost per step bounds any PPO's speed on this env."""
    import jax.numpy as jnp

    env, params = state_env("breakout", 5000)
    net = MLPPolicy(env.num_actions)
    p = net.init(jax.random.PRNGKey(0), jnp.zeros((env.obs_dim(params),), jnp.float32))

    def rollout(key, with_net: bool):
        obs, st = jax.vmap(env.reset, (0, None))(jax.random.split(key, NUM_ENVS), params)

        def body(c, k):
            obs, st = c
            ka, ks = jax.random.split(k)
            if with_net:
                a = jax.random.categorical(ka, jax.vmap(lambda o: net.apply(p, o)[0])(obs))
            else:
                a = jax.random.randint(ka, (NUM_ENVS,), 0, env.num_actions)
            obs, st, r, *_ = jax.vmap(env.step, (0, 0, 0, None))(jax.random.split(ks, NUM_ENVS), st, a, params)
            return (obs, st), r

        return jax.lax.scan(body, (obs, st), jax.random.split(key, NUM_STEPS * updates))[1].sum()

    steps = NUM_ENVS * NUM_STEPS * updates
    return [_timed(name, jax.jit(functools.partial(rollout, with_net=with_net)), steps, repeats)
            for with_net, name in ((False, "floor: env alone"), (True, "floor: env + actor forward"))]


def bench_brax(updates: int, repeats: int) -> dict:
    from hypejax import brax_compat

    brax_compat.patch()
    from brax.training.agents.ppo import train as brax_ppo

    from envs.brax_env import BraxEnv

    env, params = state_env("breakout", 5000)
    per_epoch = updates * NUM_ENVS * NUM_STEPS
    sps: list[float] = []
    t0 = time.perf_counter()
    brax_ppo.train(
        BraxEnv(env, params), num_timesteps=per_epoch * repeats + per_epoch, episode_length=5000,
        num_envs=NUM_ENVS, unroll_length=NUM_STEPS, batch_size=NUM_ENVS // MINIBATCHES,
        num_minibatches=MINIBATCHES, num_updates_per_batch=EPOCHS, learning_rate=2.5e-4, entropy_cost=0.01,
        discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2, max_grad_norm=0.5, normalize_observations=False,
        num_evals=repeats + 2, num_eval_envs=NUM_ENVS,
        network_factory=functools.partial(brax_compat.make_discrete_ppo_networks,
                                          policy_hidden_layer_sizes=(64, 64), value_hidden_layer_sizes=(64, 64)),
        progress_fn=lambda n, m: sps.append(float(m["training/sps"])) if "training/sps" in m else None)
    total_s = time.perf_counter() - t0
    steady = sps[1:] or sps
    return {"impl": "brax ppo", "steps": per_epoch, "first_s": total_s, "best_s": per_epoch / max(steady),
            "sps": max(steady), "epochs": len(sps)}


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--updates", type=cli.count(1), default=16, help="PPO updates per timed run / epoch")
    ap.add_argument("--repeats", type=cli.count(1), default=3, help="timed runs (after compilation)")
    args = ap.parse_args(argv)
    rows = [bench_brax(args.updates, args.repeats), bench_hypejax(args.updates, args.repeats),
            *bench_floor(args.updates, args.repeats)]
    peer = rows[0]["sps"]
    lines = [f"# PPO on Breakout-state, {NUM_ENVS} envs x {NUM_STEPS} steps x {args.updates} updates; "
             f"{platform.machine()}, {jax.device_count()} device(s), jax {jax.__version__}, "
             f"{time.strftime('%Y-%m-%d')}", "",
             "| implementation | env steps timed | first call s (compile included) | best run s | env steps/s | x brax |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['impl']} | {r['steps']:,} | {r['first_s']:.1f} | {r['best_s']:.2f} | {r['sps']:,.0f} | "
                     f"{r['sps'] / peer:.2f}x |")
    out = "\n".join(lines)
    print(out)
    return out


if __name__ == "__main__":
    main()
