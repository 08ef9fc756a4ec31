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

from hypejax import progress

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
        hidden: hidden units of the default :class:`PolicyMLP` (paper: 64);
            0 makes it linear (logits = W obs + b).
        greedy: act with ``argmax(logits)``; otherwise sample from softmax.
        eval_mean: also evaluate the distribution mean every generation
            (one extra candidate) and report it as ``mean_params``'s fitness.
        common_random_numbers: all candidates of a generation see the same
            episode keys (start states), which lowers the variance of their
            ranking.
        max_frames: budget of experienced env steps (0: none). The search
            stops after the first generation that reaches it (a
            ``lax.while_loop``: later generations are not computed; their
            metrics read ``active=False``, NaN fitness, 0 steps).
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
    max_frames: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.hidden, (int, np.integer)) or isinstance(self.hidden, bool) or self.hidden < 0:
            raise ValueError(f"ESConfig.hidden must be an int >= 0 (0: linear), got {self.hidden!r}")
        for name in ("population_size", "num_generations", "episodes_per_candidate",
                     "episode_length"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"ESConfig.{name} must be a positive int, got {v!r}")
        if not isinstance(self.max_frames, (int, np.integer)) or self.max_frames < 0:
            raise ValueError(f"ESConfig.max_frames must be an int >= 0, got {self.max_frames!r}")
        if self.population_size < 2:
            raise ValueError("ESConfig.population_size must be >= 2 for CMA-ES")
        if not (np.isfinite(self.sigma0) and self.sigma0 > 0):
            raise ValueError(f"ESConfig.sigma0 must be a finite number > 0, got {self.sigma0!r}")


class PolicyMLP(nn.Module):
    """obs float32[obs_dim] -> logits float32[num_actions]; one tanh hidden
    layer (``hidden=0``: linear)."""

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.hidden:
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
            (agent steps simulated in the generation), ``experienced_steps``
            (of those, the steps up to each episode's end), ``active`` (the
            generation ran within ``max_frames``; inactive ones count no
            steps and change nothing), ``finite`` (bool).
        total_env_steps: int32 scalar, agent steps simulated (whole rollouts,
            including steps after an episode ended, which a fixed-length scan
            still computes).
        experienced_steps: int32 scalar, agent steps up to each episode's
            end: the experience used (the honest sample count when episodes
            end early).
        finite: bool scalar, every fitness was finite.
        first_nonfinite_update: int32 scalar, first generation with a
            non-finite fitness, or -1 (for :func:`hypejax.ppo.check_finite`).
    """

    best_params: Any
    best_fitness: jax.Array
    mean_params: Any
    metrics: dict[str, jax.Array]
    total_env_steps: jax.Array
    experienced_steps: jax.Array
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


def _make_rollouts(
    config: ESConfig, env: Any, env_params: Any, network: Any
) -> Callable[[jax.Array, Any], tuple[jax.Array, jax.Array]]:
    """``rollouts(key, params) -> (mean return float32[], steps int32[])``:
    ``steps`` counts the env steps of the ``episodes_per_candidate`` episodes
    up to and including each one's first done (the experience a sequential
    learner would have had; the fixed-length scan simulates the rest too)."""
    cfg = config

    def episode(key, params):
        k_reset, k_run = jax.random.split(key)
        obs, state = env.reset(k_reset, env_params)

        def body(carry, key):
            obs, state, ret, alive, steps = carry
            k_act, k_env = jax.random.split(key)
            logits = _logits_of(network.apply(params, obs))
            if cfg.greedy:
                action = jnp.argmax(logits).astype(jnp.int32)
            else:
                action = jax.random.categorical(k_act, logits).astype(jnp.int32)
            obs, state, reward, term, trunc, _ = env.step(k_env, state, action, env_params)
            ret = ret + jnp.where(alive, reward.astype(jnp.float32), 0.0)
            steps = steps + alive.astype(jnp.int32)
            alive = alive & ~(term | trunc)
            return (obs, state, ret, alive, steps), None

        (_, _, ret, _, steps), _ = jax.lax.scan(
            body, (obs, state, jnp.float32(0.0), jnp.bool_(True), jnp.int32(0)),
            jax.random.split(k_run, cfg.episode_length),
        )
        return ret, steps

    def rollouts(key, params):
        keys = jax.random.split(key, cfg.episodes_per_candidate)
        ret, steps = jax.vmap(episode, in_axes=(0, None))(keys, params)
        return ret.mean(), steps.sum()

    return rollouts


def make_evaluate(
    config: ESConfig, env: Any, env_params: Any, network: Any
) -> Callable[[jax.Array, Any], jax.Array]:
    """``evaluate(key, params) -> float32[]``: mean return over
    ``config.episodes_per_candidate`` episodes of ``config.episode_length``
    steps (summed until each episode's first done)."""
    rollouts = _make_rollouts(config, env, env_params, network)
    return lambda key, params: rollouts(key, params)[0]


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
    rollouts = _make_rollouts(cfg, env, env_params, network)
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
                return jax.vmap(rollouts, in_axes=(None, 0))(key, pop)
            keys = jax.random.split(key, cfg.population_size)
            return jax.vmap(rollouts)(keys, pop)

        def generation(carry, xs):
            key, g = xs
            es_state0, best0, best_fit0, used = carry
            es_state, best_params, best_fit = es_state0, best0, best_fit0
            active = (used < cfg.max_frames) if cfg.max_frames else jnp.bool_(True)
            k_ask, k_eval, k_tell, k_center = jax.random.split(key, 4)
            pop, es_state = es.ask(k_ask, es_state, es_params)
            fitness, steps = eval_population(k_eval, pop)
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
                center, center_steps = rollouts(k_center, es.get_mean(es_state))
            else:
                center, center_steps = jnp.float32(jnp.nan), jnp.int32(0)
            n_eval = cfg.population_size + int(cfg.eval_mean)
            experienced = jnp.where(active, steps.sum() + center_steps, 0).astype(jnp.int32)
            # Past the budget: keep the previous state (nothing learned).
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(active, a, b), new, old)
            es_state = keep(es_state, es_state0)
            best_params = keep(best_params, best0)
            best_fit = jnp.where(active, best_fit, best_fit0)
            metrics = {
                "best_fitness": jnp.where(active, safe[i], jnp.nan),
                "mean_fitness": jnp.where(active, fitness.mean(), jnp.nan),
                "max_fitness_so_far": best_fit,
                "center_fitness": jnp.where(active, center, jnp.nan),
                "std": jnp.asarray(es_state.std, jnp.float32),
                "episode_steps": jnp.where(
                    active, n_eval * cfg.episodes_per_candidate * cfg.episode_length, 0
                ).astype(jnp.int32),
                "experienced_steps": experienced,
                "active": active,
                "finite": finite | ~active,
            }
            progress.tick("es generation", g, cfg.num_generations, best_fitness=best_fit,
                          mean_fitness=metrics["mean_fitness"])
            return (es_state, best_params, best_fit, used + experienced), metrics

        carry = (es_state, params0, jnp.float32(-jnp.inf), jnp.int32(0))
        keys = jax.random.split(k_gens, cfg.num_generations)
        if not cfg.max_frames:
            (es_state, best_params, best_fit, _), metrics = jax.lax.scan(
                generation, carry, (keys, jnp.arange(cfg.num_generations, dtype=jnp.int32)))
        else:
            # A while loop stops computing at the budget (a scan would still
            # simulate the remaining generations only to discard them).
            G = cfg.num_generations
            shapes = jax.eval_shape(generation, carry, (keys[0], jnp.int32(0)))[1]
            ms0 = jax.tree.map(lambda x: jnp.zeros((G,) + x.shape, x.dtype), shapes)

            def cond(c):
                g, carry, _ = c
                return (g < G) & (carry[3] < cfg.max_frames)

            def body(c):
                g, carry, ms = c
                carry, m = generation(carry, (keys[g], g))
                return g + 1, carry, jax.tree.map(lambda a, x: a.at[g].set(x), ms, m)

            g_end, (es_state, best_params, best_fit, _), ms = jax.lax.while_loop(
                cond, body, (jnp.int32(0), carry, ms0)
            )
            # Generations never run read as the budget-spent ones of a scan.
            ran = jnp.arange(G) < g_end
            fill = {
                "best_fitness": jnp.nan, "mean_fitness": jnp.nan, "center_fitness": jnp.nan,
                "max_fitness_so_far": best_fit, "std": jnp.asarray(es_state.std, jnp.float32),
                "episode_steps": 0, "experienced_steps": 0, "active": False, "finite": True,
            }
            metrics = {k: jnp.where(ran, v, jnp.asarray(fill[k], v.dtype)) for k, v in ms.items()}
        fin = metrics["finite"]
        return ESOutput(
            best_params=best_params,
            best_fitness=best_fit,
            mean_params=es.get_mean(es_state),
            metrics=metrics,
            total_env_steps=metrics["episode_steps"].sum(),
            experienced_steps=metrics["experienced_steps"].sum(),
            finite=fin.all(),
            first_nonfinite_update=jnp.where(fin.all(), -1, jnp.argmin(fin)).astype(jnp.int32),
        )

    return train
