"""Safe checkpoints of pytrees: ``.npz`` arrays + a JSON manifest, never pickle.

A checkpoint is a directory holding

* ``arrays.npz``    every leaf of the pytree, keyed by its path (``np.load`` is
  called with ``allow_pickle=False``, so loading runs no code);
* ``manifest.json`` format version, the leaves' paths, shapes and dtypes, the
  SHA-256 of ``arrays.npz``, and caller metadata (e.g. the config a run was
  started with, the stage that produced it).

:func:`load` refuses, with a :class:`CheckpointError` that says why, a
checkpoint whose arrays were corrupted or truncated (hash), whose structure
differs from the template it is restored into (paths, shapes, dtypes), or
whose metadata differs from what the caller expects (e.g. another config).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Mapping

import jax
import numpy as np

FORMAT = "hypejax-checkpoint/1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupted or does not match what was asked."""


def _path_str(path: tuple) -> str:
    return "/".join(_key_str(k) for k in path) or "<root>"


def _key_str(k: Any) -> str:
    if isinstance(k, jax.tree_util.DictKey):
        return str(k.key)
    if isinstance(k, jax.tree_util.SequenceKey):
        return str(k.idx)
    if isinstance(k, jax.tree_util.GetAttrKey):
        return k.name
    return str(k)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(directory: str | os.PathLike, tree: Any, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``tree`` (any pytree of arrays/scalars) to ``directory``.

    The write is atomic per file (temporary name, then rename), so a run killed
    mid-write leaves either the previous checkpoint or none, never a torn one.
    ``metadata`` must be JSON-serialisable.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    arrays: dict[str, np.ndarray] = {}
    entries = []
    for path, leaf in leaves:
        name = _path_str(path)
        if name in arrays:
            raise CheckpointError(f"two leaves share the path {name!r}")
        arr = np.asarray(leaf)
        if arr.dtype == object:
            raise CheckpointError(f"leaf {name!r} is not an array (dtype object)")
        arrays[name] = arr
        entries.append({"path": name, "shape": list(arr.shape), "dtype": str(arr.dtype)})
    tmp = directory / "arrays.tmp.npz"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, directory / "arrays.npz")
    manifest = {
        "format": FORMAT,
        "leaves": entries,
        "sha256": _sha256(directory / "arrays.npz"),
        "metadata": dict(metadata or {}),
    }
    tmp = directory / "manifest.tmp.json"
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    os.replace(tmp, directory / "manifest.json")
    return directory


def read_manifest(directory: str | os.PathLike) -> dict:
    """The manifest of a checkpoint, checked for format; raises CheckpointError."""
    directory = Path(directory)
    mpath = directory / "manifest.json"
    if not mpath.exists():
        raise CheckpointError(f"no checkpoint at {directory} (manifest.json missing)")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"corrupted manifest {mpath}: {e}") from None
    if manifest.get("format") != FORMAT:
        raise CheckpointError(
            f"{mpath} has format {manifest.get('format')!r}, expected {FORMAT!r}"
        )
    return manifest


def load(
    directory: str | os.PathLike,
    like: Any = None,
    expect_metadata: Mapping[str, Any] | None = None,
) -> tuple[Any, dict]:
    """Load a checkpoint. Returns ``(tree, metadata)``.

    With a template ``like`` (a pytree of the same structure, e.g. freshly
    initialised parameters) the arrays are restored into its structure after
    checking paths, shapes and dtypes; without one a nested dict keyed by path
    components is returned. Every key of ``expect_metadata`` must match the
    stored metadata exactly.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    apath = directory / "arrays.npz"
    if not apath.exists():
        raise CheckpointError(f"checkpoint {directory} has no arrays.npz")
    digest = _sha256(apath)
    if digest != manifest["sha256"]:
        raise CheckpointError(
            f"checkpoint {directory} is corrupted: arrays.npz hash {digest[:12]}… "
            f"!= manifest {manifest['sha256'][:12]}…"
        )
    meta = manifest.get("metadata", {})
    for k, v in (expect_metadata or {}).items():
        # Round-trip through JSON so tuples and lists compare equal.
        want = json.loads(json.dumps(v))
        if meta.get(k) != want:
            raise CheckpointError(
                f"checkpoint {directory} was written with {k}={meta.get(k)!r}, "
                f"this run has {k}={want!r}; refusing to mix them"
            )
    with np.load(apath, allow_pickle=False) as data:
        arrays = {e["path"]: data[e["path"]] for e in manifest["leaves"]}
    if like is None:
        return _nest(arrays), meta
    leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
    names = [_path_str(p) for p, _ in leaves]
    if sorted(names) != sorted(arrays):
        missing = sorted(set(names) - set(arrays))
        extra = sorted(set(arrays) - set(names))
        raise CheckpointError(
            f"checkpoint {directory} does not match the expected structure: "
            f"missing {missing[:5]}, unexpected {extra[:5]}"
        )
    out = []
    for (path, leaf), name in zip(leaves, names):
        want = np.asarray(leaf)
        got = arrays[name]
        if got.shape != want.shape or got.dtype != want.dtype:
            raise CheckpointError(
                f"checkpoint {directory}: leaf {name!r} is {got.dtype}{list(got.shape)}, "
                f"expected {want.dtype}{list(want.shape)}"
            )
        out.append(got)
    return jax.tree_util.tree_unflatten(treedef, out), meta


def _nest(arrays: dict[str, np.ndarray]) -> Any:
    if list(arrays) == ["<root>"]:
        return arrays["<root>"]
    root: dict = {}
    for name, arr in arrays.items():
        node = root
        parts = name.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = arr
    return root
