"""The software plant: what the controller's command does to the vehicle.

:class:`Plant` is the truth of the closed loop. By default it is the controller's own
quasi-static model (:meth:`emtmpc.model.emt.EMTModel.evaluate`) with the model's own SOC update,
so that replaying a DP trajectory through the plant reproduces the DP exactly. Two options
(:class:`PlantOptions`) make it differ from the model the controllers use:

* ``engine_lag``: first-order engine-speed dynamics with the engine's ``tau_speed``. Over a stage
  of length ``dt`` the actual speed moves from ``w_0`` towards the request ``w_r``,
  ``w(t) = w_r + (w_0 - w_r) exp(-t/tau)``; the stage is evaluated at the mean speed
  ``w_r + (w_0 - w_r) tau/dt (1 - exp(-dt/tau))`` (so the engine work of the stage is right for
  a constant torque) with the requested torque applied at that speed, and the speed at the end
  of the stage is the next measured speed.
* ``rc_battery``: the 1-RC Thevenin battery :class:`~emtmpc.model.battery_rc.RCBattery`
  carries the SOC and the terminal voltage: the battery current solves the RC model for the
  model's terminal power ``P_S``; the SOC follows by coulomb counting.

The plant never raises on a bad command. It projects the command onto the feasible set and
records what it did (``projected``, ``violation``):

1. a non-finite speed is replaced by the present engine speed, a non-finite torque by 0;
2. the speed is clipped to [idle, max] and to machine A's speed limit at the present output
   speed (Willis);
3. the torque is clipped to [0, full load] and to the torque machine A can react
   (``|T_A| = i_e T_e / ((1+k) g_A)`` within A's envelope);
4. if the point is still infeasible (battery charge limit, SOC window, machine B unable to absorb
   the ring torque, ...), a vectorised grid of engine torques at that speed is evaluated and the
   feasible torque nearest the request is applied; if no torque is feasible, the one with the
   least unmet-plus-excess power (shortfall + charge-limit excess + over-delivered traction +
   SOC-window excess as power) is applied, i.e. the plant delivers the maximum it can.

Demand beyond capability is not a projection: the model evaluates the point at maximum delivery
and the unmet power is ``shortfall`` in the record.

A plant that is not the controller's model (``[plant.truth]``, :class:`~emtmpc.sim.spec.PlantTruth`)
is a :class:`Plant` on the true context of :func:`true_context`: the calibrated vehicle with the
truth's scales and offsets, the cycle's electric load scaled. The controller side never sees it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import Field, ValidationError

from emtmpc.config import VehicleConfig, _Frozen, format_validation
from emtmpc.context import StrategyContext, stage_weights
from emtmpc.cycles import make_stages
from emtmpc.errors import ConfigError
from emtmpc.messages import Command
from emtmpc.model.emt import EMTModel, OperatingPoint, reasons

if TYPE_CHECKING:              # the spec's type only: the plant side must not reach the spec's
    from emtmpc.sim.spec import PlantTruth  # strategy registry at run time
    from emtmpc.units import Floats

log = logging.getLogger(__name__)

_TOL = 1e-9  # relative tolerance of the model's feasibility checks (emt.py uses 1e-9)


class PlantOptions(_Frozen):
    """Options of the software plant (defaults: the controller's own quasi-static model)."""

    engine_lag: bool = False       # first-order engine-speed dynamics with the engine's tau_speed
    rc_battery: bool = False       # 1-RC Thevenin battery for SOC and terminal voltage
    torque_grid_points: Annotated[int, Field(ge=3, le=2001)] = 121   # projection grid size


@dataclass(frozen=True)
class PlantStep:
    """One plant step: every :class:`OperatingPoint` field as a float (SI), plus the plant's own.

    ``soc`` is the true SOC at the start of the stage, ``soc_next`` at its end (with the RC
    battery: the RC battery's, and ``dsoc``, ``i_batt``, ``v_batt`` are the RC battery's too).
    ``w_e_req``/``t_e_req`` is the command as received; ``w_e``/``t_e`` what was applied.
    """

    w_e: float
    t_e: float
    p_e: float
    p_fuel: float
    fuel_rate: float
    w_a: float
    t_a: float
    p_a: float
    p_a_el: float
    w_b: float
    t_b: float
    p_b: float
    p_b_el: float
    w_out: float
    t_out: float
    t_brake: float
    p_brake: float
    p_d: float
    p_d_demand: float
    shortfall: float
    p_c: float
    p_l: float
    p_loss: float
    p_s: float
    i_batt: float
    v_batt: float
    dsoc: float
    soc_next: float
    p_emax: float
    p_amax: float
    p_bmax: float
    p_smax: float
    mask: int
    soc: float
    w_e_req: float
    t_e_req: float
    w_e_end: float             # engine speed at the end of the stage (the next measurement)
    projected: bool
    violation: str

    @property
    def feasible(self) -> bool:
        return self.mask == 0


_OP_FIELDS = tuple(f.name for f in fields(OperatingPoint))
NUMERIC_FIELDS = tuple(f.name for f in fields(PlantStep) if f.name not in ("projected", "violation"))


class Plant:
    """The software plant. ``reset(soc0)`` then ``step(cmd, v, force, p_c, dt)`` per stage."""

    def __init__(self, model: EMTModel, options: PlantOptions | None = None) -> None:
        self.model = model
        self.options = options or PlantOptions()
        self._rc = None
        if self.options.rc_battery:
            from emtmpc.model.battery_rc import RCBattery

            self._rc = RCBattery(model.battery)
        self.reset(model.battery.soc0)

    # ------------------------------------------------------------------ state
    def reset(self, soc0: float, w_e0: float | None = None) -> None:
        """True SOC ``soc0``; engine at ``w_e0`` (default idle); RC voltage 0."""
        self._soc = float(soc0)
        self._w = float(self.model.engine.w_min if w_e0 is None else w_e0)
        if self._rc is not None:
            self._rc.reset(self._soc)
        self.n_projections = 0

    @property
    def soc(self) -> float:
        """True SOC (the plant's hidden state)."""
        return self._soc

    @property
    def w_e(self) -> float:
        """Actual engine speed [rad/s] (what the speed sensor reads)."""
        return self._w

    # ------------------------------------------------------------------ limits
    def speed_window(self, v: float) -> tuple[float, float]:
        """Engine-speed interval [rad/s] allowed by idle..max and machine A's speed limit."""
        m = self.model
        eng, ma, pg = m.engine, m.machine_a, m.planetary
        w_out = float(v) / m.longitudinal.radius * m.i_final
        wa = ma.w_max / ma.gear
        # w_A/g = (1+k) w_e / i_e - k w_out  within  [-wa, wa]
        lo_a = (pg.k * w_out - wa) * pg.i_e / (1.0 + pg.k)
        hi_a = (pg.k * w_out + wa) * pg.i_e / (1.0 + pg.k)
        lo, hi = max(eng.w_min, lo_a), min(eng.w_max, hi_a)
        if lo > hi:  # A cannot be kept in range at any engine speed: stay within idle..max
            return eng.w_min, eng.w_max
        return lo, hi

    def torque_cap(self, w_e: Floats, v: Floats) -> np.ndarray:
        """Largest engine torque [N*m] at ``w_e`` within full load and machine A's envelope."""
        m = self.model
        pg, ma = m.planetary, m.machine_a
        w_e = np.asarray(w_e, dtype=float)
        w_out = np.asarray(v, dtype=float) / m.longitudinal.radius * m.i_final
        w_a, _ = m.machine_speeds(w_e, w_out)
        t_a_cap = ma.t_envelope(w_a) * ma.gear * (1.0 + pg.k) / pg.i_e
        return np.minimum(m.engine.t_max(w_e), t_a_cap)

    # ------------------------------------------------------------------ step
    def step(self, cmd: Command, v: float, force: float, p_c: float, dt: float) -> PlantStep:
        """Apply ``cmd`` over the stage (mean speed ``v`` [m/s], force [N], electric demand [W])."""
        m = self.model
        notes: list[str] = []
        w_req = _as_float(getattr(cmd, "w_e", float("nan")))
        t_req = _as_float(getattr(cmd, "t_e", float("nan")))
        w, t = w_req, t_req
        if not math.isfinite(w):
            notes.append(f"non-finite speed request {w!r}")
            w = self._w
        if not math.isfinite(t):
            notes.append(f"non-finite torque request {t!r}")
            t = 0.0

        lo, hi = self.speed_window(v)
        if w < lo - _TOL or w > hi + _TOL:   # the model checks the engine speed to 1e-9 rad/s
            notes.append(f"speed {w:.1f} rad/s clipped to [{lo:.1f}, {hi:.1f}]")
            w = min(max(w, lo), hi)
        w_end = w
        if self.options.engine_lag:
            tau = m.engine.tau_speed
            a = math.exp(-dt / tau)
            w0 = min(max(self._w, lo), hi)
            w_end = w + (w0 - w) * a
            w = w + (w0 - w) * tau / dt * (1.0 - a)   # mean speed over the stage

        t_cap = float(self.torque_cap(w, v))
        if t < -_TOL or t > t_cap * (1.0 + _TOL):   # within the model's tolerance: unchanged
            notes.append(f"torque {t:.1f} N*m clipped to [0, {t_cap:.1f}]")
            t = min(max(t, 0.0), t_cap)

        op = m.evaluate(v, force, p_c, self._soc, w, t, dt)
        if int(op.mask) != 0:
            why = "; ".join(reasons(int(op.mask)))
            op, t_new, found = self._project_torque(v, force, p_c, w, t, t_cap, dt)
            if found:
                notes.append(f"infeasible ({why}): torque {t:.1f} -> {t_new:.1f} N*m")
            else:
                left = "; ".join(reasons(int(op.mask)))
                notes.append(f"infeasible ({why}): no feasible torque at {w:.1f} rad/s, "
                             f"least-violation torque {t_new:.1f} N*m applied ({left})")
            t = t_new

        rec: dict[str, Any] = {name: float(getattr(op, name)) for name in _OP_FIELDS}
        rec["mask"] = int(op.mask)
        if self._rc is not None:
            i = float(self._rc.current_for_power(rec["p_s"], self._rc.soc, self._rc.u1))
            if not math.isfinite(i):  # beyond the RC battery's power maximum: cannot happen
                notes.append("RC battery cannot deliver P_S; model current used")  # at rated limits
                i = rec["i_batt"]
            v_t = self._rc.step_current(i, dt)
            rec.update(i_batt=i, v_batt=v_t, soc_next=self._rc.soc, dsoc=self._rc.soc - self._soc)
        projected = bool(notes)
        if projected:
            self.n_projections += 1
            log.debug("plant projection: %s", "; ".join(notes))
        step = PlantStep(**rec, soc=self._soc, w_e_req=w_req, t_e_req=t_req,
                         w_e_end=w_end if self.options.engine_lag else rec["w_e"],
                         projected=projected, violation="; ".join(notes))
        self._soc = step.soc_next
        self._w = step.w_e_end
        return step

    def _project_torque(self, v, force, p_c, w, t, t_cap, dt) -> tuple[OperatingPoint, float, bool]:
        """Feasible torque nearest ``t`` on a grid at speed ``w``, else the least-violation one."""
        m, bat = self.model, self.model.battery
        grid = np.linspace(0.0, t_cap, self.options.torque_grid_points)
        ops = m.evaluate(v, force, p_c, self._soc, w, grid, dt)
        ok = ops.mask == 0
        dist = np.abs(grid - t)
        if np.any(ok):
            j = int(np.argmin(np.where(ok, dist, np.inf)))
            found = True
        else:
            e_batt = bat.capacity_as * float(bat.v_oc(self._soc))   # J per unit SOC (approx.)
            soc_excess = np.maximum(np.maximum(bat.soc_min - ops.soc_next, ops.soc_next - bat.soc_max), 0.0)
            over = np.where(ops.p_d_demand >= 0, np.maximum(ops.p_d - ops.p_d_demand, 0.0), 0.0)
            bad = (ops.shortfall + np.maximum(ops.p_s - bat.p_ch_max, 0.0)
                   + np.maximum(-ops.p_s - ops.p_smax, 0.0) + over + soc_excess * e_batt / dt)
            j = int(np.lexsort((dist, np.round(bad, 3)))[0])
            found = False
        op = OperatingPoint(**{name: getattr(ops, name)[j] for name in _OP_FIELDS})
        return op, float(grid[j]), found


def _as_float(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


# ----------------------------------------------------------------------------- the true plant
def true_vehicle(cfg: VehicleConfig, truth: PlantTruth) -> VehicleConfig:
    """The vehicle config of the true plant: ``cfg`` with ``truth``'s scales and offsets.

    * capacity ``C_b x battery_capacity_scale``; every point of ``R_b(SOC) x
      battery_resistance_scale`` (the RC battery's R0 and R1 split it by the same fraction);
      every point of ``V_oc(SOC) + ocv_offset_v``;
    * the fuel map: the Willans efficiency ``e(w) = e_max - e_q x^2`` divided by
      ``fuel_rate_scale``, i.e. fuel power and fuel rate x ``fuel_rate_scale`` at every point;
    * ``mass_kg x mass_scale`` (the tractive force of the cycle follows in the stages).

    The result is validated as any vehicle config; a truth that makes it invalid is one
    ConfigError naming the truth."""
    data = cfg.model_dump()
    bat, eng = data["battery"], data["engine"]
    bat["capacity_ah"] *= truth.battery_capacity_scale
    bat["r_internal_ohm"] = [r * truth.battery_resistance_scale for r in bat["r_internal_ohm"]]
    bat["ocv_v"] = [v + truth.ocv_offset_v for v in bat["ocv_v"]]
    eng["willans_e_max"] /= truth.fuel_rate_scale
    eng["willans_e_quad"] /= truth.fuel_rate_scale
    data["vehicle"]["mass_kg"] *= truth.mass_scale
    try:
        return VehicleConfig.model_validate(data)
    except ValidationError as exc:
        given = truth.model_dump(exclude_defaults=True)
        raise ConfigError(format_validation(f"plant.truth {given} gives a true vehicle that",
                                            exc, data, VehicleConfig)) from None


def true_context(ctx: StrategyContext, truth: PlantTruth | None) -> StrategyContext:
    """The context the plant runs on: ``ctx`` itself when ``truth`` changes no physics, else a
    copy with the true vehicle (:func:`true_vehicle`), its model, the cycle's electric load x
    ``electric_load_scale`` and the stages rebuilt from both (same pattern config and weights)."""
    if truth is None or not truth.changes_physics:
        return ctx
    vcfg = true_vehicle(ctx.vehicle_cfg, truth)
    model = EMTModel.from_config(vcfg)
    cycle = ctx.cycle
    if truth.electric_load_scale != 1.0:
        p_elec = np.asarray(cycle.p_elec_w, dtype=float) * truth.electric_load_scale
        p_elec.setflags(write=False)
        cycle = replace(cycle, p_elec_w=p_elec)
    stages = make_stages(cycle, model.longitudinal, ctx.pattern_cfg)
    weights = stage_weights(stages.pattern, ctx.ahp_weights)
    weights.setflags(write=False)
    log.info("true plant: %s", {k: v for k, v in truth.model_dump().items()
                                if v != type(truth).model_fields[k].default})
    return replace(ctx, vehicle_cfg=vcfg, model=model, cycle=cycle, stages=stages, weights=weights)
