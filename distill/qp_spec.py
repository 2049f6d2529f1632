r"""The QP of LiveNet and BarrierNet: its constants and its rows, in one place.

.. math::

    u = \arg\min_u \tfrac12\|u - u_{ref}\|^2 \quad\text{s.t.}\quad
    -L_gL_f b_k\, u \le L_f^2 b_k + (p_1 + p_2) L_f b_k + p_1 p_2 b_k \;\;(\text{capsules, robots}),

    -L_g b_j\, u \le L_f b_j + p_{\delta_j} (b_j - \tau [\delta_j < 0]) \;\;(\text{conflicts}),
    \qquad lb \le u \le ub

The obstacle rows are :func:`mpc_smg.barriers.hocbf_rows` and the liveness rows are
:func:`mpc_smg.cbf_qp.liveness_rows` (the same formula, written here with plain arithmetic in
:func:`liveness_row_terms` so that it also runs on torch tensors; a test checks the two agree).
``p_delta`` is ``p_fast`` for the robot that goes first (``delta = +1``) and ``p_slow`` for the one
that yields (``delta = -1``). ``tau`` (:attr:`QpSpec.liveness_margin`) is the expert's time margin:
the yielding robot keeps ``t_ego - t_other >= tau`` rather than ``>= 0``, so its barrier is
shifted by ``tau`` (``L_f`` and ``L_g`` are unchanged). BarrierNet has no liveness rows.

The runtime builds the QP with :func:`mpc_smg.cbf_qp.build_cbf_qp` (which also clips ``u_ref``
into the box first); the training layer (:mod:`distill.qp_layer`) builds the same rows from the
same terms and clips the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from distill.errors import ModelFileError

__all__ = ["QpSpec", "liveness_row_terms", "saturate_rows"]


@dataclass(frozen=True)
class QpSpec:
    """Constants of the QP layer; saved with every model."""

    liveness: bool = True
    """LiveNet: True. BarrierNet (the ablation): False, no liveness rows."""
    liveness_margin: float = 1.0
    """s; ``tau`` above (the expert's ``time_margin`` default)."""
    penalty_floor: float = 0.2
    """Smallest value of every penalty. With ``p1 = p2 = 0`` a HOCBF row only asks
    ``b'' >= 0``, which lets two robots close in at constant speed: the expert's leader, which
    barely checks the yielder, teaches exactly that, and with a third robot it collides."""
    penalty_max: float | None = None
    """Largest value of every penalty; None (default): unbounded, ``softplus(raw) + floor``.
    Bounded: ``p = floor + (max - floor) sigmoid(raw)``. An experiment with a bound of 5/s
    (about ``1 / dt``) made the doorway worse (the network then drives to where the capped rows
    and the actuator box leave no feasible input, and braking comes too late): 24/28 instead of
    28/28 on doorway-28 (docs/distillation.md)."""
    saturate_liveness: bool = True
    """Never let a liveness row ask for more than the actuator box allows: ``h`` is raised to
    ``min over the box of G u`` (:func:`saturate_rows`), so a yielding robot that cannot slow
    down as much as its row asks brakes as hard as it can instead of losing the row (and a
    leader that cannot speed up enough accelerates fully). Wherever the QP is feasible this is
    a no-op (every row then has a point of the box that satisfies it); it only changes what
    happens where the full QP is infeasible, before the documented fallback drops rows."""
    version: int = 1

    def penalty_numpy(self, raw: Any) -> Any:
        """The penalties from the raw head outputs (numpy)."""
        import numpy as np

        if self.penalty_max is None:
            return np.logaddexp(0.0, raw) + self.penalty_floor
        return self.penalty_floor + (self.penalty_max - self.penalty_floor) * 0.5 * (
            1.0 + np.tanh(0.5 * raw))

    def to_dict(self) -> dict[str, Any]:
        return {"liveness": self.liveness, "liveness_margin": self.liveness_margin,
                "penalty_floor": self.penalty_floor, "penalty_max": self.penalty_max,
                "saturate_liveness": self.saturate_liveness, "version": self.version}

    @classmethod
    def from_dict(cls, data: Any) -> QpSpec:
        try:
            spec = cls(liveness=bool(data["liveness"]),
                       liveness_margin=float(data["liveness_margin"]),
                       penalty_floor=float(data["penalty_floor"]),
                       penalty_max=(None if data.get("penalty_max") is None
                                    else float(data["penalty_max"])),
                       saturate_liveness=bool(data.get("saturate_liveness", False)),
                       version=int(data["version"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"QP spec: invalid ({exc})") from exc
        if spec.version != 1:
            raise ModelFileError(f"QP spec: version {spec.version} is not supported (1)")
        return spec


def liveness_row_terms(b: Any, delta: Any, p_slow: Any, p_fast: Any, margin: float
                       ) -> tuple[Any, Any]:
    """``(b_shifted, p)`` for the liveness row ``-L_g b . u <= L_f b + p b_shifted``.

    Plain arithmetic (numpy arrays, floats or torch tensors): ``yield = (1 - delta) / 2``,
    ``b_shifted = b - margin * yield``, ``p = p_fast (1 - yield) + p_slow yield``.
    """
    yielding = (1.0 - delta) * 0.5
    return b - margin * yielding, p_fast * (1.0 - yielding) + p_slow * yielding



def saturate_rows(G: Any, h: Any, lb: Any, ub: Any) -> Any:
    """``max(h, min_{lb <= u <= ub} G u)`` row by row: ``G`` (..., m, 2), ``h`` (..., m),
    ``lb, ub`` (..., 2). Plain arithmetic (``min(a, b) = (a + b - |a - b|) / 2``), so numpy
    arrays and torch tensors give the same numbers."""
    a, b = G * lb[..., None, :], G * ub[..., None, :]
    lowest = ((a + b - abs(a - b)) * 0.5).sum(-1)
    return (h + lowest + abs(h - lowest)) * 0.5
