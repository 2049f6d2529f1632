"""Run folders: everything one ``smg run`` produced, written all-or-nothing.

A run is assembled in a hidden temporary folder beside the target and renamed into place at the
end, so an interrupted or failed run leaves no half-written folder behind.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mpc_smg.metrics import EpisodeMetrics
from mpc_smg.sim import Rollout

__all__ = ["staged_folder", "write_json", "write_rollout"]


@contextmanager
def staged_folder(target: Path) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``target`` only if the block succeeds."""
    target = Path(target)
    if target.exists() and any(target.iterdir()):
        raise FileExistsError(f"--out: {target} exists and is not empty")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private; a run folder is an ordinary folder
    try:
        yield tmp
        if target.exists():
            target.rmdir()
        tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json(path: Path, data: Any) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    tmp.replace(path)
    return path


def write_rollout(folder: Path, rollout: Rollout, metrics: EpisodeMetrics) -> None:
    """Scenario as resolved, rollout arrays (npz), step infos and metrics."""
    (folder / "scenario.yaml").write_text(rollout.scenario.resolved().to_yaml(), encoding="utf-8")
    arrays: dict[str, np.ndarray] = {
        "times": rollout.times, "states": rollout.states, "controls": rollout.controls,
        "solve_times": rollout.solve_times, "fallback": rollout.fallback,
        "solver_status": rollout.solver_status.astype(str), "setup_times": rollout.setup_times,
    }
    arrays.update({f"preferred_path_{i}": p for i, p in enumerate(rollout.preferred_paths)})
    np.savez_compressed(folder / "rollout.npz", **arrays)  # type: ignore[arg-type]
    write_json(folder / "step_info.json", {"controller": rollout.controller,
                                           "extras": rollout.extras})
    write_json(folder / "metrics.json", metrics.to_json_dict())
