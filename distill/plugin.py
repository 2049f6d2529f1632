"""The distilled controllers as plugins of :mod:`mpc_smg.control.controllers` (entry points
``livenet`` and ``barriernet`` of the ``mpc_smg.controllers`` group in ``pyproject.toml``).

Importing this module is light: :mod:`distill.runtime` is imported when a controller is made,
its parameter model is asked for, or a model file is identified.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from mpc_smg.errors import ParamsError

if TYPE_CHECKING:
    from mpc_smg.control.controllers.base import Controller

__all__ = ["BARRIERNET", "LIVENET", "RUNTIMES", "DistilledPlugin"]

RUNTIMES = ("reference", "fast")
"""The reference path (:mod:`distill.runtime`, the default) and the compiled fast path
(:mod:`distill.fast`)."""


class DistilledPlugin:
    """One distilled kind: :func:`distill.runtime.make_distilled` by name, and the owner of the
    model files of that kind (``--model``). ``runtimes``: the reference path (the default) and
    the compiled fast path (:mod:`distill.fast`), chosen by ``make(runtime=...)``."""

    runtimes = RUNTIMES

    def __init__(self, name: str) -> None:
        self.name = name

    @property
    def params_type(self) -> type[BaseModel]:
        from distill.runtime import KINDS

        return KINDS[self.name][1]

    def make(self, params: BaseModel | None = None, backend: str | None = None,
             model: str | Path | None = None, runtime: str = "reference", **options: Any
             ) -> Controller:
        """``backend``: a QP solver name, or an expert's NLP back-end (ignored); ``model``: a
        model file that overrides ``params.model``; ``runtime``: one of :attr:`runtimes`."""
        from distill.runtime import make_distilled

        if options:
            raise ParamsError(f"{self.name}: no such option {', '.join(sorted(options))}")
        return make_distilled(self.name, params, backend, model=model, runtime=runtime)

    def controller_for_model(self, path: Path) -> str | None:
        """The kind written in the model file (an unreadable file raises ``ModelFileError``)."""
        from distill.runtime import get_model

        return get_model(path).kind


LIVENET = DistilledPlugin("livenet")
BARRIERNET = DistilledPlugin("barriernet")
