"""``fatrop``: FATROP (structure-exploiting interior point) through CasADi's ``nlpsol``; the
experts' default back-end."""

from __future__ import annotations

from mpc_smg.control.nlp.base import NlpBackend
from mpc_smg.control.nlp.nlpsol import CasadiBackend, casadi_unavailable
from mpc_smg.control.ocp import StageOcp

__all__ = ["make", "unavailable"]


def unavailable() -> str | None:
    return casadi_unavailable("nlpsol", "fatrop")


def make(ocp: StageOcp, max_iter: int) -> NlpBackend:
    # A warm start sits close to the optimum: start the barrier small and do not push the
    # guess far into the interior. Measured on the doorway (SMG-CBF, horizon 10): 5.2 iterations
    # per step against ~11 with tol 1e-6 and mu_init 1e-3, and the same closed loop to 1e-5 in
    # delta V; a control accurate to 1e-4 is far below what the 0.2 s step resolves.
    return CasadiBackend(ocp, "fatrop", {"fatrop": {
        "print_level": 0, "max_iter": max_iter, "tol": 1e-4, "mu_init": 1e-5,
        "bound_push": 1e-8, "bound_frac": 1e-8}})
