"""One file per trained model: a NumPy ``.npz`` of plain arrays plus one JSON string.

Contents (every array float64; the file is written with ``allow_pickle=False`` semantics and
read with ``numpy.load(..., allow_pickle=False)``, so loading never unpickles anything):

=================  ============  ====================================================
key                shape         meaning
=================  ============  ====================================================
``shared.W``       (n, 256)      ``z_scaled @ W + b`` then ReLU
``shared.b``       (256,)
``heads.W1``       (256, 64 H)   the H heads' 64-node layers side by side, then ReLU
``heads.b1``       (64 H,)
``heads.W2``       (64 H, 2 H)   block-diagonal: head k's output layer in block k
``heads.b2``       (2 H,)
``scaler.mean``    (n,)          scikit-learn ``StandardScaler.mean_``
``scaler.scale``   (n,)          ``StandardScaler.scale_``: ``z_scaled = (z - mean) / scale``
``u_scale``        (2,)          ``u_ref = out_ref * u_scale``
``meta``           ()            JSON text: format, kind, heads, feature spec, QP spec,
                                 safety spec, training metadata, SHA-256 of every array
=================  ============  ====================================================

Heads, in order: ``ref`` (``u_ref``), ``obstacle`` (``p1, p2``), and for LiveNet ``liveness``
(``p_slow, p_fast``). A truncated or corrupted file, or one whose arrays do not match their
recorded checksums or the spec, raises :class:`~distill.errors.ModelFileError` with the reason.
A file written before the safety core (no safety spec, or an older feature or QP spec) is
refused with one line that says to rebuild it with ``smg retrain``.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from distill.errors import ModelFileError
from distill.features import FeatureSpec
from distill.qp_spec import QpSpec
from mpc_smg.control.safety import SafetySpec

__all__ = ["ARRAY_KEYS", "FORMAT", "ModelFile", "load_model", "save_model"]

FORMAT = "mpc-smg-livenet"
FORMAT_VERSION = 1
ARRAY_KEYS = ("shared.W", "shared.b", "heads.W1", "heads.b1", "heads.W2", "heads.b2",
              "scaler.mean", "scaler.scale", "u_scale")


@dataclass(frozen=True)
class ModelFile:
    """A loaded model: arrays, specs and metadata."""

    kind: str
    """``livenet`` or ``barriernet``."""
    arrays: dict[str, np.ndarray]
    features: FeatureSpec
    qp: QpSpec
    safety: SafetySpec
    heads: list[str]
    training: dict[str, Any]
    path: Path | None = None


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.float64).tobytes()).hexdigest()


def save_model(path: str | Path, kind: str, arrays: dict[str, np.ndarray],
               features: FeatureSpec, qp: QpSpec, safety: SafetySpec, heads: list[str],
               training: dict[str, Any]) -> Path:
    """Write the model atomically (temporary name, then rename)."""
    path = Path(path)
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"save_model: missing arrays {missing}")
    arrs = {k: np.ascontiguousarray(arrays[k], dtype=np.float64) for k in ARRAY_KEYS}
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, "heads": heads,
            "features": features.to_dict(), "qp": qp.to_dict(), "safety": safety.to_dict(),
            "training": training,
            "sha256": {k: _digest(v) for k, v in arrs.items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        content: dict[str, Any] = {"meta": np.array(json.dumps(meta, sort_keys=True)), **arrs}
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **content)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_model(path: str | Path) -> ModelFile:
    """Read and check a model file (no unpickling)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: model file not found")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        raise ModelFileError(f"{path}: not a model file (.npz archive), or truncated or "
                             f"corrupted at its start")
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            if "meta" not in keys:
                raise ModelFileError(f"{path}: not a LiveNet model file (no 'meta' entry)")
            meta = json.loads(str(data["meta"]))
            arrays = {k: np.array(data[k], dtype=np.float64) for k in ARRAY_KEYS if k in keys}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zipfile.LargeZipFile,
            RuntimeError) as exc:
        raise ModelFileError(f"{path}: cannot read the model file, it is truncated or "
                             f"corrupted ({type(exc).__name__}: {exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a LiveNet model file (format "
                             f"{meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(f"{path}: format version {meta.get('format_version')!r} is not "
                             f"supported (this package reads {FORMAT_VERSION})")
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise ModelFileError(f"{path}: corrupted model file, missing arrays {missing}")
    sums = meta.get("sha256", {})
    bad = [k for k in ARRAY_KEYS if sums.get(k) != _digest(arrays[k])]
    if bad:
        raise ModelFileError(f"{path}: corrupted model file, checksum mismatch in {bad}")
    if "safety" not in meta:
        raise ModelFileError(f"{path}: written before the safety core (no safety spec); "
                             f"rebuild it with `smg retrain` (docs/distillation.md)")
    try:
        safety = SafetySpec.from_dict(meta["safety"])
    except ValueError as exc:
        raise ModelFileError(f"{path}: {exc}") from exc
    features = FeatureSpec.from_dict(meta.get("features"))
    qp = QpSpec.from_dict(meta.get("qp"))
    heads = list(meta.get("heads", []))
    kind = str(meta.get("kind"))
    _check_shapes(path, arrays, features, heads)
    if kind not in ("livenet", "barriernet") or (kind == "livenet") != qp.liveness:
        raise ModelFileError(f"{path}: inconsistent model kind {kind!r} and QP spec")
    return ModelFile(kind, arrays, features, qp, safety, heads,
                     dict(meta.get("training", {})), path)


def _check_shapes(path: Path, a: dict[str, np.ndarray], f: FeatureSpec, heads: list[str]) -> None:
    n, H = f.size, len(heads)
    W0, W1 = a["shared.W"], a["heads.W1"]
    hidden = W0.shape[1] if W0.ndim == 2 else -1
    width = W1.shape[1] // max(H, 1) if W1.ndim == 2 else -1
    expect = {"shared.W": (n, hidden), "shared.b": (hidden,), "heads.W1": (hidden, width * H),
              "heads.b1": (width * H,), "heads.W2": (width * H, 2 * H), "heads.b2": (2 * H,),
              "scaler.mean": (n,), "scaler.scale": (n,), "u_scale": (2,)}
    for k, shape in expect.items():
        if a[k].shape != shape or hidden <= 0 or width <= 0:
            raise ModelFileError(f"{path}: array {k!r} has shape {a[k].shape}, the feature spec "
                                 f"({n} features, {H} heads) needs {shape}")
    if heads[:2] != ["ref", "obstacle"] or (H == 3 and heads[2] != "liveness") or H not in (2, 3):
        raise ModelFileError(f"{path}: unknown heads {heads}")
    if not all(np.all(np.isfinite(v)) for v in a.values()):
        raise ModelFileError(f"{path}: corrupted model file, non-finite weights")
    if np.any(a["scaler.scale"] <= 0):
        raise ModelFileError(f"{path}: corrupted model file, non-positive scaler scale")
