"""Hyperparameter sweeps: every (setting, seed) pair in ONE compiled call.

``sweep(train_fn, keys, hparams)`` flattens the H settings x S seeds into one
batch of ``H * S`` runs, ``jax.vmap``s ``train_fn`` over it and, when several
devices exist, shards that batch over a 1-D :class:`jax.sharding.Mesh` of the
devices (a :class:`~jax.sharding.NamedSharding` on the batch axis, the batch
padded to a multiple of the device count). Runs are independent, so sharding
the batch axis needs no communication and cannot change any run's result
(``tests/test_sweep.py`` checks sharded == unsharded with 4 host devices).

Every setting is trained with the same S seeds (common random numbers: the
settings are compared on the same initialisations and environment draws).

Helpers:

* :func:`grid` builds the cartesian product of hyperparameter values as a
  stacked :class:`hypejax.ppo.PPOHParams` (leading axis H);
* :func:`settings` lists the settings of stacked hparams as dicts;
* :func:`summarize` / :func:`to_markdown` reduce PPO outputs to a table of the
  final return (mean and std over seeds) per setting.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hypejax.ppo import PPOConfig, PPOHParams

__all__ = [
    "BATCH_AXIS",
    "batch_mesh",
    "sweep",
    "grid",
    "settings",
    "final_returns",
    "summarize",
    "to_markdown",
]

BATCH_AXIS = "batch"


def batch_mesh(devices: Sequence[Any] | None = None) -> Mesh:
    """A 1-D mesh (axis ``"batch"``) over ``devices`` (default: all of ``jax.devices()``)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("batch_mesh needs at least one device")
    return Mesh(np.asarray(devs), (BATCH_AXIS,))


def _leading(tree: Any, name: str) -> int:
    leaves = jax.tree.leaves(tree)
    if not leaves:
        raise ValueError(f"{name} has no array leaves")
    sizes = set()
    for x in leaves:
        shape = jnp.shape(x)
        if len(shape) == 0:
            raise ValueError(
                f"every leaf of {name} needs a leading sweep axis; got a scalar leaf"
            )
        sizes.add(shape[0])
    if len(sizes) != 1:
        raise ValueError(f"the leaves of {name} have different leading axes {sorted(sizes)}")
    return sizes.pop()


def _key_count(keys: Any) -> int:
    keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        if keys.ndim != 1:
            raise ValueError(f"keys must be a 1-D array of typed keys [S], got shape {keys.shape}")
        return keys.shape[0]
    if keys.ndim != 2 or keys.shape[1] != 2 or keys.dtype != jnp.uint32:
        raise ValueError(
            "keys must be typed keys [S] (jax.random.split(jax.random.key(0), S)) or raw "
            f"uint32 keys [S, 2]; got {keys.dtype}{list(keys.shape)}"
        )
    return keys.shape[0]


def _pad(tree: Any, n: int) -> Any:
    """Pad the leading axis of every leaf to ``n`` by repeating element 0
    (the padded runs are computed and thrown away)."""

    def pad(x):
        extra = n - x.shape[0]
        if extra == 0:
            return x
        return jnp.concatenate([x, jnp.repeat(x[:1], extra, axis=0)], axis=0)

    return jax.tree.map(pad, tree)


@functools.lru_cache(maxsize=32)
def _compiled(train_fn: Callable, with_hparams: bool, mesh: Mesh | None) -> Callable:
    fn = jax.vmap(train_fn) if with_hparams else jax.vmap(lambda k: train_fn(k))
    if mesh is None:
        return jax.jit(fn)
    sh = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    n_in = 2 if with_hparams else 1
    return jax.jit(fn, in_shardings=(sh,) * n_in, out_shardings=sh)


def sweep(
    train_fn: Callable[..., Any],
    keys: jax.Array,
    hparams: Any = None,
    mesh: Mesh | None = None,
    shard: bool = True,
) -> Any:
    """Run ``train_fn(key, hp)`` for every setting x seed in one compiled call.

    Args:
        train_fn: pure, jittable ``train(key, hparams) -> pytree`` (e.g. the
            ``train`` of :func:`hypejax.ppo.make_train`), or ``train(key)``
            when ``hparams`` is None. Keep the same function object between
            calls to reuse its compiled code.
        keys: S PRNG keys, typed ``[S]`` or raw ``uint32[S, 2]``; setting h,
            seed s uses ``keys[s]``.
        hparams: pytree whose leaves all have the leading axis H (e.g. from
            :func:`grid`); None runs the S seeds only.
        mesh: the 1-D device mesh to shard the flattened batch over (its one
            axis is the batch); default :func:`batch_mesh` of all devices.
        shard: False runs everything on the default device, unsharded.

    Returns:
        ``train_fn``'s output with leading axes ``[H, S, ...]`` (``[S, ...]``
        when ``hparams`` is None), as (possibly sharded) ``jax.Array``s.

    Raises:
        ValueError: keys of the wrong shape, hparams leaves with different
            leading axes, or a mesh that is not 1-D.
    """
    if not callable(train_fn):
        raise TypeError(f"train_fn must be callable, got {type(train_fn).__name__}")
    n_seeds = _key_count(keys)
    if n_seeds < 1:
        raise ValueError("sweep needs at least one key")
    if hparams is not None:
        n_set = _leading(hparams, "hparams")
        # Setting-major flattening: run b = h * S + s.
        flat_keys = jnp.tile(keys, (n_set,) + (1,) * (keys.ndim - 1))
        flat_hp = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x), n_seeds, axis=0), hparams)
        lead: tuple[int, ...] = (n_set, n_seeds)
    else:
        flat_keys, flat_hp, lead = keys, None, (n_seeds,)
    batch = int(np.prod(lead))

    if shard:
        mesh = batch_mesh() if mesh is None else mesh
        if not isinstance(mesh, Mesh) or len(mesh.axis_names) != 1:
            raise ValueError(f"mesh must be a 1-D jax.sharding.Mesh, got {mesh!r}")
        if mesh.axis_names != (BATCH_AXIS,):
            mesh = Mesh(mesh.devices.reshape(-1), (BATCH_AXIS,))
        n_dev = mesh.devices.size
        if n_dev == 1:
            mesh = None
    else:
        mesh, n_dev = None, 1
    padded = -(-batch // n_dev) * n_dev
    args = (flat_keys,) if flat_hp is None else (flat_keys, flat_hp)
    args = _pad(args, padded)
    out = _compiled(train_fn, flat_hp is not None, mesh)(*args)
    return jax.tree.map(lambda x: x[:batch].reshape(lead + x.shape[1:]), out)


def grid(base: PPOConfig | PPOHParams | None = None, **axes: Sequence[float]) -> PPOHParams:
    """Cartesian product of PPO hyperparameter values, stacked for :func:`sweep`.

    ``grid(lr=[1e-3, 3e-4], ent_coef=[0.0, 0.01])`` -> a :class:`PPOHParams`
    whose fields are float32[4]; the fields not named keep ``base``'s value
    (default ``PPOConfig()``). The first named axis varies slowest (row-major,
    like ``itertools.product``), so setting h of the example is
    ``(lr[h // 2], ent_coef[h % 2])``.
    """
    if base is None:
        base_hp = PPOConfig().hparams()
    elif isinstance(base, PPOConfig):
        base_hp = base.hparams()
    elif isinstance(base, PPOHParams):
        base_hp = base
    else:
        raise TypeError(f"base must be a PPOConfig, PPOHParams or None, got {type(base).__name__}")
    names = {f.name for f in dataclasses.fields(PPOHParams)}
    unknown = sorted(set(axes) - names)
    if unknown:
        raise ValueError(f"unknown PPO hyperparameters {unknown}; known: {sorted(names)}")
    values = {}
    for name, vals in axes.items():
        if isinstance(vals, (str, bytes)) or not hasattr(vals, "__len__"):
            raise TypeError(f"grid axis {name!r} must be a sequence of numbers, got {vals!r}")
        vals = [float(v) for v in vals]
        if not vals:
            raise ValueError(f"grid axis {name!r} is empty")
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"grid axis {name!r} has non-finite values {vals}")
        values[name] = vals
    combos = list(itertools.product(*values.values())) if values else [()]
    hps = [base_hp.replace(**dict(zip(values, combo))) for combo in combos]
    return PPOHParams.stack(hps)


def settings(hparams: Any, names: Sequence[str] | None = None) -> list[dict[str, float]]:
    """The H settings of stacked hparams as dicts ``{field: float}``.

    ``names`` restricts the fields (default: those that vary across settings,
    or all if none vary).
    """
    n = _leading(hparams, "hparams")
    if dataclasses.is_dataclass(hparams):
        fields = {f.name: np.asarray(getattr(hparams, f.name)) for f in dataclasses.fields(hparams)}
    elif isinstance(hparams, dict):
        fields = {k: np.asarray(v) for k, v in hparams.items()}
    else:
        raise TypeError(f"settings expects a dataclass or dict of arrays, got {type(hparams).__name__}")
    if names is None:
        names = [k for k, v in fields.items() if v.ndim == 1 and len(np.unique(v)) > 1]
        names = names or list(fields)
    missing = [k for k in names if k not in fields]
    if missing:
        raise ValueError(f"unknown hparam names {missing}")
    return [{k: float(fields[k][h]) for k in names} for h in range(n)]


def final_returns(output: Any, tail: int = 5) -> np.ndarray:
    """Final return of every run of a (swept) PPO output.

    ``output.metrics["mean_return"]`` and ``["episodes"]`` have shape
    ``[..., num_updates]``; the final return of a run is the episode-weighted
    mean return over its last ``tail`` updates (NaN if no episode finished
    there). Returns float64 ``[...]`` (e.g. ``[H, S]``).
    """
    if tail < 1:
        raise ValueError(f"tail must be >= 1, got {tail}")
    m = getattr(output, "metrics", None)
    if not isinstance(m, dict) or "mean_return" not in m or "episodes" not in m:
        raise TypeError("final_returns expects a PPO TrainOutput with metrics mean_return/episodes")
    ret = np.asarray(m["mean_return"], np.float64)[..., -tail:]
    n = np.asarray(m["episodes"], np.float64)[..., -tail:]
    tot = n.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(tot > 0, (ret * n).sum(-1) / np.maximum(tot, 1), np.nan)


def summarize(
    output: Any, hparams: Any, tail: int = 5, names: Sequence[str] | None = None
) -> list[dict[str, Any]]:
    """One row per setting: the setting's values, ``mean`` and ``std``
    (population std over seeds, ignoring NaN runs) of :func:`final_returns`,
    ``seeds`` (runs with a finite final return) and ``finite`` (every run's
    losses stayed finite). ``output`` has leading axes ``[H, S]``."""
    fr = final_returns(output, tail)
    if fr.ndim != 2:
        raise ValueError(f"summarize expects outputs with leading axes [H, S], got {fr.shape}")
    rows = []
    fin = np.asarray(getattr(output, "finite", np.ones(fr.shape, bool)))
    for h, setting in enumerate(settings(hparams, names)):
        vals = fr[h][np.isfinite(fr[h])]
        rows.append(
            {
                **setting,
                "mean": float(vals.mean()) if vals.size else float("nan"),
                "std": float(vals.std()) if vals.size else float("nan"),
                "seeds": int(vals.size),
                "finite": bool(fin[h].all()),
            }
        )
    return rows


def to_markdown(rows: list[dict[str, Any]], sort_by: str | None = "mean") -> str:
    """A Markdown table of :func:`summarize` rows (best ``sort_by`` first)."""
    if not rows:
        raise ValueError("no rows to format")
    if sort_by is not None:
        rows = sorted(rows, key=lambda r: np.inf if np.isnan(r[sort_by]) else -r[sort_by])
    cols = list(rows[0])

    def fmt(v):
        if isinstance(v, bool):
            return "yes" if v else "NO"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    head = "| " + " | ".join(cols) + " |\n|" + "---|" * len(cols) + "\n"
    return head + "".join("| " + " | ".join(fmt(r[c]) for c in cols) + " |\n" for r in rows)
