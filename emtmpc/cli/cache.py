"""`emt cache info|clear`: the caches in the user's cache folder (see :mod:`emtmpc.cache`)."""

from __future__ import annotations

import os

import typer

from emtmpc.cli._common import echo_json, print_table

cache_app = typer.Typer(help="Caches in the user's cache folder: where, how big, clear.",
                        no_args_is_help=True)


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0  # type: ignore[assignment]
    raise AssertionError("unreachable")


@cache_app.command("info")
def info_command(
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
) -> None:
    """Where the caches are, and their files and bytes per kind."""
    from emtmpc import cache

    kinds = cache.info()
    numba_dir = os.environ.get("NUMBA_CACHE_DIR", "")
    root = str(cache.cache_root())
    total = sum(k.bytes for k in kinds)
    doc = {"root": root, "numba_cache_dir": numba_dir,
           "kinds": {k.kind: {"path": str(k.path), "files": k.files, "bytes": k.bytes} for k in kinds},
           "total_bytes": total}
    if as_json:
        echo_json(doc)
        return
    typer.echo(f"cache folder: {root}")
    if numba_dir and not numba_dir.startswith(root):
        typer.echo(f"numba kernels: {numba_dir} (NUMBA_CACHE_DIR set by you; not managed here)")
    if not kinds:
        typer.echo("empty")
        return
    print_table(["cache", "files", "size"],
                [[k.kind, str(k.files), _size(k.bytes)] for k in kinds]
                + [["total", str(sum(k.files for k in kinds)), _size(total)]])


@cache_app.command("clear")
def clear_command(
    kind: str | None = typer.Argument(None, metavar="KIND",
                                         help="Clear only this cache (e.g. numba); default: all."),
    as_json: bool = typer.Option(False, "--json", help="Print what was removed as JSON."),
) -> None:
    """Delete the caches; they are rebuilt when needed.

    numba recompiles its kernels on the next run (minutes), disk caches are recomputed.
    """
    from emtmpc import cache

    removed = cache.clear(kind)
    if as_json:
        echo_json({"root": str(cache.cache_root()), "removed": {
            k.kind: {"path": str(k.path), "files": k.files, "bytes": k.bytes} for k in removed}})
        return
    if not removed:
        typer.echo(f"nothing to clear in {cache.cache_root()}" + (f" for {kind!r}" if kind else ""))
        return
    for k in removed:
        typer.echo(f"removed {k.path} ({k.files} files, {_size(k.bytes)})")


def register(app: typer.Typer) -> None:
    app.add_typer(cache_app, name="cache")
