"""The automatic HyPE loop: resumption, checkpoint refusal, no ground truth.

Budgets are tiny (the pusher with perfect perception, a few hundred PPO steps)
and the causal test is off (``causal_test=False``), so options pass: these tests check
the orchestration (stages, keys, checkpoints, the ledger and the log), not
learning, which tests/test_evaluation.py and the experiments cover.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hypejax import checkpoint, loop, stages
from hypejax import proposal as prop
from hypejax import discovery as disc
from hypejax import extractors as ex
from hypejax import evaluation as ev
from hypejax import perception as pe
from hypejax import hierarchy, networks, rollouts


def tiny_pusher(**kw) -> loop.HyPEConfig:
    base = ev.EvaluationConfig()
    e = dataclasses.replace(
        base,
        ppo=dataclasses.replace(base.ppo, num_envs=2, num_steps=32, total_timesteps=128, update_epochs=1, num_minibatches=1),
        eval_envs=2, eval_steps=16, embed_dim=16,
        # Always confirmed, so that a level is added and its params compared.
        causal_test=False,
    )
    cfg = loop.HyPEConfig(
        env_name="Pusher", perception="state", random_frames=400, hold_mean=3.0, record_frames=200,
        eps_f1_state=(0.2, 0.02), eps_prox=8.0,
        proposal=dataclasses.replace(prop.ProposalConfig(), min_count=5),
        evaluation=(e,), reward_threshold=2.0, score_envs=2, score_steps=32,
        frame_budget=50_000, max_iterations=2,
    )
    return dataclasses.replace(cfg, **kw)


def decisions(log):
    """The log without timings."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in log]


def level_params(result):
    return [jax.tree.map(np.asarray, l.params) for l in result.hierarchy.levels]


def assert_trees_equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(x, y)


def _forbid_true_positions(monkeypatch, env):
    def boom(self, state):
        raise AssertionError("the HyPE loop read ground truth (true_positions)")

    # Compiled programs cached from other tests would not be traced again.
    jax.clear_caches()
    monkeypatch.setattr(type(env), "true_positions", boom)


def _run_forbidding_ground_truth(d, cfg, seed):
    env, _ = envs.make("Pusher")
    with pytest.MonkeyPatch.context() as mp:
        _forbid_true_positions(mp, env)
        return loop.run(env, cfg, jax.random.PRNGKey(seed), run_dir=d, verbose=False)


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """Three stages (random data, Eq. 4 test, proposal) of the pusher loop,
    with ground truth forbidden: the loop never calls ``true_positions``."""
    d = tmp_path_factory.mktemp("short")
    return d, _run_forbidding_ground_truth(d, tiny_pusher(max_stages=3), 3)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """Five stages, through an evaluation that adds a level (slow: PPO compiles)."""
    d = tmp_path_factory.mktemp("full")
    return d, _run_forbidding_ground_truth(d, tiny_pusher(max_stages=5), 3)


def test_short_run_decisions_and_log(short):
    d, r = short
    assert [s["name"] for s in r.stages] == ["random", "discover_actions", "propose_s0"]
    assert not r.finished and r.hierarchy.depth == 0
    assert r.frames == sum(s["frames"] for s in r.stages) == sum(r.ledger.values()) > 0
    lines = [json.loads(l) for l in (d / loop.LOG_NAME).read_text().splitlines()]
    assert decisions(lines) == decisions(r.log)
    rec = [x for x in lines if x["event"] == "discovery"][0]
    # Perfect perception: the gripper slice s0 correlates with the actions.
    assert rec["source"] == "actions" and rec["target"] == "s0" and rec["f1"] > rec["eps_f1"]
    prop_rec = [x for x in lines if x["event"] == "proposal"][0]
    assert prop_rec["num"] >= 1 and len(prop_rec["means"]) == prop_rec["num"]


def test_resume_after_first_stage_equals_uninterrupted_short(tmp_path, short):
    _, full = short
    cfg = tiny_pusher()
    r1 = loop.run("Pusher", dataclasses.replace(cfg, max_stages=1), jax.random.PRNGKey(3), run_dir=tmp_path, verbose=False)
    assert not r1.finished and [s["name"] for s in r1.stages] == ["random"]
    r2 = loop.run("Pusher", dataclasses.replace(cfg, max_stages=2), jax.random.PRNGKey(3), run_dir=tmp_path,
                  resume=True, verbose=False)
    assert [s["name"] for s in r2.stages] == [s["name"] for s in full.stages]
    assert decisions(r2.log) == decisions(full.log)
    assert r2.ledger == full.ledger
    assert_trees_equal(r2.data, full.data)


@pytest.mark.slow
def test_uninterrupted_run_adds_a_level_and_accounts_frames(uninterrupted):
    d, r = uninterrupted
    names = [s["name"] for s in r.stages]
    assert names[:5] == ["random", "discover_actions", "propose_s0", "evaluate_s0", "record"]
    assert r.hierarchy.depth == 1 and r.objects[0]["name"] == "s0"  # the gripper slice
    # The ledger is the sum of the stages' frames, and evaluation's own count.
    assert r.frames == sum(s["frames"] for s in r.stages) == sum(r.ledger.values())
    ev_rec = [x for x in r.log if x["event"] == "evaluation"][0]
    assert r.ledger["evaluate_s0"] == ev_rec["frames"] > 0
    lines = [json.loads(l) for l in (d / loop.LOG_NAME).read_text().splitlines()]
    assert decisions(lines) == decisions(r.log)
    assert {"discovery", "proposal", "evaluation", "added", "record"} <= {x["event"] for x in lines}


@pytest.mark.slow
def test_resume_after_first_stage_equals_uninterrupted(tmp_path, uninterrupted):
    _, full = uninterrupted
    cfg = tiny_pusher()
    loop.run("Pusher", dataclasses.replace(cfg, max_stages=1), jax.random.PRNGKey(3), run_dir=tmp_path, verbose=False)
    r2 = loop.run("Pusher", dataclasses.replace(cfg, max_stages=4), jax.random.PRNGKey(3), run_dir=tmp_path,
                  resume=True, verbose=False)
    assert [s["name"] for s in r2.stages] == [s["name"] for s in full.stages]
    assert_trees_equal(level_params(r2), level_params(full))
    assert decisions(r2.log) == decisions(full.log)
    assert r2.ledger == full.ledger
    assert_trees_equal(r2.data, full.data)
    lines = [json.loads(l) for l in (tmp_path / loop.LOG_NAME).read_text().splitlines()]
    assert decisions(lines) == decisions(full.log)
    # Resuming the finished snapshot rebuilds the same hierarchy from disk.
    r3 = loop.run("Pusher", dataclasses.replace(cfg, max_stages=0), jax.random.PRNGKey(3), run_dir=tmp_path,
                  resume=True, verbose=False)
    assert_trees_equal(level_params(r3), level_params(full))


def test_resume_with_other_seed_or_config_is_refused(short):
    d, _ = short
    with pytest.raises(checkpoint.CheckpointError, match="key"):
        loop.run("Pusher", tiny_pusher(max_stages=1), jax.random.PRNGKey(4), run_dir=d, resume=True, verbose=False)
    with pytest.raises(checkpoint.CheckpointError, match="config_hash"):
        loop.run("Pusher", tiny_pusher(max_stages=1, random_frames=500), jax.random.PRNGKey(3), run_dir=d,
                 resume=True, verbose=False)


def test_corrupted_checkpoint_is_refused(short, tmp_path):
    import shutil

    d, _ = short
    shutil.copytree(d, tmp_path / "run")
    # The random-data stage holds D's first chunk, which every later stage needs
    # (a torn *last* stage is skipped instead: see the test below).
    first = sorted((tmp_path / "run" / "stages").iterdir())[0]
    raw = bytearray((first / "arrays.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (first / "arrays.npz").write_bytes(bytes(raw))
    with pytest.raises(checkpoint.CheckpointError, match="corrupted"):
        loop.run("Pusher", tiny_pusher(max_stages=1), jax.random.PRNGKey(3), run_dir=tmp_path / "run",
                 resume=True, verbose=False)


def test_config_hash_ignores_max_stages_only():
    a = tiny_pusher()
    assert loop.config_hash(a) == loop.config_hash(dataclasses.replace(a, max_stages=3))
    assert loop.config_hash(a) != loop.config_hash(dataclasses.replace(a, random_frames=401))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="perception"):
        loop.HyPEConfig(perception="lidar")
    with pytest.raises(ValueError, match="random_frames"):
        loop.HyPEConfig(random_frames=0)
    with pytest.raises(ValueError, match="pixels"):
        # Pixel perception on a state env.
        loop.run("Pusher", tiny_pusher(perception="pixels"), jax.random.PRNGKey(0), verbose=False)
    with pytest.raises(TypeError, match="HyPEConfig"):
        loop.run("Pusher", {"random_frames": 10}, jax.random.PRNGKey(0), verbose=False)
    with pytest.raises(ValueError, match="run_dir"):
        loop.run("Pusher", tiny_pusher(), jax.random.PRNGKey(0), resume=True, verbose=False)


def test_pixel_loop_never_reads_ground_truth(monkeypatch, tmp_path):
    """Breakout from pixels: random data, paddle discovery from the actions
    (a tiny search), proposal; objects come only from the learned extractor."""
    env, _ = envs.make("Breakout")
    _forbid_true_positions(monkeypatch, env)
    search = dataclasses.replace(disc.PADDLE_SEARCH, population=8, generations=3, restarts=0, window=32, num_windows=4)
    cfg = loop.HyPEConfig(
        env_name="Breakout", perception="pixels", random_frames=300, discovery_primitive=search,
        score_envs=1, score_steps=16, max_stages=3,
    )
    r = loop.run(env, cfg, jax.random.PRNGKey(0), run_dir=tmp_path, verbose=False)
    assert [s["name"] for s in r.stages][:2] == ["random", "discover_actions"]
    rec = [x for x in r.log if x["event"] == "discovery"][0]
    assert rec["source"] == "actions" and 0.0 <= rec["f1"] <= 1.0
    assert all(np.isfinite(p[1]) for p in r.curve)
    # Resuming after the discovery stage rebuilds the learned extractor (and
    # its masking) from the checkpoint: the proposal is the same.
    d2 = tmp_path / "resumed"
    loop.run(env, dataclasses.replace(cfg, max_stages=2), jax.random.PRNGKey(0), run_dir=d2, verbose=False)
    r2 = loop.run(env, dataclasses.replace(cfg, max_stages=1), jax.random.PRNGKey(0), run_dir=d2, resume=True,
                  verbose=False)
    assert decisions(r2.log) == decisions(r.log)


def test_load_hierarchy_of_a_run(short, tmp_path):
    d, r = short
    compiled = []
    listener = lambda event, secs, **kw: (compiled.append(kw.get("fun_name", "?"))
                                          if event.endswith("backend_compile_duration") else None)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        loaded = loop.load_hierarchy(d)  # shapes by eval_shape: nothing is compiled (it took ~10 s)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    # Array conversions compile (milliseconds); no network is initialised or applied.
    assert not [n for n in compiled if any(w in n for w in ("init", "apply", "dot_general", "conv"))], compiled
    h, objects = loaded.hierarchy, loaded.objects
    assert h.depth == r.hierarchy.depth and h.num_primitives == r.hierarchy.num_primitives
    assert [o["name"] for o in objects] == [o["name"] for o in r.objects]
    assert (loaded.env, loaded.perception) == ("Pusher", "state")
    env, _ = envs.make(loaded.env, **dict(loaded.env_overrides))
    assert env.num_actions == h.num_primitives
    with pytest.raises(checkpoint.CheckpointError, match="no hierarchy"):
        loop.load_hierarchy(tmp_path)


@pytest.mark.slow
def test_load_hierarchy_restores_levels(uninterrupted):
    d, r = uninterrupted
    h, objects, *_ = loop.load_hierarchy(d)
    assert h.depth == r.hierarchy.depth == 1 and objects[0]["name"] == "s0"
    for a, b in zip(jax.tree.leaves(h), jax.tree.leaves(r.hierarchy)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("retries", [0, 1])
def test_exhausted_sources_record_more_data_and_retry(tmp_path, retries):
    # An Eq. (4) threshold above any F1: every discovery fails.
    cfg = tiny_pusher(eps_f1_state=(2.0, 2.0), max_retries=retries)
    r = loop.run("Pusher", cfg, jax.random.PRNGKey(0), run_dir=tmp_path, verbose=False)
    names = [s["name"] for s in r.stages]
    assert names == ["random", "discover_actions"] + ["record", "discover_actions"] * retries
    assert r.finished and not r.success and "no source" in r.reason
    ex = [x for x in r.log if x["event"] == "sources_exhausted"]
    assert [x["retries"] for x in ex] == list(range(retries + 1))
    assert r.ledger.get("record", 0) == retries * cfg.record_frames
    assert len(r.data.actions) == cfg.random_frames + retries * cfg.record_frames


def test_a_record_in_chunks_goes_on_while_no_source_yields_an_object_then_retries(tmp_path):
    # Every discovery fails. Random play is no record: the first miss counts
    # a retry; that retry's record then comes in chunks of 50 until all 200
    # frames of it are recorded, and only then is the next miss final.
    cfg = tiny_pusher(eps_f1_state=(2.0, 2.0), max_retries=1, record_chunk=50)
    r = loop.run("Pusher", cfg, jax.random.PRNGKey(0), run_dir=tmp_path, verbose=False)
    names = [s["name"] for s in r.stages]
    assert names == ["random", "discover_actions"] + ["record", "discover_actions"] * 4
    assert [x["frames"] for x in r.log if x["event"] == "record"] == [50] * 4
    assert [x["recorded"] for x in r.log if x["event"] == "record_more"] == [50, 100, 150]
    assert [x["retries"] for x in r.log if x["event"] == "sources_exhausted"] == [0, 1]
    assert r.finished and "no source" in r.reason
    assert r.ledger["record"] == cfg.record_frames and len(r.data.actions) == cfg.random_frames + cfg.record_frames


def _proposing(monkeypatch, cfg, largest_dropped, recorded, num=1):
    """``stages.propose`` on D of 400 + 200 frames, a record of ``recorded``
    frames under way, with the DP-GMM's outcome made up: ``num`` hypotheses
    and a dropped cluster of ``largest_dropped`` points."""
    env, params = envs.make("Pusher")
    ctx = stages.Context(env, params, cfg)
    h = hierarchy.hierarchy(env.num_actions)
    d = rollouts.record(env, params, jax.random.PRNGKey(0), 600, h, 3.0)
    hyps = prop.make_hypotheses(np.tile([[0.0, 3.0]], (num, 1)), 0.5, [20] * num).replace(
        diagnostics=(("largest_dropped", largest_dropped), ("num_points", 20 * num + largest_dropped)))
    monkeypatch.setattr(stages.prop, "propose", lambda *a, **k: hyps)
    state = stages.LoopState(hierarchy=h, data=(d,), data_stages=("00_random",), recorded=recorded,
                             candidate=stages.Candidate("object", "actions", "s0", 0.5, pe.state_slice(0)))
    return stages.propose(ctx, state, jax.random.PRNGKey(1))


@pytest.mark.parametrize("largest_dropped, recorded, chunk, more", [
    (3, 200, 200, True),    # 3 points in 600 frames: 7 by 1,400, min_count 5
    (2, 200, 200, False),   # 2 points: 4.7 by 1,400
    (3, 1000, 200, False),  # the record is spent
    (3, 0, 200, False),     # no record under way (random play)
    (3, 200, 0, False),     # one record, not in chunks
])
def test_a_record_in_chunks_goes_on_while_a_group_under_min_count_would_reach_it(monkeypatch, largest_dropped,
                                                                                   recorded, chunk, more):
    cfg = tiny_pusher(record_frames=1000, record_chunk=chunk)
    state, events = _proposing(monkeypatch, cfg, largest_dropped, recorded)
    asked = [f for e, f in events if e == "record_more"]
    assert bool(asked) == more
    if more:
        assert state.needs_data and state.candidate is None and loop.next_stage(state)[0] == "record"
        assert asked[0]["recorded"] == recorded and f"min_count={cfg.proposal.min_count}" in asked[0]["why"]
    else:
        assert not state.needs_data and state.candidate.hypotheses.num == 1


def test_record_chunk_is_validated():
    with pytest.raises(ValueError, match="record_chunk"):
        tiny_pusher(record_chunk=-1)


def test_max_retries_is_validated():
    with pytest.raises(ValueError, match="max_retries"):
        tiny_pusher(max_retries=-1)


def _tiny_reward_eval() -> ev.EvaluationConfig:
    base = tiny_pusher().evaluation[0]
    return dataclasses.replace(
        base, option_env=dataclasses.replace(base.option_env, reward_source="extrinsic", eps_prox=12.0),
        name="reward")


def _at_reward_candidate(cfg):
    """(ctx, state, proposal events) with the reward candidate proposed on a made-up D."""
    env, params = envs.make("Pusher")
    ctx = stages.Context(env, params, cfg)
    # Stages driven directly: Alg. 1 until the gripper's level is added.
    state = stages.LoopState(hierarchy=hierarchy.hierarchy(env.num_actions))
    while state.hierarchy.depth < 1 and not state.finished:
        _, stage = loop.next_stage(state)
        state, _ = stage(ctx, state, jax.random.fold_in(jax.random.PRNGKey(0), state.stage))
        state = dataclasses.replace(state, stage=state.stage + 1)
    assert state.hierarchy.depth == 1 and state.objects[-1].name == "s0"
    # D where the gripper (s0) is beside the block (s2) all the time but near
    # the target (s4) only when the reward changes: both pairs are proximate
    # at every reward change (precision 1), only s4's proximity is specific.
    t = 600
    obs = np.zeros((t, 6), np.float32)
    obs[:, 0:2] = (40, 40)
    obs[:, 2:4] = (40, 47)
    obs[:, 4:6] = (10, 70)
    hits = np.arange(50, t, 60)
    obs[hits, 4:6] = (40, 32)
    reward = np.zeros(t, np.float32)
    reward[hits] = 1.0
    done = np.zeros(t, bool)
    done[hits] = True
    d = rollouts.Dataset(obs=obs, actions=np.zeros(t, np.int32), options=np.zeros(t, np.int32), done=done,
                         life_lost=np.zeros(t, bool), reward=reward)
    # Every physical source tried: Alg. 1 turns to the reward object.
    state = dataclasses.replace(state, data=(d,), source=len(state.sources()), needs_data=False, candidate=None)
    assert loop.next_stage(state)[0] == "propose_reward"
    state, events = stages.propose_reward(ctx, state, jax.random.PRNGKey(1))
    return ctx, state, events


def test_reward_stage_picks_the_partner_of_reward_changes_and_adds_a_reward_level(tmp_path):
    ctx, state, events = _at_reward_candidate(tiny_pusher(reward_evaluation=_tiny_reward_eval(), max_iterations=4))
    props = {f["target"]: f for e, f in events if e == "reward_proposal"}
    assert set(props) == {"s2", "s4"}
    assert props["s2"]["diagnostics"]["precision"] == props["s4"]["diagnostics"]["precision"] == 1.0
    assert props["s4"]["diagnostics"]["f1"] > props["s2"]["diagnostics"]["f1"]
    assert state.candidate.kind == "reward" and state.candidate.partner == "s4"
    np.testing.assert_allclose(np.asarray(state.candidate.hypotheses.means), [[1.0]])
    assert loop.next_stage(state)[0] == "evaluate_reward"
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(2))  # always confirmed here
    ev_rec = [f for e, f in events if e == "evaluation"][-1]
    assert ev_rec["target"] == "reward" and ev_rec["partner"] == "s4" and ev_rec["confirmed"]
    assert dict(state.ledger)["evaluate_reward"] == ev_rec["frames"] > 0
    assert state.hierarchy.depth == 2 and state.levels[-1].kind == "reward"
    top = state.hierarchy.levels[-1]
    assert top.source.start == 0 and top.target.start == 4 and top.num_actions == state.hierarchy.levels[0].num_options
    # Not a located object: the reward level adds no discovery source, but
    # its partner is kept (with its perception) for the result and grading.
    assert [o.name for o in state.objects] == ["s0"]
    assert [(o.name, o.source, o.level) for o in state.partners] == [("s4", "s0", 2)]
    assert state.partners[0].perception.start == 4
    res = loop.result_of(state, [])
    assert [p["name"] for p in res.partners] == ["s4"] and [o["name"] for o in res.objects] == ["s0"]
    checkpoint.save_tree(tmp_path / "s", state)
    assert checkpoint.load_tree(tmp_path / "s")[0].partners == state.partners
    # Nothing can be added above a reward level: the loop ends there, on its score.
    assert state.finished and loop.next_stage(state) is None
    assert state.success or "no level can be added above it" in state.reason


def test_a_reward_level_below_the_threshold_is_learned_again_with_twice_the_budget(tmp_path):
    # Threshold 2.0: one success per episode at most, so no reward level reaches it.
    cfg = tiny_pusher(reward_evaluation=_tiny_reward_eval(), max_iterations=6, max_relearns=1)
    ctx, state, _ = _at_reward_candidate(cfg)
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(2))
    first = [f for e, f in events if e == "evaluation"][-1]
    scores = [f["best"] for e, f in events if e == "added"]
    relearn = [f for e, f in events if e == "relearn"]
    assert len(relearn) == 1 and relearn[0]["budget_factor"] == 2.0 and relearn[0]["attempt"] == 1
    # The level is off H again, kept with its score, and the same candidate is next.
    assert not state.finished and state.relearns == 1 and state.hierarchy.depth == 1
    assert state.kept[0] == relearn[0]["kept_score"] and state.kept[1].depth == 2
    assert state.candidate.kind == "reward" and loop.next_stage(state)[0] == "evaluate_reward"
    # The state between the two tries survives a checkpoint.
    checkpoint.save_tree(tmp_path / "s", state)
    back, _ = checkpoint.load_tree(tmp_path / "s")
    assert back.relearns == 1 and back.kept[0] == state.kept[0] and back.kept[2] == state.kept[2]
    assert_trees_equal(back.kept[1], state.kept[1])
    state, events = stages.evaluate(ctx, back, jax.random.PRNGKey(3))
    second = [f for e, f in events if e == "evaluation"][-1]
    # Twice the training steps (128 -> 256), the same causal-test rollouts.
    assert second["frames"] - first["frames"] == 128
    assert dict(state.ledger)["evaluate_reward"] == first["frames"] + second["frames"]
    assert state.finished and not state.success and "best reward level" in state.reason
    assert state.hierarchy.depth == 2 and state.levels[-1].kind == "reward" and state.kept == ()
    scores += [f["best"] for e, f in events if e == "added"]
    # The better of the two is on H and is the run's last score.
    assert len(scores) == 2 and state.curve[-1][1] == max(scores)


def test_a_reward_level_learned_again_from_its_last_try_starts_from_that_policy(tmp_path):
    # A learning rate of ~0: training leaves a policy where it started, so the
    # re-learn's policy is its starting point.
    still = _tiny_reward_eval()
    still = dataclasses.replace(still, ppo=dataclasses.replace(still.ppo, lr=1e-12))
    cfg = tiny_pusher(reward_evaluation=still, max_iterations=6, max_relearns=1, relearn_scale=1.0,
                      relearn_from="last")
    ctx, state, _ = _at_reward_candidate(cfg)
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(2))
    first_eval = [f for e, f in events if e == "evaluation"][-1]
    relearn = [f for e, f in events if e == "relearn"]
    assert not first_eval["warm_start"] and relearn[0]["start"] == "last" and relearn[0]["budget_factor"] == 1.0
    first = state.kept[1].levels[-1].params
    assert_trees_equal(state.warm, first)
    # The starting point survives a checkpoint between the tries.
    checkpoint.save_tree(tmp_path / "s", state)
    back, _ = checkpoint.load_tree(tmp_path / "s")
    assert_trees_equal(back.warm, first)
    state, events = stages.evaluate(ctx, back, jax.random.PRNGKey(3))
    second_eval = [f for e, f in events if e == "evaluation"][-1]
    assert second_eval["warm_start"] and second_eval["frames"] == first_eval["frames"]
    assert state.finished and state.hierarchy.depth == 2
    second = state.warm
    for a, b in zip(jax.tree.leaves(second), jax.tree.leaves(first)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    # From scratch, the same key gives another policy.
    scratch = dataclasses.replace(cfg, relearn_from="scratch")
    ctx2 = stages.Context(ctx.env, ctx.env_params, scratch)
    state2, _ = stages.evaluate(ctx2, dataclasses.replace(back, warm=None), jax.random.PRNGKey(3))
    other = state2.warm
    assert max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree.leaves(other), jax.tree.leaves(first))) > 1e-3


@pytest.mark.parametrize("threshold, near", [(0.7, True), (0.95, False)])
def test_near_relearns_a_try_whose_success_bound_reaches_the_threshold_further_and_others_from_scratch(threshold,
                                                                                                        near):
    # Two scoring episodes without a success bound the rate at 0.776: a
    # threshold of 0.7 may be met already, 0.95 may not.
    cfg = tiny_pusher(reward_evaluation=_tiny_reward_eval(), max_iterations=6, max_relearns=1,
                      relearn_from="near", reward_threshold=threshold)
    ctx, state, _ = _at_reward_candidate(cfg)
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(2))
    added = [f for e, f in events if e == "added"][-1]
    relearn = [f for e, f in events if e == "relearn"][-1]
    bound = float(stages.success_upper_bound(added["best"] * added["score_episodes"], added["score_episodes"],
                                             cfg.stop_z))
    assert (bound >= threshold) == near
    assert relearn["start"] == ("last" if near else "scratch")
    assert relearn["budget_factor"] == (1.0 if near else cfg.relearn_scale)
    assert (state.warm is not None) == near
    first_frames = [f for e, f in events if e == "evaluation"][-1]["frames"]
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(3))
    second = [f for e, f in events if e == "evaluation"][-1]
    assert second["warm_start"] == near
    # 128 training steps again (trained further), or twice them from scratch.
    assert second["frames"] - first_frames == (0 if near else 128)


def test_a_reward_level_whose_ppo_reaches_its_stop_return_is_charged_the_frames_it_used():
    r = _tiny_reward_eval()
    budget = 4 * r.ppo.batch_size
    # Any return reaches -1: PPO stops after the first update that finishes an
    # episode (8-step episodes: every update of 32 steps finishes some).
    r = dataclasses.replace(r, ppo=dataclasses.replace(r.ppo, stop_return=-1.0, stop_episodes=1, total_timesteps=budget))
    cfg = tiny_pusher(reward_evaluation=r, max_iterations=6)
    ctx, state, _ = _at_reward_candidate(cfg)
    ctx = stages.Context(ctx.env, ctx.env_params.replace(max_steps_in_episode=8), cfg)
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(2))
    evaluation = [f for e, f in events if e == "evaluation"][-1]
    assert evaluation["train_stopped_at"] == r.ppo.batch_size
    measuring = 2 * r.eval_envs * r.eval_steps
    assert evaluation["frames"] == r.ppo.batch_size + measuring < budget + measuring
    assert dict(state.ledger)["evaluate_reward"] == evaluation["frames"]
    assert any("reached its stop return" in str(f) for e, f in events if e is None)


def test_success_upper_bound_is_clopper_pearson():
    from scipy import stats

    np.testing.assert_allclose(stages.success_upper_bound([26, 25, 0], [32, 32, 2], 1.645),
                               [stats.beta.ppf(stats.norm.cdf(1.645), 27, 6), stats.beta.ppf(stats.norm.cdf(1.645), 26, 7),
                                1 - (1 - stats.norm.cdf(1.645)) ** 0.5], rtol=1e-9)
    assert stages.success_upper_bound(32, 32, 1.645) == 1.0
    b = stages.success_upper_bound(np.arange(33), 32, 1.645)
    assert np.all(np.diff(b) > 0) and b[26] > 0.9 > b[25]


def test_a_reward_level_below_the_threshold_on_every_try_has_the_level_below_it_learned_again(tmp_path):
    # Threshold 2.0: no reward level reaches it. max_relearns 0, relearn_below 1.
    cfg = tiny_pusher(reward_evaluation=_tiny_reward_eval(), max_iterations=6, relearn_below=1)
    ctx, state, _ = _at_reward_candidate(cfg)
    cand, gripper_cand, n_data = state.candidate, state.below, len(state.data)
    assert gripper_cand.name == "s0" and gripper_cand.hypotheses is not None
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(2))
    first = [f["best"] for e, f in events if e == "added"]
    again = [f for e, f in events if e == "relearn_below"]
    assert len(again) == 1 and again[0]["target"] == "s0" and again[0]["kept_score"] == first[0]
    # The gripper level is off H with the reward level above it; the same
    # gripper candidate is next, and the reward candidate waits.
    assert not state.finished and state.hierarchy.depth == 0 and state.levels == () and state.objects == ()
    assert state.candidate == gripper_cand and state.pending == cand and state.below_relearns == 1
    assert state.kept[0] == first[0] and state.kept[1].depth == 2 and [o.name for o in state.kept[3]] == ["s0"]
    assert loop.next_stage(state)[0] == "evaluate_s0"
    checkpoint.save_tree(tmp_path / "s", state)
    back, _ = checkpoint.load_tree(tmp_path / "s")
    for a, b in ((back.pending, state.pending), (back.candidate, state.candidate)):
        assert (a.kind, a.source, a.name, a.partner) == (b.kind, b.source, b.name, b.partner)
        np.testing.assert_array_equal(np.asarray(a.hypotheses.means), np.asarray(b.hypotheses.means))
    assert [o.name for o in back.kept[3]] == ["s0"]
    gripper_frames = dict(back.ledger)["evaluate_s0"]
    state, events = stages.evaluate(ctx, back, jax.random.PRNGKey(3))
    # Learned again on its own budget, then straight to the waiting reward
    # candidate: no data is recorded in between.
    assert dict(state.ledger)["evaluate_s0"] == 2 * gripper_frames
    assert state.hierarchy.depth == 1 and [o.name for o in state.objects] == ["s0"] and state.pending is None
    assert state.candidate == cand and loop.next_stage(state)[0] == "evaluate_reward" and len(state.data) == n_data
    assert_trees_equal(state.kept[1].levels[0].hypotheses, state.hierarchy.levels[0].hypotheses)
    state, events = stages.evaluate(ctx, state, jax.random.PRNGKey(4))
    second = [f["best"] for e, f in events if e == "added"]
    # Nothing left to learn again: the loop ends on the better reward level.
    assert state.finished and not state.success and "best reward level" in state.reason
    assert state.hierarchy.depth == 2 and state.levels[-1].kind == "reward" and state.kept == ()
    assert [o.name for o in state.objects] == ["s0"] and state.curve[-1][1] == max(first + second)


def test_max_relearns_and_relearn_scale_are_validated():
    with pytest.raises(ValueError, match="relearn_below"):
        tiny_pusher(relearn_below=-1)
    with pytest.raises(ValueError, match="max_relearns"):
        tiny_pusher(max_relearns=-1)
    with pytest.raises(ValueError, match="relearn_scale"):
        tiny_pusher(relearn_scale=0.0)
    with pytest.raises(ValueError, match="relearn_from"):
        tiny_pusher(relearn_from="best")
    with pytest.raises(ValueError, match="success rate"):
        tiny_pusher(relearn_from="near")  # its threshold, 2.0, is not a success rate
    with pytest.raises(ValueError, match="success rate"):
        tiny_pusher(relearn_from="near", reward_threshold=0.9, stop_rule="evaluation")


@dataclasses.dataclass(frozen=True)
class _IntensityCentroid:
    """A stand-in for a learned extractor: the centroid of the pixels of one intensity."""

    value: float

    def __call__(self, params, obs):
        m = (jnp.abs(jnp.asarray(obs) - self.value) < 0.05).astype(jnp.float32)
        n = jnp.maximum(m.sum(), 1.0)
        return jnp.stack([(m.sum(1) * jnp.arange(84)).sum() / n + 0.5, (m.sum(0) * jnp.arange(84)).sum() / n + 0.5])


def test_from_pixels_the_reward_partner_is_searched_and_becomes_the_reward_target():
    from test_discovery import _reward_scene

    frames, _, changes, done, tar = _reward_scene()
    reward = changes.astype(np.float32)
    cfg = tiny_pusher(env_name="Pusher-pixels", perception="pixels", reward_evaluation=_tiny_reward_eval(),
                      discovery_reward=dataclasses.replace(disc.REWARD_PARTNER_SEARCH, generations=20, restarts=0))
    env, params = envs.make("Pusher-pixels")
    ctx = stages.Context(env, params, cfg)
    objects = (stages.LearnedObject("obj1", "actions", 1, 0.9, pe.learned(_IntensityCentroid(0.33), None)),
               stages.LearnedObject("obj2", "obj1", 2, 0.9, pe.learned(_IntensityCentroid(0.66), None)))
    d = rollouts.Dataset(obs=frames, actions=np.zeros(len(frames), np.int32), options=np.zeros(len(frames), np.int32),
                         done=done, life_lost=np.zeros(len(frames), bool), reward=reward)
    state = stages.LoopState(hierarchy=hierarchy.hierarchy(env.num_actions), objects=objects, data=(d,))
    state, events = stages.propose_reward(ctx, state, jax.random.PRNGKey(0))
    search = [f for e, f in events if e == "reward_partner_discovery"][0]
    assert search["found"] and search["changes"] == int(changes.sum()) and search["masked"] == ["obj1", "obj2"]
    props = {f["target"]: f for e, f in events if e == "reward_proposal"}
    assert set(props) == {"obj1", "obj3"}
    # The resting object the search found is the partner; the wandering one is not.
    assert state.candidate.kind == "reward" and state.candidate.partner == "obj3"
    found = pe.positions(state.candidate.perception, frames)
    assert np.mean(np.linalg.norm(found - tar, axis=1) <= 3.0) >= 0.9
    with pytest.raises(ValueError, match="discovery_reward"):
        tiny_pusher(discovery_reward=disc.BALL_SEARCH)


@dataclasses.dataclass(frozen=True)
class _Shifted:
    """``base`` moved by ``offset`` px: an extractor locked onto a rim of an object."""

    base: _IntensityCentroid
    offset: tuple

    def __call__(self, params, obs):
        return self.base(params, obs) + jnp.asarray(self.offset, jnp.float32)


def _gripper_learned_from_pixels(**changes):
    """(ctx, state, data, gripper extractor, its params) after the gripper
    level from pixels: 300 random frames, obj1 the 1/3-intensity centroid.
    The block never moves in them: the searches' still-readout rule
    (``min_moves``) is off unless ``changes`` sets it."""
    changes.setdefault("discovery_primitive", dataclasses.replace(disc.PADDLE_SEARCH, min_moves=0))
    env, params = envs.make("Pusher-pixels")
    ctx = stages.Context(env, params, tiny_pusher(env_name="Pusher-pixels", perception="pixels", mask_size=(6, 11),
                                                  **changes))
    h = hierarchy.hierarchy(env.num_actions)
    d = rollouts.scan(env, params, jax.random.key(0), 300, rollouts.RandomHolds(3.0), h)
    grip = _IntensityCentroid(1.0 / 3.0)
    state = stages.LoopState(hierarchy=h, data=(d,),
                             objects=(stages.LearnedObject("obj1", "actions", 1, 0.9, pe.learned(grip, None)),))
    return ctx, state, d, grip, {"background": np.asarray(ex.background_frame(d.obs))}


def test_from_pixels_an_extractor_inside_a_learned_objects_mask_is_no_new_object(monkeypatch):
    # A mask smaller than its object leaves rims that move as the object does,
    # so a search from the actions can lock onto the gripper again. The stage
    # rejects an extractor that stays inside a learned object's mask box and
    # keeps one that tracks another object.
    from types import SimpleNamespace

    ctx, state, d, grip, bg = _gripper_learned_from_pixels()
    found = lambda fn: (lambda *a, **k: (SimpleNamespace(found=True, f1=0.8, loss=-0.8, best_loss=np.zeros(3),
                                                         best_f1=np.zeros(3), mean_loss=np.zeros(3),
                                                         trajectory=pe.positions(pe.learned(fn, bg), d.obs)),
                                         pe.learned(fn, bg)))
    monkeypatch.setattr(disc, "discover_masked", found(_Shifted(grip, (2.5, 0.0))))
    s2, events = stages.discover(ctx, state, jax.random.key(1))
    log = [f for e, f in events if e == "discovery"][0]
    assert not log["found"] and log["remnant_of"] == "obj1" and log["inside_mask"]["obj1"] > 0.9
    assert s2.candidate is None and s2.source == 1
    monkeypatch.setattr(disc, "discover_masked", found(_IntensityCentroid(2.0 / 3.0)))
    s3, events = stages.discover(ctx, state, jax.random.key(1))
    assert s3.candidate is not None and s3.candidate.name == "obj2"
    assert [f for e, f in events if e == "discovery"][0]["inside_mask"]["obj1"] < 0.5


def test_from_pixels_a_readout_that_barely_moves_is_no_object_found_by_motion(monkeypatch):
    # Eq. (4)'s F1 over a readout that rests and moves a few times rests on
    # those few events. The stage takes a found extractor only if it moves on
    # at least min_moves of D's valid steps: the gripper, moving on ~185 of
    # 300 random-play steps, is taken, the block, which never moves in them,
    # is not, and neither is the gripper when min_moves asks for more.
    from types import SimpleNamespace

    search = dataclasses.replace(disc.PADDLE_SEARCH, min_moves=100)
    ctx, state, d, grip, bg = _gripper_learned_from_pixels(discovery_primitive=search)
    state = dataclasses.replace(state, objects=())  # the gripper is the object to find again

    def found(fn):
        p = pe.learned(fn, bg)
        return lambda *a, **k: (SimpleNamespace(found=True, f1=0.8, loss=-0.8, best_loss=np.zeros(3),
                                                best_f1=np.zeros(3), mean_loss=np.zeros(3),
                                                trajectory=pe.positions(p, d.obs)), p)

    def discovered(ctx, fn):
        monkeypatch.setattr(disc, "discover_masked", found(fn))
        s, events = stages.discover(ctx, state, jax.random.key(1))
        log = [f for e, f in events if e == "discovery"][0]
        if not log["found"]:
            assert "fewer than min_moves" in [f for e, f in events if e == "abandon"][0]["why"]
        return s, log

    moves = disc.moving_steps(pe.positions(pe.learned(grip, bg), d.obs), rollouts.valid_steps(d.done))
    assert 100 < moves < 299
    s1, log = discovered(ctx, grip)
    assert s1.candidate is not None and log["found"] and log["moves"] == moves and "still" not in log
    s2, log = discovered(ctx, _IntensityCentroid(2.0 / 3.0))
    assert s2.candidate is None and not log["found"] and log["still"] and log["moves"] == 0, log
    more = stages.Context(ctx.env, ctx.env_params, dataclasses.replace(
        ctx.config, discovery_primitive=dataclasses.replace(search, min_moves=moves + 1)))
    s3, log = discovered(more, grip)
    assert s3.candidate is None and log["still"]
    # Off (0), the block is taken.
    off = stages.Context(ctx.env, ctx.env_params, dataclasses.replace(
        ctx.config, discovery_primitive=dataclasses.replace(search, min_moves=0)))
    s4, log = discovered(off, _IntensityCentroid(2.0 / 3.0))
    assert s4.candidate is not None and "moves" not in log


def test_a_remnant_found_is_masked_and_the_source_searched_again(monkeypatch):
    # remnant_retries: the rim found first is masked as part of the gripper
    # (its box painted over too, at run time as well), and the search runs
    # again on another key; a rim found on the last try is still no object.
    from types import SimpleNamespace

    ctx, state, d, grip, bg = _gripper_learned_from_pixels(remnant_retries=1)
    rim, block = _Shifted(grip, (2.5, 0.0)), _IntensityCentroid(2.0 / 3.0)

    def answers(*fns):
        calls = []

        def search(frames, source, config, key, masked, **kw):
            fn = fns[len(calls)]
            calls.append((key, masked, len(kw["masked_positions"])))
            p = pe.learned(fn, bg)
            return SimpleNamespace(found=True, f1=0.8, loss=-0.8, best_loss=np.zeros(3), best_f1=np.zeros(3),
                                   mean_loss=np.zeros(3), trajectory=pe.positions(p, d.obs)), p
        return search, calls

    search, calls = answers(rim, block)
    monkeypatch.setattr(disc, "discover_masked", search)
    s2, events = stages.discover(ctx, state, jax.random.key(1))
    log = [f for e, f in events if e == "discovery"][0]
    assert s2.candidate is not None and s2.candidate.name == "obj2" and log["found"]
    assert log["remnants_masked"] == [{"of": "obj1", "f1": 0.8}]
    assert [n for _, _, n in calls] == [1, 2] and calls[1][1][1].extractor == rim
    assert not np.array_equal(jax.random.key_data(calls[0][0]), jax.random.key_data(calls[1][0]))
    assert set(log["inside_mask"]) == {"obj1", "obj1 remnant 1"}
    search, calls = answers(rim, _Shifted(grip, (-2.5, 0.0)))
    monkeypatch.setattr(disc, "discover_masked", search)
    s3, events = stages.discover(ctx, state, jax.random.key(1))
    log = [f for e, f in events if e == "discovery"][0]
    assert len(calls) == 2 and s3.candidate is None and log["remnant_of"] == "obj1" and not log["found"]
    with pytest.raises(ValueError, match="remnant_retries"):
        tiny_pusher(remnant_retries=-1)


def test_discovery_from_a_source_whose_options_cannot_join_the_chain_is_skipped(monkeypatch):
    # After the gripper's level H is a chain of depth 1: an object found from
    # the primitive actions would get options over them (level 1), which
    # evaluate would abandon. The search is not run; the object source is.
    env, params = envs.make("Pusher")
    ctx = stages.Context(env, params, tiny_pusher())
    state = stages.LoopState(hierarchy=hierarchy.hierarchy(env.num_actions))
    while not (state.hierarchy.depth == 1 and loop.next_stage(state)[0].startswith("discover")):
        _, stage = loop.next_stage(state)
        state, _ = stage(ctx, state, jax.random.fold_in(jax.random.PRNGKey(0), state.stage))
        state = dataclasses.replace(state, stage=state.stage + 1)
    assert loop.next_stage(state)[0] == "discover_actions" and state.source == 0
    searched = []
    real = stages._discover_state
    monkeypatch.setattr(stages, "_discover_state", lambda cfg, s, src_p, *a: searched.append(src_p) or real(
        cfg, s, src_p, *a))
    skipped, events = stages.discover(ctx, state, jax.random.PRNGKey(1))
    assert searched == [] and skipped.source == 1 and skipped.candidate is None
    (why,) = [f["why"] for e, f in events if e == "abandon"]
    assert "chain of depth 1" in why and "not searched" in why
    assert not [e for e, _ in events if e == "discovery"]
    assert loop.next_stage(skipped)[0] == "discover_s0"
    _, events = stages.discover(ctx, skipped, jax.random.PRNGKey(1))
    assert len(searched) == 1 and [f["source"] for e, f in events if e == "discovery"] == ["s0"]


def test_remnant_fraction():
    t = np.zeros((4, 2))
    masked = [t + [3.0, 6.0], t + [5.0, 0.0], t]
    valid = np.array([True, True, True, False])
    # Half-sizes 3+1 rows and 5.5+1 cols: the first two boxes hold t, the third is t.
    np.testing.assert_allclose(stages.remnant_fraction(t, masked, (6, 11), valid), [1.0, 0.0, 1.0])
    moving = t.copy()
    moving[1] = [40.0, 40.0]
    np.testing.assert_allclose(stages.remnant_fraction(moving, [t], (6, 11), valid), [2 / 3])


def test_reward_evaluation_is_validated():
    with pytest.raises(ValueError, match="extrinsic"):
        tiny_pusher(reward_evaluation=tiny_pusher().evaluation[0])
    with pytest.raises(TypeError, match="EvaluationConfig"):
        tiny_pusher(reward_evaluation="ppo")
    with pytest.raises(ValueError, match="null_tol"):
        tiny_pusher(null_tol=-1.0)


def test_reward_lower_bound():
    lb = stages.reward_lower_bound([100.0, 0.0, 4.0], [1000.0, 50.0, 0.0], 1.645)
    np.testing.assert_allclose(lb, [(100 - 1.645 * 10) / 1000, 0.0, 0.0])
    assert stages.reward_lower_bound([100.0], [1000.0], 0.0)[0] == pytest.approx(0.1)
    # More evidence at the same rate gives a tighter (higher) bound.
    assert stages.reward_lower_bound([400.0], [4000.0], 1.645)[0] > lb[0]
    with pytest.raises(ValueError, match="stop_rule"):
        tiny_pusher(stop_rule="games")
    with pytest.raises(ValueError, match="stop_z"):
        tiny_pusher(stop_z=-1.0)
    with pytest.raises(ValueError, match="jump_speed_factor"):
        tiny_pusher(jump_speed_factor=-1.0)


def test_evaluation_stop_rule_reads_the_causal_rollouts_and_charges_no_frames(tmp_path):
    # threshold 0: the first added level stops the loop on its causal test's reward.
    cfg = tiny_pusher(max_stages=5, stop_rule="evaluation", reward_threshold=0.0, stop_z=0.0, stop_confirm=False)
    env, _ = envs.make("Pusher")
    res = loop.run(env, cfg, jax.random.PRNGKey(3), run_dir=tmp_path, verbose=False)
    assert res.finished and res.success and "lower bound" in res.reason
    assert "score" not in res.ledger  # nothing was played for the stop decision
    # Every frame charged once: the ledger equals the stages' own frames.
    assert res.frames == sum(res.ledger.values()) == sum(s["frames"] for s in res.stages)
    added = [r for r in res.log if r["event"] == "added"][0]
    assert added["stop_rule"] == "evaluation" and added["score_frames"] == 0
    ev_rec = [r for r in res.log if r["event"] == "evaluation"][0]
    assert res.ledger[[k for k in res.ledger if k.startswith("evaluate_")][0]] == ev_rec["frames"]


def test_the_loop_stops_only_above_random_play(tmp_path):
    """An option whose score clears the threshold but not random play's (ALE:
    random play earns more points than the clone's thresholds) does not stop
    the loop; the same level above random play does."""
    from hypejax import stages

    cfg = tiny_pusher(max_stages=3, stop_rule="evaluation", reward_threshold=0.0, stop_z=0.0)
    env, params = envs.make("Pusher")
    s = loop.run(env, cfg, jax.random.PRNGKey(3), verbose=False).state
    assert s.candidate is not None and s.candidate.hypotheses is not None and s.random_score >= 0.0
    ctx, key = stages.Context(env, params, cfg), jax.random.PRNGKey(4)
    done, out = stages.evaluate(ctx, s, key)
    assert done.finished and done.success
    bound = [f for e, f in out if e == "added"][0]["lower_bound_per_option"]
    above, out = stages.evaluate(ctx, dataclasses.replace(s, random_score=max(bound) + 1.0), key)
    assert not above.finished and above.needs_data and above.hierarchy.depth == 1
    assert any(e is None and "below random play" in f for e, f in out)


def test_the_evaluation_stop_is_confirmed_by_holding_the_option(tmp_path, monkeypatch):
    """With ``stop_confirm`` the screen's stop costs one option's games, charged
    as "score"; held alone below the bar, the loop goes on."""
    from hypejax import stages

    cfg = tiny_pusher(max_stages=4, stop_rule="evaluation", reward_threshold=0.0, stop_z=0.0, score_envs=3,
                      score_steps=40)
    env, params = envs.make("Pusher")
    res = loop.run(env, cfg, jax.random.PRNGKey(3), run_dir=tmp_path, verbose=False)
    assert res.finished and res.success and "held alone" in res.reason
    conf = [r for r in res.log if r["event"] == "stop_confirm"]
    assert len(conf) == 1 and conf[0]["stop"] and conf[0]["frames"] == 3 * 40 == res.ledger["score"]
    assert loop.best_option(res.log) == conf[0]["option"]
    # The final test plays the option whose play confirmed the stop, which
    # can differ from the one credited most in the causal test's rollouts.
    log = [{"event": "added", "extrinsic_per_option": [9.0, 1.0]}, {"event": "stop_confirm", "option": 1, "stop": True}]
    assert loop.best_option(log) == 1 and loop.best_option(log[:1]) == 0
    assert loop.best_option(log[:1] + [dict(log[1], stop=False)]) == 0
    assert res.frames == sum(res.ledger.values())
    # The same level with its option scoring below the threshold when held
    # alone (the games replaced by a stub): the screen passes, the loop goes on.
    s = loop.run(env, dataclasses.replace(cfg, max_stages=3), jax.random.PRNGKey(3), verbose=False).state
    ctx = stages.Context(env, params, cfg)
    monkeypatch.setattr(stages.rollouts, "score_options", lambda *a, **k: np.array([-1.0], np.float32))
    going, out = stages.evaluate(ctx, s, jax.random.PRNGKey(4))
    assert not going.finished and going.needs_data and going.hierarchy.depth == 1
    held = [f for e, f in out if e == "stop_confirm"][0]
    assert held["stop"] is False and held["held_score"] == -1.0
    assert dict(going.ledger)["score"] == held["frames"] == 120 and "score" not in dict(s.ledger)
    assert any(e is None and "held alone" in f for e, f in out)


def _stage_dirs(d):
    return sorted(p for p in (d / "stages").iterdir() if not p.name.startswith("."))


def test_torn_stage_folder_resumes_from_the_stage_before(short, tmp_path):
    """A run killed (or out of disk) while a stage checkpoint was written
    leaves a folder without a complete manifest: resume skips it, reports it
    and continues from the previous complete stage, as the uninterrupted run."""
    import shutil

    d, full = short
    run = tmp_path / "run"
    shutil.copytree(d, run)
    torn = _stage_dirs(run)[-1]
    (torn / "manifest.json").unlink()
    lines = []
    # Only the torn stage is left to run.
    r = loop.run("Pusher", tiny_pusher(max_stages=1), jax.random.PRNGKey(3), run_dir=run, resume=True,
                 verbose=False, progress_fn=lambda i, text, frames: lines.append(text))
    assert any("incomplete" in t and torn.name in t for t in lines)
    assert [s["name"] for s in r.stages] == [s["name"] for s in full.stages]
    assert decisions(r.log) == decisions(full.log)
    assert (torn / "manifest.json").exists()  # rewritten by the resumed run


def test_edited_manifest_is_refused(short, tmp_path):
    import shutil

    d, _ = short
    run = tmp_path / "run"
    shutil.copytree(d, run)
    first = _stage_dirs(run)[0]
    text = (first / "manifest.json").read_text()
    assert '"random_frames": 400' not in text  # frames live in the ledger
    edited = text.replace('"stage_index": 0', '"stage_index": 0 ', 1).replace('400', '408', 1)
    assert edited != text
    (first / "manifest.json").write_text(edited)
    with pytest.raises(checkpoint.CheckpointError, match="edited|corrupted"):
        loop.run("Pusher", tiny_pusher(max_stages=1), jax.random.PRNGKey(3), run_dir=run, resume=True,
                 verbose=False)


@pytest.mark.parametrize("stage_id", ["../../outside", "/tmp/elsewhere"])
def test_data_paths_outside_the_run_dir_are_refused(short, tmp_path, stage_id):
    import shutil

    d, _ = short
    run = tmp_path / "run"
    shutil.copytree(d, run)
    last = _stage_dirs(run)[-1]
    tree, meta = checkpoint.load_tree(last)
    state = dataclasses.replace(tree["state"], data_stages=(stage_id,))
    checkpoint.save_tree(last, dict(tree, state=state), meta)
    with pytest.raises(checkpoint.CheckpointError, match="outside|inside"):
        loop.run("Pusher", tiny_pusher(max_stages=1), jax.random.PRNGKey(3), run_dir=run, resume=True,
                 verbose=False)


def test_a_checkpoint_without_loop_state_is_refused(short, tmp_path):
    import shutil

    d, _ = short
    run = tmp_path / "run"
    shutil.copytree(d, run)
    last = _stage_dirs(run)[-1]
    _, meta = checkpoint.load_tree(last)
    checkpoint.save_tree(last, {"state": {"stage": 3}}, meta)
    with pytest.raises(checkpoint.CheckpointError, match="no loop state"):
        loop.run("Pusher", tiny_pusher(max_stages=1), jax.random.PRNGKey(3), run_dir=run, resume=True,
                 verbose=False)


def test_next_stage_follows_algorithm_1():
    """Alg. 1's control flow as a function of the state alone."""
    h = hierarchy.hierarchy(5)
    s = stages.LoopState(hierarchy=h)
    assert loop.next_stage(s)[0] == "random"
    d = rollouts.Dataset(obs=np.zeros((4, 6), np.float32), actions=np.zeros(4, np.int32),
                         options=np.zeros(4, np.int32), done=np.zeros(4, bool), life_lost=np.zeros(4, bool),
                         reward=np.zeros(4, np.float32))
    s = dataclasses.replace(s, data=(d,))
    assert loop.next_stage(s) == ("discover_actions", stages.discover)
    cand = stages.Candidate("object", "actions", "s0", 0.5, pe.state_slice(0))
    s = dataclasses.replace(s, candidate=cand)
    assert loop.next_stage(s) == ("propose_s0", stages.propose)
    hyps = prop.Hypotheses(means=np.ones((1, 2), np.float32), eps=np.ones(1, np.float32),
                                counts=np.ones(1, np.int32))
    s = dataclasses.replace(s, candidate=dataclasses.replace(cand, hypotheses=hyps))
    assert loop.next_stage(s) == ("evaluate_s0", stages.evaluate)
    assert loop.next_stage(dataclasses.replace(s, needs_data=True)) == ("record", stages.record_data)
    assert loop.next_stage(dataclasses.replace(s, finished=True)) is None
    # Every source tried and the reward object wanted.
    assert loop.next_stage(dataclasses.replace(s, candidate=None, source=1))[0] == "propose_reward"


_KILLED_RUN = """
import sys, jax
sys.path.insert(0, {tests!r})
from test_loop import tiny_pusher
from hypejax import loop
loop.run("Pusher", tiny_pusher(eps_f1_state=(2.0, 2.0), max_retries=3), jax.random.PRNGKey(5),
         run_dir={run!r}, verbose=False)
"""


def test_resume_after_kill_9_is_bit_identical(tmp_path):
    """A run killed with SIGKILL at an arbitrary moment resumes to the same
    decisions, data and frames as the uninterrupted run."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = tiny_pusher(eps_f1_state=(2.0, 2.0), max_retries=3)
    full = loop.run("Pusher", cfg, jax.random.PRNGKey(5), run_dir=tmp_path / "full", verbose=False)
    run = tmp_path / "killed"
    code = _KILLED_RUN.format(tests=os.path.dirname(__file__), run=str(run))
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        done = [p for p in (run / "stages").glob("*") if not p.name.startswith(".")] if (run / "stages").exists() else []
        if len(done) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert len(_stage_dirs(run)) < len(full.stages)
    r = loop.run("Pusher", cfg, jax.random.PRNGKey(5), run_dir=run, resume=True, verbose=False)
    assert r.finished and [s["name"] for s in r.stages] == [s["name"] for s in full.stages]
    assert decisions(r.log) == decisions(full.log) and r.ledger == full.ledger
    assert_trees_equal(r.data, full.data)


def test_reward_upper_bound_is_garwoods_and_covers():
    np.testing.assert_allclose(stages.reward_upper_bound(np.zeros(2), [8, 32], 1.645),
                               np.log(1 / 0.05) / np.array([8, 32]), rtol=1e-3)
    # Coverage: for Poisson counts the bound falls below the true mean in < 5% of draws.
    rng = np.random.default_rng(0)
    for lam in (0.2, 1.0, 4.0):
        c = rng.poisson(lam * 8, size=20_000)
        assert np.mean(stages.reward_upper_bound(c, 8, 1.645) < lam) < 0.05


def test_sequential_scoring_stops_once_no_option_can_reach_the_threshold():
    env, params = envs.make("Pusher")
    h = hierarchy.hierarchy(env.num_actions)  # the primitives: none succeeds in 32 steps

    def score(**kw):
        cfg = tiny_pusher(score_envs=16, score_steps=32, **kw)
        return stages._score(stages.Context(env, params, cfg), h, jax.random.key(0))

    sc, n, frames = score(score_batch=4, reward_threshold=0.9)
    assert np.all(n == 4) and sc.shape == (env.num_actions,) and np.all(sc == 0)  # 0/4: bound 0.75 < 0.9
    assert frames == env.num_actions * 4 * 32
    assert np.all(score(score_batch=4, reward_threshold=0.5)[1] == 8)              # 0/4: 0.75; 0/8: 0.37
    assert np.all(score(score_batch=0, reward_threshold=0.9)[1] == 16)
    assert np.all(score(score_batch=64, reward_threshold=0.9)[1] == 16)  # a batch beyond score_envs: all at once
    with pytest.raises(ValueError, match="score_batch"):
        tiny_pusher(score_batch=-1)


@pytest.mark.parametrize("confirm", [0, 8])
def test_an_option_that_cannot_reach_the_threshold_leaves_the_scoring_rounds(monkeypatch, confirm):
    # Three heads whose episodes return 0, 1, 0 (the scorer made up; a head is
    # told by its hypothesis): heads 0 and 2 are bounded below 0.9 after one
    # round of 4 (0.75) and cost nothing after it; head 1 goes on to 16 (and
    # its confirmation).
    env, params = envs.make("Pusher")
    pol = networks.OptionSetPolicy(3, networks.MLPPolicy(5, (4,)))
    top = hierarchy.option_set(pe.primitive_actions(), pe.state_slice(0),
                               prop.make_hypotheses([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 0.5), pol, {}, 5)
    h = hierarchy.hierarchy(env.num_actions, (top,))
    rates, calls = np.array([0.0, 1.0, 0.0]), []

    def fake(env_, params_, key, sub, m, steps, greedy=False):
        heads = np.asarray(sub.levels[-1].hypotheses.means)[:, 0].astype(int)
        calls.append((heads.tolist(), m))
        return rates[heads]

    monkeypatch.setattr(stages.rollouts, "score_options", fake)
    cfg = tiny_pusher(score_envs=16, score_batch=4, score_steps=32, reward_threshold=0.9, score_confirm=confirm)
    sc, n, frames = stages._score(stages.Context(env, params, cfg), h, jax.random.key(0))
    later = 3 + confirm // 4
    assert calls == [([0, 1, 2], 4)] + [([1], 4)] * later
    assert n.tolist() == [4, 16 + confirm, 4] and sc.tolist() == [0.0, 1.0, 0.0]
    assert frames == (3 * 4 + later * 4) * 32


def test_a_score_that_reaches_the_threshold_is_confirmed_on_more_episodes():
    env, params = envs.make("Breakout")
    h = hierarchy.hierarchy(env.num_actions)  # a primitive held: some blocks, not every episode the same

    def score(**kw):
        cfg = tiny_pusher(score_steps=200, **kw)
        return stages._score(stages.Context(env, params, cfg), h, jax.random.key(3))

    confirmed, n, _ = score(score_envs=8, score_confirm=8, score_batch=4, reward_threshold=0.0)
    plain, n16, _ = score(score_envs=16, score_batch=4, reward_threshold=0.0)
    # The same rounds, so the same episodes: the decision reads all 16.
    assert np.all(n == 16) and np.all(n16 == 16) and np.array_equal(confirmed, plain) and plain.max() > 0, plain
    first, _, _ = score(score_envs=8, score_batch=4, reward_threshold=0.0)
    assert not np.array_equal(first, plain)
    # Below the threshold after score_envs: no more episodes.
    assert np.all(score(score_envs=8, score_confirm=8, reward_threshold=float(first.max()) + 1e-6)[1] == 8)
    with pytest.raises(ValueError, match="score_confirm"):
        tiny_pusher(score_confirm=-1)


def test_random_play_is_recorded_again_with_shorter_holds_when_the_actions_reveal_nothing(tmp_path):
    # One action held for the whole recording changes nothing: the search from
    # the actions finds no object (F1 0). The loop then records random play at
    # each of retry_holds, keeps the recording whose search found an object
    # with the highest F1 (D is replaced by it; every frame is charged), and
    # later recordings use its hold. A resume reloads the kept recording.
    from hypejax import presets

    cfg = presets.overlay(presets.BREAKOUT_LOOP, presets.BREAKOUT_LOOP_QUICK)
    cfg = dataclasses.replace(cfg, hold_mean=5000.0, retry_holds=(9.0,), max_stages=2)
    res = loop.run("Breakout", cfg, jax.random.PRNGKey(0), run_dir=tmp_path, verbose=False)
    s = res.state
    (ladder,) = [r for r in res.log if r["event"] == "random_holds"]
    assert [h for h, _ in ladder["tried"]] == [5000.0, 9.0] and ladder["chosen"] == 9.0
    assert ladder["tried"][0][1] < cfg.discovery_primitive.eps_f1 < ladder["tried"][1][1]
    assert s.hold_mean == 9.0 and s.hold(cfg) == 9.0 and s.candidate is not None
    assert [len(c) for c in s.data] == [cfg.random_frames] and s.data_stages == ("01_discover_actions",)
    assert dict(s.ledger)["random_data"] == 2 * cfg.random_frames
    held = np.asarray(s.data[0].actions)
    assert (held[1:] != held[:-1]).mean() > 0.05  # the kept recording changes action, the first never did
    again = loop.run("Breakout", dataclasses.replace(cfg, max_stages=0), jax.random.PRNGKey(0), run_dir=tmp_path,
                     resume=True, verbose=False).state
    np.testing.assert_array_equal(np.asarray(again.data[0].obs), np.asarray(s.data[0].obs))
    assert again.hold_mean == 9.0


def test_retry_holds_is_validated():
    for bad in ((0.5,), [3.0], ("3",), (float("nan"),)):
        with pytest.raises(ValueError, match="retry_holds"):
            loop.HyPEConfig(retry_holds=bad)


def test_platform_info_names_the_cpu_its_widest_vector_isa_and_the_xla_flags(tmp_path, monkeypatch):
    from hypejax import runs

    info = tmp_path / "cpuinfo"
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=AVX2")
    for flags, isa in (("fpu sse4_2 avx avx2 avx512f fma", "AVX512"), ("fpu sse4_2 avx avx2 fma", "AVX2"),
                       ("fpu sse4_2", "SSE4_2"), ("fpu", None)):
        info.write_text(f"processor\t: 0\nmodel name\t: Test CPU @ 1 GHz\nflags\t\t: {flags}\n\n"
                        f"processor\t: 1\nmodel name\t: Test CPU @ 1 GHz\nflags\t\t: {flags}\n")
        p = runs.platform_info(info)
        assert (p["cpu"], p["cpu_isa"], p["xla_flags"]) == ("Test CPU @ 1 GHz", isa, "--xla_cpu_max_isa=AVX2")
        assert p["jax"] == jax.__version__ and p["devices"] == jax.device_count() and p["backend"] == "cpu"
    p = runs.platform_info(tmp_path / "missing")
    assert p["cpu_isa"] is None and isinstance(p["cpu"], str)
    json.dumps(p)  # it goes into the decision log as it is


def test_compilation_cache_loads_a_program_compiled_before_and_puts_back_the_cache_it_found(tmp_path, monkeypatch,
                                                                                              caplog):
    import logging

    from hypejax import runs

    before = jax.config.jax_compilation_cache_dir
    min_time = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    x = jnp.arange(7 * 13, dtype=jnp.float32).reshape(7, 13)
    try:
        with runs.compilation_cache(tmp_path / "xla") as path:
            assert path.parent == tmp_path / "xla" and path.name.startswith("cpu-")
            assert jax.config.jax_compilation_cache_dir == str(path)
            want = jax.jit(lambda a: jnp.sin(a) * 3.0 + a.sum(0))(x)
            assert any(path.iterdir())  # the program is kept
        assert jax.config.jax_compilation_cache_dir == before
        caplog.set_level(logging.DEBUG, logger="jax._src.compiler")
        with runs.compilation_cache(tmp_path / "xla") as again:
            got = jax.jit(lambda a: jnp.sin(a) * 3.0 + a.sum(0))(x)  # another function, the same program
        assert again == path and "cache hit" in caplog.text
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        with runs.compilation_cache(None) as none:
            assert none is None and jax.config.jax_compilation_cache_dir == before
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)
    monkeypatch.setenv(runs.XLA_CACHE_ENV, "none")
    assert runs.default_compilation_cache() is None
    monkeypatch.setenv(runs.XLA_CACHE_ENV, str(tmp_path / "mine"))
    assert runs.default_compilation_cache() == tmp_path / "mine"
    monkeypatch.delenv(runs.XLA_CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert runs.default_compilation_cache() == tmp_path / "cache" / "hypejax" / "xla"


def test_a_run_dir_holds_the_config_it_was_started_with(short):
    d, full = short
    text = (d / "config.txt").read_text()
    first, rest = text.split("\n", 1)
    assert first.startswith(f"# config_hash {full.log[0]['config_hash']}:")
    assert rest.startswith("HyPEConfig(") and "max_stages=None" in rest
    for f in dataclasses.fields(loop.HyPEConfig):
        assert f"{f.name}=" in rest, f.name
    assert "relearn_from='scratch'" in rest and "reward_threshold=2.0" in rest


def test_a_run_logs_its_platform_and_a_resume_on_another_one_is_logged_and_told(tmp_path, short, monkeypatch):
    """The start event carries the platform; a resume on another platform
    logs what changed and says so, once: a further resume on that platform
    adds nothing. (A resume on the start's platform adds nothing either:
    test_resume_after_first_stage_equals_uninterrupted_short.)"""
    from hypejax import runs

    d, full = short
    start = full.log[0]
    assert start["event"] == "start" and start["platform"] == runs.platform_info()
    cfg = tiny_pusher()
    other = tmp_path / "other"
    loop.run("Pusher", dataclasses.replace(cfg, max_stages=1), jax.random.PRNGKey(3), run_dir=other, verbose=False)
    real = runs.platform_info
    monkeypatch.setattr(runs, "platform_info", lambda: dict(real(), cpu="Another CPU", cpu_isa="AVX2"))
    lines = []
    r = loop.run("Pusher", dataclasses.replace(cfg, max_stages=2), jax.random.PRNGKey(3), run_dir=other, resume=True,
                 verbose=False, progress_fn=lambda i, text, frames: lines.append(text))
    changed = [x for x in r.log if x["event"] == "platform_changed"]
    assert len(changed) == 1 and changed[0]["changed"]["cpu"] == [start["platform"]["cpu"], "Another CPU"]
    assert set(changed[0]["changed"]) <= {"cpu", "cpu_isa"}
    assert any("another platform" in t for t in lines)
    assert decisions([x for x in r.log if x["event"] != "platform_changed"]) == decisions(full.log)
    r = loop.run("Pusher", dataclasses.replace(cfg, max_stages=3), jax.random.PRNGKey(3), run_dir=other, resume=True,
                 verbose=False)
    assert [x["changed"] for x in r.log if x["event"] == "platform_changed"] == [changed[0]["changed"]]
