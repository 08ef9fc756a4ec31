"""Configs refuse values that would train "successfully" into nonsense, naming the field."""

from __future__ import annotations

import math

import numpy as np

import pytest

from hypejax.es_policy import ESConfig
from hypejax.ppo import PPOConfig
from hypejax.proposal import ProposalConfig


@pytest.mark.parametrize("field,value", [
    ("lr", math.nan), ("lr", math.inf), ("lr", -1.0), ("clip_eps", math.nan), ("max_grad_norm", math.nan),
    ("max_grad_norm", math.inf), ("ent_coef", math.nan), ("ent_coef", -0.1), ("vf_coef", -0.5),
    ("adam_eps", -1e-5), ("adam_eps", 0.0),
])
def test_ppo_config_refuses_non_finite_or_out_of_range(field, value):
    with pytest.raises(ValueError, match=f"PPOConfig.{field}"):
        PPOConfig(**{field: value})


@pytest.mark.parametrize("value", [math.inf, math.nan, 0.0, -1.0])
def test_es_config_refuses_a_bad_step_size(value):
    with pytest.raises(ValueError, match="ESConfig.sigma0"):
        ESConfig(sigma0=value)


@pytest.mark.parametrize("field,value", [("eps_scale", math.nan), ("eps_floor", math.inf), ("eps_scale", -1.0)])
def test_proposal_config_refuses_bad_tolerances(field, value):
    with pytest.raises(ValueError, match=f"ProposalConfig.{field}"):
        ProposalConfig(**{field: value})


def test_valid_configs_are_accepted():
    PPOConfig(ent_coef=0.0, vf_coef=0.0)
    ESConfig(sigma0=2.0)
    ProposalConfig(eps_scale=0.0, eps_floor=0.0)


def test_import_hypejax_exposes_its_submodules():
    import hypejax

    assert callable(hypejax.loop.run) and callable(hypejax.presets.quick)
    assert "stages" in dir(hypejax)
    with pytest.raises(AttributeError, match="no attribute"):
        hypejax.nonexistent


@pytest.mark.parametrize("name,field,value", [
    ("Breakout", "max_steps_in_episode", 0), ("Breakout", "num_balls", 0), ("Breakout", "num_balls", "5"),
    ("Breakout-state", "max_steps_in_episode", -3), ("Pusher", "sub_steps", 0), ("Pusher", "max_steps_in_episode", 0),
    ("Pusher-pixels", "sub_steps", 2.5),
])
def test_env_params_refuse_counts_that_would_silently_break_the_game(name, field, value):
    import envs

    with pytest.raises(envs.EnvError, match=f"EnvParams.{field}"):
        envs.make(name, **{field: value})


def test_traced_env_params_are_left_to_the_env():
    import jax
    import jax.numpy as jnp

    import envs

    _, p = envs.make("Pusher")
    batched = jax.vmap(lambda m: p.replace(max_steps_in_episode=m))(jnp.array([10, 20]))
    assert batched.max_steps_in_episode.shape == (2,)


@pytest.mark.parametrize("value", [-1.0, -1e-9, math.nan, math.inf])
def test_evaluation_config_refuses_a_negative_or_non_finite_causal_threshold(value):
    from hypejax.evaluation import EvaluationConfig

    with pytest.raises(ValueError, match="EvaluationConfig.eps_causal.*causal_test=False"):
        EvaluationConfig(eps_causal=value)
    EvaluationConfig(eps_causal=0.0, causal_test=False)


@pytest.mark.parametrize("frames,match", [
    (np.full((40, 8, 8), np.nan, np.float32), "non-finite"),
    (np.where(np.arange(40)[:, None, None] == 7, np.inf, 0.5) * np.ones((40, 8, 8), np.float32), "frame 7"),
    (np.full((40, 8, 8), 200.0, np.float32), "look like 0..255"),
    (np.full((40, 8, 8), -0.5, np.float32), r"lie in \[0, 1\]"),
    (np.full((40, 8, 8), 300, np.int32), "0..255"),
])
def test_discover_refuses_frames_it_would_read_wrongly(frames, match):
    import jax

    from hypejax import discovery

    with pytest.raises(ValueError, match=match):
        discovery.discover(frames, np.zeros(40, np.int32), key=jax.random.PRNGKey(0), verbose=False)


def test_frames_on_another_scale_pass_with_an_input_scale():
    from hypejax import discovery

    discovery.check_frame_values(np.full((4, 8, 8), 200.0, np.float32), input_scale=1 / 255)
    discovery.check_frame_values(np.full((4, 8, 8), 255, np.uint8))
    discovery.check_frame_values(np.full((4, 8, 8), 1.0, np.float32))


@pytest.mark.parametrize("env_name,wrapping_to_a_move", [("Breakout", 2**32 + 2), ("Pusher", 2**32 + 3)])
@pytest.mark.parametrize("as_type", [int, np.int64, np.uint64])
def test_actions_beyond_int32_are_the_documented_no_op_not_a_wrapped_move(env_name, wrapping_to_a_move, as_type):
    import jax

    import envs

    env, params = envs.make(env_name)
    key = jax.random.PRNGKey(0)
    _, state = env.reset(key, params)
    noop = env.step(key, state, -1, params)[1]
    wrapped = env.step(key, state, as_type(wrapping_to_a_move), params)[1]
    move = env.step(key, state, wrapping_to_a_move - 2**32, params)[1]
    for a, b in zip(jax.tree.leaves(wrapped), jax.tree.leaves(noop)):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(move), jax.tree.leaves(noop)))


def test_env_errors_say_what_went_wrong():
    import jax

    import envs
    from envs.core import EnvError, rollout

    bk, bk_params = envs.make("Breakout")
    pu, pu_params = envs.make("Pusher")
    key = jax.random.PRNGKey(0)
    # Two classes both called EnvParams: the message names their modules.
    with pytest.raises(EnvError, match=r"envs\.pusher\.EnvParams.*expected envs\.breakout\.EnvParams"):
        bk.reset(key, pu_params)
    # A batch of states stepped without vmap.
    _, states = jax.vmap(bk.reset, in_axes=(0, None))(jax.random.split(key, 3), bk_params)
    with pytest.raises(EnvError, match="batch of 3 states.*jax.vmap"):
        bk.step(key, states, 0, bk_params)
    _, one = bk.reset(key, bk_params)
    bk.step(key, one, 0, bk_params)
    with pytest.raises(EnvError, match="num_steps must be a positive int, got -1"):
        rollout(bk, key, None, -1, bk_params)


@pytest.mark.parametrize("kw", [{"num_envs": 0}, {"num_steps": -1}, {"num_steps": 2.5}])
def test_scoring_refuses_bad_counts(kw):
    import jax

    import envs
    from hypejax import hierarchy, rollouts

    env, params = envs.make("Pusher")
    args = {"num_envs": 2, "num_steps": 4, **kw}
    with pytest.raises(ValueError, match=f"{next(iter(kw))} must be a positive int"):
        rollouts.score_options(env, params, jax.random.PRNGKey(0), hierarchy.hierarchy(5), **args)


@pytest.mark.parametrize("hidden", [(0,), (64, -1), [64], (2.5,)])
def test_evaluation_config_refuses_bad_layer_widths(hidden):
    from hypejax.evaluation import EvaluationConfig

    with pytest.raises(ValueError, match="EvaluationConfig.mlp_hidden"):
        EvaluationConfig(mlp_hidden=hidden)
    EvaluationConfig(mlp_hidden=())


@pytest.mark.parametrize("field,value", [("eps_prox", 0.0), ("eps_prox", math.nan), ("min_count", 0),
                                         ("min_count", 1.5), ("tol", -1.0), ("min_precision", 1.5)])
def test_reward_proposal_config_refuses_bad_values(field, value):
    from hypejax.proposal import RewardProposalConfig

    with pytest.raises(ValueError, match=f"RewardProposalConfig.{field}"):
        RewardProposalConfig(**{field: value})
