"""SOC estimation on the ECU: the Kalman filters and the battery sensors' model.

The plant's 1-RC battery is :mod:`emtmpc.model.battery_rc` (the filters never import it); the
offline open-loop runner is :mod:`emtmpc.sim.estimation_run` and the timing benchmark
:mod:`emtmpc.bench_ekf` (both outside the ECU layer). Names are re-exported lazily (PEP 562), so
importing the package does not import filterpy and scipy.stats (~seconds on a cold start).
"""

from __future__ import annotations

import importlib
from typing import Any

#: every estimator a run can name (RunSpec.estimator)
ESTIMATORS = ("truth", "ekf", "ukf", "fused")
#: the estimators that read the BMS's SOC signal (``PlantStatus.soc_true``, which carries the
#: plant's ``soc_sensor_bias``): the ideal sensor itself and the fused filter
READS_SOC_SENSOR = ("truth", "fused")

_WHERE = {
    "EstimationError": "emtmpc.errors",
    "BatterySensors": "sensors", "SensorConfig": "sensors",
    "EstimatorConfig": "ekf", "FilterConfig": "ekf", "FusedConfig": "ekf", "SocEKF": "ekf", "SocUKF": "ekf",
    "TruthEstimator": "ekf", "load_estimator_config": "ekf", "make_estimator": "factory",
    "SocFusedEKF": "fused",
}

__all__ = sorted([*_WHERE, "ESTIMATORS", "READS_SOC_SENSOR"])


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'emtmpc.estimation' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod if "." in mod else f"emtmpc.estimation.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
