"""Proximal Policy Optimization (Schulman et al. 2017) in the PureJaxRL pattern.

The whole training run (rollouts, GAE, epochs of minibatch updates) is one
jittable function, so that ``jax.vmap(train)(keys)`` trains many seeds and
``jax.vmap(train)(keys, hparams)`` runs a hyperparameter sweep in a single
compiled call. This is the actor-critic learner of HyPE's hypothesis evaluation
(Sec. III.C): the pusher options are trained with it.

Generic over the environment and the network:

* ``env`` is any object with the hypejax / gymnax 1.0 API (see :mod:`envs.core`):
  ``obs, state = env.reset(key, params)`` and
  ``obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)``
  with auto-reset and ``info["final_observation"]``. gymnax 1.0 environments
  (``gymnax.make("CartPole-v1")``) satisfy it as they are. The observation must
  be a float vector; the action a scalar integer.
* ``network`` is any flax module whose ``apply(params, obs)`` maps ONE
  observation ``float32[obs_dim]`` to ``(logits float32[num_actions],
  value float32[])``. It is called through ``jax.vmap``, so networks that
  accept a batch work as well.

Truncation is kept apart from termination in GAE: a terminated step does not
bootstrap, a truncated one bootstraps from ``V(info["final_observation"])``.

Metrics are per-update summaries only (never every transition of every
update) so that long runs and big vmaps keep a bounded memory footprint.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from hypejax import progress

__all__ = [
    "PPOConfig",
    "PPOHParams",
    "TrainOutput",
    "NonFiniteLossError",
    "make_train",
    "make_rollout",
    "RolloutOutput",
    "compute_gae",
    "check_finite",
    "HPARAM_RANGES",
    "hparams_out_of_range",
    "describe_hparam_mask",
]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Static PPO configuration (shapes and switches; hashable).

    The float fields are the defaults of :class:`PPOHParams`; they can be
    overridden per call with traced values (for sweeps).

    Attributes:
        num_envs: parallel environments per learner.
        num_steps: rollout length per environment per update.
        total_timesteps: environment steps per learner; the run does
            ``total_timesteps // (num_envs * num_steps)`` updates.
        update_epochs: passes over each rollout.
        num_minibatches: minibatches per epoch (must divide num_envs*num_steps).
        gamma, gae_lambda: discount and GAE lambda.
        clip_eps: PPO ratio clip (also the value clip when ``clip_value``).
        ent_coef, vf_coef: entropy bonus and value-loss weights.
        max_grad_norm: global gradient-norm clip.
        lr: Adam learning rate (initial value when ``anneal_lr``).
        anneal_lr: linearly anneal the learning rate to 0 over the updates.
        normalize_advantages: standardise advantages per minibatch.
        clip_value: PPO-style clipped value loss.
        bootstrap_truncation: bootstrap truncated steps from
            ``V(final_observation)``; switch off only for envs that never
            truncate (it costs one extra value pass over the rollout).
        adam_eps: Adam epsilon.
        stop_return: when set, training ends early once the learner already
            earns it: after an update whose most recent finished episodes
            (whole updates, newest first, until they hold ``stop_episodes``)
            have a mean undiscounted return >= ``stop_return``, later updates
            take no environment steps and leave the parameters as they are.
            A learner whose task has a success return (1 per solved
            episode) then spends its budget only until it solves the task
            that often. The test is repeated after every update, so one
            lucky window stops the run too (unless ``stop_windows`` asks for
            more): read the threshold as a point estimate looked at many
            times, not as a confidence bound. None trains for the whole
            budget.
        stop_episodes: finished episodes the ``stop_return`` test reads
            (read from at most the last ``stop_episodes`` updates).
        stop_windows: windows in a row that must reach ``stop_return``
            before training stops: the first as above, each later one the
            whole updates after the window before until they hold
            ``stop_episodes`` episodes of their own; one that misses starts
            the test over. A policy below the threshold that passes one
            window by luck rarely passes the next as well.
    """

    num_envs: int = 4
    num_steps: int = 128
    total_timesteps: int = 100_000
    update_epochs: int = 4
    num_minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    lr: float = 2.5e-4
    anneal_lr: bool = True
    normalize_advantages: bool = True
    clip_value: bool = True
    bootstrap_truncation: bool = True
    adam_eps: float = 1e-5
    stop_return: float | None = None
    stop_episodes: int = 64
    stop_windows: int = 1

    def __post_init__(self) -> None:
        for name in ("num_envs", "num_steps", "total_timesteps", "update_epochs",
                     "num_minibatches", "stop_episodes"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"PPOConfig.{name} must be a positive int, got {v!r}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"PPOConfig.num_minibatches={self.num_minibatches} must divide "
                f"num_envs*num_steps={self.batch_size}"
            )
        if self.num_updates < 1:
            raise ValueError(
                f"PPOConfig.total_timesteps={self.total_timesteps} is less than one "
                f"rollout (num_envs*num_steps={self.batch_size})"
            )
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(
                f"gamma and gae_lambda must lie in [0, 1], got {self.gamma}, {self.gae_lambda}"
            )
        for name in ("clip_eps", "lr", "max_grad_norm", "adam_eps"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"PPOConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("ent_coef", "vf_coef"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"PPOConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.stop_return is not None and (isinstance(self.stop_return, bool)
                                             or not np.isfinite(self.stop_return)):
            raise ValueError(f"PPOConfig.stop_return must be a finite number or None, got {self.stop_return!r}")
        if (not isinstance(self.stop_windows, (int, np.integer)) or isinstance(self.stop_windows, bool)
                or self.stop_windows < 1):
            raise ValueError(f"PPOConfig.stop_windows must be an int >= 1, got {self.stop_windows!r}")

    @property
    def batch_size(self) -> int:
        """Transitions per update: ``num_envs * num_steps``."""
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        return self.total_timesteps // self.batch_size

    def hparams(self) -> "PPOHParams":
        """The config's float hyperparameters as a :class:`PPOHParams`."""
        return PPOHParams(
            lr=self.lr, ent_coef=self.ent_coef, clip_eps=self.clip_eps,
            vf_coef=self.vf_coef, gamma=self.gamma, gae_lambda=self.gae_lambda,
            max_grad_norm=self.max_grad_norm,
        )


@struct.dataclass
class PPOHParams:
    """Float hyperparameters that may be traced (vmapped for sweeps).

    Every field is a float32 scalar (or, for a sweep, float32[S] under vmap).
    """

    lr: Any
    ent_coef: Any
    clip_eps: Any
    vf_coef: Any
    gamma: Any
    gae_lambda: Any
    max_grad_norm: Any

    @classmethod
    def stack(cls, hps: list["PPOHParams"]) -> "PPOHParams":
        """Stack a list of hparams along a new leading axis, for ``jax.vmap``."""
        return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *hps)


@struct.dataclass
class TrainOutput:
    """Result of one PPO run (a leading batch axis under ``vmap``).

    Attributes:
        params: final network parameters (the pytree of ``network.init``).
        metrics: dict of float32/int32 arrays of shape ``[num_updates]``:
            ``mean_return`` (mean undiscounted return of episodes that finished
            during the update; 0 where none finished), ``episodes`` (count of
            those episodes), ``mean_length``, ``total_loss``, ``policy_loss``,
            ``value_loss``, ``entropy``, ``approx_kl``, ``clip_frac``,
            ``grad_norm`` (means over epochs and minibatches), ``lr``,
            ``env_steps`` (steps of this learner so far), ``base_steps``
            (int32: base-env steps of this update's rollout: an env that
            reports ``info["env_steps"]`` per step, a semi-MDP such as
            :class:`~hypejax.option_env.OptionEnv` holding options, counts
            those; else one per step), ``finite`` (bool: every loss and
            gradient of the update was finite); with ``stop_return`` also
            ``stopped`` (bool: the update was skipped, the return already
            reached; it then reports zeros and ``env_steps`` counts only the
            updates that ran).
        total_env_steps: int32 scalar, environment steps taken.
        finite: bool scalar, every update was finite.
        first_nonfinite_update: int32 scalar, index of the first non-finite
            update or -1.
        invalid_hparams: int32 scalar, :func:`hparams_out_of_range` of the
            hparams trained with (0: all in range). Hparams given concretely
            are checked before training (``ValueError``); traced ones (a
            sweep under ``jit``/``vmap``) here, and :func:`check_finite`
            raises on them.
    """

    params: Any
    metrics: dict[str, jax.Array]
    total_env_steps: jax.Array
    finite: jax.Array
    first_nonfinite_update: jax.Array
    invalid_hparams: Any = 0


class NonFiniteLossError(FloatingPointError):
    """A learner's loss or gradients became NaN/inf."""


@struct.dataclass
class _Batch:
    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    final_values: jax.Array,
    last_value: jax.Array,
    gamma: Any,
    gae_lambda: Any,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation with termination != truncation.

    Args (leading time axis T, any trailing batch shape B):
        rewards: float32[T, *B], reward of step t.
        values: float32[T, *B], V(obs_t) (obs before the action of step t).
        terminated: bool[T, *B], step t ended the MDP (no bootstrap).
        truncated: bool[T, *B], step t hit a time limit (bootstrap from
            ``final_values``). Where both are set, termination wins.
        final_values: float32[T, *B], V(final_observation_t); read only where
            ``truncated`` (auto-reset replaced the observation).
        last_value: float32[*B], V(obs_T) after the rollout.
        gamma, gae_lambda: scalars (may be traced).

    Returns:
        ``(advantages, targets)``, float32[T, *B]; targets = advantages + values.
    """
    terminated = terminated.astype(bool)
    truncated = jnp.logical_and(truncated.astype(bool), ~terminated)
    done = jnp.logical_or(terminated, truncated)
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    # The value after step t: 0 at a true end, V(final obs) at a time limit,
    # else the value of the next observation in the rollout.
    boot = jnp.where(terminated, 0.0, jnp.where(truncated, final_values, next_values))
    deltas = rewards + gamma * boot - values

    def body(gae, x):
        delta, d = x
        # The trace is cut at any episode boundary (both kinds).
        gae = delta + gamma * gae_lambda * (1.0 - d) * gae
        return gae, gae

    _, adv = jax.lax.scan(
        body, jnp.zeros_like(last_value), (deltas, done.astype(deltas.dtype)),
        reverse=True, unroll=min(16, rewards.shape[0]),
    )
    return adv, adv + values


def _as_hparams(config: PPOConfig, hparams: Any) -> PPOHParams:
    if hparams is None:
        hp = config.hparams()
    elif isinstance(hparams, PPOHParams):
        hp = hparams
    elif isinstance(hparams, dict):
        unknown = set(hparams) - {f.name for f in dataclasses.fields(PPOHParams)}
        if unknown:
            raise ValueError(f"unknown PPO hparams {sorted(unknown)}")
        hp = config.hparams().replace(**hparams)
    else:
        raise TypeError(
            f"hparams must be None, a PPOHParams or a dict, got {type(hparams).__name__}"
        )
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hp)


# The ranges PPOConfig checks, for hparams given (maybe traced) to train();
# lr = 0 is allowed here, the control run of a sweep. (field, lowest, lowest
# allowed, highest or None)
HPARAM_RANGES: tuple[tuple[str, float, bool, float | None], ...] = (
    ("lr", 0.0, True, None), ("ent_coef", 0.0, True, None), ("clip_eps", 0.0, False, None),
    ("vf_coef", 0.0, True, None), ("gamma", 0.0, True, 1.0), ("gae_lambda", 0.0, True, 1.0),
    ("max_grad_norm", 0.0, False, None),
)


def hparams_out_of_range(hp: PPOHParams) -> jax.Array:
    """int32 bit mask (bit i: ``HPARAM_RANGES[i]``'s field is non-finite or
    out of range; 0: all fine). Works on traced hparams."""
    mask = jnp.int32(0)
    for i, (name, lo, closed, hi) in enumerate(HPARAM_RANGES):
        v = jnp.asarray(getattr(hp, name), jnp.float32)
        ok = jnp.isfinite(v) & ((v >= lo) if closed else (v > lo))
        if hi is not None:
            ok = ok & (v <= hi)
        mask = mask | jnp.where(ok, 0, 1 << i).astype(jnp.int32)
    return mask


def describe_hparam_mask(mask: int) -> str:
    """The fields a :func:`hparams_out_of_range` mask names, with their ranges."""
    out = []
    for i, (name, lo, closed, hi) in enumerate(HPARAM_RANGES):
        if int(mask) >> i & 1:
            rng = f"{'>=' if closed else '>'} {lo:g}" + (f" and <= {hi:g}" if hi is not None else "")
            out.append(f"{name} (must be finite and {rng})")
    return ", ".join(out)


@struct.dataclass
class RolloutOutput:
    """One rollout of ``num_steps`` x ``num_envs`` with its GAE targets.

    Arrays are ``[num_steps, num_envs, ...]``: ``obs`` (float, obs before the
    action), ``action`` int32, ``log_prob``, ``value`` V(obs), ``reward``,
    ``terminated``/``truncated`` bool (``terminated`` also where the env's
    ``info["cut"]`` is set), ``final_value`` V(final_observation)
    (0 when ``bootstrap_truncation`` is off), ``advantages``, ``targets``.
    ``last_value`` is float32[num_envs]; ``runner`` the state to continue from;
    ``episode_stats`` (sums of finished episodes' returns and lengths, their
    count); ``base_steps`` int32[] base-env steps of the rollout (see
    ``TrainOutput.metrics``).
    """

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_value: jax.Array
    advantages: jax.Array
    targets: jax.Array
    last_value: jax.Array
    runner: Any
    episode_stats: Any
    base_steps: Any = 0


def _check_inputs(config: Any, env: Any, network: Any) -> None:
    if not isinstance(config, PPOConfig):
        raise TypeError(f"config must be a PPOConfig, got {type(config).__name__}")
    if not hasattr(network, "apply") or not hasattr(network, "init"):
        raise TypeError("network must be a flax module with init/apply")
    for name in ("reset", "step"):
        if not callable(getattr(env, name, None)):
            raise TypeError(f"env must have a callable {name}(...); got {type(env).__name__}")


def make_rollout(
    config: PPOConfig, env: Any, env_params: Any, network: Any
) -> tuple[Callable[..., Any], Callable[..., RolloutOutput]]:
    """The rollout + GAE half of PPO, exposed for tests and custom loops.

    Returns ``(init_runner, rollout)``:
    ``init_runner(key) -> runner`` resets ``num_envs`` environments;
    ``rollout(key, params, runner, hparams=None) -> RolloutOutput``.
    """
    _check_inputs(config, env, network)
    cfg = config
    apply_batch = jax.vmap(network.apply, in_axes=(None, 0))
    env_reset = jax.vmap(env.reset, in_axes=(0, None))
    env_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def values(params, obs):
        lead = obs.shape[:-1]
        _, v = apply_batch(params, obs.reshape((-1,) + obs.shape[-1:]))
        return v.reshape(lead)

    def init_runner(key):
        obs, env_state = env_reset(jax.random.split(key, cfg.num_envs), env_params)
        if obs.ndim != 2:
            raise ValueError(
                f"PPO needs flat vector observations; env gives shape {obs.shape[1:]}"
            )
        zeros = jnp.zeros((cfg.num_envs,), jnp.float32)
        return (env_state, obs, zeros, jnp.zeros((cfg.num_envs,), jnp.int32))

    def step_fn(carry, key):
        params, (env_state, obs, ep_ret, ep_len) = carry
        k_act, k_env = jax.random.split(key)
        logits, value = apply_batch(params, obs)
        action = jax.random.categorical(k_act, logits).astype(jnp.int32)
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], axis=-1)[:, 0]
        obs2, env_state2, reward, term, trunc, info = env_step(
            jax.random.split(k_env, cfg.num_envs), env_state, action, env_params
        )
        reward = reward.astype(jnp.float32)
        term = term.astype(bool)
        trunc = trunc.astype(bool)
        done = term | trunc
        # A cut (info["cut"], e.g. OptionEnvConfig.cut_on_jump) ends the
        # return for learning, as a termination does, but the episode goes
        # on: it is in no episode statistic and resets nothing.
        if isinstance(info, dict) and "cut" in info:
            term = term | info["cut"].astype(bool)
        ep_ret = ep_ret + reward
        ep_len = ep_len + 1
        # Running episode accumulators: only sums leave the step, not the
        # per-transition values, to keep metrics bounded.
        stats = (
            jnp.where(done, ep_ret, 0.0).sum(),
            jnp.where(done, ep_len, 0).sum(),
            done.sum(),
        )
        ep_ret = jnp.where(done, 0.0, ep_ret)
        ep_len = jnp.where(done, 0, ep_len)
        if cfg.bootstrap_truncation:
            # Truncations are rare (once per horizon per env): only pay for the
            # extra value pass on steps where some env was truncated. Under an
            # outer vmap (many learners) the cond becomes a select.
            final_obs = info["final_observation"]
            final_value = jax.lax.cond(
                trunc.any(),
                lambda: apply_batch(params, final_obs)[1].astype(value.dtype),
                lambda: jnp.zeros_like(value),
            )
        else:
            final_value = jnp.zeros_like(value)
        # A semi-MDP env reports the base steps its step ran (OptionEnv's
        # held options); every other env step is one.
        base = (info["env_steps"].astype(jnp.int32).sum() if isinstance(info, dict) and "env_steps" in info
                else jnp.int32(cfg.num_envs))
        out = (obs, action, logp, value, reward, term, trunc, final_value, stats, base)
        return (params, (env_state2, obs2, ep_ret, ep_len)), out

    def rollout(key, params, runner, hparams=None) -> RolloutOutput:
        hp = _as_hparams(cfg, hparams)
        (_, runner), out = jax.lax.scan(
            step_fn, (params, runner), jax.random.split(key, cfg.num_steps)
        )
        obs, action, logp, value, reward, term, trunc, final_value, stats, base = out
        last_value = values(params, runner[1])
        adv, targets = compute_gae(
            reward, value, term, trunc, final_value, last_value, hp.gamma, hp.gae_lambda
        )
        return RolloutOutput(
            obs=obs, action=action, log_prob=logp, value=value, reward=reward,
            terminated=term, truncated=trunc, final_value=final_value,
            advantages=adv, targets=targets, last_value=last_value, runner=runner,
            episode_stats=tuple(s.sum() for s in stats),
            base_steps=base.sum(),
        )

    return init_runner, rollout


def make_train(
    config: PPOConfig,
    env: Any,
    env_params: Any,
    network: Any,
    race_axis: str | None = None,
) -> Callable[..., TrainOutput]:
    """Build the PPO training function.

    Args:
        config: static configuration.
        env: environment with the hypejax/gymnax-1.0 API (see module doc).
        env_params: its params (closed over).
        network: flax module, ``apply(params, obs[obs_dim]) -> (logits[A], value[])``.
        race_axis: with ``config.stop_return``, the name of a ``jax.vmap``
            axis over independent runs that race: every run stops after the
            first update at which any of them passes its stop test, and
            ``metrics["won"]`` marks, per run, the update at which it
            passed. Runs that lose the race are cut where the winner stops,
            so N runs cost N times the winner's steps. ``train`` must then be
            called under ``jax.vmap(..., axis_name=race_axis)``. None: each
            run stops on its own.

    Returns:
        ``train(key, hparams=None, init_params=None) -> TrainOutput``, pure and
        jittable. ``hparams`` is a :class:`PPOHParams` or dict of (traced)
        floats overriding the config's; ``init_params`` optionally starts from
        given network parameters instead of ``network.init``.
    """
    if race_axis is not None and config.stop_return is None:
        raise ValueError("make_train: runs race to PPOConfig.stop_return; race_axis needs stop_return set")
    init_runner, rollout = make_rollout(config, env, env_params, network)
    cfg = config
    apply_batch = jax.vmap(network.apply, in_axes=(None, 0))

    def train(key: jax.Array, hparams: Any = None, init_params: Any = None) -> TrainOutput:
        hp = _as_hparams(cfg, hparams)
        bad_hp = hparams_out_of_range(hp)
        if not isinstance(bad_hp, jax.core.Tracer) and int(bad_hp):
            raise ValueError(f"PPO hparams out of range: {describe_hparam_mask(int(bad_hp))}; got "
                             + ", ".join(f"{n}={float(getattr(hp, n)):g}" for n, *_ in HPARAM_RANGES))
        key, k_init, k_reset = jax.random.split(key, 3)
        runner = init_runner(k_reset)
        obs0 = runner[1][0]
        params = network.init(k_init, obs0) if init_params is None else init_params
        logits0, v0 = network.apply(params, obs0)
        if jnp.ndim(logits0) != 1 or jnp.ndim(v0) != 0:
            raise ValueError(
                "network.apply(params, obs) must return (logits[num_actions], value[]) "
                f"for one observation; got shapes {jnp.shape(logits0)} and {jnp.shape(v0)}"
            )

        steps_per_update = cfg.num_minibatches * cfg.update_epochs

        def schedule(count):
            if not cfg.anneal_lr:
                return hp.lr
            return hp.lr * (1.0 - (count // steps_per_update) / cfg.num_updates)

        tx = optax.chain(
            optax.clip_by_global_norm(hp.max_grad_norm),
            optax.adam(learning_rate=schedule, eps=cfg.adam_eps),
        )
        opt_state = tx.init(params)

        def loss_fn(params, mb):
            tr, adv, targets = mb
            logits, value = apply_batch(params, tr.obs)
            logp_all = jax.nn.log_softmax(logits)
            logp = jnp.take_along_axis(logp_all, tr.action[:, None], axis=-1)[:, 0]
            if cfg.clip_value:
                v_clip = tr.value + jnp.clip(value - tr.value, -hp.clip_eps, hp.clip_eps)
                v_loss = 0.5 * jnp.maximum((value - targets) ** 2, (v_clip - targets) ** 2).mean()
            else:
                v_loss = 0.5 * ((value - targets) ** 2).mean()
            log_ratio = logp - tr.log_prob
            ratio = jnp.exp(log_ratio)
            if cfg.normalize_advantages:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            # Clipped surrogate objective (Schulman et al. 2017, Eq. 7).
            pg = -jnp.minimum(
                ratio * adv, jnp.clip(ratio, 1.0 - hp.clip_eps, 1.0 + hp.clip_eps) * adv
            ).mean()
            entropy = -(jnp.exp(logp_all) * logp_all).sum(-1).mean()
            total = pg + hp.vf_coef * v_loss - hp.ent_coef * entropy
            approx_kl = ((ratio - 1.0) - log_ratio).mean()
            clip_frac = (jnp.abs(ratio - 1.0) > hp.clip_eps).mean()
            return total, (pg, v_loss, entropy, approx_kl, clip_frac)

        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def minibatch_step(carry, mb):
            params, opt_state = carry
            (total, aux), grads = grad_fn(params, mb)
            gnorm = optax.global_norm(grads)
            updates, opt_state = tx.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            finite = jnp.isfinite(total) & jnp.isfinite(gnorm)
            return (params, opt_state), (total, *aux, gnorm, finite)

        def epoch_step(carry, key):
            params, opt_state, batch = carry
            perm = jax.random.permutation(key, cfg.batch_size)
            mbs = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.minibatch_size) + x.shape[1:]),
                batch,
            )
            (params, opt_state), out = jax.lax.scan(minibatch_step, (params, opt_state), mbs)
            return (params, opt_state, batch), out

        def update_step(carry, xs):
            params, opt_state, runner = carry
            key, i = xs
            k_roll, k_epochs = jax.random.split(key)
            ro = rollout(k_roll, params, runner, hp)
            flat = lambda x: x.reshape((cfg.batch_size,) + x.shape[2:])  # noqa: E731
            batch = (
                _Batch(flat(ro.obs), flat(ro.action), flat(ro.log_prob), flat(ro.value)),
                flat(ro.advantages), flat(ro.targets),
            )
            lr_now = schedule(i * steps_per_update)
            (params, opt_state, _), out = jax.lax.scan(
                epoch_step, (params, opt_state, batch),
                jax.random.split(k_epochs, cfg.update_epochs),
            )
            total, pg, vl, ent, kl, cf, gn, fin = out
            ret_sum, len_sum, n_ep = ro.episode_stats
            n_safe = jnp.maximum(n_ep, 1)
            metrics = {
                "mean_return": ret_sum / n_safe,
                "episodes": n_ep.astype(jnp.int32),
                "mean_length": len_sum.astype(jnp.float32) / n_safe,
                "total_loss": total.mean(),
                "policy_loss": pg.mean(),
                "value_loss": vl.mean(),
                "entropy": ent.mean(),
                "approx_kl": kl.mean(),
                "clip_frac": cf.mean(),
                "grad_norm": gn.mean(),
                "lr": jnp.asarray(lr_now, jnp.float32),
                "env_steps": ((i + 1) * cfg.batch_size).astype(jnp.int32),
                "base_steps": ro.base_steps,
                "finite": fin.all(),
            }
            progress.tick("ppo update", i, cfg.num_updates, mean_return=metrics["mean_return"],
                          entropy=metrics["entropy"])
            return (params, opt_state, ro.runner), metrics

        xs = (jax.random.split(key, cfg.num_updates), jnp.arange(cfg.num_updates))
        carry = (params, opt_state, runner)
        if cfg.stop_return is None:
            (params, _, _), metrics = jax.lax.scan(update_step, carry, xs)
            total_steps = jnp.asarray(cfg.num_updates * cfg.batch_size, jnp.int32)
        else:
            (params, _, _), metrics = _scan_until_return(update_step, carry, xs, cfg, race_axis)
            total_steps = metrics["env_steps"][-1]
        fin = metrics["finite"]
        first_bad = jnp.where(fin.all(), -1, jnp.argmin(fin)).astype(jnp.int32)
        return TrainOutput(
            params=params,
            metrics=metrics,
            total_env_steps=total_steps,
            finite=fin.all(),
            first_nonfinite_update=first_bad,
            invalid_hparams=bad_hp,
        )

    return train


def _scan_until_return(update_step: Callable, carry: Any, xs: Any, cfg: PPOConfig,
                       race_axis: str | None = None) -> tuple[Any, dict]:
    """``lax.scan(update_step, carry, xs)`` that skips every update after the
    one at which ``cfg.stop_return`` is reached (see :class:`PPOConfig`), by
    this run or, with ``race_axis``, by any run on that vmap axis.

    A skipped update leaves the carry unchanged and reports zeros
    (``base_steps`` 0, ``finite`` True); ``metrics["stopped"]`` marks it,
    ``metrics["won"]`` the update at which this run passed the stop test, and
    ``env_steps`` counts only the updates that ran."""
    k = cfg.stop_episodes
    out_shape = jax.eval_shape(update_step, carry, jax.tree.map(lambda x: x[0], xs))[1]
    skipped = {n: jnp.zeros(a.shape, a.dtype) for n, a in out_shape.items()}
    skipped["finite"] = jnp.ones((), bool)

    def step(c, x):
        inner, win_r, win_n, fresh_r, fresh_n, passed, stopped = c
        inner, m = jax.lax.cond(stopped, lambda: (inner, skipped), lambda: update_step(inner, x))
        r, e = m["mean_return"] * m["episodes"], m["episodes"]
        # Newest update first. Once stopped the windows are never read again.
        win_r = jnp.roll(win_r, 1).at[0].set(r)
        win_n = jnp.roll(win_n, 1).at[0].set(e)
        use = (jnp.cumsum(win_n) - win_n) < k
        n, total = (win_n * use).sum(), (win_r * use).sum()
        # passed > 0: windows reached so far; this update's episodes belong
        # to the fresh window that has to confirm them.
        fresh_r, fresh_n = jnp.where(passed > 0, fresh_r + r, 0.0), jnp.where(passed > 0, fresh_n + e, 0)
        confirming = (passed > 0) & (fresh_n >= k)
        first = (passed == 0) & (n >= k) & (total >= cfg.stop_return * n)
        again = confirming & (fresh_r >= cfg.stop_return * fresh_n)
        passed = jnp.where(first | again, passed + 1, jnp.where(confirming, 0, passed))
        fresh_r, fresh_n = jnp.where(confirming, 0.0, fresh_r), jnp.where(confirming, 0, fresh_n)
        won = ~stopped & (passed >= cfg.stop_windows)
        m = dict(m, stopped=stopped, won=won)
        done = won if race_axis is None else jax.lax.pmax(won.astype(jnp.int32), race_axis) > 0
        return (inner, win_r, win_n, fresh_r, fresh_n, passed, stopped | done), m

    init = (carry, jnp.zeros(k, jnp.float32), jnp.zeros(k, jnp.int32), jnp.zeros((), jnp.float32),
            jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    (carry, *_), metrics = jax.lax.scan(step, init, xs)
    ran = (~metrics["stopped"]).astype(jnp.int32)
    metrics["env_steps"] = (jnp.cumsum(ran) * cfg.batch_size).astype(jnp.int32)
    return carry, metrics


def check_finite(output: Any, name: str) -> None:
    """Host-side check of a (possibly vmapped) learner output.

    ``output`` is a :class:`TrainOutput` (or anything with ``finite`` and
    ``first_nonfinite_update`` fields, e.g. an ES output). Raises
    :class:`NonFiniteLossError` naming ``name`` (the option or learner) and the
    failing run indices / first bad update; returns None when all is finite.
    """
    if not hasattr(output, "finite"):
        raise TypeError(f"check_finite expects a learner output, got {type(output).__name__}")
    invalid = np.asarray(getattr(output, "invalid_hparams", 0))
    if invalid.any():
        runs = np.argwhere(invalid) if invalid.ndim else np.zeros((1, 0), int)
        details = "; ".join(f"run {tuple(int(j) for j in idx)}: {describe_hparam_mask(int(invalid[tuple(idx)]))}"
                            for idx in runs[:8])
        raise ValueError(f"{name}: trained with hparams out of range ({details})")
    finite = np.asarray(output.finite)
    if finite.all():
        return
    first = np.asarray(getattr(output, "first_nonfinite_update", np.full(finite.shape, -1)))
    if finite.ndim == 0:
        raise NonFiniteLossError(
            f"{name}: loss became non-finite (NaN/inf) at update {int(first)}"
        )
    bad = np.argwhere(~finite)
    details = ", ".join(
        f"run {tuple(int(j) for j in idx)} at update {int(first[tuple(idx)])}"
        for idx in bad[:8]
    )
    more = f" and {len(bad) - 8} more" if len(bad) > 8 else ""
    raise NonFiniteLossError(
        f"{name}: loss became non-finite (NaN/inf) in {len(bad)} of {finite.size} runs: "
        f"{details}{more}"
    )
