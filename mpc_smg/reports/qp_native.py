r"""The distilled controller's QP through each solver's own API, reusing what the API allows.

Every adapter solves ``min 1/2 u'Pu + q'u  s.t.  G u <= h,  lb <= u <= ub`` (the problems of
:func:`mpc_smg.control.safety.step_qp`: no equality rows) and is stateful on purpose: a deployed
controller solves one QP per step with the same structure, so the adapter sets the solver up
once and then only updates the data (and warm-starts where the solver does), setting up anew
only when the number of rows changes (a conflict appears or ends). The timed call includes
turning the ``qpsolvers.Problem`` arrays into the solver's format, as a controller would have to.

Options are passed through under the solver's own names, exactly as ``qpsolvers`` passes them,
so one option dictionary means the same on both paths.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import qpsolvers
import scipy.sparse as sp

__all__ = ["NATIVE", "NativeQp"]


class NativeQp(Protocol):
    reuse: str
    """What is kept from one call to the next (for the report)."""

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        """The solution, or ``None`` if the solver reports none."""
        ...


def _unpack(problem: qpsolvers.Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray, np.ndarray, np.ndarray]:
    n = problem.q.shape[0]
    G = np.zeros((0, n)) if problem.G is None else np.asarray(problem.G, float)
    h = np.zeros(0) if problem.h is None else np.asarray(problem.h, float)
    assert problem.lb is not None and problem.ub is not None  # checked by bench_qps
    return np.asarray(problem.P, float), problem.q, G, h, problem.lb, problem.ub


def _full_csc(dense: np.ndarray) -> sp.csc_matrix:
    """``dense`` as CSC with every entry stored, so later data updates keep the pattern."""
    rows, cols = dense.shape
    return sp.csc_matrix((dense.ravel(order="F"), np.tile(np.arange(rows), cols),
                          np.arange(cols + 1) * rows), shape=dense.shape)


class _Daqp:
    reuse = "workspace (Model.update)"

    def __init__(self, options: dict[str, Any]) -> None:
        import daqp

        self._daqp, self._options = daqp, options
        self._model: Any = None
        self._m = -1

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        P, q, G, h, lb, ub = _unpack(problem)
        bupper = np.concatenate([ub, h])
        blower = np.concatenate([lb, np.full(len(h), -1e30)])
        if self._model is None or len(h) != self._m:
            self._model = self._daqp.Model()
            self._model.setup(P, q, G, bupper, blower, np.zeros(len(bupper), dtype=np.intc))
            for key, value in self._options.items():
                self._model.settings[key] = value
            self._m = len(h)
        else:
            self._model.update(f=q, A=G, bupper=bupper, blower=blower)
        x, _, exitflag, _ = self._model.solve()
        return np.asarray(x, float) if exitflag > 0 else None


class _Quadprog:
    reuse = "nothing (one-shot API)"

    def __init__(self, options: dict[str, Any]) -> None:
        import quadprog

        self._solve = quadprog.solve_qp
        self._options = options

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        P, q, G, h, lb, ub = _unpack(problem)
        eye = np.eye(len(q))
        C = np.vstack([-G, eye, -eye]).T  # quadprog: C' x >= b
        b = np.concatenate([-h, lb, -ub])
        try:
            return np.asarray(self._solve(P, -q, C, b, 0, **self._options)[0], float)
        except ValueError:  # quadprog's only signal for an infeasible problem
            return None


class _Piqp:
    reuse = "factorisation structure (DenseSolver.update)"

    def __init__(self, options: dict[str, Any]) -> None:
        import piqp

        self._piqp, self._options = piqp, options
        self._solver: Any = None
        self._m = -1

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        P, q, G, h, lb, ub = _unpack(problem)
        G = np.asfortranarray(G)
        if self._solver is None or len(h) != self._m:
            self._solver = self._piqp.DenseSolver()
            for key, value in self._options.items():
                setattr(self._solver.settings, key, value)
            self._solver.setup(np.asfortranarray(P), q, G=G, h_u=h, x_l=lb, x_u=ub)
            self._m = len(h)
        else:
            self._solver.update(c=q, G=G, h_u=h, x_l=lb, x_u=ub)
        status = self._solver.solve()
        return np.array(self._solver.result.x) if status == self._piqp.PIQP_SOLVED else None


class _Proxqp:
    reuse = "workspace, warm start from the previous result (dense.QP.update)"

    def __init__(self, options: dict[str, Any]) -> None:
        from proxsuite import proxqp

        self._proxqp, self._options = proxqp, options
        self._qp: Any = None
        self._m = -1

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        P, q, G, h, lb, ub = _unpack(problem)
        lower = np.full(len(h), -1e20)
        if self._qp is None or len(h) != self._m:
            self._qp = self._proxqp.dense.QP(len(q), 0, len(h), box_constraints=True)
            for key, value in self._options.items():
                setattr(self._qp.settings, key, value)
            self._qp.settings.initial_guess = (
                self._proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT)
            self._qp.init(P, q, None, None, G, lower, h, lb, ub)
            self._m = len(h)
        else:
            self._qp.update(g=q, C=G, l=lower, u=h, l_box=lb, u_box=ub)
        self._qp.solve()
        results = self._qp.results
        solved = results.info.status == self._proxqp.QPSolverOutput.PROXQP_SOLVED
        return np.array(results.x) if solved else None


class _Osqp:
    reuse = "factorisation and warm start (OSQP.update)"

    def __init__(self, options: dict[str, Any]) -> None:
        import osqp

        self._osqp, self._options = osqp, options
        self._solver: Any = None
        self._m = -1
        self._solved = osqp.constant("OSQP_SOLVED")

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        P, q, G, h, lb, ub = _unpack(problem)
        A = np.vstack([G, np.eye(len(q))])
        lower = np.concatenate([np.full(len(h), -np.inf), lb])
        upper = np.concatenate([h, ub])
        if self._solver is None or len(h) != self._m:
            self._solver = self._osqp.OSQP()
            self._solver.setup(P=sp.csc_matrix(np.triu(P)), q=q, A=_full_csc(A), l=lower,
                               u=upper, verbose=False, **self._options)
            self._m = len(h)
        else:
            self._solver.update(q=q, l=lower, u=upper, Ax=A.ravel(order="F"))
        result = self._solver.solve()
        return np.array(result.x) if result.info.status_val == self._solved else None


class _Clarabel:
    reuse = "data update with presolve off (DefaultSolver.update)"

    def __init__(self, options: dict[str, Any]) -> None:
        import clarabel

        self._clarabel = clarabel
        self._solver: Any = None
        self._m = -1
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        self._settings.presolve_enable = False  # a presolved problem refuses data updates
        for key, value in options.items():
            setattr(self._settings, key, value)

    def solve(self, problem: qpsolvers.Problem) -> np.ndarray | None:
        P, q, G, h, lb, ub = _unpack(problem)
        eye = np.eye(len(q))
        A = np.vstack([G, eye, -eye])
        b = np.concatenate([h, ub, -lb])
        if self._solver is None or len(h) != self._m:
            cones = [self._clarabel.NonnegativeConeT(len(b))]
            self._solver = self._clarabel.DefaultSolver(sp.csc_matrix(np.triu(P)), q,
                                                        _full_csc(A), b, cones, self._settings)
            self._m = len(h)
        else:
            self._solver.update(q=q, A=A.ravel(order="F"), b=b)
        result = self._solver.solve()
        solved = result.status == self._clarabel.SolverStatus.Solved
        return np.array(result.x) if solved else None


NATIVE: dict[str, Callable[[dict[str, Any]], NativeQp]] = {
    "daqp": _Daqp,
    "quadprog": _Quadprog,
    "piqp": _Piqp,
    "proxqp": _Proxqp,
    "osqp": _Osqp,
    "clarabel": _Clarabel,
}
"""``qpsolvers`` solver name -> native adapter built from an option dictionary."""
