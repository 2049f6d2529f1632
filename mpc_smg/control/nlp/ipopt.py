"""``ipopt``: IPOPT (interior point) through CasADi's ``nlpsol``, on the shared transcription."""

from __future__ import annotations

from typing import Any

from mpc_smg.control.nlp.base import NlpBackend
from mpc_smg.control.nlp.nlpsol import CasadiBackend, casadi_unavailable
from mpc_smg.control.ocp import StageOcp

__all__ = ["IPOPT_OPTIONS", "make", "unavailable"]

IPOPT_OPTIONS: dict[str, Any] = {
    "tol": 1e-4, "acceptable_tol": 1e-3, "warm_start_init_point": "yes", "mu_init": 1e-5,
    "bound_push": 1e-8, "bound_frac": 1e-8, "warm_start_bound_push": 1e-8,
    "warm_start_mult_bound_push": 1e-8}
"""IPOPT's stopping and start options, shared by the ``ipopt`` and ``do-mpc`` back-ends so that
both stop at the same point on the same problem. As for FATROP, a shifted warm start sits near
the optimum: a small initial barrier and no push into the interior halve the iterations of
MPC-CBF on the doorway (19.6 -> 9.1 per step) with the same closed loop."""


def unavailable() -> str | None:
    return casadi_unavailable("nlpsol", "ipopt")


def make(ocp: StageOcp, max_iter: int) -> NlpBackend:
    return CasadiBackend(ocp, "ipopt", {"ipopt": {
        "print_level": 0, "sb": "yes", "max_iter": max_iter, **IPOPT_OPTIONS}})
