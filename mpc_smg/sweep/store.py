"""A sweep folder: one Parquet part per finished episode, the configuration, the results.

Layout::

    OUT/
      sweep.json              what every episode of the folder shares (controller, parameters,
                              model, back-end, sensing, seed); a rerun must match it
      episodes/<family>-<index>.parquet
                              one row per finished episode, written under a temporary name
                              and renamed as soon as the episode comes back
      episodes.parquet        every requested episode's row, gathered at the end
      summary.json, summary.md, figures/*.png

A part file exists only once its episode is complete, so an interrupted sweep keeps every
finished episode and a rerun runs exactly the missing ones.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mpc_smg.errors import SmgError

__all__ = ["SCHEMA_FIELDS", "SweepError", "SweepFolder"]

SCHEMA_FIELDS: dict[str, str] = {
    "family": "string", "index": "int64", "seed": "int64", "n_robots": "int64",
    "controller": "string", "scenario": "string", "outcome": "string", "makespan": "float64",
    "solo_bound": "float64", "makespan_ratio": "float64", "min_clearance": "float64",
    "delta_v": "float64", "fallback_steps": "int64", "fallback_counts": "string",
    "cycle_ms_median": "float64", "cycle_ms_p95": "float64", "steps": "int64",
    "wall_s": "float64", "error": "string",
}
"""The columns of an episode row and their Arrow types (units: s, m, m/s, ms)."""


class SweepError(SmgError, ValueError):
    """An invalid sweep request, or a folder that holds another sweep."""


def _schema() -> Any:
    import pyarrow as pa

    return pa.schema([(name, getattr(pa, kind)()) for name, kind in SCHEMA_FIELDS.items()])


class SweepFolder:
    """The files of one sweep (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.parts = self.root / "episodes"

    def check_config(self, config: dict[str, Any]) -> None:
        """Refuse a folder that holds a sweep of another configuration (reads only)."""
        path = self.root / "sweep.json"
        if not path.is_file():
            if self.root.exists() and not self.root.is_dir():
                raise SweepError(f"--out: {self.root} is a file, not a folder")
            return
        try:
            held = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise SweepError(f"--out: {path} is unreadable ({exc})") from exc
        changed = sorted(k for k in set(held) | set(config) if held.get(k) != config.get(k))
        if changed:
            raise SweepError(f"--out: {self.root} holds a sweep with another "
                             f"{', '.join(changed)}; resume it with the same options or use "
                             f"another folder")

    def open(self, config: dict[str, Any]) -> None:
        """Create the folder (first run), write ``sweep.json`` and drop half-written parts."""
        self.parts.mkdir(parents=True, exist_ok=True)
        if not (self.root / "sweep.json").is_file():
            self.write_text("sweep.json", json.dumps(config, indent=2, sort_keys=True))
        for stale in self.parts.glob(".*.tmp-*"):
            stale.unlink(missing_ok=True)

    def _part(self, family: str, index: int) -> Path:
        return self.parts / f"{family}-{index:05d}.parquet"

    def done(self) -> set[tuple[str, int]]:
        """The ``(family, index)`` of every finished episode."""
        keys = set()
        for path in self.parts.glob("*.parquet"):
            family, _, index = path.stem.rpartition("-")
            if family and index.isdigit():
                keys.add((family, int(index)))
        return keys

    def save(self, record: dict[str, Any]) -> None:
        """Write one episode's row (atomic: a temporary name, then a rename)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pylist([{k: record.get(k) for k in SCHEMA_FIELDS}],
                                     schema=_schema())
        final = self._part(record["family"], int(record["index"]))
        tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
        pq.write_table(table, tmp)
        os.replace(tmp, final)

    def load(self, keys: Iterable[tuple[str, int]]) -> list[dict[str, Any]]:
        """The rows of ``keys`` (each must be finished), in that order."""
        import pyarrow.parquet as pq

        return [pq.read_table(self._part(f, i), schema=_schema()).to_pylist()[0]
                for f, i in keys]

    def write_text(self, name: str, text: str) -> Path:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
        return path

    def write_table(self, records: list[dict[str, Any]]) -> Path:
        """``episodes.parquet``: every given row, one table (atomic)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = self.root / "episodes.parquet"
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        pq.write_table(pa.Table.from_pylist(records, schema=_schema()), tmp, compression="zstd")
        os.replace(tmp, path)
        return path
