"""The distilled controller at run time: numpy only, the documented fallback, features."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from _distill_models import write_random_model

from distill.export import load_model
from distill.features import FeatureExtractor, FeatureSpec, StepTerms, pad_terms, unpad_terms
from distill.runtime import LiveNetController, Policy
from mpc_smg.control.controllers import Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.control.safety import (
    BrakingInvariant,
    SafetySpec,
    hocbf_rows,
    liveness_rows,
    stage_box,
    stage_keep,
    stage_rows,
)
from mpc_smg.model.barriers import BarrierTerms
from mpc_smg.model.geometry import merge_circle_chains
from mpc_smg.model.liveness import LivenessTerms
from mpc_smg.scenarios import doorway, get_scenario
from mpc_smg.sim import robot_setups, simulate


def test_runtime_imports_and_runs_without_torch(tmp_path: Path) -> None:
    model = write_random_model(tmp_path / "m.npz")
    code = textwrap.dedent(f"""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ImportError("torch is blocked in this test")
                return None
        sys.meta_path.insert(0, Block())
        import numpy as np
        from distill.runtime import LiveNetController, LiveNetParams
        from mpc_smg.scenarios import doorway, get_scenario
        from mpc_smg.sim import simulate
        scen = doorway(duration=4.0)
        ctrls = [LiveNetController(LiveNetParams(model={str(model)!r})) for _ in scen.agents]
        r = simulate(scen, ctrls)
        assert np.all(np.isfinite(r.controls))
        assert "torch" not in sys.modules and "sklearn" not in sys.modules
        print("ok", r.n_steps)
    """)
    root = Path(__file__).resolve().parents[1]
    env = {"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=300, cwd=root)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("ok 20")


def _terms(live_b: float) -> StepTerms:
    ob = BarrierTerms(np.array([0.5]), np.array([0.0]), np.array([0.0]), np.array([[0.0, 1.0]]))
    live = [LivenessTerms(b=live_b, lf=0.0, lg=np.array([0.0, -1.0]), delta=-1.0)]
    return StepTerms(ob, 1, live, [0], (np.array([-0.5, -0.1]), np.array([0.5, 0.1])))


def _always(u: np.ndarray) -> bool:
    return True


def test_the_shield_saturates_an_impossible_row_then_brakes(tmp_path: Path) -> None:
    policy = Policy(load_model(write_random_model(tmp_path / "m.npz")), "piqp")
    z = np.zeros(FeatureSpec().size)
    u_ref, p = policy.outputs(z)
    ok = policy.shield(u_ref, p, _terms(live_b=5.0), _always)
    assert ok.fallback == Fallback.NONE and ok.qp_solves == 1
    # yielding row u_a <= p_slow (b - margin) with b very negative: a < -0.1 is impossible;
    # saturated, the robot brakes as hard as the box allows and keeps yielding
    saturated = policy.shield(u_ref, p, _terms(live_b=-1e3), _always)
    assert saturated.fallback == Fallback.LIVENESS_SATURATED
    assert saturated.status == "liveness saturated"
    assert saturated.u[1] == pytest.approx(-0.1, abs=1e-6)
    # obstacle row -u_a <= lf2 + (p1+p2) lf + p1 p2 b with b << 0: a >= 1 is impossible too;
    # every stage is infeasible (identical QPs are solved once), the robot brakes
    t = _terms(live_b=-1e3)
    t.obstacle = BarrierTerms(np.array([-1e3]), np.array([0.0]), np.array([0.0]),
                              np.array([[0.0, 1.0]]))
    brake = policy.shield(u_ref, p, t, _always)
    assert brake.fallback == Fallback.BRAKE and brake.u.tolist() == [0.0, -0.1]
    assert brake.qp_solves < len(policy.stages)
    assert np.all(np.isfinite(p))


def test_an_answer_that_breaks_the_invariant_goes_to_the_next_stage(tmp_path: Path) -> None:
    """The acceptance test decides, stage by stage: an answer that turns is refused, the turn
    held stage answers."""
    policy = Policy(load_model(write_random_model(tmp_path / "m.npz")), "exact")
    u_ref, p = np.array([0.4, 0.05]), np.array([1.0, 1.0, 1.0, 1.0])
    out = policy.shield(u_ref, p, _terms(live_b=5.0), lambda u: abs(u[0]) < 1e-12)
    assert out.fallback == Fallback.TURN_HELD and out.u[0] == 0.0
    out = policy.shield(u_ref, p, _terms(live_b=5.0), lambda u: False)
    assert out.fallback == Fallback.BRAKE and out.status.startswith("no stage")


def _rigid(obs: Observation, angle: float, shift: np.ndarray) -> Observation:
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    st = obs.state.copy()
    st[:2] = R @ st[:2] + shift
    st[2] += angle
    oth = obs.others.copy()
    oth[:, :2] = oth[:, :2] @ R.T + shift
    oth[:, 2] += angle
    return Observation(st, oth)


def test_features_are_in_the_robots_own_frame() -> None:
    """Rotating and shifting the whole scene (map, path, goal, robots) leaves z unchanged."""
    from dataclasses import replace

    from mpc_smg.model.geometry import Capsules

    scen = doorway()
    setup = robot_setups(scen)[0]
    angle, shift = 0.7, np.array([0.3, -1.2])
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    caps = setup.obstacles
    moved = replace(setup, goal=R @ setup.goal + shift,
                    preferred_path=setup.preferred_path @ R.T + shift,
                    obstacles=Capsules(caps.start @ R.T + shift, caps.end @ R.T + shift,
                                       caps.radius))
    spec = FeatureSpec()
    a, b = (FeatureExtractor(spec, su, BrakingInvariant.from_spec(
        su.radius, merge_circle_chains(su.obstacles), su.dt, su.limits, SafetySpec()))
        for su in (setup, moved))
    obs = Observation(np.array([-0.2, 0.3, -0.3, 0.25]),
                      np.array([[-0.1, -0.35, 0.4, 0.2, 0.1]]))
    za, ta = a(obs, np.array([0.1, -0.02]))
    zb, tb = b(_rigid(obs, angle, shift), np.array([0.1, -0.02]))
    np.testing.assert_allclose(za, zb, atol=1e-9)
    np.testing.assert_allclose(ta.obstacle.b, tb.obstacle.b, atol=1e-9)
    assert len(za) == spec.size == len(spec.names())
    assert len(ta.liveness) == 1  # the paths cross at the door: one conflict
    # padding round trip
    back = unpad_terms(pad_terms(ta, spec).as_dict(), spec)
    np.testing.assert_array_equal(back.obstacle.lglf, ta.obstacle.lglf)
    assert back.live_slots == ta.live_slots and back.n_caps == ta.n_caps


def test_controller_never_returns_outside_the_limits(tmp_path: Path) -> None:
    scen = doorway(duration=6.0)
    model = load_model(write_random_model(tmp_path / "m.npz", seed=3))
    r = simulate(scen, [LiveNetController(model=model) for _ in scen.agents])
    lim = scen.limits
    assert np.all(np.abs(r.controls[..., 0]) <= lim.omega_max + 1e-9)
    assert np.all(np.abs(r.controls[..., 1]) <= lim.a_max + 1e-9)
    assert set(np.unique(r.fallback)) <= set(Fallback) - {Fallback.RELAXED_NLP,
                                                          Fallback.SAFETY_FILTER}


@pytest.mark.parametrize("name", ["doorway-3", "intersection-4"])
def test_shipped_livenet_with_more_robots(name: str) -> None:
    """Issue 5's more-robots scenarios with the shipped model: no collision in either; doorway-3
    solved (intersection-4 ends in a deadlock, see docs/distillation.md)."""
    from distill.runtime import default_model_path
    from mpc_smg.metrics import compute_metrics
    from mpc_smg.scenarios import get_scenario

    if not default_model_path("livenet").is_file():
        pytest.skip("no shipped model in this checkout")
    scen = get_scenario(name)
    m = compute_metrics(simulate(scen, [LiveNetController() for _ in scen.agents]), None)
    assert not m.collision
    assert m.success or name == "intersection-4", m.outcome


def test_shipped_models_drive_the_doorway() -> None:
    from distill.runtime import BarrierNetController, default_model_path
    from mpc_smg.metrics import compute_metrics

    if not default_model_path("livenet").is_file():
        pytest.skip("no shipped model in this checkout")
    scen = doorway()
    m = compute_metrics(simulate(scen, [LiveNetController() for _ in scen.agents]), None)
    assert m.success and not m.collision
    assert BarrierNetController().policy.model.kind == "barriernet"


def test_registry_entry_point(tmp_path: Path) -> None:
    from distill.runtime import BarrierNetParams, LiveNetParams, make_distilled
    from mpc_smg.errors import ParamsError

    path = write_random_model(tmp_path / "b.npz", kind="barriernet")
    ctrl = make_distilled("barriernet", None, backend="fatrop", model=path)
    assert ctrl.name == "barriernet" and ctrl.policy.qp_solver == "piqp"
    ctrl = make_distilled("barriernet", BarrierNetParams(model=str(path), qp_solver="clarabel"))
    assert ctrl.policy.qp_solver == "clarabel"
    with pytest.raises(ParamsError):
        make_distilled("barriernet", LiveNetParams())
    with pytest.raises(ParamsError):
        make_distilled("nope")
    from distill.errors import ModelFileError

    with pytest.raises(ModelFileError, match="a barriernet model, not livenet"):
        make_distilled("livenet", model=path)


def test_table_and_suite_take_a_model_file(tmp_path: Path) -> None:
    """`smg table` / `smg suite` run the given model for the controller of its kind; a model of
    a kind not among the controllers is one error line, exit 2, no folder."""
    import json

    from _cli import smg

    model = write_random_model(tmp_path / "b.npz", kind="barriernet", seed=5)

    def barriernet_row(*extra: str) -> dict[str, object]:
        out = tmp_path / f"table{len(extra)}"
        res = smg("table", "--scenario", "doorway", "--controllers", "livenet,barriernet",
                  "--runs", "1", "--no-oracle", "--out", str(out), *extra)
        assert res.exit_code == 0, res.stderr
        rows = json.loads((out / "table.json").read_text())["rows"]
        return next(r for r in rows if r["controller"] == "barriernet")

    # the random model deadlocks where the shipped one succeeds (fallback steps differ too)
    random_row, shipped_row = barriernet_row("--model", str(model)), barriernet_row()
    assert (random_row["successes"], shipped_row["successes"]) == (0, 1)
    bad = smg("table", "--scenario", "doorway", "--controllers", "livenet", "--runs", "1",
              "--model", str(model), "--out", str(tmp_path / "t2"))
    assert bad.exit_code == 2 and "barriernet model" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "t2").exists()
    bad = smg("suite", "doorway-28", "--controller", "livenet", "--model", str(model),
              "--out", str(tmp_path / "s"))
    assert bad.exit_code == 2 and not (tmp_path / "s").exists()


def test_a_turn_that_blocks_the_braking_line_is_replaced(tmp_path: Path) -> None:
    """Beside a wall: a network that turns the braking line into the wall gets a control from a
    later stage (turn held, or lowest speed) that keeps the braking invariant."""
    scen = doorway()
    ctrl = LiveNetController(model=load_model(write_random_model(tmp_path / "m.npz")))
    ctrl.reset(robot_setups(scen)[0])
    outputs = ctrl.policy.outputs

    def turn_right(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # towards the wall
        _, p = outputs(z)
        return np.array([-0.5, 0.0]), np.full_like(p, 50.0)  # rows that act late

    ctrl.policy.outputs = turn_right  # type: ignore[method-assign]
    # the door's wall: circles of radius 0.1 on x = 1.0 from y = 0.25 up; the robot 0.16 m left
    # of its surface, heading up and 0.2 rad towards it, at 0.3 m/s
    state = np.array([0.64, 0.4, np.pi / 2 - 0.2, 0.3])
    none = np.zeros((0, 5))
    u, info = ctrl.act(Observation(state, none))
    assert not ctrl.invariant.holds_after(state, np.array([-0.5, 0.0]), none)
    assert info.fallback in (Fallback.TURN_HELD, Fallback.SLOWEST)
    assert u[0] == 0.0 or u[1] == pytest.approx(-0.1)  # turn held, or turned at the lowest speed
    assert ctrl.invariant.holds_after(state, u, none)


@pytest.mark.parametrize("omega", [-0.1, 0.1])
def test_a_reckless_network_never_touches_a_wall(tmp_path: Path, omega: float) -> None:
    """A network that always asks for full acceleration and a slow turn, with penalties of ~20 /s
    (HOCBF rows that act late): the braking invariant (box and check) keeps both robots off the
    walls. (Without it the same model drove 0.18 m into a wall.)"""
    from _distill_models import random_arrays

    from distill.export import save_model
    from distill.qp_spec import QpSpec
    from mpc_smg.model.geometry import point_distances

    spec = FeatureSpec()
    arrays = random_arrays(spec, 3, 0)
    arrays["heads.W2"] = np.zeros_like(arrays["heads.W2"])  # constant outputs: the biases
    arrays["heads.b2"] = np.array([omega / 0.5, 1.0, 20.0, 20.0, 20.0, 20.0])
    path = save_model(tmp_path / "reckless.npz", "livenet", arrays, spec, QpSpec(),
                      SafetySpec(), ["ref", "obstacle", "liveness"],
                      {"note": "reckless test model"})
    scen = doorway(duration=12.0)
    r = simulate(scen, [LiveNetController(model=load_model(path)) for _ in scen.agents])
    caps = robot_setups(scen)[0].obstacles
    clear = np.min(point_distances(r.states[..., :2].reshape(-1, 2), caps), axis=1) - 0.1
    assert 0.0 < clear.min() < 0.05  # it does drive up to a wall


class _BrakingLeader:
    """Drives at its start speed, then brakes fully from ``t_brake`` (a scripted robot)."""

    name = "scripted"

    def __init__(self, t_brake: float) -> None:
        self.t_brake, self.t = t_brake, 0.0

    def reset(self, setup: RobotSetup) -> None:
        self.setup = setup

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        self.t += self.setup.dt
        a = -self.setup.limits.a_max if self.t > self.t_brake else 0.0
        return np.array([0.0, a]), StepInfo(Fallback.NONE, "ok", 0, {})


@pytest.mark.parametrize("shield", [True, False])
@pytest.mark.parametrize("t_brake", [0.0, 1.0])
def test_a_reckless_follower_stops_behind_a_braking_leader(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, shield: bool, t_brake: float) -> None:
    """Full throttle 0.3 m behind a leader that brakes: the braking invariant (the leader's
    stopping point, clause 3) stops the follower behind it; with the invariant switched off
    (box uncapped, every answer accepted), it rams the leader (the HOCBF rows, with penalties
    of 20 /s, act too late)."""
    from _distill_models import random_arrays

    from distill.export import save_model
    from distill.qp_spec import QpSpec
    from mpc_smg.scenario import scenario_from_dict

    spec = FeatureSpec()
    arrays = random_arrays(spec, 3, 0)
    arrays["heads.W2"] = np.zeros_like(arrays["heads.W2"])
    arrays["heads.b2"] = np.array([0.0, 1.0, 20.0, 20.0, 20.0, 20.0])
    path = save_model(tmp_path / "reckless.npz", "livenet", arrays, spec, QpSpec(),
                      SafetySpec(), ["ref", "obstacle", "liveness"],
                      {"note": "reckless test model"})
    scen = scenario_from_dict({"name": "queue", "duration": 10.0, "agents": [
        {"start": {"x": 0.0, "y": 0.0, "v": 0.3}, "goal": [4.0, 0.0]},
        {"start": {"x": 0.5, "y": 0.0, "v": 0.3}, "goal": [4.0, 0.5]}]})
    if not shield:
        monkeypatch.setattr(BrakingInvariant, "holds_after", lambda *_, **__: True)
        monkeypatch.setattr(BrakingInvariant, "free_distance", lambda *_: math.inf)
    r = simulate(scen, [LiveNetController(model=load_model(path)), _BrakingLeader(t_brake)],
                 stop_when_done=False)
    gap = np.linalg.norm(r.states[:, 1, :2] - r.states[:, 0, :2], axis=1) - 0.2
    if not shield:
        assert gap.min() < 0.0
        return
    assert gap.min() > 0.0
    assert r.states[-1, 1, 3] == 0.0  # the leader stopped
    stopped = np.nonzero(r.states[:, 0, 3] < 1e-6)[0]
    assert len(stopped) and gap[stopped[0]] < 0.01  # and the follower at its hard margin
    # then, blocked there, it turned on the spot and drove round (turn_first, "Blocked")


class _Recording(LiveNetController):
    """The reference controller, keeping each step's observation and previous control."""

    def reset(self, setup: RobotSetup) -> None:
        super().reset(setup)
        self.steps: list[tuple[Observation, np.ndarray]] = []

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        self.steps.append((obs, self.u_prev))
        return super().act(obs)


@pytest.mark.parametrize("name", ["doorway-3", "intersection-4"])
def test_stage_qps_are_the_padded_stage_rows(name: str) -> None:
    """Every stage's QP of the reference runtime (its liveness rows built one by one in floats)
    is the training layer's construction on padded arrays (``pad_terms``, the rows of
    :mod:`mpc_smg.control.safety.rows`, ``stage_rows``) with the rows of mask 0 and those the
    stage drops removed, to the bit: over the closed loop's steps, with perturbed reference
    inputs and penalties so that saturation and every stage's rows occur."""
    scen = get_scenario(name)
    ctrls = [_Recording() for _ in scen.agents]
    simulate(scen, ctrls)
    rng = np.random.default_rng(0)
    saturated = 0
    for ctrl in ctrls:
        policy, spec, steps = ctrl.policy, ctrl.policy.model.features, ctrl.steps
        ctrl.reset(ctrl.setup)  # the extractor's memory from the start again
        assert ctrl.extractor is not None and steps
        for k, (obs, u_prev) in enumerate(steps):
            z, terms = ctrl.extractor(obs, u_prev)
            u_ref, p = policy.outputs(z)
            u_ref, p = u_ref + rng.normal(0.0, 0.3, 2), p * 10.0 ** rng.uniform(-1.0, 3.0, p.shape)
            pad = pad_terms(terms, spec)
            G_o, h_o = hocbf_rows(pad.obs_b, pad.obs_lf, pad.obs_lf2, pad.obs_lglf, p[0], p[1])
            G_l, h_l = liveness_rows(pad.live_b, pad.live_lf, pad.live_lg, pad.live_delta, p[2],
                                     p[3], policy.qp.liveness_margin)
            for stage in policy.stages:
                lb, ub = stage_box(stage.box, pad.lb, pad.ub, np)
                G_s, h_s = stage_rows(stage, G_l, h_l, pad.live_delta, pad.live_mask, lb, ub)
                keep = stage_keep(stage, pad.live_delta, pad.live_mask) > 0
                got = policy.stage_qp(stage, u_ref, p, terms)
                where = f"{name} step {k} stage {stage.name}"
                kept = pad.obs_mask > 0
                assert np.array_equal(got.G, np.concatenate([G_o[kept], G_s[keep]])), where
                assert np.array_equal(got.h, np.concatenate([h_o[kept], h_s[keep]])), where
                assert np.array_equal(got.lb, lb) and np.array_equal(got.ub, ub), where
                saturated += int(np.any(h_s[keep] != h_l[keep]))
    assert saturated > 20  # the saturation was exercised
