"""Changepoints of 2-D object trajectories (CHAMP, Sec. III.A of the paper).

HyPE calls a time a *changepoint* when the motion of an object changes. The
paper detects them with CHAMP (Niekum et al.): the trajectory is cut into
segments, each explained by one model of the transition x[t] -> x[t+1], and the
number of segments is inferred. The original code ran CHAMP online (Viterbi
over the position of the last changepoint, with a particle filter). Here the
same posterior is maximised *exactly* and offline by a dynamic programme whose
segments are bounded by ``max_seg_len``; that makes it a fixed-shape
computation that jits, vmaps and runs for every CMA-ES candidate.

Index convention (shared by every hypejax module)
--------------------------------------------------
A trajectory has T frames ``traj[0..T-1]`` and N = T-1 transitions; transition
t is ``traj[t] -> traj[t+1]`` (velocity ``v[t] = traj[t+1] - traj[t]``).
``c[t] = True`` means a new segment starts at transition t: transition t-1
belongs to the old segment, transition t to the new one. ``c[0]`` and
``c[T-1]`` are always False. A paddle whose action changes at step t
(``action[t] != action[t-1]``; frame t -> t+1 uses the new action) therefore
has a changepoint at t. This equals ruptures' convention on the velocity signal:
a breakpoint ``bkp < N`` of ``rpt.*.predict`` on ``v`` is ``c[bkp] = True``.

Posterior (what is maximised)
-----------------------------
A segmentation of the N transitions into segments s = [a, b) of n = b - a
transitions scores

    sum_s [ log g(n_s) + loglik_s - penalty * ln(n_s) ]

except that the last segment uses the survival ``log P(len >= n)`` instead of
``log g(n)`` (it is cut by the end of the data, not by a changepoint):

* ``g`` is the discretised Gaussian N(len_mean, len_sigma) on the integers
  ``n >= min_seg_len`` (zero below), normalised over ``[min_seg_len, inf)``.
* ``loglik_s = -RSS_s / (2 sigma^2)`` is the Gaussian log-likelihood of the
  segment's least-squares residuals, per coordinate, with the per-transition
  constant ``-ln(sigma sqrt(2 pi))`` dropped: every segmentation covers the
  same N transitions, so it does not change the MAP.
* ``penalty * ln(n)`` is the original's BIC-like model-complexity term
  ("- ln n" per segment, i.e. penalty = 1 = k/2 for the k = 2 parameters of the
  velocity model; strict BIC for the 6-parameter affine model would be 3).

A consequence of the Gaussian length prior (true of the original CHAMP too):
splitting an exactly explained segment costs no likelihood, so a long stretch
of constant motion is cut where the prior prefers, e.g. every ~15 frames with
``PADDLE`` and every ~37 frames with ``BALL`` (stationary or straight motion
of 100 frames gives 6 and 2 such changepoints). Segments up to a few
``len_sigma`` beyond ``len_mean`` are kept whole.

Segment models (``ChampConfig.model``):

* ``"velocity"``: x[t+1] - x[t] = v (constant velocity, what the original used
  in practice). RSS = sum of squared deviations of the velocities from their
  segment mean.
* ``"affine"``: x[t+1] = D x[t] + d with D 2x2, d in R^2 (the paper's model),
  fitted by ridge-regularised least squares: RSS = min over D, d of
  sum ||x[t+1] - D x[t] - d||^2 + ridge * ||D - I||_F^2. The ridge (px^2) keeps
  the fit defined on collinear or stationary segments, where the plain normal
  equations are singular; it never makes a fit worse than constant velocity.

Numerics: segment statistics are accumulated by Welford updates over windows
that share their end point (one new transition is added to all L windows at
each step), i.e. centred sums of at most ``max_seg_len`` terms. Plain prefix
sums over the whole trajectory cancel catastrophically in float32 at
sigma = 0.01 px (an RSS error of 1e-3 px^2 is 5 nats there); the centred sums
give RSS = 0 exactly on exact constant-velocity segments of integer positions.
Cost: O(T * max_seg_len) per trajectory, one ``lax.scan`` over the T frames
with the L lags vectorised.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "ChampConfig",
    "PADDLE",
    "BALL",
    "champ",
    "champ_batch",
    "direction_changes",
    "log_length_prior",
]

MODELS = ("velocity", "affine")

# Finite stand-in for log(0): keeps max/argmax and sums NaN-free (no inf - inf).
_NEG = np.float32(-1e30)


@dataclasses.dataclass(frozen=True)
class ChampConfig:
    """Static configuration of CHAMP (hashable: usable as a jit static arg).

    Attributes:
        model: ``"velocity"`` (constant velocity per segment, the original's
            practice) or ``"affine"`` (x[t+1] = D x[t] + d, the paper's model).
        len_mean: mean of the Gaussian segment-length prior, in transitions
            (frames).
        len_sigma: std of the segment-length prior, in frames (> 0).
        min_seg_len: shortest allowed segment, in frames (>= 1); the prior is
            truncated below it.
        max_seg_len: longest segment the DP considers, in frames. ``None``
            (default) resolves to ``ceil(len_mean + 6 len_sigma)``, never below
            ``min_seg_len``: beyond it the prior has lost > 18 nats, so a split
            is always more probable and the bound does not change the MAP on
            data the model explains (the tests check it against an unbounded
            DP). Cost is linear in it.
        sigma: observation noise std of the segment model, in pixels per
            coordinate of x[t+1] (> 0). With 0.01 px an integer trajectory fits
            constant-velocity segments exactly and any 1-px deviation from a
            segment costs 5000 nats, i.e. every change of integer velocity is a
            changepoint.
        penalty: per-segment model-complexity term, ``-penalty * ln(n)`` for a
            segment of n frames (dimensionless, >= 0; 1.0 = the original).
        ridge: affine model only: ridge on D - I, in px^2 (> 0).
    """

    model: str = "velocity"
    len_mean: float = 15.0
    len_sigma: float = 10.0
    min_seg_len: int = 1
    max_seg_len: int | None = None
    sigma: float = 0.01
    penalty: float = 1.0
    ridge: float = 1e-2

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"ChampConfig.model must be one of {MODELS}, got {self.model!r}")
        if not (isinstance(self.min_seg_len, (int, np.integer)) and self.min_seg_len >= 1):
            raise ValueError(f"ChampConfig.min_seg_len must be an int >= 1, got {self.min_seg_len!r}")
        if not (math.isfinite(self.len_mean)):
            raise ValueError(f"ChampConfig.len_mean must be finite, got {self.len_mean!r}")
        if not (math.isfinite(self.len_sigma) and self.len_sigma > 0):
            raise ValueError(f"ChampConfig.len_sigma must be finite and > 0, got {self.len_sigma!r}")
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"ChampConfig.sigma (px) must be finite and > 0, got {self.sigma!r}")
        if not (math.isfinite(self.penalty) and self.penalty >= 0):
            raise ValueError(f"ChampConfig.penalty must be finite and >= 0, got {self.penalty!r}")
        if not (math.isfinite(self.ridge) and self.ridge > 0):
            raise ValueError(f"ChampConfig.ridge (px^2) must be finite and > 0, got {self.ridge!r}")
        if self.max_seg_len is None:
            object.__setattr__(
                self,
                "max_seg_len",
                max(int(self.min_seg_len), int(math.ceil(self.len_mean + 6 * self.len_sigma))),
            )
        if not isinstance(self.max_seg_len, (int, np.integer)) or self.max_seg_len < self.min_seg_len:
            raise ValueError(
                f"ChampConfig.max_seg_len must be an int >= min_seg_len={self.min_seg_len}, "
                f"got {self.max_seg_len!r}"
            )
        object.__setattr__(self, "max_seg_len", int(self.max_seg_len))
        object.__setattr__(self, "min_seg_len", int(self.min_seg_len))


# Presets of the original (components.md, "Changepoints").
PADDLE = ChampConfig(len_mean=3, len_sigma=5, min_seg_len=1, sigma=0.01)  # max_seg_len 33
BALL = ChampConfig(len_mean=15, len_sigma=10, min_seg_len=1, sigma=0.01)  # max_seg_len 75


def log_length_prior(config: ChampConfig) -> tuple[np.ndarray, np.ndarray]:
    """Log segment-length prior of ``config`` for lengths n = 1..max_seg_len.

    Returns:
        ``(log_g, log_surv)``, float64 numpy arrays of shape [max_seg_len]:
        ``log_g[n-1] = log g(n)`` and ``log_surv[n-1] = log P(len >= n)``, with
        g the discretised Gaussian N(len_mean, len_sigma) truncated below at
        min_seg_len and normalised over [min_seg_len, inf). Entries below
        min_seg_len are -inf.
    """
    m, L = config.min_seg_len, config.max_seg_len
    top = int(math.ceil(max(config.len_mean, m) + 40 * config.len_sigma)) + L + 1
    n = np.arange(m, top + 1, dtype=np.float64)
    logk = -0.5 * ((n - config.len_mean) / config.len_sigma) ** 2
    logz = np.logaddexp.reduce(logk)
    log_g_all = logk - logz
    # log P(len >= n) = logsumexp of the tail, summed from the far end (float64).
    log_surv_all = np.logaddexp.accumulate(log_g_all[::-1])[::-1]
    log_g = np.full(L, -np.inf)
    log_surv = np.full(L, -np.inf)
    log_g[m - 1 :] = log_g_all[: L - m + 1]
    log_surv[m - 1 :] = log_surv_all[: L - m + 1]
    return log_g, log_surv


def _check_traj(traj: jax.Array, name: str = "traj") -> jax.Array:
    traj = jnp.asarray(traj)
    if traj.ndim != 2 or traj.shape[1] != 2:
        raise ValueError(f"{name} must have shape [T, 2] (x, y per frame), got {traj.shape}")
    if traj.shape[0] < 3:
        raise ValueError(f"{name} needs at least 3 frames (2 transitions), got T={traj.shape[0]}")
    if not (jnp.issubdtype(traj.dtype, jnp.floating) or jnp.issubdtype(traj.dtype, jnp.integer)):
        raise TypeError(f"{name} must be a real (float or int) array, got dtype {traj.dtype}")
    return traj.astype(jnp.float32)


def _segment_tables(config: ChampConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-lag additive terms log g(n) - penalty ln n (and survival version), f32."""
    log_g, log_surv = log_length_prior(config)
    n = np.arange(1, config.max_seg_len + 1, dtype=np.float64)
    pen = config.penalty * np.log(n)
    tab = np.where(np.isfinite(log_g), log_g - pen, _NEG).astype(np.float32)
    tab_s = np.where(np.isfinite(log_surv), log_surv - pen, _NEG).astype(np.float32)
    return tab, tab_s


def _shift_in(first: jax.Array, rest: jax.Array) -> jax.Array:
    """[first, rest[0], ..., rest[L-2]] along axis 0: windows grow by one frame."""
    return jnp.concatenate([first[None], rest[:-1]], axis=0)


def _velocity_step(stats, v, w, inv_n, shrink):
    """Welford update of the L windows ending at the current frame (velocity model).

    stats = (mean_x f32[L], mean_y f32[L], m2 f32[L], cnt f32[L] or None);
    v f32[2]; w f32 weight or None; inv_n[n-1] = 1/n, shrink[n-1] = (n-1)/n.
    Returns the new stats and the RSS f32[L] of each window. Coordinates are
    kept in separate [L] arrays so that vmapped batches vectorise along L.
    """
    mx, my, m2, cnt = stats
    zero = jnp.zeros((), jnp.float32)
    pmx, pmy, pm2 = _shift_in(zero, mx), _shift_in(zero, my), _shift_in(zero, m2)
    dx, dy = v[0] - pmx, v[1] - pmy
    if w is None:
        nmx, nmy = pmx + dx * inv_n, pmy + dy * inv_n
        # Welford: delta . (v - new_mean) = |delta|^2 (n-1)/n.
        nm2 = pm2 + (dx * dx + dy * dy) * shrink
        ncnt = cnt
    else:
        ncnt = _shift_in(zero, cnt) + w
        scale = w / jnp.maximum(ncnt, 1.0)
        nmx, nmy = pmx + dx * scale, pmy + dy * scale
        nm2 = pm2 + (dx * dx + dy * dy) * (w * (1.0 - scale))
    return (nmx, nmy, nm2, ncnt), nm2


def _affine_step(stats, z, w, inv_n, ridge):
    """Welford update of windows for the affine model; z = (x0, x1, v0, v1).

    stats = (mean f32[L,4], C f32[L,9], cnt f32[L]) with C the co-moments
    (xx00, xx01, xx11, xv00, xv01, xv10, xv11, vv00, vv11); xv_ij = sum x_i v_j.
    Regressing v[t] = x[t+1] - x[t] on (x[t], 1) is the affine model with
    D - I as the slope, so the ridge acts on D - I.
    """
    mean, com, cnt = stats
    pmean = _shift_in(jnp.zeros((4,), jnp.float32), mean)
    pcom = _shift_in(jnp.zeros((9,), jnp.float32), com)
    delta = z - pmean
    if w is None:
        nmean = pmean + delta * inv_n[:, None]
        ww = 1.0
        ncnt = cnt
    else:
        pcnt = _shift_in(jnp.zeros((), jnp.float32), cnt)
        ncnt = pcnt + w
        nmean = pmean + delta * (w / jnp.maximum(ncnt, 1.0))[:, None]
        ww = w
    d2 = z - nmean
    ia = jnp.array([0, 0, 1, 0, 0, 1, 1, 2, 3])
    ib = jnp.array([0, 1, 1, 2, 3, 2, 3, 2, 3])
    ncom = pcom + ww * delta[:, ia] * d2[:, ib]
    sxx00, sxx01, sxx11, b00, b01, b10, b11, svv0, svv1 = (ncom[:, k] for k in range(9))
    a00 = sxx00 + ridge
    a11 = sxx11 + ridge
    # det >= ridge^2 in exact arithmetic; rounding of sxx00*sxx11 - sxx01^2 can
    # push it below on collinear windows, so floor it (Cauchy-Schwarz guard).
    det = jnp.maximum(a00 * a11 - sxx01 * sxx01, ridge * ridge)
    # Column j of Sxv against (Sxx + ridge I)^-1 : b^T A^-1 b for each output j.
    q0 = a11 * b00 * b00 - 2.0 * sxx01 * b00 * b10 + a00 * b10 * b10
    q1 = a11 * b01 * b01 - 2.0 * sxx01 * b01 * b11 + a00 * b11 * b11
    rss = jnp.maximum(svv0 + svv1 - (q0 + q1) / det, 0.0)
    return (nmean, ncom, ncnt), rss


def _dp_step(carry, x, *, config, tab, inv_n, shrink, weighted):
    stats, fbuf = carry
    if config.model == "velocity":
        v, w = x if weighted else (x, None)
        stats, rss = _velocity_step(stats, v, w, inv_n, shrink)
    else:
        z, w = x if weighted else (x, None)
        stats, rss = _affine_step(stats, z, w, inv_n, jnp.float32(config.ridge))
    # Candidate "last segment has n frames": F[b-n] + log g(n) - pen ln n + loglik.
    score = fbuf + tab - rss * jnp.float32(0.5 / config.sigma**2)
    best = jnp.max(score)
    lag = jnp.argmax(score)
    fbuf = _shift_in(best, fbuf)
    return (stats, fbuf), (best, lag.astype(jnp.int32) + 1)


def _champ_single(traj: jax.Array, valid: jax.Array | None, config: ChampConfig) -> jax.Array:
    T = traj.shape[0]
    N = T - 1
    L = config.max_seg_len
    tab, tab_s = _segment_tables(config)
    tab, tab_s = jnp.asarray(tab), jnp.asarray(tab_s)
    n = np.arange(1, L + 1, dtype=np.float64)
    inv_n = jnp.asarray(1.0 / n, jnp.float32)
    shrink = jnp.asarray((n - 1.0) / n, jnp.float32)
    vel = traj[1:] - traj[:-1]
    weighted = valid is not None
    if config.model == "velocity":
        xs = vel
    else:
        xs = jnp.concatenate([traj[:-1], vel], axis=-1)
    if weighted:
        w = (valid[1:] & valid[:-1]).astype(jnp.float32)
        # Invalid frames may hold garbage (even NaN): zero them before any product.
        xs = jnp.where(w[:, None] > 0, xs, 0.0)
        xs = (xs, w)
    zl = jnp.zeros((L,), jnp.float32)
    if config.model == "velocity":
        stats0 = (zl, zl, zl, zl if weighted else None)
    else:
        stats0 = (jnp.zeros((L, 4), jnp.float32), jnp.zeros((L, 9), jnp.float32), zl)
    # fbuf[n-1] = F[b-n]: best score of the first b-n transitions; F[0] = 0.
    fbuf0 = jnp.full((L,), _NEG, jnp.float32).at[0].set(0.0)
    carry = (stats0, fbuf0)

    body = partial(_dp_step, config=config, tab=tab, inv_n=inv_n, shrink=shrink, weighted=weighted)
    head = jax.tree.map(lambda a: a[: N - 1], xs)
    last = jax.tree.map(lambda a: a[N - 1], xs)
    carry, (_, lags) = jax.lax.scan(body, carry, head, unroll=4)
    body_last = partial(
        _dp_step, config=config, tab=tab_s, inv_n=inv_n, shrink=shrink, weighted=weighted
    )
    _, (_, lag_last) = body_last(carry, last)
    # lags_all[b] for b = 1..N: length of the last segment of the MAP of [0, b).
    lags_all = jnp.concatenate([jnp.zeros((1,), jnp.int32), lags, lag_last[None]])

    # Backtrack from b = N; every boundary strictly inside (0, N) is a changepoint.
    def back(nxt, b):
        hit = b == nxt
        return jnp.where(hit, b - lags_all[b], nxt), hit

    _, hits = jax.lax.scan(back, N - lags_all[N], jnp.arange(N - 1, 0, -1, dtype=jnp.int32))
    inner = hits[::-1]  # boundaries at b = 1..N-1
    false1 = jnp.zeros((1,), bool)
    return jnp.concatenate([false1, inner, false1])


def _check_config(config) -> None:
    if not isinstance(config, ChampConfig):
        raise TypeError(f"config must be a ChampConfig, got {type(config).__name__}")


@partial(jax.jit, static_argnames=("config",))
def _champ_jit(traj, valid, config):
    return _champ_single(traj, valid, config)


def champ(traj: jax.Array, config: ChampConfig, valid: jax.Array | None = None) -> jax.Array:
    """Exact MAP changepoints of a 2-D trajectory (CHAMP posterior, see module doc).

    Args:
        traj: f32[T, 2] positions in pixels (int arrays are cast), T >= 3.
        config: static ``ChampConfig``.
        valid: optional bool[T], False on frames to ignore (e.g. object not
            visible). A transition t is used only if frames t and t+1 are both
            valid; unused transitions carry no likelihood but still count as
            time in the length prior and the ln n penalty, so a gap neither
            forces nor forbids a changepoint (its position inside a gap is
            decided by the prior alone). Invalid frames may hold any value,
            NaN included.

    Returns:
        bool[T]; ``c[t]`` True where a new segment starts at transition t
        (module doc); ``c[0] = c[T-1] = False``.

    Raises:
        ValueError: bad shapes, T < 3, fewer than ``min_seg_len`` transitions,
            or a length T that no segment lengths in [min_seg_len,
            max_seg_len] can tile.
        TypeError: config not a ChampConfig, non-numeric traj, non-bool valid.

    Jittable (config is static; shapes are checked at trace time) and vmappable;
    see ``champ_batch``.
    """
    _check_config(config)
    traj = _check_traj(traj)
    T = traj.shape[0]
    N, m, L = T - 1, config.min_seg_len, config.max_seg_len
    if N < m:
        raise ValueError(f"traj has {N} transitions, fewer than config.min_seg_len={m}")
    # Some k segments of lengths in [m, L] must tile the N transitions.
    if not any(k * m <= N <= k * L for k in range(1, N // m + 1)):
        raise ValueError(
            f"{N} transitions cannot be cut into segments of {m}..{L} frames "
            f"(config.min_seg_len, config.max_seg_len)"
        )
    if valid is not None:
        valid = jnp.asarray(valid)
        if valid.shape != (T,):
            raise ValueError(f"valid must have shape [T]=({T},), got {valid.shape}")
        if valid.dtype != jnp.bool_:
            raise TypeError(f"valid must be a bool array, got dtype {valid.dtype}")
    return _champ_jit(traj, valid, config)


def champ_batch(
    trajs: jax.Array, config: ChampConfig, valid: jax.Array | None = None
) -> jax.Array:
    """``champ`` vmapped over a leading batch axis.

    Args:
        trajs: f32[B, T, 2] in pixels. valid: optional bool[B, T].

    Returns:
        bool[B, T] changepoints.
    """
    trajs = jnp.asarray(trajs)
    if trajs.ndim != 3:
        raise ValueError(f"trajs must have shape [B, T, 2], got {trajs.shape}")
    if valid is None:
        return jax.vmap(lambda x: champ(x, config))(trajs)
    valid = jnp.asarray(valid)
    if valid.shape != trajs.shape[:2]:
        raise ValueError(f"valid must have shape [B, T]={trajs.shape[:2]}, got {valid.shape}")
    return jax.vmap(lambda x, m: champ(x, config, m))(trajs, valid)


def direction_changes(traj: jax.Array, threshold: float = 0.5) -> jax.Array:
    """The simple detector the original used inside its discovery loss.

    ``c[t] = ||(x[t+1] - x[t]) - (x[t] - x[t-1])|| > threshold`` for
    1 <= t <= T-2 (a change of velocity between transitions t-1 and t, so the
    same index convention as ``champ``); ``c[0] = c[T-1] = False``.

    Args:
        traj: f32[T, 2] positions in pixels, T >= 3.
        threshold: pixels per frame (>= 0), a Python float (static).

    Returns:
        bool[T].
    """
    traj = _check_traj(traj)
    if not isinstance(threshold, (int, float)) or not math.isfinite(threshold) or threshold < 0:
        raise ValueError(f"threshold must be a finite number >= 0 (px/frame), got {threshold!r}")
    vel = traj[1:] - traj[:-1]
    acc = vel[1:] - vel[:-1]  # acc[t-1] = v[t] - v[t-1], t = 1..T-2
    hit = jnp.sqrt(jnp.sum(acc * acc, axis=-1)) > threshold
    false1 = jnp.zeros((1,), bool)
    return jnp.concatenate([false1, hit, false1])
