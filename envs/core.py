"""The environment API shared by every hypejax environment.

The API follows gymnax 1.0, which users of JAX RL already know, with
termination and truncation kept apart everywhere:

    env = envs.make("Breakout")            # or "Pusher", "Pusher-pixels", ...
    params = env.default_params
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

* ``reset`` and ``step`` are pure functions of their arguments (the env object is
  static configuration), jitted, and safe under ``vmap`` and ``lax.scan``.
* ``step`` auto-resets: when ``terminated | truncated`` the returned ``obs`` and
  ``state`` are those of a fresh episode and ``info["final_observation"]`` /
  ``info["final_state"]`` hold the last ones of the finished episode. Under
  ``jit`` an unused ``final_observation`` is dead code and costs nothing.
* ``terminated`` is a true end of the MDP (no bootstrapping); ``truncated`` is a
  time limit (bootstrap from ``final_observation``).
* ``render(state, params)`` is a pure function of the state. Stepping never
  renders unless the observation kind is ``"pixels"``.
* ``true_positions(state)`` returns ground-truth object positions for tests
  and evaluation only. The HyPE pipeline (``hypejax``) never calls it.

Bad input is rejected at trace time where it can be: an action of the wrong
shape or dtype, a params object of another environment, a state of another
environment. Values are not checked (they are traced); each environment says
what an out-of-range action does.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import Any, Callable, Generic, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

S = TypeVar("S")
P = TypeVar("P")

OBS_KINDS = ("pixels", "state")


@dataclasses.dataclass(frozen=True)
class Discrete:
    """A discrete space {0, ..., n-1} of int32 scalars."""

    n: int
    shape: tuple[int, ...] = ()
    dtype: Any = jnp.int32

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, self.shape, 0, self.n, dtype=self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        x = jnp.asarray(x)
        return jnp.logical_and(x >= 0, x < self.n).all()


@dataclasses.dataclass(frozen=True)
class Box:
    """A box of arrays with elementwise bounds ``low <= x <= high``."""

    low: float
    high: float
    shape: tuple[int, ...]
    dtype: Any = jnp.float32

    def sample(self, key: jax.Array) -> jax.Array:
        if jnp.issubdtype(self.dtype, jnp.integer):
            return jax.random.randint(
                key, self.shape, int(self.low), int(self.high) + 1
            ).astype(self.dtype)
        return jax.random.uniform(
            key, self.shape, minval=self.low, maxval=self.high
        ).astype(self.dtype)

    def contains(self, x: jax.Array) -> jax.Array:
        x = jnp.asarray(x)
        return jnp.logical_and(x >= self.low, x <= self.high).all()


class EnvError(TypeError):
    """Raised at trace time for input an environment cannot accept."""


def check_count(where: str, name: str, value: Any, minimum: int) -> None:
    """Refuse a count field of env params that is not an int >= ``minimum``
    (``where``: the params class, for the message). Traced or array values
    (a params pytree under ``vmap``) are left to the env."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or isinstance(value, (float, np.floating)):
        raise EnvError(f"{where}.{name} must be an int >= {minimum}, got {value!r} ({type(value).__name__})")
    if isinstance(value, (int, np.integer)) and value < minimum:
        raise EnvError(f"{where}.{name} must be an int >= {minimum}, got {value}")


def check_action(action: Any, env_name: str) -> jax.Array:
    # Checked on the abstract value, so it works on tracers too.
    shape = jnp.shape(action)
    if shape != ():
        raise EnvError(
            f"{env_name}.step expects a scalar integer action per environment, "
            f"got shape {shape}; use jax.vmap for a batch of environments"
        )
    dtype = jnp.result_type(action)
    if not jnp.issubdtype(dtype, jnp.integer):
        raise EnvError(
            f"{env_name}.step expects an integer action, got dtype {dtype}"
        )
    return as_action(action)


_INT32 = np.iinfo(np.int32)


def as_action(action: Any) -> Any:
    """An integer action as the int32 the dynamics read. A host value beyond
    int32 (an int64 or uint64, a big Python int) becomes -1, out of range and
    so each env's documented no-op, instead of wrapping round to a valid move
    (2**32 + 2 would wrap to 2). A traced value keeps its dtype here: without
    ``jax_enable_x64`` it is at most 32 bits, and ``_step`` narrows wide ones
    the same way."""
    if isinstance(action, jax.core.Tracer):
        return action
    a = np.asarray(action)
    if a.dtype.kind in "iu" and not (_INT32.min <= int(a) <= _INT32.max):
        return np.int32(-1)
    return action


def _qualname(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


@functools.lru_cache(maxsize=None)
def _state_shapes(env: "Environment") -> list:
    """The shapes of one env's state leaves (nothing is computed)."""
    return jax.tree.leaves(jax.eval_shape(env.reset_env, jax.random.PRNGKey(0), env.default_params))



class Environment(Generic[S, P]):
    """Base class: subclasses implement ``reset_env``, ``step_env``, ``render``,
    ``state_obs``, ``true_positions`` and the spaces.

    Subclasses set the class attributes ``params_cls`` and ``state_cls`` so that
    a params or state object of another environment is refused with a clear
    error instead of failing somewhere deep inside the dynamics.
    """

    params_cls: type = object
    state_cls: type = object
    env_name: str = "Environment"

    def __init__(self, obs_kind: str = "pixels"):
        if obs_kind not in OBS_KINDS:
            raise ValueError(f"obs_kind must be one of {OBS_KINDS}, got {obs_kind!r}")
        self.obs_kind = obs_kind

    # The env object is static configuration: equal configs share compiled code.
    def __hash__(self) -> int:
        return hash((type(self), self.obs_kind))

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and self.obs_kind == other.obs_kind  # type: ignore[attr-defined]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(obs_kind={self.obs_kind!r})"

    @property
    def name(self) -> str:
        return self.env_name

    @property
    def default_params(self) -> P:
        return self.params_cls()

    # ----------------------------------------------------------------- checks
    def _check_params(self, params: Any) -> P:
        if params is None:
            return self.default_params
        if not isinstance(params, self.params_cls):
            raise EnvError(
                f"{self.name} got params of type {_qualname(type(params))}; "
                f"expected {_qualname(self.params_cls)} (a params object of another env?)"
            )
        return params

    def _check_state(self, state: Any) -> S:
        if not isinstance(state, self.state_cls):
            raise EnvError(
                f"{self.name} got a state of type {_qualname(type(state))}; "
                f"expected {_qualname(self.state_cls)} (a state of another env?)"
            )
        # A whole batch of states (every field with one extra leading axis)
        # would otherwise fail deep inside the dynamics with a broadcasting error.
        want, got = _state_shapes(self), jax.tree.leaves(state)
        if len(got) == len(want) and got:
            gs = [tuple(jnp.shape(g)) for g in got]
            ws = [tuple(w.shape) for w in want]
            if gs != ws and all(len(g) == len(w) + 1 and g[1:] == w for g, w in zip(gs, ws)) \
                    and len({g[0] for g in gs}) == 1:
                raise EnvError(
                    f"{self.name}.step got a batch of {gs[0][0]} states (a leading axis on every field); "
                    "step a batch with jax.vmap(env.step, in_axes=(0, 0, 0, None))")
        return state

    # ------------------------------------------------------------------- API
    # The public methods check types on the host (so a foreign params object
    # gets an EnvError, not a jit error about unhashable arguments), then call
    # the jitted implementations.
    def reset(self, key: jax.Array, params: P | None = None) -> tuple[jax.Array, S]:
        """Start an episode. Returns ``(obs, state)``."""
        return self._reset(key, self._check_params(params))

    def step(
        self, key: jax.Array, state: S, action: jax.Array, params: P | None = None
    ) -> tuple[jax.Array, S, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """One agent step with auto-reset.

        Returns ``(obs, state, reward, terminated, truncated, info)``; ``reward``
        is float32, the flags are bool. ``info`` holds ``final_observation``,
        ``final_state`` and the environment's own entries (see each env).
        """
        params = self._check_params(params)
        state = self._check_state(state)
        action = check_action(action, self.name)
        return self._step(key, state, action, params)

    @partial(jax.jit, static_argnums=(0,))
    def _reset(self, key: jax.Array, params: P) -> tuple[jax.Array, S]:
        state = self.reset_env(key, params)
        return self.observe(state, params), state

    @partial(jax.jit, static_argnums=(0,))
    def _step(self, key: jax.Array, state: S, action: jax.Array, params: P):
        if jnp.iinfo(action.dtype).bits > 32:  # only with jax_enable_x64
            action = jnp.where((action < _INT32.min) | (action > _INT32.max), -1, action)
        action = jnp.asarray(action, jnp.int32)
        key_step, key_reset = jax.random.split(key)
        state_st, reward, terminated, truncated, info = self.step_env(
            key_step, state, action, params
        )
        done = jnp.logical_or(terminated, truncated)
        state_re = self.reset_env(key_reset, params)
        new_state = jax.tree.map(
            lambda a, b: jnp.where(done, a, b), state_re, state_st
        )
        info = dict(info)
        info["final_state"] = state_st
        info["final_observation"] = self.observe(state_st, params)
        return (
            self.observe(new_state, params),
            new_state,
            reward.astype(jnp.float32),
            terminated,
            truncated,
            info,
        )

    def observe(self, state: S, params: P) -> jax.Array:
        """The observation of a state for this env's ``obs_kind``."""
        if self.obs_kind == "pixels":
            return self.render(state, params)
        return self.state_obs(state, params)

    def observation_space(self, params: P | None = None) -> Box:
        params = self._check_params(params)
        if self.obs_kind == "pixels":
            return self.pixel_space(params)
        return self.state_space(params)

    # ------------------------------------------------------ to be implemented
    def reset_env(self, key: jax.Array, params: P) -> S:
        raise NotImplementedError

    def step_env(
        self, key: jax.Array, state: S, action: jax.Array, params: P
    ) -> tuple[S, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """Returns ``(state, reward, terminated, truncated, info)`` without reset."""
        raise NotImplementedError

    def render(self, state: S, params: P | None = None) -> jax.Array:
        """The frame of a state, shape (84, 84)."""
        raise NotImplementedError

    def state_obs(self, state: S, params: P) -> jax.Array:
        """The perfect-perception observation (a flat float32 vector)."""
        raise NotImplementedError

    def true_positions(self, state: S) -> dict[str, jax.Array]:
        """Ground-truth (row, col) of each object. Tests and evaluation only."""
        raise NotImplementedError

    def action_space(self, params: P | None = None) -> Discrete:
        return Discrete(self.num_actions)

    @property
    def num_actions(self) -> int:
        raise NotImplementedError

    def pixel_space(self, params: P) -> Box:
        raise NotImplementedError

    def state_space(self, params: P) -> Box:
        raise NotImplementedError


# ---------------------------------------------------------------- registry
_REGISTRY: dict[str, Callable[[], Environment]] = {}


def register(name: str, factory: Callable[[], Environment]) -> None:
    """Register ``factory`` under ``name`` for :func:`make`, and with
    gymnasium as ``"hypejax/<name>-v0"`` (:func:`gymnasium_id`): after
    ``import envs``, ``gymnasium.make("hypejax/Pusher-v0")`` works."""
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory
    register_gymnasium_id(name)


def gymnasium_id(name: str) -> str:
    """The gymnasium id of a registered env name: ``"hypejax/<name>-v0"``."""
    return f"hypejax/{name}-v0"


def register_gymnasium_id(name: str) -> str:
    """Register env ``name`` with gymnasium (idempotent; the env is built, by
    :class:`envs.adapters.GymnasiumEnv`, only when gymnasium makes it)."""
    import gymnasium

    env_id = gymnasium_id(name)
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point="envs.adapters:GymnasiumEnv", kwargs={"name_or_env": name})
    return env_id


def registered() -> list[str]:
    """Names :func:`make` accepts."""
    return sorted(_REGISTRY)


def make(name: str, **kwargs: Any) -> tuple[Environment, Any]:
    """Build a registered environment: returns ``(env, default_params)``, like
    ``gymnax.make``. Keyword arguments override fields of the default params."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown environment {name!r}; known: {registered()}")
    env = _REGISTRY[name]()
    params = env.default_params
    if kwargs:
        params = params.replace(**kwargs)
    return env, params


def rollout(
    env: Environment,
    key: jax.Array,
    policy: Callable[[jax.Array, jax.Array], jax.Array] | None,
    num_steps: int,
    params: Any = None,
    render: bool = False,
) -> dict[str, jax.Array]:
    """Run ``num_steps`` of ``env`` in one ``lax.scan`` (jit it yourself).

    ``policy(key, obs) -> action``; ``None`` samples uniformly random actions.
    Returns a dict of stacked arrays with leading axis ``num_steps``: ``action``,
    ``reward``, ``terminated``, ``truncated``, ``obs`` (observation *before*
    the action) and, with ``render=True``, ``frame`` (uint8/float (84, 84)).
    """
    if not isinstance(num_steps, (int, np.integer)) or isinstance(num_steps, bool) or num_steps < 1:
        raise EnvError(f"rollout num_steps must be a positive int, got {num_steps!r}")
    params = env._check_params(params)
    key, key_reset = jax.random.split(key)
    obs, state = env.reset(key_reset, params)

    def body(carry, key):
        obs, state = carry
        key_act, key_step = jax.random.split(key)
        if policy is None:
            action = env.action_space(params).sample(key_act)
        else:
            action = policy(key_act, obs)
        out = {"obs": obs, "action": action}
        if render:
            out["frame"] = env.render(state, params)
        obs2, state2, reward, term, trunc, _ = env.step(key_step, state, action, params)
        out.update(reward=reward, terminated=term, truncated=trunc)
        return (obs2, state2), out

    _, traj = jax.lax.scan(body, (obs, state), jax.random.split(key, num_steps))
    return traj


def as_numpy(tree: Any) -> Any:
    return jax.tree.map(np.asarray, tree)
