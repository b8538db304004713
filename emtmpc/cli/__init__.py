"""The ``emt`` command line. The only place in the package that prints.

Each command group lives in its own module and registers itself on :data:`app`.
Any :class:`emtmpc.errors.EmtError` becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import logging
import sys

import typer

from emtmpc import __version__
from emtmpc.errors import EmtError, os_error_message

app = typer.Typer(
    name="emt",
    help="Energy management for EMT tracked vehicles: DP benchmark, MPC, estimation, CAN HIL.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    # plain click help: rich markup would swallow "[stages]"-style units in the help texts and
    # typer's rich panels print a "<bool>" type beside every flag
    rich_markup_mode=None,
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"emt {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True,
                                 help="Print the version and exit."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log INFO messages to stderr."),
) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _register() -> None:
    from emtmpc.cli import ahp, bench, cache, compare, crossval, cycle, dp, estimate, hil, robustness, sweep

    for mod in (cycle, ahp, dp, compare, crossval, estimate, bench, cache, hil, sweep, robustness):
        mod.register(app)
    for group in app.registered_groups:      # sub-command groups render their help alike
        if group.typer_instance is not None:
            group.typer_instance.rich_markup_mode = None


_register()


def fail(message: str) -> None:
    """Raise the CLI's bad-input error (one line on stderr, exit 2)."""
    raise EmtError(message)


def _click_modules() -> list:
    """The click implementations typer may raise from: typer >= 0.2x vendors its own
    (``typer._click``); older typer uses the ``click`` package. Both are handled."""
    mods = []
    try:
        from typer import _click as vendored
        mods.append(vendored)
    except ImportError:
        pass
    try:
        import click
        mods.append(click)
    except ImportError:
        pass
    return mods


def _classes(name: str) -> tuple:
    return tuple(c for m in _CLICK for c in [getattr(m.exceptions, name, None)] if isinstance(c, type))


_CLICK = _click_modules()
_EXIT = (*_classes("Exit"), typer.Exit)
_ABORT = (*_classes("Abort"), typer.Abort)
_USAGE = _classes("ClickException")


def _usage_line(exc) -> str:
    """A click usage error (a bad option value, a missing argument, an unknown option) as the
    one line every other error is: what is wrong, and where the help is."""
    ctx = getattr(exc, "ctx", None)
    where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
    message = exc.format_message()
    cause, param = exc.__cause__, getattr(exc, "param", None)
    errors = getattr(cause, "errors", None)
    if param is not None and callable(errors):     # typer's pydantic coercion: value and limit
        try:
            first = errors()[0]
            opts = getattr(param, "opts", None) or [getattr(param, "name", "?")]
            name = max(opts, key=len)
            msg = str(first["msg"])
            message = f"{name} {first['input']}: {msg[:1].lower()}{msg[1:]}"
        except (IndexError, KeyError, TypeError):
            pass
    return f"emt: error: {message}{where}"


def main(argv: list[str] | None = None) -> None:
    """Run the command line. SIGINT and SIGTERM end any command with ``emt: aborted`` and exit
    130 or 143 (see :mod:`emtmpc.interrupt`); bad input with one line and exit 2."""
    from emtmpc import interrupt

    with interrupt.handlers():
        code = _run(argv)
    if code == 0 and interrupt.received() is not None:
        # the interrupt was swallowed where Python cannot raise (a destructor, a callback) and the
        # command ran on: its files are whole, but the user asked it to stop
        print("emt: aborted", file=sys.stderr)
        code = 130
    if code == 130:
        code = interrupt.exit_code()
    sys.exit(code)


def _run(argv: list[str] | None) -> int:
    try:
        code = app(args=argv, prog_name="emt", standalone_mode=False)
    except _EXIT as exc:
        return int(getattr(exc, "exit_code", 0) or 0)
    except (*_ABORT, KeyboardInterrupt):
        print("emt: aborted", file=sys.stderr)
        return 130
    except _USAGE as exc:
        print(_usage_line(exc), file=sys.stderr)
        return 2
    except EmtError as exc:
        print(f"emt: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        from emtmpc import interrupt

        if interrupt.is_interrupt(exc):     # numba's SystemError after a Ctrl-C
            print("emt: aborted", file=sys.stderr)
            return 130
        if isinstance(exc, OSError):   # unreadable or unwritable path given by the user
            print(f"emt: error: {os_error_message(exc)}", file=sys.stderr)
            return 2
        raise
    # non-standalone typer returns typer.Exit's code, and Ctrl-C as 130, instead of raising
    if code == 130:
        print("emt: aborted", file=sys.stderr)
    return code if isinstance(code, int) else 0
