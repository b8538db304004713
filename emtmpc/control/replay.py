"""DP replay: the DP's optimal policy as a :class:`~emtmpc.control.base.Controller`.

At step k and the observed SOC it takes the decision that minimises stage cost plus the
interpolated cost-to-go V*(k+1, .) (the DP's own Bellman step, at the off-grid SOC), so a
replay through the closed loop is the DP's forward rollout, and it stays optimal-in-feedback
when the plant or the estimate differs from the model.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

from emtmpc.config import _Frozen
from emtmpc.control.base import Observation, Preview
from emtmpc.control.setup import ControllerSetup, Need, OracleDPNeed
from emtmpc.messages import Command

log = logging.getLogger(__name__)


class DPReplay:
    name = "dp"

    def __init__(self, solution: Any) -> None:
        self.solution = solution

    def reset(self, soc0: float) -> None:
        return None

    def step(self, obs: Observation, preview: Preview) -> Command:
        k = min(obs.k, self.solution.problem.n - 1)
        w_e, t_e = self.solution.decision(k, obs.soc)
        return Command(w_e=w_e, t_e=t_e, source="dp")


class DPOptions(_Frozen):
    """Options of strategies ``dp`` and ``dp-fuel``: DP settings overrides ``dp`` (RunSpec's
    ``dp`` dict; validated by the calibration that solves it), the DP ``mode`` (default: ``fuel``
    under the fuel objective, else ``multi``: V of eq 16), ``name``."""

    dp: dict[str, float | int | str] = {}  # noqa: RUF012 -- pydantic copies defaults
    mode: Literal["multi", "fuel"] | None = None
    name: str = ""

    def dp_mode(self, setup: ControllerSetup) -> Literal["multi", "fuel"]:
        if self.mode is not None:
            return self.mode
        return "fuel" if setup.objective == "fuel" else "multi"

    def needs(self, setup: ControllerSetup) -> tuple[Need, ...]:
        overrides = tuple(sorted((k, v) for k, v in self.dp.items() if k != "mode"))
        return (OracleDPNeed(mode=self.dp_mode(setup), overrides=overrides),)


class DPFuelOptions(DPOptions):
    mode: Literal["multi", "fuel"] | None = "fuel"


def make_dp_replay(setup: ControllerSetup, options: DPOptions) -> DPReplay:
    """Replay the DP solution of the cycle under test (the setup's declared oracle input)."""
    mode = options.dp_mode(setup)
    name = options.name or ("dp" if mode == "multi" else "dp-fuel")
    replay = DPReplay(setup.require_oracle(name).require_solution(name))
    replay.name = name
    return replay
