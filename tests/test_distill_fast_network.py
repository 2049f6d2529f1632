"""The compiled forward pass (:func:`distill.fast.network.forward`) against the reference's
(:meth:`distill.runtime.Policy.outputs`, numpy float64): the same function of the
float32-rounded weights to float64 round-off, and within the rounding's effect of the
reference itself, on recorded and random inputs, for both shipped models and both penalty
forms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _distill_models import write_random_model

from distill.fast.network import NetArrays, forward, rounded_policy
from distill.qp_spec import QpSpec
from distill.runtime import LiveNetController, Policy, default_model_path, get_model
from mpc_smg.scenarios import get_scenario
from mpc_smg.sim import simulate

_RECORDED: list[np.ndarray] = []


def _recorded() -> np.ndarray:
    """Every ``z`` of the reference's closed loop in the first 6 s of the intersection."""
    if not _RECORDED:
        scen = get_scenario("intersection").with_overrides(duration=6.0)
        ctrls = [LiveNetController() for _ in scen.agents]
        for ctrl in ctrls:
            outputs = ctrl.policy.outputs
            ctrl.policy.outputs = lambda z, *a, f=outputs: (_RECORDED.append(z.copy()),  # type: ignore[method-assign]
                                                            f(z, *a))[1]
        simulate(scen, ctrls)
    return np.array(_RECORDED)


def _compiled(policy: Policy, z: np.ndarray) -> np.ndarray:
    net = NetArrays(policy)
    d = net.dims
    h0, h1, y, nonzero = np.empty(d[1]), np.empty(d[2]), np.empty(d[3]), np.empty(
        max(d[:3]), dtype=np.int64)
    out = np.empty((len(z), d[3]))
    for row, zi in zip(out, z, strict=True):
        forward(zi, net.w, net.b, net.dims, h0, h1, y, nonzero, row[:2], row[2:])
    return out


def _numpy(policy: Policy, z: np.ndarray) -> np.ndarray:
    return np.hstack(policy.outputs(z, policy.buffers((len(z),))))


@pytest.mark.parametrize("kind", ["livenet", "barriernet"])
def test_forward_is_the_rounded_network(kind: str) -> None:
    policy = Policy(get_model(default_model_path(kind)), "exact")
    rng = np.random.default_rng(3)
    z = np.vstack([_recorded(), rng.normal(size=(200, policy.W0.shape[0])) * 3.0])
    z[-50:, ::3] = 0.0  # empty slots, as in recorded inputs
    got = _compiled(policy, z)
    np.testing.assert_allclose(got, _numpy(rounded_policy(policy), z), rtol=1e-12, atol=1e-12)
    ref = _numpy(policy, z)
    scale = np.abs(ref).max(axis=0) + 1.0
    du = np.abs(got - ref) / scale
    assert du.max() < 1e-6, du.max()  # only the weights' float32 rounding
    recorded = len(_recorded())
    assert np.abs(got[:recorded, :2] - ref[:recorded, :2]).max() < 1e-7


def test_bounded_penalty_and_non_finite_inputs(tmp_path) -> None:
    """The sigmoid penalty (``penalty_max`` set) and a NaN input, which the reference carries
    through to the outputs (the shield then brakes)."""
    model = get_model(write_random_model(tmp_path / "m.npz"))
    policy = Policy(dataclasses.replace(model, qp=QpSpec(penalty_max=5.0)), "exact")
    rng = np.random.default_rng(4)
    z = rng.normal(size=(100, policy.W0.shape[0]))
    np.testing.assert_allclose(_compiled(policy, z), _numpy(rounded_policy(policy), z),
                               rtol=1e-12, atol=1e-12)
    z[0, 5] = np.nan
    assert np.isnan(_compiled(policy, z[:1])).all() and np.isnan(_numpy(policy, z[:1])).all()
