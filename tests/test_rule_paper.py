"""The paper's rule (`rule-paper`, configs/controllers/rule_paper.toml): its operating line
against the closed form of the schedule, no idling below the band, charge sustaining; the tuned
`rule` keeps its own speed choice."""

import numpy as np
import pytest

from emtmpc.config import load_vehicle
from emtmpc.control.base import Observation, Preview
from emtmpc.control.rule import RuleController, load_rule_config
from emtmpc.model import EMTModel
from emtmpc.units import rad_s_to_rpm, rpm_to_rad_s

CFG = load_vehicle()
M = EMTModel.from_config(CFG)


def _step(ctrl, v, force, p_c, soc=0.5):
    prev = Preview(v=np.array([v]), a=np.zeros(1), force=np.array([force]), p_d=np.array([force * v]),
                   p_c=np.array([p_c]), pattern=np.zeros(1, dtype=np.int8), dt=1.0, source="perfect")
    return ctrl.step(Observation(k=0, t=0.0, soc=soc, w_e=M.engine.w_min, v=v, pattern=0), prev)


def test_operating_line_is_the_linear_schedule_over_the_band():
    """At SOC_0 (no SOC correction) and 40 km/h (machine A lets the engine reach its full curve,
    docs/model.md §8) the speed is 2700 + 1500 P_req / P_top rpm with P_req = 1.08 (P_d + P_c) +
    8 kW and P_top the full-load power at 4200 rpm, both written out from the TOML and the
    vehicle file; 1 band step (50 rpm) of tolerance: the speed is chosen on the band's grid."""
    cfg = load_rule_config("rule_paper")
    assert cfg.speed_mode == "schedule" and cfg.schedule_power_kw is None
    ctrl = RuleController(M, cfg)
    ctrl.reset(0.5)
    v = 40 / 3.6
    t_4200 = np.interp(4200, CFG.engine.full_load_speed_rpm, CFG.engine.full_load_torque_nm)
    p_top = t_4200 * rpm_to_rad_s(4200.0)
    last = 0.0
    for p_d_kw in (20, 100, 200, 350, 500, 700):
        force = p_d_kw * 1e3 / v
        cmd = _step(ctrl, v, force, 40e3)
        p_req = 1.08 * (p_d_kw * 1e3 + 40e3) + 8e3
        n_ref = 2700 + 1500 * min(p_req / p_top, 1.0)
        n = float(rad_s_to_rpm(cmd.w_e))
        assert abs(n - n_ref) <= 50.0 + 1e-6, (p_d_kw, n, n_ref)
        assert n >= last - 1e-9              # the speed rises with the request
        last = n
        # the torque delivers the request with the battery at the SOC correction (0 here):
        # |P_S| small against the request (the 41-point torque grid: within 3 % of it)
        op = M.evaluate(v, force, 40e3, 0.5, cmd.w_e, cmd.t_e)
        assert int(op.mask) == 0 and abs(float(op.p_s)) <= 0.03 * p_req


def test_no_idling_below_the_band():
    """Braking: the engine stays at the band's bottom with zero torque, where the tuned rule
    idles at 800 rpm. At standstill and for small requests it runs on the schedule (it supplies
    the electric load itself: 2700 + 1500 (1.08 P_c + 8 kW) / P_top rpm at standstill), where
    the tuned rule idles and lets the battery carry them."""
    paper = RuleController(M, load_rule_config("rule_paper"))
    tuned = RuleController(M, load_rule_config("rule"))
    p_top = float(M.engine.p_max(rpm_to_rad_s(4200.0)))
    for v, force in ((10.0, -60e3), (3.0, -20e3), (0.0, 0.0), (5.0, 2e3)):
        cp = _step(paper, v, force, 30e3)
        n = float(rad_s_to_rpm(cp.w_e))
        if force < 0:
            assert n == pytest.approx(2700.0, abs=1e-6) and cp.t_e == 0.0
        else:
            p_req = 1.08 * (force * v + 30e3) + 8e3
            assert n == pytest.approx(2700 + 1500 * p_req / p_top, abs=1e-6)
        ct = _step(tuned, v, force, 30e3)
        assert float(rad_s_to_rpm(ct.w_e)) == pytest.approx(800.0, abs=1e-6)


def test_closed_loop_spreads_over_the_band_and_sustains_charge():
    """hwfet: the speeds spread over the band (10th to 90th percentile >= 400 rpm apart,
    measured 518 on this steady highway cycle; the tuned rule's are both 2700 rpm), and the final SOC is within
    SOC_0 +- 0.01. The engine is below the band only at launch, where machine B alone cannot
    deliver the output torque and the ring must (rule.toml, traction_margin): there it is
    loaded (T_e > 0, never idling) and the vehicle is slow (< 20 km/h)."""
    from emtmpc.context import make_context
    from emtmpc.control.rule import make_rule, make_rule_paper
    from emtmpc.sim.loop import run_on_context
    ctx = make_context("hwfet_tracked")
    res = run_on_context(ctx, make_rule_paper(ctx))
    n = rad_s_to_rpm(res.trace.w_e)
    assert np.all(n <= 4200 + 1e-6)
    below = n < 2700 - 1e-6
    assert np.all(res.trace.t_e[below] > 0) and np.all(res.trace.v[below] < 20 / 3.6)
    assert np.count_nonzero(below) <= 0.02 * n.size
    assert np.percentile(n, 90) - np.percentile(n, 10) >= 400
    assert abs(res.metrics["soc_final"] - ctx.soc0) <= 0.01
    assert res.strategy == "rule-paper" and res.metrics["controller_errors"] == 0
    tuned = rad_s_to_rpm(run_on_context(ctx, make_rule(ctx)).trace.w_e)
    assert np.percentile(tuned, 90) - np.percentile(tuned, 10) < 1    # the tuned rule's edge
