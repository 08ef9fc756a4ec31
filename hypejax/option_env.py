"""The option-learning MDP (paper Sec. III.C): an option set as an env.

:class:`OptionEnv` turns "learn option set K at level n of a hierarchy" into an
MDP of the env API (:mod:`envs.core`) that the generic PPO and CMA-ES learners
train: its actions are the options one level down, its reward the intrinsic
R = E * C * B_k of Eq. (6) for the active hypothesis k (or the extrinsic
reward's changes for the reward object), its observation Eq. (7)'s features.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Box, Environment
from hypejax import rewards
from hypejax.hierarchy import Hierarchy, HState, act, init_hstate
from hypejax.networks import BELOW_FEATURE_NAMES, NUM_FEATURES, object_features, option_observation
from hypejax.perception import Perception, locate
from hypejax.proposal import Hypotheses

__all__ = ["OptionEnvConfig", "OptionEnvParams", "OptionEnvState", "OptionEnv"]


@dataclasses.dataclass(frozen=True)
class OptionEnvConfig:
    """Static configuration of :class:`OptionEnv`.

    Attributes:
      switch_every: the active option k is redrawn uniformly every this many
        steps (Sec. III.C: run pi_k for a fixed duration, switch at random).
      eps_prox: proximity threshold of E in pixels (Eq. 2).
      cp_tol: tolerance of the online changepoint rule C (pixels/step, see
        ``rewards.motion_change``).
      use_eligibility, use_changepoint: keep the E / C factors of Eq. (6);
        with both False the reward is the termination indicator B_k alone.
      abstract_eligibility: for the primitive-action source, ``"always"``
        (E = 1) or ``"action_change"`` (E = the action differs from the
        previous one: the changepoints of the abstract source, Sec. III.A).
      greedy_below: lower levels act greedily instead of sampling.
      pos_scale, vel_scale, rel_scale: feature scales (``object_features``).
      reward_source: ``"target"`` (Eq. 6 on the target's displacement, the
        hypotheses are 2-D displacements) or ``"extrinsic"`` (the abstract
        reward object, Sec. IV.A: the hypotheses are 1-D changes of the
        extrinsic reward, from ``proposal.propose_reward``; R = E * B_k with
        E the source-target proximity of Eq. 2 and B_k "the reward changed by
        p_k", which is its changepoint C too). The target is then the object
        the source must be brought to (the pusher's target).
      end_on_life_loss: also end the episode (``terminated``) when the base
        env reports ``info["life_lost"]`` (Breakout: the ball got past the
        paddle). A signal of the environment, like its reward and ``done``
        (Atari agents' "episodic life"), not an object label: it makes an
        episode of the ball option last as long as the option keeps the ball
        in play, so a CMA-ES fitness rewards not missing, and the frames it
        uses are those of the play actually experienced.
      cut_on_jump: where the level's source or target, as located, moves
        more than this many pixels on either axis in one base step, the
        step's ``info["cut"]`` is True (None: never; no ``info["cut"]``). No
        push moves an object that far; a re-placed or re-spawned object
        does (the pusher's block pushed off the screen is put back at
        random). PPO takes a cut as the end of the return (no value after
        it) while the episode goes on: sending the object off the screen to
        be handed an easier start then earns nothing, and success is still
        counted over whole episodes. A held action ends at a cut.
      hold: base-env steps one action of the level being learned is held:
        a step of this MDP runs ``hold`` base steps (fewer when the episode
        ends), its reward their sum, as frame-skip does for Atari agents.
        Options that run holding their choices (``OptionSet.duration``)
        are learned holding them as long: ``EvaluationConfig.duration``
        sets both. ``switch_every`` counts steps of this MDP. 1 (the
        original): re-choose every step.
      interrupt: with ``hold > 1``, a held option of the level below ends
        its hold after the base step in which its own termination set
        (Eq. 5, the hypotheses of the hierarchy's top level) was reached: a
        step of this MDP then runs one option to its end or ``hold`` steps,
        whichever comes first (a semi-MDP step, as ``OptionSet.interrupt``
        runs it). Needs a hierarchy of depth >= 1 (primitive actions have no
        termination set).
      observe_below: the level being learned also sees the position of the
        hierarchy's top-level source (``object_features``' ``below`` rows),
        the object its actions act through; e.g. a reward level over block
        options sees the gripper. Needs a top level whose source is located.
    """

    switch_every: int = 50
    eps_prox: float = 8.0
    cp_tol: float = 0.5
    use_eligibility: bool = True
    use_changepoint: bool = True
    abstract_eligibility: str = "always"
    greedy_below: bool = False
    pos_scale: float = 84.0
    vel_scale: float = 4.0
    rel_scale: float | None = None
    reward_source: str = "target"
    end_on_life_loss: bool = False
    cut_on_jump: float | None = None
    hold: int = 1
    interrupt: bool = False
    observe_below: bool = False

    def __post_init__(self):
        if isinstance(self.hold, bool) or not isinstance(self.hold, int) or self.hold < 1:
            raise ValueError(f"hold must be an int >= 1, got {self.hold!r}")
        if self.cut_on_jump is not None and not self.cut_on_jump > 0:
            raise ValueError(f"cut_on_jump must be a positive distance in pixels or None, got {self.cut_on_jump!r}")
        if self.switch_every < 1:
            raise ValueError(f"switch_every must be >= 1, got {self.switch_every}")
        if self.reward_source not in ("target", "extrinsic"):
            raise ValueError(f"reward_source must be 'target' or 'extrinsic', got {self.reward_source!r}")
        if self.abstract_eligibility not in ("always", "action_change"):
            raise ValueError(
                "abstract_eligibility must be 'always' or 'action_change', "
                f"got {self.abstract_eligibility!r}"
            )


@struct.dataclass
class OptionEnvParams:
    """Pytree parameters of :class:`OptionEnv`: the base env's params, the
    fixed hierarchy below the level being learned, and that level's objects
    and hypotheses."""

    base: Any
    hierarchy: Hierarchy
    source: Perception
    target: Perception
    hypotheses: Hypotheses


@struct.dataclass
class OptionEnvState:
    """base_state/base_obs: the base env's; hstate: of the hierarchy below;
    k: active option int32[]; k_steps: steps since k was drawn; prev_src,
    prev_tar: float32[2] positions one step earlier; last_action: int32[]
    previous primitive action; time: int32[] steps in this episode."""

    base_state: Any
    base_obs: jax.Array
    hstate: HState
    k: jax.Array
    k_steps: jax.Array
    prev_src: jax.Array
    prev_tar: jax.Array
    last_action: jax.Array
    time: jax.Array


class OptionEnv(Environment):
    """The MDP "learn the K options of a new level on top of ``hierarchy``".

    * action: int32[], an option of the hierarchy's top level (a primitive
      action when the hierarchy is empty);
    * observation: float32[K + 2L] = ``[one_hot(k), psi(src, tar)]``
      (``object_features``), the input of an ``OptionSetPolicy``;
    * reward: intrinsic reward of the active option k (Eq. 6), computed on the
      transition before any auto-reset;
    * terminated / truncated: those of the base env, passed through (a switch
      of k does not end an episode); ``info`` holds ``extrinsic_reward``,
      ``option`` (the k that was rewarded), ``hits`` (bool[K], B_k for all k),
      ``env_steps`` (base steps taken: ``hold``, or fewer when the episode
      ended or, with ``interrupt``, the held option did), ``hit_count``
      (float[K], base steps with B_k = 1), ``option_ended`` (bool: the held
      option of the level below reached its termination set; False without
      ``interrupt``), ``primitive_action`` and ``base_info``.

    Every step of this MDP is ``config.hold`` base-env steps (1, as the
    original: the level being learned re-chooses every step); levels below
    keep their own ``duration``. With ``hold > 1`` the reward,
    ``extrinsic_reward`` and ``hit_count`` are sums over the held steps and
    ``hits`` is "B_k on any of them". The env object holds static
    configuration; everything with arrays lives in :class:`OptionEnvParams`
    (``default_params`` returns the params given at construction). Equality
    is identity, so two OptionEnvs never share compiled code through their
    defaults.
    """

    params_cls = OptionEnvParams
    state_cls = OptionEnvState
    env_name = "OptionEnv"

    def __init__(
        self,
        base_env: Environment,
        params: OptionEnvParams,
        config: OptionEnvConfig = OptionEnvConfig(),
    ):
        super().__init__(obs_kind="state")
        if not isinstance(base_env, Environment):
            raise TypeError(f"base_env must be an envs.core.Environment, got {type(base_env).__name__}")
        if not isinstance(params, OptionEnvParams):
            raise TypeError(f"params must be OptionEnvParams, got {type(params).__name__}")
        if params.hypotheses.num < 1:
            raise ValueError(f"no hypotheses to learn: {params.hypotheses.reason}")
        if params.target.abstract:
            raise ValueError("the target object must be located, not 'action'")
        below = params.hierarchy.levels[-1].source if params.hierarchy.depth else None
        if config.observe_below and (below is None or below.abstract):
            raise ValueError("observe_below needs a level below whose source is a located object; "
                             + ("the hierarchy is empty" if not params.hierarchy.depth else
                                "its top level's source is the abstract action object"))
        if config.interrupt and not params.hierarchy.depth:
            raise ValueError("interrupt needs options below (a hierarchy of depth >= 1): primitive actions "
                             "have no termination set")
        self.base_env = base_env
        self.config = config
        self._default = params
        self.num_options = params.hypotheses.num
        self._num_actions = params.hierarchy.num_top
        if params.hierarchy.num_primitives != base_env.num_actions:
            raise ValueError(
                f"hierarchy is over {params.hierarchy.num_primitives} primitives but "
                f"{base_env.name} has {base_env.num_actions} actions"
            )

    __hash__ = object.__hash__

    def __eq__(self, other: object) -> bool:
        return self is other

    def __repr__(self) -> str:
        return f"OptionEnv({self.base_env!r}, K={self.num_options}, actions={self._num_actions})"

    @property
    def name(self) -> str:
        return f"OptionEnv[{self.base_env.name}]"

    @property
    def default_params(self) -> OptionEnvParams:
        return self._default

    @property
    def num_actions(self) -> int:
        return self._num_actions

    @property
    def obs_size(self) -> int:
        rows = NUM_FEATURES + (len(BELOW_FEATURE_NAMES) if self.config.observe_below else 0)
        return self.num_options + 2 * rows

    def state_space(self, params: Any) -> Box:
        return Box(-jnp.inf, jnp.inf, (self.obs_size,), jnp.float32)

    def _check_params(self, params: Any) -> OptionEnvParams:
        params = super()._check_params(params)
        if params.hypotheses.means.shape[0] != self.num_options:
            raise ValueError(
                f"{self.name} was built for {self.num_options} options, params have "
                f"{params.hypotheses.means.shape[0]} hypotheses"
            )
        if params.hierarchy.num_top != self._num_actions:
            raise ValueError(
                f"{self.name} was built for {self._num_actions} actions, the params' "
                f"hierarchy has {params.hierarchy.num_top}"
            )
        return params

    # ------------------------------------------------------------ dynamics
    def _draw_k(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), 0, self.num_options, dtype=jnp.int32)

    def reset_env(self, key: jax.Array, params: OptionEnvParams) -> OptionEnvState:
        key_base, key_k = jax.random.split(key)
        base_obs, base_state = self.base_env.reset(key_base, params.base)
        last = jnp.int32(0)
        src = locate(params.source, base_obs, last)
        tar = locate(params.target, base_obs, last)
        return OptionEnvState(
            base_state=base_state,
            base_obs=base_obs,
            hstate=init_hstate(params.hierarchy, base_obs, last),
            k=self._draw_k(key_k),
            k_steps=jnp.int32(0),
            prev_src=src,
            prev_tar=tar,
            last_action=last,
            time=jnp.int32(0),
        )

    def _step_once(self, key_act, key_step, state: OptionEnvState, action, params: OptionEnvParams):
        """One base-env step of a held ``action``; k is not redrawn."""
        cfg = self.config
        src_t = locate(params.source, state.base_obs, state.last_action)
        tar_t = locate(params.target, state.base_obs, state.last_action)
        if cfg.interrupt:
            below = params.hierarchy.levels[-1]
            below_t = locate(below.target, state.base_obs, state.last_action)
        if params.hierarchy.depth:
            prim, hstate = act(
                key_act, params.hierarchy, state.hstate, state.base_obs, action, cfg.greedy_below
            )
        else:
            prim, hstate = action, state.hstate.replace(last_action=action)
        # step_env, not step: the reward needs the true next state, and the
        # auto-reset is done once, by Environment.step, for this wrapper.
        base_state, r_ext, term, trunc, base_info = self.base_env.step_env(
            key_step, state.base_state, prim, params.base
        )
        base_obs = self.base_env.observe(base_state, params.base)
        tar_tp1 = locate(params.target, base_obs, prim)
        # The held option of the level below reached its termination set.
        ended = (rewards.terminated(below_t, locate(below.target, base_obs, prim), below.hypotheses, action)
                 if cfg.interrupt else jnp.bool_(False))
        extra = {}
        if cfg.cut_on_jump is not None:
            jump = jnp.max(jnp.abs(tar_tp1 - tar_t))
            if not params.source.abstract:
                jump = jnp.maximum(jump, jnp.max(jnp.abs(locate(params.source, base_obs, prim) - src_t)))
            extra["cut"] = jump > cfg.cut_on_jump
        if cfg.end_on_life_loss:
            if "life_lost" not in base_info:
                raise ValueError(f"end_on_life_loss: {self.base_env.name} reports no info['life_lost']")
            term = term | base_info["life_lost"]

        if not cfg.use_eligibility:
            e = jnp.bool_(True)
        elif params.source.abstract:
            e = (
                jnp.bool_(True)
                if cfg.abstract_eligibility == "always"
                else prim != state.last_action
            )
        else:
            e = rewards.eligible(src_t, tar_t, cfg.eps_prox)
        if cfg.reward_source == "extrinsic":
            # The reward object's state is the reward of the transition (0
            # before it): B_k = it changed by p_k; a change is its C.
            r = jnp.asarray(r_ext, jnp.float32)
            hits = rewards.terminated(jnp.zeros((1,)), r[None], params.hypotheses) & (r != 0)
            reward = (e & hits[state.k]).astype(jnp.float32)
        else:
            c = (
                rewards.motion_change(state.prev_tar, tar_t, tar_tp1, cfg.cp_tol)
                if cfg.use_changepoint
                else jnp.bool_(True)
            )
            hits = rewards.terminated(tar_t, tar_tp1, params.hypotheses)
            # Eq. (6) with E already decided above (a boolean E passes through).
            reward = rewards.intrinsic_reward(
                e, tar_t, tar_tp1, c, params.hypotheses, state.k, cfg.eps_prox
            )

        new_state = OptionEnvState(
            base_state=base_state,
            base_obs=base_obs,
            hstate=hstate,
            k=state.k,
            k_steps=state.k_steps,
            prev_src=src_t,
            prev_tar=tar_t,
            last_action=jnp.asarray(prim, jnp.int32),
            time=state.time + 1,
        )
        info = {
            "extrinsic_reward": jnp.asarray(r_ext, jnp.float32),
            "option": state.k,
            "hits": hits,
            "hit_count": hits.astype(jnp.float32),
            "env_steps": jnp.int32(1),
            "primitive_action": jnp.asarray(prim, jnp.int32),
            "option_ended": ended,
            "base_info": base_info,
            **extra,
        }
        return new_state, jnp.asarray(reward, jnp.float32), term, trunc, info

    def step_env(self, key, state: OptionEnvState, action, params: OptionEnvParams):
        cfg = self.config
        key_act, key_step, key_k = jax.random.split(key, 3)
        out = self._step_once(key_act, key_step, state, action, params)
        if cfg.hold > 1:
            # The held action's remaining steps; those after the episode's
            # end change nothing (the env resets once, after this step).
            add = ("extrinsic_reward", "hit_count", "env_steps")

            def more(c, k):
                st, r, term, trunc, info = c
                done = term | trunc | info["option_ended"] | info.get("cut", False)
                s2, r2, t2, tr2, i2 = self._step_once(k[0], k[1], st, action, params)
                keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(done, b, a), new, old)
                info = {**keep(i2, info), **{n: info[n] + jnp.where(done, 0, i2[n]) for n in add},
                        "hits": info["hits"] | (~done & i2["hits"]),
                        "option_ended": info["option_ended"] | (~done & i2["option_ended"])}
                return (keep(s2, st), r + jnp.where(done, 0.0, r2), term | (~done & t2),
                        trunc | (~done & tr2), info), None

            rest = jax.random.split(jax.random.fold_in(key_k, 1), (cfg.hold - 1, 2))
            out, _ = jax.lax.scan(more, out, rest)
        new_state, reward, term, trunc, info = out
        switch = state.k_steps + 1 >= cfg.switch_every
        new_state = new_state.replace(
            k=jnp.where(switch, self._draw_k(key_k), state.k),
            k_steps=jnp.where(switch, 0, state.k_steps + 1).astype(jnp.int32),
        )
        return new_state, reward, term, trunc, info

    def state_obs(self, state: OptionEnvState, params: OptionEnvParams) -> jax.Array:
        src = locate(params.source, state.base_obs, state.last_action)
        tar = locate(params.target, state.base_obs, state.last_action)
        below = (locate(params.hierarchy.levels[-1].source, state.base_obs, state.last_action)
                 if self.config.observe_below else None)
        feats = object_features(
            src, tar, state.prev_src, state.prev_tar, self.config.pos_scale, self.config.vel_scale,
            self.config.rel_scale, below,
        )
        return option_observation(state.k, self.num_options, feats)

    def render(self, state: OptionEnvState, params: Any = None) -> jax.Array:
        params = self._check_params(params)
        return self.base_env.render(state.base_state, params.base)

    def true_positions(self, state: OptionEnvState) -> dict[str, jax.Array]:
        return self.base_env.true_positions(state.base_state)
