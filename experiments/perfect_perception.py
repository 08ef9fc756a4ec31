"""HyPE with perfect perception in one call per domain (the paper's pusher setting).

    python -m experiments.perfect_perception {breakout,pusher} [--seed N]

Objects are slices of the env's state vector (``Breakout-state``,
``Pusher``), the order of the chain is fixed (level 1 over the primitive
actions, level 2 over those options; the pusher's reward object third), and
each stage is HyPE's own: random play (:func:`hypejax.rollouts.record`),
CHAMP changepoints and the DP-GMM proposal (:mod:`hypejax.proposal`), option
learning and the causal test (:func:`hypejax.evaluation.learn_option_set`).
It is the reference the automatic loop (:mod:`hypejax.loop`) is compared to:
the same learners, with discovery and the loop's decisions taken out.

Ground truth is used only in the final extrinsic test (the env's reward).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
import envs
from hypejax import changepoints, interactions, presets, rollouts
from hypejax import hierarchy as hier
from hypejax import perception as pe
from hypejax.evaluation import EvaluationConfig, EvaluationResult, learn_option_set
from hypejax.hierarchy import Hierarchy
from hypejax.proposal import (Hypotheses, ProposalConfig, RewardProposalConfig, drop_null, propose,
                              propose_reward)

__all__ = ["PipelineConfig", "breakout_config", "pusher_config", "learn_breakout_hierarchy",
           "learn_pusher_hierarchy", "breakout_game_score", "pusher_success_rate"]


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Budgets of :func:`learn_pusher_hierarchy` / :func:`learn_breakout_hierarchy`.

    Attributes:
      random_frames, random_hold: frames of random play for the first
        proposal, and the mean hold of a random primitive action (steps).
      option_frames, option_hold: frames recorded while random learned
        options run, and their mean hold.
      low, high: evaluation of the options over primitive actions (gripper,
        paddle) and over those options (block, ball).
      low_proposal, high_proposal: DP-GMM settings of the two proposals;
        low_champ, high_champ: CHAMP presets of the two targets' changepoints.
      eps_prox: proximity (px, Eq. 2) for the object-sourced proposal.
      drop_null, null_tol, max_disp: for the object-sourced proposal, ignore
        interactions after which the target moved less than ``null_tol`` px
        (and hypotheses below it: "the target does not move" is what it does
        on its own) or jumped more than ``max_disp`` px (re-placements).
      reward: evaluation of the reward option set (Pusher, Sec. IV.A; None
        skips it); reward_frames: play with random block options for its
        proposal; reward_proposal: a RewardProposalConfig; success_episodes:
        episodes of the final success-rate test.
      game_steps, games: the extrinsic test (Breakout): games of 5 balls, each
        capped at ``game_steps`` steps, and their number.
    """

    random_frames: int = 2000
    random_hold: float = 3.0
    option_frames: int = 20_000
    option_hold: float = 5.0
    low: EvaluationConfig = EvaluationConfig()
    high: EvaluationConfig = EvaluationConfig()
    low_proposal: Any = None
    high_proposal: Any = None
    low_champ: Any = changepoints.PADDLE
    high_champ: Any = changepoints.BALL
    eps_prox: float = 8.0
    drop_null: bool = True
    null_tol: float = 0.5
    max_disp: float = 10.0
    game_steps: int = 20_000
    games: int = 8
    reward: EvaluationConfig | None = None
    reward_frames: int = 50_000
    reward_proposal: Any = None
    success_episodes: int = 64


def pusher_config() -> PipelineConfig:
    """The pusher chain. Random gripper options move the block on only ~1.5% of
    frames, so the block proposal needs ~100k frames for ~80 pushes per
    direction."""
    return PipelineConfig(
        random_frames=2000, random_hold=presets.PUSHER.hold_mean, option_frames=100_000, option_hold=5.0,
        low=presets.PUSHER_GRIPPER_OPTIONS, high=presets.PUSHER_BLOCK_OPTIONS, reward=presets.PUSHER_REWARD_OPTIONS,
        reward_frames=50_000, low_proposal=ProposalConfig(min_count=15),
        high_proposal=ProposalConfig(min_count=30, eps_prox=presets.PUSHER.eps_prox_state),
        eps_prox=presets.PUSHER.eps_prox_state,
    )


def breakout_config() -> PipelineConfig:
    """The Breakout chain. 6k frames of random paddle options give the ball
    proposal ~60 bounces (the loop records as many). One ball option, "bounce
    off the paddle" (the original's): the four bounce velocities (-1|-2, +-1)
    form one cluster whose tolerance covers them all and no descending one."""
    return PipelineConfig(
        random_frames=2000, random_hold=presets.BREAKOUT.hold_mean, option_frames=6000, option_hold=5.0,
        low=presets.BREAKOUT_PADDLE_OPTIONS, high=presets.BREAKOUT_BALL_OPTIONS,
        low_proposal=ProposalConfig(min_count=15),
        high_proposal=ProposalConfig(n_components=1, min_count=10, eps_prox=presets.BREAKOUT.eps_prox_state),
        eps_prox=presets.BREAKOUT.eps_prox_state,
    )


def _propose_stage(data: rollouts.Dataset, tar_slice: int, src_slice: int | None, config: PipelineConfig,
                   level: int) -> Hypotheses:
    """Hypotheses for one target (perfect perception: obs slices): CHAMP
    changepoints of the target at the source's eligible times
    (:func:`hypejax.interactions.eligible_times`: action changes of the
    options one level down, or proximity, Eq. 2)."""
    champ_cfg, prop_cfg = (config.low_champ, config.low_proposal) if level == 1 else (config.high_champ,
                                                                                         config.high_proposal)
    tar = data.obs[:, tar_slice:tar_slice + 2]
    c = np.asarray(changepoints.champ(jnp.asarray(tar), champ_cfg))
    # A transition that ends an episode (or loses a life) jumps to a respawn
    # state: a teleport, not an interaction.
    stays = ~data.done & ~data.life_lost
    if src_slice is None:
        e, src = interactions.eligible_times(stays, actions=data.options), None
    else:
        src = data.obs[:, src_slice:src_slice + 2]
        e = interactions.eligible_times(stays, tar, source=src, eps_prox=config.eps_prox)
    null = config.drop_null and src_slice is not None
    if null:
        # A changepoint after which the target rests ends an effect; jumps
        # beyond max_disp px/step are re-placements (a block pushed off
        # screen, a respawned ball), not motion: left in, they stretch the
        # DP-GMM's clusters over the real displacements.
        step = np.linalg.norm(tar[1:] - tar[:-1], axis=1)
        e = e & np.append((step >= config.null_tol) & (step <= config.max_disp), False)
    hyps = propose(src, tar, c, e, prop_cfg, seed=0)
    return drop_null(hyps, config.null_tol) if null and hyps.num else hyps


def _log(verbose: bool, *a: Any) -> None:
    if verbose:
        print(*a, flush=True)


def _stage_report(hyps: Hypotheses, res: EvaluationResult, data_frames: int, t0: float) -> dict:
    rep = res.summary()
    rep.update(hypotheses=np.asarray(hyps.means).round(3).tolist(), hypothesis_counts=np.asarray(hyps.counts).tolist(),
               proposal_reason=hyps.reason, data_frames=int(data_frames),
               stage_wall_time_s=round(time.perf_counter() - t0, 2), result=res)
    return rep


def _two_stage(key: jax.Array, env_name: str, tar_low: int, tar_high: int, src_high: int, config: PipelineConfig,
               verbose: bool) -> tuple[Hierarchy, dict]:
    env, params = envs.make(env_name)
    k_rand, k_low, k_rec, k_high = jax.random.split(key, 4)
    report: dict[str, Any] = {"env": env_name}
    h = hier.hierarchy(env.num_actions)
    stages = ((k_rand, config.random_frames, config.random_hold, tar_low, None, k_low, config.low),
              (k_rec, config.option_frames, config.option_hold, tar_high, src_high, k_high, config.high))
    for level, (k_data, frames, hold, tar, src, k_learn, econf) in enumerate(stages, start=1):
        t0 = time.perf_counter()
        data = rollouts.record(env, params, k_data, frames, h, hold)
        hyps = _propose_stage(data, tar, src, config, level)
        _log(verbose, f"[{econf.name}] {hyps.num} hypotheses {np.asarray(hyps.means).round(2).tolist()} {hyps.reason}")
        src_p = pe.primitive_actions() if src is None else pe.state_slice(src)
        res = learn_option_set(k_learn, env, params, h, src_p, pe.state_slice(tar), hyps, econf)
        report[econf.name] = _stage_report(hyps, res, frames, t0)
        _log(verbose, f"[{econf.name}]", {k: v for k, v in report[econf.name].items() if k != "result"})
        if res.option_set is None:
            report["stopped"] = res.reason
            return h, report
        h = h.add(res.option_set)
    report["total_frames"] = int(config.random_frames + config.option_frames + report[config.low.name]["frames"]
                                 + report[config.high.name]["frames"])
    return h, report


def learn_pusher_hierarchy(key: jax.Array, config: PipelineConfig | None = None,
                           verbose: bool = True) -> tuple[Hierarchy, dict]:
    """HyPE on the Pusher with perfect perception, in one call.

    Random play -> gripper hypotheses (CHAMP changepoints at action changes)
    -> gripper options by PPO -> play with random gripper options -> block
    hypotheses (changepoints while the gripper is within ``eps_prox``) ->
    block options by PPO over the gripper options -> play with random block
    options -> the reward hypothesis (block-target proximity at changepoints
    of the extrinsic reward, Sec. IV.A) -> a reward option over the block
    options. Returns the hierarchy (up to three levels) and a report: per
    stage the hypotheses, the causal figures, the frames used and the wall
    time; ``total_frames``; and ``success``: the success rate of the reward
    option (greedy and sampled) and of random block options.
    """
    config = config or pusher_config()
    h, report = _two_stage(key, "Pusher", 0, 2, 0, config, verbose)
    if h.depth < 2 or config.reward is None:
        return h, report
    env, params = envs.make("Pusher")
    k_rec, k_learn, k_test = jax.random.split(jax.random.fold_in(key, 3), 3)
    t0 = time.perf_counter()
    data = rollouts.record(env, params, k_rec, config.reward_frames, h, config.option_hold)
    hyps = propose_reward(data.obs[:, 2:4], data.obs[:, 4:6], data.reward,
                          config.reward_proposal or RewardProposalConfig(), data.done)
    name = config.reward.name
    _log(verbose, f"[{name}] {hyps.num} hypotheses {np.asarray(hyps.means).round(2).tolist()} {hyps.reason}"
         f" ({int(data.reward.sum())} rewards in {config.reward_frames} frames)")
    if hyps.num == 0:
        report[name] = {"num_hypotheses": 0, "proposal_reason": hyps.reason, "data_frames": config.reward_frames,
                        "num_confirmed": 0}
        report["stopped"] = hyps.reason
        return h, report
    res = learn_option_set(k_learn, env, params, h, pe.state_slice(2), pe.state_slice(4), hyps, config.reward)
    report[name] = _stage_report(hyps, res, config.reward_frames, t0)
    _log(verbose, f"[{name}]", {k: v for k, v in report[name].items() if k != "result"})
    report["total_frames"] = int(report["total_frames"] + config.reward_frames + report[name]["frames"])
    if res.option_set is None:
        report["stopped"] = res.reason
        return h, report
    h = h.add(res.option_set)
    below = hier.hierarchy(h.num_primitives, h.levels[:2])
    n = config.success_episodes
    report["success"] = {
        "success_rate_option": pusher_success_rate(k_test, h, 0, n),
        "success_rate_option_sampled": pusher_success_rate(k_test, h, 0, n, greedy=False),
        "success_rate_random_block_options": pusher_success_rate(k_test, below, None, n, greedy=False),
        "episodes": n,
    }
    _log(verbose, f"[{name}] success", report["success"])
    return h, report


def pusher_success_rate(key: jax.Array, h: Hierarchy, option: int | None, episodes: int,
                        greedy: bool = True) -> float:
    """Fraction of Pusher episodes (its 300-step limit) in which the block
    reaches the target when the top level of ``h`` runs ``option`` throughout
    (None: a uniformly random top option every step)."""
    env, params = envs.make("Pusher")
    _, won = rollouts.episodes(env, params, key, h, episodes, None, greedy, random_policy=option is None)
    return float(won[0 if option is None else option].mean())


def breakout_game_score(key: jax.Array, h: Hierarchy, option: int | None, games: int, steps: int,
                        greedy: bool = True) -> float:
    """Mean blocks hit per 5-ball game of Breakout-state when the top level of
    ``h`` runs ``option`` throughout (None: a uniformly random top option every
    step); games capped at ``steps`` steps."""
    env, params = envs.make("Breakout-state")
    ret, _ = rollouts.episodes(env, params, key, h, games, steps, greedy, random_policy=option is None)
    return float(ret[0 if option is None else option].mean())


def learn_breakout_hierarchy(key: jax.Array, config: PipelineConfig | None = None,
                             verbose: bool = True) -> tuple[Hierarchy, dict]:
    """HyPE on Breakout with perfect perception (``Breakout-state``), in one call.

    Random play -> paddle hypotheses -> paddle options by PPO -> play with
    random paddle options -> ball hypotheses (ball changepoints while the
    paddle is within ``eps_prox``) -> ball options by CMA-ES over the paddle
    options. The report has the stages' figures as
    :func:`learn_pusher_hierarchy` and ``extrinsic``: blocks per 5-ball game
    of each confirmed ball option and of random paddle options.
    """
    config = config or breakout_config()
    h, report = _two_stage(key, "Breakout-state", 0, 2, 0, config, verbose)
    if h.depth == 2:
        k_game = jax.random.fold_in(key, 7)
        t0 = time.perf_counter()
        env, params = envs.make("Breakout-state")
        # Ball options run greedily, as CMA-ES trained them; the random
        # baseline samples random paddle options and their policies.
        ret, _ = rollouts.episodes(env, params, k_game, h, config.games, config.game_steps, greedy=True)
        below = hier.hierarchy(h.num_primitives, h.levels[:1])
        rnd = breakout_game_score(k_game, below, None, config.games, config.game_steps, greedy=False)
        report["extrinsic"] = {
            "blocks_per_game_options": ret.mean(axis=1).tolist(), "blocks_per_game_random": rnd,
            "games": config.games, "max_steps_per_game": config.game_steps,
            "wall_time_s": round(time.perf_counter() - t0, 2),
        }
        _log(verbose, "[extrinsic]", report["extrinsic"])
    return h, report


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("env", choices=("breakout", "pusher"))
    ap.add_argument("--seed", type=cli.count(0), default=0, help="PRNG seed (default: 0)")
    args = ap.parse_args(argv)
    learn = learn_breakout_hierarchy if args.env == "breakout" else learn_pusher_hierarchy
    _, report = learn(jax.random.PRNGKey(args.seed))
    summary = {k: ({kk: vv for kk, vv in v.items() if kk != "result"} if isinstance(v, dict) else v)
               for k, v in report.items()}
    print(json.dumps(summary, indent=1, default=str))
    return summary


if __name__ == "__main__":
    main()
