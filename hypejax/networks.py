"""Option policy networks (paper Sec. III.C, Eq. 7).

Every network maps a flat float observation to ``(logits, value)`` so that the
generic PPO learner (:mod:`hypejax.ppo`) can train it:

* :class:`MeanEmbeddingPolicy`: Eq. (7), softmax(W_ff mean_l ReLU(W_emb psi_l)),
  where psi_l are the L two-dimensional object features of
  :func:`object_features`; the observation is the L features flattened.
* :class:`MLPPolicy`: a plain MLP on the same flat features.
* :class:`OptionSetPolicy`: K independent copies of one of the above with
  parameters stacked on a leading axis; its observation is
  ``[one_hot(k) (K), features]`` and it returns the logits/value of option k,
  so one PPO run trains all K options of an option set together (Sec. III.C).
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from hypejax import checkpoint
from hypejax.initializers import orthogonal

# Order of the features psi_l in :func:`object_features`.
FEATURE_NAMES = ("source", "target", "relative", "source_velocity", "target_velocity")
NUM_FEATURES = len(FEATURE_NAMES)
# Rows :func:`object_features` appends when given the position of the object
# the level below acts through (``OptionSet.observe_below``).
BELOW_FEATURE_NAMES = ("below", "below_relative")
COORDINATES = ("row", "col")
# One name per scalar of the flattened features, e.g. "relative.col".
SCALAR_NAMES = tuple(f"{f}.{c}" for f in FEATURE_NAMES for c in COORDINATES)


def feature_indices(names: Sequence[str]) -> tuple[int, ...]:
    """Positions in the flattened :func:`object_features` (float[2L]) of the
    named inputs: a feature row (``"relative"``: both coordinates) or one
    scalar (``"relative.col"``). Raises ValueError on an unknown or repeated
    name."""
    idx: list[int] = []
    for n in names:
        if n in FEATURE_NAMES:
            i = FEATURE_NAMES.index(n)
            idx += [2 * i, 2 * i + 1]
        elif n in SCALAR_NAMES:
            idx.append(SCALAR_NAMES.index(n))
        else:
            raise ValueError(f"unknown feature {n!r}; expected one of {FEATURE_NAMES} or {SCALAR_NAMES}")
    if not idx or len(set(idx)) != len(idx):
        raise ValueError(f"features must name distinct inputs, got {tuple(names)!r}")
    return tuple(idx)


def object_features(
    src: Any,
    tar: Any,
    src_prev: Any,
    tar_prev: Any,
    pos_scale: float = 84.0,
    vel_scale: float = 4.0,
    rel_scale: float | None = None,
    below: Any = None,
) -> jax.Array:
    """Features psi_l(phi_src, phi_tar) of Eq. (7): float32[L=5, 2], or
    float32[7, 2] with ``below``.

    Rows: source position, target position, target - source, source velocity,
    target velocity (velocities are the last one-step displacements
    ``x_t - x_{t-1}``). Positions are divided by ``pos_scale`` (the 84 px
    frame) and velocities by ``vel_scale`` (pixels/step) so that all features
    are O(1); the relative position is divided by ``rel_scale`` (default:
    ``pos_scale``). A small ``rel_scale`` (e.g. 10 px) makes the few pixels
    that decide an interaction (is the ball left or right of the paddle?)
    visible to a policy searched by CMA-ES, whose initial weights are O(1).
    All inputs float[2] (row, col) pixels.

    ``below`` (float[2] pixels, optional): the position of the object the
    options one level down act through (under a reward level over block
    options, the gripper). It adds two rows, ``below / pos_scale`` and
    ``(below - src) / rel_scale`` (:data:`BELOW_FEATURE_NAMES`). Eq. (7)
    gives a level only its source and target; which of the options below
    can act at once (the gripper already beside the block) is not in them.
    """
    rel_scale = pos_scale if rel_scale is None else rel_scale
    src, tar, src_prev, tar_prev = (
        jnp.asarray(x, jnp.float32) for x in (src, tar, src_prev, tar_prev)
    )
    for name, x in (("src", src), ("tar", tar), ("src_prev", src_prev), ("tar_prev", tar_prev)):
        if x.shape != (2,):
            raise ValueError(f"{name} must be a (row, col) position of shape (2,), got {x.shape}")
    rows = [
        src / pos_scale,
        tar / pos_scale,
        (tar - src) / rel_scale,
        (src - src_prev) / vel_scale,
        (tar - tar_prev) / vel_scale,
    ]
    if below is not None:
        below = jnp.asarray(below, jnp.float32)
        if below.shape != (2,):
            raise ValueError(f"below must be a (row, col) position of shape (2,), got {below.shape}")
        rows += [below / pos_scale, (below - src) / rel_scale]
    return jnp.stack(rows)


def _check_flat(x: jax.Array, name: str) -> jax.Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(f"{name} expects a float observation, got dtype {x.dtype}")
    if x.ndim < 1:
        raise ValueError(f"{name} expects an observation of shape [..., F], got a scalar")
    return x


@checkpoint.register
class MeanEmbeddingPolicy(nn.Module):
    """Eq. (7): logits = W_ff (1/L) sum_l ReLU(W_emb psi_l + b_emb) + b_ff.

    Input float[..., 2L] (L two-dimensional features, flattened row-major as
    :func:`object_features` ``.reshape(-1)``). Output ``(logits float[..., A],
    value float[...])``. The critic has its own embedding (``W_emb_v``) so that
    value regression does not move the policy's features; the pooling makes
    both invariant to the order of the features l.
    """

    num_actions: int
    embed_dim: int = 128  # N; the paper's pusher used 4096
    feature_dim: int = 2

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = _check_flat(x, "MeanEmbeddingPolicy")
        if x.shape[-1] % self.feature_dim:
            raise ValueError(
                f"MeanEmbeddingPolicy expects L*{self.feature_dim} inputs, got {x.shape[-1]}"
            )
        psi = x.reshape(x.shape[:-1] + (-1, self.feature_dim))  # [..., L, 2]
        h = nn.relu(nn.Dense(self.embed_dim, name="W_emb")(psi)).mean(axis=-2)
        logits = nn.Dense(
            self.num_actions, name="W_ff", kernel_init=orthogonal(0.01)
        )(h)
        hv = nn.relu(nn.Dense(self.embed_dim, name="W_emb_v")(psi)).mean(axis=-2)
        value = nn.Dense(1, name="W_v", kernel_init=orthogonal(1.0))(hv)
        return logits, value[..., 0]


@checkpoint.register
class MLPPolicy(nn.Module):
    """MLP actor and critic (separate towers, tanh): float[..., F] ->
    ``(logits float[..., A], value float[...])``."""

    num_actions: int
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = _check_flat(x, "MLPPolicy")
        a = x
        v = x
        for i, width in enumerate(self.hidden):
            a = nn.tanh(nn.Dense(width, kernel_init=orthogonal(2**0.5), name=f"pi_{i}")(a))
            v = nn.tanh(nn.Dense(width, kernel_init=orthogonal(2**0.5), name=f"v_{i}")(v))
        logits = nn.Dense(
            self.num_actions, kernel_init=orthogonal(0.01), name="pi_out"
        )(a)
        value = nn.Dense(1, kernel_init=orthogonal(1.0), name="v_out")(v)
        return logits, value[..., 0]


@checkpoint.register
class OptionSetPolicy(nn.Module):
    """K independent option policies with stacked parameters.

    Input float[..., K + F] = ``[one_hot(k), features]``; the option index is
    the argmax of the first K entries. Every head is evaluated and the outputs
    of option k selected (K is small, and evaluating all heads keeps the
    batch dense and vmappable). Parameters of ``policy`` get a leading axis K:
    ``params["params"]["options"][...]`` has shape ``[K, ...]``; head k is
    ``jax.tree.map(lambda p: p[k], ...)``.

    Output ``(logits float[..., A], value float[...])`` of the selected option.
    """

    num_options: int
    policy: nn.Module

    def setup(self):
        if self.num_options < 1:
            raise ValueError(f"OptionSetPolicy needs num_options >= 1, got {self.num_options}")
        self.options = nn.vmap(
            type(self.policy),
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_options,
        )(**_module_fields(self.policy))

    def all_options(self, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Outputs of all heads: (float[K, ..., A], float[K, ...])."""
        return self.options(features)

    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = _check_flat(x, "OptionSetPolicy")
        k_dim = self.num_options
        if x.shape[-1] <= k_dim:
            raise ValueError(
                f"OptionSetPolicy expects [one_hot({k_dim}), features], got {x.shape[-1]} inputs"
            )
        k = jnp.argmax(x[..., :k_dim], axis=-1)
        logits, value = self.options(x[..., k_dim:])  # [K, ..., A], [K, ...]
        sel = jax.nn.one_hot(k, k_dim, dtype=logits.dtype)  # [..., K]
        logits = jnp.einsum("k...a,...k->...a", logits, sel)
        value = jnp.einsum("k...,...k->...", value, sel)
        return logits, value


def _module_fields(module: nn.Module) -> dict[str, Any]:
    # The dataclass fields of a (unbound) module, minus flax's bookkeeping.
    import dataclasses

    return {
        f.name: getattr(module, f.name)
        for f in dataclasses.fields(module)
        if f.init and f.name not in ("parent", "name")
    }


def option_observation(k: Any, num_options: int, features: Any) -> jax.Array:
    """``[one_hot(k), features.reshape(-1)]``: float32[K + F], the input of
    :class:`OptionSetPolicy`."""
    features = jnp.asarray(features, jnp.float32).reshape(-1)
    return jnp.concatenate([jax.nn.one_hot(k, num_options, dtype=jnp.float32), features])


def option_params(params: Any, k: int) -> Any:
    """Parameters of head k of an :class:`OptionSetPolicy` (leading axis dropped)."""
    return jax.tree.map(lambda p: p[k], params)


@checkpoint.register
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
