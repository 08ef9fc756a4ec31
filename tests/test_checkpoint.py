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
