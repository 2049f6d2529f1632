"""``sqp-qrqp``: CasADi's ``sqpmethod`` with its active-set QP solver ``qrqp``."""

from __future__ import annotations

from mpc_smg.control.nlp.base import NlpBackend
from mpc_smg.control.nlp.nlpsol import CasadiBackend, casadi_unavailable
from mpc_smg.control.ocp import StageOcp

__all__ = ["make", "unavailable"]


def unavailable() -> str | None:
    return casadi_unavailable("conic", "qrqp")


def make(ocp: StageOcp, max_iter: int) -> NlpBackend:
    return CasadiBackend(ocp, "sqpmethod", {
        "qpsol": "qrqp", "max_iter": max_iter, "print_header": False, "print_iteration": False,
        "print_status": False, "qpsol_options": {"print_iter": False, "print_header": False,
                                                 "error_on_fail": False},
        "error_on_fail": False})
