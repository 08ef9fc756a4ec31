"""What brax 0.14.2 needs to train on our envs with jax 0.10 (imported only when brax is used).

* :func:`device_put_replicated`: brax's ``ppo``, ``sac`` and ``apg`` trainers
  call ``jax.device_put_replicated``, which jax 0.10.0 removed. :func:`patch`
  puts this replacement in its place when, and only when, jax lacks it: the
  leaves stacked once per device and placed with a ``NamedSharding`` over an
  axis named ``"i"`` (brax's pmap axis name, so its pmapped steps see the
  layout they expect and compile once). Remove it when a brax release after
  0.14.2 (upstream fixed the call) is the lowest we support.
* :class:`Categorical`, :func:`make_discrete_ppo_networks` and
  :func:`make_discrete_es_networks`: brax ships no
  distribution over discrete actions; this one lets brax PPO train on our
  discrete-action envs. It exposes ``loc`` / ``scale`` because brax's PPO
  loss logs them for every distribution (here: the logits' mean and spread).
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["device_put_replicated", "patch", "Categorical", "CategoricalDistribution", "make_discrete_ppo_networks",
           "make_discrete_es_networks"]


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """``x`` with every leaf stacked ``len(devices)`` times along a new leading
    axis, one slice per device (what ``jax.device_put_replicated`` did)."""
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs at least one device")
    sharding = NamedSharding(Mesh(np.asarray(devices), ("i",)), PartitionSpec("i"))

    def put(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape), sharding)

    return jax.tree.map(put, x)


def patch() -> bool:
    """Give jax a ``device_put_replicated`` if it has none (True when it did)."""
    if hasattr(jax, "device_put_replicated"):
        return False
    jax.device_put_replicated = device_put_replicated  # brax's trainers look it up on jax
    return True


class Categorical:
    """A categorical distribution over the last axis of ``logits``, in the
    shape brax's PPO uses a distribution (``sample(seed)``, ``mode``,
    ``log_prob``, ``entropy``, ``kl_divergence``, ``loc``, ``scale``)."""

    def __init__(self, logits: jax.Array):
        self.logits = jax.nn.log_softmax(logits, axis=-1)
        self.loc = jnp.mean(logits, axis=-1)
        self.scale = jnp.std(logits, axis=-1)

    def sample(self, seed: jax.Array) -> jax.Array:
        return jax.random.categorical(seed, self.logits, axis=-1)

    def mode(self) -> jax.Array:
        return jnp.argmax(self.logits, axis=-1)

    def log_prob(self, x: jax.Array) -> jax.Array:
        idx = jnp.asarray(x).astype(jnp.int32)[..., None]
        return jnp.take_along_axis(self.logits, idx, axis=-1)[..., 0]

    def entropy(self) -> jax.Array:
        return -jnp.sum(jnp.exp(self.logits) * self.logits, axis=-1)

    def kl_divergence(self, other: "Categorical") -> jax.Array:
        return jnp.sum(jnp.exp(self.logits) * (self.logits - other.logits), axis=-1)


class _Identity:
    def forward(self, x):
        return x

    def inverse(self, x):
        return x

    def forward_log_det_jacobian(self, x):
        return jnp.zeros(jnp.shape(x), jnp.float32)


def CategoricalDistribution(num_actions: int) -> Any:
    """A ``brax.training.distribution.ParametricDistribution`` over
    ``num_actions`` discrete actions (parameters: the logits; events: int32
    action indices; event rank 0)."""
    from brax.training import distribution

    class _Categorical(distribution.ParametricDistribution):
        def __init__(self):
            super().__init__(param_size=int(num_actions), postprocessor=_Identity(), event_ndims=0,
                             reparametrizable=False)

        def create_dist(self, parameters):
            return Categorical(parameters)

    return _Categorical()


def _logits_network(observation_size: Any, num_actions: int, preprocess_observations_fn: Any,
                    hidden_layer_sizes: Sequence[int], activation: Any) -> Any:
    """brax's policy MLP to ``num_actions`` logits and the categorical over them."""
    import flax.linen as nn
    from brax.training import networks, types

    dist = CategoricalDistribution(num_actions)
    policy = networks.make_policy_network(
        dist.param_size, observation_size,
        preprocess_observations_fn=preprocess_observations_fn or types.identity_observation_preprocessor,
        hidden_layer_sizes=tuple(hidden_layer_sizes), activation=activation or nn.tanh,
        distribution_type="tanh_normal")  # "tanh_normal": a plain MLP head
    return policy, dist


def make_discrete_ppo_networks(observation_size: Any, action_size: int, preprocess_observations_fn: Any = None,
                               policy_hidden_layer_sizes: Sequence[int] = (64, 64),
                               value_hidden_layer_sizes: Sequence[int] = (64, 64), activation: Any = None,
                               **_: Any) -> Any:
    """brax ``PPONetworks`` for discrete actions: an MLP to ``action_size``
    logits (a :func:`CategoricalDistribution`) and an MLP value. Takes the
    arguments brax's ``ppo.train`` passes a ``network_factory``."""
    import flax.linen as nn
    from brax.training import networks, types
    from brax.training.agents.ppo import networks as ppo_networks

    policy, dist = _logits_network(observation_size, action_size, preprocess_observations_fn,
                                   policy_hidden_layer_sizes, activation)
    value = networks.make_value_network(
        observation_size, preprocess_observations_fn=preprocess_observations_fn or types.identity_observation_preprocessor,
        hidden_layer_sizes=value_hidden_layer_sizes, activation=activation or nn.tanh)
    return ppo_networks.PPONetworks(policy_network=policy, value_network=value, parametric_action_distribution=dist)


def make_discrete_es_networks(observation_size: Any, action_size: int, preprocess_observations_fn: Any = None,
                              hidden_layer_sizes: Sequence[int] = (), activation: Any = None, **_: Any) -> Any:
    """brax ``ESNetworks`` for discrete actions: an MLP (default: linear) to
    ``action_size`` logits of a :func:`CategoricalDistribution`. Takes the
    arguments brax's ``es.train`` passes a ``network_factory``."""
    from brax.training.agents.es import networks as es_networks

    policy, dist = _logits_network(observation_size, action_size, preprocess_observations_fn,
                                   hidden_layer_sizes, activation)
    return es_networks.ESNetworks(policy_network=policy, parametric_action_distribution=dist)
