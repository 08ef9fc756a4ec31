"""Presets as data: one place per domain for every configuration HyPE runs with.

Each domain has

* a record of the constants its configs share (:class:`Domain`: the Eq. (2)
  proximity, the random-play hold length, the mask painted over learned
  objects, the "target did not move" tolerance),
* the option-set learners per level (``EvaluationConfig`` literals, shared by
  the loop and the perfect-perception pipeline in ``experiments/``),
* the full loop config (a ``HyPEConfig`` literal) and a small explicit quick
  overlay: dotted paths into it (an integer part indexes a tuple) and the
  values they take in a run of a few minutes.

    from hypejax import presets
    config = presets.full("breakout")          # or presets.quick("pusher", "pixels")
    ale = presets.overlay(config, presets.ALE_BREAKOUT)   # the same loop on Atari Breakout

Measured figures behind the values are in RESULTS.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from hypejax import discovery as disc
from hypejax import proposal as prop
from hypejax.es_policy import ESConfig
from hypejax.evaluation import EvaluationConfig, PolicyClass
from hypejax.option_env import OptionEnvConfig
from hypejax.loop import HyPEConfig
from hypejax.ppo import PPOConfig

__all__ = [
    "Domain",
    "BREAKOUT",
    "PUSHER",
    "ALE_BREAKOUT",
    "BREAKOUT_PADDLE_OPTIONS",
    "BREAKOUT_BALL_OPTIONS",
    "PUSHER_GRIPPER_OPTIONS",
    "PUSHER_BLOCK_OPTIONS",
    "PUSHER_REWARD_OPTIONS",
    "BREAKOUT_LOOP",
    "BREAKOUT_LOOP_QUICK",
    "PUSHER_LOOP",
    "PUSHER_LOOP_QUICK",
    "overlay",
    "full",
    "quick",
]


@dataclasses.dataclass(frozen=True)
class Domain:
    """Constants shared by the configs of one domain.

    Attributes:
        eps_prox: Eq. (2) proximity (px) of an object source: discovery,
            proposal and the option env of options over an object.
        eps_prox_state: the same for the perfect-perception pipeline
            (positions exact to the pixel).
        hold_mean: mean steps a random action / option is held (the
            original's: 9 Breakout, 3 Pusher).
        mask_size: (h, w) px painted over learned objects (Sec. III.A).
        null_tol: px; a target that moved less after an interaction did not
            move (object sources' proposal; 0 = keep all).
    """

    eps_prox: float
    eps_prox_state: float
    hold_mean: float
    mask_size: tuple
    null_tol: float


# The paddle's extractor is exact to a pixel and the ball meets the paddle in
# the rows right above it: a mask taller than the paddle (2 rows) hides the
# very bounces the ball's discovery and proposal must see.
BREAKOUT = Domain(eps_prox=disc.BALL_SEARCH.eps_prox, eps_prox_state=8.0, hold_mean=9.0, mask_size=(3, 9),
                  null_tol=0.0)
# The block stops when the gripper stops pushing: that changepoint into rest
# is no hypothesis (1 px: pushes move it 3 px/step). The mask covers the 8x8
# gripper with a pixel of tracking error each side (a box of s px spans
# (s - 1) / 2 + 0.25 px either side of the centre): rims left visible move
# with the gripper and a search finds them as a "new" object.
PUSHER = Domain(eps_prox=8.0, eps_prox_state=10.0, hold_mean=3.0, mask_size=(11, 11), null_tol=1.0)


# ------------------------------------------------------------ option learners
BREAKOUT_PADDLE_OPTIONS = EvaluationConfig(
    learner="ppo",
    ppo=PPOConfig(num_envs=8, num_steps=32, total_timesteps=4096, lr=3e-3),
    # Primitive source: no C factor (a held action moves the paddle every
    # step; C would reward only the first).
    option_env=OptionEnvConfig(switch_every=10, use_changepoint=False),
    eps_causal=0.1, eval_envs=8, eval_steps=200, name="paddle",
)
# The ball option: CMA-ES over the paddle options, one search per option (the
# original: population 10, an MLP with 64 hidden units). An episode ends when
# the ball is lost, so a candidate's fitness is the bounces it makes before its
# first miss. Policy classes in an Occam order, simplest first: a linear policy
# on the offset along the paddle's directions of motion (read from the paddle
# options' hypotheses), then a linear one on the offset and the ball's
# velocity, then the original MLP on every feature; each on its own budget,
# the first that passes Eq. (8) is kept. Candidates play one short episode
# each on their own start states (common random numbers let one spawn decide
# a whole generation), and bounces are weighted by how centred on the paddle
# they are: only centred ones clear the wall. rel_scale 1 (the offset in px):
# a random linear policy's decision boundary then lies within a few px of
# "ball above the paddle". Paddle options run greedily, as at test time.
BREAKOUT_BALL_OPTIONS = EvaluationConfig(
    learner="es",
    es=ESConfig(population_size=10, num_generations=200, episodes_per_candidate=1, episode_length=200,
                sigma0=1.0, hidden=0, common_random_numbers=False, max_frames=10_000),
    es_ladder=(PolicyClass("controlled", 0, 10_000),
               PolicyClass(("relative", "target_velocity"), 0, 10_000),
               PolicyClass(None, 64, 40_000)),
    es_select="mean", es_fitness="margin",
    option_env=OptionEnvConfig(switch_every=1000, eps_prox=BREAKOUT.eps_prox_state, use_changepoint=True,
                               rel_scale=1.0, greedy_below=True, end_on_life_loss=True),
    eps_causal=0.002, eval_envs=4, eval_steps=1000, name="ball",
)
PUSHER_GRIPPER_OPTIONS = EvaluationConfig(
    learner="ppo",
    ppo=PPOConfig(num_envs=8, num_steps=32, total_timesteps=8192, lr=3e-3),
    option_env=OptionEnvConfig(switch_every=10, use_changepoint=False),
    eps_causal=0.1, eval_envs=8, eval_steps=200, name="gripper",
)
# Block options: rel_scale 10 px makes the gripper-block offset, which decides
# where to go, O(1) for the policy. 400k steps, and a head that fails Eq. (8)
# is learned once more on its own 100k: at 400k a head may never see its first
# push, and without that direction no chooser reaches the target. Twice the
# budget for every head instead costs 400k more frames, and the reward
# options learned over those heads were no better.
# gamma 0.95: options that push at once compose better under a chooser of
# block options. An MLP, not Eq. (7)'s mean embedding: the pooled embedding
# cannot tell the offset row from the position rows when the gripper is next
# to the block, the moment a push is decided. Gripper (8 px) and block (6 px)
# centres are 7 px apart when they touch, and the gripper moves 3 px within
# the step that pushes: eps_prox 10.
PUSHER_BLOCK_OPTIONS = EvaluationConfig(
    learner="ppo",
    ppo=PPOConfig(num_envs=16, num_steps=64, total_timesteps=400_000, lr=1e-3, ent_coef=0.01, gamma=0.95),
    option_env=OptionEnvConfig(switch_every=50, eps_prox=PUSHER.eps_prox_state, use_changepoint=False,
                               rel_scale=10.0),
    eps_causal=0.02, eval_envs=16, eval_steps=300, embed_dim=256, name="block",
    # A head that passes Eq. (8) at under half its siblings' median margin
    # is learned again alone, like a failed one: over a set with such a head
    # the reward level stayed below 0.9 (RESULTS.md). One retry can fail to
    # lift it, hence two rounds.
    network="mlp", mlp_hidden=(128, 128), retry_failed=2, retry_weak=0.5,
)
# The reward option (Sec. IV.A): over the block options, rewarded when the
# extrinsic reward changes by the proposed +1 while the block is near the
# target. gamma 0.995: a success can be ~100 steps of pushes away. An MLP,
# as the block options: which block option to run next is decided by the
# block-target offset, which the pooled mean embedding mixes with the
# positions. PPO stops once its training episodes succeed 62 times in 64
# (the fewest whose one-sided 95% Clopper-Pearson lower bound reaches the
# loop's 0.9) in two windows in a row: tested after every update, one window
# reaches it by luck too, on a policy that then scores 27-28 of 32.
PUSHER_REWARD_OPTIONS = EvaluationConfig(
    learner="ppo",
    ppo=PPOConfig(num_envs=16, num_steps=64, total_timesteps=200_000, lr=1e-3, ent_coef=0.01, gamma=0.995,
                  stop_return=62 / 64, stop_episodes=64, stop_windows=2),
    option_env=OptionEnvConfig(switch_every=300, eps_prox=12.0, rel_scale=10.0, reward_source="extrinsic"),
    eps_causal=0.001, eval_envs=16, eval_steps=600, name="reward",
    network="mlp", mlp_hidden=(128, 128),
)


# --------------------------------------------------------------- loop presets
BREAKOUT_LOOP = HyPEConfig(
    env_name="Breakout",
    perception="pixels",
    env_overrides=(("max_steps_in_episode", 20_000),),
    random_frames=2000,
    hold_mean=BREAKOUT.hold_mean,
    # The original's holds pin ALE Breakout's faster paddle against a wall in
    # ~70% of frames, and the search from the actions finds nothing there.
    retry_holds=(6.0, 4.0, 3.0, 2.0),
    record_frames=6000,
    discovery_primitive=disc.PADDLE_SEARCH,
    discovery_object=disc.BALL_SEARCH,
    eps_prox=BREAKOUT.eps_prox,
    mask_size=BREAKOUT.mask_size,
    # The ball moves <= 2.3 px a step; an extractor that loses it for a frame
    # "moves" it 5-20 px.
    jump_speed_factor=3.0,
    # Level 2: one ball option, as the paper's. Of the DP-GMM's clusters the
    # one with the highest lift is kept: a bounce off the paddle (the ball
    # turns upward only there) rather than a turn at a side wall next to it.
    proposal=(prop.ProposalConfig(min_count=15),
              prop.ProposalConfig(min_count=15, rank="lift", max_hypotheses=1)),
    evaluation=(dataclasses.replace(BREAKOUT_PADDLE_OPTIONS, name="paddle-level"),
                dataclasses.replace(BREAKOUT_BALL_OPTIONS, name="ball-level",
                                    option_env=dataclasses.replace(BREAKOUT_BALL_OPTIONS.option_env,
                                                                   eps_prox=BREAKOUT.eps_prox))),
    # Blocks per score_steps steps: random play ~1, a tracker 17-29; read from
    # the causal test's rollouts of each option with a 5% one-sided bound.
    reward_threshold=10.0,
    stop_rule="evaluation",
    score_envs=2,
    score_greedy=True,
    score_steps=1000,
    frame_budget=200_000,
    max_iterations=6,
    # A ball extractor that jitters can fail its option's Eq. (8): more data
    # and a new search usually give a better one.
    max_retries=2,
)
# Atari Breakout (envs.ale) on the same loop: its frames are bilinear-resized
# from 210x160, so its paddle is 3 rows tall and blurred, and an
# intensity-selective CNN peaks on the dim top row, or up to 4 px above it by
# a bright wall: readouts are refined on the frame's foreground. The clone's
# sprites are sharp and keep the CNN's readout. The ball's square stays
# small: holes of broken bricks are foreground too.
ALE_BREAKOUT = {
    "env_name": "ALE-Breakout",
    # The paddle is 8.4 px wide and blurred into the columns beside it: a
    # 9-px mask leaves rims that move with it, which the ball search finds.
    "mask_size": (3, 11),
    "discovery_primitive.refine": 4,
    "discovery_object.refine": 2,
    # Both CNNs see the foreground: the paddle is dim beside the walls (and
    # half-hidden under the right one), the ball dimmer than the bricks. The
    # score digits change with every point: for the ball, the pixels that
    # are off the scene in a fifth of the frames or more (the digits, the
    # most-hit bricks' holes) are painted over.
    "discovery_primitive.foreground_input": True,
    "discovery_object.foreground_input": True,
    "discovery_object.unsteady": 0.2,
    # The paddle's speeds (lag 1: -12, 0, +12 px/step) come from ~70
    # interactions on the quick preset's D, too few for the DP-GMM's default
    # prior (every cluster as wide as all the points) to keep them apart.
    "proposal.0.prior_std": 1.0,
    "proposal.1.prior_std": 1.0,
    # A speed held across a field crossed in ~6 steps is reached on 15-55%
    # of the steps by the learned options, 5-25% by random ones: the quick
    # overlay's 4 x 100 measuring steps (over 3 options) decided Eq. (8) by
    # noise. 8 x 200 is the full preset's.
    "evaluation.0.eval_envs": 8,
    "evaluation.0.eval_steps": 200,
}
# Ball bounces are rare: the quick run's few thousand frames give ~25 of them,
# so its n_DPGMM is below the full run's 15. CMA-ES: the same policy classes
# and causal test on half the search budgets.
BREAKOUT_LOOP_QUICK = {
    "env_overrides": (("max_steps_in_episode", 2000),),
    "random_frames": 1500,
    "record_frames": 3000,
    "discovery_primitive.generations": 20, "discovery_primitive.restarts": 0, "discovery_primitive.patience": 8,
    "discovery_object.generations": 20, "discovery_object.restarts": 0, "discovery_object.patience": 8,
    "proposal.0.min_count": 8,
    "proposal.1.min_count": 8,
    "evaluation.0.eval_envs": 4, "evaluation.0.eval_steps": 100,
    "evaluation.1.es_ladder": tuple(dataclasses.replace(c, max_frames=c.max_frames // 2)
                                    for c in BREAKOUT_BALL_OPTIONS.es_ladder),
    "reward_threshold": 5.0,
    "score_envs": 4,
    "score_steps": 400,
    "frame_budget": 60_000,
    "max_iterations": 3,
    "max_retries": 0,
}

PUSHER_LOOP = HyPEConfig(
    env_name="Pusher",
    perception="state",
    random_frames=2000,
    hold_mean=PUSHER.hold_mean,
    record_frames=100_000,
    # In 10k chunks, as long as the evidence asks for more: the block's four
    # push directions are all hypotheses after 30-60k frames, the reward's
    # partner after 10k (RESULTS.md).
    record_chunk=10_000,
    discovery_primitive=dataclasses.replace(disc.PADDLE_SEARCH, generations=40),
    discovery_object=dataclasses.replace(disc.BALL_SEARCH, generations=60),
    eps_f1_state=(0.3, 0.02),
    eps_prox=PUSHER.eps_prox,
    mask_size=PUSHER.mask_size,
    # Level 2 (the block): a push that starts mid-step moves the block 1-2 px;
    # a 1.5 px tolerance lets those count towards B_k too.
    proposal=(prop.ProposalConfig(min_count=15), prop.ProposalConfig(min_count=15, eps_floor=1.5)),
    evaluation=(dataclasses.replace(PUSHER_GRIPPER_OPTIONS, name="level-1"),
                dataclasses.replace(PUSHER_BLOCK_OPTIONS, name="level-2")),
    null_tol=PUSHER.null_tol,
    reward_evaluation=PUSHER_REWARD_OPTIONS,
    # Success rate: the paper's 90-95%. A single block option held throughout
    # ("push up") already succeeds in ~60% of episodes. The loop aims at 0.95:
    # stopped at 0.9 on 64 scoring episodes, a level whose rate is ~0.88
    # stops about a third of the time and then tests below 0.9 (RESULTS.md).
    reward_threshold=0.95,
    score_envs=32,
    # Options that cannot succeed (the gripper's, most of the block's) are
    # told apart from a 0.9 one after 4 episodes, not 32: with no success in
    # n the upper bound is 3.0 / n, below 0.9 from n = 4; each leaves the
    # scoring rounds then, and the rest go on.
    score_batch=4,
    # A score that reaches 0.9 on 32 episodes is read on 64 before the loop
    # stops on it: of the seeds that stopped on 29-30 of 32, several tested
    # at 0.82-0.87 (RESULTS.md).
    score_confirm=32,
    score_steps=300,
    frame_budget=5_000_000,
    # gripper, block, reward level twice; block again and the reward level
    # over it twice (relearn_below).
    max_iterations=7,
    # A reward level below 0.9 is learned once more on twice the budget
    # (400k): on four block sets whose first reward option scored 0.53-0.78,
    # the one learned on 400k succeeded in 0.78-0.89 of test episodes.
    max_relearns=1,
    # A near miss (its success rate's upper bound reaches 0.9) is trained
    # further on 200k instead: continued, near misses passed, while tries
    # far below stayed there (RESULTS.md).
    relearn_from="near",
    # Below 0.9 on both tries, the block options set the ceiling (a push
    # head that moves the block the wrong way, or a direction missing):
    # learn the block level once more and the reward level over it.
    relearn_below=1,
    # From pixels the gripper's readout can sit on the centroid of its U,
    # 2.5 px below its box's centre; its (11, 11) mask then leaves its top
    # rows, and the search from it finds them (RESULTS.md, pixel seed 4).
    remnant_retries=2,
)
# The quick pusher shows the whole chain (gripper -> block -> reward) in ~3
# minutes: the full preset's reward level on half its block budget and a
# third of its records. A 30k-frame record holds 60-80 correlated pushes
# (the block's four directions) and ~30 reward changes; 2k frames held 3
# pushes, too few for any hypothesis. On 100k steps the block options were
# too weak for the reward option over them to pass Eq. (8) (0.0014
# successes per step against random's 0.0005, eps 0.001); on 200k it
# passes. The stop score is the full preset's: below it, one block option
# held throughout ("push up") already ends the loop. From pixels the same
# budgets show the same chain in ~25 min, most of it PPO on the CNNs'
# readouts; the old pixel budgets (2k-frame records) never reached the
# reward level.
PUSHER_LOOP_QUICK = {
    "random_frames": 1000,
    # One record: in 10k chunks (30k for the block, 10k for the reward) seed
    # 0's reward level over its 200k-step block options failed Eq. (8).
    "record_frames": 30_000,
    "record_chunk": 0,
    "discovery_primitive.generations": 20,
    "discovery_object.generations": 20,
    "proposal.0.min_count": 10,
    "proposal.1.min_count": 8,
    "evaluation.0.ppo.total_timesteps": 4096, "evaluation.0.eval_envs": 4, "evaluation.0.eval_steps": 100,
    "evaluation.1.ppo.total_timesteps": 200_000,
    "max_relearns": 0,
    "score_envs": 8,
    "frame_budget": 800_000,
    "max_iterations": 3,
}
# The gripper is found from 2,000 random frames in ~15 s, so its search is
# restarted while its F1 is below 0.8: a gripper found at a lower F1 can be
# tracked a pixel or two off, and the block's search from it then finds the
# rims its mask leaves. The search from the gripper finds the block at F1
# ~0.78, and the resting target (which it passes by) at ~0.25: that search is
# restarted below 0.5 (RESULTS.md, pixel seeds 3-5). A CNN's readout of the
# gripper is pulled towards the block it pushes sideways, and its box mask
# then paints over part of the block: each object's readout is matched to
# its appearance within 4 px and its sprite painted over (RESULTS.md, the
# contact diagnostic).
# One record of record_frames: in chunks, each chunk would repeat the CNN
# searches on all of D. The stop score of the pixel tables, 0.9: neither
# change was measured from pixels.
PUSHER_PIXELS = {"env_name": "Pusher-pixels", "perception": "pixels", "record_chunk": 0, "reward_threshold": 0.9,
                 "discovery_primitive.restart_below": 0.8,
                 "discovery_object.restart_below": 0.5,
                 "discovery_primitive.match_radius": 4, "discovery_object.match_radius": 4}

_PRESETS = {"breakout": (BREAKOUT_LOOP, BREAKOUT_LOOP_QUICK), "pusher": (PUSHER_LOOP, PUSHER_LOOP_QUICK)}


def overlay(config: Any, changes: Mapping[str, Any]) -> Any:
    """``config`` (nested frozen dataclasses and tuples) with each dotted path
    of ``changes`` set to its value; an integer part indexes a tuple. An
    unknown path raises ``KeyError`` naming it."""
    for path, value in changes.items():
        config = _set(config, path.split("."), value, path)
    return config


def _set(obj: Any, parts: list[str], value: Any, path: str) -> Any:
    if not parts:
        return value
    head, rest = parts[0], parts[1:]
    if isinstance(obj, tuple):
        if not (head.isdigit() and int(head) < len(obj)):
            raise KeyError(f"preset path {path!r}: {head!r} is not an index of a tuple of {len(obj)}")
        i = int(head)
        return obj[:i] + (_set(obj[i], rest, value, path),) + obj[i + 1:]
    if not (dataclasses.is_dataclass(obj) and head in {f.name for f in dataclasses.fields(obj)}):
        raise KeyError(f"preset path {path!r}: {type(obj).__name__} has no field {head!r}")
    return dataclasses.replace(obj, **{head: _set(getattr(obj, head), rest, value, path)})


def full(env: str = "breakout", perception: str | None = None) -> HyPEConfig:
    """The loop config for ``env`` ("breakout" or "pusher") with budgets in the
    paper's range; ``perception`` "pixels" or "state" (Breakout: pixels only;
    the pusher: state by default)."""
    return _preset(env, perception, quick=False)


def quick(env: str = "breakout", perception: str | None = None) -> HyPEConfig:
    """:func:`full` with the quick overlay: a few minutes on a 2-core CPU (the
    pusher from pixels ~25: the quick state budgets, each object found from
    84x84 frames, so that it shows the same chain)."""
    return _preset(env, perception, quick=True)


def _preset(env: str, perception: str | None, quick: bool) -> HyPEConfig:
    key = str(env).lower()
    if key not in _PRESETS:
        raise ValueError(f"no preset for env {env!r}; expected one of {sorted(_PRESETS)}")
    config, quick_overlay = _PRESETS[key]
    if key == "breakout" and perception not in (None, "pixels"):
        raise ValueError("Breakout runs from pixels only")
    if key == "pusher" and perception not in (None, "state", "pixels"):
        raise ValueError(f"the pusher runs from 'state' or 'pixels', got {perception!r}")
    if quick:
        config = overlay(config, quick_overlay)
    if key == "pusher" and perception == "pixels":
        config = overlay(config, PUSHER_PIXELS)
    return config
