"""Controllers by name. Each module holds one controller; :func:`make_controller` builds one
instance per robot from a name, an optional parameter object and an NLP back-end."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from pydantic import BaseModel

from mpc_smg.controllers.base import Controller, Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.controllers.mpc_cbf import MpcCbfController
from mpc_smg.controllers.params import MpcCbfParams, load_params, parse_params, save_params
from mpc_smg.controllers.smg_cbf import SmgCbfController, SmgCbfParams
from mpc_smg.errors import ParamsError
from mpc_smg.solvers import DEFAULT_BACKEND

__all__ = [
    "CONTROLLERS",
    "PARAMS",
    "Controller",
    "Fallback",
    "MpcCbfController",
    "MpcCbfParams",
    "Observation",
    "RobotSetup",
    "SmgCbfController",
    "SmgCbfParams",
    "StepInfo",
    "load_params",
    "make_controller",
    "parse_params",
    "read_params_for",
    "save_params",
]

CONTROLLERS: dict[str, Callable[..., Controller]] = {
    "mpc-cbf": MpcCbfController,
    "smg-cbf": SmgCbfController,
}
PARAMS: dict[str, type[BaseModel]] = {
    "mpc-cbf": MpcCbfParams,
    "smg-cbf": SmgCbfParams,
}


def _check(name: str) -> None:
    if name not in CONTROLLERS:
        raise ParamsError(f"controller: unknown controller {name!r}; "
                          f"choose one of {', '.join(CONTROLLERS)}")


def read_params_for(name: str, path: str | Path) -> BaseModel:
    """Read a parameter file for controller ``name`` (its ``kind`` field must match)."""
    _check(name)
    return load_params(path, PARAMS[name])


def make_controller(name: str, params: BaseModel | None = None,
                    backend: str = DEFAULT_BACKEND) -> Controller:
    """A fresh controller for one robot."""
    _check(name)
    return CONTROLLERS[name](params, backend=backend)
