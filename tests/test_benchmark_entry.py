"""The benchmarks' entry (:func:`emtmpc.entry.run_script`): the ``emt`` command's rules for the
scripts under ``benchmarks/``. Ctrl-C is ``<script>: aborted`` and exit 130, bad input one line
and exit 2, otherwise the exit code ``main`` returned; in-process here, and a real script
stopped by SIGINT and SIGTERM in tests/test_interrupts.py (``test_benchmark_script_interrupted``)."""

from __future__ import annotations

import signal

import pytest

from emtmpc import interrupt
from emtmpc.entry import run_script as run
from emtmpc.errors import EmtError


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


def test_a_path_error_is_one_line_and_2(capsys, tmp_path):
    """An OSError on a path the user gave (a missing input file): the emt command's rule."""
    missing = tmp_path / "none.json"

    def main() -> int:
        missing.read_text()
        return 0

    code, err = _exit(main, capsys)
    assert code == 2                  # fails if the error escaped as a traceback (1)
    assert err == [f"x: error: {missing}: No such file or directory"]   # the path and the reason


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


def test_progress_line_prints_and_is_a_safe_point(capsys):
    """entry.progress_line: a line on stderr after the prefix; with a signal recorded but not
    raised (the handler's second one, or one swallowed in a destructor) it raises instead, so
    the script stops at its next progress line."""
    from emtmpc.entry import progress_line

    line = progress_line("x: ")
    line("running dp")
    assert capsys.readouterr().err == "x: running dp\n"     # fails on a lost prefix or newline
    interrupt._received = signal.SIGINT                     # what the handler records
    with pytest.raises(interrupt.Interrupted):              # fails if the recorded signal were ignored
        line("running mpc")
    assert capsys.readouterr().err == ""                    # fails if it printed before stopping
