"""The fast runtime (:mod:`distill.fast`) against the reference path (:mod:`distill.runtime`,
PIQP through qpsolvers, the reference's default), step by step and episode by episode.

Per step: every observation of the reference's closed loop is replayed through the fast
controller with the reference's own previous control, and the two controls must agree to 1e-6
wherever the reference's back-end reported success (elsewhere the exact answer stands in, which
is the fast path's). Per episode: the fast closed loop has the reference's outcome and makespan.
A difference is named by scene, robot, step and reason. The default run checks a few episodes;
``-m slow`` every step of doorway-28, intersection-9, doorway-3 and intersection-4, for both
kinds (``-s`` prints the counts)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from _cli import smg

from distill.fast import FastLiveNetController
from distill.plugin import LIVENET
from mpc_smg.control.controllers import make_controller, runtime_options, runtimes
from mpc_smg.control.controllers.base import Observation, RobotSetup, StepInfo
from mpc_smg.errors import ParamsError
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario
from mpc_smg.scenarios import get_scenario, get_suite
from mpc_smg.scenarios.families import sample
from mpc_smg.sim import simulate

TOL = 1e-6


class _Recorder:
    """A reference controller that keeps what it saw and answered."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.name = inner.name  # type: ignore[attr-defined]
        self.steps: list[tuple[Observation, np.ndarray, np.ndarray, StepInfo]] = []

    def reset(self, setup: RobotSetup) -> None:
        self.setup = setup
        self.inner.reset(setup)  # type: ignore[attr-defined]

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        u_prev = self.inner.u_prev.copy()  # type: ignore[attr-defined]
        u, info = self.inner.act(obs)  # type: ignore[attr-defined]
        self.steps.append((obs, u_prev, u.copy(), info))
        return u, info


@dataclass
class Agreement:
    steps: int = 0
    compared: int = 0
    """Steps where the reference's back-end reported success."""
    max_du: float = 0.0
    differences: list[str] = field(default_factory=list)


def _outcome(rollout) -> tuple[str, float | None]:
    m = compute_metrics(rollout, None)
    return m.outcome, m.makespan


def agree(label: str, scen: Scenario, kind: str, report: Agreement, solver: str = "piqp"
          ) -> None:
    """Add one episode's step and outcome comparison to ``report`` (``solver``: the
    reference's QP back-end)."""
    recs = [_Recorder(make_controller(kind, backend=solver)) for _ in scen.agents]
    ref_roll = simulate(scen, recs)
    for i, rec in enumerate(recs):
        fast = make_controller(kind, runtime="fast")
        assert isinstance(fast, FastLiveNetController)
        fast.reset(rec.setup)
        for t, (obs, u_prev, u_ref_path, info) in enumerate(rec.steps):
            fast.u_prev = u_prev
            u, finfo = fast.act(obs)
            report.steps += 1
            where = f"{label} robot {i} step {t}"
            if finfo.fallback != info.fallback:
                report.differences.append(
                    f"{where}: stage {finfo.fallback.name} (fast) != {info.fallback.name} "
                    f"(reference), |du| {np.abs(u - u_ref_path).max():.2e}")
                continue
            if info.extras["qp_solver_failures"]:
                continue  # the reference's back-end failed: its exact answer stood in
            report.compared += 1
            du = float(np.abs(u - u_ref_path).max())
            report.max_du = max(report.max_du, du)
            if du > TOL:
                report.differences.append(f"{where}: |du| {du:.2e} > {TOL:g} "
                                          f"(stage {info.fallback.name})")
    fast_roll = simulate(scen, [make_controller(kind, runtime="fast") for _ in scen.agents])
    want, got = _outcome(ref_roll), _outcome(fast_roll)
    if want[0] != got[0] or (want[1] is None) != (got[1] is None) or (
            want[1] is not None and abs(want[1] - got[1]) > 1e-9):
        report.differences.append(f"{label}: outcome/makespan {got} (fast) != {want} "
                                  f"(reference)")


def _episodes(names: list[str], per_suite: int | None) -> list[tuple[str, Scenario]]:
    out: list[tuple[str, Scenario]] = []
    for name in names:
        if name in ("doorway-28", "intersection-9"):
            configs = get_suite(name)
            out += [(f"{name}/{label}", scen) for label, scen in configs[:per_suite]]
        else:
            out.append((name, get_scenario(name)))
    return out


def _check(kind: str, episodes: list[tuple[str, Scenario]], solver: str = "piqp") -> Agreement:
    report = Agreement()
    for label, scen in episodes:
        agree(label, scen, kind, report, solver)
    print(f"\n{kind} against the reference with {solver}: {len(episodes)} episodes, "
          f"{report.steps} robot-steps, {report.compared} compared (reference back-end "
          f"succeeded), max |du| {report.max_du:.2e}, "
          f"{len(report.differences)} differences")
    assert not report.differences, "\n".join(report.differences)
    assert report.compared > 0.9 * report.steps
    return report


def test_fast_agrees_with_reference_on_a_few_episodes() -> None:
    """With ``doorway3`` #2 of seed 0, where a robot parked at its goal makes way."""
    _check("livenet", [*_episodes(["doorway-28", "intersection-4"], per_suite=2),
                       ("doorway3 #2", sample("doorway3", 0, 2))])


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["piqp", "exact"])
@pytest.mark.parametrize("kind", ["livenet", "barriernet"])
def test_fast_agrees_with_reference_everywhere(kind: str, solver: str) -> None:
    """Against ``exact`` the difference is the fast path's own (its forward pass's float32
    weights, :mod:`distill.fast.network`): the figure docs/distillation.md quotes."""
    _check(kind, _episodes(["doorway-28", "intersection-9", "doorway-3", "intersection-4"],
                           per_suite=None), solver)


def test_runtime_is_a_plugin_option() -> None:
    assert runtimes("livenet") == ("reference", "fast") == LIVENET.runtimes
    assert runtimes("smg-cbf") == ("reference",)
    assert runtime_options("livenet", "fast") == {"runtime": "fast"}
    assert runtime_options("smg-cbf", "reference") == {}
    assert runtime_options("smg-cbf", "fast", strict=False) == {}
    with pytest.raises(ParamsError, match="--runtime: smg-cbf runs on reference"):
        runtime_options("smg-cbf", "fast")
    with pytest.raises(ParamsError, match="runtime: unknown 'turbo'"):
        make_controller("barriernet", runtime="turbo")
    assert not isinstance(make_controller("livenet"), FastLiveNetController)
    assert make_controller("barriernet", runtime="fast").name == "barriernet"
    with pytest.raises(RuntimeError, match="act\\(\\) before reset\\(\\)"):
        make_controller("livenet", runtime="fast").act(Observation(np.zeros(4), np.zeros((0, 5))))


def test_cli_runtime_option(tmp_path: Path) -> None:
    """``--runtime`` on run, table and suite (the commands of docs/distillation.md, quick: one
    scene, whose desired paths the run computes once for the table too; a suite would compute
    each configuration's)."""
    res = smg("run", "doorway", "--controller", "livenet", "--runtime", "fast", "--out",
              str(tmp_path / "run"))
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["success"]
    res = smg("table", "--scenario", "doorway", "--controllers", "livenet,barriernet", "--runs",
              "1", "--no-oracle", "--runtime", "fast", "--out", str(tmp_path / "table"))
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "table" / "table.json").read_text())["rows"]
    assert {r["controller"]: r["successes"] for r in rows} == {"livenet": 1, "barriernet": 1}
    for args, message in ((["run", "doorway", "--runtime", "fast"], "mpc-cbf runs on reference"),
                          (["table", "--controllers", "smg-cbf", "--runtime", "fast"],
                           "none of smg-cbf runs on 'fast'"),
                          (["suite", "doorway-28", "--controller", "livenet", "--runtime", "x"],
                           "livenet runs on reference, fast, not 'x'")):
        res = smg(*args)
        assert res.exit_code == 2 and message in res.output, res.output


def test_bench_distilled_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    res = smg("bench", "distilled", "--scenarios", "doorway", "--backends", "fatrop",
              "--repeats", "1", "--batch", "1,2", "--json", str(out))
    assert res.exit_code == 0, res.output
    figures = json.loads(out.read_text())["doorway"]
    for key in ("expert_ms", "reference_ms", "fast_ms", "ratio_fast", "ratio_reference"):
        assert figures[key] > 0, key
    assert figures["ratio_fast"] == pytest.approx(figures["expert_ms"] / figures["fast_ms"])
    assert set(figures["batched_steps_per_s"]) == {"1", "2"}
    assert set(figures["outcomes"].values()) == {"success"}
    res = smg("bench", "distilled", "--batch", "0")
    assert res.exit_code == 2 and "--batch" in res.output


def test_python_m_distill_fast_readies_the_kernels() -> None:
    res = subprocess.run([sys.executable, "-m", "distill.fast"], capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("fast path ready: kernels ")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["livenet", "barriernet"])
def test_validation_outcomes_agree(kind: str) -> None:
    """The closed-loop validation (batched, fast path) counts what the reference path counts
    with the same (exact) QP solver, episode by episode, on the shipped models. Against PIQP's
    1e-6 tolerance a borderline episode can go either way (BarrierNet's doorway3-s99-00034
    succeeds with PIQP and Clarabel and deadlocks with the exact solver on both paths), which
    is the back-end's difference, not the fast path's."""
    from distill.fast.batch import simulate_many
    from distill.figures import validation_perturbations

    perts = validation_perturbations(40)
    fast = [_outcome(r)[0] for r in simulate_many([p.scenario for p in perts], kind=kind)]
    ref = [_outcome(simulate(p.scenario, [make_controller(kind, backend="exact")
                                          for _ in p.scenario.agents]))[0]
           for p in perts]
    print(f"\n{kind} validation: fast {fast.count('success')}/40 solved, reference "
          f"{ref.count('success')}/40")
    assert fast == ref, [(p.label, f, r) for p, f, r in zip(perts, fast, ref, strict=True)
                         if f != r]
