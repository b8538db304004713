"""1-RC Thevenin battery: the plant's "true" battery for the estimation loop.

Model (sign convention of :class:`emtmpc.model.components.Battery`: current and power are
positive when CHARGING)::

    V_t   = V_oc(SOC) + U1 + R0(SOC) I
    dU1/dt = -U1/tau + I/C1,   C1 = tau/R1(SOC)
    dSOC/dt = I / capacity_as

Exact discretisation over ``dt`` with the current held constant (zero-order hold) and the
resistances frozen at the start-of-step SOC::

    U1'  = e^(-dt/tau) U1 + R1 (1 - e^(-dt/tau)) I
    SOC' = SOC + I dt / capacity_as

The terminal voltage a step returns is sampled at the END of the interval, while the held current
still flows: ``V_t = V_oc(SOC') + U1' + R0(SOC') I``. This is what a sensor reads after the plant
has stepped, and it is the measurement model of :mod:`emtmpc.estimation.ekf` (predict, then
update). At DC (``U1 = R1 I``) the model reduces to the quasi-static ``V_oc + R_b I`` of the
controller's model, because ``R0 + R1 = R_b``.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from emtmpc.errors import EstimationError
from emtmpc.model.components import Battery

if TYPE_CHECKING:
    from emtmpc.units import Floats

log = logging.getLogger(__name__)


class RCBattery:
    """The plant's battery: state (SOC, U1), stepped by power or by current.

    SOC is not clamped (the plant is the truth; running it outside [0, 1] is the caller's
    business and is logged once as a warning); V_oc and R are held at the end values of their
    tables beyond the tables.
    """

    def __init__(self, battery: Battery) -> None:
        self.battery = battery
        self._soc = float(battery.soc0)
        self._u1 = 0.0
        self._warned = False

    # -- state -------------------------------------------------------------------------------
    def reset(self, soc: float, u1: float = 0.0) -> None:
        if not (math.isfinite(soc) and math.isfinite(u1)):
            raise EstimationError(f"RCBattery.reset: soc={soc!r}, u1={u1!r} must be finite")
        self._soc = float(soc)
        self._u1 = float(u1)
        self._warned = False

    @property
    def soc(self) -> float:
        return self._soc

    @property
    def u1(self) -> float:
        return self._u1

    # -- algebra -----------------------------------------------------------------------------
    def current_for_power(self, p_s: Floats, soc: Floats, u1: Floats) -> np.ndarray:
        """Current [A] (charging positive) that gives terminal power ``p_s`` [W].

        Solves ``(V_oc(SOC) + U1 + R0 I) I = P_s``, i.e. ``R0 I^2 + E I - P_s = 0`` with
        ``E = V_oc + U1``. The physical root is the one that goes to 0 with ``P_s`` (the other
        one is the far side of the power maximum ``E^2/(4 R0)``); it is written in the
        cancellation-free form ``I = 2 P_s / (E + sqrt(E^2 + 4 R0 P_s))``. nan where no real
        root exists (discharge beyond ``E^2/(4 R0)``) or ``E <= 0``. Broadcasts.
        """
        p = np.asarray(p_s, dtype=float)
        e = self.battery.v_oc(soc) + np.asarray(u1, dtype=float)
        r0 = self.battery.r0(soc)
        disc = e * e + 4.0 * r0 * p
        ok = (disc >= 0.0) & (e > 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            i = 2.0 * p / (e + np.sqrt(np.where(ok, disc, 0.0)))
        return np.where(ok, i, np.nan)

    def terminal_voltage(self, i: Floats, soc: Floats, u1: Floats) -> np.ndarray:
        """``V_oc(SOC) + U1 + R0(SOC) I`` [V]. Broadcasts."""
        return self.battery.v_oc(soc) + np.asarray(u1, dtype=float) + self.battery.r0(soc) * np.asarray(i, dtype=float)

    # -- stepping ----------------------------------------------------------------------------
    def step_current(self, i: float, dt: float) -> float:
        """Hold current ``i`` [A] for ``dt`` [s]; return the terminal voltage at the end [V]."""
        i = float(i)
        if not math.isfinite(i):
            raise EstimationError(f"RCBattery.step_current: current {i!r} A is not finite")
        if not dt > 0:
            raise EstimationError(f"RCBattery.step_current: dt = {dt!r} s must be > 0")
        b = self.battery
        a = math.exp(-dt / b.tau_rc)
        r1 = float(b.r1(self._soc))
        self._u1 = a * self._u1 + r1 * (1.0 - a) * i
        self._soc = self._soc + i * dt / b.capacity_as
        if not self._warned and not 0.0 <= self._soc <= 1.0:
            log.warning("true SOC left [0, 1]: %.4f", self._soc)
            self._warned = True
        return float(b.v_oc(self._soc)) + self._u1 + float(b.r0(self._soc)) * i

    def step_power(self, p_s: float, dt: float) -> tuple[float, float]:
        """Hold terminal power ``p_s`` [W] for ``dt`` [s] (current from the start-of-step state).

        Returns ``(i, v_t)``: the held current [A] and the end-of-step terminal voltage [V].
        Raises :class:`EstimationError` when the battery cannot deliver ``p_s``.
        """
        i = float(self.current_for_power(p_s, self._soc, self._u1))
        if not math.isfinite(i):
            e = float(self.battery.v_oc(self._soc)) + self._u1
            p_lim = e * e / (4.0 * float(self.battery.r0(self._soc)))
            raise EstimationError(f"RC battery: power {float(p_s) / 1e3:.1f} kW cannot be delivered at "
                                  f"SOC {self._soc:.3f} (limit -{p_lim / 1e3:.1f} kW)")
        return i, self.step_current(i, dt)
