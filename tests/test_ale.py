"""envs.ale: ALE Breakout behind the env API (host-side emulator, functional state)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ale_py = pytest.importorskip("ale_py")

import envs  # noqa: E402
from envs import ale  # noqa: E402
from envs.core import EnvError  # noqa: E402


@pytest.fixture(scope="module")
def env_params():
    return envs.make("ALE-Breakout")


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def _rollout(env, params, key, state, num_steps, hold=3):
    """num_steps random actions, each held `hold` steps, in one jitted scan."""

    def body(c, k):
        state, a, t = c
        ka, ks = jax.random.split(k)
        a = jnp.where(t % hold == 0, jax.random.randint(ka, (), 0, env.num_actions), a)
        obs, state, r, term, trunc, info = env.step(ks, state, a, params)
        out = {"obs": obs, "reward": r, "terminated": term, "truncated": trunc, "lives": info["lives"],
               "life_lost": info["life_lost"], "blocks_hit": info["blocks_hit"], "ale_frames": info["ale_frames"],
               "ram": state.ram}
        return (state, a, t + 1), out

    (state, _, _), traj = jax.lax.scan(body, (state, jnp.int32(0), jnp.int32(0)), jax.random.split(key, num_steps))
    return state, traj


def test_reset_and_step_follow_the_api(env_params):
    env, params = env_params
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (84, 84) and obs.dtype == jnp.uint8
    assert env.observation_space(params).shape == (84, 84) and env.num_actions == 4
    assert int(state.lives) == 5 and int(state.time) == 0
    assert np.array_equal(np.asarray(env.render(state, params)), np.asarray(obs))
    obs2, state2, r, term, trunc, info = env.step(jax.random.PRNGKey(1), state, 3, params)
    assert r.dtype == jnp.float32 and term.dtype == jnp.bool_ and trunc.dtype == jnp.bool_
    assert int(state2.time) == 1 and int(info["ale_frames"]) == params.frame_skip
    assert set(info) >= {"life_lost", "lives", "blocks_hit", "ale_frames", "final_state", "final_observation"}
    # The reset played key-drawn no-ops: different keys start from different frames.
    starts = {np.asarray(env.reset(jax.random.PRNGKey(k), params)[1].token).tobytes() for k in range(6)}
    assert len(starts) > 1


def test_same_key_same_trajectory_and_jit_equals_eager(env_params):
    env, params = env_params
    _, s0 = env.reset(jax.random.PRNGKey(3), params)
    roll = jax.jit(lambda k, s: _rollout(env, params, k, s, 60))
    a, ta = roll(jax.random.PRNGKey(4), s0)
    b, tb = roll(jax.random.PRNGKey(4), s0)
    assert _leaves_equal(ta, tb) and _leaves_equal(a, b)
    c, tc = _rollout(env, params, jax.random.PRNGKey(4), s0, 60)  # not jitted around the scan
    assert _leaves_equal(ta, tc)
    _, td = roll(jax.random.PRNGKey(5), s0)
    assert not np.array_equal(np.asarray(ta["obs"]), np.asarray(td["obs"]))


def test_a_state_can_be_branched_and_restored_from_its_arrays(env_params):
    env, params = env_params
    _, s = env.reset(jax.random.PRNGKey(7), params)
    s, _ = _rollout(env, params, jax.random.PRNGKey(8), s, 40)
    k = jax.random.PRNGKey(9)
    right = env.step(k, s, 2, params)
    left = env.step(k, s, 3, params)  # the same state again, another action
    right2 = env.step(k, s, 2, params)
    assert _leaves_equal(right, right2)
    assert not np.array_equal(np.asarray(right[1].ram), np.asarray(left[1].ram))
    # Without any cached emulator (every lane restored from its snapshot) and
    # from a copy of the state through numpy (a checkpoint round trip).
    ale.clear_emulators()
    copied = jax.tree.map(lambda x: jnp.asarray(np.array(x)), s)
    assert _leaves_equal(env.step(k, copied, 2, params), right)


def test_vmap_equals_a_loop(env_params):
    env, params = env_params
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    _, states = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    batched = jax.jit(jax.vmap(lambda k, s: _rollout(env, params, k, s, 30)))(keys, states)
    for i in range(3):
        one = _rollout(env, params, keys[i], jax.tree.map(lambda x: x[i], states), 30)
        assert _leaves_equal(jax.tree.map(lambda x: x[i], batched), one)


def test_lives_fire_and_game_over_reset(env_params):
    env, params = env_params
    _, s = env.reset(jax.random.PRNGKey(12), params)
    _, t = jax.jit(lambda k, s: _rollout(env, params, k, s, 1500))(jax.random.PRNGKey(13), s)
    lives, lost, term = (np.asarray(t[k]) for k in ("lives", "life_lost", "terminated"))
    assert term.any(), "random play ends a 5-ball game within 1500 steps"
    end = int(np.flatnonzero(term)[0])
    assert lives[end] == 0 and lost[end]
    assert lost[:end].sum() == 4 and np.all(np.diff(lives[:end + 1]) <= 0)
    # The observation after the end is a fresh game's.
    assert lives[end + 1] == 5 or (end + 1 < len(lives) and lives[end + 1] == 5)
    # Points come in 1/4/7 per brick.
    r, k = np.asarray(t["reward"]), np.asarray(t["blocks_hit"])
    assert r.sum() > 0 and np.all(r[k == 0] == 0) and np.all(r[k > 0] >= k[k > 0])


def test_truncation_and_params_are_checked():
    env, params = envs.make("ALE-Breakout", max_steps_in_episode=3)
    _, s = env.reset(jax.random.PRNGKey(0), params)
    flags = []
    for i in range(4):
        _, s, _, term, trunc, _ = env.step(jax.random.PRNGKey(i), s, 0, params)
        flags.append((bool(term), bool(trunc)))
    assert flags[:3] == [(False, False), (False, False), (False, True)] and int(s.time) == 1
    with pytest.raises(EnvError, match="frame_skip"):
        dataclasses.replace(params, frame_skip=0)
    with pytest.raises(ValueError, match="pixel observations only"):
        ale.ALEBreakout(obs_kind="state")
    with pytest.raises(EnvError):
        env.step(jax.random.PRNGKey(0), s, 0.5, params)
    with pytest.raises(EnvError, match="pool size"):
        ale.set_pool_size(-1)


def test_ram_ground_truth_matches_the_rendered_sprites(env_params):
    """The RAM offsets (ale.calibration) put the paddle and ball where the
    84x84 frame draws them: intensity centroids of the paddle's rows and of
    the playfield below the bricks, walls excluded."""
    env, params = env_params
    _, s = env.reset(jax.random.PRNGKey(21), params)
    step = jax.jit(lambda k, s, a: env.step(k, s, a, params))
    rng = np.random.default_rng(0)
    dp, at_wall, db, a = [], [], [], 0
    for t in range(600):
        a = int(rng.integers(4)) if t % 3 == 0 else a
        # Long holds pin the paddle at each wall, where the right wall hides
        # up to half of it: the truth is the centre of the visible part.
        a = 2 if 200 <= t < 260 else 3 if 300 <= t < 360 else a
        obs, s, *_ = step(jax.random.PRNGKey(t), s, a)
        f = np.asarray(obs, np.float64)
        tp = {k: np.asarray(v) for k, v in env.true_positions(s).items()}
        assert tp["paddle"][0] == pytest.approx(75.9, abs=0.01)
        w = f[75:77, 5:79].max(0)  # the columns no wall pixel blends into
        w = np.where(w > 20, w, 0.0)
        cols = np.arange(5, 79)
        dp.append((w * cols).sum() / w.sum() - tp["paddle"][1])
        at_wall.append(not 10 < tp["paddle"][1] < 74)
        sub = f[40:74, 5:79]
        if bool(env.ball_visible(s)) and sub.max() > 20 and tp["ball"][0] < 72:
            rr, cc = np.nonzero(sub > 20)
            ww = sub[rr, cc]
            db.append(((rr * ww).sum() / ww.sum() + 40 - tp["ball"][0], (cc * ww).sum() / ww.sum() + 5 - tp["ball"][1]))
    dp, at_wall, db = np.abs(np.array(dp)), np.array(at_wall), np.abs(np.array(db))
    assert at_wall.sum() > 100 and (~at_wall).sum() > 100 and len(db) > 100
    assert np.median(dp) < 0.5 and (dp < 1.0).mean() > 0.9
    assert (dp[at_wall] < 1.0).mean() > 0.9
    assert np.all(np.median(db, 0) < 0.5) and (db.max(1) < 1.0).mean() > 0.9


def test_ball_visible_means_the_ball_is_drawn(env_params):
    """ball_visible is False once the ball has passed the paddle, where the
    playfield ends: the 84x84 frame then shows nothing at its RAM position;
    where it is True the ball's pixel is lit."""
    env, params = env_params
    _, s = env.reset(jax.random.PRNGKey(5), params)
    step = jax.jit(lambda k, s, a: env.step(k, s, a, params))
    rng = np.random.default_rng(1)
    lit, dark, a = [], [], 0
    for t in range(1500):
        a = int(rng.integers(4)) if t % 3 == 0 else a
        obs, s, *_ = step(jax.random.PRNGKey(t), s, a)
        r, c = np.clip(np.round(np.asarray(env.true_positions(s)["ball"])).astype(int), 0, 83)
        if int(s.ram[101]) == 0:
            continue
        (lit if bool(env.ball_visible(s)) else dark).append(int(np.asarray(obs)[r, c]))
    lit, dark = np.array(lit), np.array(dark)
    assert len(dark) > 20 and len(lit) > 500
    assert (dark <= 20).mean() > 0.95 and (lit > 20).mean() > 0.95


def test_the_loop_runs_on_ale_frames(tmp_path):
    """experiments.breakout --env ale: random play and the paddle search run
    on ALE frames through the same stages; the result names the env and the
    frames are the agent steps the stages used."""
    from experiments import breakout

    out = tmp_path / "ale"
    res = breakout.main(["--quick", "--env", "ale", "--out", str(out), "--max-stages", "2", "--test-games", "1",
                         "--quiet"])
    assert [s["name"] for s in res["stages"]] == ["random", "discover_actions"]
    start = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert start["env"] == "ALE-Breakout" and start["perception"] == "pixels"
    assert res["frames"] >= 1500


@pytest.fixture(scope="module")
def ale_discovery(env_params):
    """The loop's first stages on ALE random play (the quick preset with
    presets.ALE_BREAKOUT): the search from the actions, with the hold ladder
    when the first recording reveals nothing; and a held-out recording (RAM
    truth) that no search sees."""
    from hypejax import data as hdata, loop, presets

    env, params = env_params
    cfg = presets.overlay(presets.BREAKOUT_LOOP, dict(presets.BREAKOUT_LOOP_QUICK, **presets.ALE_BREAKOUT,
                                                      max_stages=2))
    s = loop.run("ALE-Breakout", cfg, jax.random.PRNGKey(0), verbose=False).state
    held = hdata.collect_random(env, params, jax.random.PRNGKey(1000), 1000, hold_mean=3.0)
    return cfg, s, held


def test_the_paddle_is_found_from_the_actions_on_ale_frames(ale_discovery):
    """The refined readout of the object found from the actions follows the
    paddle's visible centre (RAM truth) within 2 px on >= 90% of a recording
    the search never saw."""
    from hypejax import perception as pe

    cfg, s, held = ale_discovery
    assert s.candidate is not None and s.candidate.source == "actions"
    assert s.hold(cfg) in (cfg.hold_mean,) + tuple(cfg.retry_holds)
    err = np.linalg.norm(pe.positions(s.candidate.perception, held.obs) - np.asarray(held.true_pos["paddle"]), axis=1)
    assert (err <= 2.0).mean() >= 0.9


def test_the_paddle_hypotheses_are_its_held_speeds(env_params, ale_discovery):
    """ALE's paddle answers a new action at half speed, then at ~12 px/step:
    Eq. (5) at the action change would hypothesise the transitions. The
    proposal takes the displacement one step later (the lag the new action
    explains best) and finds the speeds a held action keeps: right, stay, left."""
    from hypejax import stages

    env, params = env_params
    cfg, s, _ = ale_discovery
    s2, out = stages.propose(stages.Context(env, params, cfg), s, jax.random.PRNGKey(2))
    prop_log = [f for e, f in out if e == "proposal"][0]
    assert prop_log["diagnostics"]["lag"] == 1
    r2 = prop_log["diagnostics"]["lag_r2"]
    assert r2[1] > r2[0] + 0.1
    cols = np.sort(np.asarray(s2.candidate.hypotheses.means)[:, 1])
    assert len(cols) == 3 and cols[0] <= -8.0 and abs(cols[1]) <= 1.0 and cols[2] >= 8.0


@pytest.mark.slow  # a learning check: a second CMA-ES search on more ALE play (~50 s in make test)
def test_the_ball_is_found_from_the_paddle_on_ale_frames(env_params, ale_discovery):
    """The search from the learned paddle (masked) on more random play finds
    the ball: within 2 px on >= 90% of the held-out frames where it is drawn,
    past the score digits, which its painted-over region covers."""
    import jax.numpy as jnp
    from hypejax import discovery as disc, perception as pe, rollouts

    env, params = env_params
    cfg, s, held = ale_discovery
    paddle = s.candidate.perception
    more = rollouts.record(env, params, jax.random.PRNGKey(77), 3000, s.hierarchy, s.hold(cfg))
    d = rollouts.concatenate(list(s.data) + [more])
    pos = pe.positions(paddle, d.obs)
    res, ball = disc.discover_masked(d.obs, jnp.asarray(pos), cfg.discovery_object, jax.random.PRNGKey(78), (paddle,),
                                     done=jnp.asarray(d.done), mask_size=cfg.mask_size, masked_positions=[pos])
    assert bool(res.found)
    region = np.asarray(ball.params["region"], bool)
    assert region[:7].any() and not region[40:75].any()  # the digits; nothing where the ball flies below the bricks
    truth, drawn = np.asarray(held.true_pos["ball"]), np.asarray(held.true_visible["ball"])
    err = np.linalg.norm(pe.positions(ball, held.obs) - truth, axis=1)[drawn]
    assert drawn.sum() > 500 and (err <= 2.0).mean() >= 0.9


def test_vmap_over_actions_from_one_state(env_params):
    """Branching in a batch: one state, a batch of actions (the state's
    arrays are not batched), equals stepping each action alone."""
    env, params = env_params
    _, s = env.reset(jax.random.PRNGKey(31), params)
    s, _ = _rollout(env, params, jax.random.PRNGKey(32), s, 20)
    k = jax.random.PRNGKey(33)
    acts = jnp.arange(4, dtype=jnp.int32)
    batched = jax.vmap(lambda a: env.step(k, s, a, params)[1])(acts)
    for i in range(4):
        assert _leaves_equal(jax.tree.map(lambda x: x[i], batched), env.step(k, s, acts[i], params)[1])


def test_baselines_on_ale_breakout_play_pixels_only(tmp_path):
    from experiments import baselines

    (res,) = baselines.main(["--env", "breakout-ale", "--quick", "--methods", "random", "--out", str(tmp_path)])
    assert res["env"] == "breakout-ale" and res["score_metric"] == "points per 5-life game"
    assert res["frames"] > 0 and res["score"] >= 0
    with pytest.raises(ValueError, match="pixel observations only"):
        baselines.run_baseline("ppo-state", "breakout-ale", jax.random.PRNGKey(0), baselines.quick_config(), 0)
    with pytest.raises(SystemExit):
        baselines.main(["--env", "breakout-ale", "--methods", "cmaes", "--out", str(tmp_path)])
