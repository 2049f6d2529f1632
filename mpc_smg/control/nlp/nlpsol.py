"""The OCP as one CasADi ``nlpsol`` problem: the transcription the ``ipopt``, ``fatrop`` and
``sqp-qrqp`` back-ends share (each module sets only its solver's plugin and options)."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from mpc_smg.control.nlp.base import IPOPT_SUCCESS, NlpResult
from mpc_smg.control.ocp import StageOcp

__all__ = ["CasadiBackend", "casadi_unavailable"]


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


def casadi_unavailable(kind: str, plugin: str) -> str | None:
    """``None`` if this CasADi build has the ``nlpsol``/``conic`` plugin, else the reason and the
    fix (PyPI's CasADi wheels from 3.6.5, the version ``mpc-smg`` requires, ship all of them)."""
    ok = ca.has_nlpsol(plugin) if kind == "nlpsol" else ca.has_conic(plugin)
    if ok:
        return None
    return (f"CasADi {ca.CasadiMeta.version()} has no {kind} plugin '{plugin}' "
            f"(pip install 'casadi>=3.6.5' from PyPI, whose wheels include it)")
