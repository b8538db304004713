"""Adaptive ECMS (emtmpc.control.ecms): its minimisation against a brute force through the
numpy model, the PI law against its closed form, a monotonicity property of the equivalence
factor, causality and caching of the tuning, and the closed loop against the fuel-mode DP."""

import numpy as np
import pytest

from emtmpc.calibration.ecms import rollout, tune_ecms
from emtmpc.config import load_vehicle
from emtmpc.control.ecms import ECMSConfig, ECMSController, ECMSOptions, ECMSParams, load_ecms_config, make_ecms
from emtmpc.errors import ConfigError
from emtmpc.model import EMTModel
from emtmpc.model.emt import decision_grid

CFG = load_vehicle()
M = EMTModel.from_config(CFG)


def test_decision_is_the_argmin_of_the_equivalent_consumption():
    """Brute force with EMTModel.evaluate (numpy, not the compiled grid) and the cost written
    out: fuel + s * V_oc(SOC) * I_discharge / LHV + penalty * shortfall over the feasible points."""
    cfg = load_ecms_config()
    ctrl = ECMSController(M, cfg, ECMSParams(2.5, 0.0, 0.0))
    w_e, _, t_e = decision_grid(M, cfg.n_speed, cfg.n_torque)
    rng = np.random.default_rng(5)
    lhv = CFG.engine.fuel_lhv_mj_kg * 1e3
    checked = 0
    for _ in range(40):
        v = float(rng.uniform(0.0, 19.0))
        a = float(rng.uniform(-2.0, 1.0))
        force = float(M.longitudinal.force(v, a, rng.uniform(0.03, 0.12)))
        p_c = float(rng.uniform(20e3, 200e3))
        soc = float(rng.uniform(0.32, 0.79))
        ctrl.params = ECMSParams(float(rng.uniform(1.5, 3.5)), 0.0, 0.0)
        ctrl.reset(soc)                                   # zero SOC error: s = s0
        d, _ = ctrl.decide(v, force, p_c, soc, 1.0)
        op = M.evaluate(v, force, p_c, soc, w_e, t_e, 1.0)
        v_oc = np.interp(soc, CFG.battery.ocv_soc, CFG.battery.ocv_v)
        cost = (op.fuel_rate + ctrl.params.s0 * v_oc * (-op.i_batt) / lhv
                + cfg.shortfall_penalty_g_per_kj * op.shortfall / 1e3)
        ok = op.mask == 0
        if not ok.any():
            continue
        ref = np.where(ok, cost, np.inf)
        # the same point, or a tie: costs equal within 1e-9 relative (the compiled model agrees
        # with the numpy one to ~1e-12; tests/test_fast_model.py)
        assert ok[d]
        assert cost[d] == pytest.approx(ref.min(), rel=1e-9, abs=1e-9)
        checked += 1
    assert checked >= 30


def test_pi_law_and_anti_windup():
    cfg = ECMSConfig(s_min=1.0, s_max=5.0)
    ctrl = ECMSController(M, cfg, ECMSParams(s0=2.5, kp=20.0, ki=0.1))
    ctrl.reset(0.5)
    # closed form: s_k = s0 + kp e_k + ki * sum_{j<k} e_j dt
    errs = [0.01, 0.02, -0.005, 0.0]
    integ = 0.0
    for e in errs:
        s = ctrl.equivalence_factor(0.5 - e, 2.0)
        assert s == pytest.approx(2.5 + 20.0 * e + 0.1 * integ, rel=1e-12)
        integ += e * 2.0
    # saturated: clipped to s_max and the integral does not grow
    before = ctrl._integral
    assert ctrl.equivalence_factor(0.5 - 1.0, 1.0) == 5.0
    assert ctrl._integral == before


def test_charging_grows_with_the_equivalence_factor():
    """Property of any minimiser of fuel(d) - s g(d): the chosen SOC change g is nondecreasing
    in s (exchange argument). Checked on random stages over s = 1..5."""
    cfg = load_ecms_config()
    ctrl = ECMSController(M, cfg, ECMSParams(2.5, 0.0, 0.0))
    rng = np.random.default_rng(11)
    for _ in range(15):
        v = float(rng.uniform(2.0, 18.0))
        force = float(M.longitudinal.force(v, rng.uniform(-0.5, 0.8), rng.uniform(0.03, 0.1)))
        p_c = float(rng.uniform(20e3, 150e3))
        soc = float(rng.uniform(0.35, 0.75))
        last = -np.inf
        for s in np.linspace(1.0, 5.0, 17):
            ctrl.params = ECMSParams(float(s), 0.0, 0.0)
            ctrl.reset(soc)
            d, r = ctrl.decide(v, force, p_c, soc, 1.0)
            ds = float(r.dsoc[0, d])
            # 1e-12: ties between decisions of equal cost
            assert ds >= last - 1e-12
            last = ds


@pytest.fixture(scope="module")
def small_search():
    """A search of a few points (the shipped one evaluates ~180): enough to test the machinery."""
    return load_ecms_config().model_copy(update={
        "kp_values": [50.0], "ki_values": [0.0], "s0_lo": 2.2, "s0_hi": 2.8, "s0_coarse_step": 0.3,
        "s0_fine_step": 0.15})


def test_tuning_never_sees_the_cycle_under_test_and_is_cached(small_search, tmp_path, monkeypatch):
    import tomli_w

    import emtmpc.context as context
    from emtmpc.calibration import ecms as cal_ecms
    from emtmpc.sim.build import base_setup
    from emtmpc.sim.spec import RunSpec
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(tmp_path / "cache"))
    from emtmpc.calibration import artifact
    memo: dict = {}
    monkeypatch.setattr(artifact, "_MEMO", memo)      # this test's own memory cache
    loaded = []
    real = context.make_context

    def spy(name, *a, **k):
        loaded.append(str(name))
        return real(name, *a, **k)

    test_ctx = real("reference")
    monkeypatch.setattr(context, "make_context", spy)
    calls = []
    real_search = cal_ecms._search
    monkeypatch.setattr(cal_ecms, "_search", lambda *a, **k: (calls.append(1), real_search(*a, **k))[1])
    toml = tmp_path / "small.toml"
    toml.write_bytes(tomli_w.dumps(small_search.model_dump()).encode())
    setup = base_setup(RunSpec(strategy="ecms"), test_ctx)
    opts = ECMSOptions(train=("us06_tracked",), config=str(toml))
    from emtmpc.calibration import prepare
    setup = prepare(setup, opts.needs(setup), test_ctx, strategy="ecms")
    ctrl = make_ecms(setup, opts)
    assert loaded == ["us06_tracked"]                 # only the training cycle was loaded
    assert small_search.s0_lo <= ctrl.params.s0 <= small_search.s0_hi and ctrl.params.kp == 50.0
    art = setup.calibration["ecms-tuning"]
    assert art.data["trained_on"] == "us06_tracked" and len(art.inputs["train"]) == 1
    memo.clear()                                      # not from memory: from the disk cache
    again = tune_ecms(["us06_tracked"], cfg=small_search)
    assert again == ctrl.params and len(calls) == 1   # the second tuning came from the disk cache
    other = tune_ecms(["us06_tracked"], cfg=small_search.model_copy(update={"kp_values": [25.0]}))
    assert other.kp == 25.0 and len(calls) == 2       # another config: searched again
    # the default training set: the shipped cycles that do not overlap the cycle under test
    seen = []
    monkeypatch.setattr(cal_ecms, "tune_on",
                        lambda ctxs, cfg=None, **k: (seen.extend(c.cycle.name for c in ctxs), art)[1])
    prepare(setup, ECMSOptions(config=str(toml)).needs(setup), test_ctx, strategy="ecms")
    from emtmpc.resources import shipped_names

    # every other shipped cycle (none of them overlaps the reference cycle)
    assert "reference" not in seen and sorted(seen) == sorted(set(shipped_names("cycles")) - {"reference"})


def test_training_on_the_cycle_under_test_is_an_error(tmp_path):
    """A renamed copy and a prefix of the cycle under test are recognised by content: named
    explicitly they are a ConfigError; in the default set they are left out."""
    from _util import short_cycle

    from emtmpc.calibration import prepare
    from emtmpc.context import make_context
    from emtmpc.resources import resolve
    from emtmpc.sim.build import base_setup
    from emtmpc.sim.spec import RunSpec
    copy = tmp_path / "not_us06.csv"
    copy.write_bytes(resolve("cycles", "us06_tracked").read_bytes())
    ctx = make_context("us06_tracked")
    setup = base_setup(RunSpec(strategy="ecms"), ctx)
    with pytest.raises(ConfigError, match="contains the cycle under test"):
        prepare(setup, ECMSOptions(train=(str(copy),)).needs(setup), ctx, strategy="ecms")
    # the test cycle a prefix of a training cycle (the 120 first seconds of reference)
    short = make_context(short_cycle(tmp_path, 120))
    with pytest.raises(ConfigError, match="contains the cycle under test"):
        prepare(base_setup(RunSpec(strategy="ecms"), short),
                ECMSOptions(train=("reference",)).needs(setup), short, strategy="ecms")


def test_closed_loop_is_deterministic_sustains_charge_and_is_near_the_dp():
    """us06 in the closed loop (quasi-static plant, true SOC) with fixed parameters: two runs
    are bit-identical; the run ends within SOC_0 +- 0.01; its SOC-corrected fuel is at least
    the fuel-mode DP's (the DP is the lower bound; 0.1 %: first-order correction and the DP's
    grid, see tests/test_accounting.py) and within 2 % of it (measured 0.1-0.2 % on the shipped
    cycles, docs/dp.md)."""
    from dp_offline import DPSettings, run
    from emtmpc.calibration import setup_from_context
    from emtmpc.calibration.accounting import fuel_equiv_g, value_from_solution
    from emtmpc.context import make_context
    from emtmpc.control.replay import DPReplay
    from emtmpc.control.rule import RuleConfig
    from emtmpc.sim.loop import run_on_context
    ctx = make_context("us06_tracked")
    opts = ECMSOptions(params={"s0": 2.5, "kp": 50.0, "ki": 0.0})
    setup = setup_from_context(ctx, RuleConfig())
    r1 = run_on_context(ctx, make_ecms(setup, opts))
    r2 = run_on_context(ctx, make_ecms(setup, opts))
    assert np.array_equal(r1.trace.w_e, r2.trace.w_e) and np.array_equal(r1.trace.soc_next, r2.trace.soc_next)
    m = r1.metrics
    assert m["controller_errors"] == 0 and m["constraint_violations"]["projections"] == 0
    assert set(r1.trace.source) == {"ecms"}
    assert abs(m["soc_final"] - ctx.soc0) <= 0.01
    sol = run(ctx, DPSettings(mode="fuel"))
    lam = value_from_solution(sol)
    dp = run_on_context(ctx, DPReplay(sol)).metrics
    eq_dp = fuel_equiv_g(dp["fuel_g"], ctx.soc0, dp["soc_final"], lam)
    eq = fuel_equiv_g(m["fuel_g"], ctx.soc0, m["soc_final"], lam)
    assert eq_dp * (1 - 1e-3) <= eq <= eq_dp * 1.02
    # and the internal rollout the tuning uses agrees with the closed loop (same model, true
    # SOC; the compiled and numpy models differ at round-off, 1e-9 relative in fuel)
    fuel, soc_f = rollout(make_ecms(setup, opts), ctx.stages, ctx.soc0)
    assert fuel == pytest.approx(m["fuel_g"], rel=1e-9)
    assert soc_f == pytest.approx(m["soc_final"], abs=1e-9)


def test_a_ecms_sustains_the_runs_soc0_with_an_estimator_started_off(tmp_path):
    """Issue 20's ``ekf-start-10``: the EKF starts 0.1 below the true SOC_0. The reference of
    A-ECMS's PI law is the run's SOC_0 (a setting the controller node receives), not the
    estimate at reset: it must end near the true SOC_0. Before the fix its reference was the
    guess (0.4) and it drove the battery there."""
    from _util import short_cycle

    from emtmpc.context import make_context
    from emtmpc.sim.loop import run_on_context

    ctx = make_context(short_cycle(tmp_path, 600))
    runs = {}
    for guess in (0.4, None):
        # gains of the tuned parameters' order, fixed (no tuning in a unit test)
        ctrl = ECMSController(ctx.model, load_ecms_config(), ECMSParams(s0=2.5, kp=50.0, ki=0.02))
        fields = {"estimator": "ekf", "plant.rc_battery": True}
        if guess is not None:
            fields["soc0_guess"] = guess
        runs[guess] = run_on_context(ctx, ctrl, **fields)
        assert ctrl.soc_ref == pytest.approx(0.5, abs=0)     # the run's SOC_0, exactly
    m = runs[0.4].metrics
    assert m["controller_errors"] == 0
    # the filter converges within the first minute (tests/test_estimation.py): after it the PI
    # law holds SOC_0 as with an exact start; 0.015 is a quarter of the 0.1 offset's pull toward
    # the guess plus the PI's residual on 600 s (both runs end within +-0.01 of SOC_0 here)
    assert abs(m["soc_final"] - 0.5) < 0.015
    assert abs(m["soc_final"] - runs[None].metrics["soc_final"]) < 0.015

