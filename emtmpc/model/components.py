"""Powertrain components of the EMT (paper §2), vectorised with numpy broadcasting.

SI units everywhere: W, N*m, rad/s, V, A, Ohm, s. Every method takes scalars or arrays
(:data:`Floats`) and returns an array, annotated ``np.ndarray`` as numpy's own stubs type
arithmetic on arrays (a 0-d result comes back as a numpy scalar).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from emtmpc.config import Battery as BatteryCfg
from emtmpc.config import Engine as EngineCfg
from emtmpc.config import Machine as MachineCfg
from emtmpc.config import Planetary as PlanetaryCfg
from emtmpc.units import KW, rpm_to_rad_s

if TYPE_CHECKING:
    from emtmpc.units import Floats


@dataclass(frozen=True)
class Engine:
    """Diesel engine: full-load torque curve and a Willans-type fuel model.

    ``P_fuel = (T w + c1 w + c2 w^2) / e(w)``, ``e(w) = e_max - e_q ((w - w_opt)/w_opt)^2``
    (Guzzella & Sciarretta, §3.2). Fuel rate ``P_fuel / LHV`` in g/s.
    """

    w_min: float
    w_max: float
    curve_w: np.ndarray
    curve_t: np.ndarray
    lhv_j_per_g: float
    e_max: float
    e_quad: float
    w_opt: float
    c1: float
    c2: float
    tau_speed: float

    @classmethod
    def from_config(cls, c: EngineCfg) -> Engine:
        return cls(w_min=rpm_to_rad_s(c.n_idle_rpm), w_max=rpm_to_rad_s(c.n_max_rpm),
                   curve_w=rpm_to_rad_s(np.asarray(c.full_load_speed_rpm)),
                   curve_t=np.asarray(c.full_load_torque_nm, dtype=float),
                   lhv_j_per_g=c.fuel_lhv_mj_kg * 1e3, e_max=c.willans_e_max,
                   e_quad=c.willans_e_quad, w_opt=rpm_to_rad_s(c.willans_n_opt_rpm),
                   c1=c.friction_c1_w_per_rad_s, c2=c.friction_c2_w_per_rad_s2,
                   tau_speed=c.speed_time_constant_s)

    def t_max(self, w: Floats) -> np.ndarray:
        """Full-load (external characteristic) torque [N*m] at speed w [rad/s]."""
        return np.interp(w, self.curve_w, self.curve_t)

    def p_max(self, w: Floats) -> np.ndarray:
        """P_emax(n_e): maximum power [W] at the present speed."""
        return self.t_max(w) * np.asarray(w, dtype=float)

    def efficiency_indicated(self, w: Floats) -> np.ndarray:
        x = (np.asarray(w, dtype=float) - self.w_opt) / self.w_opt
        return self.e_max - self.e_quad * x * x

    def friction_power(self, w: Floats) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        return self.c1 * w + self.c2 * w * w

    def fuel_power(self, w: Floats, t: Floats) -> np.ndarray:
        """Chemical fuel power [W] at speed w [rad/s] and brake torque t [N*m] (t >= 0)."""
        w = np.asarray(w, dtype=float)
        return (np.asarray(t, dtype=float) * w + self.friction_power(w)) / self.efficiency_indicated(w)

    def fuel_rate(self, w: Floats, t: Floats) -> np.ndarray:
        """Fuel mass rate [g/s]."""
        return self.fuel_power(w, t) / self.lhv_j_per_g


@dataclass(frozen=True)
class Machine:
    """Electric machine with inverter: torque/power envelope and a physical loss model.

    ``P_loss = kc T^2 + ki |w| + kw |w|^3 + C`` (Larminie & Lowry §7.4); electric power
    ``P_el = T w + P_loss`` in both quadrants, which is the paper's ``P * eta^(-sgn P)`` with
    ``eta`` derived from the loss (:meth:`efficiency`).
    """

    t_max: float
    p_max: float
    w_max: float
    gear: float
    kc: float
    ki: float
    kw: float
    c0: float

    @classmethod
    def from_config(cls, c: MachineCfg) -> Machine:
        return cls(t_max=c.t_max_nm, p_max=c.p_max_kw * KW, w_max=rpm_to_rad_s(c.n_max_rpm),
                   gear=c.gear_ratio, kc=c.loss_copper_w_per_nm2, ki=c.loss_iron_w_per_rad_s,
                   kw=c.loss_windage_w_per_rad_s3, c0=c.loss_const_w)

    def t_envelope(self, w: Floats) -> np.ndarray:
        """Maximum torque magnitude [N*m] at speed w (constant torque, then constant power)."""
        aw = np.abs(np.asarray(w, dtype=float))
        with np.errstate(divide="ignore"):
            return np.minimum(self.t_max, np.where(aw > 0, self.p_max / np.maximum(aw, 1e-300), np.inf))

    def p_gen_max(self, w: Floats) -> np.ndarray:
        """Generating capability [W] at the present speed (P_Amax, P_Bmax of eq 5/14)."""
        return self.t_envelope(w) * np.abs(np.asarray(w, dtype=float))

    def loss(self, w: Floats, t: Floats) -> np.ndarray:
        aw = np.abs(np.asarray(w, dtype=float))
        t = np.asarray(t, dtype=float)
        return self.kc * t * t + self.ki * aw + self.kw * aw ** 3 + self.c0

    def p_elec(self, w: Floats, t: Floats) -> np.ndarray:
        """Electric power drawn from the bus [W] (negative when generating)."""
        return np.asarray(t, dtype=float) * np.asarray(w, dtype=float) + self.loss(w, t)

    def efficiency(self, w: Floats, t: Floats) -> np.ndarray:
        """eta of eq (1): P_el = P_mech * eta^(-sgn P_mech). Undefined (nan) at P_mech = 0."""
        p = np.asarray(t, dtype=float) * np.asarray(w, dtype=float)
        ap = np.abs(p)
        loss = self.loss(w, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(p > 0, ap / (ap + loss), np.where(p < 0, (ap - loss) / ap, np.nan))

    def torque_for_p_elec(self, w: Floats, p_el: Floats) -> np.ndarray:
        """Torque whose electric power at speed w is p_el (root of smallest magnitude).

        Solves ``kc T^2 + w T + (ki|w| + kw|w|^3 + C - p_el) = 0``; nan where no real root.
        """
        w = np.asarray(w, dtype=float)
        aw = np.abs(w)
        c = self.ki * aw + self.kw * aw ** 3 + self.c0 - np.asarray(p_el, dtype=float)
        disc = w * w - 4.0 * self.kc * c
        with np.errstate(invalid="ignore"):
            sq = np.sqrt(disc)
        # smallest-magnitude root: (-w + sgn(w) sqrt(disc)) / (2 kc), written stably
        s = np.where(w >= 0, 1.0, -1.0)
        denom = -w - s * sq
        with np.errstate(divide="ignore", invalid="ignore"):
            root = np.where(np.abs(denom) > 0, 2.0 * c / denom, -c / np.where(w == 0, np.inf, w))
        return np.where(disc >= 0, root, np.nan)


@dataclass(frozen=True)
class Battery:
    """Internal-resistance battery with V_oc(SOC) and R_b(SOC); eq (11) for the SOC change.

    Power P_S at the terminals is positive when charging. The current solves
    ``V_oc I + R I^2 = P_S``: ``I = (sqrt(V_oc^2 + 4 P_S R) - V_oc) / (2 R)``, and
    ``dSOC = I dt / (3600 C_b)``, which for dt = 1 s is eq (11).
    """

    capacity_ah: float
    ocv_soc: np.ndarray
    ocv_v: np.ndarray
    r_soc: np.ndarray
    r_ohm: np.ndarray
    r1_fraction: float
    tau_rc: float
    p_dis_rated: float
    p_ch_max: float
    i_max: float
    soc_min: float
    soc_max: float
    soc0: float

    @classmethod
    def from_config(cls, c: BatteryCfg) -> Battery:
        return cls(capacity_ah=c.capacity_ah, ocv_soc=np.asarray(c.ocv_soc, dtype=float),
                   ocv_v=np.asarray(c.ocv_v, dtype=float), r_soc=np.asarray(c.r_soc, dtype=float),
                   r_ohm=np.asarray(c.r_internal_ohm, dtype=float), r1_fraction=c.rc_r1_fraction,
                   tau_rc=c.rc_tau_s, p_dis_rated=c.p_discharge_max_kw * KW,
                   p_ch_max=c.p_charge_max_kw * KW, i_max=c.i_max_a, soc_min=c.soc_min,
                   soc_max=c.soc_max, soc0=c.soc0)

    @property
    def capacity_as(self) -> float:
        """Capacity in ampere-seconds."""
        return self.capacity_ah * 3600.0

    def v_oc(self, soc: Floats) -> np.ndarray:
        return np.interp(soc, self.ocv_soc, self.ocv_v)

    def dv_oc_dsoc(self, soc: Floats) -> np.ndarray:
        """Slope of V_oc(SOC) [V per unit SOC] (piecewise constant)."""
        soc = np.asarray(soc, dtype=float)
        i = np.clip(np.searchsorted(self.ocv_soc, soc, side="right") - 1, 0, len(self.ocv_soc) - 2)
        return (self.ocv_v[i + 1] - self.ocv_v[i]) / (self.ocv_soc[i + 1] - self.ocv_soc[i])

    def r(self, soc: Floats) -> np.ndarray:
        return np.interp(soc, self.r_soc, self.r_ohm)

    def r0(self, soc: Floats) -> np.ndarray:
        return (1.0 - self.r1_fraction) * self.r(soc)

    def r1(self, soc: Floats) -> np.ndarray:
        return self.r1_fraction * self.r(soc)

    def p_dis_max(self, soc: Floats) -> np.ndarray:
        """P_Smax(SOC): maximum discharge power [W] (rated, derated by the current limit)."""
        v = self.v_oc(soc)
        return np.minimum(self.p_dis_rated, self.i_max * v - self.r(soc) * self.i_max ** 2)

    def current(self, p_s: Floats, soc: Floats) -> np.ndarray:
        """Current [A] (positive charging) for terminal power p_s; nan beyond V_oc^2/(4R)."""
        v = self.v_oc(soc)
        r = self.r(soc)
        disc = v * v + 4.0 * np.asarray(p_s, dtype=float) * r
        with np.errstate(invalid="ignore"):
            return np.where(disc >= 0, (np.sqrt(np.maximum(disc, 0.0)) - v) / (2.0 * r), np.nan)

    def dsoc(self, p_s: Floats, soc: Floats, dt: float = 1.0) -> np.ndarray:
        """SOC change over dt for terminal power p_s: eq (11) scaled by dt."""
        return self.current(p_s, soc) * dt / self.capacity_as

    def terminal_voltage(self, p_s: Floats, soc: Floats) -> np.ndarray:
        return self.v_oc(soc) + self.r(soc) * self.current(p_s, soc)


@dataclass(frozen=True)
class Planetary:
    """Single planetary set, ideal: Willis ``(1+k) w_c = w_s + k w_r``.

    Topology: engine -> carrier through ratio ``i_e`` (``w_c = w_e / i_e``, ``T_c = i_e T_e``),
    machine A on the sun, ring = output shaft. Torque balance of the ideal set:
    ``T_s = -T_c/(1+k)``, ``T_r = k T_c/(1+k)`` (the ring torque delivered to the output).
    """

    k: float
    i_e: float

    @classmethod
    def from_config(cls, c: PlanetaryCfg) -> Planetary:
        return cls(k=c.ring_sun_ratio, i_e=c.engine_carrier_ratio)

    def carrier_speed(self, w_e: Floats) -> np.ndarray:
        return np.asarray(w_e, dtype=float) / self.i_e

    def sun_speed(self, w_c: Floats, w_r: Floats) -> np.ndarray:
        return (1.0 + self.k) * np.asarray(w_c, dtype=float) - self.k * np.asarray(w_r, dtype=float)

    def carrier_torque(self, t_e: Floats) -> np.ndarray:
        return self.i_e * np.asarray(t_e, dtype=float)

    def sun_torque(self, t_c: Floats) -> np.ndarray:
        return -np.asarray(t_c, dtype=float) / (1.0 + self.k)

    def ring_torque(self, t_c: Floats) -> np.ndarray:
        return self.k * np.asarray(t_c, dtype=float) / (1.0 + self.k)
