"""The two numbers every safety decision shares: how far a hard row keeps from contact, and
when a QP row counts as satisfied."""

from __future__ import annotations

__all__ = ["FEASIBILITY_TOL", "HARD_MARGIN", "LENGTH_TOL", "SAME_QP_TOL", "SPEED_TOL",
           "row_violation", "same_numbers"]

HARD_MARGIN = 1e-3
"""m; the hard rows (clearance, braking line) keep this much beyond contact, so a solver's
tolerance never means contact. The experts' buffers shape only their slacked decay rows: a
robot that a fallback left inside a buffer must not find every later problem infeasible."""

FEASIBILITY_TOL = 1e-9
"""Largest relative row violation ``max_k (G u - h)_k / (1 + max_k |h_k|)`` of an answer that
counts as feasible. One number for the exact solver's verdict, for the answers of PIQP and
Clarabel, and for the training layer: the rows' ``h`` reach ~1e5 with large learned penalties,
so the test is relative to the largest right-hand side."""

LENGTH_TOL = 1e-9
"""m; round-off allowed when the check face of the braking invariant compares a braking distance
with a free distance that the box face computed along another route (a million times smaller
than :data:`HARD_MARGIN`, which the distances already keep)."""

SPEED_TOL = 1e-9
"""m/s; a speed within this of the invariant's stopped speed is at rest: braking ends at a
speed of a few 1e-17 m/s, which must not make a parked robot a moving one (clause 4, where a
leader may leave it to the yielder) instead of an obstacle on the ray (clause 2)."""


SAME_QP_TOL = 1e-12
"""Relative difference below which two stages' QPs are one problem, which the shield solves once
(its answer was already refused). The stages come from one forward pass, and the batched forward
pass (one matrix product over every robot) rounds differently from the per-robot one, by ~1e-16:
compared bit for bit, two stages were one problem on one path and two on the other, and the QP
counts of the two paths parted. Skipping a stage never makes a step less safe (every answer used
is checked); at 1e-12 the skipped problem's answer would differ far below
:data:`FEASIBILITY_TOL`."""


def same_numbers(a: float, b: float, tol: float = SAME_QP_TOL) -> bool:
    """``a`` and ``b`` agree to ``tol``, relative to ``1 + max(|a|, |b|)`` (plain scalar code:
    the fast path compiles it as it is)."""
    return abs(a - b) <= tol * (1.0 + max(abs(a), abs(b)))


def row_violation(Gu: list[float], h: list[float]) -> float:
    """``max_k (G u - h)_k / (1 + max_k |h_k|)`` in plain floats (``-inf`` with no row)."""
    if not h:
        return -float("inf")
    return max(a - b for a, b in zip(Gu, h, strict=True)) / (1.0 + max(abs(x) for x in h))
