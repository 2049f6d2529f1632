r"""The differentiable QP layer (torch; training only).

Why not a library. The QP has two variables (``omega, a``) and ~15 rows, ``P = I``: its solution
is the Euclidean projection of ``u_ref`` onto a convex polygon. qpth and cvxpylayers solve a
general QP per sample with an interior-point method (tolerance ~1e-6..1e-8, milliseconds per
batch, and an extra install), and proxsuite's torch layer is not in its wheels. Here the QP is
solved **exactly** and batch-vectorised instead, by enumerating the candidates of every active
set of size 0, 1 and 2 (a projection onto a polygon is ``u_ref`` itself, the projection onto
one edge line, or a vertex):

* ``A = {}``: ``u = u_ref``;
* ``A = {i}``: ``u = u_ref - (g_i . u_ref - h_i) / |g_i|^2 g_i``;
* ``A = {i, j}``: ``u`` solves ``[g_i; g_j] u = [h_i; h_j]``.

The solution is the feasible candidate closest to ``u_ref`` (the true projection is among the
candidates and is feasible; every other feasible point is farther). Each candidate is the
closed-form solution of the KKT system of its active set, so autograd through the selected
candidate *is* implicit differentiation of the KKT system at the solution (exact gradients
wherever the active set is locally constant, the usual OptNet assumption). It matches the
runtime's PIQP answer to solver tolerance (tested to 1e-5 on held-out samples) and its
gradients are tested against finite differences.

The shield's stages (:mod:`mpc_smg.control.safety.shield`, the model's ``SafetySpec``) are applied
as at run time: each sample takes the answer of the first stage whose QP is feasible (the same rows
and boxes, built by the same functions), else braking (``u = (0, lb_a)``, which is
:func:`mpc_smg.model.dynamics.braking_control` since ``lb_a = -min(a_max, v / dt)``). The runtime
also requires the braking invariant to hold after the answer; a training sample does not carry
the whole map, so here a stage is accepted on feasibility alone (see the shield's docstring for
why the two policies agree wherever the invariant holds).
"""

from __future__ import annotations

import torch

from distill.qp_spec import QpSpec
from mpc_smg.control.safety import FEASIBILITY_TOL, SafetySpec, hocbf_rows, liveness_rows, stage_box
from mpc_smg.control.safety import stage_rows as shield_stage_rows

__all__ = ["policy_qp", "solve_qp2"]

_PAIRS: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}


def _pairs(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    if n not in _PAIRS:
        i, j = torch.triu_indices(n, n, offset=1)
        _PAIRS[n] = (i, j)
    i, j = _PAIRS[n]
    return i.to(device), j.to(device)


def solve_qp2(u_ref: torch.Tensor, G: torch.Tensor, h: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """``argmin |u - u_ref|^2 s.t. G u <= h`` for a batch: ``u_ref`` (B, 2), ``G`` (B, R, 2),
    ``h`` (B, R). Rows with ``G = 0`` (and ``h >= 0``) are inactive padding.

    Returns ``u`` (B, 2) and ``feasible`` (B,) bool. For an infeasible sample ``u`` is the
    least-violating candidate (its value is not used by :func:`policy_qp`).
    """
    B, R, _ = G.shape
    dtype = G.dtype
    gg = (G * G).sum(-1)  # (B, R)
    valid1 = gg > 1e-20
    gu = (G * u_ref[:, None, :]).sum(-1)
    step = (gu - h) / torch.where(valid1, gg, torch.ones_like(gg))
    c1 = u_ref[:, None, :] - step[..., None] * G  # (B, R, 2)
    i, j = _pairs(R, G.device)
    Gi, Gj = G[:, i], G[:, j]
    det = Gi[..., 0] * Gj[..., 1] - Gi[..., 1] * Gj[..., 0]
    valid2 = det.abs() > 1e-10 * torch.sqrt(gg[:, i] * gg[:, j])
    dets = torch.where(valid2, det, torch.ones_like(det))
    hi, hj = h[:, i], h[:, j]
    c2 = torch.stack([(hi * Gj[..., 1] - hj * Gi[..., 1]) / dets,
                      (Gi[..., 0] * hj - Gj[..., 0] * hi) / dets], dim=-1)
    cand = torch.cat([u_ref[:, None, :], c1, c2], dim=1)  # (B, C, 2)
    valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=G.device), valid1, valid2], 1)
    with torch.no_grad():
        viol = (torch.einsum("bcd,brd->bcr", cand, G) - h[:, None, :]).amax(-1)
        scale = 1.0 + h.abs().amax(-1, keepdim=True)
        rel = torch.where(valid, viol / scale, torch.full_like(viol, torch.inf))
        feasible = rel <= FEASIBILITY_TOL
        dist = ((cand - u_ref[:, None, :]) ** 2).sum(-1)
        key = torch.where(feasible, dist, torch.full_like(dist, torch.inf))
        any_feasible = feasible.any(1)
        best = torch.where(any_feasible, key.argmin(1), rel.argmin(1))
    u = cand[torch.arange(B, device=G.device), best]
    return u.to(dtype), any_feasible


def _box_rows(lb: torch.Tensor, ub: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    B = lb.shape[0]
    eye = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=lb.dtype,
                       device=lb.device)
    G = eye.expand(B, 4, 2)
    h = torch.stack([ub[:, 0], -lb[:, 0], ub[:, 1], -lb[:, 1]], dim=1)
    return G, h


def policy_qp(u_ref: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor,
              p_slow: torch.Tensor | None, p_fast: torch.Tensor | None,
              t: dict[str, torch.Tensor], qp: QpSpec, safety: SafetySpec
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The controller's ``u`` (B, 2) and its :class:`~mpc_smg.control.safety.Fallback` code (B,):
    the shield's stages in order, each sample taking the first feasible one (see the module
    docstring). ``t``: the padded terms of :mod:`distill.features`."""
    B = u_ref.shape[0]
    m_o = t["obs_mask"]
    G_o, h_o = hocbf_rows(t["obs_b"], t["obs_lf"], t["obs_lf2"], t["obs_lglf"], p1[:, None],
                          p2[:, None])
    G_o, h_o = G_o * m_o[..., None], h_o * m_o + (1.0 - m_o)  # padding: 0 u <= 1
    if qp.liveness and p_slow is not None and p_fast is not None:
        G_l, h_l = liveness_rows(t["live_b"], t["live_lf"], t["live_lg"], t["live_delta"],
                                 p_slow[:, None], p_fast[:, None], qp.liveness_margin)
        m_l = t["live_mask"]
    else:
        G_l, h_l = torch.zeros_like(t["live_lg"]), torch.ones_like(t["live_b"])
        m_l = torch.zeros_like(t["live_mask"])
    u = torch.stack([torch.zeros_like(t["lb"][:, 0]), t["lb"][:, 1]], dim=1)  # braking
    code = torch.full((B,), 8, dtype=torch.long, device=u_ref.device)  # Fallback.BRAKE
    pending = torch.arange(B, device=u_ref.device)
    for stage in safety.stage_list():
        if len(pending) == 0:
            break
        lb, ub = stage_box(stage.box, t["lb"][pending], t["ub"][pending], torch)
        G_s, h_s = shield_stage_rows(stage, G_l[pending], h_l[pending],
                                     t["live_delta"][pending], m_l[pending], lb, ub)
        G_b, h_b = _box_rows(lb, ub)
        ur = torch.minimum(torch.maximum(u_ref[pending], lb), ub)  # as step_qp clips
        sol, ok = solve_qp2(ur, torch.cat([G_o[pending], G_s, G_b], 1),
                            torch.cat([h_o[pending], h_s, h_b], 1))
        done = pending[ok]
        u = u.index_put((done,), sol[ok])
        code = code.index_put((done,), torch.full_like(done, int(stage.code)))
        pending = pending[~ok]
    return u, code
