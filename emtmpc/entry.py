"""The entry points: the ``emt`` console script, and the entry of the scripts under ``benchmarks/``.

Both install the signal handlers (:func:`emtmpc.interrupt.handlers`) before anything heavy is
imported: this module imports only the standard library, :mod:`emtmpc.interrupt` and
:mod:`emtmpc.errors`, and the command line's modules (typer, rich, numpy, ...) come after.
A Ctrl-C at any moment of a command, even during those imports, ends in ``emt: aborted`` and
exit 130 (143 after SIGTERM), never in a traceback. Like the CLI, a place that prints.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NoReturn

from emtmpc import interrupt
from emtmpc.errors import EmtError, os_error_message


def main() -> None:
    with interrupt.handlers():
        try:
            from emtmpc.cli import main as cli_main
        except KeyboardInterrupt:
            print("emt: aborted", file=sys.stderr)
            sys.exit(interrupt.exit_code())
        cli_main()


def run_script(main: Callable[[], int | None], name: str) -> NoReturn:
    """The benchmark scripts' entry: the ``emt`` command's rules for a plain ``main()``.

    ``from emtmpc.entry import run_script; run_script(main, "<script>")`` in the script's
    ``__main__`` block. From then on SIGINT and SIGTERM end the script with ``<script>: aborted``
    on stderr and exit 130 or 143 (see :mod:`emtmpc.interrupt`), not a traceback, the imports
    ``main`` does included; an :class:`emtmpc.errors.EmtError`, or an ``OSError`` on a path (the
    ``emt`` command's rule), with ``<script>: error: ...`` and exit 2; otherwise the exit code is
    what ``main`` returned (None: 0). The scripts import nothing heavy at module level
    (tests/test_interrupts.py checks it), so what comes before this is the interpreter's start
    and 30-60 ms of imports."""
    with interrupt.handlers():
        code = _call(main, name)
    if code == 0 and interrupt.received() is not None:
        # swallowed where Python cannot raise (a destructor, a callback): the files are whole,
        # but the user asked the script to stop
        code = _aborted(name)
    sys.exit(code)


def progress_line(prefix: str = "") -> Callable[[str], None]:
    """A benchmark script's progress callback: each message a line on stderr after ``prefix``.
    Each call is a safe point too (:func:`emtmpc.interrupt.check`), as the ``emt`` command's
    progress updates are: a signal recorded but not raised (the second one, or one swallowed in
    a destructor) stops the script at its next progress line instead of at its end."""

    def line(message: str) -> None:
        interrupt.check()
        print(f"{prefix}{message}", file=sys.stderr, flush=True)

    return line


def _call(main: Callable[[], int | None], name: str) -> int:
    try:
        return main() or 0
    except KeyboardInterrupt:             # interrupt.Interrupted too
        return _aborted(name)
    except EmtError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        if interrupt.is_interrupt(exc):     # numba's SystemError after a Ctrl-C
            return _aborted(name)
        if isinstance(exc, OSError):       # an unreadable or unwritable path given by the user
            print(f"{name}: error: {os_error_message(exc)}", file=sys.stderr)
            return 2
        raise


def _aborted(name: str) -> int:
    print(f"{name}: aborted", file=sys.stderr)
    return interrupt.exit_code()


if __name__ == "__main__":
    main()
