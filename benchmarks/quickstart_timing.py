"""Time the README's quick start as a new user meets it, and say on what machine and load.

    python benchmarks/quickstart_timing.py                 # clone, install, emt compare, tests
    python benchmarks/quickstart_timing.py --skip-tests    # only the first command
    python benchmarks/quickstart_timing.py --source URL    # clone this instead of the checkout

From a fresh ``git clone`` of the checkout (its committed HEAD) into a temporary folder, in a
fresh virtual environment, with empty emtmpc and numba caches (``EMTMPC_CACHE_DIR`` and
``XDG_CACHE_HOME`` point into the temporary folder), it runs the quick start's two commands

    pip install . && emt compare
    pip install '.[test]' && python -m pytest

and times each step with a monotonic clock. pip's own download/wheel cache is the user's (a
fresh machine would download more: the figures are for the machine as it is). It records the
machine (cores, CPU model, memory) and the 1-minute load average before and after each step, and
writes everything to ``docs/results/quickstart.json`` (``--out``); the last line printed is the
README's sentence. Nothing outside the temporary folder is changed, and it is removed at the end
(``--keep`` keeps it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))
OUT = ROOT / "docs" / "results" / "quickstart.json"


def machine() -> dict:
    cpu = ""
    try:
        m = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
        cpu = m.group(1).strip() if m else ""
    except OSError:
        pass
    mem_gib = None
    try:
        m = re.search(r"^MemTotal:\s*(\d+) kB", Path("/proc/meminfo").read_text(), re.MULTILINE)
        mem_gib = round(int(m.group(1)) / 2**20, 1) if m else None
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu or platform.processor(), "memory_gib": mem_gib,
            "system": platform.platform(), "python": platform.python_version()}


def load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def step(name: str, cmd: str, cwd: Path, env: dict, log: Path) -> dict:
    print(f"quickstart: {name}: {cmd}", file=sys.stderr, flush=True)
    before = load()
    t0 = time.monotonic()
    with open(log, "a") as fh:
        fh.write(f"\n$ {cmd}\n")
        fh.flush()
        proc = subprocess.run(cmd, shell=True, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    wall = time.monotonic() - t0
    rec = {"step": name, "command": cmd, "wall_s": round(wall, 1), "exit": proc.returncode,
           "load_before": before, "load_after": load()}
    print(f"quickstart: {name}: {wall:.0f} s, exit {proc.returncode}, load {before} -> "
          f"{rec['load_after']}", file=sys.stderr, flush=True)
    return rec


def _mmss(s: float) -> str:
    return f"{int(s // 60)} min {round(s % 60)} s"


def passed_count(text: str) -> int | None:
    """Tests passed, from pytest's summary line or, where there is none (the project's ``-q``
    addopts with ``-q`` again prints no summary when all pass), from its progress lines."""
    m = re.findall(r"(\d+) passed", text)
    if m:
        return int(m[-1])
    marks = "".join(re.sub(r"\s+\[\s*\d+%\]$", "", ln) for ln in text.splitlines()
                    if re.fullmatch(r"[.sFExX]+\s+\[\s*\d+%\]", ln))
    return marks.count(".") if marks else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", default=str(ROOT), help="what to clone (default: this checkout)")
    ap.add_argument("--skip-tests", action="store_true", help="time only the first command")
    ap.add_argument("--out", type=Path, default=OUT, help=f"JSON record (default {OUT.relative_to(ROOT)})")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = ap.parse_args(argv)
    from emtmpc.io import write_atomic

    tmp = Path(tempfile.mkdtemp(prefix="emt-quickstart-"))
    log = tmp / "quickstart.log"
    try:
        clone, venv = tmp / "clone", tmp / "venv"
        subprocess.run(["git", "clone", "--quiet", args.source, str(clone)], check=True)
        commit = subprocess.run(["git", "-C", str(clone), "rev-parse", "HEAD"], capture_output=True,
                                text=True, check=True).stdout.strip()
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        env = {k: v for k, v in os.environ.items()
               if k not in ("NUMBA_CACHE_DIR", "EMTMPC_CACHE_DIR", "XDG_CACHE_HOME", "VIRTUAL_ENV",
                            "PYTHONPATH", "COLUMNS")}
        env.update(PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(venv),
                   EMTMPC_CACHE_DIR=str(tmp / "cache"), XDG_CACHE_HOME=str(tmp / "xdg"))
        steps = [step("install", "pip install -q .", clone, env, log),
                 step("first compare", "emt compare", clone, env, log)]
        if not args.skip_tests:
            steps += [step("install test extra", "pip install -q '.[test]'", clone, env, log),
                      step("tests", "python -m pytest -q -p no:cacheprovider", clone, env, log)]
        tests = None
        if not args.skip_tests:
            tests = passed_count(log.read_text())
        doc = {"commit": commit, "machine": machine(), "steps": steps, "tests_passed": tests,
               "pip_cache": "the user's (not emptied)",
               "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(args.out, json.dumps(doc, indent=1) + "\n")
        first = steps[0]["wall_s"] + steps[1]["wall_s"]
        mach = doc["machine"]
        loads = [s["load_before"] for s in steps if s["load_before"] is not None]
        sentence = (f"On a {mach['cores']}-core {mach['cpu'] or 'machine'} ({mach['memory_gib']} GiB), "
                    f"1-minute load {min(loads, default=0):.1f}–{max(loads, default=0):.1f}, the first "
                    f"command took {_mmss(first)} from a fresh clone with empty caches (the first "
                    f"`emt compare` alone {_mmss(steps[1]['wall_s'])})")
        if not args.skip_tests:
            sentence += (f"; the test install and the suite ({tests} tests) "
                         f"{_mmss(steps[2]['wall_s'] + steps[3]['wall_s'])}")
        print(f"wrote {args.out}", file=sys.stderr)
        print(sentence + ".")
        return 0 if all(s["exit"] == 0 for s in steps) else 1
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "quickstart_timing")
