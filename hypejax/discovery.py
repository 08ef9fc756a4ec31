"""Object discovery from pixels: the vision loss (Eqs. 1-3) searched by CMA-ES (Sec. III.A).

A candidate extractor phi_tar (a tiny CNN, :mod:`hypejax.extractors`) maps every
frame to a (row, col). Its trajectory is scored against a *source* o_i:

    L = -F1(c, e) + lambda * mean_t ||phi(t+1) - phi(t)||          # Eq. (1)
        + w_jump * mean_t relu(||phi(t+1) - phi(t)|| - jump_max) / 84
        + w_static * relu(1 - moving_fraction / min_moving)

* ``c``: changepoints of the candidate trajectory (``direction_changes``, the
  detector the original used inside its loss, or the exact CHAMP DP).
* ``e``: eligible times. An abstract source (primitive actions, int[T]) gives
  ``action_eligible`` (the action changed); an object source (its learned
  trajectory f32[T, 2]) gives proximity, Eq. (2), ``||phi_tar - phi_i|| <=
  eps_prox``.
* F1 is the usual one (``interactions.f1_score``), twice the paper's printed
  Eq. (3); thresholds quoted against the paper double.
* Eq. (1) sums the step lengths; we average them so that lambda does not
  depend on how many frames a generation looks at.
* The jump hinge (0.3 of the frame, ~25 px) and the stationary-output penalty
  are the original's extras; each has a weight in :class:`DiscoveryConfig`
  (0 switches it off).

Search (why it is fast enough on two CPU cores):

* The default candidate network is the original's two-conv CNN with three
  structural choices (``ExtractorConfig``, see :mod:`hypejax.extractors`): a
  1x1 first conv (three ReLU intensity features), a *separable* head (a signed
  mix of the features -- an evidence map that can prefer one intensity over a
  brighter one -- pooled by a non-negative, mirror-symmetric 3x3 kernel), on
  2x2 max-pooled frames, read out by the argmax refined by a local centroid.
  That is 14 search dimensions instead of 106, ~1/10 of the multiply-adds, and
  the heatmap peaks at an object's *centre*: with a free or signed spatial
  kernel CMA-ES happily found extractors that track the paddle 5 px off (the
  loss is blind to a constant offset), and 5x5 kernels were pulled off the
  ball by a nearby wall. ``ExtractorConfig()`` is the original network.
* A generation does not look at all frames: it scores every candidate on the
  same ``num_windows`` random contiguous windows of ``window`` frames (no
  window spans an episode reset). For an object source the windows are drawn
  in proportion to pixel *activity near the source* (frame differences within
  ``activity_radius`` of the source's learned position, after masking), which
  is where its interactions can happen; this uses only pixels and learned
  trajectories, never ground truth.
* The whole population is scored in one compiled call (``lax.map`` over
  candidates, frames in chunks), NaN fitness is replaced by a large finite
  value, and the search stops early when the best loss has not improved for
  ``patience`` generations or the best F1 reached ``target_f1``; restarts from
  a fresh random mean are optional. A run whose candidates all tie from its
  first generations on (a plateau: every readout rests, so each scores F1 0
  and the full stationary penalty) is dropped early for a fresh mean.
* The final extractor is chosen among the best-ever candidate and the final
  CMA-ES mean by the loss on *all* frames; the reported F1 is on all frames.

Stop test, Eq. (4): ``found = f1 > eps_f1``; with F1 <= eps_f1 the source has no
(further) object.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax
from jax.flatten_util import ravel_pytree

from hypejax import changepoints as cp
from hypejax import extractors as ex
from hypejax import interactions as ia
from hypejax import perception as pe
from hypejax import progress

__all__ = [
    "DiscoveryConfig",
    "DiscoveryResult",
    "PADDLE_SEARCH",
    "discover_masked",
    "learned_template",
    "foreground_fraction",
    "moving_steps",
    "BALL_SEARCH",
    "REWARD_PARTNER_SEARCH",
    "CHANGES",
    "vision_loss",
    "source_eligibility",
    "discover",
    "check_frame_values",
    "evaluate",
    "BAD_FITNESS",
]

# Fitness given to a candidate whose loss is not finite (a diverging network):
# worse than any real loss (which lies in about [-1, 2]) but finite, so the
# CMA-ES update stays finite.
BAD_FITNESS = 1e3

CHANGEPOINT_METHODS = ("direction", "champ")
CHANGES = ("motion", "given")
ALGORITHMS = ("cma_es", "sep_cma_es")


@dataclasses.dataclass(frozen=True)
class DiscoveryConfig:
    """Static configuration of one object discovery (hashable).

    Loss (Eq. 1 and the original's extras):
        changepoints: ``"direction"`` (velocity change > ``direction_threshold``
            px/frame, the original's in-loss detector) or ``"champ"`` (exact
            CHAMP DP with ``champ``).
        eps_prox: Eq. (2) distance threshold in pixels, object sources only.
        f1_tolerance: steps of slack when matching c and e (0 = exact).
        lam: lambda of Eq. (1), per pixel of mean step length.
        jump_max: steps longer than this (pixels) pay the hinge.
        jump_weight: weight of the jump hinge (0 = off).
        static_weight: weight of the stationary-output penalty (0 = off).
        min_moving: fraction of steps that must move (> 0.5 px) before the
            stationary penalty vanishes.
        eps_f1: Eq. (4): an object is found when F1 > eps_f1.
        changes: ``"motion"``: c are the candidate's own changepoints (Eq. 1);
            ``"given"``: c are the caller's (``discover(changes=...)``), e.g.
            the extrinsic reward's changepoints, and e the proximity of the
            (object) source to the candidate: the search finds the object
            whose nearness to the source coincides with those changes, as
            Sec. IV.A's reward proposal tests for state slices -- the way to
            an object that never moves (the pusher's target), which motion
            cannot reveal. F1 then counts every valid frame.
        min_foreground: a found extractor must read out on an object (a
            pixel off the background inside the mask box about its readout,
            :func:`foreground_fraction`)
            in at least this fraction of the valid frames, else it is not
            taken (0 = no test). An object that rests may be part of the
            background: searches with given changes use 0.
        min_moves: a found extractor's readout, as the loop reads it (after
            ``match_radius``), must move (> 0.5 px since the frame before) on
            at least this many of D's valid steps (:func:`moving_steps`),
            else it is not taken (0 = no test; applied where
            ``min_foreground`` is). Eq. (4)'s F1 over a readout that rests
            and moves a handful of times rests on those few events: a readout
            on the pusher's resting target, moved on 29 steps of a 61k-frame
            D, scored F1 0.79 from the block; the block itself moved on 331
            steps of the 31k it was found in, 944 of 102k (RESULTS.md).
            Searches with given changes use 0.
        foreground_input: the CNN sees the frame minus the background (the
            scene behind the learned objects), signed, instead of the frame
            (:func:`hypejax.extractors.preprocess`): walls and bricks give
            no evidence, so a dim object need not outshine them.
        unsteady: pixels that differ from the background in at least this
            fraction of the frames, the learned objects painted over, are
            painted over too, in the search and at run time
            (:func:`hypejax.extractors.unsteady_pixels`): a moving object
            covers any one pixel in few frames, a score display does not
            (0 = off).
        refine: the found object's readout is moved to the centroid of the
            frame's foreground within this many px
            (:func:`hypejax.extractors.refine_on_foreground`; 0 = off). Not
            used inside the search: the loss sees the CNN's own readout.
        match_radius: > 0: the found object's appearance (the median of the
            frame's foreground about its readout,
            :func:`hypejax.extractors.object_template`) is kept, its readout
            moved at run time to where that appearance fits best within this
            many px (:func:`hypejax.extractors.match_template`), and later
            searches and extractors paint over its sprite instead of the
            ``mask_size`` box (0 = off). A CNN's readout is pulled off its
            object by another that touches it, and a box wider than the
            object paints over part of the other; the sprite at the matched
            place paints over the object only. Not used inside the search.
        change_weight: with given changes, the score is F_beta = (1 + b^2) P R
            / (b^2 R + P), b = change_weight, P the fraction of changes at
            which the source is near the candidate and R the fraction of near
            times that are changes (b = 1: F1). b > 1 weighs P: the partner is
            near the source at almost every change, but may be near it at
            other times too (a block left beside the pusher's target), while a
            spurious candidate is near it at few times and few changes.

    Search:
        extractor: the candidate network's static config.
        algorithm: ``"cma_es"`` (full covariance) or ``"sep_cma_es"``
            (diagonal, for larger networks).
        population, generations, std_init: CMA-ES size, generation limit and
            initial step size (in weight units).
        restarts: extra runs from fresh random means while the best F1 on
            all frames is still <= eps_f1 (or below target_f1 or
            restart_below); 0 = none.
        patience: stop a run after this many generations without improving
            the best loss by ``min_improvement``.
        flat_patience, flat_restarts: a run whose population has tied (every
            loss within ``min_improvement`` of the others) in each of its
            first ``flat_patience`` generations ends there and a fresh random
            mean is drawn; up to ``flat_restarts`` such runs do not count
            towards ``restarts`` (0 = off). Tied losses give CMA-ES no
            ranking, so its mean only drifts: a mean whose candidates all
            read out on resting things (or none of which moves with the
            source) stays on that plateau for all of ``patience``.
        target_f1: stop a run as soon as a candidate's window F1 reaches it
            (None = never).
        restart_below: restart while the best F1 on all frames is below it,
            without cutting a run short (None = restart only while nothing is
            found). An object found at a low F1 can be found imprecisely: the
            loss cannot see a readout that lags or jitters by a pixel or two,
            but its changepoints then miss the source's.
        window, num_windows: each generation scores candidates on
            ``num_windows`` contiguous windows of ``window`` frames.
        activity_radius: object sources: windows are drawn in proportion to
            frame-difference activity within this many pixels of the source
            (None = uniform).
        chunk: most frames per CNN call (memory bound); a generation's
            ``window * num_windows`` frames ideally fit in one.
    """

    extractor: ex.ExtractorConfig = ex.ExtractorConfig(k1=1, k2=3, pool=2, symmetric=True, head="separable", readout="centroid")
    changepoints: str = "direction"
    direction_threshold: float = 0.5
    champ: cp.ChampConfig = cp.PADDLE
    eps_prox: float = 8.0
    f1_tolerance: int = 0
    lam: float = 0.01
    jump_max: float = 0.3 * 84
    jump_weight: float = 1.0
    static_weight: float = 1.0
    min_moving: float = 0.05
    eps_f1: float = 0.3
    changes: str = "motion"
    change_weight: float = 1.0
    min_foreground: float = 0.5
    min_moves: int = 100
    foreground_input: bool = False
    unsteady: float = 0.0
    refine: int = 0
    match_radius: int = 0
    algorithm: str = "cma_es"
    population: int = 24
    generations: int = 40
    std_init: float = 0.5
    restarts: int = 2
    patience: int = 15
    flat_patience: int = 3
    flat_restarts: int = 8
    min_improvement: float = 1e-3
    target_f1: float | None = None
    restart_below: float | None = None
    window: int = 48
    num_windows: int = 8
    activity_radius: float | None = 12.0
    chunk: int = 1024

    def __post_init__(self) -> None:
        if not isinstance(self.extractor, ex.ExtractorConfig):
            raise TypeError(f"DiscoveryConfig.extractor must be an ExtractorConfig, got {type(self.extractor).__name__}")
        if not isinstance(self.champ, cp.ChampConfig):
            raise TypeError(f"DiscoveryConfig.champ must be a ChampConfig, got {type(self.champ).__name__}")
        if self.changepoints not in CHANGEPOINT_METHODS:
            raise ValueError(f"DiscoveryConfig.changepoints must be one of {CHANGEPOINT_METHODS}, got {self.changepoints!r}")
        if self.changes not in CHANGES:
            raise ValueError(f"DiscoveryConfig.changes must be one of {CHANGES}, got {self.changes!r}")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"DiscoveryConfig.algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")
        for name, lo in (("population", 2), ("generations", 1), ("window", 3), ("num_windows", 1), ("chunk", 1),
                         ("patience", 1), ("restarts", 0), ("flat_patience", 0), ("flat_restarts", 0)):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                raise ValueError(f"DiscoveryConfig.{name} must be an int >= {lo}, got {v!r}")
        for name, unit in (("refine", " (px)"), ("match_radius", " (px)"), ("min_moves", " (steps)")):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"DiscoveryConfig.{name} must be an int >= 0{unit}, got {v!r}")
        if not isinstance(self.f1_tolerance, int) or self.f1_tolerance < 0:
            raise ValueError(f"DiscoveryConfig.f1_tolerance must be an int >= 0, got {self.f1_tolerance!r}")
        if not (isinstance(self.change_weight, (int, float)) and np.isfinite(self.change_weight)
                and self.change_weight > 0):
            raise ValueError(f"DiscoveryConfig.change_weight must be a finite number > 0, got {self.change_weight!r}")
        for name in ("eps_prox", "lam", "jump_max", "jump_weight", "static_weight", "direction_threshold", "min_improvement"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"DiscoveryConfig.{name} must be a finite number >= 0, got {v!r}")
        if not (0 < self.min_moving <= 1):
            raise ValueError(f"DiscoveryConfig.min_moving must be in (0, 1], got {self.min_moving}")
        if not isinstance(self.foreground_input, bool):
            raise ValueError(f"DiscoveryConfig.foreground_input must be a bool, got {self.foreground_input!r}")
        if not (isinstance(self.unsteady, (int, float)) and not isinstance(self.unsteady, bool)
                and 0 <= self.unsteady <= 1):
            raise ValueError(f"DiscoveryConfig.unsteady must be a fraction in [0, 1] (0 = off), got {self.unsteady!r}")
        if not (0 <= self.min_foreground <= 1):
            raise ValueError(f"DiscoveryConfig.min_foreground must be in [0, 1], got {self.min_foreground}")
        if not (0 <= self.eps_f1 < 1):
            raise ValueError(f"DiscoveryConfig.eps_f1 must be in [0, 1), got {self.eps_f1}")
        if not (self.std_init > 0):
            raise ValueError(f"DiscoveryConfig.std_init must be > 0, got {self.std_init}")
        for name in ("target_f1", "restart_below"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not 0 < v <= 1:
                raise ValueError(f"DiscoveryConfig.{name} must be in (0, 1] or None, got {v!r}")
            object.__setattr__(self, name, float(v))  # numpy scalars too; one hash and JSON form
        if self.activity_radius is not None and not (self.activity_radius > 0):
            raise ValueError(f"DiscoveryConfig.activity_radius must be > 0 or None, got {self.activity_radius}")


# Presets. Breakout's paddle from the primitive actions, and its ball from the
# learned paddle (ball bounces are rare: a slack of 2 steps, a proximity wider
# than the paddle's half-width + ball size, and a lower eps_F1: the true ball
# scores F1 ~0.3-0.5 against the paddle, the masked scene ~0.2 against the
# actions).
#
# Measured on this project's 2-core CPU, shared with other jobs (load 2.5-8):
# the paddle from 2000 random frames in 11-26 s wall, compile included (7-9 s
# warm), 31-57 generations x 384 frames, F1 ~0.71, 100% of frames within 2 px;
# the ball from the learned paddle on 4000 random frames in 14-53 s,
# 16-60 generations x 768 frames, >= 99% of visible frames within 2 px.
PADDLE_SEARCH = DiscoveryConfig()
BALL_SEARCH = DiscoveryConfig(
    # The ball never rests: a candidate that sits still most of the time and
    # jumps next to the paddle now and then can reach a high F1 on few events
    # (F1 on small counts); the stationary penalty removes it.
    min_moving=0.5,
    eps_prox=10.0,
    f1_tolerance=2,
    eps_f1=0.15,
    generations=60,
    window=64,
    num_windows=12,
)
# The partner of the reward's changes (Sec. IV.A from pixels), found from the
# newest object's proximity to it at those changes. It may never move within
# an episode: no stationary penalty and no jump hinge (it moves at resets,
# which no step spans); Eq. (1)'s smoothness term favours a resting readout.
# Proximity is scored as the reward proposal's (12 px; the loop sets it from
# RewardProposalConfig.eps_prox).
REWARD_PARTNER_SEARCH = DiscoveryConfig(
    changes="given",
    eps_prox=12.0,
    static_weight=0.0,
    jump_weight=0.0,
    # The block is near the target at ~95% of the reward's changes and at
    # 10-25x as many other frames (beside it without contact); under F1 a
    # candidate near it at a quarter of the changes and few other frames
    # beat the target. The reward proposal's precision test (>= 0.5) then
    # decides on the pair.
    change_weight=3.0,
    min_foreground=0.0,
    min_moves=0,
    eps_f1=0.05,
    generations=40,
    window=64,
    num_windows=12,
    activity_radius=None,
)


@struct.dataclass
class DiscoveryResult:
    """Outcome of :func:`discover`.

    Attributes:
        params: the chosen extractor's parameters (flax variables dict).
        flat: f32[D] the same, flattened.
        f1: f32 F1 of the chosen extractor on all frames.
        loss: f32 its loss (Eq. 1 + extras) on all frames.
        found: bool, Eq. (4): ``f1 > eps_f1``.
        trajectory: f32[T, 2] (row, col) px, the extractor on all frames.
        best_loss, best_f1, mean_loss: f32[G] per generation (all restarts
            concatenated): the generation's best loss, the F1 of that
            candidate, the population's mean loss (on that generation's
            windows; non-finite losses count as BAD_FITNESS).
        frames_per_generation: int, frames each candidate saw per generation.
        wall_time: float seconds, compile included.
        extractor: the extractor's static config.
        region: bool[H, W] pixels painted over in every frame
            (``DiscoveryConfig.unsteady``), or None.
    """

    params: Any
    flat: jax.Array
    f1: jax.Array
    loss: jax.Array
    found: jax.Array
    trajectory: jax.Array
    best_loss: jax.Array
    best_f1: jax.Array
    mean_loss: jax.Array
    frames_per_generation: int = struct.field(pytree_node=False, default=0)
    wall_time: float = struct.field(pytree_node=False, default=0.0)
    extractor: ex.ExtractorConfig = struct.field(pytree_node=False, default=ex.ExtractorConfig())
    region: Any = None


# -------------------------------------------------------------------- loss
def _changepoints(traj: jax.Array, config: DiscoveryConfig, valid: jax.Array | None = None) -> jax.Array:
    if config.changepoints == "direction":
        c = cp.direction_changes(traj, config.direction_threshold)
        return c if valid is None else c & _detectable(valid)
    return cp.champ(traj, config.champ, valid)


def _detectable(valid: jax.Array) -> jax.Array:
    """bool[L]: times t where a change of motion can be seen (frames t-1, t, t+1
    valid and 0 < t < L-1)."""
    vp = jnp.concatenate([jnp.zeros((1,), bool), valid[:-1]])
    vn = jnp.concatenate([valid[1:], jnp.zeros((1,), bool)])
    return valid & vp & vn


def vision_loss(
    traj: jax.Array,
    e: jax.Array,
    config: DiscoveryConfig = DiscoveryConfig(),
    valid: jax.Array | None = None,
    changes: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """The discovery loss of one trajectory or a batch of windows.

    Args:
        traj: f32[..., L, 2] candidate positions (row, col) px; leading axes
            are independent windows (changepoints are found per window).
        e: bool[..., L] eligible times.
        config: static config (loss weights, changepoint method).
        valid: optional bool[..., L]; False marks frames to ignore (e.g. the
            first frame after a reset): no step and no changepoint uses them.
        changes: bool[..., L], the changepoints c when ``config.changes`` is
            ``"given"`` (required then, refused otherwise).

    Returns:
        ``(loss, f1)``, f32 scalars. F1 is pooled over all windows (one F1 of
        the concatenated c and e) and counts only times where a changepoint is
        detectable (0 < t < L-1, frames t-1..t+1 valid), so an eligible time
        at a window edge is not an unavoidable miss (with given changes:
        every valid time, and F_beta of ``change_weight`` in place of F1).
        NaN positions give a NaN loss.
    """
    traj = jnp.asarray(traj, jnp.float32)
    e = jnp.asarray(e)
    if traj.ndim < 2 or traj.shape[-1] != 2:
        raise ValueError(f"traj must have shape [..., L, 2], got {traj.shape}")
    L = traj.shape[-2]
    if L < 3:
        raise ValueError(f"a trajectory needs at least 3 frames (2 transitions) for changepoints, got {L}")
    if e.shape != traj.shape[:-1]:
        raise ValueError(f"e must have shape {traj.shape[:-1]}, got {e.shape}")
    t2 = traj.reshape((-1, L, 2))
    e2 = e.reshape((-1, L))
    v2 = jnp.ones(e2.shape, bool) if valid is None else jnp.broadcast_to(jnp.asarray(valid, bool), e.shape).reshape((-1, L))
    if config.changes == "given":
        if changes is None or jnp.shape(changes) != e.shape:
            raise ValueError(f"changes='given' needs changes of shape {e.shape}, got "
                             f"{None if changes is None else jnp.shape(changes)}")
        # Given changes need no neighbouring frames to be seen (a reward
        # change is often an episode's last transition).
        c2, det = jnp.asarray(changes, bool).reshape((-1, L)) & v2, v2
    else:
        if changes is not None:
            raise ValueError("changes are given, but DiscoveryConfig.changes is 'motion'")
        c2 = jax.vmap(lambda x, v: _changepoints(x, config, v))(t2, v2)
        det = jax.vmap(_detectable)(v2)
    if config.changes == "given" and config.change_weight != 1.0:
        pr = ia.f1_precision_recall(c2.reshape(-1), e2.reshape(-1), config.f1_tolerance, det.reshape(-1))
        b2 = jnp.float32(config.change_weight) ** 2
        den = b2 * pr.recall + pr.precision
        f1 = jnp.where(den > 0, (1 + b2) * pr.precision * pr.recall / jnp.maximum(den, 1e-12), 0.0)
    else:
        f1 = ia.f1_score(c2.reshape(-1), e2.reshape(-1), config.f1_tolerance, det.reshape(-1))
    step = jnp.sqrt(jnp.sum((t2[:, 1:] - t2[:, :-1]) ** 2, axis=-1) + 1e-12)  # [B, L-1]
    sm = (v2[:, 1:] & v2[:, :-1]).astype(jnp.float32)
    n = jnp.maximum(sm.sum(), 1.0)
    mean_step = jnp.sum(step * sm) / n  # Eq. (1), averaged over steps
    loss = -f1 + config.lam * mean_step
    if config.jump_weight > 0:
        hinge = jnp.maximum(step - config.jump_max, 0.0) / 84.0
        loss = loss + config.jump_weight * jnp.sum(hinge * sm) / n
    if config.static_weight > 0:
        moving = jnp.sum((step > 0.5) * sm) / n
        loss = loss + config.static_weight * jnp.maximum(1.0 - moving / config.min_moving, 0.0)
    return loss, f1


def source_eligibility(source: jax.Array, traj: jax.Array | None, config: DiscoveryConfig) -> jax.Array:
    """Eligible times of a source: abstract (int[T] actions) or an object (f32[T, 2]).

    ``traj`` (the candidate's f32[T, 2]) is needed for an object source only.
    """
    if _is_abstract(source):
        return ia.action_eligible(source)
    if traj is None:
        raise ValueError("an object source needs the candidate trajectory for proximity (Eq. 2)")
    return ia.proximity_eligible(source, traj, config.eps_prox)


def _is_abstract(source: jax.Array) -> bool:
    return source.ndim == 1


def _check_source(source: Any, T: int) -> jax.Array:
    source = jnp.asarray(source)
    if source.ndim == 1:
        if not (jnp.issubdtype(source.dtype, jnp.integer) or source.dtype == jnp.bool_):
            raise TypeError(f"an abstract source (primitive actions) must be an int array [T], got dtype {source.dtype}")
    elif source.ndim == 2 and source.shape[1] == 2:
        if not jnp.issubdtype(source.dtype, jnp.floating):
            source = source.astype(jnp.float32)
        if not bool(jnp.all(jnp.isfinite(source))):
            raise ValueError("the source object's trajectory has non-finite positions")
    else:
        raise ValueError(
            f"source must be int[T] (primitive actions) or f32[T, 2] (a learned object's trajectory), got shape {source.shape}"
        )
    if source.shape[0] != T:
        raise ValueError(f"source has {source.shape[0]} steps but there are {T} frames")
    return source


# ------------------------------------------------------------------ search
def window_starts_pool(done: np.ndarray, T: int, L: int) -> np.ndarray:
    """Start indices s with frames s..s+L-1 inside one episode."""
    if T < L:
        return np.zeros((0,), np.int64)
    # A reset after action t (done[t]) separates frame t from t+1; a window may
    # not contain such a transition, i.e. done[s .. s+L-2] must all be False.
    cut = np.concatenate([[0], np.cumsum(done[:-1].astype(np.int64))])  # cuts before frame i
    starts = np.arange(T - L + 1)
    ok = cut[starts + L - 1] - cut[starts] == 0
    return starts[ok]


def _activity(x: jax.Array, source: jax.Array, radius: float, pool: int) -> jax.Array:
    """f32[T]: summed |x[t+1] - x[t]| within ``radius`` px of the source at frame t."""
    T, h, w = x.shape
    d = jnp.abs(x[1:] - x[:-1])
    d = jnp.concatenate([d, jnp.zeros((1, h, w), d.dtype)])
    rows = jnp.arange(h, dtype=jnp.float32) * pool + (pool - 1) / 2
    cols = jnp.arange(w, dtype=jnp.float32) * pool + (pool - 1) / 2

    def one(dt, s):
        near = ((rows[:, None] - s[0]) ** 2 + (cols[None, :] - s[1]) ** 2) <= radius**2
        return jnp.sum(dt * near)

    return lax.map(lambda a: one(*a), (d, source))


def _make_population_eval(config: DiscoveryConfig, unflatten, abstract: bool):
    """(pop f32[P, D], x, e_all, src, starts int[W]) -> (loss f32[P], f1 f32[P], traj f32[P, W, L, 2])."""
    ecfg = config.extractor
    L, W = config.window, config.num_windows

    def candidate(flat, xw, ew, sw):
        params = unflatten(flat)
        traj = ex.apply_preprocessed(params, xw, ecfg, config.chunk).reshape(W, L, 2)
        e = ew if abstract else jax.vmap(lambda s, t: ia.proximity_eligible(s, t, config.eps_prox))(sw, traj)
        # With given changes (object sources only) e_all carries them.
        loss, f1 = vision_loss(traj, e, config, changes=ew if config.changes == "given" else None)
        bad = ~jnp.isfinite(loss)
        return jnp.where(bad, BAD_FITNESS, loss), jnp.where(bad, 0.0, f1), traj

    def population_eval(pop, x, e_all, src, starts):
        idx = (starts[:, None] + jnp.arange(L)[None, :]).reshape(-1)
        xw = x[idx]  # [W*L, h, w], shared by all candidates
        ew = e_all[idx].reshape(W, L)
        sw = src[idx].reshape(W, L, -1)
        # lax.map, not vmap, over candidates: on CPU vmapping the weights was
        # measured slower (and crashes XLA's CPU runtime on long data).
        return lax.map(lambda f: candidate(f, xw, ew, sw), pop)

    return population_eval


def program_key(config: DiscoveryConfig) -> DiscoveryConfig:
    """The config with the fields that only steer the Python search loop reset,
    so that configs differing only in them share one compiled program."""
    return dataclasses.replace(
        config, generations=1, restarts=0, patience=1, flat_patience=0, flat_restarts=0, min_improvement=0.0,
        target_f1=None, restart_below=None, eps_f1=0.0, activity_radius=None,
    )


@functools.lru_cache(maxsize=16)
def search_program(config: DiscoveryConfig, abstract: bool):
    """(es, es_params, step) for a config, cached so that repeated discoveries
    with the same config and data shapes reuse one compiled program.

    ``step(state, key, starts, pop_in, evaluate_only, x, e_all, src)``: ask,
    score on the windows ``starts``, tell -- or, with ``evaluate_only``, score
    ``pop_in`` and leave the state alone (the final evaluation on all frames
    reuses the compiled CNN). Returns (state, loss f32[P], f1 f32[P], traj
    f32[P, W, L, 2]).
    """
    from evosax.algorithms import CMA_ES, Sep_CMA_ES

    ecfg = config.extractor
    flat_example, unflatten = ravel_pytree(ex.init_extractor(jax.random.PRNGKey(0), ecfg))
    Algo = CMA_ES if config.algorithm == "cma_es" else Sep_CMA_ES
    es = Algo(population_size=config.population, solution=flat_example)
    # evosax computes its defaults with eager ops (seconds of tiny compiles): jit it.
    es_params = jax.jit(lambda: es.default_params.replace(std_init=jnp.asarray(config.std_init, jnp.float32)))()
    pop_eval = _make_population_eval(config, unflatten, abstract)

    @jax.jit
    def step(state, key, starts, pop_in, evaluate_only, x, e_all, src):
        k_ask, k_tell = jax.random.split(key)
        pop_asked, state_a = es.ask(k_ask, state, es_params)
        pop = jnp.where(evaluate_only, pop_in, pop_asked)
        fit, f1, traj = pop_eval(pop, x, e_all, src, starts)
        fit = _bad_fitness(fit)
        state_t, _ = es.tell(k_tell, pop, fit, state_a, es_params)
        state = jax.tree.map(lambda a, b: jnp.where(evaluate_only, a, b), state, state_t)
        return state, fit, f1, traj

    return es, es_params, step


@functools.lru_cache(maxsize=16)
def _make_full_loss(config: DiscoveryConfig, abstract: bool):
    @jax.jit
    def full_loss(traj, e_all, src, valid):
        e = e_all if abstract else ia.proximity_eligible(src, traj, config.eps_prox)
        loss, f1 = vision_loss(traj, e, config, valid, changes=e_all if config.changes == "given" else None)
        return _bad_fitness(loss), f1

    return full_loss


@partial(jax.jit, static_argnums=(2, 3))
def prepare_search(frames, source, ecfg, abstract):
    """Preprocessed frames (None when ``frames`` is None: the caller has
    them), eligible times of an abstract source, source trajectory."""
    T = source.shape[0]
    x = ex.preprocess(frames, ecfg) if frames is not None else None
    if abstract:
        return x, ia.action_eligible(source), jnp.zeros((T, 2), jnp.float32)
    return x, jnp.zeros((T,), bool), source.astype(jnp.float32)


def _valid_mask(done: np.ndarray) -> np.ndarray:
    """bool[T]: False on the first frame of each episode after a reset, so no
    step or velocity change spans a reset (frames t and t+1 with done[t])."""
    v = np.ones(done.shape, bool)
    v[1:] &= ~done[:-1]
    return v


def _bad_fitness(f: jax.Array) -> jax.Array:
    return jnp.where(jnp.isfinite(f), f, BAD_FITNESS)


def check_frame_values(frames: Any, input_scale: float | None = None) -> None:
    """Refuse frames the extractor would read wrongly, with what to do:
    non-finite values; integer pixels outside 0..255 (they are scaled by
    1/255); float frames outside [0, 1] (taken as already scaled), unless
    ``input_scale`` (:class:`ExtractorConfig`) says how to scale them."""
    f = np.asarray(frames)
    if np.issubdtype(f.dtype, np.floating):
        bad = ~np.isfinite(f)
        if bad.any():
            t = int(np.argwhere(bad.reshape(len(f), -1).any(axis=1))[0, 0])
            raise ValueError(f"frames hold {int(bad.sum())} non-finite values (NaN or inf), the first in frame {t}")
    # uint8 pixels are always in range: no pass over the frames for them.
    if input_scale is not None or f.dtype == np.uint8:
        return
    lo, hi = float(f.min()), float(f.max())
    if np.issubdtype(f.dtype, np.integer) and (lo < 0 or hi > 255):
        raise ValueError(f"integer frames must be pixels in 0..255 (they are scaled by 1/255), got values in "
                         f"[{lo:g}, {hi:g}]; rescale them or set ExtractorConfig.input_scale")
    if np.issubdtype(f.dtype, np.floating) and (lo < 0 or hi > 1 + 1e-6):
        hint = " (they look like 0..255 pixels: pass them as uint8 or divide by 255)" if hi > 1.5 else ""
        raise ValueError(f"float frames must lie in [0, 1], got values in [{lo:g}, {hi:g}]{hint}; "
                         "or set ExtractorConfig.input_scale")


def discover(
    frames: jax.Array,
    source: jax.Array,
    config: DiscoveryConfig = DiscoveryConfig(),
    key: jax.Array | None = None,
    *,
    done: jax.Array | None = None,
    mask_positions: jax.Array | None = None,
    mask_size: tuple[int, int] | int = (6, 11),
    mask_stencils: Any = None,
    background: jax.Array | float | str = "median",
    init_params: Any = None,
    changes: jax.Array | None = None,
    verbose: bool = True,
) -> DiscoveryResult:
    """Learn an extractor phi_tar for the object the source interacts with.

    Args:
        frames: [T, H, W] uint8 or float frames (``Dataset.frames``).
        source: int[T] primitive actions (abstract source: eligible when the
            action changed) or f32[T, 2] a learned source object's trajectory
            (eligible by proximity, Eq. 2).
        config: static :class:`DiscoveryConfig`.
        key: PRNG key (required).
        done: optional bool[T] episode ends (``Dataset.done``): no window and
            no step spans a reset.
        mask_positions: optional f32[T, M, 2] positions of M already-learned
            objects, masked out of every frame first (Sec. III.A) so they are
            not found again. Include the source object itself.
        mask_size: (height, width) px of the masked box.
        mask_stencils: optional bool[M, h, w] sprites of the M masked
            objects, painted instead of the box
            (:func:`hypejax.extractors.mask_objects`).
        background: fill of the masked box: ``"median"`` (the per-pixel
            temporal median of the frames), a scalar or an [H, W] image.
        init_params: optional extractor params for the first run's mean
            (default: a random init).
        changes: bool[T], the changepoints of ``config.changes="given"``
            (e.g. ``proposal.reward_changepoints``); windows are then drawn
            in proportion to the changes they hold.
        verbose: print one progress line per generation.

    Returns:
        A :class:`DiscoveryResult`; ``found`` is the stop test of Eq. (4).

    Raises:
        ValueError / TypeError: empty data, shapes that do not match, fewer
        frames (within one episode) than a window, a bad source.
    """
    t_start = time.perf_counter()
    if not isinstance(config, DiscoveryConfig):
        raise TypeError(f"config must be a DiscoveryConfig, got {type(config).__name__}")
    if key is None:
        raise ValueError("discover needs an explicit PRNG key")
    # A long recording stays where it is (numpy or JAX): only masked and
    # pooled chunks of it are copied.
    frames = ex.frames_view(frames)
    check_frame_values(frames, config.extractor.input_scale)
    T = frames.shape[0]
    source = _check_source(source, T)
    abstract = _is_abstract(source)
    done_np = np.zeros((T,), bool) if done is None else np.asarray(done, bool)
    if done_np.shape != (T,):
        raise ValueError(f"done must have shape [T]=({T},), got {done_np.shape}")
    L = config.window
    starts_pool = window_starts_pool(done_np, T, L)
    if starts_pool.size == 0:
        raise ValueError(
            f"no window of {L} frames fits in one episode of the data (T = {T}); "
            "collect more frames or lower DiscoveryConfig.window"
        )

    ecfg = config.extractor
    region = None
    if mask_positions is not None or config.foreground_input or config.unsteady > 0:
        bg = ex.background_frame(frames) if isinstance(background, str) and background == "median" else background
        if mask_positions is None:
            mask_positions = np.zeros((T, 0, 2), np.float32)
        if config.unsteady > 0:
            region = ex.unsteady_pixels(frames, mask_positions, mask_size, bg, config.unsteady,
                                        stencils=mask_stencils)
        x = ex.preprocess_masked(frames, mask_positions, mask_size, bg, ecfg, subtract=config.foreground_input,
                                 region=region, stencils=mask_stencils)
        _, e_all, src = prepare_search(None, source, ecfg, abstract)
    else:
        x, e_all, src = prepare_search(jnp.asarray(frames), source, ecfg, abstract)
    valid = jnp.asarray(_valid_mask(done_np))
    given = config.changes == "given"
    if given:
        if abstract:
            raise ValueError("changes='given' needs an object source (its proximity to the candidate is e)")
        if changes is None or np.shape(changes) != (T,):
            raise ValueError(f"changes='given' needs changes of shape ({T},), got "
                             f"{None if changes is None else np.shape(changes)}")
        e_all = jnp.asarray(changes, bool)
    elif changes is not None:
        raise ValueError("changes are given, but DiscoveryConfig.changes is 'motion'")

    # Window sampling weights: the given changes they hold; activity near an
    # object source; else uniform.
    if given:
        cs = np.concatenate([[0.0], np.cumsum(np.asarray(changes, np.float64))])
        wsum = cs[starts_pool + L] - cs[starts_pool]
        if wsum.sum() == 0:
            raise ValueError("changes='given': no window of the data holds a change")
        weights = wsum + 1e-3 * wsum.mean()
    elif not abstract and config.activity_radius is not None:
        act = np.asarray(jax.jit(_activity, static_argnums=(2, 3))(x, src, float(config.activity_radius), ecfg.pool))
        cs = np.concatenate([[0.0], np.cumsum(act)])
        wsum = cs[starts_pool + L - 1] - cs[starts_pool]
        weights = wsum + 1e-3 * max(wsum.mean(), 1e-6)
    else:
        weights = np.ones(starts_pool.shape, np.float64)
    replace = starts_pool.size < config.num_windows

    key, k_init, k_np = jax.random.split(key, 3)
    if init_params is None:
        init_params = ex.init_extractor(k_init, ecfg)
    flat0, unflatten = ravel_pytree(init_params)
    if flat0.size != ex.num_params(ecfg):
        raise ValueError(f"init_params has {flat0.size} parameters, the extractor config needs {ex.num_params(ecfg)}")
    if not bool(jnp.all(jnp.isfinite(flat0))):
        raise ValueError("init_params has non-finite values")
    flat0 = flat0.astype(jnp.float32)

    P = config.population
    es, es_params, step = search_program(program_key(config), abstract)
    full_loss = _make_full_loss(program_key(config), abstract)

    def strong(tree):
        # evosax's init returns weak-typed scalars; the step returns strong
        # ones. Fixing the types up front avoids a second compilation.
        return jax.tree.map(lambda a: jnp.asarray(a).astype(jnp.asarray(a).dtype), tree)

    rng = np.random.default_rng(ex.key_bits(k_np))
    p_np = weights / weights.sum()
    no_pop = jnp.zeros((P, flat0.size), jnp.float32)

    span = config.num_windows * L

    def on_all_frames(cands):
        """(loss, f1, traj, flat) of the best of <= P candidates on all frames:
        trajectories from tiles of windows through the same compiled step."""
        fin = jnp.stack(cands)
        pop_in = jnp.concatenate([fin, jnp.repeat(fin[-1:], P - fin.shape[0], axis=0)])
        trajs = np.zeros((P, T, 2), np.float32)
        for s0 in range(0, T, span):
            st = np.minimum(s0 + L * np.arange(config.num_windows), T - L).astype(np.int32)
            _, _, _, tr = step(state, key, st, pop_in, True, x, e_all, src)
            tr = np.asarray(tr)  # [P, W, L, 2]
            for w in range(config.num_windows):
                trajs[:, st[w] : st[w] + L] = tr[:, w]
        out = None
        for j in range(fin.shape[0]):
            loss, f1 = full_loss(jnp.asarray(trajs[j]), e_all, src, valid)
            loss = float(loss)
            if out is None or loss < out[0]:
                out = (loss, float(f1), jnp.asarray(trajs[j]), fin[j])
        return out

    hist_best, hist_f1, hist_mean = [], [], []
    best = None
    total_gen, run, counted, flat_left = 0, -1, 0, config.flat_restarts
    while counted <= config.restarts:
        run += 1
        key, k_mean, k_es = jax.random.split(key, 3)
        mean = flat0 if run == 0 else ex.flatten_params(ex.init_extractor(k_mean, ecfg))
        state = strong(es.init(k_es, mean, es_params))
        best_run, since, tied, flat = np.inf, 0, 0, False
        for g in range(config.generations):
            t0 = time.perf_counter()
            key, k_gen = jax.random.split(key)
            starts = rng.choice(starts_pool, config.num_windows, replace=replace, p=p_np).astype(np.int32)
            state, fit, f1, _ = step(state, k_gen, starts, no_pop, False, x, e_all, src)
            fit_np, f1_np = np.asarray(fit), np.asarray(f1)
            i = int(np.argmin(fit_np))
            hist_best.append(fit_np[i])
            hist_f1.append(f1_np[i])
            hist_mean.append(fit_np.mean())
            total_gen += 1
            progress.emit(f"discovery run {run} generation", g + 1, config.generations, best_loss=fit_np[i],
                          f1=f1_np[i])
            if verbose:
                print(
                    f"[discover] run {run} gen {g + 1}/{config.generations}: best loss {fit_np[i]:+.3f} "
                    f"F1 {f1_np[i]:.3f} mean loss {fit_np.mean():+.3f} ({time.perf_counter() - t0:.2f} s)",
                    flush=True,
                )
            tied = tied + 1 if tied == g and np.ptp(fit_np) <= config.min_improvement else tied
            flat = bool(flat_left and config.flat_patience and tied == config.flat_patience)
            if flat:
                break
            # Progress is judged on the mean of the better half: the single best
            # of a generation is a noisy draw (windows are resampled), and one
            # lucky draw would otherwise stop the run early.
            elite = float(np.sort(fit_np)[: max(1, P // 2)].mean())
            if elite < best_run - config.min_improvement:
                best_run, since = elite, 0
            else:
                since += 1
            if config.target_f1 is not None and f1_np[i] >= config.target_f1:
                break
            if since >= config.patience:
                break
        if flat:
            # A flat start: nothing to choose from, and a fresh mean is cheaper.
            flat_left -= 1
            if verbose:
                print(f"[discover] run {run}: the population tied for {tied} generations; a fresh mean", flush=True)
            continue
        counted += 1
        cand = on_all_frames([state.best_solution, state.mean])
        if best is None or cand[0] < best[0]:
            best = cand
        if verbose:
            print(f"[discover] run {run}: F1 on all frames {cand[1]:.3f}", flush=True)
        # Restart only while nothing convincing was found.
        goal = max([config.eps_f1] + [v for v in (config.target_f1, config.restart_below) if v is not None])
        if best[1] > goal:
            break
    loss, f1, traj, flat = best
    result = DiscoveryResult(
        params=unflatten(flat),
        flat=flat,
        f1=jnp.asarray(f1, jnp.float32),
        loss=jnp.asarray(loss, jnp.float32),
        found=jnp.asarray(f1 > config.eps_f1),
        trajectory=traj,
        best_loss=jnp.asarray(np.array(hist_best, np.float32)),
        best_f1=jnp.asarray(np.array(hist_f1, np.float32)),
        mean_loss=jnp.asarray(np.array(hist_mean, np.float32)),
        frames_per_generation=config.window * config.num_windows,
        wall_time=time.perf_counter() - t_start,
        extractor=ecfg,
        region=None if region is None else jnp.asarray(region),
    )
    if verbose:
        print(
            f"[discover] done: F1 {float(result.f1):.3f} loss {float(result.loss):+.3f} found={bool(result.found)} "
            f"({total_gen} generations, {result.wall_time:.1f} s)",
            flush=True,
        )
    return result


def evaluate(
    params: Any,
    frames: jax.Array,
    source: jax.Array,
    config: DiscoveryConfig = DiscoveryConfig(),
    done: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Loss, F1 and trajectory of given extractor params on all frames.

    Frames must already be masked like those given to :func:`discover`.
    Returns ``(loss f32, f1 f32, trajectory f32[T, 2])``.
    """
    frames = ex.check_frames(frames)
    T = frames.shape[0]
    source = _check_source(source, T)
    abstract = _is_abstract(source)
    done_np = np.zeros((T,), bool) if done is None else np.asarray(done, bool)
    traj = jax.jit(lambda p, f: ex.apply_extractor(p, f, config.extractor, config.chunk))(params, frames)
    e_all = ia.action_eligible(source) if abstract else jnp.zeros((T,), bool)
    src = jnp.zeros((T, 2), jnp.float32) if abstract else source
    loss, f1 = _make_full_loss(config, abstract)(traj, e_all, src, jnp.asarray(_valid_mask(done_np)))
    return loss, f1, traj


def foreground_fraction(
    trajectory: Any,
    frames: Any,
    background: Any,
    valid: Any = None,
    radius: int | tuple[int, int] = 1,
    tol: float = 2.0 / 255.0,
    moving: float | None = 0.5,
    chunk: int = 8192,
) -> float:
    """The fraction of (valid) frames in which an extractor reads out on an
    object: some pixel within ``radius`` px (a (2r+1)^2 box; (rows, cols)
    for a rectangle) of the rounded readout differs from the background by
    more than ``tol`` (in [0, 1] intensity units; integer frames are divided
    by 255).

    Eq. (1)'s F1 cannot see a constant offset: an extractor whose readout
    follows the paddle 4 px above it scores as well as one on it. Its readout
    then lies on background pixels. Only frames in which the readout moved
    more than ``moving`` px since the frame before count (None: all): an
    object that rests in one place most of the time (a block between pushes)
    is part of the background median there, but not where it moves to.

    Args:
        trajectory: f32[T, 2] (row, col) px readouts.
        frames: [T, H, W] the frames it read them from.
        background: [H, W] the static scene (:func:`hypejax.extractors.background_frame`).
        valid: bool[T] frames to count (None: all); a moving frame needs the
            frame before it valid too.

    Returns:
        The fraction in [0, 1]; NaN when no frame counts (nothing to judge by).
    """
    frames = ex.frames_view(frames)
    T, H, W = frames.shape
    traj = np.asarray(trajectory, np.float64)
    if traj.shape != (T, 2):
        raise ValueError(f"trajectory must have shape [T={T}, 2], got {traj.shape}")
    rh, rw = (radius, radius) if isinstance(radius, (int, np.integer)) else tuple(radius)
    if not all(isinstance(r, (int, np.integer)) and r >= 0 for r in (rh, rw)):
        raise ValueError(f"radius must be an int >= 0 or a pair of them (px), got {radius!r}")
    scale = ex.pixel_scale(frames.dtype)
    bg = np.asarray(background, np.float32) * scale
    off_r, off_c = np.arange(-rh, rh + 1), np.arange(-rw, rw + 1)
    ok = np.isfinite(traj).all(axis=1)
    traj = np.where(ok[:, None], traj, 0.0)
    cen = np.floor(traj + 0.5).astype(np.int64)
    on = np.zeros(T, bool)
    for t in range(0, T, chunk):
        n = min(chunk, T - t)
        rr = np.clip(cen[t:t + n, 0, None] + off_r, 0, H - 1)
        cc = np.clip(cen[t:t + n, 1, None] + off_c, 0, W - 1)
        block = np.asarray(frames[t:t + n], np.float32) * scale
        patch = block[np.arange(n)[:, None, None], rr[:, :, None], cc[:, None, :]]
        on[t:t + n] = (np.abs(patch - bg[rr[:, :, None], cc[:, None, :]]) > tol).any(axis=(1, 2))
    use = ok if valid is None else ok & np.asarray(valid, bool)
    if moving is not None:
        use = _moved(traj, use, moving)
    return float(on[use].mean()) if use.any() else float("nan")


def _moved(traj: np.ndarray, use: np.ndarray, moving: float) -> np.ndarray:
    """bool[T]: frame t is usable, so is frame t-1, and the readout moved
    more than ``moving`` px between them (frame 0: False). ``traj`` holds
    finite values wherever ``use`` is True."""
    step = np.zeros(len(traj))
    step[1:] = np.linalg.norm(traj[1:] - traj[:-1], axis=1)
    return use & (step > moving) & np.concatenate([[False], use[:-1]])


def moving_steps(trajectory: Any, valid: Any = None, moving: float = 0.5) -> int:
    """The number of steps in which a readout moved more than ``moving`` px
    since the frame before.

    Args:
        trajectory: f32[T, 2] (row, col) px readouts; a non-finite one leaves
            its two steps uncounted.
        valid: bool[T] frames to count (None: all); a step needs both of its
            frames valid, so none spans a reset.
    """
    traj = np.asarray(trajectory, np.float64)
    if traj.ndim != 2 or traj.shape[1] != 2:
        raise ValueError(f"trajectory must have shape [T, 2], got {traj.shape}")
    ok = np.isfinite(traj).all(axis=1)
    use = ok
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != use.shape:
            raise ValueError(f"valid must have shape [T]=({len(use)},), got {valid.shape}")
        use = use & valid
    return int(_moved(np.where(ok[:, None], traj, 0.0), use, moving).sum())


def discover_masked(
    frames: jax.Array,
    source: jax.Array,
    config: DiscoveryConfig,
    key: jax.Array,
    masked: tuple = (),
    *,
    done: jax.Array | None = None,
    mask_size: tuple[int, int] = (6, 11),
    masked_positions: Any = None,
    changes: Any = None,
) -> tuple[DiscoveryResult, pe.Perception]:
    """:func:`discover` with the learned objects ``masked`` (their
    :class:`hypejax.perception.Perception` s) painted over (Sec. III.A), and
    the found object's perception: a :class:`hypejax.perception.MaskedExtractor`
    that paints them over at run time too, so it sees frames as in discovery.
    ``frames`` [T, H, W]; ``source`` as in :func:`discover`;
    ``masked_positions``: their positions on ``frames`` (f32[T, 2] each) when
    the caller has them already, else located here; ``changes`` as in
    :func:`discover`. Masked objects with a template (``match_radius``) are
    painted over as their sprites (:func:`hypejax.perception.mask_stencils`)."""
    frames = ex.frames_view(frames)
    if masked_positions is None:
        masked_positions = [pe.positions(p, frames) for p in masked]
    pos = jnp.stack([jnp.asarray(x) for x in masked_positions], axis=1) if masked else None
    # The scene behind the learned objects: random play can pin an object in
    # one place for most frames, and a plain median would paint it back in.
    bg = ex.background_frame(frames, leave_out=pos, size=tuple(mask_size))
    sprites = pe.mask_stencils([p.params for p in masked], tuple(mask_size)) if masked else None
    stencils, paint_at = (None, pos) if sprites is None else (sprites[0], pos - sprites[1][None])
    res = discover(frames, source, config, key, done=done, mask_positions=paint_at, mask_size=tuple(mask_size),
                   mask_stencils=stencils, background=bg, changes=changes, verbose=False)
    fn = pe.MaskedExtractor(config=config.extractor, masks=tuple(p.extractor for p in masked),
                            mask_size=tuple(mask_size), refine=int(config.refine),
                            subtract=bool(config.foreground_input), match_radius=int(config.match_radius))
    # At run time the found object is left out too, so that its refinement
    # and foreground test see it wherever it rests.
    found = jnp.asarray(res.trajectory, jnp.float32)[:, None]
    everything = found if pos is None else jnp.concatenate([pos, found], axis=1)
    scene = ex.background_frame(frames, leave_out=everything, size=tuple(mask_size))
    params = {"net": res.params, "masks": {str(i): p.params for i, p in enumerate(masked)}, "background": scene}
    if res.region is not None:
        params["region"] = np.asarray(res.region, np.uint8)
    if config.match_radius:
        params["template"] = learned_template(frames, fn, params, tuple(mask_size))
    return res, pe.learned(fn, params)


def learned_template(frames: Any, fn: pe.MaskedExtractor, params: dict, mask_size: tuple,
                     max_frames: int = 20_000, align: int = 2) -> np.ndarray:
    """A learned object's appearance, f32[h, w]
    (:func:`hypejax.extractors.object_template`), about the run-time readout
    of ``fn`` with ``params`` before matching, on up to ``max_frames``
    evenly spaced frames of ``frames`` [T, H, W]; the patch is the
    ``mask_size`` box (rounded up to odd sizes) and 2 px more each side.

    A readout that jitters by a pixel (a pooled CNN's lies on half pixels,
    and rounds either way) blurs the median's edges, and a sprite short of
    an edge pixel leaves a rim that moves with the object. So the patches are
    aligned to the template ``align`` times (each frame's best shift within
    ``fn.match_radius``, :func:`hypejax.extractors.match_template`) and the
    median taken again."""
    T = frames.shape[0]
    idx = np.unique(np.linspace(0, T - 1, min(T, max_frames)).astype(np.int64))
    sub = np.asarray(frames[idx])
    read = pe.positions(pe.learned(dataclasses.replace(fn, match_radius=0), params), sub)
    size = tuple((int(m) // 2) * 2 + 5 for m in mask_size)
    t = ex.object_template(sub, read, params["background"], size)
    for _ in range(align if fn.match_radius else 0):
        at = np.asarray(ex.match_template(sub, params["background"], read, t, int(fn.match_radius)))
        t = ex.object_template(sub, at - np.asarray(ex.template_centre(t)), params["background"], size)
    return t
