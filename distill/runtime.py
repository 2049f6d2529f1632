r"""The distilled controller at run time: numpy forward pass, one QP per shield stage, no deep
learning.

Per step and robot (:meth:`LiveNetController.act`):

1. features ``z`` and the QP terms from the observation (:class:`distill.features.FeatureExtractor`,
   the same code that recorded the training data);
2. the network's forward pass in numpy (scaler folded into the first layer, the three heads fused
   into two matrix products, preallocated buffers): ``u_ref, p1, p2, p_slow, p_fast``;
3. the shield (:mod:`mpc_smg.control.safety.shield`): the stages of the model's ``SafetySpec`` in
   order (full QP, liveness rows saturated, leader rows dropped, liveness rows dropped, turn held,
   slowest), each QP built by :meth:`Policy.stage_qp` from the rows of
   :mod:`mpc_smg.control.safety.rows` (the training layer's rows) and solved by PIQP (default),
   Clarabel or the exact solver (:func:`mpc_smg.control.safety.solve`). The first answer that keeps
   the braking invariant (:meth:`mpc_smg.control.safety.BrakingInvariant.holds_after`) is applied;
   if none does, the robot brakes along its heading. A stage whose QP is identical to one already
   tried is skipped, and a row is dropped only by a stage that follows one the exact solver found
   infeasible or whose answer broke the invariant.

LiveNet also makes way as the expert does (:class:`mpc_smg.control.make_way.MakeWay`): before
the features, a detour that starts becomes the features' path and goal; after the shield, the
turn on the spot replaces the answer when the rule applies and the invariant accepts it.

The bare ``u_ref`` is never returned (the released code does, and loses the guarantee).
This module imports no deep-learning framework and no CasADi (a test checks both).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import partial
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from distill.errors import ModelFileError
from distill.export import ModelFile, load_model
from distill.features import FeatureExtractor, StepTerms
from distill.plugin import RUNTIMES
from mpc_smg.control.controllers.base import Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.control.make_way import MakeWay
from mpc_smg.control.safety import (
    DEFAULT_QP_SOLVER,
    QP_SOLVERS,
    BrakingInvariant,
    Stage,
    StepQp,
    check_solver,
    first_safe,
    hocbf_rows,
    liveness_rows,
    penalty,
    same_numbers,
    saturate_rows,
    solve,
    stage_box,
    stage_keep,
    stage_saturates,
    step_qp,
    with_margin,
)
from mpc_smg.control.turn_first import TURN_STATUS
from mpc_smg.errors import ParamsError
from mpc_smg.model.geometry import Capsules, merge_circle_chains
from mpc_smg.sensing import predict_forward

__all__ = [
    "KINDS",
    "RUNTIMES",
    "BarrierNetController",
    "BarrierNetParams",
    "LiveNetController",
    "LiveNetParams",
    "Policy",
    "PolicyOutput",
    "default_model_path",
    "get_model",
    "make_distilled",
    "making_way",
    "one_blas_thread",
]

class LiveNetParams(BaseModel):
    """Run-time settings of the distilled controller (a parameter file for ``--params``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["livenet"] = "livenet"
    model: str | None = None
    """Model file (``.npz``); None: the model shipped with the package."""
    qp_solver: Literal["piqp", "clarabel", "exact"] = DEFAULT_QP_SOLVER
    """QP back-end: PIQP or Clarabel through qpsolvers, or the exact solver
    (:mod:`mpc_smg.control.safety.qp`); the exact solver decides infeasibility in every case."""


class BarrierNetParams(LiveNetParams):
    kind: Literal["barriernet"] = "barriernet"  # type: ignore[assignment]


def default_model_path(kind: str) -> Path:
    """The shipped model of ``kind`` (``livenet`` or ``barriernet``)."""
    return Path(str(resources.files("distill").joinpath("models", f"{kind}.npz")))


_CACHE: dict[tuple[str, int, int], ModelFile] = {}
_BLAS_LIMITED = False


def one_blas_thread() -> None:
    """Limit BLAS to one thread in this process, once: the products are small (one robot, or a
    few hundred rows), where a second thread costs more than it saves on a shared machine (and
    each output is one thread's sum either way: the same numbers)."""
    global _BLAS_LIMITED
    if not _BLAS_LIMITED:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")
        _BLAS_LIMITED = True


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

    __slots__ = ("fallback", "qp_solves", "solver_failures", "status", "u")

    def __init__(self, u: np.ndarray, fallback: Fallback, status: str, qp_solves: int,
                 solver_failures: int) -> None:
        self.u, self.fallback, self.status = u, fallback, status
        self.qp_solves, self.solver_failures = qp_solves, solver_failures


class Policy:
    """The network's numpy forward pass and the shield's QPs, from a :class:`ModelFile`."""

    def __init__(self, model: ModelFile, qp_solver: str = DEFAULT_QP_SOLVER) -> None:
        a = model.arrays
        self.model = model
        self.qp_solver = check_solver(qp_solver)
        mean, scale = a["scaler.mean"], a["scaler.scale"]
        # (z - mean) / scale @ W + b  ==  z @ (W / scale) + (b - (mean / scale) @ W)
        self.W0 = np.ascontiguousarray(a["shared.W"] / scale[:, None])
        self.b0 = a["shared.b"] - (mean / scale) @ a["shared.W"]
        self.W1, self.b1 = a["heads.W1"], a["heads.b1"]
        self.W2, self.b2 = a["heads.W2"], a["heads.b2"]
        self.u_scale = a["u_scale"]
        self.qp = model.qp
        self.stages = model.safety.stage_list()
        self._buffers = self.buffers(())

    def buffers(self, lead: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Preallocated layer outputs for inputs of leading shape ``lead`` (``()``: one ``z``)."""
        return (np.empty((*lead, self.W0.shape[1])), np.empty((*lead, self.W1.shape[1])),
                np.empty((*lead, self.W2.shape[1])))

    def outputs(self, z: np.ndarray, buffers: tuple[np.ndarray, np.ndarray, np.ndarray] | None
                = None) -> tuple[np.ndarray, np.ndarray]:
        """``u_ref`` (..., 2) and the penalties ``(p1, p2[, p_slow, p_fast])`` (..., 4): one
        ``z`` (the default buffers) or a batch of rows (``buffers`` of :meth:`buffers`): one
        matrix product per layer either way."""
        h0, h1, y = self._buffers if buffers is None else buffers
        np.dot(z, self.W0, out=h0)
        h0 += self.b0
        np.maximum(h0, 0.0, out=h0)
        np.dot(h0, self.W1, out=h1)
        h1 += self.b1
        np.maximum(h1, 0.0, out=h1)
        np.dot(h1, self.W2, out=y)
        y += self.b2
        return y[..., :2] * self.u_scale, penalty(y[..., 2:], self.qp.penalty_floor,
                                                  self.qp.penalty_max, np)

    def stage_qp(self, stage: Stage, u_ref: np.ndarray, p: np.ndarray, terms: StepTerms
                 ) -> StepQp:
        """The QP of one shield stage: every obstacle row, the liveness rows the stage keeps
        (saturated where it says so), the stage's box."""
        ob = terms.obstacle
        gains = p.tolist()
        G, h = hocbf_rows(ob.b, ob.lf, ob.lf2, ob.lglf, gains[0], gains[1])
        lb, ub = stage_box(stage.box, *terms.bounds, np)
        if self.qp.liveness and terms.liveness:
            # row by row in floats: one to three rows, on which numpy's per-call cost was most of
            # the build
            kept = [liveness_rows(t.b, t.lf, t.lg, t.delta, gains[2], gains[3],
                                  self.qp.liveness_margin)
                    for t in terms.liveness if stage_keep(stage, t.delta, 1.0) > 0]
            if kept:
                G_l, h_l = np.array([g for g, _ in kept]), np.array([r for _, r in kept])
                if stage_saturates(stage):
                    h_l = saturate_rows(G_l, h_l, lb, ub)
                G, h = np.concatenate([G, G_l]), np.concatenate([h, h_l])
        return step_qp(u_ref, G, h, lb, ub)

    def shield(self, u_ref: np.ndarray, p: np.ndarray, terms: StepTerms,
               accept: Callable[[np.ndarray], bool]) -> PolicyOutput:
        """The first stage whose answer ``accept`` (the invariant's check face) takes; else
        braking. A stage runs only when every earlier one was infeasible (the exact verdict: a
        back-end's failure never counts) or its answer broke the invariant."""
        tried: list[StepQp] = []
        failures = [0]

        def propose(stage: Stage) -> np.ndarray | None:
            qp = self.stage_qp(stage, u_ref, p, terms)
            if any(_same(qp, old) for old in tried):
                return None  # the same problem: the same answer, already refused
            tried.append(qp)
            answer = solve(qp, self.qp_solver)
            failures[0] += not answer.solver_ok
            return answer.u

        brake = np.array([0.0, terms.bounds[0][1]])
        u, code, status, _ = first_safe(
            ((st.code, st.name, partial(propose, st)) for st in self.stages), accept, brake)
        return PolicyOutput(u, code, status, len(tried), failures[0])


def _same(a: StepQp, b: StepQp) -> bool:
    """One problem: the same rows and box to :data:`mpc_smg.control.safety.SAME_QP_TOL`."""
    if a.h.shape != b.h.shape:
        return False
    pairs = zip((*a.h.tolist(), *a.G.ravel().tolist(), *a.lb.tolist(), *a.ub.tolist()),
                (*b.h.tolist(), *b.G.ravel().tolist(), *b.lb.tolist(), *b.ub.tolist()),
                strict=True)
    return all(same_numbers(x, y) for x, y in pairs)


class LiveNetController:
    """The distilled per-robot controller (Controller protocol of
    :mod:`mpc_smg.control.controllers`).

    ``params.model`` picks the model file (default: the shipped one). ``backend`` is the experts'
    NLP back-end in :func:`mpc_smg.control.controllers.make_controller`'s signature; this controller
    runs no NLP, so it takes its QP solver from ``params.qp_solver`` and only checks that a QP
    solver name given here is one it supports.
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
        if backend is not None and backend in QP_SOLVERS:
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
        one_blas_thread()
        self.setup = setup
        self.invariant = BrakingInvariant.from_spec(
            setup.radius, merge_circle_chains(setup.obstacles), setup.dt, setup.limits,
            self.policy.model.safety, setup.sensing_spread)
        self.extractor = FeatureExtractor(self.policy.model.features, setup, self.invariant)
        self.u_prev = np.zeros(2)
        self.way = making_way(setup, self.invariant.caps, self.policy)
        self._step = 0

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        if self.extractor is None:
            raise RuntimeError(f"{self.name}: act() before reset()")
        if self.setup.observation_delay:  # the others as they are now, by their velocity
            obs = Observation(obs.state, predict_forward(obs.others, self.setup.observation_delay,
                                                         self.setup.dt))
        state, way = np.asarray(obs.state, float), self.way
        if way is not None:
            detour = way.update(state, obs.others, self._step)
            if detour is not None:
                self.extractor.follow(detour)
        self._step += 1
        z, terms = self.extractor(obs, self.u_prev)
        u_ref, p = self.policy.outputs(z)
        u_ref[1] = max(u_ref[1], self.extractor.approach_floor(z))  # at rest short of the goal
        others = with_margin(obs.others, self.setup.sensing_margin, state,
                             self.setup.radius)  # the invariant's view of the others
        # roles bind only a controller with liveness rows (not BarrierNet)
        roles = self.extractor.memory.roles if self.policy.qp.liveness else {}

        def accept(u: np.ndarray) -> bool:
            return self.invariant.holds_after(state, u, others, roles)

        out = self.policy.shield(u_ref, p, terms, accept)
        u, code, status = out.u, out.fallback, out.status
        turn = None  # only a robot at rest turns on the spot
        if way is not None and state[3] <= self.setup.goal_tolerance.speed:
            turn = way.turn(state, others, self.extractor.held_at_goal(state),
                            self.setup.limits, accept)
        if turn is not None:
            u, code, status = turn, Fallback.NONE, TURN_STATUS
        self.u_prev = u
        extras: dict[str, float] = {"p1": float(p[0]), "p2": float(p[1]),
                                    "liveness_rows": float(len(terms.liveness)),
                                    "qp_solves": float(out.qp_solves),
                                    "qp_solver_failures": float(out.solver_failures),
                                    "making_way": float(way is not None
                                                        and way.aside is not None)}
        return u, StepInfo(code, status, 0, extras)


class BarrierNetController(LiveNetController):
    """BarrierNet (no liveness rows): the paper's ablation."""

    name = "barriernet"
    params_type = BarrierNetParams


def making_way(setup: RobotSetup, walls: Capsules, policy: Policy) -> MakeWay | None:
    """The expert's making way (:class:`mpc_smg.control.make_way.MakeWay`) for a model with
    liveness rows: LiveNet. BarrierNet, the ablation without liveness, has none, as MPC-CBF
    has none."""
    if not policy.qp.liveness:
        return None
    return MakeWay.for_robot(setup.goal, setup.radius, setup.goal_tolerance, walls,
                             setup.sensing_margin, setup.dt)


KINDS: dict[str, tuple[type[LiveNetController], type[LiveNetParams]]] = {
    "livenet": (LiveNetController, LiveNetParams),
    "barriernet": (BarrierNetController, BarrierNetParams),
}


def make_distilled(kind: str, params: BaseModel | None = None, backend: str | None = None,
                   model: str | Path | None = None, runtime: str = "reference"
                   ) -> LiveNetController:
    """A fresh distilled controller for one robot: the registry entry point.

    ``params``: a :class:`LiveNetParams` / :class:`BarrierNetParams` (e.g. from ``--params``);
    ``model``: a model file that overrides ``params.model`` (e.g. from ``--model``); ``backend``:
    see :class:`LiveNetController`; ``runtime``: ``reference`` (this module, the QP back-end of
    ``params.qp_solver``) or ``fast`` (:mod:`distill.fast`: compiled kernels, exact QPs).
    """
    if kind not in KINDS:
        raise ParamsError(f"controller: unknown distilled kind {kind!r}; choose "
                          f"{', '.join(KINDS)}")
    if runtime not in RUNTIMES:
        raise ParamsError(f"runtime: unknown {runtime!r}; choose {', '.join(RUNTIMES)}")
    ctrl_type, params_type = KINDS[kind]
    if params is not None and not isinstance(params, params_type):
        raise ParamsError(f"{kind}: expected {params_type.__name__} parameters, got "
                          f"{type(params).__name__}")
    chosen = params if params is not None else params_type()
    if model is not None:
        chosen = chosen.model_copy(update={"model": str(model)})
    if runtime == "fast":
        from distill.fast import FastBarrierNetController, FastLiveNetController

        ctrl_type = FastLiveNetController if kind == "livenet" else FastBarrierNetController
    return ctrl_type(chosen, backend=backend)
