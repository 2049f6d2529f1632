"""What every ``smg`` sub-command shares, ours and the plugins' (``tuning``, ``distill``): the
consoles, the one-line user error, the progress bar and the command groups.

It imports only typer and rich, so that a plugin's command module can import it at module level
without importing :mod:`mpc_smg.cli` (which loads the plugins) or anything heavy.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn

from mpc_smg.errors import SmgError

__all__ = ["GROUPS", "console", "err_console", "progress_bar", "subgroup", "user_errors"]

console = Console(width=None if sys.stdout.isatty() else 200)
"""Results (stdout); 200 columns when redirected, so tables are not wrapped in files."""
err_console = Console(stderr=True)
"""Errors, progress and logs (stderr)."""

F = TypeVar("F", bound=Callable[..., Any])


def user_errors(func: F) -> F:
    """Turn our own errors into one line on stderr and exit status 2 (no traceback)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (SmgError, FileExistsError) as exc:
            err_console.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def progress_bar(*columns: ProgressColumn | str, transient: bool = True) -> Progress:
    """A progress bar on stderr: description, bar, done/total, then ``columns``."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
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
