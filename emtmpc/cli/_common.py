"""Helpers shared by the CLI modules: JSON output, tables that fit the console, progress."""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import textwrap
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Literal, TextIO

import numpy as np
import typer

if TYPE_CHECKING:
    from rich.console import Console
    from rich.table import Table


def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o: Any) -> Any:
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def dumps(obj: Any) -> str:
    return json.dumps(_clean(json.loads(json.dumps(obj, default=_default))), indent=2, allow_nan=False)


def echo_json(obj: Any) -> None:
    typer.echo(dumps(obj))


def text_width() -> int:
    """The width of plain text lines: ``COLUMNS``, else the terminal's, else 80 (piped)."""
    import shutil

    env = os.environ.get("COLUMNS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    return shutil.get_terminal_size((PIPED_WIDTH, 24)).columns if sys.stdout.isatty() else PIPED_WIDTH


def echo_wrapped(line: str, indent: str = "  ") -> None:
    """One line of text on stdout, wrapped to :func:`text_width` (never between a number and its
    unit, never at a hyphen); continuation lines indented."""
    import re

    glued = re.sub(r"(\d) (%|L|g|kWh|g/kWh|s|ms|us|MiB|x)(?!\w)", "\\1\u00a0\\2", line)
    text = textwrap.fill(glued, width=max(40, text_width()), subsequent_indent=indent,
                         break_on_hyphens=False, break_long_words=False)
    typer.echo(text.replace("\u00a0", " "))


def _unwritable(folder: Path) -> str | None:
    """Why no file can be created in ``folder`` (None: one can)."""
    from emtmpc.io import create_new

    made: list[Path] = []
    try:
        os.close(create_new(folder, ".emt-probe-", "", made))
    except OSError as exc:
        return str(exc.strerror or exc)
    finally:
        for tmp in made:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    return None


def _probe(option: str, shown: Path, folder: Path) -> None:
    """A ConfigError naming ``option`` unless a file can be created in ``folder``."""
    from emtmpc.errors import ConfigError

    why = _unwritable(folder)
    if why is not None:
        raise ConfigError(f"{option} {shown}: cannot write in {folder} ({why})")


def check_out_dir(option: str, path: Path | str) -> Path:
    """Before any work: ``path`` is a writable folder, or does not exist and its parent is a
    writable folder (a typo must not create folders elsewhere). Creates nothing."""
    from emtmpc.errors import ConfigError

    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise ConfigError(f"{option} {path}: exists and is not a folder")
        _probe(option, path, path)
        return path
    if not path.parent.is_dir():
        raise ConfigError(f"{option} {path}: parent folder {path.parent} does not exist")
    _probe(option, path, path.parent)
    return path


def check_out_file(option: str, path: Path | str) -> Path:
    """Before any work: file ``path`` can be written (its folder exists and is writable; it is
    not a folder). Creates nothing."""
    from emtmpc.errors import ConfigError

    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a folder; give a file name")
    if not path.parent.is_dir():
        raise ConfigError(f"{option} {path}: folder {path.parent} does not exist")
    _probe(option, path, path.parent)
    return path


def pick_names(option: str, text: str, known: Sequence[str], noun: str, nouns: str) -> list[str]:
    """The comma-separated names of ``option`` in their order, repeats dropped, each one of
    ``known``: else one ConfigError naming the option, the name, the nearest known one and all."""
    import difflib

    from emtmpc.errors import ConfigError

    names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise ConfigError(f"{option} {text!r}: give a comma-separated list of {nouns}")
    for n in names:
        if n not in known:
            close = difflib.get_close_matches(n, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{option}: unknown {noun} {n!r}{hint} (known: {', '.join(known)})")
    return names


def cycle_list(option: str, text: str) -> list[str]:
    """The comma-separated cycles of ``option``, each a shipped name or a file that exists
    (:func:`emtmpc.resources.resolve`); else one ConfigError naming the option."""
    from emtmpc.errors import ConfigError
    from emtmpc.resources import resolve

    names = [c.strip() for c in text.split(",")]
    if not names or any(not n for n in names):
        raise ConfigError(f"{option} {text!r}: give a comma-separated list of cycle names or files")
    for n in names:
        try:
            resolve("cycles", n)
        except ConfigError as exc:
            raise ConfigError(f"{option}: {exc}") from None
    return names


class OutputFolder:
    """An output folder that holds only whole results.

    Files are written into a hidden staging folder inside it (:attr:`stage`); :meth:`commit`
    renames each into place (``os.replace``: a reader sees the old file or the new one, never
    half of one). If the command stops first (an error, Ctrl-C), the staging folder is removed,
    and the output folder too when this run created it and it is left empty: every file that
    was complete before stays as it was.

    ``default`` folders (the user gave no ``--out``) are created with their parents.
    """

    def __init__(self, option: str, path: Path | str, *, default: bool = False) -> None:
        self.option = option
        self.path = Path(path)
        self.default = default
        if not default:
            check_out_dir(option, self.path)
        else:        # a default folder is created with its parents: the first that exists
            existing = next(p for p in [self.path, *self.path.parents] if p.exists())
            if not existing.is_dir():
                from emtmpc.errors import ConfigError

                raise ConfigError(f"output folder {self.path}: {existing} is not a folder; give {option}")
            why = _unwritable(existing)
            if why is not None:
                from emtmpc.errors import ConfigError

                raise ConfigError(f"default output folder {self.path}: cannot write in "
                                  f"{existing.resolve()} ({why}); give {option} FOLDER")
        self._created: list[Path] = []
        self._stage: Path | None = None
        self._made: list[Path] = []          # the staging folder's name, recorded before it exists
        self.existing = {p.name for p in self.path.iterdir()} if self.path.is_dir() else set()

    @property
    def stage(self) -> Path:
        """The staging folder (created on first use, with the output folder if needed).

        Its name is recorded before it is made (:func:`emtmpc.io.create_new_folder`), so that
        :meth:`close` removes it even when a signal lands between the ``mkdir`` and the return (a
        Ctrl-C arrives just as a command starts writing)."""
        from emtmpc.io import create_new_folder

        if self._stage is None:
            self._created = [p for p in [self.path, *self.path.parents] if not p.exists()]
            self.path.mkdir(parents=self.default, exist_ok=True)     # deepest first ^
            self._stage = create_new_folder(self.path, ".emt-partial-", self._made)
        return self._stage

    def commit(self, names: Iterable[str] | None = None) -> list[Path]:
        """Move the staged files (``names``, default all) into the output folder."""
        stage = self.stage
        moved = []
        for name in (list(names) if names is not None else sorted(os.listdir(stage))):
            os.replace(stage / name, self.path / name)
            moved.append(self.path / name)
        return moved

    def close(self) -> None:
        """Remove the staging folder and whatever this run created that is left empty."""
        import shutil

        for made in self._made:             # the staging folder, made or about to be
            shutil.rmtree(made, ignore_errors=True)
        self._made.clear()
        self._stage = None
        for p in self._created:
            try:
                p.rmdir()       # only if empty
            except OSError:
                break

    def __enter__(self) -> OutputFolder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------ tables
Layout = Literal["wide", "compact", "transposed", "vertical"]
LAYOUTS: tuple[Layout, ...] = ("wide", "compact", "transposed", "vertical")


#: the width of piped output when ``COLUMNS`` does not say otherwise (a log, a pager, a mail)
PIPED_WIDTH = 80


def _output_width(console) -> int | None:
    """The width a table must fit: ``COLUMNS`` when set, else the terminal's; 80
    (:data:`PIPED_WIDTH`) when the output is piped."""
    env = os.environ.get("COLUMNS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    if console.is_terminal:
        return console.width
    return PIPED_WIDTH


def _build(layout: Layout, title: str | None, headers: Sequence[str], rows: Sequence[Sequence[str]],
           right: Sequence[bool]):
    from rich import box
    from rich.cells import cell_len
    from rich.table import Table

    def column(table, header: str, justify_right: bool, wrap_to: int | None = None) -> None:
        # numbers never wrap; "fold" instead of rich's default ellipsis if a cell is ever wider
        # than the console (only possible below the vertical layout's own width)
        if wrap_to is not None:     # header on as many lines as needed to be no wider than
            longest = max((cell_len(w) for w in header.split()), default=0)   # the data
            header = "\n".join(textwrap.wrap(header, width=max(wrap_to, longest))) or header
        table.add_column(header, justify="right" if justify_right else "left", no_wrap=True,
                         overflow="fold")

    if layout in ("wide", "compact"):
        compact = layout == "compact"
        table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=not compact,
                      collapse_padding=compact, padding=(0, 1), show_edge=not compact)
        for j, (h, r) in enumerate(zip(headers, right)):
            data = max((cell_len(row[j]) for row in rows), default=0)
            column(table, h, r, wrap_to=data if compact else None)
        for row in rows:
            table.add_row(*row)
        return table
    if layout == "transposed":      # one row per figure, one column per entity (strategy)
        table = Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1))
        column(table, headers[0], False)
        for row in rows:
            column(table, row[0], True)
        for j in range(1, len(headers)):
            table.add_row(headers[j], *[row[j] for row in rows])
        return table
    # vertical: one key/value block per entity
    from rich.console import Group
    from rich.text import Text

    blocks: list[Any] = [Text(title, style="bold")] if title else []
    for row in rows:
        table = Table(title=None, box=None, show_header=False, pad_edge=False, padding=(0, 1))
        column(table, "key", False)
        column(table, "value", True)
        table.add_row(Text(f"{headers[0]} {row[0]}", style="bold"), "")
        for h, cell in zip(headers[1:], row[1:]):
            table.add_row(f"  {h}", cell)
        blocks.append(table)
    return Group(*blocks)


def _width_of(renderable) -> int:
    """Width of ``renderable`` printed without any wrapping (its widest line)."""
    from rich.console import Console

    probe = Console(width=10_000, file=open(os.devnull, "w"), color_system=None,  # noqa: SIM115
                    legacy_windows=False)
    try:
        lines = probe.render_lines(renderable, probe.options, pad=False)
        return max((sum(len(seg.text) for seg in line) for line in lines), default=0)
    finally:
        probe.file.close()


def choose_layout(title: str | None, headers: Sequence[str], rows: Sequence[Sequence[str]],
                  width: int | None, right: Sequence[bool] | None = None) -> tuple[Layout, Table, int]:
    """The first of :data:`LAYOUTS` whose natural width fits ``width`` (``None``: no limit),
    with its renderable and that width; the vertical layout when nothing fits."""
    right = list(right) if right is not None else [False] + [True] * (len(headers) - 1)
    for layout in LAYOUTS:
        renderable = _build(layout, title, headers, rows, right)
        w = _width_of(renderable)
        if width is None or w <= width or layout == "vertical":
            return layout, renderable, w
    raise AssertionError("unreachable")


def print_table(headers: Sequence[str], rows: Iterable[Sequence[str]], *, title: str | None = None,
                right: Sequence[bool] | None = None, console: Console | None = None,
                width: int | None = None) -> Layout:
    """Print a table of preformatted cells that fits the console: the wide layout when it fits,
    else wrapped headers and tight padding, else entities as columns (transposed), else one
    key/value block per row. Cells are never cut: no "…" in a number.

    ``headers[0]`` names the entity column (e.g. "strategy"); ``right[i]`` right-aligns column i
    (default: every column but the first). ``width`` overrides the console's width. Returns the
    layout used.
    """
    from rich.console import Console

    console = console or Console()
    rows = [[str(c) for c in r] for r in rows]
    if any(len(r) != len(headers) for r in rows):
        raise ValueError(f"every row needs {len(headers)} cells")
    limit = width if width is not None else _output_width(console)
    layout, renderable, natural = choose_layout(title, headers, rows, limit, right)
    if limit is None and natural > console.width:   # piped: print at the table's own width
        console = Console(file=console.file, width=natural, color_system=None)
    console.print(renderable)
    return layout


# ---------------------------------------------------------------------------------- progress
class ProgressReporter:
    """Progress of long work on stderr, in and out of a terminal.

    In a terminal: a rich bar per task (transient). Otherwise (a log file, CI, a pipe): one plain
    line per task each time it passes another ``step_pct`` per cent, and when it ends, e.g.
    ``emt: DP backward: 40 % (595/1486), 12.3 s``. Use as a context manager; :meth:`task` gives
    the ``progress(done, total)`` callback the library functions take.
    """

    def __init__(self, *, stream: TextIO | None = None, step_pct: float = 10.0,
                 terminal: bool | None = None, prefix: str = "emt") -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.step_pct = float(step_pct)
        self.prefix = prefix
        if terminal is None:
            isatty = getattr(self.stream, "isatty", None)
            terminal = bool(isatty and isatty()) and os.environ.get("TERM") != "dumb"
        self.terminal = terminal
        self._progress = None
        if terminal:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self._progress = Progress(TextColumn("{task.description}", markup=False), BarColumn(),
                                      MofNCompleteColumn(), TimeElapsedColumn(),
                                      console=Console(file=self.stream), transient=True)

    def __enter__(self) -> ProgressReporter:
        from emtmpc.progress import reporting

        if self._progress is not None:
            self._progress.__enter__()
        self._ambient = reporting(self.task)     # the library's long phases report here too
        self._ambient.__enter__()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._ambient.__exit__(exc_type, exc, tb)
        if self._progress is not None:
            self._progress.__exit__(exc_type, exc, tb)

    def note(self, message: str) -> None:
        """One line of text on the same stream (above the bars in a terminal)."""
        if self._progress is not None:
            self._progress.console.print(f"{self.prefix}: {message}", highlight=False, markup=False)
        else:
            print(f"{self.prefix}: {message}", file=self.stream, flush=True)

    def task(self, description: str, total: int) -> Callable[[int, int], None]:
        """Start a task of ``total`` units; returns ``update(done, total)``."""
        from emtmpc.interrupt import check as check_interrupt

        total = max(int(total), 1)
        t0 = time.monotonic()          # display only: never feeds a simulated trajectory
        if self._progress is not None:
            bar, task_id = self._progress, self._progress.add_task(description, total=total)

            def update_bar(done: int, n: int = total) -> None:
                check_interrupt()
                bar.update(task_id, completed=int(done), total=max(int(n), 1))

            return update_bar
        state = {"next": self.step_pct, "done": False}

        def update_plain(done: int, n: int = total) -> None:
            check_interrupt()
            n = max(int(n), 1)
            pct = 100.0 * min(int(done), n) / n
            if state["done"] or (pct < state["next"] and done < n):
                return
            print(f"{self.prefix}: {description}: {pct:.0f} % ({int(done)}/{n}), "
                  f"{time.monotonic() - t0:.1f} s", file=self.stream, flush=True)
            while state["next"] <= pct:
                state["next"] += self.step_pct
            state["done"] = done >= n

        return update_plain
