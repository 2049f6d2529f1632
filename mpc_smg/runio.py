"""Run folders: everything one ``smg run`` produced, written all-or-nothing.

A run is assembled in a hidden temporary folder beside the target and renamed into place at the
end, so an interrupted or failed run leaves no half-written folder behind; the next run into the
same place removes what a killed one (SIGKILL) could not.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mpc_smg.errors import SmgError
from mpc_smg.interrupts import deferred
from mpc_smg.metrics import EpisodeMetrics
from mpc_smg.sim import Rollout

__all__ = ["STAGING", "check_folder", "make_folder", "process_alive", "staged_folder",
           "sweep_stale", "write_json", "write_rollout"]


STAGING = ".{name}.{host}-{pid}."
"""Prefix of a staging folder beside its target: the host and process that own it, so that a
folder left by a process that died without clean-up (SIGKILL, power loss) can be told apart from
one still being written, even on a folder shared between machines."""


def _staging_prefix(name: str, pid: int | None = None) -> str:
    return STAGING.format(name=name, host=socket.gethostname(), pid=os.getpid() if pid is None
                          else pid)


def process_alive(pid: int) -> bool:
    """A process ``pid`` exists on this host (someone else's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def sweep_stale(target: Path) -> list[Path]:
    """Remove the staging folders of ``target`` left by dead processes of this host."""
    head = _staging_prefix(target.name, 0).removesuffix("0.")
    removed = []
    for tmp in target.parent.glob(f"{glob.escape(head)}*"):
        pid = tmp.name.removeprefix(head).split(".", 1)[0]
        if tmp.is_dir() and pid.isdigit() and not process_alive(int(pid)):
            shutil.rmtree(tmp, ignore_errors=True)
            removed.append(tmp)
    return removed


def check_folder(target: Path, option: str = "--out", empty: bool = False) -> None:
    """Refuse, before anything is written, an output folder that names a file (or, with
    ``empty``, one that holds anything) or has a file where one of its parents should be."""
    for place in (target, *target.parents):
        if place.exists():
            if not place.is_dir():
                raise SmgError(f"{option}: {place} exists and is a file, not a folder")
            break
    if empty and target.is_dir() and any(target.iterdir()):
        raise SmgError(f"{option}: {target} exists and is not empty")


def make_folder(target: Path, option: str = "--out") -> Path:
    """Create the folder of a resumable command (kept between runs), or one clear error."""
    check_folder(target, option)
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SmgError(f"{option}: cannot create {target} ({exc.strerror or exc})") from exc
    return target


@contextmanager
def staged_folder(target: Path) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``target`` only if the block succeeds.

    On any exception, Ctrl-C and SIGTERM included (:mod:`mpc_smg.interrupts`), the temporary
    folder is removed with those signals held back, so nothing half-written is left.
    """
    target = Path(target)
    check_folder(target, empty=True)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale(target)
        tmp = Path(tempfile.mkdtemp(prefix=_staging_prefix(target.name), dir=target.parent))
    except OSError as exc:
        raise SmgError(f"--out: cannot create a folder in {target.parent} "
                       f"({exc.strerror or exc})") from exc
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp makes it private; a run folder is an ordinary folder
    try:
        yield tmp
        check_folder(target, empty=True)  # another process may have filled it meanwhile
        if target.exists():
            target.rmdir()
        tmp.rename(target)
    except BaseException:
        with deferred():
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
