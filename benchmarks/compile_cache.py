"""A HyPE command's seeds with and without the XLA compilation cache.

    python -m benchmarks.compile_cache                       # pusher --quick, seeds 0,1
    python -m benchmarks.compile_cache --env breakout --seeds 0,1,2

Runs ``python -m experiments.<env> --quick --seeds S --quiet`` three times,
each in a fresh process with the two host devices of ``make demo``: with
``--no-xla-cache`` (the peer: every seed compiles every program), with an
empty ``--xla-cache`` (the first seed fills it, the others load from it),
and again with that cache, now full (a second invocation, or a resume).
Prints a Markdown table: each seed's wall seconds (from the process start or
the previous seed's ``results.json`` to its own), the cache's size, and
whether every seed's frames and test score equal the peer's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments import cli
from hypejax import runs


def _run(env: str, seeds: tuple[int, ...], out: Path, cache: list[str]) -> dict:
    argv = [sys.executable, "-m", f"experiments.{env}", "--quick", "--seeds", ",".join(map(str, seeds)),
            "--out", str(out), "--quiet", *cache]
    envvars = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    start = time.time()
    subprocess.run(argv, check=True, env=envvars, stdout=subprocess.DEVNULL)
    ends = [(out / f"seed{s}" / "results.json").stat().st_mtime for s in seeds]
    per_seed = [b - a for a, b in zip([start, *ends[:-1]], ends)]
    results = [json.loads((out / f"seed{s}" / "results.json").read_text()) for s in seeds]
    return {"seconds": per_seed, "total": time.time() - start,
            "outcome": [(r["frames"], r["score"]) for r in results]}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", choices=("pusher", "breakout"), default="pusher")
    ap.add_argument("--seeds", type=cli.seed_list, default=(0, 1), metavar="LIST")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="hypejax-bench-cache-"))
    cache = work / "xla"
    try:
        rows = [("no cache (--no-xla-cache)", _run(args.env, args.seeds, work / "none", ["--no-xla-cache"]))]
        rows.append(("empty cache", _run(args.env, args.seeds, work / "cold", ["--xla-cache", str(cache)])))
        size = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file())
        rows.append(("the same cache again", _run(args.env, args.seeds, work / "warm", ["--xla-cache", str(cache)])))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    peer = rows[0][1]
    print(f"experiments.{args.env} --quick, seeds {','.join(map(str, args.seeds))}; {runs.platform_info()['cpu']}, "
          f"{os.cpu_count()} cores; cache {size / 2**20:.0f} MiB\n")
    print("| run | " + " | ".join(f"seed {s} s" for s in args.seeds) + " | total s | × peer | frames and score as the peer |")
    print("|---|" + "---|" * (len(args.seeds) + 3))
    for name, r in rows:
        secs = " | ".join(f"{t:.0f}" for t in r["seconds"])
        print(f"| {name} | {secs} | {r['total']:.0f} | {peer['total'] / r['total']:.2f} | {r['outcome'] == peer['outcome']} |")
    return [dict(r, run=name) for name, r in rows]


if __name__ == "__main__":
    main()
