"""PPO learner: learning, vmap/jit equivalence, sweeps, GAE with truncation, NaN checks."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.core import Box, Environment
from hypejax.ppo import (
    NonFiniteLossError,
    PPOConfig,
    PPOHParams,
    check_finite,
    compute_gae,
    make_rollout,
    make_train,
)


class ActorCritic(nn.Module):
    """Separate 2x64 tanh actor and critic (the PureJaxRL CartPole network)."""

    num_actions: int
    hidden: int = 64

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.orthogonal(np.sqrt(2))
        a = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(x))
        a = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(a))
        logits = nn.Dense(self.num_actions, kernel_init=nn.initializers.orthogonal(0.01))(a)
        c = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(x))
        c = nn.tanh(nn.Dense(self.hidden, kernel_init=init)(c))
        v = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(c)
        return logits, v[..., 0]


@pytest.fixture(scope="module")
def cartpole():
    return gymnax.make("CartPole-v1")


SMALL = PPOConfig(num_envs=2, num_steps=8, total_timesteps=2 * 8 * 4,
                  update_epochs=2, num_minibatches=2)


def _close(a, b, rtol=1e-4, atol=1e-5):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(
        np.asarray(x), np.asarray(y), rtol=rtol, atol=atol), a, b)


# ------------------------------------------------------------------ learning
def test_ppo_solves_cartpole(cartpole):
    env, params = cartpole
    cfg = PPOConfig(num_envs=4, num_steps=128, total_timesteps=100_000)
    out = jax.jit(make_train(cfg, env, params, ActorCritic(2)))(jax.random.PRNGKey(0))
    check_finite(out, "cartpole")
    m = jax.tree.map(np.asarray, out.metrics)
    assert m["mean_return"].shape == (cfg.num_updates,)
    assert int(out.total_env_steps) == cfg.num_updates * cfg.batch_size
    np.testing.assert_array_equal(m["env_steps"], cfg.batch_size * np.arange(1, cfg.num_updates + 1))
    q = cfg.num_updates * 3 // 4
    late = (m["mean_return"][q:] * m["episodes"][q:]).sum() / m["episodes"][q:].sum()
    early = (m["mean_return"][:5] * m["episodes"][:5]).sum() / m["episodes"][:5].sum()
    assert early < 60  # a random policy balances ~20 steps
    assert late >= 150, f"late mean return {late:.1f}"
    # Annealed lr reaches ~0 at the end.
    assert m["lr"][0] == pytest.approx(cfg.lr) and m["lr"][-1] < cfg.lr / 10


@pytest.mark.slow
def test_ppo_solves_cartpole_full(cartpole):
    env, params = cartpole
    cfg = PPOConfig(num_envs=4, num_steps=128, total_timesteps=500_000)
    out = jax.jit(make_train(cfg, env, params, ActorCritic(2)))(jax.random.PRNGKey(1))
    m = jax.tree.map(np.asarray, out.metrics)
    q = cfg.num_updates * 9 // 10
    late = (m["mean_return"][q:] * m["episodes"][q:]).sum() / m["episodes"][q:].sum()
    assert late >= 400, f"late mean return {late:.1f}"


# ------------------------------------------------------- vmap / jit / seeds
# Two compiled functions shared by the tests below (compilation dominates).
@pytest.fixture(scope="module")
def small(cartpole):
    env, params = cartpole
    train = make_train(SMALL, env, params, ActorCritic(2, hidden=16))
    return train, jax.jit(train), jax.jit(jax.vmap(train))


def _hps(**kw):
    return SMALL.hparams().replace(**kw)


def test_vmap_over_seeds_equals_loop(small):
    _, one, batch = small
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    hp = _hps()
    batched = batch(keys, PPOHParams.stack([hp] * 3))
    for i in range(3):
        single = one(keys[i], hp)
        _close(jax.tree.map(lambda x: x[i], batched.metrics), single.metrics)
        _close(jax.tree.map(lambda x: x[i], batched.params), single.params)
    # Different seeds really differ.
    assert not np.allclose(batched.metrics["total_loss"][0], batched.metrics["total_loss"][1])


def test_deterministic_per_seed(small):
    _, one, _ = small
    k = jax.random.PRNGKey(7)
    a = one(k, _hps())
    b = one(k, _hps())
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)), a, b)
    c = one(jax.random.PRNGKey(8), _hps())
    assert not np.allclose(a.metrics["total_loss"], c.metrics["total_loss"])


def test_hparam_sweep_in_one_call(small):
    _, one, batch = small
    hps = PPOHParams.stack([
        _hps(lr=0.0),
        _hps(lr=1e-3, ent_coef=0.05),
        _hps(lr=3e-3, clip_eps=0.1, gamma=0.9),
    ])
    keys = jnp.stack([jax.random.PRNGKey(0)] * 3)
    out = batch(keys, hps)
    # lr = 0 leaves the initial parameters untouched; the others move them.
    init = ActorCritic(2, hidden=16).init(jax.random.split(jax.random.PRNGKey(0), 3)[1], jnp.zeros(4))
    p0 = jax.tree.map(lambda x: x[0], out.params)
    p1 = jax.tree.map(lambda x: x[1], out.params)
    _close(p0, init, rtol=0, atol=0)
    assert not all(jax.tree.leaves(jax.tree.map(lambda a, b: np.allclose(a, b), p1, init)))
    np.testing.assert_allclose(out.metrics["lr"][:, 0], [0.0, 1e-3, 3e-3], rtol=1e-6)
    # Member 2 of the sweep equals a single run with those hparams.
    single = one(keys[2], _hps(lr=3e-3, clip_eps=0.1, gamma=0.9))
    _close(jax.tree.map(lambda x: x[2], out.metrics), single.metrics)


def test_hparams_dict_form():
    from hypejax.ppo import _as_hparams

    _close(_as_hparams(SMALL, None), SMALL.hparams(), rtol=1e-7, atol=0)
    d = _as_hparams(SMALL, {"lr": 3e-3, "gamma": 0.9})
    assert float(d.lr) == pytest.approx(3e-3) and float(d.gamma) == pytest.approx(0.9)
    assert float(d.clip_eps) == pytest.approx(SMALL.clip_eps)


# --------------------------------------------------- GAE and truncation
def _gae_reference(r, v, term, trunc, vfinal, vlast, gamma, lam):
    T = r.shape[0]
    adv = np.zeros_like(r)
    nxt = np.zeros_like(vlast)
    for t in reversed(range(T)):
        v_next = v[t + 1] if t + 1 < T else vlast
        boot = np.where(term[t], 0.0, np.where(trunc[t], vfinal[t], v_next))
        delta = r[t] + gamma * boot - v[t]
        done = term[t] | trunc[t]
        nxt = delta + gamma * lam * np.where(done, 0.0, nxt)
        adv[t] = nxt
    return adv, adv + v


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    T=st.integers(1, 12),
    gamma=st.floats(0.0, 1.0),
    lam=st.floats(0.0, 1.0),
)
def test_compute_gae_matches_numpy(seed, T, gamma, lam):
    rng = np.random.default_rng(seed)
    B = 3
    r, v, vf = (rng.normal(size=(T, B)).astype(np.float32) for _ in range(3))
    vlast = rng.normal(size=(B,)).astype(np.float32)
    term = rng.random((T, B)) < 0.2
    trunc = rng.random((T, B)) < 0.2  # overlaps with term sometimes: term wins
    adv, tgt = jax.jit(compute_gae)(r, v, term, trunc, vf, vlast, gamma, lam)
    ref_adv, ref_tgt = _gae_reference(r, v, term, trunc & ~term, vf, vlast, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(tgt, ref_tgt, rtol=1e-4, atol=1e-4)


@struct.dataclass
class _TinyParams:
    pass


@struct.dataclass
class _TinyState:
    t: jax.Array       # step within the episode
    episode: jax.Array  # episode counter (parity picks how it ends)


class _TinyEnv(Environment):
    """Even episodes terminate after 3 steps, odd ones are truncated after 4.

    obs = [t, episode parity, 1]; reward = 1 + action + t/2.
    """

    params_cls = _TinyParams
    state_cls = _TinyState
    env_name = "Tiny"

    def __init__(self):
        super().__init__(obs_kind="state")

    def reset_env(self, key, params):
        return _TinyState(t=jnp.int32(0), episode=jnp.int32(0))

    def step_env(self, key, state, action, params):
        t = state.t + 1
        odd = state.episode % 2 == 1
        term = jnp.logical_and(~odd, t >= 3)
        trunc = jnp.logical_and(odd, t >= 4)
        reward = 1.0 + action.astype(jnp.float32) + state.t.astype(jnp.float32) / 2
        return _TinyState(t=t, episode=state.episode), reward, term, trunc, {}

    def state_obs(self, state, params):
        return jnp.array([state.t, state.episode % 2, 1.0], jnp.float32)

    @property
    def num_actions(self):
        return 2

    def state_space(self, params):
        return Box(0.0, 10.0, (3,))


class _EpisodeCountingTiny(_TinyEnv):
    # The base class auto-reset restarts from reset_env; carry the episode
    # counter across resets so that termination and truncation alternate.
    def step(self, key, state, action, params=None):
        obs, new_state, r, term, trunc, info = super().step(key, state, action, params)
        done = term | trunc
        new_state = new_state.replace(episode=jnp.where(done, state.episode + 1, state.episode))
        obs = self.state_obs(new_state, params)
        return obs, new_state, r, term, trunc, info


class _LinearValue(nn.Module):
    @nn.compact
    def __call__(self, x):
        v = nn.Dense(1)(x)[..., 0]
        logits = nn.Dense(2)(x)
        return logits, v


def test_rollout_gae_targets_tiny_env():
    env = _EpisodeCountingTiny()
    cfg = PPOConfig(num_envs=2, num_steps=12, total_timesteps=24, gamma=0.9, gae_lambda=0.8)
    net = _LinearValue()
    init_runner, rollout = make_rollout(cfg, env, _TinyParams(), net)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros(3))
    w = np.array([0.5, -2.0, 1.0], np.float32)
    params["params"]["Dense_0"]["kernel"] = jnp.asarray(w[:, None])
    params["params"]["Dense_0"]["bias"] = jnp.zeros(1)
    runner = init_runner(jax.random.PRNGKey(1))
    ro = jax.jit(rollout)(jax.random.PRNGKey(2), params, runner)
    term, trunc = np.asarray(ro.terminated), np.asarray(ro.truncated)
    # Episodes: terminate at t=3 (steps 2, 9), truncate at t=4 (steps 6).
    np.testing.assert_array_equal(term[:, 0], np.isin(np.arange(12), [2, 9]))
    np.testing.assert_array_equal(trunc[:, 0], np.isin(np.arange(12), [6]))
    obs = np.asarray(ro.obs)
    v = obs @ w
    np.testing.assert_allclose(ro.value, v, rtol=1e-6)
    # Final observation of the truncated step: t=4, parity 1.
    np.testing.assert_allclose(ro.final_value[6], np.array([4, 1, 1.0]) @ w, rtol=1e-6)
    vfinal = np.zeros_like(v)
    vfinal[trunc] = np.array([4, 1, 1.0]) @ w
    r = np.asarray(ro.reward)
    np.testing.assert_allclose(r, 1 + np.asarray(ro.action) + obs[..., 0] / 2)
    vlast = np.asarray(ro.last_value)
    ref_adv, ref_tgt = _gae_reference(r, v, term, trunc, vfinal, vlast, 0.9, 0.8)
    np.testing.assert_allclose(ro.targets, ref_tgt, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ro.advantages, ref_adv, rtol=1e-5, atol=1e-5)
    # Bootstrapping from the auto-reset obs instead would be wrong here.
    wrong, _ = _gae_reference(r, v, term, np.zeros_like(trunc), vfinal, vlast, 0.9, 0.8)
    assert not np.allclose(wrong[6], ref_adv[6])
    # Episode statistics: 2 envs x (3 finished episodes) with known returns.
    ret_sum, len_sum, n = (np.asarray(x) for x in ro.episode_stats)
    assert int(n) == 6 and int(len_sum) == 2 * (3 + 4 + 3)
    done = term | trunc
    episode_of_step = np.cumsum(np.r_[np.zeros((1, 2), bool), done[:-1]], axis=0)
    assert float(ret_sum) == pytest.approx(r[episode_of_step < 3].sum(), rel=1e-5)


class _CutTiny(_EpisodeCountingTiny):
    # info["cut"] on the first step of every episode.
    def step_env(self, key, state, action, params):
        st, r, term, trunc, _ = super().step_env(key, state, action, params)
        return st, r, term, trunc, {"cut": st.t == 1}


def test_a_cut_ends_the_return_but_not_the_episode():
    cfg = PPOConfig(num_envs=2, num_steps=12, total_timesteps=24, gamma=0.9, gae_lambda=0.8)
    net = _LinearValue()
    params = net.init(jax.random.PRNGKey(0), jnp.zeros(3))
    outs = []
    for env in (_EpisodeCountingTiny(), _CutTiny()):
        init_runner, rollout = make_rollout(cfg, env, _TinyParams(), net)
        outs.append(jax.jit(rollout)(jax.random.PRNGKey(2), params, init_runner(jax.random.PRNGKey(1))))
    plain, cut = outs
    # Same episodes (ends at steps 2, 6, 9) and statistics; the cut steps 0, 3, 7, 10 are terminal for GAE.
    np.testing.assert_array_equal(cut.obs, plain.obs)
    cuts = np.isin(np.arange(12), [0, 3, 7, 10])[:, None]
    np.testing.assert_array_equal(cut.terminated, np.asarray(plain.terminated) | cuts)
    np.testing.assert_array_equal(cut.truncated, plain.truncated)
    for a, b in zip(cut.episode_stats, plain.episode_stats):
        assert float(a) == float(b)
    term, trunc = np.asarray(cut.terminated), np.asarray(cut.truncated)
    v, r = np.asarray(cut.value), np.asarray(cut.reward)
    vfinal = np.where(trunc, np.asarray(cut.final_value), 0.0)
    ref_adv, _ = _gae_reference(r, v, term, trunc, vfinal, np.asarray(cut.last_value), 0.9, 0.8)
    np.testing.assert_allclose(cut.advantages, ref_adv, rtol=1e-5, atol=1e-5)
    assert not np.allclose(cut.advantages, plain.advantages)


# ------------------------------------------------------- early stop
# A constant learning rate, so that the parameters do not depend on the
# number of updates the budget allows (the annealed schedule does).
STOP_BASE = PPOConfig(num_envs=4, num_steps=32, total_timesteps=4 * 32 * 12, update_epochs=2,
                      num_minibatches=2, lr=1e-3, anneal_lr=False)


def _first_reached(ret, eps, target, k, windows=1):
    """The update after which training stops: the newest whole updates
    holding >= k finished episodes first have mean return >= target, then
    ``windows - 1`` fresh windows (whole updates after it, until they hold >= k
    episodes) do too; a fresh window that misses starts over (None: never)."""
    passed = fresh_n = fresh_total = 0
    for u in range(len(ret)):
        if passed:
            fresh_n, fresh_total = fresh_n + eps[u], fresh_total + ret[u] * eps[u]
            if fresh_n >= k:
                passed = passed + 1 if fresh_total >= target * fresh_n else 0
                fresh_n = fresh_total = 0
        else:
            n = total = 0
            for j in range(u, max(u - k, -1), -1):
                if n >= k:
                    break
                n, total = n + eps[j], total + ret[j] * eps[j]
            passed = int(n >= k and total >= target * n)
        if passed >= windows:
            return u
    return None


@pytest.fixture(scope="module")
def early_target(cartpole):
    """(env, params, net, key, the full run, its metrics in numpy, a target
    the run crosses early: the mean return of its first updates' episodes)."""
    env, params = cartpole
    net, key = ActorCritic(2, hidden=16), jax.random.PRNGKey(0)
    full = jax.jit(make_train(STOP_BASE, env, params, net))(key)
    m = jax.tree.map(np.asarray, full.metrics)
    target = float((m["mean_return"][:3] * m["episodes"][:3]).sum() / m["episodes"][:3].sum())
    return env, params, net, key, full, m, target


def test_stop_return_ends_training_once_the_recent_episodes_reach_it(early_target):
    env, params, net, key, full, m, target = early_target
    u = _first_reached(m["mean_return"], m["episodes"], target, 8)
    assert u is not None and u < STOP_BASE.num_updates - 2
    cfg = dataclasses.replace(STOP_BASE, stop_return=target, stop_episodes=8)
    train = jax.jit(make_train(cfg, env, params, net))  # compiled once, run on three keys
    stop = train(key)
    s = jax.tree.map(np.asarray, stop.metrics)
    # Up to the stop the run is the full one; after it nothing runs.
    for name in ("mean_return", "episodes", "total_loss", "base_steps"):
        np.testing.assert_allclose(s[name][: u + 1], m[name][: u + 1], rtol=1e-5)
    np.testing.assert_array_equal(s["stopped"], np.arange(STOP_BASE.num_updates) > u)
    assert (s["base_steps"][u + 1:] == 0).all() and (s["episodes"][u + 1:] == 0).all()
    np.testing.assert_array_equal(s["env_steps"], STOP_BASE.batch_size * np.minimum(
        np.arange(1, STOP_BASE.num_updates + 1), u + 1))
    assert int(stop.total_env_steps) == (u + 1) * STOP_BASE.batch_size and bool(stop.finite)
    # The parameters are those at the stop: a budget twice as long ends on the same ones.
    longer = dataclasses.replace(cfg, total_timesteps=2 * cfg.total_timesteps)
    again = jax.jit(make_train(longer, env, params, net))(key)
    _close(again.params, stop.params)
    assert int(again.total_env_steps) == int(stop.total_env_steps)
    # vmap over keys equals one run per key (a skipped update under vmap is a select).
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    batched = jax.jit(jax.vmap(make_train(cfg, env, params, net)))(keys)
    for i in range(2):
        one = train(keys[i])
        _close(jax.tree.map(lambda x: x[i], batched.params), one.params)
        np.testing.assert_array_equal(np.asarray(batched.metrics["stopped"][i]), np.asarray(one.metrics["stopped"]))


def test_stop_windows_wait_for_fresh_windows_that_reach_it_too(early_target):
    env, params, net, key, full, m, target = early_target
    once = _first_reached(m["mean_return"], m["episodes"], target, 8)
    u = _first_reached(m["mean_return"], m["episodes"], target, 8, windows=2)
    # The second window needs updates of its own: the stop comes later.
    assert once is not None and u is not None and once < u < STOP_BASE.num_updates - 1
    cfg = dataclasses.replace(STOP_BASE, stop_return=target, stop_episodes=8, stop_windows=2)
    stop = jax.jit(make_train(cfg, env, params, net))(key)
    s = jax.tree.map(np.asarray, stop.metrics)
    np.testing.assert_allclose(s["mean_return"][: u + 1], m["mean_return"][: u + 1], rtol=1e-5)
    np.testing.assert_array_equal(s["stopped"], np.arange(STOP_BASE.num_updates) > u)
    assert int(stop.total_env_steps) == (u + 1) * STOP_BASE.batch_size
    # More windows in a row than the budget holds never stop the run.
    never = jax.jit(make_train(dataclasses.replace(cfg, stop_windows=STOP_BASE.num_updates), env, params, net))(key)
    assert not np.asarray(never.metrics["stopped"]).any()
    _close(never.params, full.params)


def test_an_unreached_stop_return_trains_the_whole_budget(cartpole):
    env, params = cartpole
    net, key = ActorCritic(2, hidden=16), jax.random.PRNGKey(1)
    full = jax.jit(make_train(STOP_BASE, env, params, net))(key)
    never = jax.jit(make_train(dataclasses.replace(STOP_BASE, stop_return=1e6), env, params, net))(key)
    _close(never.params, full.params)
    assert not np.asarray(never.metrics["stopped"]).any()
    assert int(never.total_env_steps) == int(full.total_env_steps) == STOP_BASE.num_updates * STOP_BASE.batch_size
    assert "stopped" not in full.metrics


def test_runs_that_race_all_stop_where_the_first_passes(early_target):
    env, params, net, _, _, _, target = early_target
    cfg = dataclasses.replace(STOP_BASE, stop_return=target, stop_episodes=8)
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    # Each run alone, without a stop: where it would pass the stop test.
    solo = jax.jit(jax.vmap(make_train(STOP_BASE, env, params, net)))(keys)
    ms = jax.tree.map(np.asarray, solo.metrics)
    alone = [_first_reached(ms["mean_return"][i], ms["episodes"][i], target, 8) for i in range(3)]
    alone = [STOP_BASE.num_updates if u is None else u for u in alone]
    first = min(alone)
    assert first < STOP_BASE.num_updates - 1 and len(set(alone)) > 1, alone
    race = jax.jit(jax.vmap(make_train(cfg, env, params, net, race_axis="race"), axis_name="race"))(keys)
    r = jax.tree.map(np.asarray, race.metrics)
    for i in range(3):
        # Up to the winner's update each run is its own run; after it nothing runs.
        np.testing.assert_allclose(r["mean_return"][i, : first + 1], ms["mean_return"][i, : first + 1], rtol=1e-5)
        np.testing.assert_array_equal(r["stopped"][i], np.arange(STOP_BASE.num_updates) > first)
        np.testing.assert_array_equal(r["won"][i], (np.arange(STOP_BASE.num_updates) == first) & (alone[i] == first))
    assert int(r["base_steps"].sum()) == 3 * (first + 1) * STOP_BASE.batch_size
    # Without the race each run stops at its own update.
    own = jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(cfg, env, params, net)))(keys).metrics)
    for i in range(3):
        assert int((~own["stopped"][i]).sum()) == min(alone[i] + 1, STOP_BASE.num_updates)
    with pytest.raises(ValueError, match="race_axis needs stop_return"):
        make_train(STOP_BASE, env, params, net, race_axis="race")


# ------------------------------------------------------------ NaN checks
def test_nonfinite_loss_flagged_and_named(small):
    _, one, batch = small
    good = one(jax.random.PRNGKey(0), _hps())
    check_finite(good, "option_0")  # no error
    assert int(good.first_nonfinite_update) == -1 and int(good.invalid_hparams) == 0
    bad = one(jax.random.PRNGKey(0), _hps(lr=float("nan")))
    assert not bool(bad.finite)
    # The first minibatch step of update 0 writes NaN into the params.
    assert int(bad.first_nonfinite_update) == 0
    assert not np.asarray(bad.metrics["finite"]).any()
    # A non-finite loss from in-range hparams (e.g. the env's rewards).
    blown = good.replace(finite=jnp.bool_(False), first_nonfinite_update=jnp.int32(4))
    with pytest.raises(NonFiniteLossError, match="block_push_3.*update 4"):
        check_finite(blown, "block_push_3")
    # Vmapped outputs name the failing run.
    hps = PPOHParams.stack([_hps(), _hps(), _hps()])
    both = batch(jax.random.split(jax.random.PRNGKey(0), 3), hps)
    both = both.replace(finite=jnp.asarray([True, False, True]), first_nonfinite_update=jnp.asarray([-1, 2, -1]))
    with pytest.raises(NonFiniteLossError, match=r"opt: .*1 of 3 runs: run \(1,\) at update 2"):
        check_finite(both, "opt")
    with pytest.raises(TypeError, match="learner output"):
        check_finite({"finite": True}, "x")


def test_traced_hparams_out_of_range_are_named(small, cartpole):
    train, one, batch = small
    # Given concretely: refused before any work.
    with pytest.raises(ValueError, match=r"lr \(must be finite and >= 0\).*lr=-1"):
        train(jax.random.PRNGKey(0), _hps(lr=-1.0))
    # Traced (a sweep): trained, flagged per run, and named by check_finite.
    hps = PPOHParams.stack([_hps(), _hps(gamma=5.0), _hps(lr=float("nan"), clip_eps=-0.1)])
    out = batch(jax.random.split(jax.random.PRNGKey(0), 3), hps)
    assert np.asarray(out.invalid_hparams).tolist()[0] == 0
    with pytest.raises(ValueError, match=r"run \(1,\): gamma \(must be finite and >= 0 and <= 1\); "
                                         r"run \(2,\): lr .*, clip_eps"):
        check_finite(out, "sweep")
    # lr = 0 is a sweep's control run, not an error.
    check_finite(one(jax.random.PRNGKey(0), _hps(lr=0.0)), "control")


# ---------------------------------------------------------- bad input
def test_config_validation():
    with pytest.raises(ValueError, match="num_minibatches"):
        PPOConfig(num_envs=3, num_steps=5, num_minibatches=4, total_timesteps=100)
    with pytest.raises(ValueError, match="total_timesteps"):
        PPOConfig(num_envs=4, num_steps=128, total_timesteps=100)
    with pytest.raises(ValueError, match="num_envs"):
        PPOConfig(num_envs=0)
    with pytest.raises(ValueError, match="gamma"):
        PPOConfig(gamma=1.5)
    with pytest.raises(ValueError, match="stop_return"):
        PPOConfig(stop_return=float("nan"))
    with pytest.raises(ValueError, match="stop_episodes"):
        PPOConfig(stop_return=0.9, stop_episodes=0)
    with pytest.raises(ValueError, match="stop_windows"):
        PPOConfig(stop_return=0.9, stop_windows=0)


def test_bad_inputs_rejected(cartpole):
    env, params = cartpole
    with pytest.raises(TypeError, match="PPOConfig"):
        make_train({"num_envs": 2}, env, params, ActorCritic(2))
    with pytest.raises(TypeError, match="flax module"):
        make_train(SMALL, env, params, lambda p, x: x)
    train = make_train(SMALL, env, params, ActorCritic(2))
    with pytest.raises(ValueError, match="unknown PPO hparams"):
        train(jax.random.PRNGKey(0), {"learning_rate": 1e-3})

    class NoValue(nn.Module):
        @nn.compact
        def __call__(self, x):
            return nn.Dense(2)(x), nn.Dense(2)(x)

    with pytest.raises(ValueError, match="value"):
        make_train(SMALL, env, params, NoValue())(jax.random.PRNGKey(0))
