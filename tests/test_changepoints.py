"""Tests of hypejax.changepoints: CHAMP exact MAP and the direction-change detector."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import ruptures as rpt
from hypothesis import given, settings
from hypothesis import strategies as st

from hypejax.changepoints import (
    BALL,
    PADDLE,
    ChampConfig,
    champ,
    champ_batch,
    direction_changes,
    log_length_prior,
)

# --------------------------------------------------------------------------- helpers


def piecewise_velocity(rng, T, lo=10, hi=40, vmax=4.0, min_change=2.0, integer_vel=False):
    """Piecewise-constant-velocity trajectory f64[T, 2] and its true changepoints bool[T]."""
    vel, cps, t = [], [], 0
    v = rng.integers(-3, 4, 2).astype(float) if integer_vel else rng.uniform(-vmax, vmax, 2)
    while t < T - 1:
        n = int(rng.integers(lo, hi + 1))
        vel += [v] * n
        t += n
        if t < T - 1:
            cps.append(t)
        while True:
            v2 = rng.integers(-3, 4, 2).astype(float) if integer_vel else rng.uniform(-vmax, vmax, 2)
            if np.linalg.norm(v2 - v) >= min_change:
                break
        v = v2
    vel = np.array(vel[: T - 1])
    x = np.concatenate([np.zeros((1, 2)), np.cumsum(vel, 0)]) + 100.0
    c = np.zeros(T, bool)
    c[cps] = True
    return x, c


def piecewise_affine(rng, T, lo=15, hi=40):
    """x[t+1] = D x[t] + d with D a rotation (angular speed changes sign per segment)."""
    x = [np.array([100.0, 100.0])]
    cps, t, sign = [], 0, 1.0
    while t < T - 1:
        n = int(rng.integers(lo, hi + 1))
        w = sign * rng.uniform(0.08, 0.2)
        r = rng.uniform(20, 40)
        phi = rng.uniform(0, 2 * np.pi)
        centre = x[-1] + r * np.array([np.cos(phi), np.sin(phi)])
        D = np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
        d = centre - D @ centre
        for _ in range(n):
            x.append(D @ x[-1] + d)
        t += n
        if t < T - 1:
            cps.append(t)
        sign = -sign
    x = np.array(x[:T])
    c = np.zeros(T, bool)
    c[cps] = True
    return x, c


def match_pr(pred, true, tol=1):
    """Precision/recall of predicted vs true changepoint index sets within +-tol (numpy)."""
    p, t = np.nonzero(pred)[0], np.nonzero(true)[0]
    prec = np.mean([np.min(np.abs(t - i)) <= tol for i in p]) if len(p) and len(t) else float(len(p) == 0)
    rec = np.mean([np.min(np.abs(p - i)) <= tol for i in t]) if len(p) and len(t) else float(len(t) == 0)
    return prec, rec


def pooled_pr(pairs, tol=1):
    tp_p = n_p = tp_r = n_r = 0
    for pred, true in pairs:
        p, t = np.nonzero(pred)[0], np.nonzero(true)[0]
        n_p += len(p)
        n_r += len(t)
        tp_p += sum(len(t) and np.min(np.abs(t - i)) <= tol for i in p)
        tp_r += sum(len(p) and np.min(np.abs(p - i)) <= tol for i in t)
    return tp_p / max(n_p, 1), tp_r / max(n_r, 1)


CFG_NOISE = ChampConfig(len_mean=25, len_sigma=15, sigma=0.1)
CFG_ROUND = ChampConfig(len_mean=25, len_sigma=15, sigma=0.5)

# --------------------------------------------------------------------------- ground truth


# Few distinct (T, config) pairs across this file: each one is a compile.
@pytest.mark.parametrize("T", [60, 200])
def test_recovers_piecewise_velocity_with_gaussian_noise(T):
    rng = np.random.default_rng(T)
    pairs = []
    for _ in range(4):
        x, c = piecewise_velocity(rng, T)
        xn = x + rng.normal(0.0, 0.05, x.shape)  # velocity noise std 0.07 px
        pairs.append((np.asarray(champ(xn, CFG_NOISE)), c))
    p, r = pooled_pr(pairs)
    assert p >= 0.9 and r >= 0.9, (p, r)


@pytest.mark.parametrize("T", [60, 200])
def test_recovers_piecewise_velocity_with_integer_rounding(T):
    rng = np.random.default_rng(100 + T)
    pairs = []
    for _ in range(4):
        x, c = piecewise_velocity(rng, T, min_change=3.0)
        pairs.append((np.asarray(champ(np.round(x), CFG_ROUND)), c))
    p, r = pooled_pr(pairs)
    assert p >= 0.9 and r >= 0.9, (p, r)


@pytest.mark.parametrize("T", [120, 200])
def test_affine_model_recovers_piecewise_rotations(T):
    rng = np.random.default_rng(7 + T)
    cfg = ChampConfig(model="affine", len_mean=25, len_sigma=15, sigma=0.1, penalty=3.0)
    pairs = []
    for _ in range(4):
        x, c = piecewise_affine(rng, T)
        xn = x + rng.normal(0.0, 0.03, x.shape)
        pairs.append((np.asarray(champ(xn, cfg)), c))
    p, r = pooled_pr(pairs)
    assert p >= 0.9 and r >= 0.9, (p, r)
    # The constant-velocity model cannot explain rotations: it over-segments.
    x, c = piecewise_affine(rng, T)
    vel_c = np.asarray(champ(x, CFG_NOISE))
    assert vel_c.sum() > 2 * c.sum()


def test_presets_on_exact_integer_trajectories_find_every_velocity_change():
    rng = np.random.default_rng(3)
    x, c = piecewise_velocity(rng, 200, lo=8, hi=20, min_change=1.0, integer_vel=True)
    for cfg in (PADDLE, BALL):
        out = np.asarray(champ(x, cfg))
        # sigma = 0.01 px: a 1-px change costs 5000 nats, so every change is exact.
        assert np.all(out[c]), cfg
        p, _ = match_pr(out, c, tol=0)
        assert p >= 0.8, (cfg, p)


# --------------------------------------------------------------------------- exactness


def _ref_segment_ll(x, a, b, cfg):
    """float64 reference: -RSS / (2 sigma^2) of transitions [a, b)."""
    v = x[a + 1 : b + 1] - x[a:b]
    if cfg.model == "velocity":
        rss = np.sum((v - v.mean(0)) ** 2)
    else:
        f = x[a:b]
        fm, vm = f.mean(0), v.mean(0)
        Sxx = (f - fm).T @ (f - fm)
        Sxv = (f - fm).T @ (v - vm)
        W = np.linalg.solve(Sxx + cfg.ridge * np.eye(2), Sxv)  # ridge on D - I
        rss = np.sum((v - vm - (f - fm) @ W) ** 2) + cfg.ridge * np.sum(W**2)
    return -rss / (2 * cfg.sigma**2)


def _brute_force_map(x, cfg):
    N = len(x) - 1
    log_g, log_s = log_length_prior(cfg)
    best, best_b = -np.inf, None
    for k in range(N):
        for inner in itertools.combinations(range(1, N), k):
            bounds = (0,) + inner + (N,)
            score = 0.0
            for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
                n = b - a
                if n > cfg.max_seg_len:
                    score = -np.inf
                    break
                prior = log_s[n - 1] if i == len(bounds) - 2 else log_g[n - 1]
                score += prior - cfg.penalty * np.log(n) + _ref_segment_ll(x, a, b, cfg)
            if score > best:
                best, best_b = score, inner
    c = np.zeros(len(x), bool)
    c[list(best_b)] = True
    return c


@pytest.mark.parametrize("model", ["velocity", "affine"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dp_equals_brute_force_map(model, seed):
    rng = np.random.default_rng(seed)
    cfg = ChampConfig(model=model, len_mean=3, len_sigma=2, min_seg_len=1 + seed % 2, max_seg_len=6, sigma=0.5)
    x = np.cumsum(rng.normal(0, 1.0, (11, 2)), 0) + 50.0
    np.testing.assert_array_equal(np.asarray(champ(x, cfg)), _brute_force_map(x, cfg))


def test_default_max_seg_len_bound_does_not_change_the_map():
    rng = np.random.default_rng(11)
    for cfg in (CFG_NOISE, PADDLE):
        xs = np.stack([piecewise_velocity(rng, 200, lo=5, hi=60)[0] for _ in range(3)])
        xs = xs + rng.normal(0, 0.05, xs.shape)
        unbounded = ChampConfig(
            len_mean=cfg.len_mean, len_sigma=cfg.len_sigma, sigma=cfg.sigma, max_seg_len=199
        )
        np.testing.assert_array_equal(
            np.asarray(champ_batch(xs, cfg)), np.asarray(champ_batch(xs, unbounded))
        )


def test_max_seg_len_resolution_and_presets():
    assert PADDLE.max_seg_len == 33 and BALL.max_seg_len == 75
    assert (PADDLE.len_mean, PADDLE.len_sigma, PADDLE.min_seg_len, PADDLE.sigma) == (3, 5, 1, 0.01)
    assert (BALL.len_mean, BALL.len_sigma, BALL.min_seg_len, BALL.sigma) == (15, 10, 1, 0.01)
    hash(PADDLE)  # static-arg usable
    log_g, log_s = log_length_prior(ChampConfig(len_mean=5, len_sigma=2, min_seg_len=3, max_seg_len=40))
    assert np.all(np.isneginf(log_g[:2])) and np.all(np.isneginf(log_s[:2]))
    assert np.isclose(log_s[2], 0.0)  # P(len >= min_seg_len) = 1
    assert np.isclose(np.exp(log_g[2:]).sum(), 1.0, atol=1e-6)


# --------------------------------------------------------------------------- jax semantics


@pytest.mark.parametrize(
    "cfg",
    [
        CFG_NOISE,
        # Eager (op-by-op) scans are slow; the affine case runs with the slow tests.
        pytest.param(
            ChampConfig(model="affine", len_mean=10, len_sigma=5, sigma=0.1), marks=pytest.mark.slow
        ),
    ],
    ids=["velocity", "affine"],
)
def test_jit_equals_no_jit(cfg):
    rng = np.random.default_rng(5)
    x, _ = piecewise_velocity(rng, 16, lo=4, hi=8)
    x = x + rng.normal(0, 0.05, x.shape)
    jitted = np.asarray(jax.jit(lambda a: champ(a, cfg))(x))
    with jax.disable_jit():
        eager = np.asarray(champ(x, cfg))
    np.testing.assert_array_equal(jitted, eager)
    assert jitted.sum() > 0


def test_vmap_equals_loop_and_batch_helper():
    rng = np.random.default_rng(6)
    xs = np.stack([piecewise_velocity(rng, 200)[0] for _ in range(5)])
    xs = xs + rng.normal(0, 0.05, xs.shape)
    for cfg in (CFG_NOISE, ChampConfig(model="affine", len_mean=25, len_sigma=15, sigma=0.1)):
        loop = np.stack([np.asarray(champ(x, cfg)) for x in xs])
        np.testing.assert_array_equal(np.asarray(champ_batch(xs, cfg)), loop)
    vm = jax.jit(jax.vmap(lambda a: champ(a, CFG_NOISE)))(xs)
    np.testing.assert_array_equal(np.asarray(vm), np.asarray(champ_batch(xs, CFG_NOISE)))


def test_deterministic_and_accepts_int_input():
    rng = np.random.default_rng(8)
    x, _ = piecewise_velocity(rng, 200, integer_vel=True)
    a = np.asarray(champ(x.astype(np.int32), BALL))
    b = np.asarray(champ(jnp.asarray(x, jnp.float32), BALL))
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.bool_ and a.shape == (200,) and not a[0] and not a[-1]


def test_valid_mask_ignores_garbage_frames():
    rng = np.random.default_rng(9)
    x, c = piecewise_velocity(rng, 200)
    x = x + rng.normal(0, 0.05, x.shape)
    full = np.asarray(champ(x, CFG_NOISE))
    np.testing.assert_array_equal(np.asarray(champ(x, CFG_NOISE, np.ones(200, bool))), full)
    valid = np.ones(200, bool)
    valid[90:96] = False
    xg = x.copy()
    xg[90:96] = np.nan  # e.g. object not visible
    out = np.asarray(champ(xg, CFG_NOISE, valid))
    keep = np.ones(200, bool)
    keep[88:98] = False  # transitions touching the gap
    p, r = match_pr(out & keep, c & keep)
    assert p >= 0.9 and r >= 0.9
    masked = np.asarray(champ_batch(xg[None], CFG_NOISE, valid[None]))[0]
    np.testing.assert_array_equal(masked, out)


# --------------------------------------------------------------------------- parity with ruptures


def test_agrees_with_ruptures_pelt_on_velocities():
    rng = np.random.default_rng(12)
    pairs = []
    for T in (200,):
        for _ in range(6):
            x, _ = piecewise_velocity(rng, T)
            xn = x + rng.normal(0, 0.05, x.shape)
            v = np.diff(xn, axis=0)
            # ruptures' l2 cost is a raw SSE; its breakpoint b (< N) ends segment
            # [prev, b) on the velocity signal, i.e. a new segment starts at
            # transition b: c[b] = True in our convention (module doc).
            bkps = rpt.Pelt(model="l2", min_size=1, jump=1).fit(v).predict(pen=0.2)
            ref = np.zeros(T, bool)
            ref[[b for b in bkps if b < T - 1]] = True
            pairs.append((np.asarray(champ(xn, CFG_NOISE)), ref))
    p, r = pooled_pr(pairs)
    assert 2 * p * r / (p + r) >= 0.9, (p, r)


# --------------------------------------------------------------------------- properties


@settings(max_examples=25, deadline=None)
@given(
    T=st.sampled_from([3, 5, 60]),  # few shapes: each one is a compile
    x0=st.tuples(st.integers(0, 200), st.integers(0, 200)),
    v=st.tuples(st.integers(-5, 5), st.integers(-5, 5)),
)
def test_constant_velocity_has_no_changepoints(T, x0, v):
    x = np.asarray(x0, float) + np.arange(T)[:, None] * np.asarray(v, float)
    cfg = ChampConfig(len_mean=40, len_sigma=40, sigma=0.01)
    assert not np.asarray(champ(x, cfg)).any()
    assert not np.asarray(direction_changes(x)).any()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), T=st.sampled_from([3, 40]))
def test_output_invariants(seed, T):
    x = np.random.default_rng(seed).normal(0, 5, (T, 2)).cumsum(0)
    c = np.asarray(champ(x, PADDLE))
    assert c.shape == (T,) and c.dtype == np.bool_ and not c[0] and not c[-1]
    # Translating the trajectory does not move changepoints (velocity model).
    np.testing.assert_array_equal(np.asarray(champ(x + 37.0, PADDLE)), c)


def test_direction_changes_hand_made():
    # velocities: (1,0) (1,0) (0,1) (0,1) (0.2,1) -> change of 1.41 at t=2, 0.2 at t=4.
    x = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [2.2, 3]], float)
    np.testing.assert_array_equal(
        np.asarray(direction_changes(x)), [False, False, True, False, False, False]
    )
    np.testing.assert_array_equal(
        np.asarray(direction_changes(x, threshold=0.1)), [False, False, True, False, True, False]
    )
    # Same convention as champ on exact data.
    np.testing.assert_array_equal(np.asarray(champ(x[:5], ChampConfig(len_mean=3, len_sigma=3))), [0, 0, 1, 0, 0])


# --------------------------------------------------------------------------- errors


def test_bad_input_errors():
    with pytest.raises(ValueError, match=r"\[T, 2\]"):
        champ(np.zeros((10, 3)), BALL)
    with pytest.raises(ValueError, match="at least 3 frames"):
        champ(np.zeros((2, 2)), BALL)
    with pytest.raises(ValueError, match="min_seg_len"):
        champ(np.zeros((5, 2)), ChampConfig(min_seg_len=5))
    with pytest.raises(ValueError, match="cannot be cut"):
        champ(np.zeros((5, 2)), ChampConfig(min_seg_len=3, max_seg_len=3))  # 4 transitions
    champ(np.zeros((7, 2)), ChampConfig(min_seg_len=3, max_seg_len=3))  # 6 = 3 + 3 is fine
    with pytest.raises(TypeError, match="ChampConfig"):
        champ(np.zeros((10, 2)), {"sigma": 0.01})
    with pytest.raises(TypeError, match="bool"):
        champ(np.zeros((10, 2)), BALL, np.ones(10, np.int32))
    with pytest.raises(ValueError, match="valid"):
        champ(np.zeros((10, 2)), BALL, np.ones(9, bool))
    with pytest.raises(ValueError, match=r"\[B, T, 2\]"):
        champ_batch(np.zeros((10, 2)), BALL)
    with pytest.raises(ValueError, match="at least 3 frames"):
        direction_changes(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="threshold"):
        direction_changes(np.zeros((5, 2)), threshold=-1.0)
    for bad in (
        dict(model="quadratic"),
        dict(sigma=0.0),
        dict(len_sigma=-1.0),
        dict(min_seg_len=0),
        dict(penalty=-1.0),
        dict(min_seg_len=5, max_seg_len=4),
        dict(ridge=0.0),
    ):
        with pytest.raises(ValueError):
            ChampConfig(**bad)
