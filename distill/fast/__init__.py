"""The fast path of the distilled controllers: compiled kernels (numba, cached on disk) for the
features, the shield and the braking invariant, and batched rollouts.

* :mod:`distill.fast.invariant` - the braking invariant, compiled (a mirror, kept apart);
* :mod:`distill.fast.kernels` - features and QP terms; the shield's stages and exact QP;
* :mod:`distill.fast.network` - the forward pass (float32 weights, float64 sums);
* :mod:`distill.fast.runtime` - :class:`FastLiveNetController` (``runtime="fast"``);
* :mod:`distill.fast.batch` - :func:`simulate_batch`: K episodes of one map in lockstep.
"""

from distill.fast.runtime import FastBarrierNetController, FastLiveNetController

__all__ = ["FastBarrierNetController", "FastLiveNetController"]
