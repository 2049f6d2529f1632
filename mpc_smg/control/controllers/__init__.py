"""Controllers by name. Each module holds one controller; :func:`make_controller` builds one
instance per robot from a name, an optional parameter object and an NLP back-end.

The names come from the ``mpc_smg.controllers`` entry points
(:mod:`~mpc_smg.control.controllers.registry`): the experts of this package and the plugins'
controllers (``livenet``, ``barriernet`` of ``distill``) alike. Importing this package is light: the
expert classes below, and with them CasADi, are imported on first access (``from
mpc_smg.control.controllers import SmgCbfController``).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from mpc_smg.control.controllers.base import Controller, Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.control.controllers.experts import EXPERTS
from mpc_smg.control.controllers.params import MpcCbfParams, load_params, parse_params, save_params
from mpc_smg.control.controllers.registry import (
    CONTROLLERS,
    ControllerPlugin,
    controller_for_model,
    make_controller,
    params_type,
    read_params_for,
    runtime_options,
    runtimes,
)

if TYPE_CHECKING:
    from mpc_smg.control.controllers.mpc_cbf import MpcCbfController
    from mpc_smg.control.controllers.smg_cbf import SmgCbfController, SmgCbfParams

__all__ = [
    "CONTROLLERS",
    "EXPERTS",
    "Controller",
    "ControllerPlugin",
    "Fallback",
    "MpcCbfController",
    "MpcCbfParams",
    "Observation",
    "RobotSetup",
    "SmgCbfController",
    "SmgCbfParams",
    "StepInfo",
    "controller_for_model",
    "load_params",
    "make_controller",
    "params_type",
    "parse_params",
    "read_params_for",
    "runtime_options",
    "runtimes",
    "save_params",
]

_ON_ACCESS = {
    "MpcCbfController": "mpc_smg.control.controllers.mpc_cbf",
    "SmgCbfController": "mpc_smg.control.controllers.smg_cbf",
    "SmgCbfParams": "mpc_smg.control.controllers.smg_cbf",
}
"""Names whose modules import CasADi: imported when first accessed (PEP 562)."""


def __getattr__(name: str) -> Any:
    if name in _ON_ACCESS:
        return getattr(import_module(_ON_ACCESS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
