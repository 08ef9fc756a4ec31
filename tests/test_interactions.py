"""Tests of hypejax.interactions: eligibility (Eq. 2), F1 (Eq. 3), correlated interactions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sklearn.metrics
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hypejax import interactions as ia
from hypejax.interactions import (
    action_eligible,
    correlated_interactions,
    f1_precision_recall,
    f1_score,
    proximity_eligible,
)


def B(*bits):
    return jnp.asarray(bits, bool)


# --------------------------------------------------------------------------- eligibility


def test_proximity_eligible_hand_made():
    src = np.array([[0, 0], [0, 0], [0, 0], [0, 0]], float)
    tar = np.array([[3, 4], [3, 4.01], [0, 0], [10, 0]], float)  # distances 5, >5, 0, 10
    np.testing.assert_array_equal(np.asarray(proximity_eligible(src, tar, 5.0)), [1, 0, 1, 0])
    # Symmetric in source/target, traceable threshold, int positions accepted.
    np.testing.assert_array_equal(
        np.asarray(jax.jit(proximity_eligible)(tar, src, jnp.float32(5.0))), [1, 0, 1, 0]
    )
    np.testing.assert_array_equal(
        np.asarray(proximity_eligible(src.astype(np.int32), np.array([[3, 4]] * 4), 5)), [1] * 4
    )


def test_action_eligible_hand_made():
    a = jnp.array([0, 0, 2, 2, 1, 1, 1, 3], jnp.int32)
    np.testing.assert_array_equal(np.asarray(action_eligible(a)), [0, 0, 1, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(action_eligible(jnp.array([4]))), [0])


# --------------------------------------------------------------------------- F1


def test_f1_hand_made_cases():
    c = B(0, 1, 0, 0, 1, 0, 1, 0)
    e = B(0, 1, 0, 0, 0, 1, 1, 1)
    r = f1_precision_recall(c, e)
    # c.e = 2, |c|^2 = 3, |e|^2 = 4: usual F1 = 4/7 (the paper's printed form gives 2/7).
    np.testing.assert_allclose([r.f1, r.precision, r.recall], [4 / 7, 2 / 3, 2 / 4], rtol=1e-6)
    np.testing.assert_allclose(f1_score(c, c), 1.0)
    np.testing.assert_allclose(f1_score(c, ~c), 0.0)


@pytest.mark.parametrize(
    "c,e",
    [
        (B(0, 0, 0, 0), B(0, 1, 1, 0)),  # no changepoints
        (B(0, 1, 0, 1), B(0, 0, 0, 0)),  # no eligible times
        (B(0, 0, 0, 0), B(0, 0, 0, 0)),  # neither
    ],
)
def test_f1_empty_sets_are_zero_not_nan(c, e):
    for tol in (0, 2):
        r = f1_precision_recall(c, e, tol)
        vals = np.asarray([r.f1, r.precision, r.recall])
        assert np.all(np.isfinite(vals)) and r.f1 == 0.0
    # Also NaN-free gradients of nothing: the jitted version agrees.
    assert jax.jit(f1_score)(c, e) == 0.0


def test_f1_tolerance():
    c = B(0, 0, 1, 0, 0, 0, 0, 0, 0, 1)
    e = B(0, 0, 0, 1, 0, 0, 0, 1, 0, 0)  # offsets +1 and -2
    assert f1_score(c, e, 0) == 0.0
    r1 = f1_precision_recall(c, e, 1)
    np.testing.assert_allclose([r1.precision, r1.recall, r1.f1], [0.5, 0.5, 0.5])
    np.testing.assert_allclose(f1_score(c, e, 2), 1.0)
    # Many-to-one matching: one changepoint near two eligible times matches both.
    np.testing.assert_allclose(f1_precision_recall(B(0, 0, 1, 0, 0), B(0, 1, 0, 1, 0), 1).recall, 1.0)
    # Window clipped at the edges.
    np.testing.assert_allclose(f1_score(B(1, 0, 0), B(0, 0, 1), 5), 1.0)


def test_f1_mask():
    c = B(1, 0, 1, 0, 1, 0)
    e = B(1, 0, 0, 0, 1, 0)
    mask = B(1, 1, 0, 0, 1, 1)  # drops the unmatched changepoint at t=2
    np.testing.assert_allclose(f1_score(c, e, mask=mask), 1.0)
    np.testing.assert_allclose(f1_score(c, e), 0.8)


def test_f1_matches_sklearn_at_zero_tolerance():
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = rng.random(50) < 0.2
        e = rng.random(50) < 0.3
        ref = sklearn.metrics.f1_score(e, c, zero_division=0.0)
        np.testing.assert_allclose(float(f1_score(jnp.asarray(c), jnp.asarray(e))), ref, rtol=1e-6)
        np.testing.assert_allclose(
            float(f1_precision_recall(jnp.asarray(c), jnp.asarray(e)).precision),
            sklearn.metrics.precision_score(e, c, zero_division=0.0),
            rtol=1e-6,
        )


def test_jit_vmap_and_batch_axes_agree_with_loop():
    rng = np.random.default_rng(1)
    c = jnp.asarray(rng.random((6, 40)) < 0.2)
    e = jnp.asarray(rng.random((6, 40)) < 0.2)
    loop = np.stack([np.asarray(f1_precision_recall(c[i], e[i], 1)) for i in range(6)], 0)
    vm = np.stack(np.asarray(jax.vmap(lambda a, b: f1_precision_recall(a, b, 1))(c, e)), 1)
    jt = np.stack(np.asarray(jax.jit(f1_precision_recall, static_argnums=2)(c, e, 1)), 1)
    np.testing.assert_allclose(vm, loop, rtol=1e-6)
    np.testing.assert_allclose(jt, loop, rtol=1e-6)
    with jax.disable_jit():
        eager = np.asarray(f1_score(c[0], e[0], 1))
    np.testing.assert_allclose(eager, loop[0, 0], rtol=1e-6)


bools = arrays(np.bool_, st.sampled_from([1, 7, 24]))  # few shapes: each one is a compile
_f1_jit = jax.jit(f1_precision_recall, static_argnums=2)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), tol=st.integers(0, 4))
def test_f1_properties(data, tol):
    c = data.draw(bools)
    e = data.draw(arrays(np.bool_, c.shape))
    r = _f1_jit(jnp.asarray(c), jnp.asarray(e), tol)
    rs = _f1_jit(jnp.asarray(e), jnp.asarray(c), tol)
    vals = np.asarray(r)
    assert np.all(np.isfinite(vals)) and np.all((vals >= 0) & (vals <= 1 + 1e-6))
    # Symmetric: swapping c and e swaps precision and recall.
    np.testing.assert_allclose(float(r.f1), float(rs.f1), rtol=1e-6)
    np.testing.assert_allclose([r.precision, r.recall], [rs.recall, rs.precision], rtol=1e-6)
    # More tolerance never hurts.
    r2 = _f1_jit(jnp.asarray(c), jnp.asarray(e), tol + 1)
    assert r2.precision >= r.precision - 1e-6 and r2.recall >= r.recall - 1e-6
    assert r2.f1 >= r.f1 - 1e-6
    if tol == 0 and c.any() and e.any():
        ce, nc, ne = float(np.sum(c & e)), float(c.sum()), float(e.sum())
        np.testing.assert_allclose(float(r.f1), 2 * ce / (nc + ne), rtol=1e-6)


# --------------------------------------------------------------------------- CI


def test_correlated_interactions():
    c = B(0, 1, 1, 0, 1)
    e = B(1, 1, 0, 0, 1)
    np.testing.assert_array_equal(np.asarray(correlated_interactions(c, e)), [0, 1, 0, 0, 1])


# --------------------------------------------------------------------------- errors


def test_bad_input_errors():
    with pytest.raises(ValueError, match="shape"):
        proximity_eligible(np.zeros((5, 3)), np.zeros((5, 3)), 1.0)
    with pytest.raises(ValueError, match="differ"):
        proximity_eligible(np.zeros((5, 2)), np.zeros((4, 2)), 1.0)
    with pytest.raises(ValueError, match="eps_prox"):
        proximity_eligible(np.zeros((5, 2)), np.zeros((5, 2)), -1.0)
    with pytest.raises(TypeError, match="integer"):
        action_eligible(jnp.zeros(5, jnp.float32))
    with pytest.raises(ValueError, match=r"\[T\]"):
        action_eligible(jnp.zeros((5, 2), jnp.int32))
    with pytest.raises(TypeError, match="bool"):
        f1_score(jnp.zeros(5), B(0, 0, 0, 0, 0))
    with pytest.raises(ValueError, match="differ"):
        f1_score(B(0, 1), B(0, 1, 0))
    with pytest.raises(ValueError, match="tolerance"):
        f1_score(B(0, 1), B(0, 1), -1)
    with pytest.raises(ValueError, match="tolerance"):
        f1_score(B(0, 1), B(0, 1), 1.5)
    with pytest.raises(ValueError, match="mask"):
        f1_score(B(0, 1), B(0, 1), mask=B(1, 1, 1))
    with pytest.raises(ValueError, match="differ"):
        correlated_interactions(B(0, 1), B(0))


# ------------------------------------------------------ masks over a recording
def test_track_changes_need_three_frames_in_one_episode():
    tar = np.zeros((8, 2), np.float32)
    tar[:4, 1] = np.arange(4) * 2.0          # moving right ...
    tar[4:, 1] = 6.0                          # ... then at rest: a change at t=3
    valid = np.ones(8, bool)
    c = ia.track_changes(tar, valid, 0.5)
    assert np.flatnonzero(c).tolist() == [3]
    valid[4] = False                          # a reset right after t=3
    assert not ia.track_changes(tar, valid, 0.5)[3]


def test_eligible_times_by_action_change_or_proximity():
    valid = np.array([True, True, True, False, True])
    acts = np.array([0, 0, 1, 1, 2])
    np.testing.assert_array_equal(ia.eligible_times(valid, actions=acts), [False, False, True, False, True])
    tar = np.zeros((5, 2), np.float32)
    src = np.array([[0, 9], [0, 7], [0, 1], [0, 0], [0, 20]], np.float32)
    np.testing.assert_array_equal(ia.eligible_times(valid, tar, source=src, eps_prox=8.0),
                                  [False, True, True, False, False])
    with pytest.raises(ValueError, match="exactly one"):
        ia.eligible_times(valid, tar)


def test_motion_mask_drops_resets_jumps_and_the_step_after_a_jump():
    tar = np.array([[0, 0], [0, 2], [0, 4], [0, 30], [0, 32], [0, 34], [0, 36]], np.float32)
    valid = np.ones(7, bool)
    motion, step = ia.motion_mask(tar, valid, jump_max=10.0)
    np.testing.assert_allclose(step[:3], [2, 2, 26])
    # t=0 has no step before it; t=2 jumps; t=3's step before it was that
    # jump; the last transition has no frame t+1.
    assert motion.tolist() == [False, True, False, False, True, True, False]
    # Beyond 3x the median speed (2 px) is a jump too, even under jump_max.
    slow = np.array([[0, 0], [0, 2], [0, 4], [0, 11], [0, 13], [0, 15]], np.float32)
    m, _ = ia.motion_mask(slow, np.ones(6, bool), jump_max=25.0, speed_factor=3.0)
    assert m.tolist() == [False, True, False, False, True, False]
    valid[2] = False  # a reset before frame 2: transition 1 spans it
    assert not ia.motion_mask(tar, valid, 10.0)[0][1]
