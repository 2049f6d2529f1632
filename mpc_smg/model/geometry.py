"""Static obstacles in one numeric form: capsules (a segment swept by a radius).

A circle is a capsule whose two end points coincide; a wall segment is a capsule of radius 0.
Every consumer (barriers, metrics, path planning, the optimisers) works on :class:`Capsules`, so
a distance to an obstacle is computed by one function, :func:`closest_points` (vectorised, for
many points), or its per-step twin :func:`segment_contacts` (one point against a handful of
capsules, in plain floats with the same operations: a test checks they agree to the bit).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "FLOAT_OPS",
    "NUMPY_OPS",
    "Capsules",
    "Ops",
    "Segment",
    "closest_points",
    "merge_circle_chains",
    "point_distances",
    "ray_frame",
    "ray_free_distance",
    "segment_contacts",
    "segment_parameter",
]


class Ops(NamedTuple):
    """The two non-arithmetic operations of the closest-point formula, per number system, so
    that :func:`segment_parameter` is written once for floats, numpy arrays and CasADi
    expressions (``mpc_smg.model.barriers.CASADI_OPS``)."""

    clamp01: Callable[[Any], Any]
    positive: Callable[[Any], Any]
    """``max(x, tiny)``: a circle's zero-length core gives ``t = 0`` instead of ``0 / 0``."""


FLOAT_OPS = Ops(lambda t: 0.0 if t < 0.0 else (1.0 if t > 1.0 else t),
                lambda x: 1e-300 if x < 1e-300 else x)
"""``min(max(t, 0), 1)`` and ``max(x, 1e-300)`` (the same values, NaN and signed zeros
included) without the builtin calls: one point against a handful of capsules per call."""
NUMPY_OPS = Ops(lambda t: np.clip(t, 0.0, 1.0), lambda x: np.maximum(x, 1e-300))


def segment_parameter(px: Any, py: Any, sx: Any, sy: Any, gx: Any, gy: Any, len2: Any,
                      ops: Ops) -> Any:
    """``t`` in [0, 1] of the point ``s + t g`` of the core segment closest to ``p``: the one
    closest-point formula of the toolbox (floats, numpy, CasADi)."""
    return ops.clamp01(((px - sx) * gx + (py - sy) * gy) / ops.positive(len2))


class Segment(NamedTuple):
    """One capsule in plain floats, for the routines that handle one point against a handful
    of capsules per call (numpy's per-call overhead would cost more than their arithmetic)."""

    sx: float
    sy: float
    """start, m."""
    gx: float
    gy: float
    """core segment ``end - start``, m."""
    len2: float
    """``|g|^2``."""
    length: float
    """``|g|``."""
    radius: float


@dataclass(frozen=True)
class Capsules:
    """``n`` capsules. ``start``, ``end``: (n, 2) in m; ``radius``: (n,) in m (0 for a wall)."""

    start: np.ndarray
    end: np.ndarray
    radius: np.ndarray

    def __post_init__(self) -> None:
        for name in ("start", "end", "radius"):
            arr = np.asarray(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def empty(cls) -> Capsules:
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def __len__(self) -> int:
        return int(self.radius.shape[0])

    def subset(self, index: np.ndarray) -> Capsules:
        return Capsules(self.start[index], self.end[index], self.radius[index])

    @cached_property
    def end_points(self) -> list[tuple[float, float]]:
        """The end points in plain floats (:attr:`segments` holds the starts)."""
        return [(x, y) for x, y in self.end.tolist()]

    @cached_property
    def segments(self) -> list[Segment]:
        """Per capsule, computed once (a map is fixed for an episode)."""
        out = []
        for (sx, sy), (ex, ey), r in zip(self.start.tolist(), self.end.tolist(),
                                         self.radius.tolist(), strict=True):
            gx, gy = ex - sx, ey - sy
            len2 = gx * gx + gy * gy
            out.append(Segment(sx, sy, gx, gy, len2, math.sqrt(len2), r))
        return out


def closest_points(p: np.ndarray, caps: Capsules) -> np.ndarray:
    """Closest point of every capsule's core segment to each point.

    ``p``: (2,) or (m, 2). Returns (n, 2) or (m, n, 2).
    """
    p = np.asarray(p, dtype=float)[..., None, :]
    g = caps.end - caps.start  # (n, 2)
    t = segment_parameter(p[..., 0], p[..., 1], caps.start[:, 0], caps.start[:, 1], g[:, 0],
                          g[:, 1], g[:, 0] ** 2 + g[:, 1] ** 2, NUMPY_OPS)
    return caps.start + t[..., None] * g


def segment_contacts(px: float, py: float, segments: Sequence[Segment]
                     ) -> list[tuple[float, float, float]]:
    """:func:`closest_points` for one point ``(px, py)``, capsule by capsule in plain floats
    (the same formula): ``(t, cx, cy)`` with ``t`` in [0, 1] the segment parameter and
    ``(cx, cy)`` the closest point of the core segment (``segments``: :attr:`Capsules.segments`)."""
    out = []
    for sx, sy, gx, gy, len2, _, _ in segments:
        t = segment_parameter(px, py, sx, sy, gx, gy, len2, FLOAT_OPS)
        out.append((t, sx + t * gx, sy + t * gy))
    return out


def point_distances(p: np.ndarray, caps: Capsules) -> np.ndarray:
    """Distance from each point to each capsule's *surface* (negative inside): (n,) or (m, n)."""
    c = closest_points(p, caps)
    p = np.asarray(p, dtype=float)
    return np.linalg.norm(p[..., None, :] - c, axis=-1) - caps.radius


_SKIP_MARGIN = 1e-9
"""m; :func:`ray_free_distance` skips a capsule that this much more than its bounds says it
cannot give the answer (wholly behind the origin, or farther than the best hit found): the
margin is a million times the round-off of these distances, so a skip never changes it."""


def ray_frame(pose: Sequence[float], point: Sequence[float]) -> tuple[float, float]:
    """``point`` in the frame of ``pose`` ``(x, y, theta, ...)``: (distance along its heading,
    signed distance across it, left positive). Plain floats: it runs per robot pair and step."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = float(point[0]) - float(pose[0]), float(point[1]) - float(pose[1])
    return dx * c + dy * s, c * dy - s * dx


def _ray_disc(ox: float, oy: float, hx: float, hy: float, cx: float, cy: float, r: float
              ) -> float:
    """First ``t >= 0`` at which the point ``o + t h`` enters the disc of radius ``r`` at ``c``
    (inf: never)."""
    wx, wy = cx - ox, cy - oy
    along = wx * hx + wy * hy
    gap = r * r - (wx * wx + wy * wy - along * along)
    t = along - math.sqrt(max(gap, 0.0))
    return t if gap >= 0.0 and t >= 0.0 else math.inf


def ray_free_distance(origin: Sequence[float], heading: Sequence[float], radius: float,
                      caps: Capsules,
                      extra: np.ndarray | Sequence[tuple[float, float, float, float, float]]
                      | None = None, leave_within: float = 0.0) -> float:
    """How far a disc of ``radius`` at ``origin`` can move along the unit ``heading`` before it
    touches a capsule: 0 if it touches one already and the heading points into it, ``inf`` if it
    never does. ``extra``: more capsules, rows ``(sx, sy, ex, ey, r)`` (a disc: start = end),
    appended to ``caps`` (the map's table of :attr:`Capsules.segments` is reused rather than
    rebuilt with them).

    A capsule the disc touches already, by at most ``leave_within`` (its surface between
    ``radius - leave_within`` and ``radius`` from the origin), while the heading leaves it
    (points away from its nearest core point, or along its tangent) is no obstacle on this ray:
    the distance to a segment is convex along a ray, so one that does not decrease at the start
    never does. The braking invariant passes its hard margin: without this, a robot that had
    stopped exactly at the hard margin of another (where braking lines end) could move in no
    direction at all, away from it included (a LiveNet robot parked at its goal that had to make
    way, ``doorway3``); a disc touched deeper than that stays blocked in every direction.

    Exact: the disc touches capsule ``k`` when its centre enters the capsule grown by
    ``radius``, whose boundary is two discs (the end points) and two segments (the core
    segment shifted by ``+-(r_k + radius)`` along its normal). In plain floats: one point and a
    handful of capsules per call.
    """
    segs, ends = caps.segments, caps.end_points
    if extra is not None and len(extra):
        rows = (extra if isinstance(extra, list)
                else np.asarray(extra, dtype=float).reshape(-1, 5).tolist())
        segs, ends = list(segs), list(ends)
        for sx, sy, ex, ey, r in rows:
            gx, gy = ex - sx, ey - sy
            len2 = gx * gx + gy * gy
            segs.append(Segment(sx, sy, gx, gy, len2, math.sqrt(len2), r))
            ends.append((ex, ey))
    if not segs:
        return float("inf")
    ox, oy = float(origin[0]), float(origin[1])
    hx, hy = float(heading[0]), float(heading[1])
    surface = []  # distance from the origin to each capsule's surface; inf: one it leaves
    for (_, cx, cy), seg in zip(segment_contacts(ox, oy, segs), segs, strict=True):
        gap = math.sqrt((ox - cx) * (ox - cx) + (oy - cy) * (oy - cy)) - seg.radius
        if gap <= radius:
            if gap < radius - leave_within or _enters(ox, oy, hx, hy, cx, cy):
                return 0.0
            gap = math.inf
        surface.append(gap)
    best = math.inf
    for k in sorted(range(len(segs)), key=surface.__getitem__):
        # nearest first: a capsule whose surface is farther than the best hit plus the disc's
        # radius cannot be hit sooner (a hit at t needs t >= surface - radius), nor any after it
        if surface[k] == math.inf or surface[k] - radius - _SKIP_MARGIN > best:
            break
        (sx, sy, gx, gy, _, length, r), (ex, ey) = segs[k], ends[k]
        grown = r + radius
        behind = -grown - _SKIP_MARGIN
        if (sx - ox) * hx + (sy - oy) * hy < behind and (ex - ox) * hx + (ey - oy) * hy < behind:
            continue  # the grown capsule lies wholly behind the origin: no hit at t >= 0
        best = min(best, _ray_disc(ox, oy, hx, hy, sx, sy, grown),
                   _ray_disc(ox, oy, hx, hy, ex, ey, grown))
        if length > 0.0:
            best = min(best, _ray_sides(ox, oy, hx, hy, sx, sy, gx / length, gy / length,
                                        length, grown))
    return best


def _enters(ox: float, oy: float, hx: float, hy: float, cx: float, cy: float) -> bool:
    """Whether the heading ``h`` from ``o`` points into the capsule whose nearest core point is
    ``c`` (strictly towards it; a centre on the core itself counts as inside)."""
    return (cx - ox) * hx + (cy - oy) * hy > 0.0 or (cx == ox and cy == oy)


def _ray_sides(ox: float, oy: float, hx: float, hy: float, sx: float, sy: float, ux: float,
               uy: float, length: float, grown: float) -> float:
    """First ``t >= 0`` at which ``o + t h`` crosses one of the two sides of a capsule grown
    to ``grown`` (start ``s``, unit direction ``u``, core length ``length``); inf: never."""
    cross_hu = hx * uy - hy * ux
    if abs(cross_hu) < 1e-12:
        return math.inf  # parallel to the sides
    nx, ny = -uy, ux
    best = math.inf
    # o + t h = q + lam u  (cross products with u and with h)
    for sign in (1.0, -1.0):
        k = sign * grown
        wx, wy = sx + k * nx - ox, sy + k * ny - oy
        t = (wx * uy - wy * ux) / cross_hu
        lam = (wx * hy - wy * hx) / cross_hu
        if t >= 0.0 and 0.0 <= lam <= length:
            best = min(best, t)
    return best


def merge_circle_chains(caps: Capsules, tol: float = 1e-9) -> Capsules:
    """Merge chains of equal circles on a line, each overlapping the next, into one capsule.

    The capsule contains every circle of the chain and adds only the thin cusps between
    neighbours (depth ``r - sqrt(r^2 - (s/2)^2)`` for spacing ``s``; 1.3 cm for the canonical
    walls of r = 0.1 m, s = 0.1 m), so the result is conservative. The optimisers use it to
    replace 18 (doorway) or 60 (intersection) circle rows by 2 or 8 capsule rows per stage.
    Segments and lone circles pass through unchanged.
    """
    is_circle = np.all(np.abs(caps.end - caps.start) <= tol, axis=1) & (caps.radius > 0)
    circles = [i for i in range(len(caps)) if is_circle[i]]
    others = [i for i in range(len(caps)) if not is_circle[i]]
    centers = caps.start
    used: set[int] = set()
    starts: list[np.ndarray] = []
    ends: list[np.ndarray] = []
    radii: list[float] = []
    for i in circles:
        if i in used:
            continue
        chain = _grow_chain(i, circles, centers, caps.radius, used, tol)
        used.update(chain)
        pts = centers[chain]
        starts.append(pts[0])
        ends.append(pts[-1])
        radii.append(float(caps.radius[i]))
    for i in others:
        starts.append(caps.start[i])
        ends.append(caps.end[i])
        radii.append(float(caps.radius[i]))
    if not radii:
        return Capsules.empty()
    return Capsules(np.array(starts), np.array(ends), np.array(radii))


def _grow_chain(seed: int, circles: list[int], centers: np.ndarray, radius: np.ndarray,
                used: set[int], tol: float) -> list[int]:
    """Longest run of equally spaced, overlapping, equal circles on a line through ``seed``."""
    r = radius[seed]
    best = [seed]
    for j in circles:
        if j == seed or j in used or abs(radius[j] - r) > tol:
            continue
        step = centers[j] - centers[seed]
        spacing = float(np.linalg.norm(step))
        if spacing <= tol or spacing >= 2 * r - tol:
            continue  # circles that do not overlap leave a gap a robot may use
        chain_fwd = _walk(seed, step, circles, centers, radius, used, tol, r)
        chain_bwd = _walk(seed, -step, circles, centers, radius, used, tol, r)
        chain = [*chain_bwd[::-1], seed, *chain_fwd]
        if len(chain) > len(best):
            best = chain
    return best


def _walk(seed: int, step: np.ndarray, circles: list[int], centers: np.ndarray,
          radius: np.ndarray, used: set[int], tol: float, r: float) -> list[int]:
    out: list[int] = []
    pos = centers[seed]
    while True:
        target = pos + step
        hit = [k for k in circles if k not in used and abs(radius[k] - r) <= tol
               and np.linalg.norm(centers[k] - target) <= 1e-6]
        if not hit:
            return out
        out.append(hit[0])
        pos = centers[hit[0]]
