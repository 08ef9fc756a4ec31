"""The option hierarchy H (paper Sec. II.B) and the option-learning MDP (Sec. III.C).

A :class:`Hierarchy` is a pytree of levels. Level 0 is the primitive actions
(implicit, ``num_primitives`` of them); ``levels[0]`` is level 1, whose options
choose primitive actions; ``levels[n-1]`` (level n) chooses among the options
of level n-1. Each level is an :class:`OptionSet`: K options sharing a source
and a target object, their hypotheses (termination sets, Eq. 5) and the
stacked parameters of an :class:`hypejax.networks.OptionSetPolicy`.

Objects are located by a :class:`hypejax.perception.Perception` (a slice of
the state vector, a learned extractor, or the primitive-action object).

:func:`act` runs a top-level option for one env step down to a primitive
action; :mod:`hypejax.option_env` turns "learn option set K at level n" into an
MDP of the env API (:mod:`envs.core`) that the generic learners train.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from hypejax import checkpoint
from hypejax import rewards
from hypejax.networks import OptionSetPolicy, object_features, option_observation
from hypejax.perception import Perception, locate
from hypejax.proposal import Hypotheses


# ------------------------------------------------------------------ levels
@checkpoint.register
@struct.dataclass
class OptionSet:
    """One level of the hierarchy: K options moving ``target`` via ``source``.

    Attributes:
      source, target: :class:`Perception` of the two objects (Sec. III.B: the
        option sees only [phi_src, phi_tar]).
      hypotheses: the K hypothesised displacements and tolerances (Eq. 5).
      params: variables of ``policy`` (stacked over K).
      policy: static; a flax module mapping ``[one_hot(k), features]`` to
        ``(logits over num_actions, value)``, normally an ``OptionSetPolicy``.
      num_actions: static; the number of options (or primitives) one level down.
      duration: static; a chosen lower option is held this many steps (the
        original re-chose every step: 1).
      interrupt: static; also re-choose as soon as the held lower option's
        termination set (Eq. 5) was reached on the last transition.
      pos_scale, vel_scale, rel_scale: static feature scales (see
        ``object_features``; ``rel_scale`` None: ``pos_scale``).
      observe_below: static; the policy also sees the position of the
        level below's source (``object_features``' ``below`` rows): the
        object through which the options it chooses act. Needs a level below
        whose source is a located object.
      name: static label (e.g. "paddle").
    """

    source: Perception
    target: Perception
    hypotheses: Hypotheses
    params: Any
    policy: nn.Module = struct.field(pytree_node=False)
    num_actions: int = struct.field(pytree_node=False)
    duration: int = struct.field(pytree_node=False, default=1)
    interrupt: bool = struct.field(pytree_node=False, default=False)
    pos_scale: float = struct.field(pytree_node=False, default=84.0)
    vel_scale: float = struct.field(pytree_node=False, default=4.0)
    rel_scale: float | None = struct.field(pytree_node=False, default=None)
    name: str = struct.field(pytree_node=False, default="")
    observe_below: bool = struct.field(pytree_node=False, default=False)

    @property
    def num_options(self) -> int:
        return self.hypotheses.num

    def logits(self, k: jax.Array, src, tar, src_prev, tar_prev, below=None) -> jax.Array:
        """Logits float32[num_actions] of option k given object positions
        (``below``: the level below's source, used with ``observe_below``)."""
        if self.observe_below and below is None:
            raise ValueError(f"option set {self.name!r} observes the level below: pass its source's position")
        feats = object_features(src, tar, src_prev, tar_prev, self.pos_scale, self.vel_scale,
                                self.rel_scale, below if self.observe_below else None)
        logits, _ = self.policy.apply(self.params, option_observation(k, self.num_options, feats))
        return logits


def option_set(
    source: Perception,
    target: Perception,
    hypotheses: Hypotheses,
    policy: nn.Module,
    params: Any,
    num_actions: int,
    **static: Any,
) -> OptionSet:
    """Build and check an :class:`OptionSet` (see its attributes)."""
    if not isinstance(hypotheses, Hypotheses):
        raise TypeError(f"hypotheses must be a Hypotheses, got {type(hypotheses).__name__}")
    if hypotheses.num < 1:
        raise ValueError(
            f"an option set needs at least one hypothesis; got none ({hypotheses.reason})"
        )
    if target.abstract:
        raise ValueError("the target of an option set must be a located object, not 'action'")
    if getattr(policy, "num_options", hypotheses.num) != hypotheses.num:
        raise ValueError(
            f"policy has {policy.num_options} heads but there are {hypotheses.num} hypotheses"
        )
    if num_actions < 1:
        raise ValueError(f"num_actions must be >= 1, got {num_actions}")
    if static.get("duration", 1) < 1:
        raise ValueError(f"duration must be >= 1, got {static['duration']}")
    return OptionSet(
        source=source, target=target, hypotheses=hypotheses, params=params,
        policy=policy, num_actions=num_actions, **static,
    )


@checkpoint.register
@struct.dataclass
class Hierarchy:
    """Option hierarchy [Omega_1, ..., Omega_n] over ``num_primitives`` actions."""

    levels: tuple = ()
    num_primitives: int = struct.field(pytree_node=False, default=1)

    @property
    def depth(self) -> int:
        return len(self.levels)

    @property
    def num_top(self) -> int:
        """Options (or primitives, for an empty hierarchy) of the top level."""
        return self.levels[-1].num_options if self.levels else self.num_primitives

    def add(self, level: OptionSet) -> "Hierarchy":
        """A new hierarchy with ``level`` on top (checked like :func:`hierarchy`)."""
        return hierarchy(self.num_primitives, tuple(self.levels) + (level,))


def hierarchy(num_primitives: int, levels: tuple = ()) -> Hierarchy:
    """Build and check a :class:`Hierarchy`: level i+1 must choose among the
    options of level i (``levels[i].num_actions``), level 1 among primitives."""
    if not isinstance(num_primitives, int) or num_primitives < 1:
        raise ValueError(f"num_primitives must be a positive int, got {num_primitives!r}")
    below = num_primitives
    for i, lvl in enumerate(levels):
        if not isinstance(lvl, OptionSet):
            raise TypeError(f"level {i + 1} must be an OptionSet, got {type(lvl).__name__}")
        if lvl.num_actions != below:
            raise ValueError(
                f"level {i + 1} chooses among {lvl.num_actions} actions but level {i} "
                f"has {below} options"
            )
        if lvl.observe_below and (i == 0 or levels[i - 1].source.abstract):
            raise ValueError(
                f"level {i + 1} ({lvl.name!r}) observes the level below's source, but "
                + ("it chooses among primitive actions" if i == 0 else
                   f"level {i}'s source is the abstract action object")
            )
        below = lvl.num_options
    return Hierarchy(levels=tuple(levels), num_primitives=num_primitives)


@struct.dataclass
class HState:
    """Execution state of a hierarchy (one env; vmap for many).

    prev_src, prev_tar: float32[n, 2] positions at the previous step (for
      velocities; equal to the current ones after :func:`init_hstate`).
    choice: int32[n] the lower option (primitive for level 1) held by level i+1.
    for_option: int32[n] the option of level i+1 that made that choice.
    counter: int32[n] steps the choice has run; -1 = nothing held.
    last_action: int32[] the previous primitive action.
    """

    prev_src: jax.Array
    prev_tar: jax.Array
    choice: jax.Array
    for_option: jax.Array
    counter: jax.Array
    last_action: jax.Array


def _positions(h: Hierarchy, obs: jax.Array, last_action: jax.Array):
    src = [locate(l.source, obs, last_action) for l in h.levels]
    tar = [locate(l.target, obs, last_action) for l in h.levels]
    stack = lambda xs: jnp.stack(xs) if xs else jnp.zeros((0, 2), jnp.float32)
    return stack(src), stack(tar)


def init_hstate(h: Hierarchy, obs: jax.Array, last_action: Any = 0) -> HState:
    """Fresh execution state at the first observation ``obs`` of an episode."""
    last_action = jnp.asarray(last_action, jnp.int32)
    src, tar = _positions(h, obs, last_action)
    n = h.depth
    return HState(
        prev_src=src,
        prev_tar=tar,
        choice=jnp.zeros((n,), jnp.int32),
        for_option=jnp.zeros((n,), jnp.int32),
        counter=jnp.full((n,), -1, jnp.int32),
        last_action=last_action,
    )


def _check_option(option: Any) -> jax.Array:
    if jnp.shape(option) != ():
        raise ValueError(f"option must be a scalar index, got shape {jnp.shape(option)}; vmap for batches")
    if not jnp.issubdtype(jnp.result_type(option), jnp.integer):
        raise TypeError(f"option must be an integer, got dtype {jnp.result_type(option)}")
    return jnp.asarray(option, jnp.int32)


def act(
    key: jax.Array,
    h: Hierarchy,
    hstate: HState,
    obs: jax.Array,
    option: Any,
    greedy: bool = False,
) -> tuple[jax.Array, HState]:
    """Execute top-level ``option`` for one env step: ``(primitive int32[], hstate)``.

    Runs down the chain: level n's policy with option ``option`` picks an
    option of level n-1, whose policy picks one of level n-2, ..., until
    level 1 picks a primitive action. A level re-chooses when its held choice
    has run ``duration`` steps, when the option above it changed, when
    nothing is held yet, or (``interrupt``) when the held lower option's
    termination set was reached on the last transition; otherwise it keeps
    its choice. ``greedy`` (static) takes argmax instead of sampling.
    With an empty hierarchy ``option`` is the primitive action.
    """
    option = _check_option(option)
    n = h.depth
    if hstate.choice.shape != (n,):
        raise ValueError(f"hstate is for a hierarchy of depth {hstate.choice.shape[0]}, not {n}")
    src, tar = _positions(h, obs, hstate.last_action)
    keys = jax.random.split(key, max(n, 1))
    opt = option
    choice, for_option, counter = [None] * n, [None] * n, [None] * n
    for i in reversed(range(n)):
        lvl = h.levels[i]
        logits = lvl.logits(opt, src[i], tar[i], hstate.prev_src[i], hstate.prev_tar[i],
                            src[i - 1] if lvl.observe_below else None)
        new = jnp.argmax(logits) if greedy else jax.random.categorical(keys[i], logits)
        new = new.astype(jnp.int32)
        held, count = hstate.choice[i], hstate.counter[i]
        rechoose = (count < 0) | (count >= lvl.duration) | (hstate.for_option[i] != opt)
        if lvl.interrupt and i > 0:
            below = h.levels[i - 1]
            done = rewards.terminated(hstate.prev_tar[i - 1], tar[i - 1], below.hypotheses, held)
            rechoose = rechoose | ((count > 0) & done)
        choice[i] = jnp.where(rechoose, new, held)
        counter[i] = jnp.where(rechoose, 1, count + 1).astype(jnp.int32)
        for_option[i] = opt
        opt = choice[i]
    stack = lambda xs: jnp.stack(xs) if xs else jnp.zeros((0,), jnp.int32)
    new_state = HState(
        prev_src=src,
        prev_tar=tar,
        choice=stack(choice),
        for_option=stack(for_option),
        counter=stack(counter),
        last_action=opt,
    )
    return opt, new_state


def subset(options: OptionSet, keep: Any) -> OptionSet | None:
    """The options ``keep`` (bool[K] mask or int indices) of an OptionSet whose
    policy is an :class:`OptionSetPolicy`: heads sliced from the stacked
    params, hypotheses sliced alike. None when nothing is kept."""
    keep = np.asarray(keep)
    idx = np.flatnonzero(keep) if keep.dtype == np.bool_ else keep.astype(np.int64)
    if idx.size == 0:
        return None
    if not isinstance(options.policy, OptionSetPolicy):
        raise TypeError(f"subset needs an OptionSetPolicy, got {type(options.policy).__name__}")
    sub_h = options.hypotheses.take(idx)
    params = jax.tree.map(lambda p: p[idx], options.params)
    policy = OptionSetPolicy(num_options=int(idx.size), policy=options.policy.policy)
    return options.replace(hypotheses=sub_h, params=params, policy=policy)
