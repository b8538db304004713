"""Sweeps (issue 14): spec validation and expansion, local pool against Dask, resume, failures,
the Pareto view.

Runs use the first 100 s of the reference cycle (written to a temporary CSV) and the ``rule``
strategy, so each run takes well under a second once a worker has imported the package.
Dask clusters bind 127.0.0.1 only.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from _util import short_cycle

from emtmpc.errors import ConfigError
from emtmpc.resources import resolve
from emtmpc.sim.loop import simulate
from emtmpc.sweep import load_sweep
from emtmpc.sweep.pareto import j_triple, non_dominated, pareto_view, write_pareto
from emtmpc.sweep.runner import LocalPool, run_sweep
from emtmpc.sweep.spec import run_key, simplex_grid
from emtmpc.sweep.table import is_timing_column, read_table, runs_dir

ROOT = Path(__file__).resolve().parent.parent
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module", autouse=True)
def _resource_tracker():
    """The local pool spawns its workers; multiprocessing then starts its resource tracker, a
    child process that lives as long as this one. Started here, before any test's check for
    leftover processes, it is not mistaken for one."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()


@pytest.fixture(scope="module")
def cycle(tmp_path_factory) -> Path:
    return short_cycle(tmp_path_factory.mktemp("cyc"), 100)


def _spec(tmp: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp / name
    path.write_text(text)
    return path


def _four_runs(tmp: Path, cycle: Path) -> Path:
    """Four rule runs that differ in their results (battery size, engine lag)."""
    return _spec(tmp, f'''
cycles = ["{cycle}"]
strategies = ["rule"]
[axes]
"vehicle_overrides.battery.capacity_ah" = [60.0, 88.0]
"plant.engine_lag" = [false, true]
''')


def _strip_timing(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if not is_timing_column(k)} for r in rows]


class CountingExecutor:
    """A real executor, counting the runs it is given: the proof of what a resume recomputes."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.submitted: list[str] = []

    def run(self, tasks):
        self.submitted += [t["key"] for t in tasks]
        return self.inner.run(tasks)

    def describe(self) -> str:
        return self.inner.describe()

    @property
    def threads(self) -> int:
        return self.inner.threads


# ------------------------------------------------------------------------ spec and expansion
def test_product_and_explicit_list(tmp_path, cycle):
    path = _spec(tmp_path, f'''
cycles = ["{cycle}"]
strategies = ["rule"]
[axes]
seed = [0, 1, 2]
"plant.engine_lag" = [false, true]
[[runs]]
seed = 7
"plant.sensor_noise" = true
''')
    sw = load_sweep(path)
    # 3 x 2 product points plus one listed point, in product order then the list
    expected = [(s, lag) for s in (0, 1, 2) for lag in (False, True)]
    got = [(r.spec.seed, r.spec.plant.engine_lag) for r in sw.runs]
    assert got == [*expected, (7, False)]
    assert sw.runs[-1].spec.plant.sensor_noise is True
    assert all(r.spec.strategy == "rule" and r.spec.cycle == str(cycle) for r in sw.runs)
    assert len({r.key for r in sw.runs}) == 7
    assert sw.param_names == ("cycle", "strategy", "seed", "plant.engine_lag", "plant.sensor_noise")
    assert sw.runs[1].params["plant.engine_lag"] is True


def test_duplicate_points_run_once(tmp_path, cycle):
    path = _spec(tmp_path, f'''
base = {{ cycle = "{cycle}" }}
[axes]
seed = [0, 1]
[[runs]]
seed = 1
''')
    assert [r.spec.seed for r in load_sweep(path).runs] == [0, 1]


def test_simplex_grid_is_every_lattice_point():
    for n in (1, 4, 10):
        grid = simplex_grid(n)
        # brute force over the cube: the triples of multiples of 1/n summing to 1
        brute = {(i, j, k) for i in range(n + 1) for j in range(n + 1) for k in range(n + 1) if i + j + k == n}
        assert len(grid) == len(brute) == (n + 1) * (n + 2) // 2
        # grid values are i/n: multiplying back by n recovers integers to rounding (1e-9)
        as_int = {tuple(round(x * n) for x in w) for w in grid}
        assert as_int == brute
        for w in grid:
            assert abs(sum(w) - 1.0) < 1e-12       # three divisions by n: a few ulps


def test_per_pattern_weights_keep_the_preset_elsewhere(tmp_path, cycle):
    path = _spec(tmp_path, f'''
base = {{ cycle = "{cycle}" }}
[axes]
"ahp_weights.low" = {{ simplex = 2 }}
''')
    sw = load_sweep(path)
    with open(resolve("ahp", "paper"), "rb") as fh:
        reported = tomllib.load(fh)["reported"]       # the preset's printed eq (15) weights
    assert len(sw) == 6
    for r in sw.runs:
        w = r.spec.ahp_weights
        assert list(w["medium"]) == reported["medium"] and list(w["high"]) == reported["high"]
    assert [list(r.spec.ahp_weights["low"]) for r in sw.runs] == simplex_grid(2)


@pytest.mark.parametrize("body, words", [
    ('[axes]\n"mpc.horizn" = [10]', ["mpc.horizn", "mpc.horizon"]),
    ('[axes]\nhorizn = [10]', ["horizn", "'horizon'"]),
    ('[axes]\n"vehicle_overrides.battery.capacity" = [60.0]', ["battery.capacity", "capacity_ah"]),
    ('[axes]\n"dp.soc_point" = [101]', ["dp.soc_point", "dp.soc_points"]),
    ('[axes]\n"plant.engine_lags" = [true]', ["plant.engine_lags", "plant.engine_lag"]),
    ('[axes]\nhorizon = ["ten"]', ["horizon", "'ten'", "integer"]),
    ('[axes]\nseed = []', ["axis 'seed'", "at least 1"]),
    ('[axes]\nseed = 3', ["axis 'seed'", "3", "list"]),
    ('[axis]\nseed = [1]', ["axis", "did you mean 'axes'"]),
    ('[axes]\n"dp.soc_points" = [5]', ["dp.soc_points", "5", "11"]),
    ('[axes]\n"mpc.horizon" = ["x"]', ["mpc.horizon", "'x'"]),
    ('[axes]\n"ahp_weights.low" = [[0.5, 0.5, 0.5]]', ["ahp_weights.low", "summing to 1"]),
    ('[axes]\nseed = { simplex = 3 }', ["seed", "simplex"]),
    ('strategies = ["rulez"]', ["rulez", "did you mean 'rule'"]),
    ('[axes]\ncycle = ["no_such_cycle"]', ["no_such_cycle", "cycles"]),
    ('[axes]\n"vehicle_overrides.battery.capacity_ah" = [-5.0]', ["capacity_ah", "-5"]),
])
def test_bad_spec_is_one_clear_error(tmp_path, body, words):
    path = _spec(tmp_path, body + "\n")
    with pytest.raises(ConfigError) as exc:
        load_sweep(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_cli_bad_spec_exits_2_in_one_line(tmp_path):
    path = _spec(tmp_path, '[axes]\n"mpc.horizn" = [10, 20]\n')
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "sweep", str(path),
                           "--out", str(tmp_path / "t.parquet")],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "mpc.horizn" in lines[0] and "mpc.horizon" in lines[0]
    assert not (tmp_path / "t.parquet").exists()


def test_run_key_follows_spec_code_and_input_files(tmp_path, cycle):
    copy = tmp_path / "cyc.csv"
    copy.write_text(cycle.read_text())
    path = _spec(tmp_path, f'base = {{ cycle = "{copy}" }}\n')
    first = load_sweep(path).runs[0]
    assert load_sweep(path).runs[0].key == first.key          # stable across loads
    assert run_key(first.spec, "another-code-version", first.inputs) != first.key
    copy.write_text(copy.read_text().replace("\n1,0.000,", "\n1,0.100,", 1))   # one speed sample
    again = load_sweep(path).runs[0]
    assert again.spec == first.spec and again.inputs["cycle"] != first.inputs["cycle"]
    assert again.key != first.key


# ------------------------------------------------------------------------ running
@pytest.fixture(scope="module")
def local_table(tmp_path_factory, cycle):
    """The four-run sweep on the local pool (2 processes): its table and summary."""
    tmp = tmp_path_factory.mktemp("local")
    sw = load_sweep(_four_runs(tmp, cycle))
    pool = LocalPool(2)
    try:
        summary = run_sweep(sw, tmp / "local.parquet", pool)
    finally:
        pool.close()
    return sw, read_table(tmp / "local.parquet"), summary


def test_local_pool_table(local_table, cycle):
    sw, rows, summary = local_table
    assert summary.executed == 4 and summary.ok == 4 and summary.failed == 0
    assert [r["index"] for r in rows] == [0, 1, 2, 3] and all(r["status"] == "ok" for r in rows)
    # the same spec in this process gives bit-identical metrics (a run is deterministic)
    here = simulate(sw.runs[3].spec).metrics
    assert rows[3]["metrics.fuel_g"] == here["fuel_g"]
    j2 = [v for k, v in rows[3].items() if k in ("metrics.j_mean_per_pattern.low.1",    # list form
                                                  "metrics.j_mean_per_pattern.low.J2")]  # dict form
    assert j2 == [j_triple(here["j_mean_per_pattern"]["low"])[1]]
    # the axes change the results, so comparing tables below compares something
    assert len({r["metrics.fuel_equiv_g"] for r in rows}) == 4
    assert rows[0]["vehicle_overrides.battery.capacity_ah"] == 60.0 and rows[0]["plant.engine_lag"] is False
    assert json.loads(rows[2]["spec"])["vehicle_overrides"] == {"battery.capacity_ah": 88.0}


DASK_SCRIPT = """
import os, sys
from pathlib import Path
from distributed import Client, LocalCluster
from emtmpc.sweep import load_sweep
from emtmpc.sweep.runner import DaskPool, run_sweep

spec, table = sys.argv[1:3]
with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                  dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as client:
    summary = run_sweep(load_sweep(spec), Path(table), DaskPool(client=client))
    pids = sorted(client.run(os.getpid).values())
print(summary.executed, summary.ok, *pids)
"""


def test_dask_local_cluster_gives_the_local_table(local_table, tmp_path):
    """A Dask LocalCluster (2 worker processes, 127.0.0.1), in a process of its own: Dask keeps
    threads of its own alive for the life of a process that used it."""
    pytest.importorskip("distributed")
    sw, rows, _ = local_table
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", DASK_SCRIPT, str(sw.path), str(tmp_path / "dask.parquet")],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    executed, ok, *workers = proc.stdout.split()
    assert (executed, ok) == ("4", "4")
    dask_rows = read_table(tmp_path / "dask.parquet")
    assert {r["worker"].rsplit(":", 1)[1] for r in dask_rows} <= set(workers)    # ran on the cluster
    assert _strip_timing(dask_rows) == _strip_timing(rows)


def test_interrupt_then_resume_recomputes_nothing(tmp_path, cycle):
    sw = load_sweep(_four_runs(tmp_path, cycle))
    table = tmp_path / "t.parquet"
    finished: list[str] = []

    def stop_after_two(state):
        finished.append(state.last.key)
        if len(finished) == 2:
            raise KeyboardInterrupt          # what Ctrl-C raises in the driver

    pool = LocalPool(1)
    try:
        with pytest.raises(KeyboardInterrupt):
            run_sweep(sw, table, pool, progress=stop_after_two)
        assert pool._pool is None                       # the workers were stopped
        rows = read_table(table)                        # the table of what finished is written
        assert sorted(r["status"] for r in rows) == ["ok", "ok", "pending", "pending"]
        records = sorted(runs_dir(table).glob("*.json"))
        assert sorted(p.stem for p in records) == sorted(finished)
        stamps = {p.name: p.stat().st_mtime_ns for p in records}

        counting = CountingExecutor(pool)
        summary = run_sweep(sw, table, counting)
        assert sorted(counting.submitted) == sorted(r.key for r in sw.runs if r.key not in finished)
        assert summary.executed == 2 and summary.skipped == 2 and summary.ok == 4
        assert {p.name: p.stat().st_mtime_ns for p in records} == stamps      # never rewritten

        again = CountingExecutor(pool)
        assert run_sweep(sw, table, again).executed == 0 and again.submitted == []
    finally:
        pool.close()
    assert all(r["status"] == "ok" for r in read_table(table))


def _default_sigint() -> None:
    """SIGINT as a terminal's foreground job has it. A test run started in the background by a
    non-interactive shell inherits SIGINT ignored, and so would the CLI: Ctrl-C would then not
    be what the test sends."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["kill", "ctrl-c"])
def test_killed_or_interrupted_sweep_resumes(tmp_path, cycle, sig):
    """A real kill (SIGKILL to the CLI's process group, workers included), or Ctrl-C (SIGINT to
    the group, as a terminal sends it), mid-sweep; then a resume."""
    spec = _four_runs(tmp_path, cycle)
    table = tmp_path / "k.csv"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", "from emtmpc.cli import main; main()", "sweep", str(spec),
                             "--workers", "1", "--out", str(table)], cwd=tmp_path, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_default_sigint)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not list(runs_dir(table).glob("*.json")) and proc.poll() is None:
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, sig)
        stderr = proc.communicate(timeout=60)[1]
    if sig == signal.SIGINT:
        assert proc.returncode == 130 and "run the same command again to resume" in stderr
        assert "Traceback" not in stderr
        assert sorted(r["status"] for r in read_table(table)).count("pending") >= 1
    done = {p.stem for p in runs_dir(table).glob("*.json")}
    assert 1 <= len(done) <= 3
    sw = load_sweep(spec)
    pool = CountingExecutor(LocalPool(1))
    try:
        summary = run_sweep(sw, table, pool)
    finally:
        pool.inner.close()
    assert sorted(pool.submitted) == sorted(r.key for r in sw.runs if r.key not in done)
    assert summary.ok == 4
    rows = read_table(table)
    assert [r["status"] for r in rows] == ["ok"] * 4


def test_failing_run_is_recorded_and_the_rest_complete(tmp_path, cycle):
    # a top speed of 10 km/h is a valid vehicle, but the cycle (up to 27.6 km/h) exceeds it:
    # the run fails when it loads the cycle, in the worker
    path = _spec(tmp_path, f'''
cycles = ["{cycle}"]
strategies = ["rule"]
[axes]
"vehicle_overrides.vehicle.max_speed_kmh" = [72.0, 10.0, 60.0]
''')
    from emtmpc.cli import main

    table = tmp_path / "f.csv"
    with pytest.raises(SystemExit) as exc:
        main(["sweep", str(path), "--workers", "2", "--out", str(table), "--json"])
    assert exc.value.code == 0
    rows = read_table(table)                          # CSV cells are text
    assert [r["status"] for r in rows] == ["ok", "error", "ok"]
    assert "CycleError" in rows[1]["error"] and "10" in rows[1]["error"]
    assert rows[0]["error"] == "" and float(rows[2]["metrics.fuel_g"]) > 0
    assert math.isclose(float(rows[0]["metrics.fuel_g"]), float(rows[2]["metrics.fuel_g"]),
                        rel_tol=0, abs_tol=0)          # top speed is a cycle check only: same run


# ------------------------------------------------------------------------ Pareto
def test_non_dominated_against_brute_force():
    rng = np.random.default_rng(7)
    for n, m in ((1, 3), (40, 3), (60, 2), (30, 5)):
        pts = rng.integers(0, 6, size=(n, m)).astype(float)     # small integers: many ties
        brute = [not any(all(pts[j] <= pts[i]) and any(pts[j] < pts[i]) for j in range(n)) for i in range(n)]
        assert non_dominated(pts).tolist() == brute
    # a construction: points on the plane x + y + z = 1 are mutually non-dominated; each copy
    # shifted by +0.1 in every coordinate is dominated by its original
    plane = rng.dirichlet([1, 1, 1], size=20)
    mask = non_dominated(np.vstack([plane, plane + 0.1]))
    assert mask[:20].all() and not mask[20:].any()


def test_tolerance_makes_small_differences_ties():
    # (fuel, J2): b saves 100 g on a for a J2 worse by 0.0005; c saves 10 g on a and is better
    # by 0.0003 in J2
    pts = np.array([[1000.0, -0.7500], [900.0, -0.7495], [990.0, -0.7503]])
    assert non_dominated(pts).tolist() == [False, True, True]           # exact: a loses to c
    # brute force with eps = (50 g, 0.001): i dominates j iff no worse by more than eps
    # everywhere and better by more than eps somewhere
    eps = np.array([50.0, 0.001])
    brute = [not any(np.all(pts[j] <= pts[i] + eps) and np.any(pts[j] < pts[i] - eps)
                     for j in range(3)) for i in range(3)]
    assert brute == [False, True, False]        # b now dominates a and c (their gains are ties)
    assert non_dominated(pts, eps).tolist() == brute


def test_j_triple_accepts_list_and_dict():
    assert j_triple([0.1, -0.2, -0.3]) == (0.1, -0.2, -0.3)
    assert j_triple({"J3": -0.3, "J1": 0.1, "J2": -0.2}) == (0.1, -0.2, -0.3)
    assert j_triple(None) is None


def test_pareto_view_marks_front_and_paper(tmp_path, cycle):
    path = _spec(tmp_path, f'''
cycles = ["{cycle}"]
strategies = ["dp"]
[axes]
"ahp_weights.low" = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]]
[[runs]]
ahp = "paper"
[pareto]
patterns = ["low"]
''')
    sw = load_sweep(path)
    assert len(sw) == 5
    # made-up metrics (fuel, J2, J3 of the low pattern): run 1 is dominated by run 0, run 3
    # equals run 2 (neither dominates), the paper run (4) is dominated by run 2 only
    objs = [(100.0, -0.5, -0.5), (110.0, -0.4, -0.5), (120.0, -0.6, -0.7), (120.0, -0.6, -0.7),
            (125.0, -0.6, -0.7)]
    records = {}
    for r, (fuel, j2, j3) in zip(sw.runs, objs):
        low = [0.1, j2, j3] if r.index % 2 else {"J1": 0.1, "J2": j2, "J3": j3}   # both forms
        records[r.key] = {"status": "ok", "metrics": {"fuel_equiv_g": fuel, "fuel_g": fuel, "cost_v": -1.0,
                                                      "j_mean_per_pattern": {"low": low, "medium": None,
                                                                             "high": None}}}
    (g,) = pareto_view(sw, records)
    assert g.patterns == ["low"]
    assert [r["non_dominated"] for r in g.rows] == [True, False, True, True, False]
    assert [r["paper"] for r in g.rows] == [False, False, False, False, True]
    assert g.paper_index == 4 and g.paper_dominated_by == [2, 3]
    written = write_pareto([g], tmp_path / "sweep.parquet")
    assert [p.name for p in written] == ["sweep.pareto.parquet", "sweep.pareto.png"]
    assert written[1].read_bytes()[:8] == PNG_SIGNATURE
    assert [r["dominated_by"] for r in read_table(written[0])] == [0, 1, 0, 0, 2]


def test_real_dask_scheduler_and_worker(tmp_path, local_table, listening_sockets):
    """`dask scheduler` and `dask worker` started as processes, as a user would; only 127.0.0.1."""
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("distributed")
    sw, rows, _ = local_table
    info = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(info)],
                              env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        deadline = time.monotonic() + 60
        while not info.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        procs.append(subprocess.Popen(["dask", "worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                                       "--nthreads", "1", "--dashboard-address", "127.0.0.1:0"],
                                      env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))
        table = tmp_path / "cli.parquet"
        cli = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "sweep", str(sw.path),
                              "--scheduler", address, "--out", str(table), "--json"],
                             capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
        assert cli.returncode == 0, cli.stderr[-2000:]
        assert json.loads(cli.stdout)["summary"]["executed"] == 4
        assert _strip_timing(read_table(table)) == _strip_timing(rows)
        pids = [q.pid for p in procs for q in [psutil.Process(p.pid), *psutil.Process(p.pid).children(True)]]
        addresses = {a for pid in pids for _, a, _ in listening_sockets(pid)}
        assert addresses == {"127.0.0.1"}       # scheduler, nanny and worker: 127.0.0.1 only
    finally:
        for p in reversed(procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
