"""The toolbox's own exception tree: callers catch these, never a back-end's exceptions."""

from __future__ import annotations

__all__ = ["ParamsError", "ScenarioError", "SmgError", "SolverUnavailable"]


class SmgError(Exception):
    """Base of every error this package raises on purpose."""


class ScenarioError(SmgError, ValueError):
    """A scenario file or object is invalid; the message names the field and the reason."""


class ParamsError(SmgError, ValueError):
    """A controller parameter file or object is invalid; the message names the field."""


class SolverUnavailable(SmgError, RuntimeError):
    """A requested NLP or QP back-end cannot be loaded on this machine."""
