"""Safe checkpoints of pytrees: ``.npz`` arrays + a JSON manifest, never pickle.

A checkpoint is a directory holding

* ``arrays.npz``    every leaf of the pytree, keyed by its path (read with
  ``allow_pickle=False``, so loading runs no code);
* ``manifest.json`` format version, the leaves' paths, shapes and dtypes, the
  SHA-256 of ``arrays.npz``, caller metadata (e.g. the config a run was
  started with, the stage that produced it) and ``manifest_sha256``, the
  SHA-256 of the manifest's own canonical JSON without that field.

Writes are atomic and durable: :func:`save` builds the whole directory under
a hidden temporary sibling name (``.name.tmp-<pid>-<random>``), fsyncs it,
then swaps it into place, so a process killed at any moment leaves the
previous complete checkpoint or the new complete one (plus, at worst, a
hidden leftover that readers ignore).

Reading checks everything before trusting anything: :func:`read_manifest`
refuses a manifest that is malformed or was edited (its own hash),
:func:`verify` also refuses arrays that were corrupted, truncated or differ
from the manifest, :func:`load` also refuses a structure that differs from
the template it is restored into and metadata that differs from what the
caller expects. Every refusal is a :class:`CheckpointError` naming the file
and what to do.

Static structure (frozen dataclasses, ``flax.struct.dataclass`` pytrees,
``flax.linen`` modules) is written by :func:`encode` as a JSON spec naming a
class and its fields, and rebuilt by :func:`decode` only from classes
explicitly :func:`register`-ed; :func:`save_tree` / :func:`load_tree` store
such a tree with its arrays. :func:`scan` lists the stage checkpoints of a
resumable run by the index recorded inside them.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import hashlib
import json
import os
import re
import secrets
import shutil
import sys
import zipfile
from pathlib import Path
from typing import Any, Mapping
from urllib.parse import quote

import jax
import jax.numpy as jnp
import numpy as np

FORMAT = "hypejax-checkpoint/2"
ARRAYS = "arrays.npz"
MANIFEST = "manifest.json"
TREE_KEY = "tree"  # metadata key reserved by save_tree for the structure spec

_FIX = "delete this stage folder to resume from the previous one, or start the run again"
_HEX64 = re.compile(r"[0-9a-f]{64}")
# Linux renameat2(2): swap two existing paths in one atomic step.
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2

# The only module-level mutable state: classes decode() may build.
_REGISTRY: dict[str, type] = {}


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupted or does not match what was asked."""


def _bad(where: Path, what: str) -> CheckpointError:
    """A refusal naming the file and the way out (the run cannot repair it)."""
    return CheckpointError(f"{where}: {what}; {_FIX}")


# ------------------------------------------------------------ leaf paths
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


def _is_key_array(x: Any) -> bool:
    """A typed JAX PRNG key array (``jax.random.key``), whose dtype numpy cannot hold."""
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _dtype_name(name: str, arr: np.ndarray) -> str:
    """``str(dtype)``, refused where ``np.dtype`` could not read it back (object,
    structured), so an unreadable checkpoint is never written."""
    d = arr.dtype
    if d == object:
        raise CheckpointError(f"leaf {name!r} is not an array (dtype object)")
    try:
        ok = np.dtype(str(d)) == d
    except (TypeError, ValueError, SyntaxError):
        ok = False
    if not ok:
        raise CheckpointError(f"leaf {name!r} has dtype {d!r}, which a checkpoint cannot record")
    return str(d)


# ----------------------------------------------------------- durability
def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory's entries (creations, renames) to disk.

    fsync of a file makes its bytes durable, not its name; after a power loss
    a renamed-in checkpoint could otherwise vanish. No-op where directories
    cannot be opened (Windows).
    """
    if os.name == "nt":
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _manifest_digest(manifest: Mapping[str, Any]) -> str:
    """SHA-256 of the manifest's canonical JSON without its own hash field."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(_canonical(body).encode()).hexdigest()


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An ``.npz`` that ``np.load`` reads, written member by member.

    Not ``np.savez(f, **arrays)``: a leaf named ``file`` or ``allow_pickle``
    would collide with its keyword arguments.
    """
    with open(path, "wb") as f:
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, arr in arrays.items():
                with zf.open(name + ".npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, arr, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def _write_text(path: Path, text: str) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two existing directories (Linux ``renameat2``
    ``RENAME_EXCHANGE``); False where the platform, libc or filesystem lacks it.

    A directory cannot be renamed over a non-empty one, and renaming the old
    one aside first leaves an instant with nothing at the name; the swap has
    no such instant.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


def _move_into_place(new: Path, target: Path) -> None:
    """Put the complete directory ``new`` at ``target``, replacing any old one."""
    parent = target.parent
    if not os.path.lexists(target):
        os.rename(new, target)
        fsync_dir(parent)
        return
    if _exchange(new, target):
        # ``new`` now holds the previous checkpoint, under a hidden name.
        fsync_dir(parent)
        shutil.rmtree(new)
        return
    # Fallback (no atomic swap): between these two renames nothing is at
    # ``target``; a kill there leaves the old checkpoint complete under the
    # hidden ``.old-`` name and the new one under ``.tmp-``.
    old = parent / f".{target.name}.old-{os.getpid()}-{secrets.token_hex(4)}"
    os.rename(target, old)
    try:
        os.replace(new, target)
    except BaseException:
        os.rename(old, target)  # put the previous checkpoint back
        raise
    fsync_dir(parent)
    shutil.rmtree(old)


def _json_normalised(metadata: Mapping[str, Any] | None) -> dict:
    """``metadata`` as it will read back from JSON (tuples -> lists, keys -> str),
    so the manifest hash is computed over exactly what a reader sees."""
    try:
        return json.loads(json.dumps(dict(metadata or {})))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint metadata is not JSON-serialisable: {e}") from None


def _write(directory: str | os.PathLike, arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any] | None) -> None:
    """Write ``arrays`` (name -> array) and ``metadata`` as one checkpoint, atomically."""
    target = Path(os.path.abspath(directory))
    if not target.name or target.name == "..":
        raise CheckpointError(f"{directory!s} does not name a checkpoint folder")
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise CheckpointError(f"{target} exists and is not a directory; refusing to replace it")
    entries = [{"path": n, "shape": list(a.shape), "dtype": _dtype_name(n, a)} for n, a in arrays.items()]
    meta = _json_normalised(metadata)
    parent = target.parent
    created = [p for p in (parent, *parent.parents) if not p.exists()]
    parent.mkdir(parents=True, exist_ok=True)
    for p in reversed(created):
        fsync_dir(p.parent)
    tmp = parent / f".{target.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        _write_npz(tmp / ARRAYS, arrays)
        manifest = {"format": FORMAT, "leaves": entries, "sha256": _sha256(tmp / ARRAYS), "metadata": meta}
        manifest["manifest_sha256"] = _manifest_digest(manifest)
        _write_text(tmp / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        fsync_dir(tmp)
        _move_into_place(tmp, target)
    except BaseException:
        # A clean failure leaves nothing behind; a kill leaves a hidden folder.
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def save(directory: str | os.PathLike, tree: Any, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``tree`` (any pytree of arrays/scalars) to ``directory``.

    The directory is built under a hidden temporary sibling and swapped into
    place (replacing any previous checkpoint there as a whole), so a run
    killed mid-write leaves either the previous checkpoint or the new one,
    never a torn one. ``metadata`` must be JSON-serialisable. Leaves are named
    by their pytree path; typed PRNG keys are refused (use :func:`save_tree`).
    """
    arrays: dict[str, np.ndarray] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = _path_str(path)
        if name in arrays:
            raise CheckpointError(f"two leaves share the path {name!r}")
        if _is_key_array(leaf):
            raise CheckpointError(f"leaf {name!r} is a typed PRNG key; save it with save_tree")
        arrays[name] = np.asarray(leaf)
    _write(directory, arrays, metadata)
    return Path(directory)


# --------------------------------------------------------------- reading
def _check_manifest(mpath: Path, m: dict) -> None:
    """Every field the readers use, with the type they use it as."""
    leaves = m.get("leaves")
    if not isinstance(leaves, list):
        raise _bad(mpath, '"leaves" is missing or not a list')
    seen: set[str] = set()
    for i, e in enumerate(leaves):
        if not isinstance(e, dict):
            raise _bad(mpath, f"leaves[{i}] is not an object")
        if not isinstance(e.get("path"), str):
            raise _bad(mpath, f'leaves[{i}] has no string "path"')
        if e["path"] in seen:
            raise _bad(mpath, f"leaf path {e['path']!r} is listed twice")
        seen.add(e["path"])
        shape = e.get("shape")
        if not (isinstance(shape, list) and all(type(s) is int and s >= 0 for s in shape)):
            raise _bad(mpath, f'leaves[{i}] ({e["path"]!r}) has no "shape" list of non-negative ints')
        if not isinstance(e.get("dtype"), str):
            raise _bad(mpath, f'leaves[{i}] ({e["path"]!r}) has no string "dtype"')
        try:
            dt = np.dtype(e["dtype"])
        except (TypeError, ValueError, SyntaxError):
            raise _bad(mpath, f'leaves[{i}] ({e["path"]!r}) has unknown dtype {e["dtype"]!r}') from None
        if dt == object:
            raise _bad(mpath, f'leaves[{i}] ({e["path"]!r}) has dtype object, which would need pickle')
    if not (isinstance(m.get("sha256"), str) and _HEX64.fullmatch(m["sha256"])):
        raise _bad(mpath, '"sha256" is missing or not a SHA-256 hex string')
    if not isinstance(m.get("metadata"), dict):
        raise _bad(mpath, '"metadata" is missing or not an object')


def read_manifest(directory: str | os.PathLike) -> dict:
    """The manifest of a checkpoint, checked for format, integrity (its own
    hash) and shape of every field; raises CheckpointError."""
    directory = Path(directory)
    mpath = directory / MANIFEST
    if not mpath.is_file():
        raise CheckpointError(f"no checkpoint at {directory} ({MANIFEST} missing)")
    try:
        manifest = json.loads(mpath.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"corrupted manifest {mpath}: {e}; {_FIX}") from None
    except OSError as e:
        raise CheckpointError(f"cannot read {mpath}: {e}") from None
    if not isinstance(manifest, dict):
        raise CheckpointError(f"corrupted manifest {mpath}: not a JSON object; {_FIX}")
    # Format first: a manifest of another version has no (or another) hash.
    if manifest.get("format") != FORMAT:
        raise CheckpointError(
            f"{mpath} has format {manifest.get('format')!r}, expected {FORMAT!r}: it was written by "
            f"another version of hypejax and cannot be read; {_FIX}"
        )
    stored = manifest.get("manifest_sha256")
    if not isinstance(stored, str) or stored != _manifest_digest(manifest):
        raise _bad(mpath, "the file was edited or corrupted after it was written (its manifest_sha256 "
                          "does not match its content)")
    _check_manifest(mpath, manifest)
    return manifest


def _npy_header(f: Any) -> tuple[tuple[int, ...], np.dtype]:
    version = np.lib.format.read_magic(f)
    # Version 3.0 differs from 2.0 only in the header's text encoding.
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, _, dtype = read(f)
    return shape, dtype


def _stored_dtype_ok(got: np.dtype, want: np.dtype) -> bool:
    """The ``.npy`` format writes extension dtypes (bfloat16, float8...) as raw
    void bytes of their size; those are restored with ``view``."""
    return got == want or (want.isbuiltin == 2 and got.kind == "V" and got.names is None
                           and got.itemsize == want.itemsize)


def verify(directory: str | os.PathLike) -> dict:
    """Full validity check of a checkpoint without loading it; returns the manifest.

    The manifest (:func:`read_manifest`), the hash of ``arrays.npz``, and that
    the archive holds exactly the listed leaves with the listed shapes and
    dtypes (read from their headers, not their data).
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    apath = directory / ARRAYS
    if not apath.is_file():
        raise _bad(apath, f"missing (checkpoint {directory} has no {ARRAYS})")
    try:
        digest = _sha256(apath)
    except OSError as e:
        raise CheckpointError(f"cannot read {apath}: {e}") from None
    if digest != manifest["sha256"]:
        raise CheckpointError(
            f"checkpoint {directory} is corrupted: {ARRAYS} hash {digest[:12]}… "
            f"!= manifest {manifest['sha256'][:12]}…; {_FIX}"
        )
    try:
        with zipfile.ZipFile(apath) as zf:
            names = zf.namelist()
            listed = {e["path"] + ".npy": e for e in manifest["leaves"]}
            if len(names) != len(set(names)):
                raise _bad(apath, "the archive lists a member twice")
            missing = sorted(set(listed) - set(names))
            extra = sorted(set(names) - set(listed))
            if missing or extra:
                raise _bad(apath, f"does not hold the leaves of the manifest: missing {missing[:5]}, "
                                  f"unexpected {extra[:5]}")
            for member, e in listed.items():
                with zf.open(member) as f:
                    shape, dtype = _npy_header(f)
                want = np.dtype(e["dtype"])
                if list(shape) != e["shape"] or not _stored_dtype_ok(dtype, want):
                    raise _bad(apath, f"leaf {e['path']!r} is {dtype}{list(shape)}, the manifest says "
                                      f"{e['dtype']}{e['shape']}")
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError, OSError) as e:
        if isinstance(e, CheckpointError):
            raise
        raise _bad(apath, f"not a readable .npz archive ({type(e).__name__}: {e})") from None
    return manifest


def _read_arrays(directory: Path, manifest: dict) -> dict[str, np.ndarray]:
    """The leaves of a verified checkpoint, by path, in manifest order."""
    apath = directory / ARRAYS
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(apath) as zf:
            for e in manifest["leaves"]:
                with zf.open(e["path"] + ".npy") as f:
                    arr = np.lib.format.read_array(f, allow_pickle=False)
                want = np.dtype(e["dtype"])
                out[e["path"]] = arr if arr.dtype == want else arr.view(want)
    except (zipfile.BadZipFile, KeyError, ValueError, EOFError, OSError) as e:
        # Only reachable if the file changed after verify(), or was crafted.
        raise _bad(apath, f"not a readable .npz archive ({type(e).__name__}: {e})") from None
    return out


def _check_expected(directory: Path, meta: dict, expect_metadata: Mapping[str, Any] | None) -> None:
    for k, v in (expect_metadata or {}).items():
        # Round-trip through JSON so tuples and lists compare equal.
        want = json.loads(json.dumps(v))
        if meta.get(k) != want:
            raise CheckpointError(
                f"checkpoint {directory} was written with {k}={meta.get(k)!r}, "
                f"this run has {k}={want!r}; refusing to mix them"
            )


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
    manifest = verify(directory)
    meta = manifest["metadata"]
    _check_expected(directory, meta, expect_metadata)
    arrays = _read_arrays(directory, manifest)
    if like is None:
        return _nest(directory, arrays), meta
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


def _nest(directory: Path, arrays: dict[str, np.ndarray]) -> Any:
    if list(arrays) == ["<root>"]:
        return arrays["<root>"]
    root: dict = {}
    for name, arr in arrays.items():
        node = root
        parts = name.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                break
        if not isinstance(node, dict) or isinstance(node.get(parts[-1]), dict):
            # Keys containing "/" can make one leaf's path a prefix of another's.
            raise CheckpointError(f"checkpoint {directory}: leaf path {name!r} clashes with another "
                                  "leaf; load it with a template (like=...)")
        node[parts[-1]] = arr
    return root


# ------------------------------------------------------ run directories
def confine(root: str | os.PathLike, name: str | os.PathLike) -> Path:
    """``root / name`` resolved, refused unless it lies strictly inside ``root``.

    For names that come from checkpoints or the command line: an absolute
    name, a ``..`` component or a symlink pointing elsewhere would otherwise
    let them read or delete outside the run directory.
    """
    rel = Path(name)
    if rel.is_absolute() or rel.anchor:
        raise CheckpointError(f"{str(name)!r} is an absolute path; expected a name inside {root}")
    if ".." in rel.parts:
        raise CheckpointError(f"{str(name)!r} contains '..'; expected a name inside {root}")
    try:
        base = Path(root).resolve()
        path = (base / rel).resolve()
    except (OSError, ValueError, RuntimeError) as e:  # NUL bytes, symlink loops
        raise CheckpointError(f"cannot resolve {str(name)!r} inside {root}: {e}") from None
    if path == base or not path.is_relative_to(base):
        raise CheckpointError(f"{str(name)!r} resolves to {path}, which is not inside {base} "
                              "(a symlink pointing elsewhere?)")
    return path


def scan(root: str | os.PathLike, index_key: str = "stage_index") -> tuple[list[tuple[int, Path]], list[tuple[Path, str]]]:
    """The checkpoints directly under ``root``: ``(valid, invalid)``.

    ``valid`` is ``[(index, path)]`` sorted by ``metadata[index_key]`` (the
    index recorded inside, not the folder name: ``100_x`` after ``99_x``), for
    each subdirectory that passes :func:`verify`. ``invalid`` is ``[(path,
    reason)]`` for the others (torn, edited, without an index): reported, not
    fatal, so a run can resume from the last good stage. Hidden names (the
    temporary folders of :func:`save`) are skipped; a missing ``root`` has no
    checkpoints. Two valid checkpoints with the same index raise
    CheckpointError: which one to resume from is ambiguous.
    """
    root = Path(root)
    if not root.exists():
        return [], []
    if not root.is_dir():
        raise CheckpointError(f"{root} is not a directory")
    valid: dict[int, Path] = {}
    invalid: list[tuple[Path, str]] = []
    for child in sorted(root.iterdir()):
        if child.name.startswith(".") or not child.is_dir():
            continue
        try:
            confine(root, child.name)
            manifest = verify(child)
        except CheckpointError as e:
            invalid.append((child, str(e)))
            continue
        idx = manifest["metadata"].get(index_key)
        if type(idx) is not int or idx < 0:
            invalid.append((child, f"{child / MANIFEST}: metadata has no non-negative integer "
                                   f"{index_key!r} (found {idx!r})"))
            continue
        if idx in valid:
            raise CheckpointError(f"{valid[idx]} and {child} both record {index_key}={idx}; "
                                  "delete the one that should not be resumed from")
        valid[idx] = child
    return sorted(valid.items()), invalid


# ------------------------------------------------- static structure spec
def _name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def register(cls: type) -> type:
    """Allow :func:`decode` to rebuild instances of the dataclass ``cls``.

    Usable as a class decorator (outermost, i.e. above ``@dataclass`` or
    ``@flax.struct.dataclass``, so it sees the finished class); returns
    ``cls``. Registering another class under the same ``module:qualname``
    replaces the earlier one (a reloaded module).
    """
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"register() takes a dataclass type, got {cls!r} (apply it above @dataclass)")
    _REGISTRY[_name(cls)] = cls
    return cls


def registered() -> tuple[str, ...]:
    """The names (``module:qualname``) of the registered classes, sorted."""
    return tuple(sorted(_REGISTRY))


def _is_flax_module(cls: type) -> bool:
    # A Module instance exists only if flax.linen was imported, so a lookup in
    # sys.modules avoids importing flax here.
    linen = sys.modules.get("flax.linen")
    return linen is not None and isinstance(cls, type) and issubclass(cls, linen.Module)


def _init_fields(cls: type) -> list[str]:
    """The fields a spec records: those ``cls(**fields)`` takes, minus a flax
    Module's ``parent``/``name`` (set by whichever module adopts it)."""
    skip = ("parent", "name") if _is_flax_module(cls) else ()
    return [f.name for f in dataclasses.fields(cls) if f.init and f.name not in skip]


def encode(obj: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """A JSON spec of ``obj`` and the arrays it refers to.

    ``None``/bool/int/float/str (numpy int, float and bool scalars become
    Python ones) are literal; ``tuple`` -> ``{"__tuple__": [...]}``, ``list``
    -> ``{"__list__": [...]}``, ``dict`` with str keys -> ``{"__dict__":
    [[key, value], ...]}`` (pairs, so the key order survives the manifest's
    sorted JSON); a JAX array -> ``{"__array__": path}``, a numpy array ->
    ``{"__ndarray__": path}`` (kept apart so it comes back as numpy with its
    dtype, which ``jnp.asarray`` would narrow from 64 bits); a typed PRNG key
    -> ``{"__key__": path, "impl": name}`` holding ``jax.random.key_data``; an
    instance of a :func:`register`-ed dataclass -> ``{"__class__": name,
    "fields": {...}}``. ``path`` is the "/"-joined position (each part
    percent-escaped, so paths are unique) under which the array is returned.
    Other numpy scalars become 0-d numpy arrays. Anything else, including
    subclasses of tuple/list/dict (namedtuples, FrozenDict) and unregistered
    dataclasses, raises CheckpointError.
    """
    arrays: dict[str, np.ndarray] = {}
    try:
        spec = _encode(obj, (), arrays)
    except RecursionError:
        raise CheckpointError("structure too deeply nested (or cyclic) to encode") from None
    return spec, arrays


def _encode(obj: Any, pos: tuple[str, ...], arrays: dict[str, np.ndarray]) -> Any:
    where = "/".join(pos) or "<root>"
    if obj is None or type(obj) in (bool, int, float, str):
        return obj
    if isinstance(obj, (np.bool_, np.integer, np.floating)):
        return obj.item()
    t = type(obj)
    if t is tuple or t is list:
        tag = "__tuple__" if t is tuple else "__list__"
        return {tag: [_encode(v, pos + (str(i),), arrays) for i, v in enumerate(obj)]}
    if t is dict:
        bad = [k for k in obj if type(k) is not str]
        if bad:
            raise CheckpointError(f"cannot encode the dict at {where}: key {bad[0]!r} is not a str")
        return {"__dict__": [[k, _encode(v, pos + (quote(k, safe=""),), arrays)] for k, v in obj.items()]}
    if isinstance(obj, (jax.Array, np.ndarray, np.generic)):
        path = where
        if _is_key_array(obj):
            arrays[path] = np.asarray(jax.random.key_data(obj))
            return {"__key__": path, "impl": str(jax.random.key_impl(obj))}
        arr = np.asarray(obj)
        _dtype_name(path, arr)
        arrays[path] = arr
        return {"__array__" if isinstance(obj, jax.Array) else "__ndarray__": path}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        name = _name(t)
        if _REGISTRY.get(name) is not t:
            raise CheckpointError(
                f"cannot encode the {name} at {where}: the class is not registered; decorate it with "
                "@hypejax.checkpoint.register (the one list of classes a checkpoint may rebuild)"
            )
        return {"__class__": name,
                "fields": {f: _encode(getattr(obj, f), pos + (f,), arrays) for f in _init_fields(t)}}
    raise CheckpointError(
        f"cannot encode a {t.__module__}.{t.__qualname__} at {where}: only None, bool, int, float, str, "
        "tuple, list, dict, arrays and registered dataclasses can be written"
    )


def decode(spec: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    """The inverse of :func:`encode`.

    Classes are looked up only in the registry (never imported by name), so
    a checkpoint cannot make this build anything that was not registered.
    Any malformed spec raises CheckpointError.
    """
    try:
        return _decode(spec, arrays)
    except RecursionError:
        raise CheckpointError("tree spec too deeply nested to decode") from None


def _array(spec: dict, key: str, arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    path = spec[key]
    if not isinstance(path, str) or path not in arrays:
        raise CheckpointError(f"tree spec refers to array {path!r}, which the checkpoint does not hold")
    return arrays[path]


def _decode(spec: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    if spec is None or type(spec) in (bool, int, float, str):
        return spec
    if not isinstance(spec, dict):
        raise CheckpointError(f"malformed tree spec: {type(spec).__name__} {str(spec)[:60]!r}")
    keys = set(spec)
    if keys == {"__tuple__"} or keys == {"__list__"}:
        (tag,) = keys
        if not isinstance(spec[tag], list):
            raise CheckpointError(f"malformed tree spec: {tag} is not a list")
        items = [_decode(s, arrays) for s in spec[tag]]
        return tuple(items) if tag == "__tuple__" else items
    if keys == {"__dict__"}:
        pairs = spec["__dict__"]
        if not (isinstance(pairs, list)
                and all(isinstance(p, list) and len(p) == 2 and isinstance(p[0], str) for p in pairs)):
            raise CheckpointError("malformed tree spec: __dict__ is not a list of [str, value] pairs")
        return {k: _decode(v, arrays) for k, v in pairs}
    if keys == {"__array__"}:
        return jnp.asarray(_array(spec, "__array__", arrays))
    if keys == {"__ndarray__"}:
        return np.array(_array(spec, "__ndarray__", arrays))
    if keys == {"__key__", "impl"}:
        data = _array(spec, "__key__", arrays)
        if not isinstance(spec["impl"], str):
            raise CheckpointError("malformed tree spec: the impl of a PRNG key is not a str")
        try:
            return jax.random.wrap_key_data(jnp.asarray(data), impl=spec["impl"])
        except Exception as e:  # jax's own errors for an unknown impl or key shape
            raise CheckpointError(f"tree spec holds a PRNG key of impl {spec['impl']!r} that cannot be "
                                  f"rebuilt: {e}") from None
    if keys == {"__class__", "fields"}:
        name, fields = spec["__class__"], spec["fields"]
        cls = _REGISTRY.get(name) if isinstance(name, str) else None
        if cls is None:
            raise CheckpointError(
                f"checkpoint names class {name!r}, which is not registered; refusing to build it "
                "(register it with @hypejax.checkpoint.register if it is yours)"
            )
        if not isinstance(fields, dict):
            raise CheckpointError(f"malformed tree spec: fields of {name} is not an object")
        want = _init_fields(cls)
        # A field added since (with a default) takes its default; any other difference is refused.
        defaulted = {f.name for f in dataclasses.fields(cls)
                     if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING}
        if not set(fields) <= set(want) or not set(want) - set(fields) <= defaulted:
            raise CheckpointError(
                f"checkpoint's {name} has fields {sorted(fields)}, the class has {sorted(want)}: it was "
                "written by another version of this code"
            )
        values = {k: _decode(v, arrays) for k, v in fields.items()}
        try:
            return cls(**values)
        except Exception as e:  # whatever the class's own checks raise
            raise CheckpointError(f"cannot rebuild {name} from the checkpoint: {type(e).__name__}: {e}") from None
    raise CheckpointError(f"malformed tree spec: an object with keys {sorted(keys)[:6]}")


def save_tree(directory: str | os.PathLike, tree: Any, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write any :func:`encode`-able ``tree`` (arrays and static structure).

    The spec goes into the manifest metadata under ``"tree"``, so the
    manifest's own hash covers it; that key is therefore reserved.
    """
    if metadata is not None and TREE_KEY in metadata:
        raise CheckpointError(f"metadata key {TREE_KEY!r} is reserved by save_tree")
    spec, arrays = encode(tree)
    _write(directory, arrays, {**(metadata or {}), TREE_KEY: spec})
    return Path(directory)


def load_tree(directory: str | os.PathLike, expect_metadata: Mapping[str, Any] | None = None) -> tuple[Any, dict]:
    """Read a :func:`save_tree` checkpoint: ``(tree, metadata)``, after the
    checks of :func:`verify` and ``expect_metadata`` as in :func:`load`."""
    directory = Path(directory)
    manifest = verify(directory)
    meta = dict(manifest["metadata"])
    if TREE_KEY not in meta:
        raise CheckpointError(f"checkpoint {directory} was not written by save_tree (no {TREE_KEY!r} in its "
                              "metadata); read it with load")
    spec = meta.pop(TREE_KEY)
    _check_expected(directory, meta, expect_metadata)
    return decode(spec, _read_arrays(directory, manifest)), meta
