"""`emt sweep SPEC`: many runs on a local process pool or a Dask cluster, resumable.

The results table (Parquet or CSV by the extension of ``--out``) has one row per run; each
finished run is also a record file in the runs folder beside it, written as the run finishes,
so running the same command again after an interruption (Ctrl-C, a kill, a lost machine)
computes only what is missing. A sweep spec with a ``[pareto]`` table also writes the Pareto
view (table and PNG). Progress and the ETA go to stderr: a bar in a terminal, plain lines
otherwise. See docs/sweep.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import typer

from emtmpc.cli._common import dumps
from emtmpc.errors import ConfigError

PLAIN_EVERY_S = 5.0     # plain progress lines (stderr not a terminal): at most one per 5 s


def _note(msg: str) -> None:
    print(f"emt: {msg}", file=sys.stderr)


def _duration(s: float | None) -> str:
    if s is None:
        return "?"
    s = round(s)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else f"{m}m{sec:02d}s" if m else f"{sec}s"


class _SweepProgress:
    """A bar with the ETA on stderr in a terminal; plain lines otherwise (and for failures)."""

    def __init__(self, name: str, total: int, skipped: int) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.tty = self.console.is_terminal
        self.name = name
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[failed]}"), TimeElapsedColumn(),
                                 TextColumn("ETA {task.fields[eta]}"), console=self.console,
                                 transient=True, disable=not self.tty)
        self.task = self.progress.add_task(f"sweep {name}", total=total, completed=skipped,
                                           failed="", eta="?")
        self._last_line = 0.0

    def __enter__(self) -> _SweepProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)

    def __call__(self, state) -> None:
        failed = f"{state.failed} failed" if state.failed else ""
        self.progress.update(self.task, completed=state.done, failed=failed, eta=_duration(state.eta_s))
        rec = state.last_record or {}
        if rec.get("status") != "ok" and state.last is not None:
            self.progress.console.print(f"emt: run {state.last.index} failed: {rec.get('error')}",
                                        highlight=False, markup=False)
        if self.tty:
            return
        now = time.monotonic()
        if now - self._last_line >= PLAIN_EVERY_S or state.done == state.total:
            self._last_line = now
            _note(f"sweep {self.name}: {state.done}/{state.total} runs"
                  f"{f' ({state.failed} failed)' if state.failed else ''}, elapsed "
                  f"{_duration(state.elapsed_s)}, ETA {_duration(state.eta_s)}")


def _table_path(out: Path | None, name: str, create: bool) -> Path:
    from emtmpc.sweep.table import check_table_path

    if out is None:
        default = Path("results") / f"sweep-{name}.parquet"
        if create:
            default.parent.mkdir(parents=True, exist_ok=True)
        return default
    path = check_table_path(out)
    from emtmpc.cli._common import check_out_file

    check_out_file("--out", path)          # writable, before any run
    return path


def _print_rows(sweep, table: Path) -> None:
    """The table's main columns, through the CLI's one table printer (fits the console)."""
    from emtmpc.cli._common import print_table
    from emtmpc.sweep.table import read_table

    cols = ["index", *sweep.param_names, "status", "metrics.fuel_equiv_g", "metrics.cost_v", "run_time_s"]
    heads = {"index": "#", "metrics.fuel_equiv_g": "corr. fuel g", "metrics.cost_v": "V-cost",
             "run_time_s": "run s"}
    digits = {"metrics.fuel_equiv_g": 0, "metrics.cost_v": 2, "run_time_s": 1}

    def cell(c: str, v: Any) -> str:
        if v is None or v == "":
            return "—"
        if isinstance(v, float):
            return f"{v:.{digits[c]}f}" if c in digits else f"{v:.6g}"
        if isinstance(v, list):
            return "[" + ", ".join(f"{x:.3g}" if isinstance(x, float) else str(x) for x in v) + "]"
        s = str(v)
        return Path(s).stem if "/" in s else s

    rows = read_table(table)
    print_table([heads.get(c, c.rsplit(".", 1)[-1]) for c in cols],      # a dotted name by its last part
                [[cell(c, r.get(c)) for c in cols] for r in rows],
                title=f"sweep {sweep.name}: {len(rows)} runs",
                right=[c not in ("status",) for c in cols])


def sweep_command(
    spec: Path = typer.Argument(..., help="The sweep spec (TOML), e.g. configs/sweeps/small.toml."),
    scheduler: str | None = typer.Option(None, "--scheduler",
        help="Address of a running Dask scheduler (e.g. tcp://10.0.0.5:8786, started with "
             "`dask scheduler`); default: a local process pool."),
    workers: int | None = typer.Option(None, "--workers", min=1,
        help="Processes of the local pool (default: the number of cores)."),
    out: Path | None = typer.Option(None, "--out",
        help="Results table, .parquet or .csv (default results/sweep-<name>.parquet); the runs "
             "folder beside it (<stem>.runs/) keeps one record per finished run."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Run the failed runs again."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Validate the spec and list its runs; run nothing."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary JSON on stdout."),
) -> None:
    """Parameter sweep: a row per run, resumable, pool or Dask.

    One table row per run, resumable, on a local process pool or a Dask cluster."""
    from emtmpc.sweep.runner import DaskPool, LocalPool, run_sweep
    from emtmpc.sweep.spec import load_sweep
    from emtmpc.sweep.table import RunStore, runs_dir

    if not spec.is_file():
        raise ConfigError(f"sweep spec {spec}: no such file")
    if scheduler is not None and workers is not None:
        raise ConfigError("--workers sizes the local pool; with --scheduler the cluster's workers run "
                          "the sweep (start more with `dask worker ADDRESS`)")
    sweep = load_sweep(spec)
    table = _table_path(out, sweep.name, create=not dry_run)
    if dry_run:
        listing = {"sweep": sweep.name, "runs": [{"index": r.index, "run_key": r.key, "params": r.params}
                                             for r in sweep.runs]}
        if as_json:
            typer.echo(dumps(listing))
        else:
            for r in sweep.runs:
                typer.echo(f"{r.index:5d}  {r.key[:12]}  " + ", ".join(f"{k}={v}" for k, v in r.params.items()))
            _note(f"{len(sweep)} run(s), table {table}")
        return
    done_before = len([k for k, rec in RunStore(runs_dir(table)).load(r.key for r in sweep.runs).items()
                       if rec.get("status") == "ok" or not retry_failed])
    executor = DaskPool(scheduler) if scheduler is not None else LocalPool(workers)
    _note(f"sweep {sweep.name}: {len(sweep)} run(s), {done_before} finished before; "
          f"{executor.describe()}; table {table}")
    try:
        with _SweepProgress(sweep.name, len(sweep), done_before) as bar:
            summary = run_sweep(sweep, table, executor, retry_failed=retry_failed, progress=bar)
    except KeyboardInterrupt:
        _note(f"interrupted; finished runs are kept in {runs_dir(table)} and {table}: run the same "
              f"command again to resume")
        raise
    finally:
        executor.close()
    files = [str(table)]
    pareto: list[dict[str, Any]] = []
    if sweep.pareto is not None:
        from emtmpc.sweep.pareto import pareto_view, write_pareto

        groups = pareto_view(sweep, RunStore(runs_dir(table)).load(r.key for r in sweep.runs))
        if groups:
            files += [str(p) for p in write_pareto(groups, table)]
            pareto = [g.summary() for g in groups]
        else:
            _note("pareto: no finished run to compare")
    _note(f"{summary.ok} ok, {summary.failed} failed, {summary.executed} run now, {summary.skipped} "
          f"finished before, in {_duration(summary.wall_s)}; wrote {', '.join(files)}")
    if summary.failed:
        _note(f"{summary.failed} run(s) failed: see the error column (--retry-failed runs them again)")
    doc: dict[str, Any] = {"sweep": sweep.name, "spec": str(spec), "summary": summary.to_dict(), "pareto": pareto,
           "files": files}
    if as_json:
        typer.echo(dumps(doc))
        return
    if len(sweep) <= 60:
        _print_rows(sweep, table)
    for g in pareto:
        where = ("not among the runs" if g["paper_index"] is None else "non-dominated"
                 if g["paper_non_dominated"] else f"dominated by runs {g['paper_dominated_by']}")
        print(f"pareto {g['group']}: {len(g['non_dominated'])} of {g['runs']} runs non-dominated "
              f"(fuel vs J2, J3 of {', '.join(g['patterns'])}); the paper's eq (15) weights: {where}")


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep_command)
