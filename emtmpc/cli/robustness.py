"""`emt robustness`: MPC, A-ECMS and the rule on plants that are not the controllers' model.

Runs the case matrix (``--cases``, default ``configs/robustness/default.toml``) on one cycle
through the sweep machinery (a local process pool, or a Dask cluster with ``--scheduler``; every
finished run is a record beside the table, so the same command again resumes) and prints one
table: a row per case, a column per strategy holding its gap to that case's true-plant DP [%],
``*`` where the run did not sustain charge, ``!`` where it did not run clean. See
docs/robustness.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import typer

from emtmpc.cli._common import dumps
from emtmpc.errors import ConfigError

PLAIN_EVERY_S = 5.0


def _note(msg: str) -> None:
    print(f"emt: {msg}", file=sys.stderr)


class _Progress:
    """Plain progress lines on stderr (at most one per 5 s) and every failed run."""

    def __init__(self, label: str) -> None:
        self.label = label
        self._last = 0.0

    def __call__(self, state) -> None:
        rec = state.last_record or {}
        if rec.get("status") != "ok" and state.last is not None:
            _note(f"run {state.last.spec.name} failed: {rec.get('error')}")
        now = time.monotonic()
        if now - self._last >= PLAIN_EVERY_S or state.done == state.total:
            self._last = now
            eta = "?" if state.eta_s is None else f"{state.eta_s:.0f} s"
            _note(f"{self.label}: {state.done}/{state.total} runs, {state.elapsed_s:.0f} s, ETA {eta}")


def robustness_command(
    cycle: str = typer.Option("reference", "--cycle", metavar="<str>", show_default=False,
                              help="Cycle: a shipped name or a CSV path (default reference)."),
    strategies: str = typer.Option("mpc,ecms,rule", "--strategies", metavar="<list>", show_default=False,
                                   help="Comma-separated strategies, the table's columns (default mpc,ecms,rule)."),
    cases: str = typer.Option("default", "--cases", metavar="<file>", show_default=False,
                              help="Case file (TOML): a shipped name under configs/robustness or a path "
                                   "(default: the shipped matrix)."),
    estimator: str = typer.Option("truth", "--estimator", metavar="<str>", show_default=False,
                                  help="SOC the controllers see where a case names none: truth (default), ekf, ukf or "
                                       "fused (the SOC signal's bias estimated from current and voltage)."),
    rc_battery: bool = typer.Option(False, "--rc-battery",
                                    help="Run every case on the 1-RC battery plant (the plant every Kalman "
                                         "filter runs on): the ideal sensor's baseline for --estimator ekf/fused."),
    sensor_noise: bool = typer.Option(False, "--sensor-noise",
                                      help="Battery sensor noise, bias, quantisation and dropouts (the estimator "
                                           "config's [sensors]) for every case with a Kalman filter."),
    scheduler: str | None = typer.Option(None, "--scheduler", metavar="<address>",
                                            help="A running Dask scheduler (tcp://HOST:PORT); default: a local "
                                                 "process pool."),
    workers: int | None = typer.Option(None, "--workers", min=1,
                                          help="Processes of the local pool (default: the number of cores)."),
    out: Path | None = typer.Option(None, "--out", metavar="<path>",
                                       help="Results table, .parquet or .csv (default results/robustness-"
                                            "<cases>-<cycle>-<estimator>.parquet); the records beside it "
                                            "(<stem>.runs/) make a second call resume."),
    as_json: bool = typer.Option(False, "--json", help="Print the records (one per case and strategy) as JSON."),
    report: bool = typer.Option(False, "--report",
                                help="Also write the matrix as a heatmap: <stem>.html (self-contained), <stem>.png."),
) -> None:
    """Strategies on plants not their model: gaps to true-plant DPs.

    Each case's reference is the DP of its true plant."""
    from emtmpc.estimation import ESTIMATORS
    from emtmpc.resources import resolve
    from emtmpc.robustness import build_sweep, load_cases, parse_strategies

    if estimator not in ESTIMATORS:
        raise ConfigError(f"--estimator {estimator!r}: choose {', '.join(ESTIMATORS[:-1])} or {ESTIMATORS[-1]}")
    if scheduler is not None and workers is not None:
        raise ConfigError("--workers sizes the local pool; with --scheduler the cluster's workers run the matrix")
    names = parse_strategies(strategies)
    matrix = load_cases(resolve("robustness", cases))
    plant = {**({"rc_battery": True} if rc_battery else {}), **({"sensor_noise": True} if sensor_noise else {})}
    sweep = build_sweep(matrix, cycle, names, estimator=estimator,       # every spec validated here
                        base={"plant": plant} if plant else None)
    tail = ("-rc" if rc_battery else "") + ("-noise" if sensor_noise else "")
    table = _table_path(out, f"robustness-{matrix.name}-{Path(cycle).stem}-{estimator}{tail}")

    from emtmpc.sweep.runner import DaskPool, LocalPool, run_sweep
    from emtmpc.sweep.table import RunStore, runs_dir

    executor = DaskPool(scheduler) if scheduler is not None else LocalPool(workers)
    label = f"robustness {matrix.name} on {Path(cycle).stem}"
    _note(f"{label}: {len(matrix.cases)} case(s) x {len(names)} strateg{'y' if len(names) == 1 else 'ies'}; "
          f"{executor.describe()}; table {table}")
    try:
        summary = run_sweep(sweep, table, executor, progress=_Progress(label))
    except KeyboardInterrupt:
        _note(f"interrupted; finished runs are kept in {runs_dir(table)}: run the same command again to resume")
        raise
    finally:
        executor.close()
    records = RunStore(runs_dir(table)).load(r.key for r in sweep.runs)
    notes = [n for n, on in (("1-RC plant", rc_battery), ("sensor noise", sensor_noise)) if on]
    doc = _document(sweep, records, matrix, names, cycle, estimator + (f" ({', '.join(notes)})" if notes else ""),
                    table, summary)
    if report:
        doc["files"] += _write_report(doc, table)
    if as_json:
        typer.echo(dumps(doc))
        return
    _print(doc)


def _table_path(out: Path | None, stem: str) -> Path:
    from emtmpc.sweep.table import check_table_path

    if out is None:
        default = Path("results") / f"{stem}.parquet"
        default.parent.mkdir(parents=True, exist_ok=True)
        return default
    return check_table_path(out)


def _document(sweep, records, matrix, names, cycle, estimator, table, summary) -> dict[str, Any]:
    from emtmpc.robustness import check_targets, collect

    rows = collect(sweep, records, matrix, names)
    return {"cycle": Path(cycle).stem, "estimator": estimator, "cases_file": str(matrix.path),
            "matrix": matrix.name, "strategies": names, "cases": matrix.names,
            "about": {c.name: c.about for c in matrix.cases},
            "records": rows, "targets": check_targets(rows),
            "summary": summary.to_dict(), "files": [str(table)]}


def _write_report(doc: dict[str, Any], table: Path) -> list[str]:
    from emtmpc.report import write_robustness_report
    from emtmpc.robustness import heatmap_png

    html = write_robustness_report(table.with_suffix(".html"), doc)
    png = heatmap_png(doc, table.with_suffix(".png"))
    return [str(html), str(png)]


def _print(doc: dict[str, Any]) -> None:
    from emtmpc.cli._common import print_table
    from emtmpc.robustness import cell

    names = doc["strategies"]
    by = {(r["case"], r["strategy"]): r for r in doc["records"]}
    rows = []
    for c in doc["cases"]:
        ref = next((by[(c, s)].get("dp_fuel_equiv_g") for s in names if by[(c, s)].get("dp_fuel_equiv_g")), None)
        rows.append([c, *(cell(by[(c, s)]) for s in names), "—" if ref is None else f"{ref:.0f}"])
    print_table(["case", *names, "true DP g"], rows,
                title=f"{doc['cycle']} ({doc['estimator']}): gap to true-plant DP [%]")
    print("* not charge-sustaining (|dSOC| > 0.01), ! not clean (controller error, infeasible stage "
          "or fallback); true DP g: the case's true-plant DP, SOC-corrected")
    for t in doc["targets"]:
        mark = {True: "holds", False: "FAILS", None: "n/a"}[t["holds"]]
        print(f"{mark:5s}  {t['target']}: {t['detail']}")
    s = doc["summary"]
    _note(f"{s['ok']} ok, {s['failed']} failed, {s['executed']} run now, {s['skipped']} finished before; "
          f"wrote {', '.join(doc['files'])}")


def register(app: typer.Typer) -> None:
    app.command("robustness")(robustness_command)
