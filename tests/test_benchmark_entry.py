"""The benchmarks' entry (:func:`emtmpc.cli.script.run`): the ``emt`` command's rules for the
scripts under ``benchmarks/``. Ctrl-C is ``<script>: aborted`` and exit 130, bad input one line
and exit 2, otherwise the exit code ``main`` returned; in-process, then one script as a real
process stopped by SIGINT."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emtmpc import interrupt
from emtmpc.cli.script import run
from emtmpc.errors import EmtError

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _no_signal_recorded():
    interrupt.reset()
    yield
    interrupt.reset()


def _exit(main, capsys) -> tuple[object, list[str]]:
    with pytest.raises(SystemExit) as info:
        run(main, "x")
    return info.value.code, capsys.readouterr().err.splitlines()


def test_keyboard_interrupt_is_aborted_130(capsys):
    def main() -> int:
        raise KeyboardInterrupt

    code, err = _exit(main, capsys)
    assert code == 130                # fails if the interrupt escaped or got another code
    assert err == ["x: aborted"]      # fails on a traceback or a missing/extra line


def test_interrupt_disguised_as_systemerror_is_aborted(capsys):
    def main() -> int:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("returned a result with an exception set") from exc

    code, err = _exit(main, capsys)
    assert code == 130                # fails if numba's SystemError were taken for a crash
    assert err == ["x: aborted"]


def test_emt_error_is_one_line_and_2(capsys):
    def main() -> int:
        raise EmtError("bad")

    code, err = _exit(main, capsys)
    assert code == 2                  # fails if the error escaped (1) or was taken for success
    assert err == ["x: error: bad"]   # fails if the message lost its prefix or gained a traceback


def test_other_errors_are_not_swallowed():
    def main() -> int:
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):   # fails if run() turned a bug into an exit code
        run(main, "x")


@pytest.mark.parametrize("returned,expected", [(3, 3), (None, 0), (0, 0)])
def test_exit_code_is_mains(capsys, returned, expected):
    code, err = _exit(lambda: returned, capsys)
    assert code == expected           # fails if run() dropped main's code or None were not 0
    assert err == []                  # fails if a normal end printed anything


def test_a_swallowed_interrupt_still_aborts(capsys):
    def main() -> int:
        interrupt._received = signal.SIGTERM    # what the handler records, the raise lost
        return 0

    code, err = _exit(main, capsys)
    assert code == 143                # fails if the recorded SIGTERM were ignored
    assert err == ["x: aborted"]


def _handlers_installed(pid: int) -> bool:
    """Whether the process catches SIGTERM (only :func:`emtmpc.interrupt.handlers` makes it):
    a Ctrl-C during the script's own module-level imports, before ``run``, is Python's."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    except OSError:
        return True                   # no /proc: rely on the 8 s alone
    return False


def test_causal_bound_interrupted_is_aborted_130(tmp_path):
    """benchmarks/causal_bound.py writes no file at all (its twin cycle lives in a temporary
    folder) and runs for minutes: SIGINT at its first line on stderr, or after 8 s. Its DPs use a
    cache folder of their own under tmp_path (the user's cache is neither read nor written);
    numba's compiled kernels are kept."""
    from emtmpc.cache import numba_cache_dir

    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = os.environ.get("NUMBA_CACHE_DIR") or str(numba_cache_dir())
    env["EMTMPC_CACHE_DIR"] = str(tmp_path / "cache")
    env.pop("COLUMNS", None)
    proc = subprocess.Popen([sys.executable, "benchmarks/causal_bound.py", "--json"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=False)
    assert proc.stderr is not None
    first = b""
    try:
        t0 = time.monotonic()
        while proc.poll() is None:
            ready, _, _ = select.select([proc.stderr], [], [], 0.2)
            if ready:
                first += os.read(proc.stderr.fileno(), 65536)
            waited = time.monotonic() - t0
            if ((first or waited >= 8.0) and _handlers_installed(proc.pid)) or waited >= 40.0:
                break
        proc.send_signal(signal.SIGINT)
        out, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = (first + rest).decode(errors="replace")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 130, err        # fails if it finished first (0) or Python took the signal (-2)
    assert lines and lines[-1] == "causal_bound: aborted", err   # fails without the entry's last line
    assert "Traceback" not in err, err        # fails if the interrupt escaped as a traceback
    assert out == b"", out                    # fails if it printed results it had not finished
