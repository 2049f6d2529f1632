"""The baselines: MACBF's losses and refinement, PIC's permutation-invariant critic, ORCA against
a hand-solved case, the input limits of every baseline, the simulator's contacts, the commands."""

from __future__ import annotations

import ast
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from _cli import smg

from baselines.macbf import MacbfController, MacbfSettings, dangerous_pairs, next_neighbours
from baselines.macbf_train import MacbfNets, macbf_losses
from baselines.mlp import MLP
from baselines.modelfile import default_model_path, load_model, mlp_arrays, save_model
from baselines.orca import OrcaController, OrcaParams, capsule_polygon
from baselines.pic_train import PicCritic
from mpc_smg.control.controllers import make_controller
from mpc_smg.control.controllers.base import Observation
from mpc_smg.env import OWN_SIZE, PAIR_SIZE, SLOT_SIZE, ObservationSpec, Observer
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import scenario_from_dict
from mpc_smg.scenarios import get_scenario
from mpc_smg.sim import robot_setups, simulate

ROOT = Path(__file__).resolve().parents[1]
SPEC = ObservationSpec()


def _head_on(v: float = 0.2, gap: float = 1.0, radius: float = 0.1):
    """Two robots on the x axis facing each other, goals far behind the other."""
    return scenario_from_dict({"name": "head-on", "duration": 4.0, "agents": [
        {"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": v}, "goal": [3.0, 0.0],
         "radius": radius},
        {"start": {"x": gap, "y": 0.0, "theta": math.pi, "v": v}, "goal": [-2.0, 0.0],
         "radius": radius}]})


def _random_layers(rng, sizes):
    return [(rng.normal(0, 0.3, (a, b)), rng.normal(0, 0.1, b))
            for a, b in itertools.pairwise(sizes)]


def _random_model(path: Path, kind: str, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    if kind == "macbf":
        arrays = {**mlp_arrays("cbf", _random_layers(rng, [PAIR_SIZE, 16, 1])),
                  **mlp_arrays("phi", _random_layers(rng, [SLOT_SIZE, 16, 8])),
                  **mlp_arrays("head", _random_layers(rng, [8 + OWN_SIZE + 2, 16, 2]))}
        settings = {"macbf": MacbfSettings().to_json()}
    else:
        arrays = mlp_arrays("actor", _random_layers(rng, [SPEC.size, 16, 2]))
        settings = {}
    return save_model(path, kind, SPEC, settings, arrays)


# ---------------------------------------------------------------------------------------------
# MACBF


def _batch(gaps: list[float], dang: list[bool]) -> dict[str, torch.Tensor]:
    """One robot at rest facing +x, one neighbour slot per gap, nothing moving."""
    B = len(gaps)
    f32 = {"dtype": torch.float32}
    rel = torch.tensor([[g + 0.2, 0.0] for g in gaps], **f32)[:, None, :]
    return {"own": torch.zeros(B, OWN_SIZE), "slots": torch.zeros(B, 1, SLOT_SIZE),
            "u_nom": torch.zeros(B, 2), "theta": torch.zeros(B), "v": torch.zeros(B),
            "rel": rel, "vel": torch.zeros(B, 1, 2), "gap": torch.tensor(gaps, **f32)[:, None],
            "mask": torch.ones(B, 1), "dang": torch.tensor(dang)[:, None], "rel1": rel.clone(),
            "gap1": torch.tensor(gaps, **f32)[:, None], "nb": -torch.ones(B, 1, dtype=torch.long)}


@pytest.mark.parametrize("h", [0.5, -0.5])
def test_macbf_losses_on_hand_made_safe_and_unsafe_pairs(h):
    """With the CBF network held at a constant ``h``: a safe pair costs ``relu(-h)``, an unsafe
    one ``relu(h + eps)``; a constant ``h`` changes by 0, so the derivative condition
    ``0 + dt alpha h >= 0`` holds iff ``h >= 0``."""
    nets = MacbfNets()
    with torch.no_grad():
        last = nets.cbf[-1]
        last.weight.zero_()
        last.bias.fill_(h)
    settings, dt = MacbfSettings(), 0.2
    batch = _batch([0.8, -0.05], [False, True])  # a far pair (safe), one in contact (unsafe)
    _, parts = macbf_losses(nets, batch, settings, dt, torch.tensor([0.5, 0.1]), 0.3, 1.0)
    deriv = dt * settings.alpha * h
    assert parts["safe"] == pytest.approx(max(-h, 0.0), rel=1e-4, abs=1e-6)
    assert parts["dang"] == pytest.approx(max(h + 1e-3, 0.0), rel=1e-4, abs=1e-6)
    assert parts["safe_deriv"] == pytest.approx(max(-deriv, 0.0), rel=1e-4, abs=1e-6)
    assert parts["dang_deriv"] == pytest.approx(max(-deriv + 1e-3, 0.0), rel=1e-4, abs=1e-6)
    assert parts["acc_safe"] == pytest.approx(float(h >= 0), abs=1e-4)
    assert parts["acc_dang"] == pytest.approx(float(h < 0), abs=1e-4)


def test_dangerous_pairs_are_contact_or_contact_within_the_time_to_collision():
    setup = robot_setups(_head_on(v=0.2, gap=1.0))[0]
    ob = Observer(SPEC, setup)
    state = np.array([0.0, 0.0, 0.0, 0.2])

    def dang(x: float, v_other: float) -> bool:
        others = np.array([[x, 0.0, math.pi, v_other, 0.1]])
        return bool(dangerous_pairs(ob.neighbours(state[:2], others), state, 2.0)[0])

    assert dang(0.15, 0.0)      # in contact now
    assert dang(0.9, 0.2)       # closing at 0.4 m/s: 0.7 m of gap in 1.75 s < 2 s
    assert not dang(0.99, 0.0)  # closing at 0.2 m/s: 0.79 m in 3.95 s
    assert not dang(0.5, -0.3)  # moving apart faster than we follow


def test_mlp_input_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    net = MLP(_random_layers(rng, [5, 12, 7, 1]))
    x = rng.normal(size=(4, 5))
    _, g = net.value_and_grad(x)
    eps = 1e-6
    for k in range(5):
        d = np.zeros(5)
        d[k] = eps
        fd = (net(x + d)[:, 0] - net(x - d)[:, 0]) / (2 * eps)
        np.testing.assert_allclose(g[:, k], fd, rtol=1e-5, atol=1e-8)


def _with_cbf(tmp_path: Path, W: np.ndarray, b: np.ndarray) -> MacbfController:
    """A MACBF controller whose CBF network is the linear map ``h = f W + b``."""
    path = _random_model(tmp_path / "m.npz", "macbf")
    model = load_model(path, "macbf")
    arrays = {k: v for k, v in model.arrays.items() if not k.startswith("cbf.")}
    arrays.update(mlp_arrays("cbf", [(W, b)]))
    save_model(path, "macbf", model.spec, model.settings, arrays)
    return MacbfController(load_model(path, "macbf"))


def test_macbf_refinement_removes_a_derivative_violation(tmp_path):
    """``h = 10 (vel_x - v) / v_max`` towards a neighbour at rest: ``h(x') >= (1 - dt alpha)
    h(x)`` reads ``v' <= 0.8 v``, i.e. ``a <= -v`` (dt 0.2, alpha 1). From full thrust at
    ``v = 0.05`` the refinement must brake to ``a <= -0.05`` (``z_a <= -0.5``), turning not."""
    W = np.zeros((PAIR_SIZE, 1))
    W[2, 0] = 10.0
    ctrl = _with_cbf(tmp_path, W, np.zeros(1))
    ctrl.reset(robot_setups(_head_on(v=0.05, gap=0.6))[0])
    state = np.array([0.0, 0.0, 0.0, 0.05])
    others = np.array([[0.6, 0.0, math.pi, 0.0, 0.1]])
    nb = ctrl.observer.neighbours(state[:2], others)
    z, steps, left = ctrl.refine(state, nb, next_neighbours(ctrl.observer, state, others, nb),
                                 np.array([0.0, 1.0]))
    assert steps > 0 and left == 0
    assert z[1] <= -0.5 + 1e-9 and z[0] == 0.0


def test_macbf_refinement_reports_what_it_cannot_fix(tmp_path):
    """``h`` depending on the gap only, which no control changes within one step: a violation
    is left and recorded, and the control stays within the limits."""
    W = np.zeros((PAIR_SIZE, 1))
    W[4, 0] = 1.0
    ctrl = _with_cbf(tmp_path, W, np.array([-0.5]))
    scen = _head_on(v=0.3, gap=0.5)
    ctrl.reset(robot_setups(scen)[0])
    u, info = ctrl.act(Observation(np.array([0.0, 0.0, 0.0, 0.3]),
                                   np.array([[0.5, 0.0, math.pi, 0.3, 0.1]])))
    assert info.solver_status == "cbf-violated" and info.extras["cbf_violations"] == 1
    assert info.extras["refine_steps"] == MacbfSettings().refine_loops
    assert abs(u[0]) <= 0.5 and abs(u[1]) <= 0.1


# ---------------------------------------------------------------------------------------------
# PIC


@pytest.mark.parametrize("pool", ["max", "mean"])
def test_pic_critic_is_invariant_to_a_permutation_of_the_agents(pool):
    torch.manual_seed(0)
    critic = PicCritic(obs_size=7, hidden=32, pool=pool)
    obs, act = torch.randn(5, 4, 7), torch.randn(5, 4, 2)
    q = critic(obs, act)
    for perm in ([1, 0, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]):
        torch.testing.assert_close(critic(obs[:, perm], act[:, perm]), q)
    # and it is not blind to who does what: swapping one agent's action changes Q
    act2 = act.clone()
    act2[:, 0] = act[:, 0] + 1.0
    assert not torch.allclose(critic(obs, act2), q)


# ---------------------------------------------------------------------------------------------
# ORCA


def test_orca_velocity_against_a_hand_solved_head_on_case():
    """Radii 0.25 + 0.25 at 1 m, closing at 0.4 m/s, horizon 2 s: the relative velocity lies in
    the truncated cone's cut-off disc (centre (0.5, 0), radius 0.25) at 0.1 from its centre, so
    u = (-0.15, 0) and each robot takes half: v_A = 0.2 - 0.075 = 0.125 m/s, straight on."""
    scen = _head_on(v=0.2, gap=1.0, radius=0.25)
    ctrl = OrcaController(OrcaParams(time_horizon=2.0, neighbor_distance=1.5))
    ctrl.reset(robot_setups(scen)[0])
    u, info = ctrl.act(Observation(np.array([0.0, 0.0, 0.0, 0.2]),
                                   np.array([[1.0, 0.0, math.pi, 0.2, 0.25]])))
    assert info.extras["orca_speed"] == pytest.approx(0.125, abs=1e-9)
    # heading tracking: no turn, and the speed drops towards 0.125 as fast as allowed
    np.testing.assert_allclose(u, [0.0, -0.1], atol=1e-12)


def test_capsule_polygon_contains_the_capsule_and_runs_counter_clockwise():
    start, end, r = np.array([0.0, 0.0]), np.array([1.0, 0.5]), 0.1
    poly = np.array(capsule_polygon(start, end, r, 8))
    x, y = poly[:, 0], poly[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # counter-clockwise
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        normal = np.array([b[1] - a[1], a[0] - b[0]]) / np.hypot(*(b - a))  # outward
        for t in np.linspace(0, 1, 11):
            core = start + t * (end - start)
            assert (a - core) @ normal >= r - 1e-12
    assert capsule_polygon(start, end, 0.0, 8) == [[0.0, 0.0], [1.0, 0.5]]


# ---------------------------------------------------------------------------------------------
# every baseline


def _controllers(tmp_path: Path):
    return {"macbf": lambda: make_controller("macbf", model=_random_model(
                tmp_path / "macbf.npz", "macbf")),
            "pic": lambda: make_controller("pic", model=_random_model(tmp_path / "pic.npz",
                                                                         "pic")),
            "orca": lambda: make_controller("orca")}


@pytest.mark.parametrize("name", ["macbf", "pic", "orca"])
def test_every_baseline_respects_the_input_limits(tmp_path, name):
    scen = get_scenario("doorway")
    lim, dt = scen.limits, scen.dt
    ctrl = _controllers(tmp_path)[name]()
    ctrl.reset(robot_setups(scen)[0])
    rng = np.random.default_rng(0)
    for _ in range(60):
        state = np.array([rng.uniform(-1, 2), rng.uniform(-0.6, 0.6), rng.uniform(-3, 3),
                          rng.uniform(0, lim.v_max)])
        other = np.array([[*(state[:2] + rng.uniform(-0.4, 0.4, 2)), rng.uniform(-3, 3),
                           rng.uniform(0, lim.v_max), 0.1]])
        u, _ = ctrl.act(Observation(state, other))
        assert np.all(np.isfinite(u))
        assert abs(u[0]) <= lim.omega_max + 1e-12 and abs(u[1]) <= lim.a_max + 1e-12
        assert -1e-12 <= state[3] + dt * u[1] <= lim.v_max + 1e-12


@pytest.mark.parametrize("name", ["macbf", "pic", "orca"])
def test_the_simulator_records_every_contact_of_a_baseline(tmp_path, name):
    """Whatever a baseline does, the episode runs to its end and its contacts are counted."""
    scen = _head_on(v=0.3, gap=0.8)
    make = _controllers(tmp_path)[name]
    rollout = simulate(scen, [make(), make()])
    m = compute_metrics(rollout, None)
    assert np.all(np.isfinite(rollout.states))
    gaps = np.linalg.norm(rollout.states[:, 0, :2] - rollout.states[:, 1, :2], axis=1) - 0.2
    assert m.collision == bool((gaps < 0).any())


@pytest.mark.parametrize("kind", ["macbf", "pic"])
def test_the_shipped_models_load(kind):
    model = load_model(default_model_path(kind), kind)
    assert model.spec == SPEC and model.settings["recipe"]["episodes"] > 0


def test_the_runtime_modules_import_no_torch():
    for name in ("macbf", "pic", "orca", "mlp", "modelfile", "nominal", "plugin", "cli"):
        tree = ast.parse((ROOT / "baselines" / f"{name}.py").read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(m.split(".")[0] == "torch" for m in mods
                           if not (name == "cli" and m == "torch")), (name, mods)


def test_mpc_smg_never_imports_baselines():
    for path in (ROOT / "mpc_smg").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(m.split(".")[0] == "baselines" for m in mods), path


# ---------------------------------------------------------------------------------------------
# commands


def _one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


@pytest.mark.parametrize(("args", "word"), [
    (["baselines", "train", "--only", "ppo"], "--only"),
    (["baselines", "train", "--only", ","], "--only"),
    (["run", "doorway", "--controller", "macbf", "--model", "missing.npz"], "missing.npz"),
    (["run", "doorway", "--controller", "pic", "--model", "WRONG"], "pic"),
])
def test_bad_input_to_the_baselines_is_one_line_and_exit_2(tmp_path, args, word):
    if "WRONG" in args:
        args = [str(_random_model(tmp_path / "m.npz", "macbf")) if a == "WRONG" else a
                for a in args]
    res = smg(*args, "--out", str(tmp_path / "out"))
    assert res.exit_code == 2
    assert word in _one_error_line(res.stderr)
    assert not (tmp_path / "out").exists()


def test_train_command_trains_resumes_and_draws_curves(tmp_path):
    """The docs' `smg baselines train` in a quick form: two tiny trainings, then the same
    command again resumes from the checkpoints and has nothing left to do."""
    args = ["baselines", "train", "--work", str(tmp_path / "w"), "--out", str(tmp_path / "m"),
            "--macbf-episodes", "2", "--pic-episodes", "2"]
    res = smg(*args)
    assert res.exit_code == 0, res.stderr
    for kind in ("macbf", "pic"):
        assert load_model(tmp_path / "m" / f"{kind}.npz", kind).kind == kind
        assert (tmp_path / "w" / f"{kind}_curves.png").stat().st_size > 0
    again = smg(*args)
    assert again.exit_code == 0 and "macbf: 2 episodes" in again.stdout
    before = (tmp_path / "m" / "macbf.npz").stat().st_mtime_ns
    changed = smg(*args[:-1], "3")  # PIC's recipe changed: refused before MACBF resumes
    assert changed.exit_code == 2 and "another recipe" in _one_error_line(changed.stderr)
    assert (tmp_path / "m" / "macbf.npz").stat().st_mtime_ns == before


def test_table_rows_follow_the_paper_then_orca_then_the_oracle():
    from mpc_smg.reports.table import TableRow, in_paper_order

    names = ["oracle", "orca", "livenet", "smg-cbf", "mine", "pic", "barriernet", "macbf",
             "mpc-cbf"]
    none = {"mean": None, "std": None}
    rows = [TableRow("doorway", n, 1, 0, 0, 0, 0, none, none, none, none, 0) for n in names]
    assert [r.controller for r in in_paper_order(rows)] == [
        "mpc-cbf", "macbf", "pic", "barriernet", "smg-cbf", "livenet", "orca", "mine", "oracle"]


def test_run_and_table_take_the_baselines(tmp_path):
    """`smg run` and `smg table` (docs/baselines.md) in a quick form, with the shipped models."""
    for name in ("macbf", "pic", "orca"):
        res = smg("run", "intersection", "--controller", name, "--out", str(tmp_path / name))
        assert res.exit_code == 0, res.stderr
    res = smg("table", "--scenario", "doorway", "--controllers", "macbf,pic,orca", "--runs",
              "1", "--no-oracle", "--out", str(tmp_path / "table"))
    assert res.exit_code == 0, res.stderr
    for name in ("macbf", "pic", "orca"):
        assert f"| {name} |" in res.stdout
