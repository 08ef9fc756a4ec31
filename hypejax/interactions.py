"""Eligible times, correlated interactions and their F1 score (Sec. III.A-B).

Object discovery scores a candidate target trajectory by how well its
changepoints ``c`` (``hypejax.changepoints``) coincide with the *eligible*
times ``e`` of a source object: proximity (Eq. 2) for a physical source, the
source's own changepoints (the action changed) for the primitive actions.

All vectors are indexed by time t with the convention of
``hypejax.changepoints``: ``c[t]`` / ``e[t]`` concern transition t,
``x[t] -> x[t+1]``. Every function is jittable and vmappable and returns finite
values (no NaN) for empty inputs. Boolean functions take and return bool
arrays; the scores are float32 scalars (or [...] over leading batch axes).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hypejax.changepoints import direction_changes

__all__ = [
    "proximity_eligible",
    "action_eligible",
    "F1Result",
    "f1_precision_recall",
    "f1_score",
    "correlated_interactions",
    "track_changes",
    "eligible_times",
    "motion_mask",
]


def _check_pair(source: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    source, target = jnp.asarray(source), jnp.asarray(target)
    for name, a in (("source", source), ("target", target)):
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"{name} must have shape [T, 2] (x, y in pixels), got {a.shape}")
        if not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer)):
            raise TypeError(f"{name} must be a real array, got dtype {a.dtype}")
    if source.shape != target.shape:
        raise ValueError(f"source and target shapes differ: {source.shape} vs {target.shape}")
    return source.astype(jnp.float32), target.astype(jnp.float32)


def proximity_eligible(source: jax.Array, target: jax.Array, eps_prox: float) -> jax.Array:
    """Eligible times by proximity, Eq. (2): ``||phi_tar - phi_i|| <= eps_prox``.

    Args:
        source: f32[T, 2] source object positions, pixels.
        target: f32[T, 2] target object positions, pixels.
        eps_prox: distance threshold in pixels (>= 0; may be traced).

    Returns:
        bool[T]; ``e[t]`` True when the objects are within eps_prox at frame t.
    """
    source, target = _check_pair(source, target)
    if isinstance(eps_prox, (int, float)) and (not math.isfinite(eps_prox) or eps_prox < 0):
        raise ValueError(f"eps_prox must be a finite distance >= 0 in pixels, got {eps_prox!r}")
    d = target - source
    # Compare squared distances: no sqrt, exact on integer pixel positions.
    eps = jnp.asarray(eps_prox, jnp.float32)
    return jnp.sum(d * d, axis=-1) <= eps * eps


def action_eligible(actions: jax.Array) -> jax.Array:
    """Eligible times of an abstract source (primitive actions): the action changed.

    ``e[t] = actions[t] != actions[t-1]``, ``e[0] = False``. Action t drives the
    transition t -> t+1, so this is the source's own changepoint in the index
    convention of ``hypejax.changepoints``.

    Args:
        actions: int[T] discrete actions (or option indices).

    Returns:
        bool[T].
    """
    actions = jnp.asarray(actions)
    if actions.ndim != 1:
        raise ValueError(f"actions must have shape [T], got {actions.shape}")
    if not (jnp.issubdtype(actions.dtype, jnp.integer) or actions.dtype == jnp.bool_):
        raise TypeError(f"actions must be an integer array, got dtype {actions.dtype}")
    if actions.shape[0] == 0:
        raise ValueError("actions must have at least one step")
    return jnp.concatenate([jnp.zeros((1,), bool), actions[1:] != actions[:-1]])


def _check_binary(name: str, a: jax.Array) -> jax.Array:
    a = jnp.asarray(a)
    if a.dtype != jnp.bool_:
        raise TypeError(f"{name} must be a bool array, got dtype {a.dtype}")
    if a.ndim < 1:
        raise ValueError(f"{name} must have shape [..., T], got a scalar")
    return a


def _dilate(x: jax.Array, k: int) -> jax.Array:
    """bool[..., T] -> True where x is True within k steps (window 2k+1)."""
    if k == 0:
        return x
    T = x.shape[-1]
    # Integer window sums from a cumulative sum: exact, O(T) for any k.
    cs = jnp.cumsum(x.astype(jnp.int32), axis=-1)
    pad = [(0, 0)] * (x.ndim - 1)
    cs = jnp.pad(cs, pad + [(1, 0)])  # cs[..., i] = sum of x[..., :i]
    t = jnp.arange(T)
    hi = jnp.minimum(t + k + 1, T)
    lo = jnp.maximum(t - k, 0)
    return (jnp.take(cs, hi, axis=-1) - jnp.take(cs, lo, axis=-1)) > 0


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


class F1Result(NamedTuple):
    """F1 of changepoints vs eligible times with its precision and recall (f32)."""

    f1: jax.Array
    precision: jax.Array
    recall: jax.Array


def f1_precision_recall(
    c: jax.Array, e: jax.Array, tolerance: int = 0, mask: jax.Array | None = None
) -> F1Result:
    """F1 score between changepoints and eligible times, Eq. (3), with P and R.

    precision = fraction of changepoints within ``tolerance`` steps of an
    eligible time; recall = fraction of eligible times within ``tolerance``
    steps of a changepoint; F1 = 2 P R / (P + R). With tolerance 0 this is the
    usual F1 = 2 c.e / (|c|^2 + |e|^2). The paper's printed Eq. (3),
    1 / (|c|^2 / c.e + |e|^2 / c.e) = c.e / (|c|^2 + |e|^2), is half of it;
    we return the usual F1 (the factor 2 does not change the optimiser's
    ranking, but thresholds eps_F1 quoted against the paper must be doubled).

    Args:
        c: bool[..., T] changepoints.
        e: bool[..., T] eligible times (same shape).
        tolerance: matching slack in time steps (static int >= 0).
        mask: optional bool[..., T] (broadcastable); times where it is False are
            ignored (neither counted nor matched against).

    Returns:
        ``F1Result(f1, precision, recall)``, each f32[...] in [0, 1]. Each is
        0.0 (never NaN) when its denominator is empty: no changepoints gives
        precision 0, no eligible times gives recall 0, and F1 is 0 whenever
        either set is empty.
    """
    c = _check_binary("c", c)
    e = _check_binary("e", e)
    if c.shape != e.shape:
        raise ValueError(f"c and e shapes differ: {c.shape} vs {e.shape}")
    if not isinstance(tolerance, (int, np.integer)) or isinstance(tolerance, bool) or tolerance < 0:
        raise ValueError(f"tolerance must be an int >= 0 (time steps), got {tolerance!r}")
    tolerance = int(tolerance)
    if mask is not None:
        mask = _check_binary("mask", mask)
        try:
            jnp.broadcast_shapes(mask.shape, c.shape)
        except ValueError as err:
            raise ValueError(f"mask shape {mask.shape} does not broadcast to {c.shape}") from err
        c = c & mask
        e = e & mask
    e_near = _dilate(e, tolerance)
    c_near = _dilate(c, tolerance)
    nc = jnp.sum(c, axis=-1, dtype=jnp.float32)
    ne = jnp.sum(e, axis=-1, dtype=jnp.float32)
    precision = _safe_div(jnp.sum(c & e_near, axis=-1, dtype=jnp.float32), nc)
    recall = _safe_div(jnp.sum(e & c_near, axis=-1, dtype=jnp.float32), ne)
    f1 = _safe_div(2.0 * precision * recall, precision + recall)
    return F1Result(f1, precision, recall)


def f1_score(
    c: jax.Array, e: jax.Array, tolerance: int = 0, mask: jax.Array | None = None
) -> jax.Array:
    """F1 of Eq. (3) (the usual one; the paper's printed formula is half of it).

    See ``f1_precision_recall`` for arguments. Returns f32[...] in [0, 1],
    0.0 when there are no changepoints or no eligible times.
    """
    return f1_precision_recall(c, e, tolerance, mask).f1


def correlated_interactions(c: jax.Array, e: jax.Array) -> jax.Array:
    """Correlated interactions CI = {t | e[t] c[t] = 1} (Sec. III.B).

    Args:
        c: bool[..., T] changepoints. e: bool[..., T] eligible times.

    Returns:
        bool[..., T], True at changepoints that fall on eligible times.
    """
    c = _check_binary("c", c)
    e = _check_binary("e", e)
    if c.shape != e.shape:
        raise ValueError(f"c and e shapes differ: {c.shape} vs {e.shape}")
    return c & e


# ------------------------------------------------------ masks over a dataset
def track_changes(tar: np.ndarray, valid: np.ndarray, direction_threshold: float) -> np.ndarray:
    """bool[T] changepoints of a target track ``tar`` f32[T, 2] (a velocity
    change above ``direction_threshold`` px/frame) whose frames t-1, t, t+1
    lie in one episode (``valid`` bool[T]: False on the first frame after a
    reset). Host side, over a recording."""
    valid = np.asarray(valid, bool)
    c = np.asarray(direction_changes(jnp.asarray(tar), direction_threshold))
    return (c & valid & np.concatenate([[False], valid[:-1]]) & np.concatenate([valid[1:], [False]])).astype(bool)


def eligible_times(valid: np.ndarray, tar: np.ndarray | None = None, *, actions: np.ndarray | None = None,
                   source: np.ndarray | None = None, eps_prox: float = 0.0) -> np.ndarray:
    """bool[T] eligible times of a source over a recording, valid ones only:
    action changes of ``actions`` int[T] (an abstract source, Sec. III.A), or
    the source track ``source`` f32[T, 2] within ``eps_prox`` px of ``tar``
    (Eq. 2). Host side."""
    if (actions is None) == (source is None):
        raise ValueError("eligible_times needs exactly one of actions (abstract source) or source")
    if actions is not None:
        e = np.asarray(action_eligible(jnp.asarray(actions)))
    else:
        e = np.asarray(proximity_eligible(jnp.asarray(source, jnp.float32), jnp.asarray(tar), eps_prox))
    return (e & np.asarray(valid, bool)).astype(bool)


def motion_mask(tar: np.ndarray, valid: np.ndarray, jump_max: float,
                speed_factor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Which transitions of a target track are motions: ``(motion bool[T],
    step f32[T])``, step t the length (px) of ``tar[t+1] - tar[t]``.

    A transition across a reset is none, nor is a jump longer than
    ``jump_max`` px (a respawn, a vision failure: Sec. III.B's "spurious
    changepoints") or, with ``speed_factor`` > 0, longer than that many times
    the track's median speed (over steps of 0.5 px or more): a lost and
    re-found track. A changepoint is a change between two motions, so the
    step before t must be a motion too.
    """
    valid = np.asarray(valid, bool)
    step = np.linalg.norm(np.diff(tar, axis=0, append=tar[-1:]), axis=-1)
    if speed_factor > 0:
        moving = step[valid & (step >= 0.5) & (step <= jump_max)]
        if moving.size:
            jump_max = min(jump_max, speed_factor * float(np.median(moving)))
    prev = np.concatenate([[np.inf], step[:-1]])
    return valid & np.concatenate([valid[1:], [False]]) & (step <= jump_max) & (prev <= jump_max), step
