"""Interrupts (SIGINT, SIGTERM) are the user's, never a controller failure.

The CLI installs :func:`handlers` for the duration of a command: the first SIGINT or SIGTERM
records the signal and raises :class:`Interrupted` (a :class:`KeyboardInterrupt`) in the main
thread, so that every ``finally`` runs and the command can remove what it had not finished.

A broad ``except Exception`` that keeps a loop alive (the controller node's strategy guard, the
MPC's own guard, a sweep's run) must not swallow an interrupt in disguise: numba and numpy turn a
``KeyboardInterrupt`` raised while compiled code runs into a ``SystemError`` ("... returned a
result with an exception set"). Such guards call :func:`reraise_if_interrupted` first: if a
signal was recorded, or the exception was caused by a ``KeyboardInterrupt``, the interrupt is
raised again instead of the exception being taken for a failure.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

#: exit codes of a command stopped by a signal (128 + the signal's number, the shell's rule)
EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}

_received: int | None = None
_depth = 0


class Interrupted(KeyboardInterrupt):
    """The run was stopped by signal ``signum`` (SIGINT or SIGTERM)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def received() -> int | None:
    """The signal recorded since :func:`handlers` was entered (None: none)."""
    return _received


def exit_code() -> int:
    """130 after SIGINT (or a plain KeyboardInterrupt), 143 after SIGTERM."""
    return EXIT_CODES.get(signal.Signals(_received), 130) if _received is not None else 130


def _caused_by_interrupt(exc: BaseException | None) -> bool:
    seen = 0
    while exc is not None and seen < 20:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is an interrupt in disguise: a signal was recorded, or ``exc`` was caused
    by a KeyboardInterrupt (a command's last handler then ends it as aborted)."""
    return _received is not None or _caused_by_interrupt(exc)


def reraise_if_interrupted(exc: BaseException) -> None:
    """Raise :class:`Interrupted` (from ``exc``) when ``exc`` is an interrupt in disguise
    (:func:`is_interrupt`). Returns otherwise."""
    if is_interrupt(exc):
        raise Interrupted(_received if _received is not None else signal.SIGINT) from exc


def check() -> None:
    """Raise :class:`Interrupted` if a signal was recorded: called at safe points of long loops
    (every progress update), so that an interrupt swallowed where Python cannot raise (a
    destructor, a callback: "Exception ignored in ...") still stops the command."""
    if _received is not None:
        raise Interrupted(_received)


@contextlib.contextmanager
def handlers() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread for the duration. The
    first signal raises; a second one is recorded only (the clean-up must not be cut short); a
    third ends the process at once (a clean-up that hangs). The old handlers come back.

    An interrupt raised where Python cannot raise (a destructor, a weakref or GC callback) is
    "unraisable": Python would print it with a traceback and run on. For the duration it is
    silenced instead (the signal stays recorded: :func:`check` and the command's end see it),
    and the next signal raises again, as if it were the first: the user's next Ctrl-C stops the
    command rather than being only recorded. Other unraisable exceptions go to the old hook."""
    global _received, _depth
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _depth == 0:             # a new command (tests run several in one process)
        _received = None
    count = [0]

    def handler(signum: int, frame: object) -> None:
        global _received
        count[0] += 1
        if _received is None:
            _received = signum
        if count[0] == 1:
            raise Interrupted(signum)
        if count[0] >= 3:
            os._exit(EXIT_CODES.get(signal.Signals(_received), 130))

    old_hook = sys.unraisablehook

    def unraisable(info: Any) -> None:
        if isinstance(info.exc_value, KeyboardInterrupt) and _received is not None:
            count[0] = 0          # swallowed: the next signal raises again
            return
        old_hook(info)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    sys.unraisablehook = unraisable
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        sys.unraisablehook = old_hook
        for s, h in old.items():
            signal.signal(s, h)


def reset() -> None:
    """Forget a recorded signal (tests that run several commands in one process)."""
    global _received
    _received = None
