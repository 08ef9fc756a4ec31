"""Tests of envs.breakout: the HyPE Breakout rules of domains.md, exactly."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import envs
from envs import breakout as eb
from envs.core import EnvError

ENV = eb.Breakout(obs_kind="pixels")
SENV = eb.Breakout(obs_kind="state")
P = eb.EnvParams()
KEY = jax.random.PRNGKey(0)


def _state(**kw) -> eb.EnvState:
    """The reset state with fields overridden (ints become int32 scalars)."""
    s = ENV.reset_env(KEY, P)
    blocks = kw.pop("blocks", None)
    s = s.replace(**{k: jnp.int32(v) for k, v in kw.items()})
    if blocks is not None:
        s = eb.with_blocks(s, jnp.asarray(blocks, bool))
    return s


def _step(s, action=0, key=KEY, params=P, env=ENV):
    return env.step(key, s, jnp.int32(action), params)


def _tree_equal(a, b) -> bool:
    return all(
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


# ------------------------------------------------------------- API basics
def test_registry_and_spaces():
    env, params = envs.make("Breakout")
    assert isinstance(env, eb.Breakout) and env.obs_kind == "pixels"
    assert isinstance(params, eb.EnvParams)
    assert params.max_steps_in_episode == 20_000 and params.num_balls == 5
    senv, _ = envs.make("Breakout-state")
    assert senv.obs_kind == "state"
    assert env.num_actions == 4
    assert env.observation_space(params).shape == (84, 84)
    assert env.observation_space(params).dtype == jnp.uint8
    assert senv.observation_space(params).shape == (6,)
    obs, _ = senv.reset(KEY, params)
    assert obs.dtype == jnp.float32 and obs.shape == (6,)
    assert bool(senv.observation_space(params).contains(obs))


def test_state_obs_and_true_positions():
    s = _state(ball_row=40, ball_col=30, vel_row=-2, vel_col=1, paddle_col=20)
    obs = np.asarray(SENV.state_obs(s, P))
    np.testing.assert_array_equal(obs, [71.5, 23.0, 40.5, 30.5, -2.0, 1.0])
    tp = ENV.true_positions(ENV.reset_env(KEY, P))
    np.testing.assert_array_equal(np.asarray(tp["paddle"]), [71.5, 45.0])
    s0 = ENV.reset_env(KEY, P)
    np.testing.assert_array_equal(
        np.asarray(tp["ball"]), [int(s0.ball_row) + 0.5, int(s0.ball_col) + 0.5]
    )
    assert tp["ball"].dtype == jnp.float32


def _random_rollout(env, key, n):
    """n random steps (unjitted Python loop over the jitted step)."""
    obs, s = env.reset(key, P)
    out = []
    for k in jax.random.split(key, n):
        ka, ks = jax.random.split(k)
        a = jax.random.randint(ka, (), 0, 4)
        obs, s, r, te, tr, info = env.step(ks, s, a, P)
        out.append((obs, s, r, te, tr, info["life_lost"], info["blocks_hit"]))
    return out


def test_jit_equals_nojit():
    fast = _random_rollout(ENV, jax.random.PRNGKey(3), 3)
    with jax.disable_jit():
        slow = _random_rollout(ENV, jax.random.PRNGKey(3), 3)
    assert _tree_equal(fast, slow)


def test_vmap_equals_python_loop():
    keys = jax.random.split(jax.random.PRNGKey(7), 3)

    def run(key):
        obs, s = SENV.reset(key, P)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (), 0, 4)
            obs, s, r, te, tr, _ = SENV.step(ks, s, a, P)
            return s, (obs, r, te)

        return jax.lax.scan(body, s, jax.random.split(key, 40))

    run = jax.jit(run)
    batched = jax.vmap(run)(keys)
    for b, key in enumerate(keys):
        single = run(key)
        assert _tree_equal(jax.tree.map(lambda x: x[b], batched), single)


def test_determinism_per_seed():
    a = _random_rollout(SENV, jax.random.PRNGKey(11), 20)
    b = _random_rollout(SENV, jax.random.PRNGKey(11), 20)
    assert _tree_equal(a, b)
    spawns = {
        (int(s.ball_col), int(s.vel_col))
        for s in (SENV.reset_env(jax.random.PRNGKey(i), P) for i in range(40))
    }
    cols = {c for c, _ in spawns}
    assert cols <= set(range(20, 36)) and len(cols) >= 8
    assert {v for _, v in spawns} == {-1, 1}


# ------------------------------------------------------------ the frame
def _expected_frame(s) -> np.ndarray:
    f = np.zeros((84, 84), np.uint8)
    f[4:8, :] = 76
    f[80:84, :] = 76
    f[:, 8:12] = 76
    f[:, 72:76] = 76
    blocks = np.asarray(s.blocks)
    for i in range(5):
        for j in range(20):
            if blocks[i, j]:
                f[22 + 2 * i : 24 + 2 * i, 12 + 3 * j : 15 + 3 * j] = 127
    r, c, p = int(s.ball_row), int(s.ball_col), int(s.paddle_col)
    f[r : r + 2, c : c + 2] = 255
    f[71:73, p : p + 7] = 191
    return f


def test_first_frame_exact():
    obs, s = ENV.reset(KEY, P)
    frame = np.asarray(obs)
    assert frame.dtype == np.uint8 and frame.shape == (84, 84)
    assert int(s.ball_row) == 46 and 20 <= int(s.ball_col) <= 35
    np.testing.assert_array_equal(frame, _expected_frame(s))
    # spot checks straight from the spec's table
    assert (frame[4:8, 0:84] == 76).all() and (frame[80:84] == 76).all()
    assert (frame[8:80, 8:12] == 76).all() and (frame[8:80, 72:76] == 76).all()
    assert (frame[22:32, 12:72] == 127).all() and (frame[32:46, 12:72] == 0).all()
    assert (frame[71:73, 42:49] == 191).all() and (frame == 191).sum() == 14
    assert (frame == 255).sum() == 4 and (frame == 127).sum() == 600


@pytest.mark.parametrize(
    "ball,paddle,holes",
    [((30, 40), 20, [(4, 9), (0, 0)]), ((70, 40), 38, []), ((22, 13), 64, [(0, 0)]),
     ((71, 12), 12, [(i, j) for i in range(5) for j in range(0, 20, 2)])],
)
def test_frame_draw_order(ball, paddle, holes):
    blocks = np.ones((5, 20), bool)
    for h in holes:
        blocks[h] = False
    s = _state(ball_row=ball[0], ball_col=ball[1], paddle_col=paddle, blocks=blocks)
    np.testing.assert_array_equal(np.asarray(ENV.render(s)), _expected_frame(s))


# --------------------------------------------------------------- dynamics
@pytest.mark.parametrize("offset", range(-1, 7))
@pytest.mark.parametrize("vc", [-1, 1])
def test_paddle_bounce_table(offset, vc):
    table = {-1: (-1, -1), 0: (-1, -1), 1: (-2, -1), 2: (-2, -1),
             3: (-2, 1), 4: (-2, 1), 5: (-1, 1), 6: (-1, 1)}
    pc = 30
    c = pc + offset - vc  # so that the next col is pc + offset
    s = _state(ball_row=69, ball_col=c, vel_row=1, vel_col=vc, paddle_col=pc)
    _, s2, r, te, tr, info = _step(s)
    assert (int(s2.vel_row), int(s2.vel_col)) == table[offset]
    # the ball moves by its new velocity in the same step
    assert (int(s2.ball_row), int(s2.ball_col)) == (69 + table[offset][0], c + table[offset][1])
    assert float(r) == 0 and not bool(info["life_lost"])


@pytest.mark.parametrize("offset", [-3, -2, 7, 8])
def test_paddle_miss_just_outside(offset):
    pc = 30
    s = _state(ball_row=69, ball_col=pc + offset - 1, vel_row=1, vel_col=1, paddle_col=pc)
    _, s2, *_ = _step(s)
    assert int(s2.vel_row) == 1 and int(s2.ball_row) == 70


def test_paddle_only_bounces_descending_ball():
    s = _state(ball_row=71, ball_col=32, vel_row=-1, vel_col=1, paddle_col=30)
    _, s2, *_ = _step(s)
    assert (int(s2.ball_row), int(s2.vel_row)) == (70, -1)


def test_paddle_next_to_wall_stays_in_field():
    # offset 1 asks for (-2, -1), into the left wall: reflected in the same step.
    s = _state(ball_row=69, ball_col=12, vel_row=1, vel_col=1, paddle_col=12)
    _, s2, *_ = _step(s)
    assert (int(s2.vel_row), int(s2.vel_col)) == (-2, 1)
    assert (int(s2.ball_row), int(s2.ball_col)) == (67, 13)
    # a ball meeting the left wall and the paddle together: the wall first
    s = _state(ball_row=69, ball_col=12, vel_row=1, vel_col=-1, paddle_col=12)
    _, s2, *_ = _step(s)
    assert (int(s2.vel_row), int(s2.vel_col)) == (-2, 1)


@pytest.mark.parametrize(
    "pos,vel,new_vel,new_pos",
    [((40, 12), (1, -1), (1, 1), (41, 13)),     # left wall
     ((40, 70), (-1, 1), (-1, -1), (39, 69)),   # right wall
     ((8, 40), (-1, 1), (1, 1), (9, 41)),       # top wall
     ((9, 40), (-2, -1), (2, -1), (11, 39)),    # top wall at speed 2
     ((8, 12), (-1, -1), (1, 1), (9, 13)),      # top-left corner
     ((8, 70), (-2, 1), (2, -1), (10, 69))],    # top-right corner
)
def test_walls(pos, vel, new_vel, new_pos):
    s = _state(ball_row=pos[0], ball_col=pos[1], vel_row=vel[0], vel_col=vel[1])
    _, s2, r, *_ = _step(s)
    assert (int(s2.vel_row), int(s2.vel_col)) == new_vel
    assert (int(s2.ball_row), int(s2.ball_col)) == new_pos
    assert float(r) == 0


def test_block_hit_from_below():
    s = _state(ball_row=32, ball_col=15, vel_row=-1, vel_col=1)
    _, s2, r, te, tr, info = _step(s)
    assert float(r) == 1.0 and r.dtype == jnp.float32 and int(info["blocks_hit"]) == 1
    expected = np.ones((5, 20), bool)
    expected[4, 1] = False
    np.testing.assert_array_equal(np.asarray(s2.blocks), expected)
    assert int(s2.blocks_left) == 99 and int(s2.score) == 1
    # row velocity flips; the ball stays where it was this step
    assert (int(s2.vel_row), int(s2.vel_col)) == (1, 1)
    assert (int(s2.ball_row), int(s2.ball_col)) == (32, 15)


def test_block_hit_from_above_at_speed_2():
    blocks = np.ones((5, 20), bool)
    s = _state(ball_row=19, ball_col=40, vel_row=2, vel_col=-1, blocks=blocks)
    _, s2, r, *_ = _step(s)
    assert float(r) == 1 and not bool(np.asarray(s2.blocks)[0, 9])
    assert int(np.asarray(s2.blocks).sum()) == 99
    assert (int(s2.ball_row), int(s2.vel_row)) == (19, -2)


@pytest.mark.parametrize("start_row", [32, 33, 34, 35])
@pytest.mark.parametrize("vc", [-1, 1])
def test_speed_2_never_carves(start_row, vc):
    """A ball rising at 2 rows/step hits the bottom row first, one block a step,
    and only enters a block row once the blocks in its way are gone."""
    s = _state(ball_row=start_row, ball_col=40, vel_row=-2, vel_col=vc)
    removed = []
    for t in range(6):
        before = np.asarray(s.blocks)
        _, s, r, *_ = _step(s)
        after = np.asarray(s.blocks)
        gone = np.argwhere(before & ~after)
        assert len(gone) == int(r) <= 1
        removed += [tuple(g) for g in gone]
        assert int(s.ball_row) >= 32  # never inside the (full) bottom block row
    assert removed and all(i == 4 for i, _ in removed)


def test_hole_is_entered_but_next_row_is_hit():
    blocks = np.ones((5, 20), bool)
    blocks[4, 10:12] = False  # a 6-px hole in the bottom row, cols 42-47
    s = _state(ball_row=33, ball_col=43, vel_row=-2, vel_col=1, blocks=blocks)
    hits = []
    for _ in range(4):
        before = np.asarray(s.blocks)
        _, s, r, *_ = _step(s)
        hits += [tuple(g) for g in np.argwhere(before & ~np.asarray(s.blocks))]
        if hits:
            break
    assert hits == [(3, 10)] or hits == [(3, 11)]
    assert int(s.vel_row) == 2 and int(s.ball_row) >= 30


def test_life_loss_and_respawn():
    s = _state(ball_row=78, ball_col=60, vel_row=1, vel_col=1, paddle_col=12)
    _, s2, r, te, tr, info = _step(s, key=jax.random.PRNGKey(5))
    assert bool(info["life_lost"]) and int(info["lives"]) == 4 and int(s2.balls_left) == 4
    assert not bool(te) and not bool(tr) and float(r) == 0
    assert int(s2.ball_row) == 46 and 20 <= int(s2.ball_col) <= 35
    assert int(s2.vel_row) == 1 and int(s2.vel_col) in (-1, 1)
    # speed 2: ball at 77 whose next box would overlap the wall
    s = _state(ball_row=77, ball_col=60, vel_row=2, vel_col=1, paddle_col=12)
    assert bool(_step(s)[5]["life_lost"])
    # one row higher it is still in play
    s = _state(ball_row=76, ball_col=60, vel_row=2, vel_col=1, paddle_col=12)
    _, s2, _, _, _, info = _step(s)
    assert not bool(info["life_lost"]) and int(s2.ball_row) == 78


def test_game_ends_after_five_balls_then_resets():
    s = ENV.reset_env(KEY, P)
    lost = 0
    for t in range(400):  # the paddle never moves; every ball from the spawn misses it eventually
        o, s_next, r, te, tr, info = _step(s, action=2, key=jax.random.PRNGKey(t))
        lost += int(info["life_lost"])
        if bool(te):
            assert lost == 5 and int(info["lives"]) == 0
            assert int(info["final_state"].balls_left) == 0
            fresh = s_next
            assert int(fresh.balls_left) == 5 and int(fresh.time) == 0
            assert int(fresh.score) == 0 and bool(np.asarray(fresh.blocks).all())
            np.testing.assert_array_equal(np.asarray(o), np.asarray(ENV.render(fresh)))
            np.testing.assert_array_equal(
                np.asarray(info["final_observation"]), np.asarray(ENV.render(info["final_state"]))
            )
            break
        assert int(s_next.balls_left) == 5 - lost
        s = s_next
    else:
        pytest.fail("game did not terminate")


def test_terminated_when_last_ball_lost():
    s = _state(ball_row=78, ball_col=60, vel_row=1, vel_col=1, paddle_col=12, balls_left=1)
    _, s2, r, te, tr, info = _step(s)
    assert bool(te) and not bool(tr) and bool(info["life_lost"])


def test_regeneration_when_last_block_goes():
    blocks = np.zeros((5, 20), bool)
    blocks[4, 1] = True
    s = _state(ball_row=32, ball_col=15, vel_row=-1, vel_col=1, blocks=blocks, score=99)
    _, s2, r, te, tr, info = _step(s)
    assert float(r) == 1 and bool(info["regenerated"]) and int(info["blocks_hit"]) == 1
    assert bool(np.asarray(s2.blocks).all()) and int(s2.blocks_left) == 100
    assert int(s2.score) == 100
    # one block more left: no regeneration
    blocks[0, 0] = True
    s = _state(ball_row=32, ball_col=15, vel_row=-1, vel_col=1, blocks=blocks)
    _, s2, r, te, tr, info = _step(s)
    assert not bool(info["regenerated"]) and int(np.asarray(s2.blocks).sum()) == 1


def test_truncation():
    params = eb.EnvParams(max_steps_in_episode=10)
    obs, s = ENV.reset(KEY, params)
    for t in range(1, 11):
        obs, s2, r, te, tr, info = ENV.step(jax.random.PRNGKey(t), s, jnp.int32(0), params)
        assert bool(tr) == (t == 10) and not bool(te)
        if t < 10:
            assert int(s2.time) == t
        s = s2
    assert int(s.time) == 0 and int(info["final_state"].time) == 10


def test_truncation_param_via_make():
    env, params = envs.make("Breakout", max_steps_in_episode=3)
    assert params.max_steps_in_episode == 3


@pytest.mark.parametrize("action,dp", [(0, 0), (1, 0), (2, -2), (3, 2)])
def test_actions_move_paddle(action, dp):
    s = _state(paddle_col=30)
    assert int(_step(s, action)[1].paddle_col) == 30 + dp


def test_paddle_clamped():
    assert int(_step(_state(paddle_col=12), 2)[1].paddle_col) == 12
    assert int(_step(_state(paddle_col=64), 3)[1].paddle_col) == 64
    assert int(_step(_state(paddle_col=13), 2)[1].paddle_col) == 12


@pytest.mark.parametrize("action", [-1, 4, 7, 2**31 - 1])
def test_out_of_range_action_is_noop(action):
    s = _state(paddle_col=30)
    assert _tree_equal(_step(s, action)[:5], _step(s, 0)[:5])


# ------------------------------------------------------------ bad input
def test_bad_input():
    obs, s = ENV.reset(KEY, P)
    with pytest.raises(EnvError):
        ENV.step(KEY, s, jnp.float32(2.0), P)
    with pytest.raises(EnvError):
        ENV.step(KEY, s, jnp.array([2, 3], jnp.int32), P)

    @struct.dataclass
    class OtherParams:  # shaped like another env's params (a pytree)
        max_steps_in_episode: int = 10

    @dataclasses.dataclass(frozen=True)
    class NotAPytree:
        max_steps_in_episode: int = 10

    with pytest.raises(TypeError):  # JAX itself refuses it at the jit boundary
        ENV.step(KEY, s, jnp.int32(0), NotAPytree())
    with pytest.raises(EnvError):
        ENV.step(KEY, s, jnp.int32(0), OtherParams())
    with pytest.raises(EnvError):
        ENV.reset(KEY, OtherParams())
    with pytest.raises(EnvError):
        ENV.step(KEY, {"ball_row": 0}, jnp.int32(0), P)
    with pytest.raises(EnvError):
        ENV.render({"ball_row": 0})
    with pytest.raises(ValueError):
        eb.with_blocks(s, np.ones((4, 20), bool))


def test_pusher_params_rejected():
    try:
        _, pusher_params = envs.make("Pusher")
    except Exception as e:  # another engineer's module may not be importable yet
        pytest.skip(f"Pusher unavailable: {e!r}")
    obs, s = ENV.reset(KEY, P)
    with pytest.raises(EnvError):
        ENV.step(KEY, s, jnp.int32(0), pusher_params)


# ---------------------------------------------------------- properties
def _block_ref(blocks, r, c, vr, vc):
    nr, nc = r + vr, c + vc
    return eb._resolve_blocks_dense(blocks, r, c, nr, nc, vr, vc, jnp.bool_(True))


def _block_fast(blocks, r, c, vr, vc):
    nr, nc = r + vr, c + vc
    b, left, hit, reg = eb._resolve_blocks(
        blocks, blocks.sum(dtype=jnp.int32), r, c, nr, nc, vr, vc, jnp.bool_(True)
    )
    return b, hit, reg


_block_pair = jax.jit(jax.vmap(lambda *a: (_block_ref(*a), _block_fast(*a))))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), density=st.floats(0.0, 1.0))
def test_fast_block_test_matches_dense_reference(seed, density):
    n = 256
    k = jax.random.split(jax.random.PRNGKey(seed), 5)
    blocks = jax.random.bernoulli(k[0], density, (n, 5, 20))
    r = jax.random.randint(k[1], (n,), 14, 40)
    c = jax.random.randint(k[2], (n,), 12, 71)
    vr = jnp.array([-2, -1, 1, 2])[jax.random.randint(k[3], (n,), 0, 4)]
    vc = jnp.array([-1, 1])[jax.random.randint(k[4], (n,), 0, 2)]
    c = jnp.clip(c, 12 + (vc < 0), 70 - (vc > 0))
    ref, fast = _block_pair(blocks, r, c, vr, vc)
    assert _tree_equal(ref, fast)


_N_STEPS = 48


@jax.jit
def _trajectory(s, actions, key):
    def body(s, x):
        a, k = x
        _, s2, r, te, tr, info = SENV.step(k, s, a, P)
        return s2, (s2, r, info["regenerated"], info["final_state"], te | tr)

    return jax.lax.scan(body, s, (actions, jax.random.split(key, _N_STEPS)))[1]


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    actions=st.lists(st.integers(-2, 5), min_size=_N_STEPS, max_size=_N_STEPS),
    seed=st.integers(0, 2**31 - 1),
    ball=st.tuples(st.integers(8, 78), st.integers(12, 70)),
    vel=st.tuples(st.sampled_from([-2, -1, 1, 2]), st.sampled_from([-1, 1])),
    paddle=st.integers(6, 32),
    density=st.floats(0.0, 1.0),
)
def test_invariants_random_play(actions, seed, ball, vel, paddle, density):
    key = jax.random.PRNGKey(seed)
    blocks = np.asarray(jax.random.bernoulli(key, density, (5, 20)))
    s0 = _state(ball_row=ball[0], ball_col=ball[1], vel_row=vel[0], vel_col=vel[1],
                paddle_col=2 * paddle, blocks=blocks)
    # (a ball starting inside a block, as after a regeneration, hits it first)
    states, rewards, regen, finals, done = jax.tree.map(
        np.asarray, _trajectory(s0, jnp.asarray(actions, jnp.int32), key)
    )
    prev_blocks = blocks
    for t in range(_N_STEPS):
        fin = jax.tree.map(lambda x: x[t], finals)
        st_ = jax.tree.map(lambda x: x[t], states)
        for s in (fin, st_):
            assert 8 <= s.ball_row <= 78 and 12 <= s.ball_col <= 70
            assert 12 <= s.paddle_col <= 64 and s.paddle_col % 2 == 0
            assert s.vel_row in (-2, -1, 1, 2) and s.vel_col in (-1, 1)
            assert s.blocks_left == s.blocks.sum()
        removed = int((prev_blocks & ~fin.blocks).sum())
        if regen[t]:
            assert fin.blocks.all() and prev_blocks.sum() == 1 and rewards[t] == 1
        else:
            assert not (fin.blocks & ~prev_blocks).any()  # never grows
            assert removed == rewards[t] <= 1
        prev_blocks = st_.blocks


# --------------------------------------------------------------- policies
def _follow(s):
    """Scripted policy from true_positions: keep the paddle under the ball."""
    tp = SENV.true_positions(s)
    d = tp["ball"][1] - tp["paddle"][1]
    return jnp.where(d < -1, 2, jnp.where(d > 1, 3, 0)).astype(jnp.int32)


def _game_scores(policy, keys, n_steps, params=P):
    """Blocks hit in the first game from each key (vmapped), and whether it ended."""

    def run(key):
        _, s = SENV.reset(key, params)

        def body(c, k):
            s, tot, done = c
            ka, ks = jax.random.split(k)
            a = policy(ka, s)
            _, s, r, te, tr, _ = SENV.step(ks, s, a, params)
            tot = tot + jnp.where(done, 0.0, r)
            return (s, tot, done | te | tr), None

        (s, tot, done), _ = jax.lax.scan(body, (s, 0.0, False), jax.random.split(key, n_steps))
        return tot, done

    return jax.tree.map(np.asarray, jax.jit(jax.vmap(run))(keys))


def test_scripted_policy_clears_100_blocks_fast():
    tot, _ = _game_scores(lambda k, s: _follow(s), jax.random.split(jax.random.PRNGKey(1), 2), 10_000)
    assert (tot >= 100).all(), tot


def test_random_policy_scores_much_less():
    tot, done = _game_scores(
        lambda k, s: jax.random.randint(k, (), 0, 4), jax.random.split(jax.random.PRNGKey(0), 8), 6000
    )
    assert done.all()  # 5 balls are lost well within 6000 steps
    assert tot.mean() < 30, tot


@pytest.mark.slow
def test_scripted_policy_full_game():
    # The centring policy never loses a ball, so each game runs to the time
    # limit; some end in a periodic orbit that never reaches the last block
    # (seed 2 gave 199, 99, 99, 577), hence a bound on the mean.
    tot, done = _game_scores(lambda k, s: _follow(s), jax.random.split(jax.random.PRNGKey(2), 4), 20_000)
    assert done.all() and (tot >= 90).all() and tot.mean() >= 150, tot
