import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hypejax import checkpoint as ckpt


def _tree():
    return {
        "extractor": {"conv": {"kernel": jnp.arange(27.0).reshape(3, 3, 1, 3)}},
        "hyps": (jnp.array([[0.0, 2.0], [0.0, -2.0]]), jnp.array([0.5, 0.5])),
        "step": jnp.int32(7),
    }


def test_roundtrip_with_template(tmp_path):
    tree = _tree()
    ckpt.save(tmp_path / "c", tree, {"stage": "discovery", "seed": 3})
    got, meta = ckpt.load(tmp_path / "c", like=tree, expect_metadata={"seed": 3})
    assert meta["stage"] == "discovery"
    assert jax.tree.structure(got) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(tree)):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype


def test_roundtrip_without_template(tmp_path):
    ckpt.save(tmp_path / "c", _tree())
    got, _ = ckpt.load(tmp_path / "c")
    np.testing.assert_array_equal(got["hyps"]["1"], [0.5, 0.5])
    assert got["step"] == 7


def test_corrupted_arrays_refused(tmp_path):
    ckpt.save(tmp_path / "c", _tree())
    raw = bytearray((tmp_path / "c" / "arrays.npz").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "c" / "arrays.npz").write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="corrupted"):
        ckpt.load(tmp_path / "c")


def test_truncated_manifest_refused(tmp_path):
    ckpt.save(tmp_path / "c", _tree())
    m = tmp_path / "c" / "manifest.json"
    m.write_text(m.read_text()[:20])
    with pytest.raises(ckpt.CheckpointError, match="corrupted manifest"):
        ckpt.load(tmp_path / "c")


def test_mismatched_structure_and_metadata_refused(tmp_path):
    ckpt.save(tmp_path / "c", _tree(), {"config_hash": "abc"})
    other = _tree()
    other["extractor"]["conv"]["kernel"] = jnp.zeros((5, 5, 1, 3))
    with pytest.raises(ckpt.CheckpointError, match="expected float32"):
        ckpt.load(tmp_path / "c", like=other)
    del other["step"]
    with pytest.raises(ckpt.CheckpointError, match="unexpected"):
        ckpt.load(tmp_path / "c", like=other)
    with pytest.raises(ckpt.CheckpointError, match="config_hash"):
        ckpt.load(tmp_path / "c", expect_metadata={"config_hash": "xyz"})


def test_missing_and_wrong_format(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint"):
        ckpt.load(tmp_path / "nothing")
    ckpt.save(tmp_path / "c", _tree())
    m = tmp_path / "c" / "manifest.json"
    d = json.loads(m.read_text())
    d["format"] = "pickle"
    m.write_text(json.dumps(d))
    with pytest.raises(ckpt.CheckpointError, match="format"):
        ckpt.load(tmp_path / "c")


def test_object_leaves_rejected(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="not an array"):
        ckpt.save(tmp_path / "c", {"f": lambda x: x})


# ----------------------------------------------------------------- helpers
import dataclasses
import hashlib
import os
import shutil

import flax.linen as nn
from flax import struct


def _canonical_digest(manifest):
    """manifest_sha256 as the format defines it (computed here independently)."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _rewrite_manifest(directory, mutate, replace=False):
    """Apply ``mutate`` to the manifest (or, with ``replace``, write what it
    returns instead) and re-hash it, so only the mutation (not the hash check)
    can be what refuses it."""
    m = directory / "manifest.json"
    d = json.loads(m.read_text())
    new = mutate(d)
    d = new if replace else d
    if isinstance(d, dict):
        d["manifest_sha256"] = _canonical_digest(d)
    m.write_text(json.dumps(d))


def _rehash_arrays(directory):
    """Re-record the hash of arrays.npz, so only its content can be refused."""
    digest = hashlib.sha256((directory / "arrays.npz").read_bytes()).hexdigest()
    _rewrite_manifest(directory, lambda d: d.update(sha256=digest))


def _tiny(value):
    return {"w": jnp.full((2,), value, jnp.float32), "n": jnp.int32(value)}


def _value(directory):
    tree, meta = ckpt.load(directory)
    return float(tree["w"][0]), meta["stage_index"]


# ----------------------------------------------------- manifest integrity
def test_manifest_carries_its_own_hash(tmp_path):
    ckpt.save(tmp_path / "c", _tree(), {"seed": 3})
    m = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert m["format"] == "hypejax-checkpoint/2"
    assert m["manifest_sha256"] == _canonical_digest(m)
    assert ckpt.read_manifest(tmp_path / "c")["metadata"] == {"seed": 3}


def test_edited_manifest_refused(tmp_path):
    ckpt.save(tmp_path / "c", _tree(), {"seed": 3, "stage_index": 12})
    m = tmp_path / "c" / "manifest.json"
    text = m.read_text()
    assert '"stage_index": 12' in text
    m.write_text(text.replace('"stage_index": 12', '"stage_index": 13'))
    json.loads(m.read_text())  # still valid JSON: only the hash can tell
    for read in (ckpt.read_manifest, ckpt.load, ckpt.verify):
        with pytest.raises(ckpt.CheckpointError, match="edited or corrupted") as e:
            read(tmp_path / "c")
        assert "manifest.json" in str(e.value) and "delete this stage folder" in str(e.value)


def test_old_format_refused_clearly(tmp_path):
    ckpt.save(tmp_path / "c", _tree())
    _rewrite_manifest(tmp_path / "c", lambda d: d.update(format="hypejax-checkpoint/1"))
    with pytest.raises(ckpt.CheckpointError, match="another version of hypejax"):
        ckpt.load(tmp_path / "c")


def _drop_leaf_from_npz(directory):
    """Rewrite arrays.npz without its first leaf, hashes updated to match."""
    with np.load(directory / "arrays.npz") as z:
        kept = {k: z[k] for k in list(z.keys())[1:]}
    np.savez(directory / "arrays.npz", **kept)
    _rehash_arrays(directory)


def _garbage_npz(directory):
    (directory / "arrays.npz").write_bytes(b"this is not a zip archive" * 10)
    _rehash_arrays(directory)


def _wrong_leaf_shape(directory):
    _rewrite_manifest(directory, lambda d: d["leaves"][0].update(shape=[99]))


def _wrong_leaf_dtype(directory):
    _rewrite_manifest(directory, lambda d: d["leaves"][0].update(dtype="int8"))


MALFORMED = {
    "not an object": (lambda c: _rewrite_manifest(c, lambda d: [d], replace=True), "not a JSON object"),
    "leaves not a list": (lambda c: _rewrite_manifest(c, lambda d: d.update(leaves={"a": 1})), '"leaves"'),
    "leaves missing": (lambda c: _rewrite_manifest(c, lambda d: d.pop("leaves")), '"leaves"'),
    "leaf not an object": (lambda c: _rewrite_manifest(c, lambda d: d.update(leaves=[3])), "not an object"),
    "leaf without path": (lambda c: _rewrite_manifest(c, lambda d: d["leaves"][0].pop("path")), '"path"'),
    "leaf shape of str": (lambda c: _rewrite_manifest(c, lambda d: d["leaves"][0].update(shape=["2"])), '"shape"'),
    "leaf dtype not str": (lambda c: _rewrite_manifest(c, lambda d: d["leaves"][0].update(dtype=4)), '"dtype"'),
    "leaf dtype unknown": (lambda c: _rewrite_manifest(c, lambda d: d["leaves"][0].update(dtype="float7")), "dtype"),
    "sha256 wrong type": (lambda c: _rewrite_manifest(c, lambda d: d.update(sha256=123)), '"sha256"'),
    "metadata not an object": (lambda c: _rewrite_manifest(c, lambda d: d.update(metadata=[1])), '"metadata"'),
    "manifest hash missing": (lambda c: (c / "manifest.json").write_text(json.dumps(
        {k: v for k, v in json.loads((c / "manifest.json").read_text()).items() if k != "manifest_sha256"})),
        "edited or corrupted"),
    "manifest not utf-8": (lambda c: (c / "manifest.json").write_bytes(b"\xff\xfe{}"), "corrupted manifest"),
    "arrays.npz garbage": (_garbage_npz, "not a readable .npz"),
    "arrays.npz missing": (lambda c: (c / "arrays.npz").unlink(), "has no arrays.npz"),
    "npz lacks a leaf": (_drop_leaf_from_npz, "missing"),
    "leaf shape differs": (_wrong_leaf_shape, "the manifest says"),
    "leaf dtype differs": (_wrong_leaf_dtype, "the manifest says"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_checkpoint_raises_checkpoint_error(tmp_path, case):
    damage, message = MALFORMED[case]
    ckpt.save(tmp_path / "c", _tree(), {"stage_index": 1})
    damage(tmp_path / "c")
    for read in (ckpt.load, ckpt.verify):
        with pytest.raises(ckpt.CheckpointError, match=message) as e:
            read(tmp_path / "c")
        assert str(tmp_path / "c") in str(e.value)
    valid, invalid = ckpt.scan(tmp_path)
    assert valid == [] and [p for p, _ in invalid] == [tmp_path / "c"]


def test_metadata_must_be_json(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="JSON"):
        ckpt.save(tmp_path / "c", _tree(), {"f": object()})
    assert not (tmp_path / "c").exists()


def test_leaf_names_that_are_savez_keywords(tmp_path):
    tree = {"file": jnp.ones(2), "allow_pickle": jnp.zeros(3)}
    ckpt.save(tmp_path / "c", tree)
    got, _ = ckpt.load(tmp_path / "c", like=tree)
    np.testing.assert_array_equal(got["allow_pickle"], np.zeros(3))


def test_bfloat16_roundtrip(tmp_path):
    tree = {"h": jnp.arange(4, dtype=jnp.bfloat16)}
    ckpt.save(tmp_path / "c", tree)
    got, _ = ckpt.load(tmp_path / "c", like=tree)
    assert got["h"].dtype == jnp.bfloat16
    np.testing.assert_array_equal(got["h"].astype(np.float32), np.arange(4))


# ------------------------------------------------------ atomic writes
class _Killed(BaseException):
    """Stands for SIGKILL: raised at an injection point, and from every later
    primitive too, so no cleanup code runs after it (as after a real kill)."""


_PRIMITIVES = [(os, "fsync"), (os, "rename"), (os, "replace"), (shutil, "rmtree"),
               (ckpt, "_exchange"), (np.lib.format, "write_array")]


def _save_killed_at(mp, kill_at, directory, tree, meta):
    """Run save() with a kill at the kill_at-th filesystem primitive; True if killed."""
    state = {"n": 0, "dead": False}

    def wrap(fn):
        def injected(*a, **k):
            if state["dead"]:
                raise _Killed
            state["n"] += 1
            if state["n"] == kill_at:
                state["dead"] = True
                raise _Killed
            return fn(*a, **k)
        return injected

    for obj, name in _PRIMITIVES:
        mp.setattr(obj, name, wrap(getattr(obj, name)))
    try:
        ckpt.save(directory, tree, meta)
        return False
    except _Killed:
        return True
    finally:
        mp.undo()


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "fallback"])
@pytest.mark.parametrize("previous", [True, False], ids=["over-old", "fresh"])
def test_save_killed_at_any_point_leaves_old_or_new(tmp_path, exchange, previous):
    finished = None
    for kill_at in range(1, 60):
        root = tmp_path / str(kill_at)
        target = root / "07_stage"
        if previous:
            ckpt.save(target, _tiny(1.0), {"stage_index": 7})
        with pytest.MonkeyPatch.context() as mp:
            if not exchange:
                mp.setattr(ckpt, "_exchange", lambda a, b: False)
            killed = _save_killed_at(mp, kill_at, target, _tiny(2.0), {"stage_index": 7})
        valid, invalid = ckpt.scan(root)
        assert invalid == []  # leftovers are hidden, never reported as torn stages
        if target.exists():
            assert _value(target) in ([(1.0, 7), (2.0, 7)] if killed else [(2.0, 7)])
            assert valid == [(7, target)]
        elif previous:
            # Only the fallback's instant between its two renames: the old
            # checkpoint is whole under a hidden name.
            assert killed and not exchange
            hidden = [p for p in root.iterdir() if ".old-" in p.name]
            assert len(hidden) == 1 and _value(hidden[0]) == (1.0, 7)
            assert valid == []
        else:
            assert killed and valid == []  # a first save killed early: still nothing
        if not killed:
            finished = kill_at
            assert [p.name for p in root.iterdir()] == ["07_stage"]  # no leftovers after success
            break
    assert finished is not None and finished >= 6  # the kill points were really exercised


def test_failing_write_keeps_previous_checkpoint(tmp_path, monkeypatch):
    target = tmp_path / "00_a"
    ckpt.save(target, _tiny(1.0), {"stage_index": 0})
    real = np.lib.format.write_array
    calls = []

    def fail_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return real(*a, **k)

    monkeypatch.setattr(np.lib.format, "write_array", fail_second)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save(target, _tiny(2.0), {"stage_index": 0})
    assert _value(target) == (1.0, 0)
    assert [p.name for p in tmp_path.iterdir()] == ["00_a"]  # the temporary folder was removed


def test_failing_replace_in_fallback_restores_previous(tmp_path, monkeypatch):
    target = tmp_path / "00_a"
    ckpt.save(target, _tiny(1.0), {"stage_index": 0})
    monkeypatch.setattr(ckpt, "_exchange", lambda a, b: False)
    ckpt.save(target, _tiny(3.0), {"stage_index": 0})  # the fallback works on its own
    assert _value(target) == (3.0, 0)

    def boom(*a, **k):
        raise OSError("replace failed")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="replace failed"):
        ckpt.save(target, _tiny(2.0), {"stage_index": 0})
    monkeypatch.undo()
    assert _value(target) == (3.0, 0)
    assert [p.name for p in tmp_path.iterdir()] == ["00_a"]


def test_save_replaces_the_whole_directory(tmp_path):
    ckpt.save(tmp_path / "c", _tiny(1.0), {"stage_index": 0})
    (tmp_path / "c" / "stale.txt").write_text("from an older save")
    ckpt.save(tmp_path / "c", _tiny(2.0), {"stage_index": 0})
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["arrays.npz", "manifest.json"]
    ckpt.fsync_dir(tmp_path / "c")


def test_save_refuses_to_replace_a_file(tmp_path):
    (tmp_path / "c").write_text("not a checkpoint")
    with pytest.raises(ckpt.CheckpointError, match="not a directory"):
        ckpt.save(tmp_path / "c", _tiny(1.0))
    assert (tmp_path / "c").read_text() == "not a checkpoint"


# ------------------------------------------------------------- confine
def test_confine(tmp_path):
    root = tmp_path / "run"
    (root / "stages").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    os.symlink(tmp_path / "outside", root / "escape")
    os.symlink(root / "stages", root / "inside")
    assert ckpt.confine(root, "stages/03_x") == (root / "stages" / "03_x").resolve()
    assert ckpt.confine(root, "inside") == (root / "stages").resolve()
    for bad, why in [("../x", r"'\.\.'"), ("stages/../../x", r"'\.\.'"), ("/etc", "absolute"),
                     ("escape", "not inside"), ("escape/y", "not inside"), (".", "not inside"), ("", "not inside")]:
        with pytest.raises(ckpt.CheckpointError, match=why):
            ckpt.confine(root, bad)


# ---------------------------------------------------------------- scan
def test_scan_orders_by_recorded_index_and_reports_invalid(tmp_path):
    root = tmp_path / "stages"
    for idx, folder in [(100, "100_c"), (9, "9_a"), (10, "10_b")]:
        ckpt.save(root / folder, _tiny(float(idx)), {"stage_index": idx})
    ckpt.save(root / "11_edited", _tiny(11.0), {"stage_index": 11})
    m = root / "11_edited" / "manifest.json"
    m.write_text(m.read_text().replace('"stage_index": 11', '"stage_index": 12'))
    (root / "12_torn").mkdir()  # no manifest.json
    ckpt.save(root / "13_noindex", _tiny(0.0), {"stage": "x"})
    ckpt.save(root / ".13_x.tmp-123-abcd", _tiny(0.0), {"stage_index": 13})  # a leftover: ignored
    (root / "notes.txt").write_text("not a stage")
    (tmp_path / "elsewhere").mkdir()
    ckpt.save(tmp_path / "elsewhere" / "s", _tiny(0.0), {"stage_index": 14})
    os.symlink(tmp_path / "elsewhere" / "s", root / "14_link")

    valid, invalid = ckpt.scan(root)
    assert valid == [(9, root / "9_a"), (10, root / "10_b"), (100, root / "100_c")]
    reasons = dict(invalid)
    assert sorted(p.name for p in reasons) == ["11_edited", "12_torn", "13_noindex", "14_link"]
    assert "edited or corrupted" in reasons[root / "11_edited"]
    assert "no checkpoint" in reasons[root / "12_torn"]
    assert "stage_index" in reasons[root / "13_noindex"]
    assert "not inside" in reasons[root / "14_link"]
    assert ckpt.scan(tmp_path / "missing") == ([], [])


def test_scan_refuses_duplicate_index(tmp_path):
    ckpt.save(tmp_path / "05_a", _tiny(1.0), {"stage_index": 5})
    ckpt.save(tmp_path / "05_b", _tiny(2.0), {"stage_index": 5})
    with pytest.raises(ckpt.CheckpointError, match="both record stage_index=5"):
        ckpt.scan(tmp_path)


def test_scan_custom_index_key(tmp_path):
    ckpt.save(tmp_path / "a", _tiny(1.0), {"gen": 2})
    ckpt.save(tmp_path / "b", _tiny(1.0), {"gen": 1})
    assert ckpt.scan(tmp_path, index_key="gen")[0] == [(1, tmp_path / "b"), (2, tmp_path / "a")]


# ------------------------------------------------- encode / decode trees
@ckpt.register
@dataclasses.dataclass(frozen=True)
class _Config:
    width: int
    rates: tuple
    name: str = "cfg"  # a plain dataclass keeps its "name" (only flax Modules drop it)
    scale: float = 0.5
    area: int = dataclasses.field(init=False, default=0)

    def __post_init__(self):
        object.__setattr__(self, "area", self.width * self.width)


@ckpt.register
@struct.dataclass
class _Hyps:
    means: jax.Array
    counts: jax.Array
    reason: str = struct.field(pytree_node=False, default="")


@ckpt.register
class _Head(nn.Module):
    features: int
    hidden: tuple = (4,)

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.features)(x)


@dataclasses.dataclass(frozen=True)
class _Unregistered:
    x: int


def _assert_same(a, b, where="<root>"):
    """Exact equality: types (tuple vs list, jax vs numpy), dtypes, shapes,
    values, dict key order, dataclass fields."""
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    if isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}/{i}")
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (jax.Array, np.ndarray)):
        if isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            assert jax.random.key_impl(a) == jax.random.key_impl(b), where
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=where)
    elif dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            if f.name != "parent":
                _assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    else:
        assert a == b, where


def _structure():
    head = _Head(features=3, hidden=(5, 2))
    params = head.init(jax.random.PRNGKey(0), jnp.ones((1, 4)))["params"]
    return {
        "config": _Config(width=3, rates=(0.1, 0.2), name="ext", scale=2.0),
        "hyps": _Hyps(means=jnp.array([[0.0, 2.0]]), counts=jnp.array([3], jnp.int32), reason="jump"),
        "head": head,
        "params": params,
        "mixed": [1, (2.5, None, "s", True), [], ()],
        "order": {"z": 1, "a": {"y": None, "b": [jnp.int32(4)]}},
        "a/b": "slash key",
        "np64": np.arange(3, dtype=np.float64),
        "npint": np.int64(7),
        "key": jax.random.key(5),
        "legacy_key": jax.random.PRNGKey(2),
        "bf16": jnp.ones((2, 2), jnp.bfloat16),
        "levels": (_Config(width=1, rates=()), _Hyps(means=jnp.zeros((0, 2)), counts=jnp.zeros((0,), jnp.int32))),
    }


def test_encode_decode_roundtrip_in_memory():
    tree = _structure()
    spec, arrays = ckpt.encode(tree)
    json.dumps(spec)  # a spec is plain JSON
    assert len(arrays) == len(set(arrays))
    assert all(isinstance(a, np.ndarray) for a in arrays.values())
    got = ckpt.decode(json.loads(json.dumps(spec)), arrays)
    expect = dict(tree, npint=7)  # numpy scalars become Python ones
    _assert_same(got, expect)
    assert got["config"].area == 9


def test_save_tree_roundtrip_exact(tmp_path):
    tree = _structure()
    ckpt.save_tree(tmp_path / "t", tree, {"stage_index": 4, "config_hash": "abc"})
    got, meta = ckpt.load_tree(tmp_path / "t", expect_metadata={"config_hash": "abc"})
    assert meta == {"stage_index": 4, "config_hash": "abc"}
    _assert_same(got, dict(tree, npint=7))
    x = jnp.arange(8.0).reshape(2, 4)
    np.testing.assert_array_equal(got["head"].apply({"params": got["params"]}, x),
                                  tree["head"].apply({"params": tree["params"]}, x))
    assert ckpt.scan(tmp_path)[0] == [(4, tmp_path / "t")]
    with pytest.raises(ckpt.CheckpointError, match="config_hash"):
        ckpt.load_tree(tmp_path / "t", expect_metadata={"config_hash": "xyz"})


def test_tree_spec_is_covered_by_manifest_hash(tmp_path):
    ckpt.save_tree(tmp_path / "t", {"c": _Config(width=3, rates=())})
    m = tmp_path / "t" / "manifest.json"
    m.write_text(m.read_text().replace('"width"', '"wIdth"'))
    with pytest.raises(ckpt.CheckpointError, match="edited or corrupted"):
        ckpt.load_tree(tmp_path / "t")


def test_load_tree_refuses_plain_checkpoint_and_reserved_key(tmp_path):
    ckpt.save(tmp_path / "c", _tiny(1.0))
    with pytest.raises(ckpt.CheckpointError, match="not written by save_tree"):
        ckpt.load_tree(tmp_path / "c")
    with pytest.raises(ckpt.CheckpointError, match="reserved"):
        ckpt.save_tree(tmp_path / "t", 1, {"tree": 2})


@pytest.mark.parametrize("name", ["flax.linen:Dense", "os:system", "builtins:dict", f"{__name__}:_Unregistered"])
def test_decode_refuses_unregistered_class(name):
    with pytest.raises(ckpt.CheckpointError, match="not registered"):
        ckpt.decode({"__class__": name, "fields": {}}, {})


@pytest.mark.parametrize("spec", [
    [1, 2],                                             # a bare list: not a spec
    {"__tuple__": 3},
    {"__dict__": {"a": 1}},                             # pairs are required
    {"__dict__": [[1, 2]]},
    {"__array__": "nowhere"},
    {"__array__": 3},
    {"__key__": "k", "impl": "no-such-impl"},
    {"__key__": "k", "impl": 5},
    {"__class__": f"{__name__}:_Config", "fields": {"width": 1}},              # rates missing
    {"__class__": f"{__name__}:_Config", "fields": {"width": 1, "rates": [], "bogus": 2}},
    {"__class__": f"{__name__}:_Config", "fields": []},
    {"__class__": 5, "fields": {}},
    {"__tuple__": [], "extra": 1},
    {"what": "ever"},
    1j,
])
def test_decode_refuses_malformed_spec(spec):
    with pytest.raises(ckpt.CheckpointError):
        ckpt.decode(spec, {"k": np.zeros(3, np.uint32)})


def test_encode_refuses_unregistered_and_unknown_types():
    with pytest.raises(ckpt.CheckpointError, match="not registered"):
        ckpt.encode({"x": [_Unregistered(1)]})
    with pytest.raises(ckpt.CheckpointError, match="not registered"):
        ckpt.encode(nn.Dense(3))
    for bad in (lambda x: x, {1: 2}, object(), {"d": jnp.float32}):
        with pytest.raises(ckpt.CheckpointError):
            ckpt.encode(bad)
    cyclic = []
    cyclic.append(cyclic)
    with pytest.raises(ckpt.CheckpointError, match="cyclic"):
        ckpt.encode(cyclic)


def test_register():
    assert f"{__name__}:_Head" in ckpt.registered()
    assert f"{__name__}:_Unregistered" not in ckpt.registered()
    with pytest.raises(TypeError, match="dataclass"):
        ckpt.register(int)
    with pytest.raises(TypeError, match="dataclass"):
        ckpt.register(_Config(width=1, rates=()))  # an instance, not a class


def _edit_spec(directory, edit):
    """Apply ``edit`` to the tree spec in the manifest (re-hashed)."""
    _rewrite_manifest(directory, lambda d: edit(d["metadata"][ckpt.TREE_KEY]))


def test_a_field_added_since_with_a_default_takes_it_others_are_refused(tmp_path):
    ckpt.save_tree(tmp_path / "c", _Config(3, (1.0,), scale=2.0))
    # An older version of _Config had no "scale": its checkpoint still loads.
    _edit_spec(tmp_path / "c", lambda spec: spec["fields"].pop("scale"))
    tree, _ = ckpt.load_tree(tmp_path / "c")
    assert tree == _Config(3, (1.0,))
    # A required field missing, or a field the class no longer has: refused.
    ckpt.save_tree(tmp_path / "d", _Config(3, (1.0,)))
    _edit_spec(tmp_path / "d", lambda spec: spec["fields"].pop("width"))
    with pytest.raises(ckpt.CheckpointError, match="another version of this code"):
        ckpt.load_tree(tmp_path / "d")
    ckpt.save_tree(tmp_path / "e", _Config(3, (1.0,)))
    _edit_spec(tmp_path / "e", lambda spec: spec["fields"].update(colour=None))
    with pytest.raises(ckpt.CheckpointError, match="another version of this code"):
        ckpt.load_tree(tmp_path / "e")
