"""What a strategy is built from: the ECU's calibration, and the one declared oracle input.

:class:`ControllerSetup` is everything an ECU would be flashed with before the vehicle moves: the
vehicle model and its configuration, the pattern division, the AHP weights per pattern, the
rule-based fallback's thresholds, the objective, the stage length. It holds no drive-cycle arrays
and no plant. The only way a strategy sees the cycle under test is :class:`OracleInput`, which a
run declares explicitly for the strategies that need it (``dp`` replay and ``mpc-oracle``: the
future demand and the same cycle's V*) and which the CAN layer can carry or refuse.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from emtmpc.config import PatternConfig, VehicleConfig
    from emtmpc.context import StrategyContext
    from emtmpc.control.rule import RuleConfig
    from emtmpc.model.emt import EMTModel

Objective = Literal["paper", "fuel"]


@dataclass(frozen=True, eq=False)
class OracleInput:
    """The declared non-causal input: the cycle under test with its stages and offline weights."""

    context: "StrategyContext"


@dataclass(frozen=True, eq=False)
class ControllerSetup:
    """The calibration a controller node is built from (no cycle arrays, no plant)."""

    vehicle_cfg: "VehicleConfig"
    model: "EMTModel"
    pattern_cfg: "PatternConfig"
    ahp_weights: dict[str, np.ndarray]      # {"low": (3,), "medium": (3,), "high": (3,)}
    rule_cfg: "RuleConfig"                  # thresholds of the one rule-based fallback
    dt: float
    vehicle_name: str = "heavy_tracked"
    ahp_name: str = "paper"
    objective: Objective = "paper"
    cycle_name: str = ""                    # name of the cycle under test (never its data):
    #                                         training sets exclude it
    oracle: OracleInput | None = None

    @property
    def soc0(self) -> float:
        return float(self.model.battery.soc0)

    def require_oracle(self, strategy: str) -> "StrategyContext":
        """The oracle's context, or a ConfigError naming the strategy that needs it."""
        from emtmpc.errors import ConfigError

        if self.oracle is None:
            raise ConfigError(f"strategy {strategy!r} needs the oracle input (the cycle under "
                              f"test), which this run does not provide")
        return self.oracle.context


def setup_from_context(ctx: "StrategyContext", rule_cfg: "RuleConfig", *,
                       objective: Objective = "paper", oracle: bool = False) -> ControllerSetup:
    """The controller setup of a run on ``ctx``; the oracle input only when ``oracle``."""
    return ControllerSetup(vehicle_cfg=ctx.vehicle_cfg, model=ctx.model, pattern_cfg=ctx.pattern_cfg,
                           ahp_weights=ctx.ahp_weights, rule_cfg=rule_cfg, dt=float(ctx.dt),
                           vehicle_name=ctx.vehicle_name, ahp_name=ctx.ahp_name,
                           objective=objective, cycle_name=ctx.cycle.name,
                           oracle=OracleInput(ctx) if oracle else None)
