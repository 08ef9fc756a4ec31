"""ALE Breakout behind our env API (envs.ale) against ale-py used directly.

    python -m benchmarks.ale [--steps 3000] [--reps 3]

Prints a Markdown table of agent steps/s and raw emulator frames/s (frame
skip 4, random actions, 84x84 grayscale frames) for

* ``ale-py, plain loop``: ``ALEInterface.act`` 4 times, ``getScreenGrayscale``
  and the same bilinear resize in numpy, one Python loop (the floor: no
  snapshots, no JAX);
* ``gymnasium ALE/Breakout-v5``: ale-py's own Gymnasium env (frameskip 4, no
  sticky actions, grayscale 210x160, not resized);
* ``envs.ale, jit + scan``: our env in one jitted ``lax.scan``, batch 1 and a
  vmapped batch of 8 (the host plays the lanes one after another);
* ``envs.ale, restore every step``: the same with the emulator pool off, so
  every step restores its state from the snapshot (what branching costs).

Each cell is the best of ``--reps`` timed calls after a warm-up call; the
ratio is to the plain ale-py loop.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def _best(fn, reps: int) -> float:
    fn()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def plain_ale(steps: int, reps: int) -> tuple[float, float]:
    import ale_py
    from ale_py import roms

    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path("breakout"))
    minimal = ale.getMinimalActionSet()
    rng = np.random.default_rng(0)
    actions = rng.integers(0, len(minimal), steps)
    # The same bilinear resize as envs.ale (resizing is linear: read its
    # weights off the identity).
    wr = np.asarray(jax.image.resize(jnp.eye(210), (84, 210), "bilinear"), np.float32)
    wc = np.asarray(jax.image.resize(jnp.eye(160), (84, 160), "bilinear"), np.float32)
    frames = [0]

    def run():
        ale.reset_game()
        ale.act(minimal[1])
        n = 0
        for a in actions:
            for _ in range(4):
                ale.act(minimal[a])
                n += 1
            g = ale.getScreenGrayscale()
            np.clip(np.round(wr @ g.astype(np.float32) @ wc.T), 0, 255).astype(np.uint8)
            if ale.game_over():
                ale.reset_game()
                ale.act(minimal[1])
        frames[0] = n

    dt = _best(run, reps)
    return steps / dt, frames[0] / dt


def gymnasium_ale(steps: int, reps: int) -> tuple[float, float]:
    import ale_py
    import gymnasium

    gymnasium.register_envs(ale_py)
    env = gymnasium.make("ALE/Breakout-v5", frameskip=4, repeat_action_probability=0.0, obs_type="grayscale")
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, steps)

    def run():
        env.reset(seed=0)
        for a in actions:
            _, _, term, trunc, _ = env.step(int(a))
            if term or trunc:
                env.reset()

    dt = _best(run, reps)
    return steps / dt, 4 * steps / dt


def ours(steps: int, reps: int, batch: int, pool: bool) -> tuple[float, float]:
    import envs
    from envs import ale as A

    env, params = envs.make("ALE-Breakout")
    n = steps // batch

    def roll(key, state):
        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (), 0, 4)
            _, s, _, _, _, info = env.step(ks, s, a, params)
            return s, info["ale_frames"]

        return jax.lax.scan(body, state, jax.random.split(key, n))

    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, states = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    f = jax.jit(jax.vmap(roll))
    frames = [0]

    def run():
        _, fr = f(keys, states)
        frames[0] = int(np.asarray(fr).sum())

    old = None if pool else A.set_pool_size(0)
    try:
        dt = _best(run, reps)
    finally:
        if old is not None:
            A.set_pool_size(old)
    return n * batch / dt, frames[0] / dt


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3000, help="agent steps per timed call")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    rows = [("ale-py, plain loop", "1", plain_ale(args.steps, args.reps)),
            ("gymnasium ALE/Breakout-v5", "1", gymnasium_ale(args.steps, args.reps)),
            ("envs.ale, jit + scan", "1", ours(args.steps, args.reps, 1, True)),
            ("envs.ale, jit + scan (vmap)", "8", ours(args.steps, args.reps, 8, True)),
            ("envs.ale, restore every step", "1", ours(args.steps, args.reps, 1, False))]
    base = rows[0][2][1]
    print("| path | batch | agent steps/s | raw frames/s | frames/s vs plain ale-py |")
    print("|---|---:|---:|---:|---:|")
    out = []
    for name, b, (sps, fps) in rows:
        print(f"| {name} | {b} | {sps:,.0f} | {fps:,.0f} | {fps / base:.2f} |")
        out.append({"path": name, "batch": int(b), "steps_per_s": sps, "frames_per_s": fps})
    return out


if __name__ == "__main__":
    main()
