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
* :func:`learn_pusher_hierarchy` / :func:`learn_breakout_hierarchy` run the
  whole perfect-perception chain for each domain in one call.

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
from hypejax.hierarchy import (
    Hierarchy,
    OptionEnv,
    OptionEnvConfig,
    OptionEnvParams,
    OptionSet,
    Perception,
)
from hypejax.networks import (
    NUM_FEATURES,
    MeanEmbeddingPolicy,
    MLPPolicy,
    OptionSetPolicy,
    feature_indices,
)
from hypejax.ppo import PPOConfig, check_finite, make_train
from hypejax.proposal import Hypotheses

__all__ = [
    "EvaluationConfig",
    "CausalResult",
    "EvaluationResult",
    "ESOptionMLP",
    "PolicyClass",
    "controlled_inputs",
    "causal_test",
    "learn_option_set",
    "measure_options",
    "subset",
    "PipelineConfig",
    "learn_pusher_hierarchy",
    "learn_breakout_hierarchy",
    "pusher_success_rate",
    "record_options",
]

LEARNERS = ("ppo", "es")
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
        ``"es"`` (CMA-ES, one search per option).
      ppo, es: the learners' configurations (``es.hidden`` is the MLP width).
      option_env: the option MDP (switching period, E / C factors of Eq. 6).
      eps_causal: Eq. (8) threshold, in intrinsic reward per env step.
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
        :class:`~hypejax.hierarchy.OptionSet` when it is used as a lower level.
      name: label of the option set (error messages, reports).
    """

    learner: str = "ppo"
    ppo: PPOConfig = PPOConfig()
    es: ESConfig = ESConfig()
    option_env: OptionEnvConfig = OptionEnvConfig()
    eps_causal: float = 0.05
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
        for f in ("eval_envs", "eval_steps", "embed_dim", "duration"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"EvaluationConfig.{f} must be a positive int, got {v!r}")
        if self.es_fitness not in ES_FITNESS:
            raise ValueError(f"es_fitness must be one of {ES_FITNESS}, got {self.es_fitness!r}")
        if not isinstance(self.es_ladder, tuple) or not all(isinstance(r, PolicyClass) for r in self.es_ladder):
            raise TypeError(f"es_ladder must be a tuple of PolicyClass, got {self.es_ladder!r}")
        if self.es_select not in ("best", "mean"):
            raise ValueError(f"es_select must be 'best' or 'mean', got {self.es_select!r}")
        _check_inputs_spec(self.es_inputs, "es_inputs")
        if not np.isfinite(self.eps_causal):
            raise ValueError(f"eps_causal must be finite, got {self.eps_causal!r}")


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


# ------------------------------------------------------------------ ES network
class ESOptionMLP(nn.Module):
    """One option's small policy for CMA-ES: features float[..., F] ->
    ``(logits float[..., A], value float[...] = 0)`` (one tanh hidden layer,
    or linear with ``hidden=0``; the zero value makes it a drop-in head of :class:`OptionSetPolicy`).

    ``inputs`` (static): names of the ``object_features`` rows to use
    (``F`` must then be ``2 * NUM_FEATURES``); None uses all F inputs. Fewer
    inputs is a smaller search space for CMA-ES."""

    num_actions: int
    hidden: int = 64
    inputs: tuple | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.inputs is not None:
            if x.shape[-1] != 2 * NUM_FEATURES:
                raise ValueError(
                    f"ESOptionMLP with inputs={self.inputs} expects {2 * NUM_FEATURES} features, "
                    f"got {x.shape[-1]}"
                )
            x = x[..., list(feature_indices(self.inputs))]
        h = nn.tanh(nn.Dense(self.hidden, name="hidden")(x)) if self.hidden else x
        logits = nn.Dense(self.num_actions, name="out")(h)
        return logits, jnp.zeros(logits.shape[:-1], logits.dtype)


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
    frames: static int, every env frame used: training + evaluation.
    train_frames, eval_frames: static ints, the two parts of ``frames``.
    wall_time: static float, seconds.
    reason: static str, why ``option_set`` is None ("" otherwise).
    name: static label.
    ladder: static, CMA-ES only: per policy class tried (in the Occam order
      of ``EvaluationConfig.es_ladder``) a tuple of (field, value) pairs:
      ``inputs``, ``hidden``, ``train_frames``, ``learned`` (Eq. 8's
      E[g | pi_k]) and ``passed`` (options that passed); the last one tried
      is the one returned unless an earlier one passed more options.
    """

    option_set: Any
    trained: Any
    causal: CausalResult
    hit_learned: jax.Array
    hit_random: jax.Array
    metrics: dict
    extrinsic_learned: Any = None
    steps_learned: Any = None
    frames: int = struct.field(pytree_node=False, default=0)
    train_frames: int = struct.field(pytree_node=False, default=0)
    eval_frames: int = struct.field(pytree_node=False, default=0)
    wall_time: float = struct.field(pytree_node=False, default=0.0)
    reason: str = struct.field(pytree_node=False, default="")
    name: str = struct.field(pytree_node=False, default="")
    ladder: tuple = struct.field(pytree_node=False, default=())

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
            "frames": self.frames,
            "train_frames": self.train_frames,
            "eval_frames": self.eval_frames,
            "wall_time_s": round(self.wall_time, 2),
            "reason": self.reason,
            "ladder": [dict(r) for r in self.ladder],
        }


def subset(options: OptionSet, keep: Any) -> OptionSet | None:
    """The options ``keep`` (bool[K] mask or int indices) of an OptionSet whose
    policy is an :class:`OptionSetPolicy`: heads sliced from the stacked
    params, hypotheses sliced alike. None when nothing is kept."""
    keep = np.asarray(keep)
    idx = np.flatnonzero(keep) if keep.dtype == np.bool_ else keep.astype(np.int64)
    if idx.size == 0:
        return None
    if not isinstance(options.policy, OptionSetPolicy):
        raise TypeError(f"subset needs an OptionSetPolicy, got {type(options.policy).__name__}")
    hyps = options.hypotheses
    sub_h = hyps.replace(means=hyps.means[idx], eps=hyps.eps[idx], counts=hyps.counts[idx])
    params = jax.tree.map(lambda p: p[idx], options.params)
    policy = OptionSetPolicy(num_options=int(idx.size), policy=options.policy.policy)
    return options.replace(hypotheses=sub_h, params=params, policy=policy)


def _empty_result(name: str, reason: str) -> EvaluationResult:
    z = jnp.zeros((0,), jnp.float32)
    return EvaluationResult(
        option_set=None, trained=None,
        causal=causal_test(z, z, 0.0), hit_learned=z, hit_random=z, metrics={},
        extrinsic_learned=z, steps_learned=z,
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
) -> tuple[jax.Array, ...]:
    """Mean intrinsic reward per step and hit rate of each option k.

    ``num_envs`` copies of the option MDP run ``num_steps`` steps each, the
    active option redrawn at random every ``switch_every`` steps exactly as in
    training (holding one option for a whole episode would measure mostly the
    time spent stuck against a wall once its displacement is done). The
    reward of each step is credited to the option that was active.
    ``policy`` (``apply(params, [one_hot(k), psi]) -> (logits, value)``)
    chooses the actions; ``policy=None`` is the uniform random policy over
    ``oenv.num_actions`` (the source's options), and so is a (traced) bool
    ``use_random=True``, which lets one compiled program measure both. Returns ``(reward float32[K],
    hit float32[K])``: per-step means over the steps where k was active;
    ``hit`` is the fraction with B_k = 1 (Eq. 5, without the E and C factors).
    With ``return_extrinsic`` also ``extrinsic float32[K]``, the base env's
    reward summed over the steps where k was active, and ``steps
    float32[K]``, their number (the same rollouts: no extra env steps).
    Uses ``num_envs * num_steps`` env steps.
    """
    n_act = oenv.num_actions
    K = oenv.num_options

    def one(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = oenv.reset(k_reset, oparams)

        def body(carry, key):
            obs, state = carry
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
            hit = info["hits"][info["option"]].astype(jnp.float32)
            ext = onehot * info["extrinsic_reward"]
            return (obs, state), (onehot * r, onehot * hit, onehot, ext)

        _, out = jax.lax.scan(body, (obs, state), jax.random.split(k_run, num_steps))
        return jax.tree.map(lambda x: x.sum(axis=0), out)

    r, h, n, ext = jax.vmap(one)(jax.random.split(key, num_envs))
    steps = n.sum(axis=0)
    n = jnp.maximum(steps, 1.0)
    if return_extrinsic:
        return r.sum(axis=0) / n, h.sum(axis=0) / n, ext.sum(axis=0), steps
    return r.sum(axis=0) / n, h.sum(axis=0) / n


# ------------------------------------------------------------------ learning
def _ppo_network(config: EvaluationConfig, num_options: int, num_actions: int) -> OptionSetPolicy:
    if config.network == "mean_embedding":
        head = MeanEmbeddingPolicy(num_actions=num_actions, embed_dim=config.embed_dim)
    else:
        head = MLPPolicy(num_actions=num_actions, hidden=tuple(config.mlp_hidden))
    return OptionSetPolicy(num_options=num_options, policy=head)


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
    greedy = config.eval_greedy or (config.learner == "es" and config.es.greedy)

    def measure(key, oparams, params, use_random):
        return measure_options(
            key, oenv, oparams, net, params, config.eval_envs, config.eval_steps, greedy, use_random,
            return_extrinsic=True,
        )

    progs["measure"] = jax.jit(measure)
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
        raise TypeError("source and target must be hypejax.hierarchy.Perception objects")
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
    oenv = OptionEnv(env, oparams, config.option_env)
    k_train, k_eval, k_rand = jax.random.split(key, 3)
    eval_once = config.eval_envs * config.eval_steps
    ladder: list[dict] = []
    if config.learner == "ppo":
        progs = _programs(env, dataclasses.replace(config, name=""), _OEnvKey(oenv))
        net = progs["net"]
        if init_params is None:
            # Always pass parameters, so a warm start reuses the same program.
            k_train, k_init = jax.random.split(k_train)
            init_params = net.init(k_init, jnp.zeros((oenv.obs_size,), jnp.float32))
        out = progs["train"](k_train, oparams, init_params)
        check_finite(out, f"option set {config.name!r} (PPO)")
        params, metrics, train_frames = out.params, out.metrics, int(out.total_env_steps)
        r_learned, h_learned, x_learned, n_learned = progs["measure"](k_eval, oparams, params, jnp.bool_(False))
        r_random, h_random, _, _ = progs["measure"](k_rand, oparams, params, jnp.bool_(True))
        causal = causal_test(r_learned, r_random, config.eps_causal)
        eval_frames = 2 * eval_once
    else:
        rungs = config.es_ladder or (PolicyClass(config.es_inputs, config.es.hidden, config.es.max_frames),)
        train_frames, eval_frames, best = 0, 0, None
        r_random = h_random = None
        for i, rung in enumerate(rungs):
            inputs = controlled_inputs(hierarchy) if rung.inputs == "controlled" else rung.inputs
            # Fields the programs do not read are normalised, so that equal
            # programs are compiled once.
            rcfg = dataclasses.replace(
                config, name="", es_ladder=(), es_inputs=inputs, eps_causal=0.0,
                es=dataclasses.replace(config.es, hidden=rung.hidden, max_frames=rung.max_frames),
            )
            progs = _programs(env, rcfg, _OEnvKey(oenv))
            k_i = k_train if i == 0 else jax.random.fold_in(k_train, i)
            p_i, m_i, f_i = _train_es_heads(progs, k_i, oparams, hypotheses.num, config)
            r_l, h_l, x_l, n_l = progs["measure"](k_eval, oparams, p_i, jnp.bool_(False))
            if r_random is None:
                # The random policy ignores the head: measured once for all rungs.
                r_random, h_random, _, _ = progs["measure"](k_rand, oparams, p_i, jnp.bool_(True))
                eval_frames += eval_once
            eval_frames += eval_once
            train_frames += f_i
            c_i = causal_test(r_l, r_random, config.eps_causal)
            n_pass = int(np.asarray(c_i.passed).sum())
            ladder.append((("inputs", inputs), ("hidden", rung.hidden), ("train_frames", f_i),
                           ("learned", tuple(np.asarray(r_l).round(4).tolist())), ("passed", n_pass)))
            if best is None or n_pass > best[0]:
                best = (n_pass, progs["net"], p_i, m_i, r_l, h_l, x_l, n_l, c_i)
            if n_pass == hypotheses.num:
                break
        _, net, params, metrics, r_learned, h_learned, x_learned, n_learned, causal = best
    if not (np.isfinite(np.asarray(r_learned)).all()):
        raise FloatingPointError(f"option set {config.name!r}: non-finite intrinsic return")

    trained = hier.option_set(
        source, target, hypotheses, net, params, oenv.num_actions,
        duration=config.duration, interrupt=config.interrupt,
        pos_scale=config.option_env.pos_scale, vel_scale=config.option_env.vel_scale,
        rel_scale=config.option_env.rel_scale,
        name=config.name,
    )
    confirmed = subset(trained, np.asarray(causal.passed))
    reason = "" if confirmed is not None else (
        f"option set {config.name!r}: no option passed the causal test (Eq. 8): "
        f"learned - random = {np.asarray(causal.diff).round(4).tolist()} < eps_causal="
        f"{config.eps_causal}"
    )
    return EvaluationResult(
        option_set=confirmed, trained=trained, causal=causal,
        hit_learned=h_learned, hit_random=h_random, metrics=metrics,
        extrinsic_learned=x_learned, steps_learned=n_learned,
        frames=int(train_frames + eval_frames), train_frames=int(train_frames),
        eval_frames=int(eval_frames), wall_time=time.perf_counter() - t0,
        reason=reason, name=config.name, ladder=tuple(ladder),
    )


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


# ================================================================== pipelines
@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Budgets of :func:`learn_pusher_hierarchy` / :func:`learn_breakout_hierarchy`.

    Attributes:
      random_frames: frames of random play for the first proposal.
      random_hold: mean hold of a random primitive action (steps).
      option_frames: frames recorded while random learned options run.
      option_hold: mean hold of a random learned option (steps).
      low: evaluation of the options over primitive actions (gripper, paddle).
      high: evaluation of the options over those options (block, ball).
      low_proposal, high_proposal: DP-GMM settings of the two proposals.
      low_champ, high_champ: CHAMP presets of the two targets' changepoints.
      eps_prox: proximity (pixels, Eq. 2) for the object-sourced proposal.
      drop_null: for the object-sourced proposal, ignore correlated
        interactions in which the target moved less than ``null_tol`` pixels
        (and drop any hypothesis that still ends up below it): "the target
        does not move" is what it does on its own, not an effect of the
        source (a push ends with a changepoint into rest, and CHAMP's length
        prior also cuts long rests into segments).
      max_disp: with ``drop_null``, also ignore jumps above this many pixels
        per step (re-placements and respawns, not motion).
      reward: evaluation of the reward option set (Pusher, Sec. IV.A: over
        the block options, hypotheses from ``proposal.propose_reward``; None
        skips the stage). reward_frames: frames of play with random block
        options for its proposal; reward_proposal: a RewardProposalConfig;
        success_episodes: episodes of the final success-rate test.
      game_steps, games: extrinsic evaluation (Breakout): games of 5 balls,
        each capped at ``game_steps`` steps (the env's own default cap,
        20k: a policy that never misses plays until it), and their number.
    """

    random_frames: int = 2000
    random_hold: float = 3.0
    option_frames: int = 20_000
    option_hold: float = 5.0
    low: EvaluationConfig = EvaluationConfig()
    high: EvaluationConfig = EvaluationConfig()
    low_proposal: Any = None
    high_proposal: Any = None
    low_champ: Any = None
    high_champ: Any = None
    eps_prox: float = 8.0
    drop_null: bool = True
    null_tol: float = 0.5
    max_disp: float = 10.0
    game_steps: int = 20_000
    games: int = 8
    reward: EvaluationConfig | None = None
    reward_frames: int = 50_000
    reward_proposal: Any = None
    success_episodes: int = 64


def _pusher_defaults() -> PipelineConfig:
    from hypejax.proposal import ProposalConfig

    low = EvaluationConfig(
        learner="ppo",
        ppo=PPOConfig(num_envs=8, num_steps=32, total_timesteps=8192, lr=3e-3),
        # Primitive source: E = 1 and no C factor, B_k alone (every step the
        # gripper moves by p_k counts); the C factor would reward only the
        # first step of each move.
        option_env=OptionEnvConfig(switch_every=10, use_changepoint=False),
        eps_causal=0.1, eval_envs=8, eval_steps=200, name="gripper",
    )
    # Block options: rel_scale 10 px makes the gripper-block offset, which
    # decides where to go, O(1) for the policy; with it divided by 84 like the
    # positions, 400k steps learned only left/right pushes, at 10x the random
    # rate and under eps_causal.
    high = EvaluationConfig(
        learner="ppo",
        # 800k steps: at 400k one head in a few never sees its first push and
        # stays at zero (seed 1: "down" 0.0015 pushes/step; 800k: all four
        # 0.17-0.24). gamma 0.95 rather than 0.99: options that push at once
        # compose better under a chooser of block options (seed 1, a chooser
        # by the block-target offset: 87% success vs 80%).
        ppo=PPOConfig(num_envs=16, num_steps=64, total_timesteps=800_000, lr=1e-3,
                      ent_coef=0.01, gamma=0.95),
        # Gripper (8 px) and block (6 px) centres are 7 px apart when they
        # touch, and the gripper moves 3 px within the step that pushes.
        option_env=OptionEnvConfig(switch_every=50, eps_prox=10.0, use_changepoint=False,
                                   rel_scale=10.0),
        eps_causal=0.02, eval_envs=16, eval_steps=300, embed_dim=256, name="block",
        # An MLP, not Eq. (7)'s mean embedding: the pooled embedding cannot
        # tell the gripper-block offset row (/10 px) from the position rows
        # (/84 px) when the gripper is next to the block, the very moment a
        # push is decided. Seed 0, 400k steps (2026-12-15): 0.24-0.29 pushes
        # per step vs 0.05-0.14, and a block-target chooser over the options
        # succeeds in 94% of episodes vs 28%.
        network="mlp", mlp_hidden=(128, 128),
    )
    # Random gripper options move the block on only ~1.5% of frames, so the
    # block proposal needs ~100k frames for ~80 pushes per direction.
    # The reward option (Sec. IV.A): over the block options, rewarded when
    # the extrinsic reward changes by the proposed +1 while the block is near
    # the target; its policy sees block and target.
    reward = EvaluationConfig(
        learner="ppo",
        # gamma 0.995: a success can be ~100 steps of pushes away (seed 0,
        # over the MLP block options: 97% success vs 86% with 0.98).
        ppo=PPOConfig(num_envs=16, num_steps=64, total_timesteps=200_000, lr=1e-3,
                      ent_coef=0.01, gamma=0.995),
        option_env=OptionEnvConfig(switch_every=300, eps_prox=12.0, rel_scale=10.0,
                                   reward_source="extrinsic"),
        eps_causal=0.001, eval_envs=16, eval_steps=600, embed_dim=256, name="reward",
    )
    return PipelineConfig(
        random_frames=2000, random_hold=3.0, option_frames=100_000, option_hold=5.0,
        low=low, high=high, reward=reward, reward_frames=50_000,
        low_proposal=ProposalConfig(min_count=15),
        high_proposal=ProposalConfig(min_count=30, eps_prox=10.0),
        eps_prox=10.0,
    )


def _breakout_defaults() -> PipelineConfig:
    from hypejax.proposal import ProposalConfig

    low = EvaluationConfig(
        learner="ppo",
        ppo=PPOConfig(num_envs=8, num_steps=32, total_timesteps=4096, lr=3e-3),
        option_env=OptionEnvConfig(switch_every=10, use_changepoint=False),
        eps_causal=0.1, eval_envs=8, eval_steps=200, name="paddle",
    )
    high = EvaluationConfig(
        learner="es",
        # The ball option: CMA-ES over the paddle options, one search per
        # option (the original: population 10, an MLP with 64 hidden units).
        # An episode ends when the ball is lost, so a candidate's fitness is
        # the bounces it makes before its first miss and its frames are the
        # play it got. Policy classes in an Occam order, simplest first: a
        # linear policy on the offset along the paddle's directions of motion
        # (the column offset: read from the paddle options' hypotheses), then
        # a linear one on the offset and the ball's velocity, then the
        # original MLP on every feature; each on its own budget, the first
        # that passes Eq. (8) is kept. Candidates play one short episode
        # each, on their own start states (common random numbers let one
        # spawn decide a whole generation), and bounces are weighted by how
        # centred on the paddle they are: every never-missing policy scores
        # alike on survival or bounces, but only centred ones clear the wall
        # (off-centre ones send the ball into loops that hit no block).
        es=ESConfig(population_size=10, num_generations=200, episodes_per_candidate=1,
                    episode_length=200, sigma0=1.0, hidden=0, common_random_numbers=False,
                    max_frames=10_000),
        es_ladder=(PolicyClass("controlled", 0, 10_000),
                   PolicyClass(("relative", "target_velocity"), 0, 10_000),
                   PolicyClass(None, 64, 40_000)),
        es_select="mean", es_fitness="margin",
        # rel_scale 1: the offset in pixels, so that a random linear policy's
        # decision boundary (-b / w) lies within a few pixels of "ball above
        # the paddle" and CMA-ES starts among centred trackers. Paddle options
        # run greedily, as at test time.
        option_env=OptionEnvConfig(switch_every=1000, eps_prox=8.0, use_changepoint=True,
                                   rel_scale=1.0, greedy_below=True, end_on_life_loss=True),
        eps_causal=0.002, eval_envs=4, eval_steps=1000, name="ball",
    )
    return PipelineConfig(
        # 6k frames of random paddle options give the ball proposal ~60
        # bounces (the loop records as many).
        random_frames=2000, random_hold=9.0, option_frames=6000, option_hold=5.0,
        low=low, high=high,
        low_proposal=ProposalConfig(min_count=15),
        # One ball option, "bounce off the paddle" (the original's): the four
        # bounce velocities (-1|-2, +-1) form one cluster whose tolerance
        # (2 x RMS radius, ~2.2 px/step) covers them all and no descending
        # velocity. With free K the DP-GMM separates the four angles, and
        # 30 CMA-ES generations cannot learn to aim the ball that precisely.
        high_proposal=ProposalConfig(n_components=1, min_count=10, eps_prox=8.0),
        eps_prox=8.0,
    )


def record_options(
    key: jax.Array,
    env: Environment,
    env_params: Any,
    h: Hierarchy,
    num_frames: int,
    hold_mean: float,
) -> dict[str, np.ndarray]:
    """Play with random top-level options of ``h`` (primitives when empty),
    each held for a Geometric(1 / hold_mean) number of steps (a new hold draws
    a different option), executed through :func:`hypejax.hierarchy.act`.

    Returns numpy arrays: ``obs`` [T, D] (the env's perfect-perception
    observation before action t), ``option`` int32[T] (top-level choice),
    ``action`` int32[T] (primitive), ``done`` bool[T] (episode ended with
    action t: obs[t+1] is a reset), ``life_lost`` bool[T] (the env's
    ``info["life_lost"]``, False where it has none: the lost ball respawns
    elsewhere), ``reward`` float32[T].
    """
    if num_frames < 3:
        raise ValueError(f"num_frames must be >= 3, got {num_frames}")
    n = h.num_top
    p = 1.0 / max(hold_mean, 1.0)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        obs, state = env.reset(k0, env_params)
        hs = hier.init_hstate(h, obs)

        def body(c, key):
            obs, state, hs, opt, left = c
            k_new, k_len, k_act, k_env = jax.random.split(key, 4)
            other = jax.random.randint(k_new, (), 1, max(n, 2), dtype=jnp.int32)
            start = left <= 0
            opt = jnp.where(start, (opt + other) % n, opt).astype(jnp.int32)
            u = jax.random.uniform(k_len, minval=1e-7, maxval=1.0)
            hold = jnp.maximum(1, jnp.ceil(jnp.log(u) / jnp.log1p(-p))).astype(jnp.int32) if p < 1 else jnp.int32(1)
            left = jnp.where(start, hold, left) - 1
            if h.depth:
                prim, hs2 = hier.act(k_act, h, hs, obs, opt)
            else:
                prim, hs2 = opt, hs.replace(last_action=opt)
            obs2, state2, r, term, trunc, info = env.step(k_env, state, prim, env_params)
            done = term | trunc
            lost = jnp.asarray(info.get("life_lost", False), bool)
            hs2 = jax.tree.map(lambda a, b: jnp.where(done, a, b), hier.init_hstate(h, obs2), hs2)
            out = dict(obs=obs, option=opt, action=jnp.asarray(prim, jnp.int32), done=done,
                       life_lost=lost, reward=r)
            return (obs2, state2, hs2, opt, left), out

        c0 = (obs, state, hs, jnp.int32(0), jnp.int32(0))
        _, out = jax.lax.scan(body, c0, jax.random.split(k1, num_frames))
        return out

    return jax.tree.map(np.asarray, run(key))


def _propose_stage(data, tar_slice, src_slice, champ_cfg, prop_cfg, eps_prox, drop_null, null_tol, seed,
                   max_disp=10.0):
    """Hypotheses for one target (perfect perception: obs slices)."""
    from hypejax import changepoints, interactions
    from hypejax.proposal import drop_null as drop_null_hypotheses
    from hypejax.proposal import propose

    obs, done = data["obs"], data["done"]
    tar = obs[:, tar_slice:tar_slice + 2]
    c = np.asarray(changepoints.champ(jnp.asarray(tar), champ_cfg))
    if src_slice is None:
        e = np.asarray(interactions.action_eligible(jnp.asarray(data["option"])))
        src = None
    else:
        src = obs[:, src_slice:src_slice + 2]
        e = np.asarray(interactions.proximity_eligible(jnp.asarray(src), jnp.asarray(tar), eps_prox))
    # A transition that ends an episode (or loses a life) jumps to a respawn
    # state: a teleport, not an interaction.
    e = e & ~done & ~data["life_lost"]
    if drop_null and src_slice is not None:
        # A changepoint after which the target rests is the end of an effect,
        # not an effect: keep only transitions in which the target moved.
        # Jumps beyond max_disp px/step are re-placements (a block pushed off
        # screen, a ball respawned), not motion; left in, they stretch the
        # DP-GMM's clusters over the real displacements.
        step = np.linalg.norm(tar[1:] - tar[:-1], axis=1)
        moved = np.zeros_like(e)
        moved[:-1] = (step >= null_tol) & (step <= max_disp)
        e = e & moved
    hyps = propose(src, tar, c, e, prop_cfg, seed=seed)
    if drop_null and src_slice is not None and hyps.num:
        hyps = drop_null_hypotheses(hyps, null_tol)
    return hyps


def _log(verbose, *a):
    if verbose:
        print(*a, flush=True)


def _stage_report(hyps: Hypotheses, res: EvaluationResult, data_frames: int, t0: float) -> dict:
    rep = res.summary()
    rep["hypotheses"] = np.asarray(hyps.means).round(3).tolist()
    rep["hypothesis_counts"] = np.asarray(hyps.counts).tolist()
    rep["proposal_reason"] = hyps.reason
    rep["data_frames"] = int(data_frames)
    rep["stage_wall_time_s"] = round(time.perf_counter() - t0, 2)
    return rep


def _two_stage(key, env_name, tar_low, tar_high, src_high, config, verbose):
    import envs

    env, params = envs.make(env_name)
    k_rand, k_low, k_rec, k_high = jax.random.split(key, 4)
    report: dict[str, Any] = {"env": env_name}
    h = hier.hierarchy(env.num_actions)

    # Stage 1: options over the primitive actions.
    t0 = time.perf_counter()
    data = record_options(k_rand, env, params, h, config.random_frames, config.random_hold)
    hyps = _propose_stage(data, tar_low, None, config.low_champ, config.low_proposal,
                          config.eps_prox, False, config.null_tol, 0)
    _log(verbose, f"[{config.low.name}] {hyps.num} hypotheses {np.asarray(hyps.means).round(2).tolist()} {hyps.reason}")
    res = learn_option_set(k_low, env, params, h, hier.primitive_actions(), hier.state_slice(tar_low),
                           hyps, config.low)
    report[config.low.name] = _stage_report(hyps, res, config.random_frames, t0)
    report[config.low.name]["result"] = res
    _log(verbose, f"[{config.low.name}]", {k: v for k, v in report[config.low.name].items() if k != "result"})
    if res.option_set is None:
        report["stopped"] = res.reason
        return h, report
    h = h.add(res.option_set)

    # Stage 2: options over the stage-1 options.
    t0 = time.perf_counter()
    data = record_options(k_rec, env, params, h, config.option_frames, config.option_hold)
    hyps = _propose_stage(data, tar_high, src_high, config.high_champ, config.high_proposal,
                          config.eps_prox, config.drop_null, config.null_tol, 0, config.max_disp)
    _log(verbose, f"[{config.high.name}] {hyps.num} hypotheses {np.asarray(hyps.means).round(2).tolist()} {hyps.reason}")
    res = learn_option_set(k_high, env, params, h, hier.state_slice(src_high), hier.state_slice(tar_high),
                           hyps, config.high)
    report[config.high.name] = _stage_report(hyps, res, config.option_frames, t0)
    report[config.high.name]["result"] = res
    _log(verbose, f"[{config.high.name}]", {k: v for k, v in report[config.high.name].items() if k != "result"})
    if res.option_set is None:
        report["stopped"] = res.reason
        return h, report
    h = h.add(res.option_set)
    report["total_frames"] = int(
        config.random_frames + config.option_frames
        + report[config.low.name]["frames"] + report[config.high.name]["frames"]
    )
    return h, report


def _with_champ(config: PipelineConfig, low, high) -> PipelineConfig:
    return dataclasses.replace(
        config,
        low_champ=config.low_champ or low,
        high_champ=config.high_champ or high,
    )


def learn_pusher_hierarchy(
    key: jax.Array, config: PipelineConfig | None = None, verbose: bool = True
) -> tuple[Hierarchy, dict]:
    """HyPE on the Pusher with perfect perception, in one call.

    Random play -> gripper hypotheses from the primitive actions (CHAMP
    changepoints of the gripper at action changes) -> gripper options by PPO
    -> play with random gripper options -> block hypotheses (CHAMP changepoints
    of the block while the gripper is within ``eps_prox``) -> block options by
    PPO over the gripper options -> play with random block options -> the
    reward hypothesis (block-target proximity at changepoints of the
    extrinsic reward, Sec. IV.A) -> a reward option by PPO over the block
    options, on that reward. Returns the hierarchy (up to three levels) and
    a report: per stage the hypotheses, the causal figures, the frames used
    (``data_frames`` for the proposal plus ``frames`` for learning and
    testing) and the wall time; ``total_frames`` over all stages; and
    ``success``: the success rate of the reward option (greedy and sampled)
    and of random block options.
    """
    from hypejax import changepoints

    import envs
    from hypejax.proposal import RewardProposalConfig, propose_reward

    config = _with_champ(config or _pusher_defaults(), changepoints.PADDLE, changepoints.BALL)
    h, report = _two_stage(key, "Pusher", 0, 2, 0, config, verbose)
    if h.depth < 2 or config.reward is None:
        return h, report
    env, params = envs.make("Pusher")
    k_rec, k_learn, k_test = jax.random.split(jax.random.fold_in(key, 3), 3)
    # Stage 3 (Sec. IV.A): the reward object. Is block-target proximity
    # correlated with changepoints of the extrinsic reward?
    t0 = time.perf_counter()
    data = record_options(k_rec, env, params, h, config.reward_frames, config.option_hold)
    block, target = data["obs"][:, 2:4], data["obs"][:, 4:6]
    hyps = propose_reward(block, target, data["reward"], config.reward_proposal or RewardProposalConfig(),
                          data["done"])
    name = config.reward.name
    _log(verbose, f"[{name}] {hyps.num} hypotheses {np.asarray(hyps.means).round(2).tolist()} {hyps.reason}"
         f" ({int(data['reward'].sum())} rewards in {config.reward_frames} frames)")
    if hyps.num == 0:
        report[name] = {"num_hypotheses": 0, "proposal_reason": hyps.reason,
                        "data_frames": config.reward_frames, "num_confirmed": 0}
        report["stopped"] = hyps.reason
        return h, report
    res = learn_option_set(k_learn, env, params, h, hier.state_slice(2), hier.state_slice(4), hyps,
                           config.reward)
    report[name] = _stage_report(hyps, res, config.reward_frames, t0)
    report[name]["result"] = res
    _log(verbose, f"[{name}]", {k: v for k, v in report[name].items() if k != "result"})
    report["total_frames"] = int(report["total_frames"] + config.reward_frames + report[name]["frames"])
    if res.option_set is None:
        report["stopped"] = res.reason
        return h, report
    h = h.add(res.option_set)
    below = hier.hierarchy(h.num_primitives, h.levels[:2])
    report["success"] = {
        "success_rate_option": pusher_success_rate(k_test, h, 0, config.success_episodes),
        "success_rate_option_sampled": pusher_success_rate(k_test, h, 0, config.success_episodes,
                                                           greedy=False),
        "success_rate_random_block_options": pusher_success_rate(
            k_test, below, None, config.success_episodes, greedy=False),
        "episodes": config.success_episodes,
    }
    _log(verbose, f"[{name}] success", report["success"])
    return h, report


def _hold_option_episodes(
    key: jax.Array, env_name: str, h: Hierarchy, option: int | None, episodes: int,
    steps: int | None, greedy: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """``episodes`` episodes of ``env_name`` with the top level of ``h``
    running ``option`` throughout (None: a uniformly random top option every
    step), each until its end or ``steps`` steps (None: the env's limit).
    Returns numpy (extrinsic return float[episodes], any reward > 0 bool[episodes])."""
    import envs

    env, params = envs.make(env_name)
    n = h.num_top
    steps = int(params.max_steps_in_episode) if steps is None else int(steps)

    def episode(key):
        k0, k1 = jax.random.split(key)
        obs, state = env.reset(k0, params)
        hs = hier.init_hstate(h, obs)

        def body(c, key):
            obs, state, hs, ret, won, alive = c
            k_o, k_a, k_e = jax.random.split(key, 3)
            opt = jnp.int32(option) if option is not None else jax.random.randint(k_o, (), 0, n, dtype=jnp.int32)
            prim, hs = hier.act(k_a, h, hs, obs, opt, greedy=greedy)
            obs, state, r, term, trunc, _ = env.step(k_e, state, prim, params)
            ret = ret + jnp.where(alive, r, 0.0)
            won = won | (alive & (r > 0))
            alive = alive & ~(term | trunc)
            return (obs, state, hs, ret, won, alive), None

        c0 = (obs, state, hs, jnp.float32(0), jnp.bool_(False), jnp.bool_(True))
        (_, _, _, ret, won, _), _ = jax.lax.scan(body, c0, jax.random.split(k1, steps))
        return ret, won

    ret, won = jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))
    return np.asarray(ret), np.asarray(won)


def pusher_success_rate(
    key: jax.Array, h: Hierarchy, option: int | None, episodes: int, greedy: bool = True
) -> float:
    """Fraction of Pusher episodes (300 steps each) in which the block
    reaches the target when the top level of ``h`` runs ``option`` for the
    whole episode (None: a uniformly random top option every step)."""
    return float(_hold_option_episodes(key, "Pusher", h, option, episodes, None, greedy)[1].mean())


def breakout_game_score(
    key: jax.Array, h: Hierarchy, option: int | None, games: int, steps: int,
    greedy: bool = True,
) -> float:
    """Mean blocks hit per 5-ball game of Breakout-state when the top level
    of ``h`` runs ``option`` for the whole game (None: a uniformly random top
    option every step). Games are capped at ``steps`` steps; ``greedy`` runs
    every level's argmax."""
    return float(_hold_option_episodes(key, "Breakout-state", h, option, games, steps, greedy)[0].mean())


def learn_breakout_hierarchy(
    key: jax.Array, config: PipelineConfig | None = None, verbose: bool = True
) -> tuple[Hierarchy, dict]:
    """HyPE on Breakout with perfect perception (``Breakout-state``), in one call.

    Random play -> paddle hypotheses from the primitive actions -> paddle
    options by PPO -> play with random paddle options -> ball hypotheses
    (ball changepoints while the paddle is within ``eps_prox``) -> ball
    options by CMA-ES over the paddle options (population 10, MLP 64 hidden,
    one search per option, as the original). The report has the stages'
    figures as :func:`learn_pusher_hierarchy` and ``extrinsic``: blocks per
    5-ball game of each confirmed ball option and of random paddle options.
    """
    from hypejax import changepoints

    config = _with_champ(config or _breakout_defaults(), changepoints.PADDLE, changepoints.BALL)
    h, report = _two_stage(key, "Breakout-state", 0, 2, 0, config, verbose)
    if h.depth == 2:
        k_game = jax.random.fold_in(key, 7)
        # The random baseline samples: random paddle options, sampled paddle
        # policies; the ball options run greedily, as CMA-ES trained them.
        t0 = time.perf_counter()
        below = hier.hierarchy(h.num_primitives, h.levels[:1])
        scores = [breakout_game_score(k_game, h, k, config.games, config.game_steps)
                  for k in range(h.num_top)]
        rnd = breakout_game_score(k_game, below, None, config.games, config.game_steps, greedy=False)
        report["extrinsic"] = {
            "blocks_per_game_options": scores,
            "blocks_per_game_random": rnd,
            "games": config.games,
            "max_steps_per_game": config.game_steps,
            "wall_time_s": round(time.perf_counter() - t0, 2),
        }
        _log(verbose, "[extrinsic]", report["extrinsic"])
    return h, report
