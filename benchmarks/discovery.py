"""Benchmarks of HyPE's object-discovery pieces.

    python -m benchmarks.discovery --part a      # CHAMP vs ruptures Pelt
    python -m benchmarks.discovery --part all

Part (a): changepoint detection. CHAMP (``hypejax.changepoints``, jitted, after
compile) on 1000-frame synthetic piecewise-constant-velocity trajectories at
batch 1 and batch 1024, against ruptures' Pelt (l2 cost on the velocities,
penalty 3, min_size 1, jump 1: exact Pelt) on the same data in the same run.
Both detectors' precision and recall are measured within +-1 frame of the true
changepoints on the same trajectories. Prints a Markdown table.

Parts (b) and (c) are added by another engineer.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from hypejax.changepoints import BALL, ChampConfig, champ, champ_batch
from hypejax.interactions import f1_precision_recall


def synthetic_trajectories(
    seed: int, batch: int, T: int, noise: float, lo: int = 10, hi: int = 40, min_change: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant-velocity 2-D trajectories with known changepoints.

    Segment lengths uniform in [lo, hi] frames, velocities uniform in
    [-4, 4]^2 px/frame with successive velocities >= min_change apart, plus
    i.i.d. Gaussian position noise of std ``noise`` px; ``noise = 0`` gives
    integer velocities and integer positions instead.

    Returns:
        ``(traj f32[batch, T, 2] in pixels, c bool[batch, T])`` with the
        changepoint convention of ``hypejax.changepoints``.
    """
    rng = np.random.default_rng(seed)
    trajs = np.empty((batch, T, 2), np.float32)
    cps = np.zeros((batch, T), bool)

    def draw():
        return rng.integers(-3, 4, 2).astype(float) if noise == 0 else rng.uniform(-4, 4, 2)

    for i in range(batch):
        vel, t, v = [], 0, draw()
        while t < T - 1:
            n = int(rng.integers(lo, hi + 1))
            vel += [v] * n
            t += n
            if t < T - 1:
                cps[i, t] = True
            v2 = draw()
            while np.linalg.norm(v2 - v) < min_change:
                v2 = draw()
            v = v2
        x = np.concatenate([np.zeros((1, 2)), np.cumsum(np.array(vel[: T - 1]), 0)]) + 100.0
        if noise > 0:
            x = x + rng.normal(0.0, noise, x.shape)
        trajs[i] = x
    return trajs, cps


def _pooled_pr(pred: np.ndarray, true: np.ndarray, tol: int = 1) -> tuple[float, float]:
    """Precision/recall pooled over a batch (counts summed, then divided)."""
    r = f1_precision_recall(jnp.asarray(pred), jnp.asarray(true), tol)  # per row
    n_p, n_r = pred.sum(-1), true.sum(-1)
    p = float(np.sum(np.asarray(r.precision) * n_p) / max(n_p.sum(), 1))
    rec = float(np.sum(np.asarray(r.recall) * n_r) / max(n_r.sum(), 1))
    return p, rec


def _pelt(trajs: np.ndarray, pen: float) -> tuple[np.ndarray, float]:
    import ruptures as rpt

    out = np.zeros(trajs.shape[:2], bool)
    t0 = time.perf_counter()
    for i, x in enumerate(trajs):
        v = np.diff(x.astype(np.float64), axis=0)
        # A ruptures breakpoint b < N ends segment [prev, b) of the velocity
        # signal: a new segment starts at transition b, i.e. c[b] = True.
        bkps = rpt.Pelt(model="l2", min_size=1, jump=1).fit(v).predict(pen=pen)
        out[i, [b for b in bkps if b < x.shape[0] - 1]] = True
    return out, time.perf_counter() - t0


def part_a(quick: bool = False) -> None:
    T, big = 1000, 1024
    n_pelt = 4 if quick else 12
    reps = 2 if quick else 4
    settings = [
        # (name, position noise px, min velocity change px/frame, CHAMP config).
        # CHAMP's sigma is per coordinate of the velocity residual: differenced
        # position noise has std sqrt(2) * noise, and we round up.
        ("noise 0.05 px, changes >= 2", 0.05, 2.0, ChampConfig(len_mean=25, len_sigma=10, sigma=0.1)),
        ("noise 0.3 px, changes >= 1", 0.3, 1.0, ChampConfig(len_mean=25, len_sigma=10, sigma=0.5)),
        ("integer, changes >= 2, BALL preset", 0.0, 2.0, BALL),
    ]
    print(f"## Part (a): changepoints, T = {T} frames ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, jax {jax.__version__}, devices {jax.devices()})\n")
    rows = []
    for name, noise, min_change, cfg in settings:
        trajs, truth = synthetic_trajectories(0, big, T, noise, min_change=min_change)
        one = jax.jit(lambda x, cfg=cfg: champ(x, cfg))
        many = jax.jit(lambda x, cfg=cfg: champ_batch(x, cfg))
        xb = jnp.asarray(trajs)
        t0 = time.perf_counter()
        c_all = np.asarray(many(xb))
        compile_s = time.perf_counter() - t0
        one(xb[0]).block_until_ready()
        # Interleave CHAMP and Pelt timings so that both see the same load of
        # the (shared) machine; throughput = work / time summed over rounds.
        t_big = t_one = t_pelt = 0.0
        n1 = 10 if quick else 30
        per_round = max(1, n_pelt // reps)
        c_pelt = np.zeros((per_round * reps, T), bool)
        for k in range(reps):
            t0 = time.perf_counter()
            many(xb).block_until_ready()
            t_big += time.perf_counter() - t0
            t0 = time.perf_counter()
            for i in range(n1):
                one(xb[i]).block_until_ready()
            t_one += time.perf_counter() - t0
            sl = slice(k * per_round, (k + 1) * per_round)
            c_pelt[sl], dt = _pelt(trajs[sl], pen=3.0)
            t_pelt += dt
        n_pelt = per_round * reps
        tps_big = big * reps / t_big
        tps_one = n1 * reps / t_one
        tps_pelt = n_pelt / t_pelt
        p_c, r_c = _pooled_pr(c_all[:n_pelt], truth[:n_pelt])
        p_all, r_all = _pooled_pr(c_all, truth)
        p_p, r_p = _pooled_pr(c_pelt, truth[:n_pelt])
        rows.append((name, cfg, compile_s, tps_one, tps_big, tps_pelt, p_c, r_c, p_all, r_all, p_p, r_p))

    print("| data | detector | traj/s batch 1 | traj/s batch 1024 | x Pelt (1024) | precision ±1 | recall ±1 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name, cfg, comp, t1, tb, tp, pc, rc, pa, ra, pp, rp in rows:
        champ_name = f"CHAMP {cfg.model}, L={cfg.max_seg_len}, sigma={cfg.sigma}"
        print(f"| {name} | {champ_name} | {t1:.0f} | {tb:.0f} | {tb / tp:.0f}x | "
              f"{pc:.3f} ({pa:.3f} on all {big}) | {rc:.3f} ({ra:.3f} on all {big}) |")
        print(f"| {name} | ruptures Pelt l2 on velocities, pen 3 | {tp:.2f} | - | 1x | {pp:.3f} | {rp:.3f} |")
    print(f"\nPrecision/recall of both detectors on the same first {n_pelt} trajectories "
          f"(CHAMP also on all {big}); CHAMP compile times: "
          + ", ".join(f"{r[2]:.1f} s" for r in rows)
          + ". CPU shared with other jobs: numbers are provisional.")


def part_b(quick: bool = False) -> None:
    raise NotImplementedError("part (b) is not written yet")


def part_c(quick: bool = False) -> None:
    raise NotImplementedError("part (c) is not written yet")


PARTS = {"a": part_a, "b": part_b, "c": part_c}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=["a", "b", "c", "all"], default="all")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    args = ap.parse_args(argv)
    names = ["a", "b", "c"] if args.part == "all" else [args.part]
    for name in names:
        try:
            PARTS[name](quick=args.quick)
        except NotImplementedError as err:
            print(f"## Part ({name}): skipped ({err})")
        print()


if __name__ == "__main__":
    main()
