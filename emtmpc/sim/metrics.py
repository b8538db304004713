"""Metrics of one closed-loop run (the results JSON, docs/results_schema.md) and the energy balance.

Conventions: fuel in g and L (diesel density from the vehicle config, 0.835 kg/L);
``fuel_equiv_g = fuel_g + lambda (SOC_0 - SOC_final)`` with ``lambda`` the cycle's marginal value
of charge from the fuel-optimal DP (:mod:`emtmpc.calibration.accounting`: a net discharge costs fuel, a net
charge is credited at what charge is worth on that cycle, so ending charged earns nothing);
``cost_v = sum_k V_k dt`` with the weights of the OFFLINE pattern of each
stage, the same yardstick for every strategy (the DP's value is its lower bound on the same
cycle and model).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from emtmpc.calibration.accounting import charge_sustaining, fuel_equiv_g
from emtmpc.config import Objective
from emtmpc.patterns import PATTERN_NAMES
from emtmpc.sim.result import SimResult
from emtmpc.units import KW, fuel_g_to_l

#: names of the normalised objectives (paper eqs 12-14): fuel economy, power reserve,
#: generating reserve
OBJECTIVE_NAMES = ("J1", "J2", "J3")
SHORTFALL_THRESHOLD_W = 1.0 * KW   # a stage counts in shortfall_s when more than 1 kW is unmet
J_PER_KWH = 3.6e6


def compute_metrics(result: SimResult, obj: Objective, charge_value: Any = None) -> dict[str, Any]:
    """The metrics dict of one run (plain Python types, JSON-ready). ``obj``: the vehicle's
    objective figures (diesel density); ``charge_value``: the cycle's marginal value of charge
    (:func:`emtmpc.calibration.accounting.charge_value`), the one SOC correction of every strategy (None:
    no corrected fuel)."""
    tr, dt = result.trace, result.dt
    fuel_g = float(np.sum(tr.fuel_rate) * dt)
    soc_final = result.soc_final
    soc_dev = np.concatenate(([result.soc0], tr.soc_next)) - result.soc0
    lo, hi = result.soc_window
    out_of_window = (tr.soc_next < lo - 1e-12) | (tr.soc_next > hi + 1e-12)
    n = tr.n

    j_mean: dict[str, dict[str, float] | None] = {}
    time_per: dict[str, float] = {}
    share: dict[str, float] = {}
    for p, pname in enumerate(PATTERN_NAMES):
        sel = tr.pattern_offline == p
        time_per[pname] = float(np.sum(sel) * dt)
        share[pname] = float(np.mean(sel)) if n else 0.0
        j_mean[pname] = ({name: float(x) for name, x in zip(OBJECTIVE_NAMES, tr.jn[sel].mean(axis=0))}
                         if np.any(sel) else None)

    sources = dict(sorted(Counter(tr.source.tolist()).items()))
    # step 0 carries the one-off set-up (solver factorisation, compiled code on a cold start):
    # reported apart as startup_ms, not in the step statistics
    step_ms = tr.step_time_s[1:] * 1e3
    n_steps = step_ms.size
    return {
        "fuel_g": fuel_g,
        "fuel_l": float(fuel_g_to_l(fuel_g, obj.diesel_density_kg_l)),
        "soc_initial": float(result.soc0),
        "soc_final": float(soc_final),
        "delta_soc": float(soc_final - result.soc0),
        "charge_sustaining": charge_sustaining(result.soc0, soc_final),
        "fuel_equiv_g": (None if charge_value is None
                         else fuel_equiv_g(fuel_g, result.soc0, soc_final, charge_value.g_per_soc)),
        "charge_value_g_per_kwh": None if charge_value is None else float(charge_value.g_per_kwh),
        "soc_min": float(np.min(tr.soc_next)),
        "soc_max": float(np.max(tr.soc_next)),
        "soc_rms_dev": float(np.sqrt(np.mean(soc_dev ** 2))),
        "soc_est_rms_error": float(np.sqrt(np.mean((tr.soc_est - tr.soc) ** 2))),
        "cost_v": float(np.sum(tr.v_cost) * dt),
        "j_mean_per_pattern": j_mean,
        "time_per_pattern_s": time_per,
        "pattern_share": share,
        "causal_pattern_agreement": float(np.mean(tr.pattern == tr.pattern_offline)) if n else 1.0,
        "shortfall_energy_kwh": float(np.sum(tr.shortfall) * dt / J_PER_KWH),
        "shortfall_s": float(np.sum(tr.shortfall > SHORTFALL_THRESHOLD_W) * dt),
        "constraint_violations": {
            "projections": int(np.sum(tr.projected)),
            "soc_outside_window_s": float(np.sum(out_of_window) * dt),
            "infeasible_applied": int(np.sum(tr.mask != 0)),
        },
        "controller_errors": int(result.controller_errors),
        "sources": sources,
        "fallbacks": {k: c for k, c in sources.items() if not is_normal_source(k)},
        "step_time_ms": {
            "median": float(np.median(step_ms)) if n_steps else 0.0,
            "p99": float(np.percentile(step_ms, 99)) if n_steps else 0.0,
            "max": float(np.max(step_ms)) if n_steps else 0.0,
        },
        "startup_ms": float(tr.step_time_s[0] * 1e3) if n else 0.0,
        "duration_s": float(n * dt),
        "n_stages": int(n),
        "energy_kwh": {k: v / J_PER_KWH for k, v in energy_balance(result).items()
                       if k != "residual_rel"},
    }


def is_normal_source(source: str) -> bool:
    """A command from the strategy's normal path (not a fallback of the controller node or of
    the MPC, not the plant's own safe policy)."""
    return not (source.startswith("fallback") or source in ("plant-safe", "hold"))


def energy_balance(result: SimResult) -> dict[str, float]:
    """Cycle-level energy terms [J] of eq (2), ``P_e = P_d + P_c + P_S + P'`` summed over stages.

    ``engine`` = sum P_e dt; ``sinks`` = sum (P_d + P_c + P_S + P') dt with ``P_d`` the delivered
    driving power; ``residual_rel`` = (engine - sinks) / max(|engine|, 1 J). Also: ``fuel``
    (chemical, sum P_fuel dt), ``battery`` (sum P_S dt, charging > 0), ``driving`` (delivered),
    ``driving_demand``, ``electric`` (P_c), ``losses`` (P'), ``brake`` (friction brake),
    ``shortfall`` (unmet traction).
    """
    tr, dt = result.trace, result.dt

    def s(x: np.ndarray) -> float:
        return float(np.sum(x) * dt)

    engine = s(tr.p_e)
    sinks = s(tr.p_d + tr.p_c + tr.p_s + tr.p_loss)
    return {
        "engine": engine,
        "sinks": sinks,
        "residual_rel": (engine - sinks) / max(abs(engine), 1.0),
        "fuel": s(tr.p_fuel),
        "battery": s(tr.p_s),
        "driving": s(tr.p_d),
        "driving_demand": s(tr.p_d_demand),
        "electric": s(tr.p_c),
        "losses": s(tr.p_loss),
        "brake": s(tr.p_brake),
        "shortfall": s(tr.shortfall),
    }
