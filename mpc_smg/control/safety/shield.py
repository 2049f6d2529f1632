r"""The shield: one ordered list of stages, one loop, one acceptance test.

A stage proposes a control; the loop (:func:`first_safe`) takes the first proposal that exists
and keeps the braking invariant
(:meth:`mpc_smg.control.safety.invariant.BrakingInvariant.holds_after`), and brakes along the
heading when none does. Each stage has its own :class:`Fallback` code, the same meaning for every
controller, and ``metrics.json`` counts the steps of each code.

The distilled controllers' stages are data (:data:`STAGES`): which liveness rows the QP keeps and
which box it uses. The runtime (numpy) and the training layer (torch) build them with the same
functions of :mod:`mpc_smg.control.safety.rows`, :func:`stage_keep` and :func:`stage_saturates`
(:func:`stage_rows` for padded rows), so both apply the same
policy. The training layer accepts on feasibility alone (the invariant needs the whole map, which a
training sample does not carry); the stages that restrict the box can only be reached through
the invariant (each is a sub-problem of a full-box stage before it), so wherever the invariant
holds the two are the same policy.

The experts' stages are their NLP, the relaxed NLP, the backup safety filter (the same exact QP
with no liveness rows) and its two invariant repairs (:mod:`mpc_smg.control.controllers.mpc_cbf`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Literal

import numpy as np

from mpc_smg.control.safety.rows import saturate_rows

__all__ = [
    "DEFAULT_STAGES",
    "SAFETY_SPEC_VERSION",
    "STAGES",
    "Fallback",
    "SafetySpec",
    "Stage",
    "first_safe",
    "stage_box",
    "stage_keep",
    "stage_rows",
    "stage_saturates",
]


class Fallback(IntEnum):
    """Which stage chose a robot's control at a step (recorded per robot and step; larger is a
    later stage). Each code means one thing, whichever controller records it."""

    NONE = 0
    """The controller's own answer: the expert's NLP, the distilled controller's full QP."""
    RELAXED_NLP = 1
    """Expert: its NLP re-solved with hard robot clearance at the next controllable plan step
    only (static obstacles stay hard)."""
    LIVENESS_SATURATED = 2
    """Distilled: the full QP was infeasible; liveness rows that asked for more than the box
    allows were saturated to it (the robot brakes or accelerates as hard as it can)."""
    LEADER_ROWS_DROPPED = 3
    """Distilled: the rows of the conflicts this robot goes first in were dropped (its yielding
    rows stay, saturated)."""
    LIVENESS_DROPPED = 4
    """Distilled: every liveness row was dropped (obstacle and robot rows and the box stay)."""
    SAFETY_FILTER = 5
    """Expert: the backup safety filter (the one-step CBF-QP, no liveness rows) around what is
    left of its last plan."""
    TURN_HELD = 6
    """The answers before broke the braking invariant; the QP again with the turn rate pinned
    to 0 (where the box's speed cap guarantees the invariant against walls)."""
    SLOWEST = 7
    """The QP again with the acceleration pinned to its lowest value (a slow robot turns on the
    spot, with a braking line that shrinks)."""
    BRAKE = 8
    """No stage found an acceptable control: braking along the heading."""


Liveness = Literal["all", "saturated", "yielding", "none"]
Box = Literal["full", "turn_held", "slowest"]


@dataclass(frozen=True)
class Stage:
    """One stage of the distilled shield: the QP with these liveness rows and this box."""

    name: str
    code: Fallback
    liveness: Liveness
    """``all``: every row as the network set it; ``saturated``: every row, saturated to the
    box; ``yielding``: only the rows of conflicts this robot yields in, saturated; ``none``."""
    box: Box
    """``full``: the controller's box; ``turn_held``: ``omega = 0``; ``slowest``: ``a = lb_a``."""


STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("qp", Fallback.NONE, "all", "full"),
    Stage("liveness saturated", Fallback.LIVENESS_SATURATED, "saturated", "full"),
    Stage("leader rows dropped", Fallback.LEADER_ROWS_DROPPED, "yielding", "full"),
    Stage("liveness dropped", Fallback.LIVENESS_DROPPED, "none", "full"),
    Stage("turn held", Fallback.TURN_HELD, "yielding", "turn_held"),
    Stage("slowest", Fallback.SLOWEST, "none", "slowest"),
)}
"""Every stage the distilled shield knows, by name."""
DEFAULT_STAGES = tuple(STAGES)
"""The distilled shield's order (braking always follows the last)."""
SAFETY_SPEC_VERSION = 1


@dataclass(frozen=True)
class SafetySpec:
    """The safety policy of a distilled model, saved in its file (one default per field, here)."""

    stages: tuple[str, ...] = DEFAULT_STAGES
    """Stage names in order (:data:`STAGES`); braking follows the last."""
    stopped_speed: float = 0.0
    """m/s; other robots at or below it are stopped obstacles for the braking invariant (clause
    2, which assumes they stay where they are); faster ones are checked by their braking paths
    (clause 4). At rest only: with the goal tolerance's 0.05 m/s, a robot creeping at 0.04 m/s
    counted as parked, and a BarrierNet robot that started up beside it skipped its braking
    paths and touched it (-5 mm, validation perturbation 35 of seed 99)."""
    follow_cos: float = 0.5
    """A moving robot ahead whose heading is within 60 degrees of the robot's is a leader."""
    version: int = SAFETY_SPEC_VERSION

    def __post_init__(self) -> None:
        unknown = [s for s in self.stages if s not in STAGES]
        if unknown or not self.stages:
            raise ValueError(f"safety spec: stages: unknown {unknown}; choose from "
                             f"{', '.join(STAGES)}")
        if not 0.0 <= self.stopped_speed < 1.0:
            raise ValueError(f"safety spec: stopped_speed: {self.stopped_speed} not in [0, 1)")
        if not -1.0 <= self.follow_cos <= 1.0:
            raise ValueError(f"safety spec: follow_cos: {self.follow_cos} not in [-1, 1]")

    def stage_list(self) -> list[Stage]:
        return [STAGES[name] for name in self.stages]

    def to_dict(self) -> dict[str, Any]:
        return {"stages": list(self.stages), "stopped_speed": self.stopped_speed,
                "follow_cos": self.follow_cos, "version": self.version}

    @classmethod
    def from_dict(cls, data: Any) -> SafetySpec:
        """Read a saved spec; a ``ValueError`` names the field on any problem."""
        if not isinstance(data, dict):
            raise ValueError("safety spec: missing")
        if data.get("version") != SAFETY_SPEC_VERSION:
            raise ValueError(f"safety spec: version {data.get('version')!r} is not supported "
                             f"({SAFETY_SPEC_VERSION})")
        try:
            return cls(stages=tuple(str(s) for s in data["stages"]),
                       stopped_speed=float(data["stopped_speed"]),
                       follow_cos=float(data["follow_cos"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"safety spec: invalid ({exc!r})") from exc


def stage_keep(stage: Stage, delta: Any, mask: Any) -> Any:
    """1 for each liveness row that ``stage`` keeps: ``delta``, ``mask`` (..., m) are the role
    (+1 goes first, -1 yields) and 1 for a real row."""
    if stage.liveness == "none":
        return mask * 0.0
    if stage.liveness == "yielding":
        return mask * (delta < 0)
    return mask


def stage_rows(stage: Stage, G: Any, h: Any, delta: Any, mask: Any, lb: Any, ub: Any
               ) -> tuple[Any, Any]:
    """The liveness rows ``(G, h)`` (..., m, 2), (..., m) that ``stage`` keeps
    (:func:`stage_keep`): the others become inactive (``G = 0``, ``h = 1``), kept rows are
    saturated to the stage's box ``(lb, ub)`` where the stage says so. Plain arithmetic: numpy
    and torch alike."""
    keep = stage_keep(stage, delta, mask)
    G = G * keep[..., None]
    h = h * keep + (1.0 - keep)
    if stage_saturates(stage):
        h = saturate_rows(G, h, lb, ub)
    return G, h


def stage_saturates(stage: Stage) -> bool:
    """Whether ``stage`` saturates the liveness rows it keeps to its box
    (:func:`mpc_smg.control.safety.rows.saturate_rows`)."""
    return stage.liveness in ("saturated", "yielding")


def stage_box(box: Box, lb: Any, ub: Any, xp: Any) -> tuple[Any, Any]:
    """A stage's box (:attr:`Stage.box`) from the controller's ``(lb, ub)`` (..., 2); ``xp``:
    numpy or torch."""
    if box == "full":
        return lb, ub
    if box == "turn_held":
        return (xp.stack([lb[..., 0] * 0.0, lb[..., 1]], -1),
                xp.stack([ub[..., 0] * 0.0, ub[..., 1]], -1))
    return lb, xp.stack([ub[..., 0], lb[..., 1]], -1)


Attempt = tuple[Fallback, str, Callable[[], "np.ndarray | None"]]


def first_safe(attempts: Iterable[Attempt], accept: Callable[[np.ndarray], bool],
               brake: np.ndarray) -> tuple[np.ndarray, Fallback, str, int]:
    """The first attempt that proposes a control (not None) that ``accept`` takes; else
    ``brake``. Returns the control, its code, its status and how many attempts ran."""
    tried = 0
    for code, status, propose in attempts:
        tried += 1
        u = propose()
        if u is not None and accept(u):
            return u, code, status, tried
    return brake, Fallback.BRAKE, "no stage kept the braking invariant", tried
