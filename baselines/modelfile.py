"""Model files of the learned baselines: one ``.npz`` with the networks' arrays and a JSON
header (kind, observation spec, settings), written atomically."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from baselines.errors import ModelFileError
from mpc_smg.env.observation import ObservationSpec

__all__ = [
    "BaselineModel",
    "default_model_path",
    "load_model",
    "mlp_arrays",
    "mlp_layers",
    "save_model",
]

FORMAT = 1


@dataclass(frozen=True)
class BaselineModel:
    kind: str
    spec: ObservationSpec
    settings: dict[str, Any]
    arrays: dict[str, np.ndarray]
    path: Path | None = None


def default_model_path(kind: str) -> Path:
    """The shipped model of ``kind`` (``macbf`` or ``pic``)."""
    return Path(str(resources.files("baselines").joinpath("models", f"{kind}.npz")))


def mlp_arrays(prefix: str, layers: list[tuple[np.ndarray, np.ndarray]]
               ) -> dict[str, np.ndarray]:
    """The arrays of one exported MLP under ``prefix``."""
    out = {}
    for k, (W, b) in enumerate(layers):
        out[f"{prefix}.{k}.W"], out[f"{prefix}.{k}.b"] = W, b
    return out


def mlp_layers(model: BaselineModel, prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The layers of the MLP stored under ``prefix``."""
    layers, k = [], 0
    while f"{prefix}.{k}.W" in model.arrays:
        layers.append((model.arrays[f"{prefix}.{k}.W"], model.arrays[f"{prefix}.{k}.b"]))
        k += 1
    if not layers:
        raise ModelFileError(f"{model.path}: no network {prefix!r} in the model file")
    return layers


def save_model(path: Path, kind: str, spec: ObservationSpec, settings: dict[str, Any],
               arrays: dict[str, np.ndarray]) -> Path:
    header = {"format": FORMAT, "kind": kind, "spec": spec.__dict__, "settings": settings}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    try:
        payload: dict[str, Any] = {"header": np.array(json.dumps(header)), **arrays}
        np.savez(tmp, **payload)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_model(path: str | Path, kind: str) -> BaselineModel:
    """Read a model file of ``kind``; any problem is a :class:`ModelFileError`."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: model file not found (train it with "
                             f"`smg baselines train --only {kind}`)")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(str(data["header"]))
            arrays = {k: data[k] for k in data.files if k != "header"}
        spec = ObservationSpec(**header["spec"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ModelFileError(f"{path}: not a baselines model file ({exc})") from exc
    if header.get("format") != FORMAT:
        raise ModelFileError(f"{path}: model format {header.get('format')}, expected {FORMAT}")
    if header.get("kind") != kind:
        raise ModelFileError(f"{path}: a {header.get('kind')} model, not {kind}")
    return BaselineModel(kind, spec, header["settings"], arrays, path)
