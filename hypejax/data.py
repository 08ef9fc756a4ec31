"""Recorded play for object discovery: random actions held for a while, or a policy.

HyPE starts from random play (Sec. III.D): the original held a random action for
several steps (about 9 in Breakout, 3 in the pusher) and gathered ~1000 frames
before the first object discovery. Later discoveries use frames recorded while
options run (e.g. the paddle moving deliberately, for the ball).

Conventions (shared with :mod:`hypejax.changepoints` and the envs):

* ``frames[t]`` is the observation *before* ``actions[t]``; the transition t is
  ``frames[t] -> frames[t+1]``.
* ``done[t]`` is True when the episode ended with action t (terminated or
  truncated); the env auto-resets, so ``frames[t+1]`` is a fresh episode.
* ``true_pos`` holds ground-truth object positions for **tests and evaluation
  only**. Nothing in the HyPE pipeline may read it.

Everything runs as one jitted ``lax.scan`` through the env API.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = [
    "Dataset",
    "collect_random",
    "collect_with_policy",
    "sweep_policy",
    "concatenate",
    "default_hold_mean",
    "HOLD_DISTS",
]

HOLD_DISTS = ("geometric", "uniform")

# The original's hold lengths per domain (domains.md, "Random data").
_HOLD_MEANS = {"Breakout": 9.0, "Pusher": 3.0}


@struct.dataclass
class Dataset:
    """A recorded run, leading axis T (frames).

    Attributes:
        frames: [T, 84, 84] uint8 (Breakout) or float32 (Pusher) frames;
            ``frames[t]`` is seen before ``actions[t]``.
        actions: int32[T], the primitive action taken after frame t.
        done: bool[T], the episode ended with action t (frame t+1 is a reset).
        life_lost: bool[T], a life was lost with action t (False where the env
            has no lives).
        reward: float32[T], reward of action t.
        true_pos: dict name -> float32[T, 2] ground-truth (row, col) centres
            from ``env.true_positions``. EVALUATION AND TESTS ONLY: the HyPE
            pipeline never reads it.
    """

    frames: jax.Array
    actions: jax.Array
    done: jax.Array
    life_lost: jax.Array
    reward: jax.Array
    true_pos: dict

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


def default_hold_mean(env: Any) -> float:
    """The original's mean hold length for ``env`` (9 Breakout, 3 Pusher, else 1)."""
    return _HOLD_MEANS.get(getattr(env, "name", ""), 1.0)


def _check_common(env: Any, num_frames: Any) -> None:
    for attr in ("reset", "step", "render", "true_positions", "num_actions"):
        if not hasattr(env, attr):
            raise TypeError(f"env must implement the envs.core API (missing {attr!r}), got {type(env).__name__}")
    if not isinstance(num_frames, (int, np.integer)) or isinstance(num_frames, bool) or num_frames < 1:
        raise ValueError(f"num_frames must be a positive int, got {num_frames!r}")


def _sample_hold(key: jax.Array, hold_mean: float, hold_dist: str) -> jax.Array:
    if hold_dist == "geometric":
        # Geometric on {1, 2, ...} with success probability 1/mean: mean = hold_mean.
        p = 1.0 / hold_mean
        u = jax.random.uniform(key, minval=1e-7, maxval=1.0)
        return jnp.maximum(1, jnp.ceil(jnp.log(u) / jnp.log1p(-p))).astype(jnp.int32) if p < 1 else jnp.int32(1)
    # Uniform on {1, ..., 2m - 1} (mean m); m is rounded to an int.
    m = int(round(hold_mean))
    return jax.random.randint(key, (), 1, 2 * m, dtype=jnp.int32)


def _record(env, params, key, num_frames, act_fn, carry0):
    """One lax.scan: act_fn(key, frame, carry) -> (action, carry)."""
    key, k_reset = jax.random.split(key)
    _, state = env.reset(k_reset, params)

    def body(c, k):
        state, pc = c
        k_act, k_step = jax.random.split(k)
        frame = env.render(state, params)
        pos = env.true_positions(state)
        action, pc = act_fn(k_act, frame, pc)
        action = jnp.asarray(action, jnp.int32)
        _, state2, reward, term, trunc, info = env.step(k_step, state, action, params)
        lost = jnp.asarray(info.get("life_lost", False), bool)
        out = dict(frames=frame, actions=action, done=term | trunc, life_lost=lost, reward=reward, true_pos=pos)
        return (state2, pc), out

    _, out = jax.lax.scan(body, (state, carry0), jax.random.split(key, num_frames))
    return Dataset(**out)


@partial(jax.jit, static_argnames=("env", "num_frames", "hold_mean", "hold_dist"))
def _collect_random(env, params, key, num_frames, hold_mean, hold_dist):
    n = env.num_actions

    def act(k, frame, c):
        action, left = c
        k_new, k_first, k_len = jax.random.split(k, 3)
        # A new hold draws a *different* action, so every hold boundary is an
        # action change and the observed run lengths are the hold lengths.
        other = jax.random.randint(k_new, (), 1, n, dtype=jnp.int32)
        first = jax.random.randint(k_first, (), 0, n, dtype=jnp.int32)
        new_action = jnp.where(action < 0, first, (action + other) % n)
        start = left <= 0
        action = jnp.where(start, new_action, action)
        left = jnp.where(start, _sample_hold(k_len, hold_mean, hold_dist), left) - 1
        return action, (action, left)

    return _record(env, params, key, num_frames, act, (jnp.int32(-1), jnp.int32(0)))


def collect_random(
    env: Any,
    params: Any,
    key: jax.Array,
    num_frames: int,
    hold_mean: float | None = None,
    hold_dist: str = "geometric",
) -> Dataset:
    """Random play: a random action held for a random number of steps.

    Each hold has length L ~ Geometric(1 / hold_mean) on {1, 2, ...}
    (``hold_dist="geometric"``, mean ``hold_mean``) or L ~ Uniform{1, ...,
    2 hold_mean - 1} (``"uniform"``); when a hold ends the next action is drawn
    uniformly among the *other* actions, so actions change exactly at hold
    boundaries (for Breakout's two no-ops 0 and 1 the paddle may not notice).

    Args:
        env, params: an ``envs.make`` pair (params None = defaults).
        key: PRNG key.
        num_frames: T, number of frames (and actions) recorded.
        hold_mean: mean hold length in steps (>= 1); None = the original's
            (9 Breakout, 3 Pusher).
        hold_dist: ``"geometric"`` or ``"uniform"``.

    Returns:
        A :class:`Dataset` of length T. Deterministic given ``key``.
    """
    _check_common(env, num_frames)
    if hold_mean is None:
        hold_mean = default_hold_mean(env)
    hold_mean = float(hold_mean)
    if not np.isfinite(hold_mean) or hold_mean < 1:
        raise ValueError(f"hold_mean must be a finite number >= 1 (steps), got {hold_mean!r}")
    if hold_dist not in HOLD_DISTS:
        raise ValueError(f"hold_dist must be one of {HOLD_DISTS}, got {hold_dist!r}")
    if params is None:
        params = env.default_params
    return _collect_random(env, params, key, int(num_frames), hold_mean, hold_dist)


def collect_with_policy(
    env: Any,
    params: Any,
    key: jax.Array,
    num_frames: int,
    policy: Callable[[jax.Array, jax.Array, Any], tuple[jax.Array, Any]],
    init_carry: Any = (),
) -> Dataset:
    """Play recorded while a policy acts (e.g. learned options, a scripted sweep).

    Args:
        policy: ``policy(key, frame, carry) -> (action int32 scalar, carry)``;
            it sees only the frame (and its own carry), never the env state.
            Must be jittable; it is traced once.
        init_carry: the policy's initial carry (a pytree).

    Returns:
        A :class:`Dataset` of length ``num_frames``.
    """
    _check_common(env, num_frames)
    if not callable(policy):
        raise TypeError(f"policy must be callable, got {type(policy).__name__}")
    if params is None:
        params = env.default_params
    fn = jax.jit(lambda p, k, c: _record(env, p, k, int(num_frames), policy, c))
    return fn(params, key, init_carry)


def sweep_policy(
    sweep_steps: int, left: int, right: int, p_random: float = 0.0, num_actions: int = 4
) -> tuple[Callable, Any]:
    """A scripted policy that sweeps a controlled object back and forth.

    It acts ``left`` for ``sweep_steps`` steps, then ``right`` for
    ``sweep_steps`` steps, and so on; with probability ``p_random`` per step a
    uniformly random action in ``0 .. num_actions-1`` is taken instead (the
    sweep clock keeps running). It does not look at the frame (nor at any
    ground truth). Returns ``(policy, init_carry)`` for
    :func:`collect_with_policy`; in Breakout ``sweep_policy(26, 2, 3)`` sweeps
    the paddle across the whole playfield.
    """
    if sweep_steps < 1:
        raise ValueError(f"sweep_steps must be >= 1, got {sweep_steps}")

    def policy(key, frame, t):
        phase = (t // sweep_steps) % 2
        a = jnp.where(phase == 0, left, right).astype(jnp.int32)
        k1, k2 = jax.random.split(key)
        rnd = jax.random.randint(k2, (), 0, num_actions, dtype=jnp.int32)
        a = jnp.where(jax.random.uniform(k1) < p_random, rnd, a)
        return a, t + 1

    return policy, jnp.int32(0)


def concatenate(datasets: list[Dataset]) -> Dataset:
    """Datasets one after the other (the seam is marked ``done`` so no window spans it)."""
    if not datasets:
        raise ValueError("concatenate needs at least one Dataset")
    marked = [d.replace(done=d.done.at[-1].set(True)) for d in datasets[:-1]] + [datasets[-1]]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *marked)
