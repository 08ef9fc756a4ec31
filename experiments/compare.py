"""Our results next to the paper's Tables I and II: ``python -m experiments.compare [--runs DIR ...] [--out FILE] [--plot FILE]``.

Reads every ``results.json`` under the given run directories (recursively;
default ``runs/``). Schema (shared by experiments/baselines.py and the HyPE
loop; one file per run directory)::

    {"method": str,        # "HyPE", "PPO-pixels", "PPO-state", "Base-CMAES", "Random", ...
     "env": "breakout" | "pusher",
     "seed": int,
     "frames": int,        # all env frames used for learning
     "score": float,       # final test score: Breakout blocks per 5-ball game,
                           # Pusher success rate in [0, 1]
     "score_metric": str,
     "curve": [[frames, score], ...],   # train-time learning curve, frames non-decreasing
     "curve_metric": str,  # optional: the curve's unit when it is not score_metric
                           # (the HyPE loop's own scoring); such a curve is not
                           # compared with the target, the test score is
     "stages": [{"name": str, "frames": int, "wall_s": float}, ...]}   # optional

Table II (Breakout): frames to reach the paper's 244 blocks per game. Ours is
computed from each run's curve: the frames of the first curve point with
score >= 244 (no interpolation); over several runs, the median of the runs
that reached it, with "k/n reached" when not all did; "not reached" shows the
most frames any run used and the best curve score. The final test score
(mean +- std over runs) is shown next to it, since a curve is a train-time
measure (the paper's 244 is a test score).

Table I (Pusher): steps of each HyPE iteration (loop runs: per added level,
every stage since the previous addition, see :func:`iteration_frames`;
otherwise a stage whose name contains "random", "gripper", "block" or
"reward"; mean over runs), and the success rate; baselines are listed with their success rate and
frames. Rows without data say "not run".

Each (method, env, seed) counts once: of copies the finished run with the
most frames is kept, and runs that did not finish (stopped by
``--max-stages``) are left out; both are reported. ``--plot`` draws, per env,
every method's score against frames (log x, as the paper's figures): the
median and range over seeds of each baseline's curve, and each HyPE run's
final test score (its curve is in the loop's own unit) with the median and
range over seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from experiments import cli
from experiments.baselines import validate_results

__all__ = [
    "BREAKOUT_TARGET",
    "PAPER_BREAKOUT",
    "PAPER_PUSHER",
    "load_results",
    "frames_to_reach",
    "breakout_table",
    "pusher_table",
    "compare",
    "plot_runs",
]

BREAKOUT_TARGET = 244.0

# (row, our method names counted in the row, paper frames to reach 244)
PAPER_BREAKOUT: list[tuple[str, tuple[str, ...], str]] = [
    ("Base", ("Base-CMAES",), "52,000"),
    ("HyPE", ("HyPE",), "55,500"),
    ("Rainbow", ("Rainbow",), "~1,000,000"),
    ("A2C & PPO", ("A2C", "PPO-pixels"), ">1,500,000"),
]

# (HyPE stage, paper steps)
PAPER_PUSHER: list[tuple[str, str]] = [
    ("Random", "2,000"),
    ("Gripper", "2,000"),
    ("Block", "1,500,000"),
    ("Reward", "1,000,000"),
]
PAPER_PUSHER_SUCCESS = "90-95%"
NOT_RUN = "not run"


def load_results(dirs: Iterable[Path | str]) -> tuple[list[dict], list[str]]:
    """All valid ``results.json`` under ``dirs`` (recursively, sorted by path).

    Returns ``(results, problems)``: problems are ``"path: why"`` strings for
    files that are not valid results (they are skipped, not fatal).
    """
    results, problems = [], []
    for d in dirs:
        d = Path(d)
        if not d.exists():
            problems.append(f"{d}: no such directory")
            continue
        paths = [d] if d.is_file() else sorted(d.rglob("results.json"))
        for p in paths:
            try:
                res = validate_results(json.loads(p.read_text()))
            except (ValueError, OSError, TypeError, KeyError) as err:  # JSONDecodeError is a ValueError
                problems.append(f"{p}: {err}")
                continue
            res = dict(res, _path=str(p))
            if res.get("finished") is False:
                problems.append(f"{p}: a partial run (it did not finish: {res.get('reason') or 'stopped early'}); left out")
                continue
            results.append(res)
    return _one_per_seed(results, problems), problems


def _one_per_seed(results: list[dict], problems: list[str]) -> list[dict]:
    """One result per (method, env, seed): the run with the most frames."""
    by: dict[tuple, list[dict]] = {}
    for r in results:
        by.setdefault((r["method"], r["env"], r["seed"]), []).append(r)
    out = []
    for (method, env, seed), rs in by.items():
        keep = max(rs, key=lambda r: r["frames"])
        for r in rs:
            if r is not keep:
                problems.append(f"{r['_path']}: another run of {method} on {env} seed {seed}; "
                                f"counted once ({keep['_path']})")
        out.append(keep)
    return sorted(out, key=lambda r: r["_path"])


def frames_to_reach(curve: Sequence[Sequence[float]], target: float) -> int | None:
    """Frames of the first curve point with score >= ``target``, or None."""
    for frames, score in curve:
        if score is not None and np.isfinite(score) and score >= target:
            return int(frames)
    return None


def _int(x: float) -> str:
    return f"{int(round(x)):,}"


def _score(vals: list[float], pct: bool = False) -> str:
    a = np.asarray(vals, float)
    if pct:
        a = 100 * a
    unit = "%" if pct else ""
    if len(a) == 1:
        return f"{a[0]:.1f}{unit}"
    return f"{a.mean():.1f}{unit} +- {a.std():.1f} (n={len(a)})"


def _comparable_curve(r: dict) -> bool:
    return r.get("curve_metric", r["score_metric"]) == r["score_metric"]


def _reach(runs: list[dict], target: float) -> str:
    # A curve in another unit (the loop's scoring) is not the target's: its test score is.
    hits = [frames_to_reach(r["curve"] if _comparable_curve(r) else [[r["frames"], r["score"]]], target)
            for r in runs]
    ok = [h for h in hits if h is not None]
    if not ok:
        best = max((s for r in runs for _, s in (r["curve"] if _comparable_curve(r) else [[0, r["score"]]])
                    if s is not None and np.isfinite(s)), default=float("nan"))
        most = max(r["frames"] for r in runs)
        return f"not reached in {_int(most)} (best {best:.1f})"
    med = _int(float(np.median(ok)))
    return med if len(ok) == len(runs) else f"{med} ({len(ok)}/{len(runs)} reached)"


def _by_method(results: list[dict], env: str) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in results:
        if r["env"] == env:
            out.setdefault(r["method"], []).append(r)
    return out


def breakout_table(results: list[dict], target: float = BREAKOUT_TARGET) -> str:
    """Markdown Table II with our columns (see the module doc)."""
    by = _by_method(results, "breakout")
    lines = [
        f"Table II (Breakout): frames to reach {target:g} blocks per 5-ball game",
        "",
        "| method | paper | ours: frames to reach | ours: final test score | ours: frames used | ours: methods |",
        "|---|---|---|---|---|---|",
    ]
    used = set()
    rows = [(label, methods, paper) for label, methods, paper in PAPER_BREAKOUT]
    rows += [(m, (m,), "-") for m in sorted(by) if not any(m in ms for _, ms, _ in PAPER_BREAKOUT)]
    for label, methods, paper in rows:
        runs = [r for m in methods for r in by.get(m, [])]
        used.update(methods)
        if not runs:
            lines.append(f"| {label} | {paper} | {NOT_RUN} | {NOT_RUN} | - | - |")
            continue
        names = ", ".join(sorted({r["method"] for r in runs}))
        frames = _int(float(np.mean([r["frames"] for r in runs])))
        lines.append(
            f"| {label} | {paper} | {_reach(runs, target)} | "
            f"{_score([r['score'] for r in runs])} | {frames} | {names} |"
        )
    return "\n".join(lines) + "\n"


# The paper's pusher chain, level by level (gripper, block, then the reward).
_PUSHER_LEVEL_ROWS = ("Gripper", "Block")


def iteration_frames(result: dict) -> dict[str, int] | None:
    """Frames of each HyPE iteration of a loop run (``results.json`` with
    ``levels``): the random stage, then per added level every stage since the
    previous level was added, up to its own (last) ``evaluate_<name>`` stage:
    data, discovery, proposal, failed branches, learning, causal test and
    scoring. Rows are named as the paper's Table I (level 1 "Gripper", 2
    "Block", a reward level "Reward"); None without ``levels``."""
    levels = result.get("levels")
    if not levels:
        return None
    stages = result.get("stages") or []
    names = [str(st["name"]) for st in stages]
    close = [None] * len(levels)
    end = len(stages)
    for i in reversed(range(len(levels))):
        want = f"evaluate_{levels[i]['name']}"
        hits = [j for j in range(end) if names[j] == want]
        if not hits:
            return None
        close[i] = end = hits[-1]
    out: dict[str, int] = {}
    start = 0
    for i, lvl in enumerate(levels):
        row = "Reward" if lvl.get("kind") == "reward" else (
            _PUSHER_LEVEL_ROWS[i] if i < len(_PUSHER_LEVEL_ROWS) else f"Level {i + 1}")
        frames = 0
        for j in range(start, close[i] + 1):
            if names[j] == "random":
                out["Random"] = int(stages[j]["frames"])
            else:
                frames += int(stages[j]["frames"])
        out[row] = frames
        start = close[i] + 1
    return out


def _stage_frames(runs: list[dict], stage: str) -> str:
    vals = []
    for r in runs:
        it = iteration_frames(r)
        if it is not None:
            if stage in it:
                vals.append(float(it[stage]))
            continue
        for st in r.get("stages") or []:
            if stage.lower() in str(st["name"]).lower():
                vals.append(float(st["frames"]))
                break
    if not vals:
        return NOT_RUN
    s = _int(float(np.mean(vals)))
    return s if len(vals) == 1 else f"{s} (mean of {len(vals)})"


def pusher_table(results: list[dict]) -> str:
    """Markdown Table I with our columns (see the module doc)."""
    by = _by_method(results, "pusher")
    hype = by.get("HyPE", [])
    lines = [
        "Table I (Pusher): env steps of each HyPE iteration, and success rate",
        "",
        "| row | paper | ours |",
        "|---|---|---|",
    ]
    for stage, paper in PAPER_PUSHER:
        lines.append(f"| HyPE {stage} steps | {paper} | {_stage_frames(hype, stage)} |")
    ours = _score([r["score"] for r in hype], pct=True) if hype else NOT_RUN
    lines.append(f"| HyPE success rate | {PAPER_PUSHER_SUCCESS} | {ours} |")
    paper_base = {"Random": "~1 reward per 10,000 steps",
                  "PPO-state": "A2C/PPO/Rainbow: no better than random after 20M"}
    for m in sorted(set(by) - {"HyPE"} | set(paper_base)):
        runs = by.get(m, [])
        if runs:
            frames = _int(float(np.mean([r["frames"] for r in runs])))
            ours = f"{_score([r['score'] for r in runs], pct=True)} success after {frames} frames"
        else:
            ours = NOT_RUN
        lines.append(f"| {m} success rate | {paper_base.get(m, '-')} | {ours} |")
    return "\n".join(lines) + "\n"


def compare(results: list[dict], problems: Sequence[str] = ()) -> str:
    """Both tables (Markdown), then any skipped files."""
    text = breakout_table(results) + "\n" + pusher_table(results)
    if problems:
        text += "\nSkipped files:\n" + "".join(f"- {p}\n" for p in problems)
    return text


def plot_runs(results: list[dict], path: Path | str, title: str | None = None) -> None:
    """Score against frames (log x) per env: each method's median and range
    over seeds (see the module doc); the paper's HyPE point on Breakout."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs.viz import PALETTE

    envs_ = sorted({r["env"] for r in results})
    if not envs_:
        raise ValueError("plot_runs needs at least one result")
    fig, axes = plt.subplots(1, len(envs_), figsize=(6.5 * len(envs_), 4.2), squeeze=False)
    for ax, env in zip(axes[0], envs_):
        by = _by_method(results, env)
        for i, (method, runs) in enumerate(sorted(by.items())):
            colour = tuple(c / 255 for c in PALETTE[i % len(PALETTE)])
            n = len(runs)
            curves = [np.asarray(r["curve"], float).reshape(-1, 2) for r in runs if _comparable_curve(r)]
            curves = [c for c in curves if len(c)]
            if curves:
                # A point at 0 frames (an evaluation before training) is drawn at the first positive one.
                pos = [f for c in curves for f in c[:, 0] if f > 0]
                lo = min(pos) if pos else 1.0
                curves = [np.column_stack([np.maximum(c[:, 0], lo), c[:, 1]]) for c in curves]
                hi = max(c[-1, 0] for c in curves)
                x = np.geomspace(lo, max(hi, lo * 1.0001), 200)
                # Each run's score as a step function of frames (its last point before x).
                ys = np.stack([np.where(x >= c[0, 0], c[np.clip(np.searchsorted(c[:, 0], x, "right") - 1, 0, None), 1],
                                        np.nan) for c in curves])
                with np.errstate(all="ignore"):
                    med = np.nanmedian(ys, axis=0) if ys.shape[0] > 1 else ys[0]
                ax.plot(x, med, color=colour, label=f"{method} (n={n}, median" + (" and range)" if n > 1 else ")"))
                if len(curves) > 1:
                    ax.fill_between(x, np.nanmin(ys, axis=0), np.nanmax(ys, axis=0), color=colour, alpha=0.2, lw=0)
            else:
                f = np.asarray([max(r["frames"], 1) for r in runs], float)
                sc = np.asarray([r["score"] for r in runs], float)
                ax.plot(f, sc, "o", color=colour, alpha=0.5, ms=4)
                mf, ms = float(np.median(f)), float(np.median(sc))
                ax.errorbar([mf], [ms], xerr=[[mf - f.min()], [f.max() - mf]], yerr=[[ms - sc.min()], [sc.max() - ms]],
                            fmt="*", ms=12, color=colour, capsize=3,
                            label=f"{method}: final test (n={n}; median, range{', each seed' if n > 1 else ''})")
        if env == "breakout":
            ax.plot([55_500], [BREAKOUT_TARGET], "X", color="black", ms=9, label="paper: HyPE 244 at 55.5k")
        ax.set_xscale("log")
        ax.set_xlabel("frames (every env frame used for learning)")
        ax.set_ylabel(next(iter(by.values()))[0]["score_metric"])
        ax.set_title(title or env)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", type=Path, default=[Path("runs")], metavar="DIR",
                    help="run directories, searched recursively for results.json (default: runs)")
    ap.add_argument("--out", type=Path, default=None, help="also write the tables here")
    ap.add_argument("--plot", type=Path, default=None, metavar="FILE",
                    help="also draw score against frames over seeds (median and range) into FILE (.png)")
    args = ap.parse_args(argv)
    results, problems = load_results(args.runs)
    text = compare(results, problems)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    for p in problems:
        print(f"warning: skipped {p}", file=sys.stderr)
    if not results:
        print("no valid results.json found under " + ", ".join(map(str, args.runs)), file=sys.stderr)
        raise SystemExit(1)
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_runs(results, args.plot)
        print(f"wrote {args.plot}")
    return text


if __name__ == "__main__":
    main()
