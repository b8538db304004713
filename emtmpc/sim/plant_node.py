"""The vehicle side of the loop: :class:`PlantNode` (cycle demand, plant, sensors, truth record).

Each stage the node emits a :class:`~emtmpc.messages.PlantStatus` with only what the vehicle's
sensors and driver interface give an ECU, and takes a :class:`~emtmpc.messages.Command`. It
keeps the truth record (every plant quantity of every stage) for the metrics; nothing of it
crosses the link.

When no valid command arrives (``step(None)``: a deadline miss or a lost frame under a CAN
link), the plant applies its own safe policy and counts it: the last command is held for
``hold_stages`` stages, then the engine runs at ``safe_speed_rpm`` with the largest torque the
plant allows there (the plant's projection keeps the point feasible). The in-process link never
misses.

A true plant that is not the controller's model (``[plant.truth]``): the node runs on the true
context (:func:`emtmpc.sim.plant.true_context`). Its status reports the driver's traction
demand as the true vehicle needs it (the pedal follows the speed trace), but the electric demand
as announced (``reported_p_c``: the nominal load; the extra draw shows only in the battery's
current and voltage), and the ideal SOC sensor's reading with its bias (``soc_sensor_bias``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from emtmpc.context import StrategyContext
from emtmpc.messages import Command, DriverDemand, PlantStatus
from emtmpc.sim.plant import NUMERIC_FIELDS, Plant, PlantOptions
from emtmpc.units import rpm_to_rad_s

if TYPE_CHECKING:
    from emtmpc.estimation.sensors import BatterySensors

log = logging.getLogger(__name__)

_MAX_MESSAGES = 50


@dataclass
class TruthRecord:
    """Per-stage truth of a run (length N). SI units."""

    n: int
    plant: dict[str, np.ndarray]            # every numeric PlantStep field
    projected: np.ndarray                   # bool: the plant projected the command
    w_e_meas: np.ndarray                    # engine speed the status reported at t_k [rad/s]
    source: list[str] = field(default_factory=list)   # source of the command applied
    violations: list[str] = field(default_factory=list)
    safe_stages: int = 0                    # stages run on the plant's own safe policy


class PlantNode:
    """``reset() -> status of stage 0``; ``step(command) -> status of the next stage or None``
    (the controller node's shape the other way round: one message in, one out)."""

    def __init__(self, ctx: StrategyContext, options: PlantOptions, *, soc0: float | None = None,
                 sensors: BatterySensors | None = None, send_soc_true: bool = False, hold_stages: int = 2,
                 safe_speed_rpm: float = 3000.0, reported_p_c: np.ndarray | None = None,
                 soc_sensor_bias: float = 0.0) -> None:
        self.ctx = ctx
        self.model = ctx.model
        self.stages = ctx.stages
        self.cycle = ctx.cycle
        self.dt = float(ctx.dt)
        self.n_stages = ctx.stages.n
        self.soc0 = float(self.model.battery.soc0 if soc0 is None else soc0)
        self.plant = Plant(self.model, options)
        self.sensors = sensors
        self.send_soc_true = send_soc_true
        self.hold_stages = int(hold_stages)
        self.safe_speed = rpm_to_rad_s(safe_speed_rpm)
        #: the electric demand the status reports per stage (default: what the plant draws)
        self.reported_p_c = self.stages.p_c if reported_p_c is None else np.asarray(reported_p_c, dtype=float)
        if self.reported_p_c.shape != (self.n_stages,):
            raise ValueError(f"reported_p_c has shape {self.reported_p_c.shape}, the cycle {self.n_stages} stages")
        self.soc_sensor_bias = float(soc_sensor_bias)
        self.reset()

    # ------------------------------------------------------------------ protocol
    def reset(self) -> PlantStatus:
        n = self.n_stages
        self.plant.reset(self.soc0)
        if self.sensors is not None:
            self.sensors.reset()
        self.record = TruthRecord(n=n, plant={f: np.empty(n) for f in NUMERIC_FIELDS},
                                  projected=np.zeros(n, dtype=bool), w_e_meas=np.empty(n))
        self.k = 0
        self._meas = (0.0, 0.0, False)          # no battery measurement before stage 0
        self._last: Command | None = None
        self._missed = 0
        return self.status()

    def status(self) -> PlantStatus:
        """The status of the current stage ``k``."""
        k, s, m = self.k, self.stages, self.model
        v_meas = float(self.cycle.speed_m_s[k])
        w_e = self.plant.w_e
        w_out = v_meas / m.longitudinal.radius * m.i_final
        w_a, w_b = m.machine_speeds(w_e, w_out)
        i_m, v_m, ok = self._meas
        self.record.w_e_meas[k] = w_e
        demand = DriverDemand(v=float(s.v[k]), a=float(s.a[k]), force=float(s.force[k]),
                              p_d=float(s.p_d[k]), p_c=float(self.reported_p_c[k]),
                              grade_pct=float(s.grade_pct[k]), resistance_coeff=float(s.f[k]))
        return PlantStatus(k=k, t=float(self.cycle.t_s[k]), v=v_meas, w_e=float(w_e),
                           w_a=float(w_a), w_b=float(w_b), i_batt=i_m if ok else 0.0,
                           v_batt=v_m if ok else 0.0, batt_valid=ok, speed_valid=True,
                           demand=demand,
                           soc_true=self.plant.soc + self.soc_sensor_bias if self.send_soc_true else None)

    def step(self, command: Command | None) -> PlantStatus | None:
        """Run the current stage with ``command`` (None: no valid command arrived in time)."""
        k, s, rec = self.k, self.stages, self.record
        if command is None:
            command = self._safe_command(k)
        else:
            self._last, self._missed = command, 0
        ps = self.plant.step(command, float(s.v[k]), float(s.force[k]), float(s.p_c[k]), self.dt)
        for name in NUMERIC_FIELDS:
            rec.plant[name][k] = getattr(ps, name)
        rec.projected[k] = ps.projected
        if ps.projected and len(rec.violations) < _MAX_MESSAGES:
            rec.violations.append(f"stage {k}: {ps.violation}")
        rec.source.append(command.source)
        if self.sensors is not None:
            self._meas = self.sensors.measure(ps.i_batt, ps.v_batt)
        else:
            self._meas = (ps.i_batt, ps.v_batt, True)
        self.k += 1
        return None if self.k >= self.n_stages else self.status()

    # ------------------------------------------------------------------ safe policy
    def _safe_command(self, k: int) -> Command:
        self.record.safe_stages += 1
        self._missed += 1
        if self._last is not None and self._missed <= self.hold_stages:
            log.info("stage %d: no command; holding the last one", k)
            return Command(w_e=self._last.w_e, t_e=self._last.t_e, source="hold", k=k)
        lo, hi = self.plant.speed_window(float(self.stages.v[k]))
        w = min(max(self.safe_speed, lo), hi)
        t = float(self.plant.torque_cap(w, float(self.stages.v[k])))
        log.info("stage %d: no command; plant safe policy", k)
        return Command(w_e=w, t_e=t, source="plant-safe", k=k)
