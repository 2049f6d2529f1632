"""The differentiable QP layer: exact solutions, KKT gradients against finite differences, the
documented fallback, and the same rows as the runtime's builder."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import qpsolvers  # noqa: E402

from distill.features import FeatureSpec, StepTerms, pad_terms  # noqa: E402
from distill.qp_layer import policy_qp, solve_qp2  # noqa: E402
from distill.qp_spec import QpSpec  # noqa: E402
from mpc_smg.control.safety import Fallback, SafetySpec, saturate_rows  # noqa: E402
from mpc_smg.model.barriers import BarrierTerms  # noqa: E402
from mpc_smg.model.liveness import LivenessTerms  # noqa: E402

SAFETY = SafetySpec()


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
        return policy_qp(ur, p1, p2, ps, pf, terms, spec, SAFETY)[0]

    _, code = policy_qp(u_ref, *params, terms, spec, SAFETY)
    assert int(code[0]) == Fallback.NONE
    assert torch.autograd.gradcheck(f, (u_ref, *params), eps=1e-7, atol=1e-6, rtol=1e-5)


def _terms(**over: list) -> dict[str, torch.Tensor]:
    base = {
        "obs_b": [[1.0]], "obs_lf": [[0.0]], "obs_lf2": [[0.0]], "obs_lglf": [[[0.0, 0.0]]],
        "obs_mask": [[1.0]], "live_b": [[-5.0]], "live_lf": [[0.0]],
        "live_lg": [[[0.0, -1.0]]], "live_delta": [[-1.0]], "live_mask": [[1.0]],
        "lb": [[-0.5, -0.1]], "ub": [[0.5, 0.1]],
    }
    return {k: torch.tensor(v, dtype=torch.float64) for k, v in {**base, **over}.items()}


def _policy(t: dict[str, torch.Tensor], margin: float = 0.0) -> tuple[list, int]:
    one = torch.ones(1, dtype=torch.float64)
    u, code = policy_qp(torch.zeros(1, 2, dtype=torch.float64), one, one, one, one, t,
                        QpSpec(liveness_margin=margin), SAFETY)
    return u[0].tolist(), int(code[0])


def test_an_impossible_yield_row_is_saturated_then_an_impossible_obstacle_row_brakes() -> None:
    # yielding row: u_a <= p * b = -5, infeasible with a >= -0.1: saturated to the box, the
    # robot brakes as hard as it can, keeping the row
    u, code = _policy(_terms())
    assert code == Fallback.LIVENESS_SATURATED and u == pytest.approx([0.0, -0.1], abs=1e-12)
    # an obstacle row -u_a <= -1 (a >= 1) is infeasible whatever the liveness rows: brake
    u, code = _policy(_terms(obs_lglf=[[[0.0, 1.0]]], obs_b=[[-1.0]]))
    assert code == Fallback.BRAKE and u == [0.0, -0.1]


def test_conflicting_roles_drop_the_leader_rows_first() -> None:
    """Yield to one robot (a <= -0.05) and lead another (a >= 0.05): each row fits the box, so
    saturation changes nothing; dropping the leader row keeps the yield row."""
    u, code = _policy(_terms(obs_mask=[[0.0]], live_b=[[-0.05, -0.05]], live_lf=[[0.0, 0.0]],
                             live_lg=[[[0.0, -1.0], [0.0, 1.0]]], live_delta=[[-1.0, 1.0]],
                             live_mask=[[1.0, 1.0]]))
    assert code == Fallback.LEADER_ROWS_DROPPED and u[1] == pytest.approx(-0.05, abs=1e-12)


def test_saturation_is_the_same_in_numpy_and_torch() -> None:
    G = np.array([[0.0, 2.0], [0.0, -3.0], [1.0, 0.5]])
    h = np.array([-1.0, -1.0, 5.0])
    lb, ub = np.array([-0.5, -0.1]), np.array([0.5, 0.1])
    np.testing.assert_allclose(saturate_rows(G, h, lb, ub), [-0.2, -0.3, 5.0], atol=1e-15)
    t = saturate_rows(*(torch.tensor(a)[None] for a in (G, h, lb, ub)))
    np.testing.assert_allclose(t[0].numpy(), [-0.2, -0.3, 5.0], atol=1e-15)


def _random_step_terms(rng: np.random.Generator, spec: FeatureSpec) -> StepTerms:
    K, M = spec.n_capsules, spec.n_robots
    n_caps, n_rob = int(rng.integers(0, K + 1)), int(rng.integers(0, M + 1))
    n = n_caps + n_rob
    ob = BarrierTerms(rng.uniform(-0.02, 0.5, n), rng.normal(scale=0.1, size=n),
                      rng.uniform(0.0, 0.2, n), rng.normal(scale=0.3, size=(n, 2)))
    slots = sorted(rng.choice(n_rob, size=int(rng.integers(0, n_rob + 1)),
                              replace=False).tolist()) if n_rob else []
    live = [LivenessTerms(float(rng.normal()), 0.0, np.array([0.0, rng.normal(scale=5.0)]),
                          float(rng.choice([-1.0, 1.0]))) for _ in slots]
    v = rng.uniform(0.0, 0.3)
    lb = np.array([-0.5, max(-0.1, -v / 0.2)])
    ub = np.array([0.5, max(lb[1], rng.uniform(-0.1, 0.1))])
    return StepTerms(ob, n_caps, live, slots, (lb, ub))


def test_the_training_layer_is_the_runtime_shield_wherever_the_invariant_holds(tmp_path) -> None:
    """Random steps through the runtime's production path (:meth:`Policy.shield` with an
    invariant that always holds, the exact solver) and through the torch layer on the same
    padded terms: the same stage and the same control."""
    from _distill_models import write_random_model

    from distill.runtime import Policy, get_model

    policy = Policy(get_model(write_random_model(tmp_path / "m.npz")), "exact")
    spec = policy.model.features
    rng = np.random.default_rng(8)
    codes = set()
    for _ in range(400):
        terms = _random_step_terms(rng, spec)
        u_ref = rng.normal(scale=[0.5, 0.1])
        p = rng.uniform(0.2, 5.0, 4)
        out = policy.shield(u_ref, p, terms, lambda u: True)
        t = {k: torch.tensor(v)[None] for k, v in pad_terms(terms, spec).as_dict().items()}
        pt = [torch.tensor([x], dtype=torch.float64) for x in p]
        u, code = policy_qp(torch.tensor(u_ref)[None], *pt, t, policy.model.qp,
                            policy.model.safety)
        assert int(code[0]) == out.fallback
        np.testing.assert_allclose(u[0].numpy(), out.u, atol=1e-9)
        codes.add(int(code[0]))
    assert {Fallback.NONE, Fallback.LIVENESS_SATURATED} <= codes and len(codes) >= 3
