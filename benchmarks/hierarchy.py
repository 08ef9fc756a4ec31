"""Sample efficiency of HyPE with perfect perception (paper Tables I and II).

    python -m benchmarks.hierarchy                      # Breakout, seeds 0-4
    python -m benchmarks.hierarchy --env pusher --seeds 0
    python -m benchmarks.hierarchy --seeds 0,1 --games 4    # quick

Runs :func:`experiments.perfect_perception.learn_breakout_hierarchy` (paddle options by
PPO, then the ball option by CMA-ES over them) or
:func:`experiments.perfect_perception.learn_pusher_hierarchy` (gripper, block and reward
options by PPO) once per seed with the library's defaults and prints a
Markdown table: per stage the environment frames it used (proposal data +
learning + the causal test), whether its options passed Eq. (8), and the
final extrinsic score: Breakout blocks per 5-ball game (games capped at 20k
steps) of the ball option, against random paddle options; Pusher success
rate of the reward option, against random block options. The last rows are
the median over seeds and the paper's figures.

Ground truth enters only as the perfect-perception observation these
pipelines are defined on (the env's state vector), as in the paper's tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time

import jax
import numpy as np

from experiments import cli
from experiments import perfect_perception as pp

PAPER = {
    "breakout": "paddle ~2.5k, HyPE 55.5k frames in all (from pixels); Base CMA-ES 52k; 244 blocks/game",
    "pusher": "gripper ~2k, block ~1.5M, reward ~0.5-1M steps; 90-95% success",
}


def _stage(rep: dict, name: str) -> tuple[int, str]:
    s = rep.get(name)
    if not s:
        return 0, "-"
    frames = int(s.get("data_frames", 0)) + int(s.get("frames", 0))
    passed = f"{s.get('num_confirmed', 0)}/{s.get('num_hypotheses', 0)}"
    return frames, passed


def run(env: str, seeds: list[int], games: int) -> list[dict]:
    rows = []
    for seed in seeds:
        t0 = time.perf_counter()
        if env == "breakout":
            cfg = dataclasses.replace(pp.breakout_config(), games=games)
            h, rep = pp.learn_breakout_hierarchy(jax.random.PRNGKey(seed), cfg, verbose=False)
            stages = ("paddle", "ball")
            x = rep.get("extrinsic", {})
            score = max(x.get("blocks_per_game_options", [float("nan")]))
            base = x.get("blocks_per_game_random", float("nan"))
        else:
            h, rep = pp.learn_pusher_hierarchy(jax.random.PRNGKey(seed), verbose=False)
            stages = ("gripper", "block", "reward")
            x = rep.get("success", {})
            score = x.get("success_rate_option", float("nan"))
            base = x.get("success_rate_random_block_options", float("nan"))
        row = {"seed": seed, "wall_s": time.perf_counter() - t0, "score": score, "random": base}
        total = 0
        for name in stages:
            f, p = _stage(rep, name)
            row[name] = (f, p)
            total += f
        row["total"] = total
        rows.append(row)
        print(f"seed {seed}: {row}", flush=True)
    return rows


def table(env: str, rows: list[dict]) -> str:
    stages = [k for k in rows[0] if k not in ("seed", "wall_s", "score", "random", "total")]
    metric = "blocks / 5-ball game" if env == "breakout" else "success rate"
    head = "| seed | " + " | ".join(f"{s} frames (passed)" for s in stages) + \
        f" | total frames | {metric} | random | wall s |"
    lines = [head, "|" + "---|" * (len(stages) + 5)]
    for r in rows:
        cells = " | ".join(f"{r[s][0]} ({r[s][1]})" for s in stages)
        lines.append(f"| {r['seed']} | {cells} | {r['total']} | {r['score']:.3g} | {r['random']:.3g} | "
                     f"{r['wall_s']:.0f} |")
    med = lambda k: float(np.median([r[k] for r in rows]))
    lines.append(f"| median | " + " | ".join(f"{np.median([r[s][0] for r in rows]):.0f}" for s in stages)
                 + f" | {med('total'):.0f} | {med('score'):.3g} | {med('random'):.3g} | {med('wall_s'):.0f} |")
    lines.append(f"\nPaper: {PAPER[env]}.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", choices=("breakout", "pusher"), default="breakout")
    ap.add_argument("--seeds", type=cli.seed_list, default=(0, 1, 2, 3, 4), metavar="LIST",
                    help="seeds, e.g. 0-4 or 0,2 (default: 0-4)")
    ap.add_argument("--games", type=cli.count(1), default=8, help="Breakout test games per seed")
    args = ap.parse_args(argv)
    seeds = list(args.seeds)
    print(f"# HyPE with perfect perception: {args.env}; {platform.processor() or platform.machine()}, "
          f"{jax.device_count()} device(s), jax {jax.__version__}, {time.strftime('%Y-%m-%d')}")
    out = table(args.env, run(args.env, seeds, args.games))
    print(out)
    return out


if __name__ == "__main__":
    main()
