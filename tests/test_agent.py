"""hypejax.load_policy / agent.Policy: a learned hierarchy as a batched, jittable policy."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import hypejax
from hypejax import agent, hierarchy as hi, rollouts
from hypejax.networks import NUM_FEATURES, MLPPolicy, OptionSetPolicy
from hypejax.perception import primitive_actions, state_slice
from hypejax.proposal import make_hypotheses


def drive(policy, env, params, key, games, steps):
    """Mean return of ``games`` episodes of the policy, keyed exactly as
    :func:`hypejax.rollouts.score_options` keys its episodes: only the
    policy's ``init`` / ``step`` choose actions."""
    h = policy.hierarchy
    n = h.num_top if h.depth else 1
    keys = jax.random.split(key, n * games).reshape((n, games, -1))[policy.option if h.depth else 0]
    split = jax.vmap(jax.random.split)
    ks = split(keys)
    keys, k0 = ks[:, 0], ks[:, 1]
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(k0, params)
    carry = policy.init(obs)
    step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, steps))(keys), 0, 1)

    def body(c, ks):
        obs, state, carry, ret, done = c
        kk = split(ks)
        a, carry = policy.step(kk[:, 0], obs, carry)
        obs, state, r, term, trunc, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(kk[:, 1], state, a, params)
        return (obs, state, carry, ret + jnp.where(done, 0.0, r), done | term | trunc), None

    c0 = (obs, state, carry, jnp.zeros(games), jnp.zeros(games, bool))
    (_, _, _, ret, _), _ = jax.lax.scan(body, c0, step_keys)
    return float(ret.mean())


def _pusher_hierarchy():
    pol = OptionSetPolicy(5, MLPPolicy(5, (8,)))
    params = pol.init(jax.random.key(0), jnp.zeros(5 + 2 * NUM_FEATURES))
    hyps = make_hypotheses([[0, 0], [-3, 0], [3, 0], [0, -3], [0, 3]], 0.9)
    return hi.hierarchy(5, (hi.option_set(primitive_actions(), state_slice(0), hyps, pol, params, 5),))


@pytest.mark.parametrize("option", [1, 3])
def test_policy_takes_the_recorders_actions_on_the_same_keys(option):
    env, params = envs.make("Pusher")
    h = _pusher_hierarchy()
    key = jax.random.PRNGKey(7)
    ref = rollouts.scan(env, params, key, 40, rollouts.HoldOption(option), h)
    policy = agent.Policy(h, option)
    k, k_reset = jax.random.split(key)
    obs, state = env.reset(k_reset, params)
    obs = obs[None]
    carry, acts = policy.init(obs), []
    for kt in jax.random.split(k, 40):
        ks = jax.random.split(kt, 5)
        a, carry = policy.step(ks[0][None], obs, carry)
        o, state, r, term, trunc, _ = env.step(ks[4], state, a[0], params)
        carry = policy.reset(jnp.asarray([term | trunc]), o[None], carry)
        obs = o[None]
        acts.append(int(a[0]))
    np.testing.assert_array_equal(acts, ref.actions)
    assert len(set(acts)) > 1  # the near-uniform level-1 policy: the keys matter


def test_policy_step_is_jittable_and_batched():
    env, params = envs.make("Pusher")
    policy = agent.Policy(_pusher_hierarchy(), 2)
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    obs, _ = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    carry = policy.init(obs)
    a1, c1 = policy.step(jax.random.PRNGKey(2), obs, carry)
    a2, c2 = jax.jit(lambda p, k, o, c: p.step(k, o, c))(policy, jax.random.PRNGKey(2), obs, carry)
    assert a1.shape == (6,) and a1.dtype == jnp.int32
    np.testing.assert_array_equal(a1, a2)
    for x, y in zip(jax.tree.leaves(c1), jax.tree.leaves(c2)):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="3 keys for 6"):
        policy.step(jax.random.split(jax.random.PRNGKey(2), 3), obs, carry)


def test_reset_starts_only_the_finished_envs_afresh():
    env, params = envs.make("Pusher")
    policy = agent.Policy(_pusher_hierarchy(), 1)
    obs, _ = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(1), 3), params)
    carry = policy.init(obs)
    _, stepped = policy.step(jax.random.PRNGKey(0), obs, carry)
    out = policy.reset(jnp.asarray([True, False, True]), obs, stepped)
    fresh = policy.init(obs)
    for f, s, o in zip(jax.tree.leaves(fresh), jax.tree.leaves(stepped), jax.tree.leaves(out)):
        np.testing.assert_array_equal(o[0], f[0])
        np.testing.assert_array_equal(o[1], s[1])
        np.testing.assert_array_equal(o[2], f[2])


def test_policy_reproduces_the_score_options_score():
    env, params = envs.make("Pusher")
    h = _pusher_hierarchy()
    key = jax.random.PRNGKey(3)
    ref = rollouts.score_options(env, params, key, h, 4, 60)
    for option in range(h.num_top):
        assert drive(agent.Policy(h, option), env, params, key, 4, 60) == pytest.approx(float(ref[option]), abs=1e-6)


def test_load_policy_of_a_directory_without_a_run(tmp_path):
    with pytest.raises(Exception, match="no hierarchy"):
        hypejax.load_policy(tmp_path)


def check_test_score_reproduced(out):
    """The experiment's test score from its run directory alone, through
    ``hypejax.load_policy`` (the keys and settings ``results.json`` records)."""
    res = json.loads((out / "results.json").read_text())
    policy = hypejax.load_policy(out)
    assert policy.option == res["test"]["option"] and policy.greedy == res["test"]["greedy"]
    env, params = policy.make_env()
    key = jnp.asarray(res["test"]["key"], jnp.uint32)
    got = drive(policy, env, params, key, res["test"]["games"], res["test"]["steps"])
    assert got == pytest.approx(res["score"], abs=1e-5)
    return res


def test_play_records_the_choice_each_level_holds():
    env, params = envs.make("Pusher")
    h = _pusher_hierarchy()
    roll = rollouts.play(env, params, jax.random.PRNGKey(4), h, 2, 30)
    assert roll.choices.shape == (30, 1)
    # Level 1's choice is the primitive action taken.
    np.testing.assert_array_equal(roll.choices[:, 0], roll.actions)
    assert rollouts.record(env, params, jax.random.PRNGKey(4), 30, h, 3.0).choices is None
