"""What a user of the command line sees (issue 15): help, tables, progress, caches."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console

from emtmpc.cli._common import ProgressReporter, print_table

ROOT = Path(__file__).resolve().parent.parent


def _run_cli(argv: list[str]) -> int:
    from emtmpc.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    return int(exc.value.code or 0)


def _commands() -> list[list[str]]:
    """Every command path of `emt`, from typer's click tree."""
    import typer.main

    from emtmpc.cli import app

    out: list[list[str]] = []

    def walk(cmd, path):
        out.append(path)
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return out


# ---------------------------------------------------------------------------------- help
def test_every_help_fits_80_columns_without_type_noise(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")
    commands = _commands()
    assert ["compare"] in commands and ["cache", "clear"] in commands and ["bench", "mpc"] in commands
    for path in commands:
        assert _run_cli([*path, "--help"]) == 0, path
        text = capsys.readouterr().out
        wide = [line for line in text.splitlines() if len(line) > 80]
        assert wide == [], (path, wide)
        assert "<bool>" not in text, path          # flags take no value
        assert "…" not in text, path


@pytest.mark.parametrize("path,needle", [
    (["compare"], "[stages]"),          # rich markup used to swallow these
    (["bench", "mpc"], "[steps]"),
    (["dp"], "V*(k, SOC)"),
])
def test_help_keeps_brackets(monkeypatch, capsys, path, needle):
    monkeypatch.setenv("COLUMNS", "80")
    assert _run_cli([*path, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())       # undo the line wrapping
    assert needle in text


def test_command_list_is_not_cut_for_my_commands(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "80")
    assert _run_cli(["--help"]) == 0
    text = capsys.readouterr().out
    for name in ("ahp", "dp", "crossval", "estimate", "cycle", "bench", "cache"):
        line = next(x for x in text.splitlines() if x.strip().startswith(name + " "))
        assert not line.rstrip().endswith("..."), line


# -------------------------------------------------------------------------------- tables
HEADERS = ["strategy", "fuel g", "fuel L", "SOC-corr. g", "ΔSOC end", "V-cost", "vs DP",
           "shortfall kWh", "errors", "step ms med/p99"]
ROWS = [["dp", "53274", "63.80", "53150", "+0.0099", "-845.27", "+0.0 %", "0.000", "0", "12.29/18.48"],
        ["mpc-oracle", "53270", "63.80", "53188", "+0.0066", "-844.81", "-0.0 %", "0.000", "0", "1.25/2.96"],
        ["rule", "47293", "56.64", "47188", "+0.0084", "-814.59", "-11.2 %", "0.000", "0", "0.96/2.36"]]


@pytest.mark.parametrize("width,layout", [(None, "transposed"), (130, "wide"), (100, "compact"),
                                          (80, "transposed"), (60, "transposed"), (40, "vertical")])
def test_table_fits_and_never_cuts_a_number(width, layout, monkeypatch):
    monkeypatch.delenv("COLUMNS", raising=False)    # None: piped output, 80 columns (issue 21)
    buf = io.StringIO()
    console = Console(file=buf, width=200, color_system=None)
    used = print_table(HEADERS, ROWS, title="reference", console=console, width=width)
    text = buf.getvalue()
    assert used == layout
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= (width or 80)
    cells = re.findall(r"\S+", text)
    for row in ROWS:                       # every figure printed whole, as one token
        for cell in row[1:]:
            for token in cell.split():
                assert token in cells, (cell, layout)


def test_table_rows_must_match_headers():
    with pytest.raises(ValueError, match="10 cells"):
        print_table(HEADERS, [["dp", "1"]], console=Console(file=io.StringIO()))


# ------------------------------------------------------------------------------ progress
def test_progress_outside_a_terminal_prints_every_10_percent():
    buf = io.StringIO()
    with ProgressReporter(stream=buf) as bar:
        assert not bar.terminal            # a StringIO is not a terminal
        update = bar.task("DP backward [stages]", 1486)
        for k in range(1, 1487):
            update(k, 1486)
        update(1486, 1486)                 # repeated completion prints nothing more
    lines = buf.getvalue().splitlines()
    pcts = [int(re.search(r": (\d+) % \(", line).group(1)) for line in lines]
    # one line per 10 % step passed: the first stage at or above 10, 20, ... 100 %
    expected = [int(100 * -(-1486 * p // 100) / 1486) for p in range(10, 101, 10)]
    assert pcts == expected
    assert lines[-1].startswith("emt: DP backward [stages]: 100 % (1486/1486)")


def test_dp_reports_progress_on_stderr_when_piped(tmp_path):
    """`emt dp` outside a terminal (stderr a pipe) prints plain progress lines."""
    from emtmpc.resources import resolve

    lines = resolve("cycles", "reference").read_text().splitlines()
    cyc = tmp_path / "ref60.csv"
    cyc.write_text("\n".join(lines[:62]) + "\n")
    proc = subprocess.run(
        [sys.executable, "-c", "from emtmpc.cli import main; main()", "dp", "--cycle", str(cyc),
         "--soc-grid", "101", "--n-speed", "5", "--n-torque", "5", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"^emt: DP backward \[stages\]: 100 % \(60/60\)", proc.stderr, re.MULTILINE), proc.stderr
    assert re.search(r"^emt: rollout \[stages\]: 100 % \(60/60\)", proc.stderr, re.MULTILINE), proc.stderr


# -------------------------------------------------------------------------------- caches
def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "EMTMPC_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(extra)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


CACHE_PATHS = """
import json, sys
import dp_offline.kernel, emtmpc.model.fast, emtmpc.control.mpc.envelope, emtmpc.control.mpc.envelope_batch
from numba.core.caching import FunctionCache
out = {}
for mod in (dp_offline.kernel, emtmpc.model.fast, emtmpc.control.mpc.envelope, emtmpc.control.mpc.envelope_batch):
    for name in dir(mod):
        cache = getattr(getattr(mod, name), "_cache", None)
        if isinstance(cache, FunctionCache):
            out[mod.__name__ + "." + name] = cache._cache_path
print(json.dumps(out))
"""


def test_numba_caches_go_to_the_user_cache_folder(tmp_path):
    # dp_offline first: it must set NUMBA_CACHE_DIR (through emtmpc) before numba is imported
    proc = subprocess.run([sys.executable, "-c", CACHE_PATHS], capture_output=True, text=True,
                          env=_env(XDG_CACHE_HOME=str(tmp_path / "xdg")), cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    paths = json.loads(proc.stdout)
    assert len(paths) >= 8                  # the package's cache=True kernels
    expected = tmp_path / "xdg" / "emtmpc" / "numba"   # XDG base directory spec: $XDG_CACHE_HOME/<app>
    for name, p in paths.items():
        assert Path(p).is_relative_to(expected), (name, p)


def test_a_users_numba_cache_dir_is_kept(tmp_path):
    proc = subprocess.run([sys.executable, "-c", CACHE_PATHS], capture_output=True, text=True,
                          env=_env(NUMBA_CACHE_DIR=str(tmp_path / "mine"),
                                   XDG_CACHE_HOME=str(tmp_path / "xdg")), cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for p in json.loads(proc.stdout).values():
        assert Path(p).is_relative_to(tmp_path / "mine")


def test_numba_imported_first_still_writes_outside_the_source_tree(tmp_path):
    """A compiled kernel of a module next to us lands in the cache folder, not in __pycache__,
    even when numba was imported before emtmpc."""
    pkg = tmp_path / "site"
    pkg.mkdir()
    (pkg / "kern.py").write_text("from numba import njit\n\n@njit(cache=True)\n"
                                 "def twice(x):\n    return 2 * x\n")
    code = "import numba, emtmpc, kern; assert kern.twice(21) == 42"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=_env(EMTMPC_CACHE_DIR=str(tmp_path / "cache"),
                                   PYTHONPATH=str(pkg)), cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert not list(pkg.rglob("*.nbi")) and not list(pkg.rglob("*.nbc"))
    assert list((tmp_path / "cache" / "numba").rglob("*.nbi"))


def _tree_size(path: Path) -> tuple[int, int]:
    """Cached files and their bytes, the CACHEDIR.TAG marker left out (it is no cached file)."""
    files = [p for p in path.rglob("*") if p.is_file() and p.name != "CACHEDIR.TAG"]
    return len(files), sum(p.stat().st_size for p in files)


def test_cache_info_and_clear(tmp_path, monkeypatch, capsys):
    from emtmpc import cache

    root = tmp_path / "c"
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(root))
    (root / "numba" / "dp_offline_x").mkdir(parents=True)
    (root / "numba" / "dp_offline_x" / "k.nbi").write_bytes(b"x" * 100)
    dp = cache.cache_dir("dp")
    assert dp == root / "dp" and (dp / "CACHEDIR.TAG").is_file()
    (dp / "v.npz").write_bytes(b"y" * 50)
    (root / "mine").mkdir()
    (root / "mine" / "keep.txt").write_text("not a cache of ours")

    assert _run_cli(["cache", "info", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["root"] == str(root)
    assert set(doc["kinds"]) == {"numba", "dp"}            # "mine" is neither known nor tagged
    for kind in ("numba", "dp"):
        files, size = _tree_size(root / kind)
        assert (doc["kinds"][kind]["files"], doc["kinds"][kind]["bytes"]) == (files, size)
    assert doc["total_bytes"] == _tree_size(root / "numba")[1] + _tree_size(root / "dp")[1]

    assert _run_cli(["cache", "info"]) == 0
    assert str(root) in capsys.readouterr().out

    assert _run_cli(["cache", "clear", "numba"]) == 0
    assert not (root / "numba").exists() and (root / "dp").exists()
    assert _run_cli(["cache", "clear"]) == 0
    out = capsys.readouterr().out
    assert f"removed {root / 'dp'}" in out
    assert not (root / "dp").exists() and (root / "mine" / "keep.txt").is_file()

    assert _run_cli(["cache", "clear", "../etc"]) == 2
    err = capsys.readouterr().err
    assert "cache kind '../etc'" in err and len(err.strip().splitlines()) == 1
