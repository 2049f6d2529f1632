"""The experts of this package as controller plugins (entry points ``mpc-cbf`` and ``smg-cbf``
of ``mpc_smg.controllers``). Importing this module is light: a controller's module, and with it
CasADi, is imported when the first controller is made or its parameter model is asked for."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from mpc_smg.control.controllers.base import Controller
from mpc_smg.control.controllers.params import MpcCbfParams
from mpc_smg.control.nlp import DEFAULT_BACKEND, check_backend
from mpc_smg.errors import ParamsError

__all__ = ["EXPERTS", "MPC_CBF", "SMG_CBF", "MpcCbfPlugin", "SmgCbfPlugin"]


class _Expert:
    """A receding-horizon expert: ``backend`` is an NLP back-end of :mod:`mpc_smg.control.nlp`,
    checked before anything is built (``None``: :data:`~mpc_smg.control.nlp.DEFAULT_BACKEND`)."""

    name: str

    def make(self, params: BaseModel | None = None, backend: str | None = None,
             **options: Any) -> Controller:
        """``options`` go to the controller's constructor (e.g. ``max_iter``)."""
        if "model" in options:
            raise ParamsError(f"--model: {self.name} runs no model file")
        return self._build(params, check_backend(backend or DEFAULT_BACKEND), options)

    def _build(self, params: BaseModel | None, backend: str, options: dict[str, Any]
               ) -> Controller:
        raise NotImplementedError


class MpcCbfPlugin(_Expert):
    name = "mpc-cbf"

    @property
    def params_type(self) -> type[BaseModel]:
        return MpcCbfParams

    def _build(self, params: BaseModel | None, backend: str, options: dict[str, Any]
               ) -> Controller:
        from mpc_smg.control.controllers.mpc_cbf import MpcCbfController

        return MpcCbfController(params, backend=backend, **options)  # type: ignore[arg-type]


class SmgCbfPlugin(_Expert):
    name = "smg-cbf"

    @property
    def params_type(self) -> type[BaseModel]:
        from mpc_smg.control.controllers.smg_cbf import SmgCbfParams

        return SmgCbfParams

    def _build(self, params: BaseModel | None, backend: str, options: dict[str, Any]
               ) -> Controller:
        from mpc_smg.control.controllers.smg_cbf import SmgCbfController

        return SmgCbfController(params, backend=backend, **options)  # type: ignore[arg-type]


MPC_CBF = MpcCbfPlugin()
SMG_CBF = SmgCbfPlugin()
EXPERTS = (MPC_CBF.name, SMG_CBF.name)
"""The experts: controllers on an NLP back-end, which ``smg tune`` tunes and ``smg bench expert``
times."""
