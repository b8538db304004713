"""Rule-based baseline (paper §6.2): engine speed in a band near the external characteristic,
power follower with the battery as buffer, SOC correction, braking recovery by machine B.

One step (every threshold in ``configs/controllers/rule.toml``):

1. requested engine power ``P_req = (1 + loss_fraction) (P_d+ + P_c) + loss_const + P_soc`` with
   ``P_soc = clip(k_soc (soc_target - SOC), -p_soc_max, p_soc_max)`` (the full ``+p_soc_max``
   below ``soc_low``);
2. braking (``P_d < 0``), or a small request (``P_req < p_engine_on``, or SOC above ``soc_high``)
   that the battery can carry alone: minimum-load point (idle) -- the battery supplies, machine B
   recovers the braking energy;
3. otherwise the engine speed is the lowest of the band whose attainable power times
   ``load_fraction`` covers ``max(P_req, p_engine_min)`` (attainable: full load, and the torque
   machine A can react at the present vehicle speed), or the speed of maximum attainable power
   (``speed_mode = "lowest"``, the tuned rule); with ``speed_mode = "schedule"`` (the paper's
   rule, ``configs/controllers/rule_paper.toml``) the speed rises linearly over the band with the
   request, from the band's bottom at zero to its top at ``schedule_power_kw`` (default: the
   full-load power at the band's top), and never below the lowest speed that covers it;
   on a steep grade at low speed, where the ring must deliver a minimum engine torque that would
   put too much power through the engine at band speeds, the speed leaves the band downwards;
4. the torque at that speed is set from the model's power balance on a torque grid so that the
   battery power equals ``P_soc``, raised to the minimum engine load ``p_engine_min`` and
   lowered to keep the battery within ``charge_margin * P_ch,max``; the traction torque wins
   over both. Where the engine cannot reach the target it runs at its attainable maximum and the
   battery supplies the rest.

The rule uses only the observation (estimated SOC, speed) and the current stage of the preview
(the driver's request), so it is causal, and it holds no state between steps.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, model_validator

from emtmpc.config import _Frozen, load_model
from emtmpc.control.base import Command, Observation, Preview
from emtmpc.model.emt import EMTModel
from emtmpc.resources import resolve
from emtmpc.units import KW, rpm_to_rad_s

log = logging.getLogger(__name__)

Frac = Annotated[float, Field(gt=0, le=1)]
SPEED_MODES = ("lowest", "schedule")


class RuleConfig(_Frozen):
    """Thresholds of the rule-based strategy (see configs/controllers/rule.toml)."""

    band_min_rpm: Annotated[float, Field(gt=0, le=10000)] = 2700.0
    band_max_rpm: Annotated[float, Field(gt=0, le=10000)] = 4200.0
    band_points: Annotated[int, Field(ge=2, le=1001)] = 31
    load_fraction: Frac = 0.9
    loss_fraction: Annotated[float, Field(ge=0, le=0.5)] = 0.08
    loss_const_kw: Annotated[float, Field(ge=0, le=200)] = 8.0
    soc_target: Annotated[float, Field(gt=0, lt=1)] = 0.5
    k_soc_kw: Annotated[float, Field(ge=0, le=1e6)] = 4000.0
    p_soc_max_kw: Annotated[float, Field(ge=0, le=1000)] = 160.0
    p_engine_on_kw: Annotated[float, Field(ge=0, le=1000)] = 150.0
    p_engine_min_kw: Annotated[float, Field(ge=0, le=1000)] = 300.0
    idle_speed_rpm: Annotated[float, Field(gt=0, le=10000)] = 800.0
    idle_torque_nm: Annotated[float, Field(ge=0, le=10000)] = 0.0
    charge_margin: Frac = 0.95
    idle_battery_fraction: Frac = 0.9
    soc_low: Annotated[float, Field(gt=0, lt=1)] = 0.35
    soc_high: Annotated[float, Field(gt=0, lt=1)] = 0.75
    torque_grid_points: Annotated[int, Field(ge=3, le=1001)] = 41
    traction_margin: Annotated[float, Field(ge=1, le=1.5)] = 1.02
    speed_mode: Literal["lowest", "schedule"] = "lowest"
    #: request [kW] at which the schedule reaches band_max_rpm; None: the engine's full-load
    #: power at band_max_rpm (the schedule then ends on the external characteristic)
    schedule_power_kw: Annotated[float, Field(gt=0, le=1e4)] | None = None

    @model_validator(mode="after")
    def _check(self) -> RuleConfig:
        if not self.band_min_rpm < self.band_max_rpm:
            raise ValueError(f"band_min_rpm={self.band_min_rpm} must be below band_max_rpm={self.band_max_rpm}")
        if not self.soc_low < self.soc_target < self.soc_high:
            raise ValueError(f"need soc_low < soc_target < soc_high, got {self.soc_low}, "
                             f"{self.soc_target}, {self.soc_high}")
        return self


def load_rule_config(name_or_path: str | Path = "rule") -> RuleConfig:
    return load_model(RuleConfig, resolve("controllers", name_or_path))


class RuleController:
    """The rule-based strategy; stateless between steps (``reset`` only records ``soc0``)."""

    name = "rule"

    def __init__(self, model: EMTModel, cfg: RuleConfig | None = None, source: str = "rule") -> None:
        self.model = model
        self.cfg = cfg or RuleConfig()
        self.source = source
        c, eng = self.cfg, model.engine
        lo = max(rpm_to_rad_s(c.band_min_rpm), eng.w_min)
        hi = min(rpm_to_rad_s(c.band_max_rpm), eng.w_max)
        self._band = np.linspace(lo, hi, c.band_points)
        # speeds below the band, used only when traction torque forces it (steep, slow)
        self._low = np.linspace(eng.w_min, lo, c.band_points)
        self._w_idle = min(max(rpm_to_rad_s(c.idle_speed_rpm), eng.w_min), eng.w_max)
        self._unit = np.linspace(0.0, 1.0, c.torque_grid_points)
        self._p_top = (c.schedule_power_kw * KW if c.schedule_power_kw is not None
                       else float(eng.p_max(hi)))
        self.soc0 = model.battery.soc0

    def reset(self, soc0: float) -> None:
        self.soc0 = float(soc0)

    # ------------------------------------------------------------------ pieces
    def _speed_window(self, w_out: float) -> tuple[float, float]:
        m = self.model
        pg, ma, eng = m.planetary, m.machine_a, m.engine
        wa = ma.w_max / ma.gear * (1.0 - 1e-6)
        lo = (pg.k * w_out - wa) * pg.i_e / (1.0 + pg.k)
        hi = (pg.k * w_out + wa) * pg.i_e / (1.0 + pg.k)
        return max(lo, eng.w_min), min(hi, eng.w_max)

    def _torque_cap(self, w_e, w_out):
        m = self.model
        pg, ma = m.planetary, m.machine_a
        w_a, _ = m.machine_speeds(w_e, w_out)
        t_a_cap = ma.t_envelope(w_a) * ma.gear * (1.0 + pg.k) / pg.i_e
        return np.minimum(m.engine.t_max(w_e), t_a_cap) * (1.0 - 1e-9)

    def _p_soc(self, soc: float) -> float:
        c = self.cfg
        p_max = c.p_soc_max_kw * KW
        p = float(np.clip(c.k_soc_kw * KW * (c.soc_target - soc), -p_max, p_max))
        if soc < c.soc_low:
            p = p_max
        return p

    def _idle(self, w_out: float) -> Command:
        lo, hi = self._speed_window(w_out)
        w = min(max(self._w_idle, lo), hi)
        t = min(self.cfg.idle_torque_nm, float(self._torque_cap(w, w_out)))
        return Command(w_e=float(w), t_e=float(t), source=self.source)

    # ------------------------------------------------------------------ step
    def step(self, obs: Observation, preview: Preview) -> Command:
        c, m, bat = self.cfg, self.model, self.model.battery
        v, force, p_c, p_d = (float(preview.v[0]), float(preview.force[0]),
                              float(preview.p_c[0]), float(preview.p_d[0]))
        soc = float(obs.soc)
        w_out = v / m.longitudinal.radius * m.i_final
        p_soc = self._p_soc(soc)
        p_drive = max(p_d, 0.0) + p_c
        p_req = (1.0 + c.loss_fraction) * p_drive + c.loss_const_kw * KW + p_soc
        p_speed = max(p_req, c.p_engine_min_kw * KW)   # the power the speed is chosen for
        p_batt_can = c.idle_battery_fraction * float(bat.p_dis_max(soc))   # battery alone
        # traction torque: the ring must supply what machine B cannot (output-torque balance)
        t_min = self._traction_torque(v, force)
        if p_d < 0.0:
            return self._idle(w_out)
        battery_can = p_req - p_soc < p_batt_can and t_min <= c.idle_torque_nm
        if battery_can and (p_req < c.p_engine_on_kw * KW or soc > c.soc_high):
            return self._idle(w_out)

        # speed: lowest in the band (within A's speed limits) whose attainable power covers P_req
        lo, hi = self._speed_window(w_out)
        band = self._band[(self._band >= lo) & (self._band <= hi)]
        if band.size == 0:
            band = np.array([min(max(self._band[0], lo), hi)])
        p_cap = self._torque_cap(band, w_out) * band
        ok = np.flatnonzero(p_cap * c.load_fraction >= p_speed)
        j = int(ok[0]) if ok.size else int(np.argmax(p_cap))
        w = float(band[j])
        if c.speed_mode == "schedule":
            # the paper's operating line: speed proportional to the request over the band, at
            # least the lowest speed that covers it (w above), within A's speed window
            b0, b1 = float(self._band[0]), float(self._band[-1])
            w_sched = b0 + (b1 - b0) * min(max(p_speed / self._p_top, 0.0), 1.0)
            w = min(max(w, w_sched, lo), hi)
        if t_min > 0.0 and t_min * w > p_speed:
            # Steep grade at low speed: the torque the ring must deliver would put more power
            # through the engine than requested at band speeds; leave the band downwards so
            # that t_min * w ~ P_req (the engine follows the power at the torque traction needs).
            low = self._low[(self._low >= lo) & (self._low <= min(hi, w))]
            if low.size:
                t_low = self._torque_cap(low, w_out)
                enough = low[t_low >= t_min]
                w_goal = p_speed / t_min
                w = float(enough[np.argmin(np.abs(enough - w_goal))]) if enough.size else float(low[np.argmax(t_low)])
        t_cap = float(self._torque_cap(w, w_out))

        # torque: battery power = P_soc from the model's balance, at least the minimum engine
        # load, at most what the charge limit allows; traction torque first.
        grid = self._unit * t_cap
        op = m.evaluate(v, force, p_c, soc, w, grid, preview.dt)
        p_s = np.maximum.accumulate(op.p_s)
        p_ch = c.charge_margin * bat.p_ch_max
        t = self._invert(grid, p_s, min(p_soc, p_ch))
        t = max(t, min(c.p_engine_min_kw * KW / w, t_cap))
        t = min(t, self._invert(grid, p_s, p_ch))
        feasible = op.mask == 0
        i = int(np.clip(np.searchsorted(grid, t), 1, grid.size - 1))
        if not (feasible[i - 1] and feasible[i]) and np.any(feasible):
            cand = np.flatnonzero(feasible)
            t = float(grid[cand[np.argmin(np.abs(grid[cand] - t))]])
        t = min(max(t, t_min), t_cap)
        return Command(w_e=w, t_e=t, source=self.source)

    @staticmethod
    def _invert(grid: np.ndarray, p_s: np.ndarray, target: float) -> float:
        """Torque at which the (non-decreasing) battery power ``p_s(grid)`` reaches ``target``."""
        i = int(np.searchsorted(p_s, target))
        if i <= 0:
            return float(grid[0])
        if i >= grid.size:
            return float(grid[-1])
        x0, x1 = p_s[i - 1], p_s[i]
        frac = 0.0 if x1 <= x0 else (target - x0) / (x1 - x0)
        return float(grid[i - 1] + frac * (grid[i] - grid[i - 1]))

    def _traction_torque(self, v: float, force: float) -> float:
        """Least engine torque [N*m] for which ring + machine B meet the output torque demand."""
        m = self.model
        pg, mb = m.planetary, m.machine_b
        w_out, t_out = m.output_demand(v, force)
        if float(t_out) <= 0.0:
            return 0.0
        t_b_max = float(mb.t_envelope(float(w_out) * mb.gear)) * mb.gear
        ring_per_te = pg.k * pg.i_e / (1.0 + pg.k)
        return max(0.0, (float(t_out) - t_b_max) / ring_per_te * self.cfg.traction_margin)


class RuleOptions(_Frozen):
    """Options of strategy ``rule``: ``config`` (name or path of a rule TOML; RunSpec's
    ``rule_config``), ``name``."""

    config: str = "rule"
    name: str = "rule"

    def needs(self, setup: Any) -> tuple:
        return ()


class RulePaperOptions(RuleOptions):
    """Options of strategy ``rule-paper``: as :class:`RuleOptions`, default ``rule_paper``."""

    config: str = "rule_paper"
    name: str = "rule-paper"


def make_rule(setup: Any, options: RuleOptions | None = None) -> RuleController:
    """Registry factory of ``rule`` and ``rule-paper`` (the paper's rule, §6.2;
    configs/controllers/rule_paper.toml; its commands carry source ``rule``)."""
    options = options or RuleOptions()
    ctrl = RuleController(setup.model, load_rule_config(options.config))
    ctrl.name = options.name
    return ctrl


def make_rule_paper(setup: Any, options: RuleOptions | None = None) -> RuleController:
    """The paper's rule (:class:`RulePaperOptions`)."""
    return make_rule(setup, options or RulePaperOptions())
