"""SOC estimation: the battery sensors and the Kalman filters (the plant's 1-RC battery, their
model, lives in :mod:`emtmpc.model.battery_rc` and is re-exported here).

Names are re-exported lazily (PEP 562), so ``from emtmpc.model.battery_rc import
RCBattery`` (the plant) does not import filterpy and scipy.stats (~seconds on a cold start).
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "EstimationError": "emtmpc.errors", "RCBattery": "emtmpc.model.battery_rc",
    "BatterySensors": "sensors", "SensorConfig": "sensors",
    "EstimatorConfig": "ekf", "FilterConfig": "ekf", "SocEKF": "ekf", "SocUKF": "ekf",
    "TruthEstimator": "ekf", "load_estimator_config": "ekf", "make_estimator": "ekf",
    "run_estimation": "run", "power_profile_from_cycle": "run",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'emtmpc.estimation' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod if "." in mod else f"emtmpc.estimation.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
