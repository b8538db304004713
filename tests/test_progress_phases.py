"""Every long phase reports progress on stderr (issue 21): the DP's stages, each training DP, the
A-ECMS tuning's candidates, the strategies; also when stderr is a pipe."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from emtmpc import progress
from tests._util import short_cycle

ROOT = Path(__file__).resolve().parent.parent


def test_library_tasks_are_silent_without_a_reporter():
    update = progress.task("x", 10)
    update(5, 10)                      # no reporter: a no-op, nothing raised, nothing printed
    assert not progress.active()


def test_dp_solve_reports_its_stages_to_the_front_end(tmp_path):
    """dp_offline.run reports the stages of a DP it solves (a memo hit solves nothing)."""
    import dp_offline
    from emtmpc.context import make_context

    ctx = make_context(short_cycle(tmp_path, 120))
    seen: dict[str, list[tuple[int, int]]] = {}

    def factory(description: str, total: int):
        seen[description] = []
        return lambda done, n: seen[description].append((done, n))

    with progress.reporting(factory):
        dp_offline.run(ctx, dp_offline.DPSettings(soc_points=51, n_speed=4, n_torque=4, mode="fuel"))
    (name, calls), = seen.items()
    assert name == "DP fuel on ref120 [stages]"
    assert calls[-1] == (120, 120)                                 # the end is always reported
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)    # monotone


def test_ecms_tuning_reports_its_candidates(tmp_path):
    """A tiny search (one kp, one ki, three coarse s0 and the fine steps around the best): the
    candidates counted by the reporter are the evaluations the search makes, ending at the
    announced total."""
    from emtmpc.calibration.ecms import tune_ecms
    from emtmpc.control.ecms import ECMSConfig

    cyc = short_cycle(tmp_path, 60)
    cfg = ECMSConfig(s0_lo=2.0, s0_hi=2.2, s0_coarse_step=0.1, s0_fine_step=0.05, kp_values=[50.0],
                     ki_values=[0.0])
    calls: list[tuple[str, int, int]] = []

    def factory(description: str, total: int):
        return lambda done, n: calls.append((description, done, n))

    with progress.reporting(factory):
        tune_ecms([str(cyc)], cfg=cfg, use_cache=False)
    assert calls and all(d.startswith("A-ECMS tuning on 1 cycles [candidates]") for d, _, _ in calls)
    total = 3 * 1 * 1 + 2 * 2 + 1          # coarse grid + fine window (2 steps each side + centre)
    assert {n for _, _, n in calls} == {total}
    assert calls[-1][1:] == (total, total)


def test_compare_reports_every_phase_when_piped(tmp_path):
    cyc = short_cycle(tmp_path, 60)
    from emtmpc.cache import numba_cache_dir

    # empty disk caches (the DP must run, not come from a cache), numba's compiled code kept
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               EMTMPC_CACHE_DIR=str(tmp_path / "cache"),
               NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR") or str(numba_cache_dir()))
    proc = subprocess.run([sys.executable, "-m", "emtmpc.entry", "compare", "--cycle", str(cyc),
                           "--strategies", "dp,rule", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    assert re.search(r"^emt: strategy 1/2: dp on ref60", err, re.MULTILINE), err
    assert re.search(r"^emt: strategy 2/2: rule on ref60", err, re.MULTILINE), err
    assert re.search(r"^emt: DP multi on ref60 \[stages\]: 100 % \(60/60\)", err, re.MULTILINE), err
    assert re.search(r"^emt: rule \[stages\]: 100 % \(60/60\)", err, re.MULTILINE), err
