"""Any hypejax env as a ``brax.envs.Env`` (needs the ``brax`` extra).

    from envs.brax_env import BraxEnv
    from brax.envs.wrappers import training
    env = training.wrap(BraxEnv("Breakout-state"), episode_length=2000)
    state = jax.jit(env.reset)(jax.random.split(key, 16))
    state = jax.jit(env.step)(state, actions)               # int32[16]

Semantics, where brax and our API differ:

* brax's ``step(state, action)`` takes no key: the env's key travels in
  ``state.info["rng"]`` and is split every step (so a step is a pure
  function of the state, as brax expects).
* ``done`` is the env's ``terminated`` (1.0 / 0.0). Time limits are brax's
  ``EpisodeWrapper``'s (``episode_length``), which report them in
  ``state.info["truncation"]``, the key brax's PPO bootstraps on; the env's
  own time limit does not end a brax episode (it is reported as
  ``state.info["env_truncated"]``), so the two never disagree.
* No auto-reset here: brax's ``AutoResetWrapper`` restarts a finished episode
  from the episode's cached first state (not a fresh random start).
* ``action``: an int index, or a vector of ``action_size`` scores (e.g.
  logits or a one-hot), of which the argmax is taken.
* ``obs``: float32; pixel frames scaled to [0, 1].

Every registered env is registered with brax as ``"hypejax_<name>"``
(``brax.envs.get_environment("hypejax_Breakout-state")``) when this module is imported.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax import envs as brax_envs
from brax.envs.base import Env, State

from envs import core

__all__ = ["BraxEnv", "brax_name", "register_brax"]


class BraxEnv(Env):
    """``env`` (a registered name or an :class:`envs.core.Environment`) with
    ``params`` (default: its default params) under brax's ``Env`` API."""

    def __init__(self, env: str | core.Environment, params: Any = None, **overrides: Any):
        if isinstance(env, str):
            env, default = core.make(env, **overrides)
        elif isinstance(env, core.Environment):
            default = env.default_params
            if overrides:
                default = default.replace(**overrides)
        else:
            raise TypeError(f"BraxEnv takes a registered env name or an envs.core.Environment, "
                            f"got {type(env).__name__}")
        self.env = env
        self.params = env._check_params(params) if params is not None else default

    def _obs(self, state: Any) -> jax.Array:
        obs = self.env.observe(state, self.params)
        if jnp.issubdtype(obs.dtype, jnp.integer):
            return obs.astype(jnp.float32) / 255.0
        return obs.astype(jnp.float32)

    def reset(self, rng: jax.Array) -> State:
        k_reset, k_carry = jax.random.split(rng)
        s = self.env.reset_env(k_reset, self.params)
        zero = jnp.float32(0.0)
        return State(pipeline_state=s, obs=self._obs(s), reward=zero, done=zero, metrics={},
                     info={"rng": k_carry, "env_truncated": zero})

    def step(self, state: State, action: jax.Array) -> State:
        rng, k = jax.random.split(state.info["rng"])
        a = jnp.asarray(action)
        if a.ndim == 1:
            a = jnp.argmax(a)
        elif a.ndim != 0:
            raise core.EnvError(f"BraxEnv.step expects one env's action (a scalar or [{self.action_size}] "
                                f"scores), got shape {a.shape}; batch with brax's VmapWrapper")
        a = a.astype(jnp.int32) if not jnp.issubdtype(a.dtype, jnp.integer) else core.as_action(a)
        s, r, term, trunc, _ = self.env.step_env(k, state.pipeline_state, jnp.asarray(a, jnp.int32), self.params)
        info = dict(state.info, rng=rng, env_truncated=jnp.asarray(trunc & ~term, jnp.float32))
        return state.replace(pipeline_state=s, obs=self._obs(s), reward=jnp.asarray(r, jnp.float32),
                             done=jnp.asarray(term, jnp.float32), info=info)

    @property
    def observation_size(self) -> int | tuple:
        shape = tuple(self.env.observation_space(self.params).shape)
        return shape[0] if len(shape) == 1 else shape

    @property
    def action_size(self) -> int:
        return int(self.env.num_actions)

    @property
    def backend(self) -> str:
        return "hypejax"


def brax_name(name: str) -> str:
    """The brax name of a registered env: ``"hypejax_<name>"``."""
    return f"hypejax_{name}"


def register_brax() -> list[str]:
    """Register every :func:`envs.core.registered` env with brax (idempotent)."""
    names = []
    for name in core.registered():
        brax_envs.register_environment(brax_name(name), lambda _n=name, **kw: BraxEnv(_n, **kw))
        names.append(brax_name(name))
    return names


register_brax()
