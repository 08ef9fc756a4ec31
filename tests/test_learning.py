"""HyPE with perfect perception, end to end (slow: minutes each on 2 CPU cores).

Run one at a time: ``python -m pytest -q -m slow tests/test_learning.py -k pusher``.
Ground truth enters only here, as the expected displacements of each domain.
"""

import jax
import numpy as np
import pytest

from experiments import perfect_perception as pp

pytestmark = pytest.mark.slow


def _match(means, expected, tol):
    """Every expected displacement has a hypothesis within tol px, and vice versa."""
    means, expected = np.asarray(means, float), np.asarray(expected, float)
    d = np.linalg.norm(means[:, None] - expected[None], axis=-1)
    return bool((d.min(axis=0) <= tol).all() and (d.min(axis=1) <= tol).all())


@pytest.fixture(scope="module")
def pusher():
    return pp.learn_pusher_hierarchy(jax.random.key(0), verbose=True)


@pytest.fixture(scope="module")
def breakout():
    return pp.learn_breakout_hierarchy(jax.random.key(0), verbose=True)


def test_pusher_gripper_options(pusher):
    h, rep = pusher
    g = rep["gripper"]
    # 4 directions of 3 px (frame-skip 3 x 1 px) and "stay".
    assert _match(g["hypotheses"], [[0, 0], [-3, 0], [3, 0], [0, -3], [0, 3]], 0.5), g["hypotheses"]
    assert all(g["passed"]), g
    hl, hr = np.asarray(g["hit_learned"]), np.asarray(g["hit_random"])
    assert np.all(hl >= 2.0 * hr) and np.all(hl >= 0.5), (hl, hr)
    assert h.levels[0].num_options == 5


def test_pusher_block_options(pusher):
    h, rep = pusher
    b = rep["block"]
    assert b["num_hypotheses"] >= 4, b
    # The four push directions are among the hypotheses (3 px per step).
    expected = np.array([[-3, 0], [3, 0], [0, -3], [0, 3]], float)
    d = np.linalg.norm(np.asarray(b["hypotheses"])[:, None] - expected[None], axis=-1)
    assert (d.min(axis=0) <= 1.0).all(), b["hypotheses"]
    hl, hr = np.asarray(b["hit_learned"]), np.asarray(b["hit_random"])
    diff = np.asarray(b["learned"]) - np.asarray(b["random"])
    pushes = d.argmin(axis=0)
    # Pushes clearly above random and the causal test, for at least three of
    # the four directions: a PPO head that never sees its first push, even
    # when learned once more alone, stays at zero and is dropped.
    ok = (hl[pushes] >= 2.0 * hr[pushes] + 0.01) & np.asarray(b["passed"])[pushes]
    assert ok.sum() >= 3, (hl, hr, diff)
    assert h.depth >= 2 and h.levels[1].num_options == b["num_confirmed"] >= 3


def test_breakout_paddle_options(breakout):
    h, rep = breakout
    p = rep["paddle"]
    assert _match(p["hypotheses"], [[0, 0], [0, -2], [0, 2]], 0.5), p["hypotheses"]
    assert all(p["passed"]), p
    hl, hr = np.asarray(p["hit_learned"]), np.asarray(p["hit_random"])
    assert np.all(hl >= 1.5 * hr), (hl, hr)


def test_breakout_ball_option(breakout):
    h, rep = breakout
    b = rep["ball"]
    means = np.asarray(b["hypotheses"])
    # A bounce off the paddle sends the ball up (negative row velocity).
    assert b["num_hypotheses"] >= 1 and np.any(means[:, 0] < -0.5), means
    assert any(b["passed"]), b
    assert h.depth == 2
    # The Occam order stops at its first class: a linear policy on the
    # column offset (the paddle options move the paddle along columns), on
    # its 10k-frame budget (the last generation may overrun it by <= 10 x 200).
    assert [r["inputs"] for r in b["ladder"]] == [("relative.col",)], b["ladder"]
    assert b["train_frames"] <= 10_000 + 10 * 200, b["train_frames"]
    # The paper's 244 blocks per 5-ball game within 40k frames in all
    # (random data, paddle options, the ball's proposal data, its search and
    # both causal tests). Measured (seeds 0-4, 20k-step games, 2026-12-16):
    # 259-364; random paddle options ~0.5-1.9.
    assert rep["total_frames"] <= 40_000, rep["total_frames"]
    x = rep["extrinsic"]
    assert max(x["blocks_per_game_options"]) >= 244.0, x
    assert max(x["blocks_per_game_options"]) > 20.0 * x["blocks_per_game_random"], x


def test_pusher_reward_hypothesis(pusher):
    h, rep = pusher
    r = rep["reward"]
    # Sec. IV.A: block-target proximity correlates with the reward's
    # changepoints, and the change is +1 (the block reaches the target).
    assert r["num_hypotheses"] == 1 and abs(r["hypotheses"][0][0] - 1.0) < 1e-6, r
    assert r["hypothesis_counts"][0] >= 5


def test_pusher_reward_option_succeeds(pusher):
    # Sec. IV.A over the block options: the reward option passes Eq. (8) and
    # succeeds in most episodes, far above random block options. Seed 0
    # (2026-12-15): 87.5% greedy, 89% sampled vs 14% (the paper: 90-95%;
    # the loop's seeds: RESULTS.md).
    h, rep = pusher
    assert all(rep["reward"]["passed"]), rep["reward"]
    s = rep["success"]
    assert s["success_rate_option"] >= 0.4 and s["success_rate_option"] >= 3 * s["success_rate_random_block_options"], s
