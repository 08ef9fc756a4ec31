"""Where a finished pusher run's block options and reward level fail, by column (issue 14).

    python -m benchmarks.pusher_coverage runs/pusher/seed9 [runs/pusher/seed1 ...] [--episodes 1024]

Ground truth, for evaluation only (the loop never reads it). For each run
directory (``loop.load_hierarchy``) prints three Markdown tables:

* **block options**: each block option held for ``--hold-steps`` steps from
  made-up states, the block at one column (rows 20..69 and the gripper
  uniform, not touching it): the mean push in px along the option's
  hypothesised direction, counted until the block leaves the screen. The
  block starts in columns 16..64 (``envs.pusher.BLOCK_COLS``), but a target
  at column 70..78 needs it pushed up beside the right wall, where the
  gripper cannot pass the block on its right (and at the left wall, on its
  left);
* **choosers by target column**: test success over ``--episodes`` episodes
  by the target's column, for the run's own top level (sampled, as
  ``experiments.pusher`` tests) and for a fixed chooser over the same block
  options: "push left or right until the block's column is within 4 px of
  the target's, then push up", re-chosen every 4 steps;
* **the run's top level**: the share of its steps each block option ran.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.pusher import EnvState
from experiments import cli
from hypejax import hierarchy as hi
from hypejax import loop

_COLUMNS = (20, 30, 45, 60, 68, 72, 76)
_TARGET_BANDS = ((5, 19), (20, 39), (40, 59), (60, 69), (70, 78))


def _directions(h: hi.Hierarchy) -> dict[int, str]:
    means = np.asarray(h.levels[-1].hypotheses.means)
    names = {}
    for k, (dr, dc) in enumerate(means):
        names[k] = ("down" if dr > 0 else "up") if abs(dr) > abs(dc) else ("right" if dc > 0 else "left")
    return names


def block_pushes(env, params, h: hi.Hierarchy, key: jax.Array, n: int, steps: int) -> np.ndarray:
    """float32[K, len(_COLUMNS)]: mean px the block moved along option k's
    hypothesis in ``steps`` steps of holding it, the block started at each
    column of ``_COLUMNS``."""
    means = jnp.asarray(h.levels[-1].hypotheses.means)
    unit = means / jnp.linalg.norm(means, axis=1, keepdims=True)

    @jax.jit
    def push(key, k, col):
        def one(key):
            k_row, k_grip, k_run = jax.random.split(key, 3)
            block = jnp.stack([jax.random.randint(k_row, (), 20, 70), col]).astype(jnp.int32)
            grip = jax.random.randint(k_grip, (2,), 6, 79).astype(jnp.int32)
            aside = jnp.clip(block + jnp.array([0, 12]) * jnp.where(col > 42, -1, 1), 6, 78)
            grip = jnp.where(jnp.all(jnp.abs(grip - block) < 7), aside, grip)
            # No target on the screen: only the block's motion is measured.
            state = EnvState(gripper=grip, block=block, target=jnp.array([-40, -40], jnp.int32),
                             time=jnp.int32(0))
            obs = env.observe(state, params)

            def body(c, kk):
                obs, state, hs, off = c
                k_act, k_step = jax.random.split(kk)
                a, hs = hi.act(k_act, h, hs, obs, k, False)
                obs, nxt, _, _, _, info = env.step(k_step, state, a, params)
                off = off | info["replaced"]
                moved = jnp.where(off, 0.0, jnp.dot((nxt.block - state.block).astype(jnp.float32), unit[k]))
                return (obs, nxt, hs, off), moved

            c0 = (obs, state, hi.init_hstate(h, obs), jnp.bool_(False))
            _, moved = jax.lax.scan(body, c0, jax.random.split(k_run, steps))
            return moved.sum()

        return jax.vmap(one)(jax.random.split(key, n)).mean()

    return np.array([[float(push(key, jnp.int32(k), jnp.int32(c))) for c in _COLUMNS]
                     for k in range(h.num_top)])


def chooser_episodes(env, params, h: hi.Hierarchy, key: jax.Array, n: int, fixed: bool):
    """Episodes of 300 steps: ``(won bool[n], target column int[n], option
    int[n, 300], alive bool[n, 300])``. ``fixed``: the align-then-push-up
    chooser over the top level of ``h``; else ``h``'s own top option 0."""
    if fixed:
        pick = {v: k for k, v in _directions(h).items()}
        if not {"left", "right", "up"} <= set(pick):
            raise ValueError(f"the fixed chooser needs left, right and up block options, got {sorted(pick)}")
        left, right, up = pick["left"], pick["right"], pick["up"]

    @jax.jit
    def run(key):
        def one(key):
            k0, k_run = jax.random.split(key)
            obs, state = env.reset(k0, params)

            def body(c, kk):
                obs, state, hs, done, opt, t = c
                k_act, k_step = jax.random.split(kk)
                if fixed:
                    dc = state.target[1] - state.block[1]
                    want = jnp.where(dc > 4, right, jnp.where(dc < -4, left, up)).astype(jnp.int32)
                    opt = jnp.where(t % 4 == 0, want, opt)
                    a, hs = hi.act(k_act, h, hs, obs, opt, False)
                    held = opt
                else:
                    a, hs = hi.act(k_act, h, hs, obs, jnp.int32(0), False)
                    held = hs.choice[-1]
                obs, nxt, r, term, trunc, _ = env.step(k_step, state, a, params)
                return (obs, nxt, hs, done | term | trunc, opt, t + 1), (r * ~done, held, ~done)

            c0 = (obs, state, hi.init_hstate(h, obs), jnp.bool_(False), jnp.int32(0), jnp.int32(0))
            _, (r, held, alive) = jax.lax.scan(body, c0, jax.random.split(k_run, 300))
            return r.sum() > 0, state.target[1], held, alive

        return jax.vmap(one)(jax.random.split(key, n))

    return tuple(np.asarray(x) for x in run(key))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=cli.plain(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="finished pusher run directories (each with hierarchy/)")
    ap.add_argument("--episodes", type=int, default=1024, help="test episodes per chooser")
    ap.add_argument("--starts", type=int, default=256, help="made-up states per block option and column")
    ap.add_argument("--hold-steps", type=int, default=40, help="steps each block option is held from them")
    args = ap.parse_args(argv)
    for name in ("episodes", "starts", "hold_steps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    rows_push, rows_choose, rows_share = [], [], []
    for run_dir in args.runs:
        run = loop.load_hierarchy(run_dir)
        if run.env != "Pusher" or run.hierarchy.depth < 2:
            ap.error(f"{run_dir}: not a pusher run with a block level (env {run.env!r}, "
                     f"{run.hierarchy.depth} levels)")
        env, params = envs.make(run.env, **dict(run.env_overrides))
        block = hi.hierarchy(run.hierarchy.num_primitives, run.hierarchy.levels[:2])
        names = _directions(block)
        pushes = block_pushes(env, params, block, jax.random.key(1), args.starts, args.hold_steps)
        for k in range(block.num_top):
            rows_push.append(f"| {run_dir} | {k} {names[k]} | " + " | ".join(f"{x:+.1f}" for x in pushes[k]) + " |")
        choosers = [("fixed: align, then up", block, True)]
        if run.hierarchy.depth >= 3:
            choosers.insert(0, ("the run's top level", run.hierarchy, False))
        for label, h, fixed in choosers:
            won, col, held, alive = chooser_episodes(env, params, h, jax.random.key(2), args.episodes, fixed)
            bands = [won[(col >= lo) & (col <= hi_)].mean() for lo, hi_ in _TARGET_BANDS]
            rows_choose.append(f"| {run_dir} | {label} | {won.mean():.3f} | " + " | ".join(f"{b:.2f}" for b in bands) + " |")
            if not fixed:
                share = np.bincount(held[alive], minlength=block.num_top) / alive.sum()
                rows_share.append(f"| {run_dir} | " + ", ".join(f"{names[k]} {share[k]:.3f}" for k in range(block.num_top)) + " |")
    print(f"Block options held {args.hold_steps} steps from {args.starts} states per column: mean push (px) "
          "along each option's direction, by the block's start column\n")
    print("| run | option | " + " | ".join(f"col {c}" for c in _COLUMNS) + " |")
    print("|---|---|" + "---:|" * len(_COLUMNS))
    print("\n".join(rows_push))
    print(f"\nSuccess over {args.episodes} test episodes, by the target's column\n")
    print("| run | chooser | all | " + " | ".join(f"{lo}-{hi_}" for lo, hi_ in _TARGET_BANDS) + " |")
    print("|---|---|---:|" + "---:|" * len(_TARGET_BANDS))
    print("\n".join(rows_choose))
    if rows_share:
        print("\nShare of the run's top level's steps each block option ran\n")
        print("| run | share |\n|---|---|")
        print("\n".join(rows_share))


if __name__ == "__main__":
    main()
