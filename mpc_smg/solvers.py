"""NLP back-ends for the receding-horizon experts, behind one registry.

Every back-end solves the same :class:`~mpc_smg.ocp.StageOcp`; it is built once (``setup``) and
then solved at every step from the shifted previous solution. A back-end never raises on a
failed solve: it returns an :class:`NlpResult` whose ``success`` says whether the solution may be
applied, and the controller decides the fallback.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np

from mpc_smg.errors import SolverUnavailable
from mpc_smg.ocp import StageOcp

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "IPOPT_OPTIONS",
    "IPOPT_SUCCESS",
    "CasadiBackend",
    "NlpBackend",
    "NlpResult",
    "backend_availability",
    "check_backend",
    "make_backend",
]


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
    name: str

    def solve(self, x0: np.ndarray, thetas: np.ndarray, x_guess: np.ndarray,
              u_guess: np.ndarray) -> NlpResult: ...


IPOPT_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
"""IPOPT return statuses whose solution may be applied."""


class CasadiBackend:
    """The OCP as one ``nlpsol`` problem, variables ordered stage by stage.

    Stage ``k`` holds ``(x_k, u_k)`` and its rows in FATROP's order: dynamics, the initial
    condition (stage 0), then path rows of ``(x_k, u_k)``; the problem is SX-expanded once.
    """

    def __init__(self, ocp: StageOcp, plugin: str, options: dict[str, Any]) -> None:
        self.name = plugin
        self.ocp = ocp
        N, nx, nu, npar = ocp.horizon, ocp.nx, ocp.nu, ocp.layout.size
        X = [ca.SX.sym(f"x{k}", nx) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", nu) for k in range(N)]
        x0 = ca.SX.sym("x0", nx)
        TH = ca.SX.sym("theta", npar, N)
        w, g, lbw, ubw, lbg, ubg, eq = [], [], [], [], [], [], []
        cost: Any = 0
        big = 1e20
        for k in range(N):
            w += [X[k], U[k]]
            lbw += list(ocp.lbx) if k > 0 else [-big] * nx
            ubw += list(ocp.ubx) if k > 0 else [big] * nx
            lbw += list(ocp.lbu)
            ubw += list(ocp.ubu)
            g.append(X[k + 1] - ocp.dynamics(X[k], U[k]))
            lbg += [0.0] * nx
            ubg += [0.0] * nx
            eq += [True] * nx
            if k == 0:
                g.append(X[0] - x0)
                lbg += [0.0] * nx
                ubg += [0.0] * nx
                eq += [True] * nx
            g.append(ocp.rows(X[k], U[k], TH[:, k]))
            lbg += list(ocp.lbg)
            ubg += list(ocp.ubg)
            eq += [False] * len(ocp.lbg)
            cost = cost + ocp.cost(X[k], U[k], TH[:, k])
        w.append(X[N])
        lbw += list(ocp.lbx)
        ubw += list(ocp.ubx)
        nlp = {"x": ca.vertcat(*w), "p": ca.vertcat(x0, ca.vec(TH)), "f": cost,
               "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {"expand": True, "print_time": False}
        if plugin == "fatrop":
            opts.update({"structure_detection": "auto", "equality": eq, "debug": False})
        opts.update(options)
        self._solver = ca.nlpsol(f"ocp_{plugin}", plugin, nlp, opts)
        self._lbw, self._ubw = np.array(lbw), np.array(ubw)
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._plugin = plugin

    def solve(self, x0: np.ndarray, thetas: np.ndarray, x_guess: np.ndarray,
              u_guess: np.ndarray) -> NlpResult:
        N, nx, nu = self.ocp.horizon, self.ocp.nx, self.ocp.nu
        w0 = np.concatenate([np.concatenate([x_guess[:N], u_guess], axis=1).ravel(),
                             x_guess[N]])
        p = np.concatenate([x0, thetas.ravel()])  # vec(TH) is column-major: theta_0, ..
        sol = self._solver(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg,
                           ubg=self._ubg)
        stats = self._solver.stats()
        wopt = np.asarray(sol["x"]).ravel()
        body = wopt[: N * (nx + nu)].reshape(N, nx + nu)
        xs = np.vstack([body[:, :nx], wopt[N * (nx + nu):][None, :]])
        us = body[:, nx:]
        raw = stats.get("return_status", "unknown")
        success = bool(stats.get("success", False)) or raw in IPOPT_SUCCESS
        success = success and bool(np.all(np.isfinite(wopt)))
        status = raw if isinstance(raw, str) else ("success" if success else f"code {raw}")
        return NlpResult(x=xs, u=us, success=success, status=status,
                         iterations=int(stats.get("iter_count", 0)),
                         cost=float(sol["f"]))


IPOPT_OPTIONS: dict[str, Any] = {
    "tol": 1e-4, "acceptable_tol": 1e-3, "warm_start_init_point": "yes", "mu_init": 1e-5,
    "bound_push": 1e-8, "bound_frac": 1e-8, "warm_start_bound_push": 1e-8,
    "warm_start_mult_bound_push": 1e-8}
"""IPOPT's stopping and start options, shared by the ``ipopt`` and ``do-mpc`` back-ends so that
both stop at the same point on the same problem. As for FATROP, a shifted warm start sits near
the optimum: a small initial barrier and no push into the interior halve the iterations of
MPC-CBF on the doorway (19.6 -> 9.1 per step) with the same closed loop."""


def _ipopt(ocp: StageOcp, max_iter: int) -> NlpBackend:
    return CasadiBackend(ocp, "ipopt", {"ipopt": {
        "print_level": 0, "sb": "yes", "max_iter": max_iter, **IPOPT_OPTIONS}})


def _fatrop(ocp: StageOcp, max_iter: int) -> NlpBackend:
    # A warm start sits close to the optimum: start the barrier small and do not push the
    # guess far into the interior. Measured on the doorway (SMG-CBF, horizon 10): 5.2 iterations
    # per step against ~11 with tol 1e-6 and mu_init 1e-3, and the same closed loop to 1e-5 in
    # delta V; a control accurate to 1e-4 is far below what the 0.2 s step resolves.
    return CasadiBackend(ocp, "fatrop", {"fatrop": {
        "print_level": 0, "max_iter": max_iter, "tol": 1e-4, "mu_init": 1e-5,
        "bound_push": 1e-8, "bound_frac": 1e-8}})


def _sqp(ocp: StageOcp, max_iter: int) -> NlpBackend:
    return CasadiBackend(ocp, "sqpmethod", {
        "qpsol": "qrqp", "max_iter": max_iter, "print_header": False, "print_iteration": False,
        "print_status": False, "qpsol_options": {"print_iter": False, "print_header": False,
                                                 "error_on_fail": False},
        "error_on_fail": False})


def _do_mpc(ocp: StageOcp, max_iter: int) -> NlpBackend:
    try:
        module = importlib.import_module("mpc_smg.do_mpc_backend")
    except ImportError as exc:
        raise SolverUnavailable(f"do-mpc: cannot import do-mpc ({exc})") from exc
    backend: NlpBackend = module.DoMpcBackend(ocp, max_iter=max_iter)
    return backend


BACKENDS: dict[str, Callable[[StageOcp, int], NlpBackend]] = {
    "ipopt": _ipopt,
    "fatrop": _fatrop,
    "sqp-qrqp": _sqp,
    "do-mpc": _do_mpc,
}
"""Back-end name -> builder. ``do-mpc`` wraps do-mpc's MPC (IPOPT) around the same OCP."""

DEFAULT_BACKEND = "fatrop"


def _plugin_of(name: str) -> tuple[str, str]:
    return {"ipopt": ("nlpsol", "ipopt"), "fatrop": ("nlpsol", "fatrop"),
            "sqp-qrqp": ("conic", "qrqp"), "do-mpc": ("nlpsol", "ipopt")}[name]


def backend_availability() -> dict[str, str | None]:
    """Every registered back-end -> ``None`` if it loads here, else the reason it does not."""
    out: dict[str, str | None] = {}
    for name in BACKENDS:
        kind, plugin = _plugin_of(name)
        ok = ca.has_nlpsol(plugin) if kind == "nlpsol" else ca.has_conic(plugin)
        version = ca.CasadiMeta.version()
        out[name] = None if ok else f"CasADi {version} has no {kind} plugin '{plugin}'"
        if name == "do-mpc" and ok and importlib.util.find_spec("do_mpc") is None:
            out[name] = "do-mpc is not installed (pip install do-mpc)"
    return out


def check_backend(name: str) -> str:
    """``name`` if it is a registered back-end that loads here; else a clear error."""
    if name not in BACKENDS:
        raise SolverUnavailable(f"backend: unknown NLP back-end {name!r}; "
                                f"choose one of {', '.join(BACKENDS)}")
    reason = backend_availability()[name]
    if reason is not None:
        raise SolverUnavailable(f"backend {name!r} is unavailable: {reason}")
    return name


def make_backend(name: str, ocp: StageOcp, max_iter: int = 100) -> NlpBackend:
    """Build back-end ``name`` for ``ocp``; an unknown or unavailable one raises clearly."""
    return BACKENDS[check_backend(name)](ocp, max_iter)
