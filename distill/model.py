r"""LiveNet and BarrierNet (torch; training only). The runtime has a numpy copy of the forward
pass (:mod:`distill.runtime`) that reads the exported weights.

Architecture (the paper: "a single linear layer with 256 nodes followed by three parallel
linear layers, F_r, F_o, F_l, each with 64 nodes", ReLU between layers). Each head is
``Linear(256, 64) -> ReLU -> Linear(64, out)``: the 64-node layer the paper names, and a final
linear map to the head's outputs (a 64-node head needs one to produce 2 numbers)::

    z (scaled) -> Linear(n, 256) -> ReLU -+-> F_r: 64 -> ReLU -> 2  u_ref = out * (w_max, a_max)
                                          +-> F_o: 64 -> ReLU -> 2  (p1, p2) in [floor, max]
                                          +-> F_l: 64 -> ReLU -> 2  (p_slow, p_fast) in [floor, max]

Penalties: :func:`mpc_smg.control.safety.rows.penalty` (the runtime's function): ``softplus(out) +
floor``, or ``floor + (max - floor) sigmoid(out)`` with a ``penalty_max``
(:class:`distill.qp_spec.QpSpec`).

BarrierNet is the same network without ``F_l`` (and its QP has no liveness rows). The outputs
then enter :func:`distill.qp_layer.policy_qp`.
"""

from __future__ import annotations

import torch
from torch import nn

from distill.qp_layer import policy_qp
from distill.qp_spec import QpSpec
from mpc_smg.control.safety import SafetySpec, penalty

__all__ = ["HEAD", "HIDDEN", "LiveNet", "head_names"]

HIDDEN = 256
HEAD = 64


def head_names(liveness: bool) -> list[str]:
    return ["ref", "obstacle", "liveness"] if liveness else ["ref", "obstacle"]


class LiveNet(nn.Module):
    """LiveNet (``liveness=True``) or BarrierNet (``liveness=False``)."""

    u_scale: torch.Tensor
    z_mean: torch.Tensor
    z_scale: torch.Tensor

    def __init__(self, n_features: int, u_scale: tuple[float, float], qp: QpSpec,
                 safety: SafetySpec, hidden: int = HIDDEN, head: int = HEAD) -> None:
        super().__init__()
        self.qp = qp
        self.safety = safety
        self.shared = nn.Linear(n_features, hidden)
        self.heads = nn.ModuleDict({
            name: nn.Sequential(nn.Linear(hidden, head), nn.ReLU(), nn.Linear(head, 2))
            for name in head_names(qp.liveness)})
        self.register_buffer("u_scale", torch.tensor(u_scale, dtype=torch.float64))
        self.register_buffer("z_mean", torch.zeros(n_features, dtype=torch.float64))
        self.register_buffer("z_scale", torch.ones(n_features, dtype=torch.float64))

    def set_scaler(self, mean: torch.Tensor, scale: torch.Tensor) -> None:
        self.z_mean.copy_(mean)
        self.z_scale.copy_(scale)

    def layer(self, head: str, index: int) -> nn.Linear:
        """Linear layer ``index`` (0: 256 -> 64, 2: 64 -> 2) of head ``head``."""
        seq = self.heads[head]
        assert isinstance(seq, nn.Sequential)
        lin = seq[index]
        assert isinstance(lin, nn.Linear)
        return lin

    def _penalty(self, raw: torch.Tensor) -> torch.Tensor:
        return penalty(raw, self.qp.penalty_floor, self.qp.penalty_max, torch)

    def outputs(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """Head outputs in physical units: ``u_ref`` (B, 2), ``p1, p2, p_slow, p_fast`` (B,)."""
        x = torch.relu(self.shared((z - self.z_mean) / self.z_scale))
        out = {"u_ref": self.heads["ref"](x) * self.u_scale}
        po = self._penalty(self.heads["obstacle"](x))
        out["p1"], out["p2"] = po[:, 0], po[:, 1]
        if self.qp.liveness:
            pl = self._penalty(self.heads["liveness"](x))
            out["p_slow"], out["p_fast"] = pl[:, 0], pl[:, 1]
        return out

    def forward(self, z: torch.Tensor, terms: dict[str, torch.Tensor]
                ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """``u`` (B, 2) after the QP layer, the fallback code (B,) and the head outputs."""
        out = self.outputs(z)
        u, code = policy_qp(out["u_ref"], out["p1"], out["p2"], out.get("p_slow"),
                            out.get("p_fast"), terms, self.qp, self.safety)
        return u, code, out
