"""A third-party controller that ships (issue 23, item 8): ``examples/third_party_ems.py``
imports only python-can, cantools, autosar-e2e and cryptography, and runs a whole (short) cycle
against ``emt hil plant`` as OS processes, authenticated and with ``--auth off``."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _util import short_cycle

from emtmpc.sim.spec import RunSpec
from hil.secoc import new_key, write_key

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "third_party_ems.py"
EMT = [sys.executable, "-c", "from emtmpc.cli import main; main()"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def test_the_example_imports_nothing_of_emtmpc():
    tree = ast.parse(EXAMPLE.read_text())
    top = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            top |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            top.add(node.module.split(".")[0])
    third = top - set(sys.stdlib_module_names) - {"__future__"}
    assert third == {"can", "cantools", "e2e", "cryptography"}


@pytest.mark.parametrize("auth", ["on", "off"])
def test_third_party_ems_runs_a_whole_cycle_against_the_plant(tmp_path, auth):
    spec = RunSpec(strategy="rule", cycle=str(short_cycle(tmp_path, 60)))
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(spec.to_json())     # emtmpc's JSON form: the spec-hash rule's input
    key_args = ["--auth", "off"]
    if auth == "on":
        key_args = ["--key-file", str(write_key(tmp_path / "run.key", new_key()))]
    url_file, stats = tmp_path / "hub.url", tmp_path / "plant.json"
    plant = subprocess.Popen([*EMT, "hil", "plant", "--spec", str(spec_file), "--serve", "0",
                              "--port-file", str(url_file), "--stats", str(stats),
                              "--start-timeout-s", "120", *key_args],
                             env=ENV, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        deadline = time.monotonic() + 120
        while not url_file.exists() and plant.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert url_file.exists(), plant.communicate(timeout=10)
        ems = subprocess.run([sys.executable, str(EXAMPLE), "--channel", url_file.read_text().strip(),
                              "--spec", str(spec_file), *key_args], capture_output=True, text=True,
                             timeout=180, env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
        _out, err = plant.communicate(timeout=60)
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.communicate()
    assert ems.returncode == 0, ems.stderr[-2000:]
    assert plant.returncode == 0, err[-2000:]
    rep = json.loads(ems.stdout)
    p = json.loads(stats.read_text())["plant"]
    n = p["n_stages"]
    assert rep == {"end": "finished", "answered": n, "held": 0, "skipped": 0,
                   "unauthenticated": 0 if auth == "on" else None}
    assert p["deadline_misses"] == {} and p["controller_lost"] is None
    assert p["frames_in"]["EMS_Command"] == {"received": n, "accepted": n, "rejected": 0, "lost": 0}
    assert p["auth"]["mode"] == auth
    if auth == "on":
        assert p["auth"]["unauthenticated"] == {} and p["auth"]["verified"] >= 3 * n
