"""Intrinsic reward and termination sets of hypothesis options (Eqs. 5, 6).

All functions are pure JAX on single transitions (vmap for batches), safe under
``jit``; ``k`` may be a traced integer. Positions are float (row, col) pixels.

    R_k(s, s') = E(phi_tar, phi_src) * C(phi_tar) * B_k(phi_tar, phi_tar')   # Eq. (6)

* E (Eq. 2): ``||tar_t - src_t|| <= eps_prox``; for an abstract source
  (primitive actions, reward) the caller passes the eligibility as a boolean
  instead of a position.
* C: the changepoint indicator of the target at transition t. Offline it comes
  from :mod:`hypejax.changepoints`; online (inside an option's rollout) use
  :func:`motion_change`, the direction-change rule on the last three positions.
* B_k (Eq. 5): ``||(tar_tp1 - tar_t) - p_k|| <= eps_k``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from hypejax.proposal import Hypotheses


def _pos(x: Any, name: str) -> jax.Array:
    x = jnp.asarray(x, jnp.float32)
    if x.shape[-1:] != (2,):
        raise ValueError(f"{name} must be a (row, col) position of shape [..., 2], got {x.shape}")
    return x


def _check_hyps(hyps: Hypotheses) -> None:
    if not isinstance(hyps, Hypotheses):
        raise TypeError(f"hyps must be a Hypotheses, got {type(hyps).__name__}")


def displacement_match(tar_t: Any, tar_tp1: Any, hyps: Hypotheses) -> jax.Array:
    """B_k for every k (Eq. 5): bool[K].

    ``tar_t``, ``tar_tp1``: float[D] target state before/after the transition
    (D = hypothesis dimension: 2 for object positions, 1 for reward).
    """
    _check_hyps(hyps)
    tar_t = jnp.asarray(tar_t, jnp.float32)
    tar_tp1 = jnp.asarray(tar_tp1, jnp.float32)
    d = hyps.means.shape[-1]
    if tar_t.shape != (d,) or tar_tp1.shape != (d,):
        raise ValueError(
            f"tar_t {tar_t.shape} and tar_tp1 {tar_tp1.shape} must have shape ({d},), "
            "the dimension of the hypotheses"
        )
    err = jnp.linalg.norm((tar_tp1 - tar_t)[None, :] - hyps.means, axis=-1)
    return err <= hyps.eps


def terminated(tar_t: Any, tar_tp1: Any, hyps: Hypotheses, k: Any | None = None) -> jax.Array:
    """Whether transition (tar_t -> tar_tp1) lies in beta_k (Eq. 5).

    Returns bool[] for an integer ``k`` (traced allowed), bool[K] for
    ``k=None``.
    """
    b = displacement_match(tar_t, tar_tp1, hyps)
    return b if k is None else b[k]


def eligible(src_t: Any, tar_t: Any, eps_prox: float) -> jax.Array:
    """E (Eq. 2): bool[]. ``src_t`` is a float[2] position, or a boolean for an
    abstract source, which is then returned unchanged."""
    src_t = jnp.asarray(src_t)
    if src_t.dtype == jnp.bool_:
        if src_t.shape != ():
            raise ValueError(f"a boolean eligibility must be a scalar, got {src_t.shape}")
        return src_t
    src_t = _pos(src_t, "src_t")
    tar_t = _pos(tar_t, "tar_t")
    d = tar_t - src_t
    # Squared distances, as hypejax.interactions.proximity_eligible: exact on
    # integer pixel positions.
    return jnp.sum(d * d) <= jnp.asarray(eps_prox, jnp.float32) ** 2


def motion_change(tar_tm1: Any, tar_t: Any, tar_tp1: Any, tol: float = 0.5) -> jax.Array:
    """Online changepoint C at transition t (direction-change rule): bool[].

    The motion changes at transition t (tar_t -> tar_tp1) when its velocity
    differs from that of transition t-1 by more than ``tol`` pixels/step:
    ``||(tar_tp1 - tar_t) - (tar_t - tar_tm1)|| > tol``. This is the
    constant-velocity special case of CHAMP's affine model, evaluated with
    only the last three positions so it can run inside a rollout; it equals
    ``hypejax.changepoints.direction_changes(traj, tol)[t]`` on a trajectory.
    """
    a, b, c = (jnp.asarray(x, jnp.float32) for x in (tar_tm1, tar_t, tar_tp1))
    return jnp.linalg.norm((c - b) - (b - a)) > tol


def intrinsic_reward(
    src_t: Any,
    tar_t: Any,
    tar_tp1: Any,
    changepoint: Any,
    hyps: Hypotheses,
    k: Any | None = None,
    eps_prox: float = 8.0,
) -> jax.Array:
    """R = E * C * B_k (Eq. 6) for one transition: float32.

    Args:
      src_t: float[2] source position at t, or bool[] eligibility for an
        abstract source.
      tar_t, tar_tp1: float[2] target position at t and t+1 (pixels).
      changepoint: bool[] changepoint indicator C of the target at transition
        t (e.g. :func:`motion_change`); pass True to drop the C factor.
      hyps: the option set's hypotheses (means float[K, 2], eps float[K]).
      k: option index (int or traced int32) -> float32[]; None -> float32[K].
      eps_prox: proximity threshold in pixels for E.
    """
    e = eligible(src_t, tar_t, eps_prox)
    c = jnp.asarray(changepoint)
    if c.shape != ():
        raise ValueError(f"changepoint must be a scalar boolean, got shape {c.shape}")
    b = terminated(tar_t, tar_tp1, hyps, k)
    return (e & c.astype(jnp.bool_) & b).astype(jnp.float32)
