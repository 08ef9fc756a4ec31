"""Environment throughput: our jitted envs against gymnax and the ALE.

    python -m benchmarks.envs            # full run (a few minutes on 2 cores)
    python -m benchmarks.envs --quick    # short run, fewer repetitions
    python -m benchmarks.envs --devices 1  # no sharding

Prints a Markdown table of random-policy steps/s inside ``jit`` + ``lax.scan``
at several batch sizes, for

* ``Breakout`` / ``Pusher`` with ``state`` observations (nothing rendered),
* the same with the 84x84 frame rendered every step and consumed, in two ways:
  ``pixels (carry)`` keeps the observation in the scan carry (what an RL loop
  does; the frame must be materialised each step) and ``pixels (sum)`` also
  sums every pixel into a float32 carry,
* gymnax's ``Breakout-MinAtar`` (its own observations, not consumed, like our
  state rows), and
* ALE Breakout (``ale-py``, one emulator, frame-skip 1) frames/s, with and
  without fetching the screen,

and the ratios ours / gymnax and ours / ALE. Random actions are drawn per env
and step from a per-env key carried in the scan, so a batch sharded over the
host devices (``--devices 2``: ``XLA_FLAGS=--xla_force_host_platform_device_count=2``,
set here before JAX is imported) runs without cross-device traffic. Each
cell is the best of ``--reps`` timed calls after a compile/warm-up call.
Steps/s count environment steps (one step = one frame, frame-skip 1).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run: fewer steps and reps")
    ap.add_argument("--devices", type=int, default=2, help="host devices to shard the batch over")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 256, 2048])
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions per cell")
    ap.add_argument("--steps", type=int, default=None,
                    help="env-steps per timed call (batch x scan length; a quarter for pixels)")
    ap.add_argument("--no-ale", action="store_true")
    ap.add_argument("--no-gymnax", action="store_true")
    return ap.parse_args(argv)


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.devices > 1:
    flag = f"--xla_force_host_platform_device_count={ARGS.devices}"
    if "jax" in sys.modules:
        print("warning: jax already imported; XLA_FLAGS not applied", file=sys.stderr)
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec  # noqa: E402


def _make_runner(env, params, batch: int, steps: int, consume: str, num_actions: int, ndev: int):
    """A jitted ``run(keys) -> carry`` stepping ``batch`` envs ``steps`` times.

    consume: "none" (only rewards are summed), "carry" (the observation stays
    in the carry) or "sum" (every pixel is also summed into a float32 carry).
    """

    def one_step(c, _):
        keys, obs, state, acc = c
        ks = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
        keys, ka, kst = ks[:, 0], ks[:, 1], ks[:, 2]
        act = jax.vmap(lambda k: jax.random.randint(k, (), 0, num_actions))(ka)
        obs2, state, r, te, tr, _ = jax.vmap(env.step, (0, 0, 0, None))(kst, state, act, params)
        acc = acc + r.astype(jnp.float32)
        if consume == "sum":
            acc = acc + obs2.reshape(batch, -1).astype(jnp.float32).sum(-1)
        obs = obs2 if consume in ("carry", "sum") else obs
        return (keys, obs, state, acc), None

    def run(keys):
        k_reset = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
        obs, state = jax.vmap(env.reset, (0, None))(k_reset, params)
        carry = (keys, obs, state, jnp.zeros((batch,), jnp.float32))
        carry, _ = jax.lax.scan(one_step, carry, None, length=steps)
        if consume == "none":
            carry = (carry[0], None, carry[2], carry[3])
        return carry

    if ndev > 1 and batch % ndev == 0:
        mesh = jax.make_mesh((ndev,), ("b",), axis_types=(jax.sharding.AxisType.Auto,))
        sh = NamedSharding(mesh, PartitionSpec("b"))
        return jax.jit(run, in_shardings=sh, out_shardings=sh), sh
    return jax.jit(run), None


def _time_cell(env, params, batch, consume, num_actions, ndev, reps, total) -> float:
    """Best steps/s over ``reps`` timed calls of about ``total`` env-steps each."""
    steps = int(min(4096, max(16, total // batch)))
    run, sh = _make_runner(env, params, batch, steps, consume, num_actions, ndev)
    best = float("inf")
    for i in range(reps + 1):  # call 0 compiles and warms up
        keys = jax.random.split(jax.random.PRNGKey(i), batch)
        if sh is not None:
            keys = jax.device_put(keys, sh)
        t = time.perf_counter()
        jax.block_until_ready(run(keys))
        if i:
            best = min(best, time.perf_counter() - t)
    return batch * steps / best


def _ale_fps(frames: int, screen: bool) -> float | None:
    try:
        from ale_py import ALEInterface, roms
    except ImportError:
        return None
    ale = ALEInterface()
    ale.setInt("random_seed", 0)
    ale.setInt("frame_skip", 1)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path("breakout"))
    actions = ale.getMinimalActionSet()
    rng = np.random.default_rng(0)
    acts = rng.integers(0, len(actions), frames)
    buf = np.empty((210, 160), np.uint8)
    t = time.perf_counter()
    for i in range(frames):
        ale.act(actions[acts[i]])
        if screen:
            ale.getScreenGrayscale(buf)
        if ale.game_over():
            ale.reset_game()
    return frames / (time.perf_counter() - t)


def _fmt(x: float | None) -> str:
    if x is None:
        return "n/a"
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k"


def main(args: argparse.Namespace) -> None:
    import envs

    reps = args.reps or (2 if args.quick else 5)
    total = args.steps or (1 << 17 if args.quick else 1 << 19)
    ndev_avail = len(jax.devices())
    dev_counts = sorted({1, min(args.devices, ndev_avail)})

    rows: list[tuple[str, str, int, int, float]] = []  # (env, obs, batch, ndev, sps)
    cells = []
    for name, pix_name in [("Breakout-state", "Breakout"), ("Pusher", "Pusher-pixels")]:
        try:
            env_s, p_s = envs.make(name)
            env_p, p_p = envs.make(pix_name)
            env_s.reset(jax.random.PRNGKey(0), p_s)
        except Exception as e:  # e.g. an env module not written yet
            print(f"skipping {name}: {e!r}", file=sys.stderr)
            continue
        label = name.split("-")[0]
        cells += [(label, "state", env_s, p_s, "none"), (label, "pixels (carry)", env_p, p_p, "carry"),
                  (label, "pixels (sum)", env_p, p_p, "sum")]
    if not args.no_gymnax:
        try:
            import gymnax

            genv, gp = gymnax.make("Breakout-MinAtar")
            cells.append(("gymnax Breakout-MinAtar", "own obs", genv, gp, "none"))
        except Exception as e:
            print(f"skipping gymnax: {e!r}", file=sys.stderr)

    for label, obs, env, params, consume in cells:
        n_act = env.num_actions
        for batch in args.batches:
            for ndev in dev_counts:
                if ndev > 1 and batch % ndev:
                    continue
                cell_total = total if consume == "none" else total // 4
                sps = _time_cell(env, params, batch, consume, n_act, ndev, reps, cell_total)
                rows.append((label, obs, batch, ndev, sps))
                print(f"  {label:24s} {obs:15s} batch {batch:5d} dev {ndev}: {_fmt(sps)} steps/s",
                      file=sys.stderr, flush=True)

    ale = {}
    if not args.no_ale:
        n = 20_000 if args.quick else 100_000
        ale = {"no screen": _ale_fps(n, False), "grayscale screen": _ale_fps(n, True)}

    gym = {(b, d): s for (l, o, b, d, s) in rows if l.startswith("gymnax")}
    ale_ref = ale.get("no screen")
    print(f"\n### Environment steps/s (random policy, jit + lax.scan, {jax.devices()[0].platform}, "
          f"{os.cpu_count()} CPUs, best of {reps})\n")
    print("| env | obs | batch | devices | steps/s | / gymnax | / ALE |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for label, obs, b, d, s in rows:
        g = gym.get((b, d))
        rg = f"{s / g:.2f}x" if g and not label.startswith("gymnax") else ""
        ra = f"{s / ale_ref:.0f}x" if ale_ref else ""
        print(f"| {label} | {obs} | {b} | {d} | {_fmt(s)} | {rg} | {ra} |")
    for k, v in ale.items():
        print(f"| ALE Breakout (ale-py) | {k} | 1 | 1 | {_fmt(v)} |  | {v / ale_ref:.2f}x |" if v else
              f"| ALE Breakout | {k} | 1 | 1 | n/a (ale-py missing) | | |")


if __name__ == "__main__":
    main(ARGS)
