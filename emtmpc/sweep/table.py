"""The results of a sweep: one record file per finished run, and the table built from them.

Each finished run is one small JSON file ``<key>.json`` in the runs folder beside the table
(``results/sweep-x.parquet`` keeps its runs in ``results/sweep-x.runs/``), written atomically as
the run finishes. The records are the durable state: the table (Parquet through pyarrow, or CSV
by extension) is rebuilt from them, so a killed sweep loses at most the runs in flight, and a
resumed one skips every run whose key has a record.

The table has one row per run of the sweep, in the sweep's order: ``index``, ``run_key``,
``spec_hash``, the parameters that vary (by their dotted names), ``status`` (``ok``, ``error`` or
``pending``), ``error``, ``run_time_s``, ``worker``, ``finished_at``, the metrics flattened with
the keys of ``emt simulate --json`` (``metrics.fuel_g``, ``metrics.constraint_violations.
projections``, ``metrics.j_mean_per_pattern.low.J2``; list items by position), and the full
``spec`` as JSON. :func:`is_timing_column` tells the columns that depend on the wall clock.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from emtmpc.errors import ConfigError
from emtmpc.io import atomic_open, write_atomic

if TYPE_CHECKING:
    from emtmpc.sweep.spec import Sweep

log = logging.getLogger(__name__)

FORMAT = "emtmpc-sweep-run/1"
HEAD = ("index", "run_key", "spec_hash")
RUN_COLUMNS = ("status", "error", "run_time_s", "worker", "finished_at")
TABLE_SUFFIXES = (".parquet", ".csv")


def is_timing_column(name: str) -> bool:
    """Whether a column depends on the wall clock (never on the simulated trajectory)."""
    if name in ("run_time_s", "worker", "finished_at"):
        return True
    if name.startswith(("metrics.step_time_ms", "metrics.startup_ms")):
        return True
    return name.startswith("metrics.controller.") and "_ms" in name


def runs_dir(table: Path) -> Path:
    """The runs folder of a table: ``x.parquet`` -> ``x.runs`` (shared by ``x.csv``)."""
    return Path(table).with_suffix(".runs")


def check_table_path(table: Path) -> Path:
    table = Path(table)
    if table.suffix not in TABLE_SUFFIXES:
        raise ConfigError(f"--out {table}: the table must end in .parquet or .csv")
    if not table.parent.is_dir():
        raise ConfigError(f"--out {table}: folder {table.parent} does not exist")
    if table.exists() and not table.is_file():
        raise ConfigError(f"--out {table}: exists and is not a file")
    return table


class RunStore:
    """The runs folder: one ``<key>.json`` record per finished run."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def load(self, keys: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
        """The readable records (of ``keys`` only, if given); an unreadable one is skipped with
        a warning, and its run is computed again."""
        if not self.folder.is_dir():
            return {}
        wanted = set(keys) if keys is not None else None
        out: dict[str, dict[str, Any]] = {}
        for f in sorted(self.folder.glob("*.json")):
            if wanted is not None and f.stem not in wanted:
                continue
            try:
                rec = json.loads(f.read_text())
            except (OSError, ValueError) as exc:
                log.warning("run record %s unreadable (%s); the run is computed again", f, exc)
                continue
            if rec.get("format") != FORMAT or rec.get("key") != f.stem:
                log.warning("run record %s is not a sweep run record; ignored", f)
                continue
            out[f.stem] = rec
        return out

    def save(self, record: dict[str, Any]) -> Path:
        self.folder.mkdir(exist_ok=True)
        return write_atomic(self.folder / f"{record['key']}.json",
                            json.dumps(_finite(record), allow_nan=False))


def _finite(o: Any) -> Any:
    """Non-finite floats as None (strict JSON, Parquet-friendly)."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def flatten(obj: Any, prefix: str) -> dict[str, Any]:
    """Nested dicts and lists as dotted columns (list items by position); None leaves dropped."""
    out: dict[str, Any] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}"))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}.{i}"))
    elif obj is not None:
        out[prefix] = obj
    return out


def build_rows(sweep: Sweep, records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per run of ``sweep``, in its order (runs without a record: ``pending``)."""
    rows = []
    for run in sweep.runs:
        rec = records.get(run.key)
        row: dict[str, Any] = {"index": run.index, "run_key": run.key, "spec_hash": run.spec.spec_hash()}
        row.update(run.params)
        if rec is None:
            row.update(status="pending", error=None, run_time_s=None, worker=None, finished_at=None)
        else:
            row.update({c: rec.get(c) for c in RUN_COLUMNS})
            row.update(flatten(rec.get("metrics") or {}, "metrics"))
        row["spec"] = run.spec.to_json()
        rows.append(row)
    return rows


def columns_of(rows: list[dict[str, Any]], param_names: Iterable[str]) -> list[str]:
    """Head, parameters, run columns, metric columns (first-seen order), spec."""
    cols = list(HEAD) + [p for p in param_names if p not in HEAD] + list(RUN_COLUMNS)
    seen = set(cols) | {"spec"}
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    return [*cols, "spec"]


def write_table(path: Path, rows: list[dict[str, Any]], param_names: Iterable[str]) -> Path:
    """Write ``rows`` to ``path`` (``.parquet`` or ``.csv``) atomically."""
    path = Path(path)
    cols = columns_of(rows, param_names)
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = [_arrow_column([r.get(c) for r in rows]) for c in cols]
        table = pa.Table.from_arrays(arrays, names=cols)
        with atomic_open(path, "wb", suffix=".parquet") as fh:
            pq.write_table(table, fh)
    else:
        with atomic_open(path, "w", suffix=".csv") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(cols)
            for r in rows:
                w.writerow([_csv_cell(r.get(c)) for c in cols])
    return path


def _arrow_column(values: list[Any]):
    """A pyarrow array of ``values``; lists of numbers stay lists, anything mixed or nested
    becomes its JSON text."""
    import pyarrow as pa

    if any(isinstance(v, dict) for v in values):
        return pa.array([None if v is None else json.dumps(v, sort_keys=True) for v in values], pa.string())
    try:
        arr = pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return pa.array([None if v is None else json.dumps(v) for v in values], pa.string())
    return arr


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a table written by :func:`write_table` (CSV cells as text)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path).to_pylist()
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))
