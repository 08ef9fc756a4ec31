"""Adapters from hypejax environments to the gymnax and gymnasium APIs.

* :class:`GymnaxEnv` is a ``gymnax.environments.environment.Environment``
  (gymnax 1.0.1), so PureJaxRL-style training code and gymnax's own wrappers
  (``gymnax.wrappers.purerl.LogWrapper``, ``FlattenObservationWrapper``,
  ``StickyActionWrapper``, ``GymnaxToGymWrapper``...) run on any of our envs.
  For the same keys its trajectory equals ours: gymnax's ``step`` splits the
  key into (step, reset) exactly like :meth:`envs.core.Environment.step`.
* :class:`GymnasiumEnv` is a host-side, single ``gymnasium.Env`` (numpy
  observations, gymnasium spaces, no auto-reset: call ``reset`` after an
  episode ends, as gymnasium expects). :func:`register_gymnasium` registers
  every env of :func:`envs.core.registered` as ``"hypejax/<name>-v0"``.

gymnax 1.0.1 computes truncation itself, after ``step_env``, from
``is_truncated(state, params)``, while our ``step_env`` returns it. The gymnax
adapter therefore wraps our state in :class:`GymnaxState`, which carries the
``terminated`` / ``truncated`` flags of the step that produced it (False after
a reset); ``is_truncated`` / ``is_terminated`` read them. ``state_space``
(gymnax's description of the state pytree) is not provided.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment as gx_env
from gymnax.environments import spaces as gx_spaces

from envs import core


# ------------------------------------------------------------------ spaces
def to_gymnax_space(space: core.Box | core.Discrete) -> gx_spaces.Space:
    """Our :class:`~envs.core.Box` / :class:`~envs.core.Discrete` as gymnax spaces."""
    if isinstance(space, core.Discrete):
        if space.shape != ():
            raise ValueError(f"only scalar Discrete spaces convert, got shape {space.shape}")
        return gx_spaces.Discrete(space.n, dtype=space.dtype)
    if isinstance(space, core.Box):
        return gx_spaces.Box(space.low, space.high, tuple(space.shape), space.dtype)
    raise TypeError(f"cannot convert a {type(space).__name__} to a gymnax space")


def to_gymnasium_space(space: core.Box | core.Discrete) -> gymnasium.spaces.Space:
    """Our :class:`~envs.core.Box` / :class:`~envs.core.Discrete` as gymnasium spaces."""
    if isinstance(space, core.Discrete):
        if space.shape != ():
            raise ValueError(f"only scalar Discrete spaces convert, got shape {space.shape}")
        return gymnasium.spaces.Discrete(space.n)
    if isinstance(space, core.Box):
        dtype = np.dtype(space.dtype)
        return gymnasium.spaces.Box(
            low=np.asarray(space.low, dtype).item(),
            high=np.asarray(space.high, dtype).item(),
            shape=tuple(space.shape),
            dtype=dtype,
        )
    raise TypeError(f"cannot convert a {type(space).__name__} to a gymnasium space")


# ------------------------------------------------------------------ gymnax
@struct.dataclass
class GymnaxState:
    """Our env state plus the flags of the step that produced it (bool scalars)."""

    env_state: Any
    terminated: jax.Array
    truncated: jax.Array


class GymnaxEnv(gx_env.Environment):
    """A hypejax environment as a gymnax 1.0.1 ``Environment``.

    ``reset(key, params) -> (obs, GymnaxState)`` and
    ``step(key, state, action, params) -> (obs, state, reward, terminated,
    truncated, info)`` with gymnax's auto-reset; obs, reward and flags are
    those of the wrapped env (``info`` holds its entries plus gymnax's
    ``terminated``, ``truncated``, ``final_observation``). Params are the
    wrapped env's params. Actions must be integer scalars, as in our envs.
    """

    def __init__(self, env: core.Environment):
        if not isinstance(env, core.Environment):
            raise TypeError(
                f"GymnaxEnv wraps an envs.core.Environment, got {type(env).__name__}"
            )
        super().__init__()
        self._env = env

    # Static configuration: equal wrapped envs share compiled code.
    def __hash__(self) -> int:
        return hash((GymnaxEnv, self._env))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, GymnaxEnv) and self._env == other._env

    def __repr__(self) -> str:
        return f"GymnaxEnv({self._env!r})"

    @property
    def wrapped(self) -> core.Environment:
        return self._env

    @property
    def name(self) -> str:
        return self._env.name

    @property
    def default_params(self) -> Any:
        return self._env.default_params

    @property
    def num_actions(self) -> int:
        return self._env.num_actions

    def step_env(
        self, key: jax.Array, state: GymnaxState, action: Any, params: Any
    ) -> tuple[jax.Array, GymnaxState, jax.Array, jax.Array, dict[str, Any]]:
        params = self._env._check_params(params)
        if not isinstance(state, GymnaxState):
            raise core.EnvError(
                f"GymnaxEnv got a state of type {type(state).__name__}; expected GymnaxState"
            )
        env_state = self._env._check_state(state.env_state)
        action = core.check_action(action, self.name)
        env_state, reward, terminated, truncated, info = self._env.step_env(
            key, env_state, action, params
        )
        new_state = GymnaxState(env_state, jnp.asarray(terminated), jnp.asarray(truncated))
        obs = self._env.observe(env_state, params)
        return obs, new_state, reward.astype(jnp.float32), terminated, dict(info)

    def reset_env(self, key: jax.Array, params: Any) -> tuple[jax.Array, GymnaxState]:
        params = self._env._check_params(params)
        env_state = self._env.reset_env(key, params)
        state = GymnaxState(env_state, jnp.bool_(False), jnp.bool_(False))
        return self._env.observe(env_state, params), state

    def observe(self, key: jax.Array, state: GymnaxState, action: Any, params: Any) -> jax.Array:
        return self.get_obs(state, params, key)

    def get_obs(self, state: GymnaxState, params: Any = None, key: Any = None) -> jax.Array:
        params = self._env._check_params(params)
        return self._env.observe(state.env_state, params)

    def is_terminated(self, state: GymnaxState, params: Any) -> jax.Array:
        return state.terminated

    def is_truncated(self, state: GymnaxState, params: Any) -> jax.Array:
        return state.truncated

    def render(self, state: GymnaxState, params: Any = None) -> jax.Array:
        return self._env.render(state.env_state, params)

    def action_space(self, params: Any = None) -> gx_spaces.Discrete:
        return to_gymnax_space(self._env.action_space(params))

    def observation_space(self, params: Any = None) -> gx_spaces.Box:
        return to_gymnax_space(self._env.observation_space(params))


# --------------------------------------------------------------- gymnasium
@partial(jax.jit, static_argnums=0)
def _host_reset(env: core.Environment, key: jax.Array, params: Any):
    state = env.reset_env(key, params)
    return env.observe(state, params), state


@partial(jax.jit, static_argnums=0)
def _host_step(env: core.Environment, key: jax.Array, state: Any, action: jax.Array, params: Any):
    state, reward, terminated, truncated, info = env.step_env(key, state, action, params)
    return env.observe(state, params), state, reward.astype(jnp.float32), terminated, truncated, info


@partial(jax.jit, static_argnums=0)
def _host_render(env: core.Environment, state: Any, params: Any):
    return env.render(state, params)


def _to_rgb(frame: np.ndarray) -> np.ndarray:
    """A (H, W) frame (uint8, or float in [0, 1]) as uint8 (H, W, 3)."""
    if np.issubdtype(frame.dtype, np.floating):
        frame = np.clip(np.rint(frame * 255.0), 0, 255)
    frame = frame.astype(np.uint8)
    return np.repeat(frame[..., None], 3, axis=-1)


class GymnasiumEnv(gymnasium.Env):
    """One hypejax environment as a host-side ``gymnasium.Env``.

    ``name_or_env``: a registered name (``"Pusher"``, ``"Breakout"``, ...) or an
    :class:`envs.core.Environment`. ``seed`` seeds the first ``reset`` that is
    not given a seed of its own. ``render_mode``: ``None`` or ``"rgb_array"``
    (``render()`` returns uint8 (84, 84, 3)). ``params`` overrides the env's
    default params.

    Observations are numpy arrays of the env's observation dtype; ``step``
    returns ``(obs, reward: float, terminated: bool, truncated: bool, info)``
    and does not auto-reset. Actions outside the action space raise
    ValueError. The JAX key is drawn from ``self.np_random`` when ``reset``
    is seeded, then split for every reset and step, so a seed fixes the
    whole sequence of episodes.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        name_or_env: str | core.Environment,
        seed: int | None = None,
        render_mode: str | None = None,
        params: Any = None,
    ):
        if isinstance(name_or_env, str):
            env, default = core.make(name_or_env)
        elif isinstance(name_or_env, core.Environment):
            env, default = name_or_env, name_or_env.default_params
        else:
            raise TypeError(
                "GymnasiumEnv takes a registered env name or an envs.core.Environment, "
                f"got {type(name_or_env).__name__}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.env = env
        self.params = env._check_params(params if params is not None else default)
        self.render_mode = render_mode
        self.action_space = to_gymnasium_space(env.action_space(self.params))
        self.observation_space = to_gymnasium_space(env.observation_space(self.params))
        self._seed = seed
        self._key: jax.Array | None = None
        self._state: Any = None

    def _next_key(self) -> jax.Array:
        self._key, key = jax.random.split(self._key)
        return key

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and self._key is None:
            seed = self._seed
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        obs, self._state = _host_reset(self.env, self._next_key(), self.params)
        return np.asarray(obs), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        obs, self._state, reward, terminated, truncated, info = _host_step(
            self.env, self._next_key(), self._state, jnp.int32(int(action)), self.params
        )
        info = {k: np.asarray(v) for k, v in info.items()}
        return np.asarray(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        return _to_rgb(np.asarray(_host_render(self.env, self._state, self.params)))

    @property
    def state(self) -> Any:
        """The current JAX state of the wrapped env (None before ``reset``)."""
        return self._state


gymnasium_id = core.gymnasium_id


def register_gymnasium() -> list[str]:
    """Register every :func:`envs.core.registered` env with gymnasium (idempotent;
    :func:`envs.core.register` already does it for each); returns the ids,
    usable as ``gymnasium.make("hypejax/Pusher-v0")``."""
    return [core.register_gymnasium_id(name) for name in core.registered()]
