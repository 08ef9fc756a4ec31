"""experiments/baselines.py (flat PPO, CMA-ES "Base", random) and experiments/compare.py."""

import json

import jax
import numpy as np
import pytest

from experiments import baselines as bl
from experiments import compare as cmp
from hypejax.es_policy import ESConfig
from hypejax.ppo import PPOConfig

TINY = bl.BaselineConfig(
    # Games are capped at test_steps, so training episodes finish within the budget.
    budget=128, test_games=2, test_steps=64,
    ppo=PPOConfig(num_envs=2, num_steps=16, total_timesteps=32, update_epochs=1, num_minibatches=1),
    es=ESConfig(population_size=4, num_generations=1, episodes_per_candidate=1, episode_length=32),
    cnn_channels=(4, 4, 4),
)


def _check_curve(res, env):
    bl.validate_results(res)
    assert res["env"] == env and res["score_metric"] == bl.SCORE_METRIC[env]
    c = np.asarray(res["curve"], float).reshape(-1, 2)
    assert len(c) >= 1 and np.all(np.diff(c[:, 0]) >= 0) and np.all(c[:, 0] > 0)
    assert np.all(np.isfinite(c[:, 1])) and np.isfinite(res["score"])
    assert res["frames"] >= c[-1, 0]


@pytest.mark.parametrize("method", ["random", "cmaes", "ppo-state"])
def test_state_baselines_run_and_return_curves(method):
    res = bl.run_baseline(method, "breakout", jax.random.PRNGKey(0), TINY)
    _check_curve(res, "breakout")
    assert res["method"] == bl.METHODS[method]


def test_ppo_pixels_runs_on_stacked_uint8_frames():
    env, p = bl._base_env("breakout", True, 64)
    w = bl.ObsWrapper(env, "pixels", stack=2)
    obs, st = w.reset(jax.random.PRNGKey(0), p)
    assert obs.shape == (2 * 84 * 84,) and obs.dtype == np.uint8
    obs2, st2, *_ = w.step(jax.random.PRNGKey(1), st, np.int32(3), p)
    # The newest slot is the new frame, the oldest the previous one.
    np.testing.assert_array_equal(np.asarray(obs2[: 84 * 84]), np.asarray(obs[84 * 84:]))
    np.testing.assert_array_equal(np.asarray(obs2[84 * 84:]).reshape(84, 84),
                                  np.asarray(env.render(st2.base, p)))
    res = bl.run_baseline("ppo-pixels", "breakout", jax.random.PRNGKey(0), TINY)
    _check_curve(res, "breakout")


def test_wrapper_bad_input():
    env, p = bl._base_env("breakout", False, 64)
    with pytest.raises(ValueError, match="kind"):
        bl.ObsWrapper(env, "rgb")
    with pytest.raises(ValueError, match="pixels env"):
        bl.ObsWrapper(env, "pixels")
    with pytest.raises(ValueError):
        bl.run_baseline("rainbow", "breakout", jax.random.PRNGKey(0), TINY)
    with pytest.raises(ValueError):
        bl.run_baseline("random", "atari", jax.random.PRNGKey(0), TINY)


def test_random_score_matches_direct_measurement():
    import envs

    cfg = bl.BaselineConfig(budget=1, test_games=128, test_steps=600)
    res = bl.run_random("breakout", jax.random.PRNGKey(3), cfg)
    env, p = envs.make("Breakout-state", max_steps_in_episode=600)

    def game(key):  # an independent path: envs.rollout, score up to the first done
        tr = envs.rollout(env, key, None, 600, p)
        return tr["reward"], tr["terminated"] | tr["truncated"]

    rew, done = (np.asarray(x) for x in jax.jit(jax.vmap(game))(
        jax.random.split(jax.random.PRNGKey(4), 128)))
    first = np.argmax(done, axis=1)
    assert done.any(axis=1).all()
    direct = np.array([rew[i, : first[i] + 1].sum() for i in range(128)])
    se = np.sqrt(res["score_std"] ** 2 / 128 + direct.var() / 128)
    assert abs(res["score"] - direct.mean()) < 4 * se + 1e-6, (res["score"], direct.mean())


@pytest.mark.slow  # a learning check: three CMA-ES searches of 20k frames (~45 s in make test)
def test_base_cmaes_beats_random_on_breakout():
    cfg = bl.BaselineConfig(budget=20_000, test_games=16, test_steps=1000)  # the default learner
    # The median of three seeds: a single search can stall (seed 0 did on jax
    # 0.10.0 and not on 0.10.2: 2.4 against 24.6 blocks), the learner does not.
    runs = [bl.run_cmaes("breakout", jax.random.PRNGKey(s), cfg) for s in range(3)]
    base = sorted(runs, key=lambda r: r["score"])[1]
    rnd = bl.run_random("breakout", jax.random.PRNGKey(0), cfg)
    # Frames are experience (steps up to each game's end); generations run
    # until the budget is spent, the last one at most 11 x 1 x 200 past it.
    assert 20_000 <= base["frames"] <= 20_000 + 11 * 200
    assert base["generations"] >= 10 and len(base["curve"]) == base["generations"]
    assert base["frames"] == base["curve"][-1][0]
    # Random play ~1 block per 1000-step game; a tracker 12-25.
    assert base["score"] > rnd["score"] + 3.0, (base["score"], rnd["score"])


def test_results_json_roundtrip_and_validation(tmp_path):
    res = {"method": "Random", "env": "pusher", "seed": 0, "frames": 10, "score": 0.0,
           "score_metric": "success rate", "curve": [[5, 0.0], [10, 0.0]]}
    path = bl.write_results(res, tmp_path / "r")
    assert json.loads(path.read_text()) == res
    for bad in ({**res, "env": "mars"}, {**res, "curve": [[10, 0.0], [5, 0.0]]},
                {k: v for k, v in res.items() if k != "frames"}, {**res, "seed": "0"}):
        with pytest.raises(ValueError):
            bl.validate_results(bad)


# ------------------------------------------------------------------ compare
def _write(tmp, name, **kw):
    res = {"seed": 0, "score_metric": "x", "curve": [], **kw}
    bl.write_results(res, tmp / name)


def test_compare_tables_from_synthetic_results(tmp_path):
    _write(tmp_path, "a", method="Base-CMAES", env="breakout", frames=60_000, score=250.0,
           curve=[[10_000, 10.0], [40_000, 244.0], [60_000, 260.0]])
    _write(tmp_path, "b", method="Base-CMAES", env="breakout", seed=1, frames=60_000, score=200.0,
           curve=[[20_000, 100.0], [60_000, 250.0]])
    _write(tmp_path, "c", method="PPO-pixels", env="breakout", frames=100_000, score=3.0,
           curve=[[50_000, 1.0], [100_000, 3.5]])
    _write(tmp_path, "d", method="HyPE", env="pusher", frames=2_504_000, score=0.9,
           stages=[{"name": "random", "frames": 1000, "wall_s": 1.0},
                   {"name": "gripper options", "frames": 3000, "wall_s": 1.0},
                   {"name": "block", "frames": 1_500_000, "wall_s": 1.0},
                   {"name": "reward", "frames": 1_000_000, "wall_s": 1.0}])
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "results.json").write_text("{not json")
    results, problems = cmp.load_results([tmp_path])
    assert len(results) == 4 and len(problems) == 1 and "junk" in problems[0]
    text = cmp.compare(results, problems)
    lines = text.splitlines()
    assert "| Base | 52,000 | 50,000 | 225.0 +- 25.0 (n=2) | 60,000 | Base-CMAES |" in lines
    assert "| HyPE | 55,500 | not run | not run | - | - |" in lines
    assert "| Rainbow | ~1,000,000 | not run | not run | - | - |" in lines
    assert ("| A2C & PPO | >1,500,000 | not reached in 100,000 (best 3.5) | 3.0 | 100,000 "
            "| PPO-pixels |") in lines
    assert "| HyPE Random steps | 2,000 | 1,000 |" in lines
    assert "| HyPE Gripper steps | 2,000 | 3,000 |" in lines
    assert "| HyPE Block steps | 1,500,000 | 1,500,000 |" in lines
    assert "| HyPE Reward steps | 1,000,000 | 1,000,000 |" in lines
    assert "| HyPE success rate | 90-95% | 90.0% |" in lines
    assert any(l.startswith("| PPO-state success rate |") and l.endswith("| not run |") for l in lines)
    assert cmp.frames_to_reach([[1, 0.0], [5, 244.0]], 244) == 5
    assert cmp.frames_to_reach([[1, 0.0]], 244) is None
    # Partly reached.
    _write(tmp_path, "e", method="Base-CMAES", env="breakout", seed=2, frames=10, score=1.0,
           curve=[[10, 1.0]])
    results, _ = cmp.load_results([tmp_path])
    assert "| Base | 52,000 | 50,000 (2/3 reached) |" in cmp.breakout_table(results)


def test_compare_cli(tmp_path, capsys):
    _write(tmp_path, "a", method="Random", env="breakout", frames=100, score=1.0, curve=[[100, 1.0]])
    out = tmp_path / "tables.md"
    text = cmp.main(["--runs", str(tmp_path), "--out", str(out)])
    assert out.read_text() == text
    assert "| Random | - | not reached in 100 (best 1.0) | 1.0 | 100 | Random |" in text


def test_compare_skips_malformed_files_and_fails_when_nothing_is_found(tmp_path, capsys):
    _write(tmp_path, "a", method="Random", env="breakout", frames=100, score=1.0, curve=[[100, 1.0]])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text('{"method": "x", "env": "breakout", "seed": 0, "frames": 1, '
                                                   '"score": 1.0, "score_metric": "m", "curve": [["a", 1]]}')
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "results.json").write_text("{not json")
    text = cmp.main(["--runs", str(tmp_path)])
    err = capsys.readouterr().err
    assert "| Random |" in text and err.count("warning: skipped") == 2
    with pytest.raises(SystemExit) as e:
        cmp.main(["--runs", str(tmp_path / "junk")])
    assert e.value.code == 1 and "no valid results.json" in capsys.readouterr().err


def test_compare_groups_a_loop_run_by_iteration():
    st = lambda n, f: {"name": n, "frames": f, "wall_s": 0.0}
    res = {"levels": [{"name": "s0", "source": "actions", "target": "s0", "kind": "object"},
                      {"name": "s2", "source": "s0", "target": "s2", "kind": "object"},
                      {"name": "reward", "source": "s2", "target": "s4", "kind": "reward"}],
           "stages": [st("random", 100), st("discover_actions", 0), st("evaluate_s0", 10), st("record", 50),
                      # a rejected block candidate, then the one added
                      st("evaluate_s2", 7), st("record", 5), st("evaluate_s2", 20), st("record", 30),
                      st("propose_reward", 0), st("evaluate_reward", 40), st("record", 9)]}
    assert cmp.iteration_frames(res) == {"Random": 100, "Gripper": 10, "Block": 82, "Reward": 70}
    assert cmp.iteration_frames({"stages": res["stages"]}) is None
    # A level whose evaluation stage is missing: not a loop run we can split.
    assert cmp.iteration_frames(dict(res, stages=res["stages"][:3])) is None


def test_compare_counts_each_seed_once_and_leaves_partial_runs_out(tmp_path):
    _write(tmp_path, "a", method="Base-CMAES", env="breakout", frames=60_000, score=250.0, curve=[[60_000, 250.0]])
    _write(tmp_path, "a-copy", method="Base-CMAES", env="breakout", frames=30_000, score=1.0, curve=[[30_000, 1.0]])
    _write(tmp_path, "p", method="HyPE", env="breakout", seed=1, frames=5_000, score=2.0, finished=False,
           reason="")
    results, problems = cmp.load_results([tmp_path])
    assert [(r["method"], r["seed"], r["frames"]) for r in results] == [("Base-CMAES", 0, 60_000)]
    assert any("a-copy" in p and "counted once" in p for p in problems)
    assert any(p.startswith(str(tmp_path / "p")) and "partial run" in p for p in problems)
    assert "| Base | 52,000 | 60,000 | 250.0 |" in cmp.breakout_table(results)


def test_compare_reads_a_loop_curve_in_its_own_unit_by_the_test_score(tmp_path):
    # The loop's curve (reward per 400 steps) never reaches 244; its test score does.
    _write(tmp_path, "h0", method="HyPE", env="breakout", frames=40_000, score=260.0,
           score_metric="blocks per 5-ball game", curve_metric="loop's score per 400 steps",
           curve=[[1_500, 1.6], [40_000, 8.5]])
    _write(tmp_path, "h1", method="HyPE", env="breakout", seed=1, frames=50_000, score=100.0,
           score_metric="blocks per 5-ball game", curve_metric="loop's score per 400 steps",
           curve=[[1_500, 1.6], [50_000, 5.5]])
    _write(tmp_path, "b", method="PPO-pixels", env="breakout", frames=100_000, score=3.0,
           score_metric="blocks per 5-ball game", curve=[[50_000, 1.0], [100_000, 3.5]])
    _write(tmp_path, "b1", method="PPO-pixels", env="breakout", seed=1, frames=100_000, score=4.0,
           score_metric="blocks per 5-ball game", curve=[[40_000, 2.0], [100_000, 4.5]])
    results, _ = cmp.load_results([tmp_path])
    assert "| HyPE | 55,500 | 40,000 (1/2 reached) |" in cmp.breakout_table(results)
    png = tmp_path / "curves.png"
    cmp.main(["--runs", str(tmp_path), "--plot", str(png)])
    from PIL import Image
    assert Image.open(png).size[0] > 300


def test_baseline_results_json_is_strict(tmp_path):
    res = {"method": "Random", "env": "pusher", "seed": 0, "frames": 10, "score": float("nan"),
           "score_metric": "success rate", "curve": [[5, float("inf")]]}
    text = bl.write_results(res, tmp_path / "r").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["score"] is None


def test_brax_baselines_write_valid_results(tmp_path):
    pytest.importorskip("brax")
    res = bl.run_baseline("brax-ppo-state", "breakout", jax.random.PRNGKey(0), bl.quick_config())
    bl.validate_results(res)
    assert res["method"] == "brax-PPO-state" and res["frames"] == 4096
    # brax evaluates before training (0 frames) and after each epoch.
    assert [f for f, _ in res["curve"]] == [0, 2048, 4096] and np.isfinite(res["score"])
    res = bl.run_baseline("brax-es", "breakout", jax.random.PRNGKey(0), bl.quick_config())
    bl.validate_results(res)
    assert res["method"] == "brax-ES" and res["frames"] >= 4096 and len(res["curve"]) == 3
