"""Tests of envs.adapters: gymnax and gymnasium views of our envs."""

from __future__ import annotations

import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnax.environments import spaces as gx_spaces
from gymnax.wrappers.purerl import FlattenObservationWrapper, LogWrapper

import envs
from envs.adapters import GymnasiumEnv, GymnaxEnv, GymnaxState, register_gymnasium
from envs.core import EnvError

PUSHER, PARAMS = envs.make("Pusher")
T = 40


def env_names() -> list[str]:
    """Registered envs whose module exists (Breakout is written in parallel)."""
    names = []
    for name in envs.registered():
        try:
            envs.make(name)
        except ModuleNotFoundError:
            continue
        names.append(name)
    return names


def assert_tree_equal(a, b):
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)


# ------------------------------------------------------------------- gymnax
def _ours(env, key, actions, params):
    k0, key = jax.random.split(key)
    obs, s = env.reset(k0, params)

    def body(carry, x):
        obs, s = carry
        k, a = x
        obs2, s2, r, te, tr, info = env.step(k, s, a, params)
        return (obs2, s2), (obs, s, r, te, tr, info["final_observation"])

    return jax.lax.scan(body, (obs, s), (jax.random.split(key, actions.shape[0]), actions))[1]


def _theirs(genv, key, actions, params):
    k0, key = jax.random.split(key)
    obs, s = genv.reset(k0, params)

    def body(carry, x):
        obs, s = carry
        k, a = x
        obs2, s2, r, te, tr, info = genv.step(k, s, a, params)
        return (obs2, s2), (obs, s.env_state, r, te, tr, info["final_observation"])

    return jax.lax.scan(body, (obs, s), (jax.random.split(key, actions.shape[0]), actions))[1]


def test_gymnax_trajectory_equals_ours():
    # A short horizon so that truncation and auto-reset happen within T steps.
    params = PARAMS.replace(max_steps_in_episode=15)
    genv = GymnaxEnv(PUSHER)
    key = jax.random.PRNGKey(0)
    actions = jax.random.randint(jax.random.PRNGKey(1), (T,), 0, 5)
    ours = jax.jit(lambda k, a: _ours(PUSHER, k, a, params))(key, actions)
    theirs = jax.jit(lambda k, a: _theirs(genv, k, a, params))(key, actions)
    assert_tree_equal(ours, theirs)
    assert np.asarray(ours[4]).sum() == 2  # two truncations were compared


@pytest.mark.parametrize("name", [n for n in env_names() if n in ("Breakout", "Breakout-state")][:1])
def test_gymnax_trajectory_equals_ours_other_envs(name):
    env, params = envs.make(name)
    genv = GymnaxEnv(env)
    key = jax.random.PRNGKey(4)
    actions = jax.random.randint(jax.random.PRNGKey(5), (T,), 0, env.num_actions)
    ours = jax.jit(lambda k, a: _ours(env, k, a, params))(key, actions)
    theirs = jax.jit(lambda k, a: _theirs(genv, k, a, params))(key, actions)
    assert_tree_equal(ours, theirs)


def test_gymnax_terminal_step_equals_ours():
    # A state one push from the target: reward, termination and reset agree.
    from envs.pusher import EnvState

    s = EnvState(
        gripper=jnp.array([25, 40], jnp.int32),
        block=jnp.array([18, 40], jnp.int32),
        target=jnp.array([9, 40], jnp.int32),
        time=jnp.int32(3),
    )
    genv = GymnaxEnv(PUSHER)
    key = jax.random.PRNGKey(2)
    o1, s1, r1, te1, tr1, i1 = PUSHER.step(key, s, jnp.int32(1), PARAMS)
    gs = GymnaxState(s, jnp.bool_(False), jnp.bool_(False))
    o2, s2, r2, te2, tr2, i2 = genv.step(key, gs, jnp.int32(1), PARAMS)
    assert float(r2) == 1.0 and bool(te2) and not bool(tr2) and bool(i2["terminated"])
    assert_tree_equal((o1, s1, r1, te1, tr1, i1["final_observation"], i1["pushed"]),
                      (o2, s2.env_state, r2, te2, tr2, i2["final_observation"], i2["pushed"]))
    assert float(genv.discount(s2, PARAMS)) == 1.0  # the reset state is not terminal


def test_gymnax_spaces_and_api():
    genv = GymnaxEnv(PUSHER)
    assert isinstance(genv.action_space(PARAMS), gx_spaces.Discrete)
    assert genv.action_space(PARAMS).n == 5 and genv.num_actions == 5
    space = genv.observation_space(PARAMS)
    assert isinstance(space, gx_spaces.Box) and space.shape == (6,)
    obs, s = genv.reset(jax.random.PRNGKey(0), PARAMS)
    assert bool(space.contains(obs)) and genv.name == "Pusher"
    assert genv == GymnaxEnv(envs.make("Pusher")[0]) and hash(genv) == hash(GymnaxEnv(PUSHER))
    assert genv.render(s).shape == (84, 84)
    with pytest.raises(TypeError, match="envs.core.Environment"):
        GymnaxEnv("Pusher")
    with pytest.raises(EnvError, match="integer action"):
        genv.step(jax.random.PRNGKey(0), s, 1.5, PARAMS)
    with pytest.raises(EnvError, match="GymnaxState"):
        genv.step(jax.random.PRNGKey(0), s.env_state, 1, PARAMS)
    # gymnax's own space conversion accepts ours.
    g = gx_spaces.gymnax_space_to_gym_space(space)
    assert g.shape == (6,) and g.dtype == np.float32


def test_gymnax_log_and_flatten_wrappers_under_jit_vmap():
    genv = LogWrapper(FlattenObservationWrapper(GymnaxEnv(envs.make("Pusher-pixels")[0])))
    params = PARAMS.replace(max_steps_in_episode=10)
    n = 3

    @jax.jit
    def run(keys):
        obs, state = jax.vmap(genv.reset, in_axes=(0, None))(keys, params)

        def body(carry, k):
            obs, state = carry
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (n,), 0, 5)
            obs, state, r, te, tr, info = jax.vmap(genv.step, in_axes=(0, 0, 0, None))(
                jax.random.split(ks, n), state, a, params
            )
            out = (obs, tr, info["returned_episode"], info["returned_episode_lengths"])
            return (obs, state), out

        return jax.lax.scan(body, (obs, state), jax.random.split(keys[0], 25))[1]

    obs, trunc, done, lengths = (np.asarray(x) for x in run(jax.random.split(jax.random.PRNGKey(3), n)))
    assert obs.shape == (25, n, 84 * 84) and obs.dtype == np.float32
    assert done.sum(0).min() >= 2  # every env finished at least two episodes
    assert (lengths[trunc] == 10).all()  # logged lengths of truncated episodes
    assert (lengths[done] <= 10).all() and (lengths[done] >= 1).all()


# ---------------------------------------------------------------- gymnasium
@pytest.mark.parametrize("name", env_names())
def test_gymnasium_check_env(name):
    env = GymnasiumEnv(name, seed=0, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=False)
    # What the checker flags is listed here; nothing it flags is an error.
    messages = sorted({str(w.message)[:120] for w in caught})
    for m in messages:
        print("check_env:", m)
    env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (84, 84, 3) and frame.dtype == np.uint8


def test_gymnasium_seeding_reproducible():
    def play(env, seed):
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for i in range(30):
            obs, r, te, tr, info = env.step(i % 5)
            out.append(obs)
            if te or tr:
                out.append(env.reset()[0])
        return np.stack(out)

    a = play(GymnasiumEnv("Pusher"), 5)
    b = play(GymnasiumEnv("Pusher"), 5)
    c = play(GymnasiumEnv("Pusher"), 6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # The constructor's seed fixes the first unseeded reset.
    e1, e2 = GymnasiumEnv("Pusher", seed=3), GymnasiumEnv("Pusher", seed=3)
    np.testing.assert_array_equal(e1.reset()[0], e2.reset()[0])
    np.testing.assert_array_equal(e1.reset()[0], e2.reset()[0])


def test_gymnasium_matches_jax_dynamics_and_no_auto_reset():
    env = GymnasiumEnv("Pusher", params=PARAMS.replace(max_steps_in_episode=4))
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (6,) and info == {}
    s = env.state
    for t in range(4):
        obs, r, te, tr, info = env.step(0)
        assert isinstance(r, float) and isinstance(te, bool) and isinstance(tr, bool)
        assert set(info) >= {"pushed"}
    assert tr and not te
    # No auto-reset: the last observation is the truncated episode's.
    np.testing.assert_array_equal(obs, np.asarray(PUSHER.state_obs(s, PARAMS)))
    assert int(env.state.time) == 4


def test_gymnasium_bad_input():
    with pytest.raises(KeyError, match="unknown environment"):
        GymnasiumEnv("Pong")
    with pytest.raises(TypeError, match="registered env name"):
        GymnasiumEnv(3)
    with pytest.raises(ValueError, match="render_mode"):
        GymnasiumEnv("Pusher", render_mode="human")
    env = GymnasiumEnv("Pusher")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        env.step(7)
    assert GymnasiumEnv("Pusher").render() is None


def test_register_gymnasium():
    ids = register_gymnasium()
    assert "hypejax/Pusher-v0" in ids and ids == register_gymnasium()
    env = gymnasium.make("hypejax/Pusher-pixels-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (84, 84) and obs.dtype == np.float32
    obs, r, te, tr, _ = env.step(1)
    assert env.render().shape == (84, 84, 3)
    env.close()


def test_gymnasium_ids_exist_after_import_envs():
    """No call to register_gymnasium: ``import envs`` registers every env,
    and an env registered later is registered with gymnasium too."""
    import subprocess
    import sys

    code = ("import gymnasium, envs\n"
            "env = gymnasium.make('hypejax/Breakout-v0')\n"
            "obs, _ = env.reset(seed=0)\n"
            "envs.register('Mine', lambda: envs.make('Pusher')[0])\n"
            "print(obs.shape, 'hypejax/Mine-v0' in gymnasium.registry)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(84,", "84)", "True"]
