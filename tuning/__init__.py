"""Per-configuration tuner of the experts (Optuna): the paper's hand-tuning, automated.

* :mod:`tuning.space` - the search space in one typed place (:data:`~tuning.space.SPECS`), and
  the YAML file that narrows or fixes it;
* :mod:`tuning.objective` - minimal invasiveness (``delta_path``, then ``delta_v``) under hard
  requirements recorded as Optuna constraints;
* :mod:`tuning.study` - one resumable study per configuration, on any Optuna storage, with
  local worker processes;
* :mod:`tuning.report` - default vs tuned summary and figures;
* :mod:`tuning.cli` - ``smg tune``.

Depends on :mod:`mpc_smg` only; its results are plain parameter files that ``smg run --params``
and the distillation read.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from mpc_smg import __version__
from tuning.errors import TuningError

if TYPE_CHECKING:
    from tuning.objective import Choice, Evaluation, Objective, choose, evaluate, tie_weight
    from tuning.report import write_figures, write_summary
    from tuning.space import (
        PRESETS,
        SPECS,
        Dimension,
        ParamSpec,
        SearchSpace,
        build_space,
        load_space,
    )
    from tuning.study import (
        Configuration,
        StudyResult,
        TuneSettings,
        default_storage,
        open_storage,
        tune_configuration,
    )

__all__ = [
    "PRESETS",
    "SPECS",
    "Choice",
    "Configuration",
    "Dimension",
    "Evaluation",
    "Objective",
    "ParamSpec",
    "SearchSpace",
    "StudyResult",
    "TuneSettings",
    "TuningError",
    "__version__",
    "build_space",
    "choose",
    "default_storage",
    "evaluate",
    "load_space",
    "open_storage",
    "tie_weight",
    "tune_configuration",
    "write_figures",
    "write_summary",
]

_ON_ACCESS = {
    **dict.fromkeys(("Choice", "Evaluation", "Objective", "choose", "evaluate", "tie_weight"),
                    "tuning.objective"),
    **dict.fromkeys(("write_figures", "write_summary"), "tuning.report"),
    **dict.fromkeys(("PRESETS", "SPECS", "Dimension", "ParamSpec", "SearchSpace", "build_space",
                     "load_space"), "tuning.space"),
    **dict.fromkeys(("Configuration", "StudyResult", "TuneSettings", "default_storage",
                     "open_storage", "tune_configuration"), "tuning.study"),
}
"""Names whose modules import Optuna (and the experts): imported when first accessed
(PEP 562), so that ``smg`` can add ``smg tune`` from :mod:`tuning.cli` without loading them."""


def __getattr__(name: str) -> Any:
    if name in _ON_ACCESS:
        return getattr(import_module(_ON_ACCESS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
