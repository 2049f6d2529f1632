"""The tuner's error (an :class:`mpc_smg.errors.SmgError`, so ``smg tune`` prints one line and
exits with status 2)."""

from __future__ import annotations

from mpc_smg.errors import SmgError

__all__ = ["TuningError"]


class TuningError(SmgError, ValueError):
    """Bad tuning input (search space, storage, trial count) or a study that cannot continue."""
