"""Stop on the first Ctrl-C (SIGINT) or SIGTERM, wherever the process is.

Python turns SIGINT into a ``KeyboardInterrupt`` at the next bytecode, but an exception raised
while a solver calls back into Python is printed and swallowed by the solver's C++ layer, and the
episode goes on (3 of 4 Ctrl-C were lost in a long ``smg run``). SIGTERM, as ``timeout`` sends,
kills the process outright, so no ``finally`` block runs and staging folders are left behind.

:func:`handled` installs one handler for both signals that raises :class:`Interrupted` (a
``KeyboardInterrupt``, so every ``except KeyboardInterrupt`` and ``finally`` still applies) and
*remembers* the signal; :func:`check`, called at every progress update, raises it again if a
library swallowed it. The exit status is ``128 + signal number`` (130, 143).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["SIGNALS", "Interrupted", "check", "deferred", "handled", "install", "received",
           "signal_name"]

SIGNALS = (signal.SIGINT, signal.SIGTERM)

_received: int | None = None


class Interrupted(KeyboardInterrupt):
    """The process received SIGINT or SIGTERM."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum


def _handler(signum: int, frame: FrameType | None) -> None:
    global _received
    _received = signum
    raise Interrupted(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


def received() -> int | None:
    """The first signal received since :func:`install`, or None."""
    return _received


def check() -> None:
    """Raise :class:`Interrupted` again if a signal came and something swallowed it."""
    if _received is not None:
        raise Interrupted(_received)


def install() -> None:
    """Handle SIGINT and SIGTERM from now on (main thread only; elsewhere a no-op)."""
    global _received
    if threading.current_thread() is not threading.main_thread():
        return
    _received = None
    for sig in SIGNALS:
        signal.signal(sig, _handler)


@contextmanager
def handled() -> Iterator[None]:
    """:func:`install` for the block, then the previous handlers again (tests run commands in
    process: pytest keeps its own Ctrl-C)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in SIGNALS}
    install()
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back for the block (a clean-up that must not be cut short);
    a signal that came meanwhile is delivered when it ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
