r"""The rows of the per-step QP and the penalty map, written once in plain arithmetic.

Every function here uses only ``+ - * /``, ``abs`` and an array namespace ``xp`` (``numpy`` or
``torch``) for the two transcendental functions, so the runtime (numpy) and the training layer
(torch, differentiable) compute the same numbers from the same code.

Rows, for ``u = (omega, a)``:

.. math::

    -L_gL_f b_k\, u \le L_f^2 b_k + (p_1 + p_2) L_f b_k + p_1 p_2 b_k
    \quad\text{(HOCBF of every capsule and robot, relative degree 2)}

    -L_g b_j\, u \le L_f b_j + p_{\delta_j} \bigl(b_j - \tau\,[\delta_j < 0]\bigr)
    \quad\text{(time-to-conflict liveness, relative degree 1)}

``p_delta`` is ``p_fast`` for the robot that goes first (``delta = +1``) and ``p_slow`` for the
one that yields (``delta = -1``); ``tau`` is the time margin (the expert's ``time_margin``): the
yielding robot keeps ``t_ego - t_other >= tau`` rather than ``>= 0``, a shift of its barrier
that leaves ``L_f b`` and ``L_g b`` unchanged.
"""

from __future__ import annotations

from typing import Any

__all__ = ["hocbf_rows", "liveness_rows", "penalty", "saturate_rows"]


def hocbf_rows(b: Any, lf: Any, lf2: Any, lglf: Any, p1: Any, p2: Any) -> tuple[Any, Any]:
    """``(G, h)`` of the HOCBF rows: ``lglf`` (..., m, 2); the others (..., m) or broadcastable
    penalties."""
    return -lglf, lf2 + (p1 + p2) * lf + p1 * p2 * b


def liveness_rows(b: Any, lf: Any, lg: Any, delta: Any, p_slow: Any, p_fast: Any,
                  margin: float) -> tuple[Any, Any]:
    """``(G, h)`` of the liveness rows: ``lg`` (..., m, 2); ``b, lf, delta`` (..., m)."""
    yielding = (1.0 - delta) * 0.5
    p = p_fast * (1.0 - yielding) + p_slow * yielding
    return -lg, lf + p * (b - margin * yielding)


def saturate_rows(G: Any, h: Any, lb: Any, ub: Any) -> Any:
    """``max(h, min_{lb <= u <= ub} G u)`` row by row: ``G`` (..., m, 2), ``h`` (..., m),
    ``lb, ub`` (..., 2). A row that asks for more than the box allows becomes the most the box
    allows; a row the box can satisfy is unchanged (``min(a, b) = (a + b - |a - b|) / 2``)."""
    a, b = G * lb[..., None, :], G * ub[..., None, :]
    lowest = ((a + b - abs(a - b)) * 0.5).sum(-1)
    return (h + lowest + abs(h - lowest)) * 0.5


def penalty(raw: Any, floor: float, cap: float | None, xp: Any) -> Any:
    """The class-K gains from the raw head outputs: ``softplus(raw) + floor`` (unbounded,
    ``cap = None``) or ``floor + (cap - floor) sigmoid(raw)``; ``xp``: numpy or torch."""
    if cap is None:
        return xp.logaddexp(raw * 0.0, raw) + floor
    return floor + (cap - floor) * 0.5 * (1.0 + xp.tanh(0.5 * raw))
