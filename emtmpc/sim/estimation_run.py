"""Open-loop estimation runs: RC battery -> sensors -> filter, with error and consistency figures.

The battery is driven by a given profile (terminal power in W, or current in A), one value per
step of ``dt``. Until the closed loop exists, :func:`power_profile_from_cycle` builds a power
profile from a cycle file: ``p_s = -p_elec + pattern``, the cycle's electric demand drawn from
the battery plus a seeded charge/discharge pattern of +-150 kW standing in for what an energy
management strategy does, shifted to zero mean so that the run is charge-sustaining. The
closed-loop battery power (plant under a controller) will replace this profile; the filter and
the figures below do not change.

Figures (:func:`run_estimation`), all from the estimate after each step, at ``t = (k+1) dt``:

* ``rmse`` and ``max_error`` of SOC over ``t > settle_s`` (60 s): after convergence;
* ``convergence_time_s``: the first time after which ``|SOC error| < 1 %`` for the rest of the
  run (0 when it never leaves the band, ``None`` when it is outside at the end);
* NEES of the full state ``[SOC, U1, b]`` (dof 3; the true U1 and the true sensor bias are known
  in simulation) over the same ``t > settle_s`` window: its mean (3 for a consistent filter) and
  the fraction of steps below the one-sided 95 % bound ``chi2.ppf(0.95, 3) = 7.81`` (0.95 for
  a consistent filter); the same for SOC alone (dof 1) as ``nees_soc_*``. The plant's bias is
  constant and it has no model error, while the filter allows for drift and model error, so a
  mean below the dof means a (deliberately) conservative filter.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.stats import chi2

from emtmpc.config import load_model
from emtmpc.errors import CycleError, EstimationError
from emtmpc.estimation.ekf import EstimatorConfig, TruthEstimator
from emtmpc.estimation.factory import make_estimator
from emtmpc.estimation.fused import SocFusedEKF
from emtmpc.estimation.sensors import BatterySensors, SensorConfig
from emtmpc.model.battery_rc import RCBattery
from emtmpc.model.components import Battery

log = logging.getLogger(__name__)

RMSE_TARGET = 0.005        # issue 7: SOC RMSE <= 0.5 % after 60 s
SETTLE_S = 60.0
CONVERGED_BAND = 0.01      # |error| < 1 % for the convergence time
PATTERN_AMPLITUDE_W = 150e3
NEES_CONFIDENCE = 0.95


def charge_pattern(n: int, dt: float, seed: int, amplitude_w: float = PATTERN_AMPLITUDE_W,
                   segment_s: tuple[float, float] = (5.0, 40.0)) -> np.ndarray:
    """Seeded piecewise-constant battery power [W]: segments of 5-40 s, levels uniform in
    [-amplitude, +amplitude]. A stand-in for an energy-management strategy's charge/discharge."""
    rng = np.random.default_rng(seed)
    out = np.empty(n)
    k = 0
    while k < n:
        length = max(1, round(rng.uniform(*segment_s) / dt))
        out[k:k + length] = rng.uniform(-amplitude_w, amplitude_w)
        k += length
    return out


def power_profile_from_cycle(name_or_path: str | Path, seed: int = 0,
                             amplitude_w: float = PATTERN_AMPLITUDE_W) -> tuple[np.ndarray, float, str]:
    """Battery power profile [W] per stage of a cycle, its step [s] and the cycle's name.

    The cycle is read by :func:`emtmpc.cycles.load_cycle` (validated; only its electric demand
    is used, so no vehicle limits apply). Stage ``k`` holds the electric demand of sample ``k``
    (zero-order hold, as :func:`emtmpc.cycles.make_stages`).
    """
    from emtmpc.cycles import load_cycle

    cyc = load_cycle(name_or_path)
    t, p_elec, name = np.asarray(cyc.t_s), np.asarray(cyc.p_elec_w), cyc.name
    if t.size < 2:
        raise CycleError(f"cycle {name}: {t.size} sample(s); at least 2 are needed")
    steps = np.diff(t)
    dt = float(steps[0])
    if not (dt > 0 and np.allclose(steps, dt, rtol=0, atol=1e-6)):
        raise CycleError(f"cycle {name}: t_s must grow by a constant step > 0")
    n = t.size - 1
    p = -p_elec[:n] + charge_pattern(n, dt, seed, amplitude_w)
    p -= p.mean()
    return p, dt, name


def _convergence_time(t: np.ndarray, err: np.ndarray, err0: float, band: float) -> float | None:
    outside = np.flatnonzero(np.abs(err) >= band)
    if outside.size == 0:
        return 0.0 if abs(err0) < band else float(t[0])
    last = outside[-1]
    return None if last == err.size - 1 else float(t[last + 1])


def run_estimation(profile: np.ndarray, battery: Battery, cfg: EstimatorConfig, *,
                   quantity: Literal["power", "current"] = "power", kind: str = "ekf",
                   soc0_true: float | None = None, soc0_error: float = 0.1,
                   bias_a: float | None = None, dt: float = 1.0, seed: int = 0,
                   settle_s: float = SETTLE_S, drop_mask: np.ndarray | None = None,
                   soc_bias: float = 0.0) -> dict[str, Any]:
    """Simulate the RC battery over ``profile``, measure it, filter it, and score the filter.

    ``soc0_error`` is the error of the filter's initial guess (guess = true + error);
    ``bias_a`` overrides the sensors' current bias; ``seed`` the sensors' seed; ``soc_bias`` is
    the bias of the BMS's SOC signal the fused filter reads (it starts from the first reading,
    so ``soc0_error`` does not reach it; the NEES is that of its first three states). ``drop_mask``
    (bool array, True = drop) forces extra missing samples on top of the random dropout.
    Returns the figures described in the module docstring and the traces.
    """
    prof = np.asarray(profile, dtype=float).ravel()
    if prof.size == 0 or not np.all(np.isfinite(prof)):
        raise EstimationError(f"{quantity} profile must be a non-empty array of finite numbers")
    if quantity not in ("power", "current"):
        raise EstimationError(f"quantity {quantity!r} must be 'power' or 'current'")
    if not (math.isfinite(dt) and dt > 0):
        raise EstimationError(f"dt = {dt!r} s must be > 0")
    soc_true0 = float(battery.soc0 if soc0_true is None else soc0_true)
    guess = soc_true0 + float(soc0_error)
    if not (0.0 <= soc_true0 <= 1.0 and 0.0 <= guess <= 1.0):
        raise EstimationError(f"initial SOC {soc_true0} with guess error {soc0_error} gives a guess "
                              f"{guess:.3f} outside [0, 1]")
    scfg = cfg.sensors if bias_a is None else load_model(
        SensorConfig, "sensor bias", {**cfg.sensors.model_dump(), "current_bias_a": float(bias_a)})
    bias_true = scfg.current_bias_a
    mask = None if drop_mask is None else np.asarray(drop_mask, dtype=bool).ravel()
    if mask is not None and mask.size != prof.size:
        raise EstimationError(f"drop_mask has {mask.size} entries, the profile {prof.size}")

    plant = RCBattery(battery)
    plant.reset(soc_true0, 0.0)
    sensors = BatterySensors(scfg, seed=seed)
    est = make_estimator(kind, battery, cfg)  # type: ignore[arg-type]
    est.reset(guess)
    fused = est if isinstance(est, SocFusedEKF) else None
    if fused is not None:
        fused.start(soc_true0 + soc_bias)

    n = prof.size
    keys = ("soc_true", "soc_est", "soc_std", "u1_true", "u1_est", "bias_est", "i_true", "v_true",
            "nees", "nees_soc")
    tr = {k: np.empty(n) for k in keys}
    valid_tr = np.empty(n, dtype=bool)
    for k in range(n):
        if quantity == "power":
            i, v = plant.step_power(prof[k], dt)
        else:
            i, v = prof[k], plant.step_current(prof[k], dt)
        i_m, v_m, ok = sensors.measure(i, v)
        if mask is not None and mask[k]:
            i_m, v_m, ok = float("nan"), float("nan"), False
        # the Kalman filters see the measurements only; 'truth' is the ideal SOC sensor
        if isinstance(est, TruthEstimator):
            soc_hat = est.step(i_m, v_m, ok, dt, soc_true=plant.soc)
        elif fused is not None:
            soc_hat = fused.step(i_m, v_m, ok, dt, soc_reported=plant.soc + soc_bias)
        else:
            soc_hat = est.step(i_m, v_m, ok, dt)
        x, P = est.x, est.P[:3, :3]
        e = np.array([plant.soc - x[0], plant.u1 - x[1], bias_true - x[2]])
        if kind == "truth":
            nees = nees_soc = float("nan")
        else:
            nees = float(e @ np.linalg.solve(P, e))
            nees_soc = float(e[0] ** 2 / P[0, 0])
        tr["soc_true"][k], tr["soc_est"][k], tr["soc_std"][k] = plant.soc, soc_hat, est.soc_std
        tr["u1_true"][k], tr["u1_est"][k], tr["bias_est"][k] = plant.u1, x[1], x[2]
        tr["i_true"][k], tr["v_true"][k] = i, v
        tr["nees"][k], tr["nees_soc"][k] = nees, nees_soc
        valid_tr[k] = ok

    t = dt * np.arange(1, n + 1)
    err = tr["soc_est"] - tr["soc_true"]
    after = t > settle_s
    if not after.any():
        raise EstimationError(f"profile of {n} steps x {dt} s does not reach the {settle_s} s settling time")
    rmse = float(np.sqrt(np.mean(err[after] ** 2)))
    bound3, bound1 = chi2.ppf(NEES_CONFIDENCE, 3), chi2.ppf(NEES_CONFIDENCE, 1)
    nees_a, nees1_a = tr["nees"][after], tr["nees_soc"][after]
    res: dict[str, Any] = {
        "estimator": kind,
        "rmse": rmse,
        "max_error": float(np.max(np.abs(err[after]))),
        "convergence_time_s": _convergence_time(t, err, float(soc0_error), CONVERGED_BAND),
        "nees_mean": float(np.mean(nees_a)),
        "nees_in_bounds_fraction": float(np.mean(nees_a <= bound3)),
        "nees_dof": 3,
        "nees_bound": float(bound3),
        "nees_soc_mean": float(np.mean(nees1_a)),
        "nees_soc_in_bounds_fraction": float(np.mean(nees1_a <= bound1)),
        "targets_met": bool(rmse <= RMSE_TARGET),
        "rmse_target": RMSE_TARGET,
        "settle_s": settle_s,
        "n_steps": n,
        "dt_s": dt,
        "n_invalid": int(n - valid_tr.sum()),
        "soc0_true": soc_true0,
        "soc0_guess": guess,
        "bias_true_a": bias_true,
        "bias_est_final_a": float(tr["bias_est"][-1]),
        "soc_final_true": float(tr["soc_true"][-1]),
        "soc_final_est": float(tr["soc_est"][-1]),
        "traces": {"t_s": t, "valid": valid_tr, "soc_error": err, **tr},
    }
    if kind == "truth":
        for key in ("nees_mean", "nees_in_bounds_fraction", "nees_soc_mean", "nees_soc_in_bounds_fraction"):
            res[key] = float("nan")
    log.info("estimation %s: rmse %.5f, max %.5f after %g s, convergence %s s, NEES %.2f",
             kind, rmse, res["max_error"], settle_s, res["convergence_time_s"], res["nees_mean"])
    return res
