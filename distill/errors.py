"""Errors of the distillation package (all :class:`mpc_smg.errors.SmgError`, so the CLI prints
one line and exits with status 2)."""

from __future__ import annotations

from mpc_smg.errors import SmgError

__all__ = ["DatasetError", "ModelFileError", "TrainingError"]


class ModelFileError(SmgError, ValueError):
    """A model file is missing, truncated, corrupted or of an unknown format."""


class DatasetError(SmgError, ValueError):
    """A dataset folder is missing, empty or inconsistent."""


class TrainingError(SmgError, RuntimeError):
    """Training cannot start or continue (e.g. a checkpoint of another configuration)."""
