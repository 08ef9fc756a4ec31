"""Intrinsic reward R = E*C*B_k (Eq. 6) and termination sets (Eq. 5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hypejax.proposal import make_hypotheses
from hypejax.rewards import (
    displacement_match,
    eligible,
    intrinsic_reward,
    motion_change,
    terminated,
)

# Paddle-like hypotheses: left 2, stay, right 2 (pixels/step in (row, col)).
HYPS = make_hypotheses([[0.0, -2.0], [0.0, 0.0], [0.0, 2.0]], [0.5, 0.5, 0.5])


def test_termination_set_hand_made():
    t = jnp.array([70.0, 40.0])
    assert terminated(t, t + jnp.array([0.0, 2.0]), HYPS, 2)
    assert not terminated(t, t + jnp.array([0.0, 2.0]), HYPS, 0)
    assert terminated(t, t + jnp.array([0.3, -1.7]), HYPS, 0)  # within eps 0.5
    assert not terminated(t, t + jnp.array([0.4, -1.6]), HYPS, 0)  # 0.566 > 0.5
    np.testing.assert_array_equal(terminated(t, t, HYPS), [False, True, False])


def test_intrinsic_reward_needs_all_three_factors():
    src = jnp.array([71.0, 40.0])
    tar = jnp.array([68.0, 41.0])
    tar2 = tar + jnp.array([0.0, 2.0])
    far = jnp.array([10.0, 10.0])
    r = lambda s, cp, k: float(intrinsic_reward(s, tar, tar2, cp, HYPS, k, eps_prox=4.0))
    assert r(src, True, 2) == 1.0
    assert r(far, True, 2) == 0.0  # E = 0
    assert r(src, False, 2) == 0.0  # C = 0
    assert r(src, True, 1) == 0.0  # B_k = 0
    np.testing.assert_array_equal(
        intrinsic_reward(src, tar, tar2, True, HYPS, None, 4.0), [0.0, 0.0, 1.0]
    )


def test_abstract_source_boolean_eligibility():
    tar = jnp.array([5.0, 5.0])
    for e in (True, False):
        out = intrinsic_reward(jnp.bool_(e), tar, tar + jnp.array([0.0, -2.0]), True, HYPS, 0)
        assert float(out) == float(e)


def test_motion_change_rule():
    a, b = jnp.array([0.0, 0.0]), jnp.array([0.0, 2.0])
    assert not motion_change(a, b, jnp.array([0.0, 4.0]))  # constant velocity
    assert motion_change(a, b, jnp.array([0.0, 2.0]))  # stopped
    assert motion_change(a, b, jnp.array([1.0, 4.0]))  # turned
    assert not motion_change(a, b, jnp.array([0.2, 4.2]), tol=0.5)


def test_jit_and_vmap_agree_with_loop():
    rng = np.random.default_rng(0)
    n = 64
    src = rng.uniform(0, 20, (n, 2)).astype(np.float32)
    tar = rng.uniform(0, 20, (n, 2)).astype(np.float32)
    step = rng.integers(-1, 2, (n, 2)) * np.array([0.0, 2.0]) + rng.normal(0, 0.3, (n, 2))
    tar2 = (tar + step).astype(np.float32)
    cp = rng.random(n) < 0.7
    ks = rng.integers(0, 3, n)
    f = lambda s, t, t2, c, k: intrinsic_reward(s, t, t2, c, HYPS, k, 6.0)
    batched = jax.jit(jax.vmap(f))(src, tar, tar2, cp, ks)
    loop = [float(f(src[i], tar[i], tar2[i], cp[i], int(ks[i]))) for i in range(n)]
    np.testing.assert_array_equal(np.asarray(batched), loop)
    assert 0 < float(batched.sum()) < n  # both outcomes are exercised


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(0, 80), st.floats(0, 80),
    st.booleans(), st.floats(0.5, 50),
)
def test_reward_invariants(dr, dc, r0, c0, cp, eps_prox):
    """R is 0/1, R_k <= B_k, and at most one k fires for disjoint sets."""
    tar = jnp.array([r0, c0], jnp.float32)
    tar2 = tar + jnp.array([dr, dc], jnp.float32)
    src = tar + 1.0
    r = intrinsic_reward(src, tar, tar2, cp, HYPS, None, eps_prox)
    b = displacement_match(tar, tar2, HYPS)
    assert set(np.unique(np.asarray(r))) <= {0.0, 1.0}
    assert np.all(np.asarray(r) <= np.asarray(b))
    assert int(np.asarray(b).sum()) <= 1
    if not cp:
        assert float(r.sum()) == 0.0


def test_eligible_and_bad_input():
    assert eligible(jnp.array([0.0, 0.0]), jnp.array([3.0, 4.0]), 5.0)
    assert not eligible(jnp.array([0.0, 0.0]), jnp.array([3.0, 4.1]), 5.0)
    with pytest.raises(ValueError, match="shape"):
        terminated(jnp.zeros(3), jnp.zeros(3), HYPS)
    with pytest.raises(TypeError, match="Hypotheses"):
        terminated(jnp.zeros(2), jnp.zeros(2), {"means": 1})
    with pytest.raises(ValueError, match="scalar"):
        intrinsic_reward(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), jnp.ones(3, bool), HYPS, 0)


def test_reward_hypotheses_one_dimensional():
    h = make_hypotheses([[1.0]], 0.5)
    assert terminated(jnp.array([0.0]), jnp.array([1.0]), h, 0)
    assert not terminated(jnp.array([0.0]), jnp.array([0.0]), h, 0)


def test_motion_change_matches_direction_changes():
    from hypejax.changepoints import direction_changes

    rng = np.random.default_rng(3)
    traj = jnp.asarray(np.cumsum(rng.integers(-2, 3, (40, 2)) * (rng.random((40, 1)) < 0.3), 0),
                       jnp.float32)
    want = np.asarray(direction_changes(traj, 0.5))
    got = jax.vmap(lambda a, b, c: motion_change(a, b, c, 0.5))(traj[:-2], traj[1:-1], traj[2:])
    np.testing.assert_array_equal(np.asarray(got), want[1:-1])
    assert 0 < want.sum() < 38
