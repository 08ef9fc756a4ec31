"""Random-play and policy data collection through the env API."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hypejax import data, rollouts


@pytest.fixture(scope="module")
def breakout():
    return envs.make("Breakout")


@pytest.fixture(scope="module")
def random_data(breakout):
    env, params = breakout
    return data.collect_random(env, params, jax.random.PRNGKey(0), 1500)


def _runs(actions):
    a = np.asarray(actions)
    change = np.flatnonzero(a[1:] != a[:-1]) + 1
    return np.diff(np.concatenate([[0], change, [len(a)]]))[1:-1]  # complete runs only


def test_shapes_and_dtypes(random_data):
    d = random_data
    assert len(d) == 1500
    assert d.frames.shape == (1500, 84, 84) and d.frames.dtype == jnp.uint8
    assert d.actions.shape == (1500,) and d.actions.dtype == jnp.int32
    assert d.done.dtype == jnp.bool_ and d.life_lost.dtype == jnp.bool_
    assert d.reward.dtype == jnp.float32
    assert set(d.true_pos) == {"paddle", "ball"}
    assert all(v.shape == (1500, 2) for v in d.true_pos.values())
    assert np.all((np.asarray(d.actions) >= 0) & (np.asarray(d.actions) < 4))
    assert np.asarray(d.life_lost).sum() > 0  # 1500 random frames lose balls


def test_deterministic_per_key(breakout, random_data):
    env, params = breakout
    again = data.collect_random(env, params, jax.random.PRNGKey(0), 1500)
    jax.tree.map(np.testing.assert_array_equal, random_data, again)
    other = data.collect_random(env, params, jax.random.PRNGKey(1), 1500)
    assert not np.array_equal(np.asarray(other.actions), np.asarray(random_data.actions))


def test_frame_is_observation_before_action(random_data):
    # Breakout: 2 = left, 3 = right, 2 px a step, clamped to left col in [12, 64]
    # (centre 15 .. 67); frame t+1 shows the effect of action t.
    d = random_data
    col = np.asarray(d.true_pos["paddle"][:, 1])
    a = np.asarray(d.actions)
    done = np.asarray(d.done)
    t = np.flatnonzero(~done[:-1])
    expect = col[t] + np.select([a[t] == 2, a[t] == 3], [-2.0, 2.0], 0.0)
    np.testing.assert_array_equal(col[t + 1], np.clip(expect, 15, 67))
    # The frame shows the paddle where true_pos says (rows 71-72, value 191).
    f = np.asarray(d.frames[10])
    c = int(col[10] - 3)
    assert np.all(f[71:73, c : c + 7] == 191)


def test_hold_lengths_geometric(random_data):
    runs = _runs(random_data.actions)
    # Every hold boundary changes the action: runs are holds, mean 9.
    assert abs(runs.mean() - 9.0) < 1.5
    assert runs.min() >= 1
    # Geometric: about 1/9 of holds last exactly one step.
    assert 0.04 < np.mean(runs == 1) < 0.2


def test_hold_lengths_uniform(breakout):
    env, params = breakout
    d = data.collect_random(env, params, jax.random.PRNGKey(2), 1500, hold_mean=4, hold_dist="uniform")
    runs = _runs(d.actions)
    assert runs.max() <= 7 and runs.min() >= 1
    assert abs(runs.mean() - 4.0) < 0.5


def test_pusher_defaults():
    env, params = envs.make("Pusher-pixels")
    d = data.collect_random(env, params, jax.random.PRNGKey(0), 600)
    assert d.frames.dtype == jnp.float32 and d.frames.shape == (600, 84, 84)
    assert set(d.true_pos) == {"gripper", "block", "target"}
    assert data.default_hold_mean(env) == 3.0
    assert abs(_runs(d.actions).mean() - 3.0) < 0.6
    assert not np.any(np.asarray(d.life_lost))


def test_collect_with_sweep_policy(breakout):
    env, params = breakout
    policy, carry = data.sweep_policy(5, left=2, right=3)
    d = data.collect_with_policy(env, params, jax.random.PRNGKey(3), 40, policy, carry)
    np.testing.assert_array_equal(np.asarray(d.actions[:20]), [2] * 5 + [3] * 5 + [2] * 5 + [3] * 5)
    col = np.asarray(d.true_pos["paddle"][:, 1])
    assert col[5] == max(col[0] - 10, 15)


def test_concatenate_marks_seam(random_data):
    a = jax.tree.map(lambda x: x[:100], random_data)
    b = jax.tree.map(lambda x: x[100:150], random_data)
    c = rollouts.concatenate([a, b])
    assert len(c) == 150 and bool(c.done[99])
    np.testing.assert_array_equal(c.frames[100:], b.frames)


def test_bad_input(breakout):
    env, params = breakout
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="num_frames"):
        data.collect_random(env, params, key, 0)
    with pytest.raises(ValueError, match="hold_mean"):
        data.collect_random(env, params, key, 10, hold_mean=0.5)
    with pytest.raises(ValueError, match="hold_dist"):
        data.collect_random(env, params, key, 10, hold_dist="poisson")
    with pytest.raises(TypeError, match="envs.core API"):
        data.collect_random(object(), params, key, 10)
    with pytest.raises(TypeError, match="callable"):
        data.collect_with_policy(env, params, key, 10, policy=3)
    with pytest.raises(ValueError, match="at least one"):
        rollouts.concatenate([])
