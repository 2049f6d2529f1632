r"""``do-mpc``: the OCP solved through do-mpc's :class:`do_mpc.controller.MPC` (IPOPT).

do-mpc is the framework the paper's experts were written in; this back-end states the same
:class:`~mpc_smg.control.ocp.StageOcp` in do-mpc's terms and must give the ``ipopt`` back-end's
answer (:class:`~mpc_smg.control.nlp.nlpsol.CasadiBackend`):

.. math::

    \min \sum_{k=0}^{N-1} \ell(x_k, u_k, \theta_k) \quad\text{s.t.}\quad
    x_{k+1} = F(x_k, u_k),\; x_0 = \hat x_0,\; g_{lb} \le g(x_k, u_k, \theta_k) \le g_{ub},\;
    x_{lb} \le x_{1..N} \le x_{ub},\; u_{lb} \le u_{0..N-1} \le u_{ub}.

How each piece maps onto do-mpc 5 (checked in its source, ``MPC._prepare_nlp``):

- ``Model('discrete')`` with ``rhs = F``: do-mpc adds the rows ``x_0 = x0`` and
  ``F(x_k, u_k) - x_{k+1} = 0``.
- ``lterm = l(x_k, u_k, theta_k)`` is summed over ``k = 0..N-1`` with the stage's tvp; the
  ``mterm`` is zero. The ``rterm`` is set to zero explicitly (the input-rate penalty is already in
  ``l`` through the augmented state; left unset, do-mpc warns and sleeps 2 s).
- ``set_nl_cons`` rows are ``expr(x_k, u_k, tvp_k) <= ub`` for ``k = 0..N-1`` only, never at the
  terminal state: exactly our rows. A finite lower bound becomes ``-g <= -g_lb`` and a finite upper
  bound ``g <= g_ub``; infinite bounds are dropped.
- ``bounds`` hold for ``x_1..x_{N-1}``, ``x_N`` takes the ``terminal_bounds`` (unbounded unless
  set, since ``use_terminal_bounds`` is off by default), ``x_0`` is free: both are set here.
- Scaling stays at do-mpc's default of 1, so ``opt_x`` holds physical values.

Only the order of variables and rows differs from ``CasadiBackend``, and IPOPT's iterates do
not depend on it: with the same IPOPT options both take the same iterations to the same solution
(to ~1e-16 on the doorway problems of the tests).

Per step the parameters (``x0``, every stage's tvp) and the warm start we are given (already
shifted) are written into ``opt_p_num`` and ``opt_x_num``, and the multipliers are reset to zero
as ``CasadiBackend`` passes none: do-mpc would otherwise start from its previous, unshifted
solution and multipliers, which ``warm_start_init_point`` would use.
"""

from __future__ import annotations

import importlib.util
import warnings
from types import ModuleType

import casadi as ca
import numpy as np

from mpc_smg.control.nlp.base import IPOPT_SUCCESS, NlpBackend, NlpResult
from mpc_smg.control.nlp.ipopt import IPOPT_OPTIONS
from mpc_smg.control.nlp.nlpsol import casadi_unavailable
from mpc_smg.control.ocp import StageOcp

__all__ = ["DoMpcBackend", "make", "unavailable"]


def unavailable() -> str | None:
    """Checked without importing do-mpc (a second or so): :func:`make` imports it."""
    if importlib.util.find_spec("do_mpc") is None:
        return "do-mpc is not installed (pip install 'do-mpc>=5.0')"
    return casadi_unavailable("nlpsol", "ipopt")


def make(ocp: StageOcp, max_iter: int) -> NlpBackend:
    return DoMpcBackend(ocp, max_iter=max_iter)


def _do_mpc() -> ModuleType:
    with warnings.catch_warnings():
        # do-mpc announces every optional feature it cannot load (ONNX, opcua, PyTorch).
        warnings.simplefilter("ignore", UserWarning)
        import do_mpc
    return do_mpc


class DoMpcBackend:
    """``StageOcp`` as a do-mpc MPC, built once; each step is one ``MPC.solve``."""

    name = "do-mpc"

    def __init__(self, ocp: StageOcp, max_iter: int = 100) -> None:
        do_mpc = _do_mpc()
        self.ocp = ocp
        N, nx, nu, npar = ocp.horizon, ocp.nx, ocp.nu, ocp.layout.size
        model = do_mpc.model.Model("discrete")
        x = model.set_variable("_x", "x", shape=(nx, 1))
        u = model.set_variable("_u", "u", shape=(nu, 1))
        theta = model.set_variable("_tvp", "theta", shape=(npar, 1))
        model.set_rhs("x", ocp.dynamics(x, u))
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        s = mpc.settings
        s.n_horizon, s.t_step, s.n_robust = N, 1.0, 0  # the OCP is already discrete
        s.state_discretization = "discrete"
        s.store_full_solution = False
        s.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                         "ipopt.max_iter": max_iter,
                         **{f"ipopt.{key}": value for key, value in IPOPT_OPTIONS.items()}}
        mpc.set_objective(lterm=ocp.cost(x, u, theta), mterm=ca.DM(0))
        mpc.set_rterm(u=np.zeros(nu))
        g = ocp.rows(x, u, theta)
        lower = np.flatnonzero(np.isfinite(ocp.lbg))
        upper = np.flatnonzero(np.isfinite(ocp.ubg))
        if len(lower):
            mpc.set_nl_cons("rows_lower", -g[lower.tolist()], ub=-ocp.lbg[lower])
        if len(upper):
            mpc.set_nl_cons("rows_upper", g[upper.tolist()], ub=ocp.ubg[upper])
        for side, x_bound, u_bound in (("lower", ocp.lbx, ocp.lbu), ("upper", ocp.ubx, ocp.ubu)):
            mpc.bounds[side, "_x", "x"] = x_bound
            mpc.terminal_bounds[side, "x"] = x_bound
            mpc.bounds[side, "_u", "u"] = u_bound
        tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda _t: tvp)  # required by setup; solve writes the tvp directly
        with warnings.catch_warnings():
            # do-mpc's own checks call numpy on CasADi values (a CasADi 3.8 FutureWarning).
            warnings.simplefilter("ignore", FutureWarning)
            mpc.setup()

        f_x, f_p = mpc.opt_x.f, mpc.opt_p.f
        self._ix = np.array([f_x["_x", k, 0, 0] for k in range(N + 1)])
        self._iu = np.array([f_x["_u", k, 0] for k in range(N)])
        self._ip_x0 = np.array(f_p["_x0"])
        self._ip_tvp = np.array([f_p["_tvp", k, "theta"] for k in range(N + 1)])
        self._ip_u_prev = np.array(f_p["_u_prev"])
        self._cost = ocp.cost.map(N)
        self._mpc = mpc

    def solve(self, x0: np.ndarray, thetas: np.ndarray, x_guess: np.ndarray,
              u_guess: np.ndarray) -> NlpResult:
        """One ``MPC.solve`` from the given warm start; a failed solve returns ``success=False``.

        ``make_step`` fills ``opt_p_num`` (``_x0``, ``_tvp``, ``_u_prev``) from ``tvp_fun`` and
        its ``x0``/``u0``, calls this same ``solve`` and logs the step: at horizon 10 that
        bookkeeping cost ~2.7 ms a step (the tvp struct copy ~1.4 ms) on a ~5 ms solve. So the
        parameters go into ``opt_p_num`` as one vector, as do-mpc's ``solve`` allows.
        """
        mpc, N = self._mpc, self.ocp.horizon
        p = np.zeros(mpc.n_opt_p)
        p[self._ip_x0] = x0
        p[self._ip_tvp[:N]] = thetas
        p[self._ip_tvp[N]] = thetas[-1]  # stage N only feeds the (zero) terminal cost
        p[self._ip_u_prev[:2]] = x0[4:6]  # the applied input; feeds only the zero rterm
        mpc.opt_p_num.master = ca.DM(p)
        w0 = np.zeros(mpc.n_opt_x)
        w0[self._ix] = x_guess
        w0[self._iu] = u_guess
        mpc.opt_x_num.master = ca.DM(w0)
        mpc.lam_x_num = ca.DM.zeros(mpc.n_opt_x)
        mpc.lam_g_num = ca.DM.zeros(mpc.n_opt_lagr)
        mpc.solve()

        stats = mpc.solver_stats
        w = np.asarray(mpc.opt_x_num.master).ravel()
        xs, us = w[self._ix], w[self._iu]
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", False)) or status in IPOPT_SUCCESS
        success = success and bool(np.all(np.isfinite(w)))
        cost = float(np.sum(np.asarray(self._cost(xs[:N].T, us.T, thetas.T))))
        return NlpResult(x=xs, u=us, success=success, status=status,
                         iterations=int(stats.get("iter_count", 0)), cost=cost)
