"""Breakout from pixels with the automatic HyPE loop.

    python -m experiments.breakout [--quick] [--env {clone,ale}] [--seed N | --seeds LIST] [--out DIR] [--resume | --overwrite]
                                   [--set PATH=VALUE ...] [--max-stages K] [--frame-budget F]
                                   [--test-games G] [--print-config] [--quiet]

Runs :func:`hypejax.loop.run` (random data -> paddle from the primitive
actions -> paddle options -> ball from the paddle -> ball option, each step
decided by the paper's tests) and writes to the run directory:

* ``config.txt``           the configuration the run started with (``--set`` included)
                           and its hash,
* ``metrics.jsonl``        every decision of the loop (one JSON object a line),
* ``curves/NN_stage.npz``  the inner learning curves of each stage (CMA-ES loss and
                           F1 per generation, PPO / CMA-ES metrics per update),
* ``stages/``              per-stage checkpoints (``--resume`` continues there),
* ``hierarchy/``           the learned hierarchy and extractors (checkpoint),
* ``learning_curve.png``   the loop's score per added level and the final test score
                           against frames (log x, as the paper),
* ``objects.png``          the discovered objects marked on sample frames,
* ``policy.gif``           the final policy playing, the tracked objects marked and, top
                           left, the option each level holds (a row per level, the top
                           level first, the primitive action last),
* ``results.md``           a results table, ``results.json`` (shared schema; ``test``
                           records how the test score was measured, which
                           ``hypejax.load_policy`` reads).

With ``--seeds`` each seed runs in a fresh process into ``OUT/seed<N>`` and ``OUT/seeds.md``,
``seeds.json`` and ``seeds.png`` give every seed's frames and test score,
their median and range.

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
import multiprocessing
import sys
import time
from pathlib import Path
from typing import Any

import jax
import matplotlib
import numpy as np
from tqdm.auto import tqdm

import envs
from envs import viz
from hypejax import data as hdata
from experiments import cli
from experiments.cli import strict_json
from hypejax import loop, perception, presets, rollouts, runs

ENV = "breakout"
SCORE_METRIC = "blocks per 5-ball game"


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action: argparse.Action) -> str:
        # A default worth showing: not a switch's False, not an unset None, not one the help gives.
        text = action.help or ""
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or d == [] or "default" in text:
            return text
        return super()._get_help_string(action)


def _preset_budgets(env_key: str) -> str:
    try:
        full, quick = presets.full(env_key).frame_budget, presets.quick(env_key).frame_budget
    except (KeyError, ValueError, TypeError):
        return ""
    return f"{full:,}; {quick:,} with --quick"


def parser(description: str, env_key: str) -> argparse.ArgumentParser:
    """The command line shared by the HyPE experiments (``env_key`` names the
    default run directory ``runs/<env_key>[-quick]-seed<N>``)."""
    ap = argparse.ArgumentParser(description=cli.plain(description), formatter_class=_Help)
    ap.add_argument("--quick", action="store_true", help="small budgets: 1-7 minutes on a 2-core CPU (the pusher from pixels: ~25)")
    seeds = ap.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=cli.count(0), default=0, help="base PRNG seed of the run")
    seeds.add_argument("--seeds", type=cli.seed_list, default=None, metavar="LIST",
                       help="run these seeds one after the other (e.g. 0-4 or 0,2,7), each in a fresh process into "
                            "OUT/seed<N>, and write OUT/seeds.md, seeds.json and seeds.png over them "
                            f"(default OUT: runs/{env_key}[-quick]-seeds)")
    ap.add_argument("--out", type=Path, default=None,
                    help=f"run directory (default: runs/{env_key}[-quick]-seed<N>)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue the run in --out after its last complete stage")
    mode.add_argument("--overwrite", action="store_true", help="replace the run in --out (it is deleted)")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                    help="set a field of the preset, a dotted path into loop.HyPEConfig (an integer indexes a "
                         "tuple), e.g. --set evaluation.1.es.population_size=12; VALUE is a Python literal "
                         "(a bare word is a string); repeatable")
    ap.add_argument("--max-stages", type=cli.count(0), default=None, help="stop after this many stages (resume later)")
    budgets = _preset_budgets(env_key)
    ap.add_argument("--frame-budget", type=cli.count(1), default=None,
                    help="frames the loop may use, instead of the preset's" + (f" (default: {budgets})" if budgets else ""))
    ap.add_argument("--test-games", type=cli.count(1), default=None, help="games/episodes of the final test")
    ap.add_argument("--print-config", action="store_true", help="print the config the run would use and exit")
    ap.add_argument("--quiet", action="store_true", help="no progress on the terminal (metrics.jsonl is still written)")
    ap.add_argument("--baselines", type=Path, default=Path("runs/baselines"), metavar="DIR",
                    help="draw the test scores of the baseline runs under DIR (experiments.baselines) on "
                         "learning_curve.png (default: runs/baselines; nothing when absent)")
    cache = ap.add_mutually_exclusive_group()
    cache.add_argument("--xla-cache", type=Path, default=None, metavar="DIR",
                       help="keep the compiled XLA programs in DIR and load them from there instead of "
                            "compiling them again, for every seed after the first and on a resume "
                            f"('none': no cache; default: ${runs.XLA_CACHE_ENV}, else ~/.cache/hypejax/xla)")
    cache.add_argument("--no-xla-cache", action="store_true", help="compile every program (no --xla-cache)")
    ap.add_argument("--tensorboard", action="store_true",
                    help="also write TensorBoard event files of the run into OUT/tensorboard "
                         "(needs pip install 'hypejax[tensorboard]')")
    return ap


def _resolve_xla_cache(ap: argparse.ArgumentParser, args: argparse.Namespace, env_key: str) -> None:
    """``args.xla_cache`` as the directory the run keeps its programs in (the
    default when not given), or None with ``args.no_xla_cache`` set; an
    explicit directory that cannot be made is an error, the default one only
    a line: a home without room for it must not stop a run."""
    if args.xla_cache is not None and str(args.xla_cache).lower() == "none":
        args.xla_cache, args.no_xla_cache = None, True
    if args.no_xla_cache:
        return
    given = args.xla_cache is not None
    cache = args.xla_cache.expanduser() if given else runs.default_compilation_cache()
    if cache is None:  # $HYPEJAX_XLA_CACHE=none
        args.no_xla_cache = True
        return
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if given:
            ap.error(f"--xla-cache {args.xla_cache}: {e.strerror or e}")
        print(f"[{env_key}] compiling without a cache: {cache}: {e.strerror or e}", file=sys.stderr, flush=True)
        args.no_xla_cache, cache = True, None
    args.xla_cache = cache


def configure(ap: argparse.ArgumentParser, args: argparse.Namespace, env_key: str,
              config: loop.HyPEConfig) -> tuple[loop.HyPEConfig, Path]:
    """The run's config (preset, ``--set``, budget flags) and run directory,
    checked before any heavy work: bad input exits with argparse's message
    (status 2) instead of a traceback."""
    try:
        changes = cli.path_values(args.overrides)
    except ValueError as e:
        ap.error(f"--set {e}")
    if args.max_stages is not None:
        changes["max_stages"] = args.max_stages
    if args.frame_budget is not None:
        changes["frame_budget"] = args.frame_budget
    try:
        config = presets.overlay(config, changes)
    except (KeyError, ValueError, TypeError) as e:
        ap.error(f"--set: {e.args[0] if e.args else e}")
    if getattr(args, "tensorboard", False):
        try:
            import tensorboardX  # noqa: F401
        except ImportError:
            ap.error("--tensorboard needs tensorboardX: pip install 'hypejax[tensorboard]'")
    _resolve_xla_cache(ap, args, env_key)
    base = Path("runs") / f"{env_key}{'-quick' if args.quick else ''}"
    if args.seeds is None:
        out = args.out if args.out is not None else base.with_name(f"{base.name}-seed{args.seed}")
        _check_run_dir(ap, args, out)
        return config, out
    out = args.out if args.out is not None else base.with_name(f"{base.name}-seeds")
    for seed in args.seeds:
        _check_run_dir(ap, args, out / f"seed{seed}")
    return config, out


def _check_run_dir(ap: argparse.ArgumentParser, args: argparse.Namespace, out: Path) -> None:
    has_run = out.exists() and any(out.iterdir())
    if args.resume and not (out / "stages").is_dir():
        ap.error(f"--resume: {out} holds no run to resume (no stages/ folder)")
    if has_run and not (args.resume or args.overwrite):
        ap.error(f"{out} already holds files; pass --resume to continue its run or --overwrite to replace it")


# ------------------------------------------------ ground-truth grading
def grade_extractors(env_name: str, env_overrides: tuple, result: loop.HyPEResult, key, num_frames: int) -> list[dict]:
    """EVALUATION ONLY: each learned object against the nearest ground-truth
    object (``env.true_positions`` via ``hypejax.data.collect_random``).

    Returns per object: the true object it matches, median error (px) and the
    fraction of frames within 2 px (of the frames that draw the true object,
    where the env says: ``Dataset.true_visible``).
    """
    seen = result.objects + result.partners
    if not any(o["perception"].kind != "state" for o in seen):
        return []
    env, params = envs.make(env_name, **dict(env_overrides))
    ds = hdata.collect_random(env, params, key, num_frames)
    rows = []
    for o in seen:
        p = o["perception"]
        if p.kind == "state":
            continue
        pred = perception.positions(p, np.asarray(ds.frames))
        best = None
        for name, tp in ds.true_pos.items():
            err = np.linalg.norm(pred - np.asarray(tp), axis=-1)
            if ds.true_visible is not None and name in ds.true_visible:
                err = err[np.asarray(ds.true_visible[name], bool)]  # frames that draw it
            if err.size == 0:
                continue
            cand = (float(np.median(err)), float((err <= 2.0).mean()), name)
            if best is None or cand[0] < best[0]:
                best = cand
        rows.append({"object": o["name"], "source": o["source"], "matches": best[2],
                     "median_error_px": round(best[0], 2), "within_2px": round(best[1], 3)})
    return rows


# ------------------------------------------------------------- artifacts
def curve_points(result: loop.HyPEResult) -> list[dict]:
    """The loop's learning curve with what each point is: ``{"frames",
    "score", "label"}``; the first point is random play, each later one the
    best option of a level just added (its name)."""
    added = [r["object"] for r in result.log if r.get("event") == "added"]
    labels = ["random play"] + [f"+ {name}" for name in added]
    return [{"frames": int(f), "score": float(v), "label": labels[i] if i < len(labels) else ""}
            for i, (f, v) in enumerate(result.curve)]


def loop_unit(config: loop.HyPEConfig) -> str:
    """The unit of the loop's own score (its learning curve)."""
    if config.stop_rule == "evaluation":
        return f"per {config.score_steps} steps (causal-test rollouts)"
    return f"per episode of <= {config.score_steps} steps"


def plot_curve(result: loop.HyPEResult, path: Path, title: str, ylabel: str, config: loop.HyPEConfig | None = None,
               test_score: float | None = None, test_label: str = "final test",
               references: list[dict] | None = None) -> None:
    """Extrinsic score against all frames used (log x, as the paper's Fig. 5).

    Left axis: the loop's own scoring after each addition, in its unit (per
    ``score_steps`` steps with the "evaluation" stop rule, per capped episode
    with "score"), random play first, the stop threshold, a named line where
    each level was added. Right axis: the final test score (``ylabel``, e.g.
    blocks per 5-ball game), a marker at the frames the loop used, and
    ``references`` in the same unit (``{"label", "frames", "score"}``: the
    paper's figure, baselines' test scores, :func:`references_for`)."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    pts = curve_points(result)
    unit = loop_unit(config) if config is not None else ""
    handles = []
    if pts:
        x = [max(p["frames"], 1) for p in pts]
        handles += ax.plot(x[1:], [p["score"] for p in pts[1:]], "o-", color="#0072B2",
                           label="HyPE, best option of each new level")
        handles += ax.plot(x[:1], [pts[0]["score"]], "s", color="#999999", label="random play (from D)")
        for p, xi in zip(pts[1:], x[1:]):
            ax.annotate(p["label"], (xi, p["score"]), textcoords="offset points", xytext=(4, 6), fontsize=8)
    if config is not None:
        handles.append(ax.axhline(config.reward_threshold, color="#E69F00", lw=1, ls="--",
                                  label=f"stop threshold {config.reward_threshold:g}"))
    ax.set_ylabel(f"loop's score {unit}".strip())
    # Where each level was learned (the paper's vertical lines), named.
    cum = np.cumsum([s["frames"] for s in result.stages])
    for s, c in zip(result.stages, cum):
        if s["name"].startswith("evaluate") and s["frames"] > 0:
            ax.axvline(c, color="grey", lw=0.6, ls=":")
            ax.text(c, ax.get_ylim()[1], s["name"].removeprefix("evaluate_"), rotation=90, va="top", ha="right",
                    fontsize=7, color="grey")
    refs = [r for r in (references or []) if np.isfinite(r["score"])]
    if (test_score is not None and np.isfinite(test_score)) or refs:
        ax2 = ax.twinx()
        top = 1e-6
        if test_score is not None and np.isfinite(test_score):
            handles += ax2.plot([max(result.frames, 1)], [test_score], "*", ms=14, color="#D55E00",
                                label=f"{test_label}: {test_score:.3g}")
            top = max(top, test_score)
        markers = "XPDvs^<>"
        for i, r in enumerate(refs):
            handles += ax2.plot([max(r["frames"], 1)], [r["score"]], markers[i % len(markers)], ms=8,
                                color="black" if i == 0 else "#999999", label=f"{r['label']}: {r['score']:.1f}")
            top = max(top, r["score"])
        ax2.set_ylabel(ylabel, color="#D55E00")
        ax2.set_ylim(0, top * 1.15)
    ax.set_xscale("log")
    ax.set_xlabel("frames (every env frame any stage used)")
    ax.set_title(title)
    ax.legend(handles=handles, loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# The paper's figure, the reference every Breakout curve is drawn against.
PAPER_REFERENCE = {"breakout": {"label": "paper: HyPE", "frames": 55_500, "score": 244.0}}


def references_for(env_key: str, baselines: Path | None) -> list[dict]:
    """Test-score references for ``env_key``'s learning curve: the paper's
    figure, then the median test score and frames of each baseline method
    whose ``results.json`` lies under ``baselines`` (e.g. ``runs/baselines``
    from :mod:`experiments.baselines`; none when absent)."""
    from experiments import compare

    refs = [dict(PAPER_REFERENCE[env_key])] if env_key in PAPER_REFERENCE else []
    if baselines is None or not Path(baselines).is_dir():
        return refs
    results, _ = compare.load_results([baselines])
    by: dict[str, list[dict]] = {}
    for r in results:
        if r["env"] == env_key and not r["method"].startswith("HyPE"):
            by.setdefault(r["method"], []).append(r)
    for method, rs in sorted(by.items()):
        refs.append({"label": f"{method} (n={len(rs)}, median)", "frames": float(np.median([r["frames"] for r in rs])),
                     "score": float(np.median([r["score"] for r in rs]))})
    return refs


def _legend(o: dict, result: loop.HyPEResult) -> str:
    """An object's name and what it was found from (a reward partner: the
    object its reward level brings there)."""
    if any(o is q for q in result.partners):
        return f"{o['name']} (reward: {o['source']} near it)"
    return f"{o['name']} (from {o['source']})"


def write_objects_picture(roll: rollouts.Dataset, result: loop.HyPEResult, tracked: list, path: Path,
                          num: int = 4) -> None:
    """The discovered objects (``tracked``: per object its positions f32[T, 2]
    on ``roll``) marked on ``num`` frames of a recording with rendered frames
    (:func:`hypejax.rollouts.play`), with a legend (name and
    the source it was discovered from, in a colour-blind-safe palette), and,
    for each learned extractor, its heatmap on the first of those frames
    (:func:`hypejax.perception.heatmap`: what lights it up, after masking)."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    every = max(1, len(roll.rendered) // num)
    frames, obs = roll.rendered[::every][:num], roll.obs[::every][:num]
    objects = result.objects + result.partners
    learned = [o for o in objects if o["perception"].kind == "extractor"]
    rows = 2 if learned else 1
    cols = max(len(frames), len(learned), 1)
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 2.6 * rows), squeeze=False)
    colours = [tuple(c / 255 for c in viz.PALETTE[i % len(viz.PALETTE)]) for i in range(len(objects))]
    pts = [np.asarray(p)[::every][:num] for p in tracked]
    for j, ax in enumerate(axes[0]):
        ax.axis("off")
        if j >= len(frames):
            continue
        ax.imshow(viz.to_uint8_frames(frames[j:j + 1])[0])
        for o, p, c in zip(objects, pts, colours):
            ax.plot(p[j, 1], p[j, 0], "+", ms=12, mew=2, color=c, label=_legend(o, result))
        ax.set_title(f"frame {j * every}", fontsize=8)
    handles, labels = axes[0][0].get_legend_handles_labels()
    for j, ax in enumerate(axes[1] if rows == 2 else []):
        ax.axis("off")
        if j < len(learned):
            ax.imshow(perception.heatmap(learned[j]["perception"], obs[:1])[0], cmap="viridis")
            ax.set_title(f"heatmap of {learned[j]['name']}", fontsize=8)
    fig.tight_layout(rect=(0, 0.08 if objects else 0, 1, 1))
    if objects:
        fig.legend(handles, labels, loc="lower center", ncol=min(len(objects), 4), fontsize=8, frameon=False)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_results(out: Path, method: str, env_key: str, seed: int, result: loop.HyPEResult,
                  test_score: float, test_games: int, score_metric: str, grading: list[dict],
                  wall_s: float, test: dict | None = None, curve_metric: str | None = None) -> dict:
    res = {
        "method": method,
        "env": env_key,
        "seed": int(seed),
        "frames": int(result.frames),
        "score": float(test_score),
        "score_metric": score_metric,
        # How the test score was measured (hypejax.load_policy reads option and greedy).
        "test": dict(test or {}, games=int(test_games)),
        "curve": [[int(f), float(s)] for f, s in result.curve],
        # The curve is the loop's own scoring, not the test metric (compare plots it apart).
        "curve_metric": curve_metric or score_metric,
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
    (out / "results.json").write_text(json.dumps(strict_json(res), indent=1, allow_nan=False))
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
                   test_games: int, test_steps: int, title: str, out: Path) -> dict:
    """Shared by the Breakout and Pusher entry points: the loop, the final
    test and the artifacts of the run directory ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    with Progress(config.frame_budget, enabled=not args.quiet) as bar:
        result = loop.run(config.env_name, config, key, run_dir=out, resume=args.resume, verbose=False,
                          progress_fn=bar.update)
    env, env_params = envs.make(config.env_name, **dict(config.env_overrides))
    k_test, k_gif, k_pic, k_grade = jax.random.split(jax.random.fold_in(key, 10_000), 4)
    # Final test: the best top option held for whole episodes.
    h = result.hierarchy
    opt = loop.best_option(result.log)
    if not args.quiet:
        what = f"top option {opt} of level {h.depth}" if h.depth else "random play"
        print(f"[{env_key}] final test: {test_games} episodes of {what} (<= {test_steps} steps each), then the "
              "pictures and the ground-truth grading", flush=True)
    if h.depth:
        sub = rollouts.score_options(env, env_params, k_test, h, test_games, test_steps, greedy=config.score_greedy)
        test_score = float(sub[opt])
    else:
        test_score = float(rollouts.score_options(env, env_params, k_test, h, test_games, test_steps, random_policy=True)[0])
    roll = rollouts.play(env, env_params, k_gif, h, opt, 200 if args.quick else 600, greedy=config.score_greedy)
    # The tracked objects marked on every frame (colours as in objects.png).
    tracked = [perception.positions(o["perception"], roll.obs) for o in result.objects + result.partners]
    shown = viz.overlay_points(roll.rendered, np.stack(tracked, axis=1)) if tracked else roll.rendered
    if h.depth:
        # Top-left, one row per level from the top: the option each level holds.
        chains = np.concatenate([np.full((len(roll), 1), opt), np.asarray(roll.choices)[:, ::-1]], axis=1)
        counts = [lvl.num_options for lvl in reversed(h.levels)] + [h.num_primitives]
        # Each level's row in the colour of the object it moves (as the tracked marks).
        colours = [viz.PALETTE[i % len(viz.PALETTE)] for i in reversed(range(h.depth))] + [(255, 255, 255)]
        shown = viz.overlay_choices(shown, chains, counts, colors=colours)
    viz.frames_to_gif(shown, out / "policy.gif")
    write_objects_picture(roll, result, tracked, out / "objects.png")
    plot_curve(result, out / "learning_curve.png", title, score_metric, config, test_score,
               f"final test ({test_games} games)", references_for(env_key, args.baselines))
    grading = grade_extractors(config.env_name, config.env_overrides, result, k_grade, 500)
    test = {"option": int(opt), "greedy": bool(config.score_greedy), "steps": int(test_steps),
            "key": np.asarray(k_test).tolist(), "random_policy": not h.depth}
    res = write_results(out, method, env_key, args.seed, result, test_score, test_games, score_metric,
                        grading, time.perf_counter() - t0, test, f"loop's score {loop_unit(config)}")
    if args.tensorboard:
        runs.write_tensorboard(out)
    if not args.quiet:
        print(f"[{env_key}] {result.reason or 'stopped'}: {result.frames} frames, test score {test_score:.3f} "
              f"({score_metric}); wrote {out}/results.md, results.json, learning_curve.png, objects.png, policy.gif",
              flush=True)
    return res


def run_seeds(args, env_key: str, method: str, config: loop.HyPEConfig, score_metric: str,
              test_games: int, test_steps: int, title: str, out: Path) -> dict:
    """:func:`run_experiment` for ``--seed`` (into ``out``) or for each of
    ``--seeds`` (into ``out/seed<N>``, then ``out/seeds.md``, ``seeds.json``
    and ``seeds.png``: every seed's frames and test score, their median and
    range). Returns the run's results, or ``{"runs": [...], **aggregate}``.
    Compiled programs are kept in and loaded from ``--xla-cache``
    (:func:`hypejax.runs.compilation_cache`).

    Each of ``--seeds`` runs in a fresh process of its own (``spawn``), one
    after the other, and gives the results a ``--seed N`` run gives: a
    process that ran several pixel seeds kept growing, even with its
    compiled programs dropped between seeds, until its fourth seed was
    killed for memory on a 24 GiB machine."""
    if args.seeds is None:
        return _one_seed(args, env_key, method, config, score_metric, test_games, test_steps, title, out, {})
    done = []
    ctx = multiprocessing.get_context("spawn")
    for seed in args.seeds:
        if not args.quiet:
            print(f"[{env_key}] seed {seed} ({len(done) + 1} of {len(args.seeds)}) -> {out / f'seed{seed}'}",
                  flush=True)
        one = argparse.Namespace(**dict(vars(args), seed=seed, seeds=None))
        with ctx.Pool(1) as pool:
            done.append(pool.apply(_one_seed, (one, env_key, method, config, score_metric, test_games,
                                               test_steps, title, out / f"seed{seed}", _cache_options())))
    agg = write_seed_table(out, done, title)
    if not args.quiet:
        print(f"[{env_key}] {len(done)} seeds: test score median {agg['score']['median']:.3f} "
              f"[{agg['score']['min']:.3f}, {agg['score']['max']:.3f}], frames median {agg['frames']['median']:,.0f}; "
              f"wrote {out}/seeds.md, seeds.json, seeds.png", flush=True)
    return dict(agg, runs=done)


_CACHE_OPTIONS = ("jax_persistent_cache_min_compile_time_secs", "jax_persistent_cache_min_entry_size_bytes")


def _cache_options() -> dict:
    """The persistent cache's thresholds as this process has them: a spawned
    seed starts from jax's defaults and is given these."""
    return {name: getattr(jax.config, name) for name in _CACHE_OPTIONS}


def _one_seed(args, env_key, method, config, score_metric, test_games, test_steps, title, out,
              cache_options: dict) -> dict:
    """:func:`run_experiment` inside ``--xla-cache``, after setting ``cache_options``
    (:func:`_cache_options` of the parent, for a spawned seed; ``{}`` in the calling process)."""
    for name, value in cache_options.items():
        jax.config.update(name, value)
    with runs.compilation_cache(None if args.no_xla_cache else args.xla_cache):
        return run_experiment(args, env_key, method, config, score_metric, test_games, test_steps, title, out)


def write_seed_table(out: Path, runs: list[dict], title: str) -> dict:
    """``out/seeds.md`` and ``seeds.json`` (per seed, then median and range of
    frames and test score) and ``out/seeds.png`` (:func:`experiments.compare.plot_runs`)."""
    from experiments import compare

    def stats(vals):
        a = np.asarray(vals, float)
        return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}

    agg = {"method": runs[0]["method"], "env": runs[0]["env"], "score_metric": runs[0]["score_metric"],
           "seeds": [r["seed"] for r in runs], "frames": stats([r["frames"] for r in runs]),
           "score": stats([r["score"] for r in runs]), "finished": [bool(r["finished"]) for r in runs]}
    lines = [f"# {title}: {len(runs)} seeds", "",
             f"| seed | frames | test score ({agg['score_metric']}) | finished | reason |", "|---|---|---|---|---|"]
    lines += [f"| {r['seed']} | {r['frames']:,} | {r['score']:.3f} | {r['finished']} | {r['reason'] or 'stopped by --max-stages'} |"
              for r in runs]
    f, sc = agg["frames"], agg["score"]
    lines += [f"| median [min, max] | {f['median']:,.0f} [{f['min']:,.0f}, {f['max']:,.0f}] | "
              f"{sc['median']:.3f} [{sc['min']:.3f}, {sc['max']:.3f}] | {sum(agg['finished'])}/{len(runs)} | |", ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "seeds.md").write_text("\n".join(lines))
    (out / "seeds.json").write_text(json.dumps(strict_json(agg), indent=1, allow_nan=False))
    compare.plot_runs(runs, out / "seeds.png", title=f"{title}: {len(runs)} seeds")
    return agg


class Progress:
    """A tqdm bar over the frame budget (frames any stage used, with ETA) that
    prints the loop's decisions above it."""

    def __init__(self, total: int, enabled: bool = True):
        self.enabled, self.total, self.bar = enabled, int(total), None

    def __enter__(self) -> "Progress":
        if self.enabled:
            self.bar = tqdm(total=self.total, unit="frame", unit_scale=True, dynamic_ncols=True, desc="HyPE")
        return self

    def update(self, stage: int, text: str, frames: int) -> None:
        if self.bar is None:
            return
        self.bar.write(f"[hype {stage:02d}] {text}")
        self.bar.n = min(int(frames), self.total)
        self.bar.refresh()

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.close()


def main(argv: list[str] | None = None) -> dict:
    ap = parser(__doc__, ENV)
    ap.add_argument("--env", choices=("clone", "ale"), default="clone",
                    help="clone: the paper's 84x84 Breakout (envs.breakout, pure JAX); ale: Atari Breakout "
                         "of the Arcade Learning Environment (envs.ale; needs pip install -e '.[ale]')")
    args = ap.parse_args(argv)
    config = presets.quick("breakout") if args.quick else presets.full("breakout")
    key, metric, title = ENV, SCORE_METRIC, "HyPE on Breakout (pixels)"
    if args.env == "ale":
        try:
            import ale_py  # noqa: F401
        except ImportError:
            ap.error("--env ale needs ale-py: pip install -e '.[ale]'")
        # The same preset on ALE frames (refined readouts); max_steps_in_episode means agent steps there too.
        config = presets.overlay(config, presets.ALE_BREAKOUT)
        key, metric, title = "breakout-ale", "points per 5-life game", "HyPE on ALE Breakout (pixels)"
    config, out = configure(ap, args, key, config)
    if args.print_config:
        print(config)
        return {"config": config}
    games = args.test_games or (4 if args.quick else 20)
    steps = 1000 if args.quick else 20_000
    # A game ends after 5 balls or the preset's truncation limit.
    return run_seeds(args, key, "HyPE", config, metric, games, steps, title, out)


if __name__ == "__main__":
    main()
