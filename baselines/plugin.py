"""The baselines as plugins of :mod:`mpc_smg.control.controllers` (entry points ``macbf``,
``pic`` and ``orca`` of the ``mpc_smg.controllers`` group in ``pyproject.toml``).

Importing this module is light: a controller's module is imported when it is made or its
parameter model is asked for.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict

from mpc_smg.errors import ParamsError

if TYPE_CHECKING:
    from mpc_smg.control.controllers.base import Controller

__all__ = ["MACBF", "ORCA", "PIC", "LearnedParams", "LearnedPlugin", "OrcaPlugin"]


class LearnedParams(BaseModel):
    """Run-time settings of a learned baseline (a ``--params`` file)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["macbf", "pic"] = "macbf"
    model: str | None = None
    """Model file (``.npz``); None: the one shipped with the package."""


class MacbfParams(LearnedParams):
    kind: Literal["macbf"] = "macbf"


class PicParams(LearnedParams):
    kind: Literal["pic"] = "pic"


class LearnedPlugin:
    """MACBF or PIC from a model file (``--model`` or ``params.model``, else the shipped one)."""

    def __init__(self, name: str, params: type[LearnedParams]) -> None:
        self.name = name
        self._params = params

    @property
    def params_type(self) -> type[BaseModel]:
        return self._params

    def make(self, params: BaseModel | None = None, backend: str | None = None,
             model: str | Path | None = None, **options: Any) -> Controller:
        """``backend``: an expert's NLP back-end (these controllers solve nothing: ignored)."""
        from baselines.modelfile import default_model_path, load_model

        if options:
            raise ParamsError(f"{self.name}: no such option {', '.join(sorted(options))}")
        chosen = params if params is not None else self._params()
        if not isinstance(chosen, self._params):
            raise ParamsError(f"{self.name}: expected {self._params.__name__} parameters, got "
                              f"{type(chosen).__name__}")
        path = model or chosen.model or default_model_path(self.name)
        loaded = load_model(path, self.name)
        if self.name == "macbf":
            from baselines.macbf import MacbfController

            return MacbfController(loaded)
        from baselines.pic import PicController

        return PicController(loaded)

    def controller_for_model(self, path: Path) -> str | None:
        """This kind if the file is a baselines model of it, else None."""
        from baselines.errors import ModelFileError
        from baselines.modelfile import load_model

        try:
            load_model(path, self.name)
        except ModelFileError:
            return None
        return self.name


class OrcaPlugin:
    """ORCA (RVO2 through ``pyrvo``), no model file."""

    name = "orca"

    @property
    def params_type(self) -> type[BaseModel]:
        from baselines.orca import OrcaParams

        return OrcaParams

    def make(self, params: BaseModel | None = None, backend: str | None = None,
             **options: Any) -> Controller:
        from baselines.orca import OrcaController, OrcaParams

        if options:
            raise ParamsError(f"orca: no such option {', '.join(sorted(options))}")
        chosen = params if params is not None else OrcaParams()
        if not isinstance(chosen, OrcaParams):
            raise ParamsError(f"orca: expected OrcaParams parameters, got "
                              f"{type(chosen).__name__}")
        return OrcaController(chosen)


MACBF = LearnedPlugin("macbf", MacbfParams)
PIC = LearnedPlugin("pic", PicParams)
ORCA = OrcaPlugin()
