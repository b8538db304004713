"""The entry of the scripts under ``benchmarks/``: the ``emt`` command's rules for a plain ``main()``.

``from emtmpc.cli.script import run as run_script; run_script(main, "<script>")`` (aliased: several
scripts have a ``run`` of their own). From then on SIGINT and SIGTERM end the script with
``<script>: aborted`` on stderr and exit 130 or 143 (see :mod:`emtmpc.interrupt`), not a
traceback; an :class:`emtmpc.errors.EmtError` with ``<script>: error: ...`` and exit 2; otherwise
the exit code is what ``main`` returned (None: 0). A signal during the script's own module-level
imports, before this runs, is still Python's. Like the CLI, a place that prints.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NoReturn

from emtmpc import interrupt
from emtmpc.errors import EmtError


def run(main: Callable[[], int | None], name: str) -> NoReturn:
    """Run ``main()`` under :func:`emtmpc.interrupt.handlers` and exit with its code."""
    with interrupt.handlers():
        code = _call(main, name)
    if code == 0 and interrupt.received() is not None:
        # swallowed where Python cannot raise (a destructor, a callback): the files are whole,
        # but the user asked the script to stop
        code = _aborted(name)
    sys.exit(code)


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
        raise


def _aborted(name: str) -> int:
    print(f"{name}: aborted", file=sys.stderr)
    return interrupt.exit_code()
