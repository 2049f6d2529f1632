"""The per-step QP: the exact solver against an active-set solver, its infeasibility verdict,
and ten thousand recorded QPs on which the exact solver, PIQP and Clarabel agree."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import qpsolvers

from mpc_smg.control.safety import (
    FEASIBILITY_TOL,
    QP_SOLVER_OPTIONS,
    StepQp,
    solve,
    solve_exact,
    step_qp,
)


def _daqp(qp: StepQp) -> np.ndarray | None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = qpsolvers.solve_problem(qp.problem(), "daqp")
    return sol.x if sol.found else None


def _random_qp(rng: np.random.Generator, rows: int, feasible: bool) -> StepQp:
    G = rng.normal(size=(rows, 2))
    h = rng.uniform(0.01, 1.0, rows) if feasible else rng.normal(size=rows)
    lb = -rng.uniform(0.05, 1.0, 2)
    ub = rng.uniform(0.05, 1.0, 2)
    return step_qp(rng.normal(scale=2.0, size=2), G, h, lb, ub)


@pytest.mark.parametrize("rows", [0, 1, 3, 12])
def test_the_exact_solver_matches_an_active_set_solver(rows: int) -> None:
    rng = np.random.default_rng(rows)
    infeasible = 0
    for k in range(400):
        qp = _random_qp(rng, rows, feasible=k % 2 == 0)
        u, ref = solve_exact(qp), _daqp(qp)
        assert (u is None) == (ref is None), k
        if u is None:
            infeasible += 1
            continue
        assert qp.violation(u) <= FEASIBILITY_TOL
        np.testing.assert_allclose(u, ref, atol=1e-9)
    assert rows < 3 or infeasible > 20  # the verdict was exercised


def test_a_non_finite_row_certifies_nothing() -> None:
    qp = step_qp(np.zeros(2), np.array([[0.0, 1.0]]), np.array([math.nan]), -np.ones(2),
                 np.ones(2))
    assert solve_exact(qp) is None
    assert solve(qp, "piqp").u is None


def test_a_badly_scaled_feasible_qp_is_never_called_infeasible() -> None:
    """Rows with |h| ~ 1e5 (large learned penalties): whatever the back-end reports, the QP is
    never answered "infeasible", the answer keeps every row, and a back-end that fails
    (Clarabel: AlmostSolved here) is recorded while the exact optimum stands in. (An
    interior-point answer stops ~sqrt(tol) inside the bound that ``u_ref`` was clipped to, or
    the back-end gives up on this scaling.)"""
    G = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-3e4, 1.0]])
    h = np.array([1e5, -0.05 + 1e-7, 2e5, 1.5e5])
    qp = step_qp(np.array([0.3, 0.1]), G, h, np.array([-0.5, -0.1]), np.array([0.5, 0.1]))
    exact = solve_exact(qp)
    assert exact is not None
    for solver in ("piqp", "clarabel"):
        answer = solve(qp, solver)
        assert answer.u is not None and qp.violation(answer.u) <= FEASIBILITY_TOL
        np.testing.assert_allclose(answer.u, exact, atol=1e-5)
        if not answer.solver_ok:
            np.testing.assert_array_equal(answer.u, exact)
    assert not solve(qp, "clarabel").solver_ok


def test_step_qp_clips_the_reference_into_the_box_and_is_a_qpsolvers_problem() -> None:
    qp = step_qp(np.array([5.0, math.inf]), np.zeros((0, 2)), np.zeros(0),
                 np.array([-0.5, -0.1]), np.array([0.5, 0.1]))
    assert qp.u_ref.tolist() == [0.5, 0.0]
    problem = qp.problem()
    assert problem.G is None and np.array_equal(problem.P, np.eye(2))
    assert StepQp.from_problem(problem).u_ref.tolist() == qp.u_ref.tolist()
    assert solve_exact(qp).tolist() == [0.5, 0.0]


def _recorded_qps(minimum: int) -> list[StepQp]:
    """The QPs of every shield stage at every robot-step of the shipped LiveNet's episodes
    (doorway-28, intersection-9, doorway-3, intersection-4), rebuilt by the runtime's own
    :meth:`distill.runtime.Policy.stage_qp` from the recorded observations."""
    from distill.runtime import LiveNetController
    from mpc_smg.control.controllers.base import Observation, RobotSetup
    from mpc_smg.scenarios import get_scenario, get_suite
    from mpc_smg.sim import simulate

    class Tap:
        """The controller's feature extractor, keeping what it returns at every step."""

        def __init__(self, inner: object, seen: list) -> None:
            self.inner, self.seen = inner, seen

        def __call__(self, obs: Observation, u_prev: np.ndarray) -> object:
            out = self.inner(obs, u_prev)  # type: ignore[operator]
            self.seen.append(out)
            return out

        def __getattr__(self, name: str) -> object:
            return getattr(self.inner, name)

    class Recorder(LiveNetController):
        def reset(self, setup: RobotSetup) -> None:
            super().reset(setup)
            self.seen: list = []
            self.extractor = Tap(self.extractor, self.seen)  # type: ignore[assignment]

    scenes = [s for _, s in get_suite("doorway-28")] + [s for _, s in get_suite("intersection-9")]
    scenes += [get_scenario("doorway-3"), get_scenario("intersection-4")]
    qps: list[StepQp] = []
    for scen in scenes:
        recorders = [Recorder() for _ in scen.agents]
        simulate(scen, recorders)
        for rec in recorders:
            policy = rec.policy
            for z, terms in rec.seen:
                u_ref, p = policy.outputs(z)
                qps += [policy.stage_qp(stage, u_ref, p, terms) for stage in policy.stages]
        if len(qps) >= minimum:
            break
    return qps


def test_recorded_qps_agree() -> None:
    """>= 10,000 recorded QPs: PIQP and Clarabel (at :data:`QP_SOLVER_OPTIONS`) agree with the
    exact solver to 1e-6 wherever they report success, never report a solution of a QP the
    exact solver finds infeasible, and their failures are counted and printed."""
    from distill.runtime import default_model_path

    if not default_model_path("livenet").is_file():
        pytest.skip("no shipped LiveNet model (smg retrain)")
    qps = _recorded_qps(10_000)
    assert len(qps) >= 10_000
    exact = [solve_exact(qp) for qp in qps]
    report = [f"{len(qps)} QPs, {sum(u is None for u in exact)} infeasible (exact verdict)"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for solver in ("piqp", "clarabel"):
            failed = false_answers = 0
            worst = 0.0
            for qp, u in zip(qps, exact, strict=True):
                sol = qpsolvers.solve_problem(qp.problem(), solver, **QP_SOLVER_OPTIONS[solver])
                ok = sol.found and sol.x is not None and qp.violation(sol.x) <= FEASIBILITY_TOL
                if u is None:
                    false_answers += ok
                elif not ok:
                    failed += 1
                else:
                    worst = max(worst, float(np.max(np.abs(sol.x - u))))
            report.append(f"{solver}: {failed} failures on feasible QPs, {false_answers} "
                          f"answers to infeasible ones, max |u - u_exact| {worst:.2e}")
            assert worst <= 1e-6 and false_answers == 0, report
    print("\n".join(report))
