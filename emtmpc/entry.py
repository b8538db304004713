"""The ``emt`` console script: SIGINT and SIGTERM are handled from the first instant.

The signal handlers (:func:`emtmpc.interrupt.handlers`) are installed before the command line's
modules (typer, rich, numpy, ...) are imported, so that a Ctrl-C at any moment, even during the
imports, ends in ``emt: aborted`` and exit 130 (143 after SIGTERM), never in a traceback.
"""

from __future__ import annotations

import sys


def main() -> None:
    from emtmpc import interrupt

    with interrupt.handlers():
        try:
            from emtmpc.cli import main as cli_main
        except KeyboardInterrupt:
            print("emt: aborted", file=sys.stderr)
            sys.exit(interrupt.exit_code())
        cli_main()


if __name__ == "__main__":
    main()
