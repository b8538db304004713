"""Drive-cycle loading, validation messages, stage demand, shipped cycles and `emt cycle`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from emtmpc.cli import main as cli_main
from emtmpc.config import PatternConfig, load_patterns, load_vehicle
from emtmpc.cycles import Cycle, load_cycle, make_stages
from emtmpc.errors import ConfigError, CycleError
from emtmpc.model.longitudinal import Longitudinal
from emtmpc.resources import shipped_names

HEADER = "t_s,speed_kmh,resistance_coeff,grade_pct,p_elec_kw"
GOOD_ROWS = ["0,0,0.05,0,40", "1,3.6,0.05,0,40", "2,7.2,0.05,1,50", "3,7.2,0.05,1,50"]

BODY = load_vehicle().vehicle
LON = Longitudinal.from_config(BODY)
PATTERNS = load_patterns()
LIMITS = {"max_accel_m_s2": BODY.max_accel_m_s2, "max_decel_m_s2": BODY.max_decel_m_s2,
              "max_speed_kmh": BODY.max_speed_kmh}


def write(tmp_path: Path, lines: list[str], name: str = "c.csv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def rejects(path: Path, *fragments: str, **kw) -> str:
    with pytest.raises(CycleError) as info:
        load_cycle(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg, "one line"
    assert str(path) in msg, "names the file"
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"
    return msg


# --- a valid file ------------------------------------------------------------------------------

def test_good_file_si_and_defaults(tmp_path):
    c = load_cycle(write(tmp_path, [HEADER, *GOOD_ROWS]))
    assert isinstance(c, Cycle)
    assert c.name == "c"
    assert c.dt == 1.0 and c.duration_s == 3.0  # exact: 1 - 0 and 3 - 0 are exact in binary
    # 3.6 km/h = 1 m/s; conversion is one multiplication, so a few ulps at most.
    np.testing.assert_allclose(c.speed_m_s, [0, 1, 2, 2], rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(c.p_elec_w, [40e3, 40e3, 50e3, 50e3], rtol=1e-15)
    assert not c.speed_m_s.flags.writeable


def test_optional_columns_default_to_zero(tmp_path):
    c = load_cycle(write(tmp_path, ["t_s,speed_kmh,resistance_coeff", "0,0,0.1", "1,1,0.1"]))
    assert np.all(c.grade_pct == 0.0) and np.all(c.p_elec_w == 0.0)  # exact: filled with zeros


def test_columns_in_any_order_and_blank_lines(tmp_path):
    c = load_cycle(write(tmp_path, ["p_elec_kw,speed_kmh,t_s,resistance_coeff", "10,0,0,0.1", "",
                                    "20,3.6,1,0.1", ""]))
    np.testing.assert_allclose(c.p_elec_w, [10e3, 20e3], rtol=1e-15)  # one multiplication
    np.testing.assert_allclose(c.t_s, [0, 1], rtol=0, atol=0)          # parsed integers, exact


def test_constant_non_unit_step(tmp_path):
    c = load_cycle(write(tmp_path, [HEADER, "0,0,0.1,0,0", "0.5,1,0.1,0,0", "1.0,2,0.1,0,0"]))
    assert c.dt == 0.5 and c.n_stages == 2  # 0.5 is exact in binary


# --- rejections: each names file, line/row, column, value and limit ----------------------------

def test_missing_column(tmp_path):
    rejects(write(tmp_path, ["t_s,speed_kmh", "0,0", "1,1"]), "line 1", "missing column",
            "'resistance_coeff'", "t_s,speed_kmh")


def test_unknown_column(tmp_path):
    rejects(write(tmp_path, [HEADER + ",slip", "0,0,0.1,0,0,1", "1,1,0.1,0,0,1"]), "line 1",
            "column 6", "unknown column 'slip'", "allowed columns")


def test_duplicate_column(tmp_path):
    rejects(write(tmp_path, ["t_s,speed_kmh,resistance_coeff,t_s", "0,0,0.1,0", "1,1,0.1,1"]),
            "duplicate column 't_s'")


def test_empty_file(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    rejects(p, "empty file", "expected header")


def test_header_only_and_single_row(tmp_path):
    rejects(write(tmp_path, [HEADER]), "0 data row(s)", "at least 2")
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0"], "one.csv"), "1 data row(s)", "at least 2")


def test_wrong_field_count(tmp_path):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,1,0.1"]), "line 3 (data row 2)",
            "3 field(s)", "header has 5")


def test_non_numeric_cell(tmp_path):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,fast,0.1,0,0"]), "line 3 (data row 2)",
            "column 'speed_kmh'", "'fast'", "not a number")


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "NaN"])
def test_non_finite_cell(tmp_path, bad):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", f"1,1,0.1,{bad},0"]), "line 3 (data row 2)",
            "column 'grade_pct'", repr(bad), "not finite")


def test_time_not_starting_at_zero(tmp_path):
    rejects(write(tmp_path, [HEADER, "1,0,0.1,0,0", "2,1,0.1,0,0"]), "line 2 (data row 1)",
            "column 't_s'", "value 1 s", "must be 0", "tolerance 1e-06 s")


@pytest.mark.parametrize("t2", ["1", "0.5"])
def test_time_not_increasing(tmp_path, t2):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,1,0.1,0,0", f"{t2},1,0.1,0,0"]),
            "line 4 (data row 3)", "column 't_s'", f"value {t2} s", "previous 1 s",
            "strictly increasing")


def test_non_constant_step(tmp_path):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,1,0.1,0,0", "2.5,1,0.1,0,0"]),
            "line 4 (data row 3)", "column 't_s'", "a non-uniform step of 1.5 s",
            "from t_s = 1 s (line 3) to 2.5 s", "1 s as in the first step", "tolerance 1e-06 s")


def test_gap_names_line_and_gap(tmp_path):
    """A day log's gap between two trips (t jumps 2 -> 600 s, blank line and all) is named as a
    gap: its length, the samples missing, both lines and both times."""
    rows = ["0,0,0.1,0,0", "1,1,0.1,0,0", "2,0,0.1,0,0", "", "600,0,0.1,0,0", "601,1,0.1,0,0"]
    rejects(write(tmp_path, [HEADER, *rows]), "line 6 (data row 4)", "column 't_s'",
            "a gap of 598 s (597 sample(s) of 1 s missing)", "from t_s = 2 s (line 4) to 600 s")


def test_first_step_non_uniform_named(tmp_path):
    """The truck schedule's raw shape: a first step of 69.5 s, then 1 s: the second step is the
    one that differs from the first, and it is not a whole number of first steps (not a gap)."""
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "69.5,1,0.1,0,0", "70.5,1,0.1,0,0"]),
            "line 4 (data row 3)", "a non-uniform step of 1 s", "from t_s = 69.5 s (line 3)",
            "69.5 s as in the first step")


def test_gap_cli_one_line_exit_2(tmp_path):
    """The CLI as a real process: one line on stderr naming file, line and gap; exit 2."""
    import subprocess
    import sys

    path = write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,1,0.1,0,0", "31428,0,0.1,0,0"])
    proc = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "cycle",
                           "show", str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and "line 4" in lines[0] and "a gap of 31427 s" in lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_step_jitter_within_tolerance_accepted(tmp_path):
    c = load_cycle(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1.0000004,1,0.1,0,0", "2,1,0.1,0,0"]))
    assert c.n_stages == 2


def test_negative_speed(tmp_path):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,-1,0.1,0,0"]), "line 3 (data row 2)",
            "column 'speed_kmh'", "value -1 km/h", ">= 0")


@pytest.mark.parametrize("f, shown", [("-0.01", "value -0.01"), ("0.6", "value 0.6")])
def test_resistance_coefficient_bounds(tmp_path, f, shown):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", f"1,1,{f},0,0"]), "line 3 (data row 2)",
            "column 'resistance_coeff'", shown, "[0, 0.5]")


def test_negative_electric_demand(tmp_path):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,1,0.1,0,-5"]), "line 3 (data row 2)",
            "column 'p_elec_kw'", "value -5 kW", ">= 0")


@pytest.mark.parametrize("g", ["61", "-60.5"])
def test_grade_bound(tmp_path, g):
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", f"1,1,0.1,{g},0"]), "line 3 (data row 2)",
            "column 'grade_pct'", f"value {g} %", "[-60, 60]")


def test_grade_at_limit_accepted(tmp_path):
    c = load_cycle(write(tmp_path, [HEADER, "0,0,0.1,60,0", "1,1,0.1,-60,0"]))
    assert c.grade_pct.max() == 60.0  # parsed literal, exact


def test_acceleration_above_vehicle_default_limit(tmp_path):
    # 0 -> 14.4 km/h in 1 s is 4 m/s^2, above the reference vehicle's 3 m/s^2 (the default).
    rejects(write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,14.4,0.1,0,0"]), "line 3 (data row 2)",
            "column 'speed_kmh'", "value 14.4 km/h", "acceleration of 4 m/s^2",
            f"max_accel_m_s2 = {BODY.max_accel_m_s2:g}", **LIMITS)


def test_acceleration_explicit_limit(tmp_path):
    p = write(tmp_path, [HEADER, "0,0,0.1,0,0", "1,7.2,0.1,0,0"])  # 2 m/s^2
    load_cycle(p)  # within the default 3 m/s^2
    rejects(p, "acceleration of 2 m/s^2", "max_accel_m_s2 = 1.5", max_accel_m_s2=1.5)


def test_deceleration_limit(tmp_path):
    # 36 -> 0 km/h in 1 s is 10 m/s^2, above the reference vehicle's 6 m/s^2.
    rejects(write(tmp_path, [HEADER, "0,36,0.1,0,0", "1,0,0.1,0,0"]), "line 3 (data row 2)",
            "column 'speed_kmh'", "deceleration of 10 m/s^2",
            f"max_decel_m_s2 = {BODY.max_decel_m_s2:g}", **LIMITS)


def test_speed_limit_only_when_given(tmp_path):
    p = write(tmp_path, [HEADER, "0,80,0.1,0,0", "1,80,0.1,0,0"])
    load_cycle(p)  # no max_speed_kmh: not checked
    rejects(p, "line 2 (data row 1)", "column 'speed_kmh'", "value 80 km/h", "1.05",
            "max_speed_kmh 72", "75.6 km/h", max_speed_kmh=72.0)


def test_missing_file_is_cycle_error(tmp_path):
    with pytest.raises(CycleError, match="no such file"):
        load_cycle(tmp_path / "nope.csv")


def test_not_utf8(tmp_path):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"t_s,speed_kmh,resistance_coeff\n0,\xff\xfe,0.1\n")
    rejects(p, "not a UTF-8 text file")


# --- stages and energy conservation ------------------------------------------------------------

def test_constant_speed_energy_closed_form(tmp_path):
    v, f, g, n = 10.0, 0.08, 2.0, 60
    rows = [f"{k},{v * 3.6},{f},{g},25" for k in range(n + 1)]
    st = make_stages(load_cycle(write(tmp_path, [HEADER, *rows])), LON, PATTERNS)
    assert st.n == n
    theta = math.atan(g / 100.0)
    force = (BODY.mass_kg * BODY.gravity_m_s2 * (f * math.cos(theta) + math.sin(theta))
             + 0.5 * BODY.air_density_kg_m3 * BODY.drag_coeff * BODY.frontal_area_m2 * v * v)
    v_read = v * 3.6 / 3.6  # the speed as stored (km/h literal converted back)
    distance = v_read * n * 1.0
    # rtol 1e-12: the same closed-form expression evaluated in a different order; 60 summands
    # of equal size accumulate at most ~1e-14 relative rounding.
    np.testing.assert_allclose(np.sum(st.p_d * st.dt), force * distance, rtol=1e-12)
    np.testing.assert_allclose(st.a, 0.0, atol=1e-12)  # constant speed: differences of equal floats
    np.testing.assert_allclose(st.p_c, 25e3, rtol=1e-15)  # zero-order hold of a constant


def test_accelerate_decelerate_inertial_energy_is_kinetic(tmp_path):
    speeds = np.concatenate([np.linspace(5.0, 50.0, 31), np.linspace(50.0, 12.0, 20)[1:]])
    rows = [f"{k},{float(s)!r},0.06,0,0" for k, s in enumerate(speeds)]
    cyc = load_cycle(write(tmp_path, [HEADER, *rows]))
    st = make_stages(cyc, LON, PATTERNS)
    inertial = st.p_d - LON.power(st.v, 0.0, st.f, st.grade_pct)  # P_d minus its a = 0 part
    v = cyc.speed_m_s
    m_eff = BODY.rotating_mass_factor * BODY.mass_kg
    # Independent reference: kinetic-energy change of the effective mass. rtol 1e-9: each stage
    # telescopes exactly in exact arithmetic; the subtraction of two ~MW powers leaves ~1e-13
    # relative rounding per stage, far below 1e-9.
    peak = int(np.argmax(v))
    np.testing.assert_allclose(np.sum(inertial[:peak]) * st.dt,
                               0.5 * m_eff * (v[peak] ** 2 - v[0] ** 2), rtol=1e-9)
    np.testing.assert_allclose(np.sum(inertial) * st.dt, 0.5 * m_eff * (v[-1] ** 2 - v[0] ** 2),
                               rtol=1e-9)


def test_stages_zero_order_hold_and_patterns(tmp_path):
    rows = ["0,30,0.1,1,10", "10,40,0.05,2,20", "20,64,0.03,3,30", "30,64,0.03,4,40"]
    st = make_stages(load_cycle(write(tmp_path, [HEADER, *rows])), LON, PATTERNS)
    np.testing.assert_allclose(st.p_c, [10e3, 20e3, 30e3], rtol=1e-15)  # row k, one multiplication
    np.testing.assert_array_equal(st.f, [0.1, 0.05, 0.03])              # row k, copied
    np.testing.assert_array_equal(st.grade_pct, [1, 2, 3])
    # Stage mean speeds 35, 52, 64 km/h: 35 is medium (boundary belongs to medium), 64 high.
    np.testing.assert_array_equal(st.pattern, [1, 1, 2])
    assert st.pattern.dtype == np.int8


# --- shipped cycles ----------------------------------------------------------------------------

SHIPPED = shipped_names("cycles")


def test_expected_cycles_are_shipped():
    assert {"reference", "udds_tracked", "hwfet_tracked", "us06_tracked", "nrel13_tracked",
            "hhddt_cruise_tracked", "tsdc42648_tracked", "cmap4107032_tracked",
            "cmap4109114_tracked", "cmap4112082_tracked"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_cycle_valid_and_feasible(name):
    cyc = load_cycle(name, **LIMITS)
    st = make_stages(cyc, LON, PATTERNS)
    # Hard feasibility bounds of the vehicle (task brief); the generators aim 5 % below.
    assert np.max(np.abs(st.force)) <= 110e3
    assert np.max(st.p_d) <= 650e3
    assert np.max(st.p_d + st.p_c) <= 800e3
    # Scaled traces: accelerations power-limited, well inside the vehicle's 3 m/s^2; braking as
    # recorded (scaled) up to the 105 kN force margin, 105 kN / 55 t + f g < 3 m/s^2 (f <= 0.1).
    assert np.max(st.a) <= 1.6 and -np.min(st.a) <= 3.0
    assert cyc.speed_m_s[0] == 0.0 and cyc.speed_m_s[-1] == 0.0  # start and end at rest, exact


def test_reference_cycle_character():
    cyc = load_cycle("reference", **LIMITS)
    st = make_stages(cyc, LON, PATTERNS)
    assert st.n == 1486 and cyc.dt == 1.0  # the paper's N = 1486 one-second stages (exact)
    share = [float(np.mean(st.pattern == i)) for i in range(3)]
    # Mostly low and medium, little high (paper §6.2); shares by construction ~59/31/10 %.
    assert 0.45 <= share[0] <= 0.70 and 0.20 <= share[1] <= 0.40 and 0.05 <= share[2] <= 0.15
    energy_kwh = (np.maximum(st.p_d, 0).sum() + st.p_c.sum()) * st.dt / 3.6e6
    assert 195.0 <= energy_kwh <= 260.0  # sized for tens of litres of fuel (README)
    # The five conditions exist: stops, heavy loads, recoverable braking of 0.5-1.5 m/s^2.
    assert np.sum(st.v == 0.0) >= 60
    assert st.p_c.max() >= 200e3 and np.all(st.p_c >= 25e3)
    braking = (st.a < -0.5) & (st.v * 3.6 > 30)
    assert np.sum(braking) >= 20 and -st.a.min() <= 1.5
    f = st.f[st.pattern == 0]
    assert f[st.v[st.pattern == 0] > 1].max() <= 0.14 + 1e-12  # off-road f capped at 0.14


def test_reference_generator_is_deterministic(tmp_path):
    import subprocess
    import sys
    script = Path(__file__).resolve().parent.parent / "configs" / "cycles" / "make_reference.py"
    out = tmp_path / "ref.csv"
    subprocess.run([sys.executable, str(script), "--out", str(out)], check=True,
                   capture_output=True, timeout=120)
    shipped = Path(load_cycle("reference").path).read_bytes()
    assert out.read_bytes() == shipped  # same seed, same bytes


# --- CLI ---------------------------------------------------------------------------------------

def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        cli_main(args)
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def test_cli_show_reference_json(capsys):
    code, out, err = run_cli(["cycle", "show", "reference", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert data["duration_s"] == 1486  # exact: t_s of the last row is the integer 1486
    assert data["n_stages"] == 1486
    shares = [data["patterns"][p]["time_share"] for p in ("low", "medium", "high")]
    # 1e-9: the three shares are counts / n of a partition of the stages; they sum to 1 up to
    # rounding of three divisions (~1e-16).
    assert abs(sum(shares) - 1.0) <= 1e-9
    for key in ("name", "distance_km", "speed_mean_kmh", "speed_max_kmh", "p_elec_mean_kw"):
        assert key in data
    for p in data["patterns"].values():
        assert set(p) >= {"time_share", "time_s", "traction_energy_kwh", "braking_energy_kwh"}
    # The per-pattern traction energies partition the total: 1e-9 relative for float sums.
    total = sum(p["traction_energy_kwh"] for p in data["patterns"].values())
    assert math.isclose(total, data["traction_energy_kwh"], rel_tol=1e-9)
    # Mean speed is distance over time: an independent division, rel 1e-12.
    assert math.isclose(data["speed_mean_kmh"], data["distance_km"] / 1486 * 3600, rel_tol=1e-12)


def test_cli_show_human_table(capsys):
    code, out, _ = run_cli(["cycle", "show", "hwfet_tracked"], capsys)
    assert code == 0 and "medium" in out and "distance" in out
    # a shipped cycle is titled by its name, not by where the package is installed
    assert "cycle hwfet_tracked" in out and "configs" not in out and ".csv" not in out


def test_cli_list(capsys):
    code, out, _ = run_cli(["cycle", "list", "--json"], capsys)
    assert code == 0
    assert {r["name"] for r in json.loads(out)} >= {"reference", "udds_tracked"}


@pytest.mark.parametrize("lines", [
    ["t_s,speed_kmh", "0,0", "1,1"],
    [HEADER, "0,0,0.1,0,0", "1,abc,0.1,0,0"],
    [HEADER, "0,0,0.1,0,0", "1,100,0.1,0,0"],  # 100 km/h in 1 s: acceleration, and above top speed
])
def test_cli_bad_file_one_line_exit_2(tmp_path, capsys, lines):
    p = write(tmp_path, lines)
    code, out, err = run_cli(["cycle", "show", str(p), "--json"], capsys)
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err and str(p) in err


def test_cli_unknown_name_exit_2(capsys):
    code, _, err = run_cli(["cycle", "show", "no_such_cycle"], capsys)
    assert code == 2 and err.count("\n") == 1 and "no_such_cycle" in err


def test_pattern_config_is_used(tmp_path):
    rows = ["0,40,0.05,0,0", "1,40,0.05,0,0"]
    st = make_stages(load_cycle(write(tmp_path, [HEADER, *rows])), LON,
                     PatternConfig(low_max_kmh=45.0, medium_max_kmh=60.0))
    assert st.pattern.tolist() == [0]


# --- the adaptation of public traces (configs/cycles/adapt_public.py) ---------------------------

def _adapt_module():
    import importlib.util
    import sys

    folder = Path(__file__).resolve().parent.parent / "configs" / "cycles"
    sys.path.insert(0, str(folder))           # the script imports make_reference from its folder
    try:
        spec = importlib.util.spec_from_file_location("adapt_public", folder / "adapt_public.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(folder))
    return mod


def test_join_day_keeps_short_stops_caps_parking_bridges_dropouts():
    mod = _adapt_module()
    cap = mod.IDLE_CAP_S
    # trip 1 (t 0..3), a 30 s wait at rest, trip 2 (33..35), a 5000 s parking, trip 3 with a
    # 4 s GPS dropout while moving at 10 -> 6 m/s
    sec = np.array([0, 1, 2, 3, 33, 34, 35, 5035, 5036, 5037, 5041, 5042, 5043], dtype=float)
    v = np.array([0, 5, 5, 0, 0, 4, 0, 0, 8, 10, 6, 3, 0], dtype=float)
    t, speed, gaps = mod.join_day(sec, v)
    # shipped length counted by hand: 12 steps of which 3 are gaps (30 kept, 5000 -> cap, 4)
    assert t[-1] == (12 - 3) + 30 + cap + 4
    np.testing.assert_array_equal(np.diff(t), 1.0)   # exact: an arange of whole seconds
    assert [g[2] for g in gaps] == ["stop kept", "stop capped", "bridged"]
    i = int(np.flatnonzero(speed == 10)[0])
    # the dropout bridged linearly: 10, 9, 8, 7, 6 m/s (exact in binary for these values)
    np.testing.assert_array_equal(speed[i:i + 5], [10, 9, 8, 7, 6])
    assert np.all(speed[4:4 + 30] == 0.0) and speed.size == t.size


def test_resample_non_uniform_trace(tmp_path):
    mod = _adapt_module()
    p = tmp_path / "h.csv"
    p.write_text("\ufeffcycSecs,cycMps,cycGrade,cycRoadType\n0,0,0,0\n69.5,1.39,0,0\n70.5,2.39,0,0\n"
                 "71.5,0,0,0\n")
    t, v, g = mod.read_fastsim_resampled(p)
    np.testing.assert_array_equal(t, np.arange(72.0))
    # linear interpolation, independently: 69 s is 69/69.5 of the way to 1.39; 70 s halfway
    # between 1.39 and 2.39 (1e-12: a few float operations)
    assert abs(v[69] - 1.39 * 69 / 69.5) <= 1e-12 and abs(v[70] - 1.89) <= 1e-12
    assert np.all(g == 0.0)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_cycle_length_fits_a_ci_dp(name):
    """Every shipped cycle is at most 3600 stages: the DP costs up to 15-25 ms per stage here
    under heavy load, so one DP stays within about 1.5 min (configs/cycles/README.md)."""
    assert load_cycle(name).n_stages <= 3600


def test_probe_cycles_are_the_segment_tables_adapted_like_the_shipped_cycles(tmp_path):
    """benchmarks/probe_cycles.py: each probe is its segment table (duration = the sum of the
    segments' durations, counted here; the speed a linear ramp between segment ends) run through
    the shipped cycles' adaptation (top speed scaled to 92 % of the vehicle's, then the vehicle's
    limits), and loads as a cycle under those limits."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "probe_cycles.py"
    spec = importlib.util.spec_from_file_location("probe_cycles", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    t, v, g = mod.trace([(2, 10.0), (3, 10.0), (1, 0.0)])
    np.testing.assert_allclose(v * 3.6, [0, 5, 10, 10, 10, 10, 0], atol=1e-12)   # ramps, by hand
    np.testing.assert_array_equal(t, np.arange(7.0))                              # 1 Hz from 0
    np.testing.assert_array_equal(g, 0.0)                                         # flat by default
    # a square wave from t = 2 s, period 4 s, 3 %: up at 2 and 3, down at 4 and 5, up at 6
    _, _, g = mod.trace([(2, 10.0), (3, 10.0), (1, 0.0)], (2.0, 4.0, 0.03))
    np.testing.assert_array_equal(g, [0, 0, 0.03, 0.03, -0.03, -0.03, 0.03])
    paths = mod.write(tmp_path)
    assert [p.name for p in paths] == ["probe_modal_tracked.csv", "probe_cruise_tracked.csv",
                                       "probe_stopgo_tracked.csv", "probe_bus_tracked.csv",
                                       "probe_hill_tracked.csv"]
    body = BODY
    hill = load_cycle(paths[-1], max_accel_m_s2=body.max_accel_m_s2)
    assert set(np.round(hill.grade_pct, 6)) == {-3.0, 0.0, 3.0}       # flat, then the table's road
    for p, (segments, _, _) in zip(paths, mod.PROBES.values(), strict=True):
        cyc = load_cycle(p, max_accel_m_s2=body.max_accel_m_s2)
        assert cyc.n_stages == sum(d for d, _ in segments)          # 1180 / 1100 / 1290 / 2370 / 1920 s
        # the top speed: 92 % of the vehicle's where the limits leave the peak alone, below it
        # where they cap the climb to it (the stop-and-go blocks are too short to reach it);
        # 0.5e-3 km/h: the CSV's 3 decimals
        assert cyc.speed_kmh.max() <= 0.92 * body.max_speed_kmh + 5e-4


def _fastsim_like(folder: Path) -> None:
    """A folder laid out as FASTSim's cycles folder: the three standard files (400 s each, a
    ramp to 20 m/s and back; wmtc with an empty grade in its second half, as the real file), a
    long-haul day and four day-log vehicles."""
    v = np.concatenate([np.linspace(0, 20, 101), np.full(199, 20.0), np.linspace(20, 0, 101)])
    for name in ("wltc_3b.csv", "wmtc_all.csv", "ftpmc1b.csv"):
        rows = [f"{t},{x:.4f},{'' if name == 'wmtc_all.csv' and t >= 200 else 0},0" for t, x in enumerate(v)]
        (folder / name).write_text("\ufeffcycSecs,cycMps,cycGrade,cycRoadType\n" + "\n".join(rows) + "\n")

    def day(vehicle: str, date: str, n: int) -> None:
        d = folder / "cmap_subset" / vehicle
        d.mkdir(parents=True, exist_ok=True)
        mph = 20 * np.sin(np.pi * np.arange(n) / (n - 1))
        rows = [f"2007-01-01 10:00:00,{t},1,{x:.3f},0.0" for t, x in enumerate(mph)]
        (d / f"{date}.csv").write_text("timestamp,cycle_sec,timestep,speed_mph,accel_meters_ps\n"
                                       + "\n".join(rows) + "\n")
        (d / "trips.csv").write_text("not,a,day\n")

    # a long-haul day: hour 0 driving, hour 1 parked, hour 2 driving up a 2 % grade, then 100 s
    n = 3 * 3600 + 100
    t = np.arange(n)
    drive = np.clip(np.minimum(t % 3600, 3600 - t % 3600) / 60.0, 0.0, 1.0) * 20.0   # ramps, 20 m/s
    speed = np.where((t // 3600) == 1, 0.0, drive)
    slope = np.where((t // 3600) == 2, 0.02, 0.0)
    rows = [f"{i},{x:.4f},{g},0" for i, x, g in zip(t, speed, slope, strict=True)]
    (folder / "longHaulDriveCycle.csv").write_text("cycSecs,cycMps,cycGrade,cycRoadType\n" + "\n".join(rows) + "\n")

    day("4107032_1", "2007-05-21", 400)       # a shipped vehicle's first day: not taken
    day("4000001_1", "2007-01-01", 400)       # taken: its first day only
    day("4000001_1", "2007-01-02", 400)
    day("4000002_2", "2007-01-01", 100)       # 99 stages: too short, left out


def test_unseen_cycles_take_every_whole_cycle_not_shipped_by_rule(tmp_path):
    """benchmarks/unseen_cycles.py: the three standard files, the first day of every day-log
    vehicle not shipped with 300..3600 stages and every long-haul hour in which the truck moves,
    adapted like the shipped cycles; an empty grade is flat; a folder that is not FASTSim's, or a
    malformed file in it, is one error naming it."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "unseen_cycles.py"
    spec = importlib.util.spec_from_file_location("unseen_cycles", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    src = tmp_path / "checkout" / "python" / "fastsim" / "resources" / "cycles"
    src.mkdir(parents=True)
    _fastsim_like(src)
    paths = mod.write(tmp_path / "checkout", tmp_path / "out")     # a checkout: its folder found
    assert [p.name for p in paths] == ["wltc3b_tracked.csv", "wmtc_tracked.csv", "ftpmc1b_tracked.csv",
                                       "cmap40000011_tracked.csv", "longhaul_h00_tracked.csv",
                                       "longhaul_h02_tracked.csv"]      # the parked hour and the tail left out
    for p in paths:
        cyc = load_cycle(p, max_accel_m_s2=BODY.max_accel_m_s2)
        # 401 and 400 samples at 1 Hz; a long-haul hour 3600 stages
        assert cyc.n_stages == (3600 if p.name.startswith("longhaul") else 400 if p.name != "cmap40000011_tracked.csv"
                                else 399)
        # flat, the empty grades too; the third hour's 2 % grade kept, in percent, on every row a
        # stage uses (the last row only ends the last stage: it is the next hour's first)
        assert np.all(cyc.grade_pct[:-1] == (2.0 if p.name == "longhaul_h02_tracked.csv" else 0.0))
        # the top speed scaled to 92 % of the vehicle's (the CSV's 3 decimals)
        assert abs(cyc.speed_kmh.max() - 0.92 * BODY.max_speed_kmh) <= 5e-4
    with pytest.raises(ConfigError, match="not a FASTSim checkout"):
        mod.write(tmp_path / "out", tmp_path / "out2")
    bad = src / "wltc_3b.csv"                     # a row that is no number: one error naming the file
    bad.write_text(bad.read_text().replace("\n3,", "\nthree,", 1))
    with pytest.raises(ConfigError, match=r"wltc_3b\.csv: cannot be adapted: ValueError"):
        mod.write(tmp_path / "checkout", tmp_path / "out3")
