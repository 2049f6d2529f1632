"""Preferred paths: the route a robot would take alone, around the static obstacles only.

A robot tracks this path rather than the bare straight line to its goal; a straight line that
misses a doorway gap traps the robot on the wall face. The path goes through the scenario's
``via`` waypoints when given; between waypoints it is a shortest path on an 8-connected grid over
the free space (obstacles inflated by the robot's radius plus a margin), shortened by
line-of-sight pruning so that it becomes a polyline with few vertices.
"""

from __future__ import annotations

import bisect
import itertools
import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from mpc_smg.errors import ScenarioError
from mpc_smg.model.geometry import FLOAT_OPS, Capsules, point_distances, segment_parameter

__all__ = ["Polyline", "preferred_path"]

GRID_RESOLUTION = 0.01
"""m; fine enough to thread the 0.1 m-wide centre corridor of a 0.3 m doorway."""
CLEARANCE_MARGINS = (0.03, 0.015, 0.0)
"""Extra clearance (m) tried in turn: the largest that leaves a path is used."""


def preferred_path(start: np.ndarray, goal: np.ndarray, radius: float, caps: Capsules,
                   via: list[np.ndarray] | None = None) -> np.ndarray:
    """Polyline (m, 2) from ``start`` through ``via`` to ``goal`` that avoids ``caps``."""
    points = [np.asarray(start, float), *[np.asarray(v, float) for v in via or []],
              np.asarray(goal, float)]
    out = [points[0]]
    for a, b in itertools.pairwise(points):
        out.extend(_leg(a, b, radius, caps)[1:])
    return np.array(out)


def _leg(a: np.ndarray, b: np.ndarray, radius: float, caps: Capsules) -> np.ndarray:
    if not len(caps):
        return np.array([a, b])
    for margin in CLEARANCE_MARGINS:
        clear = radius + margin
        if _visible(a, b, caps, clear):
            return np.array([a, b])
        path = _grid_path(a, b, caps, clear)
        if path is not None:
            return _prune(path, caps, clear)
    raise ScenarioError(f"no collision-free path from {_point(a)} to {_point(b)} around the "
                        f"obstacles (radius {radius:g} m)")


def _point(p: np.ndarray) -> str:
    return f"({float(p[0]):.3f}, {float(p[1]):.3f})"


def _visible(a: np.ndarray, b: np.ndarray, caps: Capsules, clear: float) -> bool:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / (GRID_RESOLUTION / 2))) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    # the end points themselves may sit closer than the margin (a start near a wall)
    inner = pts[1:-1] if n > 2 else pts
    return bool(np.all(point_distances(inner, caps) >= clear - 1e-9))


def _grid_path(a: np.ndarray, b: np.ndarray, caps: Capsules, clear: float) -> np.ndarray | None:
    res = GRID_RESOLUTION
    lo = np.minimum(a, b) - 0.6
    hi = np.maximum(a, b) + 0.6
    nx = int(np.ceil((hi[0] - lo[0]) / res)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / res)) + 1
    xs = lo[0] + res * np.arange(nx)
    ys = lo[1] + res * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    free = (point_distances(pts, caps).min(axis=1) >= clear).reshape(nx, ny)
    ia = (round((a[0] - lo[0]) / res), round((a[1] - lo[1]) / res))
    ib = (round((b[0] - lo[0]) / res), round((b[1] - lo[1]) / res))
    free[ia] = free[ib] = True
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, weights = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        sx = slice(max(0, -dx), nx - max(0, dx))
        sy = slice(max(0, -dy), ny - max(0, dy))
        tx = slice(sx.start + dx, sx.stop + dx)
        ty = slice(sy.start + dy, sy.stop + dy)
        both = free[sx, sy] & free[tx, ty]
        rows.append(idx[sx, sy][both])
        cols.append(idx[tx, ty][both])
        weights.append(np.full(int(both.sum()), res * np.hypot(dx, dy)))
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    w = np.concatenate(weights)
    graph = coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                       shape=(nx * ny, nx * ny)).tocsr()
    dist, pred = dijkstra(graph, indices=idx[ia], return_predecessors=True)
    if not np.isfinite(dist[idx[ib]]):
        return None
    chain = [idx[ib]]
    while chain[-1] != idx[ia]:
        chain.append(pred[chain[-1]])
    cells = np.array(chain[::-1])
    path = pts[cells]
    path[0], path[-1] = a, b
    return path


def _prune(path: np.ndarray, caps: Capsules, clear: float) -> np.ndarray:
    """Greedy line-of-sight pruning: from each kept vertex jump to the farthest visible one."""
    out = [path[0]]
    i = 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and not _visible(path[i], path[j], caps, clear):
            j -= 1
        out.append(path[j])
        i = j
    return np.array(out)


class Polyline:
    """A preferred path with its arc-length table, made once per episode: the one projection
    and resampling of the experts' reference and of LiveNet's features.

    :meth:`points` resamples many arc lengths at once (numpy); :meth:`point` and
    :meth:`project` handle one arc length or one position per call in plain floats, with the
    same operations as numpy's (``tests/test_paths.py`` checks them to the bit): a path has a
    handful of vertices, on which numpy's per-call overhead costs more than the arithmetic.
    """

    def __init__(self, path: np.ndarray) -> None:
        self.path = np.asarray(path, dtype=float)
        self._start = self.path[:-1]
        self._seg = np.diff(self.path, axis=0)
        self._seg_len = np.linalg.norm(self._seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length = float(self.cum[-1])
        self._vertices: list[tuple[float, float]] = [(x, y) for x, y in self.path.tolist()]
        self._cum: list[float] = self.cum.tolist()
        self._segments = list(zip(self._start.tolist(), self._seg.tolist(),
                                  self._seg_len.tolist(), self._cum[:-1], strict=True))

    def points(self, s: np.ndarray) -> np.ndarray:
        """Points at arc lengths ``s`` (clipped to the path): (len(s), 2)."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        return np.stack([np.interp(s, self.cum, self.path[:, 0]),
                         np.interp(s, self.cum, self.path[:, 1])], axis=1)

    def point(self, s: float) -> tuple[float, float]:
        """:meth:`points` at one arc length: numpy's ``interp`` on the clipped ``s``, step for
        step (the last vertex at or before ``s``, that vertex itself where ``s`` falls on it)."""
        s = min(max(s, 0.0), self.length)
        cum, vertices = self._cum, self._vertices
        j = bisect.bisect_right(cum, s) - 1
        if j >= len(cum) - 1 or cum[j] == s:
            return vertices[j]
        (x0, y0), (x1, y1), c0, c1 = vertices[j], vertices[j + 1], cum[j], cum[j + 1]
        return ((x1 - x0) / (c1 - c0) * (s - c0) + x0, (y1 - y0) / (c1 - c0) * (s - c0) + y0)

    def project(self, p: np.ndarray | tuple[float, float], s_min: float = 0.0
                ) -> tuple[float, float]:
        """Arc length of the closest point of the path to ``p`` at or beyond ``s_min``, and the
        distance to it. ``s_min`` keeps progress monotone where a path passes near itself."""
        px, py = float(p[0]), float(p[1])
        best: tuple[float, float] | None = None
        for (sx, sy), (gx, gy), seg_len, cum in self._segments:
            t = segment_parameter(px, py, sx, sy, gx, gy, seg_len * seg_len, FLOAT_OPS)
            s = max(cum + t * seg_len, s_min)
            qx, qy = self.point(s)
            dist = math.sqrt((qx - px) * (qx - px) + (qy - py) * (qy - py))
            if best is None or dist < best[1]:  # the first of equal distances, as argmin
                best = (s, dist)
        if best is None:
            raise ValueError("Polyline.project: a path of one vertex has no segment")
        return best
