"""Running a sweep: a local process pool or an existing Dask cluster, resumable, nothing lost.

The driver sends each worker nothing but the run's spec (and the code version and input hashes
it expects); the worker checks both, runs :func:`emtmpc.sim.loop.simulate` and returns a record.
Everything a run needs is rebuilt or loaded in the worker's process: the DP memo is per process,
the causal cost-to-go comes from its on-disk cache in the user's cache folder
(:mod:`emtmpc.calibration`: calibration artifacts, DP solutions), computed once per key on a miss.

The driver writes each record as it arrives (:class:`~emtmpc.sweep.table.RunStore`) and rebuilds
the table every ``table_every_s`` and at the end, also after an interruption. A failed run is a
record with ``status = "error"`` and its message; the sweep goes on. A run whose record exists
is not computed again (a failed one only with ``retry_failed``).

Executors: :class:`LocalPool` (``concurrent.futures.ProcessPoolExecutor``, spawned processes) and
:class:`DaskPool` (``distributed.Client`` on a scheduler started the standard way: ``dask
scheduler``, ``dask worker ADDRESS``). Both expose ``run(tasks)``, an iterator of
``(task, record)`` in completion order.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
import socket
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from emtmpc.errors import EmtError
from emtmpc.interrupt import reraise_if_interrupted
from emtmpc.sweep.spec import Sweep, SweepRun, code_version, input_hashes
from emtmpc.sweep.table import FORMAT, RunStore, build_rows, runs_dir, write_table

if TYPE_CHECKING:
    from distributed import Client

log = logging.getLogger(__name__)

#: how often a pool may break (a worker process dying) under a run before it is recorded failed
MAX_POOL_BREAKS = 3


# ---------------------------------------------------------------------------- worker side
def make_task(run: SweepRun, code: str, threads: int = 1) -> dict[str, Any]:
    """What a worker receives: plain data only. ``threads``: the numba threads the run may use
    (the DP's parallel kernel); the sweep's parallelism is across runs, so one by default."""
    return {"key": run.key, "spec": run.spec.to_dict(), "code": code, "inputs": dict(run.inputs),
            "threads": int(threads)}


def execute_run(task: dict[str, Any]) -> dict[str, Any]:
    """Run one task in this process and return its record; a failure is a record, never an
    exception (the sweep goes on)."""
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import spec_from_dict

    t0 = time.perf_counter()
    rec = _record(task)
    try:
        spec = spec_from_dict(task["spec"], where=f"run {task['key'][:12]}")
        code = code_version()
        if code != task["code"]:
            raise EmtError(f"this worker runs code version {code}, the sweep {task['code']}: install "
                           f"the same emtmpc on every worker")
        inputs = input_hashes(spec)
        differ = sorted(k for k in set(inputs) | set(task["inputs"])
                        if inputs.get(k) != task["inputs"].get(k))
        if differ:
            raise EmtError(f"input file(s) {', '.join(differ)} differ on this worker from the "
                           f"sweep's: give every worker the same files")
        _limit_threads(int(task.get("threads", 1)))
        res = simulate(spec)
        rec.update(status="ok", metrics=res.metrics)
    except Exception as exc:  # noqa: BLE001 - a failed run is data, recorded with its error
        reraise_if_interrupted(exc)     # an interrupt is not (numba may disguise it)
        rec.update(status="error", error=_one_line(exc))
        if not isinstance(exc, EmtError):
            rec["traceback"] = traceback.format_exc(limit=20)
    rec["run_time_s"] = time.perf_counter() - t0
    rec["finished_at"] = _now()
    return rec


def _record(task: dict[str, Any]) -> dict[str, Any]:
    from emtmpc.sim.spec import spec_from_dict

    try:
        spec_hash = spec_from_dict(task["spec"]).spec_hash()
    except EmtError:
        spec_hash = None
    return {"format": FORMAT, "key": task["key"], "spec": task["spec"], "spec_hash": spec_hash,
            "code": task["code"], "inputs": task["inputs"], "status": "error", "error": None,
            "metrics": None, "run_time_s": None, "worker": f"{socket.gethostname()}:{os.getpid()}",
            "finished_at": None}


def failed_record(task: dict[str, Any], message: str) -> dict[str, Any]:
    """The record of a run the infrastructure lost (a worker died, a task was refused)."""
    rec = _record(task)
    rec.update(status="error", error=message, worker=None, finished_at=_now())
    return rec


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _limit_threads(n: int) -> None:
    """At most ``n`` numba threads for this run (thread-local in numba: this task's thread).

    Every worker taking every core for the DP kernel oversubscribes the machine: measured on
    the 2-core machine under load, DP runs on two Dask workers took 5x longer with numba's
    default (all cores per worker) than with one thread each. Results do not depend on it (each
    parallel block of the kernel writes its own output)."""
    import numba

    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]


def _worker_init() -> None:
    """A local worker: Ctrl-C is the driver's, which stops the workers itself (a worker that
    caught it would report the interrupted run and take the next one)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ---------------------------------------------------------------------------- executors
class LocalPool:
    """A local pool of spawned worker processes (``concurrent.futures``)."""

    kind = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, int(workers or os.cpu_count() or 1))
        self.threads = max(1, (os.cpu_count() or 1) // self.workers)
        self._pool: Any = None      # a ProcessPoolExecutor while running

    def _new_pool(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init)

    def run(self, tasks: list[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        breaks: Counter[str] = Counter()
        pending = list(tasks)
        complete = False
        try:
            while pending:
                if self._pool is None:
                    self._pool = self._new_pool()
                futures = {self._pool.submit(execute_run, t): t for t in pending}
                pending = []
                for fut in as_completed(futures):
                    task = futures[fut]
                    try:
                        rec = fut.result()
                    except BrokenProcessPool:
                        breaks[task["key"]] += 1
                        if breaks[task["key"]] < MAX_POOL_BREAKS:
                            pending.append(task)
                            continue
                        rec = failed_record(task, f"a worker process died while this run was queued or "
                                                  f"running ({MAX_POOL_BREAKS} times)")
                    except Exception as exc:  # noqa: BLE001 - e.g. a task that cannot be pickled
                        rec = failed_record(task, _one_line(exc))
                    yield task, rec
                if pending:
                    log.warning("a worker process died; restarting the pool for %d run(s)", len(pending))
                    self._pool.shutdown(wait=False, cancel_futures=True)
                    self._pool = None
            complete = True
        finally:
            if not complete:
                self.terminate()

    def terminate(self) -> None:
        """Stop the workers now (an interrupted sweep): queued runs are cancelled, running ones
        killed; their records were never written, so a resume runs them."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        # ProcessPoolExecutor has no public way to stop a running task before Python 3.14
        # (terminate_workers); its worker processes are ours, so they are terminated by id.
        stop = getattr(pool, "terminate_workers", None)
        if stop is not None:
            stop()
        else:
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def describe(self) -> str:
        return f"local pool of {self.workers} process(es)"


class DaskPool:
    """An existing Dask distributed cluster, through ``distributed.Client(address)`` (or a client
    the caller made). The cluster is the user's: closing this closes the client only."""

    kind = "dask"
    threads = 1

    def __init__(self, address: str | None = None, *, client: Client | None = None, connect_timeout_s: float = 30.0,
                 wait_workers_s: float = 60.0) -> None:
        from distributed import Client

        self._own = client is None
        if client is None:
            try:
                client = Client(address, timeout=f"{connect_timeout_s}s")
            except (OSError, TimeoutError) as exc:
                raise EmtError(f"--scheduler {address}: cannot connect to a Dask scheduler "
                               f"({_one_line(exc)})") from None
        self.client = client
        try:
            client.wait_for_workers(1, timeout=wait_workers_s)
        except (TimeoutError, OSError):
            self.close()
            sched = client.scheduler
            where = address or (sched.address if sched is not None else "(the client's scheduler)")
            raise EmtError(f"--scheduler {where}: no worker joined "
                           f"within {wait_workers_s:.0f} s (start one: dask worker ADDRESS)") from None

    @property
    def workers(self) -> int:
        return sum(self.client.nthreads().values())

    def run(self, tasks: list[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
        from distributed import as_completed

        futures = [self.client.submit(execute_run, t, key=f"emt-run-{t['key']}", pure=False) for t in tasks]
        by_key = {f.key: t for f, t in zip(futures, tasks)}
        complete = False
        try:
            for fut in as_completed(futures):
                task = by_key[fut.key]
                try:
                    rec = fut.result()
                except Exception as exc:  # noqa: BLE001 - KilledWorker, a cancelled task, ...
                    rec = failed_record(task, _one_line(exc))
                fut.release()
                yield task, rec
            complete = True
        finally:
            if not complete:
                self.client.cancel([f for f in futures if not f.done()])

    def close(self) -> None:
        if self._own:
            self.client.close()

    def describe(self) -> str:
        info = self.client.scheduler_info()
        return f"Dask cluster {info.get('address', '?')} with {self.workers} worker thread(s)"


# ---------------------------------------------------------------------------- the driver
@dataclass
class SweepProgress:
    """What the progress display needs, after every finished run."""

    total: int
    skipped: int                  # finished before (resumed)
    finished: int = 0             # finished in this invocation
    failed: int = 0
    started: float = field(default_factory=time.monotonic)
    last: SweepRun | None = None
    last_record: dict[str, Any] | None = None

    @property
    def done(self) -> int:
        return self.skipped + self.finished

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started

    @property
    def eta_s(self) -> float | None:
        left = self.total - self.done
        if self.finished == 0:
            return None if left else 0.0
        return self.elapsed_s / self.finished * left


@dataclass
class SweepSummary:
    name: str
    table: Path
    runs_dir: Path
    total: int
    skipped: int
    executed: int
    ok: int
    failed: int
    pending: int
    wall_s: float
    executor: str
    failures: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["table"], d["runs_dir"] = str(self.table), str(self.runs_dir)
        return d


def run_sweep(sweep: Sweep, table: Path, executor: LocalPool | DaskPool, *, retry_failed: bool = False,
              progress: Callable[[SweepProgress], None] | None = None,
              table_every_s: float = 30.0) -> SweepSummary:
    """Run every run of ``sweep`` without a record on ``executor``; write the table to ``table``.

    A KeyboardInterrupt stops the executor, writes the table of what finished and propagates.
    """
    table = Path(table)
    store = RunStore(runs_dir(table))
    records = store.load(r.key for r in sweep.runs)
    todo = [r for r in sweep.runs
            if r.key not in records or (retry_failed and records[r.key].get("status") != "ok")]
    state = SweepProgress(total=len(sweep), skipped=len(sweep) - len(todo))
    if todo:
        store.folder.mkdir(exist_ok=True)
    log.info("sweep %s: %d run(s), %d finished before, %d to run on the %s", sweep.name, len(sweep),
             state.skipped, len(todo), executor.describe())
    code = sweep.code
    by_key = {r.key: r for r in todo}
    last_table = time.monotonic()
    interrupted = False
    threads = getattr(executor, "threads", 1)
    stream = executor.run([make_task(r, code, threads) for r in todo]) if todo else iter(())
    try:
        for task, rec in stream:
            store.save(rec)
            records[task["key"]] = rec
            state.finished += 1
            state.failed += rec.get("status") != "ok"
            state.last, state.last_record = by_key[task["key"]], rec
            if progress is not None:
                progress(state)
            if time.monotonic() - last_table >= table_every_s:
                write_table(table, build_rows(sweep, records), sweep.param_names)
                last_table = time.monotonic()
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        close = getattr(stream, "close", None)
        if close is not None:
            close()
        write_table(table, build_rows(sweep, records), sweep.param_names)
        if interrupted:
            log.info("sweep %s interrupted: %d of %d run(s) finished; run it again to resume",
                     sweep.name, len(records), len(sweep))
    statuses = Counter(records[r.key].get("status") if r.key in records else "pending" for r in sweep.runs)
    failures = [{"index": r.index, "run_key": r.key, "params": r.params, "error": records[r.key].get("error")}
                for r in sweep.runs if r.key in records and records[r.key].get("status") != "ok"]
    return SweepSummary(name=sweep.name, table=table, runs_dir=store.folder, total=len(sweep),
                        skipped=state.skipped, executed=state.finished, ok=statuses.get("ok", 0),
                        failed=len(failures), pending=statuses.get("pending", 0), wall_s=state.elapsed_s,
                        executor=executor.describe(), failures=failures)
