""":class:`mpc_smg.model.paths.Polyline`: its plain-float :meth:`~Polyline.point` and
:meth:`~Polyline.project` give the bits of the vectorised numpy definitions (``np.interp`` on
the arc-length table, and the projection on every segment at once)."""

from __future__ import annotations

import numpy as np

from mpc_smg.model.geometry import NUMPY_OPS, segment_parameter
from mpc_smg.model.paths import Polyline


def _project(line: Polyline, p: np.ndarray, s_min: float) -> tuple[float, float]:
    """The projection as one numpy expression over every segment."""
    a, g = line.path[:-1], np.diff(line.path, axis=0)
    seg_len = np.linalg.norm(g, axis=1)
    t = segment_parameter(p[0], p[1], a[:, 0], a[:, 1], g[:, 0], g[:, 1], seg_len**2, NUMPY_OPS)
    s = np.maximum(line.cum[:-1] + t * seg_len, s_min)
    dist = np.linalg.norm(line.points(s) - p, axis=1)
    k = int(np.argmin(dist))
    return float(s[k]), float(dist[k])


def _paths(rng: np.random.Generator) -> list[np.ndarray]:
    out = [np.array([[0.0, 0.0], [1.0, 0.0]])]
    for _ in range(30):
        pts = np.cumsum(rng.normal(size=(int(rng.integers(2, 9)), 2)), axis=0)
        if len(pts) > 2 and rng.random() < 0.3:
            pts = np.insert(pts, 1, pts[1], axis=0)  # a repeated vertex: a zero-length segment
        out.append(pts)
    return out


def test_point_and_project_are_the_vectorised_ones_to_the_bit() -> None:
    rng = np.random.default_rng(0)
    for path in _paths(rng):
        line = Polyline(path)
        s = np.concatenate([rng.uniform(-1.0, line.length + 1.0, 40), line.cum,
                            [0.0, line.length, -0.0]])
        want = line.points(s)
        got = np.array([line.point(float(x)) for x in s])
        assert np.array_equal(got, want), path
        for _ in range(20):
            p = rng.normal(size=2) * 3.0
            s_min = float(rng.choice([0.0, rng.uniform(0.0, line.length)]))
            assert line.project(p, s_min) == _project(line, p, s_min), (path, p, s_min)
