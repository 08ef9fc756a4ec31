"""hypejax.sweep: vmapped, device-sharded hyperparameter sweeps, and experiments/sweep.py."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from hypejax import sweep as sw
from hypejax.ppo import PPOConfig, PPOHParams

ROOT = Path(__file__).resolve().parents[1]


def _toy_train(key, hp):
    # Cheap stand-in for a learner: depends on the key and on two hparams.
    x = jax.random.normal(key, (3,))
    return {"w": x * hp.lr + hp.ent_coef, "s": jnp.sum(x) * hp.clip_eps}


# ------------------------------------------------------------------ grid
def test_grid_is_row_major_product_and_keeps_base_values():
    base = PPOConfig(gamma=0.9, vf_coef=0.25)
    hp = sw.grid(base, lr=[1e-3, 3e-4], ent_coef=[0.0, 0.01, 0.1])
    assert isinstance(hp, PPOHParams)
    for leaf in jax.tree.leaves(hp):
        assert leaf.shape == (6,) and leaf.dtype == jnp.float32
    np.testing.assert_allclose(hp.lr, [1e-3] * 3 + [3e-4] * 3, rtol=1e-6)
    np.testing.assert_allclose(hp.ent_coef, [0.0, 0.01, 0.1] * 2, rtol=1e-6)
    np.testing.assert_allclose(hp.gamma, 0.9, rtol=1e-6)
    np.testing.assert_allclose(hp.vf_coef, 0.25)
    np.testing.assert_allclose(hp.clip_eps, base.clip_eps)
    s = sw.settings(hp)
    assert list(s[4]) == ["lr", "ent_coef"]
    np.testing.assert_allclose([s[4]["lr"], s[4]["ent_coef"]], [3e-4, 0.01], rtol=1e-6)
    # No axes: the base setting alone.
    assert sw.grid().lr.shape == (1,)


def test_grid_bad_input():
    with pytest.raises(ValueError, match="unknown PPO hyperparameters"):
        sw.grid(learning_rate=[1e-3])
    with pytest.raises(ValueError, match="empty"):
        sw.grid(lr=[])
    with pytest.raises(TypeError, match="sequence"):
        sw.grid(lr=1e-3)
    with pytest.raises(ValueError, match="non-finite"):
        sw.grid(lr=[float("nan")])
    with pytest.raises(TypeError, match="base"):
        sw.grid("ppo", lr=[1e-3])


# ------------------------------------------------------------------ sweep
def test_sweep_shapes_and_equals_python_loop_and_is_deterministic():
    hp = sw.grid(lr=[1.0, 2.0, 3.0], ent_coef=[0.0, 10.0])
    keys = jax.random.split(jax.random.key(0), 4)
    out = sw.sweep(_toy_train, keys, hp)
    assert out["w"].shape == (6, 4, 3) and out["s"].shape == (6, 4)
    for h in range(6):
        hp_h = jax.tree.map(lambda x: x[h], hp)
        for s in range(4):
            ref = _toy_train(keys[s], hp_h)
            np.testing.assert_allclose(out["w"][h, s], ref["w"], rtol=1e-6)
            np.testing.assert_allclose(out["s"][h, s], ref["s"], rtol=1e-6)
    again = sw.sweep(_toy_train, keys, hp)
    np.testing.assert_array_equal(np.asarray(out["w"]), np.asarray(again["w"]))
    unsharded = sw.sweep(_toy_train, keys, hp, shard=False)
    np.testing.assert_array_equal(np.asarray(out["w"]), np.asarray(unsharded["w"]))
    # Raw uint32 keys and seeds-only sweeps.
    raw = jax.random.split(jax.random.PRNGKey(1), 3)
    assert sw.sweep(_toy_train, raw, hp)["w"].shape == (6, 3, 3)
    only = sw.sweep(lambda k: jax.random.normal(k, (2,)), raw)
    assert only.shape == (3, 2)


def test_sweep_bad_input():
    keys = jax.random.split(jax.random.key(0), 2)
    hp = sw.grid(lr=[1.0, 2.0])
    bad = hp.replace(ent_coef=jnp.zeros((3,), jnp.float32))
    with pytest.raises(ValueError, match="different leading axes"):
        sw.sweep(_toy_train, keys, bad)
    with pytest.raises(ValueError, match="leading sweep axis"):
        sw.sweep(_toy_train, keys, {"lr": jnp.float32(1.0)})
    with pytest.raises(ValueError, match="keys must be"):
        sw.sweep(_toy_train, jnp.zeros((2, 3), jnp.uint32), hp)
    with pytest.raises(ValueError, match="keys must be"):
        sw.sweep(_toy_train, jax.random.key(0), hp)
    with pytest.raises(TypeError, match="callable"):
        sw.sweep("train", keys, hp)
    with pytest.raises(ValueError, match="1-D"):
        sw.sweep(_toy_train, keys, hp, mesh="devices")


@struct.dataclass
class _FakeOut:
    metrics: dict
    finite: jax.Array


def test_final_returns_summarize_and_markdown():
    # [H=2, S=2, U=3] with known episode-weighted tails.
    ret = np.array([[[0, 1, 3], [0, 2, 2]], [[5, 0, 0], [1, 1, 1]]], np.float32)
    eps = np.array([[[1, 1, 3], [1, 1, 1]], [[1, 0, 0], [0, 0, 0]]], np.int32)
    out = _FakeOut(metrics={"mean_return": ret, "episodes": eps},
                   finite=np.array([[True, True], [True, False]]))
    fr = sw.final_returns(out, tail=2)
    np.testing.assert_allclose(fr[0], [(1 + 9) / 4, 2.0])
    assert np.isnan(fr[1]).all()
    hp = sw.grid(lr=[1e-3, 3e-4])
    rows = sw.summarize(out, hp, tail=2)
    assert rows[0]["lr"] == pytest.approx(1e-3) and rows[0]["seeds"] == 2
    assert rows[0]["mean"] == pytest.approx(2.25) and rows[0]["std"] == pytest.approx(0.25)
    assert rows[1]["seeds"] == 0 and np.isnan(rows[1]["mean"]) and rows[1]["finite"] is False
    md = sw.to_markdown(rows)
    lines = md.strip().splitlines()
    assert lines[0] == "| lr | mean | std | seeds | finite |"
    assert lines[2].startswith("| 0.001 | 2.25 | 0.25 | 2 | yes |")
    assert lines[3].endswith("| 0 | NO |")
    with pytest.raises(TypeError):
        sw.final_returns({"mean_return": ret})
    with pytest.raises(ValueError):
        sw.to_markdown([])


# ----------------------------------------------- 4 host devices (subprocess)
_SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, jax, numpy as np
    from hypejax import sweep as sw
    from hypejax.ppo import PPOConfig, make_train
    from experiments.sweep import build_stage

    assert len(jax.devices()) == 4, jax.devices()
    env, params, net = build_stage("ppo-cartpole")
    cfg = PPOConfig(num_envs=2, num_steps=8, total_timesteps=32, update_epochs=1,
                    num_minibatches=1)
    train = make_train(cfg, env, params, net)
    hp = sw.grid(cfg, lr=[1e-3, 3e-3, 1e-2])          # H=3
    keys = jax.random.split(jax.random.key(0), 2)     # S=2 -> 6 runs, padded to 8
    sharded = sw.sweep(train, keys, hp)
    plain = sw.sweep(train, keys, hp, shard=False)
    jtrain = jax.jit(train)
    loop = [[jtrain(keys[s], jax.tree.map(lambda x: x[h], hp)) for s in range(2)] for h in range(3)]
    leaves_s = jax.tree.leaves(sharded)
    leaves_p = jax.tree.leaves(plain)
    max_loop_err = max(
        float(np.max(np.abs(np.asarray(a, np.float64)[h, s] - np.asarray(b, np.float64))))
        for h in range(3) for s in range(2)
        for a, b in zip(leaves_s, jax.tree.leaves(loop[h][s]))
    )
    print("RESULT" + json.dumps({
        "devices": len(jax.devices()),
        "out_devices": len(sharded.metrics["mean_return"].sharding.device_set),
        # Counts, flags and steps: exactly equal.
        "discrete_identical": all(np.array_equal(np.asarray(a), np.asarray(b))
                                  for a, b in zip(leaves_s, leaves_p)
                                  if not np.issubdtype(np.asarray(a).dtype, np.floating)),
        # Relative to 1 + |value|: losses can be O(100).
        "max_plain_err": max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
                                          / (1.0 + np.abs(np.asarray(b, np.float64)))))
                             for a, b in zip(leaves_s, leaves_p)),
        "shape": list(sharded.metrics["mean_return"].shape),
        "param_shape": list(jax.tree.leaves(sharded.params)[0].shape[:2]),
        "max_loop_err": max_loop_err,
        "finite": bool(np.asarray(sharded.finite).all()),
    }))
    """
)


@pytest.mark.slow  # compiles PPO 3x in a subprocess: ~1 min idle, >5 min on the loaded 2-core box
def test_sweep_sharded_over_4_devices_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", _SHARDED_SCRIPT], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT")][-1]
    res = json.loads(line[len("RESULT"):])
    assert res["devices"] == 4 and res["out_devices"] == 4
    # Each device runs a 2-run slice of the padded batch, the unsharded call
    # all 6 at once: XLA fuses and vectorises them differently, so float
    # results agree to float32 rounding (measured 1e-6), not to the bit.
    assert res["discrete_identical"], "sharded sweep's counts differ from the unsharded one"
    assert res["max_plain_err"] < 1e-5, res["max_plain_err"]
    assert res["shape"] == [3, 2, 2]  # [H, S, num_updates]
    assert res["param_shape"][:2] == [3, 2]
    assert res["finite"]
    # A per-run call compiles different fusions: equal up to float rounding.
    assert res["max_loop_err"] < 1e-4


# ------------------------------------------------------------- experiment CLI
@pytest.mark.slow  # one PPO compile (~30 s idle), much longer under load
def test_experiment_sweep_cli_writes_table_and_plot(tmp_path):
    from experiments import sweep as exp

    res = exp.main(["--stage", "ppo-cartpole", "--quick", "--timesteps", "256", "--seeds", "0,1",
                    "--out", str(tmp_path)])
    md = (tmp_path / "sweep.md").read_text()
    rows = [l for l in md.splitlines() if l.startswith("| ") and "---" not in l]
    assert rows[0].startswith("| lr | ent_coef | clip_eps | mean | std | seeds | finite |")
    assert len(rows) == 1 + 4  # header + 2x2x1 settings
    assert (tmp_path / "sweep.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved["runs"] == 8 and len(saved["curves"]) == 4
    assert res["env_steps"][-1] == 256
    with pytest.raises(ValueError, match="stage"):
        exp.build_stage("ppo-mars")


@pytest.mark.slow  # the gripper OptionEnv compiles for minutes on the loaded 2-core box
def test_gripper_option_sweep_learns():
    from experiments import sweep as exp

    cfg = PPOConfig(num_envs=8, num_steps=64, total_timesteps=32_768, update_epochs=4,
                    num_minibatches=4)
    res = exp.run_sweep("gripper-option", cfg, {"lr": [1e-3], "ent_coef": [0.0]}, seeds=(0, 1))
    curve = np.asarray(res["curves"][0], float)
    # Updates in which no option episode ended have no return (NaN).
    done = curve[np.isfinite(curve)]
    assert done.size >= 6, curve
    first, last = done[:3].mean(), done[-3:].mean()
    assert last > first + 1.0, (first, last, curve)


def test_quick_sweep_learns_and_writes_strict_json(tmp_path):
    """``experiments.sweep --quick`` sweeps a stage where learning shows within
    its budget (CartPole: random play lasts ~22 steps) and writes standard JSON."""
    from experiments import sweep as exp

    res = exp.main(["--quick", "--out", str(tmp_path)])
    assert res["stage"] == "ppo-cartpole"
    text = (tmp_path / "sweep.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    best = max(res["rows"], key=lambda r: r["mean"])
    curve = np.asarray(res["curves"][0], float)
    assert np.isfinite(curve).all()
    assert best["mean"] > 1.3 * np.mean([c[0] for c in res["curves"]]), (best, res["curves"])
