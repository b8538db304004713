"""Ctrl-C and SIGTERM (issue 21): never a controller failure, never a corrupt or half-written
result. The commands run as real processes; the signal is sent when a given line appears on
their stderr (a point of the run, not a time), so the tests are deterministic and short (a 60 s
cycle, small grids)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emtmpc import interrupt
from tests._util import short_cycle

ROOT = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------ the strategy guard
class _Raising:
    """The real strategy for two stages, then ``exc`` from its step."""

    def __init__(self, inner, exc: BaseException) -> None:
        self.inner, self.exc, self.name = inner, exc, getattr(inner, "name", "x")

    def reset(self, soc0: float) -> None:
        self.inner.reset(soc0)

    def step(self, obs, preview):
        if obs.k >= 2:
            raise self.exc
        return self.inner.step(obs, preview)


def _strategy(name: str, spec, ctx):
    """Strategy ``name`` built as the run builds it, without a training (small horizons, the
    A-ECMS parameters given, the MPC without the trained terminal cost; the oracle strategies
    get their DP of this short cycle)."""
    from emtmpc.control import make_controller, strategy
    from emtmpc.sim.build import base_setup, build_setup

    entry = strategy(name)
    setup = build_setup(spec, ctx) if entry.oracle else base_setup(spec, ctx)
    if name == "ecms":
        return make_controller(name, setup, {"params": {"s0": 2.5, "kp": 0.0, "ki": 0.0}})
    if name.startswith("mpc"):
        overrides = {"horizon": 5, **({"terminal": "none"} if name == "mpc" else {})}
        return make_controller(name, setup, {"overrides": overrides})
    return make_controller(name, setup, entry.options_from_spec(spec))


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    return short_cycle(tmp_path_factory.mktemp("cyc"), 12)


@pytest.fixture(autouse=True)
def _no_signal_recorded():
    interrupt.reset()
    yield
    interrupt.reset()


def _strategies() -> list[str]:
    from emtmpc.control import is_available, known_strategies

    return [n for n in known_strategies() if is_available(n)[0]]


@pytest.mark.parametrize("name", _strategies())
@pytest.mark.parametrize("exc", [KeyboardInterrupt(), SystemExit(3), interrupt.Interrupted(signal.SIGTERM)],
                         ids=["KeyboardInterrupt", "SystemExit", "Interrupted"])
def test_guard_never_takes_an_interrupt_for_a_failure(short, name, exc):
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    spec = RunSpec(cycle=str(short), strategy=name)
    ctx = build_context(spec)
    strategy = _Raising(_strategy(name, spec, ctx), exc)
    with pytest.raises(type(exc)):
        simulate(spec, ctx=ctx, strategy=strategy)


@pytest.mark.parametrize("name", _strategies())
def test_guard_unmasks_an_interrupt_disguised_as_systemerror(short, name):
    """numba turns a KeyboardInterrupt inside compiled code into a SystemError: after a signal,
    the guard raises the interrupt again; without one, a SystemError is a controller failure
    (the rule-based fallback, counted)."""
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    spec = RunSpec(cycle=str(short), strategy=name)
    ctx = build_context(spec)
    res = simulate(spec, ctx=ctx, strategy=_Raising(_strategy(name, spec, ctx), SystemError("x")))
    assert res.metrics["controller_errors"] == ctx.n - 2        # stages 2.. fell back
    interrupt._received = signal.SIGINT          # what the CLI's handler records
    with pytest.raises(interrupt.Interrupted):
        simulate(spec, ctx=ctx, strategy=_Raising(_strategy(name, spec, ctx), SystemError("x")))
    interrupt.reset()
    cause = SystemError("returned a result with an exception set")
    cause.__cause__ = KeyboardInterrupt()
    with pytest.raises(interrupt.Interrupted):
        simulate(spec, ctx=ctx, strategy=_Raising(_strategy(name, spec, ctx), cause))


def test_mpc_own_guard_unmasks_the_interrupt(short, monkeypatch):
    """The MPC's own guard (exception -> its rule fallback) re-raises an interrupt too."""
    from emtmpc.control.mpc.controller import MPCController
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    spec = RunSpec(cycle=str(short), strategy="mpc-oracle", horizon=5)
    ctx = build_context(spec)

    def broken(self, obs, preview):
        raise SystemError("numba: returned a result with an exception set")

    monkeypatch.setattr(MPCController, "_step", broken)
    res = simulate(spec, ctx=ctx)                   # no signal: a failure, the fallback runs
    assert res.metrics["controller"]["failures"].get("exception") == ctx.n
    interrupt._received = signal.SIGINT
    with pytest.raises(interrupt.Interrupted):
        simulate(spec, ctx=ctx)


# ------------------------------------------------------------------ real processes
@pytest.fixture(scope="module")
def _cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


_CACHE: list[Path] = []


@pytest.fixture(autouse=True)
def _empty_disk_cache(_cache):
    """The DPs must run (the signals are sent at their progress lines), not come from a disk
    cache another test or session filled; numba's compiled code is kept (minutes otherwise)."""
    _CACHE[:] = [_cache]
    yield


def _env() -> dict[str, str]:
    from emtmpc.cache import numba_cache_dir

    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["NUMBA_CACHE_DIR"] = os.environ.get("NUMBA_CACHE_DIR") or str(numba_cache_dir())
    if _CACHE:
        import tempfile

        env["EMTMPC_CACHE_DIR"] = tempfile.mkdtemp(dir=_CACHE[0])
    env.pop("COLUMNS", None)
    return env


EMT = (sys.executable, "-m", "emtmpc.entry")


def _interrupt(argv: list[str], when: str | None, sig: int = signal.SIGINT, cwd: Path | None = None,
               timeout: float = 300, prog: tuple[str, ...] = EMT) -> tuple[int, str]:
    """Run ``emt argv`` (or ``prog argv``); send ``sig`` when a stderr line contains ``when``
    (None: at once, during the imports); return the exit code and the whole stderr."""
    proc = subprocess.Popen([*prog, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(), cwd=cwd or ROOT)
    lines: list[str] = []
    sent = False
    try:
        if when is None:            # during the imports (Python itself starts in ~50 ms; the
            time.sleep(0.4)         # command line's imports take a second or more)
            proc.send_signal(sig)
            sent = True
        else:
            assert proc.stderr is not None
            for line in proc.stderr:
                lines.append(line)
                if when in line:
                    proc.send_signal(sig)
                    sent = True
                    break
        _, rest = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = "".join(lines) + rest
    assert sent, f"never saw {when!r}:\n{err}"
    return proc.returncode, err


def _aborted(code: int, err: str, expected: int = 130, prog: str = "emt") -> None:
    assert code == expected, err
    assert err.rstrip().splitlines()[-1] == f"{prog}: aborted", err
    assert "Traceback" not in err and "Exception ignored" not in err, err


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def cyc(tmp_path_factory):
    return short_cycle(tmp_path_factory.mktemp("cyc60"), 60)


def test_sigint_during_the_imports(tmp_path):
    code, err = _interrupt(["compare", "--out", str(tmp_path / "out")], None)
    _aborted(code, err)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("sig,expected", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_compare_interrupted_in_the_first_strategy_leaves_no_folder(tmp_path, cyc, sig, expected):
    out = tmp_path / "new"
    code, err = _interrupt(["compare", "--cycle", str(cyc), "--strategies", "dp,rule", "--out", str(out)],
                           "DP multi on", sig)
    _aborted(code, err, expected)
    assert not out.exists(), list(out.rglob("*"))


def test_compare_interrupted_later_keeps_only_whole_strategies(tmp_path, cyc):
    out = tmp_path / "out"
    code, err = _interrupt(["compare", "--cycle", str(cyc), "--strategies", "rule,dp", "--out", str(out)],
                           "strategy 2/2")
    _aborted(code, err)
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]     # no plot, no staging
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False
    assert list(doc["strategies"]) == ["rule"]
    assert doc["strategies"]["rule"]["n_stages"] == 60


def test_compare_interrupted_never_replaces_complete_files(tmp_path, cyc):
    out = tmp_path / "out"
    args = ["compare", "--cycle", str(cyc), "--strategies", "rule,rule-paper", "--out", str(out)]
    proc = subprocess.run([sys.executable, "-m", "emtmpc.entry", *args], capture_output=True,
                          text=True, env=_env(), cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    before = _tree(out)
    assert json.loads(before["results.json"])["complete"] is True
    code, err = _interrupt(args, "strategy 2/2")
    _aborted(code, err)
    after = _tree(out)
    partial = json.loads(after.pop("results.partial.json"))
    assert after == before                       # byte for byte, plots and results.json
    assert partial["complete"] is False and list(partial["strategies"]) == ["rule"]


def test_compare_interrupted_while_writing_the_figures(tmp_path, cyc):
    out = tmp_path / "out"
    code, err = _interrupt(["compare", "--cycle", str(cyc), "--strategies", "rule", "--out", str(out)],
                           "writing the figures")
    _aborted(code, err)
    names = sorted(p.name for p in out.iterdir()) if out.exists() else []
    # the strategy finished: a partial results.json (or, if the signal came after the
    # rename, the complete set); never a staging folder or a lone figure
    assert names in (["results.json"], ["engine_map.png", "powers.png", "results.json", "soc.png"]), names


@pytest.mark.parametrize("kind", ["new", "existing", "default"])
def test_an_interrupt_as_the_staging_folder_is_made_leaves_no_staging_folder(tmp_path, monkeypatch,
                                                                             kind):
    """The signal of the test above lands just as the figures' writing asks for the staging
    folder. Deterministically: os.mkdir makes the staging folder and then the interrupt is
    raised, before the name can reach the caller. What was there before must be all that is
    left: an existing --out folder as it was, a new one or a default one (with its new parents)
    removed; never a staging folder (once seen under load, when the name was recorded only after
    the mkdir)."""
    from emtmpc.cli._common import OutputFolder

    real_mkdir = os.mkdir

    def mkdir(path, mode=0o777, *a, **k):
        real_mkdir(path, mode, *a, **k)
        if Path(path).name.startswith(".emt-partial-"):
            raise interrupt.Interrupted(signal.SIGINT)

    out = tmp_path / "a" / "out" if kind == "default" else tmp_path / "out"
    if kind == "existing":
        out.mkdir()
        (out / "old.json").write_text("{}")
    folder = OutputFolder("--out", out, default=kind == "default")
    monkeypatch.setattr(os, "mkdir", mkdir)
    with pytest.raises(interrupt.Interrupted), folder:
        folder.stage                              # noqa: B018 (the property makes the folder)
    monkeypatch.undo()
    left = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))
    assert left == (["out", "out/old.json"] if kind == "existing" else [])


@pytest.mark.parametrize("where", ["write_atomic", "probe"])
def test_an_interrupt_as_a_temporary_file_is_made_leaves_no_file(tmp_path, monkeypatch, where):
    """The same window for a file: the atomic write's temporary file and the writability probe
    of --out are made, then the interrupt lands before the name reaches the caller. The folder
    must hold what it held before (the old result, whole), nothing else."""
    from emtmpc.cli._common import check_out_dir
    from emtmpc.io import write_atomic

    (tmp_path / "r.json").write_text("old\n")
    real_open = os.open

    def open_(path, flags, mode=0o777, *a, **k):
        fd = real_open(path, flags, mode, *a, **k)
        if Path(path).parent == tmp_path and flags & os.O_CREAT:
            raise interrupt.Interrupted(signal.SIGINT)
        return fd

    monkeypatch.setattr(os, "open", open_)
    with pytest.raises(interrupt.Interrupted):
        if where == "write_atomic":
            write_atomic(tmp_path / "r.json", "new")
        else:
            check_out_dir("--out", tmp_path)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]
    assert (tmp_path / "r.json").read_text() == "old\n"


def test_simulate_interrupted(tmp_path, cyc):
    spec = tmp_path / "spec.toml"
    code, err = _interrupt(["simulate", "--strategy", "dp", "--cycle", str(cyc), "--write-spec", str(spec)],
                           "DP multi on")
    _aborted(code, err)
    assert spec.read_text().strip()              # written whole before the run started


def test_dp_interrupted(tmp_path, cyc):
    out = tmp_path / "dp"
    code, err = _interrupt(["dp", "--cycle", str(cyc), "--soc-grid", "201", "--out", str(out)],
                           "rollout [stages]")
    _aborted(code, err)
    assert not out.exists()


def test_dp_default_folder_interrupted(tmp_path, cyc):
    code, err = _interrupt(["dp", "--cycle", str(cyc), "--soc-grid", "201"], "DP backward", cwd=tmp_path)
    _aborted(code, err)
    assert list(tmp_path.iterdir()) == []        # not even results/


def test_crossval_interrupted(tmp_path, cyc):
    out = tmp_path / "cv.json"
    code, err = _interrupt(["crossval", "--cycles", str(cyc), "--out", str(out)], "emt: ")
    _aborted(code, err)
    assert not out.exists()


@pytest.mark.parametrize("sig,expected", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_benchmark_script_interrupted(tmp_path, cyc, sig, expected):
    """A script under benchmarks/ (emtmpc.entry.run_script): the signal at soc0_sweep's first
    progress line, while the first crossval at SOC_0 0.5 runs. It writes its folder only after a
    whole SOC_0, so the folder holds nothing."""
    out = tmp_path / "out"
    code, err = _interrupt(["--cycles", str(cyc), "--soc0", "0.5", "--out-dir", str(out)], "soc0_sweep: ", sig,
                           prog=(sys.executable, "benchmarks/soc0_sweep.py"))
    _aborted(code, err, expected, prog="soc0_sweep")
    assert not out.exists()          # fails if a half-done sweep was written as if whole


def test_benchmark_scripts_import_nothing_heavy_before_their_entry():
    """Every script under benchmarks/ defines its main with the standard library alone, and the
    entry (emtmpc.entry.run_script) adds only emtmpc.interrupt and emtmpc.errors: everything
    heavy is imported inside main, under the entry's handlers, so a Ctrl-C at once is
    ``<script>: aborted`` too. A fresh interpreter loads each script as a module (not as
    __main__, so main does not run) and lists the heavy packages it pulled in."""
    root = Path(__file__).resolve().parent.parent
    heavy = ("numpy", "numba", "typer", "pandas", "scipy", "cvxpy", "can", "matplotlib", "emtmpc.cli", "emtmpc.sim",
             "emtmpc.control", "emtmpc.model")
    code = ("import importlib.util, json, sys\n"
            "out = {}\n"
            "for path in sys.argv[1:]:\n"
            "    before = set(sys.modules)\n"
            "    spec = importlib.util.spec_from_file_location('script', path)\n"
            "    spec.loader.exec_module(importlib.util.module_from_spec(spec))\n"
            "    import emtmpc.entry\n"
            f"    out[path] = sorted(m for m in set(sys.modules) - before if m in {heavy!r})\n"
            "print(json.dumps(out))\n")
    scripts = sorted(str(p) for p in (root / "benchmarks").glob("*.py"))
    assert len(scripts) >= 19                   # fails if the glob found the wrong folder
    done = subprocess.run([sys.executable, "-c", code, *scripts], capture_output=True, text=True, cwd=root,
                          timeout=120, check=True)
    pulled = {Path(p).name: mods for p, mods in json.loads(done.stdout).items() if mods}
    assert pulled == {}                         # fails for a script importing e.g. numpy at module level


def test_robustness_interrupted_after_the_first_run(tmp_path, cyc):
    """Two cases, one strategy, one worker: SIGINT once the first run's record is written. The
    folder then holds whole records only (each a JSON document of a finished run) and the table
    written on the way out, every run in it finished or marked pending (its ``complete: false``):
    no half-written file, no staging file."""
    cases = tmp_path / "two.toml"
    cases.write_text('name = "two"\n[[cases]]\nname = "nominal"\ntruth = {}\n'
                     '[[cases]]\nname = "mass+10"\ntruth = { mass_scale = 1.1 }\n')
    out = tmp_path / "res" / "rob.csv"
    out.parent.mkdir()
    code, err = _interrupt(["robustness", "--cycle", str(cyc), "--strategies", "rule", "--cases", str(cases),
                            "--workers", "1", "--out", str(out)], "/2 runs")
    _aborted(code, err)
    runs = out.parent / "rob.runs"
    names = sorted(p.name for p in out.parent.iterdir())
    assert names == ["rob.csv", "rob.runs"], names
    records = [json.loads(p.read_text()) for p in sorted(runs.iterdir())]
    assert all(p.suffix == ".json" for p in runs.iterdir()), list(runs.iterdir())
    assert 1 <= len(records) <= 2 and all(r["status"] == "ok" for r in records), records
    import csv

    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2                          # both cases, in the matrix's order
    statuses = sorted(r["status"] for r in rows)
    assert statuses == sorted(["ok"] * len(records) + ["pending"] * (2 - len(records))), statuses


def test_bench_interrupted(tmp_path, cyc):
    code, err = _interrupt(["bench", "dp", "--cycle", str(cyc), "--repeats", "1"], "bench dp: 1001",
                           signal.SIGTERM, cwd=tmp_path)
    _aborted(code, err, 143)
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_swallowed_in_a_destructor_still_stops_the_run(short):
    """Python cannot raise from a destructor ("Exception ignored in ..."): the signal recorded by
    the handler stops the loop at its next progress update instead of being lost."""
    from emtmpc.cli._common import ProgressReporter
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    spec = RunSpec(cycle=str(short), strategy="rule")
    ctx = build_context(spec)
    stream = open(os.devnull, "w")  # noqa: SIM115
    try:
        with ProgressReporter(stream=stream, terminal=False) as bar:
            update = bar.task("rule [stages]", ctx.n)

            def progress(done: int, n: int) -> None:
                if done == 3:
                    interrupt._received = signal.SIGINT      # what the handler records ...
                update(done, n)                             # ... and the next update raises

            with pytest.raises(interrupt.Interrupted):
                simulate(spec, ctx=ctx, progress=progress)
    finally:
        stream.close()


def test_an_interrupt_swallowed_in_a_destructor_is_silent_and_rearms_the_handler(monkeypatch):
    """An interrupt raised in a destructor is "unraisable": Python would print "Exception ignored
    in ..." with a traceback. Under the handlers it is not passed on, the signal stays recorded,
    and the next SIGINT raises again instead of being only recorded; any other unraisable
    exception goes to the old hook (here a recorder, in place of Python's printer); the old hook
    comes back."""
    seen: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: seen.append(info.exc_value))
    recorder = sys.unraisablehook

    class RaisesInterrupt:
        def __del__(self) -> None:
            raise interrupt.Interrupted(signal.SIGINT)

    class RaisesBug:
        def __del__(self) -> None:
            raise ValueError("a bug in a destructor")

    with interrupt.handlers():
        with pytest.raises(interrupt.Interrupted):
            signal.raise_signal(signal.SIGINT)         # the first signal raises ...
        obj = RaisesInterrupt()
        del obj                                        # ... the next one is swallowed in a destructor
        assert interrupt.received() == signal.SIGINT   # fails if the recorded signal were lost
        with pytest.raises(interrupt.Interrupted):     # fails if the next one were only recorded
            signal.raise_signal(signal.SIGINT)
        other = RaisesBug()
        del other
    # fails if the interrupt reached the printer, or if every unraisable exception were silenced
    assert [type(e).__name__ for e in seen] == ["ValueError"]
    assert sys.unraisablehook is recorder              # fails if our hook were left installed
    interrupt.reset()
