"""The SOC accounting (emtmpc.calibration.accounting) against independent references: the DP's own fuel
difference between two final-SOC targets through the closed loop, closed forms, and the
engine's fuel model written out."""

import json

import numpy as np
import pytest

from dp_offline import DPSettings, build_problem, solve
from emtmpc.calibration import accounting
from emtmpc.calibration.accounting import (
    ChargeValue,
    best_bsfc_g_per_kwh,
    charge_sustaining,
    corrected,
    fuel_equiv_g,
    json_cache,
    lossless_floor_g,
    value_from_solution,
)
from emtmpc.errors import ConfigError


@pytest.fixture(scope="module")
def us06():
    from emtmpc.context import make_context
    ctx = make_context("us06_tracked")
    sol = solve(build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective,
                              DPSettings(mode="fuel")))
    return ctx, sol


def _fuel_to_target(ctx, offset):
    """Fuel [g] and final SOC of the fuel-mode DP forced into a narrow window SOC_0 + offset
    ± 0.001, replayed through the closed loop (the plant, not the DP's value function)."""
    from emtmpc.control.replay import DPReplay
    from emtmpc.sim.loop import run_on_context
    s = DPSettings(mode="fuel", final_offset=offset, final_window=0.001)
    sol = solve(build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, s))
    m = run_on_context(ctx, DPReplay(sol)).metrics
    return m["fuel_g"], m["soc_final"]


def test_charge_value_equals_the_dps_fuel_difference_between_two_final_soc_targets(us06):
    """lambda = -dV*/dSOC at stage 0 (one solve) against the secant of the optimal fuel over
    the final-SOC target: (fuel(SOC_0 + 0.01) - fuel(SOC_0 - 0.01)) / (SOC difference actually
    reached), two more DP solves rolled out through the plant. Measured: 12305 against 12329 g
    per unit SOC (0.2 %). Tolerance 1 %: V*_fuel(0, .) changes its slope by 1.3 % over
    SOC_0 -0.05..+0.05 on this cycle, so a secant over 0.02 and a central difference over 0.02
    at the other end of the horizon agree to ~0.5 %, plus grid interpolation."""
    ctx, sol = us06
    lam = value_from_solution(sol)
    f_lo, s_lo = _fuel_to_target(ctx, -0.01)
    f_hi, s_hi = _fuel_to_target(ctx, +0.01)
    assert abs(s_hi - s_lo - 0.02) < 0.003           # the narrow windows were reached
    secant = (f_hi - f_lo) / (s_hi - s_lo)
    assert lam == pytest.approx(secant, rel=0.01)
    # a physically meaningful value: between the engine's best BSFC per kWh of OCV energy and
    # twice it (charge costs fuel through at least two conversions, never less than the best BSFC
    # times the path efficiency)
    bat = ctx.model.battery
    g_per_kwh = lam / (bat.capacity_as * float(bat.v_oc(bat.soc0)) / 3.6e6)
    assert 0.9 * best_bsfc_g_per_kwh(ctx.model.engine) < g_per_kwh < 2 * best_bsfc_g_per_kwh(ctx.model.engine)


def test_corrected_fuel_makes_the_dp_targets_equal(us06):
    """The correction's purpose: two optimal runs that differ only by their final SOC have the
    same corrected fuel. The DP forced to end at SOC_0 + 0.02 and at SOC_0 - 0.02: corrected
    fuels agree within 0.1 % (raw fuels differ by ~1.8 %), the nonlinearity of V* over 0.04."""
    ctx, sol = us06
    lam = value_from_solution(sol)
    runs = [_fuel_to_target(ctx, off) for off in (-0.02, 0.02)]
    raw = [f for f, _ in runs]
    eq = [fuel_equiv_g(f, ctx.soc0, s, lam) for f, s in runs]
    assert abs(raw[1] - raw[0]) > 0.01 * raw[0]
    assert eq[0] == pytest.approx(eq[1], rel=1e-3)


def test_closed_forms_and_flags():
    assert fuel_equiv_g(1000.0, 0.5, 0.49, 12000.0) == pytest.approx(1120.0, rel=1e-15)
    assert fuel_equiv_g(1000.0, 0.5, 0.55, 12000.0) == pytest.approx(400.0, rel=1e-15)
    assert charge_sustaining(0.5, 0.51) and charge_sustaining(0.5, 0.49)
    assert not charge_sustaining(0.5, 0.5101) and not charge_sustaining(0.5, 0.4899)
    cv = ChargeValue(g_per_soc=12000.0, g_per_kwh=204.0, cycle="x", soc0=0.5)
    out = corrected(1000.0, 0.5, 0.52, cv)
    assert out["charge_sustaining"] is False
    assert out["delta_soc"] == pytest.approx(0.02, abs=1e-15)
    assert out["fuel_equiv_g"] == pytest.approx(760.0, rel=1e-15)
    assert out["charge_value_g_per_kwh"] == 204.0
    assert json.dumps(out)            # JSON-ready


def test_value_needs_the_fuel_mode_dp(us06):
    _ctx, _ = us06
    from types import SimpleNamespace
    fake = SimpleNamespace(problem=SimpleNamespace(settings=DPSettings(mode="multi")))
    with pytest.raises(ConfigError, match="mode 'fuel'"):
        value_from_solution(fake)


def test_best_bsfc_and_lossless_floor(us06):
    """Best BSFC against the Willans model written out from the vehicle file on a dense
    full-load scan (fuel is linear in torque, so the minimum is at full load): 1e-4 relative,
    the scan resolution. The floor is below the fuel-optimal DP's fuel (a bound that holds)."""
    from emtmpc.config import load_vehicle
    from emtmpc.units import rpm_to_rad_s
    ctx, sol = us06
    e = load_vehicle().engine
    w = rpm_to_rad_s(np.linspace(e.n_idle_rpm, e.n_max_rpm, 20001))
    t = np.interp(w, rpm_to_rad_s(np.array(e.full_load_speed_rpm)), e.full_load_torque_nm)
    x = (w - rpm_to_rad_s(e.willans_n_opt_rpm)) / rpm_to_rad_s(e.willans_n_opt_rpm)
    p_fuel = (t * w + e.friction_c1_w_per_rad_s * w + e.friction_c2_w_per_rad_s2 * w ** 2) / (
        e.willans_e_max - e.willans_e_quad * x ** 2)
    bsfc = p_fuel / (e.fuel_lhv_mj_kg * 1e3) / (t * w) * 3.6e6
    assert best_bsfc_g_per_kwh(ctx.model.engine) == pytest.approx(bsfc.min(), rel=1e-4)
    floor = lossless_floor_g(ctx)
    dp_fuel = float(sol.value[0][np.searchsorted(sol.problem.soc_grid, ctx.soc0)] * sol.problem.j1max)
    assert 0.5 * dp_fuel < floor < dp_fuel


def test_json_cache_reuses_and_refuses(tmp_path, monkeypatch):
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(tmp_path))
    calls = []

    def compute():
        calls.append(1)
        return {"x": 1.5}

    assert json_cache("t", {"a": 1}, compute) == {"x": 1.5}
    assert json_cache("t", {"a": 1}, compute) == {"x": 1.5}
    assert len(calls) == 1
    json_cache("t", {"a": 2}, compute)                 # another key: computed
    assert len(calls) == 2
    # a file whose stored key does not match (hand-edited, collision) is recomputed
    (path,) = [p for p in (tmp_path / "t").glob("*.json") if json.loads(p.read_text())["key"] == {"a": 1}]
    doc = json.loads(path.read_text())
    doc["key"] = {"a": 99}
    path.write_text(json.dumps(doc))
    json_cache("t", {"a": 1}, compute)
    assert len(calls) == 3


def test_charge_value_is_cached_on_disk(us06, tmp_path, monkeypatch):
    """The second call for the same cycle, vehicle and settings does not solve the DP."""
    import dp_offline
    ctx, sol = us06
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(dp_offline, "run", lambda *a, **k: sol)
    first = accounting.charge_value(ctx)

    def boom(*a, **k):
        raise AssertionError("the DP was solved again")

    monkeypatch.setattr(dp_offline, "run", boom)
    again = accounting.charge_value(ctx)
    assert again == first and first.g_per_soc == value_from_solution(sol)
    # g/kWh of OCV energy at SOC_0 (closed form from the battery figures of docs/model.md §3.3)
    bat = ctx.model.battery
    assert first.g_per_kwh == pytest.approx(first.g_per_soc / (88 * 668.0 / 1000), rel=1e-12)
    assert bat.capacity_ah == 88 and float(bat.v_oc(bat.soc0)) == 668.0
