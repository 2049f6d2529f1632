"""A small random model file for the distillation tests (no training needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distill.export import save_model
from distill.features import FeatureSpec
from distill.qp_spec import QpSpec
from mpc_smg.control.safety import SafetySpec


def random_arrays(spec: FeatureSpec, heads: int, seed: int = 0, hidden: int = 16,
                  width: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = spec.size
    W2 = np.zeros((width * heads, 2 * heads))
    for k in range(heads):
        W2[k * width:(k + 1) * width, 2 * k:2 * k + 2] = rng.normal(size=(width, 2))
    return {"shared.W": rng.normal(size=(n, hidden)) / np.sqrt(n),
            "shared.b": rng.normal(size=hidden) * 0.1,
            "heads.W1": rng.normal(size=(hidden, width * heads)) / np.sqrt(hidden),
            "heads.b1": rng.normal(size=width * heads) * 0.1,
            "heads.W2": W2, "heads.b2": rng.normal(size=2 * heads) * 0.1,
            "scaler.mean": rng.normal(size=n), "scaler.scale": rng.uniform(0.5, 2.0, size=n),
            "u_scale": np.array([0.5, 0.1])}


def write_random_model(path: Path, kind: str = "livenet", seed: int = 0) -> Path:
    spec = FeatureSpec()
    heads = ["ref", "obstacle", "liveness"] if kind == "livenet" else ["ref", "obstacle"]
    return save_model(path, kind, random_arrays(spec, len(heads), seed), spec,
                      QpSpec(liveness=kind == "livenet"), SafetySpec(), heads,
                      {"note": "random test model"})
