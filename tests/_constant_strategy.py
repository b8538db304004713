"""A trivial strategy, as a user would add one: one module (controller, options model, factory).

Its registry entry is one :func:`emtmpc.control.register_strategy` call (tests/test_registry.py).
It commands a constant engine operating point, whatever the demand.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from emtmpc.config import _Frozen
from emtmpc.control import Observation, Preview
from emtmpc.control.setup import ControllerSetup
from emtmpc.messages import Command
from emtmpc.units import rpm_to_rad_s


class ConstantOptions(_Frozen):
    speed_rpm: Annotated[float, Field(gt=0, le=4400)] = 2200.0
    torque_nm: Annotated[float, Field(ge=0, le=3300)] = 800.0


class ConstantController:
    name = "constant"

    def __init__(self, w_e: float, t_e: float) -> None:
        self.w_e, self.t_e = w_e, t_e

    def reset(self, soc0: float) -> None:
        return None

    def step(self, obs: Observation, preview: Preview) -> Command:
        return Command(w_e=self.w_e, t_e=self.t_e, source="rule")


def make_constant(setup: ControllerSetup, options: ConstantOptions) -> ConstantController:
    return ConstantController(float(rpm_to_rad_s(options.speed_rpm)), options.torque_nm)
