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

Infeasible problems follow the runtime's documented fallback: solve again without the liveness
rows of the conflicts the robot leads, then without any liveness row, and if that is infeasible
too, brake (``u = (0, lb_a)``, which is :func:`mpc_smg.dynamics.braking_control` since
``lb_a = -min(a_max, v / dt)``).
"""

from __future__ import annotations

import torch

from distill.qp_spec import QpSpec, liveness_row_terms, saturate_rows
from mpc_smg.barriers import BarrierTerms, hocbf_rows

__all__ = ["FEASIBILITY_TOL", "cbf_rows", "policy_qp", "solve_qp2"]

FEASIBILITY_TOL = 1.0e-9
"""Relative row violation ``(G u - h) / (1 + max|h|)`` below which a candidate is feasible."""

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


def cbf_rows(p1: torch.Tensor, p2: torch.Tensor, p_slow: torch.Tensor | None,
             p_fast: torch.Tensor | None, t: dict[str, torch.Tensor], spec: QpSpec,
             live_mask: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Obstacle rows ``(G_o, h_o)`` (B, K+M, ...) and liveness rows ``(G_l, h_l)`` (B, M, ...),
    padding neutralised (``G = 0, h = 1``). ``t``: the padded terms of :mod:`distill.features`;
    ``live_mask`` overrides ``t["live_mask"]`` (to drop some liveness rows)."""
    # hocbf_rows is plain arithmetic: the same function on tensors as on numpy arrays
    terms = BarrierTerms(b=t["obs_b"], lf=t["obs_lf"], lf2=t["obs_lf2"],  # type: ignore[arg-type]
                         lglf=t["obs_lglf"])  # type: ignore[arg-type]
    G_o, h_o = hocbf_rows(terms, p1[:, None], p2[:, None])
    m_o = t["obs_mask"]
    G_o = G_o * m_o[..., None]
    h_o = h_o * m_o + (1.0 - m_o)
    m_l = t["live_mask"] if live_mask is None else live_mask
    if spec.liveness and p_slow is not None and p_fast is not None:
        b_shift, p = liveness_row_terms(t["live_b"], t["live_delta"], p_slow[:, None],
                                        p_fast[:, None], spec.liveness_margin)
        G_l = -t["live_lg"] * m_l[..., None]
        h_l = (t["live_lf"] + p * b_shift) * m_l + (1.0 - m_l)
        if spec.saturate_liveness:
            h_l = saturate_rows(G_l, h_l, t["lb"], t["ub"])
    else:
        G_l = torch.zeros_like(t["live_lg"])
        h_l = torch.ones_like(t["live_b"])
    return G_o, h_o, G_l, h_l


def policy_qp(u_ref: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor,
              p_slow: torch.Tensor | None, p_fast: torch.Tensor | None,
              t: dict[str, torch.Tensor], spec: QpSpec) -> tuple[torch.Tensor, torch.Tensor]:
    """The controller's ``u`` (B, 2) and fallback stage (B,), the runtime's semantics
    (:meth:`distill.runtime.Policy.step`): 0 the full QP; 1 without the liveness rows of the
    conflicts this robot leads (keep yielding, which only slows it down); 2 without any liveness
    row; 3 braking."""
    lb, ub = t["lb"], t["ub"]
    u_ref = torch.minimum(torch.maximum(u_ref, lb), ub)  # as build_cbf_qp does
    G_b, h_b = _box_rows(lb, ub)
    G_o, h_o, G_l, h_l = cbf_rows(p1, p2, p_slow, p_fast, t, spec)
    u, ok = solve_qp2(u_ref, torch.cat([G_o, G_l, G_b], 1), torch.cat([h_o, h_l, h_b], 1))
    stage = torch.zeros(u_ref.shape[0], dtype=torch.long, device=u_ref.device)
    if bool(ok.all()):
        return u, stage
    m_all = t["live_mask"] if spec.liveness else torch.zeros_like(t["live_mask"])
    m_yield = m_all * (t["live_delta"] < 0)
    has_lead = (m_all - m_yield).sum(1) > 0
    has_live = m_all.sum(1) > 0
    # stage 1: only where leader rows exist (else it is the same problem as stage 0)
    _, _, G_y, h_y = cbf_rows(p1, p2, p_slow, p_fast, t, spec, live_mask=m_yield)
    u1, ok1 = solve_qp2(u_ref, torch.cat([G_o, G_y, G_b], 1), torch.cat([h_o, h_y, h_b], 1))
    ok1 = ok1 & has_lead
    u2, ok2 = solve_qp2(u_ref, torch.cat([G_o, G_b], 1), torch.cat([h_o, h_b], 1))
    ok2 = ok2 & has_live
    brake = torch.stack([torch.zeros_like(lb[:, 0]), lb[:, 1]], dim=1)
    out = torch.where(ok[:, None], u, torch.where(ok1[:, None], u1,
                                                  torch.where(ok2[:, None], u2, brake)))
    stage = torch.where(ok, stage, torch.where(ok1, stage + 1, torch.where(ok2, stage + 2,
                                                                            stage + 3)))
    return out, stage
