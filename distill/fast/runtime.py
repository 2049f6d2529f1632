"""The fast runtime of LiveNet and BarrierNet: the reference controller's model, with the
features, the forward pass and the shield compiled (:mod:`distill.fast.kernels`).

Per step and robot, one compiled call (:func:`~distill.fast.kernels.robot_step`): ``z``, the QP
terms and the box; the forward pass (:func:`distill.fast.network.forward`: the reference's
:meth:`distill.runtime.Policy.outputs` with float32 weights and float64 sums); the shield's
stages, their exact QPs and the invariant's check face. The QPs are solved exactly (the
reference path's ``exact`` solver); PIQP and Clarabel agree with it to 1e-6 (docs/safety.md).
LiveNet's making way and turn on the spot are the reference's (:class:`MakeWay`, in Python),
the turn checked by the compiled invariant (:mod:`distill.fast.ways`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from distill.export import ModelFile
from distill.fast import layout
from distill.fast.kernels import BOX_MODES, LIVENESS_MODES, robot_step
from distill.fast.network import NetArrays
from distill.fast.ways import TURN_STAGE, compiled_check
from distill.features import FeatureSpec, held_at_goal
from distill.runtime import (
    BarrierNetController,
    LiveNetController,
    Policy,
    making_way,
    one_blas_thread,
)
from mpc_smg.control.controllers.base import Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.control.turn_first import TURN_STATUS
from mpc_smg.errors import ParamsError

__all__ = ["FastBarrierNetController", "FastLiveNetController", "RobotBuffers", "net_arrays",
           "one_blas_thread", "outcomes", "stage_table"]

BRAKE_STATUS = "no stage kept the braking invariant"
"""The status of a step that brakes (:func:`mpc_smg.control.safety.first_safe`'s)."""


def stage_table(policy: Policy) -> np.ndarray:
    """The model's shield stages as the kernel reads them: rows (liveness mode, box mode)."""
    return np.array([[LIVENESS_MODES[s.liveness], BOX_MODES[s.box]] for s in policy.stages],
                    dtype=np.int64).reshape(-1, 2)


_NETS: dict[int, tuple[ModelFile, NetArrays]] = {}


def net_arrays(policy: Policy) -> NetArrays:
    """The compiled forward pass's arrays of ``policy``'s model, made once per model and process:
    every robot's controller reads the same weights (one copy in the cache, not one per robot)."""
    key = id(policy.model)
    if key not in _NETS:
        _NETS[key] = (policy.model, NetArrays(policy))  # the model kept: its id stays its own
    return _NETS[key][1]


class RobotBuffers:
    """The preallocated arrays of one robot's kernels (``lead``: a batch's leading shape;
    ``out``: the control, then the network's ``n_penalties`` penalties)."""

    def __init__(self, spec: FeatureSpec, n_others: int, lead: tuple[int, ...] = (),
                 n_penalties: int = 4) -> None:
        self.z = np.zeros((*lead, spec.size))
        self.ob = np.zeros((*lead, spec.n_obstacle_rows, 5))
        self.lv = np.zeros((*lead, spec.n_robots, 3))
        self.box = np.zeros((*lead, 4))
        self.counts = np.zeros((*lead, 3), dtype=np.int64)
        self.mem = np.zeros((*lead, 1))
        self.roles = np.full((*lead, max(n_others, 0)), -1, dtype=np.int8)
        self.book = np.full((*lead, max(n_others, 0) + 1, max(n_others, 0) + 1), -1,
                            dtype=np.int8)
        self.u = np.zeros((*lead, 2))
        self.out = np.zeros((*lead, 2 + n_penalties))


class FastLiveNetController(LiveNetController):
    """:class:`distill.runtime.LiveNetController` on the compiled kernels (``runtime="fast"``):
    the same model, forward pass, stages and step records; QPs solved exactly."""

    runtime = "fast"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.net = net_arrays(self.policy)
        self._outcomes = outcomes(self.policy)
        self._ready = False

    def reset(self, setup: RobotSetup) -> None:
        if not setup.exact_observations:
            raise ParamsError(
                f"{self.name}: runtime fast has no sensing model (observation delay "
                f"{setup.observation_delay}, margin {setup.sensing_margin:g} m, spread "
                f"{setup.sensing_spread}); use the reference runtime with noisy or delayed "
                f"observations")
        one_blas_thread()
        model = self.policy.model
        self.setup = setup
        walls, self.cap = layout.merged_map(setup.obstacles)
        self.prm = layout.robot_params(setup, model.features, model.qp, model.safety)
        self.path = layout.PathArrays(setup.preferred_path)
        self.goal = np.asarray(setup.goal, float).copy()
        self.look = np.array(model.features.path_lookahead, float)
        self.stage_rows = stage_table(self.policy)
        self.buf = RobotBuffers(model.features, setup.n_robots - 1,
                                n_penalties=self.net.n_penalties)
        self.u_prev = np.zeros(2)
        self.extractor = None
        self.way = making_way(setup, walls, self.policy)
        self._step = 0
        self._ready = True

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        if not self._ready:
            raise RuntimeError(f"{self.name}: act() before reset()")
        b, path, net = self.buf, self.path, self.net
        others = np.ascontiguousarray(obs.others, dtype=float).reshape(-1, 5)
        if others.shape[0] > b.roles.shape[0]:
            raise ValueError(f"{self.name}: {others.shape[0]} other robots, set up for "
                             f"{b.roles.shape[0]}")
        state = np.ascontiguousarray(obs.state, dtype=float)
        way = self.way
        if way is not None:
            detour = way.update(state, others, self._step)
            if detour is not None:  # the features' path and goal become the detour's
                self.path = path = layout.PathArrays(detour)
                self.goal, b.mem[0] = detour[-1].copy(), 0.0
        self._step += 1
        stage, solves, n_live = robot_step(
            state, others, self.u_prev, self.goal, path.points, path.seg, path.seg_len,
            path.cum, self.look, self.cap, self.prm, b.mem, b.roles, b.book, net.w, net.b,
            net.dims, self.stage_rows, b.out)
        u0, u1, p1, p2 = b.out[:4].tolist()
        u = np.array([u0, u1])
        tol = self.setup.goal_tolerance
        if way is not None and state[3] <= tol.speed:  # only a robot at rest turns on the spot
            turn = way.turn(state, others, held_at_goal(state, self.goal, tol), self.setup.limits,
                            compiled_check(state, others, b.roles, self.cap, self.prm))
            if turn is not None:
                u, stage = turn, TURN_STAGE
        self.u_prev = u
        code, status = self._outcomes[stage]
        extras = {"p1": p1, "p2": p2, "liveness_rows": float(n_live),
                  "qp_solves": float(solves), "qp_solver_failures": 0.0,
                  "making_way": float(way is not None and way.aside is not None)}
        return u, StepInfo(code, status, 0, extras)


def outcomes(policy: Policy) -> list[tuple[Fallback, str]]:
    """Per stage index the kernels and the turn return, its code and status: the model's
    stages, then the turn on the spot (:data:`~distill.fast.ways.TURN_STAGE`, -2), then braking
    (-1)."""
    return [*((st.code, st.name) for st in policy.stages), (Fallback.NONE, TURN_STATUS),
            (Fallback.BRAKE, BRAKE_STATUS)]


class FastBarrierNetController(FastLiveNetController, BarrierNetController):
    """BarrierNet on the compiled kernels."""

    name = "barriernet"
    params_type = BarrierNetController.params_type
