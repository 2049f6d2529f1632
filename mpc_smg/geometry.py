"""Static obstacles in one numeric form: capsules (a segment swept by a radius).

A circle is a capsule whose two end points coincide; a wall segment is a capsule of radius 0.
Every consumer (barriers, metrics, path planning, the optimisers) works on :class:`Capsules`, so
a distance to an obstacle is computed by one function, :func:`closest_points`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Capsules",
    "closest_points",
    "merge_circle_chains",
    "point_distances",
    "ray_free_distance",
]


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


def closest_points(p: np.ndarray, caps: Capsules) -> np.ndarray:
    """Closest point of every capsule's core segment to each point.

    ``p``: (2,) or (m, 2). Returns (n, 2) or (m, n, 2).
    """
    p = np.asarray(p, dtype=float)
    seg = caps.end - caps.start  # (n, 2)
    seg_len2 = np.einsum("ij,ij->i", seg, seg)
    rel = p[..., None, :] - caps.start  # (..., n, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(seg_len2 > 0, np.einsum("...ij,ij->...i", rel, seg) / seg_len2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return caps.start + t[..., None] * seg


def point_distances(p: np.ndarray, caps: Capsules) -> np.ndarray:
    """Distance from each point to each capsule's *surface* (negative inside): (n,) or (m, n)."""
    c = closest_points(p, caps)
    p = np.asarray(p, dtype=float)
    return np.linalg.norm(p[..., None, :] - c, axis=-1) - caps.radius


def _ray_discs(origin: np.ndarray, heading: np.ndarray, centers: np.ndarray,
               radius: np.ndarray) -> np.ndarray:
    """First ``t >= 0`` at which the point ``origin + t heading`` enters each disc (inf: never)."""
    w = centers - origin
    along = w @ heading
    miss2 = np.einsum("ij,ij->i", w, w) - along**2
    gap = radius**2 - miss2
    t = along - np.sqrt(np.maximum(gap, 0.0))
    return np.where((gap >= 0.0) & (t >= 0.0), t, np.inf)


def ray_free_distance(origin: np.ndarray, heading: np.ndarray, radius: float,
                      caps: Capsules) -> float:
    """How far a disc of ``radius`` at ``origin`` can move along the unit ``heading`` before it
    touches a capsule: 0 if it touches one already, ``inf`` if it never does.

    Exact: the disc touches capsule ``k`` when its centre enters the capsule grown by
    ``radius``, whose boundary is two discs (the end points) and two segments (the core
    segment shifted by ``+-(r_k + radius)`` along its normal).
    """
    if not len(caps):
        return float("inf")
    origin = np.asarray(origin, dtype=float)
    heading = np.asarray(heading, dtype=float)
    if float(np.min(point_distances(origin, caps))) <= radius:
        return 0.0
    grown = caps.radius + radius
    best = min(float(np.min(_ray_discs(origin, heading, caps.start, grown))),
               float(np.min(_ray_discs(origin, heading, caps.end, grown))))
    seg = caps.end - caps.start
    length = np.sqrt(np.einsum("ij,ij->i", seg, seg))
    sides = length > 0.0
    if np.any(sides):
        u = seg[sides] / length[sides, None]
        normal = np.stack([-u[:, 1], u[:, 0]], axis=1)
        # origin + t heading = q + lam u  (cross products with u and with heading)
        cross_hu = heading[0] * u[:, 1] - heading[1] * u[:, 0]
        parallel = np.abs(cross_hu) < 1e-12
        denom = np.where(parallel, 1.0, cross_hu)
        for sign in (1.0, -1.0):
            w = caps.start[sides] + sign * grown[sides, None] * normal - origin
            t = (w[:, 0] * u[:, 1] - w[:, 1] * u[:, 0]) / denom
            lam = (w[:, 0] * heading[1] - w[:, 1] * heading[0]) / denom
            hit = ~parallel & (t >= 0.0) & (lam >= 0.0) & (lam <= length[sides])
            if np.any(hit):
                best = min(best, float(np.min(t[hit])))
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
