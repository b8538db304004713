"""The one controller seam: every strategy (rule-based, MPC, DP replay) implements
:class:`Controller`; the controller node (:mod:`emtmpc.sim.controller_node`) drives any of
them, in-process or over CAN. :class:`~emtmpc.messages.Command` lives in the neutral
:mod:`emtmpc.messages`.

Timing convention: step ``k`` decides the command for stage ``k``, the interval
``[t_k, t_k + dt]``. The demand of the current stage (the driver's request) is known when the
decision is taken; the future is known only through the :class:`Preview`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from emtmpc.messages import Command


@dataclass(frozen=True)
class Preview:
    """Demand over the horizon, index 0 = the current stage. SI units."""

    v: np.ndarray        # stage mean speed [m/s]
    a: np.ndarray        # acceleration [m/s^2]
    force: np.ndarray    # tractive force at the sprockets [N]
    p_d: np.ndarray      # driving power demand [W]
    p_c: np.ndarray      # electric demand [W]
    pattern: np.ndarray  # driving pattern per stage (0 low, 1 medium, 2 high), as the provider sees it
    dt: float
    source: str          # "perfect" or "predicted"

    @property
    def horizon(self) -> int:
        return len(self.v)


@dataclass(frozen=True)
class Observation:
    """What a controller receives each step: the estimate, never the plant's hidden state."""

    k: int
    t: float
    soc: float           # estimated (or true, with estimator 'truth') SOC
    w_e: float           # measured engine speed [rad/s]
    v: float             # measured vehicle speed at t_k [m/s]
    pattern: int         # causal driving-pattern classification at t_k


@runtime_checkable
class Controller(Protocol):
    name: str

    def reset(self, soc0: float) -> None:
        """Forget all state; the next step is stage 0 of a run whose initial (and, for a
        charge-sustaining strategy, target) SOC is ``soc0``: a setting of the run, never the
        estimate (that arrives in each step's observation, and an estimator may start off)."""

    def step(self, obs: Observation, preview: Preview) -> Command:
        """Return the command for stage ``obs.k``. Must not raise on numerical trouble."""
