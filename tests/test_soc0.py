"""The run's initial SOC (issue 19, bad input and item 5): refused outside the vehicle's SOC
window (spec and ``--soc0`` of compare, simulate and crossval, as real processes), honoured by
every part of a run when inside it; a horizon longer than the cycle is clipped with a warning."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest
from _util import short_cycle

from emtmpc.errors import ConfigError
from emtmpc.sim.spec import RunSpec, spec_from_dict

ROOT = Path(__file__).resolve().parent.parent
WINDOW = "(0.3, 0.8)"        # configs/vehicle/heavy_tracked.toml: soc_min 0.3, soc_max 0.8


def emt(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", *args],
                          capture_output=True, text=True, timeout=300, cwd=cwd)


def one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


@pytest.mark.parametrize("soc0", [0.95, 0.3, 0.8, 0.1])
def test_spec_refuses_soc0_outside_window(soc0):
    with pytest.raises(ConfigError) as info:
        spec_from_dict({"soc0": soc0}, where="spec")
    msg = str(info.value)
    assert "\n" not in msg and "'soc0'" in msg and f"{soc0!r}" in msg and WINDOW in msg
    assert "heavy_tracked" in msg


def test_spec_window_follows_vehicle_overrides():
    # a wider window by override admits 0.85; the paper's window refuses it
    spec = RunSpec(soc0=0.85, vehicle_overrides={"battery.soc_max": 0.9})
    assert spec.soc0 == 0.85
    with pytest.raises(ConfigError, match="disagree"):
        spec_from_dict({"soc0": 0.4, "vehicle_overrides": {"battery.soc0": 0.45}})


def test_spec_file_with_soc0_outside_window_cli(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('strategy = "rule"\nsoc0 = 0.95\n')
    one_line_error(emt("simulate", "--spec", str(spec)), str(spec), "soc0", "0.95", WINDOW)


@pytest.mark.parametrize("args", [
    ("compare", "--soc0", "0.95"),
    ("simulate", "--strategy", "rule", "--soc0", "0.95"),
    ("crossval", "--soc0", "0.95", "--cycles", "us06_tracked"),
])
def test_cli_soc0_outside_window(args, tmp_path):
    # cwd tmp_path: a compare that wrongly ran would write results/ there, not in the checkout
    proc = emt(*args, cwd=tmp_path)
    one_line_error(proc, "soc0", "0.95", WINDOW)
    assert proc.stdout == "" and not (tmp_path / "results").exists()


def test_soc0_reaches_every_part_of_a_run(tmp_path):
    """soc0 = 0.4: the context's battery (so the DP, its final window and the charge value),
    the plant and the metrics all start at 0.4, and the fuel DP ends within 0.4 +- 0.01."""
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate

    spec = RunSpec(cycle=str(short_cycle(tmp_path, 60)), strategy="dp-fuel", soc0=0.4,
                   dp={"soc_points": 201})
    ctx = build_context(spec)
    assert ctx.soc0 == 0.4                      # exact: the value given, not recomputed
    m = simulate(spec, ctx=ctx).metrics
    assert m["soc_initial"] == 0.4
    # the DP's final window is SOC_0 +- 0.01 around the run's own SOC_0 (1e-9: float round-off)
    assert abs(m["soc_final"] - 0.4) <= 0.01 + 1e-9 and m["charge_sustaining"]
    # the charge correction uses the run's SOC_0: fuel_equiv = fuel + lambda (0.4 - soc_final)
    # and the marginal value of charge is the DP's at the run's SOC_0 (accounting.charge_value)
    from emtmpc.calibration.accounting import charge_value

    cv = charge_value(ctx)
    assert cv.soc0 == 0.4
    expected = m["fuel_g"] + cv.g_per_soc * (0.4 - m["soc_final"])
    assert abs(m["fuel_equiv_g"] - expected) <= 1e-9 * m["fuel_g"]   # same formula, round-off only


def test_horizon_longer_than_cycle_is_clipped_with_warning(tmp_path, caplog):
    """A 5-stage cycle under horizon 20: the run completes with the horizon clipped to 5 and a
    warning, never a traceback."""
    from emtmpc.sim.loop import simulate

    spec = RunSpec(cycle=str(short_cycle(tmp_path, 5)), strategy="mpc", horizon=20,
                   mpc={"terminal": "none"})
    with caplog.at_level(logging.WARNING, logger="emtmpc.sim.build"):
        res = simulate(spec)
    assert any("clipped to 5" in r.getMessage() for r in caplog.records)
    assert res.options["horizon"] == 5 and res.metrics["controller_errors"] == 0
    assert res.trace.soc.size == 5


def test_soc0_sweep_script_on_two_short_cycles(tmp_path):
    """benchmarks/soc0_sweep.py end to end on two 60-stage cycles (each trained on the other),
    at two SOC_0: every row at its own SOC_0, the figures consistent with each other."""
    import json

    from _util import short_cycle as _short

    a = _short(tmp_path, 60)
    b = tmp_path / "udds60.csv"
    from emtmpc.resources import resolve

    b.write_text("\n".join(resolve("cycles", "udds_tracked").read_text().splitlines()[:62]) + "\n")
    out = tmp_path / "out"
    pair = f"{a},{b}"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "soc0_sweep.py"), "--cycles", pair,
                           "--pool", pair, "--soc0", "0.4,0.6", "--out-dir", str(out)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "soc0.json").read_text())
    assert [(r["soc0"], Path(r["cycle"]).name) for r in doc["rows"]] == [
        (0.4, a.name), (0.4, b.name), (0.6, a.name), (0.6, b.name)]
    for r in doc["rows"]:
        other = b if Path(r["cycle"]) == a else a
        assert r["trained_on"] == [str(other)]            # leave-one-out within the pool
        assert r["dp"]["fuel_equiv_vs_dp_pct"] == 0.0      # the DP against itself, exactly
        for s in ("dp", "mpc", "ecms"):
            m = r[s]
            # delta_soc is relative to the run's own SOC_0 (1e-12: one float subtraction)
            assert abs(m["delta_soc"] - (m["soc_final"] - r["soc0"])) <= 1e-12
            assert m["charge_sustaining"] == (abs(m["delta_soc"]) <= 0.01 + 1e-9)
        assert r["dp"]["charge_sustaining"]                # the DP's final window SOC_0 +- 0.01
    assert doc["summary"]["all"]["n_runs"] == 4
    md = (out / "soc0.md").read_text()
    assert md.count(f"| `{a.stem}` |") == 2 and "| all | 4 |" in md


def test_soc0_sweep_script_refuses_soc0_outside_window(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "soc0_sweep.py"), "--soc0",
                           "0.5,0.9", "--out-dir", str(tmp_path)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and WINDOW in proc.stderr and "0.9" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not list(tmp_path.iterdir())
