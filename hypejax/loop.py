"""The automatic HyPE loop (paper Alg. 1, Sec. III.D), resumable stage by stage.

A small host-side orchestrator holds the hierarchy H and the data D and runs

    random data -> discovery (source: primitive actions) -> Eq. (4) test
      -> proposal (Eq. 5) -> evaluation (Eqs. 6-8) -> add confirmed set to H
      -> record data with the learned options
      -> discovery again from the primitives (learned objects masked), then
         from each learned object in breadth-first (learning) order -> ...

until an option earns high extrinsic reward (``HyPEConfig.reward_threshold``),
the frame budget is spent, or no source yields a new confirmed object; the
reason is reported.

Perception:

* ``"pixels"``: objects' positions come ONLY from the extractors the loop
  learned (:func:`hypejax.discovery.discover`). An object found while others
  were masked (Sec. III.A) keeps that masking at run time
  (:class:`MaskedExtractor`), so it sees frames as it saw them in discovery.
* ``"state"`` (perfect perception, the paper's pusher setting): objects are the
  (row, col) slices of the state vector; discovery is skipped and the Eq. (4)
  test is run on the slices' own trajectories ("proposal starts from pairs").

Ground truth (``env.true_positions``) is never read here: data are recorded by
this module's own scan, which calls only ``reset``/``step``/``render``.

Stages and resumption: every stage is a pure function of the loop state and a
key derived from the base key and the stage index
(``jax.random.fold_in(key, index)``), so a run resumed from the checkpoint of
stage k (``run_dir/stages/NN_name``, :mod:`hypejax.checkpoint`) continues
exactly as the uninterrupted run. Data chunks are stored once, in the stage
that recorded them. Checkpoints carry the config hash, env and key; a
mismatch is refused.

Every env frame any stage used is counted in a per-stage ledger (discovery and
proposal reuse D and cost nothing; evaluation reports its own frames). Every
decision is logged to ``run_dir/metrics.jsonl`` and, with ``verbose``, printed
as one progress line per stage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import shutil
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Environment, make
from hypejax import changepoints as cp
from hypejax import checkpoint
from hypejax import discovery as disc
from hypejax import extractors as ex
from hypejax import hierarchy as hi
from hypejax import interactions as ia
from hypejax import proposal as prop
from hypejax.networks import NUM_FEATURES

__all__ = [
    "HyPEConfig",
    "HyPEResult",
    "MaskedExtractor",
    "run",
    "config_hash",
    "record",
    "score_options",
    "object_positions",
    "load_hierarchy",
    "PERCEPTIONS",
    "reward_lower_bound",
]

PERCEPTIONS = ("pixels", "state")
STOP_RULES = ("score", "evaluation")
LOG_NAME = "metrics.jsonl"


def _evaluation():
    # Imported lazily: hypejax.evaluation is a sibling module under active
    # development; the loop only needs it when an evaluation stage runs.
    return importlib.import_module("hypejax.evaluation")


# ------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class HyPEConfig:
    """Static configuration of one HyPE run (hashable; see :func:`config_hash`).

    Attributes:
        env_name: ``envs.make`` name ("Breakout", "Pusher", "Pusher-pixels").
        perception: ``"pixels"`` (learned extractors) or ``"state"`` (the
            state vector's (row, col) slices, perfect perception).
        env_overrides: ``(field, value)`` pairs for the env params.
        random_frames: frames of random play that start D (Alg. 1).
        hold_mean: mean steps a random action / option is held (geometric).
        record_frames: frames recorded with the learned options after each
            confirmed option set (joins D).
        discovery_primitive / discovery_object: discovery configs for the
            primitive-action source and for object sources.
        mask_size: (h, w) px box painted over learned objects (Sec. III.A).
        eps_f1_state: perfect perception: Eq. (4) thresholds for the
            primitive source and for object sources.
        direction_threshold: px/frame velocity change counted as a
            changepoint of a target trajectory (proposal, perfect perception).
        eps_prox: Eq. (2) proximity (px) for object sources in proposal.
        null_tol: object sources only: interactions after which the target
            moved less than this (px) are left out of the proposal, and a
            hypothesis with a smaller displacement is dropped. A changepoint
            into rest ends an effect (the pusher's block stops when the
            gripper stops pushing), and "stays where it is" is what the
            target does without the source. 0 = keep all.
        jump_speed_factor: proposal: a target step longer than this many
            times the target's median speed in D (over steps of 0.5 px or
            more) counts as a jump of its track, like one beyond the
            discovery loss's ``jump_max`` (0 = off). Pixels only matter: a
            learned extractor that loses its object for a frame makes a
            displacement no physical motion of it has.
        proposal: DP-GMM proposal config (Eq. 5), or a tuple with one per
            hierarchy level (the last one serves all deeper levels).
        reward_proposal: reward-object proposal (Sec. IV.A).
        reward_evaluation: the reward object (Sec. IV.A), an
            ``EvaluationConfig`` with ``option_env.reward_source="extrinsic"``:
            when discovery from every source has found no new physical
            object (once per data set D), is the proximity of the newest
            object to another object correlated with changepoints of the
            extrinsic reward? If so, an option set over the top level,
            rewarded by those reward changes, is learned and tested like any
            other (Eq. 8) and joins H as the top level.
            None: no reward stage (Breakout: the ball's options earn the
            reward themselves).
        evaluation: one ``hypejax.evaluation.EvaluationConfig`` per hierarchy
            level being learned (level 1, 2, ...; the last is reused); None =
            that module's default.
        reward_threshold: stop when an option's extrinsic return per episode
            reaches this (Breakout: blocks per game; Pusher: success rate).
        score_envs, score_steps: extrinsic score of each top option: one
            episode per env slot, capped at ``score_steps`` steps (frames
            counted).
        score_greedy: every level acts by argmax when scoring (and in the
            experiments' final test): the Breakout ball option was optimised
            by CMA-ES as an argmax policy over greedy paddle options.
        stop_rule: how "an option earns high extrinsic reward" is decided.
            ``"score"``: hold each new top option for ``score_envs`` episodes
            of ``score_steps`` steps (frames charged to ``score``).
            ``"evaluation"``: read the extrinsic reward that the causal
            test's own rollouts of each confirmed option collected (Eq. 8
            runs pi_k anyway; no extra frames) and stop when a one-sided
            lower confidence bound on its reward per step, times
            ``score_steps``, reaches ``reward_threshold``. The bound treats
            the reward as Poisson counts (``n - stop_z sqrt(n)`` over the
            steps): with ``stop_z`` 1.645 an option whose true rate is at
            the threshold stops the loop in about 5% of tests. The random
            policy's score is then read from the random data D.
        stop_z: the bound's z (see ``stop_rule``).
        frame_budget: stop before a stage once this many env frames are spent.
        max_iterations: most option sets tried (evaluations) in one run.
        max_retries: when every source has been tried since the last
            addition without a new confirmed object, record ``record_frames``
            more frames with the current hierarchy and start discovery again
            from the primitive actions (Alg. 1 repeats until reward), at most
            this many times; 0 = stop there.
        max_stages: stop after this many stages in this call (None = no
            limit). Not part of the config hash: a run stopped by it resumes.
    """

    env_name: str = "Breakout"
    perception: str = "pixels"
    env_overrides: tuple = ()
    random_frames: int = 2000
    hold_mean: float = 9.0
    record_frames: int = 4000
    discovery_primitive: disc.DiscoveryConfig = disc.PADDLE_SEARCH
    discovery_object: disc.DiscoveryConfig = disc.BALL_SEARCH
    mask_size: tuple = (6, 11)
    eps_f1_state: tuple = (0.3, 0.05)
    direction_threshold: float = 0.5
    eps_prox: float = 10.0
    proposal: prop.ProposalConfig = prop.ProposalConfig()
    null_tol: float = 0.0
    jump_speed_factor: float = 0.0
    reward_proposal: prop.RewardProposalConfig = prop.RewardProposalConfig()
    reward_evaluation: Any = None
    evaluation: tuple = (None,)
    reward_threshold: float = 20.0
    score_envs: int = 8
    score_steps: int = 2000
    score_greedy: bool = False
    stop_rule: str = "score"
    stop_z: float = 1.645
    frame_budget: int = 200_000
    max_iterations: int = 6
    max_retries: int = 0
    max_stages: int | None = None

    def __post_init__(self) -> None:
        if self.stop_rule not in STOP_RULES:
            raise ValueError(f"HyPEConfig.stop_rule must be one of {STOP_RULES}, got {self.stop_rule!r}")
        if not (np.isfinite(self.stop_z) and self.stop_z >= 0):
            raise ValueError(f"HyPEConfig.stop_z must be a finite number >= 0, got {self.stop_z!r}")
        if self.perception not in PERCEPTIONS:
            raise ValueError(f"HyPEConfig.perception must be one of {PERCEPTIONS}, got {self.perception!r}")
        for name in ("random_frames", "record_frames", "score_envs", "score_steps", "frame_budget", "max_iterations"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"HyPEConfig.{name} must be a positive int, got {v!r}")
        if not isinstance(self.max_retries, (int, np.integer)) or isinstance(self.max_retries, bool) or self.max_retries < 0:
            raise ValueError(f"HyPEConfig.max_retries must be an int >= 0, got {self.max_retries!r}")
        if self.max_stages is not None and (not isinstance(self.max_stages, int) or self.max_stages < 0):
            raise ValueError(f"HyPEConfig.max_stages must be None or an int >= 0, got {self.max_stages!r}")
        if not (self.hold_mean >= 1):
            raise ValueError(f"HyPEConfig.hold_mean must be >= 1 (steps), got {self.hold_mean!r}")
        if not isinstance(self.evaluation, tuple) or len(self.evaluation) < 1:
            raise ValueError("HyPEConfig.evaluation must be a non-empty tuple (one config per level)")
        props = self.proposal if isinstance(self.proposal, tuple) else (self.proposal,)
        if not props or not all(isinstance(p, prop.ProposalConfig) for p in props):
            raise ValueError("HyPEConfig.proposal must be a ProposalConfig or a non-empty tuple of them (one per level)")
        if len(self.eps_f1_state) != 2:
            raise ValueError(f"HyPEConfig.eps_f1_state must be (primitive, object), got {self.eps_f1_state!r}")
        if not (self.jump_speed_factor >= 0):
            raise ValueError(f"HyPEConfig.jump_speed_factor must be >= 0, got {self.jump_speed_factor!r}")
        if not (self.null_tol >= 0):
            raise ValueError(f"HyPEConfig.null_tol must be >= 0 (px), got {self.null_tol!r}")
        if self.reward_evaluation is not None:
            ev = _evaluation()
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

    def evaluation_for(self, level: int):
        """EvaluationConfig for learning hierarchy level ``level`` (1-based)."""
        cfg = self.evaluation[min(level, len(self.evaluation)) - 1]
        return _evaluation().EvaluationConfig() if cfg is None else cfg

    @staticmethod
    def quick(env: str = "breakout", perception: str | None = None) -> "HyPEConfig":
        """A couple of minutes on a 2-core CPU (small budgets everywhere)."""
        return _preset(env, perception, quick=True)

    @staticmethod
    def full(env: str = "breakout", perception: str | None = None) -> "HyPEConfig":
        """Budgets in the paper's range (tens of minutes to hours on a CPU)."""
        return _preset(env, perception, quick=False)


def _eval_config(env: str, level: int, quick: bool, name: str, eps_prox: float | None = None):
    """EvaluationConfig presets: the perfect-perception pipeline's
    (``evaluation._breakout_defaults`` / ``_pusher_defaults``: level 1 is
    their ``low``, level 2 their ``high``), with smaller budgets for
    ``quick``. Level 1 over primitive actions drops the C factor (a held
    action moves the object every step; C would reward only the first)."""
    ev = _evaluation()
    d = ev._breakout_defaults() if env == "breakout" else ev._pusher_defaults()
    cfg = d.low if level == 1 else d.high
    oenv = cfg.option_env if eps_prox is None else dataclasses.replace(cfg.option_env, eps_prox=eps_prox)
    cfg = dataclasses.replace(cfg, option_env=oenv, name=name)
    if not quick:
        return cfg
    if cfg.learner == "ppo":
        total = min(cfg.ppo.total_timesteps, 4096 if level == 1 else 16_384)
        return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, total_timesteps=total),
                                   eval_envs=4, eval_steps=min(cfg.eval_steps, 100 if level == 1 else 200))
    # CMA-ES: the same policy classes and causal test on half the search budgets.
    ladder = tuple(dataclasses.replace(r, max_frames=r.max_frames // 2) for r in cfg.es_ladder)
    return dataclasses.replace(cfg, es_ladder=ladder)


def _reward_eval_config(quick: bool):
    """The pusher's reward option set (Sec. IV.A): the perfect-perception
    pipeline's (``evaluation._pusher_defaults().reward``); ``quick`` shrinks
    its budget to exercise the stage, not to pass it."""
    cfg = _evaluation()._pusher_defaults().reward
    if not quick:
        return cfg
    return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, total_timesteps=8192, num_envs=8, num_steps=32),
                               eval_envs=4, eval_steps=300)


def _preset(env: str, perception: str | None, quick: bool) -> HyPEConfig:
    env = env.lower()
    if env == "breakout":
        if perception not in (None, "pixels"):
            raise ValueError("Breakout runs from pixels only")
        prim = disc.PADDLE_SEARCH
        obj = disc.BALL_SEARCH
        if quick:
            prim = dataclasses.replace(prim, generations=20, restarts=0, patience=8)
            obj = dataclasses.replace(obj, generations=20, restarts=0, patience=8)
        return HyPEConfig(
            env_name="Breakout",
            perception="pixels",
            env_overrides=(("max_steps_in_episode", 2000 if quick else 20_000),),
            random_frames=1500 if quick else 2000,
            hold_mean=9.0,
            record_frames=3000 if quick else 6000,
            discovery_primitive=prim,
            discovery_object=obj,
            eps_prox=obj.eps_prox,
            # The paddle's extractor is exact to a pixel, and the ball meets
            # the paddle in the rows right above it: a mask taller than the
            # paddle (2 rows) hides the very bounces the ball's discovery and
            # proposal must see.
            mask_size=(3, 9),
            # The ball moves <= 2.3 px a step; an extractor that loses it for a
            # frame "moves" it 5-20 px (seed 8 proposed a (0.7, 9.5) px "effect").
            jump_speed_factor=3.0,
            # Ball bounces are rare: the quick run's few thousand frames give
            # ~25 of them, so its n_DPGMM is below the original's 15-20.
            # Level 2: one ball option, as the paper's. Of the DP-GMM's
            # clusters the one with the highest lift is kept: a bounce off the
            # paddle (the ball turns upward only there) rather than a ball
            # turning at a side wall next to it, or an extractor's jitter.
            proposal=(dataclasses.replace(prop.ProposalConfig(), min_count=8 if quick else 15),
                      dataclasses.replace(prop.ProposalConfig(), min_count=8 if quick else 15,
                                          rank="lift", max_hypotheses=1)),
            evaluation=(_eval_config("breakout", 1, quick, "paddle-level"),
                        _eval_config("breakout", 2, quick, "ball-level", obj.eps_prox)),
            # Blocks per score_steps steps: random play ~1, a tracker 17-29.
            reward_threshold=5.0 if quick else 10.0,
            # Read from the causal test's rollouts of each option (no extra
            # frames), with a 5% one-sided error bound.
            stop_rule="evaluation",
            score_envs=2 if not quick else 4,
            score_greedy=True,
            score_steps=400 if quick else 1000,
            frame_budget=60_000 if quick else 200_000,
            max_iterations=3 if quick else 6,
            # A ball extractor that jitters can fail its option's Eq. (8):
            # more data and a new search usually give a better one.
            max_retries=0 if quick else 2,
        )
    if env == "pusher":
        perception = perception or "state"
        return HyPEConfig(
            env_name="Pusher" if perception == "state" else "Pusher-pixels",
            perception=perception,
            random_frames=1000 if quick else 2000,
            hold_mean=3.0,
            record_frames=2000 if quick else 100_000,
            discovery_primitive=dataclasses.replace(disc.PADDLE_SEARCH, generations=20 if quick else 40),
            discovery_object=dataclasses.replace(disc.BALL_SEARCH, generations=20 if quick else 60),
            eps_f1_state=(0.3, 0.02),
            eps_prox=8.0,
            # Level 2 (the block): the changepoints of a push start see the
            # full 3 px step, but a push that starts mid-step moves the block
            # 1-2 px; a 1.5 px tolerance lets those count towards B_k too
            # (as the pipeline's CHAMP-based clusters do, eps ~1.4 px).
            proposal=(dataclasses.replace(prop.ProposalConfig(), min_count=10 if quick else 15),
                      dataclasses.replace(prop.ProposalConfig(), min_count=10 if quick else 15, eps_floor=1.5)),
            evaluation=(_eval_config("pusher", 1, quick, "level-1"), _eval_config("pusher", 2, quick, "level-2")),
            # The block stops when the gripper stops pushing: that changepoint
            # into rest is no hypothesis (1 px: pushes move it 3 px/step).
            null_tol=1.0,
            reward_evaluation=_reward_eval_config(quick),
            # Success rate: the paper's 90-95%. A single block option held
            # throughout ("push up") already succeeds in ~60% of episodes.
            reward_threshold=0.5 if quick else 0.9,
            score_envs=4 if quick else 32,
            score_steps=300,
            frame_budget=80_000 if quick else 5_000_000,
            max_iterations=3 if quick else 6,
        )
    raise ValueError(f"no preset for env {env!r}; expected 'breakout' or 'pusher'")


def reward_lower_bound(total: Any, steps: Any, z: float) -> np.ndarray:
    """One-sided lower confidence bound on a reward rate per step, treating
    the summed reward as a Poisson count: ``max(n - z sqrt(n), 0) / steps``
    (float64[K] for ``total`` and ``steps`` float[K]; 0 where no step was
    seen). With z = 1.645 a true rate at the bound is overestimated in ~5% of
    draws (normal approximation; conservative for counts above ~10)."""
    n = np.maximum(np.asarray(total, np.float64), 0.0)
    steps = np.asarray(steps, np.float64)
    return np.where(steps > 0, np.maximum(n - z * np.sqrt(n), 0.0) / np.maximum(steps, 1.0), 0.0)


def config_hash(config: HyPEConfig) -> str:
    """SHA-256 (16 hex) of the config's repr, without ``max_stages``."""
    text = repr(dataclasses.replace(config, max_stages=None))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ----------------------------------------------------- masked extractor
@dataclasses.dataclass(frozen=True)
class MaskedExtractor:
    """``fn(params, obs) -> float32[2]``: a discovered CNN that first paints over
    the objects that were masked when it was discovered (Sec. III.A).

    ``masks``: the perception callables of those objects (each
    ``fn(params, obs) -> float[2]``); params ``{"net": cnn, "masks": {"0":
    ..., "1": ...}, "background": [H, W] frame}``. Frozen and hashable, so
    equal extractors share compiled code.
    """

    config: ex.ExtractorConfig = ex.ExtractorConfig()
    masks: tuple = ()
    mask_size: tuple = (6, 11)

    def __call__(self, params: Any, obs: jax.Array) -> jax.Array:
        frame = jnp.asarray(obs)[None]
        if self.masks:
            pts = jnp.stack(
                [jnp.asarray(fn(params["masks"][str(i)], obs), jnp.float32) for i, fn in enumerate(self.masks)]
            )
            frame = ex.mask_objects(frame, pts[None], tuple(self.mask_size), params["background"])
        return ex.apply_extractor(params["net"], frame, self.config)[0]


# ----------------------------------------------- static-structure specs
# Checkpoints hold arrays and JSON, never pickles. Static structure (flax
# modules, frozen dataclasses such as extractor configs) is written as a JSON
# spec naming a class of this project and its fields, and rebuilt only from
# modules of this project.
_ALLOWED_PREFIXES = ("hypejax.", "envs.")


def _to_spec(obj: Any) -> Any:
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, (tuple, list)):
        return {"__tuple__": [_to_spec(o) for o in obj]}
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        fields = {
            f.name: _to_spec(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if f.init and f.name not in ("parent", "name")
        }
        return {"__class__": f"{cls.__module__}:{cls.__qualname__}", "fields": fields}
    raise TypeError(f"cannot write {type(obj).__name__} into a checkpoint spec")


def _from_spec(spec: Any) -> Any:
    if spec is None or isinstance(spec, (bool, int, float, str)):
        return spec
    if isinstance(spec, list):
        return tuple(_from_spec(s) for s in spec)
    if "__tuple__" in spec:
        return tuple(_from_spec(s) for s in spec["__tuple__"])
    mod_name, qual = spec["__class__"].split(":")
    if not mod_name.startswith(_ALLOWED_PREFIXES):
        raise checkpoint.CheckpointError(f"checkpoint names class {spec['__class__']!r} outside this project; refusing")
    obj = importlib.import_module(mod_name)
    for part in qual.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise checkpoint.CheckpointError(f"checkpoint class {spec['__class__']!r} is not a dataclass")
    return obj(**{k: _from_spec(v) for k, v in spec["fields"].items()})


def _perception_spec(p: hi.Perception) -> dict:
    return {"kind": p.kind, "start": p.start, "extractor": _to_spec(p.extractor)}


def _perception_from(spec: dict, params: Any) -> hi.Perception:
    if spec["kind"] != "extractor":
        params = None
    return hi.Perception(kind=spec["kind"], start=spec["start"], extractor=_from_spec(spec["extractor"]), params=params)


def _dictify(tree: Any) -> Any:
    """Tuples/lists -> dicts with string keys, so checkpoint.load(like=None)
    restores exactly this nesting (it returns dicts keyed by path parts)."""
    if isinstance(tree, dict):
        return {str(k): _dictify(v) for k, v in tree.items()}
    if isinstance(tree, (tuple, list)):
        return {str(i): _dictify(v) for i, v in enumerate(tree)}
    if tree is None:
        return {}
    return np.asarray(tree)


def _jaxify(tree: Any) -> Any:
    return jax.tree.map(jnp.asarray, tree)


# ----------------------------------------------------------------- data
def _geometric(key: jax.Array, mean: float) -> jax.Array:
    p = 1.0 / mean
    if p >= 1:
        return jnp.int32(1)
    u = jax.random.uniform(key, minval=1e-7, maxval=1.0)
    return jnp.maximum(1, jnp.ceil(jnp.log(u) / jnp.log1p(-p))).astype(jnp.int32)


def record(
    env: Environment,
    env_params: Any,
    key: jax.Array,
    num_frames: int,
    h: hi.Hierarchy,
    hold_mean: float,
) -> dict[str, np.ndarray]:
    """Play of random top-level options of ``h`` (primitives when empty), each
    held for a Geometric(1/hold_mean) number of steps; a new hold draws a
    different option. One jitted scan; reads only observations (never
    ``true_positions``).

    Returns numpy arrays with leading axis T = ``num_frames``: ``obs`` (the
    observation before action t: [T, 84, 84] frames or [T, D] states),
    ``actions`` int32[T] primitive actions, ``options`` int32[T] top-level
    option held, ``done`` bool[T], ``reward`` float32[T].
    """
    out = _record_jit(env, env_params, key, int(num_frames), h, float(hold_mean))
    return {k: np.asarray(v) for k, v in out.items()}


@partial(jax.jit, static_argnames=("env", "num_frames", "hold_mean"))
def _record_jit(env, env_params, key, num_frames, h, hold_mean):
    # Module level so that equal envs/hierarchy structures reuse one program.
    n_top = h.num_top
    key, k_reset = jax.random.split(key)
    obs, state = env.reset(k_reset, env_params)
    hs = hi.init_hstate(h, obs)

    def body(c, k):
        obs, state, hs, opt, left = c
        k_new, k_first, k_len, k_act, k_step = jax.random.split(k, 5)
        other = jax.random.randint(k_new, (), 1, max(n_top, 2), dtype=jnp.int32)
        first = jax.random.randint(k_first, (), 0, n_top, dtype=jnp.int32)
        new = jnp.where(opt < 0, first, (opt + other) % n_top) if n_top > 1 else jnp.int32(0)
        start = left <= 0
        opt = jnp.where(start, new, opt)
        left = jnp.where(start, _geometric(k_len, hold_mean), left) - 1
        if h.depth:
            a, hs2 = hi.act(k_act, h, hs, obs, opt)
        else:
            a, hs2 = opt, hs
        obs2, state2, r, term, trunc, _ = env.step(k_step, state, a, env_params)
        done = term | trunc
        if h.depth:
            fresh = hi.init_hstate(h, obs2)
            hs2 = jax.tree.map(lambda x, y: jnp.where(done, x, y), fresh, hs2)
        out = dict(obs=obs, actions=jnp.asarray(a, jnp.int32), options=opt, done=done, reward=r)
        return (obs2, state2, hs2, opt, left), out

    c0 = (obs, state, hs, jnp.int32(-1), jnp.int32(0))
    _, out = jax.lax.scan(body, c0, jax.random.split(key, num_frames))
    return out



def _concat(chunks: list[dict]) -> dict[str, np.ndarray]:
    out = {}
    for k in chunks[0]:
        parts = [np.asarray(c[k]) for c in chunks]
        if k == "done":
            # No window or displacement may span the seam between chunks.
            parts = [p.copy() for p in parts]
            for p in parts[:-1]:
                p[-1] = True
        out[k] = np.concatenate(parts)
    return out


def object_positions(perception: hi.Perception, obs: np.ndarray, chunk: int = 256) -> np.ndarray:
    """f32[T, 2] positions of one located object on observations [T, ...]."""
    obs = jnp.asarray(obs)
    T = obs.shape[0]
    pad = (-T) % chunk
    x = jnp.concatenate([obs, jnp.repeat(obs[-1:], pad, axis=0)]) if pad else obs
    x = x.reshape((-1, chunk) + obs.shape[1:])
    out = _positions_jit(perception, x).reshape(-1, 2)[:T]
    return np.asarray(out, np.float32)


def _located(perception: hi.Perception, obs: np.ndarray) -> np.ndarray:
    """float32[T, 2] positions of an object over the observations ``obs``: a
    slice of a state vector, or its extractor run on frames."""
    if perception.kind == "state":
        return np.asarray(obs[:, perception.start:perception.start + 2], np.float32)
    return object_positions(perception, obs)


@jax.jit
def _positions_jit(p: hi.Perception, xs: jax.Array) -> jax.Array:
    return jax.lax.map(lambda xc: jax.vmap(lambda o: hi.locate(p, o, jnp.int32(0)))(xc), xs)


def score_options(
    env: Environment,
    env_params: Any,
    key: jax.Array,
    h: hi.Hierarchy,
    num_envs: int,
    num_steps: int,
    greedy: bool = False,
    random_policy: bool = False,
) -> np.ndarray:
    """Extrinsic return per episode of holding each top option of ``h`` (each
    primitive when ``h`` is empty): f32[num_top]; with ``random_policy`` the
    return of uniformly random primitive actions instead: f32[1].

    Each of ``num_envs`` slots plays one episode (capped at ``num_steps``
    steps; later steps of the slot score nothing). Uses ``num_top * num_envs
    * num_steps`` frames.
    """

    return np.asarray(_score_jit(env, env_params, key, h, int(num_envs), int(num_steps), bool(greedy), bool(random_policy)))


@partial(jax.jit, static_argnames=("env", "num_envs", "num_steps", "greedy", "random_policy"))
def _score_jit(env, env_params, key, h, num_envs, num_steps, greedy, random_policy):
    def one(key, option):
        key, k0 = jax.random.split(key)
        obs, state = env.reset(k0, env_params)
        hs = hi.init_hstate(h, obs)

        def body(c, k):
            obs, state, hs, ret, done = c
            k_act, k_step = jax.random.split(k)
            if random_policy:
                a = jax.random.randint(k_act, (), 0, env.num_actions, dtype=jnp.int32)
            elif h.depth:
                a, hs = hi.act(k_act, h, hs, obs, option, greedy)
            else:
                a = option
            obs, state, r, term, trunc, _ = env.step(k_step, state, a, env_params)
            ret = ret + jnp.where(done, 0.0, r)
            return (obs, state, hs, ret, done | term | trunc), None

        (_, _, _, ret, _), _ = jax.lax.scan(
            body, (obs, state, hs, jnp.float32(0), jnp.bool_(False)), jax.random.split(key, num_steps)
        )
        return ret

    n_top = 1 if random_policy else h.num_top
    keys = jax.random.split(key, n_top * num_envs).reshape(n_top, num_envs, -1)
    opts = jnp.arange(n_top, dtype=jnp.int32)
    f = jax.vmap(lambda ks, o: jax.vmap(lambda k: one(k, o))(ks))
    return f(keys, opts).mean(axis=1)


# --------------------------------------------------------------- result
@dataclasses.dataclass
class HyPEResult:
    """Outcome of :func:`run`.

    hierarchy: the learned :class:`hypejax.hierarchy.Hierarchy`.
    objects: per learned object a dict ``name``, ``source``, ``level``, ``f1``
        and ``perception`` (a :class:`hypejax.hierarchy.Perception`; its
        extractor is the object's phi).
    log: the decisions logged (dicts, also in ``metrics.jsonl``).
    frames: all env frames used by every stage; ``ledger`` per stage name.
    stages: ``[{"name", "frames", "wall_s"}]``; ``curve``: ``[[frames, score]]``
        the best extrinsic score after each scoring; ``score``: the last.
    finished: the loop ended (success, budget, or exhausted), False when
        stopped by ``max_stages``; ``success``: an option reached
        ``reward_threshold``; ``reason``: why it ended.
    data: the final D (numpy: obs, actions, options, done, reward).
    levels: per level of ``hierarchy`` a dict ``name``, ``source``,
        ``target`` (object names; a reward level's target is the object the
        source is brought to) and ``kind`` (``"object"`` or ``"reward"``).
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
    data: dict
    levels: list = dataclasses.field(default_factory=list)


# ------------------------------------------------------------ the loop
class _Loop:
    def __init__(self, env, env_params, config: HyPEConfig, key, run_dir, verbose):
        self.env, self.env_params, self.config = env, env_params, config
        self.key = key
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.verbose = verbose
        self.meta = {
            "config_hash": config_hash(config),
            "env": env.name + ("" if config.perception == "pixels" else "-state"),
            "key": np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key).tolist(),
        }
        # host state (JSON) and arrays
        self.s: dict[str, Any] = {
            "stage": 0, "phase": "random", "source_ptr": 0, "objects": [], "levels": [],
            "candidate": None, "hypotheses": None, "data_stages": [], "ledger": {}, "stages": [],
            "curve": [], "log_lines": 0, "reason": "", "success": False, "finished": False,
            "iterations": 0, "added_since_sweep": False,
        }
        self.hier = hi.hierarchy(env.num_actions)
        self.perceptions: list[hi.Perception] = []
        self.candidate_params: Any = None
        self.hyps: prop.Hypotheses | None = None
        self.data_chunks: list[dict] = []
        self.new_data: dict | None = None
        self.log: list[dict] = []

    # ---------------------------------------------------------- logging
    def emit(self, event: str, **fields: Any) -> None:
        rec = {"stage": self.s["stage"], "event": event, **fields}
        rec = json.loads(json.dumps(rec, default=_json_default))
        self.log.append(rec)
        if self.run_dir is not None:
            with open(self.run_dir / LOG_NAME, "a") as f:
                f.write(json.dumps(rec, sort_keys=True) + "\n")

    def say(self, text: str) -> None:
        if self.verbose:
            print(f"[hype {self.s['stage']:02d}] {text}", flush=True)

    # --------------------------------------------------------- objects
    def sources(self) -> list[tuple[str, hi.Perception]]:
        """BFS order: the primitive actions, then objects in learning order."""
        return [("actions", hi.primitive_actions())] + [
            (o["name"], p) for o, p in zip(self.s["objects"], self.perceptions)
        ]

    @property
    def data(self) -> dict:
        return _concat(self.data_chunks)

    def total_frames(self) -> int:
        return int(sum(self.s["ledger"].values()))

    def charge(self, name: str, frames: int) -> None:
        self.s["ledger"][name] = int(self.s["ledger"].get(name, 0)) + int(frames)

    # ------------------------------------------------------ checkpoints
    def _arrays(self) -> dict:
        arrays = {
            "objects": {str(i): _dictify(p.params) for i, p in enumerate(self.perceptions)},
            "levels": {},
            "candidate": _dictify(self.candidate_params),
            "hyps": {} if self.hyps is None else {
                "means": np.asarray(self.hyps.means), "eps": np.asarray(self.hyps.eps), "counts": np.asarray(self.hyps.counts)},
            "new_data": {} if self.new_data is None else {k: np.asarray(v) for k, v in self.new_data.items()},
        }
        for i, lvl in enumerate(self.hier.levels):
            arrays["levels"][str(i)] = {
                "params": _dictify(lvl.params),
                "means": np.asarray(lvl.hypotheses.means),
                "eps": np.asarray(lvl.hypotheses.eps),
                "counts": np.asarray(lvl.hypotheses.counts),
            }
        return arrays

    def restore(self) -> bool:
        """Load the last finished stage; False when there is none."""
        root = self.run_dir / "stages"
        dirs = sorted(p for p in root.glob("[0-9][0-9]_*") if p.is_dir()) if root.exists() else []
        if not dirs:
            return False
        last = dirs[-1]
        arrays, meta = checkpoint.load(last, expect_metadata={k: self.meta[k] for k in ("config_hash", "env", "key")})
        self.s = meta["state"]
        self.perceptions, self.hier = _rebuild(self.s, arrays, self.env.num_actions)
        cand = arrays.get("candidate", {})
        self.candidate_params = _jaxify(cand) if self.s["candidate"] is not None else None
        hy = arrays.get("hyps", {})
        if self.s["hypotheses"] is not None:
            self.hyps = prop.Hypotheses(
                means=jnp.asarray(hy.get("means", np.zeros((0, 2), np.float32))),
                eps=jnp.asarray(hy.get("eps", np.zeros((0,), np.float32))),
                counts=jnp.asarray(hy.get("counts", np.zeros((0,), np.int32))),
                reason=self.s["hypotheses"]["reason"],
                diagnostics=tuple(tuple(x) for x in self.s["hypotheses"]["diagnostics"]),
            )
        self.data_chunks = []
        for name in self.s["data_stages"]:
            arr, _ = checkpoint.load(root / name, expect_metadata={k: self.meta[k] for k in ("config_hash", "env", "key")})
            self.data_chunks.append({k: np.asarray(v) for k, v in arr["new_data"].items()})
        # The log continues from the position of that stage.
        lines = []
        log_path = self.run_dir / LOG_NAME
        if log_path.exists():
            lines = log_path.read_text().splitlines()[: self.s["log_lines"]]
            log_path.write_text("".join(l + "\n" for l in lines))
        self.log = [json.loads(l) for l in lines]
        # Later stage directories (if any) belong to the abandoned future.
        self.say(f"resumed after stage {last.name} ({self.total_frames()} frames so far)")
        return True

    # ----------------------------------------------------------- stages
    def stage_key(self) -> jax.Array:
        return jax.random.fold_in(self.key, self.s["stage"])

    def finish(self, reason: str, success: bool = False) -> None:
        self.s["phase"] = "done"
        self.s["finished"] = True
        self.s["reason"] = reason
        self.s["success"] = success
        self.emit("finished", reason=reason, success=success, frames=self.total_frames())
        self.say(f"finished: {reason} ({self.total_frames()} frames)")

    def step(self) -> str:
        """Run one stage; returns its name."""
        cfg = self.config
        phase = self.s["phase"]
        if phase in ("discover", "reward", "evaluate", "record") and self.total_frames() >= cfg.frame_budget:
            self.finish(f"frame budget spent ({self.total_frames()} >= {cfg.frame_budget})")
            return "budget"
        return getattr(self, f"_stage_{phase}")()

    def _stage_random(self) -> str:
        cfg = self.config
        t0 = time.perf_counter()
        k_data, k_score = jax.random.split(self.stage_key())
        data = record(self.env, self.env_params, k_data, cfg.random_frames, self.hier, cfg.hold_mean)
        self.new_data = data
        self.data_chunks.append(data)
        self.charge("random_data", cfg.random_frames)
        # The random policy's extrinsic score: the curve's first point.
        if cfg.stop_rule == "evaluation":
            # Read from D itself (random play): no extra frames.
            sc = np.asarray([float(data["reward"].sum()) / cfg.random_frames * cfg.score_steps])
            frames = 0
        else:
            sc = score_options(self.env, self.env_params, k_score, self.hier, cfg.score_envs, cfg.score_steps,
                               random_policy=True)
            frames = cfg.score_envs * cfg.score_steps
            self.charge("score", frames)
        self.s["curve"].append([self.total_frames(), float(sc.mean())])
        self.emit("random_data", frames=cfg.random_frames, hold_mean=cfg.hold_mean,
                  reward_sum=float(data["reward"].sum()), episodes=int(data["done"].sum()),
                  random_score=float(sc.mean()), score_frames=frames)
        unit = "per episode" if cfg.stop_rule == "score" else f"per {cfg.score_steps} steps"
        self.say(f"random data: {cfg.random_frames} frames, random score {sc.mean():.3f} {unit}")
        self.s["phase"] = "discover"
        self.s["source_ptr"] = 0
        return self._done_stage("random", t0, cfg.random_frames + frames)

    def _done_stage(self, name: str, t0: float, frames: int) -> str:
        self.s["stages"].append({"name": name, "frames": int(frames), "wall_s": round(time.perf_counter() - t0, 3)})
        if self.new_data is not None:
            self.s["data_stages"].append(f"{self.s['stage']:02d}_{name}")
        saved_stage = self.s["stage"]
        # The stored state is the state *after* this stage: restore() reads
        # state["stage"] as the next stage to run.
        self.s["stage"] = saved_stage + 1
        self.s["log_lines"] = len(self.log)
        if self.run_dir is not None:
            d = self.run_dir / "stages" / f"{saved_stage:02d}_{name}"
            if d.exists():
                shutil.rmtree(d)
            meta = dict(self.meta, state=self.s, stage_index=saved_stage, stage_name=name)
            checkpoint.save(d, self._arrays(), json.loads(json.dumps(meta, default=_json_default)))
        self.new_data = None
        return name

    def _next_source(self, why: str) -> None:
        """Move object discovery on to the next source in BFS order."""
        self.s["source_ptr"] += 1
        self._clear_candidate()
        if self.s["source_ptr"] >= len(self.sources()):
            if self._wants_reward_stage():
                # Physical objects first (Sec. III.D: objects more directly
                # manipulated are easier to learn about); then the reward.
                self.s["phase"] = "reward"
                return
            self._sources_exhausted(why)
        else:
            self.s["phase"] = "discover"

    def _clear_candidate(self) -> None:
        """Forget the candidate object and its hypotheses (decided on)."""
        self.s["candidate"] = None
        self.candidate_params = None
        self.s["hypotheses"] = None
        self.hyps = None

    def _sources_exhausted(self, why: str) -> None:
        """Every source (and the reward object) tried since the last addition
        without a new confirmed option set: retry with more data, or stop."""
        retries = int(self.s.get("retries", 0))
        self.emit("sources_exhausted", why=why, objects=[o["name"] for o in self.s["objects"]],
                  retries=retries, max_retries=self.config.max_retries)
        if retries < self.config.max_retries:
            # More data can turn a failed discovery or hypothesis around
            # (more interactions, a better extractor): record with the
            # current options and go round again.
            self.s["retries"] = retries + 1
            self.say(f"every source tried without a new object: recording more data "
                     f"(retry {retries + 1} of {self.config.max_retries})")
            self.s["phase"] = "record"
        else:
            self.finish("no source yields a new confirmed object (all sources tried after the last addition)")

    def _stage_discover(self) -> str:
        cfg = self.config
        t0 = time.perf_counter()
        src_name, src_p = self.sources()[self.s["source_ptr"]]
        data = self.data
        learned = [o["name"] for o in self.s["objects"]]
        if cfg.perception == "state":
            res = self._discover_state(src_name, src_p, data)
        else:
            res = self._discover_pixels(src_name, src_p, data)
        found, f1, eps, name = res["found"], res["f1"], res["eps_f1"], res["name"]
        self.emit("discovery", source=src_name, masked=learned, f1=f1, eps_f1=eps, found=found,
                  target=name, wall_s=round(time.perf_counter() - t0, 2), **res.get("extra", {}))
        self.say(f"discovery from {src_name}: F1 {f1:.3f} vs eps_F1 {eps:.3f} -> "
                 + (f"new object {name}" if found else "no new object (Eq. 4)"))
        stage = f"discover_{src_name}"
        if found:
            self.s["candidate"] = {"source": src_name, "name": name, "f1": f1, "perception": res["spec"]}
            self.candidate_params = res["params"]
            self.s["phase"] = "propose"
        else:
            self.emit("abandon", source=src_name, why=f"F1 {f1:.3f} <= eps_F1 {eps:.3f} (Eq. 4)")
            self._next_source("discovery failed")
        return self._done_stage(stage, t0, 0)

    def _state_objects(self) -> list[int]:
        dim = int(np.asarray(self.data_chunks[0]["obs"]).shape[1])
        return list(range(0, dim - 1, 2))

    def _discover_state(self, src_name, src_p, data) -> dict:
        """Perfect perception: the Eq. (4) test over the state slices not yet learned."""
        cfg = self.config
        obs = data["obs"]
        valid = _valid(data["done"])
        taken = {o["perception"]["start"] for o in self.s["objects"]}
        if src_p.kind == "state":
            taken.add(src_p.start)
        eps = cfg.eps_f1_state[0 if src_p.abstract else 1]
        best = {"found": False, "f1": 0.0, "eps_f1": eps, "name": "", "extra": {"candidates": {}}}
        for start in self._state_objects():
            if start in taken:
                continue
            tar = obs[:, start : start + 2].astype(np.float32)
            c, e = self._c_e(src_p, data, tar, valid)
            f1 = float(ia.f1_score(jnp.asarray(c), jnp.asarray(e), 0, jnp.asarray(valid)))
            best["extra"]["candidates"][f"s{start}"] = round(f1, 4)
            if f1 > best["f1"]:
                best.update(f1=f1, name=f"s{start}", spec=_perception_spec(hi.state_slice(start)), params=None)
        best["found"] = best["f1"] > eps
        return best

    def _discover_pixels(self, src_name, src_p, data) -> dict:
        cfg = self.config
        frames = data["obs"]
        dconf = cfg.discovery_primitive if src_p.abstract else cfg.discovery_object
        if src_p.abstract:
            source = jnp.asarray(data["actions"])
        else:
            source = jnp.asarray(object_positions(src_p, frames))
        masks = tuple(p.extractor for p in self.perceptions)
        mask_params = {str(i): p.params for i, p in enumerate(self.perceptions)}
        bg = ex.background_frame(jnp.asarray(frames))
        mask_pos = None
        if self.perceptions:
            mask_pos = jnp.stack([jnp.asarray(object_positions(p, frames)) for p in self.perceptions], axis=1)
        res = disc.discover(
            jnp.asarray(frames), source, dconf, self.stage_key(), done=jnp.asarray(data["done"]),
            mask_positions=mask_pos, mask_size=tuple(cfg.mask_size), background=bg, verbose=False,
        )
        name = f"obj{len(self.s['objects']) + 1}"
        fn = MaskedExtractor(config=dconf.extractor, masks=masks, mask_size=tuple(cfg.mask_size))
        params = {"net": res.params, "masks": mask_params, "background": bg}
        return {
            "found": bool(res.found), "f1": float(res.f1), "eps_f1": dconf.eps_f1, "name": name,
            "spec": _perception_spec(hi.learned(fn, params)), "params": params,
            "extra": {"generations": int(res.best_loss.shape[0]), "loss": float(res.loss)},
        }

    def _c_e(self, src_p, data, tar, valid):
        """Changepoints of the target and eligible times of the source, bool[T]."""
        cfg = self.config
        c = np.asarray(cp.direction_changes(jnp.asarray(tar), cfg.direction_threshold))
        # A changepoint needs frames t-1, t, t+1 in one episode.
        v = valid.copy()
        c = c & v & np.concatenate([[False], v[:-1]]) & np.concatenate([v[1:], [False]])
        if src_p.abstract:
            e = np.asarray(ia.action_eligible(jnp.asarray(data["actions"])))
        else:
            src = _located(src_p, data["obs"])
            e = np.asarray(ia.proximity_eligible(jnp.asarray(src, jnp.float32), jnp.asarray(tar), cfg.eps_prox))
        return c.astype(bool), (e & valid).astype(bool)

    def _candidate_perception(self) -> hi.Perception:
        return _perception_from(self.s["candidate"]["perception"], self.candidate_params)

    def _stage_propose(self) -> str:
        cfg = self.config
        t0 = time.perf_counter()
        cand = self.s["candidate"]
        src_name, src_p = self.sources()[self.s["source_ptr"]]
        tar_p = self._candidate_perception()
        data = self.data
        valid = _valid(data["done"])
        tar = _located(tar_p, data["obs"])
        c, e = self._c_e(src_p, data, tar, valid)
        # Displacements across a reset are not motions: transition t needs valid t+1.
        e = e & np.concatenate([valid[1:], [False]])
        # Nor are jumps longer than the discovery loss's hinge (a respawned
        # ball, a vision failure): Sec. III.B's "spurious changepoints".
        step = np.linalg.norm(np.diff(tar, axis=0, append=tar[-1:]), axis=-1)
        jump_max = (cfg.discovery_primitive if src_p.abstract else cfg.discovery_object).jump_max
        if cfg.jump_speed_factor > 0:
            # A step far beyond the target's own typical speed is a lost or
            # re-found track (an extractor glitch), not a motion.
            moving = step[valid & (step >= 0.5) & (step <= jump_max)]
            if moving.size:
                jump_max = min(jump_max, cfg.jump_speed_factor * float(np.median(moving)))
        # A changepoint is a change between two motions: the step before it
        # must be a motion too (a target the extractor lost and found again
        # "changes" its motion without any interaction).
        prev_step = np.concatenate([[np.inf], step[:-1]])
        motion = valid & np.concatenate([valid[1:], [False]]) & (step <= jump_max) & (prev_step <= jump_max)
        e = e & motion
        if cfg.null_tol > 0 and not src_p.abstract:
            e = e & (step >= cfg.null_tol)
        seed = int(jax.random.randint(self.stage_key(), (), 0, 2**31 - 1))
        hyps = prop.propose(None, tar, c, e, cfg.proposal_for(self.hier.depth + 1), seed, valid=motion)
        if cfg.null_tol > 0 and not src_p.abstract and hyps.num:
            hyps = prop.drop_null(hyps, cfg.null_tol)
        self.hyps = hyps
        self.s["hypotheses"] = {"reason": hyps.reason, "diagnostics": [list(x) for x in hyps.diagnostics]}
        self.emit("proposal", source=src_name, target=cand["name"], num=hyps.num,
                  means=np.asarray(hyps.means).round(3).tolist(), eps=np.asarray(hyps.eps).round(3).tolist(),
                  counts=np.asarray(hyps.counts).tolist(), reason=hyps.reason, diagnostics=dict(hyps.diagnostics))
        self.say(f"proposal {src_name} -> {cand['name']}: {hyps.num} hypotheses "
                 + (str(np.asarray(hyps.means).round(2).tolist()) if hyps.num else f"({hyps.reason})"))
        if hyps.num == 0:
            self.emit("abandon", source=src_name, target=cand["name"], why=f"no hypotheses: {hyps.reason}")
            self._next_source("no hypotheses")
        else:
            self.s["phase"] = "evaluate"
        return self._done_stage(f"propose_{cand['name']}", t0, 0)

    def _sub_hierarchy(self, src_name: str) -> hi.Hierarchy:
        """The levels an option set over ``src_name`` acts through: all levels
        up to (and including) the one that controls the source."""
        if src_name == "actions":
            return hi.hierarchy(self.env.num_actions)
        for i, spec in enumerate(self.s["levels"]):
            if spec["target"] == src_name:
                return hi.hierarchy(self.env.num_actions, tuple(self.hier.levels[: i + 1]))
        return None

    def _stage_evaluate(self) -> str:
        cfg = self.config
        t0 = time.perf_counter()
        cand = self.s["candidate"]
        if cand.get("kind") == "reward":
            return self._evaluate_reward()
        src_name, src_p = self.sources()[self.s["source_ptr"]]
        name = f"evaluate_{cand['name']}"
        sub = self._sub_hierarchy(src_name)
        if sub is None:
            self.emit("abandon", source=src_name, target=cand["name"],
                      why=f"no option set controls {src_name}, so its options cannot be actions")
            self._next_source("source not controlled")
            return self._done_stage(name, t0, 0)
        level = sub.depth + 1
        if level != self.hier.depth + 1:
            # Checked before training: the hierarchy is a chain (hierarchy.py),
            # so such a set could not be added even if confirmed.
            self.emit("abandon", source=src_name, target=cand["name"],
                      why=f"the hierarchy is a chain of depth {self.hier.depth}: an option set over {src_name} "
                          f"(level {level}) cannot join it; not evaluated")
            self.say(f"skip evaluation {src_name} -> {cand['name']}: level {level} cannot join the chain")
            self._next_source("not addable to the chain")
            return self._done_stage(name, t0, 0)
        self.s["iterations"] += 1
        ev = _evaluation()
        econf = cfg.evaluation_for(level)
        tar_p = self._candidate_perception()
        out = ev.learn_option_set(self.stage_key(), self.env, self.env_params, sub, src_p, tar_p, self.hyps, econf)
        frames = int(out.frames)
        self.charge(name, frames)
        causal = out.causal
        confirmed = bool(np.asarray(causal.confirmed))
        self.emit("evaluation", source=src_name, target=cand["name"], level=level, frames=frames,
                  learned=np.asarray(causal.learned).tolist(), random=np.asarray(causal.random).tolist(),
                  diff=np.asarray(causal.diff).tolist(), passed=np.asarray(causal.passed).tolist(),
                  confirmed=confirmed, policy_classes=[dict(r) for r in out.ladder],
                  wall_s=round(time.perf_counter() - t0, 2))
        self.say(f"evaluation {src_name} -> {cand['name']}: diff {np.asarray(causal.diff).round(3).tolist()} "
                 f"-> {'confirmed' if confirmed else 'rejected'} (Eq. 8), {frames} frames")
        score_frames = 0
        if not confirmed:
            self.emit("abandon", source=src_name, target=cand["name"], why="causal test failed (Eq. 8)")
            self._next_source("causal test failed")
        else:
            self.perceptions.append(tar_p)
            self.s["objects"].append({"name": cand["name"], "source": src_name, "level": level,
                                      "f1": cand["f1"], "perception": cand["perception"]})
            score_frames = self._add_level(out, cand["name"], src_name, cand["name"], level)
        if self.s["phase"] != "done" and self.s["iterations"] >= cfg.max_iterations:
            self.finish(f"iteration limit ({cfg.max_iterations} evaluations) reached")
        return self._done_stage(name, t0, frames + score_frames)

    def _add_level(self, out: Any, name: str, src_name: str, tar_name: str, level: int,
                   kind: str = "object") -> int:
        """Put the confirmed option set of the evaluation ``out`` on top of H,
        score its options on the extrinsic reward (``HyPEConfig.stop_rule``)
        and decide: stop on high reward, else record data with the new
        options. Returns the scoring frames (0 with the "evaluation" rule)."""
        option_set = out.option_set
        cfg = self.config
        oset = dataclasses.replace(option_set, name=name)
        self.hier = self.hier.add(oset)
        self.s["levels"].append({
            "name": name, "source": src_name, "target": tar_name, "kind": kind, "num_actions": oset.num_actions,
            "policy": _to_spec(oset.policy),
            "static": {"duration": oset.duration, "interrupt": oset.interrupt, "pos_scale": oset.pos_scale,
                       "vel_scale": oset.vel_scale, "rel_scale": oset.rel_scale, "name": oset.name},
            "hyp_reason": oset.hypotheses.reason,
            "hyp_diag": [list(x) for x in oset.hypotheses.diagnostics],
        })
        # Does an option of the new top level earn high extrinsic reward?
        if cfg.stop_rule == "evaluation":
            keep = np.asarray(out.causal.passed)
            ext, steps = np.asarray(out.extrinsic_learned)[keep], np.asarray(out.steps_learned)[keep]
            sc = ext / np.maximum(steps, 1.0) * cfg.score_steps
            bound = reward_lower_bound(ext, steps, cfg.stop_z) * cfg.score_steps
            score_frames = 0
        else:
            sc = score_options(self.env, self.env_params, jax.random.fold_in(self.stage_key(), 1), self.hier,
                               cfg.score_envs, cfg.score_steps, greedy=cfg.score_greedy)
            bound = sc
            score_frames = self.hier.num_top * cfg.score_envs * cfg.score_steps
            self.charge("score", score_frames)
        best = float(sc.max())
        best_bound = float(bound.max())
        self.s["curve"].append([self.total_frames(), best])
        self.emit("added", object=name, kind=kind, level=level, num_options=oset.num_options,
                  extrinsic_per_option=sc.round(4).tolist(), best=best, threshold=cfg.reward_threshold,
                  score_frames=score_frames, stop_rule=cfg.stop_rule,
                  lower_bound_per_option=np.asarray(bound).round(4).tolist())
        self.say(f"added level {level} ({name}, {oset.num_options} options); extrinsic score "
                 f"per option {sc.round(2).tolist()} (lower bound {np.asarray(bound).round(2).tolist()}) "
                 f"vs threshold {cfg.reward_threshold}")
        self._clear_candidate()
        if best_bound >= cfg.reward_threshold:
            what = "earns extrinsic" if cfg.stop_rule == "score" else "earns extrinsic (lower bound)"
            self.finish(f"option of {name} {what} {best_bound:.3f} >= {cfg.reward_threshold}", True)
        else:
            self.s["phase"] = "record"
        return score_frames

    # ------------------------------------------------- the reward object
    def _top_is_reward(self) -> bool:
        return bool(self.s["levels"]) and self.s["levels"][-1].get("kind") == "reward"

    def _wants_reward_stage(self) -> bool:
        """The reward object (Sec. IV.A) is tried once per data set D (a
        retry's new data gives it another chance) when discovery has found no
        new physical object, if the newest object can be paired with another;
        never on top of a reward level."""
        return (self.config.reward_evaluation is not None and bool(self.s["objects"])
                and not self._top_is_reward()
                and self.s.get("reward_data") != len(self.data_chunks)
                and len(self._reward_partners()) > 0)

    def _reward_partners(self) -> list[tuple[str, dict, Any]]:
        """Objects the newest object may be brought to: (name, perception
        spec, params). Perfect perception: every other slice of the state
        (a resting object, e.g. the pusher's target, is never discovered by
        motion, yet it is an object of the state); pixels: the other learned
        objects."""
        newest = self.s["objects"][-1]
        if self.config.perception == "state":
            return [(f"s{start}", _perception_spec(hi.state_slice(start)), None) for start in self._state_objects()
                    if start != newest["perception"]["start"]]
        return [(o["name"], o["perception"], p.params) for o, p in zip(self.s["objects"][:-1], self.perceptions[:-1])]

    def _stage_reward(self) -> str:
        """Sec. IV.A: is the proximity of the newest object to another object
        correlated with changepoints of the extrinsic reward? Of the pairs
        with a hypothesis, the one with the highest F1 (Eq. 3: reward changes
        while proximate, against all proximate times and all changes) becomes
        the reward candidate: an object that is near the newest one all the
        time (the gripper pushing the block) is proximate at reward changes
        too, but it is not what the reward is about."""
        cfg = self.config
        t0 = time.perf_counter()
        data = self.data
        self.s["reward_data"] = len(self.data_chunks)
        newest = self.s["objects"][-1]
        a = _located(self.perceptions[-1], data["obs"])
        best = None
        for name, spec, params in self._reward_partners():
            b = _located(_perception_from(spec, params), data["obs"])
            h = prop.propose_reward(a, b, data["reward"], cfg.reward_proposal, data["done"])
            diag = dict(h.diagnostics)
            self.emit("reward_proposal", source=newest["name"], target=name, num=h.num,
                      means=np.asarray(h.means).round(3).tolist(), reason=h.reason, diagnostics=diag)
            self.say(f"reward proposal {newest['name']} near {name}: {h.num} hypotheses "
                     + (str(np.asarray(h.means).round(2).tolist()) if h.num else f"({h.reason})"))
            if h.num and (best is None or diag["f1"] > best[3]):
                best = (name, spec, params, diag["f1"], h)
        if best is None:
            self.emit("abandon", source=newest["name"], target="reward",
                      why="no object's proximity is correlated with reward changepoints")
            self._sources_exhausted("no reward hypothesis")
        else:
            name, spec, params, _, h = best
            self.s["candidate"] = {"kind": "reward", "source": newest["name"], "name": "reward", "target": name,
                                   "f1": float(dict(h.diagnostics)["f1"]), "perception": spec}
            self.candidate_params = params
            self.hyps = h
            self.s["hypotheses"] = {"reason": h.reason, "diagnostics": [list(x) for x in h.diagnostics]}
            self.s["phase"] = "evaluate"
        return self._done_stage("propose_reward", t0, 0)

    def _evaluate_reward(self) -> str:
        """Learn and test (Eq. 8) the reward option set: over the top level's
        options, source the newest object, target its partner, rewarded when
        the extrinsic reward changes by p_k while they are proximate."""
        cfg = self.config
        t0 = time.perf_counter()
        cand = self.s["candidate"]
        level = self.hier.depth + 1
        self.s["iterations"] += 1
        ev = _evaluation()
        src_p = self.perceptions[-1]
        tar_p = self._candidate_perception()
        out = ev.learn_option_set(self.stage_key(), self.env, self.env_params, self.hier, src_p, tar_p, self.hyps,
                                  cfg.reward_evaluation)
        frames = int(out.frames)
        self.charge("evaluate_reward", frames)
        causal = out.causal
        confirmed = bool(np.asarray(causal.confirmed))
        self.emit("evaluation", source=cand["source"], target="reward", partner=cand["target"], level=level,
                  frames=frames, learned=np.asarray(causal.learned).tolist(), random=np.asarray(causal.random).tolist(),
                  diff=np.asarray(causal.diff).tolist(), passed=np.asarray(causal.passed).tolist(),
                  confirmed=confirmed, wall_s=round(time.perf_counter() - t0, 2))
        self.say(f"evaluation {cand['source']} -> reward (near {cand['target']}): diff "
                 f"{np.asarray(causal.diff).round(4).tolist()} -> {'confirmed' if confirmed else 'rejected'} "
                 f"(Eq. 8), {frames} frames")
        score_frames = 0
        if not confirmed:
            self.emit("abandon", source=cand["source"], target="reward", why="causal test failed (Eq. 8)")
            self._clear_candidate()
            self._sources_exhausted("reward option set failed the causal test")
        else:
            score_frames = self._add_level(out, "reward", cand["source"], cand["target"], level,
                                           kind="reward")
        if self.s["phase"] != "done" and self.s["iterations"] >= cfg.max_iterations:
            self.finish(f"iteration limit ({cfg.max_iterations} evaluations) reached")
        return self._done_stage("evaluate_reward", t0, frames + score_frames)

    def _stage_record(self) -> str:
        cfg = self.config
        t0 = time.perf_counter()
        data = record(self.env, self.env_params, self.stage_key(), cfg.record_frames, self.hier, cfg.hold_mean)
        self.new_data = data
        self.data_chunks.append(data)
        self.charge("record", cfg.record_frames)
        self.emit("record", frames=cfg.record_frames, level=self.hier.depth, reward_sum=float(data["reward"].sum()),
                  total_data=int(sum(len(c["actions"]) for c in self.data_chunks)))
        self.say(f"recorded {cfg.record_frames} frames with the level-{self.hier.depth} options")
        # Alg. 1 / Sec. III.D: discovery restarts from the primitive actions.
        self.s["source_ptr"] = 0
        self.s["phase"] = "discover"
        return self._done_stage("record", t0, cfg.record_frames)

    def result(self) -> HyPEResult:
        curve = self.s["curve"]
        return HyPEResult(
            hierarchy=self.hier,
            objects=[dict(o, perception=p) for o, p in zip(self.s["objects"], self.perceptions)],
            log=list(self.log),
            frames=self.total_frames(),
            ledger=dict(self.s["ledger"]),
            stages=list(self.s["stages"]),
            curve=[list(c) for c in curve],
            score=float(curve[-1][1]) if curve else float("nan"),
            finished=bool(self.s["finished"]),
            success=bool(self.s["success"]),
            reason=self.s["reason"],
            data=self.data if self.data_chunks else {},
            levels=[{"name": l["name"], "source": l["source"], "target": l["target"], "kind": l.get("kind", "object")}
                    for l in self.s["levels"]],
        )


def _rebuild(s: dict, arrays: dict, num_actions: int) -> tuple[list, hi.Hierarchy]:
    """Objects' perceptions and the hierarchy from a checkpoint's JSON state
    ``s`` and its arrays (specs name only classes of this project)."""
    perceptions = [
        _perception_from(o["perception"], _jaxify(arrays.get("objects", {}).get(str(i), {})))
        for i, o in enumerate(s["objects"])
    ]

    def obj(name: str) -> hi.Perception:
        if name == "actions":
            return hi.primitive_actions()
        for o, p in zip(s["objects"], perceptions):
            if o["name"] == name:
                return p
        if name[:1] == "s" and name[1:].isdigit():
            # A reward level's partner: a slice of the state never discovered.
            return hi.state_slice(int(name[1:]))
        raise checkpoint.CheckpointError(f"checkpoint level refers to unknown object {name!r}")

    h = hi.hierarchy(num_actions)
    for i, spec in enumerate(s["levels"]):
        a = arrays["levels"][str(i)]
        hyps = prop.Hypotheses(
            means=jnp.asarray(a["means"]), eps=jnp.asarray(a["eps"]), counts=jnp.asarray(a["counts"]),
            reason=spec["hyp_reason"], diagnostics=tuple(tuple(x) for x in spec["hyp_diag"]),
        )
        policy = _from_spec(spec["policy"])
        lvl = hi.OptionSet(
            source=obj(spec["source"]), target=obj(spec["target"]), hypotheses=hyps,
            params=_restore_params(a["params"], policy, hyps.num),
            policy=policy, num_actions=spec["num_actions"], **spec["static"],
        )
        h = h.add(lvl)
    return perceptions, h


def load_hierarchy(run_dir: str | Path) -> tuple[hi.Hierarchy, list[dict]]:
    """The hierarchy a run left in ``run_dir/hierarchy`` (written by :func:`run`
    after every call): ``(hierarchy, objects)``, where ``objects`` are dicts
    ``name``, ``source``, ``level``, ``f1`` and ``perception`` (the object's
    extractor as a :class:`hypejax.hierarchy.Perception`). Validated like a
    stage checkpoint; raises ``CheckpointError`` on a missing or corrupted one.
    """
    d = Path(run_dir) / "hierarchy"
    if not d.exists():
        raise checkpoint.CheckpointError(f"no hierarchy checkpoint in {run_dir} (expected {d})")
    arrays, meta = checkpoint.load(d)
    s = meta["state"]
    env_name = meta["env"]
    if env_name.endswith("-state") and env_name not in _registered_envs():
        # The loop's tag for perfect perception ("Pusher-state"), not an env id.
        env_name = env_name[: -len("-state")]
    env, _ = make(env_name)
    perceptions, h = _rebuild(s, arrays, env.num_actions)
    objects = [dict(o, perception=p) for o, p in zip(s["objects"], perceptions)]
    return h, objects


def _registered_envs() -> tuple:
    from envs.core import registered

    return tuple(registered())


def _restore_params(arrays: dict, policy: nn.Module, num_options: int) -> Any:
    """Level params from their nested-dict checkpoint form, checked against a
    fresh init of the policy (same paths and shapes)."""
    like = policy.init(jax.random.PRNGKey(0), jnp.zeros((num_options + 2 * NUM_FEATURES,), jnp.float32))
    flat_like = {"/".join(checkpoint._key_str(k) for k in p): v for p, v in jax.tree_util.tree_flatten_with_path(like)[0]}
    flat_got = {"/".join(checkpoint._key_str(k) for k in p): v for p, v in jax.tree_util.tree_flatten_with_path(arrays)[0]}
    if set(flat_like) != set(flat_got) or any(np.shape(flat_like[k]) != np.shape(flat_got[k]) for k in flat_like):
        raise checkpoint.CheckpointError("a level's policy parameters do not match its policy network")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
    names = ["/".join(checkpoint._key_str(k) for k in p) for p, _ in leaves]
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(flat_got[n]) for n in names])


def _valid(done: np.ndarray) -> np.ndarray:
    """bool[T]: False on the first frame after a reset."""
    v = np.ones(done.shape, bool)
    v[1:] &= ~np.asarray(done, bool)[:-1]
    return v


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.ndarray, jax.Array)):
        return np.asarray(o).tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return str(o)


def run(
    env_name_or_env: str | Environment,
    config: HyPEConfig,
    key: jax.Array,
    run_dir: str | Path | None = None,
    resume: bool = False,
    verbose: bool = True,
) -> HyPEResult:
    """Run (or resume) the HyPE loop.

    Args:
        env_name_or_env: an ``envs.make`` name or an env object (its default
            params, with ``config.env_overrides`` applied).
        config: :class:`HyPEConfig`.
        key: base PRNG key; stage i uses ``fold_in(key, i)``.
        run_dir: where stages, ``metrics.jsonl`` and the final hierarchy go
            (None: nothing is written, no resume).
        resume: continue after the last finished stage in ``run_dir``
            (refused with CheckpointError when it was written by another
            config, env or key). Without it an existing run is overwritten.
        verbose: a progress line per stage.

    Returns:
        :class:`HyPEResult`.
    """
    if not isinstance(config, HyPEConfig):
        raise TypeError(f"config must be a HyPEConfig, got {type(config).__name__}")
    if isinstance(env_name_or_env, str):
        env, env_params = make(env_name_or_env, **dict(config.env_overrides))
    elif isinstance(env_name_or_env, Environment):
        env = env_name_or_env
        env_params = env.default_params
        if config.env_overrides:
            env_params = env_params.replace(**dict(config.env_overrides))
    else:
        raise TypeError(f"env_name_or_env must be an env name or an envs.core.Environment, got {type(env_name_or_env).__name__}")
    want_kind = "state" if config.perception == "state" else "pixels"
    if env.obs_kind != want_kind:
        raise ValueError(f"perception {config.perception!r} needs an env with {want_kind} observations; {env!r} has {env.obs_kind!r}")
    key = jnp.asarray(key)
    loop = _Loop(env, env_params, config, key, run_dir, verbose)
    if loop.run_dir is not None:
        loop.run_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            if not loop.restore():
                loop.say("nothing to resume: starting afresh")
                _clear(loop.run_dir)
        else:
            _clear(loop.run_dir)
    elif resume:
        raise ValueError("resume=True needs a run_dir")
    if not loop.s["finished"] and loop.s["stage"] == 0:
        loop.emit("start", config_hash=loop.meta["config_hash"], env=loop.meta["env"], perception=config.perception)
    ran = 0
    while not loop.s["finished"]:
        if config.max_stages is not None and ran >= config.max_stages:
            loop.say(f"stopped after {ran} stages (max_stages); resume to continue")
            break
        loop.step()
        ran += 1
    result = loop.result()
    if loop.run_dir is not None:
        # A snapshot of H after this call (also when stopped by max_stages).
        _save_final(loop)
    return result


def _clear(run_dir: Path) -> None:
    if (run_dir / "stages").exists():
        shutil.rmtree(run_dir / "stages")
    if (run_dir / LOG_NAME).exists():
        (run_dir / LOG_NAME).unlink()


def _save_final(loop: _Loop) -> None:
    """The learned hierarchy (and objects' extractors) under run_dir/hierarchy."""
    d = loop.run_dir / "hierarchy"
    if d.exists():
        shutil.rmtree(d)
    meta = dict(loop.meta, state=loop.s, stage_index=loop.s["stage"], stage_name="final")
    arrays = loop._arrays()
    arrays["new_data"] = {}
    checkpoint.save(d, arrays, json.loads(json.dumps(meta, default=_json_default)))
