"""Everything a strategy may know about the run before it starts: :class:`StrategyContext`.

One context is built per (cycle, vehicle, AHP preset, pattern config) and shared by every
strategy of a comparison, so that all of them are measured with the same model, the same stages
and the same per-stage weights (the weights of the OFFLINE pattern of each stage: the yardstick
of ``cost_v``). A causal strategy must not read ``stages`` beyond the current stage; the loop
hands it only an :class:`~emtmpc.control.base.Observation` and a preview, and the context is
there for set-up (a DP replay solves on ``stages``; a rule-based strategy reads its config).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emtmpc.ahp import AHPConfig, load_ahp, pattern_weights
from emtmpc.config import PatternConfig, VehicleConfig, load_patterns, load_vehicle
from emtmpc.cycles import Cycle, Stages, load_cycle, make_stages
from emtmpc.model.emt import EMTModel
from emtmpc.patterns import PATTERN_NAMES

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class StrategyContext:
    """The shared, read-only set-up of one run. SI units; arrays read-only."""

    vehicle_cfg: VehicleConfig
    model: EMTModel
    cycle: Cycle
    stages: Stages
    pattern_cfg: PatternConfig
    ahp_weights: dict[str, np.ndarray]   # {"low": (3,), "medium": (3,), "high": (3,)}
    weights: np.ndarray                  # (N, 3): weights of the offline pattern of each stage
    dt: float
    vehicle_name: str = "heavy_tracked"
    ahp_name: str = "paper"
    ahp_cfg: AHPConfig | None = None

    @property
    def n(self) -> int:
        return self.stages.n

    @property
    def soc0(self) -> float:
        return float(self.model.battery.soc0)


def stage_weights(pattern: np.ndarray, ahp_weights: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 3) weights: row k = the AHP weights of pattern ``pattern[k]`` (0 low, 1 medium, 2 high)."""
    table = np.stack([np.asarray(ahp_weights[name], dtype=float) for name in PATTERN_NAMES])
    return table[np.asarray(pattern, dtype=int)]


def explicit_weights(weights: dict[str, Any]) -> dict[str, np.ndarray]:
    """Weights per pattern given explicitly: every pattern, three non-negative numbers summing to
    1 (within 1e-6), used as given."""
    from emtmpc.errors import ConfigError

    out = {}
    for name in PATTERN_NAMES:
        if name not in weights:
            raise ConfigError(f"ahp_weights: pattern '{name}' missing; give all of {', '.join(PATTERN_NAMES)}")
        w = np.asarray(weights[name], dtype=float)
        if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w < 0) or abs(w.sum() - 1) > 1e-6:
            raise ConfigError(f"ahp_weights.{name} = {list(np.ravel(weights[name]))}: need three "
                              f"non-negative numbers summing to 1")
        out[name] = w.copy()
    return out


def make_context(cycle: str | Path | Cycle = "reference",
                 vehicle: str | Path | VehicleConfig = "heavy_tracked",
                 ahp: str | Path = "paper", patterns: str | Path | PatternConfig = "default", *,
                 vehicle_overrides: dict | None = None,
                 ahp_weights: dict[str, Any] | None = None,
                 vehicle_name: str = "") -> StrategyContext:
    """Load vehicle, cycle, pattern config and AHP preset; build stages and per-stage weights.

    The cycle is validated against the vehicle's acceleration, deceleration and top-speed limits.
    ``vehicle`` and ``patterns`` may be validated configs instead of names (``vehicle_name``
    then labels the vehicle). ``vehicle_overrides`` replace dotted vehicle keys; ``ahp_weights``
    replace the preset's weights per pattern (each summing to 1).
    """
    vcfg = vehicle if isinstance(vehicle, VehicleConfig) else load_vehicle(vehicle, vehicle_overrides)
    model = EMTModel.from_config(vcfg)
    if not isinstance(cycle, Cycle):
        body = vcfg.vehicle
        cycle = load_cycle(cycle, max_accel_m_s2=body.max_accel_m_s2,
                           max_decel_m_s2=body.max_decel_m_s2, max_speed_kmh=body.max_speed_kmh)
    pcfg = patterns if isinstance(patterns, PatternConfig) else load_patterns(patterns)
    stages = make_stages(cycle, model.longitudinal, pcfg)
    acfg = load_ahp(ahp)
    aw = pattern_weights(acfg) if ahp_weights is None else explicit_weights(ahp_weights)
    vehicle_name = vehicle_name or Path(str(vehicle)).stem
    for w in aw.values():
        w.setflags(write=False)
    weights = stage_weights(stages.pattern, aw)
    weights.setflags(write=False)
    log.info("context: cycle %s (%d stages), vehicle %s, ahp %s", cycle.name, stages.n,
             Path(str(vehicle)).stem, Path(str(ahp)).stem)
    return StrategyContext(vehicle_cfg=vcfg, model=model, cycle=cycle, stages=stages,
                           pattern_cfg=pcfg, ahp_weights=aw, weights=weights, dt=float(cycle.dt),
                           vehicle_name=vehicle_name, ahp_name=Path(str(ahp)).stem,
                           ahp_cfg=acfg)
