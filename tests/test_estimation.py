"""SOC estimation (issue 7): RC battery, sensors, EKF/UKF, runs and `emt estimate`.

Every numeric assertion states its tolerance and why; references are independent computations
(scipy's DARE solver, solve_ivp, closed-form roots, chi-square quantiles, filterpy's own update).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import solve_discrete_are
from scipy.stats import binom, chi2

from emtmpc.config import load_vehicle
from emtmpc.errors import ConfigError, EmtError
from emtmpc.estimation import (
    BatterySensors,
    EstimationError,
    EstimatorConfig,
    FilterConfig,
    SensorConfig,
    SocEKF,
    SocUKF,
    TruthEstimator,
    load_estimator_config,
    make_estimator,
)
from emtmpc.estimation.ekf import _Model
from emtmpc.model.battery_rc import RCBattery
from emtmpc.model.components import Battery
from emtmpc.sim.estimation_run import charge_pattern, power_profile_from_cycle, run_estimation


@pytest.fixture(scope="module")
def battery() -> Battery:
    return Battery.from_config(load_vehicle().battery)


@pytest.fixture(scope="module")
def cfg() -> EstimatorConfig:
    return load_estimator_config()


def realistic_power(n: int, seed: int) -> np.ndarray:
    """+-150 kW charge/discharge pattern plus a 20-30 kW on-board load, zero mean (the shape of
    the CLI's profile, without depending on a cycle file)."""
    t = np.arange(n)
    p = charge_pattern(n, 1.0, seed) - (25e3 + 5e3 * np.sin(t / 40.0))
    return p - p.mean()


def linear_battery() -> Battery:
    """Linear special case: V_oc = 600 + 100 SOC, constant R_b = 0.1 Ohm (R0 0.07, R1 0.03)."""
    return Battery(capacity_ah=88.0, ocv_soc=np.array([0.0, 1.0]), ocv_v=np.array([600.0, 700.0]),
                   r_soc=np.array([0.0, 1.0]), r_ohm=np.array([0.1, 0.1]), r1_fraction=0.3,
                   tau_rc=30.0, p_dis_rated=220e3, p_ch_max=220e3, i_max=350.0, soc_min=0.3,
                   soc_max=0.8, soc0=0.5)


# -- (e) RC battery ----------------------------------------------------------------------------
@pytest.mark.parametrize("i, dt", [(200.0, 1.0), (-300.0, 1.0), (150.0, 10.0), (-50.0, 0.1)])
def test_rc_exact_step_matches_ode(battery, i, dt):
    """One ZOH step against solve_ivp of the ODE with the step's (frozen) R1."""
    soc0, u10 = 0.55, 3.0
    rc = RCBattery(battery)
    rc.reset(soc0, u10)
    v = rc.step_current(i, dt)
    r1, tau, cap = float(battery.r1(soc0)), battery.tau_rc, battery.capacity_as
    sol = solve_ivp(lambda t, y: [i / cap, -y[1] / tau + i * r1 / tau], (0.0, dt), [soc0, u10],
                    method="DOP853", rtol=1e-12, atol=1e-14)
    soc_ref, u1_ref = sol.y[:, -1]
    # The step is exact for frozen R1; the only difference is the integrator's error (rtol 1e-12
    # on values of order 1 and 10 V), so 1e-9 V and 1e-12 SOC are generous.
    assert rc.u1 == pytest.approx(u1_ref, abs=1e-9)
    assert rc.soc == pytest.approx(soc_ref, abs=1e-12)
    v_ref = float(battery.v_oc(soc_ref)) + u1_ref + float(battery.r0(soc_ref)) * i
    assert v == pytest.approx(v_ref, abs=1e-8)  # same formula on states equal to 1e-9 V


def test_rc_profile_matches_fine_integration_and_charge_balance(battery):
    """Many steps against solve_ivp of the full ODE with R1(SOC(t)) and piecewise-constant I."""
    rng = np.random.default_rng(3)
    n, dt = 200, 1.0
    cur = rng.uniform(-340.0, 340.0, n)
    rc = RCBattery(battery)
    rc.reset(0.35, 0.0)  # steepest part of the R table (dR1/dSOC = -0.0375 Ohm between 0 and 0.2..0.3)
    y = np.array([0.35, 0.0])
    tau, cap = battery.tau_rc, battery.capacity_as
    max_du1 = 0.0
    for k in range(n):
        rc.step_current(cur[k], dt)
        ik = cur[k]
        sol = solve_ivp(lambda t, s, ik=ik: [ik / cap, -s[1] / tau + ik * float(battery.r1(s[0])) / tau],
                        (0.0, dt), y, method="DOP853", rtol=1e-11, atol=1e-12)
        y = sol.y[:, -1]
        max_du1 = max(max_du1, abs(rc.u1 - y[1]))
    # SOC does not depend on R1: equal to integration accuracy.
    assert rc.soc == pytest.approx(y[0], abs=1e-10)
    # Freezing R1 over a step: |dR1/dSOC| <= 0.0375 Ohm, dSOC per step <= 340/316800 = 1.1e-3, so R1
    # moves by <= 4e-5 Ohm within a step and U1's target R1*I by <= 0.014 V; U1 tracks it with
    # weight (1 - e^(-1/30)) per step, and the error decays with tau: bounded by ~half of 0.014 V.
    assert max_du1 < 1e-2
    # Charge bookkeeping (closed form): SOC change = sum(I dt)/capacity, to rounding of 200 adds.
    assert rc.soc - 0.35 == pytest.approx(math.fsum(cur * dt) / cap, abs=1e-13)


def test_rc_dc_limit_is_quasi_static_model(battery):
    """After 20 tau at constant current, U1 = R1 I and V_t = V_oc + R_b I (the controller's model)."""
    rc = RCBattery(battery)
    rc.reset(0.5, 0.0)
    i = 120.0
    for _ in range(600):  # charging from 0.5 to 0.73, where the R table is flat (0.1 Ohm)
        v = rc.step_current(i, 1.0)
    # e^-20 = 2e-9 of the initial gap remains; R1 is constant on this SOC range, so nothing else
    assert rc.u1 == pytest.approx(float(battery.r1(rc.soc)) * i, rel=1e-8)
    assert v == pytest.approx(float(battery.v_oc(rc.soc) + battery.r(rc.soc) * i), rel=1e-10)


@settings(max_examples=60, deadline=None)
@given(p=st.floats(-1.2e6, 1.0e6), soc=st.floats(0.0, 1.0), u1=st.floats(-20.0, 20.0))
def test_current_for_power_is_the_physical_root(p, soc, u1):
    b = Battery.from_config(load_vehicle().battery)
    rc = RCBattery(b)
    i = float(rc.current_for_power(p, soc, u1))
    e, r0 = float(b.v_oc(soc)) + u1, float(b.r0(soc))
    if e * e + 4 * r0 * p < 0:
        assert math.isnan(i)
        return
    real = np.roots([r0, e, -p]).real  # real roots (a near-double root may carry ~1e-8 imag)
    small = real[np.argmin(np.abs(real))]
    # np.roots (eigenvalues of the companion matrix) is accurate to ~1e-12 relative near P_max
    # where the two roots merge its error grows like sqrt(eps); 1e-6 A absolute covers both.
    assert i == pytest.approx(small, rel=1e-9, abs=1e-6)
    # residual of the power equation: relative 1e-9 of |P| (+1 mW for p near 0)
    assert (e + r0 * i) * i == pytest.approx(p, rel=1e-9, abs=1e-3)


def test_power_beyond_battery_is_an_error(battery):
    rc = RCBattery(battery)
    rc.reset(0.5)
    e = float(battery.v_oc(0.5))
    p_lim = e * e / (4 * float(battery.r0(0.5)))
    assert math.isnan(float(rc.current_for_power(-1.01 * p_lim, 0.5, 0.0)))
    with pytest.raises(EstimationError, match="cannot be delivered"):
        rc.step_power(-1.01 * p_lim, 1.0)
    i, _ = rc.step_power(100e3, 1.0)
    assert i > 0  # charging power gives charging current (sign convention)


# -- sensors -----------------------------------------------------------------------------------
def test_sensors_deterministic_quantised_and_dropping():
    c = SensorConfig(current_noise_std_a=1.0, current_bias_a=2.0, voltage_noise_std_v=0.5,
                     current_quantisation_a=0.1, voltage_quantisation_v=0.1,
                     dropout_probability=0.05, seed=7)
    n = 4000
    runs = []
    for _ in range(2):
        s = BatterySensors(c)
        runs.append(np.array([s.measure(100.0, 650.0) for _ in range(n)], dtype=float))
    np.testing.assert_array_equal(runs[0], runs[1])  # same seed, same numbers (determinism)
    other = np.array([BatterySensors(c, seed=8).measure(100.0, 650.0) for _ in range(50)])
    assert not np.array_equal(other, runs[0][:50])
    m = runs[0]
    valid = m[:, 2].astype(bool)
    assert np.all(np.isnan(m[~valid, :2])) and np.all(np.isfinite(m[valid, :2]))
    # dropped count within the two-sided 99.9 % binomial interval
    lo, hi = binom.ppf([0.0005, 0.9995], n, 0.05)
    assert lo <= (~valid).sum() <= hi
    i_m, v_m = m[valid, 0], m[valid, 1]
    # on the quantisation grid (up to float rounding of q*round(x/q))
    np.testing.assert_allclose(i_m / 0.1, np.round(i_m / 0.1), atol=1e-6)
    np.testing.assert_allclose(v_m / 0.1, np.round(v_m / 0.1), atol=1e-6)
    # mean = true + bias; std error of the mean is 1/sqrt(3800) = 0.016 A, quantisation is unbiased
    # on a continuous input: 5 standard errors
    assert i_m.mean() == pytest.approx(102.0, abs=5 * 1.0 / math.sqrt(valid.sum()))
    assert i_m.std() == pytest.approx(1.0, rel=0.1)  # sample std of ~3800 draws: +-2.3 % (1 sigma)


# -- filter internals ---------------------------------------------------------------------------
def test_fast_tables_match_battery_methods(battery):
    m = _Model(battery, FilterConfig())
    socs = np.concatenate([np.linspace(0.0, 1.0, 401), battery.ocv_soc, battery.r_soc])
    for s in socs:
        # same interpolation on the same numbers: equal to rounding
        assert m.ocv.value(s) == pytest.approx(float(battery.v_oc(s)), abs=1e-9)
        assert m.ocv.slope(s) == pytest.approx(float(battery.dv_oc_dsoc(s)), abs=1e-9)
        assert m.r0.value(s) == pytest.approx(float(battery.r0(s)), abs=1e-12)
        assert m.r1.value(s) == pytest.approx(float(battery.r1(s)), abs=1e-12)


def test_fast_update_equals_filterpy_update(battery):
    """The specialised scalar update gives filterpy's own ExtendedKalmanFilter.update result."""
    est = SocEKF(battery, FilterConfig())
    est.reset(0.6)
    rng = np.random.default_rng(0)
    for _ in range(20):
        est.step(rng.normal(0, 100), 670 + rng.normal(0, 2), True, 1.0)
    kf = est.kf
    ref = ExtendedKalmanFilter(dim_x=3, dim_z=1)
    ref.x, ref.P, ref.R = kf.x.copy(), kf.P.copy(), kf.R.copy()
    u, z = 55.0, 671.3
    kf.update(z, est._hjac, est._hx, args=(u,), hx_args=(u,))
    ref.update(np.array([z]), est._hjac, est._hx, args=(u,), hx_args=(u,))
    # same equations, different order of a few float operations: 1e-12 relative
    np.testing.assert_allclose(kf.x, ref.x, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(kf.P, ref.P, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(kf.K, ref.K, rtol=1e-10, atol=1e-18)


# -- (a) Riccati ---------------------------------------------------------------------------------
def test_ekf_covariance_converges_to_dare():
    b = linear_battery()
    # larger random walks than the default so that the slowest mode (bias) converges in ~4000
    # steps: the closed-loop spectral radius is 0.9972 and the Riccati error shrinks like its
    # square, 0.9945^4000 = 3e-10 of the initial gap.
    fc = FilterConfig(q_soc_per_sqrt_s=1e-4, q_bias_a_per_sqrt_s=0.2)
    est = SocEKF(b, fc)
    est.reset(0.5)
    dt, cap, tau = 1.0, b.capacity_as, b.tau_rc
    a = math.exp(-dt / tau)
    r0, r1 = 0.07, 0.03
    F = np.array([[1.0, 0.0, -dt / cap], [0.0, a, -r1 * (1 - a)], [0.0, 0.0, 1.0]])
    H = np.array([[100.0, 1.0, -r0]])
    g = np.array([dt / cap, r1 * (1 - a), 0.0])
    Q = fc.current_noise_std_a ** 2 * np.outer(g, g) + dt * np.diag(
        [fc.q_soc_per_sqrt_s ** 2, fc.q_u1_v_per_sqrt_s ** 2, fc.q_bias_a_per_sqrt_s ** 2])
    R = np.array([[fc.voltage_noise_std_v ** 2 + r0 ** 2 * fc.current_noise_std_a ** 2]])
    P_dare = solve_discrete_are(F.T, H.T, Q, R)  # a-priori steady-state covariance
    rng = np.random.default_rng(1)
    for _ in range(4000):  # the covariance of a linear KF does not depend on the data
        est.step(rng.normal(0.0, 100.0), 650.0 + rng.normal(0.0, 1.0), True, dt)
    # rtol 1e-6: the iteration is converged to ~1e-9 (see above); solve_discrete_are's own
    # accuracy on this well-conditioned 3x3 problem is ~1e-12.
    np.testing.assert_allclose(est.P_prior, P_dare, rtol=1e-6, atol=0)
    # and the a-posteriori one is the Riccati update of it
    S = H @ P_dare @ H.T + R
    P_post = P_dare - P_dare @ H.T @ np.linalg.inv(S) @ H @ P_dare
    np.testing.assert_allclose(est.P, P_post, rtol=1e-6, atol=0)


# -- (b) NEES ------------------------------------------------------------------------------------
def _nees_ensemble(battery, kind: str, fc: FilterConfig, guess: float, n_seeds: int, n_steps: int):
    """Truth drawn from the filter's own assumptions: x0 ~ N(guess, P0), input noise on the
    current, random walks on SOC/U1/bias with the filter's densities, voltage noise."""
    dt = 1.0
    sig0 = np.array([fc.sigma_soc0, fc.sigma_u1_0_v, fc.sigma_bias0_a])
    q = np.sqrt(dt) * np.array([fc.q_soc_per_sqrt_s, fc.q_u1_v_per_sqrt_s, fc.q_bias_a_per_sqrt_s])
    nees = np.empty((n_seeds, n_steps))
    for seed in range(n_seeds):
        rng = np.random.default_rng(1000 + seed)
        x0 = np.array([guess, fc.u1_0_v, fc.bias0_a]) + sig0 * rng.standard_normal(3)
        plant = RCBattery(battery)
        plant.reset(x0[0], x0[1])
        bias = x0[2]
        est = make_estimator(kind, battery, fc)
        est.reset(guess)
        prof = realistic_power(n_steps, seed)
        for k in range(n_steps):
            i, v = plant.step_power(prof[k], dt)
            i_m = i + bias + fc.current_noise_std_a * rng.standard_normal()
            v_m = v + fc.voltage_noise_std_v * rng.standard_normal()
            est.step(i_m, v_m, True, dt)
            e = np.array([plant.soc, plant.u1, bias]) - est.x
            nees[seed, k] = e @ np.linalg.solve(est.P, e)
            w = q * rng.standard_normal(3)
            plant.reset(plant.soc + w[0], plant.u1 + w[1])
            bias += w[2]
    return nees


def test_ekf_nees_within_chi2_bounds(battery):
    n_seeds, n_steps, dof = 50, 200, 3
    # Initial uncertainty 2 % around a guess in the middle of an OCV segment (0.5-0.6): the regime
    # where the EKF's linearisation holds. With sigma_SOC0 = 0.15 the first update straddles the OCV
    # kinks and the EKF is over-confident for a while (the UKF is not; see the UKF test).
    fc = FilterConfig(sigma_soc0=0.02)
    nees = _nees_ensemble(battery, "ekf", fc, 0.55, n_seeds, n_steps)
    avg = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], dof * n_seeds) / n_seeds
    # A consistent filter has the ensemble average inside the two-sided 95 % interval at 95 % of
    # the steps; neighbouring steps are correlated, so the fraction fluctuates: require 85 %.
    assert np.mean((avg >= lo) & (avg <= hi)) >= 0.85
    # time average of the ensemble average: at least as tight as one step's interval
    assert lo <= avg.mean() <= hi


def test_ukf_nees_consistent_from_a_wide_start(battery):
    """The UKF stays consistent with the default sigma_SOC0 = 0.15 (short run: the UKF is slow)."""
    n_seeds, n_steps, dof = 30, 60, 3
    nees = _nees_ensemble(battery, "ukf", FilterConfig(), 0.5, n_seeds, n_steps)
    avg = nees.mean(axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], dof * n_seeds) / n_seeds
    assert np.mean((avg >= lo) & (avg <= hi)) >= 0.85  # as for the EKF test
    assert lo <= avg.mean() <= hi


# -- (c) recovery ---------------------------------------------------------------------------------
@pytest.mark.parametrize("soc0_error, seed", [(0.1, 0), (-0.1, 1), (0.1, 2)])
def test_recovers_from_bias_and_wrong_start(battery, cfg, soc0_error, seed):
    prof = realistic_power(1200, seed)
    res = run_estimation(prof, battery, cfg, soc0_error=soc0_error, bias_a=2.0, dt=1.0, seed=seed)
    # issue 7 target: SOC RMSE <= 0.5 % after 60 s (with noise, 2 A bias, quantisation, 1 % drops)
    assert res["rmse"] <= 0.005
    assert res["targets_met"]
    assert res["convergence_time_s"] is not None and res["convergence_time_s"] <= 60.0
    # the bias is observable through the OCV: within 1 A of the true 2 A after 20 min (the
    # filter's own 3-sigma at that time is ~0.6-0.9 A)
    assert res["bias_est_final_a"] == pytest.approx(2.0, abs=1.0)
    # NEES of a filter that allows model error and bias drift the plant does not have: below
    # the bound almost always (one-sided 95 % bound; 0.9 leaves room for the start transient)
    assert res["nees_in_bounds_fraction"] >= 0.9


def test_ukf_meets_target(battery, cfg):
    res = run_estimation(realistic_power(300, 4), battery, cfg, kind="ukf", soc0_error=0.1,
                         bias_a=2.0, seed=4)
    assert res["rmse"] <= 0.005  # the same target as the EKF


# -- (d) missing samples --------------------------------------------------------------------------
def test_missing_samples_degrade_gracefully(battery, cfg):
    n = 900
    prof = realistic_power(n, 5)
    lossy = cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={"dropout_probability": 0.2})})
    mask = np.zeros(n, dtype=bool)
    gap = slice(400, 430)  # a 30 s outage of the BMS frames
    mask[gap] = True
    res = run_estimation(prof, battery, lossy, soc0_error=0.1, bias_a=2.0, seed=5, drop_mask=mask)
    tr = res["traces"]
    assert np.all(np.isfinite(tr["soc_est"])) and np.all(np.isfinite(tr["soc_std"]))
    assert res["n_invalid"] >= 30 + 0.15 * (n - 30)  # the mask and ~20 % random drops
    # 20 % drops and a 30 s outage: still within twice the clean target
    assert res["rmse"] <= 0.01
    std, err = tr["soc_std"], np.abs(tr["soc_error"])
    # no false confidence in the outage: the SOC sigma does not shrink (it may dip a little,
    # through the SOC-bias correlation, but without measurements it cannot tighten by 5 %) ...
    assert std[gap.stop - 1] >= 0.95 * std[gap.start - 1]
    # ... and the error stays inside the filter's own 3-sigma band during the outage
    assert np.all(err[gap] <= 3.0 * std[gap])
    # coulomb counting on a held current for 30 s: |I - I_held| <= 300 A gives <= 2.8 % worst
    # case; the realistic pattern changes a few times in 30 s: 2 % is generous
    assert err[gap].max() <= 0.02
    # a minute after the outage the error is back to the clean run's level (max ~0.6 %)
    assert err[gap.stop + 60:].max() <= 0.01


def test_partially_missing_values(battery):
    est = SocEKF(battery, FilterConfig())
    est.reset(0.5)
    est.step(100.0, 680.0, True, 1.0)
    p_before = est.P[0, 0]
    soc = est.step(float("nan"), 680.0, True, 1.0)     # current missing: hold 100 A, still update
    assert est.n_held == 1 and est.n_skipped == 0 and math.isfinite(soc)
    est.step(100.0, float("nan"), True, 1.0)           # voltage missing: predict only
    assert est.n_skipped == 1
    assert est.P[0, 0] > 0.0 and math.isfinite(est.P[0, 0]) and p_before > 0.0
    s = est.step(float("nan"), float("nan"), False, 1.0)
    assert 0.0 <= s <= 1.0


def test_soc_is_clamped(battery):
    est = SocEKF(battery, FilterConfig())
    est.reset(0.99)
    for _ in range(30):  # a voltage far above V_oc(1) pushes the estimate up
        s = est.step(0.0, 800.0, True, 1.0)
        assert 0.0 <= s <= 1.0


# -- interface, config, CLI -----------------------------------------------------------------------
def test_factory_and_truth(battery, cfg):
    assert isinstance(make_estimator("ekf", battery, cfg), SocEKF)
    assert isinstance(make_estimator("ukf", battery, cfg), SocUKF)
    truth = make_estimator("truth", battery, cfg)
    assert isinstance(truth, TruthEstimator)
    truth.reset(0.4)
    assert truth.step(float("nan"), float("nan"), False, 1.0, soc_true=0.456) == 0.456
    with pytest.raises(EstimationError):
        truth.step(1.0, 650.0, True, 1.0)
    with pytest.raises(EmtError, match="unknown"):
        make_estimator("kalman", battery, cfg)  # type: ignore[arg-type]
    with pytest.raises(EmtError, match=r"\[0, 1\]"):
        make_estimator("ekf", battery, cfg).reset(1.5)


def test_estimator_config_rejects_bad_files(tmp_path):
    good = load_estimator_config("default")
    assert good.filter.sigma_soc0 == 0.15 and good.sensors.current_bias_a == 2.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[filter]\nsigma_soc0 = 0.15\nsigma_bananas = 1\n")
    with pytest.raises(ConfigError, match="sigma_bananas"):
        load_estimator_config(bad)
    bad.write_text("[sensors]\ndropout_probability = 1.5\n")
    with pytest.raises(ConfigError, match="dropout_probability"):
        load_estimator_config(bad)


def _cycle_csv(path, n=400):
    t = np.arange(n + 1, dtype=float)
    v = np.clip(40.0 + 15.0 * np.sin(t / 50.0), 0, None)
    v[:21] = np.linspace(0.0, v[20], 21)
    with open(path, "w") as fh:
        fh.write("t_s,speed_kmh,resistance_coeff,grade_pct,p_elec_kw\n")
        for a, s in zip(t, v):
            fh.write(f"{a:g},{s:.3f},0.03,0,{25 + 5 * math.sin(a / 30):.3f}\n")
    return path


def test_profile_from_cycle(tmp_path):
    path = _cycle_csv(tmp_path / "c.csv", 300)
    p, dt, name = power_profile_from_cycle(path, seed=3)
    assert dt == 1.0 and name == "c" and p.size == 300  # 301 samples = 300 stages
    data = np.genfromtxt(path, delimiter=",", names=True)
    ref = -data["p_elec_kw"][:300] * 1e3 + charge_pattern(300, 1.0, 3)
    ref -= ref.mean()
    np.testing.assert_allclose(p, ref, rtol=0, atol=1e-6)  # W; kW parsing and sums round at 1e-9 W


def test_cli_estimate_json(tmp_path, capsys):
    from emtmpc.cli import main

    path = _cycle_csv(tmp_path / "c.csv")
    with pytest.raises(SystemExit) as ex:
        main(["estimate", "--cycle", str(path), "--json", "--seed", "1"])
    assert ex.value.code == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("rmse", "max_error", "convergence_time_s", "nees_mean", "nees_in_bounds_fraction",
                "targets_met"):
        assert key in out
    assert out["targets_met"] is True and out["rmse"] <= 0.005


@pytest.mark.parametrize("args, needle", [
    (["--soc0-error", "0.9"], "--soc0-error"),
    (["--estimator", "kalman"], "--estimator"),
    (["--bias-a", "1000"], "--bias-a"),
    (["--cycle", "no_such_cycle"], "no_such_cycle"),
])
def test_cli_estimate_bad_input(tmp_path, capsys, args, needle):
    from emtmpc.cli import main

    base = ["estimate", "--cycle", str(_cycle_csv(tmp_path / "c.csv", 100))]
    with pytest.raises(SystemExit) as ex:
        main(base + args)
    assert ex.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1
