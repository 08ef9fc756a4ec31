"""The option hierarchy (Sec. II.B) and the option-learning MDP (Sec. III.C)."""
import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hypejax.hierarchy import act, hierarchy, init_hstate, option_set
from hypejax.option_env import OptionEnv, OptionEnvConfig, OptionEnvParams
from hypejax.perception import from_extractor, learned, locate, primitive_actions, state_slice
from hypejax.networks import NUM_FEATURES, MLPPolicy, OptionSetPolicy
from hypejax.proposal import make_hypotheses

try:
    import envs
    from envs.pusher import Pusher  # noqa: F401

    HAVE_PUSHER = True
except ImportError:  # pragma: no cover - depends on a parallel task
    HAVE_PUSHER = False

needs_pusher = pytest.mark.skipif(not HAVE_PUSHER, reason="envs/pusher.py is not available yet")

# Pusher perfect-perception state: gripper obs[0:2], block obs[2:4], target obs[4:6].
GRIPPER, BLOCK = state_slice(0), state_slice(2)
GRIPPER_HYPS = make_hypotheses(  # stay, up, down, left, right (3 px per step)
    [[0, 0], [-3, 0], [3, 0], [0, -3], [0, 3]], 0.9
)
BLOCK_HYPS = make_hypotheses([[0, -3], [0, 3]], 0.9)  # 0.9: no integer on the boundary


class TablePolicy(nn.Module):
    """Hand-set: option k always picks ``table[k]`` (logits 0 / 50)."""

    num_options: int
    table: tuple

    def __call__(self, x):
        k = jnp.argmax(x[..., : self.num_options], axis=-1)
        n = max(self.table) + 1
        choice = jnp.asarray(self.table)[k]
        return 50.0 * jax.nn.one_hot(choice, n), jnp.zeros(k.shape)


class TowardPolicy(nn.Module):
    """Hand-set, feature driven: option 0 moves the source horizontally towards
    the target (lower option 4 right / 3 left), option 1 vertically (2 / 1)."""

    num_options: int = 2

    def __call__(self, x):
        k = jnp.argmax(x[..., :2], axis=-1)
        rel = x[..., 2 + 4 : 2 + 6]  # feature row 2: target - source
        horiz = jnp.where(rel[..., 1] > 0, 4, 3)
        vert = jnp.where(rel[..., 0] > 0, 2, 1)
        choice = jnp.where(k == 0, horiz, vert)
        return 50.0 * jax.nn.one_hot(choice, 5), jnp.zeros(k.shape)


def _two_level(duration=1, level1_policy=None):
    l1 = option_set(
        primitive_actions(), GRIPPER, GRIPPER_HYPS,
        level1_policy or TablePolicy(5, (0, 1, 2, 3, 4)), {}, num_actions=5, name="gripper",
    )
    l2 = option_set(
        GRIPPER, BLOCK, BLOCK_HYPS, TowardPolicy(), {}, num_actions=5,
        duration=duration, name="block",
    )
    return hierarchy(5, (l1, l2))


def _obs(g, b, t=(5.0, 40.0)):
    return jnp.asarray([*g, *b, *t], jnp.float32)


def test_two_level_chain_expected_primitives():
    h = _two_level()
    cases = [  # (gripper, block, option) -> primitive
        ((40, 20), (40, 50), 0, 4),  # block to the right -> right
        ((40, 60), (40, 50), 0, 3),  # left
        ((20, 40), (50, 40), 1, 2),  # below -> down
        ((60, 40), (50, 40), 1, 1),  # above -> up
    ]
    step = jax.jit(act, static_argnames="greedy")
    for g, b, opt, want in cases:
        obs = _obs(g, b)
        hs = init_hstate(h, obs)
        a, hs2 = step(jax.random.key(0), h, hs, obs, jnp.int32(opt), greedy=True)
        assert int(a) == want
        assert int(hs2.last_action) == want
        np.testing.assert_array_equal(hs2.choice, [want, want])  # level 1 maps k -> k
        np.testing.assert_array_equal(hs2.for_option, [want, opt])


@pytest.mark.parametrize("interrupt", [False, True])
def test_interrupt_on_lower_termination(interrupt):
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    l2 = option_set(GRIPPER, BLOCK, BLOCK_HYPS, TowardPolicy(), {}, 5, duration=100, interrupt=interrupt)
    h = hierarchy(5, (l1, l2))
    obs0 = _obs((40, 20), (40, 50))
    a0, hs = act(jax.random.key(0), h, init_hstate(h, obs0), obs0, jnp.int32(0), greedy=True)
    assert int(a0) == 4
    # The gripper moved +3 px right (level-1 option 4 reached beta_4), and the
    # block is now on its left: only an interrupting level re-chooses.
    obs1 = _obs((40, 23), (40, 10))
    a1, _ = act(jax.random.key(1), h, hs, obs1, jnp.int32(0), greedy=True)
    assert int(a1) == (3 if interrupt else 4)
    # Without reaching beta_4 (gripper blocked), the choice is held either way.
    obs1b = _obs((40, 20), (40, 10))
    a1b, _ = act(jax.random.key(1), h, hs, obs1b, jnp.int32(0), greedy=True)
    assert int(a1b) == 4


def _pick(params, obs):
    # A stand-in extractor: the (row, col) of the brightest pixel of the frame.
    frame = obs * params["gain"]
    i = jnp.argmax(frame)
    return jnp.stack([i // frame.shape[1], i % frame.shape[1]]).astype(jnp.float32)


def test_learned_perception_hook():
    frame = jnp.zeros((84, 84)).at[30, 51].set(1.0)
    p = learned(_pick, {"gain": jnp.float32(2.0)})
    np.testing.assert_array_equal(jax.jit(locate)(p, frame, jnp.int32(0)), [30, 51])
    from hypejax import extractors

    cfg = extractors.ExtractorConfig()
    pe = from_extractor(extractors.init_extractor(jax.random.key(0), cfg), cfg)
    pos = jax.jit(locate)(pe, frame, jnp.int32(0))
    assert pos.shape == (2,) and bool(jnp.all((pos >= 0) & (pos < 84)))


def test_empty_hierarchy_passes_primitive_through():
    h = hierarchy(5)
    obs = _obs((1, 1), (2, 2))
    a, hs = act(jax.random.key(0), h, init_hstate(h, obs), obs, jnp.int32(3))
    assert int(a) == 3 and int(hs.last_action) == 3


def _random_level1():
    pol = OptionSetPolicy(5, MLPPolicy(5, (8,)))
    x = jnp.zeros(5 + 2 * NUM_FEATURES)
    # Near-uniform logits (small output init): samples depend on the key.
    return pol, jax.jit(pol.init)(jax.random.key(0), x)


def _chain_with_random_level1(duration, table_level1=False):
    if table_level1:  # no network to compile where level 1 does not matter
        pol, params = TablePolicy(5, (0, 1, 2, 3, 4)), {}
    else:
        pol, params = _random_level1()
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, pol, params, 5)
    l2 = option_set(
        GRIPPER, BLOCK, BLOCK_HYPS, TowardPolicy(), {}, 5, duration=duration
    )
    return hierarchy(5, (l1, l2))


def _roll(h, key, obs_seq, options, greedy=False):
    def body(hs, inp):
        k, obs, opt = inp
        a, hs = act(k, h, hs, obs, opt, greedy=greedy)
        return hs, (a, hs.choice)

    hs0 = init_hstate(h, obs_seq[0])
    keys = jax.random.split(key, obs_seq.shape[0])
    return jax.lax.scan(body, hs0, (keys, obs_seq, options))[1]


def _obs_seq(rng, n):
    g = rng.uniform(10, 70, (n, 2))
    b = rng.uniform(10, 70, (n, 2))
    return jnp.asarray(np.concatenate([g, b, np.full((n, 2), 5.0)], 1), jnp.float32)


def test_duration_holds_choice():
    rng = np.random.default_rng(0)
    n, d = 24, 4
    obs = _obs_seq(rng, n)
    opts = jnp.zeros(n, jnp.int32)
    h = _chain_with_random_level1(duration=d, table_level1=True)
    roll = jax.jit(lambda k, o: _roll(h, k, obs, o))
    _, choices = roll(jax.random.key(1), opts)
    c2 = np.asarray(choices[:, 1])
    # With duration 1 the feature-driven level-2 choice follows the features.
    h1 = _chain_with_random_level1(duration=1, table_level1=True)
    _, ch1 = jax.jit(lambda k: _roll(h1, k, obs, opts))(jax.random.key(1))
    c1 = np.asarray(ch1[:, 1])
    rel = np.asarray(obs[:, 3] - obs[:, 1])
    np.testing.assert_array_equal(c1, np.where(rel > 0, 4, 3))
    # With duration d, level 2 chooses at steps 0, d, 2d, ... and holds.
    for s in range(0, n, d):
        np.testing.assert_array_equal(c2[s : s + d], c1[s])
    assert any(len(set(c1[s : s + d])) > 1 for s in range(0, n, d))  # not vacuous
    # A change of the top option forces a re-choice despite the duration.
    opts2 = jnp.asarray(np.r_[np.zeros(2), np.ones(n - 2)], jnp.int32)
    _, ch2 = roll(jax.random.key(1), opts2)
    assert int(ch2[2, 1]) in (1, 2)


def test_jit_equals_nojit_and_vmap_equals_loop():
    rng = np.random.default_rng(2)
    h = _chain_with_random_level1(duration=2)
    n = 4
    obs = _obs_seq(rng, n)
    hs = jax.vmap(lambda o: init_hstate(h, o))(obs)
    hs = hs.replace(counter=jnp.asarray(rng.integers(-1, 3, (n, 2)), jnp.int32),
                    choice=jnp.asarray(rng.integers(0, 5, (n, 2)), jnp.int32))
    keys = jax.random.split(jax.random.key(3), n)
    opts = jnp.asarray(rng.integers(0, 2, n), jnp.int32)
    run = jax.jit(jax.vmap(lambda k, s, o, op: act(k, h, s, o, op)))
    batched = run(keys, hs, obs, opts)
    for i in range(n):
        hs_i = jax.tree.map(lambda x: x[i], hs)
        eager = act(keys[i], h, hs_i, obs[i], opts[i])
        for x, y in zip(jax.tree.leaves(eager), jax.tree.leaves(batched)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[i])
    # Sampling actually depends on the key (the test above is not vacuous):
    # the same input under n different keys.
    same = lambda x: jnp.broadcast_to(x[:1], x.shape)
    a, _ = run(jax.random.split(jax.random.key(9), n), jax.tree.map(same, hs), same(obs), same(opts))
    assert len(set(np.asarray(a).tolist())) > 1


def test_locate_and_bad_input():
    obs = _obs((1, 2), (3, 4))
    np.testing.assert_array_equal(locate(BLOCK, obs, jnp.int32(0)), [3, 4])
    np.testing.assert_array_equal(locate(primitive_actions(), obs, jnp.int32(2)), [2, 0])
    with pytest.raises(ValueError, match="flat state"):
        locate(state_slice(5), obs, jnp.int32(0))
    pol = TablePolicy(5, (0, 1, 2, 3, 4))
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, pol, {}, 5)
    with pytest.raises(ValueError, match="level 0 has 4 options"):
        hierarchy(4, (l1,))
    with pytest.raises(ValueError, match="at least one hypothesis"):
        option_set(primitive_actions(), GRIPPER, make_hypotheses(np.zeros((0, 2)), 1.0), pol, {}, 5)
    h = hierarchy(5, (l1,))
    with pytest.raises(ValueError, match="scalar"):
        act(jax.random.key(0), h, init_hstate(h, obs), obs, jnp.zeros(2, jnp.int32))
    with pytest.raises(TypeError, match="integer"):
        act(jax.random.key(0), h, init_hstate(h, obs), obs, 1.0)


# ------------------------------------------------------------ OptionEnv
def _gripper_env(config=OptionEnvConfig(switch_every=7)):
    env, base_params = envs.make("Pusher")
    params = OptionEnvParams(
        base=base_params, hierarchy=hierarchy(5), source=primitive_actions(),
        target=GRIPPER, hypotheses=GRIPPER_HYPS,
    )
    return OptionEnv(env, params, config)


def _block_env():
    env, base_params = envs.make("Pusher")
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    params = OptionEnvParams(
        base=base_params, hierarchy=hierarchy(5, (l1,)), source=GRIPPER,
        target=BLOCK, hypotheses=BLOCK_HYPS,
    )
    return OptionEnv(env, params, OptionEnvConfig(switch_every=5, eps_prox=10.0))


def _runner(env, steps):
    """jit(vmap(scan)) of ``steps`` random-action steps: keys [B] -> traj [B, steps]."""
    params = env.default_params

    def one(key):
        k0, k1 = jax.random.split(key)
        obs, state = env.reset(k0, params)

        def body(carry, k):
            obs, state = carry
            ka, ks = jax.random.split(k)
            action = jax.random.randint(ka, (), 0, env.num_actions)
            obs2, state2, r, term, trunc, info = env.step(ks, state, action, params)
            out = dict(obs=obs, action=action, reward=r, term=term, trunc=trunc,
                       final=info["final_observation"], option=info["option"],
                       hits=info["hits"], prim=info["primitive_action"],
                       gripper=env.true_positions(state)["gripper"])
            return (obs2, state2), out

        return jax.lax.scan(body, (obs, state), jax.random.split(k1, steps))[1]

    return jax.jit(jax.vmap(one))


def _run(env, key, num_envs=4, steps=60):
    return _runner(env, steps)(jax.random.split(key, num_envs))


@needs_pusher
def test_option_env_gripper_level_rewards_match_eq6():
    env = _gripper_env()
    k_dim = env.num_options
    out = jax.tree.map(np.asarray, _run(env, jax.random.key(0)))
    obs, final = out["obs"], out["final"]
    assert obs.shape == (4, 60, k_dim + 2 * NUM_FEATURES) and obs.dtype == np.float32
    # Observation = [one_hot(k), psi]; the target feature is the true gripper.
    np.testing.assert_array_equal(obs[..., :k_dim].argmax(-1), out["option"])
    np.testing.assert_allclose(obs[..., k_dim + 2 : k_dim + 4] * 84.0, out["gripper"], atol=1e-4)
    # The actions of a level-1 option set are primitives.
    np.testing.assert_array_equal(out["prim"], out["action"])
    # Eq. (6) recomputed from the observations: C (direction change) * B_k.
    tar = obs[..., k_dim + 2 : k_dim + 4] * 84.0
    prev = tar - obs[..., k_dim + 8 : k_dim + 10] * 4.0
    nxt = final[..., k_dim + 2 : k_dim + 4] * 84.0
    means, eps = np.asarray(GRIPPER_HYPS.means), np.asarray(GRIPPER_HYPS.eps)
    c = np.linalg.norm((nxt - tar) - (tar - prev), axis=-1) > 0.5
    b = np.linalg.norm((nxt - tar)[..., None, :] - means, axis=-1) <= eps
    np.testing.assert_array_equal(out["hits"], b)
    want = c & np.take_along_axis(b, out["option"][..., None], -1)[..., 0]
    np.testing.assert_array_equal(out["reward"], want.astype(np.float32))
    assert 0 < out["reward"].sum() < out["reward"].size
    # k is redrawn every switch_every=7 steps, never in between.
    ch = np.diff(out["option"], axis=1) != 0
    no_reset = np.cumsum(out["term"] | out["trunc"], axis=1)[:, :-1] == 0
    steps = np.arange(1, 60)
    assert not (ch & no_reset)[:, steps % 7 != 0].any()
    assert ch[:, steps % 7 == 0].any()


@needs_pusher
def test_option_env_block_level_runs_hierarchy_and_is_deterministic():
    env = _block_env()
    run = _runner(env, 40)
    keys = jax.random.split(jax.random.key(5), 3)
    out, out2 = run(keys), run(keys)
    for x, y in zip(jax.tree.leaves(out), jax.tree.leaves(out2)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    out = jax.tree.map(np.asarray, out)
    assert out["obs"].shape == (3, 40, 2 + 2 * NUM_FEATURES)
    assert np.all(np.isfinite(out["obs"]))
    # Level 1 is the identity table: action (gripper option) k -> primitive k.
    np.testing.assert_array_equal(out["prim"], out["action"])
    assert set(np.unique(out["reward"])) <= {0.0, 1.0}
    assert not (out["term"] & out["trunc"]).any()
    assert env.observation_space(env.default_params).shape == (2 + 2 * NUM_FEATURES,)
    assert env.num_actions == 5


@needs_pusher
def test_option_env_bad_params():
    env = _gripper_env()
    other, base_params = envs.make("Pusher")
    with pytest.raises(TypeError):
        env.reset(jax.random.key(0), base_params)
    wrong = env.default_params.replace(hypotheses=BLOCK_HYPS)
    with pytest.raises(ValueError, match="options"):
        env.reset(jax.random.key(0), wrong)
    with pytest.raises(ValueError, match="primitives"):
        OptionEnv(other, env.default_params.replace(hierarchy=hierarchy(4)))


@pytest.mark.slow
@needs_pusher
def test_ppo_learns_gripper_options_on_option_env():
    """The OptionEnv is a PPO-trainable MDP: with the termination reward B_k
    (E = C = 1) option k should learn to pick primitive k (return ~1/step),
    far above a random policy (~0.2/step: 1 of 5 motions)."""
    from hypejax.networks import MeanEmbeddingPolicy
    from hypejax.ppo import PPOConfig, make_train

    cfg = OptionEnvConfig(switch_every=20, use_changepoint=False)
    env = _gripper_env(cfg)
    net = OptionSetPolicy(5, MeanEmbeddingPolicy(5, embed_dim=64))
    ppo = PPOConfig(num_envs=8, num_steps=64, total_timesteps=40_960, lr=1e-3,
                    num_minibatches=4, update_epochs=4)
    out = jax.jit(make_train(ppo, env, env.default_params, net))(jax.random.key(0))
    params = out.params

    # Fraction of steps whose transition hits beta_k of the active option k,
    # for the greedy learned policy, the oracle (option k -> primitive k; it
    # still loses steps pinned at walls) and uniform random actions.
    def rate(policy, key):
        def one(key):
            obs, state = env.reset(key, env.default_params)

            def body(carry, key):
                obs, state = carry
                ka, ks = jax.random.split(key)
                obs, state, r, *_ = env.step(ks, state, policy(ka, obs))
                return (obs, state), r

            return jax.lax.scan(body, (obs, state), jax.random.split(key, 200))[1].mean()

        return float(jax.jit(jax.vmap(one))(jax.random.split(key, 16)).mean())

    learned = lambda k, obs: jnp.argmax(net.apply(out.params, obs)[0]).astype(jnp.int32)
    oracle = lambda k, obs: jnp.argmax(obs[:5]).astype(jnp.int32)
    rand = lambda k, obs: jax.random.randint(k, (), 0, 5)
    r_learned, r_oracle, r_random = (rate(p, jax.random.key(1)) for p in (learned, oracle, rand))
    print(f"hit rate learned {r_learned:.3f} oracle {r_oracle:.3f} random {r_random:.3f}")
    assert bool(out.finite)
    assert r_learned > 0.9 * r_oracle and r_learned > r_random + 0.3


# ------------------------------------------------------------ feature scales, episodic life
def test_rel_scale_divides_only_the_offset():
    from hypejax.networks import object_features

    src, tar = jnp.array([70.0, 40.0]), jnp.array([50.0, 45.0])
    a = object_features(src, tar, src - 1, tar + 2, 84.0, 4.0)
    b = object_features(src, tar, src - 1, tar + 2, 84.0, 4.0, rel_scale=10.0)
    np.testing.assert_allclose(b[2], (tar - src) / 10.0)
    np.testing.assert_allclose(np.delete(np.asarray(b), 2, 0), np.delete(np.asarray(a), 2, 0))


def test_below_rows_are_the_lower_source_and_its_offset_and_leave_the_others():
    from hypejax.networks import BELOW_FEATURE_NAMES, object_features

    src, tar, below = jnp.array([70.0, 40.0]), jnp.array([50.0, 45.0]), jnp.array([72.0, 30.0])
    a = object_features(src, tar, src - 1, tar + 2, 84.0, 4.0, rel_scale=10.0)
    b = object_features(src, tar, src - 1, tar + 2, 84.0, 4.0, rel_scale=10.0, below=below)
    assert b.shape == (NUM_FEATURES + len(BELOW_FEATURE_NAMES), 2)
    np.testing.assert_allclose(b[:NUM_FEATURES], a)
    np.testing.assert_allclose(b[NUM_FEATURES], below / 84.0)
    np.testing.assert_allclose(b[NUM_FEATURES + 1], (below - src) / 10.0)
    with pytest.raises(ValueError, match="below must be"):
        object_features(src, tar, src, tar, below=jnp.zeros(3))


class BelowPolicy(nn.Module):
    """Hand-set, reads only the ``below`` offset: lower option 0 when the level
    below's source is left of this level's source, else 1."""

    num_options: int = 1

    def __call__(self, x):
        off = x[..., self.num_options + 2 * NUM_FEATURES + 2:][..., 1]  # (below - src).col
        return 50.0 * jax.nn.one_hot(jnp.where(off < 0, 0, 1), 2), jnp.zeros(x.shape[:-1])


@needs_pusher
def test_a_level_that_observes_below_sees_the_gripper_alike_in_its_option_env_and_in_act():
    """A top level over block options with ``observe_below``: its option env's
    observation holds the gripper (the block level's source) and its offset
    from the block; ``act`` gives the policy the same input, so a choice that
    depends on where the gripper is flips with it, as it was learned."""
    env, params = envs.make("Pusher")
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    l2 = option_set(GRIPPER, BLOCK, BLOCK_HYPS, TowardPolicy(), {}, 5)
    h = hierarchy(5, (l1, l2))
    tar = state_slice(4)
    hyps = make_hypotheses([[0, 3]], 0.9)
    op = OptionEnvParams(base=params, hierarchy=h, source=BLOCK, target=tar, hypotheses=hyps)
    oenv = OptionEnv(env, op, OptionEnvConfig(rel_scale=10.0, observe_below=True))
    assert oenv.obs_size == OptionEnv(env, op, OptionEnvConfig(rel_scale=10.0)).obs_size + 4
    top = option_set(BLOCK, tar, hyps, BelowPolicy(), {}, num_actions=2, rel_scale=10.0, observe_below=True)
    h3 = h.add(top)
    _, s0 = oenv.reset(jax.random.key(0), op)
    for grip_col, want in ((20, 0), (70, 1)):
        base = s0.base_state.replace(gripper=jnp.asarray([40, grip_col], jnp.int32),
                                     block=jnp.asarray([40, 50], jnp.int32), target=jnp.asarray([5, 40], jnp.int32))
        obs = env.observe(base, params)
        st = s0.replace(base_state=base, base_obs=obs, hstate=init_hstate(h, obs),
                        prev_src=obs[2:4], prev_tar=obs[4:6])
        x = oenv.state_obs(st, op)
        assert x.shape == (oenv.obs_size,)
        grip, block = np.asarray(obs[0:2]), np.asarray(obs[2:4])
        np.testing.assert_allclose(x[-4:], np.r_[grip / 84.0, (grip - block) / 10.0], rtol=1e-6)
        ran = BelowPolicy().apply({}, x)[0]
        np.testing.assert_allclose(top.logits(jnp.int32(0), obs[2:4], obs[4:6], obs[2:4], obs[4:6], obs[0:2]), ran)
        hs = init_hstate(h3, obs)
        _, hs = act(jax.random.key(1), h3, hs, obs, jnp.int32(0), greedy=True)
        assert int(hs.choice[-1]) == want
    with pytest.raises(ValueError, match="observes the level below"):
        top.logits(jnp.int32(0), obs[2:4], obs[4:6], obs[2:4], obs[4:6])


def test_observe_below_needs_a_located_source_one_level_down():
    tar = state_slice(4)
    hyps = make_hypotheses([[0, 3]], 0.9)
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    on_actions = option_set(GRIPPER, BLOCK, BLOCK_HYPS, TowardPolicy(), {}, 5, observe_below=True)
    with pytest.raises(ValueError, match="abstract action object"):
        hierarchy(5, (l1, on_actions))
    first = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5,
                       observe_below=True)
    with pytest.raises(ValueError, match="primitive actions"):
        hierarchy(5, (first,))
    cfg = OptionEnvConfig(observe_below=True)
    for h, why in ((hierarchy(5), "hierarchy is empty"), (hierarchy(5, (l1,)), "abstract action object")):
        op = OptionEnvParams(base=None, hierarchy=h, source=GRIPPER if h.depth else primitive_actions(),
                             target=BLOCK if h.depth else GRIPPER, hypotheses=hyps)
        with pytest.raises(ValueError, match=why):
            OptionEnv(envs.make("Pusher")[0], op, cfg)


def test_observe_below_survives_a_checkpoint(tmp_path):
    from hypejax import checkpoint

    pol = lambda k, a: OptionSetPolicy(num_options=k, policy=MLPPolicy(num_actions=a, hidden=(4,)))
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, pol(5, 5), {}, 5)
    l2 = option_set(GRIPPER, BLOCK, BLOCK_HYPS, pol(2, 5), {}, 5)
    top = option_set(BLOCK, state_slice(4), make_hypotheses([[0, 3]], 0.9), pol(1, 2), {}, 2, observe_below=True)
    checkpoint.save_tree(tmp_path / "h", hierarchy(5, (l1, l2, top)))
    back = checkpoint.load_tree(tmp_path / "h")[0]
    assert [lvl.observe_below for lvl in back.levels] == [False, False, True]


def _ball_env(config):
    env, base_params = envs.make("Breakout-state")
    paddle = state_slice(0)
    ball = state_slice(2)
    hyps = make_hypotheses(jnp.array([[-1.3, 0.0]]), jnp.array([2.2]))
    params = OptionEnvParams(base=base_params, hierarchy=hierarchy(4), source=paddle,
                             target=ball, hypotheses=hyps)
    return OptionEnv(env, params, config)


def test_end_on_life_loss_terminates_at_the_first_lost_ball():
    cfg = OptionEnvConfig(switch_every=100)
    plain = _ball_env(cfg)
    life = _ball_env(dataclasses.replace(cfg, end_on_life_loss=True))

    def run(env):
        p = env.default_params
        obs, s = env.reset(jax.random.PRNGKey(0), p)

        def body(s, k):
            # Paddle parked left: the ball is lost within ~60 steps.
            _, s, r, term, trunc, info = env.step(k, s, jnp.int32(2), p)
            return s, (term, info["base_info"]["life_lost"])

        return jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), 200))[1]

    t_plain, lost = jax.jit(lambda: run(plain))()
    t_life, lost2 = jax.jit(lambda: run(life))()
    lost, t_plain, t_life = np.asarray(lost), np.asarray(t_plain), np.asarray(t_life)
    first = int(np.argmax(lost))
    assert lost.any() and not t_plain[: first + 1].any()
    assert t_life[first] and not t_life[:first].any()
    pusher = _gripper_env(OptionEnvConfig(end_on_life_loss=True))
    with pytest.raises(ValueError, match="life_lost"):
        pusher.step(jax.random.PRNGKey(0), pusher.reset(jax.random.PRNGKey(0))[1], jnp.int32(0))


@needs_pusher
def test_cut_on_jump_marks_the_step_where_the_block_is_pushed_off_and_put_back():
    from envs.pusher import EnvState

    env, base_params = envs.make("Pusher")
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    params = OptionEnvParams(base=base_params, hierarchy=hierarchy(5, (l1,)), source=GRIPPER,
                             target=BLOCK, hypotheses=BLOCK_HYPS)

    def pushed_right(block_col, cut_on_jump, hold=1):
        cfg = OptionEnvConfig(switch_every=50, eps_prox=10.0, cut_on_jump=cut_on_jump, hold=hold)
        oenv = OptionEnv(env, params, cfg)
        _, s = oenv.reset(jax.random.PRNGKey(0), params)
        bs = EnvState(gripper=jnp.array([40, block_col - 7], jnp.int32), block=jnp.array([40, block_col], jnp.int32),
                      target=jnp.array([5, 10], jnp.int32), time=jnp.int32(0))
        s = s.replace(base_state=bs, base_obs=env.state_obs(bs, base_params), k=jnp.int32(1))
        # Gripper option 4 moves right: the gripper pushes the block 3 px a step.
        _, s2, _, term, _, info = oenv.step(jax.random.PRNGKey(1), s, jnp.int32(4), params)
        return bool(term), info, np.asarray(s2.base_state.block)

    # Beside the right edge the push takes the block off the screen and it is put back far away.
    term, info, block = pushed_right(80, None)
    assert not term and bool(info["base_info"]["replaced"]) and abs(int(block[1]) - 80) > 12 and "cut" not in info
    term, info, block2 = pushed_right(80, 12.0)
    # The step is cut, the episode goes on from where the block was put back.
    assert bool(info["cut"]) and not term and np.array_equal(block, block2)
    # Mid-screen the same push moves it 3 px: no cut.
    term, info, block = pushed_right(40, 12.0)
    assert not bool(info["cut"]) and not term and int(block[1]) == 43
    # A held action ends at the cut: 3 px then the jump, not 5 steps of pushes.
    term, info, _ = pushed_right(77, 12.0, hold=5)
    assert bool(info["cut"]) and int(info["env_steps"]) == 2
    with pytest.raises(ValueError, match="cut_on_jump"):
        OptionEnvConfig(cut_on_jump=0.0)


@needs_pusher
def test_extrinsic_reward_source_rewards_the_proposed_reward_change():
    from envs.pusher import EnvState

    env, base_params = envs.make("Pusher")
    hyps = make_hypotheses(jnp.array([[1.0]]), jnp.array([0.5]))
    params = OptionEnvParams(base=base_params, hierarchy=hierarchy(5), source=state_slice(2),
                             target=state_slice(4), hypotheses=hyps)
    oenv = OptionEnv(env, params, OptionEnvConfig(eps_prox=12.0, reward_source="extrinsic"))
    _, s = oenv.reset(jax.random.PRNGKey(0), params)

    def placed(gripper, block, target=(9, 40)):
        bs = EnvState(gripper=jnp.array(gripper, jnp.int32), block=jnp.array(block, jnp.int32),
                      target=jnp.array(target, jnp.int32), time=jnp.int32(0))
        return s.replace(base_state=bs, base_obs=env.state_obs(bs, base_params),
                         prev_src=jnp.array(block, jnp.float32), prev_tar=jnp.array(target, jnp.float32))

    # Gripper under the block, block under the target: "up" pushes it in.
    _, _, r, term, _, info = oenv.step(jax.random.PRNGKey(1), placed((25, 40), (18, 40)), jnp.int32(1), params)
    assert float(info["extrinsic_reward"]) == 1.0 and float(r) == 1.0 and bool(term)
    assert np.asarray(info["hits"]).tolist() == [True]
    # No reward change, no reward; and a hypothesis of another change never fires.
    _, _, r, _, _, info = oenv.step(jax.random.PRNGKey(1), placed((60, 40), (40, 40)), jnp.int32(1), params)
    assert float(r) == 0.0 and not bool(np.asarray(info["hits"])[0])
    other = params.replace(hypotheses=make_hypotheses(jnp.array([[-1.0]]), jnp.array([0.5])))
    _, _, r, _, _, _ = oenv.step(jax.random.PRNGKey(1), placed((25, 40), (18, 40)), jnp.int32(1), other)
    assert float(r) == 0.0
    with pytest.raises(ValueError, match="reward_source"):
        OptionEnvConfig(reward_source="value")


@needs_pusher
def test_a_held_option_ends_its_hold_where_it_ends_as_it_runs():
    """OptionEnv with hold and interrupt: one step runs the held block option
    until its push (its termination set) and no further; the same top level
    run by ``act`` (duration, interrupt) re-chooses on the very next step."""
    env, params = envs.make("Pusher")
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    # Option 0 walks the gripper right to the block on its right and pushes it.
    l2 = option_set(GRIPPER, BLOCK, make_hypotheses([[0, 3], [3, 0]], 0.9), TowardPolicy(), {}, 5)
    h = hierarchy(5, (l1, l2))
    tar = state_slice(4)
    hyps = make_hypotheses([[0, 3]], 0.9)
    op = OptionEnvParams(base=params, hierarchy=h, source=BLOCK, target=tar, hypotheses=hyps)
    _, s0 = OptionEnv(env, op).reset(jax.random.key(0), op)
    base = s0.base_state.replace(gripper=jnp.asarray([40, 20], jnp.int32), block=jnp.asarray([40, 50], jnp.int32),
                                 target=jnp.asarray([5, 40], jnp.int32))
    obs = env.observe(base, params)
    s0 = s0.replace(base_state=base, base_obs=obs, hstate=init_hstate(h, obs), prev_src=obs[2:4], prev_tar=obs[4:6])

    def step(interrupt):
        oenv = OptionEnv(env, op, OptionEnvConfig(switch_every=1000, use_changepoint=False, hold=30,
                                                  interrupt=interrupt))
        return jax.jit(oenv.step_env)(jax.random.key(1), s0, jnp.int32(0), op)

    s_int, *_, info = step(True)
    n = int(info["env_steps"])
    assert 1 < n < 30 and bool(info["option_ended"])
    assert int(s_int.base_state.block[1]) > 50  # the hold ended on a push
    s_all, *_, info_all = step(False)
    assert int(info_all["env_steps"]) == 30 and not bool(info_all["option_ended"])

    # As it runs: a top level over the block options holding 30 steps, interrupted.
    top = option_set(BLOCK, tar, hyps, TablePolicy(1, (0,)), {}, num_actions=2, duration=30, interrupt=True)
    h3 = h.add(top)
    hs, st, counters = init_hstate(h3, obs), base, []
    for t in range(n + 1):
        o = env.observe(st, params)
        a, hs = act(jax.random.key(t), h3, hs, o, jnp.int32(0), greedy=True)
        counters.append(int(hs.counter[-1]))
        st, *_ = env.step_env(jax.random.key(t), st, a, params)
        if t == n - 1:
            np.testing.assert_array_equal(np.asarray(st.block), np.asarray(s_int.base_state.block))
            np.testing.assert_array_equal(np.asarray(st.gripper), np.asarray(s_int.base_state.gripper))
    assert counters == list(range(1, n + 1)) + [1]


def test_interrupt_needs_options_below():
    op = OptionEnvParams(base=None, hierarchy=hierarchy(5), source=primitive_actions(), target=GRIPPER,
                         hypotheses=GRIPPER_HYPS)
    with pytest.raises(ValueError, match="interrupt needs options below"):
        OptionEnv(envs.make("Pusher")[0], op, OptionEnvConfig(hold=4, interrupt=True))


@needs_pusher
def test_options_learned_with_interrupt_are_charged_the_base_steps_they_ran():
    """duration 4 with interrupt: the gripper options below end after the
    step that moves the gripper (almost always the first), so the learner and
    the causal test run far fewer base steps than four per choice, and are
    charged what they ran; without interrupt every choice is four steps."""
    from hypejax import evaluation as ev
    from hypejax.ppo import PPOConfig

    env, params = envs.make("Pusher")
    l1 = option_set(primitive_actions(), GRIPPER, GRIPPER_HYPS, TablePolicy(5, (0, 1, 2, 3, 4)), {}, 5)
    h = hierarchy(5, (l1,))
    cfg = ev.EvaluationConfig(
        ppo=PPOConfig(num_envs=2, num_steps=16, total_timesteps=64, update_epochs=1, num_minibatches=2),
        option_env=OptionEnvConfig(switch_every=5, use_changepoint=False),
        eval_envs=2, eval_steps=16, network="mlp", mlp_hidden=(8,), duration=4)
    steps, evals = 64, 2 * 2 * 16
    res = {i: ev.learn_option_set(jax.random.key(0), env, params, h, GRIPPER, BLOCK, BLOCK_HYPS,
                                  dataclasses.replace(cfg, interrupt=i)) for i in (False, True)}
    assert res[False].train_frames == 4 * steps and res[False].eval_frames == 4 * evals
    assert steps <= res[True].train_frames < 2 * steps and evals <= res[True].eval_frames < 2 * evals
    assert res[True].train_frames == int(np.asarray(res[True].metrics["base_steps"]).sum())
    assert res[True].trained.interrupt and res[True].trained.duration == 4
    with pytest.raises(ValueError, match="set interrupt"):
        dataclasses.replace(cfg, option_env=OptionEnvConfig(interrupt=True))
