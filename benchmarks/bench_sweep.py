"""Sweep throughput: the speed-up of 2 local workers over 1, and the per-run overhead of the Dask
path against the local pool, measured in one invocation; prints JSON (and writes it with --out).

    python benchmarks/bench_sweep.py [--runs 6] [--tiny-runs 40] [--repeats 1] [--out FILE]

* Calibration: two pure-Python spins one after the other, then two at once, on 2 processes: the
  speed-up a trivially parallel workload gets from the machine at that moment (2 when idle).
* Speed-up: ``--runs`` identical-cost runs (the rule strategy on the whole reference cycle, a
  different ``seed`` each so that each is its own run) through :func:`run_sweep` on a local pool
  of 1 and of 2 processes. ``speedup = T(1 worker) / T(2 workers)``, and its ratio to the
  calibration's speed-up (1: the sweep scales as well as the machine lets anything scale).
* Overhead: ``--tiny-runs`` runs on a 5-stage cycle (the simulation itself a few ms), on the local
  pool of 2 processes and on a Dask ``LocalCluster`` (2 worker processes of 1 thread, bound to
  127.0.0.1). ``overhead_per_run_ms = (T(dask) - T(local)) / n``, with both per-run figures and
  their ratio beside it.

Every executor is started and warmed up (each worker imports the package and runs a few tiny
runs) before it is timed, so the figures are the steady state of a long sweep, not process
start-up. Timed sweeps write their records and table into a fresh temporary folder each, as a
real sweep does. Wall-clock figures of a shared machine are noisy: the load average is reported,
and ``--repeats`` alternates the measurements: times are medians over the repeats, ratios the
medians of the ratios within each repeat. ``busy_over_wall`` (the
runs' own times, measured in the workers, summed over the wall time) tells how many cores the
sweep actually got: a speed-up below 2 with it below 2 is a busy machine, not the pool.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

# the package is imported where used, under the entry's interrupt handlers


def _cycle(folder: Path, seconds: int | None) -> str:
    if seconds is None:
        return "reference"
    from emtmpc.resources import resolve

    lines = resolve("cycles", "reference").read_text().splitlines()
    path = folder / f"ref{seconds}.csv"
    path.write_text("\n".join(lines[: seconds + 2]) + "\n")
    return str(path)


def _sweep(cycle: str, n: int, first_seed: int = 0):
    from emtmpc.sweep.spec import expand

    return expand({"base": {"cycle": cycle, "strategy": "rule"},
                   "axes": {"seed": list(range(first_seed, first_seed + n))}}, where="bench")


def _timed(sweep, executor, folder: Path) -> tuple[float, float]:
    """Wall time of the sweep, and the sum of its runs' own times (measured in the workers)."""
    from emtmpc.sweep.runner import run_sweep
    from emtmpc.sweep.table import RunStore, runs_dir

    out = Path(tempfile.mkdtemp(dir=folder)) / "t.parquet"
    t0 = time.perf_counter()
    summary = run_sweep(sweep, out, executor, table_every_s=1e9)
    wall = time.perf_counter() - t0
    if summary.ok != len(sweep):
        raise SystemExit(f"bench: {summary.failed} run(s) failed: {summary.failures[:1]}")
    busy = sum(r["run_time_s"] for r in RunStore(runs_dir(out)).load().values())
    return wall, busy


def _spin(n: int) -> float:
    """The calibration workload: pure-Python arithmetic, one core, no memory traffic."""
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i % 7
    return time.perf_counter() - t0


def _calibrate(pool, n: int) -> tuple[float, float]:
    """Two spins one after the other, then two at once, on a warm pool of 2 processes: the
    parallelism the machine offers a trivially parallel workload at this moment."""
    t0 = time.perf_counter()
    pool.submit(_spin, n).result()
    pool.submit(_spin, n).result()
    serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    list(pool.map(_spin, [n, n]))
    return serial, time.perf_counter() - t0


def _warm(executor, tiny_cycle: str, folder: Path, workers: int) -> None:
    _timed(_sweep(tiny_cycle, 4 * workers, first_seed=10_000), executor, folder)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=6, help="runs of the speed-up workload")
    ap.add_argument("--tiny-runs", type=int, default=40, help="runs of the overhead workload")
    ap.add_argument("--repeats", type=int, default=1, help="alternated repetitions (median reported)")
    ap.add_argument("--spin", type=int, default=10_000_000, help="iterations of the calibration spin")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args(argv)

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from distributed import Client, LocalCluster

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        tiny = _cycle(folder, 5)
        big = _sweep("reference", args.runs)
        small = _sweep(tiny, args.tiny_runs)
        t1: list[tuple[float, float]] = []
        t2: list[tuple[float, float]] = []
        tl: list[tuple[float, float]] = []
        td: list[tuple[float, float]] = []
        cal: list[tuple[float, float]] = []
        spinners = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"))
        spinners.submit(_spin, 1000).result()
        from emtmpc.sweep.runner import DaskPool, LocalPool

        one, two = LocalPool(1), LocalPool(2)
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address="127.0.0.1:0")
        client = Client(cluster)
        dask = DaskPool(client=client)
        try:
            for ex, w in ((one, 1), (two, 2), (dask, 2)):
                _warm(ex, tiny, folder, w)
            for rep in range(args.repeats):
                load = os.getloadavg()[0]
                print(f"bench sweep: repeat {rep + 1}/{args.repeats} (load {load:.1f})", file=sys.stderr)
                cal.append(_calibrate(spinners, args.spin))
                t1.append(_timed(big, one, folder))
                t2.append(_timed(big, two, folder))
                tl.append(_timed(small, two, folder))
                td.append(_timed(small, dask, folder))
        finally:
            spinners.shutdown()
            one.close()
            two.close()
            client.close()
            cluster.close()

    m1, m2, ml, md = (statistics.median(w for w, _ in x) for x in (t1, t2, tl, td))
    b1, b2 = (statistics.median(b for _, b in x) for x in (t1, t2))
    c1, c2 = statistics.median(a for a, _ in cal), statistics.median(b for _, b in cal)
    # ratios of the measurements of the same repeat (taken minutes apart at most), then the
    # median over repeats: the machine's load drifts less within a repeat than across them
    r_speed = statistics.median(a[0] / b[0] for a, b in zip(t1, t2))
    r_cal = statistics.median(a / b for a, b in cal)
    r_dask = statistics.median(b[0] / a[0] for a, b in zip(tl, td))
    r_over = statistics.median((b[0] - a[0]) / n for a, b in zip(tl, td) for n in [args.tiny_runs])
    n_tiny = args.tiny_runs
    doc = {
        "benchmark": "sweep",
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "load_average_1min_end": round(os.getloadavg()[0], 2),
        "calibration": {
            "workload": f"2 pure-Python spins of {args.spin} iterations, one after the other, then at once",
            "serial_s": round(c1, 3),
            "parallel_s": round(c2, 3),
            "speedup_2_over_1": round(r_cal, 3),
            "samples_serial_s": [round(a, 3) for a, _ in cal],
            "samples_parallel_s": [round(b, 3) for _, b in cal],
        },
        "speedup": {
            "workload": f"{args.runs} rule runs on the whole reference cycle (1486 stages)",
            "one_worker_s": round(m1, 3),
            "two_workers_s": round(m2, 3),
            "speedup_2_over_1": round(r_speed, 3),
            "speedup_over_calibration_speedup": round(statistics.median(
                (a[0] / b[0]) / (c[0] / c[1]) for a, b, c in zip(t1, t2, cal)), 3),
            "per_run_one_worker_s": round(m1 / args.runs, 3),
            # the runs' own times summed (measured in the workers) over the wall time: the
            # cores the sweep actually got (2 on an idle 2-core machine)
            "busy_over_wall_one_worker": round(b1 / m1, 3),
            "busy_over_wall_two_workers": round(b2 / m2, 3),
            "mean_run_time_one_worker_s": round(b1 / args.runs, 3),
            "mean_run_time_two_workers_s": round(b2 / args.runs, 3),
            "samples_one_worker_s": [round(w, 3) for w, _ in t1],
            "samples_two_workers_s": [round(w, 3) for w, _ in t2],
        },
        "dask_overhead": {
            "workload": f"{n_tiny} rule runs on a 5-stage cycle, 2 workers each",
            "local_pool_s": round(ml, 3),
            "dask_s": round(md, 3),
            "per_run_local_ms": round(1e3 * ml / n_tiny, 2),
            "per_run_dask_ms": round(1e3 * md / n_tiny, 2),
            "overhead_per_run_ms": round(1e3 * r_over, 2),
            "dask_over_local": round(r_dask, 3),
            "samples_local_s": [round(w, 3) for w, _ in tl],
            "samples_dask_s": [round(w, 3) for w, _ in td],
        },
    }
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out is not None:
        from emtmpc.io import write_atomic

        write_atomic(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "bench_sweep")
