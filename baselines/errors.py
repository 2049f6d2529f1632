"""The baselines' errors: user errors of :mod:`mpc_smg.errors`' tree (one line, exit 2)."""

from __future__ import annotations

from mpc_smg.errors import SmgError

__all__ = ["BaselineError", "ModelFileError"]


class BaselineError(SmgError, ValueError):
    """Bad input to a baseline or its training command; the message names the field."""


class ModelFileError(SmgError, ValueError):
    """A baseline's model file is missing, unreadable or of another kind."""
