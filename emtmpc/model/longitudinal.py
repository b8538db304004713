"""Longitudinal dynamics of a tracked vehicle.

Tractive force at the sprockets (Wong, Theory of Ground Vehicles, ch. 4):

    F = m g (f cos(theta) + sin(theta)) + 1/2 rho C_d A v^2 + delta m a,     P_d = F v

with f the track-ground resistance coefficient, theta = atan(grade), delta the rotating-mass
factor. For a stage between two cycle samples the force is evaluated at the mean speed
v = (v0 + v1)/2 with a = (v1 - v0)/dt, so that ``delta m a v dt`` equals the kinetic-energy
change ``delta m (v1^2 - v0^2)/2`` exactly: energy is conserved stage by stage.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from emtmpc.config import VehicleBody

if TYPE_CHECKING:
    from emtmpc.units import Floats


@dataclass(frozen=True)
class Longitudinal:
    mass: float
    delta: float
    radius: float
    cd_a: float
    rho: float
    g: float

    @classmethod
    def from_config(cls, body: VehicleBody) -> Longitudinal:
        return cls(mass=body.mass_kg, delta=body.rotating_mass_factor, radius=body.sprocket_radius_m,
                   cd_a=body.drag_coeff * body.frontal_area_m2, rho=body.air_density_kg_m3,
                   g=body.gravity_m_s2)

    def force(self, v: Floats, a: Floats, f: Floats, grade_pct: Floats = 0.0) -> np.ndarray:
        """Tractive force [N] at speed v [m/s], acceleration a [m/s^2], resistance coeff f."""
        v = np.asarray(v, dtype=float)
        theta = np.arctan(np.asarray(grade_pct, dtype=float) / 100.0)
        rolling = self.mass * self.g * (np.asarray(f, dtype=float) * np.cos(theta) + np.sin(theta))
        # Rolling and grade resistance only act while moving (at rest the brakes hold the vehicle
        # without power, on a grade too; reverse driving, v < 0, is not modelled: cycles reject it).
        rolling = np.where(v > 0.0, rolling, 0.0)
        aero = 0.5 * self.rho * self.cd_a * v * np.abs(v)
        inertia = self.delta * self.mass * np.asarray(a, dtype=float)
        return rolling + aero + inertia

    def power(self, v: Floats, a: Floats, f: Floats, grade_pct: Floats = 0.0) -> np.ndarray:
        """Demanded driving power P_d [W] (positive: traction, negative: braking)."""
        return self.force(v, a, f, grade_pct) * np.asarray(v, dtype=float)

    def stage(self, v0: Floats, v1: Floats, dt: float, f: Floats, grade_pct: Floats = 0.0,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mean speed, acceleration, force and power of the stage from v0 to v1 over dt."""
        v0 = np.asarray(v0, dtype=float)
        v1 = np.asarray(v1, dtype=float)
        vm = 0.5 * (v0 + v1)
        a = (v1 - v0) / dt
        force = self.force(vm, a, f, grade_pct)
        return vm, a, force, force * vm
