"""Configs refuse values that would train "successfully" into nonsense, naming the field."""

from __future__ import annotations

import math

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
