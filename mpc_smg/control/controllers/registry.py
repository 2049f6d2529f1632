"""Controllers by name, found through the ``mpc_smg.controllers`` entry points.

A distribution declares its controllers in its ``pyproject.toml``::

    [project.entry-points."mpc_smg.controllers"]
    livenet = "distill.plugin:LIVENET"

and the object an entry point names is a :class:`ControllerPlugin`. ``mpc_smg`` registers its own
experts the same way (``mpc-cbf``, ``smg-cbf``), so there is one registry and this package never
imports a plugin's package. The names are read from the installed metadata; a plugin is imported
when its controller is first asked for, so the registry itself imports neither CasADi nor torch.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from mpc_smg.control.controllers.params import load_params
from mpc_smg.errors import ParamsError
from mpc_smg.plugins import plugin_entry_points

if TYPE_CHECKING:
    from pydantic import BaseModel

    from mpc_smg.control.controllers.base import Controller

__all__ = [
    "CONTROLLERS",
    "DEFAULT_RUNTIME",
    "GROUP",
    "ControllerPlugin",
    "ControllerRegistry",
    "ModelFilePlugin",
    "controller_for_model",
    "make_controller",
    "params_type",
    "read_params_for",
    "runtime_options",
    "runtimes",
]

GROUP = "mpc_smg.controllers"
"""The entry-point group of controllers."""
DEFAULT_RUNTIME = "reference"
"""The runtime of a controller whose plugin offers no choice (no ``runtimes`` attribute)."""


class ControllerPlugin(Protocol):
    """What a ``mpc_smg.controllers`` entry point names: one controller, by name.

    Importing the module that holds it must stay light (no solver, no torch): ``params_type``
    and ``make`` import the controller's own modules when they are called.
    """

    name: str

    @property
    def params_type(self) -> type[BaseModel]:
        """The controller's parameter model (what ``--params FILE`` is read into)."""
        ...

    def make(self, params: BaseModel | None = None, backend: str | None = None,
             **options: Any) -> Controller:
        """A fresh controller for one robot. ``backend``: the experts' NLP back-end (``None``:
        the controller's default); ``options``: the controller's own (e.g. ``model=FILE``, or
        ``runtime=NAME`` for a plugin with ``runtimes``: a tuple of names, its default first,
        an optional attribute read by :func:`runtimes`)."""
        ...


@runtime_checkable
class ModelFilePlugin(Protocol):
    """A plugin whose controllers run a model file (the optional hook of ``--model``)."""

    def controller_for_model(self, path: Path) -> str | None:
        """The controller that runs the model file ``path``, ``None`` if it is not one of this
        plugin's; an unreadable model file of this plugin raises its own error."""
        ...


class ControllerRegistry(Mapping[str, ControllerPlugin]):
    """Name -> plugin over the entry points of ``group``, each plugin loaded on first use."""

    def __init__(self, group: str) -> None:
        self.group = group
        self._points: dict[str, EntryPoint] | None = None
        self._loaded: dict[str, ControllerPlugin] = {}

    def _entry_points(self) -> dict[str, EntryPoint]:
        if self._points is None:
            self._points = {p.name: p for p in plugin_entry_points(self.group)}
        return self._points

    def __getitem__(self, name: str) -> ControllerPlugin:
        if name not in self._loaded:
            point = self._entry_points()[name]
            try:
                plugin = point.load()
            except ImportError as exc:
                raise ParamsError(f"controller {name!r}: its plugin {point.value} cannot be "
                                  f"imported ({exc})") from exc
            if not (callable(getattr(plugin, "make", None)) and hasattr(plugin, "params_type")):
                raise TypeError(f"entry point {name} = {point.value} (group {self.group}) is "
                                f"not a controller plugin: it needs make() and params_type")
            self._loaded[name] = plugin
        return self._loaded[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entry_points())

    def __len__(self) -> int:
        return len(self._entry_points())

    def __contains__(self, name: object) -> bool:
        return name in self._entry_points()

    def check(self, name: str) -> ControllerPlugin:
        """The plugin of ``name``; an unknown name is a :class:`~mpc_smg.errors.ParamsError`."""
        if name not in self:
            hint = (f"choose one of {', '.join(self)}" if len(self) else
                    f"no controller is registered (group {self.group}): is mpc-smg installed? "
                    f"(pip install -e .)")
            raise ParamsError(f"controller: unknown controller {name!r}; {hint}")
        return self[name]


CONTROLLERS = ControllerRegistry(GROUP)
"""Every registered controller, by name (``mpc-cbf``, ``smg-cbf``, ``livenet``, ...)."""


def params_type(name: str) -> type[BaseModel]:
    """The parameter model of controller ``name``."""
    return CONTROLLERS.check(name).params_type


def read_params_for(name: str, path: str | Path) -> BaseModel:
    """Read a parameter file for controller ``name`` (its ``kind`` field must match)."""
    return load_params(path, params_type(name))


def make_controller(name: str, params: BaseModel | None = None, backend: str | None = None,
                    **options: Any) -> Controller:
    """A fresh controller for one robot. ``backend``: an expert's NLP back-end (``None``: its
    default); ``options`` go to the controller's plugin (e.g. ``model=FILE`` for the distilled
    controllers)."""
    return CONTROLLERS.check(name).make(params, backend=backend, **options)


def runtimes(name: str) -> tuple[str, ...]:
    """The runtimes controller ``name`` runs on, its default first: its plugin's ``runtimes``
    (e.g. the distilled controllers' ``reference`` and ``fast``), else :data:`DEFAULT_RUNTIME`."""
    return tuple(getattr(CONTROLLERS.check(name), "runtimes", (DEFAULT_RUNTIME,)))


def runtime_options(name: str, runtime: str | None, strict: bool = True) -> dict[str, str]:
    """The :func:`make_controller` options that run controller ``name`` on ``runtime``: none
    for ``None`` or a controller without a choice. A runtime the controller lacks is a
    :class:`~mpc_smg.errors.ParamsError` when ``strict``, else left to its default (a table
    of experts and distilled controllers with ``--runtime fast``)."""
    if runtime is None:
        return {}
    available = runtimes(name)
    if runtime not in available:
        if strict:
            raise ParamsError(f"--runtime: {name} runs on {', '.join(available)}, not "
                              f"{runtime!r}")
        return {}
    return {"runtime": runtime} if len(available) > 1 else {}


def controller_for_model(path: Path, prefer: Iterable[str] = ()) -> str | None:
    """Which controller runs the model file ``path``, asked of the plugins that take model files
    (those of ``prefer`` first); ``None`` if none of them claims it."""
    first = [name for name in prefer if name in CONTROLLERS]
    for name in [*first, *(n for n in CONTROLLERS if n not in first)]:
        plugin = CONTROLLERS[name]
        if isinstance(plugin, ModelFilePlugin):
            found = plugin.controller_for_model(path)
            if found is not None:
                return found
    return None
