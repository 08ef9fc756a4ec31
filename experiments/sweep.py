"""PPO hyperparameter sweeps: ``python -m experiments.sweep [--stage STAGE] [--seeds LIST] [--quick] [--out DIR]``.

Sweeps seeds x {lr, ent_coef, clip_eps} of PPO on one learning stage, all
(setting, seed) runs in ONE compiled call (:func:`hypejax.sweep.sweep`,
sharded over the devices when there are several: set
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` on a CPU host).

Stages:

* ``gripper-option``: HyPE's first pusher option set, as an
  :class:`hypejax.option_env.OptionEnv`: source = primitive actions, target =
  the gripper (perfect perception), 5 hypotheses (stay and 3 px up, down,
  left, right per agent step), an ``OptionSetPolicy`` of 5 MLP heads. The
  return is the intrinsic reward of Eq. (6) per 300-step episode.
* ``ppo-pusher`` (the default): flat PPO on the Pusher state (0/1 reward,
  sparse). (``gripper-option`` compiled for over 4 minutes on the shared
  2-core test machine, so it is not the default.)
* ``ppo-breakout-state``: flat PPO on the Breakout state (blocks hit).
* ``ppo-cartpole`` (the default with ``--quick``): flat PPO on gymnax
  CartPole-v1, whose short episodes show learning within a quick budget
  (a pusher episode is longer than the whole quick budget).

Writes to the run directory: ``sweep.md`` (Markdown table: final return mean
and std over seeds per setting, best first), ``sweep.json`` (the rows and the
mean learning curves) and ``sweep.png`` (learning curves).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
from experiments import cli
from experiments.baselines import state_env
from experiments.cli import strict_json
from hypejax import sweep as sw
from hypejax.hierarchy import hierarchy
from hypejax.option_env import OptionEnv, OptionEnvConfig, OptionEnvParams
from hypejax.perception import primitive_actions, state_slice
from hypejax.networks import MLPPolicy, OptionSetPolicy
from hypejax.ppo import PPOConfig, check_finite, make_train
from hypejax.proposal import make_hypotheses

STAGES = ("gripper-option", "ppo-pusher", "ppo-breakout-state", "ppo-cartpole")

# Gripper motions of the pusher (3 sub-steps of 1 px per agent step).
GRIPPER_MOTIONS = [[0, 0], [-3, 0], [3, 0], [0, -3], [0, 3]]


def build_stage(stage: str) -> tuple[Any, Any, Any]:
    """``(env, env_params, network)`` of a sweep stage (see the module doc)."""
    if stage == "gripper-option":
        base, base_params = envs.make("Pusher")
        params = OptionEnvParams(
            base=base_params, hierarchy=hierarchy(base.num_actions),
            source=primitive_actions(), target=state_slice(0),
            hypotheses=make_hypotheses(GRIPPER_MOTIONS, 0.9),
        )
        env = OptionEnv(base, params, OptionEnvConfig(switch_every=50))
        net = OptionSetPolicy(num_options=env.num_options, policy=MLPPolicy(env.num_actions))
        return env, env.default_params, net
    if stage in ("ppo-pusher", "ppo-breakout-state"):

        env, params = state_env("pusher" if stage == "ppo-pusher" else "breakout", 5000)
        return env, params, MLPPolicy(env.num_actions)
    if stage == "ppo-cartpole":
        import gymnax

        env, params = gymnax.make("CartPole-v1")
        return env, params, MLPPolicy(env.num_actions)
    raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")


def default_grid(quick: bool) -> dict[str, list[float]]:
    if quick:
        return {"lr": [3e-4, 1e-3], "ent_coef": [0.0, 0.01], "clip_eps": [0.2]}
    return {"lr": [1e-4, 3e-4, 1e-3], "ent_coef": [0.0, 0.01, 0.05], "clip_eps": [0.1, 0.2, 0.3]}


def default_config(quick: bool, timesteps: int | None = None) -> PPOConfig:
    if quick:
        return PPOConfig(num_envs=4, num_steps=64, total_timesteps=timesteps or 4096,
                         update_epochs=2, num_minibatches=2)
    return PPOConfig(num_envs=8, num_steps=128, total_timesteps=timesteps or 200_000,
                     update_epochs=4, num_minibatches=4)


def run_sweep(stage: str, config: PPOConfig, axes: dict[str, list[float]],
              seeds: tuple[int, ...] | list[int]) -> dict[str, Any]:
    """Run the sweep; returns ``{"rows", "curves", "env_steps", "wall_s", ...}``.

    ``rows`` are :func:`hypejax.sweep.summarize` rows; ``curves[h]`` is the
    mean over seeds of ``mean_return`` per update of setting h (updates in
    which no episode finished are left out of the mean; NaN where no seed had
    one); ``env_steps`` the per-update frame counts of one run. Seed s
    trains with ``PRNGKey(s)``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds: give at least one seed")
    env, env_params, net = build_stage(stage)
    train = make_train(config, env, env_params, net)
    hp = sw.grid(config, **axes)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in seeds])
    t0 = time.perf_counter()
    out = sw.sweep(train, keys, hp)
    jax.block_until_ready(out)
    wall = time.perf_counter() - t0
    check_finite(out, f"sweep {stage}")
    m = jax.tree.map(np.asarray, out.metrics)
    ret = np.where(m["episodes"] > 0, m["mean_return"], np.nan)  # [H, S, U]
    # nanmean without the all-NaN warning: NaN where no seed finished an episode.
    n_ok = np.isfinite(ret).sum(axis=1)
    curves = np.where(n_ok > 0, np.nansum(ret, axis=1) / np.maximum(n_ok, 1), np.nan)
    return {
        "stage": stage,
        "rows": sw.summarize(out, hp, names=list(axes)),
        "curves": curves.tolist(),
        "env_steps": m["env_steps"][0, 0].tolist(),
        "settings": sw.settings(hp, list(axes)),
        "seeds": seeds,
        "runs": int(np.prod(m["episodes"].shape[:2])),
        "devices": len(jax.devices()),
        "wall_s": wall,
    }


def _plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.asarray(res["env_steps"])
    for s, c in zip(res["settings"], res["curves"]):
        label = ", ".join(f"{k}={v:g}" for k, v in s.items())
        ax.plot(x, np.asarray(c, float), label=label)
    ax.set_xlabel("env steps per run")
    ax.set_ylabel("mean episodic return (mean over seeds)")
    ax.set_title(f"PPO sweep: {res['stage']}")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stage", choices=STAGES, default=None,
                    help="the learning stage swept (default: ppo-pusher; ppo-cartpole with --quick)")
    ap.add_argument("--seeds", type=cli.seed_list, default=None, metavar="LIST",
                    help="seeds of every setting, e.g. 0-3 or 0,5 (default: 0-3; 0,1 with --quick)")
    ap.add_argument("--timesteps", type=cli.count(1), default=None,
                    help="env steps per run (default: 200,000; 4,096 with --quick)")
    ap.add_argument("--quick", action="store_true", help="2x2 grid, tiny budget")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: runs/sweep-<stage>)")
    args = ap.parse_args(argv)
    seeds = args.seeds or ((0, 1) if args.quick else (0, 1, 2, 3))
    args.stage = args.stage or ("ppo-cartpole" if args.quick else "ppo-pusher")
    out_dir = args.out or Path("runs") / f"sweep-{args.stage}"
    out_dir.mkdir(parents=True, exist_ok=True)
    res = run_sweep(args.stage, default_config(args.quick, args.timesteps),
                    default_grid(args.quick), seeds)
    table = sw.to_markdown(res["rows"])
    head = (f"PPO sweep on `{args.stage}`: {res['runs']} runs ({len(res['rows'])} settings x "
            f"{len(seeds)} seeds) in one call on {res['devices']} device(s), "
            f"{res['env_steps'][-1]} env steps per run, {res['wall_s']:.1f} s "
            "(compile included). Final return: episode-weighted mean over the "
            "last 5 updates, mean/std over seeds.\n\n")
    (out_dir / "sweep.md").write_text(head + table)
    (out_dir / "sweep.json").write_text(json.dumps(strict_json(res), indent=1, allow_nan=False))
    _plot(res, out_dir / "sweep.png")
    print(head + table)
    print(f"wrote {out_dir}/sweep.md, sweep.json, sweep.png")
    return res


if __name__ == "__main__":
    main()
