"""Breakout from pixels with the automatic HyPE loop.

    python -m experiments.breakout [--quick] [--out DIR] [--seed N] [--resume]
                                   [--max-stages K] [--frame-budget F]

Runs :func:`hypejax.loop.run` (random data -> paddle from the primitive
actions -> paddle options -> ball from the paddle -> ball option, each step
decided by the paper's tests) and writes to the run directory:

* ``metrics.jsonl``        every decision of the loop (one JSON object a line),
* ``stages/``              per-stage checkpoints (``--resume`` continues there),
* ``hierarchy/``           the learned hierarchy and extractors (checkpoint),
* ``learning_curve.png``   extrinsic score against frames (log x, as the paper),
* ``objects.png``          the discovered objects marked on sample frames,
* ``policy.gif``           the final policy playing,
* ``results.md``           a results table, ``results.json`` (shared schema).

Ground truth is used here, and only here, AFTER the loop: to grade the learned
extractors against ``env.true_positions`` (section "evaluation against ground
truth" of ``results.md``). The loop itself never reads it.

The test score is blocks hit per 5-ball game (the paper's metric) of the best
top-level option held for a whole game; its frames are test frames and are not
counted in ``frames`` (all env frames the loop used for learning).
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
from envs import viz
from hypejax import data as hdata
from hypejax import loop, perception, presets, rollouts

ENV = "breakout"
SCORE_METRIC = "blocks per 5-ball game"


def parser(description: str, default_out: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small budget (a couple of minutes on a laptop CPU)")
    ap.add_argument("--out", type=Path, default=Path(default_out), help="run directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true", help="continue after the last finished stage in --out")
    ap.add_argument("--max-stages", type=int, default=None, help="stop after this many stages (resume later)")
    ap.add_argument("--frame-budget", type=int, default=None, help="override the preset's frame budget")
    ap.add_argument("--test-games", type=int, default=None, help="games/episodes of the final test")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    return ap


def best_option(result: loop.HyPEResult) -> int:
    """The top option the loop scored highest (0 without a score)."""
    for rec in reversed(result.log):
        if rec.get("event") == "added":
            return int(np.argmax(rec["extrinsic_per_option"]))
    return 0


# ------------------------------------------------ ground-truth grading
def grade_extractors(env_name: str, env_overrides: tuple, result: loop.HyPEResult, key, num_frames: int) -> list[dict]:
    """EVALUATION ONLY: each learned object against the nearest ground-truth
    object (``env.true_positions`` via ``hypejax.data.collect_random``).

    Returns per object: the true object it matches, median error (px) and the
    fraction of frames within 2 px.
    """
    if not any(o["perception"].kind != "state" for o in result.objects):
        return []
    env, params = envs.make(env_name, **dict(env_overrides))
    ds = hdata.collect_random(env, params, key, num_frames)
    rows = []
    for o in result.objects:
        p = o["perception"]
        if p.kind == "state":
            continue
        pred = perception.positions(p, np.asarray(ds.frames))
        best = None
        for name, tp in ds.true_pos.items():
            err = np.linalg.norm(pred - np.asarray(tp), axis=-1)
            cand = (float(np.median(err)), float((err <= 2.0).mean()), name)
            if best is None or cand[0] < best[0]:
                best = cand
        rows.append({"object": o["name"], "source": o["source"], "matches": best[2],
                     "median_error_px": round(best[0], 2), "within_2px": round(best[1], 3)})
    return rows


# ------------------------------------------------------------- artifacts
def plot_curve(result: loop.HyPEResult, path: Path, title: str, ylabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    curve = np.asarray(result.curve, float).reshape(-1, 2)
    if len(curve):
        ax.plot(np.maximum(curve[:, 0], 1), curve[:, 1], "o-", color="maroon", label="HyPE (best option)")
    # Vertical lines at stage ends, as the paper's Fig. 5.
    cum = np.cumsum([s["frames"] for s in result.stages])
    for s, c in zip(result.stages, cum):
        if s["name"].startswith(("evaluate", "record", "random")) and c > 0:
            ax.axvline(c, color="grey", lw=0.5, ls=":")
    ax.set_xscale("log")
    ax.set_xlabel("frames (all env frames used)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_objects_picture(roll: rollouts.Dataset, result: loop.HyPEResult, path: Path, num: int = 8) -> None:
    """Discovered objects (learned extractors, or state slices) marked on
    ``num`` frames of a recording with rendered frames (:func:`hypejax.rollouts.play`)."""
    every = max(1, len(roll.rendered) // num)
    frames = roll.rendered[::every][:num]
    obs = roll.obs[::every][:num]
    pts = []
    for o in result.objects:
        p = o["perception"]
        pts.append(perception.positions(p, obs))
    pts = np.stack(pts, axis=1) if pts else np.full((len(frames), 1, 2), np.nan)
    marked = viz.overlay_points(frames, pts, radius=2)
    viz.frames_to_strip(marked, path, cols=min(num, 4), scale=3)


def write_results(out: Path, method: str, env_key: str, seed: int, result: loop.HyPEResult,
                  test_score: float, test_games: int, score_metric: str, grading: list[dict],
                  wall_s: float) -> dict:
    res = {
        "method": method,
        "env": env_key,
        "seed": int(seed),
        "frames": int(result.frames),
        "score": float(test_score),
        "score_metric": score_metric,
        "curve": [[int(f), float(s)] for f, s in result.curve],
        "stages": [{"name": s["name"], "frames": int(s["frames"]), "wall_s": float(s["wall_s"])} for s in result.stages],
        "levels": [dict(l, num_options=int(lvl.num_options),
                        hypotheses=np.asarray(lvl.hypotheses.means).round(3).tolist())
                   for l, lvl in zip(result.levels, result.hierarchy.levels)],
        "finished": bool(result.finished),
        "reason": str(result.reason or ""),
        "wall_s": round(float(wall_s), 1),
        # Evaluation only (never read by the loop): learned objects vs ground truth.
        "grading": list(grading),
    }
    (out / "results.json").write_text(json.dumps(res, indent=1))
    lines = [
        f"# HyPE on {env_key} (seed {seed})",
        "",
        "| method | env | frames | test score | metric | finished | reason |",
        "|---|---|---|---|---|---|---|",
        f"| {method} | {env_key} | {result.frames} | {test_score:.3f} | {score_metric} ({test_games} test episodes) "
        f"| {result.finished} | {result.reason or 'stopped by --max-stages'} |",
        "",
        "## Frames per stage (ledger)",
        "",
        "| stage | frames | wall s |",
        "|---|---|---|",
    ]
    lines += [f"| {s['name']} | {s['frames']} | {s['wall_s']:.1f} |" for s in result.stages]
    lines += ["", "## Hierarchy", "", "| level | object | source | options | hypotheses (px/step) |", "|---|---|---|---|---|"]
    for i, (lvl, spec) in enumerate(zip(result.hierarchy.levels, result.levels)):
        obj = spec["name"] if spec["kind"] != "reward" else f"reward (near {spec['target']})"
        lines.append(f"| {i + 1} | {obj} | {spec['source']} | {lvl.num_options} | "
                     f"{np.asarray(lvl.hypotheses.means).round(2).tolist()} |")
    if grading:
        lines += ["", "## Evaluation against ground truth (not used by the loop)", "",
                  "| object | source | matches | median error px | within 2 px |", "|---|---|---|---|---|"]
        lines += [f"| {g['object']} | {g['source']} | {g['matches']} | {g['median_error_px']} | {g['within_2px']} |" for g in grading]
    lines += ["", f"Wall time: {wall_s:.1f} s.", ""]
    (out / "results.md").write_text("\n".join(lines))
    return res


def run_experiment(args, env_key: str, method: str, config: loop.HyPEConfig, score_metric: str,
                   test_games: int, test_steps: int, title: str) -> dict:
    """Shared by the Breakout and Pusher entry points."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.max_stages is not None:
        config = dataclasses_replace(config, max_stages=args.max_stages)
    if args.frame_budget is not None:
        config = dataclasses_replace(config, frame_budget=args.frame_budget)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    result = loop.run(config.env_name, config, key, run_dir=out, resume=args.resume, verbose=not args.quiet)
    env, env_params = envs.make(config.env_name, **dict(config.env_overrides))
    k_test, k_gif, k_pic, k_grade = jax.random.split(jax.random.fold_in(key, 10_000), 4)
    # Final test: the best top option held for whole episodes.
    h = result.hierarchy
    opt = best_option(result)
    if h.depth:
        sub = rollouts.score_options(env, env_params, k_test, h, test_games, test_steps, greedy=config.score_greedy)
        test_score = float(sub[opt])
    else:
        test_score = float(rollouts.score_options(env, env_params, k_test, h, test_games, test_steps, random_policy=True)[0])
    roll = rollouts.play(env, env_params, k_gif, h, opt, 200 if args.quick else 600, greedy=config.score_greedy)
    viz.frames_to_gif(roll.rendered, out / "policy.gif")
    write_objects_picture(roll, result, out / "objects.png")
    plot_curve(result, out / "learning_curve.png", title, score_metric)
    grading = grade_extractors(config.env_name, config.env_overrides, result, k_grade, 500)
    res = write_results(out, method, env_key, args.seed, result, test_score, test_games, score_metric,
                        grading, time.perf_counter() - t0)
    if not args.quiet:
        print(f"[{env_key}] {result.reason or 'stopped'}: {result.frames} frames, test score {test_score:.3f} "
              f"({score_metric}); wrote {out}/results.md, results.json, learning_curve.png, objects.png, policy.gif",
              flush=True)
    return res


def dataclasses_replace(obj: Any, **kw: Any) -> Any:
    import dataclasses

    return dataclasses.replace(obj, **kw)


def main(argv: list[str] | None = None) -> dict:
    args = parser(__doc__, "runs/breakout").parse_args(argv)
    config = presets.quick("breakout") if args.quick else presets.full("breakout")
    games = args.test_games or (4 if args.quick else 20)
    steps = 1000 if args.quick else 20_000
    # A game ends after 5 balls or the preset's truncation limit.
    return run_experiment(args, ENV, "HyPE", config, SCORE_METRIC, games, steps, "HyPE on Breakout (pixels)")


if __name__ == "__main__":
    main()
