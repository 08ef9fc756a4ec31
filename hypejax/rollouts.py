"""Play through a hierarchy: the one recorder, the one scorer, the one renderer.

Every env frame HyPE learns from or scores with is produced here, by a jitted
``lax.scan`` through the env API (``reset`` / ``step`` / ``render``):

* :func:`record`: random play (Alg. 1's D): random top-level options of a
  hierarchy (the primitive actions when it is empty), each held for a
  Geometric(1 / hold_mean) number of steps; a new hold draws a *different*
  option, so every hold boundary is a change of option.
* :func:`score_options`: extrinsic return per episode of holding each top
  option (or of uniformly random primitives).
* :func:`play`: one option held for a recording with rendered frames (GIFs,
  pictures of the objects).

:func:`record` and :func:`play` are policies (:class:`RandomHolds`,
:class:`HoldOption`) of the one recorder, :func:`scan`.

Ground truth (``env.true_positions``) is read only when asked for (``truth``:
tests and evaluation, :mod:`hypejax.data`); the HyPE loop never asks.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Environment
from hypejax import checkpoint
from hypejax import hierarchy as hi

__all__ = ["Dataset", "hold_length", "record", "scan", "RandomHolds", "concatenate", "valid_steps", "score_options", "episodes", "play", "HoldOption", "HOLD_DISTS"]

HOLD_DISTS = ("geometric", "uniform")


@checkpoint.register
@struct.dataclass
class Dataset:
    """A recording, leading axis T (numpy arrays).

    Attributes:
        obs: the observation before action t: uint8[T, 84, 84] frames or
            float32[T, D] state vectors.
        actions: int32[T] primitive action taken after ``obs[t]``.
        options: int32[T] top-level option held at t (= ``actions`` when the
            hierarchy is empty).
        done: bool[T], the episode ended with action t (``obs[t+1]`` is a
            fresh episode).
        life_lost: bool[T], the env's ``info["life_lost"]`` (False where it
            has none).
        reward: float32[T] extrinsic reward of action t.
        true_pos: None, or (``truth=True``) a dict name -> float32[T, 2] of
            ground-truth (row, col) centres from ``env.true_positions``.
            TESTS AND EVALUATION ONLY: the HyPE pipeline never asks for it.
        true_visible: None, or (``truth=True`` on an env with
            ``true_visible(state)``) a dict name -> bool[T]: the object is
            drawn in ``obs[t]`` (ALE's ball is not, once past the paddle).
            Tests and evaluation only, like ``true_pos``.
        rendered: None, or (``render=True``) the env's rendered frames [T, H, W].
        choices: None, or (a policy with ``choices``, e.g. :class:`HoldOption`)
            int32[T, depth]: after step t, the option each level of the
            hierarchy holds (``HState.choice``: column 0 the primitive level 1
            chose, column depth-1 the option the top level chose).
    """

    obs: Any
    actions: Any
    options: Any
    done: Any
    life_lost: Any
    reward: Any
    true_pos: Any = None
    rendered: Any = None
    choices: Any = None
    true_visible: Any = None

    def __len__(self) -> int:
        return int(np.shape(self.actions)[0])

    @property
    def frames(self) -> Any:
        """``obs`` of a pixel env: the frames."""
        return self.obs


def hold_length(key: jax.Array, mean: float, dist: str = "geometric") -> jax.Array:
    """int32[] steps to hold an action or option: Geometric(1 / mean) on
    {1, 2, ...} (mean ``mean``), or Uniform{1, ..., 2 round(mean) - 1}."""
    if dist == "uniform":
        m = int(round(mean))
        return jax.random.randint(key, (), 1, 2 * m, dtype=jnp.int32)
    p = 1.0 / mean
    if p >= 1:
        return jnp.int32(1)
    u = jax.random.uniform(key, minval=1e-7, maxval=1.0)
    return jnp.maximum(1, jnp.ceil(jnp.log(u) / jnp.log1p(-p))).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class RandomHolds:
    """The policy of :func:`record`: a random top option of the hierarchy (its
    params), held for :func:`hold_length` steps; a new hold draws a different
    option. Hashable: equal policies share one compiled recorder."""

    hold_mean: float = 9.0
    hold_dist: str = "geometric"

    def init(self, h: hi.Hierarchy, obs: jax.Array) -> Any:
        return hi.init_hstate(h, obs), jnp.int32(-1), jnp.int32(0)

    def act(self, h: hi.Hierarchy, keys: tuple, obs: jax.Array, c: Any) -> tuple:
        hs, opt, left = c
        n_top = h.num_top
        k_new, k_first, k_len, k_act = keys
        other = jax.random.randint(k_new, (), 1, max(n_top, 2), dtype=jnp.int32)
        first = jax.random.randint(k_first, (), 0, n_top, dtype=jnp.int32)
        new = jnp.where(opt < 0, first, (opt + other) % n_top) if n_top > 1 else jnp.int32(0)
        start = left <= 0
        opt = jnp.where(start, new, opt)
        left = jnp.where(start, hold_length(k_len, self.hold_mean, self.hold_dist), left) - 1
        a, hs = hi.act(k_act, h, hs, obs, opt) if h.depth else (opt, hs)
        return a, opt, (hs, opt, left)

    def reset(self, h: hi.Hierarchy, obs: jax.Array, c: Any) -> Any:
        # A fresh episode starts every level's choice afresh; the hold goes on.
        return (hi.init_hstate(h, obs), c[1], c[2]) if h.depth else c


def record(
    env: Environment,
    env_params: Any,
    key: jax.Array,
    num_frames: int,
    h: hi.Hierarchy,
    hold_mean: float,
    hold_dist: str = "geometric",
    truth: bool = False,
) -> Dataset:
    """Play of random top-level options of ``h`` (primitives when empty), each
    held for :func:`hold_length` steps; a new hold draws a different option
    (:class:`RandomHolds`). Reads only observations (``truth``: also
    ``env.true_positions``, for tests and evaluation). Returns a numpy
    :class:`Dataset` of length ``num_frames``; deterministic given ``key``."""
    if not (np.isfinite(hold_mean) and hold_mean >= 1):
        raise ValueError(f"hold_mean must be a finite number >= 1 (steps), got {hold_mean!r}")
    if hold_dist not in HOLD_DISTS:
        raise ValueError(f"hold_dist must be one of {HOLD_DISTS}, got {hold_dist!r}")
    return scan(env, env_params, key, num_frames, RandomHolds(float(hold_mean), hold_dist), h, truth)


def scan(env: Environment, env_params: Any, key: jax.Array, num_frames: int, policy: Any, policy_params: Any,
         truth: bool = False, render: bool = False) -> Dataset:
    """The recorder: one jitted ``lax.scan`` of ``num_frames`` env steps.

    ``policy`` (hashable, static) has ``init(params, obs) -> carry``,
    ``act(params, keys, obs, carry) -> (action, option, carry)`` (``keys``:
    four PRNG keys of this step) and ``reset(params, obs, carry) -> carry``
    (applied after an episode ends), and optionally ``choices(params, carry)
    -> int32[L]`` (recorded as ``Dataset.choices``); ``policy_params`` is its
    pytree (e.g. the hierarchy). Each step's key splits into five: four for ``act``, one for
    ``env.step``. ``truth`` / ``render`` also record ``env.true_positions`` /
    ``env.render`` of the state before each step. Returns a numpy :class:`Dataset`."""
    _check_counts(num_frames=num_frames)
    out = _scan_jit(env, env_params, key, int(num_frames), policy, policy_params, bool(truth), bool(render))
    return jax.tree.map(np.asarray, out)


@partial(jax.jit, static_argnames=("env", "num_frames", "policy", "truth", "render"))
def _scan_jit(env, env_params, key, num_frames, policy, pp, truth, render):
    key, k_reset = jax.random.split(key)
    obs, state = env.reset(k_reset, env_params)

    def body(c, k):
        obs, state, pc = c
        ks = jax.random.split(k, 5)
        a, opt, pc2 = policy.act(pp, tuple(ks[:4]), obs, pc)
        held = policy.choices(pp, pc2) if hasattr(policy, "choices") else None
        a = jnp.asarray(a, jnp.int32)
        obs2, state2, r, term, trunc, info = env.step(ks[4], state, a, env_params)
        done = term | trunc
        pc2 = jax.tree.map(lambda x, y: jnp.where(done, x, y), policy.reset(pp, obs2, pc2), pc2)
        out = Dataset(obs=obs, actions=a, options=jnp.asarray(opt, jnp.int32), done=done,
                      life_lost=jnp.asarray(info.get("life_lost", False), bool), reward=r,
                      true_pos=env.true_positions(state) if truth else None,
                      rendered=env.render(state, env_params) if render else None,
                      choices=held,
                      true_visible=env.true_visible(state) if truth and hasattr(env, "true_visible") else None)
        return (obs2, state2, pc2), out

    _, out = jax.lax.scan(body, (obs, state, policy.init(pp, obs)), jax.random.split(key, num_frames))
    return out


def concatenate(chunks: Any) -> Dataset:
    """Recordings one after the other; the seam is marked ``done`` so that no
    window or displacement spans it."""
    chunks = list(chunks)
    if not chunks:
        raise ValueError("concatenate needs at least one Dataset")

    def cat(*parts):
        return np.concatenate([np.asarray(p) for p in parts])

    out = jax.tree.map(cat, *chunks)
    done = np.asarray(out.done).copy()
    done[np.cumsum([len(c) for c in chunks])[:-1] - 1] = True
    return out.replace(done=done)


def valid_steps(done: np.ndarray) -> np.ndarray:
    """bool[T]: False on the first frame after a reset."""
    v = np.ones(np.shape(done), bool)
    v[1:] &= ~np.asarray(done, bool)[:-1]
    return v


def score_options(
    env: Environment,
    env_params: Any,
    key: jax.Array,
    h: hi.Hierarchy,
    num_envs: int,
    num_steps: int,
    greedy: bool = False,
    random_policy: bool = False,
) -> np.ndarray:
    """Extrinsic return per episode of holding each top option of ``h`` (each
    primitive when ``h`` is empty): float32[num_top]; with ``random_policy``
    the return of a uniformly random top option every step (random primitive
    actions when ``h`` is empty): float32[1]. See :func:`episodes`; uses
    ``num_top * num_envs * num_steps`` frames (``num_envs * num_steps`` with
    ``random_policy``)."""
    _check_counts(num_envs=num_envs, num_steps=num_steps)
    ret, _ = _episodes_jit(env, env_params, key, h, int(num_envs), int(num_steps), bool(greedy), bool(random_policy))
    return np.asarray(ret.mean(axis=1))


def episodes(
    env: Environment,
    env_params: Any,
    key: jax.Array,
    h: hi.Hierarchy,
    num_envs: int,
    num_steps: int | None = None,
    greedy: bool = False,
    random_policy: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """``num_envs`` episodes per top option of ``h`` held throughout (one row
    per option; ``random_policy``: one row, a uniformly random top option every
    step), each until it ends or ``num_steps`` steps (None: the env's
    ``max_steps_in_episode``); later steps of a slot count nothing.
    ``greedy``: every level acts by argmax.

    Returns numpy ``(returns float32[n, num_envs], won bool[n, num_envs])``:
    the extrinsic return and whether any step was rewarded (> 0)."""
    _check_counts(num_envs=num_envs, **({} if num_steps is None else {"num_steps": num_steps}))
    steps = int(env_params.max_steps_in_episode) if num_steps is None else int(num_steps)
    ret, won = _episodes_jit(env, env_params, key, h, int(num_envs), steps, bool(greedy), bool(random_policy))
    return np.asarray(ret), np.asarray(won)


def _check_counts(**counts: Any) -> None:
    for name, v in counts.items():
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")


@partial(jax.jit, static_argnames=("env", "num_envs", "num_steps", "greedy", "random_policy"))
def _episodes_jit(env, env_params, key, h, num_envs, num_steps, greedy, random_policy):
    def one(key, option):
        key, k0 = jax.random.split(key)
        obs, state = env.reset(k0, env_params)
        hs = hi.init_hstate(h, obs)

        def body(c, k):
            obs, state, hs, ret, won, done = c
            k_act, k_step = jax.random.split(k)
            opt = option
            if random_policy:
                k_opt, k_act = (k_act, k_act) if not h.depth else jax.random.split(k_act)
                opt = jax.random.randint(k_opt, (), 0, h.num_top, dtype=jnp.int32)
            if h.depth:
                a, hs = hi.act(k_act, h, hs, obs, opt, greedy)
            else:
                a = opt
            obs, state, r, term, trunc, _ = env.step(k_step, state, a, env_params)
            ret = ret + jnp.where(done, 0.0, r)
            won = won | (~done & (r > 0))
            return (obs, state, hs, ret, won, done | term | trunc), None

        c0 = (obs, state, hs, jnp.float32(0), jnp.bool_(False), jnp.bool_(False))
        (_, _, _, ret, won, _), _ = jax.lax.scan(body, c0, jax.random.split(key, num_steps))
        return ret, won

    n = 1 if random_policy else h.num_top
    keys = jax.random.split(key, n * num_envs)
    keys = keys.reshape((n, num_envs) + keys.shape[1:])  # raw uint32[2] or typed keys
    opts = jnp.arange(n, dtype=jnp.int32)
    return jax.vmap(lambda ks, o: jax.vmap(lambda k: one(k, o))(ks))(keys, opts)


@dataclasses.dataclass(frozen=True)
class HoldOption:
    """A recorder policy that holds top option ``option`` of the hierarchy (its
    params) throughout (a random primitive each step when it is empty);
    ``greedy``: every level acts by argmax."""

    option: int = 0
    greedy: bool = False

    def init(self, h: hi.Hierarchy, obs: jax.Array) -> Any:
        return hi.init_hstate(h, obs)

    def act(self, h: hi.Hierarchy, keys: tuple, obs: jax.Array, hs: Any) -> tuple:
        if not h.depth:
            a = jax.random.randint(keys[0], (), 0, h.num_primitives, dtype=jnp.int32)
            return a, a, hs
        a, hs = hi.act(keys[0], h, hs, obs, jnp.int32(self.option), self.greedy)
        return a, jnp.int32(self.option), hs

    def reset(self, h: hi.Hierarchy, obs: jax.Array, hs: Any) -> Any:
        return hi.init_hstate(h, obs)

    def choices(self, h: hi.Hierarchy, hs: Any) -> jax.Array:
        return hs.choice


def play(env: Environment, env_params: Any, key: jax.Array, h: hi.Hierarchy, option: int, num_steps: int,
         greedy: bool = False) -> Dataset:
    """A recording of top option ``option`` of ``h`` held for ``num_steps``
    steps (:class:`HoldOption`) with the rendered frames (``rendered``: for
    GIFs and pictures of the objects)."""
    _check_counts(num_steps=num_steps)
    return scan(env, env_params, key, num_steps, HoldOption(int(option), bool(greedy)), h, render=True)
