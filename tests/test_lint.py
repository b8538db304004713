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


def _doc_layers() -> list[set[str]]:
    """The module sets of docs/architecture.md's layer table, top first."""
    import re

    text = (ROOT / "docs" / "architecture.md").read_text()
    section = text[text.index("## Layers"):].splitlines()
    start = next(i for i, line in enumerate(section) if line.startswith("|"))
    table = []
    for line in section[start:]:          # the section's first table only: it ends at a non-row
        if not line.startswith("|"):
            break
        table.append(line)
    rows = table[2:]                      # skip header, rule
    out = []
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        out.append(set(re.findall(r"`([a-z_][a-z0-9_.]*)`", cells[1])))
    return out


def test_architecture_layer_table_matches_pyproject():
    """The table is the exhaustive emtmpc contract, one row per layer, with the other packages
    placed as the cross-package contract places them: a package alone in its layer is a row of its
    own just above the next layer's modules, one that shares a layer joins that row."""
    import tomllib

    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    inner = next(c for c in contracts if c.get("containers") == ["emtmpc"])
    assert inner["exhaustive"] is True
    cross = next(c for c in contracts if c["type"] == "layers" and not c.get("containers"))
    want = [{f"emtmpc.{m.strip()}" for m in layer.split("|")} for layer in inner["layers"]]
    cross_layers = [{m.strip() for m in layer.split("|")} for layer in cross["layers"]]
    known = set().union(*want)
    for i, layer in enumerate(cross_layers):
        for other in sorted(layer - known):
            mates = layer & known
            if mates:
                row = next(r for r in want if mates <= r)
                row.add(other)
            else:
                below = next(m for m in sorted(cross_layers[i + 1]) if m in known)
                want.insert(next(j for j, r in enumerate(want) if below in r), {other})
            known.add(other)
    assert _doc_layers() == want
