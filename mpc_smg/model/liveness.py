r"""Liveness terms: who goes first at a conflict, and the barrier that keeps that order.

Geometry (the paper's Section 4.2, with DESIGN.md's errata). For robots ``i`` and ``j`` with unit
headings ``h_i, h_j`` and ``e = (p_j - p_i) / |p_j - p_i|``, the *critical points* are
``p_i* = p_i + r_i e`` and ``p_j* = p_j - r_j e``. The *conflict point* ``c`` solves
``p_i* + d_i h_i = p_j* + d_j h_j``; the heading rays conflict when ``d_i > 0`` and ``d_j > 0``.
The time to the conflict point is ``t = d / v`` (the paper prints ``v / d``).

Barrier. With ``b = delta (t_j - t_i)`` (``delta = +1`` for the robot that goes first, ``-1`` for
the one that yields) and the motion along the heading ray, ``d d_i / dt = -v_i``, so

.. math::

    \dot t_i = \frac{\dot d_i v_i - d_i a_i}{v_i^2} = -1 - \frac{d_i a_i}{v_i^2},
    \qquad \dot t_j = -1 \;\text{(constant-velocity prediction)},

    L_f b = 0, \qquad L_g b = [\,0,\; \delta\, d_i / v_i^2\,].

Only the acceleration enters: the heading is never pushed by this row. It is singular as
``v_i -> 0``; :func:`liveness_terms` floors the speed at ``v_floor`` (documented guard).

Order. Both robots must reach the same decision from what each observes, with no message. They
see the same two states, so :func:`decide_order` sorts the pair canonically and computes both
arrival times with identical floating-point operations; the earlier arrival goes first and an
exact tie (within ``TIE_TOLERANCE``) goes to the robot with the larger ``y``, then the larger
``x``.

Queues. Two robots driving the same way, one behind the other, have nearly parallel headings;
unless they are exactly parallel their rays still cross somewhere ahead, and the pair gets a
conflict like any other: the paper's rule, and the one rule of the expert and of the distilled
controllers. (A rule that
skipped such queues cost the expert 12 % more speed change in the doorway, 0.0067 against
0.0060 m/s; the problem it solved for the student, a follower whose leader row kept it from
braking behind a parked robot, is the shield's: the braking invariant's box stops it and the
liveness rows are saturated to that box. docs/experts.md has the figures.)

Kept orders. A pair's order is fixed at first sight and kept while its conflict lasts; every
robot keeps the orders of all the pairs it observes in a :class:`RoleBook`, where a new pair
takes the order a chain of kept ones implies, so that orders fixed at different steps never
close a cycle.

Queue floors. A robot cannot pass the robot it follows, so its arrival time at a conflict is
floored at the time the robots queued ahead of it need to reach that point
(:func:`arrival_floor`), when :func:`decide_order` is given every robot the pair sees (the
expert and the distilled features give it all the robots they observe, so the pair still
decides on the same numbers). Without it a fast follower "arrived" before its own stopped
leader, robots of a crossing queue yielded to it, and its leader yielded to them: a cycle in
which every yielder stays slower than the robot it waits for, and all four robots of
``intersection4`` crept to a stop (4 of 30 sweep episodes, each with such a cycle in its first
roles, and none of the 26 successes; with the floors, 30 of 30). The floors compare the leader's
distance along its heading from its centre with the pair's own times, measured from the critical
points (the leader's lies behind its centre, toward the follower), so a follower's floored time
could still undercut its leader's by up to ``r / v``: in ``platoon`` #31 of seed 0 a follower
was given the way before the robot 0.22 m ahead of it, which then waited for the robot behind
it. So a robot queued behind the other (its queue leader, or that one's, ...) with the other in
its way (ahead on its heading ray, nearer to it than their radii's sum) never goes first,
whatever the times say. The second condition keeps the rule away from robots side by side:
:func:`ahead_of` is a sign test, and two robots converging on a doorway from either side sit on
its boundary (7 mm from it in ``doorway`` #1), where 1 cm of sensing noise gave each robot a
different order, both yielded, and both crept at ``v_floor`` for 30 s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mpc_smg.model.geometry import ray_frame

__all__ = [
    "PARALLEL_TOLERANCE",
    "QUEUE_COS",
    "TIE_TOLERANCE",
    "TIME_MARGIN",
    "V_FLOOR",
    "Conflict",
    "LivenessTerms",
    "RoleBook",
    "ahead_of",
    "arrival_floor",
    "by_arrival",
    "decide_order",
    "in_the_way",
    "kept_conflicts",
    "liveness_terms",
    "liveness_value",
    "queue_leader",
    "queue_pairs",
    "queued_ahead",
    "ray_conflict",
]

PARALLEL_TOLERANCE = 1e-6
"""|sin| of the angle between headings below which the rays count as parallel (no conflict)."""
TIE_TOLERANCE = 1e-6
"""s; arrival times closer than this are a tie, broken by the fixed convention."""
V_FLOOR = 0.05
"""m/s; the default speed floor of the ``v -> 0`` guard (:func:`liveness_terms`): the expert's
``v_floor`` and the distilled features' alike."""
TIME_MARGIN = 0.8
"""s; the default time between the leader's and the yielder's arrival at the conflict point:
the expert's ``time_margin`` and the distilled QP's ``liveness_margin``."""


@dataclass(frozen=True)
class Conflict:
    """A conflict between the ego robot and one other robot, from the ego's point of view."""

    point: np.ndarray
    """(2,) conflict point of the two heading rays, m."""
    d_ego: float
    """m from the ego's critical point to the conflict point along its heading."""
    d_other: float
    t_ego: float
    """s to the conflict point at the current speed (floored at ``v_floor``)."""
    t_other: float
    """The same for the other robot, and no sooner than the robots queued ahead of it get
    there (:func:`arrival_floor`, when :func:`decide_order` is given the robots it sees)."""
    ego_first: bool
    """The ego arrives first (or wins the tie) and does not yield."""


Row = tuple[float, ...]
"""A robot row ``(x, y, theta, v, r)`` as plain floats: the pair geometry below is a few dozen
scalar operations, on which numpy's per-call overhead would cost more than the arithmetic."""


def _row(x: np.ndarray | Sequence[float]) -> Row:
    """``x`` as a tuple of floats (a tuple passes as it is)."""
    return x if isinstance(x, tuple) else tuple(np.asarray(x, dtype=float).tolist())


def _heading(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def _geometry(a: Row, b: Row) -> tuple[tuple[float, float], float, float] | None:
    """Conflict point and ray distances of robots ``a`` and ``b``."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    dist = math.hypot(dx, dy)
    if dist <= 0.0:
        return None
    ex, ey = dx / dist, dy / dist
    crit_ax, crit_ay = a[0] + a[4] * ex, a[1] + a[4] * ey
    crit_bx, crit_by = b[0] - b[4] * ex, b[1] - b[4] * ey
    hax, hay = math.cos(a[2]), math.sin(a[2])
    hbx, hby = math.cos(b[2]), math.sin(b[2])
    det = hbx * hay - hby * hax  # ha x hb, up to sign
    if abs(det) < PARALLEL_TOLERANCE:
        return None  # parallel (or anti-parallel) rays: no single conflict point
    rhs_x, rhs_y = crit_bx - crit_ax, crit_by - crit_ay
    # crit_a + s ha = crit_b + u hb  ->  [ha, -hb] [s, u]^T = rhs
    s = (rhs_y * hbx - rhs_x * hby) / det
    u = (hax * rhs_y - hay * rhs_x) / det
    if s <= 0.0 or u <= 0.0:
        return None
    return (crit_ax + s * hax, crit_ay + s * hay), s, u


def ahead_of(a: Row, b: Row) -> bool:
    """Whether robot ``a`` drives in front of ``b``: ``a`` lies ahead of ``b``'s heading normal
    and ``b`` behind ``a``'s (the same numbers on both robots of the pair, so they agree)."""
    dx, dy = a[0] - b[0], a[1] - b[1]
    return (dx * math.cos(b[2]) + dy * math.sin(b[2]) > 0.0
            and dx * math.cos(a[2]) + dy * math.sin(a[2]) > 0.0)


QUEUE_COS = 0.5
"""Cosine of the largest heading difference between a robot and the one it is queued behind."""


def queue_leader(robot: Row, rows: Sequence[Row]) -> Row | None:
    """The nearest of ``rows`` that ``robot`` is queued behind: driving in front of it
    (:func:`ahead_of`) with a heading within ``arccos(QUEUE_COS)`` of its own; ties go to the
    canonically smaller row, so every robot finds the same one."""
    best: tuple[float, Row] | None = None
    for k in rows:
        if k == robot or not ahead_of(k, robot):
            continue
        if math.cos(k[2] - robot[2]) < QUEUE_COS:
            continue
        key = (math.hypot(k[0] - robot[0], k[1] - robot[1]), k)
        if best is None or key < best:
            best = key
    return None if best is None else best[1]


def in_the_way(robot: Row, other: Row) -> bool:
    """Whether ``other`` lies ahead on ``robot``'s heading ray, its centre nearer to the ray than
    the sum of their radii: driving straight on, ``robot`` would run into it."""
    along, across = ray_frame(robot, other)
    return along > 0.0 and abs(across) < robot[4] + other[4]


def queued_ahead(robot: Row, rows: Sequence[Row]) -> list[Row]:
    """The robots ``robot`` is queued behind, nearest first: its :func:`queue_leader`, that
    robot's, and so on (each once)."""
    chain, seen = [], {robot}
    k = queue_leader(robot, rows)
    while k is not None and k not in seen:
        chain.append(k)
        seen.add(k)
        k = queue_leader(k, rows)
    return chain


def arrival_floor(robot: Row, point: tuple[float, float], rows: Sequence[Row],
                  v_floor: float) -> float:
    """s before which ``robot`` cannot reach ``point``: the time the robots queued ahead of it
    need to get there (each at its speed, floored at ``v_floor``, along its heading), 0 when it
    leads its queue or they are past the point. A robot cannot pass the one it follows, so
    without this floor a fast follower "arrives" before its own stopped leader, and robots of
    other queues yield to a robot that is waiting for one that yields to them."""
    return _chain_floor(queued_ahead(robot, rows), point, v_floor)


def _chain_floor(chain: Sequence[Row], point: tuple[float, float], v_floor: float) -> float:
    """:func:`arrival_floor` from the robots queued ahead (:func:`queued_ahead`)."""
    floor = 0.0
    for k in chain:
        along = (point[0] - k[0]) * math.cos(k[2]) + (point[1] - k[1]) * math.sin(k[2])
        if along <= 0.0:
            break
        floor = max(floor, along / max(k[3], v_floor))
    return floor


def decide_order(ego: np.ndarray | Sequence[float], other: np.ndarray | Sequence[float],
                 v_floor: float, rows: Sequence[Row] = ()) -> Conflict | None:
    """The ego's conflict with ``other`` (both rows ``x, y, theta, v, r``), or ``None`` when
    the heading rays do not cross ahead of both. ``rows``: every robot the pair sees (both
    included), for the queue floors of the arrival times (:func:`arrival_floor`): the order
    compares the floored times, and the conflict carries the other's floored time (what the
    ego must wait for) and its own plain ``d / v`` (the barrier's variable). A robot queued
    behind the other (:func:`queued_ahead`) with the other in its way (:func:`in_the_way`)
    never goes first, whatever the times say."""
    e, o = _row(ego), _row(other)
    ego_is_a = e <= o  # canonical order: lexicographic on (x, y, theta, v, r)
    a, b = (e, o) if ego_is_a else (o, e)
    geo = _geometry(a, b)
    if geo is None:
        return None
    point, d_a, d_b = geo
    t_a = d_a / max(a[3], v_floor)
    t_b = d_b / max(b[3], v_floor)
    f_a, f_b = t_a, t_b
    behind_a = behind_b = False  # a queued behind b; b behind a
    if rows:
        ordered = sorted(_row(r) for r in rows)
        ahead_a, ahead_b = queued_ahead(a, ordered), queued_ahead(b, ordered)
        f_a = max(t_a, _chain_floor(ahead_a, point, v_floor))
        f_b = max(t_b, _chain_floor(ahead_b, point, v_floor))
        behind_a = b in ahead_a and in_the_way(a, b)
        behind_b = not behind_a and a in ahead_b and in_the_way(b, a)
    tie = abs(f_a - f_b) <= TIE_TOLERANCE
    if behind_a or behind_b:
        a_first = behind_b
    else:
        a_first = (a[1], a[0]) > (b[1], b[0]) if tie else f_a < f_b
    if ego_is_a:
        return Conflict(np.array(point), d_a, d_b, t_a, f_b, a_first)
    return Conflict(np.array(point), d_b, d_a, t_b, f_a, not a_first)


def ray_conflict(ego: np.ndarray, other: np.ndarray) -> bool:
    """Whether the two heading rays (from the critical points) intersect ahead of both."""
    return _geometry(_row(ego), _row(other)) is not None


@dataclass(frozen=True)
class LivenessTerms:
    """``b = delta (t_j - t_i)`` and its Lie derivatives for the QP row
    ``-L_g b . u <= L_f b + p b`` (relative degree one in the acceleration)."""

    b: float
    lf: float
    lg: np.ndarray
    """(2,) against ``u = (omega, a)``; the omega entry is always 0."""
    delta: float


def liveness_terms(conflict: Conflict, v_ego: float, v_floor: float) -> LivenessTerms:
    """Terms of the time-to-conflict barrier, with the ``v -> 0`` singularity guarded."""
    delta = 1.0 if conflict.ego_first else -1.0
    v = max(float(v_ego), v_floor)
    b = delta * (conflict.t_other - conflict.t_ego)
    lg = np.array([0.0, delta * conflict.d_ego / v**2])
    return LivenessTerms(b=b, lf=0.0, lg=lg, delta=delta)


def liveness_value(ego: np.ndarray, other: np.ndarray) -> float:
    """Chandra et al.'s liveness ``l = pi - arccos(dp . dv / (|dp| |dv|))`` in [0, pi].

    ``dp = p_j - p_i``, ``dv = v_j h_j - v_i h_i``. Small ``l``: the robots close in head-on.
    With no relative motion (``|dv| = 0``) the pair is not closing in: ``l = pi``.
    """
    dp = np.asarray(other[:2], float) - np.asarray(ego[:2], float)
    dv = other[3] * _heading(other[2]) - ego[3] * _heading(ego[2])
    norm = float(np.linalg.norm(dp) * np.linalg.norm(dv))
    if norm <= 1e-12:
        return math.pi
    cos = float(np.clip(np.dot(dp, dv) / norm, -1.0, 1.0))
    return math.pi - math.acos(cos)


Decide = Callable[[Hashable, Hashable], "bool | None"]
"""The order of a pair of robots (by label): whether the first goes first, ``None`` for no
conflict. It must depend on the two robots' observed rows only, so every robot agrees."""


def _closure(n: int, before: list[list[bool]]) -> list[list[bool]]:
    """``reach[i][j]``: a chain of "goes before" leads from robot ``i`` to robot ``j``."""
    reach = [row[:] for row in before]
    for k in range(n):
        for i in range(n):
            if reach[i][k]:
                for j in range(n):
                    if reach[k][j]:
                        reach[i][j] = True
    return reach


class RoleBook:
    """The kept liveness orders of every pair of robots one robot sees, never a cycle.

    A pair's order is fixed at first sight and kept while its conflict lasts (a flip
    mid-approach deadlocks the pair). Orders fixed at different steps can close a cycle: robot
    1 before 0 and 0 before 2 from one step, 2 before 1 from a later one, and each robot waits
    for one that waits (all three crept for 26 s in ``doorway3`` sweep episodes 22 and 26). So a
    new pair takes the order that the orders kept already imply, through a chain of robots, and
    its own decision only when they imply none; the kept orders then never form a cycle (a
    new order follows every chain, and dropping an order closes none).

    A robot queued behind another with it in its way (:func:`queued_ahead`, :func:`in_the_way`)
    cannot go before it, whatever was kept: such a pair's order is forced, and the chains
    count it whether or not the pair has a conflict. A kept order against it deadlocked for sure
    (``doorway3`` #16 of seed 0, LiveNet: a robot kept going first over the one that had come
    to stand in its way, which yielded to it), and a queue left out of the chains closed a
    cycle through it (``intersection4`` #125, expert and LiveNet alike: a follower went first
    over a robot its stopped leader yielded to). A queue that forms later can close a cycle
    with orders kept before it: in ``doorway3`` #870 (SMG-CBF) robot 1 came to queue ahead of
    2 (forced: 1 before 2) while 0 before 1 and 2 before 0 were kept, and the three crept
    through the door at 0.05 m/s for 16 s into a timeout. So the kept orders are taken after
    the queues, one by one, each as kept unless the queues and the orders taken before it
    imply the other order, which it then takes: the book never holds a cycle, and an order
    changes only where keeping it would close one. Those that this step's decision still
    supports are taken first (then the others; each group in the order of their rows, as new
    pairs), so the order that gives way in a cycle is one the robots' times no longer support
    (``doorway5`` #9, LiveNet: with the rows' order alone robot 1 took the way over robot 2,
    nearer the door, rather than robot 3, far behind, and all five deadlocked).

    **Settled pairs** (noisy or delayed observations only). The rule above makes every robot
    keep the same book *from the same observations*. Under sensing noise or delay each robot
    decides from its own view, and near a tie, or where a queue floor counts in one view and
    not in the other, two robots can order a pair each its own way at first sight, and the
    book then keeps the disagreement for good: in ``doorway3`` #24 of seed 0 (LiveNet, the
    issue's noise and delay) robots 0 and 2 each yielded to the other from the first step,
    both stopped 13 cm apart, and the fresh decisions, which agreed at most steps, were never
    taken.
    Such a pair comes to rest (both yielding), or is stopped by the braking invariant (both
    going first). So with noisy or delayed observations a pair whose robots are both slower
    than the speed floor of the arrival times (``v_floor``) is decided again each step as a
    new pair: it has no approach to protect, its times are its distances over the floor, and
    a disagreement is drawn anew each step. With exact observations the books agree by
    construction and a kept order is kept: applied there, the rule turned orders that need
    not turn and cost LiveNet's crowds 5 of 250 (198 to 193, seed 0).

    A robot sees such a chain only if it keeps the orders of the pairs it is not in as well,
    hence the book of every pair. Every robot keeps the same book from the same observations
    with the same rule (new pairs in the order of their rows, never of labels), so all reach
    the same orders and no message is needed.
    """

    def __init__(self) -> None:
        self.first: dict[tuple[Hashable, Hashable], bool] = {}
        """(label a, label b) with ``a`` before ``b`` in label order -> ``a`` goes first."""

    def goes_first(self, a: Hashable, b: Hashable) -> bool | None:
        """Whether robot ``a`` goes before ``b`` (``None``: no conflict between them)."""
        if (a, b) in self.first:
            return self.first[(a, b)]
        f = self.first.get((b, a))
        return None if f is None else not f

    def update(self, rows: Mapping[Hashable, Row], decide: Decide, settle_below: float = 0.0
               ) -> None:
        """Decide this step's pairs: force the queued ones, keep the orders of the pairs seen
        before unless the queues and the kept orders before them imply the other (a cycle),
        and give each new pair the order all of those imply. ``rows``: label -> robot row of
        every robot seen (the labels must sort). A pair whose robots are both slower than
        ``settle_below`` is decided as a new pair (the class docstring's "Settled pairs"; 0:
        none is)."""
        labels = sorted(rows)
        n = len(labels)
        behind = queue_pairs([rows[label] for label in labels])
        before = [[behind[j][i] for j in range(n)] for i in range(n)]  # the queues' orders
        kept: dict[tuple[int, int], bool] = {}
        old_pairs: list[tuple[bool, tuple[Row, Row], int, int, bool]] = []
        new: list[tuple[bool, tuple[Row, Row], int, int, bool]] = []
        for i in range(n):
            for j in range(i + 1, n):
                f = decide(labels[i], labels[j])
                if f is None:
                    continue
                old = self.first.get((labels[i], labels[j]))
                a, b = rows[labels[i]], rows[labels[j]]
                if behind[i][j] or behind[j][i]:
                    kept[(i, j)] = behind[j][i]  # forced: i goes first iff j queues behind it
                elif old is None or max(a[3], b[3]) < settle_below:  # new, or settled
                    new.append((False, (min(a, b), max(a, b)), i, j, f))
                else:  # the orders this step's decision still supports are taken first
                    old_pairs.append((old != f, (min(a, b), max(a, b)), i, j, old))
        for _, _, i, j, f in [*sorted(old_pairs), *sorted(new)]:  # kept ones first
            reach = _closure(n, before)
            first = False if reach[j][i] else True if reach[i][j] else f
            kept[(i, j)] = first
            before[i][j], before[j][i] = first, not first
        self.first = {(labels[i], labels[j]): f for (i, j), f in kept.items()}


def queue_pairs(rows: Sequence[Row]) -> list[list[bool]]:
    """``behind[i][j]``: robot ``rows[i]`` is queued behind ``rows[j]`` (:func:`queued_ahead`
    among ``rows``) with it in its way (:func:`in_the_way`), so ``j`` goes before ``i``."""
    ordered = sorted(rows)
    chains = [queued_ahead(r, ordered) for r in rows]
    return [[j != i and rows[j] in chains[i] and in_the_way(rows[i], rows[j])
             for j in range(len(rows))] for i in range(len(rows))]


def by_arrival(a: Row, b: Row, conflict: Conflict) -> bool | None:
    """The time-to-conflict order: robot ``a`` goes first when :func:`decide_order` says so."""
    return conflict.ego_first


def kept_conflicts(book: RoleBook, rows: Mapping[Hashable, Row], ego: Hashable, v_floor: float,
                   order: Callable[[Row, Row, Conflict], bool | None] = by_arrival,
                   settle: bool = False) -> dict[Hashable, Conflict]:
    """Update ``book`` with this step's pairs of ``rows`` (label -> row, every robot seen, the
    queue floors included) and return the conflicts of robot ``ego`` (its label must sort first)
    by the other's label. Each pair is decided by :func:`decide_order`; ``order`` may turn a
    conflict into a decision otherwise (``None``: no role; the threshold strategy's rule).
    ``settle``: the observations are noisy or delayed, so a pair both slower than ``v_floor``
    is decided afresh (:class:`RoleBook`, "Settled pairs"). The one rule of the expert and of
    the distilled features."""
    if rows and ego != min(rows):
        raise ValueError(f"kept_conflicts: the ego's label {ego!r} must sort first")
    seen = list(rows.values())
    mine: dict[Hashable, Conflict] = {}

    def decide(a: Hashable, b: Hashable) -> bool | None:
        conflict = decide_order(rows[a], rows[b], v_floor, seen)
        first = None if conflict is None else order(rows[a], rows[b], conflict)
        if first is not None and a == ego:
            mine[b] = conflict
        return first

    book.update(rows, decide, v_floor if settle else 0.0)
    return mine
