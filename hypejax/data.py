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

Recording is :func:`hypejax.rollouts.scan`, the one recorder of the project
(one jitted ``lax.scan`` through the env API); this module is its
random-play and scripted-policy front end with ground truth attached.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from hypejax import hierarchy as hi
from hypejax import rollouts
from hypejax.rollouts import Dataset

__all__ = [
    "collect_random",
    "collect_with_policy",
    "sweep_policy",
    "default_hold_mean",
]

# The original's hold lengths per domain (domains.md, "Random data").
_HOLD_MEANS = {"Breakout": 9.0, "Pusher": 3.0}


def default_hold_mean(env: Any) -> float:
    """The original's mean hold length for ``env`` (9 Breakout, 3 Pusher, else 1)."""
    return _HOLD_MEANS.get(getattr(env, "name", ""), 1.0)


def _check_common(env: Any, num_frames: Any) -> None:
    for attr in ("reset", "step", "render", "true_positions", "num_actions"):
        if not hasattr(env, attr):
            raise TypeError(f"env must implement the envs.core API (missing {attr!r}), got {type(env).__name__}")
    if not isinstance(num_frames, (int, np.integer)) or isinstance(num_frames, bool) or num_frames < 1:
        raise ValueError(f"num_frames must be a positive int, got {num_frames!r}")


def collect_random(
    env: Any,
    params: Any,
    key: jax.Array,
    num_frames: int,
    hold_mean: float | None = None,
    hold_dist: str = "geometric",
) -> Dataset:
    """Random play: a random action held for a random number of steps, with
    ground truth (``true_pos``) recorded for tests and evaluation.

    Each hold has length L ~ Geometric(1 / hold_mean) on {1, 2, ...}
    (``hold_dist="geometric"``, mean ``hold_mean``) or L ~ Uniform{1, ...,
    2 hold_mean - 1} (``"uniform"``); when a hold ends the next action is drawn
    uniformly among the *other* actions, so actions change exactly at hold
    boundaries (for Breakout's two no-ops 0 and 1 the paddle may not notice).
    :func:`hypejax.rollouts.record` on the empty hierarchy.

    Args:
        env, params: an ``envs.make`` pair (params None = defaults).
        key: PRNG key.
        num_frames: T, number of frames (and actions) recorded.
        hold_mean: mean hold length in steps (>= 1); None = the original's
            (9 Breakout, 3 Pusher).
        hold_dist: ``"geometric"`` or ``"uniform"``.

    Returns:
        A :class:`hypejax.rollouts.Dataset` of length T (``frames`` are its
        ``obs``). Deterministic given ``key``.
    """
    _check_common(env, num_frames)
    hold_mean = default_hold_mean(env) if hold_mean is None else float(hold_mean)
    params = env.default_params if params is None else params
    return rollouts.record(env, params, key, int(num_frames), hi.hierarchy(env.num_actions), hold_mean, hold_dist,
                           truth=True)


@dataclasses.dataclass(frozen=True)
class _Scripted:
    """A ``policy(key, frame, carry) -> (action, carry)`` as a recorder policy."""

    fn: Callable

    def init(self, carry0: Any, obs: jax.Array) -> Any:
        return carry0

    def act(self, carry0: Any, keys: tuple, obs: jax.Array, c: Any) -> tuple:
        a, c = self.fn(keys[0], obs, c)
        return a, a, c

    def reset(self, carry0: Any, obs: jax.Array, c: Any) -> Any:
        return c


def collect_with_policy(
    env: Any,
    params: Any,
    key: jax.Array,
    num_frames: int,
    policy: Callable[[jax.Array, jax.Array, Any], tuple[jax.Array, Any]],
    init_carry: Any = (),
) -> Dataset:
    """Play recorded while a policy acts (e.g. a scripted sweep), with ground truth.

    Args:
        policy: ``policy(key, frame, carry) -> (action int32 scalar, carry)``;
            it sees only the observation (and its own carry), never the env
            state. Must be jittable and hashable (a function); traced once.
        init_carry: the policy's initial carry (a pytree).

    Returns:
        A :class:`hypejax.rollouts.Dataset` of length ``num_frames``.
    """
    _check_common(env, num_frames)
    if not callable(policy):
        raise TypeError(f"policy must be callable, got {type(policy).__name__}")
    params = env.default_params if params is None else params
    return rollouts.scan(env, params, key, int(num_frames), _Scripted(policy), init_carry, truth=True)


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
    return _Sweep(int(sweep_steps), int(left), int(right), float(p_random), int(num_actions)), jnp.int32(0)


@dataclasses.dataclass(frozen=True)
class _Sweep:
    sweep_steps: int
    left: int
    right: int
    p_random: float
    num_actions: int

    def __call__(self, key: jax.Array, frame: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
        phase = (t // self.sweep_steps) % 2
        a = jnp.where(phase == 0, self.left, self.right).astype(jnp.int32)
        k1, k2 = jax.random.split(key)
        rnd = jax.random.randint(k2, (), 0, self.num_actions, dtype=jnp.int32)
        return jnp.where(jax.random.uniform(k1) < self.p_random, rnd, a), t + 1
