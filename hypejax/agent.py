"""A learned hierarchy as a policy for a batch of envs: jittable ``init`` / ``step``.

    policy = hypejax.load_policy("runs/breakout-quick-seed0")
    env, env_params = policy.make_env()
    keys = jax.random.split(key, 8)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
    carry = policy.init(obs)
    action, carry = policy.step(key, obs, carry)                 # int32[8]
    obs, state, r, term, trunc, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, state, action, env_params)
    carry = policy.reset(term | trunc, obs, carry)              # where an episode ended

The policy holds one top option of the hierarchy for whole episodes, as the
experiments' final test does (:func:`hypejax.rollouts.score_options`); with
the same keys it takes the same actions.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import envs
from hypejax import hierarchy as hi

__all__ = ["Policy", "load_policy"]


@struct.dataclass
class Policy:
    """Top option ``option`` of ``hierarchy`` held throughout (an empty
    hierarchy: a uniformly random primitive action every step); ``greedy``:
    every level acts by argmax. A pytree (pass it to ``jit``); ``env_name`` /
    ``env_overrides`` name the env it was learned on (:meth:`make_env`)."""

    hierarchy: hi.Hierarchy
    option: int = struct.field(pytree_node=False, default=0)
    greedy: bool = struct.field(pytree_node=False, default=False)
    env_name: str = struct.field(pytree_node=False, default="")
    env_overrides: tuple = struct.field(pytree_node=False, default=())

    def make_env(self) -> tuple[Any, Any]:
        """``(env, env_params)`` of the env the hierarchy was learned on."""
        if not self.env_name:
            raise ValueError("this policy names no env (env_name is empty); make the env yourself")
        return envs.make(self.env_name, **dict(self.env_overrides))

    def init(self, obs: jax.Array) -> Any:
        """The execution state at the first observations ``obs`` [N, ...] of
        N episodes (a batched :class:`hypejax.hierarchy.HState`)."""
        return jax.vmap(lambda o: hi.init_hstate(self.hierarchy, o))(obs)

    def step(self, key: jax.Array, obs: jax.Array, carry: Any) -> tuple[jax.Array, Any]:
        """``(actions int32[N], carry)`` for observations ``obs`` [N, ...];
        ``key``: one PRNG key (split into N) or N keys, one per env."""
        n = obs.shape[0]
        typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
        keys = jax.random.split(key, n) if key.ndim == (0 if typed else 1) else key
        if keys.shape[0] != n:
            raise ValueError(f"step got {keys.shape[0]} keys for {n} observations")
        h, opt = self.hierarchy, jnp.int32(self.option)
        if not h.depth:
            a = jax.vmap(lambda k: jax.random.randint(k, (), 0, h.num_primitives, dtype=jnp.int32))(keys)
            return a, carry
        return jax.vmap(lambda k, o, hs: hi.act(k, h, hs, o, opt, self.greedy))(keys, obs, carry)

    def reset(self, done: jax.Array, obs: jax.Array, carry: Any) -> Any:
        """``carry`` with the envs where ``done`` (bool[N]) started afresh at ``obs``."""
        fresh = self.init(obs)
        pick = lambda f, c: jnp.where(done.reshape(done.shape + (1,) * (c.ndim - 1)), f, c)
        return jax.tree.map(pick, fresh, carry)


def load_policy(run_dir: str | Path, option: int | None = None, greedy: bool | None = None) -> Policy:
    """The policy a run left in ``run_dir``.

    ``option`` (default: the experiment's test option from ``results.json``,
    else the option the loop scored highest in ``metrics.jsonl``, else 0) and
    ``greedy`` (default: the experiment's test setting, else False)."""
    from hypejax import loop, runs  # the loop imports most of hypejax: only when loading

    run_dir = Path(run_dir)
    run = loop.load_hierarchy(run_dir)
    test = {}
    if (run_dir / "results.json").is_file():
        try:
            test = dict(json.loads((run_dir / "results.json").read_text()).get("test") or {})
        except (ValueError, TypeError, AttributeError):
            test = {}
    if option is None:
        option = test["option"] if "option" in test else loop.best_option(runs.read_log(run_dir))
    if greedy is None:
        greedy = bool(test.get("greedy", False))
    num_top = run.hierarchy.num_top
    if not (isinstance(option, int) and 0 <= option < num_top):
        raise ValueError(f"option must be an int in [0, {num_top}) for this hierarchy, got {option!r}")
    return Policy(run.hierarchy, int(option), bool(greedy), run.env, tuple(run.env_overrides))
