"""Keep numba's disk cache of the kernels in step with every source file they compile.

numba invalidates a function's cached machine code when *its own* file changes, not when a
function it calls from another file does, nor when a module-level constant it reads from
another module does. The kernels cross files (``kernels`` calls ``invariant``, which compiles
``mpc_smg.model.dynamics``'s braking distances; ``kernels`` compiles
``distill.features.free_distance_to_goal``; both read the indices of ``layout``), so a change
of the invariant's mirror alone would leave ``robot_shield``'s cached code stale. Hence one
digest of all those files, kept beside the cache: when it differs, every kernel's cache is
flushed (and rebuilt on the next call).
"""

from __future__ import annotations

import hashlib
import inspect
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType

__all__ = ["refresh"]

STAMP = "distill-fast-sources.sha256"


def _digest(modules: Iterable[ModuleType]) -> str:
    h = hashlib.sha256()
    for module in modules:
        h.update(Path(inspect.getfile(module)).read_bytes())
    return h.hexdigest()


def refresh(kernels: Iterable[object], sources: Iterable[ModuleType]) -> None:
    """Flush the disk cache of every dispatcher of ``kernels`` when the digest of ``sources``
    is not the one their cache was written with; then record the digest."""
    dispatchers = [k for k in kernels if getattr(k, "_cache", None) is not None]
    if not dispatchers:
        return
    digest = _digest(sources)
    folder = Path(dispatchers[0]._cache.cache_path)  # type: ignore[attr-defined]
    stamp = folder / STAMP
    try:
        if stamp.is_file() and stamp.read_text(encoding="utf-8") == digest:
            return
    except OSError:
        pass
    for dispatcher in dispatchers:
        dispatcher._cache.flush()  # type: ignore[attr-defined]
    try:
        folder.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest, encoding="utf-8")
    except OSError:
        pass  # a read-only cache: flushed (and recompiled) at every start, still correct
