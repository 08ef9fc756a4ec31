"""Hypothesis evaluation (paper Sec. III.C, Eqs. 6-8) and one-call option learning.

Stage "evaluation" of HyPE: given K proposed hypotheses about how a source
object moves a target object (:mod:`hypejax.proposal`), learn one option per
hypothesis with the intrinsic reward R = E * C * B_k (Eq. 6), then keep the
options that pass the causal test (Eq. 8)

    E[g | pi_k] - E[g | random] >= eps_causal,

where g is the intrinsic reward of hypothesis k and "random" is a uniform
policy over the source's options (the actions one level down), run for the
same number of steps.

* :func:`causal_test` is Eq. (8) on measured numbers.
* :func:`learn_option_set` builds the option MDP (:class:`hypejax.hierarchy.OptionEnv`),
  trains all K options (PPO: together, the active option switched at random;
  CMA-ES: one small MLP per option), measures learned vs. random, runs the test
  and returns an :class:`EvaluationResult`.
* The perfect-perception chains of both domains in one call live in
  ``experiments/perfect_perception.py``.

Decisions (the paper leaves them open):

* ``g`` is measured as the *mean intrinsic reward per env step* while option k
  is active, in ``eval_envs`` environments run for ``eval_steps`` steps each
  with the active option switched at random as in training (episodes
  auto-reset); ``eps_causal`` is in the same units (reward per step). Per-step
  rates do not depend on where episodes end, and the learned and the random
  policy are measured on exactly the same number of steps.
* ``EvaluationResult.option_set`` holds only the confirmed options (their
  heads sliced out of the stacked parameters), so it can go straight into
  ``Hierarchy.add``; it is None when no option passed. ``trained`` keeps all K.
* The CMA-ES learner trains each option separately (K independent searches)
  with a one-hidden-layer MLP on the features of Eq. (7)'s psi (positions,
  relative position, velocities), the original's ball-option setup; the K
  trained MLPs are stacked into an ``OptionSetPolicy``.

Compiled programs are memoised per option-MDP structure (base env, config,
K, number of actions): the option MDP's arrays are passed as arguments, so a
second call with equal structure (another seed, a warm start, the HyPE loop
revisiting a stage) does not recompile.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Box, Environment
from hypejax import hierarchy as hier
from hypejax.es_policy import ESConfig, make_es_train
from hypejax.hierarchy import Hierarchy
from hypejax.option_env import OptionEnv, OptionEnvConfig, OptionEnvParams
from hypejax.perception import Perception
from hypejax.networks import (
    MeanEmbeddingPolicy,
    MLPPolicy,
    ESOptionMLP,
    OptionSetPolicy,
    feature_indices,
)
from hypejax.ppo import PPOConfig, check_finite, make_train
from hypejax.proposal import Hypotheses

__all__ = [
    "EvaluationConfig",
    "CausalResult",
    "EvaluationResult",
    "PolicyClass",
    "controlled_inputs",
    "causal_test",
    "weak_options",
    "purity",
    "learn_option_set",
    "measure_options",
    "LEARNERS",
    "BRAX_DEFAULTS",
    "brax_arguments",
    "clear_programs",
]

LEARNERS = ("ppo", "es", "brax-ars", "brax-es", "brax-ppo")
# brax's trainer behind each brax learner and its default arguments (each
# option's search; games of es.episode_length steps; brax's evaluation games
# count as frames). EvaluationConfig.brax overrides them by name.
BRAX_AGENTS = {"brax-ars": "ars", "brax-es": "es", "brax-ppo": "ppo"}
BRAX_DEFAULTS = {
    "brax-ars": (("num_timesteps", 20_000), ("number_of_directions", 8), ("top_directions", 4),
                 ("step_size", 0.02), ("exploration_noise_std", 0.1), ("num_evals", 2), ("num_eval_envs", 4)),
    "brax-es": (("num_timesteps", 20_000), ("population_size", 8), ("learning_rate", 0.1),
                ("perturbation_std", 0.5), ("num_evals", 2), ("num_eval_envs", 4)),
    "brax-ppo": (("num_timesteps", 20_000), ("num_envs", 8), ("unroll_length", 25), ("batch_size", 8),
                 ("num_minibatches", 4), ("num_updates_per_batch", 4), ("learning_rate", 3e-3),
                 ("entropy_cost", 1e-2), ("discounting", 0.97), ("num_evals", 2), ("num_eval_envs", 4)),
}
# Arguments the option learner sets itself.
_BRAX_RESERVED = ("environment", "episode_length", "seed", "progress_fn", "network_factory", "eval_env")
NETWORKS = ("mean_embedding", "mlp")
ES_FITNESS = ("reward", "margin")


def _check_inputs_spec(inputs: Any, what: str) -> None:
    if inputs is None or inputs == "controlled":
        return
    if isinstance(inputs, str) or not isinstance(inputs, tuple):
        raise ValueError(f"{what} must be None, 'controlled' or a tuple of feature names, got {inputs!r}")
    try:
        feature_indices(inputs)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None


@dataclasses.dataclass(frozen=True)
class PolicyClass:
    """One rung of the CMA-ES learner's Occam order (``EvaluationConfig.es_ladder``).

    Attributes:
      inputs: the policy's inputs (as ``EvaluationConfig.es_inputs``:
        ``"controlled"``, a tuple of feature names, or None for all).
      hidden: tanh hidden units; 0 is a linear policy (logits = W x + b).
      max_frames: CMA-ES budget of experienced env steps for this class
        (0: none, ``es.num_generations`` decides).
    """

    inputs: Any = "controlled"
    hidden: int = 0
    max_frames: int = 10_000

    def __post_init__(self):
        _check_inputs_spec(self.inputs, "PolicyClass.inputs")
        for f in ("hidden", "max_frames"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"PolicyClass.{f} must be an int >= 0, got {v!r}")


def controlled_inputs(hierarchy: Hierarchy, tol: float = 0.5) -> tuple[str, ...]:
    """The source-target offset along the directions the source can be moved:
    ``"relative.row"`` / ``"relative.col"`` for each axis along which some
    hypothesis of the hierarchy's top level (the source's options) displaces
    the source by more than ``tol`` px; ``("relative",)`` when the hierarchy
    is empty (primitive actions: no learned motion to read) or no axis
    qualifies. Breakout's paddle options move it only along columns, so a
    ball option over them sees ``("relative.col",)``."""
    if not hierarchy.depth:
        return ("relative",)
    means = np.abs(np.asarray(hierarchy.levels[-1].hypotheses.means, np.float64))
    if means.ndim != 2 or means.shape[1] != 2:
        return ("relative",)
    axes = [name for c, name in enumerate(("row", "col")) if means[:, c].max(initial=0.0) > tol]
    if len(axes) != 1:
        return ("relative",)
    return (f"relative.{axes[0]}",)


# ------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """Static configuration of :func:`learn_option_set`.

    Attributes:
      learner: ``"ppo"`` (actor-critic, all K options trained together) or
        ``"es"`` (CMA-ES, one search per option), or one of brax's trainers,
        one run per option on that option's MDP through
        :class:`envs.brax_env.BraxEnv` (the ``brax`` extra): ``"brax-ars"``
        (Augmented Random Search: a linear argmax policy, so every policy
        class tried must have ``hidden=0``), ``"brax-es"`` (brax's evolution
        strategy) or ``"brax-ppo"`` (brax's PPO), both with a categorical
        policy of the policy class's shape (``es.hidden`` tanh units or
        linear) and measured sampling it, as they trained. Their learned
        policies become the same ``ESOptionMLP`` heads CMA-ES learns.
      ppo, es: the learners' configurations (``es.hidden`` is the MLP width).
      option_env: the option MDP (switching period, E / C factors of Eq. 6).
      eps_causal: Eq. (8) threshold, in intrinsic reward per env step (>= 0:
        a learned option must do at least as well as random ones).
      brax: keyword arguments of a brax learner's trainer
        (``brax.training.agents.<ars|es|ppo>.train``), a tuple of pairs that
        override :data:`BRAX_DEFAULTS` (its frame budget is
        ``num_timesteps``; ``es.max_frames`` is CMA-ES's).
      causal_test: False confirms every option with a finite measurement,
        skipping Eq. (8) (an ablation of the test; also how the loop's tests
        force a level to be added).
      retry_failed: rounds in which the hypotheses whose options fail Eq.
        (8) are learned again, alone, from a fresh start (round r: key
        ``fold_in(key, r)``) with the same budget per option
        (``scaled(failed / K)``); their heads and measurements replace the
        failed ones; the rounds end once nothing fails (nor is weak). A
        head can fail because it never met its first interaction in its
        share of the budget (one push direction of the pusher's block in ~1
        run of 10), not because its hypothesis is wrong.
      retry_weak: with ``retry_failed``, the options that passed Eq. (8)
        with a margin below ``retry_weak`` times the median margin of those
        that passed (:func:`weak_options`, on the set as merged so far) are
        learned again alone in each round, with the failed ones; a weak
        option keeps its retry only where the retry measures a higher
        margin. A head can pass Eq. (8) at a fraction of its siblings' rate
        (the pusher's push heads, RESULTS.md): unlucky in its share of the
        budget, as a failed one is. 0: off.
      eval_envs: environments run in parallel to measure the options.
      eval_steps: env steps per environment (the same for the random policy).
      eval_greedy: measure the learned option with argmax actions instead of
        sampling its softmax (always argmax for CMA-ES with ``es.greedy``,
        the policy it optimised).
      network: PPO policy of each option: ``"mean_embedding"`` (Eq. 7) or
        ``"mlp"``.
      embed_dim: N of Eq. (7) (the paper's pusher: 4096).
      es_inputs: inputs of the CMA-ES policy: names of ``object_features``
        rows or scalars (``hypejax.networks.feature_indices``, e.g.
        ``"relative"`` or ``"relative.col"``), ``"controlled"`` (the
        source-target offset along the directions the source's options move
        it, :func:`controlled_inputs`), or None: all. The original ball option
        saw the ball-paddle offset and the ball's velocity.
      es_select: which CMA-ES parameters become the option: ``"best"`` (the
        best candidate ever evaluated: chosen on one noisy episode, so
        optimistic) or ``"mean"`` (the search distribution's mean).
      es_fitness: what a CMA-ES candidate is scored on: ``"reward"``, the
        intrinsic reward of Eq. (6) summed over its episodes, or
        ``"margin"``, the same with each rewarded interaction weighted by how
        far inside the proximity region it happened along the source's
        directions of motion (see ``_FixedOption``). The causal test (Eq. 8)
        always measures the plain Eq. (6) reward.
      es_ladder: an Occam order over policy classes (:class:`PolicyClass`,
        simplest first): each is searched on its own frame budget and the
        first whose options all pass Eq. (8) is kept (else the one with the
        most passing options, the simplest on ties). Empty: one class from
        ``es`` (``hidden``, ``max_frames``) and ``es_inputs``.
      mlp_hidden: hidden widths of the ``"mlp"`` network.
      duration, interrupt: static execution settings of the returned
        :class:`~hypejax.hierarchy.OptionSet` when it is used as a lower level
        or as the top. The option MDP is learned holding each choice
        ``duration`` steps too, and with ``interrupt`` ending a hold when the
        held lower option reaches its termination set (``OptionEnvConfig.hold``
        and ``interrupt``, which stay at their defaults here): a semi-MDP step
        of up to ``duration`` base steps. Frames count the base steps run.
      seeds: PPO only: independent runs of the learner (each its own key and
        initial parameters) trained together in one vmapped program. Each is
        measured on the same selection episodes (``eval_envs`` x
        ``eval_steps``, common random numbers) and the run whose options earn
        the highest mean reward per env step over the K heads is kept; the
        causal test then measures it on fresh episodes, so the kept run's
        test carries no selection bias. Every run's training and selection
        steps are charged. For an option set whose PPO runs end far apart
        from key to key; 1 = a single run.
      race: with ``seeds`` > 1 and ``ppo.stop_return``, the runs race to the
        stop test: all of them stop after the first update at which any
        passes it (``make_train``'s ``race_axis``), and the first to pass is
        kept without selection episodes (the lowest index where several
        pass at once). Where none passes within the budget, the best on the
        selection episodes is kept, as without ``race``. N runs cost N times
        the winner's steps: for a learner whose run either reaches its stop
        or stays below it for the whole budget, one run's miss is then
        covered in the same steps instead of a second try afterwards.
      name: label of the option set (error messages, reports).
    """

    learner: str = "ppo"
    ppo: PPOConfig = PPOConfig()
    es: ESConfig = ESConfig()
    option_env: OptionEnvConfig = OptionEnvConfig()
    eps_causal: float = 0.05
    causal_test: bool = True
    retry_failed: int = 0
    retry_weak: float = 0.0
    brax: tuple = ()
    eval_envs: int = 8
    eval_steps: int = 200
    eval_greedy: bool = False
    network: str = "mean_embedding"
    embed_dim: int = 128
    mlp_hidden: tuple = (64, 64)
    es_inputs: tuple | None = None
    es_select: str = "best"
    es_fitness: str = "reward"
    es_ladder: tuple = ()
    duration: int = 1
    interrupt: bool = False
    seeds: int = 1
    race: bool = False
    name: str = "options"

    def __post_init__(self):
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        if self.network not in NETWORKS:
            raise ValueError(f"network must be one of {NETWORKS}, got {self.network!r}")
        if not isinstance(self.ppo, PPOConfig):
            raise TypeError(f"ppo must be a PPOConfig, got {type(self.ppo).__name__}")
        if not isinstance(self.es, ESConfig):
            raise TypeError(f"es must be an ESConfig, got {type(self.es).__name__}")
        if not isinstance(self.option_env, OptionEnvConfig):
            raise TypeError(
                f"option_env must be an OptionEnvConfig, got {type(self.option_env).__name__}"
            )
        if self.option_env.hold != 1:
            raise ValueError("EvaluationConfig: set duration, not option_env.hold: the options are learned "
                             f"holding their choices as long as they run (got option_env.hold="
                             f"{self.option_env.hold})")
        if self.option_env.interrupt:
            raise ValueError("EvaluationConfig: set interrupt, not option_env.interrupt: the options are learned "
                             "as they run")
        if not (isinstance(self.retry_failed, (int, np.integer)) and not isinstance(self.retry_failed, bool)
                and self.retry_failed >= 0):
            raise ValueError(f"EvaluationConfig.retry_failed must be an int >= 0, got {self.retry_failed!r}")
        if not (isinstance(self.retry_weak, (int, float, np.floating)) and not isinstance(self.retry_weak, bool)
                and 0.0 <= self.retry_weak < 1.0):
            raise ValueError(f"EvaluationConfig.retry_weak must be a number in [0, 1), got {self.retry_weak!r}")
        if self.retry_weak and not self.retry_failed:
            raise ValueError("EvaluationConfig.retry_weak learns weak options again as a retry: it needs "
                             f"retry_failed >= 1 (got retry_failed={self.retry_failed})")
        for f in ("eval_envs", "eval_steps", "embed_dim", "duration", "seeds"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"EvaluationConfig.{f} must be a positive int, got {v!r}")
        if self.seeds > 1 and self.learner != "ppo":
            raise ValueError(f"EvaluationConfig.seeds > 1 runs PPO several times in one vmapped program; "
                             f"learner {self.learner!r} does not (got seeds={self.seeds})")
        if not isinstance(self.race, (bool, np.bool_)):
            raise TypeError(f"EvaluationConfig.race must be a bool, got {self.race!r}")
        if self.race and (self.seeds < 2 or self.learner != "ppo" or self.ppo.stop_return is None):
            raise ValueError("EvaluationConfig.race races PPO runs to ppo.stop_return: it needs learner 'ppo', "
                             f"seeds >= 2 and ppo.stop_return set (got learner={self.learner!r}, "
                             f"seeds={self.seeds}, stop_return={self.ppo.stop_return!r})")
        if not (isinstance(self.mlp_hidden, tuple) and all(
                isinstance(w, (int, np.integer)) and not isinstance(w, bool) and w >= 1 for w in self.mlp_hidden)):
            raise ValueError(f"EvaluationConfig.mlp_hidden must be a tuple of layer widths >= 1, got "
                             f"{self.mlp_hidden!r}")
        if not (isinstance(self.brax, tuple) and all(isinstance(kv, tuple) and len(kv) == 2
                                                     and isinstance(kv[0], str) for kv in self.brax)):
            raise TypeError(f"EvaluationConfig.brax must be a tuple of (name, value) pairs, got {self.brax!r}")
        if self.brax and self.learner not in BRAX_AGENTS:
            raise ValueError(f"EvaluationConfig.brax sets a brax learner's arguments, but learner is "
                             f"{self.learner!r} (one of {tuple(BRAX_AGENTS)} reads it)")
        reserved = sorted({k for k, _ in self.brax} & set(_BRAX_RESERVED))
        if reserved:
            raise ValueError(f"EvaluationConfig.brax: {reserved} are set by the option learner (episode_length: "
                             "es.episode_length; seed: from the key)")
        if dict(self.brax).get("normalize_observations", False):
            raise ValueError("EvaluationConfig.brax: normalize_observations=True is not supported (the learned "
                             "policy becomes an ESOptionMLP head, which sees the raw features)")
        if self.learner == "brax-ars":
            hidden = [self.es.hidden] + [r.hidden for r in self.es_ladder]
            if any(h != 0 for h in hidden):
                raise ValueError("learner 'brax-ars' learns a linear policy: es.hidden and every es_ladder "
                                 f"class must have hidden=0, got {hidden}")
        if self.es_fitness not in ES_FITNESS:
            raise ValueError(f"es_fitness must be one of {ES_FITNESS}, got {self.es_fitness!r}")
        if not isinstance(self.es_ladder, tuple) or not all(isinstance(r, PolicyClass) for r in self.es_ladder):
            raise TypeError(f"es_ladder must be a tuple of PolicyClass, got {self.es_ladder!r}")
        if self.es_select not in ("best", "mean"):
            raise ValueError(f"es_select must be 'best' or 'mean', got {self.es_select!r}")
        _check_inputs_spec(self.es_inputs, "es_inputs")
        if not (np.isfinite(self.eps_causal) and self.eps_causal >= 0):
            raise ValueError(f"EvaluationConfig.eps_causal must be a finite number >= 0, got {self.eps_causal!r} "
                             "(a negative threshold confirms options worse than random; to skip the causal test "
                             "set causal_test=False)")
        if not isinstance(self.causal_test, (bool, np.bool_)):
            raise TypeError(f"EvaluationConfig.causal_test must be a bool, got {self.causal_test!r}")

    def scaled(self, factor: float) -> "EvaluationConfig":
        """The same learner with ``factor`` times its training budget (env
        frames): PPO's ``total_timesteps``, CMA-ES's ``max_frames`` (its
        ``num_generations`` where ``max_frames`` is 0, no budget; every
        ``es_ladder`` class's ``max_frames``), a brax learner's
        ``num_timesteps``; the causal test's rollouts are unchanged."""
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"EvaluationConfig.scaled: factor must be a finite number > 0, got {factor!r}")
        grow = lambda n: max(int(round(n * factor)), 1)
        brax = self.brax
        if self.learner in BRAX_AGENTS:
            brax = tuple((k, v) for k, v in self.brax if k != "num_timesteps") + (
                ("num_timesteps", grow(brax_arguments(self)["num_timesteps"])),)
        return dataclasses.replace(
            self, ppo=dataclasses.replace(self.ppo, total_timesteps=grow(self.ppo.total_timesteps)),
            es=(dataclasses.replace(self.es, max_frames=grow(self.es.max_frames)) if self.es.max_frames
                else dataclasses.replace(self.es, num_generations=grow(self.es.num_generations))),
            es_ladder=tuple(dataclasses.replace(r, max_frames=grow(r.max_frames)) for r in self.es_ladder),
            brax=brax)


# ------------------------------------------------------------------ causal test
@struct.dataclass
class CausalResult:
    """Eq. (8) for K options (leading axis K).

    learned, random: float32[K] mean intrinsic reward per step of option k
      under pi_k and under the random policy; diff = learned - random;
      passed: bool[K] diff >= eps_causal; confirmed: bool[] any(passed);
      eps_causal: float32[] the threshold used.
    """

    learned: jax.Array
    random: jax.Array
    diff: jax.Array
    passed: jax.Array
    confirmed: jax.Array
    eps_causal: jax.Array


def weak_options(causal: CausalResult, ratio: float) -> np.ndarray:
    """Indices (int64[W], ascending) of the options that passed Eq. (8) but
    whose margin ``learned - random`` is below ``ratio`` times the median
    margin of the options that passed: heads of one set that learned far
    less than their siblings. Empty for ``ratio`` 0 or fewer than two
    passing options (a lone head has no siblings to be measured against)."""
    passed = np.asarray(causal.passed)
    diff = np.asarray(causal.diff, np.float64)
    if ratio <= 0 or passed.sum() < 2:
        return np.zeros(0, np.int64)
    return np.flatnonzero(passed & (diff < ratio * np.median(diff[passed])))


def purity(cross: Any) -> np.ndarray:
    """Share of the hypothesised effects an option causes that are its own:
    ``cross[k, k] / sum_j cross[k, j]`` (float64[K]) for the ``cross`` matrix
    of :func:`measure_options`; 1 for an option that causes none (nothing of
    another's), NaN for a row not measured (a head learned again by
    ``retry_failed``: its retry's test knows only the retried hypotheses).
    Eq. (8) does not look at it: a head can pass while causing a sibling's
    effect, e.g. pushing the block back the way it came, a good share of
    the time."""
    cross = np.asarray(cross, np.float64)
    if cross.ndim != 2 or cross.shape[0] != cross.shape[1]:
        raise ValueError(f"cross must have shape [K, K], got {cross.shape}")
    total = cross.sum(axis=1)
    own = np.diag(cross) / np.where(total > 0, total, 1.0)
    return np.where(np.isnan(total), np.nan, np.where(total > 0, own, 1.0))


def causal_test(learned: Any, random: Any, eps_causal: Any) -> CausalResult:
    """Eq. (8): option k is confirmed when E[g|pi_k] - E[g|random] >= eps_causal.

    Args:
      learned: float[K] mean intrinsic reward (per step) of each learned option.
      random: float[K] the same measure under the random policy.
      eps_causal: scalar threshold (same units).

    Jittable. Non-finite measurements never pass.
    """
    learned = jnp.asarray(learned, jnp.float32)
    random = jnp.asarray(random, jnp.float32)
    if learned.ndim != 1 or random.shape != learned.shape:
        raise ValueError(
            f"learned and random must both have shape [K]; got {learned.shape} and {random.shape}"
        )
    eps = jnp.asarray(eps_causal, jnp.float32)
    if eps.shape != ():
        raise ValueError(f"eps_causal must be a scalar, got shape {eps.shape}")
    diff = learned - random
    passed = jnp.isfinite(diff) & (diff >= eps)
    return CausalResult(
        learned=learned, random=random, diff=diff, passed=passed,
        confirmed=jnp.any(passed), eps_causal=eps,
    )


def _threshold(config: EvaluationConfig) -> float:
    """Eq. (8)'s threshold; -inf when the test is switched off."""
    return float(config.eps_causal) if config.causal_test else -np.inf


# ------------------------------------------------------------------ fixed-option env
@struct.dataclass
class _FixedParams:
    inner: OptionEnvParams
    k: jax.Array


class _FixedOption(Environment):
    """An :class:`OptionEnv` whose active option is always ``params.k`` (no
    random switching): the MDP of one option, trained alone by CMA-ES.
    ``features_only`` drops the one-hot prefix of the observation. With
    ``margin`` the reward of an interaction is scaled by how far inside the
    proximity region of Eq. (2) it happened, ``1 - ||tar_t - src_t|| /
    eps_prox`` (clipped to [0, 1]; 1 for an abstract source): of two
    policies that cause the hypothesised effect equally often, the one that
    causes it with room to spare scores higher. The offset is projected on
    the directions the hierarchy's top-level hypotheses move the source."""

    params_cls = _FixedParams
    env_name = "FixedOption"

    def __init__(self, inner: OptionEnv, k: Any = 0, features_only: bool = False, margin: bool = False):
        super().__init__(obs_kind="state")
        self.inner = inner
        self.features_only = features_only
        self.margin = margin
        self.state_cls = inner.state_cls
        self._default = _FixedParams(inner.default_params, jnp.int32(k))

    __hash__ = object.__hash__

    def __eq__(self, other: object) -> bool:
        return self is other

    @property
    def default_params(self):
        return self._default

    @property
    def num_actions(self) -> int:
        return self.inner.num_actions

    def state_space(self, params):
        n = self.inner.obs_size - (self.inner.num_options if self.features_only else 0)
        return Box(-jnp.inf, jnp.inf, (n,), jnp.float32)

    def _fix(self, state, params):
        return state.replace(k=jnp.asarray(params.k, jnp.int32), k_steps=jnp.int32(0))

    def reset_env(self, key, params):
        return self._fix(self.inner.reset_env(key, params.inner), params)

    def step_env(self, key, state, action, params):
        s, r, term, trunc, info = self.inner.step_env(key, self._fix(state, params), action, params.inner)
        if self.margin and not params.inner.source.abstract:
            # s.prev_src / s.prev_tar are the positions the reward was judged at.
            rel = s.prev_tar - s.prev_src
            if params.inner.hierarchy.depth:
                # Only the offset the source's options can change is a margin
                # (Breakout: the ball's height above the paddle is not).
                M = params.inner.hierarchy.levels[-1].hypotheses.means
                rel = (jnp.linalg.pinv(M) @ M) @ rel
            r = r * jnp.clip(1.0 - jnp.linalg.norm(rel) / self.inner.config.eps_prox, 0.0, 1.0)
        return self._fix(s, params), r, term, trunc, info

    def state_obs(self, state, params):
        obs = self.inner.state_obs(self._fix(state, params), params.inner)
        return obs[self.inner.num_options:] if self.features_only else obs


# ------------------------------------------------------------------ results
@struct.dataclass
class EvaluationResult:
    """Output of :func:`learn_option_set`.

    option_set: the confirmed options only (an ``OptionSet`` ready for
      ``Hierarchy.add``), or None when none passed / nothing was learned.
    trained: all K trained options (``OptionSet``), or None without hypotheses.
    causal: :class:`CausalResult` (float32[K] arrays; K = 0 without hypotheses).
    hit_learned, hit_random: float32[K] fraction of steps whose target
      displacement lay in beta_k (Eq. 5, B_k alone) under pi_k / random.
    metrics: dict of per-update arrays (PPO: [num_updates]; ES: [K, generations]).
    extrinsic_learned, steps_learned: float32[K], the base env's reward summed
      over the causal test's steps under pi_k with option k active, and their
      number (the loop's stop rule can read them: no extra frames).
    hit_cross: float32[K, K], the causal test's ``cross`` matrix under the
      learned policy (:func:`measure_options`): ``hit_cross[k, j]`` the
      fraction of k's steps with B_j; its rows' :func:`purity` is in
      :meth:`summary`.
    frames: static int, every env frame used: training + evaluation.
    train_frames, eval_frames: static ints, the two parts of ``frames``.
    wall_time: static float, seconds.
    reason: static str, why ``option_set`` is None ("" otherwise).
    name: static label.
    ladder: static, CMA-ES only: per policy class tried (in the Occam order
      of ``EvaluationConfig.es_ladder``) a tuple of (field, value) pairs:
      ``inputs``, ``hidden``, ``train_frames``, ``learned`` (Eq. 8's
      E[g | pi_k]) and ``passed`` (options that passed); the last one tried
      is the one returned unless an earlier one passed more options. With
      ``retry_failed``, one more entry per retry: ``retried`` (the option
      indices learned again), ``train_frames``, ``learned``, ``passed``,
      and with weak options (``retry_weak``) ``weak`` (their indices) and
      ``kept`` (the indices whose retry replaced them, failed ones included).
    seed_scores: static, PPO with ``EvaluationConfig.seeds`` > 1: each run's
      selection score (mean reward per env step over the K heads); ``()``
      for a single run.
    seed_kept: static int, the index of the run kept (its highest score).
    seed_won: static bool, ``EvaluationConfig.race`` with a winner: then
      ``seed_scores`` holds the update at which each run passed the stop
      test (-1: it did not) and ``seed_kept`` is the first to pass.
    """

    option_set: Any
    trained: Any
    causal: CausalResult
    hit_learned: jax.Array
    hit_random: jax.Array
    metrics: dict
    extrinsic_learned: Any = None
    steps_learned: Any = None
    hit_cross: Any = None
    frames: int = struct.field(pytree_node=False, default=0)
    train_frames: int = struct.field(pytree_node=False, default=0)
    eval_frames: int = struct.field(pytree_node=False, default=0)
    wall_time: float = struct.field(pytree_node=False, default=0.0)
    reason: str = struct.field(pytree_node=False, default="")
    name: str = struct.field(pytree_node=False, default="")
    ladder: tuple = struct.field(pytree_node=False, default=())
    seed_scores: tuple = struct.field(pytree_node=False, default=())
    seed_kept: int = struct.field(pytree_node=False, default=0)
    seed_won: bool = struct.field(pytree_node=False, default=False)

    def summary(self) -> dict[str, Any]:
        """Host-side dict of the figures (lists of floats)."""
        return {
            "name": self.name,
            "num_hypotheses": int(self.causal.learned.shape[0]),
            "num_confirmed": int(np.asarray(self.causal.passed).sum()),
            "learned": np.asarray(self.causal.learned).round(4).tolist(),
            "random": np.asarray(self.causal.random).round(4).tolist(),
            "passed": np.asarray(self.causal.passed).tolist(),
            "hit_learned": np.asarray(self.hit_learned).round(4).tolist(),
            "hit_random": np.asarray(self.hit_random).round(4).tolist(),
            "purity": ([] if self.hit_cross is None else
                       [None if np.isnan(p) else p for p in purity(self.hit_cross).round(4).tolist()]),
            "frames": self.frames,
            "train_frames": self.train_frames,
            "eval_frames": self.eval_frames,
            "wall_time_s": round(self.wall_time, 2),
            "reason": self.reason,
            "ladder": [dict(r) for r in self.ladder],
        }


def _empty_result(name: str, reason: str) -> EvaluationResult:
    z = jnp.zeros((0,), jnp.float32)
    return EvaluationResult(
        option_set=None, trained=None,
        causal=causal_test(z, z, 0.0), hit_learned=z, hit_random=z, metrics={},
        extrinsic_learned=z, steps_learned=z, hit_cross=jnp.zeros((0, 0), jnp.float32),
        frames=0, train_frames=0, eval_frames=0, wall_time=0.0, reason=reason, name=name,
    )


# ------------------------------------------------------------------ measuring
def measure_options(
    key: jax.Array,
    oenv: OptionEnv,
    oparams: OptionEnvParams,
    policy: nn.Module | None,
    params: Any,
    num_envs: int,
    num_steps: int,
    greedy: bool = False,
    use_random: Any = None,
    return_extrinsic: bool = False,
    return_cross: bool = False,
) -> tuple[jax.Array, ...]:
    """Mean intrinsic reward per step and hit rate of each option k.

    ``num_envs`` copies of the option MDP run ``num_steps`` steps each, the
    active option changed every ``switch_every`` steps as in training
    (holding one option for a whole episode would measure mostly the time
    spent stuck against a wall once its displacement is done), but in a
    stratified order instead of training's random draws: copy i's j-th
    segment runs option ``(i + j) mod K``, so every option is measured on as
    many segments as the others (random draws left an option of 4 unmeasured
    in 8 segments one time in ten, and its estimate as noisy as its share
    was small). The reward of each step is credited to the option that was
    active.
    ``policy`` (``apply(params, [one_hot(k), psi]) -> (logits, value)``)
    chooses the actions; ``policy=None`` is the uniform random policy over
    ``oenv.num_actions`` (the source's options), and so is a (traced) bool
    ``use_random=True``, which lets one compiled program measure both. Returns ``(reward float32[K],
    hit float32[K])``: per-step means over the steps where k was active;
    ``hit`` is the fraction with B_k = 1 (Eq. 5, without the E and C factors).
    With ``return_extrinsic`` also ``extrinsic float32[K]``, the base env's
    reward summed over the steps where k was active, and ``steps
    float32[K]``, their number (the same rollouts: no extra env steps).
    With ``return_cross`` also ``cross float32[K, K]``: ``cross[k, j]`` the
    fraction of k's env steps with B_j = 1, the effect of every hypothesis
    while k was active (its diagonal is ``hit``; see :func:`purity`).
    Uses ``num_envs * num_steps`` steps of the option MDP, each
    ``oenv.config.hold`` env steps or fewer; the means are per env step.
    """
    n_act = oenv.num_actions
    K = oenv.num_options

    def one(key, i):
        k_reset, k_run = jax.random.split(key)
        obs, state = oenv.reset(k_reset, oparams)

        def body(carry, key):
            obs, state, seg = carry
            # The env starts a segment (k_steps == 0, also after an auto-reset);
            # its own draw of k is replaced by the stratified one.
            seg = seg + (state.k_steps == 0).astype(jnp.int32)
            k = ((i + seg) % K).astype(jnp.int32)
            state = state.replace(k=k)
            obs = obs.at[:K].set(jax.nn.one_hot(k, K, dtype=obs.dtype))
            k_act, k_env = jax.random.split(key)
            k_act, k_rnd = jax.random.split(k_act)
            a = jax.random.randint(k_rnd, (), 0, n_act, dtype=jnp.int32)
            if policy is not None:
                logits, _ = policy.apply(params, obs)
                a_pi = jnp.argmax(logits) if greedy else jax.random.categorical(k_act, logits)
                a_pi = a_pi.astype(jnp.int32)
                a = a_pi if use_random is None else jnp.where(use_random, a, a_pi)
            obs, state, r, _, _, info = oenv.step(k_env, state, a, oparams)
            onehot = jax.nn.one_hot(info["option"], K, dtype=jnp.float32)
            hit = info["hit_count"][info["option"]]
            ext = onehot * info["extrinsic_reward"]
            n = onehot * info["env_steps"].astype(jnp.float32)
            out = (onehot * r, onehot * hit, n, ext)
            if return_cross:
                out += (onehot[:, None] * info["hit_count"][None, :],)
            return (obs, state, seg), out

        _, out = jax.lax.scan(body, (obs, state, jnp.int32(-1)), jax.random.split(k_run, num_steps))
        return jax.tree.map(lambda x: x.sum(axis=0), out)

    r, h, n, ext, *cross = jax.vmap(one)(jax.random.split(key, num_envs), jnp.arange(num_envs, dtype=jnp.int32))
    steps = n.sum(axis=0)
    n = jnp.maximum(steps, 1.0)
    out = (r.sum(axis=0) / n, h.sum(axis=0) / n)
    if return_extrinsic:
        out += (ext.sum(axis=0), steps)
    if return_cross:
        out += (cross[0].sum(axis=0) / n[:, None],)
    return out


# ------------------------------------------------------------------ learning
def _ppo_network(config: EvaluationConfig, num_options: int, num_actions: int) -> OptionSetPolicy:
    if config.network == "mean_embedding":
        head = MeanEmbeddingPolicy(num_actions=num_actions, embed_dim=config.embed_dim)
    else:
        head = MLPPolicy(num_actions=num_actions, hidden=tuple(config.mlp_hidden))
    return OptionSetPolicy(num_options=num_options, policy=head)


def clear_programs() -> None:
    """Forget the compiled option-learning programs (they are keyed by env
    objects, so a run on new ones never reuses them)."""
    _programs.cache_clear()


def _program_config(config: EvaluationConfig, **fields: Any) -> EvaluationConfig:
    """``config`` as :func:`_programs` sees it: the fields that only steer
    :func:`learn_option_set` around its programs (the causal test, the retry
    rounds, the name, the vmapped seeds) are normalised, so that configs that
    differ only there share one compiled program instead of compiling it again."""
    return dataclasses.replace(config, name="", seeds=1, race=False, eps_causal=0.0, causal_test=True,
                               retry_failed=0, retry_weak=0.0, **fields)


@functools.lru_cache(maxsize=16)
def _programs(env: Environment, config: EvaluationConfig, oenv_key: "_OEnvKey") -> dict:
    """Jitted training and measuring programs of one option-MDP *shape*.

    The option MDP's arrays (hierarchy below, hypotheses, perception) are
    arguments, not constants, so repeated calls with equal static structure
    (same env, config and K) reuse the compiled code. Memoised (a cache of
    pure functions; it holds no results). ``oenv_key`` wraps the OptionEnv
    built by the first caller; later callers pass their own params.
    """
    oenv = oenv_key.oenv
    K, A = oenv.num_options, oenv.num_actions
    progs: dict[str, Any] = {}
    if config.learner == "ppo":
        net = _ppo_network(config, K, A)

        def ppo(key, oparams, init_params):
            return make_train(config.ppo, oenv, oparams, net)(key, None, init_params)

        progs["train"] = jax.jit(ppo)
        # EvaluationConfig.seeds: independent runs in one program (compiled on first use).
        progs["train_seeds"] = jax.jit(jax.vmap(ppo, in_axes=(0, None, 0)))
        if config.ppo.stop_return is not None:
            # EvaluationConfig.race: the same runs, all stopped by the first to pass.
            def race(key, oparams, init_params):
                return make_train(config.ppo, oenv, oparams, net, race_axis="race")(key, None, init_params)

            progs["train_race"] = jax.jit(jax.vmap(race, in_axes=(0, None, 0), axis_name="race"))
    else:
        net = OptionSetPolicy(num_options=K, policy=ESOptionMLP(num_actions=A, hidden=config.es.hidden,
                                                                  inputs=config.es_inputs))
        head = net.policy
        fixed = _FixedOption(oenv, features_only=True, margin=config.es_fitness == "margin")

        def es(key, oparams, k):
            return make_es_train(config.es, fixed, _FixedParams(oparams, k), head)(key)

        progs["train"] = jax.jit(es)
    progs["net"] = net
    # CMA-ES optimised the argmax policy: measure what it optimised.
    greedy = config.eval_greedy or (config.learner == "es" and config.es.greedy) or config.learner == "brax-ars"

    def measure(key, oparams, params, use_random):
        return measure_options(
            key, oenv, oparams, net, params, config.eval_envs, config.eval_steps, greedy, use_random,
            return_extrinsic=True, return_cross=True,
        )

    progs["measure"] = jax.jit(measure)
    progs["measure_seeds"] = jax.jit(jax.vmap(measure, in_axes=(None, None, 0, None)))
    return progs


class _OEnvKey:
    """Hashable handle on an OptionEnv by its static structure (base env,
    config, K, actions), so equal structures share compiled programs."""

    def __init__(self, oenv: OptionEnv):
        self.oenv = oenv
        self.key = (oenv.base_env, oenv.config, oenv.num_options, oenv.num_actions)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _OEnvKey) and self.key == other.key


def learn_option_set(
    key: jax.Array,
    env: Environment,
    env_params: Any,
    hierarchy: Hierarchy,
    source: Perception,
    target: Perception,
    hypotheses: Hypotheses,
    config: EvaluationConfig = EvaluationConfig(),
    init_params: Any = None,
) -> EvaluationResult:
    """Learn and test the K options of ``hypotheses`` (Sec. III.C).

    Args:
      key: PRNG key (results are deterministic per key).
      env, env_params: the base environment (``envs.make``).
      hierarchy: the fixed options below; the new options choose among its
        top level (primitive actions for an empty hierarchy).
      source, target: perception of the two objects.
      hypotheses: K >= 0 proposed displacements (Eq. 5). K = 0 returns a
        result with ``option_set=None`` and ``reason`` = the proposal's reason.
      config: :class:`EvaluationConfig`.
      init_params: optional PPO initial parameters (warm start).

    Returns:
      :class:`EvaluationResult`. ``frames`` counts every env step: training
      (PPO updates x batch, or every CMA-ES rollout step) plus the
      ``2 * eval_envs * eval_steps`` measuring steps (learned and random).

    Raises:
      hypejax.ppo.NonFiniteLossError naming the option set when a loss (PPO)
      or a fitness (CMA-ES) became NaN/inf; TypeError/ValueError on bad input.
    """
    if not isinstance(config, EvaluationConfig):
        raise TypeError(f"config must be an EvaluationConfig, got {type(config).__name__}")
    if not isinstance(hypotheses, Hypotheses):
        raise TypeError(f"hypotheses must be a Hypotheses, got {type(hypotheses).__name__}")
    if not isinstance(hierarchy, Hierarchy):
        raise TypeError(f"hierarchy must be a Hierarchy, got {type(hierarchy).__name__}")
    if not isinstance(source, Perception) or not isinstance(target, Perception):
        raise TypeError("source and target must be hypejax.perception.Perception objects")
    if hypotheses.num == 0:
        reason = hypotheses.reason or "no hypotheses were proposed"
        return _empty_result(config.name, f"option set {config.name!r}: nothing to learn: {reason}")
    want_d = 1 if config.option_env.reward_source == "extrinsic" else 2
    if hypotheses.means.shape[-1] != want_d:
        kind = "1-D reward changes" if want_d == 1 else "2-D displacements"
        raise ValueError(
            f"option set {config.name!r}: hypotheses must be {kind} (reward_source="
            f"{config.option_env.reward_source!r}), got D={hypotheses.means.shape[-1]}"
        )
    t0 = time.perf_counter()
    env_params = env.default_params if env_params is None else env_params
    oparams = OptionEnvParams(
        base=env_params, hierarchy=hierarchy, source=source, target=target, hypotheses=hypotheses
    )
    # Learned as they will run: holding each choice config.duration steps,
    # and (interrupt) ending a hold when the held option ends.
    oenv = OptionEnv(env, oparams, dataclasses.replace(config.option_env, hold=config.duration,
                                                       interrupt=config.interrupt and hierarchy.depth > 0))
    k_train, k_eval, k_rand = jax.random.split(key, 3)
    # PPO and the measurements count the base steps their holds ran; the ES
    # learners' holds are charged whole (an upper bound).
    hold = config.duration
    ladder: list[dict] = []
    seed_scores, seed_kept, seed_won = (), 0, False
    if config.learner == "ppo":
        progs = _programs(env, _program_config(config), _OEnvKey(oenv))
        net = progs["net"]
        zeros = jnp.zeros((oenv.obs_size,), jnp.float32)
        eval_frames = 0
        if config.seeds == 1:
            if init_params is None:
                # Always pass parameters, so a warm start reuses the same program.
                k_train, k_init = jax.random.split(k_train)
                init_params = net.init(k_init, zeros)
            out = progs["train"](k_train, oparams, init_params)
            check_finite(out, f"option set {config.name!r} (PPO)")
            params, metrics = out.params, out.metrics
            train_frames = int(np.asarray(metrics["base_steps"], np.int64).sum())
        else:
            params, metrics, train_frames, eval_frames, seed_scores, seed_kept, seed_won = _best_of_seeds(
                progs, net, k_train, oparams, init_params, zeros, config)
        r_learned, h_learned, x_learned, n_learned, c_learned = progs["measure"](
            k_eval, oparams, params, jnp.bool_(False))
        r_random, h_random, _, n_random, _ = progs["measure"](k_rand, oparams, params, jnp.bool_(True))
        causal = causal_test(r_learned, r_random, _threshold(config))
        eval_frames += _steps(n_learned) + _steps(n_random)
    else:
        rungs = config.es_ladder or (PolicyClass(config.es_inputs, config.es.hidden, config.es.max_frames),)
        train_frames, eval_frames, best = 0, 0, None
        r_random = h_random = None
        for i, rung in enumerate(rungs):
            inputs = controlled_inputs(hierarchy) if rung.inputs == "controlled" else rung.inputs
            rcfg = _program_config(config, es_ladder=(), es_inputs=inputs,
                                   es=dataclasses.replace(config.es, hidden=rung.hidden, max_frames=rung.max_frames))
            progs = _programs(env, rcfg, _OEnvKey(oenv))
            k_i = k_train if i == 0 else jax.random.fold_in(k_train, i)
            if config.learner in BRAX_AGENTS:
                p_i, m_i, f_i = _train_brax_heads(oenv, k_i, oparams, hypotheses.num, inputs, rung.hidden, config)
            else:
                p_i, m_i, f_i = _train_es_heads(progs, k_i, oparams, hypotheses.num, config)
            r_l, h_l, x_l, n_l, c_l = progs["measure"](k_eval, oparams, p_i, jnp.bool_(False))
            if r_random is None:
                # The random policy ignores the head: measured once for all rungs.
                r_random, h_random, _, n_random, _ = progs["measure"](k_rand, oparams, p_i, jnp.bool_(True))
                eval_frames += _steps(n_random)
            eval_frames += _steps(n_l)
            f_i = int(f_i) * hold
            train_frames += f_i
            c_i = causal_test(r_l, r_random, _threshold(config))
            n_pass = int(np.asarray(c_i.passed).sum())
            ladder.append((("inputs", inputs), ("hidden", rung.hidden), ("train_frames", f_i),
                           ("learned", tuple(np.asarray(r_l).round(4).tolist())), ("passed", n_pass)))
            if best is None or n_pass > best[0]:
                best = (n_pass, progs["net"], p_i, m_i, r_l, h_l, x_l, n_l, c_l, c_i)
            if n_pass == hypotheses.num:
                break
        _, net, params, metrics, r_learned, h_learned, x_learned, n_learned, c_learned, causal = best
    if not (np.isfinite(np.asarray(r_learned)).all()):
        raise FloatingPointError(f"option set {config.name!r}: non-finite intrinsic return")
    # Rounds of retries: each learns the failed and the weak options again,
    # alone, on a fresh key; a weak one is measured against the set as merged so far.
    for r in range(1, config.retry_failed + 1):
        failed = np.flatnonzero(~np.asarray(causal.passed))
        weak = weak_options(causal, config.retry_weak)
        redo = np.union1d(failed, weak)
        if not redo.size:
            break
        again = learn_option_set(
            jax.random.fold_in(key, r), env, env_params, hierarchy, source, target, hypotheses.take(redo),
            dataclasses.replace(config.scaled(redo.size / hypotheses.num), retry_failed=0, retry_weak=0.0))
        # A failed head takes its retry; a weak one (it passed) only a retry that measures higher.
        diff_again = np.asarray(again.causal.diff)
        take = np.asarray([i in failed or diff_again[j] > float(causal.diff[i]) for j, i in enumerate(redo)])
        sel, into = np.flatnonzero(take), redo[take]
        put = lambda a, b: jnp.asarray(a).at[into].set(jnp.asarray(b, jnp.asarray(a).dtype)[sel])
        params = jax.tree.map(put, params, again.trained.params)
        r_learned, r_random = put(r_learned, again.causal.learned), put(r_random, again.causal.random)
        h_learned, h_random = put(h_learned, again.hit_learned), put(h_random, again.hit_random)
        x_learned, n_learned = put(x_learned, again.extrinsic_learned), put(n_learned, again.steps_learned)
        # The retry's test saw only the retried hypotheses, not their siblings' effects.
        c_learned = put(c_learned, jnp.full((redo.size, hypotheses.num), jnp.nan))
        causal = causal_test(r_learned, r_random, _threshold(config))
        train_frames, eval_frames = train_frames + again.train_frames, eval_frames + again.eval_frames
        ladder.append((("retried", tuple(int(i) for i in redo)), ("train_frames", again.train_frames),
                       ("learned", tuple(np.asarray(again.causal.learned).round(4).tolist())),
                       ("passed", int(np.asarray(again.causal.passed).sum())),
                       *((("weak", tuple(int(i) for i in weak)), ("kept", tuple(int(i) for i in into)))
                         if weak.size else ())))

    trained = hier.option_set(
        source, target, hypotheses, net, params, oenv.num_actions,
        duration=config.duration, interrupt=config.interrupt,
        pos_scale=config.option_env.pos_scale, vel_scale=config.option_env.vel_scale,
        rel_scale=config.option_env.rel_scale, observe_below=config.option_env.observe_below,
        name=config.name,
    )
    confirmed = hier.subset(trained, np.asarray(causal.passed))
    reason = "" if confirmed is not None else (
        f"option set {config.name!r}: no option passed the causal test (Eq. 8): "
        f"learned - random = {np.asarray(causal.diff).round(4).tolist()} < eps_causal="
        f"{config.eps_causal}"
    )
    return EvaluationResult(
        option_set=confirmed, trained=trained, causal=causal,
        hit_learned=h_learned, hit_random=h_random, metrics=metrics,
        extrinsic_learned=x_learned, steps_learned=n_learned, hit_cross=c_learned,
        frames=int(train_frames + eval_frames), train_frames=int(train_frames),
        eval_frames=int(eval_frames), wall_time=time.perf_counter() - t0,
        reason=reason, name=config.name, ladder=tuple(ladder),
        seed_scores=seed_scores, seed_kept=seed_kept, seed_won=seed_won,
    )


def _best_of_seeds(progs: dict, net: Any, key: jax.Array, oparams: Any, init_params: Any, zeros: jax.Array,
                   config: EvaluationConfig) -> tuple[Any, dict, int, int, tuple, int, bool]:
    """``config.seeds`` PPO runs in one vmapped program; the one whose heads
    earn the highest mean reward per env step on shared selection episodes
    (``config.race``: the first to pass the stop test, where one does).
    Returns its (params, metrics), the training steps of all runs, the
    selection steps of all runs, every run's score (``race`` with a winner:
    the update at which each run passed the stop test, -1 for none), the
    kept index and whether a race winner was kept."""
    n = config.seeds
    k_runs, k_sel = jax.random.split(key)
    pairs = jax.vmap(jax.random.split)(jax.random.split(k_runs, n))  # [n, 2]: (train, init) per run
    k_train, k_init = pairs[:, 0], pairs[:, 1]
    if init_params is None:
        inits = jax.vmap(net.init, in_axes=(0, None))(k_init, zeros)
    else:
        # A warm start: every run starts from the same parameters, on its own key.
        inits = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), init_params)
    out = progs["train_race" if config.race else "train_seeds"](k_train, oparams, inits)
    check_finite(out, f"option set {config.name!r} (PPO, {n} seeds)")
    train_frames = int(np.asarray(out.metrics["base_steps"], np.int64).sum())
    won = np.asarray(out.metrics["won"]) if config.race else np.zeros((n, 1), bool)  # [n, updates]
    if won.any():
        at = np.where(won.any(axis=1), won.argmax(axis=1), -1)
        best, scores, sel_frames = int(np.flatnonzero(at >= 0)[0]), tuple(float(a) for a in at), 0
    else:
        r_sel, _, _, n_sel, _ = progs["measure_seeds"](k_sel, oparams, out.params, jnp.bool_(False))
        per_run = np.asarray(r_sel, np.float64).mean(axis=1)
        best, scores, sel_frames = int(np.argmax(per_run)), tuple(float(x) for x in per_run), _steps(n_sel)
    pick = lambda x: x[best]
    return (jax.tree.map(pick, out.params), jax.tree.map(pick, out.metrics), train_frames, sel_frames,
            scores, best, bool(won.any()))


def brax_arguments(config: EvaluationConfig) -> dict:
    """The keyword arguments a brax learner's trainer gets (defaults of
    :data:`BRAX_DEFAULTS` overridden by ``config.brax``)."""
    return {**dict(BRAX_DEFAULTS[config.learner]), **dict(config.brax)}


def _brax_head(agent: str, policy_params: Any, hidden: int, num_actions: int) -> dict:
    """A brax trainer's policy parameters as ``ESOptionMLP(num_actions,
    hidden)`` parameters with the same logits: ARS's linear ``W`` (no bias),
    or the ``hidden_0`` (, ``hidden_1``) layers of brax's policy MLP as
    ``hidden`` (tanh) and ``out``."""
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    if agent == "ars":
        return {"params": {"out": {"kernel": f32(policy_params), "bias": jnp.zeros((num_actions,), jnp.float32)}}}
    layers = policy_params["params"]
    names = ("hidden", "out") if hidden else ("out",)
    if len(layers) != len(names):
        raise ValueError(f"brax policy has layers {sorted(layers)}; an ESOptionMLP(hidden={hidden}) needs {len(names)}")
    return {"params": {name: jax.tree.map(f32, layers[f"hidden_{i}"]) for i, name in enumerate(names)}}


def _steps(n: Any) -> int:
    """Base-env steps of a measurement (its per-option step counts summed)."""
    return int(np.asarray(n, np.float64).sum().round())


def _train_brax_heads(oenv: OptionEnv, key: jax.Array, oparams: OptionEnvParams, K: int,
                      inputs: tuple | None, hidden: int, config: EvaluationConfig) -> tuple[Any, dict, int]:
    """K independent runs of a brax trainer (one per option, on that
    option's MDP through :class:`envs.brax_env.BraxEnv`), their policies as
    the ``ESOptionMLP(hidden, inputs)`` heads of an ``OptionSetPolicy``:
    ARS's linear map ``W x`` (argmax) or ES / PPO's categorical MLP (brax's
    ``hidden_0`` / ``hidden_1`` layers are the head's ``hidden`` / ``out``,
    tanh between them, as in :class:`~hypejax.networks.ESOptionMLP`).
    Returns the stacked params, per-option metrics (``eval_return``
    float32[K, evals]: brax's evaluation return at each evaluation) and the
    frames: every step brax counts plus its evaluation games."""
    from hypejax import brax_compat

    brax_compat.patch()
    import importlib

    from brax.envs.base import Wrapper

    from envs.brax_env import BraxEnv

    agent = BRAX_AGENTS[config.learner]
    train = importlib.import_module(f"brax.training.agents.{agent}.train").train
    idx = None if inputs is None else jnp.asarray(feature_indices(inputs))

    class _Inputs(Wrapper):
        # The head sees only the selected features, as ESOptionMLP(inputs=...) does.
        def reset(self, rng):
            st = self.env.reset(rng)
            return st.replace(obs=st.obs[..., idx])

        def step(self, state, action):
            st = self.env.step(state, action)
            return st.replace(obs=st.obs[..., idx])

        @property
        def observation_size(self):
            return int(idx.shape[0])

    layers = (hidden,) if hidden else ()
    if agent == "es":
        extra = {"network_factory": functools.partial(brax_compat.make_discrete_es_networks,
                                                      hidden_layer_sizes=layers)}
    elif agent == "ppo":
        extra = {"network_factory": functools.partial(brax_compat.make_discrete_ppo_networks,
                                                      policy_hidden_layer_sizes=layers)}
    else:
        extra = {}
    fixed = _FixedOption(oenv, features_only=True, margin=config.es_fitness == "margin")
    kw = brax_arguments(config)
    A = oenv.num_actions
    heads, curves, frames = [], [], 0
    for k, kk in enumerate(jax.random.split(key, K)):
        env = BraxEnv(fixed, _FixedParams(oparams, jnp.int32(k)))
        env = env if idx is None else _Inputs(env)
        log: list = []
        _, trained, _ = train(
            env, episode_length=config.es.episode_length, seed=int(jax.random.randint(kk, (), 0, 2**31 - 1)),
            progress_fn=lambda n, m: log.append((int(n), float(m["eval/episode_reward"]))), **extra, **kw)
        head = _brax_head(agent, trained[1], hidden, A)
        if not all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(head)):
            raise FloatingPointError(f"option set {config.name!r} ({config.learner}, option {k}): non-finite policy")
        heads.append(head)
        curves.append([r for _, r in log])
        frames += (log[-1][0] if log else 0) + len(log) * int(kw.get("num_eval_envs", 128)) * config.es.episode_length
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *heads)
    return ({"params": {"options": stacked["params"]}}, {"eval_return": np.asarray(curves, np.float32)}, frames)


def _train_es_heads(progs: dict, key: jax.Array, oparams: OptionEnvParams, K: int,
                    config: EvaluationConfig) -> tuple[Any, dict, int]:
    """K independent CMA-ES searches (one per option) with one compiled
    program; returns the stacked ``OptionSetPolicy`` params, the stacked
    metrics ``[K, generations]`` and the experienced frames."""
    heads, metrics, frames = [], [], 0
    for k, kk in enumerate(jax.random.split(key, K)):
        out = progs["train"](kk, oparams, jnp.int32(k))
        check_finite(out, f"option set {config.name!r} (CMA-ES, option {k})")
        heads.append(out.best_params if config.es_select == "best" else out.mean_params)
        metrics.append(out.metrics)
        frames += int(out.experienced_steps)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *heads)
    return ({"params": {"options": stacked["params"]}}, jax.tree.map(lambda *xs: jnp.stack(xs), *metrics),
            frames)
