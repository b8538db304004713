"""Adaptive ECMS: the industry's usual alternative to an MPC (docs/mpc.md compares them).

The equivalent consumption minimisation strategy (Paganelli et al. 2002; the adaptive form of
Onori, Serrao & Rizzoni, *Hybrid Electric Vehicles: Energy Management Strategies*, 2016, ch. 5)
chooses at every step the decision that minimises the fuel rate plus the battery's chemical
power converted into fuel by an equivalence factor ``s``:

    J(d) = mdot_fuel(d) + s(t) * P_ech(d) / Q_lhv + c_sf * shortfall(d)
    P_ech = V_oc(SOC) * I_discharge = -V_oc * dSOC(d) * C / dt      (discharge > 0)

over the model's decision grid (engine speed x torque fraction of full load, the DP's 19 x 21
by default: :func:`emtmpc.model.emt.decision_grid`), evaluated by the compiled model
(:class:`emtmpc.model.fast.FastGrid`) at the present SOC estimate. The equivalence factor is
adapted by SOC feedback, a PI controller on the deviation from the run's initial SOC::

    s(t) = clip(s0 + kp (SOC_0 - SOC) + ki * integral (SOC_0 - SOC) dt, s_min, s_max)

(the integral is frozen while ``s`` is clipped: anti-windup). ``s0, kp, ki`` are **tuned on
training cycles only** (:mod:`emtmpc.calibration.ecms`, never the cycle under test, as the causal
cost-to-go of the MPC is fitted) to minimise the mean SOC-corrected fuel relative to each cycle's
lossless floor, with a penalty for ending outside SOC_0 ± 0.005 (half the charge-sustaining
window: margin for the cycle it has not seen); the result is a calibration artifact the
controller receives in its :class:`~emtmpc.control.setup.ControllerSetup`. Every number of the strategy is in
``configs/controllers/ecms.toml`` with its reason.

The strategy reads only the observation (SOC estimate) and the current stage of the preview
(the driver's request), like the rule-based one: it is causal. It is deterministic: argmin over
a fixed grid, ties broken by the lowest index.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from numba import njit
from pydantic import Field, model_validator

from emtmpc.config import _Frozen, load_with_overrides
from emtmpc.control.setup import ControllerSetup, ECMSTuningNeed, Need
from emtmpc.messages import Command
from emtmpc.model.emt import BATT_CHARGE, BATT_DISCHARGE, SOC_WINDOW, EMTModel, decision_grid
from emtmpc.model.fast import FastGrid
from emtmpc.resources import resolve

if TYPE_CHECKING:
    from emtmpc.control.base import Observation, Preview

log = logging.getLogger(__name__)

_RELAXED = ~(SOC_WINDOW | BATT_CHARGE | BATT_DISCHARGE)


class ECMSConfig(_Frozen):
    """The ECMS and its tuning search (see configs/controllers/ecms.toml)."""

    n_speed: Annotated[int, Field(ge=2, le=400)] = 19
    n_torque: Annotated[int, Field(ge=2, le=400)] = 21
    s_min: Annotated[float, Field(gt=0, le=20)] = 1.0
    s_max: Annotated[float, Field(gt=0, le=20)] = 5.0
    shortfall_penalty_g_per_kj: Annotated[float, Field(ge=0, le=1e6)] = 100.0
    # tuning search: s0 on a coarse grid, then refined around the best (kp, ki, s0)
    s0_lo: Annotated[float, Field(gt=0, le=20)] = 1.6
    s0_hi: Annotated[float, Field(gt=0, le=20)] = 3.6
    s0_coarse_step: Annotated[float, Field(gt=0, le=5)] = 0.1
    s0_fine_step: Annotated[float, Field(gt=0, le=5)] = 0.02
    kp_values: list[Annotated[float, Field(ge=0, le=1e4)]] = [25.0, 50.0, 100.0]  # noqa: RUF012 -- pydantic copies defaults
    ki_values: list[Annotated[float, Field(ge=0, le=100)]] = [0.0, 0.02]  # noqa: RUF012 -- pydantic copies defaults
    sustain_penalty_per_soc: Annotated[float, Field(ge=0, le=1e6)] = 10.0
    sustain_window: Annotated[float, Field(gt=0, le=0.1)] = 0.005

    @model_validator(mode="after")
    def _check(self) -> ECMSConfig:
        if not self.s_min < self.s_max:
            raise ValueError(f"s_min={self.s_min} must be below s_max={self.s_max}")
        if not self.s_min <= self.s0_lo < self.s0_hi <= self.s_max:
            raise ValueError(f"need s_min <= s0_lo < s0_hi <= s_max, got {self.s_min}, "
                             f"{self.s0_lo}, {self.s0_hi}, {self.s_max}")
        if not self.kp_values or not self.ki_values:
            raise ValueError("kp_values and ki_values need at least one value each")
        return self


def load_ecms_config(name_or_path: str | Path = "ecms", **overrides: Any) -> ECMSConfig:
    """The ECMS config file, then ``overrides``, validated together (one ConfigError)."""
    return load_with_overrides(ECMSConfig, resolve("controllers", name_or_path), overrides)


@dataclass(frozen=True)
class ECMSParams:
    """The tuned part: nominal equivalence factor and the PI gains of the SOC feedback."""

    s0: float            # [-] fuel power per chemical battery power
    kp: float            # [1 per unit SOC]
    ki: float            # [1 per (unit SOC * s)]


@njit(cache=True)
def feasible(mask: np.ndarray, relaxed: int = _RELAXED) -> np.ndarray:
    """The decisions A-ECMS may take, from a stage's grid mask: the feasible ones; if there are
    none (SOC or battery limits at every point), those within the component limits (the plant
    projects the choice onto what the battery allows); if there are none of those either, all.
    ``relaxed``: the mask bits of the component limits (compiled, one pass per level)."""
    ok = mask == 0
    if not ok.any():
        ok = (mask & relaxed) == 0
        if not ok.any():
            ok = np.ones(mask.size, dtype=np.bool_)
    return ok


@njit(cache=True)
def _argmin_j(fuel: np.ndarray, dsoc: np.ndarray, shortfall: np.ndarray, ok: np.ndarray, s_per_j: float,
              c_dt: float, sf: float) -> int:
    # argmin over the feasible decisions of J = fuel + (s / Q_lhv) (-dSOC C V_oc / dt) + c_sf shortfall,
    # as np.argmin(np.where(ok, J, inf)) computes it: the same operations in the same order, the
    # first index of the least value (of the first NaN if there is one; 0 if every value is inf)
    best_i = 0
    best = np.inf
    for i in range(fuel.size):
        v = fuel[i] + s_per_j * (-dsoc[i] * c_dt) + sf * shortfall[i] if ok[i] else np.inf
        if np.isnan(v):
            return i
        if v < best:
            best, best_i = v, i
    return best_i


class ECMSController:
    """Adaptive ECMS (module docstring). ``decide`` is the whole strategy; ``step`` wraps it."""

    name = "ecms"

    def __init__(self, model: EMTModel, cfg: ECMSConfig, params: ECMSParams, source: str = "ecms") -> None:
        self.model = model
        self.cfg = cfg
        self.params = params
        self.source = source
        w_e, _, t_e = decision_grid(model, cfg.n_speed, cfg.n_torque)
        self.grid = FastGrid(model, w_e, t_e)
        self._per_j = 1.0 / model.engine.lhv_j_per_g
        self._sf = cfg.shortfall_penalty_g_per_kj / 1e3          # g/s per W of shortfall
        self.reset(model.battery.soc0)

    def reset(self, soc0: float) -> None:
        self.soc_ref = float(soc0)
        self._integral = 0.0
        self.s = self.params.s0

    def equivalence_factor(self, soc: float, dt: float) -> float:
        """s(t) from the PI law; advances the integral by one step of ``dt`` (anti-windup)."""
        p, c = self.params, self.cfg
        e = self.soc_ref - soc
        s = p.s0 + p.kp * e + p.ki * self._integral
        if c.s_min < s < c.s_max:
            self._integral += e * dt
        self.s = min(max(s, c.s_min), c.s_max)
        return self.s

    def decide(self, v: float, force: float, p_c: float, soc: float, dt: float) -> tuple[int, Any]:
        """Index of the decision minimising J at this stage and SOC, and the grid result."""
        d, r, _, _ = self._decide(v, force, p_c, soc, dt)
        return d, r

    def stage(self, v: float, force: float, p_c: float, soc: float, dt: float) -> tuple[Any, np.ndarray, float]:
        """One stage on the decision grid at ``soc``: the grid result, the decisions A-ECMS may
        take (:func:`feasible`) and C V_oc / dt, the chemical power per unit SOC increment."""
        bat = self.model.battery
        r = self.grid(np.array([v]), np.array([force]), np.array([p_c]), soc, dt)
        return r, feasible(r.mask[0]), bat.capacity_as * float(bat.v_oc(soc)) / dt

    def _decide(self, v: float, force: float, p_c: float, soc: float,
                dt: float) -> tuple[int, Any, np.ndarray, float]:
        # decide(), with :meth:`stage`'s feasible set and C V_oc / dt, which the charge-balance
        # law's observation reuses
        s = self.equivalence_factor(soc, dt)
        r, ok, c_dt = self.stage(v, force, p_c, soc, dt)
        d = _argmin_j(r.fuel_rate[0], r.dsoc[0], r.shortfall[0], ok, s * self._per_j, c_dt, self._sf)
        return int(d), r, ok, c_dt

    def step(self, obs: Observation, preview: Preview) -> Command:
        d, _ = self.decide(float(preview.v[0]), float(preview.force[0]), float(preview.p_c[0]),
                           float(obs.soc), float(preview.dt))
        return Command(w_e=float(self.grid.w_e[d]), t_e=float(self.grid.t_e[d]), source=self.source)

    def report(self) -> dict[str, Any]:
        return {"ecms": {**asdict(self.params), "s_last": self.s}}


class ECMSParamsOptions(_Frozen):
    """Fixed parameters (no tuning)."""

    s0: Annotated[float, Field(gt=0, le=20)]
    kp: Annotated[float, Field(ge=0, le=1e4)]
    ki: Annotated[float, Field(ge=0, le=100)]


class ECMSOptions(_Frozen):
    """Options of strategy ``ecms``: ``config`` (name or path of an ECMS TOML), ``train``
    (training cycle names; default the shipped cycles that do not overlap the cycle under test),
    ``params`` (s0/kp/ki: skip the tuning), ``name``."""

    config: str = "ecms"
    train: tuple[str, ...] | None = None
    params: ECMSParamsOptions | None = None
    name: str = "ecms"

    def config_files(self) -> dict[str, tuple[str, str]]:
        """The files these options read, by role (a sweep's input hashes)."""
        return {"ecms_config": ("controllers", self.config)}

    def needs(self, setup: ControllerSetup) -> tuple[Need, ...]:
        if self.params is not None:
            return ()
        return (ECMSTuningNeed(config=load_ecms_config(self.config), train=self.train),)


def make_ecms(setup: ControllerSetup, options: ECMSOptions) -> ECMSController:
    """Registry factory: the ECMS with ``options.params``, else the tuned parameters of the
    setup's ``ecms-tuning`` artifact."""
    cfg = load_ecms_config(options.config)
    if options.params is not None:
        params = ECMSParams(options.params.s0, options.params.kp, options.params.ki)
    else:
        art = setup.artifact("ecms-tuning", options.name)
        params = ECMSParams(**{k: float(art.data[k]) for k in ("s0", "kp", "ki")})
    ctrl = ECMSController(setup.model, cfg, params)
    ctrl.name = options.name
    return ctrl
