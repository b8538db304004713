"""The time-to-go price law's tuning (s0, gain, tau_min, gain_cap) from training cycles (kind ``price-tuning``).

The law (:class:`emtmpc.control.mpc.price.TimeToGoParams`) is tuned exactly as A-ECMS's PI law
is (:mod:`emtmpc.calibration.ecms`): the same criterion — the mean over the training cycles of
``fuel_equiv_g / lossless_floor_g`` + ``sustain_penalty_per_soc * max(|dSOC| - sustain_window,
0)`` — on the same rollout (:func:`emtmpc.calibration.ecms.rollout`: A-ECMS's minimisation on the
quasi-static model with the true SOC, i.e. the MPC with the priced terminal at H = 1 without the
shape), and the same search: s0 on the ECMS config's coarse grid for every pair of the gain
grid, then refined around the best. Only the gain grid differs: ``gain x tau_min x gain_cap``
(the MPC config's ``price_gain_values``, ``price_tau_min_values`` and ``price_gain_cap_values``;
no cap values: no cap) in place of ``kp x ki``.
Deterministic. The artifact is keyed by the training cycles' content, the vehicle, both configs'
search fields and the code.

The charge-balance law (:class:`emtmpc.control.mpc.price.BalanceParams`, kind
``balance-tuning``) is tuned the same way: the same criterion and rollout, its offset on
-offset_max..offset_max by A-ECMS's coarse s0 step for every (gain, tau_min, gain_cap) of the MPC
config's grids, then refined by the fine step. Its training SOC rate r(p) is computed from the
same training cycles (:func:`training_rate`), so the held-out cycle never enters it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from emtmpc.cache import source_digest
from emtmpc.calibration.artifact import cached, stages_hash, vehicle_hash
from emtmpc.calibration.ecms import SOURCES as ECMS_SOURCES
from emtmpc.calibration.ecms import criterion_term
from emtmpc.control.ecms import ECMSConfig
from emtmpc.control.mpc.price import (
    BalanceECMS,
    BalanceParams,
    TimeToGoECMS,
    TimeToGoParams,
    add_stage_curve,
    cap_grid,
    cap_of,
    price_grid,
    stored_cap,
)
from emtmpc.control.setup import CalibrationArtifact
from emtmpc.errors import ConfigError

log = logging.getLogger(__name__)

KIND = "price-tuning"
FORMAT = "emtmpc-price-tuning/1"
SOURCES = (*ECMS_SOURCES, "emtmpc.control.mpc.price", "emtmpc.calibration.price")

#: (cycle content hash, s0, gain, tau_min, gain_cap) -> criterion term of that cycle: shared by the
#: folds of a leave-one-out study in one process (a cycle's rollout does not depend on the fold)
Memo = dict[tuple[str, float, float, float, float], float]
#: the process's memos, one per (vehicle, ECMS config): a leave-one-out study tunes ten folds on
#: overlapping training sets; :func:`preload` hands it terms computed elsewhere
_MEMOS: dict[str, Memo] = {}


def _memo_for(vehicle_cfg: Any, cfg: ECMSConfig) -> Memo:
    import json

    key = vehicle_hash(vehicle_cfg) + json.dumps(cfg.model_dump(), sort_keys=True)
    return _MEMOS.setdefault(key, {})


def preload(vehicle_cfg: Any, cfg: ECMSConfig, entries: Sequence[Sequence[Any]]) -> None:
    """Criterion terms ``[content hash, s0, gain, tau_min, gain_cap, value]`` computed by another
    process (the same code: ``benchmarks/price_law_study.py --fill``) into this process's memo
    (``gain_cap`` None: no cap)."""
    memo = _memo_for(vehicle_cfg, cfg)
    for h, s0, g, t, c, v in entries:
        memo[(str(h), float(s0), float(g), float(t), cap_of(c))] = float(v)


def _inputs(ctxs: Sequence[Any], ecms_cfg: ECMSConfig, gains: Sequence[float], tau_mins: Sequence[float],
            tau_default_s: float, gains_key: str) -> dict[str, Any]:
    """What a price tuning's artifact depends on, common to both laws, after checking that there
    is something to tune on and to search (``gains_key``: the MPC config's key of ``gains``)."""
    if not ctxs:
        raise ConfigError("price tuning needs at least one training cycle")
    if not gains or not tau_mins:
        raise ConfigError(f"price tuning: {gains_key} and price_tau_min_values need a value each")
    return {"vehicle": vehicle_hash(ctxs[0].vehicle_cfg), "train": [stages_hash(c.stages) for c in ctxs],
            "ecms": ecms_cfg.model_dump(), "gains": [float(g) for g in gains],
            "tau_mins": [float(t) for t in tau_mins], "tau_default_s": float(tau_default_s)}


def tune_on(ctxs: Sequence[Any], ecms_cfg: ECMSConfig, gains: Sequence[float], tau_mins: Sequence[float],
            tau_default_s: float, *, caps: Sequence[float] = (), use_cache: bool = True,
            memo: Memo | None = None) -> CalibrationArtifact:
    """The tuning artifact of the training contexts ``ctxs`` (already free of the test cycle);
    ``caps``: the gain caps to search (empty: no cap)."""
    inputs = _inputs(ctxs, ecms_cfg, gains, tau_mins, tau_default_s, "price_gain_values")
    if caps:     # a key without caps is the uncapped law's, as before caps existed
        inputs["caps"] = [float(c) for c in caps]

    def compute() -> dict[str, Any]:
        best = search(ctxs, ecms_cfg, gains, tau_mins, tau_default_s, caps=caps,
                      memo=_memo_for(ctxs[0].vehicle_cfg, ecms_cfg) if memo is None else memo)
        return {**asdict(best), "gain_cap": stored_cap(best.gain_cap),
                "trained_on": ",".join(c.cycle.name for c in ctxs)}

    art = cached(KIND, FORMAT, inputs, source_digest(SOURCES), compute, use_cache=use_cache)
    log.info("time-to-go price tuned on %s: s0 %.3f, gain %.0f, tau_min %.0f s, gain cap %s",
             art.data["trained_on"], art.data["s0"], art.data["gain"], art.data["tau_min_s"],
             art.data.get("gain_cap"))
    return art


def params_of(art: CalibrationArtifact) -> TimeToGoParams:
    return TimeToGoParams.from_data(art.data)


def coarse_s0(cfg: ECMSConfig) -> np.ndarray:
    """A-ECMS's coarse s0 grid (:func:`emtmpc.calibration.ecms._search`)."""
    n_coarse = round((cfg.s0_hi - cfg.s0_lo) / cfg.s0_coarse_step) + 1
    return np.linspace(cfg.s0_lo, cfg.s0_lo + (n_coarse - 1) * cfg.s0_coarse_step, n_coarse)


def cycle_item(c: Any) -> tuple[Any, str, float, float]:
    """``(context, content hash, marginal value of charge [g/SOC], lossless floor [g])``."""
    from emtmpc.calibration import accounting

    return c, stages_hash(c.stages), accounting.charge_value(c).g_per_soc, accounting.lossless_floor_g(c)


def cycle_term(item: tuple[Any, str, float, float], law: TimeToGoParams, cfg: ECMSConfig, memo: Memo,
               ctrl: TimeToGoECMS | None = None) -> float:
    """One training cycle's term of the criterion for ``law`` (``item`` from :func:`cycle_item`):
    ``fuel_equiv_g / lossless_floor_g + sustain_penalty_per_soc * max(|dSOC| - sustain_window,
    0)`` of the rollout, memoised in ``memo``."""
    c, h, lam, floor = item
    k = (h, law.s0, law.gain, law.tau_min_s, law.gain_cap)
    if k not in memo:
        ctrl = ctrl or TimeToGoECMS(c.model, cfg, law)
        ctrl.law = law
        ctrl.set_run_length(c.stages.n)
        memo[k] = criterion_term(ctrl, c, lam, floor, cfg)
    return memo[k]


def search(ctxs: Sequence[Any], cfg: ECMSConfig, gains: Sequence[float], tau_mins: Sequence[float],
           tau_default_s: float, *, caps: Sequence[float] = (), memo: Memo | None = None) -> TimeToGoParams:
    """A-ECMS's search (:func:`emtmpc.calibration.ecms._search`) over s0 x gain x tau_min x
    gain_cap (``caps`` empty: no cap)."""
    items = [cycle_item(c) for c in ctxs]
    ctrl = TimeToGoECMS(ctxs[0].model, cfg, TimeToGoParams(2.5, 0.0, 1.0, tau_default_s))
    memo = {} if memo is None else memo
    n_eval = 0

    def score(s0: float, gain: float, tau_min: float, cap: float) -> float:
        nonlocal n_eval
        n_eval += 1
        law = TimeToGoParams(round(float(s0), 9), float(gain), float(tau_min), float(tau_default_s), cap)
        return sum(cycle_term(it, law, cfg, memo, ctrl) for it in items) / len(items)

    best = min((score(float(s0), g, t, c), float(s0), float(g), float(t), c)
               for g in gains for t in tau_mins for c in cap_grid(caps) for s0 in coarse_s0(cfg))
    n_fine = round(cfg.s0_coarse_step / cfg.s0_fine_step)
    _, s0_best, g, t, c = best
    fine = s0_best + cfg.s0_fine_step * np.arange(-n_fine, n_fine + 1)
    fine = fine[(fine >= cfg.s_min) & (fine <= cfg.s_max)]
    best = min([best] + [(score(float(s0), g, t, c), float(s0), g, t, c) for s0 in fine])
    _, s0, g, t, c = best
    log.info("price search: %d candidates, best score %.5f", n_eval, best[0])
    return TimeToGoParams(round(float(s0), 9), float(g), float(t), float(tau_default_s), c)


# ---------------------------------------------------------------------- the charge-balance law
BALANCE_KIND = "balance-tuning"
BALANCE_FORMAT = "emtmpc-balance-tuning/1"


def training_rate(ctxs: Sequence[Any], cfg: ECMSConfig, prices: np.ndarray) -> np.ndarray:
    """r(p): the SOC rate [1/s] of the training cycles at each constant price p, i.e. every
    stage's decision grid minimised at p (A-ECMS's minimisation, its feasible set) at the
    cycle's SOC_0, summed over the stages and divided by their total time."""
    total = np.zeros(prices.size)
    time_s = 0.0
    # A-ECMS's grid of the training vehicle, as the search's rollouts use it
    ctrl = BalanceECMS(ctxs[0].model, cfg, BalanceParams(0.0, 0.0, 1.0, (0.0,) * prices.size, float(prices[0])))
    for c in ctxs:
        soc = float(c.model.battery.soc0)
        st = c.stages
        dt = float(st.dt)
        for k in range(st.n):
            r, ok, c_dt = ctrl.stage(float(st.v[k]), float(st.force[k]), float(st.p_c[k]), soc, dt)
            add_stage_curve(ctrl, r, ok, c_dt, prices, total)
        time_s += st.n * dt
    return total / time_s


def offsets(cfg: ECMSConfig, offset_max: float) -> np.ndarray:
    """The balance law's coarse offset grid: -offset_max..offset_max by A-ECMS's coarse s0 step."""
    n = round(offset_max / cfg.s0_coarse_step)
    return np.round(cfg.s0_coarse_step * np.arange(-n, n + 1), 9)


def search_balance(ctxs: Sequence[Any], cfg: ECMSConfig, gains: Sequence[float], tau_mins: Sequence[float],
                   tau_default_s: float, *, caps: Sequence[float] = (), offset_max: float = 0.3,
                   prior_s: float = math.inf, progress: Any = None) -> BalanceParams:
    """A-ECMS's search (criterion, rollout, coarse then fine step) for the charge-balance law:
    the offset on its coarse grid for every (gain, tau_min, gain_cap), then refined around the
    best; the training rate r(p) from the same cycles; ``prior_s`` (T0) is the config's, not
    searched (MPCConfig.price_balance_prior_s gives the reason)."""
    prices = price_grid(cfg.s_min, cfg.s_max)
    rate = tuple(float(v) for v in training_rate(ctxs, cfg, prices))
    items = [cycle_item(c) for c in ctxs]
    base = BalanceParams(0.0, 0.0, 1.0, rate, float(prices[0]), tau_default_s=float(tau_default_s),
                         prior_s=float(prior_s))
    ctrl = BalanceECMS(ctxs[0].model, cfg, base)

    def law_of(off: float, gain: float, tau_min: float, cap: float) -> BalanceParams:
        return replace(base, offset=round(float(off), 9), gain=float(gain), tau_min_s=float(tau_min), gain_cap=cap)

    memo: dict[tuple[float, float, float, float], float] = {}
    coarse = offsets(cfg, offset_max)
    n_fine = round(cfg.s0_coarse_step / cfg.s0_fine_step)
    n_total = len(coarse) * len(gains) * len(tau_mins) * len(cap_grid(caps)) + 2 * n_fine
    if progress is None:
        from emtmpc import progress as ambient

        update = ambient.task(f"charge-balance price tuning on {len(ctxs)} cycles [candidates]", n_total)
    else:
        update = progress

    def score(off: float, gain: float, tau_min: float, cap: float) -> float:
        key = (round(float(off), 9), float(gain), float(tau_min), float(cap))
        if key not in memo:
            law = law_of(*key)
            total = 0.0
            for c, _, lam, floor in items:
                ctrl.law = law
                ctrl.set_run_length(c.stages.n)
                total += criterion_term(ctrl, c, lam, floor, cfg)
            memo[key] = total / len(items)
            update(min(len(memo), n_total), n_total)
        return memo[key]

    best = min((score(o, g, t, c), float(o), float(g), float(t), c)
               for g in gains for t in tau_mins for c in cap_grid(caps) for o in coarse)
    _, o_best, g, t, c = best
    fine = o_best + cfg.s0_fine_step * np.arange(-n_fine, n_fine + 1)
    best = min([best] + [(score(float(o), g, t, c), float(o), g, t, c) for o in fine])
    update(n_total, n_total)
    _, o, g, t, c = best
    log.info("charge-balance search: %d candidates, best score %.5f", len(memo), best[0])
    return law_of(o, g, t, c)


def tune_balance_on(ctxs: Sequence[Any], ecms_cfg: ECMSConfig, gains: Sequence[float], tau_mins: Sequence[float],
                    tau_default_s: float, *, caps: Sequence[float] = (), offset_max: float = 0.3,
                    prior_s: float = math.inf, use_cache: bool = True) -> CalibrationArtifact:
    """The charge-balance law's tuning artifact (kind ``balance-tuning``) of the training contexts."""
    inputs = {**_inputs(ctxs, ecms_cfg, gains, tau_mins, tau_default_s, "price_balance_gain_values"),
              "caps": [float(c) for c in caps], "offset_max": float(offset_max)}
    if not math.isinf(prior_s):      # a key without it is the training-rate-only law's, as before
        inputs["prior_s"] = float(prior_s)

    def compute() -> dict[str, Any]:
        best = search_balance(ctxs, ecms_cfg, gains, tau_mins, tau_default_s, caps=caps, offset_max=offset_max,
                              prior_s=prior_s)
        return {"offset": best.offset, "gain": best.gain, "tau_min_s": best.tau_min_s, "rate": list(best.rate),
                "price_lo": best.price_lo, "price_step": best.price_step, "tau_default_s": best.tau_default_s,
                "gain_cap": stored_cap(best.gain_cap), "prior_s": stored_cap(best.prior_s),
                "trained_on": ",".join(c.cycle.name for c in ctxs)}

    art = cached(BALANCE_KIND, BALANCE_FORMAT, inputs, source_digest(SOURCES), compute, use_cache=use_cache)
    log.info("charge-balance price tuned on %s: offset %+.3f, gain %.0f, tau_min %.0f s, gain cap %s, "
             "prior %s s", art.data["trained_on"], art.data["offset"], art.data["gain"], art.data["tau_min_s"],
             art.data.get("gain_cap"), art.data.get("prior_s"))
    return art
