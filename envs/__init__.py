"""Pure-functional, jitted JAX environments of the HyPE paper (gymnax 1.0 style API).

    import envs
    env, params = envs.make("Breakout")        # 84x84 uint8 frames
    env, params = envs.make("Breakout-state")  # perfect-perception vector
    env, params = envs.make("Pusher")          # perfect-perception positions
    env, params = envs.make("Pusher-pixels")   # 84x84 float32 frames
    env, params = envs.make("ALE-Breakout")    # Atari Breakout (ale-py), 84x84 uint8

See :mod:`envs.core` for the API contract, :mod:`envs.breakout` and
:mod:`envs.pusher` for each domain and its differences from the paper's code.
"""

import importlib

from envs.core import Box, Discrete, EnvError, Environment, make, register, registered, rollout


def _lazy(module: str, cls: str, obs_kind: str):
    def factory():
        return getattr(importlib.import_module(module), cls)(obs_kind=obs_kind)

    return factory


register("Breakout", _lazy("envs.breakout", "Breakout", "pixels"))
register("Breakout-state", _lazy("envs.breakout", "Breakout", "state"))
register("Pusher", _lazy("envs.pusher", "Pusher", "state"))
register("Pusher-pixels", _lazy("envs.pusher", "Pusher", "pixels"))
# Atari Breakout through ale-py (the `ale` extra): a host-side emulator behind the same API.
register("ALE-Breakout", _lazy("envs.ale", "ALEBreakout", "pixels"))

__all__ = [
    "Box", "Discrete", "EnvError", "Environment", "make", "register", "registered", "rollout",
]
