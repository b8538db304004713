"""The EMT model against independent references: power balances (1)/(2), Willis kinematics,
eq (11), and the paper's anchor figures."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emtmpc.config import load_vehicle
from emtmpc.model import EMTModel
from emtmpc.model.emt import BATT_CHARGE, SOC_WINDOW
from emtmpc.units import rpm_to_rad_s

CFG = load_vehicle()
M = EMTModel.from_config(CFG)


def _point(v_kmh, f, a, p_c_kw, soc, n_e_rpm, u):
    v = v_kmh / 3.6
    force = M.longitudinal.force(v, a, f)
    w_e = rpm_to_rad_s(n_e_rpm)
    return M.evaluate(v, force, p_c_kw * 1e3, soc, w_e, u * M.engine.t_max(w_e))


points = st.tuples(st.floats(0.5, 70), st.floats(0.02, 0.14), st.floats(-1.5, 1.5),
                   st.floats(0, 220), st.floats(0.32, 0.78), st.floats(800, 4400), st.floats(0, 1))


@settings(max_examples=300, deadline=None)
@given(points)
def test_power_balances_hold_at_random_points(p):
    op = _point(*p)
    # Balance identities hold at every evaluated point, feasible or not (the infeasible ones are
    # still evaluated consistently); 1e-9 relative: float64 round-off of sums of ~10 terms of
    # up to ~1 MW.
    scale = max(abs(float(op.p_e)), abs(float(op.p_s)), abs(float(op.p_d)), 1e3)
    # eq (1): P_S + P_c + P_l + P_A eta_A^-sgn(P_A) + P_B eta_B^-sgn(P_B) = 0, with eta
    # computed by Machine.efficiency (independently of p_elec)
    def el(machine, w, t, p):
        if abs(p) < 1e-3:          # eta is undefined at zero mechanical power: P_el = loss
            return float(machine.loss(w, t)) + p
        eta = machine.efficiency(w, t)
        return p / eta if p > 0 else p * eta
    lhs1 = op.p_s + op.p_c + op.p_l + el(M.machine_a, op.w_a, op.t_a, float(op.p_a)) \
        + el(M.machine_b, op.w_b, op.t_b, float(op.p_b))
    assert abs(float(lhs1)) <= 1e-9 * scale
    # eq (2): P_e eta_e (engine brake power) = P_d + P_c + P' + P_S
    assert abs(float(op.p_e - (op.p_d + op.p_c + op.p_loss + op.p_s))) <= 1e-9 * scale
    # losses are losses
    assert float(op.p_loss) >= -1e-9 * scale


@settings(max_examples=200, deadline=None)
@given(points)
def test_willis_and_torque_balance(p):
    op = _point(*p)
    k, ie = M.planetary.k, M.planetary.i_e
    w_c = op.w_e / ie
    # Willis: (1+k) w_c = w_s + k w_r  (machine A on the sun, ring = output shaft)
    assert math.isclose((1 + k) * w_c, op.w_a + k * op.w_out, rel_tol=1e-12, abs_tol=1e-9)
    # Ideal planetary transmits power without loss: P_carrier + P_sun = P_ring (delivered)
    p_ring = k * ie * op.t_e / (1 + k) * op.w_out
    assert math.isclose(op.p_e + op.p_a, p_ring, rel_tol=1e-9, abs_tol=1e-6)
    # Output torque balance: ring + B + brake = delivered output torque
    assert math.isclose(k * ie * op.t_e / (1 + k) + op.t_b + op.t_brake, op.t_out, rel_tol=1e-9, abs_tol=1e-6)


def test_engine_speed_is_free_of_vehicle_speed():
    # At a fixed vehicle speed any engine speed in range is kinematically admissible (input split)
    v = 30 / 3.6
    force = M.longitudinal.force(v, 0.0, 0.05)
    n = np.linspace(2700, 4200, 7)
    op = M.evaluate(v, force, 50e3, 0.5, rpm_to_rad_s(n), 1500.0)
    assert np.all(op.mask & ~(BATT_CHARGE | SOC_WINDOW) == 0), op.mask


@settings(max_examples=200, deadline=None)
@given(st.floats(-220e3, 220e3), st.floats(0.3, 0.8))
def test_dsoc_equals_eq11_and_closed_form_current(p_s, soc):
    bat = M.battery
    v, r, c = float(bat.v_oc(soc)), float(bat.r(soc)), bat.capacity_ah
    eq11 = (math.sqrt(v * v + 4 * p_s * r) - v) / (7200 * c * r)
    assert math.isclose(float(bat.dsoc(p_s, soc, 1.0)), eq11, rel_tol=1e-9, abs_tol=1e-15)
    # the current satisfies the terminal power equation V_oc I + R I^2 = P_S
    i = float(bat.current(p_s, soc))
    assert math.isclose(v * i + r * i * i, p_s, rel_tol=1e-9, abs_tol=1e-6)


def test_paper_anchor_figures():
    e, bat = M.engine, M.battery
    w = np.linspace(e.w_min, e.w_max, 2001)
    # fuel_max = 72 g/s on the external characteristic (paper §4.3); 1 % tolerance: the
    # Willans calibration in docs/model.md matched it to 0.05 g/s at the rated point.
    assert math.isclose(float(e.fuel_rate(w, e.t_max(w)).max()), 72.0, rel_tol=0.01)
    # dSOC_max ~ 0.001 per second at P_Smax = 220 kW through eq (11) at SOC_0 (paper §4.3);
    # 12 %: charge and discharge differ by the I^2 R term (0.00099 vs 0.00110).
    for p in (220e3, -220e3):
        assert abs(abs(float(bat.dsoc(p, bat.soc0))) - 0.001) <= 0.12 * 0.001
    assert float(bat.p_dis_max(0.5)) == pytest.approx(220e3, rel=1e-12)
    # the engine speed range covers the rule-based band 2700-4200 rpm (paper §6.2)
    assert e.w_min <= rpm_to_rad_s(2700) and e.w_max >= rpm_to_rad_s(4200)


def test_broadcasting_matches_scalar_calls():
    v = np.array([2.0, 10.0, 18.0])[:, None]
    force = M.longitudinal.force(v, 0.2, 0.06)
    w_e = rpm_to_rad_s(np.array([1000.0, 2500.0, 4000.0]))[None, :]
    grid = M.evaluate(v, force, 60e3, 0.55, w_e, 1200.0)
    for i in range(3):
        for j in range(3):
            one = M.evaluate(float(v[i, 0]), float(force[i, 0]), 60e3, 0.55, float(w_e[0, j]), 1200.0)
            assert one.fuel_rate == pytest.approx(grid.fuel_rate[i, j], rel=1e-14)
            assert one.p_s == pytest.approx(grid.p_s[i, j], rel=1e-12, abs=1e-9)
            assert int(one.mask) == int(grid.mask[i, j])


def test_demand_beyond_capability_is_shortfall_not_error():
    # 150 kN at 20 km/h is beyond the powertrain: evaluated at maximum delivery
    v = 20 / 3.6
    w_e = rpm_to_rad_s(3000)
    op = M.evaluate(v, 150e3, 0.0, 0.6, w_e, M.engine.t_max(w_e))
    assert float(op.shortfall) > 0
    assert np.isfinite(op.p_s) and np.isfinite(op.fuel_rate)
    # delivered + shortfall = demand (definition), delivered below demand
    assert float(op.p_d + op.shortfall) == pytest.approx(150e3 * v, rel=1e-12)


def test_regeneration_respects_charge_limit_and_brake_takes_rest():
    v = 50 / 3.6
    force = M.longitudinal.force(v, -2.0, 0.03)   # hard braking, ~1 MW
    op = M.evaluate(v, force, 20e3, 0.5, M.engine.w_min, 0.0)
    assert float(op.p_s) <= M.battery.p_ch_max * (1 + 1e-9)
    assert float(op.p_brake) > 0
    assert float(op.shortfall) == 0.0


@pytest.mark.parametrize("soc,dt", [(0.7995, 1.0), (0.79, 20.0), (0.79, 1.0), (0.8, 1.0)])
def test_braking_beyond_what_the_battery_may_take_goes_to_the_friction_brake(soc, dt):
    """Hard braking (40 -> 30 km/h in 1 s, -1.44 MW) near the top of the SOC window. Before the
    fix every decision was SOC_WINDOW-infeasible at 0.7995 (docs/model.md §6); now B recovers
    only what brings SOC to soc_max (or the 220 kW charge limit, whichever binds first: at 0.79
    over 1 s the power limit, over 20 s the window) and the friction brake takes the rest."""
    from emtmpc.model.emt import decision_grid
    bat = M.battery
    v, a = 35 / 3.6, -10 / 3.6
    force = M.longitudinal.force(v, a, 0.05)
    w_e, _, t_e = decision_grid(M, 37, 34)
    op = M.evaluate(v, force, 20e3, soc, w_e, t_e, dt)
    ok = op.mask == 0
    # idle-like decisions (engine torque small: A hardly generates) must be feasible
    assert np.count_nonzero(ok) > 0.5 * ok.size
    assert np.all(op.mask[t_e == 0.0] == 0)
    # the SOC after the stage, from eq (11) written out here (not Battery.dsoc): inside the
    # window; 1e-12 is the model's own window tolerance
    v_oc = np.interp(soc, CFG.battery.ocv_soc, CFG.battery.ocv_v)
    r = np.interp(soc, CFG.battery.r_soc, CFG.battery.r_internal_ohm)
    ps = op.p_s[ok]
    soc1 = soc + (np.sqrt(v_oc ** 2 + 4 * ps * r) - v_oc) / (2 * r) * dt / (3600 * CFG.battery.capacity_ah)
    assert np.all(soc1 <= bat.soc_max + 1e-12)
    # what the battery may take: the closed form of the current that ends the stage at soc_max,
    # I = (0.8 - SOC) C / dt, at P = V_oc I + R I^2, or 220 kW
    i_cap = (bat.soc_max - soc) * 3600 * CFG.battery.capacity_ah / dt
    p_cap = min(CFG.battery.p_charge_max_kw * 1e3, v_oc * i_cap + r * i_cap ** 2)
    # no feasible decision charges more; every one whose machine B regenerates below its envelope
    # while the brake works (B was held back) charges exactly that much (1e-9 relative: the
    # root of torque_for_p_elec in float64; 1e-6 W absolute at p_cap = 0)
    assert np.all(op.p_s[ok] <= p_cap * (1 + 1e-9) + 1e-6)
    held = ok & (op.t_b < 0) & (np.abs(op.t_b) < M.machine_b.t_envelope(op.w_b) * (1 - 1e-9))
    assert np.count_nonzero(held) > 0.3 * ok.size
    np.testing.assert_allclose(op.p_s[held], p_cap, rtol=1e-9, atol=1e-6)
    assert np.all(op.p_brake[ok] > 0)
    # the braking demand is met exactly and the energy balance (2) closes: P_e = P_d + P_c + P' +
    # P_S with the brake inside P' (1e-9 relative: round-off of ~10 terms of ~1 MW)
    np.testing.assert_allclose(op.p_d[ok], force * v, rtol=1e-12)
    scale = np.abs(force * v)
    resid = op.p_e - (op.p_d + op.p_c + op.p_loss + op.p_s)
    assert np.all(np.abs(resid[ok]) <= 1e-9 * scale)
    # and the recovered power plus the brake's account for the braking power at the output
    # shaft: -P_out = P_brake + (-P_B) - P_ring (ring power from the engine side, >= 0)
    p_ring = M.planetary.ring_torque(M.planetary.carrier_torque(op.t_e)) * op.w_out
    np.testing.assert_allclose((-op.t_out * op.w_out)[ok], (op.p_brake - op.p_b - p_ring)[ok],
                               rtol=1e-9, atol=1e-6)


def test_deliverable_reserve_caps_p_emax_by_machine_a():
    """``objective.engine_reserve = "deliverable"``: P_emax of J2 is the full-load torque capped
    by what machine A can react, times n_e. At standstill every engine watt passes through A, so
    above A's corner the reserve is A's 500 kW (docs/model.md §8); at 40 km/h (A near its
    mechanical point) the full curve is reachable. Reference: the plant's independent torque cap."""
    from emtmpc.sim.plant import Plant
    cfg = CFG.model_copy(update={"objective": CFG.objective.model_copy(update={"engine_reserve": "deliverable"})})
    md = EMTModel.from_config(cfg)
    assert md.deliverable_reserve and not M.deliverable_reserve
    w = rpm_to_rad_s(np.linspace(800, 4300, 36))
    for v_kmh in (0.0, 20.0, 40.0, 72.0):
        v = v_kmh / 3.6
        op_d = md.evaluate(v, 1e3, 30e3, 0.5, w, 0.0)
        op_f = M.evaluate(v, 1e3, 30e3, 0.5, w, 0.0)
        cap = Plant(M).torque_cap(w, v)          # min(full load, A's reaction torque)
        # 1e-12 relative: the same product in a different order
        np.testing.assert_allclose(op_d.p_emax, cap * w, rtol=1e-12)
        np.testing.assert_allclose(op_f.p_emax, M.engine.t_max(w) * w, rtol=1e-12)
        assert np.all(op_d.p_emax <= op_f.p_emax * (1 + 1e-12))
    at_rest = md.evaluate(0.0, 0.0, 30e3, 0.5, rpm_to_rad_s(3000.0), 0.0)
    # A's power limit: 500 kW exactly (1e-9: rpm conversion round-off)
    assert float(at_rest.p_emax) == pytest.approx(500e3, rel=1e-9)
