"""Baselines of the paper's comparisons (Sec. IV, Tables I and II), in the same framework.

``python -m experiments.baselines --env breakout|pusher|breakout-ale --budget FRAMES [--methods ...]
[--seeds LIST] [--quick] [--out DIR]``

Methods (each returns a learning curve ``[[frames, score], ...]`` and a final
test score, and writes one run directory ``OUT/<env>-<method>-s<seed>/`` with
``results.json``, see :data:`RESULTS_SCHEMA`):

* ``ppo-pixels``: flat PPO (:mod:`hypejax.ppo`) on frames, with the small
  Nature-style CNN actor-critic :class:`NatureCNN`. The policy sees the last
  **2 frames** stacked (so the ball's velocity is observable), flattened to
  one vector because the generic PPO takes flat observations
  (:class:`ObsWrapper` kind ``"pixels"``; Breakout frames stay uint8).
* ``ppo-state``: flat PPO with an MLP on the true state (``Breakout-state`` /
  ``Pusher``, positions divided by 84 px, Breakout velocities by 2 px/step).
* ``cmaes``: the paper's "Base": CMA-ES (evosax, via :mod:`hypejax.es_policy`;
  population 10, a linear policy, greedy actions, initial step size 1.0, one
  200-step game per candidate on its own start state, the search mean
  tested) on the true state features ball - paddle (pixels), ball velocity,
  ball position, paddle position (:class:`ObsWrapper` kind
  ``"breakout-features"``). On the pusher the same learner runs on the
  scaled state.
* ``random``: uniformly random primitive actions.
* ``brax-ppo-state``: brax's own PPO (``brax.training.agents.ppo``, the
  ``brax`` extra) on the same scaled state through
  :class:`envs.brax_env.BraxEnv`, with :mod:`hypejax.brax_compat`'s
  categorical policy and the same sizes as ``ppo-state`` (8 envs x 128-step
  unrolls per update, 4 epochs x 4 minibatches, 2x64 tanh MLPs, lr 2.5e-4,
  entropy 0.01, clip 0.2, gamma 0.99, GAE 0.95, gradient clip 0.5): the
  same learner in another library (truncated games: brax's own truncation
  mask, where ``hypejax.ppo`` bootstraps from the final observation).
* ``brax-es``: brax's evolution strategy (``brax.training.agents.es``,
  OpenAI-ES with antithetic noise) on the Base's features with a linear
  categorical policy (:func:`hypejax.brax_compat.make_discrete_es_networks`),
  population 5 x 2 on 200-step games like ``cmaes``; its step size and
  learning rate are set, not tuned.

Scores: Breakout: blocks hit per 5-ball game (the paper's metric; a game also
ends at the test cap ``test_steps``). Pusher: success rate (fraction of
300-step episodes in which the block reaches the target).

Frame accounting (``"frames"``, the curves' x-axis): every environment step
simulated for learning. PPO: ``num_updates * num_envs * num_steps``. CMA-ES:
hypejax.es_policy's ``experienced_steps``: the steps of every candidate's *and*
the distribution mean's games up to each game's end (the fixed-length scan
simulates the rest, which is not experience; the paper also counted the
frames of played games); generations run until ``budget`` frames of that
experience are spent, so the last one can overshoot it. Random: the frames
of its test games. Test games are never counted.

Curves: brax PPO and ES: the mean return of their evaluation games (sampled actions,
``num_evals`` points; those games are not counted as frames). PPO: the mean return of training episodes finished in each update
(sampled actions). CMA-ES: each generation's score of the distribution mean
(``center_fitness``, greedy, on games capped at ``episode_length`` steps).
Random: the running mean over its games.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax

from hypejax.initializers import orthogonal
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from envs.core import Box, Environment
from experiments import cli
from hypejax.es_policy import ESConfig, make_es_train
from hypejax.networks import MLPPolicy
from hypejax.ppo import PPOConfig, check_finite, make_train

__all__ = [
    "RESULTS_SCHEMA",
    "METHODS",
    "ENVS",
    "ObsWrapper",
    "NatureCNN",
    "BaselineConfig",
    "evaluate_policy",
    "run_random",
    "run_ppo",
    "run_cmaes",
    "run_baseline",
    "write_results",
    "validate_results",
]

RESULTS_SCHEMA = {
    "method": "str: HyPE | PPO-pixels | PPO-state | Base-CMAES | Random | ...",
    "env": "str: breakout | pusher | breakout-ale",
    "seed": "int",
    "frames": "int: all env frames used for learning",
    "score": "float: final test score (Breakout blocks per 5-ball game, Pusher success rate)",
    "score_metric": "str: e.g. 'blocks per 5-ball game' or 'success rate'",
    "curve": "[[frames:int, score:float], ...]: train-time learning curve, frames non-decreasing",
    "stages": "optional [{'name': str, 'frames': int, 'wall_s': float}, ...]",
}

METHODS = {"ppo-pixels": "PPO-pixels", "ppo-state": "PPO-state", "cmaes": "Base-CMAES",
           "random": "Random", "brax-ppo-state": "brax-PPO-state", "brax-es": "brax-ES"}
ENVS = ("breakout", "pusher", "breakout-ale")
SCORE_METRIC = {"breakout": "blocks per 5-ball game", "pusher": "success rate",
                "breakout-ale": "points per 5-life game"}
# ALE Breakout (envs.ale) has frames only: its RAM is ground truth for evaluation.
PIXEL_ONLY = {"breakout-ale": ("ppo-pixels", "random")}
WRAP_KINDS = ("pixels", "scaled", "breakout-features")


# ------------------------------------------------------------ env wrapper
@struct.dataclass
class WrapState:
    """base: the wrapped env's state; frames: its last ``stack`` observations,
    oldest first, ``[stack, *obs_shape]`` in the base obs dtype."""

    base: Any
    frames: jax.Array


class ObsWrapper(Environment):
    """A base env with a fixed observation transform, as a flat vector.

    kinds:
      * ``"pixels"``: the last ``stack`` frames of a pixel env, flattened
        (``[stack * 84 * 84]``, base dtype: uint8 for Breakout, float32 for
        Pusher-pixels); at a reset every slot holds the first frame.
      * ``"scaled"``: a state vector times ``scale`` (float32[D]).
      * ``"breakout-features"``: from ``Breakout-state``'s (paddle r, c, ball
        r, c, ball vr, vc): [ball - paddle (2) / ``rel_scale`` (default 1:
        pixels), velocity (2) / 2, ball (2) / 84, paddle (2) / 84],
        float32[8] (the paper's Base inputs).

    Dynamics, rewards, flags and ``info`` are the base env's; the auto-reset
    is done once, by :meth:`Environment.step` of this wrapper.
    """

    state_cls = WrapState

    def __init__(self, base: Environment, kind: str, stack: int = 1,
                 scale: Sequence[float] | None = None, rel_scale: float = 1.0):
        super().__init__(obs_kind="state")
        self.rel_scale = float(rel_scale)
        if not isinstance(base, Environment):
            raise TypeError(f"base must be an envs.core.Environment, got {type(base).__name__}")
        if kind not in WRAP_KINDS:
            raise ValueError(f"kind must be one of {WRAP_KINDS}, got {kind!r}")
        if not isinstance(stack, int) or stack < 1:
            raise ValueError(f"stack must be a positive int, got {stack!r}")
        want = "pixels" if kind == "pixels" else "state"
        if base.obs_kind != want:
            raise ValueError(f"kind {kind!r} needs a {want} env, got {base!r}")
        if kind != "pixels" and stack != 1:
            raise ValueError("frame stacking is for kind 'pixels' only")
        if kind == "breakout-features" and base.name != "Breakout":
            raise ValueError(f"'breakout-features' needs Breakout-state, got {base!r}")
        self.base = base
        self.kind = kind
        self.stack = stack
        self.scale = None if scale is None else tuple(float(s) for s in scale)
        self.params_cls = base.params_cls
        self.env_name = f"{kind}[{base.name}]"

    def __hash__(self) -> int:
        return hash((type(self), self.base, self.kind, self.stack, self.scale))

    def __eq__(self, other: object) -> bool:
        return (type(self) is type(other) and self.base == other.base  # type: ignore[attr-defined]
                and (self.kind, self.stack, self.scale)
                == (other.kind, other.stack, other.scale))  # type: ignore[attr-defined]

    def __repr__(self) -> str:
        return f"ObsWrapper({self.base!r}, {self.kind!r}, stack={self.stack})"

    @property
    def default_params(self) -> Any:
        return self.base.default_params

    @property
    def num_actions(self) -> int:
        return self.base.num_actions

    def obs_dim(self, params: Any = None) -> int:
        shape = self.base.observation_space(params).shape
        if self.kind == "pixels":
            return self.stack * int(np.prod(shape))
        if self.kind == "breakout-features":
            return 8
        return int(np.prod(shape))

    def state_space(self, params: Any) -> Box:
        dtype = self.base.observation_space(params).dtype if self.kind == "pixels" else jnp.float32
        return Box(-np.inf, np.inf, (self.obs_dim(params),), dtype)

    def reset_env(self, key: jax.Array, params: Any) -> WrapState:
        bs = self.base.reset_env(key, params)
        o = self.base.observe(bs, params)
        return WrapState(base=bs, frames=jnp.broadcast_to(o[None], (self.stack,) + o.shape))

    def step_env(self, key, state: WrapState, action, params):
        bs, r, term, trunc, info = self.base.step_env(key, state.base, action, params)
        o = self.base.observe(bs, params)
        frames = jnp.concatenate([state.frames[1:], o[None]], axis=0)
        return WrapState(base=bs, frames=frames), r, term, trunc, info

    def state_obs(self, state: WrapState, params: Any) -> jax.Array:
        if self.kind == "pixels":
            return state.frames.reshape(-1)
        x = state.frames[-1].astype(jnp.float32)
        if self.kind == "breakout-features":
            paddle, ball, vel = x[0:2], x[2:4], x[4:6]
            # The offset is scaled 8x more than the positions: tracking the
            # ball hinges on a few pixels of it (with /84 CMA-ES found no
            # tracking policy in 8 generations, with /10 in about 5).
            return jnp.concatenate([(ball - paddle) / self.rel_scale, vel / 2.0, ball / 84.0, paddle / 84.0])
        if self.scale is not None:
            x = x * jnp.asarray(self.scale, jnp.float32)
        return x

    def render(self, state: WrapState, params: Any = None) -> jax.Array:
        return self.base.render(state.base, params)

    def true_positions(self, state: WrapState) -> dict[str, jax.Array]:
        return self.base.true_positions(state.base)


class NatureCNN(nn.Module):
    """A small Nature-DQN-style CNN actor-critic (Mnih et al. 2015), shared torso.

    Input: ``[..., stack * H * W]`` flattened stacked frames (any dtype; times
    ``scale`` to [0, 1]); output ``(logits float32[..., A], value float32[...])``.
    Convs 8x8/4, 4x4/2, 3x3/1 with ``channels`` filters (Nature: 32, 64, 64;
    default halved to fit CPU budgets), ReLU, then a ``hidden``-unit layer.
    """

    num_actions: int
    frame_shape: tuple[int, int] = (84, 84)
    channels: tuple[int, int, int] = (16, 32, 32)
    hidden: int = 256
    scale: float = 1.0 / 255.0

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        h, w = self.frame_shape
        lead, n = x.shape[:-1], x.shape[-1]
        if n % (h * w):
            raise ValueError(f"NatureCNN expects stacked {h}x{w} frames, got {n} inputs")
        stack = n // (h * w)
        x = x.reshape((-1, stack, h, w)).astype(jnp.float32) * self.scale
        x = jnp.transpose(x, (0, 2, 3, 1))  # NHWC
        ortho = orthogonal  # LAPACK-free: see hypejax.initializers
        for c, k, s in zip(self.channels, (8, 4, 3), (4, 2, 1)):
            x = nn.relu(nn.Conv(c, (k, k), (s, s), padding="VALID", kernel_init=ortho(2**0.5))(x))
        x = x.reshape((x.shape[0], -1))
        x = nn.relu(nn.Dense(self.hidden, kernel_init=ortho(2**0.5))(x))
        logits = nn.Dense(self.num_actions, kernel_init=ortho(0.01))(x)
        value = nn.Dense(1, kernel_init=ortho(1.0))(x)[:, 0]
        return logits.reshape(lead + (self.num_actions,)), value.reshape(lead)


# ------------------------------------------------------------ configuration
@dataclass(frozen=True)
class BaselineConfig:
    """Sizes of one baseline run (static).

    budget: learning frames (env steps) to spend.
    test_games: games (episodes) of the final test.
    test_steps: step cap of a test game (and of training games for Breakout).
    ppo: PPO configuration; ``total_timesteps`` is replaced by ``budget``.
    es: CMA-ES configuration; ``num_generations`` is derived from ``budget``.
    cnn_channels: NatureCNN channels for ``ppo-pixels``.
    stack: frames stacked for ``ppo-pixels``.
    """

    budget: int = 200_000
    test_games: int = 32
    test_steps: int = 5_000
    ppo: PPOConfig = field(default_factory=lambda: PPOConfig(
        num_envs=8, num_steps=128, total_timesteps=1024, update_epochs=4, num_minibatches=4,
        lr=2.5e-4, ent_coef=0.01))
    # Base: a linear policy searched on one 200-step game per candidate, each
    # on its own start state (the HyPE ball option's learner, on the paper's
    # Base features). Seeds 0-4 at 50k frames (2026-12-16): 100-350 blocks
    # per game, median 254; the earlier MLP-64 on 2 x 2000-step games: 133
    # after 93k frames (RESULTS.md).
    es: ESConfig = field(default_factory=lambda: ESConfig(
        population_size=10, num_generations=1, episodes_per_candidate=1, episode_length=200,
        hidden=0, sigma0=1.0, common_random_numbers=False))
    cnn_channels: tuple[int, int, int] = (16, 32, 32)
    stack: int = 2
    # brax.training.agents.ppo.train arguments: the sizes of ``ppo`` above in brax's terms.
    brax_ppo: tuple = (("num_envs", 8), ("unroll_length", 128), ("batch_size", 2), ("num_minibatches", 4),
                       ("num_updates_per_batch", 4), ("learning_rate", 2.5e-4), ("entropy_cost", 0.01),
                       ("discounting", 0.99), ("gae_lambda", 0.95), ("clipping_epsilon", 0.2),
                       ("max_grad_norm", 0.5), ("normalize_observations", False),
                       ("num_evals", 8), ("num_eval_envs", 16))
    # brax.training.agents.es.train arguments (``episode_length``: its games).
    brax_es: tuple = (("population_size", 5), ("episode_length", 200), ("learning_rate", 0.1),
                      ("perturbation_std", 0.5), ("num_evals", 8), ("num_eval_envs", 16),
                      ("deterministic_eval", True))

    def __post_init__(self) -> None:
        for name in ("budget", "test_games", "test_steps", "stack"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"BaselineConfig.{name} must be a positive int, got {v!r}")


def quick_config(budget: int | None = None) -> BaselineConfig:
    """Sizes for a CPU smoke run (seconds to a minute per method)."""
    return BaselineConfig(
        budget=budget or 4096, test_games=8, test_steps=1000,
        ppo=PPOConfig(num_envs=4, num_steps=64, total_timesteps=256, update_epochs=2,
                      num_minibatches=2),
        es=ESConfig(population_size=10, num_generations=1, episodes_per_candidate=1,
                    episode_length=200, hidden=0, sigma0=1.0, common_random_numbers=False),
        cnn_channels=(8, 16, 16),
        brax_ppo=(("num_envs", 4), ("unroll_length", 64), ("batch_size", 2), ("num_minibatches", 2),
                  ("num_updates_per_batch", 2), ("learning_rate", 2.5e-4), ("entropy_cost", 0.01),
                  ("discounting", 0.99), ("gae_lambda", 0.95), ("clipping_epsilon", 0.2), ("max_grad_norm", 0.5),
                  ("normalize_observations", False), ("num_evals", 3),
                  ("num_eval_envs", 4)),
        brax_es=(("population_size", 5), ("episode_length", 200), ("learning_rate", 0.1), ("perturbation_std", 0.5),
                 ("num_evals", 3), ("num_eval_envs", 4), ("deterministic_eval", True)),
    )


def _base_env(env: str, pixels: bool, cap: int):
    if env not in ENVS:
        raise ValueError(f"env must be one of {ENVS}, got {env!r}")
    if env == "breakout-ale":
        if not pixels:
            raise ValueError("breakout-ale has pixel observations only (methods: ppo-pixels, random)")
        return envs.make("ALE-Breakout", max_steps_in_episode=cap)
    if env == "breakout":
        # The game cap is a static param: one value for training and test.
        return envs.make("Breakout" if pixels else "Breakout-state", max_steps_in_episode=cap)
    return envs.make("Pusher-pixels" if pixels else "Pusher")


def state_env(env: str, cap: int, features: bool = False):
    base, params = _base_env(env, False, cap)
    if env == "breakout":
        if features:
            return ObsWrapper(base, "breakout-features"), params
        return ObsWrapper(base, "scaled", scale=(1 / 84,) * 4 + (0.5, 0.5)), params
    return ObsWrapper(base, "scaled", scale=(1 / 84,) * 6), params


# ------------------------------------------------------------ evaluation
def evaluate_policy(
    env: Environment,
    env_params: Any,
    policy: Callable[[jax.Array, jax.Array], jax.Array] | None,
    key: jax.Array,
    num_games: int,
    max_steps: int,
) -> tuple[jax.Array, jax.Array]:
    """Play ``num_games`` games (vmapped, one ``lax.scan`` of ``max_steps``).

    ``policy(key, obs) -> int32[]``; None = uniformly random actions. A game's
    score is its reward summed until its first ``terminated | truncated`` (or
    ``max_steps``). Returns ``(scores float32[num_games], lengths
    int32[num_games])``; lengths are the steps each game took. Jit it yourself
    or call it once (it is traced on every call).
    """
    if num_games < 1 or max_steps < 1:
        raise ValueError(f"num_games and max_steps must be >= 1, got {num_games}, {max_steps}")
    space = env.action_space(env_params)

    def game(key):
        k0, k_run = jax.random.split(key)
        obs, state = env.reset(k0, env_params)

        def body(carry, key):
            obs, state, score, length, alive = carry
            k_a, k_s = jax.random.split(key)
            action = space.sample(k_a) if policy is None else policy(k_a, obs)
            obs, state, r, term, trunc, _ = env.step(k_s, state, action, env_params)
            score = score + jnp.where(alive, r, 0.0)
            length = length + alive.astype(jnp.int32)
            return (obs, state, score, length, alive & ~(term | trunc)), None

        init = (obs, state, jnp.float32(0.0), jnp.int32(0), jnp.bool_(True))
        (_, _, score, length, _), _ = jax.lax.scan(body, init, jax.random.split(k_run, max_steps))
        return score, length

    return jax.jit(jax.vmap(game))(jax.random.split(key, num_games))


def _result(method: str, env: str, seed: int, frames: int, score: float,
            curve: list, wall: float, **extra: Any) -> dict:
    out = {
        "method": METHODS[method], "env": env, "seed": int(seed), "frames": int(frames),
        "score": float(score), "score_metric": SCORE_METRIC[env],
        "curve": [[int(f), float(s)] for f, s in curve],
        "stages": [{"name": method, "frames": int(frames), "wall_s": round(wall, 3)}],
    }
    out.update(extra)
    return out


def run_random(env: str, key: jax.Array, config: BaselineConfig, seed: int = 0) -> dict:
    """Uniformly random play: ``config.test_games`` games; curve = running mean."""
    t0 = time.perf_counter()
    e, p = _base_env(env, True, config.test_steps) if env in PIXEL_ONLY else state_env(env, config.test_steps)
    scores, lengths = (np.asarray(x) for x in evaluate_policy(
        e, p, None, key, config.test_games, config.test_steps))
    frames = np.cumsum(lengths)
    running = np.cumsum(scores) / np.arange(1, len(scores) + 1)
    return _result("random", env, seed, int(frames[-1]), float(scores.mean()),
                   list(zip(frames, running)), time.perf_counter() - t0,
                   score_std=float(scores.std()), test_games=config.test_games)


def _ppo_policy(network):
    def policy(params):
        def act(key, obs):
            logits, _ = network.apply(params, obs)
            return jax.random.categorical(key, logits).astype(jnp.int32)

        return act

    return policy


def run_ppo(env: str, key: jax.Array, config: BaselineConfig, pixels: bool, seed: int = 0) -> dict:
    """Flat PPO on pixels (NatureCNN, stacked frames) or on the true state (MLP)."""
    t0 = time.perf_counter()
    if pixels:
        base, p = _base_env(env, True, config.test_steps)
        e = ObsWrapper(base, "pixels", stack=config.stack)
        scale = 1.0 / 255.0 if env in ("breakout", "breakout-ale") else 1.0
        net = NatureCNN(base.num_actions, channels=config.cnn_channels, scale=scale)
    else:
        e, p = state_env(env, config.test_steps)
        net = MLPPolicy(e.num_actions)
    cfg = config.ppo
    total = max(config.budget, cfg.batch_size)
    cfg = PPOConfig(**{**cfg.__dict__, "total_timesteps": int(total)})
    k_train, k_test = jax.random.split(key)
    out = jax.jit(make_train(cfg, e, p, net))(k_train)
    method = "ppo-pixels" if pixels else "ppo-state"
    check_finite(out, f"{method} on {env}")
    m = jax.tree.map(np.asarray, out.metrics)
    curve = [(f, r) for f, r, n in zip(m["env_steps"], m["mean_return"], m["episodes"]) if n > 0]
    scores, _ = evaluate_policy(e, p, _ppo_policy(net)(out.params), k_test,
                                config.test_games, config.test_steps)
    scores = np.asarray(scores)
    return _result(method, env, seed, int(out.total_env_steps), float(scores.mean()), curve,
                   time.perf_counter() - t0, score_std=float(scores.std()),
                   test_games=config.test_games)


def _run_brax(method: str, env: str, key: jax.Array, config: BaselineConfig, seed: int, agent: str,
              features: bool, deterministic: bool, **train_kw: Any) -> dict:
    """A brax trainer (``brax.training.agents.<agent>.train``) on the true
    state through :class:`envs.brax_env.BraxEnv`, then our test games. The
    curve is brax's evaluation return (its first point: before training, at
    0 frames); frames: the steps brax reports at its last evaluation."""
    import importlib

    from hypejax import brax_compat

    brax_compat.patch()
    train = importlib.import_module(f"brax.training.agents.{agent}.train").train

    from envs.brax_env import BraxEnv

    t0 = time.perf_counter()
    e, p = state_env(env, config.test_steps, features=features)
    curve: list = []
    k_train, k_test = jax.random.split(key)
    make_policy, params, _ = train(
        BraxEnv(e, p), num_timesteps=int(config.budget), seed=int(jax.random.randint(k_train, (), 0, 2**31 - 1)),
        progress_fn=lambda n, m: curve.append((int(n), float(m["eval/episode_reward"]))), **train_kw)
    frames = curve[-1][0] if curve else int(config.budget)
    policy = make_policy(params, deterministic=deterministic)

    def act(key, obs):
        return jnp.asarray(policy(obs, key)[0], jnp.int32)

    scores, _ = evaluate_policy(e, p, act, k_test, config.test_games, config.test_steps)
    scores = np.asarray(scores)
    return _result(method, env, seed, int(frames), float(scores.mean()), curve,
                   time.perf_counter() - t0, score_std=float(scores.std()), test_games=config.test_games)


def run_brax_ppo(env: str, key: jax.Array, config: BaselineConfig, seed: int = 0) -> dict:
    """brax's PPO on the scaled true state (sampled actions in the test, as ours)."""
    from hypejax import brax_compat

    return _run_brax("brax-ppo-state", env, key, config, seed, "ppo", features=False, deterministic=False,
                     episode_length=int(config.test_steps),
                     network_factory=functools.partial(brax_compat.make_discrete_ppo_networks,
                                                       policy_hidden_layer_sizes=(64, 64),
                                                       value_hidden_layer_sizes=(64, 64)),
                     **dict(config.brax_ppo))


def run_brax_es(env: str, key: jax.Array, config: BaselineConfig, seed: int = 0) -> dict:
    """brax's ES on the Base's features (Breakout) or the scaled state (pusher), tested greedy."""
    from hypejax import brax_compat

    return _run_brax("brax-es", env, key, config, seed, "es", features=env == "breakout", deterministic=True,
                     network_factory=brax_compat.make_discrete_es_networks, **dict(config.brax_es))


# Upper bound on CMA-ES generations (their metrics are preallocated).
MAX_ES_GENERATIONS = 2000


def run_cmaes(env: str, key: jax.Array, config: BaselineConfig, seed: int = 0) -> dict:
    """The paper's "Base": CMA-ES over an MLP on true paddle/ball features."""
    t0 = time.perf_counter()
    e, p = state_env(env, config.test_steps, features=True)
    es = config.es
    # The budget is experience (steps up to each game's end): generations run
    # until it is spent (ESConfig.max_frames). A generation plays at least one
    # step per game, which bounds how many can run.
    games_per_gen = (es.population_size + int(es.eval_mean)) * es.episodes_per_candidate
    max_gens = int(min(max(1, config.budget // games_per_gen), MAX_ES_GENERATIONS))
    es = ESConfig(**{**es.__dict__, "num_generations": max_gens, "max_frames": int(config.budget)})
    k_train, k_test = jax.random.split(key)
    out = jax.jit(make_es_train(es, e, p))(k_train)
    check_finite(out, f"cmaes on {env}")
    m = jax.tree.map(np.asarray, out.metrics)
    ran = m["active"].astype(bool)
    gens = int(ran.sum())
    frames = np.cumsum(m["experienced_steps"][ran].astype(np.int64))
    score_curve = (m["center_fitness"] if es.eval_mean else m["best_fitness"])[ran]
    curve = list(zip(frames, score_curve))
    # The test policy is the search mean (greedy); best_params was selected on
    # the same noisy training games and is optimistic.
    params = out.mean_params if es.eval_mean else out.best_params
    from hypejax.es_policy import PolicyMLP

    net = PolicyMLP(num_actions=e.num_actions, hidden=es.hidden)

    def act(key, obs):
        return jnp.argmax(net.apply(params, obs)).astype(jnp.int32)

    scores, _ = evaluate_policy(e, p, act, k_test, config.test_games, config.test_steps)
    scores = np.asarray(scores)
    return _result("cmaes", env, seed, int(frames[-1]), float(scores.mean()), curve,
                   time.perf_counter() - t0, score_std=float(scores.std()),
                   test_games=config.test_games, generations=int(gens))


def run_baseline(method: str, env: str, key: jax.Array, config: BaselineConfig,
                 seed: int = 0) -> dict:
    """Dispatch on ``method`` (a key of :data:`METHODS`); returns a results dict."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    if env not in ENVS:
        raise ValueError(f"env must be one of {ENVS}, got {env!r}")
    if env in PIXEL_ONLY and method not in PIXEL_ONLY[env]:
        raise ValueError(f"{env} has pixel observations only: method must be one of {PIXEL_ONLY[env]}, "
                         f"got {method!r}")
    if method == "random":
        return run_random(env, key, config, seed)
    if method == "cmaes":
        return run_cmaes(env, key, config, seed)
    if method == "brax-ppo-state":
        return run_brax_ppo(env, key, config, seed)
    if method == "brax-es":
        return run_brax_es(env, key, config, seed)
    return run_ppo(env, key, config, pixels=method == "ppo-pixels", seed=seed)


# ------------------------------------------------------------ results files
def validate_results(res: Any) -> dict:
    """Check a results dict against :data:`RESULTS_SCHEMA`; returns it.
    Raises ValueError naming the first bad field."""
    if not isinstance(res, dict):
        raise ValueError(f"results must be a JSON object, got {type(res).__name__}")
    for k, t in (("method", str), ("env", str), ("seed", int), ("frames", int),
                 ("score", (int, float)), ("score_metric", str), ("curve", list)):
        if k not in res:
            raise ValueError(f"results lack the field {k!r}")
        if not isinstance(res[k], t) or isinstance(res[k], bool):
            raise ValueError(f"results field {k!r} has type {type(res[k]).__name__}")
    if res["env"] not in ENVS:
        raise ValueError(f"results env must be one of {ENVS}, got {res['env']!r}")
    prev = -np.inf
    for pt in res["curve"]:
        if not (isinstance(pt, (list, tuple)) and len(pt) == 2):
            raise ValueError(f"curve points must be [frames, score], got {pt!r}")
        if pt[0] < prev:
            raise ValueError("curve frames must be non-decreasing")
        prev = pt[0]
    for st in res.get("stages", []) or []:
        if not isinstance(st, dict) or "name" not in st or "frames" not in st:
            raise ValueError(f"stages entries need name and frames, got {st!r}")
    return res


def write_results(res: dict, run_dir: Path) -> Path:
    """Validate and write ``run_dir/results.json``; returns the path."""
    validate_results(res)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "results.json"
    path.write_text(json.dumps(cli.strict_json(res), indent=1, allow_nan=False))
    return path


def _plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in results:
        c = np.asarray(r["curve"], float).reshape(-1, 2)
        if len(c):
            ax.plot(np.maximum(c[:, 0], 1), c[:, 1], label=f"{r['method']} s{r['seed']}")
    ax.set_xscale("log")
    ax.set_xlabel("frames")
    ax.set_ylabel(results[0]["score_metric"] if results else "score")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", choices=ENVS, default="breakout", help="the domain (default: breakout)")
    ap.add_argument("--budget", type=cli.count(1), default=None,
                    help=f"learning frames per method (default: {BaselineConfig().budget:,}; "
                         f"{quick_config().budget:,} with --quick)")
    ap.add_argument("--methods", nargs="+", choices=sorted(METHODS), metavar="METHOD",
                    default=None,
                    help=f"the baselines to run, of {', '.join(sorted(METHODS))} (default: random cmaes ppo-state "
                         "ppo-pixels; breakout-ale: random ppo-pixels; the brax ones need the brax extra)")
    ap.add_argument("--seeds", type=cli.seed_list, default=(0,), metavar="LIST",
                    help="seeds, e.g. 0-4 or 0,3 (default: 0)")
    ap.add_argument("--quick", action="store_true", help="CPU smoke-test sizes")
    ap.add_argument("--out", type=Path, default=Path("runs/baselines"),
                    help="where OUT/<env>-<method>-s<seed>/results.json go (default: runs/baselines)")
    ap.add_argument("--test-steps", type=cli.count(1), default=None,
                    help="step cap of a game, in training and test (default: Breakout 20000, as "
                         "experiments.breakout's test; Pusher 5000, its episodes end at 300)")
    args = ap.parse_args(argv)
    if args.methods is None:
        args.methods = list(PIXEL_ONLY.get(args.env, ("random", "cmaes", "ppo-state", "ppo-pixels")))
    if args.env in PIXEL_ONLY and set(args.methods) - set(PIXEL_ONLY[args.env]):
        ap.error(f"--env {args.env} has pixel observations only: --methods must be among {PIXEL_ONLY[args.env]}")
    config = quick_config(args.budget) if args.quick else BaselineConfig(
        budget=args.budget or BaselineConfig().budget,
        test_steps=args.test_steps or (5_000 if args.env == "pusher" else 20_000))
    if args.quick and args.test_steps:
        config = replace(config, test_steps=args.test_steps)
    results = []
    for seed in args.seeds:
        for method in args.methods:
            res = run_baseline(method, args.env, jax.random.PRNGKey(seed), config, seed)
            path = write_results(res, args.out / f"{args.env}-{method}-s{seed}")
            results.append(res)
            print(f"{res['method']:>11} {args.env} seed {seed}: frames {res['frames']:>9,} "
                  f"score {res['score']:.3f} ({res['score_metric']}) "
                  f"wall {res['stages'][0]['wall_s']:.1f}s -> {path}")
    _plot(results, args.out / f"{args.env}-curves.png")
    return results


if __name__ == "__main__":
    main()
