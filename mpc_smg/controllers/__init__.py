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
from mpc_smg.nlp import DEFAULT_BACKEND

__all__ = [
    "CONTROLLERS",
    "EXPERTS",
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

def _distilled(kind: str) -> Callable[..., Controller]:
    """A factory that imports :mod:`distill` only when a distilled controller is built, so that
    ``mpc_smg`` never imports ``distill`` at module level (DESIGN.md's one-way rule)."""

    def make(params: BaseModel | None = None, backend: str | None = None,
             model: str | Path | None = None) -> Controller:
        from distill.runtime import make_distilled

        return make_distilled(kind, params, backend, model=model)

    return make


CONTROLLERS: dict[str, Callable[..., Controller]] = {
    "mpc-cbf": MpcCbfController,
    "smg-cbf": SmgCbfController,
    "livenet": _distilled("livenet"),
    "barriernet": _distilled("barriernet"),
}
PARAMS: dict[str, type[BaseModel]] = {
    "mpc-cbf": MpcCbfParams,
    "smg-cbf": SmgCbfParams,
}
"""Parameter models of the experts (the distilled controllers' are resolved lazily)."""
EXPERTS = tuple(PARAMS)


def _params_model(name: str) -> type[BaseModel]:
    if name in PARAMS:
        return PARAMS[name]
    from distill.runtime import BarrierNetParams, LiveNetParams

    return {"livenet": LiveNetParams, "barriernet": BarrierNetParams}[name]


def _check(name: str) -> None:
    if name not in CONTROLLERS:
        raise ParamsError(f"controller: unknown controller {name!r}; "
                          f"choose one of {', '.join(CONTROLLERS)}")


def read_params_for(name: str, path: str | Path) -> BaseModel:
    """Read a parameter file for controller ``name`` (its ``kind`` field must match)."""
    _check(name)
    return load_params(path, _params_model(name))


def make_controller(name: str, params: BaseModel | None = None,
                    backend: str | None = DEFAULT_BACKEND, **options: object) -> Controller:
    """A fresh controller for one robot; ``options`` go to its factory (e.g. ``model=FILE`` for
    the distilled controllers)."""
    _check(name)
    return CONTROLLERS[name](params, backend=backend, **options)
