"""The oracle's figures as one frozen, JSON-serialisable result."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal

import numpy as np

__all__ = ["OracleResult", "Status"]

Status = Literal["solved", "infeasible", "unsolved"]
"""``solved``: a plan was found and re-simulated; ``infeasible``: proven that none exists
within the duration; ``unsolved``: none found, nothing proven."""

_ARRAYS = ("time_states", "time_controls", "smooth_states", "smooth_controls")


@dataclass(frozen=True, eq=False)
class OracleResult:
    """The centralized optimum of one scenario (every time in s, as re-simulated).

    ``T_star_s`` and the other figures are None unless ``status == "solved"``; infeasible and
    unsolved scenarios never carry a number that could be mistaken for a result.
    """

    scenario: str
    margin: float
    """m; extra clearance demanded beyond touching."""
    status: Status
    reason: str
    """Why the status is not ``solved`` (empty when it is)."""
    T_star_s: float | None
    """Minimum makespan: the re-simulated makespan of the fastest plan found."""
    T_star_is_upper_bound: bool | None
    """True unless T* equals the proven lower bound (then no faster plan exists)."""
    lower_bound_s: float | None
    """Proven: the largest solo 1-D bound along a straight line."""
    solo_times_s: tuple[float | None, ...]
    """Each robot alone (others removed), found by the same search."""
    solo_is_upper_bound: tuple[bool | None, ...]
    interaction_cost_s: float | None
    """``T* - max(solo)``: what sharing the space costs even with perfect coordination."""
    smooth_reach_s: float | None
    """The least-speed-change plan must reach the goals by then (T* + 1 s)."""
    delta_v: float | None
    """m/s; metrics ``delta_v`` of the least-speed-change plan, re-simulated."""
    delta_path: float | None
    """m; metrics ``delta_path`` of that plan against the desired paths."""
    makespan_s: float | None
    """Re-simulated makespan of the least-speed-change plan."""
    min_clearance_m: float | None
    """Smallest surface gap in the re-simulation of the fastest plan."""
    smooth_min_clearance_m: float | None
    winner: str
    """Which guess found T* (e.g. ``order 1-0, gap 1 s``)."""
    n_solves: int
    wall_time_s: float
    """Of the computation (a cached result keeps the figure of the run that made it)."""
    time_states: np.ndarray | None = field(default=None, repr=False)
    """(T+1, n, 4) re-simulated states of the fastest plan."""
    time_controls: np.ndarray | None = field(default=None, repr=False)
    """(T, n, 2) its controls as applied."""
    smooth_states: np.ndarray | None = field(default=None, repr=False)
    smooth_controls: np.ndarray | None = field(default=None, repr=False)

    def figures(self) -> dict[str, Any]:
        """Every scalar field (no arrays), JSON-ready."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name in _ARRAYS:
                continue
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else _plain(value)
        return out

    def to_json_dict(self) -> dict[str, Any]:
        """Figures plus plan arrays as nested lists; :meth:`from_json_dict` reads it back."""
        data = self.figures()
        for name in _ARRAYS:
            arr = getattr(self, name)
            data[name] = None if arr is None else np.asarray(arr, float).tolist()
        return data

    @classmethod
    def from_json_dict(cls, data: dict[str, Any]) -> OracleResult:
        kwargs = dict(data)
        for name in ("solo_times_s", "solo_is_upper_bound"):
            kwargs[name] = tuple(kwargs[name])
        for name in _ARRAYS:
            value = kwargs.get(name)
            kwargs[name] = None if value is None else np.asarray(value, dtype=float)
        return cls(**kwargs)


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
