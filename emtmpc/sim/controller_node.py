"""The ECU side of the loop: :class:`ControllerNode`.

``step(status) -> Command``, in the order of the block diagram::

    estimator   <- the status's battery measurement (of the last stage)  -> SOC estimate
    classifier  <- the measured speed                                    -> causal pattern
    preview     <- the demands received so far (or the declared oracle)  -> demand over H
    strategy    -> command; an exception or a non-finite command -> the one fallback policy

The node is built from a :class:`~emtmpc.control.setup.ControllerSetup` (the ECU's calibration)
and sees the run only through the statuses it receives: it holds no cycle, no plant and no
offline arrays. The oracle preview (``perfect``) reads the setup's declared oracle input.

The estimator ``truth`` is the ideal SOC sensor: the node reads ``status.soc_true``, which the
plant node sends only when the run declares it. The Kalman filters ``ekf`` and ``ukf`` get the
measured current and voltage only; ``fused`` gets both and the SOC signal (the BMS's reported SOC,
``soc_true`` with the plant's ``soc_sensor_bias``), whose bias it estimates.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from emtmpc.control.base import Controller, Observation
from emtmpc.control.preview import PerfectPreview, PredictedPreview, load_preview_config
from emtmpc.control.rule import RuleController
from emtmpc.control.setup import ControllerSetup
from emtmpc.cycles import Stages
from emtmpc.errors import ConfigError
from emtmpc.interrupt import reraise_if_interrupted
from emtmpc.messages import Command, ControllerDiag, PlantStatus
from emtmpc.patterns import CausalClassifier, classify_offline
from emtmpc.units import M_S_TO_KMH

if TYPE_CHECKING:
    from emtmpc.config import PatternConfig

log = logging.getLogger(__name__)

PREVIEWS = ("perfect", "predicted")
_MAX_MESSAGES = 50
_FIELDS = ("v", "a", "f", "grade_pct", "p_c", "force", "p_d")


class _History:
    """The demands received so far, as growing :class:`Stages` (views, no copy per step)."""

    def __init__(self, dt: float, pattern_cfg: PatternConfig) -> None:
        self.dt = dt
        self.pattern_cfg = pattern_cfg
        self.n = 0
        self._cap = 0
        self._a: dict[str, np.ndarray] = {}
        self._pattern = np.empty(0, dtype=np.int8)

    def append(self, status: PlantStatus) -> Stages:
        d = status.demand
        if self.n == self._cap:
            cap = max(256, 2 * self._cap)
            self._a = {f: np.resize(self._a.get(f, np.empty(0)), cap) for f in _FIELDS}
            self._pattern = np.resize(self._pattern, cap).astype(np.int8)
            self._cap = cap
        i = self.n
        vals = {"v": d.v, "a": d.a, "f": d.resistance_coeff, "grade_pct": d.grade_pct, "p_c": d.p_c,
                    "force": d.force, "p_d": d.p_d}
        for f in _FIELDS:
            self._a[f][i] = vals[f]
        # the offline rule on the stage mean speed, rounded as emtmpc.cycles.make_stages does
        self._pattern[i] = classify_offline(np.round(np.array([d.v]) * M_S_TO_KMH, 9),
                                            self.pattern_cfg)[0]
        self.n += 1
        n = self.n
        return Stages(dt=self.dt, pattern=self._pattern[:n], **{f: self._a[f][:n] for f in _FIELDS})


class ControllerNode:
    """Estimator, causal classifier, preview, strategy and the one fallback policy."""

    def __init__(self, strategy: Controller, setup: ControllerSetup, *, preview: str = "predicted",
                 horizon: int = 20, estimator: Any = None, soc0_guess: float | None = None,
                 fallback: RuleController | None = None, name: str | None = None,
                 realtime: bool = False, soc0: float | None = None,
                 n_stages: int | None = None) -> None:
        if preview not in PREVIEWS:
            raise ConfigError(f"preview {preview!r} unknown; choose one of {', '.join(PREVIEWS)}")
        self.strategy = strategy
        self.setup = setup
        self.name = name or getattr(strategy, "name", type(strategy).__name__)
        self.dt = float(setup.dt)
        self.estimator = estimator            # None: the ideal SOC sensor (status.soc_true)
        #: the run's target SOC_0, a setting of the run (the spec's soc0, else the vehicle's):
        #: what a charge-sustaining strategy returns to. Never the estimate: an estimator
        #: started off (``soc0_guess``) must not move the strategy's reference.
        self.soc0 = float(setup.soc0 if soc0 is None else soc0)
        self.soc0_guess = float(self.soc0 if soc0_guess is None else soc0_guess)
        #: the run's length in stages where known (the plant's cycle; over CAN, the setup's
        #: manifest): handed to a strategy that uses the time to go (``set_run_length``)
        self.n_stages = None if n_stages is None else int(n_stages)
        self.fallback = fallback or RuleController(setup.model, setup.rule_cfg, source="fallback-rule")
        if preview == "perfect":
            oracle = setup.require_oracle(f"{self.name} with the perfect preview")
            self.provider: Any = PerfectPreview(oracle.stages, horizon)
        else:
            self.provider = PredictedPreview(horizon, setup.model.longitudinal,
                                             load_preview_config(), setup.pattern_cfg)
        self.preview_kind = preview
        self.realtime = realtime
        self.reset()

    @property
    def realtime(self) -> bool:
        return self._realtime

    @realtime.setter
    def realtime(self, value: bool) -> None:
        """Under a real-time clock the strategy's time budget applies (never in simulation)."""
        self._realtime = bool(value)
        if hasattr(self.strategy, "realtime"):
            self.strategy.realtime = self._realtime

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        self._clf = CausalClassifier(self.setup.pattern_cfg, self.dt)
        self._history = _History(self.dt, self.setup.pattern_cfg)
        self._soc = self.soc0_guess
        if self.estimator is not None:
            self.estimator.reset(self.soc0_guess)
        # the strategies' reference is the run's SOC_0; only the estimator starts from the guess
        self.fallback.reset(self.soc0)
        set_length = getattr(self.strategy, "set_run_length", None)
        if callable(set_length):
            set_length(self.n_stages)
        self.strategy.reset(self.soc0)
        self.n_errors = 0
        self.errors: list[str] = []
        self.last_diag: ControllerDiag | None = None
        self._k = -1

    def step(self, status: PlantStatus) -> Command:
        k = int(status.k)
        if k != self._k + 1:
            log.warning("controller node: status of stage %d after stage %d", k, self._k)
        self._k = k
        soc = self._estimate(status)
        v_kmh = float(status.v) * M_S_TO_KMH
        if self._history.n == 0:   # the first status since reset: stage 0, or after a restart
            self._clf.reset(v_kmh)
        pattern = self._clf.update(v_kmh)
        seen = self._history.append(status)
        obs = Observation(k=k, t=float(status.t), soc=soc, w_e=float(status.w_e), v=float(status.v),
                          pattern=pattern)
        # the causal preview sees the statuses received, in order (a lost one leaves a gap)
        preview = self.provider.get(k if self.preview_kind == "perfect" else seen.n - 1, seen)

        t0 = time.perf_counter()
        try:
            out = self.strategy.step(obs, preview)
            bad = None if _valid_command(out) else f"invalid command {out!r}"
        except Exception as exc:  # noqa: BLE001 -- the node survives any strategy failure ...
            reraise_if_interrupted(exc)    # ... but never takes the user's Ctrl-C for one
            out, bad = None, f"{type(exc).__name__}: {exc}"
        step_time = time.perf_counter() - t0
        cmd = out if (bad is None and isinstance(out, Command)) else self._fallback(k, bad or "", obs, preview)
        cmd = replace(cmd, w_e=float(cmd.w_e), t_e=float(cmd.t_e), source=str(cmd.source or self.name), k=k)
        self.last_diag = ControllerDiag(k=k, soc_est=soc, pattern=int(pattern),
                                        step_time_s=step_time, source=cmd.source)
        return cmd

    def report(self) -> dict | None:
        """The strategy's own figures (the MPC's solver statistics), if it has any."""
        report = getattr(self.strategy, "report", None)
        return report() if callable(report) else None

    # ------------------------------------------------------------------ pieces
    def _estimate(self, status: PlantStatus) -> float:
        if self.estimator is None:
            if status.soc_true is None:
                raise ConfigError("estimator 'truth' needs the ideal SOC sensor, but the status "
                                  f"of stage {status.k} carries no soc_true")
            self._soc = float(status.soc_true)
        elif getattr(self.estimator, "reads_soc_sensor", False):
            # the fused filter: the BMS's SOC signal (with its bias) besides current and voltage;
            # stage 0 carries no battery sample yet, only the reading that initialises the filter
            if status.k > 0:
                self._soc = float(self.estimator.step(status.i_batt, status.v_batt, bool(status.batt_valid),
                                                      self.dt, soc_reported=status.soc_true))
            else:
                self._soc = float(self.estimator.start(status.soc_true))
        elif status.k > 0:
            self._soc = float(self.estimator.step(status.i_batt, status.v_batt,
                                                  bool(status.batt_valid), self.dt))
        return self._soc

    def _fallback(self, k: int, why: str, obs: Observation, preview) -> Command:
        self.n_errors += 1
        msg = f"stage {k}: controller {self.name!r} failed: {why}"
        if self.n_errors <= 5:
            log.warning("%s; rule-based fallback used", msg)
        if len(self.errors) < _MAX_MESSAGES:
            self.errors.append(msg)
        try:
            return self.fallback.step(obs, preview)
        except Exception as exc:  # noqa: BLE001
            reraise_if_interrupted(exc)
            log.error("stage %d: rule fallback failed too (%s); engine idles", k, exc)
            return Command(w_e=self.setup.model.engine.w_min, t_e=0.0, source="fallback-idle")


def _valid_command(cmd: Any) -> bool:
    return (isinstance(cmd, Command) and isinstance(cmd.w_e, (int, float, np.floating))
            and isinstance(cmd.t_e, (int, float, np.floating))
            and math.isfinite(float(cmd.w_e)) and math.isfinite(float(cmd.t_e)))
