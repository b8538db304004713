"""The quasi-static EMT model: one vectorised evaluation of the whole powertrain (paper §2).

Decisions. The paper's decision is ``a = (n_e, T_A, T_B)``. With the topology of
:class:`~emtmpc.model.components.Planetary` the ideal planetary fixes ``T_A = -i_e T_e/(1+k)``
(the sun reacts the carrier torque) and the output-torque balance
``T_out = k i_e T_e/(1+k) + i_B T_B + T_brake`` fixes ``T_B``. So two decisions are free:
**engine speed ``n_e`` and engine torque ``T_e``** (equivalently ``T_A``); ``T_B`` follows from the
demand, and the friction brake takes only what machine B and the battery cannot recover.
Machine speeds follow from kinematics (``n_A`` from Willis, ``n_B`` from vehicle speed), so of the
paper's state ``x = (T_e, n_A, n_B, SOC)`` only SOC carries dynamics.

Demand beyond the powertrain's capability is not an error: the point is evaluated at maximum
delivery and the unmet power is returned as ``shortfall`` (see :meth:`EMTModel.evaluate`).
Braking energy the battery may not take -- beyond its charge-power limit, or beyond what brings
SOC to ``soc_max`` at the end of the stage -- goes to the friction brake
(:meth:`EMTModel.regen_limit`), so a braking stage near the top of the SOC window stays feasible.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from emtmpc.config import VehicleConfig
from emtmpc.model.components import Battery, Engine, Machine, Planetary
from emtmpc.model.longitudinal import Longitudinal
from emtmpc.units import KW

if TYPE_CHECKING:
    from emtmpc.units import Floats

# Feasibility reason bits (0 = feasible). ``reasons(mask)`` turns them into text.
ENGINE_SPEED = 1 << 0
ENGINE_TORQUE = 1 << 1
A_SPEED = 1 << 2
A_TORQUE = 1 << 3
B_SPEED = 1 << 4
B_GEN_LIMIT = 1 << 5
BATT_CHARGE = 1 << 6
BATT_DISCHARGE = 1 << 7
SOC_WINDOW = 1 << 8
REASONS = {
    ENGINE_SPEED: "engine speed outside idle..max",
    ENGINE_TORQUE: "engine torque outside 0..full load",
    A_SPEED: "machine A overspeed",
    A_TORQUE: "machine A torque beyond its envelope",
    B_SPEED: "machine B overspeed",
    B_GEN_LIMIT: "machine B cannot absorb the surplus torque without braking",
    BATT_CHARGE: "battery charge power limit",
    BATT_DISCHARGE: "battery discharge power limit",
    SOC_WINDOW: "next SOC outside the SOC window",
}


def reasons(mask: int) -> list[str]:
    """Human-readable reasons of a feasibility mask value."""
    return [text for bit, text in REASONS.items() if int(mask) & bit]


@dataclass(frozen=True)
class OperatingPoint:
    """Every quantity of one (broadcast) evaluation, SI units. Powers: mechanical unless ``_el``."""

    w_e: np.ndarray
    t_e: np.ndarray
    p_e: np.ndarray          # engine brake power (the paper's P_e * eta_e)
    p_fuel: np.ndarray       # chemical fuel power
    fuel_rate: np.ndarray    # g/s
    w_a: np.ndarray
    t_a: np.ndarray
    p_a: np.ndarray
    p_a_el: np.ndarray
    w_b: np.ndarray
    t_b: np.ndarray
    p_b: np.ndarray
    p_b_el: np.ndarray
    w_out: np.ndarray
    t_out: np.ndarray        # delivered output-shaft torque (incl. brake)
    t_brake: np.ndarray      # friction brake torque at the output shaft (<= 0 when moving)
    p_brake: np.ndarray      # power dissipated in the friction brake (>= 0)
    p_d: np.ndarray          # delivered driving power at the sprockets
    p_d_demand: np.ndarray
    shortfall: np.ndarray    # p_d_demand - p_d where traction could not be met (>= 0)
    p_c: np.ndarray
    p_l: np.ndarray          # electric loss P_l of eq (1)
    p_loss: np.ndarray       # P' of eq (2): every loss incl. P_l, machines, gears, brake
    p_s: np.ndarray          # battery terminal power (charging > 0)
    i_batt: np.ndarray
    v_batt: np.ndarray
    dsoc: np.ndarray
    soc_next: np.ndarray
    p_emax: np.ndarray
    p_amax: np.ndarray
    p_bmax: np.ndarray
    p_smax: np.ndarray
    mask: np.ndarray         # feasibility reason bits, 0 = feasible

    @property
    def feasible(self) -> np.ndarray:
        return self.mask == 0

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class EMTModel:
    engine: Engine
    machine_a: Machine
    machine_b: Machine
    battery: Battery
    planetary: Planetary
    longitudinal: Longitudinal
    i_final: float
    eta_final: float
    p_l0: float
    p_l_frac: float
    #: P_emax of J2 (docs/model.md §4, §8): False = the full-load curve at n_e (the paper's
    #: external characteristic); True = the engine power machine A can react at the present
    #: speeds (``objective.engine_reserve = "deliverable"``)
    deliverable_reserve: bool = False

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> EMTModel:
        return cls(engine=Engine.from_config(cfg.engine),
                   machine_a=Machine.from_config(cfg.machine_a),
                   machine_b=Machine.from_config(cfg.machine_b),
                   battery=Battery.from_config(cfg.battery),
                   planetary=Planetary.from_config(cfg.planetary),
                   longitudinal=Longitudinal.from_config(cfg.vehicle),
                   i_final=cfg.vehicle.final_drive_ratio,
                   eta_final=cfg.vehicle.final_drive_efficiency,
                   p_l0=cfg.electric.p_loss_const_kw * KW,
                   p_l_frac=cfg.electric.p_loss_load_fraction,
                   deliverable_reserve=cfg.objective.engine_reserve == "deliverable")

    # ----------------------------------------------------------------- demand side
    def output_demand(self, v: Floats, force: Floats) -> tuple[np.ndarray, np.ndarray]:
        """Output-shaft speed [rad/s] and torque demand [N*m] for sprocket speed/force."""
        v = np.asarray(v, dtype=float)
        force = np.asarray(force, dtype=float)
        r = self.longitudinal.radius
        w_out = v / r * self.i_final
        t_spr = force * r
        t_out = np.where(t_spr >= 0, t_spr / (self.i_final * self.eta_final),
                         t_spr * self.eta_final / self.i_final)
        return w_out, t_out

    def electric_loss(self, p_c: Floats) -> np.ndarray:
        """P_l of eq (1) [W]."""
        return self.p_l0 + self.p_l_frac * np.asarray(p_c, dtype=float)

    def machine_speeds(self, w_e: Floats, w_out: Floats) -> tuple[np.ndarray, np.ndarray]:
        w_a = self.planetary.sun_speed(self.planetary.carrier_speed(w_e), w_out) * self.machine_a.gear
        w_b = np.asarray(w_out, dtype=float) * self.machine_b.gear
        return w_a, w_b

    def regen_limit(self, soc: Floats, dt: float = 1.0) -> np.ndarray:
        """Most terminal power [W] the battery may take while braking over a stage of ``dt``:
        the charge-power limit, or the power whose current brings SOC exactly to ``soc_max`` at
        the end of the stage, whichever is smaller (negative above ``soc_max``: nothing may be
        recovered). The current is ``I = (soc_max - SOC) C / dt`` and the power ``V_oc I + R I^2``
        (the inverse of eq 11)."""
        bat = self.battery
        soc = np.asarray(soc, dtype=float)
        i_cap = (bat.soc_max - soc) * bat.capacity_as / dt
        p_cap = bat.v_oc(soc) * i_cap + bat.r(soc) * i_cap * i_cap
        return np.minimum(bat.p_ch_max, p_cap)

    def engine_power_reserve(self, w_e: Floats, w_a: Floats) -> np.ndarray:
        """P_emax of J2 [W] at engine speed ``w_e`` and machine A speed ``w_a``: the full-load
        power, or (``deliverable_reserve``) the full-load torque capped by the torque machine A
        can react, ``|T_A| = i_e T_e / ((1+k) g_A) <= T_A,env(w_A)``, times ``w_e``."""
        eng = self.engine
        if not self.deliverable_reserve:
            return eng.p_max(w_e)
        ma, pg = self.machine_a, self.planetary
        t_react = ma.t_envelope(w_a) * ma.gear * (1.0 + pg.k) / pg.i_e
        return np.minimum(eng.t_max(w_e), t_react) * np.asarray(w_e, dtype=float)

    # ----------------------------------------------------------------- evaluation
    def evaluate(self, v: Floats, force: Floats, p_c: Floats, soc: Floats, w_e: Floats, t_e: Floats,
                 dt: float = 1.0, *,
                 limit_discharge: bool = True) -> OperatingPoint:
        """Evaluate the powertrain for sprocket speed ``v`` [m/s] and force ``force`` [N],
        electric demand ``p_c`` [W], state ``soc`` and decision (``w_e`` [rad/s], ``t_e`` [N*m]).

        All arguments broadcast. The point is evaluated at maximum delivery: machine B's
        torque is clipped to its envelope and, with ``limit_discharge``, to the battery's
        discharge limit; traction that cannot be delivered is ``shortfall``. In braking (or at
        standstill) machine B recovers what its envelope and the battery's charge limit allow
        and the friction brake takes the rest: B recovers at most :meth:`regen_limit` (the charge
        limit, or SOC at ``soc_max`` after ``dt``). Infeasible points carry reason bits in ``mask``
        (they are still evaluated, never nan in the powers).
        """
        eng, ma, mb, bat, pg = self.engine, self.machine_a, self.machine_b, self.battery, self.planetary
        v, force, p_c, soc, w_e, t_e = np.broadcast_arrays(
            *(np.asarray(x, dtype=float) for x in (v, force, p_c, soc, w_e, t_e)))
        mask = np.zeros(v.shape, dtype=np.int32)

        # Engine
        mask |= np.where((w_e < eng.w_min - 1e-9) | (w_e > eng.w_max + 1e-9), ENGINE_SPEED, 0)
        mask |= np.where((t_e < -1e-9) | (t_e > eng.t_max(w_e) * (1 + 1e-9)), ENGINE_TORQUE, 0)
        p_e = t_e * w_e
        p_fuel = eng.fuel_power(w_e, t_e)

        # Kinematics and torques
        w_out, t_out_req = self.output_demand(v, force)
        p_d_demand = force * v
        w_a, w_b = self.machine_speeds(w_e, w_out)
        t_c = pg.carrier_torque(t_e)
        t_a = pg.sun_torque(t_c) / ma.gear
        t_ring = pg.ring_torque(t_c)
        mask |= np.where(np.abs(w_a) > ma.w_max * (1 + 1e-9), A_SPEED, 0)
        mask |= np.where(np.abs(t_a) > ma.t_envelope(w_a) * (1 + 1e-9), A_TORQUE, 0)
        mask |= np.where(np.abs(w_b) > mb.w_max * (1 + 1e-9), B_SPEED, 0)

        standstill = w_out <= 1e-9
        braking = (t_out_req < 0) | standstill
        t_b_req = (t_out_req - t_ring) / mb.gear
        t_b_env = mb.t_envelope(w_b)
        t_b = np.clip(t_b_req, -t_b_env, t_b_env)
        t_b = np.where(standstill, 0.0, t_b)
        mask |= np.where((t_b_req < -t_b_env) & ~braking, B_GEN_LIMIT, 0)

        p_l = self.electric_loss(p_c)
        p_a_el = ma.p_elec(w_a, t_a)
        rest = p_c + p_l + p_a_el            # bus power drawn by everything but B
        p_b_el = mb.p_elec(w_b, t_b)
        p_s = -(rest + p_b_el)

        # Regeneration limit (charge power, or the SOC window at the end of the stage): recover
        # less with B while braking (the brake takes the rest).
        p_ch = self.regen_limit(soc, dt)
        over = (p_s > p_ch) & braking & (t_b < 0)
        if np.any(over):
            t_lim = mb.torque_for_p_elec(w_b, -(rest + p_ch))
            t_new = np.where(np.isfinite(t_lim), np.clip(t_lim, t_b, 0.0), 0.0)
            t_b = np.where(over, t_new, t_b)
            p_b_el = mb.p_elec(w_b, t_b)
            p_s = -(rest + p_b_el)
        # Discharge limit: deliver less traction with B (shortfall).
        p_smax = bat.p_dis_max(soc)
        if limit_discharge:
            under = (p_s < -p_smax) & (t_b > 0)
            if np.any(under):
                t_lim = mb.torque_for_p_elec(w_b, p_smax - rest)
                t_new = np.where(np.isfinite(t_lim), np.clip(t_lim, 0.0, t_b), 0.0)
                t_b = np.where(under, t_new, t_b)
                p_b_el = mb.p_elec(w_b, t_b)
                p_s = -(rest + p_b_el)
        mask |= np.where(p_s > bat.p_ch_max * (1 + 1e-9), BATT_CHARGE, 0)
        mask |= np.where(p_s < -p_smax * (1 + 1e-9), BATT_DISCHARGE, 0)

        # Output torque actually delivered and the friction brake. Braking (moving): the brake
        # makes up the difference so the demand is met exactly. At rest: the brake holds the
        # ring. Traction: what the ring and B deliver (less than demanded = shortfall).
        t_mech = t_ring + mb.gear * t_b
        t_brake = np.where(standstill, -t_mech,
                           np.where(braking, np.minimum(t_out_req - t_mech, 0.0), 0.0))
        t_out = t_mech + t_brake
        p_out = t_out * w_out
        p_brake = -t_brake * w_out
        p_d = np.where(p_out >= 0, p_out * self.eta_final, p_out / self.eta_final)
        shortfall = np.maximum(p_d_demand - p_d, 0.0)
        # braking and standstill demands are always met (the brake); drop round-off residue
        shortfall = np.where(braking | (shortfall < 1e-6 * np.abs(p_d_demand) + 1e-6), 0.0, shortfall)
        p_fd_loss = p_out - p_d   # >= 0 in both directions

        p_a = t_a * w_a
        p_b = t_b * w_b
        p_loss = (p_l + (p_a_el - p_a) + (p_b_el - p_b) + p_fd_loss + p_brake)

        # Battery
        i_b = bat.current(p_s, soc)
        bad_i = ~np.isfinite(i_b)
        mask |= np.where(bad_i, BATT_DISCHARGE, 0)
        i_b = np.where(bad_i, 0.0, i_b)
        dsoc = i_b * dt / bat.capacity_as
        soc_next = soc + dsoc
        mask |= np.where((soc_next < bat.soc_min - 1e-12) | (soc_next > bat.soc_max + 1e-12), SOC_WINDOW, 0)

        return OperatingPoint(
            w_e=w_e, t_e=t_e, p_e=p_e, p_fuel=p_fuel, fuel_rate=p_fuel / eng.lhv_j_per_g,
            w_a=w_a, t_a=t_a, p_a=p_a, p_a_el=p_a_el, w_b=w_b, t_b=t_b, p_b=p_b, p_b_el=p_b_el,
            w_out=w_out, t_out=t_out, t_brake=t_brake, p_brake=p_brake, p_d=p_d,
            p_d_demand=p_d_demand, shortfall=shortfall, p_c=p_c, p_l=p_l, p_loss=p_loss,
            p_s=p_s, i_batt=i_b, v_batt=bat.v_oc(soc) + bat.r(soc) * i_b, dsoc=dsoc,
            soc_next=soc_next, p_emax=self.engine_power_reserve(w_e, w_a), p_amax=ma.p_gen_max(w_a),
            p_bmax=mb.p_gen_max(w_b), p_smax=p_smax, mask=mask)


def decision_grid(model: EMTModel, n_speed: int, n_torque: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid of the two free decisions (docs/model.md §2) used by the DP and the MPC:
    ``n_speed`` engine speeds from idle to maximum x ``n_torque`` fractions 0..1 of the
    full-load torque at that speed (every point on or inside the external characteristic).
    Returns flat arrays (w_e [rad/s], torque fraction, t_e [N m]), speed-major."""
    eng = model.engine
    w = np.linspace(eng.w_min, eng.w_max, n_speed)
    u = np.linspace(0.0, 1.0, n_torque)
    W2, U2 = np.meshgrid(w, u, indexing="ij")
    W, U = W2.ravel(), U2.ravel()
    return W, U, U * eng.t_max(W)
