"""Hypothesis evaluation (Sec. III.C, Eq. 8): causal test and learn_option_set.

Budgets are tiny: these tests check shapes, accounting, determinism and error
paths, not learning quality (tests/test_learning.py, slow, does that).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from hypejax import evaluation as ev
from hypejax import perception as pe
from hypejax import hierarchy as H
from hypejax import option_env as oe
from hypejax import rollouts
from hypejax.networks import ESOptionMLP
from hypejax.ppo import NonFiniteLossError, PPOConfig
from hypejax.es_policy import ESConfig
from hypejax.proposal import ProposalConfig, make_hypotheses, propose

GRIPPER = make_hypotheses([[0, 0], [-3, 0], [3, 0]], 0.5)

TINY = ev.EvaluationConfig(
    learner="ppo",
    ppo=PPOConfig(num_envs=2, num_steps=16, total_timesteps=64, update_epochs=1, num_minibatches=2),
    option_env=oe.OptionEnvConfig(switch_every=5, use_changepoint=False),
    eval_envs=2, eval_steps=16, network="mlp", mlp_hidden=(8,), name="gripper",
)


@pytest.fixture(scope="module")
def pusher():
    return envs.make("Pusher")


@pytest.fixture(scope="module")
def tiny_result(pusher):
    env, params = pusher
    return ev.learn_option_set(
        jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
        pe.state_slice(0), GRIPPER, TINY,
    )


# ------------------------------------------------------------------ causal test
def test_causal_test_hand_made_numbers():
    res = ev.causal_test([0.9, 0.30, 0.25, np.nan], [0.2, 0.25, 0.25, 0.1], 0.05)
    np.testing.assert_allclose(res.diff[:3], [0.7, 0.05, 0.0], atol=1e-6)
    assert res.passed.tolist() == [True, True, False, False]  # >= is inclusive; NaN fails
    assert bool(res.confirmed)
    none = ev.causal_test([0.1, 0.2], [0.1, 0.3], 0.01)
    assert none.passed.tolist() == [False, False] and not bool(none.confirmed)


def test_causal_test_jit_equals_eager():
    a, b = jnp.array([0.5, 0.1, 0.3]), jnp.array([0.2, 0.2, 0.29])
    eager = ev.causal_test(a, b, 0.02)
    jitted = jax.jit(ev.causal_test)(a, b, 0.02)
    for x, y in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# XLA on the CPU flushes subnormal floats to zero, numpy does not: a subnormal
# threshold would compare differently in the two (and means nothing as eps).
@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-10, 10, width=32, allow_subnormal=False), min_size=1, max_size=8),
    st.floats(-1, 1, width=32, allow_subnormal=False),
    st.floats(-1, 1, width=32, allow_subnormal=False),
)
def test_causal_test_invariants(learned, shift, eps):
    learned = np.asarray(learned, np.float32)
    random = learned - np.float32(shift)
    res = ev.causal_test(learned, random, eps)
    assert res.passed.shape == learned.shape
    np.testing.assert_array_equal(np.asarray(res.passed), np.asarray(res.diff) >= np.float32(eps))
    assert bool(res.confirmed) == bool(np.asarray(res.passed).any())
    # Raising the threshold never confirms more options.
    higher = ev.causal_test(learned, random, eps + 0.5)
    assert int(higher.passed.sum()) <= int(res.passed.sum())


def test_causal_test_bad_shapes():
    with pytest.raises(ValueError, match="shape"):
        ev.causal_test([0.1, 0.2], [0.1], 0.0)
    with pytest.raises(ValueError, match="scalar"):
        ev.causal_test([0.1], [0.1], [0.0, 1.0])


def test_config_errors():
    with pytest.raises(ValueError, match="learner"):
        ev.EvaluationConfig(learner="dqn")
    with pytest.raises(ValueError, match="network"):
        ev.EvaluationConfig(network="cnn")
    with pytest.raises(ValueError, match="eval_steps"):
        ev.EvaluationConfig(eval_steps=0)
    with pytest.raises(TypeError, match="PPOConfig"):
        ev.EvaluationConfig(ppo={"lr": 1.0})


# ------------------------------------------------------------------ learn_option_set
def test_learn_option_set_shapes_and_frames(tiny_result):
    res = tiny_result
    K = GRIPPER.num
    for name in ("learned", "random", "diff", "passed"):
        assert getattr(res.causal, name).shape == (K,)
    assert res.hit_learned.shape == (K,) and res.hit_random.shape == (K,)
    assert res.train_frames == TINY.ppo.num_updates * TINY.ppo.batch_size
    assert res.eval_frames == 2 * TINY.eval_envs * TINY.eval_steps
    assert res.frames == res.train_frames + res.eval_frames
    assert res.metrics["total_loss"].shape == (TINY.ppo.num_updates,)
    # Rewards are 0-1 per step (Eq. 6), so the per-step means are rates.
    for x in (res.causal.learned, res.causal.random, res.hit_learned, res.hit_random):
        assert np.all((np.asarray(x) >= 0) & (np.asarray(x) <= 1))
    assert res.trained.num_options == K and res.trained.name == "gripper"
    n_pass = int(np.asarray(res.causal.passed).sum())
    if n_pass:
        assert res.option_set.num_options == n_pass and res.reason == ""
        kept = np.asarray(GRIPPER.means)[np.asarray(res.causal.passed)]
        np.testing.assert_array_equal(np.asarray(res.option_set.hypotheses.means), kept)
    else:
        assert res.option_set is None and "causal test" in res.reason


def test_learn_option_set_deterministic(pusher, tiny_result):
    env, params = pusher
    again = ev.learn_option_set(
        jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
        pe.state_slice(0), GRIPPER, TINY,
    )
    for x, y in zip(jax.tree.leaves(tiny_result.causal), jax.tree.leaves(again.causal)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree.leaves(tiny_result.trained.params), jax.tree.leaves(again.trained.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_configs_that_differ_only_around_the_programs_share_them(pusher, tiny_result):
    """The causal test's eps, the retry rounds, the name and the seeds do not
    change what is compiled: such a config reuses the programs, and with no
    head left to retry gives the same result."""
    env, params = pusher
    args = (jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(), pe.state_slice(0), GRIPPER)
    before = ev._programs.cache_info()
    # Without the causal test every head passes, so no retry round runs.
    other = ev.learn_option_set(*args, dataclasses.replace(TINY, causal_test=False, eps_causal=0.5, retry_failed=2,
                                                           name="other"))
    after = ev._programs.cache_info()
    assert after.misses == before.misses and after.hits == before.hits + 1
    assert bool(np.asarray(other.causal.passed).all()) and other.ladder == ()
    np.testing.assert_array_equal(np.asarray(other.causal.learned), np.asarray(tiny_result.causal.learned))
    for a, b in zip(jax.tree.leaves(other.trained.params), jax.tree.leaves(tiny_result.trained.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A field the programs read keys a program of its own.
    assert ev._program_config(dataclasses.replace(TINY, eval_steps=17)) != ev._program_config(TINY)


def test_scaled_multiplies_every_training_budget_and_nothing_else():
    ladder = (ev.PolicyClass("controlled", 0, 1000), ev.PolicyClass(None, 8, 3000))
    es = ev.EvaluationConfig(learner="es", es=ESConfig(max_frames=500), es_ladder=ladder)
    big = es.scaled(2.0)
    assert big.es.max_frames == 1000 and [r.max_frames for r in big.es_ladder] == [2000, 6000]
    assert big.ppo.total_timesteps == 2 * es.ppo.total_timesteps
    assert dataclasses.replace(big, es=es.es, es_ladder=es.es_ladder, ppo=es.ppo) == es
    unbounded = ev.EvaluationConfig(learner="es", es=ESConfig(num_generations=30, max_frames=0))
    assert unbounded.scaled(3.0).es.num_generations == 90 and unbounded.scaled(3.0).es.max_frames == 0
    brax = ev.EvaluationConfig(learner="brax-ars", es=ESConfig(hidden=0), brax=(("step_size", 0.01),))
    args = ev.brax_arguments(brax.scaled(1.5))
    assert args["num_timesteps"] == 30_000 and args["step_size"] == 0.01
    assert TINY.scaled(2.0).eval_steps == TINY.eval_steps and TINY.scaled(2.0).ppo.total_timesteps == 128
    with pytest.raises(ValueError, match="factor"):
        TINY.scaled(0.0)


def test_seeds_learn_independent_runs_charge_them_all_and_keep_the_best(pusher, tiny_result):
    env, params = pusher
    cfg = dataclasses.replace(TINY, seeds=3)
    args = (env, params, H.hierarchy(5), pe.primitive_actions(), pe.state_slice(0), GRIPPER, cfg)
    res = ev.learn_option_set(jax.random.key(0), *args)
    assert tiny_result.seed_scores == ()
    # Every run's training, every run's selection episodes, then the causal test of the kept one.
    assert res.train_frames == 3 * TINY.ppo.num_updates * TINY.ppo.batch_size
    assert res.eval_frames == (3 + 2) * TINY.eval_envs * TINY.eval_steps
    assert len(res.seed_scores) == 3 and res.seed_kept == int(np.argmax(res.seed_scores))
    assert res.metrics["total_loss"].shape == (TINY.ppo.num_updates,)
    again = ev.learn_option_set(jax.random.key(0), *args)
    assert again.seed_scores == res.seed_scores
    for x, y in zip(jax.tree.leaves(res.trained.params), jax.tree.leaves(again.trained.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="seeds"):
        dataclasses.replace(TINY, seeds=0)
    with pytest.raises(ValueError, match="seeds"):
        ev.EvaluationConfig(learner="es", seeds=2)


def test_raced_runs_keep_the_first_to_pass_and_charge_only_the_steps_run(pusher):
    env, params = pusher
    params = params.replace(max_steps_in_episode=8)  # episodes that finish within an update
    ppo = dataclasses.replace(TINY.ppo, total_timesteps=4 * TINY.ppo.batch_size, stop_episodes=1)
    args = (env, params, H.hierarchy(5), pe.primitive_actions(), pe.state_slice(0), GRIPPER)
    # A return every run reaches: all pass at the same update, the lowest index wins, no selection episodes.
    easy = dataclasses.replace(TINY, seeds=3, race=True, ppo=dataclasses.replace(ppo, stop_return=-1.0))
    res = ev.learn_option_set(jax.random.key(0), *args, easy)
    at = np.asarray(res.seed_scores)
    assert res.seed_won and res.seed_kept == 0 and (at == at[0]).all() and at[0] < ppo.num_updates - 1
    assert res.train_frames == 3 * (int(at[0]) + 1) * ppo.batch_size
    assert res.eval_frames == 2 * TINY.eval_envs * TINY.eval_steps
    assert res.metrics["stopped"].shape == (ppo.num_updates,) and res.metrics["stopped"][-1]
    # One nobody reaches: the best on the selection episodes, as for seeds without a race.
    never = dataclasses.replace(easy, ppo=dataclasses.replace(ppo, stop_return=1e6))
    lost = ev.learn_option_set(jax.random.key(0), *args, never)
    plain = ev.learn_option_set(jax.random.key(0), *args, dataclasses.replace(never, race=False))
    assert not lost.seed_won and lost.seed_scores == plain.seed_scores and lost.seed_kept == plain.seed_kept
    assert lost.frames == plain.frames == (3 * ppo.num_updates * ppo.batch_size
                                           + (3 + 2) * TINY.eval_envs * TINY.eval_steps)
    for bad in (dict(seeds=1, ppo=easy.ppo), dict(seeds=2, ppo=ppo)):
        with pytest.raises(ValueError, match="race"):
            dataclasses.replace(TINY, race=True, **bad)


def test_retry_failed_relearns_exactly_the_failed_heads(pusher):
    env, params = pusher
    # 96 training steps: some option fails here, and a third of them is one PPO rollout.
    t96 = dataclasses.replace(TINY, ppo=dataclasses.replace(TINY.ppo, total_timesteps=96))
    args = (env, params, H.hierarchy(5), pe.primitive_actions(), pe.state_slice(0))
    base = ev.learn_option_set(jax.random.key(0), *args, GRIPPER, t96)
    failed = np.flatnonzero(~np.asarray(base.causal.passed))
    assert failed.size
    res = ev.learn_option_set(jax.random.key(0), *args, GRIPPER, dataclasses.replace(t96, retry_failed=1))
    # The failed hypotheses alone, on their share of the budget, with the retry's key.
    alone = ev.learn_option_set(jax.random.fold_in(jax.random.key(0), 1), *args, GRIPPER.take(failed),
                                t96.scaled(failed.size / 3))
    ok = np.setdiff1d(np.arange(3), failed)
    for a, b, c in zip(jax.tree.leaves(res.trained.params), jax.tree.leaves(base.trained.params),
                       jax.tree.leaves(alone.trained.params)):
        np.testing.assert_array_equal(np.asarray(a)[ok], np.asarray(b)[ok])
        np.testing.assert_array_equal(np.asarray(a)[failed], np.asarray(c))
    np.testing.assert_array_equal(np.asarray(res.causal.learned)[failed], np.asarray(alone.causal.learned))
    np.testing.assert_array_equal(np.asarray(res.causal.passed)[ok], np.asarray(base.causal.passed)[ok])
    assert res.frames == base.frames + alone.frames
    assert dict(res.ladder[-1])["retried"] == tuple(int(i) for i in failed)
    # A second round retries what still fails after the first, on the round's own key.
    res2 = ev.learn_option_set(jax.random.key(0), *args, GRIPPER, dataclasses.replace(t96, retry_failed=2))
    still = np.flatnonzero(~np.asarray(res.causal.passed))
    if still.size:
        alone2 = ev.learn_option_set(jax.random.fold_in(jax.random.key(0), 2), *args, GRIPPER.take(still),
                                     t96.scaled(still.size / 3))
        assert len(res2.ladder) == 2 and dict(res2.ladder[1])["retried"] == tuple(int(i) for i in still)
        assert res2.frames == res.frames + alone2.frames
        np.testing.assert_array_equal(np.asarray(res2.causal.learned)[still], np.asarray(alone2.causal.learned))
    else:  # nothing left to retry: the second round does not run
        assert len(res2.ladder) == len(res.ladder) <= 1 and res2.frames == res.frames
    with pytest.raises(ValueError, match="retry_failed"):
        dataclasses.replace(TINY, retry_failed=-1)


def test_weak_options_are_passing_heads_far_below_their_siblings():
    res = ev.causal_test([0.25, 0.03, 0.23, 0.01, 0.12], [0.0] * 5, 0.02)  # head 3 fails Eq. 8
    assert res.passed.tolist() == [True, True, True, False, True]
    # median margin of the passing heads: 0.175; half of it 0.0875
    assert ev.weak_options(res, 0.5).tolist() == [1]
    assert ev.weak_options(res, 0.9).tolist() == [1, 4]
    assert ev.weak_options(res, 0.0).size == 0
    lone = ev.causal_test([0.5, 0.0], [0.0, 0.0], 0.02)
    assert ev.weak_options(lone, 0.9).size == 0  # one passing head: no siblings


def test_retry_weak_learns_weak_heads_again_and_keeps_a_retry_only_where_it_measures_higher(pusher):
    env, params = pusher
    # Every head passes (no Eq. 8): only the weak rule acts. 96 steps: a third of them is one PPO rollout.
    base_cfg = dataclasses.replace(TINY, causal_test=False, ppo=dataclasses.replace(TINY.ppo, total_timesteps=96))
    args = (env, params, H.hierarchy(5), pe.primitive_actions(), pe.state_slice(0))
    base = ev.learn_option_set(jax.random.key(0), *args, GRIPPER, base_cfg)
    weak = ev.weak_options(base.causal, 0.99)
    assert weak.size and weak.size < 3  # below 0.99 x the median: at least the lowest, never the highest
    res = ev.learn_option_set(jax.random.key(0), *args, GRIPPER,
                              dataclasses.replace(base_cfg, retry_failed=1, retry_weak=0.99))
    alone = ev.learn_option_set(jax.random.fold_in(jax.random.key(0), 1), *args, GRIPPER.take(weak),
                                base_cfg.scaled(weak.size / 3))
    better = np.asarray(alone.causal.diff) > np.asarray(base.causal.diff)[weak]
    for a, b, c in zip(jax.tree.leaves(res.trained.params), jax.tree.leaves(base.trained.params),
                       jax.tree.leaves(alone.trained.params)):
        a, b, c = np.asarray(a), np.asarray(b), np.asarray(c)
        np.testing.assert_array_equal(np.delete(a, weak, 0), np.delete(b, weak, 0))
        for j, i in enumerate(weak):
            np.testing.assert_array_equal(a[i], c[j] if better[j] else b[i])
    want = np.where(better, np.asarray(alone.causal.diff), np.asarray(base.causal.diff)[weak])
    np.testing.assert_allclose(np.asarray(res.causal.diff)[weak], want, rtol=1e-6)
    assert res.frames == base.frames + alone.frames  # the retry is charged whether or not it is kept
    entry = dict(res.ladder[-1])
    assert entry["retried"] == entry["weak"] == tuple(int(i) for i in weak)
    assert entry["kept"] == tuple(int(i) for i in weak[better])
    with pytest.raises(ValueError, match="needs retry_failed"):
        dataclasses.replace(TINY, retry_weak=0.5)
    for bad in (-0.1, 1.0, True):
        with pytest.raises(ValueError, match="retry_weak"):
            dataclasses.replace(TINY, retry_failed=1, retry_weak=bad)


def test_purity_is_the_share_of_an_options_effects_that_are_its_own():
    cross = np.array([[0.30, 0.00, 0.10],   # 3/4 of head 0's effects are its own
                      [0.05, 0.15, 0.00],
                      [0.00, 0.00, 0.00],   # causes nothing: nothing of another's either
                      ])
    np.testing.assert_allclose(ev.purity(cross), [0.75, 0.75, 1.0])
    assert np.isnan(ev.purity(np.array([[np.nan, np.nan], [0.1, 0.1]]))[0])  # a row not measured
    with pytest.raises(ValueError, match="shape"):
        ev.purity(np.zeros((2, 3)))


def test_measure_cross_holds_every_hypothesis_effect_under_each_option(pusher):
    """cross[k, j]: B_j's rate while k is active; its diagonal is hit. Under
    the random policy (it ignores k) every row estimates the same rates."""
    env, params = pusher
    hyps = make_hypotheses([[0, 0], [-3, 0], [3, 0], [0, -3], [0, 3]], 0.5)
    op = oe.OptionEnvParams(base=params, hierarchy=H.hierarchy(5), source=pe.primitive_actions(),
                           target=pe.state_slice(0), hypotheses=hyps)
    oenv = oe.OptionEnv(env, op, oe.OptionEnvConfig(switch_every=50, use_changepoint=False))
    r, hit, cross = jax.jit(lambda k: ev.measure_options(k, oenv, op, None, None, 10, 200, return_cross=True))(
        jax.random.key(2))
    cross = np.asarray(cross)
    assert cross.shape == (5, 5)
    np.testing.assert_allclose(np.diag(cross), np.asarray(hit), rtol=1e-6)
    # Each step's displacement matches at most one of these disjoint hypotheses, so a row sums to <= 1;
    # a random action moves the gripper one of four ways (or not, or into a wall).
    assert np.all(cross.sum(axis=1) <= 1.0 + 1e-6)
    np.testing.assert_allclose(cross[:, 1:], 0.2, atol=0.06)
    r2, hit2 = ev.measure_options(jax.random.key(2), oenv, op, None, None, 10, 200)
    np.testing.assert_array_equal(np.asarray(r2), np.asarray(r))  # the extra output changes nothing else


def test_evaluation_reports_each_heads_purity_and_none_for_a_retried_one(pusher, tiny_result):
    """The causal test's cross matrix under the learned policy, its purity in
    the summary; a head learned again by retry_failed has no row (its retry
    measured only the retried hypotheses)."""
    env, params = pusher
    res = tiny_result
    cross = np.asarray(res.hit_cross)
    assert cross.shape == (3, 3)
    np.testing.assert_allclose(np.diag(cross), np.asarray(res.hit_learned), rtol=1e-6)
    assert res.summary()["purity"] == ev.purity(cross).round(4).tolist()
    failed = np.flatnonzero(~np.asarray(res.causal.passed))
    assert failed.size
    again = ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                                pe.state_slice(0), GRIPPER, dataclasses.replace(TINY, retry_failed=1))
    ok = np.setdiff1d(np.arange(3), failed)
    np.testing.assert_array_equal(np.asarray(again.hit_cross)[ok], cross[ok])
    pur = again.summary()["purity"]
    assert all(pur[i] is None for i in failed) and [pur[i] for i in ok] == ev.purity(cross)[ok].round(4).tolist()


def test_subset_keeps_heads_and_adds_to_hierarchy(tiny_result):
    trained = tiny_result.trained
    sub = H.subset(trained, np.array([False, True, True]))
    assert sub.num_options == 2
    h = H.hierarchy(5).add(sub)
    env, params = envs.make("Pusher")
    obs, _ = env.reset(jax.random.key(3), params)
    src, tar = jnp.zeros(2), obs[:2]
    # Head j of the subset is head idx[j] of the full set.
    logits = jax.jit(lambda s, j: s.logits(j, src, tar, src, tar))
    for j, k in enumerate([1, 2]):
        np.testing.assert_allclose(
            np.asarray(logits(sub, jnp.int32(j))), np.asarray(logits(trained, jnp.int32(k))), rtol=1e-6
        )
    assert h.depth == 1 and H.subset(trained, np.zeros(3, bool)) is None


@pytest.mark.slow  # its own compile (~15 s)
def test_measure_random_is_uniform_rate(pusher):
    """A random policy over 5 primitives moves the gripper up on ~1/5 of steps."""
    env, params = pusher
    hyps = make_hypotheses([[-3, 0]], 0.5)
    op = oe.OptionEnvParams(base=params, hierarchy=H.hierarchy(5), source=pe.primitive_actions(),
                           target=pe.state_slice(0), hypotheses=hyps)
    oenv = oe.OptionEnv(env, op, oe.OptionEnvConfig(use_changepoint=False))
    r, hit = jax.jit(lambda k: ev.measure_options(k, oenv, op, None, None, 8, 100))(jax.random.key(1))
    assert r.shape == (1,) and 0.12 < float(r[0]) < 0.26
    np.testing.assert_allclose(np.asarray(r), np.asarray(hit))


def test_measure_gives_every_option_the_same_number_of_steps(pusher):
    """Options are measured in a stratified order (copy i, segment j: option
    (i + j) mod K), so none is left unmeasured by chance."""
    env, params = pusher
    hyps = make_hypotheses([[-3, 0], [3, 0], [0, -3], [0, 3]], 0.9)
    op = oe.OptionEnvParams(base=params, hierarchy=H.hierarchy(5), source=pe.primitive_actions(),
                           target=pe.state_slice(0), hypotheses=hyps)
    cfg = oe.OptionEnvConfig(switch_every=50)
    oenv = oe.OptionEnv(env, op, cfg)
    for seed in range(3):
        r, hit, ext, steps = ev.measure_options(jax.random.key(seed), oenv, op, None, None, 4, 100,
                                                return_extrinsic=True)
        np.testing.assert_array_equal(np.asarray(steps), [100.0] * 4)


def test_nan_learner_raises_naming_option_set(pusher, tiny_result):
    """A poisoned (NaN) initialisation makes the PPO losses NaN."""
    env, params = pusher
    bad = dataclasses.replace(TINY, name="poisoned-gripper")
    poisoned = jax.tree.map(lambda p: p * jnp.nan, tiny_result.trained.params)
    with pytest.raises(NonFiniteLossError, match="poisoned-gripper"):
        ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                            pe.state_slice(0), GRIPPER, bad, init_params=poisoned)


def test_no_correlated_interactions_no_option_set(pusher):
    env, params = pusher
    T = 50
    target = np.stack([np.arange(T, dtype=float), np.zeros(T)], 1)
    hyps = propose(None, target, np.zeros(T, bool), np.ones(T, bool), ProposalConfig())
    assert hyps.num == 0
    res = ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                              pe.state_slice(0), hyps, TINY)
    assert res.option_set is None and res.trained is None and res.frames == 0
    assert "gripper" in res.reason and "no correlated interactions" in res.reason
    assert res.causal.passed.shape == (0,) and not bool(res.causal.confirmed)


@pytest.mark.slow  # one CMA-ES compile: ~40 s on a loaded 2-core machine
def test_es_learner_tiny(pusher):
    env, params = pusher
    cfg = dataclasses.replace(
        TINY, learner="es",
        es=ESConfig(population_size=4, num_generations=2, episodes_per_candidate=1,
                    episode_length=8, hidden=4),
    )
    hyps = make_hypotheses([[-3, 0], [3, 0]], 0.5)
    res = ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                              pe.state_slice(0), hyps, cfg)
    # K searches, (population + mean) x episodes x length steps per generation.
    assert res.train_frames == 2 * 2 * (4 + 1) * 1 * 8
    assert res.metrics["best_fitness"].shape == (2, 2)
    assert res.trained.num_options == 2


def test_bad_inputs(pusher):
    env, params = pusher
    with pytest.raises(TypeError, match="EvaluationConfig"):
        ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                            pe.state_slice(0), GRIPPER, {"learner": "ppo"})
    with pytest.raises(TypeError, match="Hypotheses"):
        ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                            pe.state_slice(0), np.zeros((2, 2)), TINY)


def test_es_option_mlp_inputs_select_feature_rows():
    from hypejax.networks import NUM_FEATURES

    full = ESOptionMLP(num_actions=3, hidden=5)
    sub = ESOptionMLP(num_actions=3, hidden=5, inputs=("relative", "target_velocity"))
    x = jax.random.normal(jax.random.key(0), (7, 2 * NUM_FEATURES))
    p = sub.init(jax.random.key(1), x[0])
    assert p["params"]["hidden"]["kernel"].shape == (4, 5)
    # Same weights on the picked columns (rows 2 and 4 of [5, 2]) == the sub-MLP.
    picked = x.reshape(7, NUM_FEATURES, 2)[:, [2, 4]].reshape(7, 4)
    small = ESOptionMLP(num_actions=3, hidden=5)
    np.testing.assert_allclose(sub.apply(p, x)[0], small.apply(p, picked)[0], rtol=1e-6)
    assert full.init(jax.random.key(1), x[0])["params"]["hidden"]["kernel"].shape == (10, 5)
    with pytest.raises(ValueError, match="expects 10 features"):
        sub.init(jax.random.key(1), jnp.zeros(6))


def test_es_config_fields_validated():
    with pytest.raises(ValueError, match="es_inputs"):
        ev.EvaluationConfig(es_inputs=("ball",))
    with pytest.raises(ValueError, match="es_inputs"):
        ev.EvaluationConfig(es_inputs=("relative", "relative"))
    with pytest.raises(ValueError, match="es_select"):
        ev.EvaluationConfig(es_select="median")


def test_episodes_of_held_options():
    # Empty hierarchies: the "options" are the primitive actions.
    env, params = envs.make("Breakout-state")
    h4 = H.hierarchy(4)
    ret, won = rollouts.episodes(env, params, jax.random.key(0), h4, 4, 400)
    assert ret.shape == won.shape == (4, 4)
    again, _ = rollouts.episodes(env, params, jax.random.key(0), h4, 4, 400)
    np.testing.assert_array_equal(ret, again)
    # Any block needs a step: returns stay <= the cap; a shorter cap scores less.
    short, _ = rollouts.episodes(env, params, jax.random.key(0), h4, 4, 30, random_policy=True)
    assert short.shape == (1, 4) and (short <= 30).all() and (ret <= 400).all()
    np.testing.assert_array_equal(won, ret > 0)
    np.testing.assert_allclose(rollouts.score_options(env, params, jax.random.key(0), h4, 4, 400),
                               ret.mean(axis=1), rtol=1e-6)
    penv, pparams = envs.make("Pusher")
    ret, won = rollouts.episodes(penv, pparams, jax.random.key(1), H.hierarchy(5), 8, None, random_policy=True)
    assert ret.shape == won.shape == (1, 8) and set(np.unique(ret)) <= {0.0, 1.0}
    np.testing.assert_array_equal(ret > 0, won)


# ------------------------------------------------------------------ Occam order
def test_feature_indices_name_rows_and_scalars():
    from hypejax.networks import SCALAR_NAMES, feature_indices

    assert feature_indices(("relative",)) == (4, 5)
    assert feature_indices(("relative.col", "source.row")) == (5, 0)
    assert len(SCALAR_NAMES) == 10 and SCALAR_NAMES[5] == "relative.col"
    with pytest.raises(ValueError, match="unknown feature"):
        feature_indices(("relative.z",))
    with pytest.raises(ValueError, match="distinct"):
        feature_indices(("relative", "relative.row"))
    # The scalar picks the same column as its row does.
    x = jnp.arange(10.0)
    sub = ESOptionMLP(num_actions=2, hidden=0, inputs=("relative.col",))
    p = sub.init(jax.random.key(0), x)
    assert p["params"]["out"]["kernel"].shape == (1, 2)  # linear: no hidden layer
    np.testing.assert_allclose(sub.apply(p, x)[0], x[5] * p["params"]["out"]["kernel"][0] + p["params"]["out"]["bias"])


def test_controlled_inputs_follow_the_source_options(tiny_result):
    h = H.hierarchy(5)
    assert ev.controlled_inputs(h) == ("relative",)
    oset = tiny_result.trained  # GRIPPER: moves along rows only
    assert ev.controlled_inputs(h.add(oset)) == ("relative.row",)
    cols = oset.replace(hypotheses=make_hypotheses([[0, 0], [0, -2], [0, 2]], 0.5))
    assert ev.controlled_inputs(h.add(cols)) == ("relative.col",)
    both = oset.replace(hypotheses=make_hypotheses([[0, 0], [3, 0], [0, 3]], 0.5))
    assert ev.controlled_inputs(h.add(both)) == ("relative",)


def test_policy_class_validated():
    with pytest.raises(ValueError, match="PolicyClass.inputs"):
        ev.PolicyClass(inputs=("ball",))
    with pytest.raises(ValueError, match="hidden"):
        ev.PolicyClass(hidden=-1)
    with pytest.raises(ValueError, match="max_frames"):
        ev.PolicyClass(max_frames=-1)
    with pytest.raises(TypeError, match="es_ladder"):
        ev.EvaluationConfig(es_ladder=({"hidden": 0},))
    with pytest.raises(ValueError, match="es_fitness"):
        ev.EvaluationConfig(es_fitness="blocks")


def _ladder_run(pusher, eps_causal):
    env, params = pusher
    test = {"causal_test": False} if eps_causal is None else {"eps_causal": eps_causal}
    cfg = dataclasses.replace(
        TINY, learner="es", **test, es_select="mean", es_fitness="margin",
        es=ESConfig(population_size=4, num_generations=4, episodes_per_candidate=1, episode_length=8),
        es_ladder=(ev.PolicyClass("controlled", 0, 30), ev.PolicyClass(None, 4, 30)),
    )
    hyps = make_hypotheses([[-3, 0], [3, 0]], 0.5)
    return ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                               pe.state_slice(0), hyps, cfg)


def test_occam_ladder_stops_at_the_simplest_class_that_passes(pusher):
    once = TINY.eval_envs * TINY.eval_steps
    passed = _ladder_run(pusher, None)  # every option passes (the causal test off)
    assert [dict(r)["hidden"] for r in passed.ladder] == [0]
    assert dict(passed.ladder[0])["inputs"] == ("relative",)  # primitive source: no learned motion
    # One search budget (a generation may overrun it), one learned and one random measurement.
    assert passed.eval_frames == 2 * once
    assert passed.frames == passed.train_frames + passed.eval_frames
    assert 30 <= passed.train_frames <= 2 * 2 * (4 + 1) * 8
    assert passed.trained.policy.policy.hidden == 0 and passed.option_set is not None

    failed = _ladder_run(pusher, 1e6)  # nothing passes: every class is tried, in order
    rungs = [dict(r) for r in failed.ladder]
    assert [r["hidden"] for r in rungs] == [0, 4]
    assert failed.train_frames == sum(r["train_frames"] for r in rungs)
    # The random policy is measured once for all classes.
    assert failed.eval_frames == 3 * once
    assert failed.option_set is None
    # On a tie (no class passed) the simplest is returned.
    assert failed.trained.policy.policy.hidden == 0
    assert failed.summary()["ladder"][1]["hidden"] == 4


def test_margin_fitness_weights_each_reward_by_its_distance_inside_eps_prox(pusher):
    env, params = pusher
    # Every step rewarded (B_k always true, no C factor, E within 100 px), so
    # the margin fitness is the margin itself: 1 - ||block - gripper|| / 100.
    hyps = make_hypotheses([[0.0, 0.0]], 100.0)
    ocfg = oe.OptionEnvConfig(switch_every=1000, eps_prox=100.0, use_changepoint=False)
    op = oe.OptionEnvParams(base=params, hierarchy=H.hierarchy(5), source=pe.state_slice(0),
                           target=pe.state_slice(2), hypotheses=hyps)
    oenv = oe.OptionEnv(env, op, ocfg)
    plain = ev._FixedOption(oenv, features_only=True)
    margin = ev._FixedOption(oenv, features_only=True, margin=True)
    fp = ev._FixedParams(op, jnp.int32(0))
    key = jax.random.key(0)
    _, s_p = plain.reset(key, fp)
    _, s_m = margin.reset(key, fp)
    for t in range(5):
        k = jax.random.fold_in(key, t)
        d = float(jnp.linalg.norm(s_m.base_obs[2:4] - s_m.base_obs[0:2]))
        _, s_p, r_p, *_ = plain.step(k, s_p, jnp.int32(t % 5), fp)
        _, s_m, r_m, *_ = margin.step(k, s_m, jnp.int32(t % 5), fp)
        assert float(r_p) == 1.0
        np.testing.assert_allclose(float(r_m), max(0.0, 1.0 - d / 100.0), rtol=1e-5)



def test_a_held_action_is_several_base_steps(pusher):
    """hold=3: one step of the option MDP is three base steps of the same
    action (the pusher is deterministic away from resets), rewards and hits
    summed; an episode that ends within a hold ends the step there."""
    env, params = envs.make("Pusher", max_steps_in_episode=7)
    hyps = make_hypotheses([[0, 3], [0, -3]], 0.5)
    op = oe.OptionEnvParams(base=params, hierarchy=H.hierarchy(5), source=pe.primitive_actions(),
                           target=pe.state_slice(0), hypotheses=hyps)
    one = oe.OptionEnv(env, op, oe.OptionEnvConfig(switch_every=1000, use_changepoint=False))
    three = oe.OptionEnv(env, op, oe.OptionEnvConfig(switch_every=1000, use_changepoint=False, hold=3))
    _, s1 = one.reset(jax.random.key(0), op)
    _, s3 = three.reset(jax.random.key(0), op)
    s3 = s3.replace(k=jnp.int32(0))
    s1 = s1.replace(k=jnp.int32(0))
    step1, step3 = jax.jit(one.step_env), jax.jit(three.step_env)
    rewards, hits, grip = [], [], []
    for t in range(6):
        s1, r, *_, info = step1(jax.random.key(t), s1, jnp.int32(4), op)  # right: option 0's +3 px
        rewards.append(float(r)), hits.append(np.asarray(info["hit_count"]))
        grip.append(np.asarray(s1.base_state.gripper))
    for t in range(2):
        s3, r, term, trunc, info = step3(jax.random.key(t), s3, jnp.int32(4), op)
        np.testing.assert_array_equal(np.asarray(s3.base_state.gripper), grip[3 * t + 2])
        assert float(r) == pytest.approx(sum(rewards[3 * t: 3 * t + 3]))
        np.testing.assert_allclose(np.asarray(info["hit_count"]), np.sum(hits[3 * t: 3 * t + 3], axis=0))
        assert int(info["env_steps"]) == 3 and not bool(trunc)
        assert int(s3.k_steps) == t + 1  # switch_every counts steps of the option MDP
    assert sum(rewards) > 0
    # Time 6 of a 7-step episode: the hold stops after one base step.
    s3, r, term, trunc, info = step3(jax.random.key(9), s3, jnp.int32(4), op)
    assert bool(trunc) and int(info["env_steps"]) == 1 and int(s3.time) == 7


def test_options_are_learned_holding_their_choices_as_they_run(pusher, tiny_result):
    """EvaluationConfig.duration sets the option MDP's hold: frames are charged
    per base step, and the returned options hold as long."""
    env, params = pusher
    res = ev.learn_option_set(jax.random.key(0), env, params, H.hierarchy(5), pe.primitive_actions(),
                              pe.state_slice(0), GRIPPER, dataclasses.replace(TINY, duration=2))
    assert res.train_frames == 2 * tiny_result.train_frames
    assert res.eval_frames == 2 * tiny_result.eval_frames
    assert res.trained.duration == 2
    with pytest.raises(ValueError, match="duration"):
        dataclasses.replace(TINY, option_env=oe.OptionEnvConfig(hold=2))
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="hold"):
            oe.OptionEnvConfig(hold=bad)
