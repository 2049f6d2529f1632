"""A small content-addressed disk cache for results that are expensive and deterministic
(desired paths, oracle solutions). Keys hash the inputs' canonical JSON and the package version;
values are JSON files written atomically, so concurrent workers never read half a file."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from mpc_smg import __version__

__all__ = ["cache_dir", "cache_get", "cache_key", "cache_put"]


def cache_dir(kind: str) -> Path:
    """``$SMG_CACHE_DIR/kind`` (default ``~/.cache/mpc-smg/kind``)."""
    root = os.environ.get("SMG_CACHE_DIR") or os.path.join(Path.home(), ".cache", "mpc-smg")
    return Path(root) / kind


def cache_key(*parts: Any) -> str:
    blob = json.dumps([__version__, *parts], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def cache_get(kind: str, key: str) -> Any | None:
    path = cache_dir(kind) / f"{key}.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def cache_put(kind: str, key: str, value: Any) -> None:
    folder = cache_dir(kind)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{key}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(value), encoding="utf-8")
        tmp.replace(folder / f"{key}.json")
    except OSError:
        pass  # a cache that cannot be written is only slower, never wrong
