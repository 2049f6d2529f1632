"""Closed-form barrier terms against CasADi's symbolic derivatives, written here from scratch.

The reference never calls :mod:`mpc_smg.model.barriers`: it builds the joint state ``z`` (robot
``i``, plus the other robot when it moves), writes ``b(z)`` directly (segments: the clamped closest
point with ``fmin``/``fmax``), and differentiates along the drift ``f`` and the input matrix ``g``
with ``ca.jacobian``. A wrong sign, a missing tangent term or the paper's ``cos(theta_i +
theta_j)`` would all show up as a mismatch here.
"""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np
import pytest

from mpc_smg.control.safety import hocbf_rows
from mpc_smg.model.barriers import (
    BarrierTerms,
    capsule_barrier,
    casadi_ops,
    disc_barrier,
    obstacle_barrier_terms,
)
from mpc_smg.model.geometry import Capsules, merge_circle_chains, point_distances

N_STATES = 300
RTOL = 1e-9
ATOL = 1e-9
END_MARGIN = 1e-6
"""m; states whose closest point is this close to a segment end sit on the kink and are skipped."""
ROBOT_RADIUS = 0.1


def _lie_terms(b: ca.SX, z: ca.SX, f: ca.SX, g: ca.SX) -> list[ca.SX]:
    """``[b, L_f b, L_f^2 b, L_g L_f b]`` by plain Jacobian-vector products."""
    lf = ca.jacobian(b, z) @ f
    jac_lf = ca.jacobian(lf, z)
    return [b, lf, jac_lf @ f, jac_lf @ g]


def _unicycle_drift(z: ca.SX) -> ca.SX:
    """Drift of one unicycle ``(x, y, theta, v)``: heading and speed held constant."""
    return ca.vertcat(z[3] * ca.cos(z[2]), z[3] * ca.sin(z[2]), 0, 0)


def _input_matrix(n_state: int) -> ca.DM:
    """``g``: robot ``i``'s ``(omega, a)`` drive its theta and v; nothing drives robot ``j``."""
    g = ca.DM.zeros(n_state, 2)
    g[2, 0] = 1.0
    g[3, 1] = 1.0
    return g


@cache
def _capsule_reference() -> ca.Function:
    """Robot ``i`` against a static capsule ``[s, e]`` of radius sum ``R`` (``s != e``)."""
    z = ca.SX.sym("z", 4)
    s = ca.SX.sym("s", 2)
    e = ca.SX.sym("e", 2)
    radius_sum = ca.SX.sym("R")
    p = z[:2]
    seg = e - s
    tau = ca.fmin(ca.fmax(ca.dot(p - s, seg) / ca.dot(seg, seg), 0.0), 1.0)
    d = p - (s + tau * seg)
    b = ca.dot(d, d) - radius_sum**2
    return ca.Function("capsule_ref", [z, s, e, radius_sum],
                       _lie_terms(b, z, _unicycle_drift(z), _input_matrix(4)))


@cache
def _circle_reference() -> ca.Function:
    """Robot ``i`` against a static circle at ``c`` of radius sum ``R``."""
    z = ca.SX.sym("z", 4)
    c = ca.SX.sym("c", 2)
    radius_sum = ca.SX.sym("R")
    d = z[:2] - c
    b = ca.dot(d, d) - radius_sum**2
    return ca.Function("circle_ref", [z, c, radius_sum],
                       _lie_terms(b, z, _unicycle_drift(z), _input_matrix(4)))


@cache
def _robot_reference() -> ca.Function:
    """Robot ``i`` against robot ``j`` moving at constant velocity: joint state of 8."""
    z = ca.SX.sym("z", 8)
    radius_sum = ca.SX.sym("R")
    d = z[0:2] - z[4:6]
    b = ca.dot(d, d) - radius_sum**2
    f = ca.vertcat(_unicycle_drift(z[0:4]), _unicycle_drift(z[4:8]))
    return ca.Function("robot_ref", [z, radius_sum], _lie_terms(b, z, f, _input_matrix(8)))


def _evaluate(fn: ca.Function, *args: object) -> tuple[float, float, float, np.ndarray]:
    b, lf, lf2, lglf = fn(*args)
    return float(b), float(lf), float(lf2), np.array(lglf, dtype=float).reshape(2)


def _assert_row(terms: BarrierTerms, k: int, ref: tuple[float, float, float, np.ndarray],
                label: str) -> None:
    b, lf, lf2, lglf = ref
    for name, got, want in (("b", terms.b[k], b), ("L_f b", terms.lf[k], lf),
                            ("L_f^2 b", terms.lf2[k], lf2)):
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL, err_msg=f"{label}: {name}")
    np.testing.assert_allclose(terms.lglf[k], lglf, rtol=RTOL, atol=ATOL,
                               err_msg=f"{label}: L_g L_f b")


def _random_state(rng: np.random.Generator, box: float = 2.0) -> np.ndarray:
    return np.array([rng.uniform(-box, box), rng.uniform(-box, box),
                     rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 0.5)])


def _segment_parameter(p: np.ndarray, s: np.ndarray, e: np.ndarray) -> float:
    seg = e - s
    return float(np.dot(p - s, seg) / np.dot(seg, seg))


def _random_segment(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    s = rng.uniform(-1.0, 1.0, 2)
    angle = rng.uniform(-np.pi, np.pi)
    return s, s + rng.uniform(0.3, 1.5) * np.array([np.cos(angle), np.sin(angle)])


def _state_near_segment(rng: np.random.Generator, s: np.ndarray, e: np.ndarray,
                        where: str) -> np.ndarray:
    """A state whose closest point on ``[s, e]`` lies in the interior or beyond an end."""
    seg = e - s
    normal = np.array([-seg[1], seg[0]]) / np.linalg.norm(seg)
    if where == "interior":
        tau = rng.uniform(0.02, 0.98)
    else:
        tau = rng.uniform(-1.0, -0.02) if rng.random() < 0.5 else rng.uniform(1.02, 2.0)
    offset = rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 1.0)
    state = _random_state(rng)
    state[:2] = s + tau * seg + offset * normal
    return state


# Closed-form terms against the symbolic reference ----------------------------------------------


def test_circles_match_symbolic_derivatives() -> None:
    rng = np.random.default_rng(0)
    ref = _circle_reference()
    checked = 0
    for _ in range(N_STATES):
        state = _random_state(rng)
        centres = rng.uniform(-2.0, 2.0, (3, 2))
        radii = rng.uniform(0.05, 0.3, 3)
        caps = Capsules(centres, centres.copy(), radii)
        terms = obstacle_barrier_terms(state, ROBOT_RADIUS, caps)
        for k in range(3):
            if np.linalg.norm(state[:2] - centres[k]) <= ROBOT_RADIUS + radii[k]:
                continue  # overlapping
            _assert_row(terms, k, _evaluate(ref, state, centres[k], ROBOT_RADIUS + radii[k]),
                        f"circle {k}, state {state}")
            checked += 1
    assert checked > 2 * N_STATES


@pytest.mark.parametrize("where", ["interior", "end"])
def test_walls_match_symbolic_derivatives(where: str) -> None:
    """Zero-radius segments, closest point strictly inside (sliding) or at an end (pivoting)."""
    rng = np.random.default_rng(1 if where == "interior" else 2)
    ref = _capsule_reference()
    checked = 0
    for _ in range(N_STATES):
        s, e = _random_segment(rng)
        state = _state_near_segment(rng, s, e, where)
        tau = _segment_parameter(state[:2], s, e)
        length = np.linalg.norm(e - s)
        if min(abs(tau), abs(tau - 1.0)) * length < END_MARGIN:
            continue  # on the kink between sliding and pivoting
        assert (0.0 < tau < 1.0) == (where == "interior")
        caps = Capsules(s[None], e[None], np.zeros(1))
        terms = obstacle_barrier_terms(state, ROBOT_RADIUS, caps)
        _assert_row(terms, 0, _evaluate(ref, state, s, e, ROBOT_RADIUS),
                    f"wall {s}->{e} ({where}), state {state}")
        checked += 1
    assert checked > 0.9 * N_STATES


def test_random_capsules_match_symbolic_derivatives() -> None:
    """Capsules of positive radius, several per call, states anywhere in the plane."""
    rng = np.random.default_rng(3)
    ref = _capsule_reference()
    interior = ends = 0
    for _ in range(N_STATES):
        state = _random_state(rng)
        segs = [_random_segment(rng) for _ in range(3)]
        starts = np.array([s for s, _ in segs])
        ends_ = np.array([e for _, e in segs])
        radii = rng.uniform(0.02, 0.3, 3)
        terms = obstacle_barrier_terms(state, ROBOT_RADIUS, Capsules(starts, ends_, radii))
        for k in range(3):
            s, e = starts[k], ends_[k]
            tau = _segment_parameter(state[:2], s, e)
            closest = s + np.clip(tau, 0.0, 1.0) * (e - s)
            inside = 0.0 < tau < 1.0
            to_end = min(np.linalg.norm(closest - s), np.linalg.norm(closest - e))
            if inside and to_end < END_MARGIN:
                continue  # on the kink between sliding and pivoting
            if np.linalg.norm(state[:2] - closest) <= ROBOT_RADIUS + radii[k]:
                continue  # overlapping
            _assert_row(terms, k, _evaluate(ref, state, s, e, ROBOT_RADIUS + radii[k]),
                        f"capsule {k}, state {state}")
            interior += inside
            ends += not inside
    assert interior > 100 and ends > 100


def test_moving_robots_match_symbolic_derivatives() -> None:
    rng = np.random.default_rng(4)
    ref = _robot_reference()
    checked = 0
    for _ in range(N_STATES):
        state = _random_state(rng)
        others = np.array([[*_random_state(rng), rng.uniform(0.05, 0.3)] for _ in range(3)])
        terms = obstacle_barrier_terms(state, ROBOT_RADIUS, Capsules.empty(), others)
        for k, other in enumerate(others):
            radius_sum = ROBOT_RADIUS + other[4]
            if np.linalg.norm(state[:2] - other[:2]) <= radius_sum:
                continue  # overlapping
            z = np.concatenate([state, other[:4]])
            _assert_row(terms, k, _evaluate(ref, z, radius_sum), f"robot {k}, z {z}")
            checked += 1
    assert checked > 2 * N_STATES


def test_rows_are_capsules_first_then_robots() -> None:
    rng = np.random.default_rng(5)
    state = np.array([0.0, 0.0, 0.4, 0.2])
    caps = Capsules(np.array([[1.0, 1.0], [-1.0, 0.5]]), np.array([[1.0, 1.0], [-1.0, 1.5]]),
                    np.array([0.1, 0.0]))
    others = np.array([[0.8, -0.6, 2.0, 0.25, 0.1]])
    terms = obstacle_barrier_terms(state, ROBOT_RADIUS, caps, others)
    assert len(terms) == 3 and terms.lglf.shape == (3, 2)
    _assert_row(terms, 0, _evaluate(_circle_reference(), state, caps.start[0], 0.2), "circle")
    _assert_row(terms, 1, _evaluate(_capsule_reference(), state, caps.start[1], caps.end[1],
                                    0.1), "wall")
    _assert_row(terms, 2, _evaluate(_robot_reference(), np.concatenate([state, others[0, :4]]),
                                    0.2), "robot")
    empty = obstacle_barrier_terms(_random_state(rng), ROBOT_RADIUS, Capsules.empty())
    assert len(empty) == 0 and empty.lglf.shape == (0, 2)


# The CasADi barrier and the HOCBF rows ----------------------------------------------------------


def test_capsule_barrier_casadi_equals_numpy_value() -> None:
    """The one barrier definition evaluated symbolically (the optimisers' form) gives the numpy
    terms' ``b`` for circles (start == end), walls and capsules, and in plain floats too."""
    p, s, e, r = ca.SX.sym("p", 2), ca.SX.sym("s", 2), ca.SX.sym("e", 2), ca.SX.sym("r")
    fn = ca.Function("b", [p, s, e, r], [capsule_barrier(p, s, e, r, casadi_ops())])
    q = ca.SX.sym("q", 2)
    fn_robot = ca.Function("b_robot", [p, q, r], [disc_barrier(p, q, r)])
    rng = np.random.default_rng(6)
    for kind in ("circle", "wall", "capsule"):
        for _ in range(N_STATES):
            state = _random_state(rng)
            s_, e_ = _random_segment(rng)
            if kind == "circle":
                e_ = s_.copy()
            radius = 0.0 if kind == "wall" else rng.uniform(0.05, 0.3)
            caps = Capsules(s_[None], e_[None], np.array([radius]))
            want = obstacle_barrier_terms(state, ROBOT_RADIUS, caps).b[0]
            got = float(fn(state[:2], s_, e_, ROBOT_RADIUS + radius))
            np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL, err_msg=kind)
            floats = capsule_barrier(state[:2].tolist(), s_.tolist(), e_.tolist(),
                                     ROBOT_RADIUS + radius)
            np.testing.assert_allclose(floats, want, rtol=RTOL, atol=ATOL, err_msg=kind)
    for _ in range(N_STATES):
        state, other = _random_state(rng), _random_state(rng)
        want = obstacle_barrier_terms(state, ROBOT_RADIUS, Capsules.empty(),
                                      np.array([[*other, 0.15]])).b[0]
        got = float(fn_robot(state[:2], other[:2], ROBOT_RADIUS + 0.15))
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


def test_hocbf_rows_sign_convention() -> None:
    """``G u <= h`` is exactly ``L_f^2 b + L_g L_f b . u + (p1 + p2) L_f b + p1 p2 b >= 0``."""
    rng = np.random.default_rng(7)
    m = 50
    terms = BarrierTerms(b=rng.uniform(0, 2, m), lf=rng.normal(size=m), lf2=rng.uniform(0, 1, m),
                         lglf=rng.normal(size=(m, 2)))
    p1, p2 = rng.uniform(0.1, 3.0, m), rng.uniform(0.1, 3.0, m)
    G, h = hocbf_rows(terms.b, terms.lf, terms.lf2, terms.lglf, p1, p2)
    np.testing.assert_array_equal(G, -terms.lglf)
    np.testing.assert_allclose(h, terms.lf2 + (p1 + p2) * terms.lf + p1 * p2 * terms.b,
                               rtol=1e-14)
    for _ in range(200):
        u = rng.normal(size=2)
        condition = terms.lf2 + terms.lglf @ u + (p1 + p2) * terms.lf + p1 * p2 * terms.b
        np.testing.assert_array_equal(G @ u <= h, condition >= -1e-12 * (G @ u <= h))
    _, h_scalar = hocbf_rows(terms.b, terms.lf, terms.lf2, terms.lglf, 0.5, 2.0)
    np.testing.assert_allclose(h_scalar, terms.lf2 + 2.5 * terms.lf + 1.0 * terms.b, rtol=1e-14)


def test_erratum_relative_heading_in_lf2() -> None:
    """``L_f^2 b = 2 |v_i h_i - v_j h_j|^2`` uses ``cos(th_i - th_j)``, not the paper's sum."""
    vi, thi, vj, thj = 0.2, 0.3, 0.25, 1.1
    terms = obstacle_barrier_terms(np.array([0.0, 0.0, thi, vi]), ROBOT_RADIUS, Capsules.empty(),
                                   np.array([[1.0, 0.5, thj, vj, 0.1]]))
    corrected = 2.0 * (vi**2 + vj**2 - 2.0 * vi * vj * np.cos(thi - thj))
    paper = 2.0 * (vi**2 + vj**2 - 2.0 * vi * vj * np.cos(thi + thj))
    np.testing.assert_allclose(terms.lf2[0], corrected, rtol=1e-12)
    assert abs(terms.lf2[0] - paper) > 0.05


# Circle chains -> capsules ---------------------------------------------------------------------


def _doorway_circles() -> Capsules:
    ys = np.array([s * (0.25 + 0.1 * k) for s in (1.0, -1.0) for k in range(9)])
    centres = np.stack([np.full_like(ys, 1.0), ys], axis=1)
    return Capsules(centres, centres.copy(), np.full(18, 0.1))


def _contains(merged: Capsules, caps: Capsules, tol: float = 1e-9) -> bool:
    """Every disc of ``caps`` (circles) lies inside some capsule of ``merged``."""
    depth = point_distances(caps.start, merged)  # (n_circles, n_merged); negative inside
    return bool(np.all(np.min(depth + caps.radius[:, None], axis=1) <= tol))


def test_merge_doorway_walls_into_two_capsules() -> None:
    circles = _doorway_circles()
    merged = merge_circle_chains(circles)
    assert len(merged) == 2
    np.testing.assert_allclose(merged.radius, 0.1)
    np.testing.assert_allclose(merged.start[:, 0], 1.0)
    np.testing.assert_allclose(merged.end[:, 0], 1.0)
    spans = sorted(tuple(sorted((s[1], e[1]))) for s, e in zip(merged.start, merged.end,
                                                                 strict=True))
    np.testing.assert_allclose(spans, [(-1.05, -0.25), (0.25, 1.05)], atol=1e-12)
    assert _contains(merged, circles)
    # The doorway gap stays open: the centre line is 0.15 m from both capsule surfaces.
    np.testing.assert_allclose(point_distances(np.array([1.0, 0.0]), merged), 0.15, atol=1e-12)


def test_merge_keeps_non_overlapping_circles() -> None:
    centres = np.array([[0.0, 0.0], [0.25, 0.0], [0.5, 0.0], [0.0, 1.0]])
    caps = Capsules(centres, centres.copy(), np.full(4, 0.1))
    merged = merge_circle_chains(caps)
    assert len(merged) == 4
    np.testing.assert_allclose(merged.start, merged.end)
    assert _contains(merged, caps)


def test_merge_passes_segments_through() -> None:
    circles = _doorway_circles()
    walls = Capsules(np.array([[0.0, 0.0], [3.0, -1.0]]), np.array([[0.0, 2.0], [3.0, 1.0]]),
                     np.array([0.0, 0.05]))
    caps = Capsules(np.concatenate([circles.start, walls.start]),
                    np.concatenate([circles.end, walls.end]),
                    np.concatenate([circles.radius, walls.radius]))
    merged = merge_circle_chains(caps)
    assert len(merged) == 4
    for k in range(len(walls)):
        hit = (np.all(merged.start == walls.start[k], axis=1)
               & np.all(merged.end == walls.end[k], axis=1) & (merged.radius == walls.radius[k]))
        assert hit.sum() == 1
    assert _contains(merged, circles)
    assert len(merge_circle_chains(Capsules.empty())) == 0
