"""CMA-ES policy search: learning, determinism, vmap == loop, bad input."""

from __future__ import annotations

import flax.linen as nn
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hypejax.es_policy import ESConfig, PolicyMLP, make_es_train, make_evaluate
from hypejax.ppo import check_finite

CFG = ESConfig(population_size=10, num_generations=15, episodes_per_candidate=2,
               episode_length=200, sigma0=0.5, hidden=16)
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def cartpole():
    return gymnax.make("CartPole-v1")


@pytest.fixture(scope="module")
def runs(cartpole):
    """One compiled vmapped run over SEEDS and the compiled single-seed train."""
    env, params = cartpole
    train = make_es_train(CFG, env, params)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in SEEDS])
    single = jax.jit(train)
    return jax.jit(jax.vmap(train))(keys), single, keys


def test_es_solves_cartpole(cartpole, runs):
    env, params = cartpole
    batched, _, _ = runs
    check_finite(batched, "ball_option")
    m = jax.tree.map(np.asarray, batched.metrics)
    assert m["best_fitness"].shape == (len(SEEDS), CFG.num_generations)
    # Random-ish start: the initial population balances the pole briefly.
    assert (m["mean_fitness"][:, 0] < 100).all()
    # Re-evaluate the returned best params on fresh episodes: no selection bias.
    evaluate = jax.jit(make_evaluate(
        ESConfig(episodes_per_candidate=8, episode_length=200), env, params,
        PolicyMLP(num_actions=2, hidden=CFG.hidden)))
    for i in range(len(SEEDS)):
        best = jax.tree.map(lambda x: x[i], batched.best_params)
        score = float(evaluate(jax.random.PRNGKey(100 + i), best))
        assert score >= 150, f"seed {SEEDS[i]}: best params score {score:.1f}"
    # The best-so-far curve is monotone and ends at best_fitness.
    assert (np.diff(m["max_fitness_so_far"], axis=1) >= 0).all()
    np.testing.assert_allclose(m["max_fitness_so_far"][:, -1], batched.best_fitness)
    expected_steps = CFG.num_generations * (CFG.population_size + 1) * 2 * 200
    np.testing.assert_array_equal(batched.total_env_steps, expected_steps)


def test_vmap_over_seeds_equals_loop(runs):
    """vmap == loop, exactly while CMA-ES's covariance is still the identity.

    From the third generation on, CMA-ES samples through the eigenvectors of a
    nearly isotropic covariance; they rotate wildly under the ~1e-10
    reassociation differences of batched arithmetic, so later generations are
    equal in distribution, not bitwise. Both must then still solve the task.
    """
    batched, single, keys = runs
    exact = 2
    for i in range(len(SEEDS)):
        one = single(keys[i])
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(np.asarray(a)[i, :exact], np.asarray(b)[:exact],
                                                    rtol=1e-5, atol=1e-6),
            batched.metrics, one.metrics,
        )
        assert float(one.best_fitness) >= 150 and float(batched.best_fitness[i]) >= 150


def test_deterministic_per_seed(runs):
    _, single, keys = runs
    a, b = single(keys[0]), single(keys[0])
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)
    c = single(keys[1])
    assert not np.array_equal(np.asarray(a.metrics["mean_fitness"]),
                              np.asarray(c.metrics["mean_fitness"]))


def test_evaluate_matches_python_loop(cartpole):
    """Fitness = return until the first done, checked against a Python rollout."""
    env, params = cartpole
    cfg = ESConfig(episodes_per_candidate=1, episode_length=60, hidden=8)
    net = PolicyMLP(num_actions=2, hidden=8)
    p = net.init(jax.random.PRNGKey(0), jnp.zeros(4))
    key = jax.random.PRNGKey(5)
    got = float(jax.jit(make_evaluate(cfg, env, params, net))(key, p))
    # Same key plumbing as make_evaluate: split for episodes, then reset/run.
    k_ep = jax.random.split(key, 1)[0]
    k_reset, k_run = jax.random.split(k_ep)
    obs, state = env.reset(k_reset, params)
    ret, steps = 0.0, 0
    apply = jax.jit(net.apply)
    for k in jax.random.split(k_run, cfg.episode_length):
        _, k_env = jax.random.split(k)
        a = int(jnp.argmax(apply(p, obs)))
        obs, state, r, term, trunc, _ = env.step(k_env, state, a, params)
        ret += float(r)
        steps += 1
        if bool(term) or bool(trunc):
            break
    assert got == pytest.approx(ret)
    assert steps < cfg.episode_length  # the episode did end inside the window


def test_config_validation():
    with pytest.raises(ValueError, match="population_size"):
        ESConfig(population_size=1)
    with pytest.raises(ValueError, match="sigma0"):
        ESConfig(sigma0=0.0)
    with pytest.raises(ValueError, match="num_generations"):
        ESConfig(num_generations=0)


def test_bad_inputs_rejected(cartpole):
    env, params = cartpole
    with pytest.raises(TypeError, match="ESConfig"):
        make_es_train({"population_size": 10}, env, params)
    with pytest.raises(TypeError, match="flax module"):
        make_es_train(CFG, env, params, network=lambda p, x: x)
    with pytest.raises(TypeError, match="reset"):
        make_es_train(CFG, object(), params)

    class PixelEnv:
        def reset(self, key, params):
            return jnp.zeros((4, 4)), jnp.zeros(())

        def step(self, key, state, action, params):
            raise AssertionError("not reached")

        def action_space(self, params):
            return gymnax.environments.spaces.Discrete(2)

    with pytest.raises(ValueError, match="flat vector"):
        make_es_train(CFG, PixelEnv(), None)

    class TupleNet(nn.Module):  # (logits, value) networks are accepted
        @nn.compact
        def __call__(self, x):
            return nn.Dense(2)(x), nn.Dense(1)(x)[0]

    cfg = ESConfig(episodes_per_candidate=1, episode_length=5, hidden=4)
    ev = make_evaluate(cfg, env, params, TupleNet())
    p = TupleNet().init(jax.random.PRNGKey(0), jnp.zeros(4))
    assert float(ev(jax.random.PRNGKey(0), p)) > 0


# ------------------------------------------------------------ frame accounting and budget
def _short_breakout(cap):
    import envs

    env, params = envs.make("Breakout-state")
    return env, params.replace(max_steps_in_episode=cap)


def test_experienced_steps_stop_at_episode_end():
    # Games truncated at 30 steps, rollouts 50 long: experience is 30 a game.
    env, params = _short_breakout(30)
    cfg = ESConfig(population_size=4, num_generations=2, episodes_per_candidate=3,
                   episode_length=50, hidden=4)
    out = jax.jit(make_es_train(cfg, env, params))(jax.random.PRNGKey(0))
    per_gen = (4 + 1) * 3
    np.testing.assert_array_equal(out.metrics["episode_steps"], [per_gen * 50] * 2)
    np.testing.assert_array_equal(out.metrics["experienced_steps"], [per_gen * 30] * 2)
    assert int(out.experienced_steps) == 2 * per_gen * 30 < int(out.total_env_steps)


def test_max_frames_stops_the_search():
    env, params = _short_breakout(30)
    per_gen = (4 + 1) * 2 * 30
    cfg = ESConfig(population_size=4, num_generations=6, episodes_per_candidate=2,
                   episode_length=40, hidden=4, max_frames=2 * per_gen + 1)
    out = jax.jit(make_es_train(cfg, env, params))(jax.random.PRNGKey(1))
    m = jax.tree.map(np.asarray, out.metrics)
    # Generations 0-2 run (the third starts below the budget), 3-5 do nothing.
    np.testing.assert_array_equal(m["active"], [True, True, True, False, False, False])
    np.testing.assert_array_equal(m["experienced_steps"], [per_gen] * 3 + [0] * 3)
    assert int(out.experienced_steps) == 3 * per_gen
    assert np.isnan(m["best_fitness"][3:]).all() and np.isfinite(m["best_fitness"][:3]).all()
    assert (m["std"][3:] == m["std"][2]).all() and bool(out.finite)
    # An unlimited run with the same key agrees on the generations both ran.
    free = jax.jit(make_es_train(cfg.__class__(**{**cfg.__dict__, "max_frames": 0}), env, params))(
        jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(free.metrics["best_fitness"])[:3], m["best_fitness"][:3])
    with pytest.raises(ValueError, match="max_frames"):
        ESConfig(max_frames=-1)
