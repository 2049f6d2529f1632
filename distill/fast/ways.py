"""Making way and the turn on the spot on the fast path: the expert's rules
(:class:`mpc_smg.control.make_way.MakeWay`) with the compiled invariant's check face.

Shared by the per-robot fast controller and the batched rollouts, so that both take the same
decisions from the same numbers (``tests/test_distill_fast_batch.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from distill.fast import invariant
from distill.fast import layout as L

__all__ = ["TURN_STAGE", "compiled_check"]

TURN_STAGE = -2
"""The stage index a step records when its control is the turn on the spot (``-1``: braking)."""


def compiled_check(state: np.ndarray, others: np.ndarray, roles: np.ndarray, cap: np.ndarray,
                   prm: np.ndarray) -> Callable[[np.ndarray], bool]:
    """:meth:`mpc_smg.control.safety.BrakingInvariant.holds_after` of one robot at ``state``
    (the compiled one, ``roles`` as the kernels hold them) as the ``accept`` of
    :meth:`~mpc_smg.control.make_way.MakeWay.turn`; its arrays are made only if a turn is
    checked (most steps have none: this is on the fast path's per-step budget)."""

    def accept(u: np.ndarray) -> bool:
        n = others.shape[0]
        binding = roles[:n] if prm[L.LIVENESS] > 0.0 else np.full(n, -1, np.int8)
        extra = np.empty((max(n, 1), L.CAP_COLUMNS))
        return bool(invariant.holds_after(state, float(u[0]), float(u[1]), others, n, binding,
                                          cap, prm, extra))

    return accept
