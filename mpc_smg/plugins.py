"""Entry points of this package's plugin groups (``mpc_smg.controllers``, ``mpc_smg.commands``),
read from the installed metadata without importing any plugin."""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points

__all__ = ["plugin_entry_points"]


def plugin_entry_points(group: str) -> list[EntryPoint]:
    """The entry points of ``group``: ``mpc_smg``'s own first, then the others by name (a stable
    order for listings and ``smg --help``); of two with the same name, the first found wins."""
    found: dict[str, EntryPoint] = {}
    for point in entry_points(group=group):
        found.setdefault(point.name, point)
    return sorted(found.values(),
                  key=lambda p: (not p.value.startswith("mpc_smg."), p.name))
