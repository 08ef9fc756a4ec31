"""Hypothesis proposal (paper Sec. III.B, Eq. 5).

Given a target object's trajectory and the correlated interactions between a
source and the target (changepoint ``c[t]`` and eligible ``e[t]`` both true),
the single-step displacements ``target[t+1] - target[t]`` at those transitions
are clustered with a Dirichlet-process Gaussian mixture. Every cluster with at
least ``min_count`` (the paper's n_DPGMM) points becomes one hypothesis
``p_k``: "the source can move the target by ``p_k`` in one step". The
termination set of option k is (Eq. 5)

    beta_k = {(s, s') : || phi_tar(s') - phi_tar(s) - p_k || <= eps_k}.

An abstract source (primitive actions) may be answered late: the displacement
is then taken ``lag`` steps after the action changed, the lag at which the new
action explains the most of its variance (:func:`response_lag`; lag 0, the
paper's, wherever the answer is immediate). The termination test stays a
one-step displacement.

Index convention (shared with the changepoint and interaction modules):
transition ``t`` is ``x[t] -> x[t+1]``; ``c[t]`` / ``e[t]`` refer to it, so the
last entry of a length-T vector has no displacement and is ignored.

This stage runs on the host (scikit-learn); its output is a pytree that the
jitted stages (rewards, hierarchy) consume.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import BayesianGaussianMixture

from hypejax import checkpoint
from hypejax.interactions import proximity_eligible


@checkpoint.register
@struct.dataclass
class Hypotheses:
    """K hypothesised displacements of a target object, sorted by count.

    Attributes:
      means: float32[K, D] hypothesised one-step displacement p_k (pixels per
        step for objects, D = 2 as (row, col); reward units for the reward
        hypothesis, D = 1).
      eps: float32[K] termination tolerance eps_k (same units as ``means``).
      counts: int32[K] number of correlated interactions assigned to cluster k.
      reason: static; empty when K > 0, otherwise why there is no hypothesis.
      diagnostics: static tuple of ``(name, value)`` pairs (numbers of points,
        dropped clusters, ...). Static so that a ``Hypotheses`` can be passed
        to jitted code; it is hashable.
    """

    means: jnp.ndarray
    eps: jnp.ndarray
    counts: jnp.ndarray
    reason: str = struct.field(pytree_node=False, default="")
    diagnostics: tuple = struct.field(pytree_node=False, default=())

    @property
    def num(self) -> int:
        """K, the number of hypotheses."""
        return int(self.means.shape[0])

    def diag(self) -> dict[str, Any]:
        return dict(self.diagnostics)

    def take(self, idx: Any) -> "Hypotheses":
        """The hypotheses ``idx`` (int indices, in that order), the static
        fields unchanged."""
        return self.replace(means=self.means[idx], eps=self.eps[idx], counts=self.counts[idx])


def make_hypotheses(means: Any, eps: Any, counts: Any | None = None) -> Hypotheses:
    """Hand-made hypotheses (tests, hand-specified options).

    ``means`` float[K, D], ``eps`` float[K] or a scalar broadcast to K.
    """
    means = jnp.asarray(means, jnp.float32)
    if means.ndim != 2:
        raise ValueError(f"means must have shape [K, D], got {means.shape}")
    k = means.shape[0]
    eps = jnp.broadcast_to(jnp.asarray(eps, jnp.float32), (k,))
    if counts is None:
        counts = jnp.zeros((k,), jnp.int32)
    counts = jnp.asarray(counts, jnp.int32)
    if counts.shape != (k,):
        raise ValueError(f"counts must have shape ({k},), got {counts.shape}")
    return Hypotheses(means=means, eps=eps, counts=counts)


@dataclasses.dataclass(frozen=True)
class ProposalConfig:
    """Static configuration of :func:`propose`.

    Attributes:
      n_components: upper bound on DP-GMM components (original 10).
      min_count: n_DPGMM, the minimum points a cluster needs to become a
        hypothesis (original 15-20).
      eps_scale: eps_k = max(eps_floor, eps_scale * sqrt(var_row + var_col)),
        i.e. a multiple of the cluster's RMS radius in pixels.
      eps_floor: lower bound of eps_k in pixels; displacements of a
        pixel-quantised object often have zero variance.
      disjoint: if True, cap eps_k at half the distance to the nearest other
        mean so that the termination sets of different options do not overlap.
      eps_prox: proximity threshold (pixels, Eq. 2) used only when
        ``eligible`` is not given.
      max_iter: variational EM iterations of the DP-GMM.
      prior_std: the DP-GMM's prior cluster width (same units as the
        displacements; its covariance prior is prior_std^2 per dimension).
        None: scikit-learn's default, the covariance of all the points, a
        prior that every cluster is as wide as the whole set: with few points
        the partition then swings between seeds and can merge clusters far
        apart (ALE's paddle speeds, -12, 0 and +12 px/step from 73 points,
        into one cluster on some seeds).
      weight_concentration_prior: the DP concentration gamma (None: sklearn's
        default 1 / n_components).
      max_hypotheses: keep only this many of the kept clusters, the first
        in ``rank`` order (None: all). With ``disjoint`` the tolerances are
        recomputed after the cut, against the kept clusters only: a cap set
        halfway to a dropped cluster can leave a kept cluster's tolerance
        below the spread of its own points, a hypothesis no transition
        fulfils (the ball's bounces off the paddle, (-1|-2, +-1) px, in one
        cluster at (-1.4, 0.1) capped to 0.7 px by a neighbour). The paper's Breakout ended with one ball
        option, "bounce off the paddle", because bounces were too rare to split.
      max_lag: abstract sources (``actions`` given to :func:`propose`): the
        hypotheses are the target's displacements ``lag`` steps after the
        action changed, ``lag`` in 0..max_lag the one at which the new action
        explains the largest share of their variance (R^2,
        :func:`response_lag`). An object that answers an input over more than
        one step (ALE's paddle: half speed on the first, full speed on the
        second) would otherwise be hypothesised at its transitions, speeds a
        held action passes through once. 0 = the paper's same-step
        displacement. Object sources always use lag 0.
      rank: order of the hypotheses: ``"count"`` (most correlated
        interactions first) or ``"lift"``: how much more often the target's
        motion changes into p_k near the source than away from it,
        lift_k = P(beta_k | c, e) / P(beta_k | c, not e) (add-one smoothed).
        A displacement the target also changes into on its own (a ball
        bouncing off a side wall next to the paddle) has lift ~1; one only the
        source causes (a bounce off the paddle) has a high lift.
    """

    n_components: int = 10
    min_count: int = 15
    eps_scale: float = 2.0
    eps_floor: float = 0.5
    disjoint: bool = True
    eps_prox: float = 8.0
    max_iter: int = 500
    prior_std: float | None = None
    weight_concentration_prior: float | None = None
    max_hypotheses: int | None = None
    max_lag: int = 3
    rank: str = "count"

    def __post_init__(self):
        if self.rank not in ("count", "lift"):
            raise ValueError(f"rank must be 'count' or 'lift', got {self.rank!r}")
        if self.max_hypotheses is not None and (
            not isinstance(self.max_hypotheses, (int, np.integer)) or self.max_hypotheses < 1
        ):
            raise ValueError(f"max_hypotheses must be None or an int >= 1, got {self.max_hypotheses!r}")
        if not isinstance(self.max_lag, (int, np.integer)) or self.max_lag < 0:
            raise ValueError(f"max_lag must be an int >= 0 (steps), got {self.max_lag!r}")
        if self.n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {self.n_components}")
        if self.min_count < 1:
            raise ValueError(f"min_count must be >= 1, got {self.min_count}")
        if self.prior_std is not None and not (np.isfinite(self.prior_std) and self.prior_std > 0):
            raise ValueError(f"ProposalConfig.prior_std must be None or a finite number > 0, got {self.prior_std!r}")
        for name in ("eps_scale", "eps_floor"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"ProposalConfig.{name} must be a finite number >= 0, got {v!r}")


def _empty(dim: int, reason: str, diagnostics: dict[str, Any]) -> Hypotheses:
    return Hypotheses(
        means=jnp.zeros((0, dim), jnp.float32),
        eps=jnp.zeros((0,), jnp.float32),
        counts=jnp.zeros((0,), jnp.int32),
        reason=reason,
        diagnostics=tuple(sorted(diagnostics.items())),
    )


def _as_traj(x: Any, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name} must have shape [T, 2] (row, col), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains non-finite values")
    return x


def _as_mask(x: Any, name: str, t: int) -> np.ndarray:
    x = np.asarray(x)
    if x.shape != (t,):
        raise ValueError(f"{name} must have shape ({t},), got {x.shape}")
    if x.dtype != np.bool_:
        raise TypeError(f"{name} must be a boolean vector, got dtype {x.dtype}")
    return x


def _tolerances(means: np.ndarray, var: np.ndarray, config: ProposalConfig) -> np.ndarray:
    eps = np.maximum(config.eps_floor, config.eps_scale * np.sqrt(var.sum(axis=1)))
    if config.disjoint and len(means) > 1:
        d = np.linalg.norm(means[:, None, :] - means[None, :, :], axis=-1)
        np.fill_diagonal(d, np.inf)
        eps = np.minimum(eps, 0.5 * d.min(axis=1))
    return eps


def cluster_displacements(
    displacements: Any, config: ProposalConfig, seed: int
) -> Hypotheses:
    """DP-GMM clustering of displacement vectors float[N, D] (Sec. III.B); see
    ``_cluster``."""
    return _cluster(displacements, config, seed)[0]


def _cluster(
    displacements: Any, config: ProposalConfig, seed: int
) -> tuple[Hypotheses, np.ndarray | None]:
    """DP-GMM clustering of displacement vectors float[N, D] (Sec. III.B).

    The DP-GMM decides the partition (``predict``); each kept cluster's mean
    and variance are the empirical moments of its points. (The variational
    posterior means are shrunk towards the global mean by
    beta0 / (beta0 + n_k), a bias of ~0.1 px for clusters of 15 points.)
    Clusters are sorted by count (descending), ties by mean. Returns the
    hypotheses and the clusters' per-dimension variances float[K, D] (None
    when there are none).
    """
    x = np.asarray(displacements, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"displacements must have shape [N, D], got {x.shape}")
    n, dim = x.shape
    diag: dict[str, Any] = {"num_points": int(n)}
    if n == 0:
        return _empty(dim, "no correlated interactions (e * c is never 1)", diag), None
    if n < config.min_count:
        return _empty(
            dim,
            f"only {n} correlated interactions, fewer than min_count={config.min_count}",
            diag,
        ), None
    # Pixel-quantised displacements repeat a lot; more components than
    # distinct points only makes the k-means initialisation degenerate.
    n_distinct = len(np.unique(x, axis=0))
    n_comp = min(config.n_components, n_distinct)
    if n_distinct == 1:
        labels = np.zeros(n, dtype=np.int64)
    else:
        gmm = BayesianGaussianMixture(
            n_components=n_comp,
            weight_concentration_prior_type="dirichlet_process",
            weight_concentration_prior=config.weight_concentration_prior,
            covariance_type="diag",
            covariance_prior=None if config.prior_std is None else np.full(dim, float(config.prior_std) ** 2),
            max_iter=config.max_iter,
            random_state=seed,
        )
        with warnings.catch_warnings():
            # Non-convergence is reported in diagnostics["converged"] instead.
            warnings.simplefilter("ignore", ConvergenceWarning)
            labels = gmm.fit(x).predict(x)
        diag["converged"] = bool(gmm.converged_)
    ids, counts = np.unique(labels, return_counts=True)
    keep = counts >= config.min_count
    diag["num_clusters"] = int(len(ids))
    diag["num_dropped"] = int((~keep).sum())
    diag["points_dropped"] = int(counts[~keep].sum())
    diag["largest_dropped"] = int(counts[~keep].max()) if (~keep).any() else 0
    if not keep.any():
        return _empty(
            dim,
            f"{len(ids)} clusters of {n} points, none with >= min_count={config.min_count}",
            diag,
        ), None
    ids, counts = ids[keep], counts[keep]
    means = np.stack([x[labels == i].mean(axis=0) for i in ids])
    var = np.stack([x[labels == i].var(axis=0) for i in ids])
    order = np.lexsort(tuple(means.T[::-1]) + (-counts,))
    means, var, counts = means[order], var[order], counts[order]
    return _hypotheses(means, var, counts, config, diag), var


def _hypotheses(means: np.ndarray, var: np.ndarray, counts: np.ndarray, config: ProposalConfig,
                diag: dict) -> Hypotheses:
    """Hypotheses of the clusters (means, per-dim variances, counts), their
    tolerances from ``_tolerances``."""
    return Hypotheses(
        means=jnp.asarray(means, jnp.float32),
        eps=jnp.asarray(_tolerances(means, var, config), jnp.float32),
        counts=jnp.asarray(counts, jnp.int32),
        reason="",
        diagnostics=tuple(sorted(diag.items())),
    )


def lagged_interactions(changepoints: Any, eligible: Any, lag: int = 0, valid: Any | None = None) -> np.ndarray:
    """int[N] the transitions t of correlated interactions seen ``lag`` steps
    late: e[t], a changepoint among c[t..t+lag], transitions t..t+lag valid
    (motions; default all), no other eligible time in t+1..t+lag, and
    t + lag < T - 1. With ``lag`` 0: c[t] & e[t] (the paper's CI)."""
    e = np.asarray(eligible)
    if e.ndim != 1:
        raise ValueError(f"eligible must have shape [T], got {e.shape}")
    t_len = e.shape[0]
    e = _as_mask(e, "eligible", t_len)
    c = _as_mask(changepoints, "changepoints", t_len)
    v = np.ones(t_len, bool) if valid is None else _as_mask(valid, "valid", t_len)
    if not isinstance(lag, (int, np.integer)) or lag < 0:
        raise ValueError(f"lag must be an int >= 0 (steps), got {lag!r}")
    idx = np.flatnonzero(e)
    idx = idx[idx + lag < t_len - 1]
    changed = np.zeros(len(idx), bool)
    ok = np.ones(len(idx), bool)
    for j in range(lag + 1):
        changed |= c[idx + j]
        ok &= v[idx + j]
        if j:
            ok &= ~e[idx + j]
    return idx[changed & ok]


def correlated_displacements(
    target: Any, changepoints: Any, eligible: Any, lag: int = 0, valid: Any | None = None
) -> np.ndarray:
    """Displacements target[t+lag+1] - target[t+lag] at the correlated
    interactions t of :func:`lagged_interactions`: float[N, 2].

    ``target`` float[T, 2]; ``changepoints``, ``eligible`` bool[T]. The last
    transition index T-1 has no successor and is ignored.
    """
    tar = _as_traj(target, "target")
    t = tar.shape[0]
    c = _as_mask(changepoints, "changepoints", t)
    e = _as_mask(eligible, "eligible", t)
    ci = lagged_interactions(c, e, lag, valid) + lag
    return tar[ci + 1] - tar[ci]


def response_lag(target: Any, changepoints: Any, eligible: Any, actions: Any, max_lag: int,
                 valid: Any | None = None, min_count: int = 2) -> tuple[int, tuple[float, ...]]:
    """The lag (steps) at which a new action best predicts the target's
    displacement: ``(lag, r2)``, ``r2`` float per lag 0..max_lag (NaN with
    fewer than ``min_count`` interactions), ties to the smaller lag.

    R^2 of lag l = 1 - sum_a ||d - mean_a||^2 / sum ||d - mean||^2 over the
    displacements d of :func:`correlated_displacements` at lag l, grouped by
    the action a[t] taken at the interaction: the share of their variance
    that the source's choice explains. ``actions`` int[T].
    """
    tar = _as_traj(target, "target")
    t_len = tar.shape[0]
    a = np.asarray(actions)
    if a.shape != (t_len,):
        raise ValueError(f"actions must have shape ({t_len},), got {a.shape}")
    r2 = []
    for lag in range(int(max_lag) + 1):
        ci = lagged_interactions(changepoints, eligible, lag, valid)
        if len(ci) < max(min_count, 2):
            r2.append(float("nan"))
            continue
        d = tar[ci + lag + 1] - tar[ci + lag]
        total = float(((d - d.mean(0)) ** 2).sum())
        within = sum(float(((d[a[ci] == k] - d[a[ci] == k].mean(0)) ** 2).sum()) for k in np.unique(a[ci]))
        r2.append(1.0 - within / total if total > 0 else 0.0)
    scores = np.nan_to_num(np.asarray(r2, np.float64), nan=-np.inf)
    return int(np.argmax(scores)) if np.isfinite(scores).any() else 0, tuple(r2)


def propose(
    source: Any | None,
    target: Any,
    changepoints: Any,
    eligible: Any | None,
    config: ProposalConfig = ProposalConfig(),
    seed: int = 0,
    valid: Any | None = None,
    actions: Any | None = None,
) -> Hypotheses:
    """Propose hypotheses p_k about how ``source`` moves ``target`` (Eq. 5).

    Args:
      source: float[T, 2] source object positions (row, col) in pixels, or
        None for an abstract source (primitive actions); only used to compute
        eligibility when ``eligible`` is None (Eq. 2, ``config.eps_prox``).
      target: float[T, 2] target object positions (row, col) in pixels.
      changepoints: bool[T], c[t] = motion of the target changes at
        transition t (x[t] -> x[t+1]).
      eligible: bool[T] eligible times e[t], or None (then computed from
        proximity of ``source`` and ``target`` at time t).
      config: static :class:`ProposalConfig`.
      seed: random_state of the DP-GMM; equal seeds give equal hypotheses.
      valid: optional bool[T], transitions that are motions (for
        ``rank="lift"``: the changepoints away from the source it compares
        with; for a lag: the steps between the interaction and the
        displacement; default all).
      actions: int[T], an abstract source's actions: the displacement is
        taken ``lag`` steps after the action changed, the lag chosen by
        :func:`response_lag` up to ``config.max_lag`` (diagnostics ``lag``,
        ``lag_r2``); None (an object source): the same step.

    Returns:
      :class:`Hypotheses` with K >= 0; when K = 0 ``reason`` says why (no
      correlated interactions, too few points, or only small clusters).
    """
    tar = _as_traj(target, "target")
    if eligible is None:
        if source is None:
            raise ValueError(
                "eligible must be given for an abstract source (source=None)"
            )
        src = _as_traj(source, "source")
        if src.shape != tar.shape:
            raise ValueError(
                f"source {src.shape} and target {tar.shape} must have the same shape"
            )
        eligible = np.asarray(proximity_eligible(src, tar, config.eps_prox))
    elif source is not None:
        src = _as_traj(source, "source")
        if src.shape != tar.shape:
            raise ValueError(
                f"source {src.shape} and target {tar.shape} must have the same shape"
            )
    lag, r2 = 0, ()
    if actions is not None and config.max_lag > 0:
        lag, r2 = response_lag(tar, changepoints, eligible, actions, config.max_lag, valid, config.min_count)
    disp = correlated_displacements(tar, changepoints, eligible, lag, valid if lag else None)
    hyps, var = _cluster(disp, config, seed)
    diag = hyps.diag()
    if r2:
        diag["lag"] = lag
        diag["lag_r2"] = tuple(None if np.isnan(x) else round(float(x), 3) for x in r2)
    diag["num_changepoints"] = int(np.asarray(changepoints).sum())
    diag["num_eligible"] = int(np.asarray(eligible).sum())
    if hyps.num and (config.rank == "lift" or config.max_hypotheses is not None):
        means, eps, counts = (np.asarray(a) for a in (hyps.means, hyps.eps, hyps.counts))
        if config.rank == "lift":
            t = tar.shape[0]
            v = np.ones(t, bool) if valid is None else _as_mask(valid, "valid", t)
            far = _as_mask(changepoints, "changepoints", t) & ~_as_mask(eligible, "eligible", t) & v
            away = correlated_displacements(tar, far, np.ones(t, bool), lag, v if lag else None)
            inside = lambda d: np.linalg.norm(d[:, None, :] - means[None], axis=-1) <= eps[None]
            n_in, n_out = len(disp), len(away)
            lift = ((inside(disp).sum(0) + 1) / (n_in + 1)) / ((inside(away).sum(0) + 1) / (n_out + 1))
            order = np.argsort(-lift, kind="stable")
            means, eps, counts, lift = means[order], eps[order], counts[order], lift[order]
            diag["lift"] = tuple(round(float(x), 3) for x in lift)
            var = var[order]
        if config.max_hypotheses is not None and len(counts) > config.max_hypotheses:
            diag["num_truncated"] = int(len(counts) - config.max_hypotheses)
            means, eps, counts, var = (a[: config.max_hypotheses] for a in (means, eps, counts, var))
            if "lift" in diag:
                diag["lift"] = diag["lift"][: config.max_hypotheses]
            # The disjoint cap was set against clusters that are no longer
            # hypotheses; against them a kept cluster's tolerance can fall
            # below the spread of its own points (a bounce cluster at
            # (-1.4, 0.1) px whose points sit at (-1|-2, +-1) matched none).
            eps = _tolerances(means, var, config)
        hyps = hyps.replace(means=jnp.asarray(means, jnp.float32), eps=jnp.asarray(eps, jnp.float32),
                            counts=jnp.asarray(counts, jnp.int32))
    return hyps.replace(diagnostics=tuple(sorted(diag.items())))


def unconfirmed(hyps: Hypotheses) -> int:
    """Correlated interactions in the largest group that did not become a
    hypothesis: the largest cluster dropped for having fewer than
    ``min_count`` points, or every point when there were too few to cluster
    (0 when every cluster was kept or there was nothing to cluster)."""
    diag = dict(hyps.diagnostics)
    if "largest_dropped" in diag:
        return int(diag["largest_dropped"])
    return int(diag.get("num_points", 0)) if hyps.num == 0 else 0


def projected_count(count: int, frames: int, more: int) -> float:
    """The points a group of ``count`` points seen in ``frames`` frames of
    data holds after ``more`` frames more, at the same rate."""
    if frames <= 0:
        raise ValueError(f"frames must be > 0, got {frames}")
    if more < 0:
        raise ValueError(f"more must be >= 0, got {more}")
    return count * (frames + more) / frames


def drop_null(hyps: Hypotheses, null_tol: float) -> Hypotheses:
    """``hyps`` without the hypotheses whose displacement ``||p_k||`` is below
    ``null_tol`` (pixels per step): "the target stays where it is" is what it
    does without the source. ``diagnostics`` gains ``num_null_dropped``; with
    none left, ``reason`` says so."""
    means = np.asarray(hyps.means)
    keep = np.flatnonzero(np.linalg.norm(means, axis=-1) >= null_tol)
    if keep.size == means.shape[0]:
        return hyps
    diag = hyps.diag()
    diag["num_null_dropped"] = int(means.shape[0] - keep.size)
    return hyps.take(keep).replace(
        reason=hyps.reason if keep.size else f"only displacements below null_tol={null_tol} px were proposed",
        diagnostics=tuple(sorted(diag.items())),
    )


# --------------------------------------------------------------- reward object
@dataclasses.dataclass(frozen=True)
class RewardProposalConfig:
    """Static configuration of :func:`propose_reward`.

    Attributes:
      eps_prox: proximity threshold in pixels between the two objects (Eq. 2).
      min_count: reward changes a group needs to become a hypothesis (reward
        events are rare: a random pusher policy sees one in ~10k steps).
      tol: reward changes closer than ``tol`` are one group; also eps_k.
      min_precision: the fraction of reward changepoints that happen while the
        objects are proximate must reach this, else the proximity is not
        considered correlated with reward and K = 0.
    """

    eps_prox: float = 12.0
    min_count: int = 1
    tol: float = 0.5
    min_precision: float = 0.5

    def __post_init__(self) -> None:
        def finite(v):
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v)

        if not (finite(self.eps_prox) and self.eps_prox > 0):
            raise ValueError(f"RewardProposalConfig.eps_prox must be a finite number > 0 (px), got {self.eps_prox!r}")
        if not (isinstance(self.min_count, (int, np.integer)) and not isinstance(self.min_count, bool)
                and self.min_count >= 1):
            raise ValueError(f"RewardProposalConfig.min_count must be an int >= 1, got {self.min_count!r}")
        if not (finite(self.tol) and self.tol > 0):
            raise ValueError(f"RewardProposalConfig.tol must be a finite number > 0, got {self.tol!r}")
        if not (finite(self.min_precision) and 0 <= self.min_precision <= 1):
            raise ValueError(f"RewardProposalConfig.min_precision must lie in [0, 1], got {self.min_precision!r}")


def reward_changepoints(reward: Any, dones: Any | None = None) -> np.ndarray:
    """Changepoints of the abstract reward object: bool[T].

    The reward object's "position" is the extrinsic reward of each transition;
    it changes at transition t when reward[t] != reward[t-1], with reward 0
    before the first transition and after every episode end (``dones[t-1]``),
    so each nonzero reward event of a sparse-reward task is a changepoint.
    """
    r = np.asarray(reward, dtype=np.float64)
    if r.ndim != 1:
        raise ValueError(f"reward must have shape [T], got {r.shape}")
    prev = np.concatenate([[0.0], r[:-1]])
    if dones is not None:
        d = _as_mask(dones, "dones", r.shape[0])
        prev = np.where(np.concatenate([[True], d[:-1]]), 0.0, prev)
    return r != prev


def propose_reward(
    objects_a: Any,
    objects_b: Any,
    reward: Any,
    config: RewardProposalConfig = RewardProposalConfig(),
    dones: Any | None = None,
) -> Hypotheses:
    """Reward hypothesis (paper Sec. IV.A): proximity of two objects is
    correlated with changepoints of the extrinsic reward.

    Extrinsic reward is an abstract object whose state is the reward value.
    Eligible times are ``||a[t] - b[t]|| <= eps_prox`` (Eq. 2, measured before
    transition t, since with auto-reset envs the state after a terminal
    transition belongs to the next episode); changepoints are
    :func:`reward_changepoints`. Correlated interactions give the reward
    changes dr[t] = reward[t] - reward_prev[t]; groups of equal change (within
    ``tol``) with at least ``min_count`` members become hypotheses
    "the source (a) can change reward by p_k via b", D = 1.

    Args:
      objects_a, objects_b: float[T, 2] positions (row, col) in pixels, e.g.
        block and target in the pusher.
      reward: float[T] extrinsic reward of transition t.
      dones: optional bool[T] episode ends (terminated | truncated).

    Returns:
      :class:`Hypotheses` with means float[K, 1]; ``diagnostics`` holds the
      precision (fraction of reward changepoints that are eligible) and the
      paper's F1 (Eq. 3) of eligible vs. reward changepoints.
    """
    a = _as_traj(objects_a, "objects_a")
    b = _as_traj(objects_b, "objects_b")
    if a.shape != b.shape:
        raise ValueError(f"objects_a {a.shape} and objects_b {b.shape} differ in shape")
    r = np.asarray(reward, dtype=np.float64)
    if r.shape != (a.shape[0],):
        raise ValueError(f"reward must have shape ({a.shape[0]},), got {r.shape}")
    c = reward_changepoints(r, dones)
    e = np.asarray(proximity_eligible(a, b, config.eps_prox))
    ci = c & e
    n_c, n_e, n_ci = int(c.sum()), int(e.sum()), int(ci.sum())
    precision = n_ci / n_c if n_c else 0.0
    # Eq. (3) as written in the paper: c.e / (|c|^2 + |e|^2).
    f1 = n_ci / (n_c + n_e) if n_ci else 0.0
    diag = {
        "num_changepoints": n_c,
        "num_eligible": n_e,
        "num_points": n_ci,
        "precision": float(precision),
        "f1": float(f1),
    }
    if n_c == 0:
        return _empty(1, "the extrinsic reward never changes", diag)
    if n_ci == 0:
        return _empty(1, "no reward changepoint while the objects are proximate", diag)
    if precision < config.min_precision:
        return _empty(
            1,
            f"only {precision:.2f} of reward changepoints are proximate "
            f"(< min_precision={config.min_precision})",
            diag,
        )
    prev = np.concatenate([[0.0], r[:-1]])
    if dones is not None:
        prev = np.where(np.concatenate([[True], np.asarray(dones)[:-1]]), 0.0, prev)
    dr = (r - prev)[ci]
    groups = np.round(dr / config.tol).astype(np.int64)
    ids, counts = np.unique(groups, return_counts=True)
    keep = counts >= config.min_count
    diag["num_dropped"] = int((~keep).sum())
    if not keep.any():
        return _empty(1, f"no reward change occurs >= min_count={config.min_count} times", diag)
    ids, counts = ids[keep], counts[keep]
    means = np.array([[dr[groups == i].mean()] for i in ids])
    order = np.lexsort((means[:, 0], -counts))
    return Hypotheses(
        means=jnp.asarray(means[order], jnp.float32),
        eps=jnp.full((len(ids),), config.tol, jnp.float32),
        counts=jnp.asarray(counts[order], jnp.int32),
        reason="",
        diagnostics=tuple(sorted(diag.items())),
    )
