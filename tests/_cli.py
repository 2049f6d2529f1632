"""Running ``smg`` in tests: in process by default (Typer's ``CliRunner`` on the app with every
plugin's commands), as a real process only where the process itself is under test (exit status
and stderr end to end, signals, a fresh interpreter)."""

from __future__ import annotations

import subprocess
import sys

from click.testing import Result
from typer.testing import CliRunner

from mpc_smg.cli import smg_app


def smg(*args: str) -> Result:
    """``smg ARGS`` in this process; an unexpected exception propagates with its traceback."""
    return CliRunner().invoke(smg_app(), list(args), prog_name="smg", catch_exceptions=False)


def smg_process(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """``smg ARGS`` in a fresh interpreter."""
    return subprocess.run([sys.executable, "-m", "mpc_smg.cli", *args], capture_output=True,
                          text=True, timeout=timeout)
