"""The controller process never opens the cycle file (issue 18, item 2).

The cycle under test is a copy in a temporary folder. Its controller setup is prepared where the
cycle is (``emt hil setup``), the plant process loads it (its hub URL is written after the cycle is
loaded), then the file is deleted, and only then does the controller process start, with the
prepared setup: the run's length and the calibration's artifact keys, and for the oracle MPC its
declared oracle input (the stages and the DP solution of the cycle under test) from the artifact
store. The lockstep run must equal the ``dbc`` link run in this process bit for bit.

90 stages of the reference cycle, the oracle MPC (the strategy whose calibration crosses the most:
an oracle DP solution and the stages of the test cycle), about 10-20 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _util import short_cycle
from test_nodes import TIMING

from emtmpc.sim.loop import simulate
from emtmpc.sim.spec import RunSpec
from hil.link import make_dbc_link

ROOT = Path(__file__).resolve().parent.parent
EMT = [sys.executable, "-c", "from emtmpc.cli import main; main()"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _untimed(m: dict) -> str:
    return json.dumps({k: v for k, v in m.items() if k not in TIMING}, sort_keys=True)


def _wait(procs: list[subprocess.Popen], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for p in procs:
        p.wait(max(deadline - time.monotonic(), 1.0))


def _reap(procs: list[subprocess.Popen]) -> None:
    """Kill and wait for every process of the run still alive (a failed or timed-out run)."""
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_controller_process_runs_without_the_cycle_file(tmp_path):
    cycle = short_cycle(tmp_path, 90)
    spec = RunSpec(cycle=str(cycle), strategy="mpc-oracle")
    ref = simulate(spec, make_link=make_dbc_link)            # while the file is there
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(spec.to_json())
    setup_file = tmp_path / "setup.json"
    r = subprocess.run([*EMT, "hil", "setup", "--spec", str(spec_file), "--out", str(setup_file), "--json"],
                       capture_output=True, text=True, timeout=300, env=ENV, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    handed = json.loads(setup_file.read_text())
    assert handed["n_stages"] == 90 and handed["oracle"]["dp"] and handed["oracle"]["stages"]
    assert str(cycle) not in setup_file.read_text()          # no path to the cycle in the setup

    hub_file, pstats, cstats = tmp_path / "hub.url", tmp_path / "plant.json", tmp_path / "ctrl.json"
    key = tmp_path / "run.key"                              # both nodes authenticated (SecOC)
    key.write_bytes(os.urandom(16))
    key.chmod(0o600)
    procs = [subprocess.Popen([*EMT, "hil", "plant", "--spec", str(spec_file), "--interface", "virtual",
                               "--serve", "127.0.0.1:0", "--port-file", str(hub_file), "--stats", str(pstats),
                               "--start-timeout-s", "120", "--key-file", str(key)],
                              env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)]
    try:
        deadline = time.monotonic() + 120
        while not hub_file.exists():                        # written once the plant has the cycle
            assert procs[0].poll() is None, procs[0].stderr.read()[-2000:]
            assert time.monotonic() < deadline, "the plant did not start"
            time.sleep(0.05)
        cycle.unlink()                                       # gone before the controller starts
        procs.append(subprocess.Popen([*EMT, "hil", "controller", "--spec", str(spec_file), "--interface",
                                       "remote", "--channel", hub_file.read_text().strip(),
                                       "--setup", str(setup_file), "--stats", str(cstats), "--key-file", str(key)],
                                      env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True))
        _wait(procs, 300)
    finally:
        _reap(procs)
    errs = [p.stderr.read()[-2000:] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    assert not cycle.exists()
    plant, ctrl = json.loads(pstats.read_text()), json.loads(cstats.read_text())
    assert ctrl["end"] == "finished" and ctrl["answered"] == 90 and ctrl["n_errors"] == 0
    assert _untimed(plant["metrics"]) == _untimed(json.loads(json.dumps(ref.metrics)))


def test_standalone_controller_without_setup_takes_the_run_from_the_link(tmp_path):
    """``emt hil controller`` without ``--setup``, a strategy without calibration (rule): its
    setup is the spec's configuration files, the run's length and stage time come in the
    plant's PLANT_RunInfo. The cycle file is deleted before the controller process starts, and
    it still answers every stage, bit for bit the ``dbc`` link's run (60 stages, about 10 s)."""
    cycle = short_cycle(tmp_path, 60)
    spec = RunSpec(cycle=str(cycle), strategy="rule")
    ref = simulate(spec, make_link=make_dbc_link)
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(spec.to_json())
    hub_file, pstats, cstats = tmp_path / "hub.url", tmp_path / "plant.json", tmp_path / "ctrl.json"
    key = tmp_path / "run.key"
    key.write_bytes(os.urandom(16))
    key.chmod(0o600)
    procs = [subprocess.Popen([*EMT, "hil", "plant", "--spec", str(spec_file), "--serve", "127.0.0.1:0",
                               "--port-file", str(hub_file), "--stats", str(pstats),
                               "--start-timeout-s", "120", "--key-file", str(key)],
                              env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)]
    try:
        deadline = time.monotonic() + 120
        while not hub_file.exists():
            assert procs[0].poll() is None, procs[0].stderr.read()[-2000:]
            assert time.monotonic() < deadline, "the plant did not start"
            time.sleep(0.05)
        cycle.unlink()
        procs.append(subprocess.Popen([*EMT, "hil", "controller", "--spec", str(spec_file), "-i", "remote",
                                       "-c", hub_file.read_text().strip(), "--stats", str(cstats),
                                       "--key-file", str(key)],
                                      env=ENV, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True))
        _wait(procs, 300)
    finally:
        _reap(procs)
    errs = [p.stderr.read()[-2000:] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    plant, ctrl = json.loads(pstats.read_text()), json.loads(cstats.read_text())
    assert ctrl["end"] == "finished" and ctrl["answered"] == 60 and ctrl["n_errors"] == 0
    assert plant["plant"]["sent"]["PLANT_RunInfo"] >= 2        # before waiting and running
    assert _untimed(plant["metrics"]) == _untimed(json.loads(json.dumps(ref.metrics)))


def test_standalone_controller_without_setup_refuses_a_calibrated_strategy(tmp_path):
    """The causal MPC needs its cost-to-go, fitted on whole cycles: without --setup the
    controller refuses at once, one line naming ``emt hil setup``, exit 2, before any bus (the
    channel named is not there) and without the cycle file."""
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(RunSpec(cycle=str(tmp_path / "gone.csv"), strategy="mpc").to_json())
    r = subprocess.run([*EMT, "hil", "controller", "--spec", str(spec_file), "--auth", "off", "-i", "remote",
                        "-c", "ws://127.0.0.1:9/"], capture_output=True, text=True, timeout=120, env=ENV,
                       cwd=ROOT)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "emt hil setup" in lines[0] and "causal-costtogo" in lines[0], lines
