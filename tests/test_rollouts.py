"""The one recorder and scorer: determinism, schema, policies of one scan."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import envs
from hypejax import hierarchy, rollouts


@pytest.fixture(scope="module")
def breakout():
    return envs.make("Breakout", max_steps_in_episode=200)


def test_record_is_deterministic_and_holds_options(breakout):
    env, params = breakout
    h = hierarchy.hierarchy(env.num_actions)
    a = rollouts.record(env, params, jax.random.PRNGKey(0), 400, h, 9.0)
    b = rollouts.record(env, params, jax.random.PRNGKey(0), 400, h, 9.0)
    c = rollouts.record(env, params, jax.random.PRNGKey(1), 400, h, 9.0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.actions, c.actions)
    assert len(a) == 400 and a.obs.shape == (400, 84, 84) and a.true_pos is None and a.rendered is None
    # Empty hierarchy: the options are the primitives; a new hold changes it.
    np.testing.assert_array_equal(a.options, a.actions)
    changes = np.flatnonzero(np.diff(a.actions) != 0)
    assert 400 / 20 < len(changes) < 400 / 4  # mean hold 9
    assert a.done.sum() >= 1  # 200-step episodes


def test_truth_and_render_add_outputs_without_changing_the_recording(breakout):
    env, params = breakout
    h = hierarchy.hierarchy(env.num_actions)
    plain = rollouts.record(env, params, jax.random.PRNGKey(3), 300, h, 9.0)
    truth = rollouts.record(env, params, jax.random.PRNGKey(3), 300, h, 9.0, truth=True)
    np.testing.assert_array_equal(plain.obs, truth.obs)
    np.testing.assert_array_equal(plain.actions, truth.actions)
    assert set(truth.true_pos) >= {"paddle", "ball"} and truth.true_pos["paddle"].shape == (300, 2)
    shown = rollouts.play(env, params, jax.random.PRNGKey(0), h, 0, 50)
    np.testing.assert_array_equal(shown.rendered, shown.obs)  # Breakout observes its rendered frame


def test_concatenate_marks_the_seams(breakout):
    env, params = breakout
    h = hierarchy.hierarchy(env.num_actions)
    a = rollouts.record(env, params, jax.random.PRNGKey(0), 50, h, 9.0)
    b = rollouts.record(env, params, jax.random.PRNGKey(1), 30, h, 9.0)
    c = rollouts.concatenate([a, b, a])
    assert len(c) == 130 and c.done[49] and c.done[79]
    np.testing.assert_array_equal(c.obs[50:80], b.obs)
    assert not rollouts.valid_steps(c.done)[50] and rollouts.valid_steps(c.done)[49]
    with pytest.raises(ValueError, match="at least one"):
        rollouts.concatenate([])


def test_bad_input(breakout):
    env, params = breakout
    h = hierarchy.hierarchy(env.num_actions)
    with pytest.raises(ValueError, match="num_frames"):
        rollouts.record(env, params, jax.random.PRNGKey(0), 0, h, 9.0)
    with pytest.raises(ValueError, match="hold_mean"):
        rollouts.record(env, params, jax.random.PRNGKey(0), 10, h, 0.5)
    with pytest.raises(ValueError, match="hold_dist"):
        rollouts.record(env, params, jax.random.PRNGKey(0), 10, h, 9.0, hold_dist="poisson")


def test_heatmap_of_a_learned_perception(breakout):
    from hypejax import extractors as ex
    from hypejax import perception as pe

    env, params = breakout
    d = rollouts.record(env, params, jax.random.PRNGKey(0), 8, hierarchy.hierarchy(env.num_actions), 9.0)
    cfg = ex.ExtractorConfig()
    net = ex.init_extractor(jax.random.PRNGKey(1), cfg)
    plain = pe.from_extractor(net, cfg)
    hm = pe.heatmap(plain, d.obs)
    assert hm.ndim == 3 and hm.shape[0] == 8 and hm.dtype == np.float32
    np.testing.assert_allclose(hm, np.asarray(ex.heatmaps(net, ex.preprocess(d.obs, cfg), cfg)), rtol=1e-6)
    # Masked: the first object's box is painted with the background first.
    bg = ex.background_frame(d.obs)
    masked = pe.learned(pe.MaskedExtractor(cfg, (plain.extractor,), (3, 9)),
                        {"net": net, "masks": {"0": net}, "background": bg})
    pts = pe.positions(plain, d.obs)
    painted = ex.mask_objects(d.obs, pts[:, None], (3, 9), bg)
    np.testing.assert_allclose(pe.heatmap(masked, d.obs),
                               np.asarray(ex.heatmaps(net, ex.preprocess(painted, cfg), cfg)), rtol=1e-6)
    with pytest.raises(ValueError, match="learned by discovery"):
        pe.heatmap(pe.state_slice(0), d.obs)
