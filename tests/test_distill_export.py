"""Model files: round trip, no pickle, and a clear error for every kind of damage."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from _distill_models import random_arrays, write_random_model

from distill.errors import ModelFileError
from distill.export import ARRAY_KEYS, load_model, save_model
from distill.features import FeatureSpec
from distill.qp_spec import QpSpec
from mpc_smg.control.safety import SafetySpec


@pytest.mark.parametrize("kind", ["livenet", "barriernet"])
def test_round_trip(tmp_path: Path, kind: str) -> None:
    path = write_random_model(tmp_path / f"{kind}.npz", kind)
    mf = load_model(path)
    assert mf.kind == kind and mf.features == FeatureSpec()
    assert mf.qp == QpSpec(liveness=kind == "livenet")
    assert mf.training == {"note": "random test model"}
    spec = FeatureSpec()
    expect = random_arrays(spec, len(mf.heads), 0)
    for k in ARRAY_KEYS:
        np.testing.assert_array_equal(mf.arrays[k], expect[k])
    # plain arrays and one JSON text: loadable with pickling disabled
    with np.load(path, allow_pickle=False) as data:
        assert set(data.files) == {*ARRAY_KEYS, "meta"}
        assert all(data[k].dtype != object for k in data.files)
        assert json.loads(str(data["meta"]))["format"] == "mpc-smg-livenet"
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically


def test_truncated_file_is_a_clear_error(tmp_path: Path) -> None:
    path = write_random_model(tmp_path / "m.npz")
    raw = path.read_bytes()
    for cut in (10, len(raw) // 2, len(raw) - 30):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(raw[:cut])
        with pytest.raises(ModelFileError, match=r"truncated or corrupted|corrupted"):
            load_model(bad)


def test_flipped_bytes_are_a_clear_error(tmp_path: Path) -> None:
    path = write_random_model(tmp_path / "m.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    bad = tmp_path / "flip.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ModelFileError):
        load_model(bad)


def test_tampered_array_fails_its_checksum(tmp_path: Path) -> None:
    path = write_random_model(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as data:
        content = {k: data[k] for k in data.files}
    content["shared.b"] = content["shared.b"] + 1e-3
    bad = tmp_path / "tampered.npz"
    np.savez(bad, **content)
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        load_model(bad)


def test_other_files_are_rejected(tmp_path: Path) -> None:
    missing = tmp_path / "missing.npz"
    with pytest.raises(ModelFileError, match="not found"):
        load_model(missing)
    text = tmp_path / "text.npz"
    text.write_text("not a model", encoding="utf-8")
    with pytest.raises(ModelFileError, match="truncated or corrupted"):
        load_model(text)
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.zeros(3))
    with pytest.raises(ModelFileError, match="no 'meta'"):
        load_model(plain)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, meta=np.array([{"format": "x"}], dtype=object))
    with pytest.raises(ModelFileError):
        load_model(pickled)
    zipped = tmp_path / "zip.npz"
    with zipfile.ZipFile(zipped, "w") as zf:
        zf.writestr("meta.npy", b"garbage")
    with pytest.raises(ModelFileError):
        load_model(zipped)


def test_shape_mismatch_names_the_array(tmp_path: Path) -> None:
    spec = FeatureSpec()
    arrays = random_arrays(spec, 3)
    arrays["scaler.mean"] = arrays["scaler.mean"][:-1]
    path = save_model(tmp_path / "m.npz", "livenet", arrays, spec, QpSpec(), SafetySpec(),
                      ["ref", "obstacle", "liveness"], {})
    with pytest.raises(ModelFileError, match=r"scaler\.mean"):
        load_model(path)


def test_a_model_file_written_before_the_safety_core_is_refused_with_one_line(
        tmp_path: Path) -> None:
    """Old files (no safety spec, feature spec 1 with its flags) say to run smg retrain."""
    path = write_random_model(tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as data:
        content = {k: data[k] for k in data.files}
    meta = json.loads(str(content["meta"]))
    del meta["safety"]
    meta["features"].update(version=1, skip_queues=True, braking_cap=True)
    content["meta"] = np.array(json.dumps(meta))
    old = tmp_path / "old.npz"
    np.savez_compressed(old, **content)
    with pytest.raises(ModelFileError, match="smg retrain") as err:
        load_model(old)
    assert "\n" not in str(err.value)
    assert load_model(path).safety == SafetySpec()
