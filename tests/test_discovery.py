"""Object discovery: the vision loss (Eqs. 1-3), the CMA-ES search and Eq. (4).

Ground-truth positions (``Dataset.true_pos``) are used here to *check* what
discovery found; discovery itself only sees frames, actions and learned
trajectories.
"""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hypejax import data
from hypejax import discovery as dc
from hypejax import extractors as ex

PADDLE_MASK = (4, 11)  # covers the 2x7 paddle with a pixel of slack

# Jitted once per config (eager dispatch of many tiny ops is slow on CPU).
_vl = jax.jit(dc.vision_loss, static_argnames=("config",))


@pytest.fixture(scope="module")
def breakout_data():
    env, params = envs.make("Breakout")
    return data.collect_random(env, params, jax.random.PRNGKey(0), 2000)


@pytest.fixture(scope="module")
def paddle(breakout_data):
    d = breakout_data
    t0 = time.perf_counter()
    result = dc.discover(d.frames, d.actions, dc.PADDLE_SEARCH, jax.random.PRNGKey(0), done=d.done, verbose=False)
    return result, time.perf_counter() - t0


def _within(traj, truth, px=2.0):
    return np.linalg.norm(np.asarray(traj) - np.asarray(truth), axis=1) <= px


# ------------------------------------------------------------------- loss
def _piecewise(T=60, seg=6):
    """A paddle-like trajectory that reverses every ``seg`` steps, and its turns."""
    vel = np.where((np.arange(T - 1) // seg) % 2 == 0, 2.0, -2.0)
    cols = 40.0 + np.concatenate([[0.0], np.cumsum(vel)])
    traj = np.stack([np.full(T, 70.0), cols], axis=1)
    turns = np.zeros(T, bool)
    turns[seg : T - 1 : seg] = True  # c[t]: transition t differs from t-1
    return jnp.asarray(traj, jnp.float32), jnp.asarray(turns)


def test_vision_loss_perfect_and_wrong_eligibility():
    traj, turns = _piecewise()
    cfg = dc.DiscoveryConfig()
    loss, f1 = _vl(traj, turns, cfg)
    assert float(f1) == pytest.approx(1.0)
    # Eq. (1): -F1 + lambda * mean step (2 px); the extras vanish here.
    assert float(loss) == pytest.approx(-1.0 + cfg.lam * 2.0, abs=1e-5)
    shifted = jnp.roll(turns, 3)
    _, f1_wrong = _vl(traj, shifted, cfg)
    assert float(f1_wrong) == 0.0
    # With a slack of 3 steps the shifted eligibility matches again.
    _, f1_tol = _vl(traj, shifted, dataclasses.replace(cfg, f1_tolerance=3))
    assert float(f1_tol) == pytest.approx(1.0)


def test_vision_loss_penalties():
    traj, turns = _piecewise()
    cfg = dc.DiscoveryConfig()
    still = jnp.full_like(traj, 30.0)
    loss_still, f1_still = _vl(still, turns, cfg)
    assert float(f1_still) == 0.0
    assert float(loss_still) == pytest.approx(cfg.static_weight)  # never moves
    off = dataclasses.replace(cfg, static_weight=0.0)
    assert float(_vl(still, turns, off)[0]) == pytest.approx(0.0, abs=1e-5)
    # Jumps longer than jump_max pay the hinge on top of lambda * step.
    jumpy = traj.at[::2, 0].add(40.0)
    loss_j = _vl(jumpy, turns, cfg)[0]
    loss_nj = _vl(jumpy, turns, dataclasses.replace(cfg, jump_weight=0.0))[0]
    assert float(loss_j) > float(loss_nj)


def test_vision_loss_jit_and_windows():
    traj, turns = _piecewise(T=48)
    cfg = dc.DiscoveryConfig()
    eager = dc.vision_loss(traj, turns, cfg)
    jitted = jax.jit(lambda t, e: dc.vision_loss(t, e, cfg))(traj, turns)
    np.testing.assert_allclose(eager, jitted, rtol=1e-6)
    # Leading axes are independent windows: two copies score like one.
    two = _vl(jnp.stack([traj, traj]), jnp.stack([turns, turns]), cfg)
    np.testing.assert_allclose(two, eager, rtol=1e-5)
    # Invalid frames: a reset frame breaks neither a step nor a changepoint.
    valid = jnp.ones(48, bool).at[20].set(False)
    teleport = traj.at[20].set(jnp.array([5.0, 5.0]))
    np.testing.assert_allclose(_vl(teleport, turns, cfg, valid)[1], 1.0)


def test_vision_loss_champ_variant():
    traj, turns = _piecewise()
    cfg = dc.DiscoveryConfig(changepoints="champ")
    assert float(_vl(traj, turns, cfg)[1]) == pytest.approx(1.0)


def test_vision_loss_bad_input():
    cfg = dc.DiscoveryConfig()
    nan = jnp.full((10, 2), jnp.nan)
    assert np.isnan(float(_vl(nan, jnp.zeros(10, bool), cfg)[0]))
    with pytest.raises(ValueError, match="at least 3 frames"):
        dc.vision_loss(jnp.zeros((2, 2)), jnp.zeros(2, bool), cfg)
    with pytest.raises(ValueError, match="e must have shape"):
        dc.vision_loss(jnp.zeros((10, 2)), jnp.zeros(9, bool), cfg)


def test_config_validation():
    with pytest.raises(ValueError, match="changepoints"):
        dc.DiscoveryConfig(changepoints="bocpd")
    with pytest.raises(ValueError, match="algorithm"):
        dc.DiscoveryConfig(algorithm="pso")
    with pytest.raises(ValueError, match="window"):
        dc.DiscoveryConfig(window=2)
    with pytest.raises(ValueError, match="eps_prox"):
        dc.DiscoveryConfig(eps_prox=-1.0)
    with pytest.raises(TypeError, match="ExtractorConfig"):
        dc.DiscoveryConfig(extractor={"pool": 2})


# --------------------------------------------------------------- discovery
def test_discovers_paddle_from_primitive_actions(paddle, breakout_data):
    result, wall = paddle
    ok = _within(result.trajectory, breakout_data.true_pos["paddle"])
    print(f"\npaddle: {ok.mean():.3f} of 2000 frames within 2 px, F1 {float(result.f1):.3f}, "
          f"{len(result.best_loss)} generations x {result.frames_per_generation} frames, {wall:.1f} s")
    assert ok.mean() >= 0.95
    assert bool(result.found) and float(result.f1) > dc.PADDLE_SEARCH.eps_f1
    assert result.trajectory.shape == (2000, 2)
    assert result.best_loss.shape == result.best_f1.shape == result.mean_loss.shape
    assert np.all(np.isfinite(np.asarray(result.best_loss)))
    # The returned params reproduce the returned trajectory and F1.
    loss, f1, traj = dc.evaluate(result.params, breakout_data.frames, breakout_data.actions, dc.PADDLE_SEARCH, breakout_data.done)
    np.testing.assert_allclose(traj, result.trajectory, atol=1e-3)
    assert float(f1) == pytest.approx(float(result.f1), abs=1e-5)


def test_discovery_is_deterministic(paddle, breakout_data):
    # A short search (same compiled program as the paddle's) twice per key.
    d = breakout_data
    cfg = dataclasses.replace(dc.PADDLE_SEARCH, generations=4, restarts=0)
    runs = [dc.discover(d.frames, d.actions, cfg, jax.random.PRNGKey(k), done=d.done, verbose=False) for k in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0].flat, runs[1].flat)
    np.testing.assert_array_equal(runs[0].best_loss, runs[1].best_loss)
    assert not np.array_equal(runs[0].flat, runs[2].flat)


def test_restart_below_restarts_a_found_object_and_keeps_the_best(paddle, breakout_data):
    # The same short search (program shared with the deterministic test): a
    # found paddle ends the search unless restart_below asks for more; the
    # restarts then keep the run-0 candidate unless one of theirs has a lower
    # loss on all frames.
    d = breakout_data
    cfg = dataclasses.replace(dc.PADDLE_SEARCH, generations=4, restarts=2, patience=4)
    once = dc.discover(d.frames, d.actions, cfg, jax.random.PRNGKey(7), done=d.done, verbose=False)
    assert bool(once.found) and float(once.f1) < 1.0
    assert len(once.best_loss) <= 4
    more = dc.discover(d.frames, d.actions, dataclasses.replace(cfg, restart_below=1.0), jax.random.PRNGKey(7),
                       done=d.done, verbose=False)
    assert len(more.best_loss) > len(once.best_loss)
    np.testing.assert_array_equal(more.best_loss[: len(once.best_loss)], once.best_loss)
    assert float(more.loss) <= float(once.loss)
    low = dc.discover(d.frames, d.actions, dataclasses.replace(cfg, restart_below=float(once.f1) / 2),
                      jax.random.PRNGKey(7), done=d.done, verbose=False)
    np.testing.assert_array_equal(low.flat, once.flat)
    for bad in (0.0, 1.5, True, np.float32(1.5), "0.5"):
        with pytest.raises(ValueError, match="restart_below"):
            dc.DiscoveryConfig(restart_below=bad)
    # numpy scalars are accepted and stored as the float they equal
    as_np = dc.DiscoveryConfig(restart_below=np.float32(0.5), target_f1=np.float64(0.9))
    assert as_np == dc.DiscoveryConfig(restart_below=0.5, target_f1=0.9)
    assert type(as_np.restart_below) is float and type(as_np.target_f1) is float


def test_a_population_tied_from_its_start_is_dropped_for_a_fresh_mean():
    # A scene in which nothing moves: every candidate reads out a resting
    # position, F1 0 and the full stationary penalty, so all losses tie and
    # CMA-ES has no ranking. Each such run ends after flat_patience
    # generations, up to flat_restarts times, before the counted runs
    # (patience + 1 generations each: the first sets the best, then nothing
    # improves).
    frames = np.zeros((240, 84, 84), np.uint8)
    frames[:, 40:46, 20:26] = 170
    frames[:, 10:20, 60:70] = 255
    actions = np.asarray(jax.random.randint(jax.random.PRNGKey(0), (240,), 0, 4), np.int32)
    cfg = dc.DiscoveryConfig(population=8, generations=10, window=16, num_windows=2, patience=4, restarts=1,
                             flat_patience=2, flat_restarts=3)
    res = dc.discover(frames, actions, cfg, jax.random.PRNGKey(3), verbose=False)
    np.testing.assert_array_equal(np.asarray(res.best_loss), np.asarray(res.mean_loss))  # tied throughout
    assert len(res.best_loss) == 3 * 2 + 2 * (4 + 1)
    assert not bool(res.found)
    off = dc.discover(frames, actions, dataclasses.replace(cfg, flat_restarts=0), jax.random.PRNGKey(3), verbose=False)
    assert len(off.best_loss) == 2 * (4 + 1)
    for name in ("flat_patience", "flat_restarts"):
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError, match=name):
                dc.DiscoveryConfig(**{name: bad})


def test_a_run_with_a_ranking_from_its_start_is_not_touched_by_the_flat_rule(breakout_data):
    # The paddle's first generation already ranks its candidates: the rule
    # leaves the search bit-identical (same compiled program as the
    # deterministic test).
    d = breakout_data
    cfg = dataclasses.replace(dc.PADDLE_SEARCH, generations=4, restarts=0)
    on = dc.discover(d.frames, d.actions, cfg, jax.random.PRNGKey(7), done=d.done, verbose=False)
    off = dc.discover(d.frames, d.actions, dataclasses.replace(cfg, flat_restarts=0), jax.random.PRNGKey(7),
                      done=d.done, verbose=False)
    assert float(on.best_loss[0]) < float(on.mean_loss[0]) - cfg.min_improvement
    np.testing.assert_array_equal(on.flat, off.flat)
    np.testing.assert_array_equal(on.best_loss, off.best_loss)


def test_masked_paddle_gives_no_second_object(paddle, breakout_data):
    # Eq. (4): with the learned paddle masked out, the primitive actions have
    # no further object (the ball's motion is not driven by the actions).
    # One run (no restarts) keeps this in the fast suite; the slow suite's
    # test_masked_paddle_with_restarts gives the search every restart.
    d = breakout_data
    cfg = dataclasses.replace(dc.PADDLE_SEARCH, restarts=0, generations=25)
    result = dc.discover(
        d.frames, d.actions, cfg, jax.random.PRNGKey(1), done=d.done,
        mask_positions=paddle[0].trajectory[:, None], mask_size=PADDLE_MASK, verbose=False,
    )
    print(f"\nmasked paddle, actions as source: F1 {float(result.f1):.3f} (eps_F1 {cfg.eps_f1})")
    assert float(result.f1) < dc.PADDLE_SEARCH.eps_f1
    assert not bool(result.found)
    assert float(np.max(result.best_f1)) < paddle[0].f1


def test_diverging_candidates_get_finite_bad_fitness(breakout_data):
    # A NaN or overflowing candidate in the population: its fitness is the
    # large finite BAD_FITNESS and the CMA-ES state stays finite.
    cfg = dc.PADDLE_SEARCH
    es, es_params, step = dc.search_program(dc.program_key(cfg), True)
    x, e_all, src = dc.prepare_search(breakout_data.frames, breakout_data.actions, cfg.extractor, True)
    flat0 = ex.flatten_params(ex.init_extractor(jax.random.PRNGKey(0), cfg.extractor))
    pop = jnp.tile(flat0, (cfg.population, 1))
    pop = pop.at[0].set(jnp.nan).at[1].set(1e30)
    state = es.init(jax.random.PRNGKey(0), flat0, es_params)
    starts = jnp.arange(cfg.num_windows, dtype=jnp.int32) * cfg.window
    _, fit, f1, _ = step(state, jax.random.PRNGKey(1), starts, pop, True, x, e_all, src)
    fit = np.asarray(fit)
    assert fit[0] == dc.BAD_FITNESS and np.all(np.isfinite(fit)) and np.all(np.isfinite(np.asarray(f1)))
    assert np.all(fit[2:] < dc.BAD_FITNESS)
    # Telling the bad fitness keeps the search state finite.
    new_state, fit2, _, _ = step(state, jax.random.PRNGKey(2), starts, pop, False, x, e_all, src)
    assert np.all(np.isfinite(np.asarray(new_state.mean))) and np.all(np.isfinite(np.asarray(fit2)))


def test_bad_input(breakout_data):
    d = breakout_data
    cfg = dc.PADDLE_SEARCH
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="empty"):
        dc.discover(jnp.zeros((0, 84, 84), jnp.uint8), jnp.zeros((0,), jnp.int32), cfg, key)
    with pytest.raises(ValueError, match="no window"):
        dc.discover(d.frames[:20], d.actions[:20], cfg, key)
    with pytest.raises(ValueError, match="no window"):
        # Episodes shorter than a window (a reset every 10 frames).
        dc.discover(d.frames[:200], d.actions[:200], cfg, key, done=np.arange(200) % 10 == 9)
    with pytest.raises(ValueError, match="steps but there are"):
        dc.discover(d.frames[:100], d.actions[:99], cfg, key)
    with pytest.raises(ValueError, match="non-finite"):
        dc.discover(d.frames[:100], jnp.full((100, 2), jnp.nan), cfg, key)
    with pytest.raises(ValueError, match="source must be"):
        dc.discover(d.frames[:100], jnp.zeros((100, 3)), cfg, key)
    with pytest.raises(ValueError, match="PRNG key"):
        dc.discover(d.frames[:100], d.actions[:100], cfg)
    with pytest.raises(ValueError, match="init_params"):
        bad = jax.tree.map(lambda a: a * jnp.nan, ex.init_extractor(key, cfg.extractor))
        dc.discover(d.frames[:100], d.actions[:100], cfg, key, init_params=bad)


# ------------------------------------------------------------ slow checks
@pytest.mark.slow
def test_discovers_ball_from_learned_paddle(paddle):
    # Ball discovery: the source is the *learned* paddle (its extractor run on
    # new random play), the paddle is masked out with its learned positions.
    env, params = envs.make("Breakout")
    d = data.collect_random(env, params, jax.random.PRNGKey(5), 4000)
    pad_params = paddle[0].params
    pad = ex.apply_extractor(pad_params, d.frames, dc.PADDLE_SEARCH.extractor)
    t0 = time.perf_counter()
    result = dc.discover(
        d.frames, pad, dc.BALL_SEARCH, jax.random.PRNGKey(0), done=d.done,
        mask_positions=pad[:, None], mask_size=(2, 9), verbose=False,
    )
    wall = time.perf_counter() - t0
    ball = np.asarray(d.true_pos["ball"])
    tp = np.asarray(d.true_pos["paddle"])
    # Visible: not under the paddle (drawn on top) or its mask.
    visible = ~((np.abs(ball[:, 0] - 71.5) <= 1.5) & (np.abs(ball[:, 1] - tp[:, 1]) <= 5.5))
    ok = _within(result.trajectory, ball)[visible]
    print(f"\nball: {ok.mean():.3f} of {visible.sum()} visible frames within 2 px, F1 {float(result.f1):.3f}, "
          f"{len(result.best_loss)} generations x {result.frames_per_generation} frames, {wall:.1f} s")
    assert ok.mean() >= 0.90
    assert bool(result.found)


def _with_display(frames, period=30):
    """Frames with a score-like display at the top, as bright as the ball:
    one of two glyphs, each shown for ``period`` frames at a time."""
    f = np.array(frames)
    on = (np.arange(len(f)) // period) % 2 == 1
    f[on, 1:3, 30:36] = 255
    f[~on, 1:3, 40:46] = 255
    return f


@pytest.mark.slow  # a learning check: two CMA-ES searches (~35 s in make test)
def test_the_ball_is_found_past_a_display_that_changes_in_place():
    # Every stage sees the display: the paddle is found from the actions on
    # such frames, then the ball from it. The ball search sees the
    # foreground, in which the display is as bright as the ball, with the
    # pixels that are off the scene in a fifth of the frames painted over;
    # so does the found extractor at run time, on a new recording.
    from hypejax import perception as pe
    env, params = envs.make("Breakout")
    d0 = data.collect_random(env, params, jax.random.PRNGKey(0), 2000)
    _, pad_p = dc.discover_masked(_with_display(d0.frames), d0.actions, dc.PADDLE_SEARCH, jax.random.PRNGKey(0), (),
                                  done=d0.done, mask_size=(2, 9))
    d = data.collect_random(env, params, jax.random.PRNGKey(5), 4000)
    frames = _with_display(d.frames)
    cfg = dataclasses.replace(dc.BALL_SEARCH, foreground_input=True, unsteady=0.2)
    res, p = dc.discover_masked(frames, jnp.asarray(pe.positions(pad_p, frames)), cfg, jax.random.PRNGKey(0),
                                (pad_p,), done=d.done, mask_size=(2, 9))
    assert p.extractor.subtract and bool(res.found)
    region = np.asarray(p.params["region"], bool)
    assert region[1:3, 30:36].all() and region[1:3, 40:46].all() and region.sum() < 40
    held = data.collect_random(env, params, jax.random.PRNGKey(6), 2000)
    ball, tp = np.asarray(held.true_pos["ball"]), np.asarray(held.true_pos["paddle"])
    visible = ~((np.abs(ball[:, 0] - 71.5) <= 1.5) & (np.abs(ball[:, 1] - tp[:, 1]) <= 5.5))
    ok = _within(pe.positions(p, _with_display(held.frames)), ball)[visible]
    print(f"\nball past a display: {ok.mean():.3f} of {visible.sum()} held-out frames within 2 px, "
          f"F1 {float(res.f1):.3f}, region {int(region.sum())} px")
    assert ok.mean() >= 0.90


@pytest.mark.slow
def test_discovers_pusher_gripper_from_frames():
    env, params = envs.make("Pusher-pixels")
    d = data.collect_random(env, params, jax.random.PRNGKey(0), 2000)
    t0 = time.perf_counter()
    result = dc.discover(d.frames, d.actions, dc.PADDLE_SEARCH, jax.random.PRNGKey(0), done=d.done, verbose=False)
    wall = time.perf_counter() - t0
    # A point of the gripper, tracked: the U-shaped gripper's drawn pixels
    # have their centroid 2.5 px below its box centre, and the search lands on
    # either point depending on the data (seeds 0, 1 of this recorder: the
    # centroid; seed 2: the centre). So: a constant offset inside the 8x8 box,
    # and every frame within 2 px of it.
    diff = np.asarray(result.trajectory) - np.asarray(d.true_pos["gripper"])
    offset = np.median(diff, axis=0)
    ok = np.linalg.norm(diff - offset, axis=-1) <= 2.0
    print(f"\ngripper: offset {offset.round(2).tolist()} px, {ok.mean():.3f} of 2000 frames within 2 px of it, "
          f"F1 {float(result.f1):.3f}, {wall:.1f} s")
    assert np.all(np.abs(offset) <= 4.0), offset
    assert ok.mean() >= 0.95
    assert bool(result.found)


@pytest.mark.slow
def test_sep_cma_es_and_champ_variants_run(breakout_data):
    d = breakout_data
    for cfg in (
        dataclasses.replace(dc.PADDLE_SEARCH, algorithm="sep_cma_es", generations=30),
        dataclasses.replace(dc.PADDLE_SEARCH, changepoints="champ", generations=30),
    ):
        result = dc.discover(d.frames, d.actions, cfg, jax.random.PRNGKey(0), done=d.done, verbose=False)
        assert np.isfinite(float(result.loss)) and bool(result.found)
        assert _within(result.trajectory, d.true_pos["paddle"]).mean() >= 0.9


@pytest.mark.slow
def test_masked_paddle_with_restarts(paddle, breakout_data):
    d = breakout_data
    result = dc.discover(
        d.frames, d.actions, dc.PADDLE_SEARCH, jax.random.PRNGKey(2), done=d.done,
        mask_positions=paddle[0].trajectory[:, None], mask_size=PADDLE_MASK, verbose=False,
    )
    assert float(result.f1) < dc.PADDLE_SEARCH.eps_f1
    assert len(result.best_loss) > dc.PADDLE_SEARCH.patience  # it did search


def _reward_scene(episodes=20, length=80, seed=0):
    """Synthetic frames: a resting 10x10 target (1.0), a 6x6 source (0.66)
    that in 2 of 3 episodes drives into it over the last 20 frames (a change
    on the episode's last frame), and an 8x8 distractor (0.33) on a random
    walk. Returns frames, source positions, changes, done, target positions."""
    rng = np.random.default_rng(seed)
    T = episodes * length
    frames = np.zeros((T, 84, 84), np.float32)
    src, tar = np.zeros((T, 2), np.float32), np.zeros((T, 2), np.float32)
    changes, done = np.zeros(T, bool), np.zeros(T, bool)

    def box(f, c, size, v):
        r, q = int(round(c[0])) - size // 2, int(round(c[1])) - size // 2
        f[max(r, 0):max(r + size, 0), max(q, 0):max(q + size, 0)] = v

    for ep in range(episodes):
        t0 = ep * length
        goal = np.array([rng.integers(8, 20), rng.integers(12, 72)], np.float32)
        s = np.array([rng.integers(50, 76), rng.integers(10, 74)], np.float32)
        d = np.array([rng.integers(20, 64), rng.integers(10, 74)], np.float32)
        hit = ep % 3 != 2
        wander = rng.normal(0, 1.5, (length, 2))
        for t in range(length):
            left = length - 1 - t
            if hit and left < 20:
                s = s + (goal + np.array([8.0, 0.0]) - s) / (left + 1)  # arrives beside it at the end
            else:
                s = np.clip(s + wander[t], [35, 8], [76, 76])
            d = np.clip(d + rng.normal(0, 2.0, 2), [20, 6], [78, 78])
            f = frames[t0 + t]
            box(f, d, 8, 0.33)
            box(f, goal, 10, 1.0)
            box(f, s, 6, 0.66)
            src[t0 + t], tar[t0 + t] = s, goal
        changes[t0 + length - 1] = hit
        done[t0 + length - 1] = True
    return frames, src, changes, done, tar


def test_given_changes_find_the_resting_partner_of_the_source():
    frames, src, changes, done, tar = _reward_scene()
    cfg = dataclasses.replace(dc.REWARD_PARTNER_SEARCH, generations=20, restarts=0)
    res = dc.discover(frames, src, cfg, jax.random.PRNGKey(0), done=done, changes=changes, verbose=False)
    assert bool(res.found) and float(res.f1) > cfg.eps_f1
    assert _within(res.trajectory, tar, 2.0).mean() >= 0.9
    # The loss scores these changes, not the candidate's own changepoints:
    # the source, which is near its partner at every change, still loses to it.
    e_src = jnp.ones(frames.shape[0], bool)
    _, f1_src = _vl(jnp.asarray(src), e_src, cfg, changes=jnp.asarray(changes))
    assert float(res.f1) > float(f1_src)
    with pytest.raises(ValueError, match="given"):
        dc.discover(frames, src, cfg, jax.random.PRNGKey(0), done=done, verbose=False)
    with pytest.raises(ValueError, match="object source"):
        dc.discover(frames, np.zeros(frames.shape[0], np.int32), cfg, jax.random.PRNGKey(0), done=done,
                    changes=changes, verbose=False)
    with pytest.raises(ValueError, match="motion"):
        dc.discover(frames, src, dc.BALL_SEARCH, jax.random.PRNGKey(0), done=done, changes=changes, verbose=False)
    with pytest.raises(ValueError, match="changes"):
        dc.DiscoveryConfig(changes="reward")


def test_given_changes_score_f_beta_weighing_the_changes_covered():
    traj = jnp.zeros((10, 2), jnp.float32)
    changes = jnp.zeros(10, bool).at[jnp.array([2, 7])].set(True)
    e = jnp.zeros(10, bool).at[jnp.array([2, 3, 4])].set(True)
    # P = 1/2 of the changes are near, R = 1/3 of the near times are changes.
    _, f1 = _vl(traj, e, dataclasses.replace(dc.REWARD_PARTNER_SEARCH, change_weight=1.0), changes=changes)
    _, f3 = _vl(traj, e, dataclasses.replace(dc.REWARD_PARTNER_SEARCH, change_weight=3.0), changes=changes)
    assert float(f1) == pytest.approx(2 * (1 / 6) / (5 / 6))
    assert float(f3) == pytest.approx(10 * (1 / 6) / (9 / 3 + 1 / 2))
    with pytest.raises(ValueError, match="change_weight"):
        dc.DiscoveryConfig(change_weight=0.0)
    with pytest.raises(ValueError, match="given"):
        _vl(traj, e, dc.REWARD_PARTNER_SEARCH)


def test_foreground_fraction_sees_a_readout_beside_its_object():
    # Eq. (1)'s F1 is blind to a constant offset; the readout of an extractor
    # 4 px above the object lies on background pixels.
    rng = np.random.default_rng(0)
    T = 50
    bg = np.zeros((84, 84), np.uint8)
    bg[:, :4] = 142
    frames = np.repeat(bg[None], T, axis=0)
    cols = rng.integers(10, 70, T)
    for t, c in enumerate(cols):
        frames[t, 75:78, c - 4:c + 4] = 100
    on = np.stack([np.full(T, 76.0), cols - 0.5], axis=1)
    assert dc.foreground_fraction(on, frames, bg) == 1.0
    assert dc.foreground_fraction(on + [-4.0, 0.0], frames, bg) == 0.0
    assert dc.foreground_fraction(on + [-2.0, 0.0], frames, bg) == 1.0  # within the 1-px box
    half = on.copy()
    half[: T // 2, 0] -= 10
    assert dc.foreground_fraction(half, frames, bg, moving=None) == 0.5
    assert dc.foreground_fraction(half, frames, bg) == 25 / 49  # frame 0 has no step
    valid = np.arange(T) >= T // 2
    assert dc.foreground_fraction(half, frames, bg, valid) == 1.0
    assert np.isnan(dc.foreground_fraction(np.full((T, 2), np.nan), frames, bg))
    # A static wall is background: a readout resting on it is not on an
    # object; with moving frames only, nothing counts.
    assert dc.foreground_fraction(np.tile([40.0, 1.0], (T, 1)), frames, bg, moving=None) == 0.0
    assert np.isnan(dc.foreground_fraction(np.tile([40.0, 1.0], (T, 1)), frames, bg))
    # Chunks change nothing.
    assert dc.foreground_fraction(half, frames, bg, moving=None, chunk=7) == 0.5
    # An object resting in one place in most frames is in the median there;
    # in the frames where it moves it is not.
    rest = np.repeat(bg[None], T, axis=0)
    where = np.full(T, 40)
    where[10:16] = [43, 46, 49, 52, 55, 58]
    for t, c in enumerate(where):
        rest[t, 20:28, c - 4:c + 4] = 170
    med = np.asarray(ex.background_frame(rest))
    track = np.stack([np.full(T, 23.5), where - 0.5], axis=1)
    # (the step back to its resting place, t = 16, lands on the median's copy)
    assert dc.foreground_fraction(track, rest, med) == 6 / 7
    assert dc.foreground_fraction(track, rest, med, moving=None) < 0.2
    # A hollow sprite (the pusher's gripper, an 8-px outline) has no
    # foreground at its centre: the box the loop would paint over (its mask,
    # half-sizes (5, 5) for 11x11) holds the outline; 1 px about the centre does not.
    hollow = np.repeat(np.zeros((84, 84), np.uint8)[None], T, axis=0)
    centre = np.stack([np.full(T, 40.0), 20.0 + np.arange(T)], axis=1)
    for t, (r, c) in enumerate(centre.astype(int)):
        hollow[t, r - 4:r + 4, c - 4:c + 4] = 85
        hollow[t, r - 3:r + 3, c - 3:c + 3] = 0
    still = np.zeros((84, 84), np.uint8)
    assert dc.foreground_fraction(centre, hollow, still) == 0.0
    assert dc.foreground_fraction(centre, hollow, still, radius=(5, 5)) == 1.0
    assert dc.foreground_fraction(centre + [6.0, 0.0], hollow, still, radius=(1, 5)) == 0.0
    with pytest.raises(ValueError, match="radius"):
        dc.foreground_fraction(centre, hollow, still, radius=(1, -1))
    with pytest.raises(ValueError, match="trajectory"):
        dc.foreground_fraction(on[:3], frames, bg)


def test_moving_steps_counts_steps_within_episodes_only():
    T = 101
    traj = np.zeros((T, 2), np.float32)
    traj[60:, 1] = 1.0  # one step of 1 px (59 -> 60)
    assert dc.moving_steps(traj) == 1
    traj[80:, 0] = 0.4  # below 0.5 px: no move
    assert dc.moving_steps(traj) == 1
    assert dc.moving_steps(traj, moving=0.3) == 2
    valid = np.ones(T, bool)
    valid[60] = False  # the step 59 -> 60 spans a reset
    assert dc.moving_steps(traj, valid) == 0
    traj[59] = np.nan  # its two steps are not counted
    assert dc.moving_steps(traj) == 0
    assert dc.moving_steps(np.cumsum(np.ones((T, 2)), axis=0)) == T - 1
    assert dc.moving_steps(np.zeros((1, 2))) == 0
    with pytest.raises(ValueError, match="trajectory"):
        dc.moving_steps(np.zeros((T, 3)))
    with pytest.raises(ValueError, match="valid"):
        dc.moving_steps(traj, np.ones(T - 1, bool))


def test_discovery_config_validates_refine_and_min_foreground():
    for bad in ({"refine": -1}, {"refine": 1.5}, {"refine": True}, {"min_foreground": 1.5}, {"min_foreground": -0.1},
                {"min_moves": -1}, {"min_moves": 1.5}, {"min_moves": True}):
        with pytest.raises(ValueError):
            dc.DiscoveryConfig(**bad)


def _contact_frames(n=120, seed=0):
    """Pusher frames with the gripper touching the block on one of its four
    sides (and the true gripper and block centres), ground truth for the
    check only: float32[n, 84, 84], f32[n, 2], f32[n, 2]."""
    import envs.pusher as P
    env, params = envs.make("Pusher-pixels")
    rng = np.random.default_rng(seed)
    moves = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])
    frames, g, b = [], [], []
    for i in range(n):
        blk = np.array([rng.integers(20, 70), rng.integers(20, 62)])
        d = moves[i % 4]
        grp = blk - 7 * d + int(rng.integers(-3, 4)) * (d[::-1] != 0)
        s = P.EnvState(gripper=jnp.asarray(grp, jnp.int32), block=jnp.asarray(blk, jnp.int32),
                       target=jnp.asarray([6, 42], jnp.int32), time=jnp.int32(0))
        frames.append(np.asarray(env.render(s)))
        g.append(grp)
        b.append(blk)
    return np.asarray(frames), np.asarray(g, np.float32), np.asarray(b, np.float32)


def test_a_matched_gripper_is_tracked_where_it_touches_the_block():
    # From 2,000 random pusher frames: the gripper found from the actions
    # keeps its appearance (the U, 40 px), and its readout, matched to it
    # within 4 px, stays on the gripper where it touches the block; the
    # CNN's own readout is pulled off there. The readout is the U's centroid:
    # 0.1 px below the box centre, half a pixel left (the box's centre lies
    # between pixels).
    from hypejax import perception as pe
    env, params = envs.make("Pusher-pixels")
    d = data.collect_random(env, params, jax.random.PRNGKey(0), 2000, hold_mean=3.0)
    cfg = dataclasses.replace(dc.PADDLE_SEARCH, match_radius=4, restarts=1)
    res, grip = dc.discover_masked(d.frames, d.actions, cfg, jax.random.PRNGKey(0), (), done=d.done,
                                   mask_size=(11, 11))
    assert bool(res.found) and grip.extractor.match_radius == 4
    t = np.asarray(grip.params["template"])
    assert t.shape == (15, 15) and int(np.asarray(ex.template_stencil(t)).sum()) == 40
    frames, g, _ = _contact_frames()
    err = lambda p: np.linalg.norm(pe.positions(p, frames) - (g + np.array([0.1, -0.5])), axis=1)
    plain = pe.learned(dataclasses.replace(grip.extractor, match_radius=0), grip.params)
    matched, cnn = err(grip), err(plain)
    print(f"\ngripper at contact: matched {np.mean(matched <= 0.5):.2f}, CNN {np.mean(cnn <= 0.5):.2f} within 0.5 px")
    assert np.mean(matched <= 0.5) >= 0.95 and np.mean(matched <= 0.5) > np.mean(cnn <= 0.5)


def test_discover_masked_paints_the_sprites_of_matched_objects(monkeypatch):
    # A masked object with a template is painted over as its sprite, placed
    # by its anchor, in the search; the extractor found keeps the masks and
    # its own template.
    from types import SimpleNamespace
    from hypejax import perception as pe
    frames, g, b = _contact_frames(40, seed=1)
    bg = np.zeros((84, 84), np.float32)
    u_read = g + np.array([0.1, -0.5])
    t = ex.object_template(frames, u_read + np.array([0.0, 0.3]), bg, (15, 15))
    grip = pe.learned(pe.MaskedExtractor(mask_size=(11, 11), match_radius=4),
                      {"net": ex.init_extractor(jax.random.PRNGKey(0)), "masks": {}, "background": bg, "template": t})
    seen = {}

    def fake(frames_, source, config, key, **kw):
        seen.update(kw)
        return SimpleNamespace(params=ex.init_extractor(jax.random.PRNGKey(1), config.extractor), trajectory=jnp.asarray(b),
                               region=None)

    monkeypatch.setattr(dc, "discover", fake)
    cfg = dataclasses.replace(dc.BALL_SEARCH, match_radius=3)
    _, p = dc.discover_masked(frames, jnp.asarray(u_read), cfg, jax.random.PRNGKey(0), (grip,), mask_size=(11, 11),
                              masked_positions=[u_read])
    np.testing.assert_array_equal(np.asarray(seen["mask_stencils"])[0], np.asarray(ex.template_stencil(t)))
    np.testing.assert_allclose(np.asarray(seen["mask_positions"])[:, 0], u_read - np.asarray(ex.template_centre(t)),
                               atol=1e-5)
    assert p.extractor.match_radius == 3 and p.extractor.masks == (grip.extractor,) and "template" in p.params
    # The box path is unchanged without templates.
    plain = pe.learned(pe.MaskedExtractor(mask_size=(11, 11)), {k: v for k, v in grip.params.items() if k != "template"})
    dc.discover_masked(frames, jnp.asarray(u_read), dc.BALL_SEARCH, jax.random.PRNGKey(0), (plain,),
                       mask_size=(11, 11), masked_positions=[u_read])
    assert seen["mask_stencils"] is None
    np.testing.assert_allclose(np.asarray(seen["mask_positions"])[:, 0], u_read)
    with pytest.raises(ValueError, match="match_radius"):
        dc.DiscoveryConfig(match_radius=-1)


def test_a_learned_template_is_aligned_past_a_jittering_readout(monkeypatch):
    # A pooled CNN's readout lies on half pixels and rounds either way: here
    # one pixel further down, and independently one further right, in 45% of
    # the frames. The plain median of the patches keeps each edge but loses
    # the corner both shifts move (present in 30% of the frames): a rim the
    # sprite mask would leave. Aligned to the template it is the whole block.
    from hypejax import perception as pe
    rng = np.random.default_rng(0)
    n = 500
    frames = np.zeros((n, 84, 84), np.float32)
    centre = np.stack([rng.integers(10, 74, n), rng.integers(10, 74, n)], axis=1)
    for i, (r, c) in enumerate(centre):
        frames[i, r - 3:r + 3, c - 3:c + 3] = 2 / 3
    jitter = (rng.random((n, 2)) < 0.45).astype(np.int64)
    read = (centre + jitter).astype(np.float32)
    monkeypatch.setattr(dc.pe, "positions", lambda p, f: read[: len(f)])
    fn = pe.MaskedExtractor(mask_size=(11, 11), match_radius=2)
    params = {"background": np.zeros((84, 84), np.float32)}
    plain = dc.learned_template(frames, fn, params, (11, 11), align=0)
    aligned = dc.learned_template(frames, fn, params, (11, 11))
    assert int(np.asarray(ex.template_stencil(plain)).sum()) == 35
    st = np.asarray(ex.template_stencil(aligned))
    rows, cols = np.nonzero(st)
    assert st.sum() == 36 and rows.max() - rows.min() == 5 and cols.max() - cols.min() == 5  # one 6x6 square
    # Without match_radius nothing is aligned.
    same = dc.learned_template(frames, dataclasses.replace(fn, match_radius=0), params, (11, 11))
    np.testing.assert_array_equal(same, plain)
