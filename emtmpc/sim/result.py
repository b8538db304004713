"""The result of one closed-loop run: :class:`Trace` (per-stage arrays) and :class:`SimResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True, eq=False)
class Trace:
    """Per-stage arrays of one run (length N unless noted). SI units."""

    t: np.ndarray            # stage start time t_k [s]
    v: np.ndarray            # stage mean speed [m/s]
    soc: np.ndarray          # true SOC at t_k
    soc_next: np.ndarray     # true SOC at t_k + dt
    soc_est: np.ndarray      # SOC the controller saw at t_k
    w_e_meas: np.ndarray     # engine speed the controller saw at t_k [rad/s]
    pattern: np.ndarray      # causal pattern the controller saw (int8)
    pattern_offline: np.ndarray  # offline pattern of the stage (int8), the weights' pattern
    source: np.ndarray       # command source per stage (str)
    step_time_s: np.ndarray  # wall time of the strategy's step [s] (time.perf_counter)
    jn: np.ndarray           # (N, 3) normalised objectives J1..J3 of the plant's point
    v_cost: np.ndarray       # V = weights_k . jn_k per stage
    projected: np.ndarray    # bool: the plant projected the command
    plant: dict[str, np.ndarray]  # every numeric PlantStep field (w_e, t_e, p_e, p_s, ...)

    def __getattr__(self, name: str) -> np.ndarray:
        plant = self.__dict__.get("plant")
        if plant is not None and name in plant:
            return plant[name]
        raise AttributeError(name)

    @property
    def n(self) -> int:
        return int(self.t.size)


@dataclass(eq=False)
class SimResult:
    strategy: str
    cycle: str
    vehicle: str
    dt: float
    soc0: float
    trace: Trace
    controller_errors: int = 0
    violations: list[str] = field(default_factory=list)    # plant projection notes (first ones)
    error_messages: list[str] = field(default_factory=list)  # controller errors (first ones)
    options: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    soc_window: tuple[float, float] = (0.0, 1.0)
    spec: Any = None                 # the RunSpec of the run

    @property
    def soc_final(self) -> float:
        return float(self.trace.soc_next[-1])

    def __getattr__(self, name: str) -> np.ndarray:
        trace = self.__dict__.get("trace")
        if trace is not None:
            return getattr(trace, name)
        raise AttributeError(name)
