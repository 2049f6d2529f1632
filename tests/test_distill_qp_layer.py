"""The differentiable QP layer: exact solutions, KKT gradients against finite differences, the
documented fallback, and the same rows as the runtime's builder."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import qpsolvers  # noqa: E402

from distill.qp_layer import policy_qp, solve_qp2  # noqa: E402
from distill.qp_spec import QpSpec, liveness_row_terms  # noqa: E402
from mpc_smg.barriers import BarrierTerms, hocbf_rows  # noqa: E402
from mpc_smg.cbf_qp import build_cbf_qp, liveness_rows  # noqa: E402
from mpc_smg.liveness import LivenessTerms  # noqa: E402


def _random_problem(rng: np.random.Generator, rows: int = 6) -> tuple[np.ndarray, ...]:
    G = rng.normal(size=(rows, 2))
    h = rng.uniform(0.05, 1.0, size=rows)  # u = 0 strictly feasible
    u_ref = rng.normal(scale=1.5, size=2)
    return u_ref, G, h


def _reference(u_ref: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x = qpsolvers.solve_qp(np.eye(2), -u_ref, G, h, solver="daqp")
    assert x is not None
    return x


def test_exact_solution_matches_an_active_set_solver() -> None:
    rng = np.random.default_rng(0)
    probs = [_random_problem(rng) for _ in range(200)]
    u_ref = torch.tensor(np.array([p[0] for p in probs]))
    G = torch.tensor(np.array([p[1] for p in probs]))
    h = torch.tensor(np.array([p[2] for p in probs]))
    u, ok = solve_qp2(u_ref, G, h)
    assert bool(ok.all())
    ref = np.array([_reference(*p) for p in probs])
    assert np.max(np.abs(u.numpy() - ref)) < 1e-9
    # every active-set size occurs in this sample (0, 1 and 2 active rows)
    active = ((G @ u[..., None]).squeeze(-1) - h).abs() < 1e-9
    assert {0, 1, 2} <= set(active.sum(1).tolist())


@pytest.mark.parametrize("active", [0, 1, 2])
def test_gradients_match_finite_differences(active: int) -> None:
    rng = np.random.default_rng(10 + active)
    for _ in range(200):  # find a problem with the wanted number of active rows, away from kinks
        u_ref, G, h = _random_problem(rng, rows=4)
        x = _reference(u_ref, G, h)
        slack = h - G @ x
        if int(np.sum(slack < 1e-9)) == active and np.all((slack < 1e-9) | (slack > 1e-2)):
            break
    else:
        pytest.fail("no suitable random problem")
    args = tuple(torch.tensor(a, requires_grad=True) for a in (u_ref, G, h))

    def f(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return solve_qp2(a[None], b[None], c[None])[0][0]

    assert torch.autograd.gradcheck(f, args, eps=1e-7, atol=1e-6, rtol=1e-5)


def test_penalty_gradients_through_the_cbf_rows() -> None:
    """d u / d (p1, p2, p_slow, p_fast, u_ref) of the whole policy QP by finite differences."""
    rng = np.random.default_rng(3)
    K, M = 2, 1
    terms = {
        "obs_b": torch.tensor([[0.05, 0.4, 0.02]]), "obs_lf": torch.tensor([[-0.08, 0.1, -0.05]]),
        "obs_lf2": torch.tensor([[0.12, 0.1, 0.09]]),
        "obs_lglf": torch.tensor(rng.normal(scale=0.3, size=(1, K + M, 2))),
        "obs_mask": torch.tensor([[1.0, 1.0, 1.0]]), "live_b": torch.tensor([[0.8]]),
        "live_lf": torch.tensor([[0.0]]), "live_lg": torch.tensor([[[0.0, -0.8]]]),
        "live_delta": torch.tensor([[-1.0]]), "live_mask": torch.tensor([[1.0]]),
        "lb": torch.tensor([[-0.5, -0.1]]), "ub": torch.tensor([[0.5, 0.1]]),
    }
    terms = {k: v.double() for k, v in terms.items()}
    spec = QpSpec(liveness_margin=0.5)
    params = [torch.tensor([v], dtype=torch.float64, requires_grad=True)
              for v in (0.7, 1.3, 0.2, 2.0)]
    u_ref = torch.tensor([[0.2, 0.09]], dtype=torch.float64, requires_grad=True)

    def f(ur: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor, ps: torch.Tensor,
          pf: torch.Tensor) -> torch.Tensor:
        return policy_qp(ur, p1, p2, ps, pf, terms, spec)[0]

    _, code = policy_qp(u_ref, *params, terms, spec)
    assert int(code[0]) == 0
    assert torch.autograd.gradcheck(f, (u_ref, *params), eps=1e-7, atol=1e-6, rtol=1e-5)


def test_fallback_stages_drop_liveness_then_brake() -> None:
    base = {
        "obs_b": [[1.0]], "obs_lf": [[0.0]],
        "obs_lf2": [[0.0]], "obs_lglf": [[[0.0, 1.0]]],
        "obs_mask": [[1.0]], "live_b": [[-5.0]],
        "live_lf": [[0.0]], "live_lg": [[[0.0, -1.0]]],
        "live_delta": [[-1.0]], "live_mask": [[1.0]],
        "lb": [[-0.5, -0.1]], "ub": [[0.5, 0.1]],
    }
    t = {k: torch.tensor(v, dtype=torch.float64) for k, v in base.items()}
    one = torch.ones(1, dtype=torch.float64)
    # yielding row: u_a <= p * b = -5, infeasible with a >= -0.1: saturated to the box, the
    # robot brakes as hard as it can (stage 0, the row kept) ...
    u, code = policy_qp(torch.zeros(1, 2, dtype=torch.float64), one, one, one, one, t,
                        QpSpec(liveness_margin=0.0))
    assert int(code[0]) == 0
    assert torch.allclose(u, torch.tensor([[0.0, -0.1]], dtype=torch.float64), atol=1e-12)
    # ... without saturation the liveness row is dropped (stage 2)
    spec = QpSpec(liveness_margin=0.0, saturate_liveness=False)
    u, code = policy_qp(torch.zeros(1, 2, dtype=torch.float64), one, one, one, one, t, spec)
    assert int(code[0]) == 2 and torch.allclose(u, torch.zeros(1, 2, dtype=torch.float64))
    # obstacle row -u_a <= -1 (a >= 1) is infeasible too -> brake (0, lb_a)
    t["obs_lglf"] = torch.tensor([[[0.0, 1.0]]], dtype=torch.float64)
    t["obs_b"] = torch.tensor([[-1.0]], dtype=torch.float64)
    u, code = policy_qp(torch.zeros(1, 2, dtype=torch.float64), one, one, one, one, t, spec)
    assert int(code[0]) == 3
    assert u.tolist() == [[0.0, -0.1]]


def test_conflicting_roles_drop_the_leader_rows_first() -> None:
    """Yield to one robot (a <= -0.05) and lead another (a >= 0.05): keep the yield row."""
    base = {
        "obs_b": [[1.0]], "obs_lf": [[0.0]], "obs_lf2": [[0.0]], "obs_lglf": [[[0.0, 0.0]]],
        "obs_mask": [[0.0]],
        "live_b": [[-0.05, -0.05]], "live_lf": [[0.0, 0.0]],
        "live_lg": [[[0.0, -1.0], [0.0, 1.0]]], "live_delta": [[-1.0, 1.0]],
        "live_mask": [[1.0, 1.0]], "lb": [[-0.5, -0.1]], "ub": [[0.5, 0.1]],
    }
    t = {k: torch.tensor(v, dtype=torch.float64) for k, v in base.items()}
    one = torch.ones(1, dtype=torch.float64)
    u, code = policy_qp(torch.zeros(1, 2, dtype=torch.float64), one, one, one, one, t,
                        QpSpec(liveness_margin=0.0))
    assert int(code[0]) == 1
    assert abs(float(u[0, 1]) + 0.05) < 1e-12


def test_rows_are_the_runtime_builders_rows() -> None:
    """hocbf_rows on tensors and the tensor liveness formula give build_cbf_qp's rows."""
    rng = np.random.default_rng(5)
    n = 4
    terms = BarrierTerms(rng.normal(size=n), rng.normal(size=n), rng.uniform(size=n),
                         rng.normal(size=(n, 2)))
    live = [LivenessTerms(0.7, 0.0, np.array([0.0, 2.0]), -1.0),
            LivenessTerms(0.2, 0.0, np.array([0.0, -1.5]), 1.0)]
    p1, p2, ps, pf, margin = 0.8, 1.7, 0.3, 2.5, 0.9
    shifted = []
    p_live = []
    for lt in live:
        b, p = liveness_row_terms(lt.b, lt.delta, ps, pf, margin)
        shifted.append(LivenessTerms(b, lt.lf, lt.lg, lt.delta))
        p_live.append(p)
    problem = build_cbf_qp(np.zeros(2), terms, p1, p2,
                           (np.array([-1.0, -1.0]), np.array([1.0, 1.0])),
                           liveness_rows(shifted, np.array(p_live)))
    tt = BarrierTerms(*(torch.tensor(np.asarray(a)) for a in (terms.b, terms.lf, terms.lf2,
                                                               terms.lglf)))
    f64 = torch.float64
    G_o, h_o = hocbf_rows(tt, torch.tensor(p1, dtype=f64), torch.tensor(p2, dtype=f64))
    b_t = torch.tensor([lt.b for lt in live], dtype=f64)
    d_t = torch.tensor([lt.delta for lt in live], dtype=f64)
    b_s, p_t = liveness_row_terms(b_t, d_t, torch.tensor(ps, dtype=f64),
                                  torch.tensor(pf, dtype=f64), margin)
    lg_t = torch.tensor(np.array([lt.lg for lt in live]))
    G = torch.cat([G_o, -lg_t]).numpy()
    h = torch.cat([h_o, torch.zeros(2, dtype=torch.float64) + p_t * b_s]).numpy()
    assert problem.G is not None and problem.h is not None
    np.testing.assert_allclose(problem.G, G, rtol=0, atol=1e-15)
    np.testing.assert_allclose(problem.h, h, rtol=0, atol=1e-15)
    assert np.isclose(shifted[0].b, 0.7 - margin) and np.isclose(shifted[1].b, 0.2)
    assert p_live == [ps, pf]


def test_saturated_liveness_rows_are_the_same_in_numpy_and_torch() -> None:
    from distill.qp_spec import saturate_rows

    G = np.array([[0.0, 2.0], [0.0, -3.0], [1.0, 0.5]])
    h = np.array([-1.0, -1.0, 5.0])
    lb, ub = np.array([-0.5, -0.1]), np.array([0.5, 0.1])
    np.testing.assert_allclose(saturate_rows(G, h, lb, ub), [-0.2, -0.3, 5.0], atol=1e-15)
    t = saturate_rows(*(torch.tensor(a)[None] for a in (G, h, lb, ub)))
    np.testing.assert_allclose(t[0].numpy(), [-0.2, -0.3, 5.0], atol=1e-15)
    # with saturation an impossible yield row becomes "brake as hard as allowed" (stage 0)
    base = {
        "obs_b": [[1.0]], "obs_lf": [[0.0]], "obs_lf2": [[0.0]], "obs_lglf": [[[0.0, 0.0]]],
        "obs_mask": [[0.0]], "live_b": [[-5.0]], "live_lf": [[0.0]],
        "live_lg": [[[0.0, -1.0]]], "live_delta": [[-1.0]], "live_mask": [[1.0]],
        "lb": [[-0.5, -0.1]], "ub": [[0.5, 0.1]],
    }
    tt = {k: torch.tensor(v, dtype=torch.float64) for k, v in base.items()}
    one = torch.ones(1, dtype=torch.float64)
    u, code = policy_qp(torch.zeros(1, 2, dtype=torch.float64), one, one, one, one, tt,
                        QpSpec(liveness_margin=0.0, saturate_liveness=True))
    assert int(code[0]) == 0 and abs(float(u[0, 1]) + 0.1) < 1e-12
