"""Batched rollouts: K episodes of one map stepped in lockstep on the fast path.

Per step, over every robot of every unfinished episode at once: one compiled call for the
features, QP terms and boxes (:func:`distill.fast.kernels.batch_features`), one matrix product
per layer (:meth:`distill.runtime.Policy.outputs` on the stacked ``z``, with the weights the
per-robot kernel uses: :func:`distill.fast.network.rounded_policy`), one compiled call for
the shields and the simulator's clip (:func:`distill.fast.kernels.batch_shield`), and one
vectorised Euler step (:func:`mpc_smg.model.dynamics.euler_step`). An episode stops where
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
from distill.fast.kernels import batch_features, batch_shield
from distill.fast.network import rounded_policy
from distill.fast.runtime import BRAKE_STATUS, RobotBuffers, one_blas_thread, stage_table
from distill.runtime import Policy, default_model_path, get_model
from mpc_smg.control.controllers.base import RobotSetup
from mpc_smg.control.safety import Fallback
from mpc_smg.metrics import EpisodeMetrics, compute_metrics
from mpc_smg.model.dynamics import euler_step
from mpc_smg.scenario import Scenario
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
    _, cap = layout.merged_map(setups[0][0].obstacles)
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
    record: dict[str, list[np.ndarray]] = {k: [] for k in (
        "states", "controls", "stage", "solves", "penalty", "live", "time")}
    steps = np.zeros(E, dtype=np.int64)
    while active.any():
        t0 = time.perf_counter()
        batch_features(x, radii, active, buf.u, goal, path, seg, seg_len, cum, n_path, length,
                       look, cap, prm, buf.mem, buf.roles, buf.book, buf.z, buf.ob, buf.lv,
                       buf.box, buf.counts, others)
        u_ref, p = net.outputs(buf.z.reshape(E * n, -1), layers)
        batch_shield(x, radii, active, u_ref.reshape(E, n, 2), p.reshape(E, n, -1), buf.ob,
                     buf.lv, buf.box, buf.counts, buf.roles, stages, cap, prm, others, buf.u,
                     applied, stage, solves)
        x_next = euler_step(x.reshape(-1, 4), applied.reshape(-1, 2), dt).reshape(E, n, 4)
        x_next[..., 3] = np.clip(x_next[..., 3], 0.0, lim.v_max)
        x_next[~active] = x[~active]
        for key, value in (("states", x_next), ("controls", applied), ("stage", stage),
                           ("solves", solves), ("penalty", p[:, :2].reshape(E, n, 2)),
                           ("live", buf.counts[..., 2])):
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
    codes = np.array([int(s.code) for s in policy.stages] + [int(Fallback.BRAKE)])
    names = np.array([s.name for s in policy.stages] + [BRAKE_STATUS], dtype=object)
    pen, live, solves = rec["penalty"].tolist(), rec["live"].tolist(), rec["solves"].tolist()
    extras = [[{"p1": pen[t][i][0], "p2": pen[t][i][1], "liveness_rows": float(live[t][i]),
                "qp_solves": float(solves[t][i]), "qp_solver_failures": 0.0} for i in range(n)]
              for t in range(len(pen))]
    stage = rec["stage"].reshape(-1, n)
    return Rollout(
        scenario=scen, controller=name,
        states=np.concatenate([scen.initial_states()[None], rec["states"].reshape(-1, n, 4)]),
        controls=rec["controls"].reshape(-1, n, 2),
        solve_times=np.repeat(rec["time"], n).reshape(-1, n),
        fallback=codes[stage], solver_status=names[stage],  # stage -1 (braking): the last
        setup_times=np.full(n, setup_time / n),
        preferred_paths=[s.preferred_path for s in setups], extras=extras)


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
