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
training cycles only** (:func:`tune_ecms`, never the cycle under test, as the causal cost-to-go
of the MPC is fitted) to minimise the mean SOC-corrected fuel (:mod:`emtmpc.accounting`) relative
to each cycle's lossless floor, with a penalty for ending outside SOC_0 ± 0.005 (half the
charge-sustaining window: margin for the cycle it has not seen); the result is
cached on disk keyed by everything it depends on. Every number of the strategy is in
``configs/controllers/ecms.toml`` with its reason.

The strategy reads only the observation (SOC estimate) and the current stage of the preview
(the driver's request), like the rule-based one: it is causal. It is deterministic: argmin over
a fixed grid, ties broken by the lowest index.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field, model_validator

from emtmpc.config import _Frozen, load_with_overrides
from emtmpc.errors import ConfigError
from emtmpc.messages import Command
from emtmpc.model.emt import BATT_CHARGE, BATT_DISCHARGE, SOC_WINDOW, EMTModel, decision_grid
from emtmpc.model.fast import FastGrid
from emtmpc.resources import resolve

log = logging.getLogger(__name__)

FORMAT = "emtmpc-ecms-tuning/1"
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
    kp_values: list[Annotated[float, Field(ge=0, le=1e4)]] = [25.0, 50.0, 100.0]
    ki_values: list[Annotated[float, Field(ge=0, le=100)]] = [0.0, 0.02]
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
        s = self.equivalence_factor(soc, dt)
        bat = self.model.battery
        r = self.grid(np.array([v]), np.array([force]), np.array([p_c]), soc, dt)
        p_ech = -r.dsoc[0] * (bat.capacity_as * float(bat.v_oc(soc)) / dt)
        cost = r.fuel_rate[0] + (s * self._per_j) * p_ech + self._sf * r.shortfall[0]
        mask = r.mask[0]
        ok = mask == 0
        if not ok.any():
            # nothing feasible (SOC or battery limits at every point): the best decision within
            # the component limits; the plant projects it onto what the battery allows
            ok = (mask & _RELAXED) == 0
            if not ok.any():
                ok = np.ones_like(ok)
        return int(np.argmin(np.where(ok, cost, np.inf))), r

    def step(self, obs, preview) -> Command:
        d, _ = self.decide(float(preview.v[0]), float(preview.force[0]), float(preview.p_c[0]),
                           float(obs.soc), float(preview.dt))
        return Command(w_e=float(self.grid.w_e[d]), t_e=float(self.grid.t_e[d]), source=self.source)

    def report(self) -> dict[str, Any]:
        return {"ecms": {**asdict(self.params), "s_last": self.s}}


def rollout(ctrl: ECMSController, stages, soc0: float) -> tuple[float, float]:
    """Fuel [g] and final SOC of ``ctrl`` over ``stages`` on the quasi-static model with the
    true SOC (what the closed loop with the default plant and estimator ``truth`` does when the
    decisions are feasible), without the loop's bookkeeping: the tuning's inner loop."""
    ctrl.reset(soc0)
    soc, fuel = float(soc0), 0.0
    dt = float(stages.dt)
    for k in range(stages.n):
        d, r = ctrl.decide(float(stages.v[k]), float(stages.force[k]), float(stages.p_c[k]), soc, dt)
        fuel += float(r.fuel_rate[0, d]) * dt
        soc += float(r.dsoc[0, d])
    return fuel, soc


def tune_ecms(train: list[str], vehicle: Any = "heavy_tracked", cfg: ECMSConfig | None = None,
              *, use_cache: bool = True, progress=None) -> ECMSParams:
    """ECMS parameters tuned on the ``train`` cycles (names or paths; never the cycle under
    test): the (s0, kp, ki) of the search in ``cfg`` minimising the mean over the training cycles
    of ``fuel_equiv_g / lossless_floor_g`` + ``sustain_penalty_per_soc * max(|dSOC| -
    sustain_window, 0)``.
    Deterministic; cached on disk (:func:`emtmpc.accounting.json_cache`) keyed by the format, the
    vehicle configuration, each training cycle, the config and the source of the code involved."""
    from dp_offline import artifact
    from emtmpc import accounting
    from emtmpc.context import make_context

    cfg = cfg or load_ecms_config()
    train = list(train)
    if not train:
        raise ConfigError("ECMS tuning needs at least one training cycle")
    ctxs = [make_context(name, vehicle=vehicle) for name in train]
    key = {"format": FORMAT, "vehicle": artifact.vehicle_hash(ctxs[0].vehicle_cfg),
           "train": [[c.cycle.name, artifact.cycle_hash(c.cycle)] for c in ctxs],
           "config": cfg.model_dump(),
           "source": accounting.source_digest((
               "emtmpc.control.ecms", "emtmpc.model.fast", "emtmpc.model.emt", "emtmpc.model.components",
               "emtmpc.model.longitudinal", "emtmpc.cycles", "emtmpc.accounting", "dp_offline.solver",
               "dp_offline.kernel"))}

    def compute() -> dict[str, Any]:
        return asdict(_search(ctxs, cfg, progress))

    data = accounting.json_cache("ecms-tuning", key, compute) if use_cache else compute()
    params = ECMSParams(**{k: float(data[k]) for k in ("s0", "kp", "ki")})
    log.info("ECMS tuned on %s: s0 %.3f, kp %.1f, ki %.3f", ", ".join(train), params.s0, params.kp, params.ki)
    return params


def _search(ctxs, cfg: ECMSConfig, progress=None) -> ECMSParams:
    from emtmpc import accounting

    items = []
    for c in ctxs:
        lam = accounting.charge_value(c).g_per_soc
        items.append((c, lam, accounting.lossless_floor_g(c)))
    ctrl = ECMSController(ctxs[0].model, cfg, ECMSParams(2.5, 0.0, 0.0))
    memo: dict[tuple[float, float, float], float] = {}
    n_coarse = int(round((cfg.s0_hi - cfg.s0_lo) / cfg.s0_coarse_step)) + 1
    n_fine = int(round(cfg.s0_coarse_step / cfg.s0_fine_step))
    n_total = n_coarse * len(cfg.kp_values) * len(cfg.ki_values) + 2 * n_fine + 1   # at most
    update = None
    if progress is None:          # the front end's reporter, if it installed one
        from emtmpc import progress as ambient

        update = ambient.task(f"A-ECMS tuning on {len(ctxs)} cycles [candidates]", n_total)

        def progress(done: int) -> None:
            update(done, n_total)      # type: ignore[misc]

    def score(s0: float, kp: float, ki: float) -> float:
        k = (round(s0, 9), kp, ki)
        if k not in memo:
            ctrl.params = ECMSParams(s0, kp, ki)
            total = 0.0
            for c, lam, floor in items:
                soc0 = float(c.model.battery.soc0)
                fuel, soc_f = rollout(ctrl, c.stages, soc0)
                excess = max(abs(soc_f - soc0) - cfg.sustain_window, 0.0)
                total += (accounting.fuel_equiv_g(fuel, soc0, soc_f, lam) / floor
                          + cfg.sustain_penalty_per_soc * excess)
            memo[k] = total / len(items)
            if progress is not None:
                progress(len(memo))
        return memo[k]

    coarse = np.linspace(cfg.s0_lo, cfg.s0_lo + (n_coarse - 1) * cfg.s0_coarse_step, n_coarse)
    best = min(((score(float(s0), kp, ki), float(s0), kp, ki)
                for kp in cfg.kp_values for ki in cfg.ki_values for s0 in coarse))
    _, s0_best, kp, ki = best
    fine = s0_best + cfg.s0_fine_step * np.arange(-n_fine, n_fine + 1)
    fine = fine[(fine >= cfg.s_min) & (fine <= cfg.s_max)]
    best = min([best] + [(score(float(s0), kp, ki), float(s0), kp, ki) for s0 in fine])
    _, s0, kp, ki = best
    if update is not None:    # the fine search may stop short of its bound (the window's edge)
        update(n_total, n_total)
    log.info("ECMS search: %d evaluations, best score %.5f", len(memo), best[0])
    return ECMSParams(round(float(s0), 9), float(kp), float(ki))     # 2.42, not 2.4200000000000004


def _train_default(ctx) -> list[str]:
    from emtmpc.resources import shipped_names

    cycle = getattr(ctx, "cycle", None)
    test = getattr(cycle, "name", None) or getattr(ctx, "cycle_name", None)
    if test is None:
        raise ConfigError("strategy 'ecms': the training cycles are not known; pass option "
                          "train=[cycle names] (never the cycle under test)")
    return [n for n in shipped_names("cycles") if n != test]


def make_ecms(ctx, options: dict | None = None) -> ECMSController:
    """Registry factory. Options: ``config`` (name or path of an ECMS TOML, default ``ecms``),
    ``train`` (training cycle names; default the shipped cycles other than the one under test),
    ``params`` (dict s0/kp/ki: skip the tuning), ``name``."""
    options = dict(options or {})
    cfg = load_ecms_config(options.pop("config", "ecms"))
    params = options.pop("params", None)
    train = options.pop("train", None)
    name = options.pop("name", "ecms")
    progress = options.pop("progress", None)
    if options:
        raise ConfigError(f"strategy 'ecms': unknown option(s) {', '.join(sorted(options))}; "
                          f"known: config, train, params, name, progress")
    if params is None:
        train = list(train) if train is not None else _train_default(ctx)
        test = getattr(getattr(ctx, "cycle", None), "name", None) or getattr(ctx, "cycle_name", None)
        if test is not None and test in train:
            log.warning("ECMS tuned on %s, the cycle under test: the result is not causal", test)
        # the setup's own vehicle configuration (a sweep may have changed its parameters)
        params = tune_ecms(train, vehicle=ctx.vehicle_cfg, cfg=cfg, progress=progress)
    elif not isinstance(params, ECMSParams):
        params = ECMSParams(**{k: float(params[k]) for k in ("s0", "kp", "ki")})
    ctrl = ECMSController(ctx.model, cfg, params)
    ctrl.name = name
    return ctrl
