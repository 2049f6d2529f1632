r"""The constants of LiveNet's and BarrierNet's QP, saved with every model.

The rows themselves are :func:`mpc_smg.control.safety.rows.hocbf_rows` (every capsule and robot) and
:func:`mpc_smg.control.safety.rows.liveness_rows` (every conflict), and the penalties come from the
raw head outputs through :func:`mpc_smg.control.safety.rows.penalty`: one definition for the runtime
(numpy) and the training layer (torch). Which rows each shield stage keeps is the model's
:class:`mpc_smg.control.safety.SafetySpec`. BarrierNet has no liveness rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from distill.errors import ModelFileError
from mpc_smg.model.liveness import TIME_MARGIN

__all__ = ["QP_SPEC_VERSION", "QpSpec"]

QP_SPEC_VERSION = 2
"""2: saturation is a shield stage (:mod:`mpc_smg.control.safety.shield`), not a flag."""


@dataclass(frozen=True)
class QpSpec:
    """Constants of the QP layer (one default per field, here)."""

    liveness: bool = True
    """LiveNet: True. BarrierNet (the ablation): False, no liveness rows."""
    liveness_margin: float = TIME_MARGIN
    """s; ``tau`` of the liveness rows: the expert's ``time_margin`` (the same default)."""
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
    version: int = QP_SPEC_VERSION

    def __post_init__(self) -> None:
        if not 0.0 <= self.liveness_margin <= 10.0:
            raise ValueError(f"QP spec: liveness_margin: {self.liveness_margin} not in [0, 10]")
        if not 0.0 <= self.penalty_floor <= 100.0:
            raise ValueError(f"QP spec: penalty_floor: {self.penalty_floor} not in [0, 100]")
        if self.penalty_max is not None and not self.penalty_floor < self.penalty_max <= 1e4:
            raise ValueError(f"QP spec: penalty_max: {self.penalty_max} not in "
                             f"(penalty_floor, 1e4]")

    def to_dict(self) -> dict[str, Any]:
        return {"liveness": self.liveness, "liveness_margin": self.liveness_margin,
                "penalty_floor": self.penalty_floor, "penalty_max": self.penalty_max,
                "version": self.version}

    @classmethod
    def from_dict(cls, data: Any) -> QpSpec:
        try:
            spec = cls(liveness=bool(data["liveness"]),
                       liveness_margin=float(data["liveness_margin"]),
                       penalty_floor=float(data["penalty_floor"]),
                       penalty_max=(None if data.get("penalty_max") is None
                                    else float(data["penalty_max"])),
                       version=int(data["version"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"QP spec: invalid ({exc})") from exc
        if spec.version != QP_SPEC_VERSION:
            raise ModelFileError(f"QP spec: version {spec.version} is not supported "
                                 f"({QP_SPEC_VERSION}); rebuild the model with `smg retrain`")
        return spec
