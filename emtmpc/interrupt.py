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

:func:`on_signals` is the one signal handler under both: :func:`handlers` (the CLI's) and
:func:`hil.process.stop_on_signals` (the HIL nodes' and ``emt hil run``'s) differ only in what
the first signal does. Both share the second and third signal: a second is logged only (the
clean-up must not be cut short), a third ends the process at once with the first one's exit
code (a clean-up that hangs).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

log = logging.getLogger(__name__)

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


class Signals:
    """What :func:`on_signals` has received: every signal in order (``received``), and how many
    since the first one acted (``pending``; :meth:`rearm` sets it back, so that the next signal
    acts as if it were the first)."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self.pending = 0

    def rearm(self) -> None:
        self.pending = 0


@contextlib.contextmanager
def on_signals(first: Callable[[int], None] | None = None, *,
               before_exit: Callable[[], None] | None = None) -> Iterator[Signals]:
    """SIGINT and SIGTERM handled in the main thread for the duration; the old handlers come
    back. Each signal is recorded. The first calls ``first(signum)`` (which may raise; None:
    recorded only, the caller acts on it at its own safe points); a second is logged only; a
    third calls ``before_exit`` and ends the process at once with 128 + the first signal's
    number (130 SIGINT, 143 SIGTERM). Outside the main thread nothing is installed and nothing
    is recorded."""
    got = Signals()
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def handler(signum: int, frame: object) -> None:
        got.received.append(signum)
        got.pending += 1
        if got.pending >= 3:
            if before_exit is not None:
                before_exit()
            os._exit(128 + got.received[0])
        if got.pending > 1:
            log.info("%s again: already stopping", signal.Signals(signum).name)
        elif first is not None:
            first(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)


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

    def first(signum: int) -> None:
        global _received
        if _received is None:
            _received = signum
        raise Interrupted(signum)

    old_hook = sys.unraisablehook
    with on_signals(first) as got:

        def unraisable(info: Any) -> None:
            if isinstance(info.exc_value, KeyboardInterrupt) and _received is not None:
                got.rearm()          # swallowed: the next signal raises again
                return
            old_hook(info)

        sys.unraisablehook = unraisable
        _depth += 1
        try:
            yield
        finally:
            _depth -= 1
            sys.unraisablehook = old_hook


def reset() -> None:
    """Forget a recorded signal (tests that run several commands in one process)."""
    global _received
    _received = None
