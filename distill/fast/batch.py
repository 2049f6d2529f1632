"""Batched rollouts: K episodes of one map stepped in lockstep on the fast path.

Per step, over every robot of every unfinished episode at once: one compiled call for the
features, QP terms and boxes (:func:`distill.fast.kernels.batch_features`), one matrix product
per layer (:meth:`distill.runtime.Policy.outputs` on the stacked ``z``, with the weights the
per-robot kernel uses: :func:`distill.fast.network.rounded_policy`), one compiled call for
the reference's floor, the shields and the simulator's clip
(:func:`distill.fast.kernels.batch_shield`), and one
vectorised Euler step (:func:`mpc_smg.model.dynamics.euler_step`). LiveNet's making way runs in
Python around them, for the few robots it concerns: the rule of each robot parked at its goal
or aside (a detour rewrites its row of the path tables) before the features, the turn on the
spot of each robot at rest after the shields (:mod:`distill.fast.ways`). An episode stops where
:func:`mpc_smg.sim.simulate` stops it (every robot at its goal, or its duration), and its
:class:`~mpc_smg.sim.Rollout` is what ``simulate`` with the fast controllers returns, to 1e-9
(``tests/test_distill_fast_batch.py``).

Set-up is per map and per scenario, cached in the process: the merged map
(:func:`distill.fast.layout.merged_map`) and each scenario's robot set-ups with their preferred
paths (:func:`mpc_smg.sim.robot_setups`), so a sweep that reruns a configuration pays for its
paths once. ``solve_times`` of a batched rollout is the step's wall time shared equally by the
robot-steps it computed (the per-robot time of a lockstep call).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

import numpy as np

from distill.export import ModelFile
from distill.fast import layout
from distill.fast.kernels import batch_features, batch_shield, clip_control
from distill.fast.network import rounded_policy
from distill.fast.runtime import RobotBuffers, one_blas_thread, outcomes, stage_table
from distill.fast.ways import TURN_STAGE, compiled_check
from distill.features import held_at_goal
from distill.runtime import Policy, default_model_path, get_model, making_way
from mpc_smg.control.controllers.base import RobotSetup
from mpc_smg.control.make_way import WAITING_SPEED, MakeWay
from mpc_smg.metrics import EpisodeMetrics, compute_metrics
from mpc_smg.model.dynamics import euler_step
from mpc_smg.scenario import Limits, Scenario
from mpc_smg.sim import Rollout, robot_setups

__all__ = ["batch_metrics", "simulate_batch", "simulate_many"]


@lru_cache(maxsize=256)
def _setups(key: str) -> tuple[list[RobotSetup], float]:
    """A scenario's robot set-ups (by its JSON text) and what they took to build, s."""
    t0 = time.perf_counter()
    setups = robot_setups(Scenario.model_validate_json(key))
    return setups, time.perf_counter() - t0


def _model(model: ModelFile | str | Path | None, kind: str) -> ModelFile:
    if isinstance(model, ModelFile):
        return model
    return get_model(default_model_path(kind) if model is None else model)


def _map_key(scen: Scenario) -> tuple[object, ...]:
    """What episodes stepped in lockstep must share: obstacles, robot count, clock, limits."""
    caps = scen.capsules()
    return (caps.start.tobytes(), caps.end.tobytes(), caps.radius.tobytes(), scen.n_agents,
            scen.dt, scen.limits, scen.goal_tolerance)


def _check_one_map(scenarios: Sequence[Scenario]) -> None:
    first = _map_key(scenarios[0])
    for scen in scenarios[1:]:
        if _map_key(scen) != first:
            raise ValueError(f"simulate_batch: {scen.name} is not on {scenarios[0].name}'s map "
                             f"(the same obstacles, robots, dt, limits and tolerances)")


def simulate_batch(scenarios: Sequence[Scenario], model: ModelFile | str | Path | None = None,
                   kind: str = "livenet", stop_when_done: bool = True) -> list[Rollout]:
    """The fast path's closed loop of every scenario (all on one map), stepped in lockstep.

    ``model``: a model file, a loaded :class:`~distill.export.ModelFile`, or None (the shipped
    model of ``kind``). Returns one :class:`~mpc_smg.sim.Rollout` per scenario, in order, as
    :func:`mpc_smg.sim.simulate` would with :class:`distill.fast.FastLiveNetController`.
    """
    if not scenarios:
        return []
    _check_one_map(scenarios)
    one_blas_thread()
    mf = _model(model, kind)
    policy = Policy(mf, "exact")
    E, n = len(scenarios), scenarios[0].n_agents
    built = [_setups(s.model_dump_json()) for s in scenarios]
    setups = [b[0] for b in built]
    walls, cap = layout.merged_map(setups[0][0].obstacles)
    paths = [[layout.PathArrays(s.preferred_path) for s in ss] for ss in setups]
    P = max(len(pa.points) for row in paths for pa in row)
    path = np.zeros((E, n, P, 2))
    seg = np.zeros((E, n, max(P - 1, 1), 2))
    seg_len = np.zeros((E, n, max(P - 1, 1)))
    cum = np.zeros((E, n, P))
    n_path = np.zeros((E, n), dtype=np.int64)
    length = np.zeros((E, n))
    goal = np.zeros((E, n, 2))
    prm = np.zeros((E, n, layout.SIZE))
    for e, (row, ss) in enumerate(zip(paths, setups, strict=True)):
        for i, (pa, su) in enumerate(zip(row, ss, strict=True)):
            m = len(pa.points)
            path[e, i, :m], seg[e, i, :m - 1], seg_len[e, i, :m - 1] = pa.points, pa.seg, pa.seg_len
            cum[e, i, :m], n_path[e, i], length[e, i] = pa.cum, m, pa.length
            goal[e, i] = su.goal
            prm[e, i] = layout.robot_params(su, mf.features, mf.qp, mf.safety)
    tables = (path, seg, seg_len, cum, n_path, length, goal)
    look = np.array(mf.features.path_lookahead, float)
    stages = stage_table(policy)
    buf = RobotBuffers(mf.features, n - 1, lead=(E, n))
    others = np.zeros((max(n - 1, 1), 5))
    applied = np.zeros((E, n, 2))
    stage = np.zeros((E, n), dtype=np.int64)
    solves = np.zeros((E, n), dtype=np.int64)
    radii = np.array([s.radii() for s in scenarios])
    dt = scenarios[0].dt
    lim, tol = scenarios[0].limits, scenarios[0].goal_tolerance
    goals = np.array([s.goals() for s in scenarios])
    horizon = np.array([s.n_steps for s in scenarios])
    x = np.array([s.initial_states() for s in scenarios])
    active = horizon > 0
    net = rounded_policy(policy)  # the per-robot kernel's network, one product per layer
    layers = net.buffers((E * n,))
    rules = [[making_way(su, walls, policy) for su in ss] for ss in setups]
    ways = None if any(w is None for row in rules for w in row) else rules
    aside = np.zeros((E, n), dtype=bool)
    """Which robots make way (or come back): their rule runs every step, not only when parked."""
    record: dict[str, list[np.ndarray]] = {k: [] for k in (
        "states", "controls", "stage", "solves", "penalty", "live", "way", "time")}
    steps = np.zeros(E, dtype=np.int64)
    while active.any():
        t0 = time.perf_counter()
        if ways is not None:
            # a robot's rule can act only while it is aside, or parked with another robot slow
            # enough to wait on it (MakeWay.update returns at once otherwise)
            slow = x[..., 3] <= WAITING_SPEED
            waited = (slow.sum(axis=1, keepdims=True) - slow) > 0
            parked = ((x[..., 3] < tol.speed) & waited
                      & (_distance(x, goals) < tol.position + MASK_SLACK))
            for e, i in zip(*np.nonzero(active[:, None] & (parked | aside)), strict=True):
                _update_way(ways[e][i], x[e], radii[e], i, int(steps[e]), tables, e, buf.mem)
                aside[e, i] = ways[e][i].aside is not None
        batch_features(x, radii, active, buf.u, goal, path, seg, seg_len, cum, n_path, length,
                       look, cap, prm, buf.mem, buf.roles, buf.book, buf.z, buf.ob, buf.lv,
                       buf.box, buf.counts, others)
        u_ref, p = net.outputs(buf.z.reshape(E * n, -1), layers)
        batch_shield(x, radii, active, buf.z, u_ref.reshape(E, n, 2), p.reshape(E, n, -1),
                     buf.ob, buf.lv, buf.box, buf.counts, buf.roles, stages, cap, prm, others,
                     buf.u, applied, stage, solves)
        if ways is not None:  # the turn's target, if any, is the features' goal: parked skip
            turning = (active[:, None] & (x[..., 3] <= tol.speed)
                       & (_distance(x, goal) >= tol.position - MASK_SLACK))
            for e, i in zip(*np.nonzero(turning), strict=True):
                turn = _turn(ways[e][i], x[e], radii[e], i, held_at_goal(x[e, i], goal[e, i], tol),
                             lim, buf.roles[e, i], cap, prm[e, i])
                if turn is not None:
                    buf.u[e, i] = turn
                    clip_control(turn[0], turn[1], x[e, i, 3], prm[e, i], applied[e, i])
                    stage[e, i] = TURN_STAGE
        x_next = euler_step(x.reshape(-1, 4), applied.reshape(-1, 2), dt).reshape(E, n, 4)
        x_next[..., 3] = np.clip(x_next[..., 3], 0.0, lim.v_max)
        x_next[~active] = x[~active]
        for key, value in (("states", x_next), ("controls", applied), ("stage", stage),
                           ("solves", solves), ("penalty", p[:, :2].reshape(E, n, 2)),
                           ("live", buf.counts[..., 2]), ("way", aside)):
            record[key].append(value.copy())
        steps += active
        record["time"].append(np.array((time.perf_counter() - t0) / (n * int(active.sum()))))
        done = np.all((np.linalg.norm(x_next[..., :2] - goals, axis=-1) < tol.position)
                      & (x_next[..., 3] < tol.speed), axis=1)
        active = active & (steps < horizon) & ~(done & stop_when_done)
        x = x_next
    stacked = {k: np.stack(v) if v else np.zeros((0, E)) for k, v in record.items()}
    return [_rollout(scen, {k: v[:steps[e], e] if v.ndim > 1 else v[:steps[e]]
                            for k, v in stacked.items()}, policy, ss, b[1], mf.kind)
            for e, (scen, ss, b) in enumerate(zip(scenarios, setups, built, strict=True))]


def _rollout(scen: Scenario, rec: dict[str, np.ndarray], policy: Policy,
             setups: list[RobotSetup], setup_time: float, name: str) -> Rollout:
    """One episode's :class:`Rollout` from its rows of the batch's record (steps first)."""
    n = scen.n_agents
    table = outcomes(policy)
    codes = np.array([int(code) for code, _ in table])
    names = np.array([name for _, name in table], dtype=object)
    pen, live, solves = rec["penalty"].tolist(), rec["live"].tolist(), rec["solves"].tolist()
    way = rec["way"].tolist()
    extras = [[{"p1": pen[t][i][0], "p2": pen[t][i][1], "liveness_rows": float(live[t][i]),
                "qp_solves": float(solves[t][i]), "qp_solver_failures": 0.0,
                "making_way": float(way[t][i])} for i in range(n)]
              for t in range(len(pen))]
    stage = rec["stage"].reshape(-1, n)
    return Rollout(
        scenario=scen, controller=name,
        states=np.concatenate([scen.initial_states()[None], rec["states"].reshape(-1, n, 4)]),
        controls=rec["controls"].reshape(-1, n, 2),
        solve_times=np.repeat(rec["time"], n).reshape(-1, n),
        fallback=codes[stage], solver_status=names[stage],  # stages -2, -1: turn, braking
        setup_times=np.full(n, setup_time / n),
        preferred_paths=[s.preferred_path for s in setups], extras=extras)


MASK_SLACK = 1e-9
"""m; the masks that pick the robots whose making-way rule or turn can act are looser than the
rule's own tests by this much, so a round-off between numpy's and the rule's distance never
skips one."""


def _distance(states: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each robot's distance to its point (``(E, n, 2)``), the cheap way (no ``linalg.norm``)."""
    d = states[..., :2] - points
    return np.hypot(d[..., 0], d[..., 1])


def _observed(states: np.ndarray, radii: np.ndarray, i: int) -> np.ndarray:
    """Robot ``i``'s observation of the others, rows ``(x, y, theta, v, r)`` in robot order."""
    rows = np.concatenate([states, radii[:, None]], axis=1)
    return np.ascontiguousarray(np.delete(rows, i, axis=0))


def _update_way(way: MakeWay, states: np.ndarray, radii: np.ndarray, i: int, step: int,
                tables: tuple[np.ndarray, ...], e: int, mem: np.ndarray) -> None:
    """Step robot ``i``'s making-way rule; a new detour becomes its path and goal (its row of
    the padded path ``tables``), its progress along it 0 (as the per-robot controller)."""
    detour = way.update(states[i], _observed(states, radii, i), step)
    if detour is None:
        return
    path, seg, seg_len, cum, n_path, length, goal = tables
    pa = layout.PathArrays(detour)
    m = len(pa.points)
    path[e, i, :m], seg[e, i, :m - 1], seg_len[e, i, :m - 1] = pa.points, pa.seg, pa.seg_len
    cum[e, i, :m], n_path[e, i], length[e, i] = pa.cum, m, pa.length
    goal[e, i], mem[e, i, 0] = detour[-1], 0.0


def _turn(way: MakeWay, states: np.ndarray, radii: np.ndarray, i: int, path_done: bool,
          limits: Limits, roles: np.ndarray, cap: np.ndarray, prm: np.ndarray
          ) -> np.ndarray | None:
    """Robot ``i``'s turn on the spot, if its rule has one the compiled invariant accepts (its
    observation built only for a turn to check: most robots at rest are parked at their goal)."""

    others = _observed(states, radii, i)

    def accept(u: np.ndarray) -> bool:
        return compiled_check(states[i], others, roles, cap, prm)(u)

    return way.turn(states[i], others, path_done, limits, accept)


def simulate_many(scenarios: Sequence[Scenario], model: ModelFile | str | Path | None = None,
                  kind: str = "livenet") -> list[Rollout]:
    """:func:`simulate_batch` of scenarios on any maps: one batch per map, rollouts in the
    order given."""
    groups: dict[tuple[object, ...], list[int]] = {}
    for index, scen in enumerate(scenarios):
        groups.setdefault(_map_key(scen), []).append(index)
    out: list[Rollout | None] = [None] * len(scenarios)
    for indices in groups.values():
        for index, rollout in zip(indices, simulate_batch([scenarios[i] for i in indices], model,
                                                           kind), strict=True):
            out[index] = rollout
    return [r for r in out if r is not None]


def batch_metrics(scenarios: Sequence[Scenario], model: ModelFile | str | Path | None = None,
                  kind: str = "livenet") -> list[EpisodeMetrics]:
    """:func:`mpc_smg.metrics.compute_metrics` of every batched rollout (the desired paths are
    the preferred ones, as ``compute_metrics(rollout, None)``): what a sweep records."""
    return [compute_metrics(r, None) for r in simulate_batch(scenarios, model, kind)]
