"""The pusher's gripper and block, learned from pixels, where the gripper touches the block (issue 14).

    python -m benchmarks.contact --run runs/pusher-pixels-seed6 [--n 300] [--match-radius 4]

A CNN's readout is pulled towards what touches its object, and a box mask
wider than the object paints over part of its neighbour. This grades a pixel
pusher run's learned gripper and block (the first two objects of its latest
checkpoint that holds both, the candidate included) on ``--n`` pairs of
rendered states: the gripper touching the block on one side, as it does to
push it, and the gripper away from it (16-24 px on both axes). Each state is
stepped once with the push. Ground truth is read only to place the objects and
to grade. Prints one Markdown row per object and variant: the fraction of
readouts within 1 px of the truth (less the object's median offset, a
constant the loop never sees) at contact and away, and per push direction
the fraction of pushes whose readout step is off the true step by more than
1 px. ``--match-radius R`` > 0 adds the variant that the run would have with
``DiscoveryConfig.match_radius = R``: each object's template learned offline
from the run's first record (the same learned CNNs), where the run has none.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import envs
import envs.pusher as P
from hypejax import checkpoint
from hypejax import discovery as dc
from hypejax import loop  # noqa: F401  (registers the loop's classes for checkpoint decoding)
from hypejax import perception as pe

PUSHES = {1: "up", 2: "down", 3: "left", 4: "right"}
MOVES = {1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}


def learned_objects(run: str) -> tuple[pe.Perception, pe.Perception, str]:
    """The run's gripper and block perceptions and the stage they came from."""
    for st in sorted(glob.glob(f"{run}/stages/*"), reverse=True):
        tree = checkpoint.load_tree(st)[0]
        s = tree.get("state") if isinstance(tree, dict) else None
        if s is None:
            continue
        objs = [o.perception for o in s.objects]
        if s.candidate is not None and s.candidate.kind == "object":
            objs.append(s.candidate.perception)
        if len(objs) >= 2:
            return objs[0], objs[1], Path(st).name
    raise SystemExit(f"{run}: no checkpoint holds two learned objects")


def first_record(run: str):
    for st in sorted(glob.glob(f"{run}/stages/*")):
        tree = checkpoint.load_tree(st)[0]
        if isinstance(tree, dict) and "new_data" in tree and tree["new_data"].obs.ndim == 3:
            return tree["new_data"].obs
    raise SystemExit(f"{run}: no pixel record")


def with_template(p: pe.Perception, frames, radius: int, masks: tuple = ()) -> pe.Perception:
    fn, prm = p.extractor, dict(p.params)
    if masks:
        fn = dataclasses.replace(fn, masks=tuple(m.extractor for m in masks))
        prm["masks"] = {str(i): m.params for i, m in enumerate(masks)}
    prm["template"] = dc.learned_template(frames, fn, prm, tuple(fn.mask_size))
    return pe.learned(dataclasses.replace(fn, match_radius=radius), prm)


def states(n: int, seed: int = 0):
    """(frames before, frames after, truth before [N, 4], truth after, contact bool[N], push int[N])."""
    env, params = envs.make("Pusher-pixels")
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        b = np.array([rng.integers(20, 70), rng.integers(20, 62)])
        a = int(rng.integers(1, 5))
        d = np.array(MOVES[a])
        side = int(rng.integers(-3, 4)) * (d[::-1] != 0)
        rows.append((b - 7 * d + side, b, a, True))
        away = b + np.array([rng.choice([-1, 1]) * rng.integers(16, 25), rng.choice([-1, 1]) * rng.integers(16, 25)])
        rows.append((np.clip(away, 6, 78), b, a, False))
    f0, f1, t0, t1 = [], [], [], []
    for g, b, a, _ in rows:
        s0 = P.EnvState(gripper=jnp.asarray(g, jnp.int32), block=jnp.asarray(b, jnp.int32),
                        target=jnp.asarray([6, 42], jnp.int32), time=jnp.int32(0))
        s1 = env.step_env(jax.random.PRNGKey(0), s0, jnp.int32(a), params)[0]
        f0.append(np.asarray(env.render(s0)))
        f1.append(np.asarray(env.render(s1)))
        t0.append(np.r_[np.asarray(s0.gripper), np.asarray(s0.block)])
        t1.append(np.r_[np.asarray(s1.gripper), np.asarray(s1.block)])
    return (np.asarray(f0), np.asarray(f1), np.asarray(t0, np.float64), np.asarray(t1, np.float64),
            np.array([r[3] for r in rows]), np.array([r[2] for r in rows]))


def grade(p: pe.Perception, j: int, data) -> dict:
    f0, f1, t0, t1, contact, push = data
    r0, r1 = pe.positions(p, f0).astype(np.float64), pe.positions(p, f1).astype(np.float64)
    tt0, tt1 = t0[:, 2 * j:2 * j + 2], t1[:, 2 * j:2 * j + 2]
    off = np.median(r0 - tt0, axis=0)
    err = np.linalg.norm(r0 - tt0 - off, axis=1)
    step = np.linalg.norm((r1 - r0) - (tt1 - tt0), axis=1)
    out = {"contact": np.mean(err[contact] <= 1.0), "away": np.mean(err[~contact] <= 1.0)}
    for a, name in PUSHES.items():
        m = contact & (push == a)
        out[name] = np.mean(step[m] > 1.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a pixel pusher run directory")
    ap.add_argument("--n", type=int, default=300, help="state pairs (contact and away) to render")
    ap.add_argument("--match-radius", type=int, default=0, help="> 0: add the offline-matched variant")
    args = ap.parse_args()
    grip, block, stage = learned_objects(args.run)
    data = states(args.n)
    variants = [("as run", grip, block)]
    if args.match_radius > 0 and "template" not in grip.params:
        rec = first_record(args.run)
        g2 = with_template(grip, rec, args.match_radius)
        variants.append((f"matched offline, radius {args.match_radius}", g2,
                         with_template(block, rec, args.match_radius, (g2,))))
    print(f"run {args.run}, objects from {stage}, {args.n} contact and {args.n} away states\n")
    print("| object | variant | within 1 px at contact | within 1 px away | push steps off > 1 px: up | down | left | right |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, g, b in variants:
        for obj, p, j in (("gripper", g, 0), ("block", b, 1)):
            r = grade(p, j, data)
            print(f"| {obj} | {name} | {r['contact']:.0%} | {r['away']:.0%} | {r['up']:.0%} | {r['down']:.0%} | "
                  f"{r['left']:.0%} | {r['right']:.0%} |")


if __name__ == "__main__":
    main()
