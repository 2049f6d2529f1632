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
``meta``           ()            JSON text, the *header*: format, kind, heads, feature spec,
                                 QP spec, safety spec, training metadata, SHA-256 of every array
``meta.sha256``    ()            SHA-256 of the header text: the header is covered too, so a
                                 changed number in it (a penalty floor, a margin) is caught
=================  ============  ====================================================

Heads, in order: ``ref`` (``u_ref``), ``obstacle`` (``p1, p2``), and for LiveNet ``liveness``
(``p_slow, p_fast``). A truncated or corrupted file, one whose header or arrays do not match
their checksums, or one whose header has a field out of its range (:class:`ModelHeader`, checked
as scenario files are: pydantic, the field named) raises
:class:`~distill.errors.ModelFileError` with the reason. A file of an older format (1: header
not covered, or written before the safety core) is refused with one line that says to rebuild
it with ``smg retrain``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainValidator, ValidationError, model_validator

from distill.errors import ModelFileError
from distill.features import FeatureSpec
from distill.qp_spec import QpSpec
from mpc_smg.control.safety import SafetySpec

__all__ = ["ARRAY_KEYS", "FORMAT", "FORMAT_VERSION", "ModelFile", "ModelHeader", "load_model",
           "read_model", "save_model"]

FORMAT = "mpc-smg-livenet"
FORMAT_VERSION = 2
"""2: the header is covered by its own checksum (``meta.sha256``) and validated field by field."""
ARRAY_KEYS = ("shared.W", "shared.b", "heads.W1", "heads.b1", "heads.W2", "heads.b2",
              "scaler.mean", "scaler.scale", "u_scale")
HEADER_SUM = "meta.sha256"

_Digest = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


def _spec(reader: Any) -> PlainValidator:
    """A spec read by its own ``from_dict``, the one place of its fields and their ranges."""
    def read(data: Any) -> Any:
        try:
            return reader(data)
        except (ValueError, TypeError) as exc:  # ModelFileError is a ValueError
            raise ValueError(str(exc)) from None
    return PlainValidator(read)


class ModelHeader(BaseModel):
    """The JSON header of a model file; every field checked, unknown fields refused."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    format: Literal["mpc-smg-livenet"]
    format_version: Literal[2]
    kind: Literal["livenet", "barriernet"]
    heads: list[Literal["ref", "obstacle", "liveness"]]
    features: Annotated[FeatureSpec, _spec(FeatureSpec.from_dict)]
    qp: Annotated[QpSpec, _spec(QpSpec.from_dict)]
    safety: Annotated[SafetySpec, _spec(SafetySpec.from_dict)]
    training: dict[str, Any]
    """How the model was trained (command, data, epochs): for people, never read by the code."""
    sha256: dict[Literal[ARRAY_KEYS], _Digest]  # type: ignore[valid-type]

    @model_validator(mode="after")
    def _consistent(self) -> ModelHeader:
        heads = {"livenet": ["ref", "obstacle", "liveness"], "barriernet": ["ref", "obstacle"]}
        if self.heads != heads[self.kind]:
            raise ValueError(f"heads: a {self.kind} model has heads {heads[self.kind]}, not "
                             f"{self.heads}")
        if self.qp.liveness != (self.kind == "livenet"):
            raise ValueError(f"qp.liveness: {self.qp.liveness} does not fit a {self.kind} model")
        missing = [k for k in ARRAY_KEYS if k not in self.sha256]
        if missing:
            raise ValueError(f"sha256: no checksum of {missing}")
        return self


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
    header = json.dumps(meta, sort_keys=True, allow_nan=False)
    ModelHeader.model_validate(json.loads(header))  # never write a file that cannot be read
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        content: dict[str, Any] = {"meta": np.array(header), HEADER_SUM: np.array(
            hashlib.sha256(header.encode()).hexdigest()), **arrs}
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **content)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


def load_model(path: str | Path) -> ModelFile:
    """Read and check a model file (no unpickling)."""
    path = Path(path)
    if path.is_dir():
        raise ModelFileError(f"{path}: is a folder; give a model file (.npz)")
    if not path.is_file():
        raise ModelFileError(f"{path}: model file not found")
    return read_model(path.read_bytes(), str(path), path)


def read_model(data: bytes, name: str, path: Path | None = None) -> ModelFile:
    """Check and load a model file's bytes (no unpickling); ``name`` starts every error. A
    model that travels as bytes (a DAgger student on a Dask worker) needs no file."""
    if data[:4] != b"PK\x03\x04":
        raise ModelFileError(f"{name}: not a model file (.npz archive), or truncated or "
                             f"corrupted at its start")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            keys = set(archive.files)
            if "meta" not in keys:
                raise ModelFileError(f"{name}: not a LiveNet model file (no 'meta' entry)")
            header = str(archive["meta"])
            header_sum = str(archive[HEADER_SUM]) if HEADER_SUM in keys else None
            arrays = {k: np.array(archive[k], dtype=np.float64) for k in ARRAY_KEYS if k in keys}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zipfile.LargeZipFile,
            RuntimeError) as exc:
        raise ModelFileError(f"{name}: cannot read the model file, it is truncated or "
                             f"corrupted ({type(exc).__name__}: {exc})") from exc
    try:
        meta = json.loads(header, parse_constant=_reject_constant)
    except ValueError as exc:
        raise ModelFileError(f"{name}: corrupted model file, the header is not valid JSON "
                             f"({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{name}: not a LiveNet model file (format "
                             f"{meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(f"{name}: format version {meta.get('format_version')!r} is not "
                             f"supported (this package reads {FORMAT_VERSION}); rebuild it with "
                             f"`smg retrain` (docs/distillation.md)")
    if header_sum != hashlib.sha256(header.encode()).hexdigest():
        raise ModelFileError(f"{name}: corrupted model file, checksum mismatch in the header")
    try:
        head = ModelHeader.model_validate(meta)
    except ValidationError as exc:
        raise ModelFileError(f"{name}: invalid header: {_header_error(exc)}") from exc
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise ModelFileError(f"{name}: corrupted model file, missing arrays {missing}")
    bad = [k for k in ARRAY_KEYS if head.sha256[k] != _digest(arrays[k])]
    if bad:
        raise ModelFileError(f"{name}: corrupted model file, checksum mismatch in {bad}")
    _check_shapes(name, arrays, head.features, head.heads)
    return ModelFile(head.kind, arrays, head.features, head.qp, head.safety, list(head.heads),
                     dict(head.training), path)


def _header_error(exc: ValidationError) -> str:
    """The first problem as ``field: reason`` (the wording of scenario errors)."""
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err["loc"])
    kind = err["type"]
    reason = {"extra_forbidden": "unknown field", "missing": "missing field"}.get(kind)
    if reason is None:
        reason = str(err["msg"]).removeprefix("Value error, ")
        if kind != "value_error":
            reason = f"{reason.lower()}, got {err.get('input')!r}"
    return f"{field}: {reason}" if field else reason


def _check_shapes(name: str, a: dict[str, np.ndarray], f: FeatureSpec,
                  heads: Sequence[str]) -> None:
    n, H = f.size, len(heads)
    W0, W1 = a["shared.W"], a["heads.W1"]
    hidden = W0.shape[1] if W0.ndim == 2 else -1
    width = W1.shape[1] // max(H, 1) if W1.ndim == 2 else -1
    expect = {"shared.W": (n, hidden), "shared.b": (hidden,), "heads.W1": (hidden, width * H),
              "heads.b1": (width * H,), "heads.W2": (width * H, 2 * H), "heads.b2": (2 * H,),
              "scaler.mean": (n,), "scaler.scale": (n,), "u_scale": (2,)}
    for k, shape in expect.items():
        if a[k].shape != shape or hidden <= 0 or width <= 0:
            raise ModelFileError(f"{name}: array {k!r} has shape {a[k].shape}, the feature spec "
                                 f"({n} features, {H} heads) needs {shape}")
    if not all(np.all(np.isfinite(v)) for v in a.values()):
        raise ModelFileError(f"{name}: corrupted model file, non-finite weights")
    if np.any(a["scaler.scale"] <= 0):
        raise ModelFileError(f"{name}: corrupted model file, non-positive scaler scale")
