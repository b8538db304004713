"""Any of the estimators by name: the filters of :mod:`.ekf` and the fused filter of
:mod:`.fused`, which builds on them (kept here so that neither module imports the other for it).
"""

from __future__ import annotations

from typing import Literal, Union

from emtmpc.errors import EstimationError
from emtmpc.estimation.ekf import (
    KINDS,
    EstimatorConfig,
    FilterConfig,
    FusedConfig,
    SocEKF,
    SocUKF,
    TruthEstimator,
)
from emtmpc.estimation.fused import SocFusedEKF
from emtmpc.model.components import Battery

Estimator = Union[SocEKF, SocUKF, TruthEstimator, SocFusedEKF]     # noqa: UP007 -- a runtime alias


def make_estimator(kind: Literal["ekf", "ukf", "truth", "fused"], battery: Battery,
                   cfg: EstimatorConfig | FilterConfig | None = None) -> Estimator:
    """Build an estimator by name; ``cfg`` defaults to the built-in filter figures (the fused
    filter takes its ``[fused]`` figures from an :class:`EstimatorConfig`, else the defaults)."""
    fcfg = cfg.filter if isinstance(cfg, EstimatorConfig) else (cfg or FilterConfig())
    if kind == "fused":
        return SocFusedEKF(battery, fcfg, cfg.fused if isinstance(cfg, EstimatorConfig) else FusedConfig())
    if kind == "ekf":
        return SocEKF(battery, fcfg)
    if kind == "ukf":
        return SocUKF(battery, fcfg)
    if kind == "truth":
        return TruthEstimator(battery, fcfg)
    raise EstimationError(f"estimator kind {kind!r} unknown; choose one of {', '.join(KINDS)}")
