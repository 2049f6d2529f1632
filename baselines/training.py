"""What the two trainers share: the training environment, resumable checkpoints, the seeds."""

from __future__ import annotations

import os
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpc_smg.env import NavigationEnv, ObservationSpec, StartNoise, parallel_env

__all__ = ["TRAIN_SCENES", "Progress", "load_checkpoint", "resumable", "save_checkpoint",
           "seed_everything", "training_env"]

TRAIN_SCENES = ("doorway", "intersection")
"""The scenes of Table 1, one drawn per episode."""

Progress = Callable[[str, int, int], None]
"""``progress(description, done, total)``."""


def training_env(spec: ObservationSpec, noise: StartNoise) -> NavigationEnv:
    return parallel_env(list(TRAIN_SCENES), spec=spec, start_noise=noise)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` under a temporary name and rename it, so a kill never leaves half a
    checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    return torch.load(path, weights_only=False)


def resumable(path: Path, recipe: dict[str, Any]) -> dict[str, Any] | None:
    """The checkpoint at ``path`` (None if there is none), refused if another recipe made it:
    resuming continues the same training, it never mixes two."""
    from baselines.errors import BaselineError

    state = load_checkpoint(path)
    if state is not None and state["recipe"] != recipe:
        raise BaselineError(f"--work: {path} was made with another recipe ({state['recipe']}); "
                            f"rerun with the same options or use a fresh --work folder")
    return state
