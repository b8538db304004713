"""The fused SOC estimator (issue 20): the BMS's biased SOC signal fused with current and voltage,
the bias a state (emtmpc/estimation/fused.py).

References are independent of the filter: the bias injected into the reading, the plant's true
SOC, and the steady-state covariance of the linear two-state model from scipy's DARE solver.
Every tolerance says why.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _util import short_cycle
from scipy.linalg import solve_discrete_are

from emtmpc.config import load_model, load_vehicle
from emtmpc.estimation import (
    BatterySensors,
    EstimatorConfig,
    FilterConfig,
    SensorConfig,
    SocFusedEKF,
    load_estimator_config,
    make_estimator,
)
from emtmpc.model.battery_rc import RCBattery
from emtmpc.model.components import Battery
from emtmpc.sim.estimation_run import charge_pattern

#: the two battery scales pinned at 1: the filter then knows the pack (sigma 0, no drift)
PINNED = {"sigma_resistance_scale0": 0.0, "q_resistance_scale_per_sqrt_s": 0.0,
          "sigma_charge_scale0": 0.0, "q_charge_scale_per_sqrt_s": 0.0}
SIGMA_B0 = 0.03          # [fused] sigma_soc_bias0 of the shipped config (checked below)


def linear_battery(ocv_slope_v: float = 100.0) -> Battery:
    """V_oc = 600 + slope SOC, constant R_b = 0.1 Ohm (R0 0.07, R1 0.03): the filter's
    linearisation is exact, so it is the Kalman filter of a linear system."""
    return Battery(capacity_ah=88.0, ocv_soc=np.array([0.0, 1.0]), ocv_v=np.array([600.0, 600.0 + ocv_slope_v]),
                   r_soc=np.array([0.0, 1.0]), r_ohm=np.array([0.1, 0.1]), r1_fraction=0.3,
                   tau_rc=30.0, p_dis_rated=220e3, p_ch_max=220e3, i_max=350.0, soc_min=0.3,
                   soc_max=0.8, soc0=0.5)


@pytest.fixture(scope="module")
def pack() -> Battery:
    return Battery.from_config(load_vehicle().battery)


def config(filter_cfg: FilterConfig | None = None, **fused) -> EstimatorConfig:
    d = EstimatorConfig().model_dump()
    d["fused"].update(fused)
    if filter_cfg is not None:
        d["filter"] = filter_cfg.model_dump()
    return load_model(EstimatorConfig, "test", d)


def run(battery: Battery, cfg: EstimatorConfig, current: np.ndarray, bias: float, *, soc0: float = 0.6,
        true_battery: Battery | None = None, noise_seed: int | None = None, power: bool = False):
    """The true 1-RC pack driven by ``current`` [A] (or power [W]), the BMS reading SOC + bias,
    the fused filter on the measurements. Returns (filter, plant, SOC error trace)."""
    rc = RCBattery(true_battery or battery)
    rc.reset(soc0, 0.0)
    est = make_estimator("fused", battery, cfg)
    est.reset(soc0)
    est.start(soc0 + bias)
    sensors = None if noise_seed is None else BatterySensors(
        SensorConfig(current_bias_a=0.0, dropout_probability=0.0), seed=noise_seed)
    err = np.empty(len(current))
    for k, x in enumerate(current):
        i, v = rc.step_power(x, 1.0) if power else (x, rc.step_current(x, 1.0))
        i_m, v_m, ok = (i, v, True) if sensors is None else sensors.measure(i, v)
        est.step(i_m, v_m, ok, 1.0, soc_reported=rc.soc + bias)
        err[k] = est.soc - rc.soc
    return est, rc, err


CONSTANT = np.full(600, -100.0)                                      # 600 s at 100 A discharge
STEPS = np.where((np.arange(600) // 30) % 2 == 0, -150.0, 50.0)      # 30 s discharge / charge


def test_the_shipped_config_holds_the_fused_figures():
    cfg = load_estimator_config()
    assert cfg.fused.sigma_soc_bias0 == SIGMA_B0
    assert isinstance(make_estimator("fused", linear_battery(), cfg), SocFusedEKF)


# ----------------------------------------------------------------------------- convergence
@pytest.mark.parametrize("bias", [0.02, -0.02])
@pytest.mark.parametrize("which", ["linear", "pack"])
def test_the_bias_converges_to_the_injected_one_on_a_constant_current_discharge(bias, which, pack):
    """Known OCV curve and resistance (the scales pinned): the OCV slope alone shows the bias."""
    battery = linear_battery() if which == "linear" else pack
    est, _, err = run(battery, config(**PINNED), CONSTANT, bias)
    # Noise-free data and a model equal to the plant: the error left is the prior's pull,
    # (sigma_post / sigma_0)^2 |b| = (0.00043 / 0.03)^2 0.02 = 4e-6 on the linear pack (exactly a
    # linear Kalman filter); 1e-4 (0.5 % of the bias) leaves room for the piecewise-linear table
    # of the shipped pack (a kink at every 0.1 of SOC, crossed twice in 600 s).
    assert est.soc_bias == pytest.approx(bias, abs=1e-4)
    assert abs(err[-1]) < 1e-4                                      # so is the SOC the controller sees
    # the filter knows it: its own sigma is well below the bias it found (0.00043 measured)
    assert est.soc_bias_std < 0.001


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_with_sensor_noise_the_bias_is_within_three_sigma(seed):
    """1 A / 0.5 V noise (the shipped sensors), current steps, every state free."""
    est, _, _ = run(linear_battery(), load_estimator_config(), STEPS, 0.02, noise_seed=seed)
    # three of the filter's own sigma: a consistent filter is outside with probability 0.3 %;
    # and the sigma itself must be small enough to tell a 0.02 bias (0.00137 measured)
    assert abs(est.soc_bias - 0.02) <= 3 * est.soc_bias_std
    assert est.soc_bias_std < 0.002


@pytest.mark.parametrize("profile", ["constant", "steps"])
@pytest.mark.parametrize("seed", [None, 0])
def test_with_zero_bias_none_is_invented(profile, seed, pack):
    cur = CONSTANT if profile == "constant" else STEPS
    cfg = config(**PINNED) if profile == "constant" else load_estimator_config()
    est, _, err = run(pack, cfg, cur, 0.0, noise_seed=seed)
    if seed is None:
        # noise-free, model = plant: every residual is 0, nothing moves the bias off 0 (round-off)
        assert abs(est.soc_bias) < 1e-9 and np.max(np.abs(err)) < 1e-9
    else:
        assert abs(est.soc_bias) <= 3 * est.soc_bias_std and abs(est.soc_bias) < 0.002


def test_an_aged_pack_is_not_read_as_a_soc_bias(pack):
    """True pack: resistance x 1.3, capacity x 0.8 (the matrix's 'aged'), no SOC bias, a realistic
    +-150 kW profile. The scale states take the mismatch; without them the extra ohmic drop reads
    as a SOC offset through the OCV slope."""
    aged = dataclasses.replace(pack, r_ohm=pack.r_ohm * 1.3, capacity_ah=pack.capacity_ah * 0.8)
    n = 1500
    t = np.arange(n)
    p = charge_pattern(n, 1.0, 4) - (25e3 + 5e3 * np.sin(t / 40.0))
    p -= p.mean()
    est, _, err = run(pack, load_estimator_config(), p, 0.0, soc0=0.5, true_battery=aged, power=True)
    # the scales learnt (to 1 %: noise-free data, 1500 s of +-150 kW excitation; 1.300 / 0.800
    # measured) and no bias invented; the SOC the controller sees within 0.002 after 60 s
    assert est.resistance_scale == pytest.approx(1.3, rel=0.01)
    assert est.capacity_scale == pytest.approx(0.8, rel=0.01)
    assert abs(est.soc_bias) < 0.001
    assert np.sqrt(np.mean(err[60:] ** 2)) < 0.002
    # the same filter with the scales pinned (voltage trusted less under load instead, 0.3 R_b |I|)
    pinned = config(**PINNED, voltage_model_rel_std=0.3)
    _, _, err2 = run(pack, pinned, p, 0.0, soc0=0.5, true_battery=aged, power=True)
    assert np.sqrt(np.mean(err2[60:] ** 2)) > 0.005          # 0.0101 measured: the reason for the scales


# ----------------------------------------------------------------------------- observability
def test_the_bias_is_observable_through_the_ocv_slope_and_only_through_it():
    """z_soc = SOC + b and z_v = V_oc(SOC) + ...: (SOC, b) is determined iff dV_oc/dSOC != 0.
    A flat OCV curve leaves the bias exactly as unknown as its prior."""
    flat, _, err = run(linear_battery(0.0), config(**PINNED), CONSTANT, 0.02)
    # nothing informs b: it stays at its prior mean, and its variance does not fall below the
    # prior's (the reading shows SOC + b, the coulomb count SOC's change only: what b gains is
    # what SOC's random walk loses to the reading); at most the prior plus b's own random walk
    q = load_estimator_config().fused.q_soc_bias_per_sqrt_s
    assert abs(flat.soc_bias) < 1e-12
    assert SIGMA_B0 ** 2 <= flat.soc_bias_std ** 2 <= SIGMA_B0 ** 2 + q ** 2 * len(CONSTANT)
    assert err[-1] == pytest.approx(0.02, abs=1e-9)            # the controller would see the bias
    sloped, _, _ = run(linear_battery(100.0), config(**PINNED), CONSTANT, 0.02)
    assert sloped.soc_bias_std < SIGMA_B0 / 20                 # the slope: 0.03 -> 0.00043


def test_a_constant_current_cannot_tell_the_bias_from_the_resistance_a_current_step_can():
    """With the resistance scale free, a constant current shows k_R R0 I and s b as one constant
    voltage offset on a linear OCV: the filter must stay unsure (and say so); a current that changes
    separates them."""
    cfg = load_estimator_config()
    const, _, _ = run(linear_battery(), cfg, CONSTANT, 0.02)
    assert const.soc_bias_std > 0.01                           # 0.020 measured: still unknown
    assert abs(const.soc_bias - 0.02) <= 3 * const.soc_bias_std
    step, _, _ = run(linear_battery(), cfg, STEPS, 0.02)
    assert step.soc_bias_std < 0.002                           # 0.00136 measured
    assert step.soc_bias == pytest.approx(0.02, abs=2e-4)      # noise-free: within 1 % of the bias


def test_the_steady_state_covariance_is_the_riccati_solution_of_the_linear_model():
    """Long run at a small constant current on the linear pack, the other states nearly pinned:
    the filter's covariance of (SOC, b) must be the posterior of the discrete algebraic Riccati
    equation of the two-state model A = I, H = [[s, 0], [1, 1]] (scipy)."""
    fc = FilterConfig(sigma_bias0_a=1e-6, q_bias_a_per_sqrt_s=0.0, q_u1_v_per_sqrt_s=0.0)
    cfg = config(fc, **PINNED)
    i = -10.0
    est, _, _ = run(linear_battery(100.0), cfg, np.full(3000, i), 0.02, soc0=0.7)
    f = cfg.fused
    r_v = (fc.voltage_noise_std_v ** 2 + 0.07 ** 2 * fc.current_noise_std_a ** 2    # R0 = 0.07 Ohm
           + (f.voltage_model_rel_std * 0.1 * i) ** 2)                             # R_b = 0.1 Ohm
    H = np.array([[100.0, 0.0], [1.0, 1.0]])
    Q = np.diag([fc.q_soc_per_sqrt_s ** 2, f.q_soc_bias_per_sqrt_s ** 2])
    R = np.diag([r_v, f.soc_signal_std ** 2])
    prior = solve_discrete_are(np.eye(2), H.T, Q, R)
    K = prior @ H.T @ np.linalg.inv(H @ prior @ H.T + R)
    post = (np.eye(2) - K @ H) @ prior
    P = est.P[np.ix_([0, 3], [0, 3])]
    # 3 %: the RC voltage's uncertainty (from the current noise through R1) adds to the voltage
    # row what the two-state model leaves out (0.8 % measured after 3000 s; 50 time constants of b)
    np.testing.assert_allclose(P, post, rtol=0.03)


# ----------------------------------------------------------------------------- interface
def test_the_first_reading_initialises_the_state_and_the_guess_leaves_no_trace(pack):
    a = make_estimator("fused", pack, load_estimator_config())
    b = make_estimator("fused", pack, load_estimator_config())
    a.reset(0.9)
    b.reset(0.2)
    assert a.start(0.52) == b.start(0.52) == pytest.approx(0.52)          # z - b0, b0 = 0
    assert a.start(0.7) == pytest.approx(0.52)                             # only the first reading
    rc = RCBattery(pack)
    rc.reset(0.5, 0.0)
    for x in STEPS[:100]:
        v = rc.step_current(x, 1.0)
        a.step(x, v, True, 1.0, soc_reported=rc.soc + 0.02)
        b.step(x, v, True, 1.0, soc_reported=rc.soc + 0.02)
    np.testing.assert_array_equal(a.x, b.x)                                # bit-identical
    np.testing.assert_array_equal(a.P, b.P)


def test_missing_readings_and_samples_are_skipped_row_by_row(pack):
    est = make_estimator("fused", pack, load_estimator_config())
    est.reset(0.5)
    rc = RCBattery(pack)
    rc.reset(0.5, 0.0)
    assert est.step(-50.0, rc.step_current(-50.0, 1.0), True, 1.0, soc_reported=None) == pytest.approx(0.5, abs=1e-3)
    assert not est.started                                     # no reading yet: the guess is the prior
    p_b = est.P[3, 3]
    for k in range(50):                                        # readings, every 5th battery sample lost
        v = rc.step_current(-50.0, 1.0)
        lost = k % 5 == 0
        est.step(math.nan if lost else -50.0, math.nan if lost else v, not lost, 1.0,
                 soc_reported=rc.soc + 0.02 if k % 7 else None)
    assert est.started and est.n_held == 10 and est.n_skipped == 10
    assert est.n_soc_missing == 1 + 8                          # the first step and k = 0, 7, ..., 49
    assert np.all(np.isfinite(est.P)) and est.P[3, 3] < p_b    # the bias was learnt from what arrived


# ----------------------------------------------------------------------------- in the loop
def test_in_the_loop_the_fused_filter_gives_the_controller_the_true_soc(tmp_path):
    from emtmpc.sim.build import build_controller_node, build_plant_node
    from emtmpc.sim.spec import RunSpec

    path = short_cycle(tmp_path, 120)
    out = {}
    for est in ("truth", "fused", "ekf"):
        truth = {"soc_sensor_bias": 0.02} if est != "ekf" else {}
        spec = RunSpec(cycle=str(path), objective="fuel", strategy="rule", estimator=est,
                       plant={"truth": truth})
        plant, node = build_plant_node(spec), build_controller_node(spec)
        status, errs, readings = plant.reset(), [], []
        while status is not None:
            readings.append(status.soc_true)
            cmd = node.step(status)
            errs.append(node.last_diag.soc_est - plant.plant.soc)
            status = plant.step(cmd)
        out[est] = (np.array(errs), readings)
    # truth: the controller sees SOC + 0.02 throughout (round-off)
    np.testing.assert_allclose(out["truth"][0], 0.02, atol=1e-12)
    # fused: the same biased reading arrives, and the estimate is within 0.002 of the true SOC
    # after 60 s (0.0003 measured on the 1-RC plant: the voltage needs the first load changes)
    fused_err, fused_readings = out["fused"]
    assert all(r is not None for r in fused_readings)
    assert np.max(np.abs(fused_err[60:])) < 0.002
    assert all(r is None for r in out["ekf"][1])              # the EKF's plant sends no SOC signal


def test_the_open_loop_runner_scores_the_fused_filter(pack):
    """`emt estimate`'s runner: the shipped noisy sensors, a 10 % wrong guess (the fused filter
    starts from the reading instead), the SOC signal 0.02 high."""
    from emtmpc.sim.estimation_run import run_estimation

    n = 900
    t = np.arange(n)
    p = charge_pattern(n, 1.0, 4) - (25e3 + 5e3 * np.sin(t / 40.0))
    res = run_estimation(p - p.mean(), pack, load_estimator_config(), kind="fused", soc0_error=0.1, soc_bias=0.02)
    # issue 7's target (RMSE <= 0.5 % after 60 s) holds with the bias removed; NEES of the first
    # three states below the chi-square 95 % bound on most steps (a conservative filter: < dof)
    assert res["targets_met"] and res["rmse"] < 0.002
    assert res["nees_in_bounds_fraction"] > 0.95


def test_over_can_the_fused_filter_gets_the_same_signals(tmp_path):
    """`emt hil run` (plant and controller as processes on a virtual CAN bus): the SOC signal
    reaches the fused filter in PLANT_Oracle, current and voltage in PLANT_Battery."""
    import json
    import os
    import subprocess
    import sys

    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    path = short_cycle(tmp_path, 150)
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(f'cycle = "{path}"\nstrategy = "rule"\nobjective = "fuel"\nestimator = "fused"\n'
                         '[plant.truth]\nsoc_sensor_bias = 0.02\n')
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", "hil", "run",
                        "--spec", str(spec_file), "--json"], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": root}, cwd=root)
    assert p.returncode == 0, p.stderr[-2000:]
    over_can = json.loads(p.stdout)["metrics"]
    local = simulate(RunSpec(cycle=str(path), strategy="rule", objective="fuel", estimator="fused",
                             plant={"truth": {"soc_sensor_bias": 0.02}})).metrics
    # the CAN signals' resolution (0.01 A, 0.01 V, 1e-7 of SOC) is all that differs: +-0.005 V
    # through the OCV slope is +-7e-5 of SOC per sample before the filter averages it (1e-6
    # measured on both figures); the ideal sensor would end 0.0177 low and err by 0.02
    assert over_can["delta_soc"] == pytest.approx(local["delta_soc"], abs=1e-4)
    assert over_can["soc_est_rms_error"] == pytest.approx(local["soc_est_rms_error"], abs=1e-4)
    assert over_can["soc_est_rms_error"] < 0.005 and over_can["controller_errors"] == 0
