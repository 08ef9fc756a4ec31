"""Presets as data: the overlay mechanism and the presets it builds."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import pytest

from hypejax import loop, presets


def _get(obj, path):
    for part in path.split("."):
        obj = obj[int(part)] if isinstance(obj, tuple) else getattr(obj, part)
    return obj


@pytest.mark.parametrize("env,full,quick", [("breakout", presets.BREAKOUT_LOOP, presets.BREAKOUT_LOOP_QUICK),
                                             ("pusher", presets.PUSHER_LOOP, presets.PUSHER_LOOP_QUICK)])
def test_quick_is_full_with_exactly_its_overlay(env, full, quick):
    q = presets.quick(env)
    assert isinstance(q, loop.HyPEConfig) and presets.full(env) == full
    for path, value in quick.items():
        assert _get(q, path) == value
    # Undo the overlay: every other field is the full preset's.
    undone = presets.overlay(q, {p: _get(full, p) for p in quick})
    assert undone == full


def test_overlay_sets_nested_fields_and_tuple_items():
    c = presets.overlay(presets.BREAKOUT_LOOP, {"evaluation.1.es.population_size": 12, "random_frames": 7})
    assert c.evaluation[1].es.population_size == 12 and c.random_frames == 7
    assert c.evaluation[0] == presets.BREAKOUT_LOOP.evaluation[0]
    assert presets.BREAKOUT_LOOP.evaluation[1].es.population_size == 10  # presets are values: unchanged
    for bad in ("evaluation.5.name", "evaluation.x", "random_framez", "env_name.upper"):
        with pytest.raises(KeyError, match="preset path"):
            presets.overlay(presets.BREAKOUT_LOOP, {bad: 1})
    with pytest.raises(ValueError, match="positive int"):
        presets.overlay(presets.BREAKOUT_LOOP, {"random_frames": 0})  # the config's own checks run


def test_presets_per_domain_and_perception():
    assert presets.full("pusher", "pixels").env_name == "Pusher-pixels"
    assert presets.quick("pusher", "pixels").perception == "pixels"
    assert presets.full("Pusher").perception == "state"
    with pytest.raises(ValueError, match="pixels only"):
        presets.full("breakout", "state")
    with pytest.raises(ValueError, match="no preset"):
        presets.full("pong")
    # One record of shared constants: the configs read it.
    assert presets.BREAKOUT_LOOP.mask_size == presets.BREAKOUT.mask_size
    assert presets.BREAKOUT_LOOP.evaluation[1].option_env.eps_prox == presets.BREAKOUT.eps_prox
    assert presets.PUSHER_LOOP.null_tol == presets.PUSHER.null_tol
    assert presets.PUSHER_LOOP.mask_size == presets.PUSHER.mask_size
    assert dataclasses.is_dataclass(presets.BREAKOUT) and hash(presets.BREAKOUT_LOOP)


def test_the_pusher_mask_hides_the_gripper_with_a_pixel_of_tracking_error():
    # A rim of the gripper left by its mask moves with it, and discovery finds
    # it as a new object; the block and the target stay visible beside it.
    import envs
    from hypejax import extractors as ex

    env, params = envs.make("Pusher-pixels")
    _, state = env.reset(jax.random.key(0), params)
    frame = env.render(state, params)
    g = np.asarray(state.gripper, np.float32)
    for dr in (-1.0, 0.0, 1.0):
        for dc in (-1.0, 0.0, 1.0):
            m = ex.mask_objects(frame[None], jnp.asarray([[g + [dr, dc]]]), presets.PUSHER.mask_size)[0]
            assert not np.any(np.isclose(np.asarray(m), 1.0 / 3.0)), (dr, dc)
            assert np.isclose(np.asarray(m), 2.0 / 3.0).sum() == np.isclose(np.asarray(frame), 2.0 / 3.0).sum()
