"""The pusher's reward level learned again over a finished run's block options (issue 14).

    python -m benchmarks.reward_level --run runs/pusher/seed5 [--keys 77,78] [--variants preset,hold8,best2]
                                      [--choices 50000] [--episodes 100] [--budget 200000]

A finished run's reward option depends on its block options and on its own
PPO run. This keeps the run's hierarchy below its top level and learns the
top level again, once per key and variant, with
``presets.PUSHER_REWARD_OPTIONS`` changed as the variant says:

* ``preset``: as the loop learns it (re-choose a block option every step);
* ``holdD``: a semi-MDP, each chosen block option held until the step of its
  push (its termination set) or for D steps (``duration`` D,
  ``interrupt``), on ``--choices`` PPO steps;
* ``greedy-below``: the block options run greedily while it learns;
* ``bestN``: N PPO runs of the preset in one vmapped program, the one that
  earns most on shared selection episodes kept (``EvaluationConfig.seeds``);
* ``below``: the top level also sees the gripper, the source of the block
  options it chooses among (``OptionEnvConfig.observe_below``);
* ``kept``: the run's own top level, not learned again;
* ``LABEL:PATH=VALUE[;PATH=VALUE...]``: the preset with each dotted path of
  ``EvaluationConfig`` set to VALUE as ``--set`` reads it (``presets.overlay``),
  e.g. ``lr3e-4:ppo.lr=3e-4`` or ``wide:ppo.num_envs=64;ppo.num_steps=32``.

Each is tested on ``--episodes`` episodes of 300 steps, sampled as
``experiments.pusher`` tests (and greedily, for comparison), on the same
episodes for every variant of a key. Prints one Markdown row per key and
variant: frames to learn, test success, and the share of 3,000 sampled steps
each block option ran.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

import envs
from experiments import cli
from hypejax import evaluation as ev
from hypejax import hierarchy as hi
from hypejax import loop, presets, rollouts


def variant_config(name: str, choices: int, budget: int | None = None) -> ev.EvaluationConfig | None:
    """The reward level's config for variant ``name`` (None: the run's own);
    ``budget`` replaces the preset's PPO steps (per run) of every variant but
    ``holdD``."""
    base = presets.PUSHER_REWARD_OPTIONS
    if budget is not None:
        base = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, total_timesteps=budget))
    if name == "preset":
        return base
    if ":" in name:
        try:
            changes = cli.path_values(name.split(":", 1)[1].split(";"))
        except ValueError as e:
            raise ValueError(f"variant {name!r}: {e}") from None
        return presets.overlay(base, changes)
    if name == "kept":
        return None
    if name == "below":
        return dataclasses.replace(base, option_env=dataclasses.replace(base.option_env, observe_below=True))
    if name == "greedy-below":
        return dataclasses.replace(base, option_env=dataclasses.replace(base.option_env, greedy_below=True))
    if name.startswith("hold") and name[4:].isdigit() and int(name[4:]) >= 1:
        return dataclasses.replace(base, duration=int(name[4:]), interrupt=True,
                                   ppo=dataclasses.replace(base.ppo, total_timesteps=choices))
    if name.startswith("best") and name[4:].isdigit() and int(name[4:]) >= 1:
        return dataclasses.replace(base, seeds=int(name[4:]))
    raise ValueError(f"unknown variant {name!r}: preset, kept, below, greedy-below, holdD, bestN (D, N >= 1) "
                     "or LABEL:PATH=VALUE[;PATH=VALUE...]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a finished pusher run directory (its hierarchy/ folder)")
    ap.add_argument("--keys", default="77,78", help="comma-separated learning keys")
    ap.add_argument("--variants", default="preset,hold8,hold16")
    ap.add_argument("--choices", type=int, default=50_000, help="PPO steps of the holdD variants")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--budget", type=int, default=None,
                    help="PPO steps per run of the preset and bestN variants (default: the preset's)")
    args = ap.parse_args()
    keys = [int(k) for k in args.keys.split(",")]
    cfgs = {v.split(":", 1)[0]: variant_config(v, args.choices, args.budget) for v in args.variants.split(",")}
    run = loop.load_hierarchy(args.run)
    if run.hierarchy.depth < 2:
        raise SystemExit(f"{args.run}: needs a run with a reward level above block options "
                         f"(its hierarchy has {run.hierarchy.depth} levels)")
    env, params = envs.make(run.env, **dict(run.env_overrides))
    below = hi.hierarchy(run.hierarchy.num_primitives, run.hierarchy.levels[:-1])
    top = run.hierarchy.levels[-1]
    names = top.num_options
    print(f"run {args.run}: {below.depth} levels below, the top's {names} option(s) over "
          f"{below.num_top} lower options\n")
    print("| key | variant | train frames | measuring frames (selection, causal test) | test success (sampled) | greedy | use of each lower option |")
    print("|---:|---|---:|---:|---:|---:|---|")
    for key in keys:
        k_test = jax.random.key(10_000 + key)
        for name, cfg in cfgs.items():
            if cfg is None:
                h, frames = run.hierarchy, ("—", "—")
            else:
                res = ev.learn_option_set(jax.random.key(key), env, params, below, top.source, top.target,
                                          top.hypotheses, cfg)
                h, frames = below.add(res.trained), (f"{res.train_frames:,}", f"{res.eval_frames:,}")
                if res.seed_scores:
                    print(f"  {name}: run scores {[round(x, 5) for x in res.seed_scores]}, kept {res.seed_kept}",
                          flush=True)
            sampled = rollouts.score_options(env, params, k_test, h, args.episodes, 300)[0]
            greedy = rollouts.score_options(env, params, k_test, h, args.episodes, 300, greedy=True)[0]
            played = rollouts.play(env, params, jax.random.key(5), h, 0, 3000)
            use = np.bincount(np.asarray(played.choices)[:, -1], minlength=below.num_top) / len(played)
            print(f"| {key} | {name} | {frames[0]} | {frames[1]} | {sampled:.2f} | {greedy:.2f} | "
                  f"{', '.join(f'{u:.2f}' for u in use)} |", flush=True)
            loop.release_compiled()


if __name__ == "__main__":
    main()
