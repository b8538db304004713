"""Time one EKF update (predict + update) of the SOC filter; print median and p99 in us as JSON.

    emt bench ekf [--steps 20000] [--no-generic] [--ukf] [--json]
    python -m emtmpc.bench_ekf [--steps 20000] [--no-generic] [--ukf]

Inputs are realistic: the RC battery under a +-150 kW pattern, measured by the default sensors
(1 % dropped samples, i.e. ~1 % of the steps are predict-only). Each step is timed alone with
``perf_counter_ns``; the garbage collector is off during the timed loop. Besides
:class:`SocEKF` (filterpy's ExtendedKalmanFilter with the scalar-measurement ``update``), the
same filter is timed with filterpy's generic ``ExtendedKalmanFilter.update`` (scipy ``inv`` of
the 1x1 innovation covariance) for comparison. The load average is reported because these
figures are only meaningful on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from emtmpc.config import load_vehicle
from emtmpc.errors import ConfigError
from emtmpc.estimation import BatterySensors, SocEKF, load_estimator_config, make_estimator
from emtmpc.model.battery_rc import RCBattery
from emtmpc.model.components import Battery
from emtmpc.sim.estimation_run import charge_pattern
from emtmpc.timing import time_calls

TARGET_US = 50.0


def _inputs(battery: Battery, cfg, n: int, seed: int = 0) -> list[tuple[float, float, bool]]:
    plant = RCBattery(battery)
    plant.reset(battery.soc0)
    sensors = BatterySensors(cfg.sensors, seed=seed)
    p = charge_pattern(n, 1.0, seed)
    p -= p.mean()
    out = []
    for k in range(n):
        i, v = plant.step_power(p[k], 1.0)
        out.append(sensors.measure(i, v))
    return out


def _time(est, warm, data) -> np.ndarray:
    """Per-step time [us] of ``est.step`` over ``data`` after the ``warm`` steps."""
    return time_calls(est.step, [(*d, 1.0) for d in data], warmup=[(*d, 1.0) for d in warm])


def _stats(us: np.ndarray) -> dict[str, float]:
    return {"median_us": round(float(np.median(us)), 2), "p99_us": round(float(np.percentile(us, 99)), 2),
            "mean_us": round(float(us.mean()), 2)}


class _GenericUpdateEKF(SocEKF):
    """The same filter, but with filterpy's generic (unspecialised) update."""

    def reset(self, soc0_guess: float) -> None:
        super().reset(soc0_guess)
        kf = self.kf
        kf.update = lambda z, HJ, Hx, R=None, args=(), hx_args=(): ExtendedKalmanFilter.update(
            kf, np.array([z]), HJ, Hx, R=R, args=args, hx_args=hx_args)


def _calibration_us() -> float:
    """Median time of one 3x3 @ 3x3 numpy product here: the unit of what the step costs."""
    a, b = np.eye(3), np.ones((3, 3))
    ts = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        a @ b
        ts.append(time.perf_counter_ns() - t0)
    return round(float(np.median(ts)) / 1e3, 3)


def bench_ekf(steps: int = 20000, generic: bool = True, ukf: bool = False) -> dict:
    if steps < 10000:
        raise ConfigError(f"bench ekf: steps={steps} below the minimum 10000 (p99 needs >= 100 samples in the tail)")
    battery = Battery.from_config(load_vehicle().battery)
    cfg = load_estimator_config()
    data = _inputs(battery, cfg, steps + 200)
    warm, timed = data[:200], data[200:]

    est = make_estimator("ekf", battery, cfg)
    est.reset(battery.soc0 + 0.1)
    ekf = _stats(_time(est, warm, timed))
    res: dict[str, Any] = {"benchmark": "ekf_step (predict + update)", "steps": len(timed), "target_us": TARGET_US,
           **ekf, "target_met": ekf["median_us"] <= TARGET_US,
           "python": platform.python_version(), "numpy": np.__version__,
           "cpus": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2),
           "numpy_3x3_matmul_median_us": _calibration_us()}
    if generic:
        gen = _GenericUpdateEKF(battery, cfg.filter)
        gen.reset(battery.soc0 + 0.1)
        res["filterpy_generic_update"] = _stats(_time(gen, warm, timed))
    if ukf:
        u = make_estimator("ukf", battery, cfg)
        u.reset(battery.soc0 + 0.1)
        res["ukf"] = _stats(_time(u, warm, timed[:2000]))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--no-generic", action="store_true", help="skip the filterpy-generic comparison")
    ap.add_argument("--ukf", action="store_true", help="also time the UKF (2000 steps)")
    args = ap.parse_args(argv)
    try:
        res = bench_ekf(args.steps, not args.no_generic, args.ukf)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
