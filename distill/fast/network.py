r"""The network's forward pass, compiled: float32 weights, float64 sums.

:func:`forward` mirrors :meth:`distill.runtime.Policy.outputs` (numpy, float64: the reference
path's forward pass and the definition): the same folded scaler, the same layers, the penalty
of :func:`mpc_smg.control.safety.rows.penalty`, with two differences:

* **float32 weights, float64 sums.** The float64 weights are 0.53 MB, more than the 0.5 MB of L2
  cache per core of the machine the targets are set on, so every robot-step streamed them from
  L3; in float32 they take 0.27 MB. Only the weights are rounded (each product and sum is
  float64), so ``u`` moves by about 1e-8 (``tests/test_distill_fast_network.py`` bounds it on
  recorded inputs; over every step of the four agreement scenes the fast path stays within
  1.4e-8 of the reference with the exact solver).
* **Zero inputs skipped.** About half of ``z`` (empty slots) and of each hidden layer (ReLU) is
  zero; their weight rows are never read. The products of the others are added in ascending
  input order, four rows of the weight matrix at a time.

The batched rollouts (:mod:`distill.fast.batch`) compute the same function with one matrix
product per layer: :func:`rounded_policy` is the reference :class:`~distill.runtime.Policy` with
the float32-rounded weights. The two differ by float64 round-off (1e-16), so a batch reproduces
the per-episode rollouts to 1e-9 as before. (A float32 *arithmetic* forward pass does not: BLAS
rounds a float32 matrix product of many rows differently from the matrix-vector product of one,
at 1e-7, and the rollouts drifted 4e-8 apart.)

The arrays come from :class:`NetArrays`: ``w`` the three weight matrices, row-major, one after
the other (float32); ``b`` the three biases, then ``u_scale`` (2), the penalty floor and its cap
(``inf``: unbounded); ``dims`` the layer widths ``(inputs, hidden 1, hidden 2, outputs)``.
"""

from __future__ import annotations

import copy
import math

import numba
import numpy as np

from distill.runtime import Policy

__all__ = ["NetArrays", "forward", "rounded_policy"]

jit = numba.njit(cache=True, nogil=True)


class NetArrays:
    """A :class:`distill.runtime.Policy`'s network as :func:`forward` reads it."""

    def __init__(self, policy: Policy) -> None:
        mats = (policy.W0, policy.W1, policy.W2)
        self.dims = np.array([mats[0].shape[0], *(m.shape[1] for m in mats)], dtype=np.int64)
        self.w = np.concatenate([m.astype(np.float32).ravel() for m in mats])
        cap = policy.qp.penalty_max
        self.b = np.concatenate([policy.b0, policy.b1, policy.b2, policy.u_scale,
                                 [policy.qp.penalty_floor, math.inf if cap is None else cap]])
        self.n_penalties = int(self.dims[3]) - 2


def rounded_policy(policy: Policy) -> Policy:
    """``policy`` with its weights rounded to float32 and held in float64: the function that
    :func:`forward` computes, as :meth:`~distill.runtime.Policy.outputs` computes it (numpy, one
    matrix product per layer for a batch of rows). The two differ by float64 round-off only."""
    out = copy.copy(policy)
    out.W0, out.W1, out.W2 = (np.asarray(m, np.float32).astype(np.float64)
                              for m in (policy.W0, policy.W1, policy.W2))
    out._buffers = out.buffers(())
    return out


@jit
def _layer(x: np.ndarray, w: np.ndarray, w_at: int, b: np.ndarray, b_at: int, out: np.ndarray,
           relu: bool, nonzero: np.ndarray) -> None:
    """``out = b + x @ W`` (``W``: ``len(x)`` rows of ``len(out)`` at ``w[w_at:]``), then
    ``max(out, 0)`` if ``relu``: the products of the non-zero inputs in ascending order, four
    weight rows a pass (``nonzero``: index scratch)."""
    n_out = out.shape[0]
    n = 0
    for i in range(x.shape[0]):
        if x[i] != 0.0:
            nonzero[n] = i
            n += 1
    for j in range(n_out):
        out[j] = b[b_at + j]
    k = 0
    while k + 4 <= n:
        i0, i1, i2, i3 = nonzero[k], nonzero[k + 1], nonzero[k + 2], nonzero[k + 3]
        x0, x1, x2, x3 = x[i0], x[i1], x[i2], x[i3]
        r0 = w[w_at + i0 * n_out:w_at + (i0 + 1) * n_out]
        r1 = w[w_at + i1 * n_out:w_at + (i1 + 1) * n_out]
        r2 = w[w_at + i2 * n_out:w_at + (i2 + 1) * n_out]
        r3 = w[w_at + i3 * n_out:w_at + (i3 + 1) * n_out]
        for j in range(n_out):
            out[j] = out[j] + x0 * r0[j] + x1 * r1[j] + x2 * r2[j] + x3 * r3[j]
        k += 4
    while k < n:
        i0 = nonzero[k]
        x0 = x[i0]
        r0 = w[w_at + i0 * n_out:w_at + (i0 + 1) * n_out]
        for j in range(n_out):
            out[j] = out[j] + x0 * r0[j]
        k += 1
    if relu:
        for j in range(n_out):
            if out[j] < 0.0:  # numpy's maximum(out, 0): a NaN stays
                out[j] = 0.0


@jit
def _softplus(r: float) -> float:
    """numpy's ``logaddexp(0 * r, r)`` (npymath's ``npy_logaddexp``)."""
    x = 0.0 * r
    if x == r:
        return x + math.log(2.0)
    d = x - r
    if d > 0.0:
        return x + math.log1p(math.exp(-d))
    if d <= 0.0:
        return r + math.log1p(math.exp(d))
    return d


@jit
def forward(z: np.ndarray, w: np.ndarray, b: np.ndarray, dims: np.ndarray, h0: np.ndarray,
            h1: np.ndarray, y: np.ndarray, nonzero: np.ndarray, u_ref: np.ndarray,
            p: np.ndarray) -> None:
    """:meth:`distill.runtime.Policy.outputs` of one ``z``: ``u_ref`` (2) and the penalties
    ``p`` (``outputs - 2``); ``h0, h1, y``: the layers' scratch, ``nonzero``: index scratch of
    the widest layer's length."""
    n_in, n0, n1, n_out = dims[0], dims[1], dims[2], dims[3]
    _layer(z, w, 0, b, 0, h0, True, nonzero)
    _layer(h0, w, n_in * n0, b, n0, h1, True, nonzero)
    _layer(h1, w, n_in * n0 + n0 * n1, b, n0 + n1, y, False, nonzero)
    tail = n0 + n1 + n_out
    u_ref[0], u_ref[1] = y[0] * b[tail], y[1] * b[tail + 1]
    floor, cap = b[tail + 2], b[tail + 3]
    for k in range(n_out - 2):
        raw = y[2 + k]
        if math.isinf(cap):
            p[k] = _softplus(raw) + floor
        else:
            p[k] = floor + (cap - floor) * 0.5 * (1.0 + math.tanh(0.5 * raw))
