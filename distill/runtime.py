r"""The distilled controller at run time: numpy forward pass, one CBF-QP, no deep learning.

Per step and robot (:meth:`LiveNetController.act`):

1. features ``z`` and the QP terms from the observation (:class:`distill.features.FeatureExtractor`,
   the same code that recorded the training data);
2. the network's forward pass in numpy (scaler folded into the first layer, the three heads fused
   into two matrix products, preallocated buffers): ``u_ref, p1, p2, p_slow, p_fast``;
3. one QP built by :func:`mpc_smg.cbf_qp.build_cbf_qp` (the safety filter's builder; the training
   layer uses the same rows, see :mod:`distill.qp_spec`) with the actuator box, solved by PIQP
   (default) or Clarabel through qpsolvers (:func:`mpc_smg.cbf_qp.solve_cbf_qp`).

Safety when the QP is infeasible (documented fallback, recorded in the step info):

* a liveness row that asks for more than the actuator box allows (a yielding robot asked to slow
  down faster than it can, a leader asked to speed up faster than it can) is saturated to the
  box (:func:`distill.qp_spec.saturate_rows`, ``QpSpec.saturate_liveness``): the robot brakes
  or accelerates as hard as it can and keeps its role (``Fallback.RELAXED``, status
  ``liveness rows saturated``). This changes nothing wherever the full QP is feasible;
* with several conflicts, some led and some yielded: drop the rows of the conflicts this robot
  leads (they only forbid slowing down) and solve again (``Fallback.SAFETY_FILTER``, status
  ``leader liveness rows dropped``);
* drop every liveness row and solve again (``Fallback.SAFETY_FILTER``, status ``liveness rows
  dropped``; the obstacle and robot rows and the box stay);
* if that is infeasible too, brake along the heading (``Fallback.BRAKE``,
  :func:`mpc_smg.dynamics.braking_control`).

The bare ``u_ref`` is never returned (the released code does, and loses the guarantee).

Braking-line guard (:meth:`LiveNetController.act`, outside the learned QP). The braking cap in the
box keeps the braking line along the *current* heading clear; a turn can still point the next
state's braking line into a wall (a yielding robot creeping beside a door edge while it turns
towards the door) or into a robot parked at its goal. The controller therefore keeps the expert's
invariant: the state the control leads to must have a braking line clear of every wall, every
stopped robot and every leader's stopping point by the experts' 1 mm ``HARD_MARGIN`` (the test of
:func:`mpc_smg.safety_filter.braking_line_clear`, here exact: the braking distance against
:func:`mpc_smg.cbf_qp.free_distance_ahead`), whatever the model's feature flags, and braking paths
clear of the robots ahead (:func:`mpc_smg.cbf_qp.braking_paths_clear`: both braking from the next
step, for three next speeds of the other, never touch). If it has not, the QP step runs again twice,
on the same network outputs: with the turn rate pinned to 0 (where the cap guarantees the invariant)
and with the acceleration pinned to its lowest value (a slow robot then turns on the spot, with an
empty braking line); of the answers that keep the invariant, the one closest to the blocked control
is applied (``Fallback.SAFETY_FILTER``, status ``braking line kept``, or that step's own fallback if
worse); if neither does, the robot brakes (``Fallback.BRAKE``, status ``braking line blocked``).

This module imports no deep-learning framework (a test runs it with ``import torch`` blocked).
"""

from __future__ import annotations

import dataclasses
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from distill.errors import ModelFileError
from distill.export import ModelFile, load_model
from distill.features import FeatureExtractor, StepTerms
from distill.qp_spec import liveness_row_terms, saturate_rows
from mpc_smg.cbf_qp import (
    braking_paths_clear,
    build_cbf_qp,
    free_distance_ahead,
    liveness_rows,
    solve_cbf_qp,
)
from mpc_smg.controllers.base import Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.dynamics import braking_control, braking_distance
from mpc_smg.errors import ParamsError
from mpc_smg.liveness import LivenessTerms
from mpc_smg.ocp import HARD_MARGIN

__all__ = [
    "KINDS",
    "QP_SOLVERS",
    "QP_SOLVER_OPTIONS",
    "BarrierNetController",
    "BarrierNetParams",
    "LiveNetController",
    "LiveNetParams",
    "Policy",
    "PolicyOutput",
    "default_model_path",
    "get_model",
    "make_distilled",
]

QP_SOLVERS = ("piqp", "clarabel")
QP_SOLVER_OPTIONS: dict[str, dict[str, float]] = {
    "piqp": {"eps_abs": 1e-12, "eps_rel": 1e-12, "eps_duality_gap_abs": 1e-12,
             "eps_duality_gap_rel": 1e-12},
    "clarabel": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
}
"""Tolerances passed to the back-end. ``build_cbf_qp`` clips ``u_ref`` into the box, so a clipped
input sits exactly on a bound with a zero multiplier (no strict complementarity); an
interior-point method then stops about ``sqrt(tol)`` inside the bound: 4e-5 with PIQP's
defaults, 9e-7 at 1e-12. These settings keep the runtime within 1e-5 of the training layer's
exact solution (tested). The relative tolerances must not be 0: with large penalties the rows'
``h`` reach ~1e4 and a purely absolute 1e-12 is out of reach (PIQP then reports failure on a
feasible problem). If the back-end still reports failure, the step retries with
:data:`QP_SOLVER_RETRIES` before treating the problem as infeasible."""
QP_SOLVER_RETRIES: dict[str, list[dict[str, float]]] = {
    "piqp": [{"eps_abs": 1e-10, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-10,
              "eps_duality_gap_rel": 1e-10}, {}],
    "clarabel": [{"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}, {}],
}
"""Looser tolerances tried in turn when the back-end reports failure ({} = its defaults)."""


class LiveNetParams(BaseModel):
    """Run-time settings of the distilled controller (a parameter file for ``--params``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["livenet"] = "livenet"
    model: str | None = None
    """Model file (``.npz``); None: the model shipped with the package."""
    qp_solver: Literal["piqp", "clarabel"] = "piqp"
    """QP back-end, through qpsolvers."""


class BarrierNetParams(LiveNetParams):
    kind: Literal["barriernet"] = "barriernet"  # type: ignore[assignment]


def default_model_path(kind: str) -> Path:
    """The shipped model of ``kind`` (``livenet`` or ``barriernet``)."""
    return Path(str(resources.files("distill").joinpath("models", f"{kind}.npz")))


_CACHE: dict[tuple[str, int, int], ModelFile] = {}


def get_model(path: str | Path) -> ModelFile:
    """Load a model file once per process (keyed by path, size and modification time)."""
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ModelFileError(f"{path}: model file not found") from exc
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _CACHE:
        _CACHE[key] = load_model(path)
    return _CACHE[key]


class PolicyOutput:
    """What one policy step produced (kept small: it is built at every step)."""

    __slots__ = ("fallback", "p", "status", "u", "u_ref")

    def __init__(self, u: np.ndarray, u_ref: np.ndarray, p: np.ndarray, fallback: Fallback,
                 status: str) -> None:
        self.u, self.u_ref, self.p, self.fallback, self.status = u, u_ref, p, fallback, status


class Policy:
    """The network's numpy forward pass and the QP, from a :class:`ModelFile`."""

    def __init__(self, model: ModelFile, qp_solver: str = "piqp") -> None:
        if qp_solver not in QP_SOLVERS:
            raise ParamsError(f"qp_solver: unknown {qp_solver!r}; choose {', '.join(QP_SOLVERS)}")
        a = model.arrays
        self.model = model
        self.qp_solver = qp_solver
        self.options = QP_SOLVER_OPTIONS[qp_solver]
        mean, scale = a["scaler.mean"], a["scaler.scale"]
        # (z - mean) / scale @ W + b  ==  z @ (W / scale) + (b - (mean / scale) @ W)
        self.W0 = np.ascontiguousarray(a["shared.W"] / scale[:, None])
        self.b0 = a["shared.b"] - (mean / scale) @ a["shared.W"]
        self.W1, self.b1 = a["heads.W1"], a["heads.b1"]
        self.W2, self.b2 = a["heads.W2"], a["heads.b2"]
        self.u_scale = a["u_scale"]
        self.penalty = model.qp.penalty_numpy
        self.liveness = model.qp.liveness
        self.margin = model.qp.liveness_margin
        self.saturate = model.qp.saturate_liveness
        self._h0 = np.empty(self.W0.shape[1])
        self._h1 = np.empty(self.W1.shape[1])
        self._y = np.empty(self.W2.shape[1])
        self.saturated = False

    def outputs(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``u_ref`` (2,) and the penalties ``(p1, p2[, p_slow, p_fast])``."""
        h0, h1, y = self._h0, self._h1, self._y
        np.dot(z, self.W0, out=h0)
        h0 += self.b0
        np.maximum(h0, 0.0, out=h0)
        np.dot(h0, self.W1, out=h1)
        h1 += self.b1
        np.maximum(h1, 0.0, out=h1)
        np.dot(h1, self.W2, out=y)
        y += self.b2
        return y[:2] * self.u_scale, self.penalty(y[2:])

    def liveness_rows(self, terms: StepTerms, p: np.ndarray, leaders: bool = True
                      ) -> tuple[np.ndarray, np.ndarray] | None:
        """The liveness rows through :func:`mpc_smg.cbf_qp.liveness_rows` (shifted barrier),
        saturated to the box if the model says so (:attr:`saturated` tells whether that changed
        a row); ``leaders=False`` leaves out the rows of the conflicts this robot goes first
        in."""
        self.saturated = False
        if not self.liveness or not terms.liveness:
            return None
        shifted, p_live = [], []
        p_slow, p_fast = float(p[2]), float(p[3])
        for lt in terms.liveness:
            if not leaders and lt.delta > 0:
                continue
            b, p_row = liveness_row_terms(lt.b, lt.delta, p_slow, p_fast, self.margin)
            shifted.append(LivenessTerms(b=b, lf=lt.lf, lg=lt.lg, delta=lt.delta))
            p_live.append(p_row)
        if not shifted:
            return None
        G, h = liveness_rows(shifted, np.array(p_live))
        if self.saturate:
            h_box = saturate_rows(G, h, terms.bounds[0], terms.bounds[1])
            self.saturated = bool(np.any(h_box > h))
            h = h_box
        return G, h

    def _solve(self, u_ref: np.ndarray, terms: StepTerms, p: np.ndarray,
               live: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray | None:
        problem = build_cbf_qp(u_ref, terms.obstacle, p[0], p[1], terms.bounds, live)
        u = solve_cbf_qp(problem, self.qp_solver, **self.options)
        for options in QP_SOLVER_RETRIES[self.qp_solver]:
            if u is not None:
                break
            # a tolerance the back-end could not reach is not infeasibility
            u = solve_cbf_qp(problem, self.qp_solver, **options)
        return u

    def step(self, z: np.ndarray, terms: StepTerms) -> PolicyOutput:
        """Forward pass, QP, documented fallback (see the module docstring)."""
        u_ref, p = self.outputs(z)
        return self.qp_step(u_ref, p, terms)

    def qp_step(self, u_ref: np.ndarray, p: np.ndarray, terms: StepTerms) -> PolicyOutput:
        """The QP and its documented fallback for given network outputs."""
        live = self.liveness_rows(terms, p)
        u = self._solve(u_ref, terms, p, live)
        if u is not None:
            if self.saturated:
                return PolicyOutput(u, u_ref, p, Fallback.RELAXED, "liveness rows saturated")
            return PolicyOutput(u, u_ref, p, Fallback.NONE, "ok")
        if live is not None:
            deltas = [lt.delta for lt in terms.liveness]
            if any(d > 0 for d in deltas) and any(d < 0 for d in deltas):
                u = self._solve(u_ref, terms, p, self.liveness_rows(terms, p, leaders=False))
                if u is not None:
                    return PolicyOutput(u, u_ref, p, Fallback.SAFETY_FILTER,
                                        "leader liveness rows dropped")
            u = self._solve(u_ref, terms, p, None)
            if u is not None:
                return PolicyOutput(u, u_ref, p, Fallback.SAFETY_FILTER, "liveness rows dropped")
        lb = terms.bounds[0]
        return PolicyOutput(np.array([0.0, lb[1]]), u_ref, p, Fallback.BRAKE, "infeasible")


class LiveNetController:
    """The distilled per-robot controller (Controller protocol of :mod:`mpc_smg.controllers`).

    ``params.model`` picks the model file (default: the shipped one). ``backend`` is the experts'
    NLP back-end in :func:`mpc_smg.controllers.make_controller`'s signature; this controller runs
    no NLP, so it takes its QP solver from ``params.qp_solver`` and only checks that a QP solver
    name given here is one it supports.
    """

    name = "livenet"
    params_type: type[LiveNetParams] = LiveNetParams

    def __init__(self, params: LiveNetParams | None = None, backend: str | None = None,
                 model: ModelFile | None = None) -> None:
        self.params = params if params is not None else self.params_type()
        if not isinstance(self.params, LiveNetParams):
            raise ParamsError(f"{self.name}: expected {self.params_type.__name__}, got "
                              f"{type(self.params).__name__}")
        solver: str = self.params.qp_solver
        if backend in QP_SOLVERS:
            solver = backend
        if model is None:
            path = self.params.model or default_model_path(self.params.kind)
            if self.params.model is None and not Path(path).is_file():
                raise ModelFileError(
                    f"{path}: the shipped {self.params.kind} model is missing; rebuild it with "
                    f"`smg retrain` (docs/distillation.md) or pass a model file")
            model = get_model(path)
        if model.kind != self.params.kind:
            raise ModelFileError(f"{model.path}: a {model.kind} model, not {self.params.kind}")
        self.policy = Policy(model, solver)
        self.extractor: FeatureExtractor | None = None

    def reset(self, setup: RobotSetup) -> None:
        self.setup = setup
        self.extractor = FeatureExtractor(self.policy.model.features, setup)
        self.u_prev = np.zeros(2)

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        if self.extractor is None:
            raise RuntimeError(f"{self.name}: act() before reset()")
        z, terms = self.extractor(obs, self.u_prev)
        out = self.policy.step(z, terms)
        if not self._braking_line_clear(obs, out.u):
            out = self._braking_line_kept(obs, terms, out)
        u = out.u
        if not all(math.isfinite(x) for x in u.tolist()):  # never with a valid model
            u = braking_control(float(obs.state[3]), self.setup.dt, self.setup.limits.a_max)
            out.fallback = Fallback.BRAKE
        self.u_prev = u
        extras: dict[str, Any] = {"p1": float(out.p[0]), "p2": float(out.p[1]),
                                  "liveness_rows": float(len(terms.liveness))}
        return u, StepInfo(out.fallback, out.status, 0, extras)

    def _braking_line_clear(self, obs: Observation, u: np.ndarray) -> bool:
        """:func:`mpc_smg.safety_filter.braking_line_clear` of the next state, exact: its
        braking distance fits in the free distance along its heading, past every wall, every
        stopped robot and the stopping point of every leader
        (:func:`mpc_smg.cbf_qp.free_distance_ahead` with ``brake``), whatever the model's
        feature flags."""
        assert self.extractor is not None
        dt, a_max = self.setup.dt, self.setup.limits.a_max
        px, py, theta, v = (float(x) for x in obs.state)
        v_next = max(v + float(u[1]) * dt, 0.0)
        after = np.array([px + v * math.cos(theta) * dt, py + v * math.sin(theta) * dt,
                          theta + float(u[0]) * dt, v_next])
        radius = self.setup.radius + HARD_MARGIN
        free = free_distance_ahead(after, radius, self.extractor.caps, obs.others,
                                   self.policy.model.features.v_floor, (dt, a_max))
        return (braking_distance(v_next, dt, a_max) <= free
                and braking_paths_clear(obs.state, u, radius, obs.others, dt,
                                        self.setup.limits))

    def _braking_line_kept(self, obs: Observation, terms: StepTerms, blocked: PolicyOutput
                           ) -> PolicyOutput:
        """The QP step again (same network outputs), with the turn held (``omega = 0``) or at
        the lowest next speed (a turn on the spot when the robot is slow): of those whose next
        braking line is clear, the one closest to the blocked answer, in actuator-limit units."""
        lb, ub = terms.bounds
        scale = np.array([self.setup.limits.omega_max, self.setup.limits.a_max])
        best: PolicyOutput | None = None
        best_distance = np.inf
        for box in ((np.array([0.0, lb[1]]), np.array([0.0, ub[1]])),
                    (lb.copy(), np.array([ub[0], lb[1]]))):
            out = self.policy.qp_step(blocked.u_ref, blocked.p,
                                      dataclasses.replace(terms, bounds=box))
            if out.fallback == Fallback.BRAKE or not self._braking_line_clear(obs, out.u):
                continue
            distance = float(np.sum(((out.u - blocked.u) / scale) ** 2))
            if distance < best_distance:
                best, best_distance = out, distance
        if best is None:
            return PolicyOutput(np.array([0.0, lb[1]]), blocked.u_ref, blocked.p, Fallback.BRAKE,
                                "braking line blocked")
        if best.fallback < Fallback.SAFETY_FILTER:
            best.fallback, best.status = Fallback.SAFETY_FILTER, "braking line kept"
        return best


class BarrierNetController(LiveNetController):
    """BarrierNet (no liveness rows): the paper's ablation."""

    name = "barriernet"
    params_type = BarrierNetParams


KINDS: dict[str, tuple[type[LiveNetController], type[LiveNetParams]]] = {
    "livenet": (LiveNetController, LiveNetParams),
    "barriernet": (BarrierNetController, BarrierNetParams),
}


def make_distilled(kind: str, params: BaseModel | None = None, backend: str | None = None,
                   model: str | Path | None = None) -> LiveNetController:
    """A fresh distilled controller for one robot: the registry entry point.

    ``params``: a :class:`LiveNetParams` / :class:`BarrierNetParams` (e.g. from ``--params``);
    ``model``: a model file that overrides ``params.model`` (e.g. from ``--model``); ``backend``:
    see :class:`LiveNetController`.
    """
    if kind not in KINDS:
        raise ParamsError(f"controller: unknown distilled kind {kind!r}; choose "
                          f"{', '.join(KINDS)}")
    ctrl_type, params_type = KINDS[kind]
    if params is not None and not isinstance(params, params_type):
        raise ParamsError(f"{kind}: expected {params_type.__name__} parameters, got "
                          f"{type(params).__name__}")
    chosen = params if params is not None else params_type()
    if model is not None:
        chosen = chosen.model_copy(update={"model": str(model)})
    return ctrl_type(chosen, backend=backend)
