r"""The per-step QP, solved exactly; PIQP and Clarabel through qpsolvers as selectable solvers.

.. math::

    u^* = \arg\min_u \tfrac12 \|u - u_{ref}\|^2 \quad\text{s.t.}\quad G u \le h,\;\;
    lb \le u \le ub

Two variables, ``P = I``: ``u*`` is the Euclidean projection of ``u_ref`` onto a convex polygon
(the box keeps it bounded). Its optimum is ``u_ref`` itself, the projection onto one row's line
or the intersection of two rows' lines, so :func:`solve_exact` enumerates those candidates and
returns the feasible one closest to ``u_ref``: the exact optimum, and an exact verdict when no
candidate is feasible (then the polygon is empty). Feasible means a relative row violation of
at most :data:`~mpc_smg.control.safety.tolerances.FEASIBILITY_TOL`, for every solver.

:func:`solve` answers with the chosen back-end. The verdict "infeasible" is always the exact
solver's: an interior-point solver that stops at its iteration limit, or fails on a badly scaled
feasible problem (rows with ``|h| ~ 1e5``), never makes the shield drop a row; the exact answer is
used instead and the step records it (:attr:`QpAnswer.solver_ok`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Final

import numpy as np
import qpsolvers

from mpc_smg.control.safety.tolerances import FEASIBILITY_TOL, row_violation
from mpc_smg.errors import ParamsError

__all__ = [
    "DEFAULT_QP_SOLVER",
    "QP_SOLVERS",
    "QP_SOLVER_OPTIONS",
    "QpAnswer",
    "StepQp",
    "check_solver",
    "solve",
    "solve_exact",
    "step_qp",
]

QP_SOLVERS = ("exact", "piqp", "clarabel")
DEFAULT_QP_SOLVER: Final = "piqp"
"""The distilled runtime's default back-end (through qpsolvers); the verdict stays exact."""
QP_SOLVER_OPTIONS: dict[str, dict[str, float]] = {
    "exact": {},
    "piqp": {"eps_abs": 1e-12, "eps_rel": 1e-12, "eps_duality_gap_abs": 1e-12,
             "eps_duality_gap_rel": 1e-12},
    "clarabel": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
}
"""Tolerances passed to each back-end, chosen by measurement on 10,056 QPs recorded from the
shipped LiveNet (``tests/test_safety_qp.py::test_recorded_qps_agree``, docs/safety.md). ``u_ref``
is clipped into the box first, so a clipped input sits on a bound with a zero multiplier (no
strict complementarity) and an interior-point method stops about ``sqrt(tol)`` inside it: at
1e-10 PIQP and Clarabel were up to 9.7e-6 and 8.3e-6 off the exact answer (about 3,550 QPs
beyond 1e-6), at 1e-11 PIQP 3.1e-6; at 1e-12 PIQP 9.7e-7 with no failure, Clarabel 8.3e-7 with
2 failures (counted; the exact answer stands in)."""


@dataclass(frozen=True)
class StepQp:
    """One step's QP: ``u_ref`` (2,) already clipped into the box, ``G`` (m, 2), ``h`` (m,),
    ``lb``, ``ub`` (2,)."""

    u_ref: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    @classmethod
    def from_problem(cls, problem: qpsolvers.Problem) -> StepQp:
        """A two-variable ``qpsolvers.Problem`` with ``P = I``, a box and no equality rows."""
        if (problem.q.shape != (2,) or problem.A is not None or problem.lb is None
                or problem.ub is None or not np.allclose(problem.P, np.eye(2))):
            raise ValueError("StepQp: expects P = I on 2 variables, a box and no equality rows")
        G = np.zeros((0, 2)) if problem.G is None else np.asarray(problem.G, float)
        h = np.zeros(0) if problem.h is None else np.asarray(problem.h, float)
        return cls(-np.asarray(problem.q, float), G, h, np.asarray(problem.lb, float),
                   np.asarray(problem.ub, float))

    def problem(self) -> qpsolvers.Problem:
        """The same QP as a ``qpsolvers.Problem`` (``P = I``, ``q = -u_ref``)."""
        rows = len(self.h) > 0
        return qpsolvers.Problem(P=np.eye(2), q=-self.u_ref, G=self.G if rows else None,
                                 h=self.h if rows else None, lb=self.lb, ub=self.ub)

    @cached_property
    def constraints(self) -> tuple[list[list[float]], list[float]]:
        """Every row and bound as ``rows u <= rhs`` in plain floats, the bounds last (``u <= ub``,
        ``-u <= -lb``): made once per QP for the exact solver and the feasibility check."""
        (l0, l1), (b0, b1) = self.lb.tolist(), self.ub.tolist()
        return ([*self.G.tolist(), [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]],
                [*self.h.tolist(), b0, b1, -l0, -l1])

    def violation(self, u: np.ndarray) -> float:
        """Relative violation of every row and bound by ``u`` (``<= FEASIBILITY_TOL``: feasible)."""
        u0, u1 = float(u[0]), float(u[1])
        rows, rhs = self.constraints
        Gu = [*(g0 * u0 + g1 * u1 for g0, g1 in rows[:-4]), u0, u1, -u0, -u1]
        return row_violation(Gu, rhs)


def step_qp(u_ref: np.ndarray, G: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray
            ) -> StepQp:
    """Build a :class:`StepQp`: a non-finite ``u_ref`` entry becomes 0, then ``u_ref`` is
    clipped into the box (the training layer clips the same way)."""
    u = np.asarray(u_ref, float)
    if not all(math.isfinite(x) for x in u.tolist()):
        u = np.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0)
    lb, ub = np.asarray(lb, float), np.asarray(ub, float)
    return StepQp(np.minimum(np.maximum(u, lb), ub), np.asarray(G, float).reshape(-1, 2),
                  np.asarray(h, float).reshape(-1), lb, ub)


def solve_exact(qp: StepQp) -> np.ndarray | None:
    """The exact optimum, or ``None`` if the QP is infeasible (see the module docstring).

    Candidates in order of cost: ``u_ref``; the projection onto each row that ``u_ref``
    violates (if one is feasible it is the optimum: the polygon lies in that row's half-plane,
    and the projection is the half-plane's closest point); else every vertex of two rows or
    bounds, of which the closest feasible one is the optimum. A non-finite row makes the QP
    count as infeasible.
    """
    tol = FEASIBILITY_TOL
    rows, rhs = qp.constraints
    if not all(math.isfinite(x) for row in rows for x in row) or not all(
            math.isfinite(x) for x in rhs):
        return None  # a row that is not a number certifies nothing
    scale = tol * (1.0 + max(abs(x) for x in rhs))

    def feasible(x: float, y: float) -> bool:
        return all(g0 * x + g1 * y - r <= scale for (g0, g1), r in zip(rows, rhs, strict=True))

    ux, uy = qp.u_ref.tolist()
    violated = [k for k, ((g0, g1), r) in enumerate(zip(rows, rhs, strict=True))
                if g0 * ux + g1 * uy - r > scale]
    if not violated:
        return qp.u_ref.copy()
    for k in violated:
        g0, g1 = rows[k]
        gg = g0 * g0 + g1 * g1
        if gg <= 1e-300:
            continue  # 0 u <= r < 0: no point satisfies this row
        step = (g0 * ux + g1 * uy - rhs[k]) / gg
        x, y = ux - step * g0, uy - step * g1
        if feasible(x, y):
            return np.array([x, y])
    return _best_vertex(np.array(rows), np.array(rhs), qp.u_ref, scale)


def _best_vertex(A: np.ndarray, b: np.ndarray, u_ref: np.ndarray, scale: float
                 ) -> np.ndarray | None:
    """The feasible intersection of two row lines closest to ``u_ref`` (vectorised: there are
    ``m (m - 1) / 2`` pairs)."""
    i, j = np.triu_indices(len(b), k=1)
    det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
    norms = np.hypot(A[:, 0], A[:, 1])
    keep = np.abs(det) > 1e-12 * norms[i] * norms[j]
    i, j, det = i[keep], j[keep], det[keep]
    cand = np.column_stack([(b[i] * A[j, 1] - b[j] * A[i, 1]) / det,
                            (A[i, 0] * b[j] - A[j, 0] * b[i]) / det])
    ok = np.all(A @ cand.T - b[:, None] <= scale, axis=0)
    if not ok.any():
        return None
    cand = cand[ok]
    return np.array(cand[int(np.argmin(((cand - u_ref) ** 2).sum(1)))])


@dataclass(frozen=True)
class QpAnswer:
    """What :func:`solve` found: ``u`` (None: the exact verdict is "infeasible") and whether the
    chosen back-end itself answered (False: it failed on a feasible QP and the exact optimum
    stands in)."""

    u: np.ndarray | None
    solver_ok: bool = True


def check_solver(name: str) -> str:
    """``name`` if it is one of :data:`QP_SOLVERS`, else a one-line :class:`ParamsError`."""
    if name not in QP_SOLVERS:
        raise ParamsError(f"qp_solver: unknown {name!r}; choose {', '.join(QP_SOLVERS)}")
    return name


def solve(qp: StepQp, solver: str = "exact", **options: Any) -> QpAnswer:
    """Solve with ``solver`` (one of :data:`QP_SOLVERS`; ``options`` override its
    :data:`QP_SOLVER_OPTIONS` and pass through to the back-end untouched)."""
    exact = solve_exact(qp)
    if exact is None or solver == "exact":
        return QpAnswer(exact)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solution = qpsolvers.solve_problem(qp.problem(), solver,
                                           **{**QP_SOLVER_OPTIONS[solver], **options})
    u = solution.x
    if (not solution.found or u is None or not all(math.isfinite(x) for x in u.tolist())
            or qp.violation(u) > FEASIBILITY_TOL):
        return QpAnswer(exact, solver_ok=False)
    return QpAnswer(np.minimum(np.maximum(u, qp.lb), qp.ub))
