"""LiveNet / BarrierNet: distilling the SMG-CBF expert into a network with a CBF-QP layer.

Pipeline (each step is a module and an ``smg`` sub-command):

* :mod:`distill.perturb` - documented, seeded perturbations of the doorway and intersection;
* :mod:`distill.features` - the feature spec ``z`` (robot's own frame) and the per-step QP terms;
* :mod:`distill.dataset` - ``smg dataset``: the expert over many perturbations, Parquet shards
  (Dask, resumable);
* :mod:`distill.model`, :mod:`distill.qp_layer`, :mod:`distill.train` - ``smg train``: LiveNet
  (or BarrierNet) trained end to end through a differentiable QP (torch, training only);
* :mod:`distill.export` - one ``.npz`` per model (plain arrays and JSON, no pickle);
* :mod:`distill.runtime` - :class:`~distill.runtime.LiveNetController`, numpy only (the
  reference path);
* :mod:`distill.fast` - the same controller on compiled kernels (numba), and batched rollouts;
* :mod:`distill.bench` - ``smg bench distilled``;
* :mod:`distill.retrain`, :mod:`distill.selection` - ``smg retrain``: the shipped models from
  scratch, one seed of each kind chosen by closed-loop validation.

Nothing here imports torch at module level except the training modules; the runtime needs no
deep-learning framework.
"""

from __future__ import annotations

from mpc_smg import __version__

__all__ = ["__version__"]
