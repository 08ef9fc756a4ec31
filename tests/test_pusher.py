"""Tests of envs.pusher: geometry, push rule, obstacles, reward, horizon, API."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from envs.core import EnvError, rollout
from envs.pusher import (
    BLOCK_COLS,
    BLOCK_ROWS,
    TARGET_COLS,
    TARGET_ROWS,
    EnvParams,
    EnvState,
    Pusher,
    _U_MASK,
    _uniform_centres,
)

ENV = Pusher(obs_kind="state")
PARAMS = ENV.default_params
NOOP, UP, DOWN, LEFT, RIGHT = range(5)
KEY = jax.random.PRNGKey(0)


def make_state(gripper, block, target, time=0) -> EnvState:
    return EnvState(
        gripper=jnp.array(gripper, jnp.int32),
        block=jnp.array(block, jnp.int32),
        target=jnp.array(target, jnp.int32),
        time=jnp.int32(time),
    )


def overlap(c1, s1, c2, s2) -> bool:
    c1, c2 = np.asarray(c1), np.asarray(c2)
    return bool(np.all(np.abs(c1 - c2) < (s1 + s2) // 2))


def assert_tree_equal(a, b):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


def step(state, action, key=KEY, params=PARAMS):
    return ENV.step(key, state, jnp.int32(action), params)


# ------------------------------------------------------------------- basics
def test_registry_and_spaces():
    env, params = envs.make("Pusher")
    assert env == Pusher("state") and params == EnvParams()
    assert params.max_steps_in_episode == 300 and params.sub_steps == 3
    obs, state = env.reset(KEY, params)
    assert obs.shape == (6,) and obs.dtype == jnp.float32
    assert state.gripper.dtype == jnp.int32 and state.time.dtype == jnp.int32
    assert bool(env.observation_space(params).contains(obs))
    assert env.num_actions == 5 and env.action_space().n == 5
    pix, _ = envs.make("Pusher-pixels")
    frame, _ = pix.reset(KEY)
    assert frame.shape == (84, 84) and frame.dtype == jnp.float32
    assert bool(pix.observation_space().contains(frame))
    np.testing.assert_array_equal(
        np.asarray(obs),
        np.concatenate([np.asarray(v) for v in env.true_positions(state).values()]),
    )


def test_first_frame_pixels_and_shapes():
    env = Pusher("pixels")
    for seed in range(5):
        frame, state = env.reset(jax.random.PRNGKey(seed))
        frame = np.asarray(frame)
        assert set(np.unique(frame)) <= {0.0, np.float32(1 / 3), np.float32(2 / 3), 1.0}
        g, b, t = (np.asarray(x) for x in (state.gripper, state.block, state.target))
        # Gripper: the U in its 8x8 box (top-left = centre - 4), 40 pixels.
        box = frame[g[0] - 4 : g[0] + 4, g[1] - 4 : g[1] + 4]
        np.testing.assert_array_equal(box == np.float32(1 / 3), np.asarray(_U_MASK))
        assert (frame == np.float32(1 / 3)).sum() == 40
        assert (box[0:6, 2:6] == 0).all()  # the slot is open at the top
        # Block: a full 6x6 square.
        assert (frame[b[0] - 3 : b[0] + 3, b[1] - 3 : b[1] + 3] == np.float32(2 / 3)).all()
        assert (frame == np.float32(2 / 3)).sum() == 36
        # Target: its 10x10 box clipped to the screen.
        rows = slice(max(t[0] - 5, 0), t[0] + 5)
        assert (frame[rows, t[1] - 5 : t[1] + 5] == 1.0).all()
        assert (frame == 1.0).sum() == (t[0] + 5 - max(t[0] - 5, 0)) * 10


def test_reset_distribution_and_no_overlap():
    keys = jax.random.split(KEY, 2000)
    _, s = jax.vmap(ENV.reset)(keys)
    g, b, t = (np.asarray(x) for x in (s.gripper, s.block, s.target))
    assert b[:, 0].min() >= BLOCK_ROWS[0] and b[:, 0].max() <= BLOCK_ROWS[1]
    assert b[:, 1].min() >= BLOCK_COLS[0] and b[:, 1].max() <= BLOCK_COLS[1]
    assert t[:, 0].min() == 3 and t[:, 0].max() == 9
    assert t[:, 1].min() >= 5 and t[:, 1].max() <= 78
    assert g.min() >= 6 and g.max() <= 78
    assert (np.abs(g - b) >= 7).any(axis=1).all()  # gripper/block disjoint
    assert (np.abs(g - t) >= 9).any(axis=1).all()  # gripper/target disjoint
    assert (np.abs(b - t) >= 8).any(axis=1).all()  # block/target disjoint
    # The gripper covers its whole range, not just a fallback spot.
    assert np.unique(g[:, 0]).size > 60 and np.unique(g[:, 1]).size > 60


# --------------------------------------------------- jit / vmap / determinism
T = 64  # every scan below has this length, so they share one compilation


@jax.jit
def scan_actions(key, actions, state, params=PARAMS):
    """``T`` steps of ``actions`` from ``state``: per-step outputs, stacked."""

    def body(s, x):
        k, a = x
        obs, s2, r, te, tr, info = ENV.step(k, s, a, params)
        return s2, (s, obs, r, te, tr, info["pushed"], info["final_state"])

    return jax.lax.scan(body, state, (jax.random.split(key, actions.shape[0]), actions))[1]


vstep = jax.jit(jax.vmap(ENV.step, in_axes=(0, None, None, None)))


def random_actions(seed):
    return jax.random.randint(jax.random.PRNGKey(seed), (T,), 0, 5)


def test_jit_equals_nojit():
    # Eager threefry costs ~10 s a step on a loaded 2-core machine; typed
    # "unsafe_rbg" keys are cheap eagerly (and check that typed keys work).
    s = make_state((52, 40), (45, 40), (5, 70))
    keys = [jax.random.key(3, impl="unsafe_rbg"), jax.random.key(4, impl="unsafe_rbg")]
    actions = [UP, LEFT]  # a push, then a plain move
    key_reset = jax.random.key(5, impl="unsafe_rbg")
    pix = Pusher("pixels")
    with jax.disable_jit():
        eager, s_eager = [], s
        for k, a in zip(keys, actions):
            out = ENV.step(k, s_eager, jnp.int32(a), PARAMS)
            s_eager = out[1]
            eager.append(out[:5])
        frame_eager = pix.render(s_eager)
        reset_eager = ENV.reset(key_reset)
    s_jit = s
    for k, a, e in zip(keys, actions, eager):
        out = ENV.step(k, s_jit, jnp.int32(a), PARAMS)
        s_jit = out[1]
        assert_tree_equal(out[:5], e)
    assert_tree_equal(jax.jit(pix.render)(s_jit), frame_eager)
    assert_tree_equal(ENV.reset(key_reset), reset_eager)
    np.testing.assert_array_equal(s_jit.block, (42, 40))


def test_vmap_equals_loop():
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    actions = jax.random.randint(jax.random.PRNGKey(6), (3, T), 0, 5)
    _, s0 = jax.vmap(ENV.reset)(keys)
    batched = jax.vmap(scan_actions)(keys, actions, s0)
    for i in range(3):
        single = scan_actions(keys[i], actions[i], jax.tree.map(lambda x: x[i], s0))
        assert_tree_equal(jax.tree.map(lambda x: x[i], batched), single)


def test_determinism_per_seed():
    def run(seed):
        key = jax.random.PRNGKey(seed)
        return scan_actions(key, random_actions(seed), ENV.reset(key)[1])

    a, b, c = run(7), run(7), run(8)
    assert_tree_equal(a, b)
    assert not np.array_equal(np.asarray(a[1]), np.asarray(c[1]))


def test_one_batched_draw_of_centres_is_the_separate_draws():
    # Reset and step draw all their centres in one batched randint (it
    # compiles to one random-bits computation instead of one per draw): bit for
    # bit what one randint per axis and key draws, and the first of n centres
    # is the draw of one.
    keys = jax.random.split(jax.random.key(3), 64)
    regions = ((BLOCK_ROWS, BLOCK_COLS), (TARGET_ROWS, TARGET_COLS)) * 32
    got = np.asarray(jax.jit(_uniform_centres, static_argnums=(1, 2))(keys, regions, 16))
    assert got.shape == (64, 16, 2) and got.dtype == np.int32

    def separate(key, rows, cols, n):
        kr, kc = jax.random.split(key)
        return jnp.stack([jax.random.randint(kr, (n,), rows[0], rows[1] + 1, dtype=jnp.int32),
                          jax.random.randint(kc, (n,), cols[0], cols[1] + 1, dtype=jnp.int32)], -1)

    for i, (rows, cols) in enumerate(regions[:2]):
        want = jax.vmap(lambda k: separate(k, rows, cols, 16))(keys[i::2])
        np.testing.assert_array_equal(got[i::2], np.asarray(want))
        one = jax.vmap(lambda k: separate(k, rows, cols, 1))(keys[i::2])
        np.testing.assert_array_equal(got[i::2, :1], np.asarray(one))
    assert got[0::2, :, 0].min() >= BLOCK_ROWS[0] and got[0::2, :, 0].max() <= BLOCK_ROWS[1]
    assert len(np.unique(got[0::2].reshape(-1, 2), axis=0)) > 400


# ------------------------------------------------------------------ push rule
DIRS = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}
FAR_TARGET = (3, 75)  # top-right corner, out of the way of a block at (45, 40)


@pytest.mark.parametrize("action", [UP, DOWN, LEFT, RIGHT])
@pytest.mark.parametrize("offset", [0, 3, -6, 6])
def test_push_each_direction(action, offset):
    d = np.array(DIRS[action])
    perp = np.array([abs(d[1]), abs(d[0])])
    block = np.array([45, 40])
    gripper = block - 7 * d + offset * perp  # touching, behind the block
    s = make_state(gripper, block, FAR_TARGET)
    _, s2, r, te, tr, info = step(s, action)
    np.testing.assert_array_equal(s2.gripper, gripper + 3 * d)
    np.testing.assert_array_equal(s2.block, block + 3 * d)
    assert bool(info["pushed"]) and not bool(info["replaced"])
    assert float(r) == 0 and not bool(te) and not bool(tr)
    # With a 1-px gap, the first sub-step closes it and the next two push.
    s = make_state(gripper - d, block, FAR_TARGET)
    _, s2, *_ = step(s, action)
    np.testing.assert_array_equal(s2.block, block + 2 * d)


@pytest.mark.parametrize("action", [UP, DOWN, LEFT, RIGHT])
def test_no_push_without_overlap_on_other_axis(action):
    d = np.array(DIRS[action])
    perp = np.array([abs(d[1]), abs(d[0])])
    block = np.array([45, 40])
    for offset in (7, -7, 9):  # side by side / diagonal: no common row (col)
        gripper = block - 4 * d + offset * perp
        s = make_state(gripper, block, FAR_TARGET)
        _, s2, _, _, _, info = step(s, action)
        np.testing.assert_array_equal(s2.gripper, gripper + 3 * d)
        np.testing.assert_array_equal(s2.block, block)
        assert not bool(info["pushed"])
    # Moving away from a touching block does not drag it.
    s = make_state(block + 7 * d, block, FAR_TARGET)
    _, s2, _, _, _, info = step(s, action)
    np.testing.assert_array_equal(s2.block, block)
    assert not bool(info["pushed"])


def test_target_is_obstacle():
    target = (9, 40)  # box rows 4..13, cols 35..44
    s = make_state((19, 40), (60, 60), target)
    _, s2, *_ = step(s, UP)
    np.testing.assert_array_equal(s2.gripper, (18, 40))  # stops touching it
    _, s3, *_ = step(s2, UP)
    np.testing.assert_array_equal(s3.gripper, (18, 40))
    # From the side, too; and the gripper slides past the target's corner.
    s = make_state((9, 52), (60, 60), target)
    _, s2, *_ = step(s, LEFT)
    np.testing.assert_array_equal(s2.gripper, (9, 49))
    s = make_state((18, 52), (60, 60), target)
    _, s2, *_ = step(s, LEFT)
    np.testing.assert_array_equal(s2.gripper, (18, 49))


@pytest.mark.parametrize("action", [NOOP, UP, DOWN, LEFT, RIGHT, -1, 5, 100, -(2**31)])
def test_gripper_clamped_and_out_of_range_actions(action):
    s = make_state((6, 78), (45, 40), (70, 10))
    _, s2, *_ = step(s, action)
    want = {UP: (6, 78), DOWN: (9, 78), LEFT: (6, 75), RIGHT: (6, 78)}.get(action, (6, 78))
    np.testing.assert_array_equal(s2.gripper, want)
    np.testing.assert_array_equal(s2.block, s.block)
    assert int(s2.time) == 1


# ------------------------------------------------------- reward and horizon
def test_reward_and_termination():
    target = (9, 40)  # contact when |block_row - 9| < 8
    s = make_state((25, 40), (18, 40), target)
    obs, s2, r, te, tr, info = step(s, UP)
    assert float(r) == 1.0 and r.dtype == jnp.float32
    assert bool(te) and not bool(tr)
    final = info["final_state"]
    np.testing.assert_array_equal(final.block, (16, 40))  # 1 px into the target
    np.testing.assert_array_equal(final.gripper, (23, 40))  # last sub-step frozen
    np.testing.assert_array_equal(info["final_observation"], [23, 40, 16, 40, 9, 40])
    assert int(s2.time) == 0  # auto-reset
    # Adjacent (sharing an edge, no common pixel) is not contact.
    s = make_state((40, 60), (17, 40), target)
    _, _, r, te, _, _ = step(s, NOOP)
    assert float(r) == 0 and not bool(te)
    # A horizontal push into the target counts too.
    s = make_state((12, 24), (12, 31), target)
    _, _, r, te, _, info = step(s, RIGHT)
    assert float(r) == 1 and bool(te)
    np.testing.assert_array_equal(info["final_state"].block, (12, 33))


def test_horizon_truncates_not_terminates():
    s = make_state((40, 60), (60, 30), (5, 10), time=298)
    _, s2, _, te, tr, _ = step(s, NOOP)
    assert not bool(tr) and int(s2.time) == 299
    _, s3, _, te, tr, info = step(s2, NOOP)
    assert bool(tr) and not bool(te) and int(s3.time) == 0
    assert int(info["final_state"].time) == 300
    # The horizon is a traced parameter.
    params = PARAMS.replace(max_steps_in_episode=5)
    s = make_state((40, 60), (60, 30), (5, 10))
    _, _, _, te, tr, _, _ = scan_actions(KEY, jnp.zeros(T, jnp.int32), s, params)
    np.testing.assert_array_equal(np.nonzero(np.asarray(tr))[0], np.arange(4, T, 5))
    assert not np.asarray(te).any()
    # Terminating on the last step is termination only.
    s = make_state((25, 40), (18, 40), (9, 40), time=299)
    _, _, _, te, tr, _ = step(s, UP)
    assert bool(te) and not bool(tr)


@pytest.mark.parametrize(
    "action,gripper,block",
    [
        (RIGHT, (40, 73), (40, 80)),
        (LEFT, (40, 11), (40, 4)),
        (DOWN, (73, 40), (80, 40)),
        (UP, (11, 40), (4, 40)),
    ],
)
def test_push_off_screen_replaces_block(action, gripper, block):
    target = (3, 78) if action != UP else (9, 70)  # away from the pushed block
    s = make_state(gripper, block, target)
    _, s2, r, te, _, info = step(s, action)
    assert bool(info["replaced"]) and bool(info["pushed"]) and float(r) == 0
    # Re-placed in the start region, clear of gripper and target; random.
    keys = jax.random.split(KEY, 256)
    _, s2, _, _, _, info = vstep(keys, s, jnp.int32(action), PARAMS)
    assert np.asarray(info["replaced"]).all()
    b, g = np.asarray(s2.block), np.asarray(s2.gripper)
    assert (b[:, 0] >= 16).all() and (b[:, 0] <= 72).all()
    assert (b[:, 1] >= 16).all() and (b[:, 1] <= 64).all()
    assert (np.abs(b - g) >= 7).any(axis=1).all()
    assert (np.abs(b - np.array(target)) >= 8).any(axis=1).all()
    assert np.unique(b, axis=0).shape[0] > 100


# ---------------------------------------------------------------- bad input
@struct.dataclass
class OtherParams:
    max_steps_in_episode: int = 300
    paddle_speed: int = 2


def test_bad_input_raises_env_error():
    _, s = ENV.reset(KEY)
    with pytest.raises(EnvError, match="integer action"):
        ENV.step(KEY, s, jnp.float32(1.0))
    with pytest.raises(EnvError, match="scalar"):
        ENV.step(KEY, s, jnp.array([1, 2], jnp.int32))
    with pytest.raises(EnvError, match="OtherParams"):
        ENV.step(KEY, s, jnp.int32(1), OtherParams())
    with pytest.raises(EnvError, match="OtherParams"):
        ENV.reset(KEY, OtherParams())
    with pytest.raises(EnvError, match="state"):
        ENV.step(KEY, OtherParams(), jnp.int32(1))
    with pytest.raises(ValueError, match="obs_kind"):
        Pusher(obs_kind="rgb")


# ------------------------------------------------------ property tests
def check_invariants(prev, te, r, tr, final):
    """Invariants of every step, on the pre-reset (final) states; numpy bools [T]."""
    g, b, t = (np.asarray(x) for x in (final.gripper, final.block, final.target))
    te, r, tr = np.asarray(te), np.asarray(r), np.asarray(tr)
    checks = {
        "gripper in range": ((g >= 6) & (g <= 78)).all(-1),
        "gripper outside target": (np.abs(g - t) >= 9).any(-1),
        "gripper outside block": (np.abs(g - b) >= 7).any(-1),
        "block on screen": ((b - 3 >= 0) & (b + 3 <= 84)).all(-1),
        "block in target only at the end": (np.abs(b - t) >= 8).any(-1) | te,
        "reward iff terminated": (r == 1.0) == te,
        "not both flags": ~(te & tr),
        "target fixed": (t == np.asarray(prev.target)).all(-1),
        "<= 3 px a step": (np.abs(g - np.asarray(prev.gripper)) <= 3).all(-1),
        "time": np.asarray(final.time) == np.asarray(prev.time) + 1,
    }
    bad = {k: np.nonzero(~v)[0] for k, v in checks.items() if not v.all()}
    assert not bad, bad


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    actions=st.lists(st.integers(-2, 6), min_size=T, max_size=T),
)
def test_property_random_actions_keep_invariants(seed, actions):
    key = jax.random.PRNGKey(seed)
    _, s = ENV.reset(key)
    prev, _, r, te, tr, _, final = scan_actions(key, jnp.array(actions, jnp.int32), s)
    check_invariants(prev, te, r, tr, final)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    target=st.tuples(st.integers(3, 9), st.integers(5, 78)),
    offset=st.tuples(st.integers(-20, 20), st.integers(-20, 20)),
    grip=st.tuples(st.integers(-12, 12), st.integers(-12, 12)),
    actions=st.lists(st.sampled_from([UP, UP, LEFT, RIGHT, DOWN]), min_size=T, max_size=T),
)
def test_property_near_target_states(seed, target, offset, grip, actions):
    # Blocks near the target, so that contacts and pushes along it happen.
    block = (min(max(target[0] + 12 + abs(offset[0]), 3), 81), min(max(target[1] + offset[1], 3), 81))
    gripper = (min(max(block[0] + grip[0], 6), 78), min(max(block[1] + grip[1], 6), 78))
    if overlap(gripper, 8, block, 6) or overlap(gripper, 8, target, 10) or overlap(block, 6, target, 10):
        return
    s = make_state(gripper, block, target)
    prev, _, r, te, tr, _, final = scan_actions(
        jax.random.PRNGKey(seed), jnp.array(actions, jnp.int32), s
    )
    check_invariants(prev, te, r, tr, final)


# --------------------------------------------------------------- policies
def scripted_action(g: jax.Array, b: jax.Array, t: jax.Array) -> jax.Array:
    """Go behind the block, then push it: first along cols until it is within
    3 px of the target's column, then along rows into the target."""
    dc, dr = t[1] - b[1], t[0] - b[0]
    axis = jnp.where(jnp.abs(dc) > 3, 1, 0)  # the axis to push along
    sign = jnp.where(axis == 1, jnp.sign(dc), jnp.where(dr > 0, 1, -1))
    other = 1 - axis
    rel = g - b
    along = rel[axis] * sign
    perp = g[other] - jnp.clip(b[other], 6, 78)
    away = jnp.where(
        jnp.abs(along) < 7, jnp.where(perp >= 0, 1, -1), jnp.where(b[other] <= 42, 1, -1)
    )
    behind = along <= -7
    move_axis = jnp.where(
        behind, jnp.where(jnp.abs(perp) > 1, other, axis), jnp.where(jnp.abs(perp) < 8, other, axis)
    )
    move_sign = jnp.where(
        behind,
        jnp.where(jnp.abs(perp) > 1, -jnp.sign(perp), sign),
        jnp.where(jnp.abs(perp) < 8, away, -sign),
    )
    # up 1, down 2, left 3, right 4
    return (1 + 2 * move_axis + (move_sign > 0)).astype(jnp.int32)


@jax.jit
@jax.vmap
def episode_success(key, scripted):
    """Whether the first episode of ``key`` succeeds; ``scripted`` (bool)
    picks the scripted policy, else uniformly random actions."""
    k0, key = jax.random.split(key)
    _, s = ENV.reset(k0)

    def body(s, k):
        ka, ks = jax.random.split(k)
        p = {n: v.astype(jnp.int32) for n, v in ENV.true_positions(s).items()}
        a = jnp.where(
            scripted,
            scripted_action(p["gripper"], p["block"], p["target"]),
            jax.random.randint(ka, (), 0, 5),
        )
        _, s2, _, te, _, _ = ENV.step(ks, s, a, PARAMS)
        return s2, te

    # The first episode ends by termination (success) or at step 300.
    return jax.lax.scan(body, s, jax.random.split(key, 300))[1].any()


def test_scripted_policy_succeeds_random_does_not():
    keys = jax.random.split(jax.random.PRNGKey(11), 128)
    flags = jnp.repeat(jnp.array([True, False]), 64)
    ok = np.asarray(episode_success(keys, flags))
    scripted, random = ok[:64], ok[64:]
    assert scripted.mean() >= 0.7, scripted.mean()
    assert random.mean() <= 0.1, random.mean()
    assert scripted.mean() >= random.mean() + 0.5


@pytest.mark.slow
def test_random_policy_reward_rate():
    """Measured: ~70k agent steps per reward (the paper says ~10k); see docstring."""
    run = jax.jit(jax.vmap(lambda k: rollout(ENV, k, None, 900, PARAMS)))
    r = np.asarray(run(jax.random.split(jax.random.PRNGKey(1), 2048))["reward"])
    steps_per_reward = r.size / max(r.sum(), 1)
    assert 20_000 < steps_per_reward < 300_000, steps_per_reward
