"""The two numbers every safety decision shares: how far a hard row keeps from contact, and
when a QP row counts as satisfied."""

from __future__ import annotations

__all__ = ["FEASIBILITY_TOL", "HARD_MARGIN", "LENGTH_TOL", "SPEED_TOL", "row_violation"]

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


def row_violation(Gu: list[float], h: list[float]) -> float:
    """``max_k (G u - h)_k / (1 + max_k |h_k|)`` in plain floats (``-inf`` with no row)."""
    if not h:
        return -float("inf")
    return max(a - b for a, b in zip(Gu, h, strict=True)) / (1.0 + max(abs(x) for x in h))
