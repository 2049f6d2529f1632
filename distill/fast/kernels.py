r"""The compiled kernels of the fast path: features and QP terms, and the shield with its exact
QP. Each function here mirrors one reference function, named in its docstring; the braking
invariant's mirrors live apart, in :mod:`distill.fast.invariant`.

===============================  ===============================================================
here                             mirrors
===============================  ===============================================================
:func:`decide_order`             :func:`mpc_smg.model.liveness.decide_order`
:func:`update_book`              :meth:`mpc_smg.model.liveness.RoleBook.update`
:func:`barrier_row`              one row of :func:`mpc_smg.model.barriers.obstacle_barrier_terms`
:func:`robot_features`           :meth:`distill.features.FeatureExtractor.__call__` (with the
                                 path projection of :meth:`mpc_smg.model.paths.Polyline.project`
                                 and the liveness terms of
                                 :func:`mpc_smg.model.liveness.liveness_terms`)
:func:`stage_qp`                 :meth:`distill.runtime.Policy.stage_qp` (the rows of
                                 :mod:`mpc_smg.control.safety.rows`, the stages of
                                 :mod:`mpc_smg.control.safety.shield`,
                                 :func:`mpc_smg.control.safety.step_qp`)
:func:`solve_exact`              :func:`mpc_smg.control.safety.solve_exact`
:func:`floor_reference`          :meth:`distill.features.FeatureExtractor.approach_floor` on
                                 ``u_ref`` (:meth:`distill.runtime.LiveNetController.act`)
:func:`robot_shield`             :meth:`distill.runtime.Policy.shield` with the exact solver
                                 (:func:`mpc_smg.control.safety.first_safe`)
:func:`robot_step`               :meth:`distill.runtime.LiveNetController.act`:
                                 :func:`robot_features`, the forward pass of
                                 :func:`distill.fast.network.forward`, :func:`floor_reference`
                                 and :func:`robot_shield` in one call
:func:`clip_control`             :func:`mpc_smg.model.dynamics.clip_control`
===============================  ===============================================================

The goal cap is the reference :func:`distill.features.free_distance_to_goal`, the floor of the
reference :func:`distill.features.approach_floor`, and the shield's
test of two stages' QPs for one problem :func:`mpc_smg.control.safety.same_numbers`, compiled as
they are.
``tests/test_distill_fast_kernels.py`` checks the mirrors against the reference over random
inputs and ``tests/test_distill_fast.py`` over every step of four scenes.

Buffers (preallocated by the caller, :mod:`distill.fast.runtime`): ``ob`` rows
``(b, lf, lf2, lglf_omega, lglf_a)`` (capsules, then robots); ``lv`` rows ``(b, lg_a, delta)``
(the liveness terms; ``lf`` and ``lg_omega`` are 0 by construction); ``box`` ``(lb_omega, lb_a,
ub_omega, ub_a)``; ``roles``: per row of ``others``, 1 goes first, 0 yields, -1 no conflict;
``book``: (n_others + 1)^2, the kept orders of every observed pair (:func:`update_book`; label 0
the robot itself, ``k + 1`` row ``k`` of ``others``).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from distill import features as reference_features
from distill.fast import cache, invariant, network
from distill.fast import layout as L
from mpc_smg.control.safety import tolerances
from mpc_smg.model import dynamics

__all__ = ["BOX_MODES", "LIVENESS_MODES", "batch_features", "batch_shield", "clip_control",
           "decide_order", "floor_reference", "robot_features", "robot_shield", "robot_step",
           "solve_exact", "stage_qp", "update_book"]

jit = numba.njit(cache=True, nogil=True)

free_distance_to_goal = jit(reference_features.free_distance_to_goal)
approach_floor = jit(reference_features.approach_floor)
same_numbers = jit(tolerances.same_numbers)

LIVENESS_MODES = {"all": 0, "saturated": 1, "yielding": 2, "none": 3}
""":attr:`mpc_smg.control.safety.Stage.liveness` as the kernels code it."""
BOX_MODES = {"full": 0, "turn_held": 1, "slowest": 2}
""":attr:`mpc_smg.control.safety.Stage.box` as the kernels code it."""
ROWS_PER_STAGE_EXTRA = 4
"""The box rows :func:`solve_exact` appends to a stage's rows."""


@jit
def _lex_le(a: np.ndarray, b: np.ndarray) -> bool:
    """Python's ``tuple(a) <= tuple(b)``."""
    for k in range(a.shape[0]):
        if a[k] != b[k]:
            return a[k] < b[k]
    return True


@jit
def _geometry(a: np.ndarray, b: np.ndarray, parallel_tol: float
              ) -> tuple[bool, float, float]:
    """:func:`mpc_smg.model.liveness._geometry`: (conflict, d_a, d_b)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    dist = math.hypot(dx, dy)
    if dist <= 0.0:
        return False, 0.0, 0.0
    ex, ey = dx / dist, dy / dist
    crit_ax, crit_ay = a[0] + a[4] * ex, a[1] + a[4] * ey
    crit_bx, crit_by = b[0] - b[4] * ex, b[1] - b[4] * ey
    hax, hay = math.cos(a[2]), math.sin(a[2])
    hbx, hby = math.cos(b[2]), math.sin(b[2])
    det = hbx * hay - hby * hax
    if abs(det) < parallel_tol:
        return False, 0.0, 0.0
    rhs_x, rhs_y = crit_bx - crit_ax, crit_by - crit_ay
    s = (rhs_y * hbx - rhs_x * hby) / det
    u = (hax * rhs_y - hay * rhs_x) / det
    if s <= 0.0 or u <= 0.0:
        return False, 0.0, 0.0
    return True, s, u


@jit
def _queue_leader(i: int, rows: np.ndarray, n: int, queue_cos: float) -> int:
    """:func:`mpc_smg.model.liveness.queue_leader` of ``rows[i]`` among ``rows[:n]`` (its
    index, -1 for none)."""
    best, best_d = -1, math.inf
    rx, ry, rth = rows[i, 0], rows[i, 1], rows[i, 2]
    for k in range(n):
        if k == i:
            continue
        kth = rows[k, 2]
        dx, dy = rows[k, 0] - rx, rows[k, 1] - ry
        if not (dx * math.cos(rth) + dy * math.sin(rth) > 0.0
                and dx * math.cos(kth) + dy * math.sin(kth) > 0.0):
            continue  # not ahead_of(k, i)
        if math.cos(kth - rth) < queue_cos:
            continue
        d = math.hypot(dx, dy)
        if best < 0 or d < best_d or (d == best_d and _lex_le(rows[k], rows[best])):
            best, best_d = k, d
    return best


@jit
def _queued_behind(i: int, j: int, rows: np.ndarray, n: int, queue_cos: float) -> bool:
    """Whether ``rows[j]`` is among the robots ``rows[i]`` is queued behind
    (:func:`mpc_smg.model.liveness.queued_ahead`) and in its way
    (:func:`mpc_smg.model.liveness.in_the_way`)."""
    dx, dy = rows[j, 0] - rows[i, 0], rows[j, 1] - rows[i, 1]
    c, s = math.cos(rows[i, 2]), math.sin(rows[i, 2])
    if not (dx * c + dy * s > 0.0 and abs(c * dy - s * dx) < rows[i, 4] + rows[j, 4]):
        return False
    visited = np.zeros(n, dtype=np.bool_)
    visited[i] = True
    k = _queue_leader(i, rows, n, queue_cos)
    while k >= 0 and not visited[k]:
        if k == j:
            return True
        visited[k] = True
        k = _queue_leader(k, rows, n, queue_cos)
    return False


@jit
def _arrival_floor(i: int, cx: float, cy: float, rows: np.ndarray, n: int, v_floor: float,
                   queue_cos: float) -> float:
    """:func:`mpc_smg.model.liveness.arrival_floor` of ``rows[i]`` at ``(cx, cy)``."""
    floor = 0.0
    visited = np.zeros(n, dtype=np.bool_)
    visited[i] = True
    k = _queue_leader(i, rows, n, queue_cos)
    while k >= 0 and not visited[k]:
        along = (cx - rows[k, 0]) * math.cos(rows[k, 2]) + (cy - rows[k, 1]) * math.sin(rows[k, 2])
        if along <= 0.0:
            break
        floor = max(floor, along / max(rows[k, 3], v_floor))
        visited[k] = True
        k = _queue_leader(k, rows, n, queue_cos)
    return floor


@jit
def decide_order(rows: np.ndarray, n: int, ie: int, io: int, v_floor: float,
                 parallel_tol: float, tie_tol: float, queue_cos: float
                 ) -> tuple[bool, float, float, float, bool]:
    """:func:`mpc_smg.model.liveness.decide_order` of ``rows[ie]`` (the ego) and ``rows[io]``,
    with the queue floors of ``rows[:n]`` (every robot the ego sees, itself included):
    (conflict, d_ego, t_ego, t_other, ego_first)."""
    ego_is_a = _lex_le(rows[ie], rows[io])
    ia, ib = (ie, io) if ego_is_a else (io, ie)
    a, b = rows[ia], rows[ib]
    found, d_a, d_b = _geometry(a, b, parallel_tol)
    if not found:
        return False, 0.0, 0.0, 0.0, False
    dist = math.hypot(b[0] - a[0], b[1] - a[1])
    ex, ey = (b[0] - a[0]) / dist, (b[1] - a[1]) / dist
    cx = (a[0] + a[4] * ex) + d_a * math.cos(a[2])  # the conflict point, as _geometry has it
    cy = (a[1] + a[4] * ey) + d_a * math.sin(a[2])
    t_a = d_a / max(a[3], v_floor)
    t_b = d_b / max(b[3], v_floor)
    f_a = max(t_a, _arrival_floor(ia, cx, cy, rows, n, v_floor, queue_cos))
    f_b = max(t_b, _arrival_floor(ib, cx, cy, rows, n, v_floor, queue_cos))
    behind_a = _queued_behind(ia, ib, rows, n, queue_cos)
    behind_b = not behind_a and _queued_behind(ib, ia, rows, n, queue_cos)
    if behind_a or behind_b:
        a_first = behind_b
    elif abs(f_a - f_b) <= tie_tol:
        a_first = a[1] > b[1] or (a[1] == b[1] and a[0] > b[0])
    else:
        a_first = f_a < f_b
    if ego_is_a:
        return True, d_a, t_a, f_b, a_first
    return True, d_b, t_b, f_a, not a_first


@jit
def _reaches(before: np.ndarray, n: int, src: int, dst: int) -> bool:
    """Whether a chain of ``before[i, j]`` ("robot i goes before j") leads from ``src`` to
    ``dst`` (the closure of :class:`mpc_smg.model.liveness.RoleBook`, by a search)."""
    stack = np.empty(n, dtype=np.int64)
    mark = np.zeros(n, dtype=np.bool_)
    stack[0], mark[src], top = src, True, 1
    while top:
        top -= 1
        k = stack[top]
        for m in range(n):
            if before[k, m] and not mark[m]:
                if m == dst:
                    return True
                mark[m] = True
                stack[top] = m
                top += 1
    return False


@jit
def _new_pair_before(rows: np.ndarray, i: int, j: int, k: int, m: int) -> bool:
    """Whether the new pair ``(i, j)`` comes before ``(k, m)`` in the book's order: the pair's
    rows (the smaller first), then the labels."""
    lo1, hi1 = (i, j) if _lex_le(rows[i], rows[j]) else (j, i)
    lo2, hi2 = (k, m) if _lex_le(rows[k], rows[m]) else (m, k)
    for a, b in ((lo1, lo2), (hi1, hi2)):
        for q in range(rows.shape[1]):
            if rows[a, q] != rows[b, q]:
                return rows[a, q] < rows[b, q]
    return (i, j) < (k, m)


@jit
def _insert_pair(pairs: np.ndarray, count: int, rows: np.ndarray, i: int, j: int) -> int:
    """Insert ``(i, j)`` into the first ``count`` rows of ``pairs``, kept in the book's order
    (:func:`_new_pair_before`; an insertion sort: a handful of pairs); the new count."""
    k = count
    while k > 0 and _new_pair_before(rows, i, j, pairs[k - 1, 0], pairs[k - 1, 1]):
        pairs[k] = pairs[k - 1]
        k -= 1
    pairs[k, 0], pairs[k, 1] = i, j
    return count + 1


@jit
def update_book(rows: np.ndarray, n: int, now: np.ndarray, book: np.ndarray, queue_cos: float
                ) -> None:
    """:meth:`mpc_smg.model.liveness.RoleBook.update`: ``now[i, j]`` (``i < j``) this step's
    decisions (1 robot ``i`` goes first, 0 ``j``, -1 no conflict) into the kept ``book``
    (the same coding), a queued pair's order forced, then each kept pair (those this step
    agrees with first) and each new pair, in the book's order, taking the order the queues and
    the pairs before it imply (a kept one its own where they imply none, a new one this step's
    decision)."""
    before = np.zeros((n, n), dtype=np.bool_)
    for i in range(n):  # the queues' orders (:func:`mpc_smg.model.liveness.queue_pairs`)
        for j in range(n):
            if i != j and _queued_behind(i, j, rows, n, queue_cos):
                before[j, i] = True
    supported = np.empty((n * n, 2), dtype=np.int64)  # kept, and this step agrees
    contested = np.empty((n * n, 2), dtype=np.int64)  # kept, and this step decides otherwise
    new = np.empty((n * n, 2), dtype=np.int64)
    n_sup, n_con, n_new = 0, 0, 0
    for i in range(n):
        for j in range(i + 1, n):
            if now[i, j] < 0:
                book[i, j] = -1
            elif before[i, j] or before[j, i]:
                book[i, j] = 1 if before[i, j] else 0  # forced
            elif book[i, j] == now[i, j]:
                n_sup = _insert_pair(supported, n_sup, rows, i, j)
            elif book[i, j] >= 0:
                n_con = _insert_pair(contested, n_con, rows, i, j)
            else:
                book[i, j] = now[i, j]
                n_new = _insert_pair(new, n_new, rows, i, j)
    order = np.concatenate((supported[:n_sup], contested[:n_con], new[:n_new]))
    for k in range(order.shape[0]):
        i, j = order[k, 0], order[k, 1]
        f = book[i, j]
        if _reaches(before, n, j, i):
            f = 0
        elif _reaches(before, n, i, j):
            f = 1
        book[i, j] = f
        before[i, j], before[j, i] = f == 1, f == 0


@jit
def barrier_row(state: np.ndarray, cx: float, cy: float, wx: float, wy: float, r: float,
                tx: float, ty: float, out: np.ndarray) -> None:
    """One row of :func:`mpc_smg.model.barriers.obstacle_barrier_terms` (its ``_terms``)."""
    px, py, theta, v = state[0], state[1], state[2], state[3]
    hx, hy = math.cos(theta), math.sin(theta)
    dx, dy = px - cx, py - cy
    rx, ry = v * hx - wx, v * hy - wy
    along = tx * rx + ty * ry
    out[0] = dx * dx + dy * dy - r * r
    out[1] = 2.0 * (dx * rx + dy * ry)
    out[2] = 2.0 * (rx * rx + ry * ry) - 2.0 * along * along
    out[3] = 2.0 * v * (dy * hx - dx * hy)
    out[4] = 2.0 * (dx * hx + dy * hy)


@jit
def _path_points(s: float, path: np.ndarray, cum: np.ndarray, length: float
                 ) -> tuple[float, float]:
    """:meth:`mpc_smg.model.paths.Polyline.points` at one arc length."""
    s = min(max(s, 0.0), length)
    return np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])


@jit
def _project(px: float, py: float, s_min: float, path: np.ndarray, seg: np.ndarray,
             seg_len: np.ndarray, cum: np.ndarray, length: float) -> float:
    """:meth:`mpc_smg.model.paths.Polyline.project` (the arc length only)."""
    best_s, best_d = 0.0, math.inf
    for k in range(seg.shape[0]):
        t = min(max(((px - path[k, 0]) * seg[k, 0] + (py - path[k, 1]) * seg[k, 1])
                    / max(seg_len[k] ** 2, 1e-300), 0.0), 1.0)
        s = max(cum[k] + t * seg_len[k], s_min)
        qx, qy = _path_points(s, path, cum, length)
        d = math.sqrt((qx - px) ** 2 + (qy - py) ** 2)
        if d < best_d:
            best_s, best_d = s, d
    return best_s


@jit
def robot_features(state: np.ndarray, others: np.ndarray, n_others: int, u_prev: np.ndarray,
                   goal: np.ndarray, path: np.ndarray, seg: np.ndarray, seg_len: np.ndarray,
                   cum: np.ndarray, length: float, look: np.ndarray, cap: np.ndarray,
                   prm: np.ndarray, mem: np.ndarray, roles: np.ndarray, book: np.ndarray,
                   z: np.ndarray, ob: np.ndarray, lv: np.ndarray, box: np.ndarray
                   ) -> tuple[int, int, int]:
    """:meth:`distill.features.FeatureExtractor.__call__`: ``z``, the obstacle rows ``ob``
    (returns their counts: capsules, robots), the liveness rows ``lv`` (returns their count) and
    the box; ``mem[0]`` is the path progress, ``book`` the kept orders of every observed pair,
    ``roles`` this robot's own for its slots."""
    px, py, theta, v = state[0], state[1], state[2], state[3]
    radius = prm[L.RADIUS]
    c, s = math.cos(theta), math.sin(theta)
    z[:] = 0.0
    z[0], z[1], z[2] = v, u_prev[0], u_prev[1]
    gx, gy = goal[0] - px, goal[1] - py
    z[3], z[4] = c * gx + s * gy, -s * gx + c * gy
    s_now = _project(px, py, max(0.0, mem[0] - 0.05), path, seg, seg_len, cum, length)
    mem[0] = max(mem[0], s_now)
    z[5] = max(length - s_now, 0.0)
    o = 6
    for k in range(look.shape[0]):
        qx, qy = _path_points(s_now + look[k], path, cum, length)
        dx, dy = qx - px, qy - py
        z[o], z[o + 1] = dx * c + dy * s, dx * -s + dy * c
        o += 2
    # capsules: the K nearest by surface distance (ties in map order)
    n_map = cap.shape[0]
    n_spec_caps = int(prm[L.N_CAPSULES])
    n_caps = min(n_spec_caps, n_map)
    dist = np.empty(n_map)
    tpar = np.empty(n_map)
    for k in range(n_map):
        t = min(max(((px - cap[k, 0]) * cap[k, 2] + (py - cap[k, 1]) * cap[k, 3])
                    / max(cap[k, 4], 1e-300), 0.0), 1.0)
        tpar[k] = t
        rx, ry = cap[k, 0] + t * cap[k, 2] - px, cap[k, 1] + t * cap[k, 3] - py
        dist[k] = math.hypot(rx, ry) - cap[k, 6]
    order = np.argsort(dist, kind="mergesort")
    for slot in range(n_caps):
        k = order[slot]
        t = tpar[k]
        cx, cy = cap[k, 0] + t * cap[k, 2], cap[k, 1] + t * cap[k, 3]
        rx, ry = cx - px, cy - py
        z[o + 4 * slot] = rx * c + ry * s
        z[o + 4 * slot + 1] = rx * -s + ry * c
        z[o + 4 * slot + 2] = dist[k] - radius
        z[o + 4 * slot + 3] = 1.0
        length_k = cap[k, 5]
        inside = length_k > 0.0 and 0.0 < t < 1.0
        tx = cap[k, 2] / length_k if inside else 0.0
        ty = cap[k, 3] / length_k if inside else 0.0
        barrier_row(state, cx, cy, 0.0, 0.0, radius + cap[k, 6], tx, ty, ob[slot])
    o += 4 * n_spec_caps
    # robots: the M nearest by centre distance (ties in observation order)
    d_rob = np.empty(n_others)
    for j in range(n_others):
        dx, dy = others[j, 0] - px, others[j, 1] - py
        d_rob[j] = math.sqrt(dx * dx + dy * dy)
    n_rob = min(int(prm[L.N_ROBOTS]), n_others)
    rank = np.argsort(d_rob, kind="mergesort")
    seen_rows = np.empty((n_others + 1, 5))
    seen_rows[0] = (px, py, theta, v, radius)
    seen_rows[1:] = others[:n_others]
    n_seen = n_others + 1
    now = np.full((n_seen, n_seen), -1, dtype=np.int8)
    ego = np.zeros((n_others, 3))  # d_ego, t_ego, t_other of this robot's conflicts
    for i in range(n_seen):
        for j in range(i + 1, n_seen):
            found, d_ego, t_ego, t_other, first = decide_order(
                seen_rows, n_seen, i, j, prm[L.V_FLOOR], prm[L.PARALLEL_TOL], prm[L.TIE_TOL],
                prm[L.QUEUE])
            if found:
                now[i, j] = 1 if first else 0
                if i == 0:
                    ego[j - 1, 0], ego[j - 1, 1], ego[j - 1, 2] = d_ego, t_ego, t_other
    update_book(seen_rows, n_seen, now, book, prm[L.QUEUE])
    roles[:n_others] = -1
    n_live = 0
    for slot in range(n_rob):
        j = rank[slot]
        row = others[j]
        x, y, th, vj, rj = row[0], row[1], row[2], row[3], row[4]
        base = o + 12 * slot
        dx, dy = x - px, y - py
        dth = th - theta
        z[base], z[base + 1] = dx * c + dy * s, dx * -s + dy * c
        z[base + 2], z[base + 3] = math.cos(dth), math.sin(dth)
        z[base + 4], z[base + 5], z[base + 6] = vj, rj, d_rob[j] - rj - radius
        z[base + 11] = 1.0
        barrier_row(state, x, y, vj * math.cos(th), vj * math.sin(th), radius + rj, 0.0, 0.0,
                    ob[n_caps + slot])
        if now[0, j + 1] < 0:
            continue
        d_ego, t_ego, t_other = ego[j, 0], ego[j, 1], ego[j, 2]
        roles[j] = book[0, j + 1]
        delta = 1.0 if roles[j] == 1 else -1.0
        vv = max(v, prm[L.V_FLOOR])
        lv[n_live, 0] = delta * (t_other - t_ego)
        lv[n_live, 1] = delta * d_ego / vv ** 2
        lv[n_live, 2] = delta
        n_live += 1
        z[base + 7], z[base + 8] = 1.0, delta
        z[base + 9], z[base + 10] = min(t_ego, prm[L.TIME_CAP]), min(t_other, prm[L.TIME_CAP])
    extra = np.empty((max(n_others, 1), L.CAP_COLUMNS))
    invariant.bounds(state, others, n_others,
                     free_distance_to_goal(state, goal, prm[L.GOAL_REACH]), cap, prm, extra, box)
    return n_caps, n_rob, n_live


@jit
def stage_qp(live_mode: int, box_mode: int, u_ref: np.ndarray, p: np.ndarray,
             ob: np.ndarray, n_ob: int, lv: np.ndarray, n_live: int, box: np.ndarray,
             prm: np.ndarray, G: np.ndarray, h: np.ndarray, sbox: np.ndarray,
             u: np.ndarray) -> int:
    """:meth:`distill.runtime.Policy.stage_qp`: the stage's rows into ``G, h`` (returns their
    count), its box into ``sbox``, the clipped ``u_ref`` into ``u``."""
    lb0, lb1, ub0, ub1 = box[0], box[1], box[2], box[3]
    if box_mode == 1:
        lb0, ub0 = lb0 * 0.0, ub0 * 0.0
    elif box_mode == 2:
        ub1 = lb1
    sbox[0], sbox[1], sbox[2], sbox[3] = lb0, lb1, ub0, ub1
    p1, p2 = p[0], p[1]
    for i in range(n_ob):
        G[i, 0], G[i, 1] = -ob[i, 3], -ob[i, 4]
        h[i] = ob[i, 2] + (p1 + p2) * ob[i, 1] + p1 * p2 * ob[i, 0]
    m = n_ob
    if prm[L.LIVENESS] > 0.0 and live_mode != 3:
        margin = prm[L.MARGIN]
        for j in range(n_live):
            delta = lv[j, 2]
            if live_mode == 2 and not delta < 0.0:
                continue
            yielding = (1.0 - delta) * 0.5
            pd = p[3] * (1.0 - yielding) + p[2] * yielding
            g0, g1 = -0.0, -lv[j, 1]
            hj = 0.0 + pd * (lv[j, 0] - margin * yielding)
            if live_mode != 0:  # saturate_rows
                a0, a1, b0, b1 = g0 * lb0, g1 * lb1, g0 * ub0, g1 * ub1
                lowest = (a0 + b0 - abs(a0 - b0)) * 0.5 + (a1 + b1 - abs(a1 - b1)) * 0.5
                hj = (hj + lowest + abs(hj - lowest)) * 0.5
            G[m, 0], G[m, 1], h[m] = g0, g1, hj
            m += 1
    u0, u1 = u_ref[0], u_ref[1]
    u0 = u0 if math.isfinite(u0) else 0.0
    u1 = u1 if math.isfinite(u1) else 0.0
    u[0] = min(max(u0, lb0), ub0)
    u[1] = min(max(u1, lb1), ub1)
    return m


@jit
def solve_exact(u: np.ndarray, G: np.ndarray, h: np.ndarray, m: int, sbox: np.ndarray,
                tol: float, A: np.ndarray, r: np.ndarray, out: np.ndarray) -> bool:
    """:func:`mpc_smg.control.safety.solve_exact` (``A, r``: scratch of ``m + 4`` rows); the
    optimum into ``out``, False if the QP is infeasible."""
    n = m + 4
    for k in range(m):
        A[k, 0], A[k, 1], r[k] = G[k, 0], G[k, 1], h[k]
    A[m, 0], A[m, 1], r[m] = 1.0, 0.0, sbox[2]
    A[m + 1, 0], A[m + 1, 1], r[m + 1] = 0.0, 1.0, sbox[3]
    A[m + 2, 0], A[m + 2, 1], r[m + 2] = -1.0, 0.0, -sbox[0]
    A[m + 3, 0], A[m + 3, 1], r[m + 3] = 0.0, -1.0, -sbox[1]
    big = 0.0
    for k in range(n):
        if not (math.isfinite(A[k, 0]) and math.isfinite(A[k, 1]) and math.isfinite(r[k])):
            return False
        big = max(big, abs(r[k]))
    scale = tol * (1.0 + big)
    ux, uy = u[0], u[1]
    any_violated = False
    for k in range(n):
        if A[k, 0] * ux + A[k, 1] * uy - r[k] > scale:
            any_violated = True
            break
    if not any_violated:
        out[0], out[1] = ux, uy
        return True
    for k in range(n):
        g0, g1 = A[k, 0], A[k, 1]
        if not g0 * ux + g1 * uy - r[k] > scale:
            continue
        gg = g0 * g0 + g1 * g1
        if gg <= 1e-300:
            continue
        step = (g0 * ux + g1 * uy - r[k]) / gg
        x, y = ux - step * g0, uy - step * g1
        if _feasible(A, r, n, x, y, scale):
            out[0], out[1] = x, y
            return True
    best = math.inf
    for i in range(n):
        ni = math.hypot(A[i, 0], A[i, 1])
        for j in range(i + 1, n):
            det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
            if not abs(det) > 1e-12 * ni * math.hypot(A[j, 0], A[j, 1]):
                continue
            x = (r[i] * A[j, 1] - r[j] * A[i, 1]) / det
            y = (A[i, 0] * r[j] - A[j, 0] * r[i]) / det
            if not _feasible(A, r, n, x, y, scale):
                continue
            d = (x - ux) ** 2 + (y - uy) ** 2
            if d < best:
                best = d
                out[0], out[1] = x, y
    return best < math.inf


@jit
def _feasible(A: np.ndarray, r: np.ndarray, n: int, x: float, y: float, scale: float) -> bool:
    for k in range(n):  # noqa: SIM110 (numba compiles no generator inside all())
        if A[k, 0] * x + A[k, 1] * y - r[k] > scale:
            return False
    return True


@jit
def _same_qp(G: np.ndarray, h: np.ndarray, m: int, sbox: np.ndarray, G2: np.ndarray,
             h2: np.ndarray, m2: int, sbox2: np.ndarray, tol: float) -> bool:
    """:func:`distill.runtime._same` (``tol``: its :data:`mpc_smg.control.safety.SAME_QP_TOL`)."""
    if m != m2:
        return False
    for k in range(4):
        if not same_numbers(sbox[k], sbox2[k], tol):
            return False
    for k in range(m):
        if not (same_numbers(h[k], h2[k], tol) and same_numbers(G[k, 0], G2[k, 0], tol)
                and same_numbers(G[k, 1], G2[k, 1], tol)):
            return False
    return True


@jit
def floor_reference(z: np.ndarray, u_ref: np.ndarray, prm: np.ndarray) -> None:
    """:meth:`distill.features.FeatureExtractor.approach_floor` on ``u_ref``'s acceleration,
    in place: the reference of a robot at rest short of its goal."""
    u_ref[1] = max(u_ref[1], approach_floor(
        z[reference_features.Z_SPEED], z[reference_features.Z_GOAL_X],
        z[reference_features.Z_GOAL_Y], prm[L.GOAL_TOL], prm[L.GOAL_REACH], prm[L.GOAL_SPEED],
        prm[L.A_MAX]))


@jit
def robot_shield(state: np.ndarray, others: np.ndarray, n_others: int, roles: np.ndarray,
                 u_ref: np.ndarray, p: np.ndarray, ob: np.ndarray, n_ob: int, lv: np.ndarray,
                 n_live: int, box: np.ndarray, stages: np.ndarray, cap: np.ndarray,
                 prm: np.ndarray, out: np.ndarray) -> tuple[int, int]:
    """:meth:`distill.runtime.Policy.shield` with the exact solver and the invariant's check
    face as ``accept``: the control into ``out``; returns (the stage that gave it, -1 for
    braking; the QPs solved). ``stages`` rows: (liveness mode, box mode). Its scratch is
    allocated here (cheaper than passing it in: each array argument costs numba's dispatcher
    more than an allocation costs inside).

    The liveness roles reach the invariant's clause 4 only from a model with liveness rows (as
    the reference passes ``roles`` for LiveNet and none for BarrierNet)."""
    n_stages, n_rows = stages.shape[0], ob.shape[0] + lv.shape[0]
    G, h = np.empty((n_stages, n_rows, 2)), np.empty((n_stages, n_rows))
    rows, sboxes = np.empty(n_stages, dtype=np.int64), np.empty((n_stages, 4))
    A, r, uc = np.empty((n_rows + 4, 2)), np.empty(n_rows + 4), np.empty(2)
    extra = np.empty((max(n_others, 1), L.CAP_COLUMNS))
    binding = np.full(n_others, -1, np.int8)
    if prm[L.LIVENESS] > 0.0:
        binding[:] = roles[:n_others]
    solves = 0
    for k in range(stages.shape[0]):
        m = stage_qp(stages[k, 0], stages[k, 1], u_ref, p, ob, n_ob, lv, n_live, box, prm,
                     G[solves], h[solves], sboxes[solves], uc)
        repeat = False
        for i in range(solves):
            if _same_qp(G[solves], h[solves], m, sboxes[solves], G[i], h[i], rows[i],
                        sboxes[i], prm[L.SAME_TOL]):
                repeat = True
                break
        if repeat:
            continue
        rows[solves] = m
        solves += 1
        if not solve_exact(uc, G[solves - 1], h[solves - 1], m, sboxes[solves - 1],
                           prm[L.FEAS_TOL], A, r, out):
            continue
        if invariant.holds_after(state, out[0], out[1], others, n_others, binding, cap, prm,
                                 extra):
            return k, solves
    out[0], out[1] = 0.0, box[1]
    return -1, solves


@jit
def robot_step(state: np.ndarray, others: np.ndarray, u_prev: np.ndarray, goal: np.ndarray,
               path: np.ndarray, seg: np.ndarray, seg_len: np.ndarray, cum: np.ndarray,
               look: np.ndarray, cap: np.ndarray, prm: np.ndarray, mem: np.ndarray,
               roles: np.ndarray, book: np.ndarray, w: np.ndarray, b: np.ndarray,
               dims: np.ndarray, stages: np.ndarray, out: np.ndarray) -> tuple[int, int, int]:
    """One robot-step of :meth:`distill.runtime.LiveNetController.act` in one call:
    :func:`robot_features`, the forward pass (:func:`distill.fast.network.forward`),
    :func:`floor_reference` and :func:`robot_shield`. ``out``: the control (2), then the
    penalties; returns (the stage, -1 for braking; the QPs solved; the liveness rows). One call
    instead of four, and its buffers allocated here: numba's dispatcher checks every array
    argument of every call."""
    n_others = others.shape[0]
    n_ob, n_lv = int(prm[L.N_CAPSULES] + prm[L.N_ROBOTS]), int(prm[L.N_ROBOTS])
    z, ob = np.empty(dims[0]), np.empty((n_ob, 5))
    lv, box = np.empty((n_lv, 3)), np.empty(4)
    n_caps, n_rob, n_live = robot_features(
        state, others, n_others, u_prev, goal, path, seg, seg_len, cum, cum[-1], look, cap,
        prm, mem, roles, book, z, ob, lv, box)
    h0, h1, y = np.empty(dims[1]), np.empty(dims[2]), np.empty(dims[3])
    nonzero = np.empty(max(dims[0], dims[1], dims[2]), dtype=np.int64)
    u_ref, p = np.empty(2), out[2:]
    network.forward(z, w, b, dims, h0, h1, y, nonzero, u_ref, p)
    floor_reference(z, u_ref, prm)
    stage, solves = robot_shield(state, others, n_others, roles, u_ref, p, ob, n_caps + n_rob,
                                 lv, n_live, box, stages, cap, prm, out)
    return stage, solves, n_live


@jit
def clip_control(u0: float, u1: float, v: float, prm: np.ndarray, out: np.ndarray) -> None:
    """:func:`mpc_smg.model.dynamics.clip_control` into ``out`` (the simulator's clip)."""
    dt, a_max = prm[L.DT], prm[L.A_MAX]
    v = max(v, 0.0)
    if not (math.isfinite(u0) and math.isfinite(u1)):
        u0, u1 = 0.0, -min(a_max, max(v, 0.0) / dt)
    omega_max = prm[L.OMEGA_MAX]
    out[0] = min(max(u0, -omega_max), omega_max)
    a_lo = max(-a_max, -v / dt)
    a_hi = min(a_max, (prm[L.V_MAX] - v) / dt)
    out[1] = min(max(u1, a_lo), max(a_lo, a_hi))


@jit
def _others_of(states: np.ndarray, radii: np.ndarray, i: int, out: np.ndarray) -> None:
    """Robot ``i``'s observation of the others, rows ``(x, y, theta, v, r)`` in robot order
    (:func:`mpc_smg.sim._observations`)."""
    k = 0
    for j in range(states.shape[0]):
        if j != i:
            out[k, :4] = states[j]
            out[k, 4] = radii[j]
            k += 1


@jit
def batch_features(states: np.ndarray, radii: np.ndarray, active: np.ndarray,
                   u_prev: np.ndarray, goal: np.ndarray, path: np.ndarray, seg: np.ndarray,
                   seg_len: np.ndarray, cum: np.ndarray, n_path: np.ndarray,
                   length: np.ndarray, look: np.ndarray, cap: np.ndarray, prm: np.ndarray,
                   mem: np.ndarray, roles: np.ndarray, book: np.ndarray, z: np.ndarray,
                   ob: np.ndarray, lv: np.ndarray, box: np.ndarray, counts: np.ndarray,
                   others: np.ndarray) -> None:
    """:func:`robot_features` for every robot of every active episode (leading axes: episode,
    robot; ``path`` and its tables padded, ``n_path`` vertices each)."""
    n = states.shape[1]
    for e in range(states.shape[0]):
        if not active[e]:
            continue
        for i in range(n):
            _others_of(states[e], radii[e], i, others)
            m = n_path[e, i]
            c0, c1, c2 = robot_features(
                states[e, i], others, n - 1, u_prev[e, i], goal[e, i], path[e, i, :m],
                seg[e, i, :m - 1], seg_len[e, i, :m - 1], cum[e, i, :m], length[e, i], look,
                cap, prm[e, i], mem[e, i], roles[e, i], book[e, i], z[e, i], ob[e, i], lv[e, i],
                box[e, i])
            counts[e, i, 0], counts[e, i, 1], counts[e, i, 2] = c0, c1, c2


@jit
def batch_shield(states: np.ndarray, radii: np.ndarray, active: np.ndarray, z: np.ndarray,
                 u_ref: np.ndarray, p: np.ndarray, ob: np.ndarray, lv: np.ndarray,
                 box: np.ndarray, counts: np.ndarray, roles: np.ndarray, stages: np.ndarray,
                 cap: np.ndarray, prm: np.ndarray, others: np.ndarray, u: np.ndarray,
                 applied: np.ndarray, stage: np.ndarray, solves: np.ndarray) -> None:
    """:func:`floor_reference` and :func:`robot_shield` for every robot of every active
    episode (``u_ref``: the network's, floored in place): the controls ``u``, the simulator's
    clipped ``applied`` (:func:`clip_control`), the stages and QP counts."""
    n = states.shape[1]
    for e in range(states.shape[0]):
        if not active[e]:
            continue
        for i in range(n):
            floor_reference(z[e, i], u_ref[e, i], prm[e, i])
            _others_of(states[e], radii[e], i, others)
            k, s = robot_shield(
                states[e, i], others, n - 1, roles[e, i], u_ref[e, i], p[e, i], ob[e, i],
                counts[e, i, 0] + counts[e, i, 1], lv[e, i], counts[e, i, 2], box[e, i],
                stages, cap, prm[e, i], u[e, i])
            stage[e, i], solves[e, i] = k, s
            clip_control(u[e, i, 0], u[e, i, 1], states[e, i, 3], prm[e, i], applied[e, i])


cache.refresh([*(v for v in globals().values() if isinstance(v, numba.core.dispatcher.Dispatcher)),
               *(v for module in (invariant, network) for v in vars(module).values()
                 if isinstance(v, numba.core.dispatcher.Dispatcher))],
              [invariant, network, L, reference_features, dynamics, tolerances, cache])
"""A kernel's cache written with other sources than these is flushed (:mod:`distill.fast.cache`;
this module's own changes numba sees by itself)."""
