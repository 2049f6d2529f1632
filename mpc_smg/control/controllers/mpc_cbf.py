"""MPC-CBF (Zeng et al. 2021): receding-horizon tracking of the preferred path with
discrete-time CBF rows for every static obstacle and every other robot.

Per step: build the stage parameters (reference along the preferred path, the nearest
obstacles, the other robots predicted at constant velocity), solve the NLP that was built once at
``reset`` from the shifted previous solution, and check the solver status. The step's control is
chosen by the shield (:func:`mpc_smg.control.safety.shield.first_safe`): the first of these stages
whose answer exists and keeps the braking invariant
(:class:`mpc_smg.control.safety.BrakingInvariant`) is applied: the NLP; the same NLP with the robot
clearance rows made soft (the constant-velocity prediction of a robot that will itself react is what
makes a step infeasible); the backup safety filter around the rest of the last accepted plan
(:func:`mpc_smg.control.safety.filter_qp`), in the invariant's box, then with the turn held and at
the lowest speed; else braking along the heading. The stage is reported in the step info.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mpc_smg.control.controllers.base import Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.control.controllers.params import MpcCbfParams
from mpc_smg.control.nlp import DEFAULT_BACKEND, NlpBackend, NlpResult, make_backend
from mpc_smg.control.ocp import (
    NX_AUG,
    OTHER_FIELDS,
    WEIGHTS,
    ExtraRows,
    StageLayout,
    StageOcp,
    build_stage_ocp,
)
from mpc_smg.control.safety import (
    BrakingInvariant,
    SafetySpec,
    filter_qp,
    first_safe,
    solve_exact,
    with_margin,
)
from mpc_smg.control.safety.shield import Attempt, Box, stage_box
from mpc_smg.model.dynamics import braking_control, clip_control
from mpc_smg.model.geometry import Capsules, merge_circle_chains, point_distances
from mpc_smg.model.paths import Polyline
from mpc_smg.sensing import predict_forward

__all__ = ["AT_REST_SPEED", "FAR_AWAY", "MpcCbfController", "PathReference"]

FAR_AWAY = 1.0e3
"""m; where unused obstacle and robot slots are parked, so that their rows are inactive."""

AT_REST_SPEED = 1.0e-3
"""m/s; at or below it the NLP's heading term (``q_heading``) is on. At rest the position terms
give a turn no gradient (:mod:`mpc_smg.control.ocp`); a moving robot's position terms do, and a
heading term there only held robots to a direction where they must swerve."""


@dataclass
class PathReference:
    """Time-parameterised reference along the preferred path, re-anchored at every step.

    From the robot's projection on the path, the reference accelerates at ``a_max`` from the
    robot's current speed up to the fastest speed that can still stop at the goal,
    ``min(v_max, sqrt(2 a_max (L - s)))``, so it never asks for an impossible stop.
    """

    path: np.ndarray
    progress: float = 0.0

    def __post_init__(self) -> None:
        self.polyline = Polyline(self.path)
        self.length = self.polyline.length

    @property
    def arrived(self) -> bool:
        """Whether the robot's projection has reached the path's end (the reference stays
        there)."""
        return self.progress >= self.length

    def points(self, position: np.ndarray, speed: float, horizon: int, dt: float,
               v_max: float, a_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference positions (N, 2), speeds (N,) and the unit directions from ``position`` to
        them (N, 2; zero where the reference has arrived) for plan steps 1..N."""
        s, _ = self.polyline.project(position, s_min=max(0.0, self.progress - 0.05))
        self.progress = max(self.progress, s)
        s_k, v_k = s, speed
        ss, vs = np.zeros(horizon), np.zeros(horizon)
        for k in range(horizon):
            v_stop = np.sqrt(2.0 * a_max * max(self.length - s_k, 0.0))
            v_k = float(min(v_k + a_max * dt, v_max, v_stop))
            s_k = min(s_k + v_k * dt, self.length)
            ss[k], vs[k] = s_k, v_k
        # toward the reference, not along the path: a robot beside its path with the path's
        # direction blocked ahead turns toward the path (merge #3). No heading to hold where the
        # reference has arrived: a robot parked at its goal keeps its heading (|h - 0|^2 = 1)
        points = self.polyline.points(ss)
        toward = points - np.asarray(position, float)[None, :]
        norm = np.linalg.norm(toward, axis=1)
        heading = np.where((norm > 1e-9)[:, None], toward / np.maximum(norm, 1e-9)[:, None], 0.0)
        heading *= (ss < self.length)[:, None]
        return points, vs, heading


class MpcCbfController:
    """One robot's MPC-CBF expert. ``backend`` picks the NLP solver (see
    :mod:`mpc_smg.control.nlp`)."""

    name = "mpc-cbf"

    def __init__(self, params: MpcCbfParams | None = None, backend: str = DEFAULT_BACKEND,
                 max_iter: int = 100) -> None:
        self.params = params if params is not None else MpcCbfParams()
        self.backend_name = backend
        self.max_iter = max_iter

    # Hooks for subclasses (SMG-CBF adds a liveness row) -------------------------------------
    def _extra_layout(self) -> tuple[tuple[str, int], ...]:
        return ()

    def _extra_rows(self) -> tuple[int, ExtraRows | None]:
        return 0, None

    def _extra_stage_values(self, obs: Observation, others: np.ndarray,
                            info: dict[str, float]) -> dict[str, np.ndarray | float]:
        return {}

    def _roles(self) -> dict[int, bool]:
        """Liveness roles by row of the observation, for the invariant (MPC-CBF: none; its
        conflicts bind no one)."""
        return {}

    def _path_reference(self, state: np.ndarray, obs: Observation) -> PathReference:
        """The reference this step tracks (MPC-CBF: the preferred path, always)."""
        return self.reference

    def _robot_row_steps(self, others: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per slot: plan steps with a robot decay row, and steps with a hard clearance row."""
        n = len(others)
        return (np.full(n, self.params.horizon), np.full(n, self.params.hard_robot_steps))

    # Life cycle ---------------------------------------------------------------------------
    def reset(self, setup: RobotSetup) -> None:
        p = self.params
        self.setup = setup
        self.caps: Capsules = merge_circle_chains(setup.obstacles)
        self.n_obstacles = min(len(self.caps), p.max_obstacles)
        self.n_others = setup.n_robots - 1
        self.layout = StageLayout(self.n_others, self.n_obstacles, self._extra_layout())
        n_slack, rows = self._extra_rows()
        self.ocp: StageOcp = build_stage_ocp(p.horizon, setup.dt, setup.limits, self.layout,
                                             n_extra_slacks=n_slack, extra_rows=rows)
        self.backend: NlpBackend = make_backend(self.backend_name, self.ocp, self.max_iter)
        self.reference = PathReference(np.asarray(setup.preferred_path, float))
        self.invariant = BrakingInvariant.from_spec(setup.radius, self.caps, setup.dt,
                                                    setup.limits, SafetySpec(),
                                                    setup.sensing_spread)
        self.u_prev = np.zeros(2)
        self.plan_x: np.ndarray | None = None
        self.plan_u: np.ndarray | None = None
        self._plan_age = 0
        self._weights = np.array([getattr(p, name) for name in WEIGHTS])
        start = self.layout.slices["others"].start
        width = len(OTHER_FIELDS)
        self._hard_robot_columns = [start + width * j + OTHER_FIELDS.index("hard_on")
                                    for j in range(self.n_others)]

    def _perceived(self, obs: Observation) -> Observation:
        """The others as they are now, moved on from what was observed by the delay at their
        observed velocity."""
        setup = self.setup
        if not setup.observation_delay:
            return obs
        return Observation(obs.state, predict_forward(obs.others, setup.observation_delay,
                                                      setup.dt))

    def _checked_view(self, state: np.ndarray, obs: Observation) -> np.ndarray:
        """The others as the safety checks see them: grown by the sensing margin."""
        return with_margin(obs.others, self.setup.sensing_margin, state, self.setup.radius)

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        p, setup = self.params, self.setup
        obs = self._perceived(obs)
        lim, dt = setup.limits, setup.dt
        state = np.asarray(obs.state, float)
        others = self._nearest_others(state, obs.others)
        extras: dict[str, float] = {}
        thetas = self._stage_parameters(state, obs, others, extras)
        x0 = np.concatenate([state, self.u_prev, [0.0]])
        x_guess, u_guess = self._initial_guess(x0)
        results: list[NlpResult] = []

        def nlp(relaxed: bool) -> np.ndarray | None:
            th = thetas
            if relaxed:
                # A robot predicted at constant velocity for a whole second can sweep through
                # every place we could reach. Keep clearance hard at plan step 2 only (0.4 s
                # ahead, where the prediction is good) and let the slacked decay rows do the rest.
                th = thetas.copy()
                th[2:, self._hard_robot_columns] = 0.0
            results.append(self.backend.solve(x0, th, x_guess, u_guess))
            return results[-1].u[0, :2] if self._usable(results[-1]) else None

        nominal = self._nominal(state)
        guarded = self._checked_view(state, obs)

        def safety_filter(box: Box) -> np.ndarray | None:
            lb, ub = stage_box(box, *self.invariant.bounds(state, guarded), np)
            return solve_exact(filter_qp(state, setup.radius, self.caps, guarded,
                                         nominal(), p.filter_p1, p.filter_p2, (lb, ub)))

        attempts: list[Attempt] = [
            (Fallback.NONE, "nlp", lambda: nlp(False)),
            (Fallback.RELAXED_NLP, "relaxed nlp", lambda: nlp(True)),
            (Fallback.SAFETY_FILTER, "safety filter", lambda: safety_filter("full")),
            (Fallback.TURN_HELD, "safety filter, turn held", lambda: safety_filter("turn_held")),
            (Fallback.SLOWEST, "safety filter, slowest", lambda: safety_filter("slowest"))]
        u, code, _, _ = first_safe(
            attempts, lambda u: self.invariant.holds_after(state, u, guarded, self._roles()),
            braking_control(float(state[3]), dt, lim.a_max))
        last = results[-1]
        if code <= Fallback.RELAXED_NLP:
            self.plan_x, self.plan_u, self._plan_age = last.x, last.u, 0
            extras["slack"] = float(np.max(last.u[:, 2:]))
        u = clip_control(u, float(state[3]), dt, lim.a_max, lim.omega_max, lim.v_max)
        self.u_prev = u
        return u, StepInfo(code, last.status, last.iterations, extras)

    def _nominal(self, state: np.ndarray) -> Callable[[], np.ndarray]:
        """The safety filter's nominal input, made on first use: what is left of the last
        accepted plan (which then ages by a step), or braking once it is used up."""
        memo: list[np.ndarray] = []

        def nominal() -> np.ndarray:
            if not memo:
                u = braking_control(float(state[3]), self.setup.dt, self.setup.limits.a_max)
                if self.plan_x is not None and self.plan_u is not None:
                    self._plan_age += 1
                    if self._plan_age < len(self.plan_u):
                        u = self.plan_u[self._plan_age, :2]
                memo.append(u)
            return memo[0]

        return nominal

    # Pieces -------------------------------------------------------------------------------
    @staticmethod
    def _usable(result: NlpResult) -> bool:
        return result.success and bool(np.all(np.isfinite(result.u[0, :2])))

    def _nearest_others(self, state: np.ndarray, others: np.ndarray) -> np.ndarray:
        """The ``n_others`` nearest observed robots; empty slots are parked far away.

        Returns (n_others, 6): ``(x, y, theta, v, r, index)`` with ``index`` the robot's row in
        the observation (-1 for an empty slot), which identifies it from step to step.
        """
        others = np.asarray(others, float).reshape(-1, 5)
        order = np.argsort(np.linalg.norm(others[:, :2] - state[:2], axis=1), kind="stable")
        order = order[: self.n_others]
        chosen = np.column_stack([others[order], order.astype(float)])
        pad = np.tile([FAR_AWAY, FAR_AWAY, 0.0, 0.0, 0.0, -1.0], (self.n_others - len(chosen), 1))
        return np.vstack([chosen, pad]) if len(pad) else chosen

    def _stage_parameters(self, state: np.ndarray, obs: Observation, others: np.ndarray,
                          extras: dict[str, float]) -> np.ndarray:
        p, setup = self.params, self.setup
        lim, dt, N = setup.limits, setup.dt, p.horizon
        extra = self._extra_stage_values(obs, others, extras)  # may set roles used below
        ref_pos, ref_v, ref_dir = self._path_reference(state, obs).points(
            state[:2], float(state[3]), N, dt, lim.v_max, lim.a_max)
        if self.n_obstacles:
            dist = point_distances(state[:2], self.caps)
            near = self.caps.subset(np.argsort(dist)[: self.n_obstacles])
            obstacles = np.concatenate([near.start, near.end, near.radius[:, None]], axis=1)
        else:
            obstacles = np.zeros((0, 5))
        vel = others[:, 3:4] * np.stack([np.cos(others[:, 2]), np.sin(others[:, 2])], axis=1)
        k = np.arange(N)[:, None]
        q_now = others[None, :, :2] + k[:, :, None] * dt * vel[None]
        decay_steps, hard_steps = self._robot_row_steps(others)
        decay_on = (k < decay_steps[None, :]).astype(float)
        # the state after plan step 1 is fixed by the current one: hard rows from stage 1 on
        hard_on = ((k >= 1) & (k <= hard_steps[None, :])).astype(float)
        radii = np.broadcast_to(others[None, :, 4], (N, len(others)))
        guarded = with_margin(others[:, :5], setup.sensing_margin, state, setup.radius)
        paths = self.invariant.planned_leader_paths(state, guarded, N)
        robots = np.concatenate([q_now, q_now + dt * vel[None], radii[..., None],
                                 decay_on[..., None], hard_on[..., None], paths], axis=2)
        sl = self.layout.slices
        thetas = np.zeros((N, self.layout.size))
        thetas[:, sl["ref"]] = np.column_stack([ref_pos, ref_v, ref_dir])
        thetas[:, sl["others"]] = robots.reshape(N, -1)
        thetas[:, sl["obstacles"]] = obstacles.ravel()
        thetas[:, sl["weights"]] = self._weights
        if state[3] > AT_REST_SPEED:  # moving: the position terms see the heading
            thetas[:, sl["weights"].start + WEIGHTS.index("q_heading")] = 0.0
        thetas[N - 1, sl["q_terminal"]] = p.q_terminal
        thetas[1:, sl["hard_obstacle"]] = 1.0
        thetas[:, sl["radius"]] = setup.radius
        for name, value in extra.items():
            thetas[:, sl[name]] = value
        return thetas

    def _initial_guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The last accepted plan shifted to now (its last stage repeated); at the start, and once
        that plan is used up, a coast at constant speed from the current state.

        A used-up plan would guess its last state at every stage, wherever the fallbacks have
        since left the robot: 0.18 m away after 32 steps of the backup filter in ``doorway6``
        #7, where both FATROP and IPOPT then reported infeasible a problem that a guess from the
        current state solves (standing still is feasible), and the robot braked for 24 s."""
        N, nu = self.params.horizon, self.ocp.nu
        shift = self._plan_age + 1
        if self.plan_x is not None and self.plan_u is not None and shift < N:
            xs = np.vstack([self.plan_x[shift:], np.repeat(self.plan_x[-1:], shift, axis=0)])
            us = np.vstack([self.plan_u[shift:], np.repeat(self.plan_u[-1:], shift, axis=0)])
            xs[0] = x0
            return xs, us
        us = np.zeros((N, nu))
        xs = np.zeros((N + 1, NX_AUG))
        xs[0] = x0
        for k in range(N):
            xs[k + 1] = np.asarray(self.ocp.dynamics(xs[k], us[k])).ravel()
        return xs, us
