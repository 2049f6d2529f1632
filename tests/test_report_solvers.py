"""``smg report solvers``: the exact QP reference, the QP recorder, and the quick report's structure
(every back-end has figures or a reason), with the error paths."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import qpsolvers
import typer
from typer.testing import CliRunner

from mpc_smg.control.controllers import SmgCbfController, SmgCbfParams
from mpc_smg.control.nlp import BACKENDS
from mpc_smg.reports import nlp_bench, solvers
from mpc_smg.reports.qp_bench import bench_qps, closed_loop_qps, exact_qp_2d
from mpc_smg.reports.qp_native import NATIVE
from mpc_smg.reports.report_md import FIGURES, summary
from mpc_smg.reports.solvers_cli import register
from mpc_smg.scenarios import get_scenario
from mpc_smg.sim import simulate


def _problem(q, G=None, h=None, lb=(-1.0, -1.0), ub=(1.0, 1.0)):
    return qpsolvers.Problem(P=np.eye(2), q=np.asarray(q, float),
                             G=None if G is None else np.asarray(G, float),
                             h=None if h is None else np.asarray(h, float),
                             lb=np.asarray(lb, float), ub=np.asarray(ub, float))


@pytest.mark.parametrize(("problem", "expected"), [
    (_problem([-0.2, 0.3]), [0.2, -0.3]),                                # interior
    (_problem([-2.0, 0.0]), [1.0, 0.0]),                                 # one bound
    (_problem([-2.0, -2.0]), [1.0, 1.0]),                                # two bounds
    (_problem([-1.0, -1.0], G=[[1.0, 1.0]], h=[1.0]), [0.5, 0.5]),       # one row
    (_problem([-1.0, -1.0], G=[[1.0, 1.0], [1.0, 1.0]], h=[1.0, 1.0]),   # duplicated row
     [0.5, 0.5]),
    (_problem([0.0, 0.0], G=[[-1.0, 0.0]], h=[-2.0]), None),             # row beyond the box
])
def test_exact_qp_2d_known_solutions(problem, expected):
    x = exact_qp_2d(problem)
    if expected is None:
        assert x is None
    else:
        np.testing.assert_allclose(x, expected, atol=1e-12)


def test_exact_qp_2d_agrees_with_daqp_on_random_qps():
    rng = np.random.default_rng(1)
    for _ in range(200):
        m = int(rng.integers(0, 8))
        G = rng.normal(size=(m, 2)) if m else None
        prob = _problem(rng.normal(size=2), G, rng.normal(size=m) if m else None)
        sol = qpsolvers.solve_problem(prob, solver="daqp")
        x = exact_qp_2d(prob)
        assert (x is None) == (not sol.found)
        if x is not None:
            np.testing.assert_allclose(x, sol.x, atol=1e-9)


@pytest.fixture(scope="module")
def short_rollout():
    scen = get_scenario("doorway").with_overrides(duration=1.0)
    return simulate(scen, [SmgCbfController(SmgCbfParams(horizon=6), backend="ipopt")
                           for _ in range(scen.n_agents)])


def test_closed_loop_qps_one_per_robot_step_applied_then_perturbed(short_rollout):
    problems = closed_loop_qps(short_rollout, v_floor=0.05)
    n = short_rollout.n_steps * short_rollout.scenario.n_agents
    assert len(problems) == 2 * n
    caps_and_robot = 2 + 1  # the doorway's two walls merge into two capsules, one other robot
    for prob in problems:
        assert prob.P.shape == (2, 2) and prob.G.shape[1] == 2
        assert prob.G.shape[0] >= caps_and_robot
        assert np.all(prob.lb <= -prob.q) and np.all(-prob.q <= prob.ub)  # u_ref in the box
    applied = np.array([-p.q for p in problems[:n]])
    np.testing.assert_allclose(applied[: short_rollout.n_steps], short_rollout.controls[:, 0])
    assert not np.allclose(applied, np.array([-p.q for p in problems[n:]]))


def test_bench_qps_scores_every_installed_solver_on_both_paths():
    problems = [_problem([-1.0, -1.0], G=[[1.0, 1.0]], h=[h]) for h in np.linspace(0.5, 1.5, 8)]
    problems.append(_problem([0.0, 0.0], G=[[-1.0, 0.0]], h=[-2.0]))  # infeasible
    bench = bench_qps(problems)
    assert bench.n_problems == 9 and bench.n_infeasible == 1
    for name in qpsolvers.available_solvers:
        paths = {r.path for r in bench.runs if r.solver == name and not r.options}
        assert paths == ({"qpsolvers", "native"} if name in NATIVE else {"qpsolvers"})
    for run in bench.runs:
        assert run.times_ms.shape == (9,) and np.all(run.times_ms > 0)
    exact = [r for r in bench.runs if r.solver in ("daqp", "quadprog")]
    assert exact and all(r.correct and r.max_error < 1e-9 for r in exact)


# The quick report, through the command ------------------------------------------------------
def _app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """Test root."""

    register(app)
    return app


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick") / "report"
    result = CliRunner().invoke(_app(), ["report", "solvers", "--quick", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result


def test_quick_report_has_every_file(quick_report):
    out, result = quick_report
    for name in [*FIGURES, "report.md", "report.json", "nlp_closed_loop.csv", "nlp_replay.csv",
                 "qp.csv", "nlp_samples.csv", "qp_samples.csv"]:
        assert (out / name).stat().st_size > 0, name
    text = (out / "report.md").read_text()
    for heading in ("## Machine and packages", "## Recommendation", "## Experts (NLP)",
                    "## Distilled per-step QP"):
        assert heading in text
    for figure in FIGURES:
        assert f"]({figure})" in text
    assert "report.md" in result.output


def test_quick_report_records_machine_and_versions(quick_report):
    data = json.loads((quick_report[0] / "report.json").read_text())
    assert {"platform", "cpu_count", "python"} <= set(data["machine"])
    packages = data["packages"]
    for name in ("casadi", "do-mpc", "qpsolvers"):
        assert packages[name] != "not installed"
    for solver in qpsolvers.available_solvers:
        assert solvers.QP_DISTRIBUTIONS.get(solver, solver) in packages


def test_quick_report_every_nlp_backend_has_figures_or_a_reason(quick_report):
    data = json.loads((quick_report[0] / "report.json").read_text())
    nlp = data["nlp"]
    assert set(nlp["availability"]) == set(BACKENDS)
    replayed = {r["backend"]: r for r in nlp["replay"]}
    for row in nlp["closed_loop"]:
        if row["stopped"]:  # too slow for the episode budget: its solves so far are shown
            assert row["median_ms"] > 0 and row["reason"].startswith("stopped")
        elif row["available"]:
            assert row["median_ms"] > 0 and row["p95_ms"] >= row["median_ms"]
            assert row["outcome"] in nlp_bench.OUTCOMES and row["setup_s"] > 0
            assert 0 <= row["failed_share"] <= 1
            assert replayed[row["backend"]]["problems"] > 0
        else:
            assert row["reason"]
    assert replayed["ipopt"]["gap_max_abs"] == 0.0
    if "do-mpc" in replayed:  # the same IPOPT on the same problem: the same optimum
        assert replayed["do-mpc"]["gap_max_abs"] < 1e-6
    with (quick_report[0] / "nlp_closed_loop.csv").open() as f:
        assert len(list(csv.DictReader(f))) == len(nlp["closed_loop"])


def test_quick_report_every_qp_solver_has_figures_and_a_recommendation(quick_report):
    data = json.loads((quick_report[0] / "report.json").read_text())
    qp = data["qp"]
    assert qp["problems"] > 0
    for solver in qpsolvers.available_solvers:
        rows = [r for r in qp["runs"] if r["solver"] == solver and not r["options"]]
        assert {r["path"] for r in rows} == (
            {"qpsolvers", "native"} if solver in NATIVE else {"qpsolvers"})
        assert all(r["median_us"] > 0 and r["max_error"] is not None for r in rows)
    for solver, fix in qp["fixes"].items():  # a flagged solver: its defaults were wrong
        assert qp["default_max_error"][solver] > qp["wrong_answer_threshold"]
        if fix is not None:
            assert any(r["solver"] == solver and r["options"] == fix and r["correct"]
                       for r in qp["runs"] if r["path"] == "qpsolvers")
    rec = data["recommendation"]
    assert rec["nlp"]["backend"] in BACKENDS
    assert rec["qp"]["qpsolvers"]["solver"] in qpsolvers.available_solvers


def test_unavailable_or_failing_backend_is_listed_with_its_reason(monkeypatch):
    def broken(ocp, max_iter):
        raise RuntimeError("plugin crashed while loading\nsecond line")

    availability = {name: "not on this machine" for name in BACKENDS}
    availability.update(ipopt=None, fatrop=None)
    monkeypatch.setattr(solvers, "backend_availability", lambda: availability)
    monkeypatch.setattr("mpc_smg.control.nlp.fatrop.make", broken)
    scen = get_scenario("doorway")
    report = solvers.build_solver_report(scen, horizons=[4], controllers=["smg-cbf"], steps=3)
    rows = {r["backend"]: r for r in summary(report)["nlp"]["closed_loop"]}
    assert rows["ipopt"]["available"] and rows["ipopt"]["median_ms"] > 0
    assert rows["fatrop"]["reason"] == "RuntimeError: plugin crashed while loading"
    for name in set(BACKENDS) - {"ipopt", "fatrop"}:
        assert rows[name]["reason"] == "not on this machine"
    assert report.recommendation["nlp"]["backend"] == "ipopt"
    assert [r.backend for r in report.replays] == ["ipopt"]


@pytest.mark.parametrize("args", [["--horizons", "abc"], ["--horizons", "1"],
                                  ["--controllers", "nope"], ["--scenario", "no-such-place"]])
def test_bad_input_exits_2_with_one_line_and_no_folder(tmp_path, args):
    out = tmp_path / "report"
    result = CliRunner().invoke(_app(), ["report", "solvers", *args, "--out", str(out)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert not out.exists()


def test_bench_qps_rejects_a_problem_it_cannot_score():
    no_box = qpsolvers.Problem(P=np.eye(2), q=np.zeros(2))
    with pytest.raises(ValueError, match=r"problems\[0\]"):
        bench_qps([no_box])


def test_an_episode_over_its_budget_is_stopped_and_keeps_its_solves():
    run = nlp_bench.run_closed_loop(get_scenario("doorway"), "smg-cbf", "ipopt", 4,
                                    budget_s=0.0)
    assert run.reason.startswith("stopped after") and "step 1 of" in run.reason
    assert run.rollout is None and run.outcome is None and not run.backends
    assert run.solve_ms.shape == (2,) and np.all(run.solve_ms > 0)  # one step, two robots
