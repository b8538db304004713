"""The static checks `.ci/run` runs through the test command: the layers contract
(import-linter), ruff and mypy, each configured in pyproject.toml. Run as real processes from
the repository root, so a failure prints the tool's own report."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), cwd=ROOT, capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("tool,cmd", [
    ("lint-imports", ["lint-imports", "--no-cache"]),
    ("ruff", [sys.executable, "-m", "ruff", "check", "."]),
    ("mypy", [sys.executable, "-m", "mypy"]),
])
def test_static_check(tool, cmd):
    if tool == "lint-imports" and shutil.which("lint-imports") is None:
        pytest.skip("import-linter is not installed (pip install '.[test]')")
    proc = _run(*cmd)
    assert proc.returncode == 0, f"{tool} failed:\n{proc.stdout[-6000:]}\n{proc.stderr[-2000:]}"
