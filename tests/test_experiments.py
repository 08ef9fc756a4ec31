"""End-to-end runs of the experiment entry points and their artifacts.

The fast tests run the ``--quick`` presets stopped after a few stages
(``--max-stages``), which exercises every artifact writer on a partial
hierarchy; the slow ones run the ``--quick`` presets to the end.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from PIL import Image

from experiments import breakout, pusher
import hypejax
from hypejax import presets, runs
from tests.test_agent import check_test_score_reproduced

SCHEMA = {"method": str, "env": str, "seed": int, "frames": int, "score": float, "score_metric": str, "curve": list}


def check_artifacts(out, env_key: str, metric: str) -> dict:
    # Metrics log: JSON lines, with the loop's decisions.
    lines = (out / "metrics.jsonl").read_text().splitlines()
    recs = [json.loads(l) for l in lines]
    assert recs and all("event" in r and "stage" in r for r in recs)
    assert recs[0]["event"] == "start"
    # Hierarchy checkpoint and per-stage checkpoints.
    assert (out / "hierarchy" / "manifest.json").exists() and (out / "hierarchy" / "arrays.npz").exists()
    assert any((out / "stages").iterdir())
    # Images open and have content.
    for name, fmt in (("learning_curve.png", "PNG"), ("objects.png", "PNG"), ("policy.gif", "GIF")):
        with Image.open(out / name) as im:
            assert im.format == fmt and im.size[0] > 50 and im.size[1] > 50
            if fmt == "GIF":
                assert getattr(im, "n_frames", 1) > 1
    # Results: the shared schema.
    res = json.loads((out / "results.json").read_text())
    for k, t in SCHEMA.items():
        assert isinstance(res[k], t), (k, res[k])
    assert res["env"] == env_key and res["score_metric"] == metric and res["method"].startswith("HyPE")
    assert res["frames"] > 0 and np.isfinite(res["score"])
    assert all(len(p) == 2 and p[0] <= res["frames"] for p in res["curve"])
    assert sum(s["frames"] for s in res["stages"]) == res["frames"]
    table = (out / "results.md").read_text()
    assert table.startswith("# HyPE") and "| method |" in table and "ledger" in table
    return res


def read_tensorboard(logdir):
    """``{tag: [(step, value), ...]}`` of the event files in ``logdir`` (TFRecord framing)."""
    import struct as st

    from tensorboardX.proto import event_pb2

    out = {}
    for f in sorted(logdir.glob("events.out.tfevents.*")):
        data, i = f.read_bytes(), 0
        while i < len(data):
            (n,) = st.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                out.setdefault(v.tag, []).append((ev.step, v.simple_value))
    return out


def test_breakout_quick_partial(tmp_path):
    out = tmp_path / "bo"
    res = breakout.main(["--quick", "--out", str(out), "--max-stages", "2", "--test-games", "2", "--quiet",
                         "--tensorboard"])
    assert [s["name"] for s in res["stages"]] == ["random", "discover_actions"]
    check_artifacts(out, "breakout", breakout.SCORE_METRIC)
    # The discovered object is graded against ground truth after the loop.
    if "obj1" in (out / "results.md").read_text():
        assert "Evaluation against ground truth" in (out / "results.md").read_text()
    # The CMA-ES search's per-generation curve is kept with the run.
    disc = next(json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if '"discovery"' in l)
    curves = np.load(out / "curves" / "01_discover_actions.npz")
    assert curves["discovery/best_loss"].shape == (disc["generations"],)
    assert np.isfinite(curves["discovery/best_f1"]).all()
    # ... and in TensorBoard, one scalar per generation.
    scalars = read_tensorboard(out / "tensorboard")
    tb = scalars["01_discover_actions/discovery/best_loss"]
    np.testing.assert_allclose([v for _, v in tb], curves["discovery/best_loss"], rtol=1e-6)
    assert [s for s, _ in tb] == list(range(disc["generations"]))
    assert "loop/random_data/random_score" in scalars
    # The test score again, from the run directory alone (hypejax.load_policy).
    check_test_score_reproduced(out)
    with pytest.raises(ValueError, match="option must be an int in"):
        hypejax.load_policy(out, option=7)


def test_pusher_quick_partial_and_resume(tmp_path):
    out = tmp_path / "pu"
    res = pusher.main(["--quick", "--out", str(out), "--max-stages", "1", "--test-games", "4", "--quiet"])
    assert [s["name"] for s in res["stages"]] == ["random"]
    res2 = pusher.main(["--quick", "--out", str(out), "--max-stages", "2", "--test-games", "4", "--quiet", "--resume"])
    assert [s["name"] for s in res2["stages"]][:3] == ["random", "discover_actions", "propose_s0"]
    check_artifacts(out, "pusher", pusher.SCORE_METRIC)


def test_cli_rejects_bad_perception(tmp_path):
    with pytest.raises(SystemExit):
        pusher.main(["--quick", "--out", str(tmp_path), "--perception", "sonar"])


def _exit_message(capsys, argv, mod=breakout) -> str:
    with pytest.raises(SystemExit) as e:
        mod.main(argv)
    assert e.value.code == 2  # argparse's usage error, before any heavy work
    return capsys.readouterr().err


def test_a_second_run_into_the_same_out_keeps_the_first(tmp_path, capsys):
    out = tmp_path / "pu"
    pusher.main(["--quick", "--out", str(out), "--max-stages", "1", "--test-games", "2", "--quiet"])
    before = (out / "metrics.jsonl").read_text()
    err = _exit_message(capsys, ["--quick", "--out", str(out), "--quiet"], pusher)
    assert "--resume" in err and "--overwrite" in err
    assert (out / "metrics.jsonl").read_text() == before and any((out / "stages").iterdir())
    # --overwrite starts again.
    pusher.main(["--quick", "--out", str(out), "--max-stages", "1", "--test-games", "2", "--quiet", "--overwrite"])
    assert (out / "metrics.jsonl").read_text().count('"event": "start"') == 1


def test_resume_of_a_directory_without_a_run_is_an_error(tmp_path, capsys):
    err = _exit_message(capsys, ["--quick", "--out", str(tmp_path / "typo"), "--resume", "--quiet"])
    assert "no run to resume" in err
    assert not (tmp_path / "typo" / "metrics.jsonl").exists()


@pytest.mark.parametrize("argv,match", [
    (["--frame-budget", "-5"], "must be >= 1"),
    (["--max-stages", "-1"], "must be >= 0"),
    (["--test-games", "0"], "must be >= 1"),
    (["--set", "evaluation.7.name=x"], "preset path"),
    (["--set", "random_framez=3"], "no field"),
    (["--set", "random_frames=0"], "positive int"),
    (["--set", "random_frames"], "PATH=VALUE"),
    (["--resume", "--overwrite"], "not allowed with"),
    (["--seed", "1", "--seeds", "0,1"], "not allowed with"),
    (["--seeds", "2-1"], "runs backwards"),
    (["--seeds", "0,0"], "repeated"),
    (["--seeds", "a"], "like 0,1,2 or 0-4"),
    (["--seed", "-1"], "must be >= 0"),
    (["--xla-cache", "/dev/null/xla"], "--xla-cache /dev/null/xla: Not a directory"),
    (["--xla-cache", "x", "--no-xla-cache"], "not allowed with"),
])
def test_bad_command_lines_name_the_problem(tmp_path, capsys, argv, match):
    err = _exit_message(capsys, ["--quick", "--out", str(tmp_path / "x"), "--quiet", *argv])
    assert match in err, err


def test_xla_cache_none_is_no_cache_and_a_directory_is_made(tmp_path):
    ap = breakout.parser(breakout.__doc__, "breakout")
    for argv, off, cache in ((["--xla-cache", "None"], True, None), (["--no-xla-cache"], True, None),
                             (["--xla-cache", str(tmp_path / "a" / "b")], False, tmp_path / "a" / "b"),
                             ([], False, runs.default_compilation_cache())):
        args = ap.parse_args(["--quick", "--out", str(tmp_path / "run"), *argv])
        breakout.configure(ap, args, "breakout", presets.quick("breakout"))
        assert (args.no_xla_cache, args.xla_cache) == (off, cache)
    assert (tmp_path / "a" / "b").is_dir()
    assert runs.default_compilation_cache() is not None  # the session's cache (conftest), not ~/.cache


def test_results_json_is_strict_and_the_curve_says_what_each_point_is():
    assert breakout.strict_json({"a": [1.0, float("nan")], "b": float("inf"), "c": "x"}) == {"a": [1.0, None], "b": None, "c": "x"}

    class R:
        curve = [[2000, 0.5], [9000, 3.0], [30000, 12.0]]
        log = [{"event": "added", "object": "obj1"}, {"event": "added", "object": "obj2"}]

    pts = breakout.curve_points(R())
    assert [p["label"] for p in pts] == ["random play", "+ obj1", "+ obj2"]
    assert [p["frames"] for p in pts] == [2000, 9000, 30000]


def test_set_reaches_any_config_field(tmp_path, capsys):
    res = breakout.main(["--quick", "--out", str(tmp_path / "x"), "--print-config", "--frame-budget", "1234",
                         "--set", "evaluation.1.es.population_size=12", "--set", "proposal.1.rank=count",
                         "--set", "mask_size=(2, 7)"])
    c = res["config"]
    assert c.evaluation[1].es.population_size == 12 and c.proposal[1].rank == "count"
    assert c.mask_size == (2, 7) and c.frame_budget == 1234
    assert "population_size=12" in capsys.readouterr().out
    assert not (tmp_path / "x").exists()  # nothing ran


def test_default_run_directory_names_the_seed(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "breakout-quick-seed3").mkdir(parents=True)
    (tmp_path / "runs" / "breakout-quick-seed3" / "notes.txt").write_text("mine")
    err = _exit_message(capsys, ["--quick", "--seed", "3", "--quiet"])
    assert "breakout-quick-seed3" in err


@pytest.mark.slow
@pytest.mark.parametrize("mod,env_key,extra", [(breakout, "breakout", []), (pusher, "pusher", []),
                                               (pusher, "pusher", ["--perception", "pixels"])])
def test_quick_preset_to_the_end(tmp_path, mod, env_key, extra):
    out = tmp_path / env_key
    res = mod.main(["--quick", "--out", str(out), "--quiet", *extra])
    check_artifacts(out, env_key, mod.SCORE_METRIC)
    recs = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert recs[-1]["event"] == "finished"
    perception = "pixels" if extra else None
    assert res["frames"] <= 2 * presets.quick(env_key, perception).frame_budget
    if env_key == "pusher":
        # The chain a user is promised: gripper, block, then the reward object
        # (from pixels, the objects the CNNs found, graded against ground
        # truth here only).
        added = [r["object"] for r in recs if r["event"] == "added"]
        if not extra:
            assert added == ["s0", "s2", "reward"], added
        else:
            assert added == ["obj1", "obj2", "reward"], added
            graded = {g["object"]: g["matches"] for g in res["grading"]}
            assert (graded["obj1"], graded["obj2"]) == ("gripper", "block"), res["grading"]
    check_test_score_reproduced(out)


@pytest.mark.slow
def test_full_breakout_loop_reaches_the_papers_score_from_pixels(tmp_path):
    """The full (non-quick) loop from pixels, seed 0: its first object is the
    paddle and its second the ball (graded against ground truth by this test
    only), and its final policy scores above random play and flat PPO given
    the frames the loop used. Flat PPO here sees the true state (positions
    and velocities): a stronger baseline than PPO on pixels, and far cheaper
    on this CPU (PPO on pixels: experiments.baselines, RESULTS.md)."""
    from experiments import baselines

    res = breakout.main(["--out", str(tmp_path / "bo"), "--seed", "0", "--quiet", "--test-games", "8"])
    grading = res["grading"]
    assert [g["matches"] for g in grading[:2]] == ["paddle", "ball"], grading
    assert all(g["within_2px"] >= 0.8 for g in grading[:2]), grading
    assert res["finished"], res["reason"]
    cfg = baselines.BaselineConfig(budget=res["frames"], test_games=8, test_steps=20_000)
    flat = {m: baselines.run_baseline(m, "breakout", jax.random.PRNGKey(0), cfg)["score"]
            for m in ("random", "ppo-state")}
    assert res["score"] > 2 * max(flat.values()) and res["score"] >= 10, (res["score"], flat)
    # The paper's result (Table II): 244 blocks per 5-ball game within 55.5k
    # frames, every frame any stage used counted.
    assert res["frames"] <= 55_500 and res["score"] >= 244, (res["frames"], res["score"])


@pytest.mark.slow
def test_full_pusher_loop_learns_gripper_block_and_reward_options(tmp_path):
    """Issue 14: the full pusher loop with perfect perception, seed 0 (the
    paper's setting): the gripper (s0) from the actions, the block (s2) from
    the gripper, then the reward object, near the target (s4), over the block
    options (Sec. IV.A); its reward option reaches the paper's success rate
    in the run's own 100-episode test (random block options: 13%; flat PPO on
    the true state: 3% after 8M steps; every seed: RESULTS.md). About 5
    minutes on 2 cores."""
    res = pusher.main(["--out", str(tmp_path / "pu"), "--seed", "0", "--quiet"])
    assert [(l["source"], l["target"], l["kind"]) for l in res["levels"]] == [
        ("actions", "s0", "object"), ("s0", "s2", "object"), ("s2", "s4", "reward")], res["levels"]
    assert res["finished"], res["reason"]
    assert res["score"] >= 0.9, {k: res[k] for k in ("score", "frames", "reason")}


@pytest.mark.slow
def test_full_pusher_loop_from_pixels_reaches_the_reward_level(tmp_path):
    """Issue 14: the full pusher loop from 84x84 frames, seed 0. The gripper
    is found from the actions and the block from the gripper (graded against
    ground truth by this test only); the gripper's rims, left visible by a
    mask too small, are not taken for a new object; the target, which never
    moves, is found by the reward-partner search; and the reward option over
    the block options succeeds far more often than random block options
    (13%). Seed 0's run with matched readouts (RESULTS.md) took 20 minutes
    on 2 cores and tested 1.00."""
    res = pusher.main(["--perception", "pixels", "--out", str(tmp_path / "px"), "--seed", "0", "--quiet",
                       "--test-games", "64"])
    assert [(l["source"], l["kind"]) for l in res["levels"]] == [
        ("actions", "object"), ("obj1", "object"), ("obj2", "reward")], res["levels"]
    graded = {g["object"]: g for g in res["grading"]}
    assert (graded["obj1"]["matches"], graded["obj2"]["matches"]) == ("gripper", "block"), res["grading"]
    assert min(graded["obj1"]["within_2px"], graded["obj2"]["within_2px"]) >= 0.9, res["grading"]
    partner = res["levels"][-1]["target"]
    assert graded[partner]["matches"] == "target" and graded[partner]["within_2px"] >= 0.8, res["grading"]
    assert res["finished"], res["reason"]
    assert res["score"] >= 0.5, res["score"]


def test_seeds_runs_each_seed_in_a_process_of_its_own_and_writes_one_aggregate_table(tmp_path, monkeypatch):
    from experiments import breakout

    short = ["--quick", "--max-stages", "1", "--test-games", "2", "--quiet"]
    alone = pusher.main(short + ["--seed", "2", "--out", str(tmp_path / "alone"), "--xla-cache", str(tmp_path / "x1")])

    def here(*a, **k):
        raise AssertionError("a seed of --seeds ran in the calling process")

    # The seeds run in spawned processes, which import the module afresh: this one is never called.
    monkeypatch.setattr(breakout, "run_experiment", here)
    out = tmp_path / "many"
    agg = pusher.main(short + ["--seeds", "0,2", "--out", str(out), "--xla-cache", str(tmp_path / "xla")])
    assert agg["seeds"] == [0, 2] and [r["seed"] for r in agg["runs"]] == [0, 2]
    # ... and give what a --seed run gives.
    assert {k: agg["runs"][1][k] for k in ("frames", "score", "curve", "levels")} == \
        {k: alone[k] for k in ("frames", "score", "curve", "levels")}
    for seed in (0, 2):
        assert json.loads((out / f"seed{seed}" / "results.json").read_text())["seed"] == seed
    saved = json.loads((out / "seeds.json").read_text())
    assert saved["seeds"] == [0, 2] and saved["score"]["min"] <= saved["score"]["median"] <= saved["score"]["max"]
    rows = [l for l in (out / "seeds.md").read_text().splitlines() if l.startswith("| ")]
    assert [r.split("|")[1].strip() for r in rows[1:]] == ["0", "2", "median [min, max]"]
    assert Image.open(out / "seeds.png").size[0] > 300
    # The programs the seeds compiled are kept for the next (one subfolder for this platform).
    (kept,) = (tmp_path / "xla").iterdir()
    assert kept.name.startswith("cpu-") and len(list(kept.iterdir())) >= 4
    # A second call into the same directory keeps the runs unless told otherwise.
    with pytest.raises(SystemExit):
        pusher.main(["--quick", "--seeds", "0,2", "--out", str(out), "--quiet"])


@pytest.mark.parametrize("mod", ["breakout", "pusher", "sweep", "baselines", "compare"])
def test_help_is_plain_text_with_the_defaults(mod, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        importlib.import_module(f"experiments.{mod}").main(["--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert e.value.code == 0 and ":func:" not in text and "``" not in text and ":class:" not in text
    if mod in ("breakout", "pusher"):
        assert "--seeds LIST" in text and "(default: 0)" in text and "with --quick)" in text
        assert "(default: None)" not in text and "(default: False)" not in text


def test_learning_curve_references_are_the_paper_and_the_baselines(tmp_path):
    from experiments import baselines as bl

    for seed, (frames, score) in enumerate([(100_000, 2.0), (100_000, 4.0), (120_000, 9.0)]):
        bl.write_results({"method": "PPO-pixels", "env": "breakout", "seed": seed, "frames": frames, "score": score,
                          "score_metric": "blocks per 5-ball game", "curve": [[frames, score]]},
                         tmp_path / f"ppo{seed}")
    bl.write_results({"method": "Random", "env": "pusher", "seed": 0, "frames": 0, "score": 0.0,
                      "score_metric": "success rate", "curve": []}, tmp_path / "rnd")
    refs = breakout.references_for("breakout", tmp_path)
    assert refs == [{"label": "paper: HyPE", "frames": 55_500, "score": 244.0},
                    {"label": "PPO-pixels (n=3, median)", "frames": 100_000.0, "score": 4.0}]
    assert breakout.references_for("pusher", tmp_path / "absent") == []
    assert [r["label"] for r in breakout.references_for("pusher", tmp_path)] == ["Random (n=1, median)"]


def test_grading_covers_the_reward_levels_partner():
    # From pixels the pusher's target is no learned object (nothing moves it)
    # but the reward level's partner; the ground-truth grading includes it.
    import types

    from hypejax import perception
    from tests.test_loop import _IntensityCentroid

    def obj(name, value):
        return {"name": name, "source": "obj2", "level": 3, "f1": 0.5,
                "perception": perception.learned(_IntensityCentroid(value), None)}

    result = types.SimpleNamespace(objects=[], partners=[obj("obj3", 1.0)])
    rows = breakout.grade_extractors("Pusher-pixels", (), result, jax.random.PRNGKey(0), 200)
    assert [(r["object"], r["matches"]) for r in rows] == [("obj3", "target")] and rows[0]["within_2px"] >= 0.9, rows
    result = types.SimpleNamespace(objects=[obj("obj2", 2.0 / 3.0)], partners=[])
    assert [r["matches"] for r in breakout.grade_extractors("Pusher-pixels", (), result, jax.random.PRNGKey(0), 200)] \
        == ["block"]
