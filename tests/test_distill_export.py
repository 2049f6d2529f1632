"""Model files: round trip, no pickle, and a clear error for every kind of damage."""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _distill_models import random_arrays, write_random_model

from distill.errors import ModelFileError
from distill.export import ARRAY_KEYS, FORMAT_VERSION, load_model, save_model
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
        assert set(data.files) == {*ARRAY_KEYS, "meta", "meta.sha256"}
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


def _content(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _with_header(tmp_path: Path, edit: Callable[[dict[str, Any]], None], reseal: bool,
                 text: Callable[[str], str] = lambda t: t) -> Path:
    """The random model with its header edited; ``reseal``: with the header's checksum
    recomputed (a file written wrong, not tampered with)."""
    content = _content(write_random_model(tmp_path / "m.npz"))
    meta = json.loads(str(content["meta"]))
    edit(meta)
    header = text(json.dumps(meta, sort_keys=True))
    content["meta"] = np.array(header)
    if reseal:
        content["meta.sha256"] = np.array(hashlib.sha256(header.encode()).hexdigest())
    bad = tmp_path / "edited.npz"
    np.savez_compressed(bad, **content)
    return bad


@pytest.mark.parametrize(("field", "value"), [("liveness_margin", -50.0),
                                              ("penalty_floor", -1.0)])
def test_a_changed_header_fails_its_checksum(tmp_path: Path, field: str, value: float) -> None:
    bad = _with_header(tmp_path, lambda m: m["qp"].update({field: value}), reseal=False)
    with pytest.raises(ModelFileError, match="checksum mismatch in the header"):
        load_model(bad)


HEADER_CASES = [
    (lambda m: m["qp"].update(liveness_margin=-50.0), "qp: QP spec: .*liveness_margin"),
    (lambda m: m["qp"].update(penalty_floor=-1.0), "qp: QP spec: .*penalty_floor"),
    (lambda m: m["features"].update(time_cap=-1.0), "features: feature spec"),
    (lambda m: m["safety"].update(follow_cos=3.0), "safety: safety spec: follow_cos"),
    (lambda m: m.update(kind="other"), "kind: "),
    (lambda m: m.update(heads=["ref", "obstacle"]), "heads: a livenet model has heads"),
    (lambda m: m.update(colour="red"), "colour: unknown field"),
    (lambda m: m.pop("training"), "training: missing field"),
    (lambda m: m["sha256"].update({"u_scale": "abc"}), "sha256.u_scale: string should match"),
]


@pytest.mark.parametrize(("edit", "words"), HEADER_CASES)
def test_every_header_field_is_checked_and_named(tmp_path: Path, edit: Any, words: str) -> None:
    bad = _with_header(tmp_path, edit, reseal=True)
    with pytest.raises(ModelFileError, match=f"invalid header: {words}") as err:
        load_model(bad)
    assert "\n" not in str(err.value)


def test_a_non_finite_header_number_is_refused(tmp_path: Path) -> None:
    bad = _with_header(tmp_path, lambda m: m["qp"].update(penalty_floor=0.123456),
                       reseal=True, text=lambda t: t.replace("0.123456", "NaN"))
    with pytest.raises(ModelFileError, match="non-finite number NaN"):
        load_model(bad)


def test_a_folder_is_not_a_model_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="is a folder; give a model file"):
        load_model(tmp_path)


def test_a_file_of_the_previous_format_is_refused_with_one_line(tmp_path: Path) -> None:
    """Format 1 (header not covered; written before the safety core) says to run smg retrain."""
    bad = _with_header(tmp_path, lambda m: m.update(format_version=1), reseal=False)
    with pytest.raises(ModelFileError, match=r"format version 1 .*smg retrain") as err:
        load_model(bad)
    assert "\n" not in str(err.value)
    assert FORMAT_VERSION == 2


@pytest.mark.parametrize("kind", ["livenet", "barriernet"])
def test_the_shipped_models_load(kind: str) -> None:
    from distill.runtime import default_model_path

    assert load_model(default_model_path(kind)).kind == kind
