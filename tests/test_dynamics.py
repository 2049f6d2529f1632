"""The unicycle step and the control clipping that keeps every applied input admissible.

The simulator and the optimisers use the numpy and CasADi forms of one step; if they drifted, a
plan that is safe in prediction would not be safe in simulation. The clipping is the last line of
defence before the dynamics: whatever a controller returns (out of range, NaN, inf), the applied
control respects the actuator box and keeps the next speed in ``[0, v_max]``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_smg.model.dynamics import (
    NU,
    NX,
    braking_control,
    clip_control,
    euler_step,
    euler_step_casadi,
)

SPEED_ROUNDING = 1e-15
"""m/s; ``v + dt * (-v / dt)`` is not exactly 0 in floating point (e.g. -1.7e-18 for
``v = 0.0144957988..., dt = 0.2``), so the one-step speed bounds hold up to rounding."""


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-4, 4, n),
                     rng.uniform(0, 0.5, n)], axis=1)


def _random_controls(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-1, 1, n), rng.uniform(-0.3, 0.3, n)], axis=1)


def test_numpy_and_casadi_steps_agree() -> None:
    x, u, dt = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("dt")
    step = ca.Function("step", [x, u, dt], [euler_step_casadi(x, u, dt)])
    step_fixed = ca.Function("step_fixed", [x, u], [euler_step_casadi(x, u, 0.2)])
    rng = np.random.default_rng(0)
    states, controls = _random_states(rng, 300), _random_controls(rng, 300)
    for xs, us in zip(states, controls, strict=True):
        dt_val = rng.uniform(0.01, 0.5)
        want = np.array(step(xs, us, dt_val)).ravel()
        np.testing.assert_allclose(euler_step(xs, us, dt_val), want, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(euler_step(xs, us, 0.2), np.array(step_fixed(xs, us)).ravel(),
                                   rtol=1e-14, atol=1e-14)


def test_step_is_forward_euler_of_the_unicycle() -> None:
    x = np.array([0.5, -1.0, 0.7, 0.25])
    u = np.array([0.3, -0.05])
    dt = 0.2
    want = np.array([0.5 + dt * 0.25 * np.cos(0.7), -1.0 + dt * 0.25 * np.sin(0.7),
                     0.7 + dt * 0.3, 0.25 - dt * 0.05])
    np.testing.assert_allclose(euler_step(x, u, dt), want, rtol=1e-15)


def test_batch_step_equals_row_by_row() -> None:
    rng = np.random.default_rng(1)
    states, controls = _random_states(rng, 64), _random_controls(rng, 64)
    batch = euler_step(states, controls, 0.2)
    assert batch.shape == (64, NX)
    rows = np.array([euler_step(x, u, 0.2) for x, u in zip(states, controls, strict=True)])
    np.testing.assert_array_equal(batch, rows)


@pytest.mark.parametrize("dt", [0.05, 0.2, 0.5])
def test_clip_control_respects_every_limit(dt: float) -> None:
    rng = np.random.default_rng(int(dt * 100))
    for _ in range(2000):
        v_max, a_max = rng.uniform(0.05, 2.0), rng.uniform(0.01, 2.0)
        omega_max = rng.uniform(0.1, 3.0)
        v = rng.choice([0.0, v_max, rng.uniform(0.0, 1e-3), v_max - rng.uniform(0.0, 1e-3),
                        rng.uniform(0.0, v_max)])
        u = rng.uniform(-5.0, 5.0, 2) * rng.choice([1e-3, 1.0, 100.0])
        omega, a = clip_control(u, v, dt, a_max, omega_max, v_max)
        assert abs(omega) <= omega_max and abs(a) <= a_max
        v_next = euler_step(np.array([0.0, 0.0, 0.0, v]), np.array([omega, a]), dt)[3]
        assert -SPEED_ROUNDING <= v_next <= v_max + SPEED_ROUNDING, (u, v, dt, a_max, v_max)


def test_clip_control_leaves_admissible_controls_alone() -> None:
    u = np.array([0.2, -0.05])
    np.testing.assert_array_equal(clip_control(u, 0.15, 0.2, 0.1, 0.5, 0.3), u)


def test_clip_control_stops_at_the_speed_bounds() -> None:
    """Near 0 or v_max the admissible acceleration shrinks so the step lands on the bound."""
    _, a = clip_control(np.array([0.0, -0.1]), 0.01, 0.2, 0.1, 0.5, 0.3)
    np.testing.assert_allclose(0.01 + 0.2 * a, 0.0, atol=SPEED_ROUNDING)
    _, a = clip_control(np.array([0.0, 0.1]), 0.29, 0.2, 0.1, 0.5, 0.3)
    np.testing.assert_allclose(0.29 + 0.2 * a, 0.3, atol=SPEED_ROUNDING)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("index", [0, 1])
def test_non_finite_control_brakes(bad: float, index: int) -> None:
    for v in (0.0, 0.01, 0.15, 0.3):
        u = np.array([0.1, 0.05])
        u[index] = bad
        got = clip_control(u, v, 0.2, 0.1, 0.5, 0.3)
        assert np.all(np.isfinite(got))
        np.testing.assert_array_equal(got, braking_control(v, 0.2, 0.1))


def test_braking_never_reverses() -> None:
    rng = np.random.default_rng(2)
    for _ in range(5000):
        dt, a_max, v = rng.uniform(0.01, 1.0), rng.uniform(0.01, 2.0), rng.uniform(0.0, 2.0)
        omega, a = braking_control(v, dt, a_max)
        assert omega == 0.0 and -a_max <= a <= 0.0
        assert v + dt * a >= -SPEED_ROUNDING
        assert v + dt * a <= max(0.0, v - a_max * dt) + SPEED_ROUNDING  # as hard as allowed
    np.testing.assert_array_equal(braking_control(0.0, 0.2, 0.1), [0.0, 0.0])
    np.testing.assert_array_equal(braking_control(-0.1, 0.2, 0.1), [0.0, 0.0])
