"""CMA-ES policy search (Hansen 2016) with evosax: the black-box option learner.

HyPE's hypothesis evaluation (Sec. III.C) tries several learners; the original
Breakout ball option was trained with CMA-ES (population 10, an MLP with 64
hidden units, input ball-paddle offset and ball velocity, action = which paddle
option to run, ~30 iterations). This module is that learner, generic over the
environment and the policy network:

* ``env`` has the hypejax / gymnax 1.0 API (see :mod:`envs.core`); gymnax 1.0
  environments work as they are. Observations are float vectors, actions
  scalar integers in ``[0, num_actions)``.
* ``network`` is a flax module whose ``apply(params, obs[obs_dim])`` returns
  ``logits[num_actions]`` (a tuple ``(logits, value)`` is accepted too: the
  value is ignored). ``network=None`` builds :class:`PolicyMLP` with
  ``config.hidden`` units.

One ``train(key)`` call runs every generation in a ``lax.scan``; each
generation evaluates the whole population at once (vmap over candidates and
episodes, each rollout a fixed-length ``lax.scan`` that sums the reward until
the first ``terminated | truncated``). evosax minimises, so it is told
``-fitness``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from evosax.algorithms import CMA_ES
from flax import struct

__all__ = ["ESConfig", "ESOutput", "PolicyMLP", "make_es_train", "make_evaluate"]


@dataclasses.dataclass(frozen=True)
class ESConfig:
    """Static CMA-ES configuration.

    Attributes:
        population_size: candidates per generation (paper: 10).
        num_generations: CMA-ES iterations (paper: ~30).
        episodes_per_candidate: episodes averaged into one fitness value.
        episode_length: fixed rollout length in agent steps; the return is
            summed until the first done or this many steps.
        sigma0: initial CMA-ES step size (std of the search distribution).
        hidden: hidden units of the default :class:`PolicyMLP` (paper: 64).
        greedy: act with ``argmax(logits)``; otherwise sample from softmax.
        eval_mean: also evaluate the distribution mean every generation
            (one extra candidate) and report it as ``mean_params``'s fitness.
        common_random_numbers: all candidates of a generation see the same
            episode keys (start states), which lowers the variance of their
            ranking.
    """

    population_size: int = 10
    num_generations: int = 30
    episodes_per_candidate: int = 4
    episode_length: int = 300
    sigma0: float = 0.1
    hidden: int = 64
    greedy: bool = True
    eval_mean: bool = True
    common_random_numbers: bool = True

    def __post_init__(self) -> None:
        for name in ("population_size", "num_generations", "episodes_per_candidate",
                     "episode_length", "hidden"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"ESConfig.{name} must be a positive int, got {v!r}")
        if self.population_size < 2:
            raise ValueError("ESConfig.population_size must be >= 2 for CMA-ES")
        if not self.sigma0 > 0:
            raise ValueError(f"ESConfig.sigma0 must be > 0, got {self.sigma0}")


class PolicyMLP(nn.Module):
    """obs float32[obs_dim] -> logits float32[num_actions]; one tanh hidden layer."""

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.tanh(nn.Dense(self.hidden)(x))
        return nn.Dense(self.num_actions)(x)


@struct.dataclass
class ESOutput:
    """Result of one CMA-ES run (a leading batch axis under ``vmap``).

    Attributes:
        best_params: the best candidate ever evaluated (highest fitness; note
            it is selected on noisy estimates, so it is optimistic).
        best_fitness: float32 scalar, its fitness (mean episodic return).
        mean_params: the final mean of the search distribution.
        metrics: dict of arrays ``[num_generations]``: ``best_fitness`` and
            ``mean_fitness`` of the generation's population, ``max_fitness_so_far``,
            ``center_fitness`` (the distribution mean's fitness, NaN when
            ``eval_mean`` is off), ``std`` (CMA-ES step size), ``episode_steps``
            (agent steps simulated in the generation), ``finite`` (bool).
        total_env_steps: int32 scalar, agent steps simulated (whole rollouts,
            including steps after an episode ended, which a fixed-length scan
            still computes).
        finite: bool scalar, every fitness was finite.
        first_nonfinite_update: int32 scalar, first generation with a
            non-finite fitness, or -1 (for :func:`hypejax.ppo.check_finite`).
    """

    best_params: Any
    best_fitness: jax.Array
    mean_params: Any
    metrics: dict[str, jax.Array]
    total_env_steps: jax.Array
    finite: jax.Array
    first_nonfinite_update: jax.Array


def _logits_of(out: Any) -> jax.Array:
    return out[0] if isinstance(out, tuple) else out


def _check_inputs(config: Any, env: Any, network: Any) -> None:
    if not isinstance(config, ESConfig):
        raise TypeError(f"config must be an ESConfig, got {type(config).__name__}")
    if network is not None and (not hasattr(network, "apply") or not hasattr(network, "init")):
        raise TypeError("network must be a flax module with init/apply (or None)")
    for name in ("reset", "step"):
        if not callable(getattr(env, name, None)):
            raise TypeError(f"env must have a callable {name}(...); got {type(env).__name__}")


def _default_network(config: ESConfig, env: Any, env_params: Any) -> nn.Module:
    space = env.action_space(env_params)
    if not hasattr(space, "n"):
        raise TypeError("the default PolicyMLP needs a discrete action space with .n")
    return PolicyMLP(num_actions=int(space.n), hidden=config.hidden)


def make_evaluate(
    config: ESConfig, env: Any, env_params: Any, network: Any
) -> Callable[[jax.Array, Any], jax.Array]:
    """``evaluate(key, params) -> float32[]``: mean return over
    ``config.episodes_per_candidate`` episodes of ``config.episode_length``
    steps (summed until each episode's first done)."""
    cfg = config

    def episode(key, params):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset, env_params)

        def body(carry, key):
            obs, state, ret, alive = carry
            k_act, k_env = jax.random.split(key)
            logits = _logits_of(network.apply(params, obs))
            if cfg.greedy:
                action = jnp.argmax(logits).astype(jnp.int32)
            else:
                action = jax.random.categorical(k_act, logits).astype(jnp.int32)
            obs, state, reward, term, trunc, _ = env.step(k_env, state, action, env_params)
            ret = ret + jnp.where(alive, reward.astype(jnp.float32), 0.0)
            alive = alive & ~(term | trunc)
            return (obs, state, ret, alive), None

        (_, _, ret, _), _ = jax.lax.scan(
            body, (obs, state, jnp.float32(0.0), jnp.bool_(True)),
            jax.random.split(k_run, cfg.episode_length),
        )
        return ret

    def evaluate(key, params):
        keys = jax.random.split(key, cfg.episodes_per_candidate)
        return jax.vmap(episode, in_axes=(0, None))(keys, params).mean()

    return evaluate


def make_es_train(
    config: ESConfig,
    env: Any,
    env_params: Any,
    network: Any = None,
) -> Callable[[jax.Array], ESOutput]:
    """Build ``train(key, init_params=None) -> ESOutput`` (pure, jittable, vmappable).

    The CMA-ES search space is the flattened parameter vector of ``network``
    (``network.init`` at the key's init draw, or ``init_params``), i.e. the
    initial distribution mean; its initial std is ``config.sigma0``.
    """
    _check_inputs(config, env, network)
    cfg = config
    if network is None:
        network = _default_network(cfg, env, env_params)
    evaluate = make_evaluate(cfg, env, env_params, network)
    # Shapes only: the strategy object is static configuration built once.
    obs_struct = jax.eval_shape(env.reset, jax.random.PRNGKey(0), env_params)[0]
    if len(obs_struct.shape) != 1:
        raise ValueError(
            f"ES policy search needs flat vector observations; env gives shape {obs_struct.shape}"
        )
    params_struct = jax.eval_shape(
        network.init, jax.random.PRNGKey(0), jnp.zeros(obs_struct.shape, obs_struct.dtype)
    )
    es = CMA_ES(
        population_size=cfg.population_size,
        solution=jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), params_struct),
    )

    def train(key: jax.Array, init_params: Any = None) -> ESOutput:
        k_init, k_reset, k_es, k_gens = jax.random.split(key, 4)
        obs0, _ = env.reset(k_reset, env_params)
        params0 = network.init(k_init, obs0) if init_params is None else init_params
        logits0 = _logits_of(network.apply(params0, obs0))
        if jnp.ndim(logits0) != 1:
            raise ValueError(
                f"network.apply(params, obs) must return logits[num_actions]; got {jnp.shape(logits0)}"
            )
        es_params = es.default_params.replace(std_init=jnp.float32(cfg.sigma0))
        es_state = es.init(k_es, params0, es_params)

        def eval_population(key, pop):
            if cfg.common_random_numbers:
                return jax.vmap(evaluate, in_axes=(None, 0))(key, pop)
            keys = jax.random.split(key, cfg.population_size)
            return jax.vmap(evaluate)(keys, pop)

        def generation(carry, key):
            es_state, best_params, best_fit = carry
            k_ask, k_eval, k_tell, k_center = jax.random.split(key, 4)
            pop, es_state = es.ask(k_ask, es_state, es_params)
            fitness = eval_population(k_eval, pop)
            finite = jnp.isfinite(fitness).all()
            # A NaN candidate must not win the argmax nor poison the update.
            safe = jnp.where(jnp.isfinite(fitness), fitness, -jnp.inf)
            i = jnp.argmax(safe)
            improved = safe[i] > best_fit
            best_params = jax.tree.map(
                lambda b, p: jnp.where(improved, p[i], b), best_params, pop
            )
            best_fit = jnp.where(improved, safe[i], best_fit)
            es_state, _ = es.tell(k_tell, pop, -jnp.where(jnp.isfinite(fitness), fitness,
                                                          jnp.finfo(jnp.float32).min), es_state,
                                  es_params)
            if cfg.eval_mean:
                center = evaluate(k_center, es.get_mean(es_state))
            else:
                center = jnp.float32(jnp.nan)
            n_eval = cfg.population_size + int(cfg.eval_mean)
            metrics = {
                "best_fitness": safe[i],
                "mean_fitness": fitness.mean(),
                "max_fitness_so_far": best_fit,
                "center_fitness": center,
                "std": jnp.asarray(es_state.std, jnp.float32),
                "episode_steps": jnp.int32(n_eval * cfg.episodes_per_candidate * cfg.episode_length),
                "finite": finite,
            }
            return (es_state, best_params, best_fit), metrics

        carry = (es_state, params0, jnp.float32(-jnp.inf))
        (es_state, best_params, best_fit), metrics = jax.lax.scan(
            generation, carry, jax.random.split(k_gens, cfg.num_generations)
        )
        fin = metrics["finite"]
        return ESOutput(
            best_params=best_params,
            best_fitness=best_fit,
            mean_params=es.get_mean(es_state),
            metrics=metrics,
            total_env_steps=metrics["episode_steps"].sum(),
            finite=fin.all(),
            first_nonfinite_update=jnp.where(fin.all(), -1, jnp.argmin(fin)).astype(jnp.int32),
        )

    return train
