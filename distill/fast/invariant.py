r"""The braking invariant, compiled: a mirror of :mod:`mpc_smg.control.safety.invariant`.

The invariant is the one safety statement of the toolbox and is still changing, so its compiled
form is kept apart from every other kernel, in this module only, function by function:

===============================  ===============================================================
here                             mirrors
===============================  ===============================================================
:func:`ray_free_distance`        :func:`mpc_smg.model.geometry.ray_free_distance` (the exact ray
                                 cast, with the extra capsules)
:func:`is_leader`                :func:`mpc_smg.control.safety.invariant.is_leader`
:func:`leader_path`              :func:`mpc_smg.control.safety.invariant.leader_path`
:func:`free_distance_ahead`      :func:`mpc_smg.control.safety.invariant.free_distance_ahead`
:func:`control_bounds`           :func:`mpc_smg.control.safety.invariant.control_bounds`
:func:`braking_paths_clear`      :func:`mpc_smg.control.safety.invariant.braking_paths_clear`
                                 (with :func:`_free_to_standing` for its ``_starts_past``)
:func:`moving_steps`             :meth:`mpc_smg.control.safety.BrakingInvariant.moving_steps`
:func:`holds_after`              :meth:`mpc_smg.control.safety.BrakingInvariant.holds_after`
:func:`bounds`                   :meth:`mpc_smg.control.safety.BrakingInvariant.bounds`
===============================  ===============================================================

The braking distances, the speed cap, the braking steps and the full-throttle travel are not
mirrored: they are the reference functions of
:mod:`mpc_smg.model.dynamics`, compiled as they are. ``tests/test_distill_fast_invariant.py``
checks every mirror against its reference over random states, so a change of the reference
fails there, loudly, until it is ported here.

Constants (the hard margin, the tolerances, the invariant's spec) come in through the parameter
vector of :mod:`distill.fast.layout`, built from the reference modules at set-up, never baked
into the compiled code (numba's disk cache would keep a stale copy).

Obstacle arrays: ``cap`` rows ``(sx, sy, gx, gy, len2, length, r, ex, ey)``
(:attr:`mpc_smg.model.geometry.Capsules.segments` plus the end point);
``others`` rows ``(x, y, theta, v, r)``; ``roles`` per row of ``others``: 1 this robot goes
first, 0 it yields, -1 no liveness role (the reference's ``roles`` mapping).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from distill.fast import layout as L
from mpc_smg.model import dynamics

__all__ = [
    "bounds",
    "braking_paths_clear",
    "control_bounds",
    "free_distance_ahead",
    "holds_after",
    "is_leader",
    "leader_path",
    "moving_steps",
    "ray_free_distance",
]

jit = numba.njit(cache=True, nogil=True)

braking_distance = jit(dynamics.braking_distance)
braking_distance_min = jit(dynamics.braking_distance_min)
braking_speed_cap = jit(dynamics.braking_speed_cap)
braking_steps = jit(dynamics.braking_steps)
full_throttle_travel = jit(dynamics.full_throttle_travel)


@jit
def _segment_parameter(px: float, py: float, sx: float, sy: float, gx: float, gy: float,
                       len2: float) -> float:
    """:func:`mpc_smg.model.geometry.segment_parameter` with ``FLOAT_OPS``."""
    return min(max(((px - sx) * gx + (py - sy) * gy) / max(len2, 1e-300), 0.0), 1.0)


@jit
def _ray_disc(ox: float, oy: float, hx: float, hy: float, cx: float, cy: float, r: float
              ) -> float:
    """One disc of :func:`mpc_smg.model.geometry._ray_discs`."""
    wx, wy = cx - ox, cy - oy
    along = wx * hx + wy * hy
    gap = r * r - (wx * wx + wy * wy - along * along)
    t = along - math.sqrt(max(gap, 0.0))
    if gap >= 0.0 and t >= 0.0:
        return t
    return math.inf


@jit
def _ray_sides(ox: float, oy: float, hx: float, hy: float, sx: float, sy: float, ux: float,
               uy: float, length: float, grown: float) -> float:
    """:func:`mpc_smg.model.geometry._ray_sides`."""
    cross_hu = hx * uy - hy * ux
    if abs(cross_hu) < 1e-12:
        return math.inf
    nx, ny = -uy, ux
    best = math.inf
    for sign in (1.0, -1.0):
        k = sign * grown
        wx, wy = sx + k * nx - ox, sy + k * ny - oy
        t = (wx * uy - wy * ux) / cross_hu
        lam = (wx * hy - wy * hx) / cross_hu
        if t >= 0.0 and 0.0 <= lam <= length:
            best = min(best, t)
    return best


@jit
def _touch(ox: float, oy: float, hx: float, hy: float, radius: float, leave_within: float,
           rows: np.ndarray, k: int) -> int:
    """Whether the disc at ``o`` touches capsule ``rows[k]`` already: 0 no, 1 and it is blocked
    (deeper than ``leave_within``, or the heading enters it), 2 and the heading leaves it
    (:func:`mpc_smg.model.geometry.ray_free_distance`)."""
    sx, sy, gx, gy, len2 = rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3], rows[k, 4]
    t = _segment_parameter(ox, oy, sx, sy, gx, gy, len2)
    cx, cy = sx + t * gx, sy + t * gy
    gap = math.sqrt((ox - cx) * (ox - cx) + (oy - cy) * (oy - cy)) - rows[k, 6]
    if gap > radius:
        return 0
    if (gap < radius - leave_within or (cx - ox) * hx + (cy - oy) * hy > 0.0
            or (cx == ox and cy == oy)):
        return 1
    return 2


@jit
def _blocked(ox: float, oy: float, hx: float, hy: float, radius: float, leave_within: float,
             rows: np.ndarray, n: int) -> bool:
    """Whether one of the capsules ``rows[:n]`` that the disc at ``o`` touches blocks it."""
    for k in range(n):  # noqa: SIM110 (numba compiles no generator)
        if _touch(ox, oy, hx, hy, radius, leave_within, rows, k) == 1:
            return True
    return False


@jit
def _ray_capsules(ox: float, oy: float, hx: float, hy: float, radius: float,
                  leave_within: float, rows: np.ndarray, n: int) -> float:
    """The first hit of the ray among the capsules ``rows[:n]`` (none blocks it already), those
    touched already and left by the heading skipped."""
    best = math.inf
    for k in range(n):
        if _touch(ox, oy, hx, hy, radius, leave_within, rows, k) == 2:
            continue
        grown = rows[k, 6] + radius
        best = min(best, _ray_disc(ox, oy, hx, hy, rows[k, 0], rows[k, 1], grown))
        best = min(best, _ray_disc(ox, oy, hx, hy, rows[k, 7], rows[k, 8], grown))
        length = rows[k, 5]
        if length > 0.0:
            best = min(best, _ray_sides(ox, oy, hx, hy, rows[k, 0], rows[k, 1],
                                        rows[k, 2] / length, rows[k, 3] / length, length, grown))
    return best


@jit
def _set_capsule(rows: np.ndarray, k: int, sx: float, sy: float, ex: float, ey: float,
                r: float) -> None:
    """Row ``k`` of a capsule array (:func:`distill.fast.layout.cap_array`'s columns) for the
    capsule from ``s`` to ``e`` of radius ``r``, as
    :func:`mpc_smg.model.geometry.ray_free_distance` builds its ``extra`` rows."""
    gx, gy = ex - sx, ey - sy
    len2 = gx * gx + gy * gy
    rows[k, 0], rows[k, 1], rows[k, 2], rows[k, 3] = sx, sy, gx, gy
    rows[k, 4], rows[k, 5], rows[k, 6], rows[k, 7], rows[k, 8] = len2, math.sqrt(len2), r, ex, ey


@jit
def ray_free_distance(ox: float, oy: float, hx: float, hy: float, radius: float,
                      cap: np.ndarray, extra: np.ndarray, n_extra: int, leave_within: float
                      ) -> float:
    """:func:`mpc_smg.model.geometry.ray_free_distance` (``extra[:n_extra]``: more capsules,
    rows as ``cap``'s, :func:`_set_capsule`)."""
    n_caps = cap.shape[0]
    if n_caps + n_extra == 0:
        return math.inf
    if (_blocked(ox, oy, hx, hy, radius, leave_within, cap, n_caps)
            or _blocked(ox, oy, hx, hy, radius, leave_within, extra, n_extra)):
        return 0.0
    return min(_ray_capsules(ox, oy, hx, hy, radius, leave_within, cap, n_caps),
               _ray_capsules(ox, oy, hx, hy, radius, leave_within, extra, n_extra))


@jit
def is_leader(dx: float, dy: float, c: float, s: float, theta: float, follow_cos: float
              ) -> bool:
    """:func:`mpc_smg.control.safety.invariant.is_leader` (no ``behind``: the check's test)."""
    return dx * c + dy * s > 0.0 and c * math.cos(theta) + s * math.sin(theta) >= follow_cos


@jit
def leader_path(x: float, y: float, theta: float, v: float, steps: int, prm: np.ndarray
                ) -> tuple[float, float, float, float]:
    """:func:`mpc_smg.control.safety.invariant.leader_path` (the limits from ``prm``)."""
    dt, a_max = prm[L.DT], prm[L.A_MAX]
    near = braking_distance_min(v, dt, a_max)
    travel, top = full_throttle_travel(v, steps, dt, a_max, prm[L.V_MAX])
    far = travel + braking_distance(top, dt, a_max)
    c, s = math.cos(theta), math.sin(theta)
    return x + near * c, y + near * s, x + far * c, y + far * s


@jit
def free_distance_ahead(px: float, py: float, theta: float, steps: int, cap: np.ndarray,
                        others: np.ndarray, n_others: int, prm: np.ndarray,
                        extra: np.ndarray) -> float:
    """:func:`mpc_smg.control.safety.invariant.free_distance_ahead` for the robot of ``prm``
    (its reach, stopped speed, leader cosine, ``dt``, limits), which may still move for
    ``steps`` steps; ``extra``: scratch capsule rows."""
    c, s = math.cos(theta), math.sin(theta)
    stopped = prm[L.STOPPED] + prm[L.SPEED_TOL]
    n = 0
    for j in range(n_others):
        x, y, th, v, r = others[j, 0], others[j, 1], others[j, 2], others[j, 3], others[j, 4]
        if v <= stopped:
            _set_capsule(extra, n, x, y, x, y, r)
            n += 1
        elif is_leader(x - px, y - py, c, s, th, prm[L.FOLLOW_COS]):
            sx, sy, ex, ey = leader_path(x, y, th, v, steps, prm)
            _set_capsule(extra, n, sx, sy, ex, ey, r)
            n += 1
    return ray_free_distance(px, py, c, s, prm[L.REACH], cap, extra, n, prm[L.HARD])


@jit
def moving_steps(v_next: float, prm: np.ndarray) -> int:
    """:meth:`mpc_smg.control.safety.BrakingInvariant.moving_steps`."""
    return 1 + braking_steps(v_next, prm[L.DT], prm[L.A_MAX])


@jit
def control_bounds(v: float, free: float, prm: np.ndarray, box: np.ndarray) -> None:
    """:func:`mpc_smg.control.safety.invariant.control_bounds` into ``box``
    ``(lb_omega, lb_a, ub_omega, ub_a)``."""
    dt, a_max = prm[L.DT], prm[L.A_MAX]
    v = max(v, 0.0)
    a_lo = max(-a_max, -v / dt)
    v_next = min(prm[L.V_MAX], braking_speed_cap(free, v, dt, a_max))
    a_hi = max(min(a_max, (v_next - v) / dt), a_lo)
    box[0], box[1], box[2], box[3] = -prm[L.OMEGA_MAX], a_lo, prm[L.OMEGA_MAX], a_hi


@jit
def bounds(state: np.ndarray, others: np.ndarray, n_others: int, free: float,
           cap: np.ndarray, prm: np.ndarray, extra: np.ndarray, box: np.ndarray) -> None:
    """:meth:`mpc_smg.control.safety.BrakingInvariant.bounds` into ``box``."""
    v = max(state[3], 0.0)
    top = min(v + prm[L.A_MAX] * prm[L.DT], prm[L.V_MAX])
    free = min(free, free_distance_ahead(state[0], state[1], state[2], moving_steps(top, prm),
                                         cap, others, n_others, prm, extra))
    control_bounds(v, free, prm, box)


@jit
def braking_paths_clear(px: float, py: float, th: float, v: float, u0: float, u1: float,
                        others: np.ndarray, n_others: int, roles: np.ndarray,
                        prm: np.ndarray) -> bool:
    """:func:`mpc_smg.control.safety.invariant.braking_paths_clear`: every moving row is
    checked, by the nine samples if it is ahead or this robot yields to it, by its braking
    only if it is behind (no role) or yields to this robot (no nearer than this robot's
    braking comes, where that meets it too); a robot at rest that stays is
    clear, one that starts checks every row with all nine samples, but a row at rest with only
    the starts its own clause 2 allows, and a sample nearer to it standing than allowed only
    to come no nearer than standing."""
    dt, a_max, v_max = prm[L.DT], prm[L.A_MAX], prm[L.V_MAX]
    radius = prm[L.REACH]
    stopped = prm[L.STOPPED] + prm[L.SPEED_TOL]
    c, s = math.cos(th), math.sin(th)
    c_next, s_next = math.cos(th + u0 * dt), math.sin(th + u0 * dt)
    v_next = min(max(v + u1 * dt, 0.0), v_max)
    step, turn = a_max * dt, prm[L.OMEGA_MAX] * dt
    at_rest = v <= stopped
    starting = at_rest and v_next > stopped
    if at_rest and not starting:
        return True  # an obstacle that stays where it is: clause 2 of every other robot
    for j in range(n_others):
        x, y, th_j, v_j, r_j = others[j, 0], others[j, 1], others[j, 2], others[j, 3], others[j, 4]
        if not starting and v_j <= stopped:
            continue
        reach = radius + r_j
        v_j_top = min(v_j + step, v_max)
        travel = (max(v, 0.0) * dt + braking_distance(v_next, dt, a_max)
                  + max(v_j, 0.0) * dt + braking_distance(v_j_top, dt, a_max))
        if math.hypot(x - px, y - py) >= reach + travel:
            continue
        near = _nearest_allowed(x - px, y - py, reach, prm[L.HARD])
        jc0, js0 = math.cos(th_j), math.sin(th_j)
        behind = (x - px) * c + (y - py) * s <= 0.0
        if (roles[j] == 1 or (roles[j] < 0 and behind)) and not starting:
            # a yielder, or a robot behind: its fallback only, braking along its heading
            vj_brake = max(v_j - step, 0.0)
            on_track = _closest(px, py, c, s, v, c_next, s_next, v_next, x, y, jc0, js0, v_j,
                                jc0, js0, vj_brake, dt, step, -math.inf)
            if near < 0.0 or on_track < near:
                on_braking = _closest(px, py, c, s, v, c, s, max(v - step, 0.0), x, y, jc0,
                                      js0, v_j, jc0, js0, vj_brake, dt, step, -math.inf)
                if on_track < min(math.inf if near < 0.0 else near, on_braking):
                    return False
            continue
        if near < 0.0:
            return False
        both_rest = v_j <= stopped  # (this robot starts: the others at rest are skipped else)
        top_line = braking_distance(v_j_top, dt, a_max)
        for which in range(3):
            if both_rest and which == 1:
                continue  # it stays (which 0) or starts (which 2)
            vj_next = max(v_j - step, 0.0) if which == 0 else (v_j if which == 1 else v_j_top)
            for k_turn in range(3):
                w = k_turn - 1.0
                jc_next, js_next = math.cos(th_j + w * turn), math.sin(th_j + w * turn)
                if both_rest and which == 2 and not top_line <= (_free_to_standing(
                        x, y, jc_next, js_next, px, py, reach, prm[L.HARD])
                        + prm[L.LENGTH_TOL]):
                    continue  # a start its own clause 2 refuses while this robot stands
                if not starting:
                    if _closest(px, py, c, s, v, c_next, s_next, v_next, x, y, jc0, js0, v_j,
                                jc_next, js_next, vj_next, dt, step, near) < near:
                        return False
                    continue
                on_track = _closest(px, py, c, s, v, c_next, s_next, v_next, x, y, jc0, js0,
                                    v_j, jc_next, js_next, vj_next, dt, step, -math.inf)
                if on_track < near:  # no nearer than standing, where that is nearer
                    standing = _closest(px, py, c, s, v, c, s, max(v - step, 0.0), x, y, jc0,
                                        js0, v_j, jc_next, js_next, vj_next, dt, step,
                                        -math.inf)
                    if on_track < standing:
                        return False
    return True


@jit
def _closest(px: float, py: float, c: float, s: float, v: float, c_next: float, s_next: float,
             v_next: float, x: float, y: float, jc0: float, js0: float, v_j: float,
             jc_next: float, js_next: float, vj_next: float, dt: float, step: float,
             floor: float) -> float:
    """The squared closest approach of this robot (at ``p`` along ``(c, s)`` at ``v``, then
    ``v_next`` along ``(c_next, s_next)``, braking) and the other (the same with its
    values) over all steps until both have stopped, each step's exact; cut short once it falls
    below ``floor``: the loop of the reference's ``_closest_approaches`` for one sample."""
    ex, ey, ec, es, ev = px, py, c, s, max(v, 0.0)
    jx, jy, jc, js, jv = x, y, jc0, js0, max(v_j, 0.0)
    closest = math.inf
    k = 0
    while True:
        dx, dy = jx - ex, jy - ey
        wx, wy = jv * jc - ev * ec, jv * js - ev * es
        w2 = wx * wx + wy * wy
        t = min(max(-(dx * wx + dy * wy) / w2, 0.0), dt) if w2 > 0.0 else 0.0
        closest = min(closest, (dx + wx * t) ** 2 + (dy + wy * t) ** 2)
        if closest < floor or (k > 0 and ev <= 0.0 and jv <= 0.0):
            return closest
        ex, ey = ex + ev * ec * dt, ey + ev * es * dt
        jx, jy = jx + jv * jc * dt, jy + jv * js * dt
        if k == 0:
            ec, es, ev, jc, js, jv = c_next, s_next, v_next, jc_next, js_next, vj_next
        else:
            ev, jv = max(ev - step, 0.0), max(jv - step, 0.0)
        k += 1


@jit
def _nearest_allowed(dx: float, dy: float, reach: float, leave_within: float) -> float:
    """:func:`mpc_smg.control.safety.invariant._nearest_allowed` (-1 for its ``None``)."""
    d2 = dx ** 2 + dy ** 2
    if d2 >= reach * reach:
        return reach * reach
    return d2 if math.sqrt(d2) >= reach - leave_within else -1.0


@jit
def _free_to_standing(x: float, y: float, hx: float, hy: float, px: float, py: float,
                      reach: float, leave_within: float) -> float:
    """:func:`ray_free_distance` from ``(x, y)`` along ``(hx, hy)`` with the disc at ``(px, py)``
    as its one capsule (a point, the radii in ``reach``), as
    :func:`mpc_smg.control.safety.invariant._starts_past` calls the reference."""
    d = math.sqrt((x - px) * (x - px) + (y - py) * (y - py))
    if d <= reach:  # touching: blocked deeper than the margin or heading into it, else free
        blocked = (d < reach - leave_within or (px - x) * hx + (py - y) * hy > 0.0
                   or (px == x and py == y))
        return 0.0 if blocked else math.inf
    return _ray_disc(x, y, hx, hy, px, py, reach)


@jit
def holds_after(state: np.ndarray, u0: float, u1: float, others: np.ndarray, n_others: int,
                roles: np.ndarray, cap: np.ndarray, prm: np.ndarray, extra: np.ndarray) -> bool:
    """:meth:`mpc_smg.control.safety.BrakingInvariant.holds_after` (``roles``: its ``roles``
    mapping as an array)."""
    dt, a_max = prm[L.DT], prm[L.A_MAX]
    px, py, theta, v = state[0], state[1], state[2], state[3]
    v_next = min(max(v + u1 * dt, 0.0), prm[L.V_MAX])
    ax = px + v * math.cos(theta) * dt
    ay = py + v * math.sin(theta) * dt
    free = free_distance_ahead(ax, ay, theta + u0 * dt, moving_steps(v_next, prm), cap, others,
                               n_others, prm, extra)
    return (braking_distance(v_next, dt, a_max) <= free + prm[L.LENGTH_TOL]
            and braking_paths_clear(px, py, theta, v, u0, u1, others, n_others, roles, prm))
