"""``emt hil run`` as OS processes (issue 11, items 3-8): lockstep equals ``--link dbc`` bit for
bit, the log decodes and passes E2E and replays to the same commands, faults of every class are
detected as injected across processes, nothing listens beyond 127.0.0.1, and everything stops
cleanly on SIGINT, on SIGTERM, when the controller crashes and when the parent is killed.

Rule-based strategy on the first 150-600 s of the reference cycle, to stay fast.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from _util import short_cycle
from test_nodes import TIMING

from emtmpc.sim.loop import simulate
from emtmpc.sim.spec import RunSpec
from hil.dbc import CLOCK, COMMAND, EMS, PLANT, crc_ok, load_database
from hil.faults import load_profile
from hil.link import make_dbc_link
from hil.receive import FAULT_CLASSES, FRAME_FAULTS
from hil.replay import replay
from hil.secoc import SecOC, load_key

ROOT = Path(__file__).resolve().parent.parent
EMT = [sys.executable, "-c", "from emtmpc.cli import main; main()"]
#: faulthandler on: a run that hangs is sent SIGABRT and prints every thread's traceback
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONFAULTHANDLER": "1"}


def emt(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*EMT, *args], capture_output=True, text=True, timeout=timeout, env=ENV,
                          cwd=ROOT)


def _untimed(m: dict) -> str:
    return json.dumps({k: v for k, v in m.items() if k not in TIMING}, sort_keys=True)


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hil")
    cycle = short_cycle(tmp, 150)
    log = tmp / "run.asc"
    r = emt("hil", "run", "--strategy", "rule", "--cycle", str(cycle), "--log", str(log), "--json",
            "--junit", str(tmp / "junit.xml"))
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout), log


def test_lockstep_equals_dbc_link(lockstep):
    doc, _ = lockstep
    spec = RunSpec.model_validate(doc["spec"])
    assert spec.spec_hash() == doc["spec_hash"]
    ref = simulate(spec, make_link=make_dbc_link)
    assert _untimed(doc["metrics"]) == _untimed(json.loads(json.dumps(ref.metrics)))
    inproc = simulate(spec)
    # the bound on what CAN quantisation may do to the fuel
    assert doc["metrics"]["fuel_g"] == pytest.approx(inproc.metrics["fuel_g"], rel=1e-3)
    h = doc["hil"]
    assert h["deadline_misses"] == 0 and h["faults_ok"]
    n = doc["metrics"]["n_stages"]
    for name in ("PLANT_Clock", "PLANT_Speed", "EMS_Command", "EMS_Diag"):
        assert h["messages"][name] == {"sent": n, "received": n, "lost": 0, "rejected": 0}
    assert set(h["faults"]) == set(FAULT_CLASSES)


def test_junit_has_one_passing_case_per_verdict(lockstep):
    import xml.etree.ElementTree as ET

    from hil.junit import verdicts

    doc, log = lockstep
    suite = ET.parse(log.parent / "junit.xml").getroot().find("testsuite")
    cases = {c.get("name"): c for c in suite.iter("testcase")}
    assert set(cases) == {"deadline_misses", "lost_frames", "e2e_failures", "authentication_failures",
                          "session_rejections", "controller_errors", "fuel_vs_inprocess",
                          *(f"faults.{c}" for c in FAULT_CLASSES)}
    assert suite.get("failures") == "0" and not any(c.find("skipped") is not None for c in cases.values())
    # the same document with one class detected once more fails that case, naming the counts
    bad = json.loads(json.dumps(doc))
    bad["hil"]["faults"]["replayed"]["detected"] = 1
    failed = {n: f for n, f, _ in verdicts(bad, doc["metrics"]["fuel_g"]) if f}
    assert failed == {"faults.replayed": "1 detected, 0 injected"}


def test_export_writes_decoded_signals_with_units_as_mf4(lockstep, tmp_path):
    """Every signal of every message in the log, with the DBC's unit, one sample per frame;
    the engine speed requests decode to what cantools reads from the log's frames (checked
    here from the ASC text through python-can and cantools, not through the exporter)."""
    import asammdf

    doc, log = lockstep
    out = tmp_path / "signals.mf4"
    r = emt("hil", "export", str(log), "--mf4", str(out), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    n = doc["metrics"]["n_stages"]
    assert rep["verified"] and rep["messages"]["EMS_Command"] == n == rep["messages"]["PLANT_Clock"]
    db = load_database()
    with can.LogReader(str(log)) as reader:
        want = [db.message(COMMAND).decode(bytes(m.data))["EngSpeedReq_rpm"] for m in reader
                if m.arbitration_id == db.frame_id(COMMAND)]
    with asammdf.MDF(out) as mdf:
        speed = mdf.get("EngSpeedReq_rpm")
        assert speed.unit == "rpm" and len(speed.samples) == n
        assert list(speed.samples) == pytest.approx(want, abs=1e-9)   # the same 0.1 rpm steps
        assert mdf.get("BattVoltage_V").unit == "V" and mdf.get("DemForce_kN").unit == "kN"
        names = {ch.name for g in mdf.groups for ch in g.channels}
    every = {s.name for m in db.db.messages if m.frame_id not in db.auth_ids for s in m.signals}
    assert every <= names


def test_log_frames_decode_and_pass_e2e(lockstep):
    doc, log = lockstep
    db = load_database()
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    assert len(frames) == doc["hil"]["log_frames"]
    authentic = [m for m in frames if m.arbitration_id not in db.auth_ids]
    auths = [db.by_id[m.arbitration_id].decode(bytes(m.data)) for m in frames
             if m.arbitration_id in db.auth_ids]
    # the authenticators' Count fields add up to the authentic frames: every frame is covered
    # by exactly one; one authenticator per burst, far fewer than one per frame
    assert sum(next(v for k, v in a.items() if k.endswith("_Count")) for a in auths) == len(authentic)
    assert len(auths) < len(authentic) / 2
    for m in authentic:
        assert crc_ok(m.data, m.arbitration_id), m
        db.by_id[m.arbitration_id].decode(bytes(m.data))
    # the run's key, written beside the log (mode 0600), verifies every authenticator
    key_file = Path(str(log) + ".key")
    assert key_file.stat().st_mode & 0o777 == 0o600
    sides = {PLANT: SecOC(load_key(key_file), EMS), EMS: SecOC(load_key(key_file), PLANT)}
    verified = [f for m in frames for f in sides[db.sender(m.arbitration_id)].accept(m)]
    assert [bytes(m.data) for m in verified] == [bytes(m.data) for m in authentic]
    n = doc["metrics"]["n_stages"]
    assert sum(m.arbitration_id == db.frame_id(COMMAND) for m in frames) == n
    assert sum(m.arbitration_id == db.frame_id(CLOCK) for m in frames) == n


def test_replay_reproduces_the_commands_bit_for_bit(lockstep):
    doc, log = lockstep
    out = replay(log, RunSpec.model_validate(doc["spec"]))
    assert out["identical"] and out["spec_matches_log"]
    assert out["commands_replayed"] == out["commands_recorded"] == doc["metrics"]["n_stages"]


def test_replay_exit_codes_say_mismatch_and_incomplete(lockstep, tmp_path):
    """0: identical and complete; 1: the commands differ (another strategy); 3: the log stops
    mid-run (an ASC log cut in half); 2 and one line: a log of no known format."""
    doc, log = lockstep
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(doc["spec"]))
    ok = emt("hil", "replay", str(log), "--spec", str(spec))
    assert ok.returncode == 0 and "identical" in ok.stdout and "verified" in ok.stdout, ok.stderr
    other = emt("hil", "replay", str(log), "--spec", str(spec), "--strategy", "ecms")
    assert other.returncode == 1 and "DIFFERENT" in other.stdout, other.stderr[-1500:]
    assert "the commands differ first at stage" in other.stderr
    lines = log.read_text().splitlines()
    cut = tmp_path / "cut.asc"
    cut.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    part = emt("hil", "replay", str(cut), "--spec", str(spec), "--json")
    assert part.returncode == 3, part.stderr[-1500:]
    out = json.loads(part.stdout)
    assert out["identical"] and not out["complete"] and out["auth"].startswith("paired")
    assert "the log is incomplete" in part.stderr
    junk = tmp_path / "run.xyz"
    junk.write_text("nothing\n")
    bad = emt("hil", "replay", str(junk), "--spec", str(spec))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "run.xyz" in bad.stderr


def test_every_fault_class_across_processes(tmp_path):
    profile = tmp_path / "few.toml"
    lines = ["seed = 9"]
    for d in ("plant_to_ems", "ems_to_plant"):
        lines += [f"[{d}]"] + [f"{c} = 2" for c in FRAME_FAULTS]
    lines += ["[plant_stop]", "count = 2", "stages = 2", "[controller_stop]", "count = 2", "stages = 1"]
    profile.write_text("\n".join(lines) + "\n")
    log = tmp_path / "faults.asc"
    r = emt("hil", "run", "--strategy", "rule", "--cycle", str(short_cycle(tmp_path, 200)),
            "--faults", str(profile), "--timeout-ms", "300", "--log", str(log), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout)
    h = doc["hil"]
    for c in FAULT_CLASSES:
        want = 4 if c in FRAME_FAULTS else 2          # 2 per direction; stops: 2 each
        assert h["faults"][c] == {"injected": want, "detected": want}, c
    assert h["faults_ok"] and h["controller"]["restarts"] == 2
    # the log marks where the plant injected (its 2 x 6 frame faults and 2 stops) and every EMS
    # frame the plant rejected
    text = log.read_text()
    assert text.count("fault injected:") == 2 * len(FRAME_FAULTS) + 2
    rejected = sum(v["rejected"] for k, v in h["messages"].items() if k.startswith("EMS_"))
    assert text.count("EMS frame rejected:") == rejected > 0
    # the replay re-enacts the controller's own stops and injections from the same profile:
    # the commands on the bus, faulty ones included, come out bit for bit
    out = replay(log, RunSpec.model_validate(doc["spec"]), load_profile(profile))
    assert out["identical"] and out["restarts"] == 2


# ------------------------------------------------------------------------ stopping
def _children(pid: int) -> dict[int, str]:
    out = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat[stat.rfind(")") + 2:].split()[1]) == pid:
            out[int(d.name)] = cmd
    return out


def _alive(pid: int) -> bool:
    try:
        stat = (Path("/proc") / str(pid) / "stat").read_text()
    except OSError:
        return False
    return stat[stat.rfind(")") + 2] != "Z"


def _start_long_run(tmp: Path, log: Path) -> tuple[subprocess.Popen, int, int]:
    """A real-time run long enough to be interrupted; returns it with its plant and controller
    pids once both run and the plant has reported its first 100 stages (so that frames have
    been logged, however loaded the machine). The run's stderr goes to ``tmp/hil-stderr.txt``:
    read it with :func:`_stderr`."""
    cycle = short_cycle(tmp, 600)
    err_path = tmp / "hil-stderr.txt"
    with open(err_path, "w") as err_file:
        proc = subprocess.Popen([*EMT, "hil", "run", "--strategy", "rule", "--cycle", str(cycle),
                                 "--clock", "realtime", "--period-ms", "50", "--log", str(log)],
                                stdout=subprocess.PIPE, stderr=err_file, text=True, env=ENV,
                                cwd=ROOT, start_new_session=True)
    proc.err_path = err_path              # type: ignore[attr-defined]
    deadline = time.monotonic() + 180
    plant = ctrl = 0
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        plant = next((p for p, c in kids.items() if " plant " in c), 0)
        ctrl = next((p for p, c in kids.items() if " controller " in c), 0)
        if plant and ctrl and _established(ctrl) and "plant: stage" in err_path.read_text():
            break
        time.sleep(0.1)
    assert plant and ctrl and "plant: stage" in err_path.read_text(), (proc.poll(), _stderr(proc))
    return proc, plant, ctrl


def _stderr(proc: subprocess.Popen) -> str:
    return proc.err_path.read_text()      # type: ignore[attr-defined]


def _communicate(proc: subprocess.Popen, timeout: float) -> None:
    """``proc.communicate(timeout)``; a run that does not end in time is sent SIGABRT (its
    faulthandler prints where every thread waits) and the test fails with that."""
    try:
        proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        pytest.fail(f"the run did not end within {timeout:g} s; its stderr, with the "
                    f"traceback of every thread:\n{_stderr(proc)[-8000:]}")


def _established(pid: int) -> bool:
    """The controller has an established TCP connection (to the hub)."""
    try:
        inodes = {os.readlink(f)[8:-1] for f in (Path("/proc") / str(pid) / "fd").iterdir()
                  if os.readlink(f).startswith("socket:[")}
        lines = (Path("/proc") / str(pid) / "net" / "tcp").read_text().splitlines()[1:]
    except OSError:
        return False
    return any(ln.split()[3] == "01" and ln.split()[9] in inodes for ln in lines)


def _wait_gone(*pids: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(p) for p in pids), [p for p in pids if _alive(p)]


def _check_log(log: Path, stderr: str = "") -> int:
    with can.LogReader(str(log)) as reader:
        frames = list(reader)
    assert frames, f"{log}: no frame ({log.stat().st_size} bytes); the run's stderr:\n{stderr[-3000:]}"
    auth = load_database().auth_ids
    assert all(crc_ok(m.data, m.arbitration_id) for m in frames if m.arbitration_id not in auth)
    return len(frames)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_everything_and_only_loopback_listens(tmp_path, listening_sockets, sig):
    log = tmp_path / "run.blf"
    proc, plant, ctrl = _start_long_run(tmp_path, log)
    try:
        socks = {p: listening_sockets(p) for p in (proc.pid, plant, ctrl)}
        assert socks[plant], "the plant's hub is not listening"
        for pid, ss in socks.items():
            assert all(addr == "127.0.0.1" for _, addr, _ in ss), (pid, ss)
        proc.send_signal(sig)
        _communicate(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + sig, _stderr(proc)[-2000:]
    _wait_gone(plant, ctrl)
    assert _check_log(log, _stderr(proc)) > 0     # flushed and closed: a BLF is readable only then
    assert "transport" not in _stderr(proc)


def test_a_signal_to_the_run_is_acted_on_at_its_next_wait_not_where_it_lands():
    """The run's process records SIGINT/SIGTERM and raises at its wait's next check. Raised
    where it lands, it could cut subprocess's own bookkeeping short (``Popen.poll`` reaps under
    a lock) and leave a child that no wait can reap. On the way out the children are reaped."""
    import threading

    from hil.link import Interrupted
    from hil.process import _Children

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers exist only in the main thread: the SIGTERM would end pytest")
    with _Children(stop_timeout_s=30) as kids:
        kids.start("sleeper", [sys.executable, "-c", "import time; time.sleep(120)"])
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)                    # the handler has run by now: it raised nothing
        assert kids.signals == [signal.SIGTERM]
        assert kids.procs["sleeper"].poll() is None
        with pytest.raises(Interrupted) as info:
            kids.wait_all()
    assert info.value.exit_code == 143
    assert kids.procs["sleeper"].returncode == -signal.SIGTERM


def test_a_third_signal_ends_a_run_whose_stop_hangs(tmp_path):
    """A child that ignores SIGTERM holds the stop for its whole timeout (here 300 s); the
    user's third Ctrl-C kills it and ends the run at once, with the first signal's code."""
    ready = tmp_path / "ready"
    child = ("import os, signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
             "open(sys.argv[1], 'w').write(str(os.getpid())); time.sleep(600)")
    script = ("import sys; from pathlib import Path; from hil.process import _Children\n"
              "with _Children(stop_timeout_s=300) as kids:\n"
              f"    kids.start('stubborn', [sys.executable, '-c', {child!r}, {str(ready)!r}])\n"
              f"    kids.wait_file(Path({str(ready)!r}), 120, 'stubborn')\n"
              "    print('waiting', flush=True)\n"
              "    kids.wait_all()\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            env=ENV, cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == "waiting"
        stubborn = int(ready.read_text())
        for _ in range(3):
            proc.send_signal(signal.SIGINT)
            time.sleep(0.5)
        proc.wait(timeout=60)              # far below the 300 s the stop would otherwise take
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    _wait_gone(stubborn)


@pytest.mark.parametrize("who", ["plant", "controller"])
def test_sigterm_to_a_child_is_the_stop_path(tmp_path, who):
    """SIGTERM to either node: both stop, the log is closed, the run exits 143 saying so,
    never a transport failure."""
    log = tmp_path / "run.blf"
    proc, plant, ctrl = _start_long_run(tmp_path, log)
    try:
        os.kill(plant if who == "plant" else ctrl, signal.SIGTERM)
        _communicate(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err = _stderr(proc)
    assert proc.returncode == 143, err[-2000:]
    assert f"the {who} process was stopped by SIGTERM" in err and "transport" not in err
    _wait_gone(plant, ctrl)
    n = _check_log(log, err)
    assert f"log {log}: {n} frames (read back)" in err     # the message says what was saved


def _kill_mid_run(proc, pid: int, timeout: float):
    """SIGKILL ``pid`` (a child of the run, or the run itself) 1.5 s into ``proc``'s run, an
    outside listener on the hub meanwhile; the frames it heard and the kill's time."""
    heard, stop = _listen(_hub_url(proc))
    try:
        time.sleep(1.5)
        killed_at = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        _communicate(proc, timeout)
    finally:
        stop()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return heard, killed_at


def test_controller_crash_stops_the_plant_and_closes_the_log(tmp_path):
    log = tmp_path / "run.blf"
    proc, plant, ctrl = _start_long_run(tmp_path, log)
    heard, killed_at = _kill_mid_run(proc, ctrl, 60)
    assert proc.returncode == 2
    assert "controller process ended with signal 9 (no message of its own)" in _stderr(proc)
    _wait_gone(plant)
    n = _assert_log_holds(log, heard, killed_at - 1.0)
    assert f"log {log}: {n} frames (read back)" in _stderr(proc)


def test_children_stop_when_the_parent_is_killed(tmp_path):
    log = tmp_path / "run.asc"
    proc, plant, ctrl = _start_long_run(tmp_path, log)
    heard, killed_at = _kill_mid_run(proc, proc.pid, 30)
    _wait_gone(plant, ctrl)               # each node watches its parent
    _assert_log_holds(log, heard, killed_at - 1.0)


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".mf4"])
def test_log_survives_sigkill_of_the_plant(tmp_path, suffix):
    """SIGKILL runs no clean-up: the recorder's timer flush must have put every frame up to
    at most 1 s before the kill in the file, readable by can.LogReader; an outside listener on
    the hub gives the frames that were on the bus. An MF4 log (written by asammdf only on its
    close) is recorded into a crash-safe BLF beside it: that side file is what survives, the
    run's message says so and how to convert it, the conversion it names gives the MF4, and
    ``emt hil export`` of the MF4's name reads the side file, saying so."""
    if suffix == ".mf4":
        pytest.importorskip("asammdf", reason="MF4 needs asammdf (pip install 'emtmpc[mf4]')")
    log = tmp_path / f"run{suffix}"
    proc, plant, ctrl = _start_long_run(tmp_path, log)
    heard, killed_at = _kill_mid_run(proc, plant, 60)
    err = _stderr(proc)
    assert proc.returncode == 2 and "the plant process ended with signal 9" in err, err[-2000:]
    _wait_gone(ctrl)
    if suffix != ".mf4":
        n = _assert_log_holds(log, heard, killed_at - 1.0)
        assert f"log {log}: {n} frames (read back)" in err
        return
    side = tmp_path / "run.mf4.blf"
    assert not log.exists()
    n = _assert_log_holds(side, heard, killed_at - 1.0)
    convert = f"python -m can.logconvert {side} {log}"
    assert f"log {log}: not converted (killed before its orderly close); {side}: {n} frames (read back)" in err
    assert convert in err, err[-2000:]
    r = subprocess.run([sys.executable, "-m", "can.logconvert", str(side), str(log)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    with can.LogReader(str(log)) as a, can.LogReader(str(side)) as b:
        assert [(m.arbitration_id, bytes(m.data)) for m in a] == [(m.arbitration_id, bytes(m.data)) for m in b]
    log.unlink()                                   # as the crash left it: the next export says so
    r = emt("hil", "export", str(log), "--mf4", str(tmp_path / "signals.mf4"), "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"read from its crash-safe copy {side}" in r.stderr and convert in r.stderr
    assert json.loads(r.stdout)["log"] == str(side) and (tmp_path / "signals.mf4").is_file()


def _hub_url(proc: subprocess.Popen) -> str:
    import re

    m = re.search(r"hub: (ws://127\.0\.0\.1:\d+/)", _stderr(proc))
    assert m, _stderr(proc)[-2000:]
    return m.group(1)


def _listen(url: str):
    """An outside node on the hub recording (arrival time, ID, data) of every frame; returns
    the list and a function that stops it."""
    import threading

    bus = can.Bus(interface="remote", channel=url)
    heard: list[tuple[float, int, bytes]] = []
    done = threading.Event()

    def run() -> None:
        while not done.is_set():
            try:
                m = bus.recv(0.05)
            except Exception:  # noqa: BLE001 -- the hub went away with the plant
                return
            if m is not None:
                heard.append((time.monotonic(), m.arbitration_id, bytes(m.data)))

    t = threading.Thread(target=run, daemon=True)
    t.start()

    def stop() -> None:
        done.set()
        t.join(5)
        try:
            bus.shutdown()
        except (OSError, ValueError):   # the hub is gone (python-can-remote 0.3.0 raises then)
            bus._is_shutdown = True     # type: ignore[attr-defined] -- no second try from __del__
    return heard, stop


def _assert_log_holds(log: Path, heard: list[tuple[float, int, bytes]], until: float) -> int:
    """Every frame the listener heard before ``until`` is in the log (which opens); the log's
    frame count."""
    with can.LogReader(str(log)) as reader:
        frames = [(m.arbitration_id, bytes(m.data)) for m in reader]
    logged = set(frames)
    before = [(i, d) for t, i, d in heard if t < until]
    assert len(before) > 50, (len(before), len(heard))      # the test saw a real stretch
    missing = [f for f in before if f not in logged]
    assert not missing, f"{len(missing)} of {len(before)} frames heard before the kill - 1 s missing"
    return len(frames)


def test_standalone_plant_whose_controller_died_exits_4_with_the_count(tmp_path):
    """Both nodes standalone, authenticated with a shared key file; the controller is killed
    mid-run: the plant runs the rest on its own policy and exits 4, naming the stages."""
    from hil.secoc import new_key, write_key

    spec = tmp_path / "spec.json"
    spec.write_text(RunSpec(strategy="rule", cycle=str(short_cycle(tmp_path, 300))).to_json())
    key = str(write_key(tmp_path / "run.key", new_key()))
    url_file, err_path = tmp_path / "hub.url", tmp_path / "plant-stderr.txt"
    with open(err_path, "w") as err:
        plant = subprocess.Popen([*EMT, "hil", "plant", "--spec", str(spec), "--serve", "0",
                                  "--port-file", str(url_file), "--key-file", key, "--clock",
                                  "realtime", "--period-ms", "20", "--stats", str(tmp_path / "p.json")],
                                 env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    ctrl = None
    try:
        deadline = time.monotonic() + 120
        while not url_file.exists() and plant.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        ctrl = subprocess.Popen([*EMT, "hil", "controller", "--spec", str(spec), "-i", "remote",
                                 "-c", url_file.read_text().strip(), "--key-file", key],
                                env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while "plant: stage 100/" not in err_path.read_text() and plant.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.02)
        ctrl.kill()
        ctrl.wait()
        plant.wait(timeout=120)
    finally:
        for p in (plant, ctrl):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    text = err_path.read_text()
    assert plant.returncode == 4, text[-2000:]
    lost = json.loads((tmp_path / "p.json").read_text())["plant"]["controller_lost"]
    # the kill came after the plant's report of stage 100; the plant runs 300 stages
    assert 100 <= lost["since_stage"] < 300 and lost["since_stage"] + lost["stages"] == 300
    assert (f"the controller went silent at stage {lost['since_stage']} and never came back: the "
            f"plant ran the last {lost['stages']} stage(s) on its own policy") in text
