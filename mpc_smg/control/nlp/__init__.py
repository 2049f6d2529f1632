"""NLP back-ends of the receding-horizon experts: one module each, behind one registry.

Every back-end solves the same :class:`~mpc_smg.control.ocp.StageOcp`; it is built once
(:func:`make_backend`) and then solved at every step from the shifted previous solution. A
back-end never raises on a failed solve: it returns an :class:`NlpResult` whose ``success`` says
whether the solution may be applied, and the controller decides the fallback.

A back-end module (``fatrop``, ``ipopt``, ``sqp``, ``do_mpc``) provides ``unavailable() -> str |
None`` (why it cannot run here, with what to install) and ``make(ocp, max_iter) -> NlpBackend``.
It is imported only when it is checked or made, so importing this registry costs neither CasADi
nor do-mpc; an unknown or unavailable back-end raises :class:`~mpc_smg.errors.SolverUnavailable`.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import import_module
from types import MappingProxyType, ModuleType
from typing import TYPE_CHECKING

from mpc_smg.control.nlp.base import IPOPT_SUCCESS, NlpBackend, NlpResult
from mpc_smg.errors import SolverUnavailable

if TYPE_CHECKING:
    from mpc_smg.control.ocp import StageOcp

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "IPOPT_SUCCESS",
    "NlpBackend",
    "NlpResult",
    "backend_availability",
    "check_backend",
    "make_backend",
]

BACKENDS: Mapping[str, str] = MappingProxyType({
    "ipopt": "mpc_smg.control.nlp.ipopt",
    "fatrop": "mpc_smg.control.nlp.fatrop",
    "sqp-qrqp": "mpc_smg.control.nlp.sqp",
    "do-mpc": "mpc_smg.control.nlp.do_mpc",
})
"""Back-end name -> its module. ``do-mpc`` wraps do-mpc's MPC (IPOPT) around the same OCP."""

DEFAULT_BACKEND = "fatrop"


def _module(name: str) -> ModuleType:
    if name not in BACKENDS:
        raise SolverUnavailable(f"backend: unknown NLP back-end {name!r}; "
                                f"choose one of {', '.join(BACKENDS)}")
    try:
        return import_module(BACKENDS[name])
    except ImportError as exc:
        missing = exc.name or str(exc)
        raise SolverUnavailable(f"backend {name!r} is unavailable: cannot import {missing} "
                                f"(pip install {missing})") from exc


def _reason(name: str) -> str | None:
    try:
        reason: str | None = _module(name).unavailable()
    except SolverUnavailable as exc:
        return str(exc).removeprefix(f"backend {name!r} is unavailable: ")
    return reason


def backend_availability() -> dict[str, str | None]:
    """Every registered back-end -> ``None`` if it loads here, else the reason it does not."""
    return {name: _reason(name) for name in BACKENDS}


def check_backend(name: str) -> str:
    """``name`` if it is a registered back-end that loads here; else a clear error."""
    reason = _module(name).unavailable()  # an unknown name or a module that cannot be imported
    if reason is not None:
        raise SolverUnavailable(f"backend {name!r} is unavailable: {reason}")
    return name


def make_backend(name: str, ocp: StageOcp, max_iter: int = 100) -> NlpBackend:
    """Build back-end ``name`` for ``ocp``; an unknown or unavailable one raises clearly."""
    backend: NlpBackend = _module(check_backend(name)).make(ocp, max_iter)
    return backend
