"""A ReLU multilayer perceptron in numpy: the run-time forward pass of the learned baselines,
and its input gradient (MACBF's test-time refinement needs ``dh/dx``, so no autograd is needed
at run time)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["MLP"]


class MLP:
    """``x -> relu(x W0 + b0) -> ... -> x W_L + b_L`` (no activation after the last layer).

    ``layers``: ``(W, b)`` pairs with ``W`` of shape (in, out), as exported by
    :func:`baselines.nets.export_mlp`.
    """

    def __init__(self, layers: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        if not layers:
            raise ValueError("layers: an MLP needs at least one layer")
        self.layers = [(np.ascontiguousarray(W, dtype=float), np.asarray(b, dtype=float))
                       for W, b in layers]

    @property
    def n_in(self) -> int:
        return self.layers[0][0].shape[0]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(..., in) -> (..., out)."""
        h = np.asarray(x, dtype=float)
        last = len(self.layers) - 1
        for k, (W, b) in enumerate(self.layers):
            h = h @ W + b
            if k < last:
                h = np.maximum(h, 0.0)
        return h

    def value_and_grad(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For a scalar output: the values (B,) and their gradients wrt ``x`` (B, in)."""
        h = np.asarray(x, dtype=float)
        actives = []
        last = len(self.layers) - 1
        for k, (W, b) in enumerate(self.layers):
            h = h @ W + b
            if k < last:
                actives.append(h > 0)
                h = np.maximum(h, 0.0)
        if h.shape[-1] != 1:
            raise ValueError(f"value_and_grad: needs a scalar output, got {h.shape[-1]}")
        g = np.ones_like(h)
        for k in range(last, -1, -1):
            g = g @ self.layers[k][0].T
            if k > 0:
                g = g * actives[k - 1]
        return h[..., 0], g
