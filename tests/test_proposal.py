"""Hypothesis proposal (Sec. III.B, Eq. 5) and the reward hypothesis (Sec. IV.A)."""

import dataclasses

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hypejax.proposal import (
    Hypotheses,
    ProposalConfig,
    RewardProposalConfig,
    cluster_displacements,
    correlated_displacements,
    lagged_interactions,
    projected_count,
    propose,
    response_lag,
    propose_reward,
    reward_changepoints,
    unconfirmed,
)

TRUE_MOTIONS = np.array([[0.0, 2.4], [0.0, -2.4], [2.4, 0.0], [-2.4, 0.0], [0.0, 0.0]])


def _trajectory(rng, motions, counts, noise=0.15, n_free=400):
    """A target trajectory whose correlated interactions (c & e) produce the
    given displacement clusters; between them it drifts with c = e = False
    (and with distractor steps where only c or only e holds)."""
    disp, flags = [], []
    for m, n in zip(motions, counts):
        for _ in range(n):
            disp.append(m + rng.normal(0, noise, 2))
            flags.append((True, True))
    for _ in range(n_free):
        disp.append(rng.normal(0, 3.0, 2) + np.array([5.0, -7.0]))
        flags.append(tuple(rng.permutation([True, False])))
    order = rng.permutation(len(disp))
    disp = np.asarray(disp)[order]
    flags = np.asarray(flags)[order]
    target = np.concatenate([[[40.0, 40.0]], 40.0 + np.cumsum(disp, axis=0)])
    c = np.concatenate([flags[:, 0], [False]])
    e = np.concatenate([flags[:, 1], [True]])  # last index has no transition
    return target, c, e


def test_recovers_known_clusters():
    rng = np.random.default_rng(0)
    target, c, e = _trajectory(rng, TRUE_MOTIONS, [60] * 5)
    hyps = propose(None, target, c, e, ProposalConfig(min_count=15), seed=0)
    assert hyps.num == 5, hyps.diag()
    assert hyps.reason == ""
    means = np.asarray(hyps.means)
    for m in TRUE_MOTIONS:
        assert np.min(np.linalg.norm(means - m, axis=1)) < 0.5
    assert np.all(np.asarray(hyps.counts) >= 15)
    assert int(np.asarray(hyps.counts).sum()) <= 300
    eps = np.asarray(hyps.eps)
    # eps covers the cluster spread, and termination sets are disjoint.
    assert np.all(eps >= 0.5) and np.all(eps <= 1.2 + 1e-6)
    d = np.linalg.norm(means[:, None] - means[None], axis=-1) + np.eye(5) * 1e9
    assert np.all(eps[:, None] + eps[None] <= d + 1e-5)


def test_small_clusters_dropped():
    rng = np.random.default_rng(1)
    motions = np.array([[0.0, 2.0], [0.0, -2.0], [6.0, 6.0]])
    target, c, e = _trajectory(rng, motions, [50, 50, 5], noise=0.1)
    hyps = propose(None, target, c, e, ProposalConfig(min_count=15), seed=3)
    means = np.asarray(hyps.means)
    assert hyps.num == 2
    assert np.min(np.linalg.norm(means - [6.0, 6.0], axis=1)) > 3.0
    assert hyps.diag()["points_dropped"] >= 5


def test_unconfirmed_is_the_largest_group_that_did_not_become_a_hypothesis():
    rng = np.random.default_rng(1)
    motions = np.array([[0.0, 2.0], [0.0, -2.0], [6.0, 6.0], [-6.0, 6.0]])
    target, c, e = _trajectory(rng, motions, [50, 50, 9, 4], noise=0.1)
    hyps = propose(None, target, c, e, ProposalConfig(min_count=15), seed=3)
    assert hyps.num == 2
    assert unconfirmed(hyps) == 9 == hyps.diag()["largest_dropped"]
    # Every cluster kept: nothing unconfirmed.
    target, c, e = _trajectory(rng, motions[:2], [50, 50], noise=0.1)
    assert unconfirmed(propose(None, target, c, e, ProposalConfig(min_count=15), seed=3)) == 0
    # Too few points to cluster: all of them; none at all: 0.
    target = np.cumsum(np.ones((50, 2)), axis=0)
    c, e = np.zeros(50, bool), np.ones(50, bool)
    assert unconfirmed(propose(None, target, c, e, ProposalConfig(), seed=0)) == 0
    c[:5] = True
    assert unconfirmed(propose(None, target, c, e, ProposalConfig(min_count=15), seed=0)) == 5


def test_projected_count_grows_with_the_data_at_the_rate_seen():
    assert projected_count(6, 40_000, 60_000) == pytest.approx(15.0)
    assert projected_count(6, 40_000, 0) == 6
    with pytest.raises(ValueError, match="frames"):
        projected_count(1, 0, 10)
    with pytest.raises(ValueError, match="more"):
        projected_count(1, 10, -1)


def test_deterministic_per_seed():
    rng = np.random.default_rng(2)
    target, c, e = _trajectory(rng, TRUE_MOTIONS[:3], [30, 25, 20], noise=0.6)
    a = propose(None, target, c, e, ProposalConfig(), seed=7)
    b = propose(None, target, c, e, ProposalConfig(), seed=7)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert a.diagnostics == b.diagnostics


def test_empty_and_too_few():
    target = np.cumsum(np.ones((50, 2)), axis=0)
    c = np.zeros(50, bool)
    e = np.ones(50, bool)
    h = propose(None, target, c, e, ProposalConfig(), seed=0)
    assert h.num == 0 and h.means.shape == (0, 2) and h.eps.shape == (0,)
    assert "no correlated interactions" in h.reason
    c[:5] = True
    h = propose(None, target, c, e, ProposalConfig(min_count=15), seed=0)
    assert h.num == 0 and "fewer than min_count" in h.reason


def test_eligibility_from_proximity():
    # A source sitting on the target only during the first 40 transitions.
    rng = np.random.default_rng(4)
    t = 120
    disp = np.where(np.arange(t - 1)[:, None] < 40, [[0.0, 3.0]], [[1.0, 1.0]])
    disp = disp + rng.normal(0, 0.05, disp.shape)
    target = np.concatenate([[[10.0, 10.0]], 10 + np.cumsum(disp, 0)])
    source = target + np.where(np.arange(t)[:, None] < 40, 1.0, 50.0)
    c = np.ones(t, bool)
    h = propose(source, target, c, None, ProposalConfig(min_count=10, eps_prox=5.0), seed=0)
    assert h.num == 1
    np.testing.assert_allclose(np.asarray(h.means[0]), [0.0, 3.0], atol=0.1)
    assert int(h.counts[0]) == 40


def test_last_index_ignored_and_displacement_convention():
    target = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    c = np.array([True, True, True])
    e = np.array([False, True, True])
    np.testing.assert_array_equal(correlated_displacements(target, c, e), [[0.0, 2.0]])


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 4))
def test_invariants(seed, k):
    """Any data: K hypotheses with counts >= min_count, eps >= floor, sorted."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, (40, 2)) + rng.integers(-3, 4, (40, 2)) * k
    cfg = ProposalConfig(min_count=8, max_iter=100)
    h = cluster_displacements(x, cfg, seed)
    counts = np.asarray(h.counts)
    assert h.means.shape == (h.num, 2) and h.eps.shape == (h.num,)
    assert np.all(counts >= 8) and counts.sum() <= 40
    assert np.all(np.diff(counts) <= 0)
    assert np.all(np.asarray(h.eps) > 0)
    assert (h.num == 0) == bool(h.reason)


def test_bad_input():
    with pytest.raises(ValueError, match="shape"):
        propose(None, np.zeros((10, 3)), np.zeros(10, bool), np.zeros(10, bool))
    with pytest.raises(TypeError, match="boolean"):
        propose(None, np.zeros((10, 2)), np.zeros(10), np.zeros(10, bool))
    with pytest.raises(ValueError, match="abstract source"):
        propose(None, np.zeros((10, 2)), np.zeros(10, bool), None)
    with pytest.raises(ValueError, match="min_count"):
        ProposalConfig(min_count=0)


def test_hypotheses_is_a_jittable_pytree():
    rng = np.random.default_rng(0)
    target, c, e = _trajectory(rng, TRUE_MOTIONS[:2], [30, 30])
    h = propose(None, target, c, e, ProposalConfig(), seed=0)
    out = jax.jit(lambda h: h.means.sum() + h.eps.sum())(h)
    assert np.isfinite(float(out))
    assert isinstance(jax.tree.map(lambda x: x, h), Hypotheses)


# ------------------------------------------------------------------- reward
def _pusher_like(rng, t=3000, n_events=6):
    """Block/target positions; reward 1 at transitions where the block ends on
    the target (episode ends there), plus proximity without reward."""
    block = rng.uniform(10, 70, (t, 2))
    target = rng.uniform(10, 70, (t, 2))
    reward = np.zeros(t)
    dones = np.zeros(t, bool)
    ev = rng.choice(np.arange(10, t - 10), n_events, replace=False)
    for i in ev:
        block[i] = target[i] + rng.uniform(-4, 4, 2)
        reward[i] = 1.0
        dones[i] = True
    near = rng.choice(np.arange(t), 30, replace=False)
    block[near] = target[near] + 3.0
    return block, target, reward, dones


def test_reward_hypothesis_found():
    block, target, reward, dones = _pusher_like(np.random.default_rng(0))
    h = propose_reward(block, target, reward, RewardProposalConfig(eps_prox=8.0), dones=dones)
    assert h.num == 1 and h.means.shape == (1, 1)
    np.testing.assert_allclose(np.asarray(h.means), [[1.0]])
    assert int(h.counts[0]) == 6
    assert h.diag()["precision"] == 1.0


def test_reward_hypothesis_rejected_when_uncorrelated():
    rng = np.random.default_rng(1)
    block, target, reward, dones = _pusher_like(rng)
    # Reward events at random times, unrelated to proximity.
    block = rng.uniform(10, 70, block.shape)
    h = propose_reward(block, target, reward, RewardProposalConfig(eps_prox=4.0), dones=dones)
    assert h.num == 0 and h.reason
    h = propose_reward(block, target, np.zeros_like(reward), RewardProposalConfig())
    assert h.num == 0 and "never changes" in h.reason


def test_reward_changepoints_convention():
    r = np.array([0, 1, 1, 0, 1, 0.0])
    np.testing.assert_array_equal(reward_changepoints(r), [0, 1, 0, 1, 1, 1])
    d = np.array([0, 1, 0, 0, 1, 0], bool)
    # After an episode end the reward restarts from 0.
    np.testing.assert_array_equal(reward_changepoints(r, d), [0, 1, 1, 1, 1, 0])


def test_pusher_random_data_gives_the_five_gripper_motions():
    """End to end on the Pusher (perfect perception): random actions held 3
    steps, changepoints by the direction-change rule, eligibility = the action
    changed (abstract source) -> stay / up / down / left / right, 3 px/step."""
    envs = pytest.importorskip("envs")
    pytest.importorskip("envs.pusher", reason="envs/pusher.py is not available yet")
    from hypejax.changepoints import direction_changes
    from hypejax.interactions import action_eligible
    import jax.numpy as jnp

    env, params = envs.make("Pusher")
    t = 1500
    key = jax.random.key(0)
    acts = jnp.repeat(jax.random.randint(key, (t // 3,), 0, 5), 3)
    obs, state = env.reset(jax.random.key(1), params)

    def body(carry, x):
        obs, state = carry
        a, k = x
        obs2, state2, *_ = env.step(k, state, a, params)
        return (obs2, state2), obs

    _, o = jax.jit(lambda: jax.lax.scan(body, (obs, state), (acts, jax.random.split(key, t))))()
    gripper = np.asarray(o[:, 0:2])
    c = np.asarray(direction_changes(jnp.asarray(gripper), 0.5))
    e = np.asarray(action_eligible(acts))
    h = propose(None, gripper, c, e, ProposalConfig(min_count=15), seed=0)
    want = np.array([[0, 0], [-3, 0], [3, 0], [0, -3], [0, 3]], float)
    assert h.num == 5, (h.reason, h.diag())
    means = np.asarray(h.means)
    for m in want:
        assert np.min(np.linalg.norm(means - m, axis=1)) < 0.5


def test_max_hypotheses_keeps_the_most_populated():
    rng = np.random.default_rng(2)
    motions = np.array([[-1.5, 0.3], [1.0, 1.0]])
    target, c, e = _trajectory(rng, motions, [45, 20], noise=0.1)
    full = propose(None, target, c, e, ProposalConfig(min_count=15), seed=0)
    top = propose(None, target, c, e, ProposalConfig(min_count=15, max_hypotheses=1), seed=0)
    assert full.num == 2 and top.num == 1
    np.testing.assert_allclose(top.means[0], full.means[0])
    np.testing.assert_allclose(top.eps[0], full.eps[0])  # disjoint from the dropped one
    assert np.linalg.norm(np.asarray(top.means[0]) - motions[0]) < 0.3
    assert top.diag()["num_truncated"] == 1 and int(top.counts[0]) >= 40
    with pytest.raises(ValueError, match="max_hypotheses"):
        ProposalConfig(max_hypotheses=0)


def test_rank_by_lift_prefers_what_only_the_source_causes():
    # A: the target turns into (-1.5, 0.3) only near the source (25 times);
    # B: it turns into (1, 1) near the source (40) and as often elsewhere (200).
    rng = np.random.default_rng(3)
    steps, c, e = [], [], []
    for m, n, near in (([-1.5, 0.3], 25, True), ([1.0, 1.0], 40, True), ([1.0, 1.0], 200, False),
                       ([0.0, -2.0], 300, False)):
        for _ in range(n):
            steps.append(np.asarray(m) + rng.normal(0, 0.05, 2))
            c.append(m != [0.0, -2.0])
            e.append(near)
    order = rng.permutation(len(steps))
    steps = np.asarray(steps)[order]
    c = np.concatenate([np.asarray(c)[order], [False]])
    e = np.concatenate([np.asarray(e)[order], [False]])
    target = np.concatenate([[[40.0, 40.0]], 40.0 + np.cumsum(steps, axis=0)])
    by_count = propose(None, target, c, e, ProposalConfig(min_count=15, max_hypotheses=1), seed=0)
    by_lift = propose(None, target, c, e, ProposalConfig(min_count=15, max_hypotheses=1, rank="lift"), seed=0)
    assert np.linalg.norm(np.asarray(by_count.means[0]) - [1.0, 1.0]) < 0.2
    assert np.linalg.norm(np.asarray(by_lift.means[0]) - [-1.5, 0.3]) < 0.2
    lift = by_lift.diag()["lift"]
    assert len(lift) == 1 and lift[0] > 3.0
    # Without a cut, lift only reorders: the same hypotheses as by count.
    both = propose(None, target, c, e, ProposalConfig(min_count=15, rank="lift"), seed=0)
    assert both.num == 2 and sorted(np.asarray(both.counts).tolist()) == [25, 40]
    with pytest.raises(ValueError, match="rank"):
        ProposalConfig(rank="size")


def test_truncated_hypotheses_tolerances_cover_their_own_points():
    # A bounce-like cluster (four grid displacements ~1 px from its mean)
    # next to a smaller cluster 2 px away: capped against that neighbour,
    # the bounce cluster's tolerance would be 1 px and match none of its
    # own points. Kept alone (max_hypotheses=1), it is capped by no one.
    pts = [[-1, -1], [-1, 1], [-2, -1], [-2, 1]] * 12 + [[0.5, 0.0]] * 20
    disp = np.asarray(pts, np.float64)
    tar = np.concatenate([np.zeros((1, 2)), np.cumsum(disp, axis=0)])
    c = np.ones(len(tar), bool)
    cfg = ProposalConfig(n_components=2, min_count=5, max_hypotheses=1)
    capped_all = propose(None, tar, c, c, dataclasses.replace(cfg, max_hypotheses=None), seed=0)
    kept = propose(None, tar, c, c, cfg, seed=0)
    free = propose(None, tar, c, c, dataclasses.replace(cfg, disjoint=False), seed=0)
    assert capped_all.num == 2 and kept.num == 1
    np.testing.assert_allclose(kept.means, free.means)
    np.testing.assert_allclose(kept.eps, free.eps)
    m, eps = np.asarray(kept.means[0]), float(kept.eps[0])
    own = np.asarray(pts[:48], np.float64)
    assert np.all(np.linalg.norm(own - m, axis=1) <= eps), (m, eps)
    assert float(capped_all.eps[0]) < eps  # the cap against the neighbour was what hid them


def _held_actions(rng, t, hold=8):
    """int[T] random actions in {0 stay, 1 right, 2 left}, each held ~hold steps."""
    a, cur = [], 0
    while len(a) < t:
        cur = int(rng.choice([k for k in range(3) if k != cur]))
        a += [cur] * int(rng.integers(hold // 2, 2 * hold))
    return np.asarray(a[:t], np.int32)


def _answer(actions, late):
    """Columns of an object moved by ``actions`` at 4 px/step (0, +4, -4);
    ``late``: the first step after a change moves at the mean of the old and
    the new speed, as ALE's paddle does. Returns (target f32[T, 2], c, e)."""
    speed = np.array([0.0, 4.0, -4.0])[actions]
    v = speed.copy()
    if late:
        v[1:] = np.where(actions[1:] != actions[:-1], 0.5 * (speed[1:] + speed[:-1]), speed[1:])
    col = np.concatenate([[40.0], 40.0 + np.cumsum(v[:-1])])
    target = np.stack([np.zeros_like(col), col], axis=1)
    c = np.concatenate([[False], np.abs(np.diff(v)) > 0.5])
    e = np.concatenate([[False], actions[1:] != actions[:-1]])
    return target, c, e


def test_a_late_answer_is_hypothesised_at_its_full_speed():
    """Eq. (5) at the step of the action change clusters the transitions
    (+-2 px from rest, 0 on a reversal); the lag the new action explains best
    (1 step) gives the speeds a held action keeps: +4, -4 and 0 px/step."""
    actions = _held_actions(np.random.default_rng(0), 3000)
    target, c, e = _answer(actions, late=True)
    cfg = ProposalConfig(min_count=10)
    lag, r2 = response_lag(target, c, e, actions, 3)
    assert lag == 1 and r2[1] > 0.99 > r2[0]
    h = propose(None, target, c, e, cfg, seed=0, actions=actions)
    assert dict(h.diagnostics)["lag"] == 1
    np.testing.assert_allclose(np.sort(np.asarray(h.means)[:, 1]), [-4.0, 0.0, 4.0], atol=1e-6)
    same_step = propose(None, target, c, e, dataclasses.replace(cfg, max_lag=0), seed=0, actions=actions)
    assert not np.isin(np.abs(np.asarray(same_step.means)[:, 1]), [4.0]).any()


def test_an_immediate_answer_keeps_the_same_step_hypotheses():
    actions = _held_actions(np.random.default_rng(1), 3000)
    target, c, e = _answer(actions, late=False)
    cfg = ProposalConfig(min_count=10)
    h = propose(None, target, c, e, cfg, seed=0, actions=actions)
    ref = propose(None, target, c, e, dataclasses.replace(cfg, max_lag=0), seed=0)
    assert dict(h.diagnostics)["lag"] == 0
    for a, b in ((h.means, ref.means), (h.eps, ref.eps), (h.counts, ref.counts)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_lagged_interactions():
    c = np.array([False, True, False, True, True, False, False, False])
    e = np.array([True, True, False, True, False, True, False, False])
    np.testing.assert_array_equal(lagged_interactions(c, e, 0), [1, 3])
    # lag 1: a changepoint at t or t+1, no other action change at t+1 (t = 0
    # is followed by one), t and t+1 valid.
    np.testing.assert_array_equal(lagged_interactions(c, e, 1), [1, 3])
    np.testing.assert_array_equal(lagged_interactions(c, e, 1, valid=np.array([True] * 4 + [False] * 4)), [1])
    np.testing.assert_array_equal(correlated_displacements(np.arange(16.0).reshape(8, 2) ** 2, c, e, 1), [[20.0, 24.0], [36.0, 40.0]])
    with pytest.raises(ValueError, match="lag"):
        lagged_interactions(c, e, -1)
    with pytest.raises(ValueError, match="max_lag"):
        ProposalConfig(max_lag=-1)


def test_a_narrow_prior_keeps_few_points_of_three_speeds_apart():
    """ALE's paddle displacements at lag 1 on the quick preset's D (73
    points, px/step). scikit-learn's default prior (every cluster as wide as
    all the points) merged them into one cluster on seeds 1, 2 and 5."""
    rows = [0, 0, -0, 0, -0, 0, -0, 0, -0, 0, 0, -0, 0, -0, -0, 0, -0.03, -0, 0, 0, 0, 0, 0, -0, 0, 0.06, -0, -0, -0, -0, 0, 0, 0, -0, 0, -0, 0, -0, 0, -0, -0, -0, -0, 0, 0, -0, -0, -0.18, -0, -0, -0, 0, 0, -0, 0, 0, 0.28, 0, -0, 0, -0, -0, -0, 0, 0, -0, -0, -0, 0, -0, -0, -0, 0]
    cols = [0, 0, -11.74, 0, 12.04, -11.73, 10.68, -11.72, 10.68, -0, -12.04, 10.68, 0, 10.68, 10.68, 0, 0.1, 12.04, 11.47, 0, 0, 11.98, 0, 10.69, 0, 0.05, -2.29, 0, -12.41, 10.68, 0, 3.73, 0, 10.68, 0, -12.04, 0, -3.45, 0, -3.45, 10.68, -11.74, 10.68, 0, 5.78, 10.68, -11.74, 0.3, 10.68, -11.71, 10.68, 0, -12.04, 10.68, 0, 11.71, 0.38, 12.02, -3.09, 0, -3.45, -11.74, 10.68, 0, -11.74, 10.68, -11.71, 10.68, 0, -12.04, 10.68, -6.06, 4.71]
    x = np.stack([np.asarray(rows), np.asarray(cols)], axis=1)
    for seed in range(6):
        h = cluster_displacements(x, ProposalConfig(min_count=8, prior_std=1.0), seed)
        np.testing.assert_allclose(np.sort(np.asarray(h.means)[:, 1]), [-9.4, 0.0, 10.3], atol=0.1)
    with pytest.raises(ValueError, match="prior_std"):
        ProposalConfig(prior_std=0.0)
