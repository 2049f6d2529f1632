"""The experts' stage rows of :mod:`mpc_smg.control.ocp` for clause 3 of the braking invariant:
the braking line of the planned state clear of a leader's path, against the numpy geometry."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from mpc_smg.control.ocp import NX_AUG, OTHER_FIELDS, WEIGHTS, StageLayout, build_stage_ocp
from mpc_smg.control.safety import BRAKING_LINE_FRACTIONS, HARD_MARGIN
from mpc_smg.model.dynamics import braking_distance, euler_step
from mpc_smg.model.geometry import Capsules, point_distances
from mpc_smg.scenario import Limits

LIMITS = Limits(v_max=0.3, a_max=0.1, omega_max=0.5)
DT, RADIUS = 0.2, 0.1


def test_leader_rows_are_the_barrier_of_the_braking_line_points_against_the_path() -> None:
    n_others, n_obstacles = 2, 1
    layout = StageLayout(n_others, n_obstacles)
    ocp = build_stage_ocp(3, DT, LIMITS, layout)
    n_lines = len(BRAKING_LINE_FRACTIONS)
    width = len(OTHER_FIELDS)
    field = {name: i for i, name in enumerate(OTHER_FIELDS)}
    start = (2 + n_lines) * n_obstacles  # the obstacles' rows come first, then each slot's
    rng = np.random.default_rng(7)
    on_rows = 0
    for case in range(200):
        x = np.concatenate([rng.uniform(-1.0, 1.0, 2), [rng.uniform(-math.pi, math.pi)],
                            [rng.uniform(0.0, 0.3)], np.zeros(NX_AUG - 4)])
        u = np.concatenate([rng.uniform(-0.5, 0.5, 1), rng.uniform(-0.1, 0.1, 1), np.zeros(2)])
        theta = np.zeros(layout.size)
        theta[layout.slices["radius"]] = RADIUS
        theta[layout.slices["weights"]] = 0.5 * np.ones(len(WEIGHTS))
        slots = np.zeros((n_others, width))
        slots[:, field["x"]] = 5.0  # the robot rows themselves are not under test
        slots[:, field["radius"]] = 0.1
        for j in range(n_others):
            a = rng.uniform(-1.5, 1.5, 2)
            b = a if rng.random() < 0.2 else a + rng.uniform(-1.0, 1.0, 2)
            slots[j, field["path_sx"]:field["path_ey"] + 1] = [*a, *b]
            slots[j, field["path_radius"]] = rng.uniform(0.1, 0.2)
            slots[j, field["path_on"]] = float(rng.random() < 0.7)
        theta[layout.slices["others"]] = slots.ravel()
        g = np.asarray(ocp.rows(x, u, theta)).ravel()

        after = euler_step(x[:4], u[:2], DT)  # the planned state, as the simulator steps it
        line = braking_distance(after[3], DT, LIMITS.a_max) * np.array(
            [math.cos(after[2]), math.sin(after[2])])
        points = np.array([after[:2] + f * line for f in BRAKING_LINE_FRACTIONS])
        for j in range(n_others):
            got = g[start + j * (2 + n_lines) + 2: start + (j + 1) * (2 + n_lines)]
            if not slots[j, field["path_on"]]:
                np.testing.assert_array_equal(got, 1.0, err_msg=f"case {case}: off")
                continue
            on_rows += 1
            core = Capsules(slots[j, None, field["path_sx"]:field["path_sy"] + 1],
                            slots[j, None, field["path_ex"]:field["path_ey"] + 1], np.zeros(1))
            reach = RADIUS + slots[j, field["path_radius"]] + HARD_MARGIN
            want = point_distances(points, core)[:, 0] ** 2 - reach**2
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12,
                                       err_msg=f"case {case}: slot {j}")
    assert on_rows > 200


def test_the_heading_term_gives_a_turn_at_rest_a_gradient() -> None:
    """At rest the position terms do not depend on the turn rate (``dp/dtheta = v dt (-sin, cos)``
    is zero at ``v = 0``); the heading term does, and vanishes along the path's direction.
    CasADi's derivative against the closed form ``2 q dt sin(theta + omega dt - phi)``."""
    layout = StageLayout(0, 0)
    ocp = build_stage_ocp(3, DT, LIMITS, layout)
    x, u, th = ca.SX.sym("x", NX_AUG), ca.SX.sym("u", ocp.nu), ca.SX.sym("th", layout.size)
    d_omega = ca.Function("d", [x, u, th], [ca.gradient(ocp.cost(x, u, th), u)[0]])

    def weights(**values: float) -> list[float]:
        return [values.get(name, 0.0) for name in WEIGHTS]

    rng = np.random.default_rng(3)
    for _ in range(50):
        heading, phi, omega = *rng.uniform(-math.pi, math.pi, 2), rng.uniform(-0.5, 0.5)
        theta = np.zeros(layout.size)
        theta[layout.slices["ref"]] = [*rng.normal(size=2), 0.0, math.cos(phi), math.sin(phi)]
        rest = np.array([0.3, -0.2, heading, 0.0, 0.0, 0.0, 0.0])
        u0 = np.array([omega, 0.0, 0.0, 0.0])
        theta[layout.slices["weights"]] = weights(q_heading=0.7)
        want = 2.0 * 0.7 * DT * math.sin(heading + omega * DT - phi)
        assert float(d_omega(rest, u0, theta)) == pytest.approx(want, abs=1e-12)
        theta[layout.slices["weights"]] = weights(q_position=1.0, q_terminal=1.0, q_speed=1.0)
        assert float(d_omega(rest, u0, theta)) == 0.0
