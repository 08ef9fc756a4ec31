"""hypejax: HyPE (Hypothesis Proposal and Evaluation) in JAX.

A module per HyPE stage; every stage is a pure function over pytrees. The
submodules load on first use (``import hypejax; hypejax.loop.run(...)``), so
``import hypejax`` stays cheap.
"""

import importlib

__version__ = "0.1.0"

_SUBMODULES = (
    "agent", "brax_compat", "changepoints", "checkpoint", "data", "discovery", "es_policy", "evaluation", "extractors", "hierarchy",
    "initializers", "interactions", "loop", "networks", "option_env", "perception", "ppo", "presets",
    "progress", "proposal", "rewards", "rollouts", "runs", "stages", "sweep",
)
__all__ = ["load_policy", *_SUBMODULES]


def load_policy(run_dir, option=None, greedy=None):
    """The policy a run left in ``run_dir``: :func:`hypejax.agent.load_policy`."""
    return importlib.import_module("hypejax.agent").load_policy(run_dir, option, greedy)


def __getattr__(name: str):
    # PEP 562: a submodule on first attribute access.
    if name in _SUBMODULES:
        return importlib.import_module(f"hypejax.{name}")
    raise AttributeError(f"module 'hypejax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
