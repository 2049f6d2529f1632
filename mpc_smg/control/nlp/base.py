"""What every NLP back-end of the experts provides: the :class:`NlpBackend` protocol and its
:class:`NlpResult`. Numpy only, so that the registry can be imported without CasADi."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["IPOPT_SUCCESS", "NlpBackend", "NlpResult"]


@dataclass(frozen=True)
class NlpResult:
    """Solution of one OCP: states (N+1, nx), inputs (N, nu), and how the solver ended."""

    x: np.ndarray
    u: np.ndarray
    success: bool
    status: str
    iterations: int
    cost: float


class NlpBackend(Protocol):
    """One :class:`~mpc_smg.control.ocp.StageOcp`, built once; ``solve`` is called at every step
    from the shifted previous solution and never raises on a failed solve (``success=False``)."""

    name: str

    def solve(self, x0: np.ndarray, thetas: np.ndarray, x_guess: np.ndarray,
              u_guess: np.ndarray) -> NlpResult: ...


IPOPT_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
"""IPOPT return statuses whose solution may be applied (the ``ipopt`` and ``do-mpc`` back-ends)."""
