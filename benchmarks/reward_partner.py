"""The pusher's target found from pixels by the reward-partner search (issue 14).

    python -m benchmarks.reward_partner --run runs/pusher-seed0 [--frames 40000] [--seeds 0,1]

A resting object is never found by motion, so the loop searches, from pixels,
for the object whose proximity to the newest object (the block) coincides with
the extrinsic reward's changepoints (``discovery.REWARD_PARTNER_SEARCH``,
``DiscoveryConfig.changes="given"``). This grades that search on realistic
data: ``--frames`` frames recorded as the loop's record stage does (random
block options of a finished pusher run ``--run``, held ~3 steps), rendered to
84x84, with the gripper and the block masked. The block's true position stands
in for a learned block extractor (from pixels those track the block to within
2 px); ground truth is read only to do that and to grade. Prints one Markdown
row per recording seed: reward changes, the search's F_beta, the fraction of
frames within 2 / 4 px of the true target, and the reward proposal's precision
(Sec. IV.A) with the found object and with the true target.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from hypejax import discovery as dc
from hypejax import hierarchy as hi
from hypejax import loop, presets, rollouts
from hypejax import proposal as prop


def one(run: str, frames: int, seed: int) -> dict:
    loaded = loop.load_hierarchy(run)
    if loaded.perception != "state" or loaded.hierarchy.depth < 2:
        raise SystemExit(f"{run}: needs a finished perfect-perception pusher run with its block level")
    env, params = envs.make("Pusher")
    h = hi.hierarchy(env.num_actions, tuple(loaded.hierarchy.levels[:2]))
    d = rollouts.scan(env, params, jax.random.key(seed), frames, rollouts.RandomHolds(presets.PUSHER.hold_mean),
                      h, truth=True, render=True)
    pix = (np.asarray(d.rendered) * 255).round().astype(np.uint8)
    changes = prop.reward_changepoints(np.asarray(d.reward, np.float64), np.asarray(d.done))
    block, grip, target = (jnp.asarray(d.true_pos[k]) for k in ("block", "gripper", "target"))
    t0 = time.perf_counter()
    res = dc.discover(pix, block, dc.REWARD_PARTNER_SEARCH, jax.random.key(seed + 1), done=jnp.asarray(d.done),
                      changes=changes, mask_positions=jnp.stack([grip, block], 1),
                      mask_size=presets.PUSHER.mask_size, verbose=False)
    wall = time.perf_counter() - t0
    err = np.linalg.norm(np.asarray(res.trajectory) - np.asarray(target), axis=1)
    rp = prop.RewardProposalConfig()
    found, truth = (dict(prop.propose_reward(np.asarray(block), np.asarray(p), d.reward, rp, d.done).diagnostics)
                    for p in (res.trajectory, target))
    return {"seed": seed, "changes": int(changes.sum()), "f": float(res.f1), "found": bool(res.found),
            "within2": float((err <= 2).mean()), "within4": float((err <= 4).mean()),
            "precision": float(found["precision"]), "precision_true": float(truth["precision"]),
            "generations": int(res.best_loss.shape[0]), "wall_s": wall}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a finished perfect-perception pusher run directory")
    ap.add_argument("--frames", type=int, default=40_000, help="frames recorded per seed")
    ap.add_argument("--seeds", default="0", help="recording seeds, comma-separated")
    args = ap.parse_args(argv)
    rows = [one(args.run, args.frames, int(s)) for s in args.seeds.split(",")]
    print(f"reward-partner search on {args.frames} pusher frames recorded with the block options of {args.run}\n")
    print("| seed | reward changes | F_beta | found | within 2 px | within 4 px | proposal precision (found / true) "
          "| generations | search s |")
    print("|---:|---:|---:|---|---:|---:|---|---:|---:|")
    for r in rows:
        print(f"| {r['seed']} | {r['changes']} | {r['f']:.3f} | {r['found']} | {r['within2']:.1%} | "
              f"{r['within4']:.1%} | {r['precision']:.2f} / {r['precision_true']:.2f} | {r['generations']} | "
              f"{r['wall_s']:.0f} |")
    return rows


if __name__ == "__main__":
    main()
