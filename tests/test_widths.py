"""No line of any command's default output is wider than 80 columns at COLUMNS=80, nor when
piped without COLUMNS (issue 21); no signed zero is printed. Real processes, short inputs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests._util import short_cycle

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cycles(tmp_path_factory):
    d = tmp_path_factory.mktemp("cyc")
    return {"short": short_cycle(d, 60), "long": short_cycle(d, 400)}


def _commands(c, out: Path) -> list[list[str]]:
    return [
        ["ahp"], ["ahp", "--matrix", "1,1/5,1/9;5,1,1/7;9,7,1"],
        ["cycle", "show", "reference"], ["cycle", "list"], ["cache", "info"],
        ["simulate", "--strategy", "rule", "--cycle", str(c["short"])],
        ["compare", "--strategies", "rule,rule-paper", "--cycle", str(c["short"]), "--out", "c"],
        ["dp", "--cycle", str(c["short"]), "--soc-grid", "101", "--n-speed", "5", "--n-torque", "5",
         "--out", "d"],
        ["estimate", "--cycle", str(c["long"])],
        ["bench", "ekf", "--steps", "10000"],
    ]


@pytest.mark.parametrize("columns", ["80", None], ids=["COLUMNS=80", "piped"])
def test_default_output_fits_80_columns(tmp_path, cycles, columns):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("COLUMNS", None)
    if columns:
        env["COLUMNS"] = columns
    commands = _commands(cycles, tmp_path)
    if columns is None:        # piped: the commands whose width depends on the console's
        commands = [c for c in commands if c[0] in ("compare", "simulate", "ahp", "cache")]
    for argv in commands:
        proc = subprocess.run([sys.executable, "-m", "emtmpc.entry", *argv], capture_output=True,
                              text=True, env=env, cwd=tmp_path, timeout=300)
        assert proc.returncode == 0, (argv, proc.stderr)
        wide = [line for line in proc.stdout.splitlines() if len(line) > 80]
        assert wide == [], (argv, wide)
        assert not re.search(r"(?<![\w.])[+-]0\.0+(?![\d])", proc.stdout), (argv, proc.stdout)
