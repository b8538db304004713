"""The A-ECMS tuning: (s0, kp, ki) from training cycles, as a calibration artifact.

The strategy (:mod:`emtmpc.control.ecms`) only runs the parameters it is given. Here they are
searched: the (s0, kp, ki) of the grid in the ECMS config minimising the mean over the training
cycles of ``fuel_equiv_g / lossless_floor_g`` (:mod:`emtmpc.calibration.accounting`) +
``sustain_penalty_per_soc * max(|dSOC| - sustain_window, 0)``, each cycle rolled out on the
quasi-static model with the true SOC (:func:`rollout`). Deterministic. The artifact (kind
``ecms-tuning``) is keyed by the training cycles' content, the vehicle configuration, the config
and the source of the code involved.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from emtmpc.cache import source_digest
from emtmpc.calibration.artifact import cached, stages_hash, vehicle_hash
from emtmpc.control.ecms import ECMSConfig, ECMSController, ECMSParams, load_ecms_config
from emtmpc.control.setup import CalibrationArtifact
from emtmpc.errors import ConfigError

log = logging.getLogger(__name__)

KIND = "ecms-tuning"
FORMAT = "emtmpc-ecms-tuning/2"
SOURCES = ("emtmpc.control.ecms", "emtmpc.calibration.ecms", "emtmpc.model.fast", "emtmpc.model.emt",
           "emtmpc.model.components", "emtmpc.model.longitudinal", "emtmpc.cycles",
           "emtmpc.calibration.accounting", "dp_offline.solver", "dp_offline.kernel")


def rollout(ctrl: ECMSController, stages: Any, soc0: float) -> tuple[float, float]:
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


def criterion_term(ctrl: ECMSController, ctx: Any, g_per_soc: float, floor_g: float, cfg: ECMSConfig) -> float:
    """One training cycle's term of the tuning criterion for ``ctrl`` as it is set: its
    :func:`rollout` from the cycle's SOC_0, ``fuel_equiv_g / floor_g + sustain_penalty_per_soc *
    max(|dSOC| - sustain_window, 0)`` (``g_per_soc``: the cycle's marginal value of charge,
    ``floor_g``: its lossless floor)."""
    from emtmpc.calibration import accounting

    soc0 = float(ctx.model.battery.soc0)
    fuel, soc_f = rollout(ctrl, ctx.stages, soc0)
    excess = max(abs(soc_f - soc0) - cfg.sustain_window, 0.0)
    return accounting.fuel_equiv_g(fuel, soc0, soc_f, g_per_soc) / floor_g + cfg.sustain_penalty_per_soc * excess


def tune_on(ctxs: Sequence[Any], cfg: ECMSConfig | None = None, *, use_cache: bool = True,
            progress: Any = None) -> CalibrationArtifact:
    """The tuning artifact of the training contexts ``ctxs`` (already free of the test cycle)."""
    cfg = cfg or load_ecms_config()
    if not ctxs:
        raise ConfigError("ECMS tuning needs at least one training cycle")
    inputs = {"vehicle": vehicle_hash(ctxs[0].vehicle_cfg),
              "train": [stages_hash(c.stages) for c in ctxs], "config": cfg.model_dump()}

    def compute() -> dict[str, Any]:
        return {**asdict(_search(ctxs, cfg, progress)), "trained_on": ",".join(c.cycle.name for c in ctxs)}

    art = cached(KIND, FORMAT, inputs, source_digest(SOURCES), compute, use_cache=use_cache)
    log.info("ECMS tuned on %s: s0 %.3f, kp %.1f, ki %.3f", art.data["trained_on"], art.data["s0"],
             art.data["kp"], art.data["ki"])
    return art


def tune_ecms(train: Sequence[str], vehicle: Any = "heavy_tracked", cfg: ECMSConfig | None = None,
              *, use_cache: bool = True, progress: Any = None) -> ECMSParams:
    """ECMS parameters tuned on the ``train`` cycles (names or paths) with ``vehicle`` (a name
    or a validated config); no exclusion here: :func:`emtmpc.calibration.prepare` chooses the
    training set of a run."""
    from emtmpc.context import make_context

    train = list(train)
    if not train:
        raise ConfigError("ECMS tuning needs at least one training cycle")
    art = tune_on([make_context(n, vehicle=vehicle) for n in train], cfg, use_cache=use_cache,
                  progress=progress)
    return params_of(art)


def params_of(art: CalibrationArtifact) -> ECMSParams:
    return ECMSParams(**{k: float(art.data[k]) for k in ("s0", "kp", "ki")})


def _search(ctxs: Sequence[Any], cfg: ECMSConfig, progress: Any = None) -> ECMSParams:
    from emtmpc.calibration import accounting

    items = []
    for c in ctxs:
        lam = accounting.charge_value(c).g_per_soc
        items.append((c, lam, accounting.lossless_floor_g(c)))
    ctrl = ECMSController(ctxs[0].model, cfg, ECMSParams(2.5, 0.0, 0.0))
    memo: dict[tuple[float, float, float], float] = {}
    update = None
    n_coarse = round((cfg.s0_hi - cfg.s0_lo) / cfg.s0_coarse_step) + 1
    n_fine = round(cfg.s0_coarse_step / cfg.s0_fine_step)
    n_total = n_coarse * len(cfg.kp_values) * len(cfg.ki_values) + 2 * n_fine + 1   # at most
    if progress is None:          # the front end's reporter, if it installed one
        from emtmpc import progress as ambient

        update = ambient.task(f"A-ECMS tuning on {len(ctxs)} cycles [candidates]", n_total)

        def progress(done: int) -> None:
            update(done, n_total)

    def score(s0: float, kp: float, ki: float) -> float:
        k = (round(s0, 9), kp, ki)
        if k not in memo:
            ctrl.params = ECMSParams(s0, kp, ki)
            memo[k] = sum(criterion_term(ctrl, c, lam, floor, cfg) for c, lam, floor in items) / len(items)
            if progress is not None:
                progress(len(memo))
        return memo[k]

    coarse = np.linspace(cfg.s0_lo, cfg.s0_lo + (n_coarse - 1) * cfg.s0_coarse_step, n_coarse)
    best = min((score(float(s0), kp, ki), float(s0), kp, ki)
                for kp in cfg.kp_values for ki in cfg.ki_values for s0 in coarse)
    _, s0_best, kp, ki = best
    fine = s0_best + cfg.s0_fine_step * np.arange(-n_fine, n_fine + 1)
    fine = fine[(fine >= cfg.s_min) & (fine <= cfg.s_max)]
    best = min([best] + [(score(float(s0), kp, ki), float(s0), kp, ki) for s0 in fine])
    _, s0, kp, ki = best
    if update is not None:    # the fine search may stop short of its bound (the window's edge)
        update(n_total, n_total)
    log.info("ECMS search: %d evaluations, best score %.5f", len(memo), best[0])
    return ECMSParams(round(float(s0), 9), float(kp), float(ki))     # 2.42, not 2.4200000000000004
