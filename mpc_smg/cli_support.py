"""What every ``smg`` sub-command shares, ours and the plugins' (``tuning``, ``distill``): the
consoles, the one-line user error, the exit status of an interruption, the progress bar and the
command groups.

It imports only typer and rich, so that a plugin's command module can import it at module level
without importing :mod:`mpc_smg.cli` (which loads the plugins) or anything heavy.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TaskID,
    TextColumn,
)
from typer.core import TyperGroup

from mpc_smg import interrupts
from mpc_smg.errors import SmgError

try:  # recent Typer carries its own copy of Click, whose exceptions its parser raises
    from typer._click import exceptions as click_errors
except ImportError:  # older Typer runs on Click itself
    from click import exceptions as click_errors  # type: ignore[no-redef]

__all__ = ["GROUPS", "RUNS", "SmgGroup", "console", "default_out", "err_console", "error_line",
           "progress_bar", "subgroup", "user_errors"]

RUNS = Path("runs")
"""Where every command writes when it is given no ``--out``: one convention for all of them."""


def default_out(*parts: str, stamped: bool = True) -> Path:
    """``runs/PART-PART-...``, plus ``-YYYYmmdd-HHMMSS`` when ``stamped``.

    A one-shot command (``run``, ``oracle``, ``table``, ``suite``, ``report solvers``) writes a
    new, stamped folder each time; a resumable one (``tune``, ``dataset``, ``train``,
    ``retrain``) a fixed name, which the same command finds again to resume.
    """
    name = "-".join(parts)
    return RUNS / (f"{name}-{datetime.now():%Y%m%d-%H%M%S}" if stamped else name)

console = Console(width=None if sys.stdout.isatty() else 200)
"""Results (stdout); 200 columns when redirected, so tables are not wrapped in files."""
err_console = Console(stderr=True)
"""Errors, progress and logs (stderr)."""

F = TypeVar("F", bound=Callable[..., Any])


def error_line(message: str) -> None:
    """The one line of a user error on stderr."""
    err_console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)


def _os_reason(exc: OSError) -> str:
    """``PATH: reason`` of an operating-system error (read-only disk, a file where a folder is
    expected, no space left), without Python's ``[Errno N]``."""
    where = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    return f"{where}: {reason}" if where else reason


def user_errors(func: F) -> F:
    """Turn our own errors, and the operating system's about files and folders, into one line on
    stderr and exit status 2 (no traceback)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except SmgError as exc:
            error_line(str(exc))
            raise typer.Exit(2) from None
        except OSError as exc:
            error_line(_os_reason(exc))
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


class SmgGroup(TyperGroup):
    """The ``smg`` command group: Typer's, with three things every command gets once.

    * SIGINT and SIGTERM stop the command at once (:mod:`mpc_smg.interrupts`): one line on
      stderr and exit status 130 (SIGINT) or 143 (SIGTERM), also when a library turned the
      interruption into an error of its own.
    * Click's own usage errors (``--runs -1``, ``--runs abc``, an extra argument) are the
      project's one line and exit status 2, not a boxed panel.
    * ``smg`` alone prints the help.
    """

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             windows_expand_args: bool = True, **extra: Any) -> Any:
        call = functools.partial(super().main, args, prog_name, complete_var,
                                 standalone_mode=False, windows_expand_args=windows_expand_args,
                                 **extra)
        if not standalone_mode:
            return call()
        with interrupts.handled():
            try:
                status = call()
            except click_errors.NoArgsIsHelpError as exc:
                typer.echo(exc.format_message())
                status = 0
            except click_errors.UsageError as exc:
                where = exc.ctx.command_path if exc.ctx is not None else "smg"
                error_line(f"{exc.format_message()} (see `{where} --help`)")
                status = 2
            except click_errors.ClickException as exc:
                error_line(exc.format_message())
                status = exc.exit_code
            except typer.Abort:
                status = 130
            except Exception:
                if interrupts.received() is None:
                    raise
                # a library turned the interruption into its own error (CasADi: a RuntimeError
                # that says KeyboardInterrupt, when the signal lands inside a solver's call)
                status = 1
            signum = interrupts.received()
            if signum is not None:
                err_console.print(f"interrupted ({interrupts.signal_name(signum)}); nothing "
                                  f"half-written is left", markup=False, highlight=False)
                status = 128 + signum
        sys.exit(status if isinstance(status, int) else 0)


class _Progress(Progress):
    """A progress bar whose every update is also a point where a swallowed interruption is
    raised again (:func:`mpc_smg.interrupts.check`). Where stderr is not a terminal (a log, a
    pipe, CI) there is no bar; each phase (a new task, a new description) prints one line."""

    def add_task(self, description: str, *args: Any, **kwargs: Any) -> TaskID:
        self._log_phase(description, kwargs.get("total"))
        return super().add_task(description, *args, **kwargs)

    def update(self, task_id: TaskID, *args: Any, **kwargs: Any) -> None:
        interrupts.check()
        description = kwargs.get("description")
        if description is not None and description != self._tasks[task_id].description:
            self._log_phase(description, self._tasks[task_id].total)
        super().update(task_id, *args, **kwargs)

    def _log_phase(self, description: str, total: float | None) -> None:
        if not self.console.is_terminal:
            of = f" ({total:g})" if total else ""
            self.console.print(f"{description}{of} ...", markup=False, highlight=False,
                               soft_wrap=True)

    def advance(self, *args: Any, **kwargs: Any) -> None:
        interrupts.check()
        super().advance(*args, **kwargs)


def progress_bar(*columns: ProgressColumn | str, transient: bool = True) -> Progress:
    """A progress bar on stderr: description, bar, done/total, then ``columns``."""
    return _Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                     *columns, console=err_console, transient=transient)


GROUPS = {
    "bench": "Benchmarks: figures and ratios, side by side.",
    "report": "Reports: figures and recommendations.",
}
"""The shared command groups and their help: any module may add commands to them."""


def subgroup(app: typer.Typer, name: str, help: str | None = None) -> typer.Typer:
    """The command group ``name`` of ``app`` (``smg bench``, ``smg report``), created if no one
    has added it yet (``help``: default :data:`GROUPS`' text)."""
    for info in app.registered_groups:
        if info.name == name and info.typer_instance is not None:
            return info.typer_instance
    group = typer.Typer(no_args_is_help=True, help=help or GROUPS.get(name))
    app.add_typer(group, name=name)
    return group
