"""The automatic HyPE loop (paper Alg. 1, Sec. III.D), resumable stage by stage.

Algorithm 1 is :func:`next_stage`: from the loop state it names the stage that
runs next, and every stage is a pure function ``stage(ctx, state, key) ->
(state, events)`` of a typed :class:`hypejax.stages.LoopState`::

    random data D
    repeat until high extrinsic reward, the frame budget, or nothing new:
        for each source in BFS order (the primitive actions, then the
        learned objects in learning order):
            discover a target whose motion changes near the source  (Eq. 4)
            propose hypotheses: what the source does to it          (Eq. 5)
            learn an option set per hypothesis; causal test          (Eqs. 6-8)
            if confirmed: add it to H; stop on high reward, else
                record data with the new options and start again from the
                primitive actions
        (the pusher: the reward object, Sec. IV.A, once per D; a reward
        level below the threshold is learned again, max_relearns times,
        then over the level below learned again, relearn_below times, and
        then the loop ends on the best: nothing joins above it)
        every source tried without a new object: record more data, retry

Perception: ``"pixels"``: positions come ONLY from extractors the loop learned
(:func:`hypejax.discovery.discover`; an object found while others were masked
keeps that masking, :class:`hypejax.perception.MaskedExtractor`). ``"state"``
(perfect perception, the paper's pusher setting): objects are the (row, col)
slices of the state vector; discovery is the Eq. (4) test on the slices' own
trajectories. Ground truth is never read: data come from
:func:`hypejax.rollouts.record`.

:func:`run` does the rest: the frame budget, one checkpoint per stage
(``run_dir/stages/NN_name``, written atomically; stage ``i`` uses key
``fold_in(key, i)``, so a resumed run continues bit-identically), the log
``run_dir/metrics.jsonl`` and progress (``progress_fn``). Every env frame any
stage used is counted once in a per-stage ledger.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pprint
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Environment, make
from hypejax import checkpoint
from hypejax import discovery as disc
from hypejax import evaluation as ev
from hypejax import hierarchy as hi
from hypejax import proposal as prop
from hypejax import progress, rollouts, runs
from hypejax.stages import (Context, Events, LoopState, Stage, discover, evaluate, finish, propose,
                            propose_reward, random_data, record_data)

__all__ = ["HyPEConfig", "HyPEResult", "next_stage", "run", "config_hash", "load_hierarchy", "LoadedRun", "best_option",
           "release_compiled", "PERCEPTIONS",
           "STOP_RULES", "RELEARN_FROM", "LOG_NAME"]

PERCEPTIONS = ("pixels", "state")
STOP_RULES = ("score", "evaluation")
RELEARN_FROM = ("scratch", "last", "near")
LOG_NAME = runs.LOG_NAME


@dataclasses.dataclass(frozen=True)
class HyPEConfig:
    """Static configuration of one HyPE run (hashable; see :func:`config_hash`).
    Presets: :mod:`hypejax.presets`."""

    env_name: str = "Breakout"
    """``envs.make`` name ("Breakout", "Pusher", "Pusher-pixels")."""
    perception: str = "pixels"
    """``"pixels"`` (learned extractors) or ``"state"`` (perfect perception)."""
    env_overrides: tuple = ()
    """``(field, value)`` pairs for the env params."""
    random_frames: int = 2000
    """Frames of random play that start D (Alg. 1)."""
    hold_mean: float = 9.0
    """Mean steps a random action / option is held (geometric)."""
    retry_holds: tuple = ()
    """Mean hold lengths for random play to try when the search from the
    primitive actions finds nothing on the first random data: long holds can
    pin a controlled object against a wall, where changing the action changes
    nothing. Each is recorded (``random_frames`` each, charged) and searched;
    D becomes the recording whose search found an object with the highest F1
    (none found: the highest F1), and its hold is used for every later
    recording. () = never."""
    record_frames: int = 4000
    """Frames recorded with the learned options after each addition (join D);
    with ``record_chunk``, the most recorded after one."""
    record_chunk: int = 0
    """Record in chunks of this many frames (0: one record of
    ``record_frames``). After a chunk the loop goes on to discovery and
    proposal, and records the next chunk only while the evidence asks for
    it and less than ``record_frames`` was recorded since H last grew: where
    a proposal's largest group of interactions that did not become a
    hypothesis (a DP-GMM cluster under ``min_count``) would reach
    ``min_count`` by the end of that budget at the rate seen so far, or
    where every source was tried without a new object (before a retry is
    counted). Each chunk repeats the discovery on all of D, which from
    pixels is a CNN search each time."""
    discovery_primitive: disc.DiscoveryConfig = disc.PADDLE_SEARCH
    """Discovery from the primitive actions."""
    discovery_object: disc.DiscoveryConfig = disc.BALL_SEARCH
    """Discovery from a learned object."""
    mask_size: tuple = (6, 11)
    """(h, w) px box painted over learned objects (Sec. III.A)."""
    eps_f1_state: tuple = (0.3, 0.05)
    """Perfect perception: Eq. (4) thresholds (primitive source, object source)."""
    direction_threshold: float = 0.5
    """px/frame velocity change that makes a changepoint of a target."""
    eps_prox: float = 10.0
    """Eq. (2) proximity (px) of an object source in proposal."""
    proposal: prop.ProposalConfig = prop.ProposalConfig()
    """DP-GMM proposal (Eq. 5), or a tuple with one per level (the last serves deeper levels)."""
    null_tol: float = 0.0
    """Object sources: interactions after which the target moved less (px) are no
    effect, and smaller hypotheses are dropped (a changepoint into rest ends an
    effect). 0 = keep all."""
    jump_speed_factor: float = 0.0
    """A target step beyond this many times its median speed in D is a jump of its
    track, not a motion (0 = off): an extractor that loses its object for a frame
    makes a displacement no physical motion has."""
    reward_proposal: prop.RewardProposalConfig = prop.RewardProposalConfig()
    """The reward object's proposal (Sec. IV.A)."""
    discovery_reward: disc.DiscoveryConfig | None = disc.REWARD_PARTNER_SEARCH
    """Pixels: the search for the object whose proximity to the newest object
    coincides with the extrinsic reward's changepoints (``changes="given"``;
    its ``eps_prox`` is set to ``reward_proposal.eps_prox``), a partner for the
    reward object beside the learned objects: a resting object (the pusher's
    target) is never found by motion. None: learned objects only."""
    reward_evaluation: Any = None
    """The reward object's option set (an ``EvaluationConfig`` rewarding the
    extrinsic reward's changes), tried once per D when no source yields a new
    physical object; None: no reward stage (Breakout's ball options earn it)."""
    evaluation: tuple = (None,)
    """An ``EvaluationConfig`` per level learned (the last is reused; None = default)."""
    reward_threshold: float = 20.0
    """Stop when an option's extrinsic score reaches this, and random play's
    score on D (``LoopState.random_score``)."""
    score_envs: int = 8
    """``stop_rule="score"``: episodes per top option (at most)."""
    score_batch: int = 0
    """``stop_rule="score"``: score in rounds of this many episodes per option;
    an option leaves the rounds (and costs no more frames) once it cannot
    reach the threshold: the one-sided Poisson upper bound
    (:func:`~hypejax.stages.reward_upper_bound`, ``stop_z``) of its return
    per episode is below it (returns that count unit rewards, e.g.
    successes); the rounds end when none is left. 0 (or >= ``score_envs``):
    all ``score_envs`` at once."""
    score_confirm: int = 0
    """Episodes more per option, in the same rounds, once the best option's
    mean over ``score_envs`` episodes reaches ``reward_threshold``; the
    decision is then the mean over all of them. A level that reaches the
    threshold by a few lucky episodes (29 of 32 for a 0.8 success rate) is
    told apart more often, for frames spent only where it would stop the
    loop. 0: none."""
    score_steps: int = 2000
    """Steps per scoring episode; with ``"evaluation"`` the rate's unit."""
    score_greedy: bool = False
    """Every level acts by argmax when scoring (and in the final test)."""
    stop_rule: str = "score"
    """``"score"``: hold each new top option for ``score_envs`` episodes (frames
    charged). ``"evaluation"``: the extrinsic reward the causal test's rollouts
    collected (no frames), stopping when the one-sided Poisson lower bound
    (:func:`reward_lower_bound`, ``stop_z``) per ``score_steps`` steps reaches
    the threshold; the random score is read from D."""
    stop_z: float = 1.645
    """z of that bound (1.645: 5% one-sided)."""
    stop_confirm: bool = True
    """``"evaluation"``: before stopping, hold the option with the highest
    bound alone for ``score_envs`` episodes of ``score_steps`` steps (frames
    charged) and stop only if that scores the threshold too. The causal
    test's rollouts switch options every few steps, so reward that comes late
    (a brick broken after the paddle hit the ball) is credited to whichever
    option then plays. False: the bound alone decides (no frames)."""
    frame_budget: int = 200_000
    """Stop before a stage once this many env frames are spent."""
    max_iterations: int = 6
    """Most option sets tried (evaluations) in one run."""
    max_retries: int = 0
    """Times to record more data and start again when every source failed."""
    remnant_retries: int = 0
    """From pixels: times a search that found a remnant of a learned object
    (rims its mask box leaves, which move as it does) masks that remnant too
    and searches the same source again. The remnant is treated as part of its
    object: the object found next paints both over at run time."""
    max_relearns: int = 0
    """Times a reward level that fails Eq. (8) or scores below the threshold is
    learned again from scratch (nothing can join the chain above it, so more
    data would change nothing); the best-scoring one is kept."""
    relearn_scale: float = 2.0
    """Each re-learn gets this many times the training budget of the try before
    (``EvaluationConfig.scaled``)."""
    relearn_from: str = "scratch"
    """Where a re-learn of the reward level starts: ``"scratch"``, a fresh
    initialisation; ``"last"``, the policy of the try before (PPO's warm
    start: its parameters, a fresh learning-rate schedule and optimiser
    state), so the frames that try spent are built on, not thrown away;
    ``"near"``, the try before when it may be at the threshold already (the
    one-sided Clopper-Pearson upper bound, ``stop_z``, of its success rate
    over its scoring episodes reaches it: :func:`~hypejax.stages.success_upper_bound`),
    trained further on its own budget, else from scratch with
    ``relearn_scale``'s budget. ``"near"`` reads the score as a success rate
    (``stop_rule="score"``, a threshold in (0, 1]), and a try that failed
    Eq. (8) is learned again from scratch. The first try over a level learned
    again (``relearn_below``) starts from scratch."""
    relearn_below: int = 0
    """Times the object level a reward level chooses among is learned again
    (from its own hypotheses, on a fresh key and its own budget) once every
    try of the reward level over it scored below the threshold or failed
    Eq. (8); the reward level is then learned over the new level, with its
    ``max_relearns`` tries again. The options below set what the reward level
    can reach, and two learns of one option set differ. The best-scoring reward
    level over any of them is kept."""
    max_stages: int | None = None
    """Stop after this many stages in this call (not hashed: the run resumes)."""

    def __post_init__(self) -> None:
        def bad(name, what):
            raise ValueError(f"HyPEConfig.{name} must be {what}, got {getattr(self, name)!r}")

        def is_int(v):
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        if self.stop_rule not in STOP_RULES:
            bad("stop_rule", f"one of {STOP_RULES}")
        if not (np.isfinite(self.stop_z) and self.stop_z >= 0):
            bad("stop_z", "a finite number >= 0")
        if not isinstance(self.stop_confirm, (bool, np.bool_)):
            bad("stop_confirm", "a bool")
        if self.perception not in PERCEPTIONS:
            bad("perception", f"one of {PERCEPTIONS}")
        for name in ("random_frames", "record_frames", "score_envs", "score_steps", "frame_budget", "max_iterations"):
            if not (is_int(getattr(self, name)) and getattr(self, name) >= 1):
                bad(name, "a positive int")
        if not (is_int(self.record_chunk) and self.record_chunk >= 0):
            bad("record_chunk", "an int >= 0")
        if not (is_int(self.score_batch) and self.score_batch >= 0):
            bad("score_batch", "an int >= 0")
        if not (is_int(self.score_confirm) and self.score_confirm >= 0):
            bad("score_confirm", "an int >= 0")
        if not (is_int(self.max_retries) and self.max_retries >= 0):
            bad("max_retries", "an int >= 0")
        if not (is_int(self.remnant_retries) and self.remnant_retries >= 0):
            bad("remnant_retries", "an int >= 0")
        if not (is_int(self.max_relearns) and self.max_relearns >= 0):
            bad("max_relearns", "an int >= 0")
        if not (is_int(self.relearn_below) and self.relearn_below >= 0):
            bad("relearn_below", "an int >= 0")
        if not (np.isfinite(self.relearn_scale) and self.relearn_scale > 0):
            bad("relearn_scale", "a finite number > 0")
        if self.relearn_from not in RELEARN_FROM:
            bad("relearn_from", f"one of {RELEARN_FROM}")
        if self.relearn_from == "near" and not (self.stop_rule == "score" and 0 < self.reward_threshold <= 1):
            raise ValueError("HyPEConfig.relearn_from='near' reads the score as a success rate: it needs "
                             f"stop_rule='score' and 0 < reward_threshold <= 1, got stop_rule={self.stop_rule!r}, "
                             f"reward_threshold={self.reward_threshold!r}")
        if self.max_stages is not None and not (is_int(self.max_stages) and self.max_stages >= 0):
            bad("max_stages", "None or an int >= 0")
        if not (self.hold_mean >= 1):
            bad("hold_mean", ">= 1 (steps)")
        if not (isinstance(self.retry_holds, tuple)
                and all(isinstance(h, (int, float)) and not isinstance(h, bool) and np.isfinite(h) and h >= 1
                        for h in self.retry_holds)):
            bad("retry_holds", "a tuple of numbers >= 1 (steps)")
        if self.discovery_reward is not None and not (isinstance(self.discovery_reward, disc.DiscoveryConfig)
                                                      and self.discovery_reward.changes == "given"):
            raise ValueError("HyPEConfig.discovery_reward must be None or a DiscoveryConfig with changes='given', "
                             f"got {self.discovery_reward!r}")
        if not isinstance(self.evaluation, tuple) or len(self.evaluation) < 1:
            raise ValueError("HyPEConfig.evaluation must be a non-empty tuple (one config per level)")
        props = self.proposal if isinstance(self.proposal, tuple) else (self.proposal,)
        if not props or not all(isinstance(p, prop.ProposalConfig) for p in props):
            raise ValueError("HyPEConfig.proposal must be a ProposalConfig or a non-empty tuple of them (one per level)")
        if len(self.eps_f1_state) != 2:
            bad("eps_f1_state", "(primitive, object)")
        if not (self.jump_speed_factor >= 0):
            bad("jump_speed_factor", ">= 0")
        if not (self.null_tol >= 0):
            bad("null_tol", ">= 0 (px)")
        if self.reward_evaluation is not None:
            if not isinstance(self.reward_evaluation, ev.EvaluationConfig):
                raise TypeError("HyPEConfig.reward_evaluation must be an EvaluationConfig or None, "
                                f"got {type(self.reward_evaluation).__name__}")
            if self.reward_evaluation.option_env.reward_source != "extrinsic":
                raise ValueError("HyPEConfig.reward_evaluation must reward the extrinsic reward's changes "
                                 "(option_env.reward_source='extrinsic'), got "
                                 f"{self.reward_evaluation.option_env.reward_source!r}")

    def proposal_for(self, level: int) -> prop.ProposalConfig:
        """ProposalConfig for the hypotheses of hierarchy level ``level`` (1-based)."""
        if isinstance(self.proposal, prop.ProposalConfig):
            return self.proposal
        return self.proposal[min(level, len(self.proposal)) - 1]

    def evaluation_for(self, level: int) -> ev.EvaluationConfig:
        """EvaluationConfig for learning hierarchy level ``level`` (1-based)."""
        cfg = self.evaluation[min(level, len(self.evaluation)) - 1]
        return ev.EvaluationConfig() if cfg is None else cfg


def config_hash(config: HyPEConfig) -> str:
    """SHA-256 (16 hex) of the config's repr, without ``max_stages``."""
    return hashlib.sha256(repr(dataclasses.replace(config, max_stages=None)).encode()).hexdigest()[:16]


# ------------------------------------------------------------ Algorithm 1
def next_stage(state: LoopState) -> tuple[str, Stage] | None:
    """Algorithm 1: the name and function of the stage that runs next, read
    from the state alone (so a resumed run goes on where it stopped); None
    once the loop has finished (high reward, budget, or nothing new)."""
    if state.finished:
        return None
    if not state.data:                      # D <- random play
        return "random", random_data
    if state.needs_data:                    # H grew, or every source failed: more of D
        return "record", record_data
    c = state.candidate
    if c is None:
        sources = state.sources()           # primitive actions, then objects (BFS)
        if state.source < len(sources):     # a target whose motion changes near it?
            return f"discover_{sources[state.source][0]}", discover
        # Past the last source only when the reward object is wanted (else the
        # stage that got there asked for more data or finished the loop).
        return "propose_reward", propose_reward   # the reward object (Sec. IV.A)
    if c.hypotheses is None:                # what does the source do to it?
        return f"propose_{c.name}", propose
    # options for the hypotheses; the causal test; add to H
    return ("evaluate_reward" if c.kind == "reward" else f"evaluate_{c.name}"), evaluate


# Stages that spend frames (or lead to stages that do) wait for budget.
_BUDGETED = ("discover", "propose_reward", "evaluate", "record")


# ------------------------------------------------------------------ driver
@dataclasses.dataclass
class HyPEResult:
    """Outcome of :func:`run`.

    hierarchy: the learned :class:`hypejax.hierarchy.Hierarchy`; objects: per
    learned object a dict ``name``, ``source``, ``level``, ``f1``,
    ``perception``; partners: the same for the objects reward levels bring
    their source to (``level`` the reward level's, ``f1`` the reward
    proposal's; the pusher's target), which no level controls; levels: per
    level ``name``, ``source``, ``target``, ``kind`` ("object" or "reward"); log: the decisions (as in
    ``metrics.jsonl``); frames: all env frames any stage used, ``ledger`` per
    stage name; stages: ``{"name", "frames", "wall_s"}`` each; curve: ``[frames,
    best extrinsic score]`` after each scoring, ``score`` the last; finished:
    the loop ended (False when stopped by ``max_stages``), success: an option
    reached the threshold, reason: why it ended; data: the final D; state: the
    :class:`LoopState`.
    """

    hierarchy: hi.Hierarchy
    objects: list
    log: list
    frames: int
    ledger: dict
    stages: list
    curve: list
    score: float
    finished: bool
    success: bool
    reason: str
    data: Any
    levels: list = dataclasses.field(default_factory=list)
    partners: list = dataclasses.field(default_factory=list)
    state: LoopState | None = None


def result_of(state: LoopState, log: list) -> HyPEResult:
    """The :class:`HyPEResult` of a loop state and its log."""
    def rows(objs: tuple) -> list[dict]:
        return [{"name": o.name, "source": o.source, "level": o.level, "f1": o.f1, "perception": o.perception}
                for o in objs]

    return HyPEResult(
        hierarchy=state.hierarchy,
        objects=rows(state.objects), partners=rows(state.partners),
        log=list(log), frames=state.frames, ledger=dict(state.ledger), stages=[dict(x) for x in state.stages],
        curve=[list(c) for c in state.curve], score=float(state.curve[-1][1]) if state.curve else float("nan"),
        finished=state.finished, success=state.success, reason=state.reason,
        data=rollouts.concatenate(state.data) if state.data else None,
        levels=[dataclasses.asdict(lv) for lv in state.levels], state=state,
    )


def run(
    env_name_or_env: str | Environment,
    config: HyPEConfig,
    key: jax.Array,
    run_dir: str | Path | None = None,
    resume: bool = False,
    verbose: bool = True,
    progress_fn: Callable[[int, str, int], None] | None = None,
    progress_every_s: float = 5.0,
) -> HyPEResult:
    """Run (or resume) the HyPE loop.

    Args:
        env_name_or_env: an ``envs.make`` name or an env (its default params,
            with ``config.env_overrides`` applied).
        config: :class:`HyPEConfig` (presets: :mod:`hypejax.presets`).
        key: base PRNG key; stage i uses ``fold_in(key, i)``.
        run_dir: where stages, ``metrics.jsonl`` and the final hierarchy go
            (None: nothing is written, no resume).
        resume: continue after the last complete stage in ``run_dir`` (torn
            stage folders are reported and skipped; a checkpoint of another
            config, env or key is refused with ``CheckpointError``). Without
            it an existing run is overwritten.
        verbose: print a progress line per decision (``[hype NN] ...``).
        progress_fn: called with ``(stage index, line, frames so far)`` for
            every progress line (in addition to printing when ``verbose``).
        progress_every_s: inside long stages (CMA-ES generations, PPO
            updates) a progress line at most this often (seconds).
    """
    if not isinstance(config, HyPEConfig):
        raise TypeError(f"config must be a HyPEConfig, got {type(config).__name__}")
    if isinstance(env_name_or_env, str):
        env, env_params = make(env_name_or_env, **dict(config.env_overrides))
    elif isinstance(env_name_or_env, Environment):
        env, env_params = env_name_or_env, env_name_or_env.default_params
        if config.env_overrides:
            env_params = env_params.replace(**dict(config.env_overrides))
    else:
        raise TypeError(f"env_name_or_env must be an env name or an envs.core.Environment, "
                        f"got {type(env_name_or_env).__name__}")
    want = "state" if config.perception == "state" else "pixels"
    if env.obs_kind != want:
        raise ValueError(f"perception {config.perception!r} needs an env with {want} observations; "
                         f"{env!r} has {env.obs_kind!r}")
    if resume and run_dir is None:
        raise ValueError("resume=True needs a run_dir")
    ctx = Context(env, env_params, config)
    key = jnp.asarray(key)
    meta = {"config_hash": config_hash(config), "env": env.name + ("" if config.perception == "pixels" else "-state"),
            "key": np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key).tolist()}
    # Not the run's identity, but what a reader of the hierarchy needs to remake the env.
    meta.update(env_name=env_name_or_env if isinstance(env_name_or_env, str) else env.name,
                env_overrides=[[k, v] for k, v in config.env_overrides], perception=config.perception)
    rd = runs.RunDir(run_dir, meta, verbose, progress_fn)
    state = _resume(rd) if resume else None
    here = runs.platform_info()
    if state is None:
        rd.clear()
        # What made the run, for its reader: a --set or a changed preset is
        # otherwise only a hash in the log.
        rd.save_config(f"# config_hash {meta['config_hash']}: hypejax.loop.config_hash, over repr(config) "
                       f"without max_stages\n{pprint.pformat(dataclasses.replace(config, max_stages=None), width=110)}\n")
        state = LoopState(hierarchy=hi.hierarchy(env.num_actions))
        rd.emit(0, [("start", {"config_hash": meta["config_hash"], "env": meta["env"], "perception": config.perception,
                               "platform": here})])
    else:
        _note_platform(rd, state, here)
    now = [state]
    # Long stages report per generation / update; a line every few seconds.
    sink = progress.Throttle(lambda text: rd.say(now[0].stage, text, now[0].frames), every_s=progress_every_s)
    with progress.to(sink):
        state = _stages(ctx, config, key, rd, state, now)
    rd.save_final(state.stage, {"state": dataclasses.replace(state, data=()), "new_data": None})
    return result_of(state, rd.log)


def _stages(ctx: Context, config: HyPEConfig, key: jax.Array, rd: runs.RunDir, state: LoopState,
            now: list) -> LoopState:
    """Algorithm 1's stages until it stops, the budget or ``max_stages``."""
    ran = 0
    while (nxt := next_stage(state)) is not None:
        if config.max_stages is not None and ran >= config.max_stages:
            rd.say(state.stage, f"stopped after {ran} stages (max_stages); resume to continue", state.frames)
            break
        name, stage = nxt
        ran += 1
        if name.startswith(_BUDGETED) and state.frames >= config.frame_budget:
            out = Events()
            state = finish(state, out, f"frame budget spent ({state.frames} >= {config.frame_budget})")
            rd.emit(state.stage, out, state.frames)
            break
        t0, before = time.perf_counter(), state.frames
        stored = {id(c): sid for c, sid in zip(state.data, state.data_stages)}
        now[0] = state
        state, out = stage(ctx, state, jax.random.fold_in(key, state.stage))
        rd.emit(state.stage, out, state.frames)
        stage_id = f"{state.stage:02d}_{name}"
        # A stage appends at most one chunk to D, or replaces D by one.
        fresh = [c for c in state.data if id(c) not in stored]
        if len(fresh) > 1:
            raise RuntimeError(f"stage {name} added {len(fresh)} chunks to D; a stage records at most one")
        new = fresh[0] if fresh else None
        rd.save_curves(stage_id, out.curves)
        record = {"name": name, "frames": state.frames - before, "wall_s": round(time.perf_counter() - t0, 3)}
        state = dataclasses.replace(state, stage=state.stage + 1, stages=state.stages + (record,),
                                    data_stages=tuple(stored.get(id(c), stage_id) for c in state.data))
        # D's chunks are stored once, in the stage that recorded them.
        rd.save(stage_id, state.stage - 1, {"state": dataclasses.replace(state, data=()), "new_data": new})
    return state


def _resume(rd: runs.RunDir) -> LoopState | None:
    """The state after the last complete stage of ``rd``, with D reloaded."""
    found = rd.latest()
    if found is None:
        rd.say(0, "nothing to resume: starting afresh")
        return None
    tree, name, _ = found
    state = _checked_state(tree, rd.stages / name)
    chunks = []
    for stage_id in state.data_stages:
        d = rd.load(stage_id)
        if not (isinstance(d, dict) and isinstance(d.get("new_data"), rollouts.Dataset)):
            raise checkpoint.CheckpointError(f"stage checkpoint {rd.stages / stage_id} holds no data chunk; "
                                             "delete the run directory and start again")
        chunks.append(d["new_data"])
    rd.say(state.stage, f"resumed after stage {name} ({state.frames} frames so far)", state.frames)
    return dataclasses.replace(state, data=tuple(chunks))


def _note_platform(rd: runs.RunDir, state: LoopState, here: dict) -> None:
    """A run resumed on another platform than the one it last ran on is told
    so, and the change is logged: from here on it can differ from the same
    run uninterrupted (:func:`hypejax.runs.platform_info`)."""
    recorded = [r["platform"] for r in rd.log if r.get("event") in ("start", "platform_changed") and "platform" in r]
    last = recorded[-1] if recorded else None
    if last is None or last == here:
        return
    changed = {k: [last.get(k), v] for k, v in here.items() if last.get(k) != v}
    rd.emit(state.stage, [("platform_changed", {"changed": changed, "platform": here}),
                          (None, "resumed on another platform than the run last ran on ("
                           + "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in changed.items())
                           + "): from here on the run can differ from an uninterrupted one")], state.frames)


def _checked_state(tree: Any, path: Path) -> LoopState:
    if not (isinstance(tree, dict) and isinstance(tree.get("state"), LoopState)):
        raise checkpoint.CheckpointError(f"checkpoint {path} holds no loop state; delete it to resume from the "
                                         "stage before, or start the run again")
    return tree["state"]


def best_option(log: list[dict]) -> int:
    """The top option the loop scored highest when it added its last level
    (the ``"added"`` decision of ``log``, as in ``metrics.jsonl``), or the
    option whose play confirmed the stop after it (``"stop_confirm"``); 0
    without one."""
    for rec in reversed(log):
        if rec.get("event") == "stop_confirm" and rec["stop"]:
            return int(rec["option"])
        if rec.get("event") == "added":
            return int(np.argmax(rec["extrinsic_per_option"]))
    return 0


class LoadedRun(NamedTuple):
    """What :func:`load_hierarchy` reads: the hierarchy, the learned objects
    (as in :class:`HyPEResult`), the ``envs.make`` name and overrides of the
    env it was learned on, and the config's ``perception``."""

    hierarchy: hi.Hierarchy
    objects: list
    env: str
    env_overrides: tuple
    perception: str


def release_compiled() -> None:
    """Drop every compiled program (jax's caches and the option learners'):
    between independent runs in one process. A process that ran several
    pusher seeds one after the other kept them all, and its sixth seed failed
    to compile ("LLVM compilation error: Cannot allocate memory")."""
    ev.clear_programs()
    jax.clear_caches()


def load_hierarchy(run_dir: str | Path) -> LoadedRun:
    """The hierarchy a run left in ``run_dir/hierarchy`` (written by :func:`run`
    after every call), with its objects and env (:class:`LoadedRun`; well
    under a second: nothing is compiled). Raises ``CheckpointError`` on a
    missing or corrupted one."""
    d = Path(run_dir) / "hierarchy"
    if not d.exists():
        raise checkpoint.CheckpointError(f"no hierarchy checkpoint in {run_dir} (expected {d})")
    tree, meta = checkpoint.load_tree(d)
    r = result_of(_checked_state(tree, d), [])
    env = str(meta.get("env_name", str(meta.get("env", "")).removesuffix("-state")))
    overrides = tuple((str(k), v) for k, v in meta.get("env_overrides", ()))
    return LoadedRun(r.hierarchy, r.objects, env, overrides, str(meta.get("perception", "")))
