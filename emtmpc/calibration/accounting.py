"""Fair SOC accounting: one SOC-corrected fuel for every strategy and objective (docs/dp.md).

A run that ends with more (less) charge than it started with has saved (borrowed) energy that a
charge-sustaining run would have had to pay for in fuel. The correction prices the SOC change
at the **marginal value of charge of the fuel-optimal DP on the same cycle**:

    lambda = -dV*_fuel(0, SOC) / dSOC  around SOC_0          [g per unit SOC]
    fuel_equiv_g = fuel_g + lambda * (SOC_0 - SOC_final)

with ``V*_fuel`` the value function of the DP of mode ``fuel`` (fuel only, no SOC terms,
final-SOC window SOC_0 ± 0.01) in grams, taken as the central difference over SOC_0 ± 0.01.

Why this value and not gamma1 or a per-point marginal cost:

* It is what charge is *worth* on this cycle: the fuel the optimal controller saves with one
  more unit of initial charge. So ``fuel_equiv_g(run) - fuel_equiv_g(DP)`` is, to first order,
  the fuel the run burns above the DP constrained to end at the run's own final SOC -- the one
  comparison that a controller cannot game by ending charged or depleted (tests/test_accounting.py
  checks lambda against the DP's fuel difference between two final-SOC targets, an independent
  computation through the closed loop).
* gamma1 (eq 3) is the paper's weight, a choice, not a property of the model; an instantaneous
  marginal cost of charging (fuel per kWh at some operating point) depends on the point chosen
  (183-215 g/kWh over the model's operating range), while lambda is the one number consistent
  with optimal use of the charge over the cycle.
* V*_fuel(0, .) is nearly linear around SOC_0 (measured on the shipped cycles: the slope over
  SOC_0-0.05..SOC_0 and SOC_0..SOC_0+0.05 differs by at most 1.3 %), so one linear correction
  is accurate for the SOC changes seen (|dSOC| <= 0.05).

Cost: one fuel-mode DP per cycle (the comparison solves it anyway for ``dp`` under the fuel
objective; :func:`emtmpc.calibration.dp.solve_dp` caches it); the value is cached on disk
(``platformdirs`` user cache dir, or ``$EMTMPC_CACHE_DIR``) keyed by the vehicle configuration,
the cycle, the DP settings and the source of the model and the DP, so a comparison that has
seen the cycle before costs nothing.

A run is **charge sustaining** when ``|SOC_final - SOC_0| <= 0.01`` (the DP's final window).

**A plant that is not the controller's model** (``[plant.truth]``, docs/robustness.md): the
lower bound of a run is the fuel-mode DP solved on the TRUE plant's model and cycle
(:func:`dp_reference`), and every run's correction is priced at the true plant's own marginal
value of charge (the same DP's ``-dV*/dSOC``). Both come from the plant's context, never the
controller's: a controller is blamed only for what its wrong beliefs cost, not for what physics
changed.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from emtmpc.cache import cache_dir, source_digest
from emtmpc.errors import ConfigError, EmtError

if TYPE_CHECKING:
    from dp_offline import DPSettings, DPSolution
    from emtmpc.context import StrategyContext
    from emtmpc.cycles import Stages
    from emtmpc.model.components import Engine
    from emtmpc.model.emt import EMTModel
    from emtmpc.progress import Update
from emtmpc.io import write_atomic

log = logging.getLogger(__name__)

#: half-width of the charge-sustaining window around SOC_0 (the DP's final window)
SUSTAIN_WINDOW = 0.01
#: half-width of the central difference that measures dV*/dSOC around SOC_0
SLOPE_HALF_WIDTH = 0.01
METHOD = "fuel-dp-dV/dSOC@SOC0+-0.01/v1"
J_PER_KWH = 3.6e6


@dataclass(frozen=True)
class ChargeValue:
    """The marginal value of charge of one cycle (see the module docstring)."""

    g_per_soc: float        # grams of fuel per unit SOC
    g_per_kwh: float        # the same per kWh of open-circuit energy at SOC_0
    cycle: str
    soc0: float
    method: str = METHOD


def fuel_equiv_definition(g_per_kwh: float | None = None) -> str:
    """The definition of SOC-corrected fuel as :func:`fuel_equiv_g` computes it, in words (the
    report and the CLI print this one text, so the definition cannot drift from the number)."""
    lam = f" (on this cycle λ = {g_per_kwh:.1f} g/kWh)" if g_per_kwh is not None else ""
    return (f"SOC-corrected fuel: fuel + λ·(SOC_0 − SOC_end), with λ the marginal value of charge "
            f"of the fuel-optimal DP on the same cycle, −dV*_fuel/dSOC at SOC_0 (central difference "
            f"over SOC_0 ± {SLOPE_HALF_WIDTH:g}){lam}: a net discharge costs the fuel that charge is "
            f"worth on this cycle, a net charge is credited at the same price; lower is better")


def fuel_equiv_g(fuel_g: float, soc0: float, soc_final: float, g_per_soc: float) -> float:
    """SOC-corrected fuel [g]: ``fuel_g + g_per_soc * (soc0 - soc_final)`` (a net discharge
    costs fuel, a net charge is credited)."""
    return float(fuel_g) + float(g_per_soc) * (float(soc0) - float(soc_final))


def charge_sustaining(soc0: float, soc_final: float, window: float = SUSTAIN_WINDOW) -> bool:
    """``|soc_final - soc0| <= window`` (1e-9 for round-off of a run ending on the edge)."""
    return bool(abs(float(soc_final) - float(soc0)) <= window + 1e-9)


def corrected(fuel_g: float, soc0: float, soc_final: float, value: ChargeValue | float) -> dict[str, Any]:
    """The accounting entries of one run: ``fuel_g``, ``delta_soc``, ``fuel_equiv_g``,
    ``charge_sustaining`` and the marginal value used (``charge_value_g_per_kwh``)."""
    g = value.g_per_soc if isinstance(value, ChargeValue) else float(value)
    out: dict[str, Any] = {
        "fuel_g": float(fuel_g),
        "delta_soc": float(soc_final) - float(soc0),
        "fuel_equiv_g": fuel_equiv_g(fuel_g, soc0, soc_final, g),
        "charge_sustaining": charge_sustaining(soc0, soc_final),
        "charge_value_g_per_soc": g,
    }
    if isinstance(value, ChargeValue):
        out["charge_value_g_per_kwh"] = value.g_per_kwh
    return out


def value_from_solution(solution: DPSolution, half_width: float = SLOPE_HALF_WIDTH) -> float:
    """``-dV*/dSOC`` [g per unit SOC] of a fuel-mode DP solution at stage 0 around its SOC_0,
    as the central difference over ``SOC_0 ± half_width`` of the interpolated value."""
    p = solution.problem
    if p.settings.mode != "fuel":
        raise ConfigError(f"the charge value needs the DP of mode 'fuel', got mode {p.settings.mode!r}")
    g = p.soc_grid
    lo, hi = p.soc0 - half_width, p.soc0 + half_width
    if lo < g[0] or hi > g[-1]:
        raise ConfigError(f"SOC_0 ± {half_width} = {lo:.3f}..{hi:.3f} leaves the DP's SOC grid "
                          f"{g[0]:.3f}..{g[-1]:.3f}")
    v = solution.value[0] * p.j1max          # V-units -> grams (mode fuel: dt * fuel / J1max)
    return float((np.interp(lo, g, v) - np.interp(hi, g, v)) / (hi - lo))


def _g_per_kwh(battery, g_per_soc: float, soc0: float) -> float:
    return g_per_soc / (battery.capacity_as * float(battery.v_oc(soc0)) / J_PER_KWH)


def charge_value(ctx: StrategyContext, settings: DPSettings | None = None, *, use_cache: bool = True,
                 progress: Update | None = None) -> ChargeValue:
    """The marginal value of charge of ``ctx``'s cycle (vehicle, cycle: a full context), from
    the fuel-mode DP with ``settings`` (default ``DPSettings(mode="fuel")``); disk-cached."""
    from dp_offline import DPSettings, artifact
    from emtmpc.calibration.dp import solve_dp

    settings = settings or DPSettings(mode="fuel")
    if settings.mode != "fuel":
        settings = DPSettings(**{**settings.model_dump(), "mode": "fuel"})
    bat = ctx.model.battery
    key = {"method": METHOD, "vehicle": artifact.vehicle_hash(ctx.vehicle_cfg),
           "cycle": artifact.cycle_hash(ctx.cycle), "settings": settings.model_dump(),
           "soc0": float(bat.soc0), "source": source_digest(("emtmpc.model.emt", "emtmpc.model.components",
                                                              "emtmpc.model.longitudinal", "emtmpc.cycles",
                                                              "dp_offline.solver", "dp_offline.kernel"))}

    def compute() -> dict[str, Any]:
        sol, _ = solve_dp(ctx, settings, progress=progress)
        return {"g_per_soc": value_from_solution(sol)}

    data = json_cache("charge-value", key, compute) if use_cache else compute()
    g = float(data["g_per_soc"])
    return ChargeValue(g_per_soc=g, g_per_kwh=_g_per_kwh(bat, g, float(bat.soc0)),
                       cycle=ctx.cycle.name, soc0=float(bat.soc0))


def lossless_floor_g(ctx: StrategyContext) -> float:
    """Fuel [g] no strategy can beat on ``ctx``'s cycle: the positive traction energy at the
    sprockets plus the electric load, at the engine's best brake-specific fuel consumption
    (every converter lossless, no regeneration credit, charge sustained)."""
    eng = ctx.model.engine
    st = ctx.stages
    dt = np.broadcast_to(np.asarray(st.dt, dtype=float), st.p_d.shape)
    e_j = float(np.sum((np.maximum(st.p_d, 0.0) + st.p_c) * dt))
    return e_j / J_PER_KWH * best_bsfc_g_per_kwh(eng)


def best_bsfc_g_per_kwh(engine: Engine, n_speed: int = 3601, n_torque: int = 201) -> float:
    """Minimum BSFC [g/kWh] over the engine's envelope (speed idle..max x torque 0..full load).
    Fuel is linear in torque at fixed speed, so the minimum is on the full-load curve; the
    torque axis is scanned anyway (cheap) so this does not rely on that property."""
    w = np.linspace(engine.w_min, engine.w_max, n_speed)[:, None]
    t = np.linspace(0.0, 1.0, n_torque)[None, 1:] * engine.t_max(w)
    return float(np.min(engine.fuel_rate(w, t) / (t * w) * J_PER_KWH))


# ----------------------------------------------------------------------------- disk cache
def json_cache(kind: str, key: dict[str, Any], compute: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``compute()`` cached as JSON under ``cache_dir()/kind/<sha256(key)>.json``. The key is
    stored beside the value and compared on load (a hash collision or a hand-edited file is
    recomputed). A cache that cannot be written only logs a warning."""
    blob = json.dumps(key, sort_keys=True, default=str)
    try:
        path = cache_dir(kind) / (hashlib.sha256(blob.encode()).hexdigest()[:24] + ".json")
    except OSError as exc:      # no cache folder: compute, as an unwritable cache does
        log.warning("%s: no cache folder (%s)", kind, exc)
        return compute()
    try:
        doc = json.loads(path.read_text())
        if doc.get("key") == json.loads(blob):
            log.debug("%s: cached %s", kind, path)
            return doc["value"]
    except (OSError, ValueError, KeyError, AttributeError):
        pass
    value = compute()
    try:
        write_atomic(path, json.dumps({"key": json.loads(blob), "value": value}, indent=1))
    except (OSError, EmtError) as exc:
        log.warning("%s: cannot write the cache %s (%s)", kind, path, exc)
    return value


# ----------------------------------------------------------------------------- true-plant DP
REFERENCE_METHOD = "fuel-dp-rollout+dV/dSOC@SOC0+-0.01/v1"


@dataclass(frozen=True)
class DPReference:
    """The fuel-optimal DP of one (true) plant and cycle: the lower bound of a run on that plant,
    with the marginal value of charge that prices every run's SOC change on it."""

    dp_fuel_g: float            # fuel of the DP's forward rollout on the model [g]
    dp_soc_final: float         # its final SOC (within SOC_0 +- the DP's final window)
    dp_fuel_equiv_g: float      # dp_fuel_g corrected at g_per_soc
    g_per_soc: float            # the plant's marginal value of charge [g per unit SOC]
    g_per_kwh: float
    soc0: float
    cycle: str
    method: str = REFERENCE_METHOD

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def dp_rollout(solution: DPSolution, model: EMTModel, stages: Stages, soc0: float) -> tuple[float, float]:
    """Fuel [g] and final SOC of the DP's policy rolled forward on ``model`` from ``soc0``: the
    Bellman step at the off-grid SOC each stage (as the DP replay takes it), the model's own SOC
    update."""
    soc, fuel = float(soc0), 0.0
    dt = np.broadcast_to(np.asarray(stages.dt, dtype=float), stages.v.shape)
    for k in range(stages.n):
        w_e, t_e = solution.decision(k, soc)
        op = model.evaluate(float(stages.v[k]), float(stages.force[k]), float(stages.p_c[k]), soc,
                            w_e, t_e, float(dt[k]))
        fuel += float(op.fuel_rate) * float(dt[k])
        soc = float(op.soc_next)
    return fuel, soc


def dp_reference(ctx: StrategyContext, settings: DPSettings | None = None, *, use_cache: bool = True,
                 ) -> DPReference:
    """The fuel-mode DP (``settings``, default ``DPSettings(mode="fuel")``) on ``ctx`` -- for a
    mismatched plant, the plant's TRUE context -- rolled out on the same model: its fuel, final
    SOC, corrected fuel, and the marginal value of charge of the same solution. Disk-cached by
    the vehicle, the cycle, the settings and the source, like :func:`charge_value`."""
    from dp_offline import DPSettings, artifact, run

    settings = settings or DPSettings(mode="fuel")
    if settings.mode != "fuel":
        settings = DPSettings(**{**settings.model_dump(), "mode": "fuel"})
    bat = ctx.model.battery
    soc0 = float(bat.soc0)
    key = {"method": REFERENCE_METHOD, "vehicle": artifact.vehicle_hash(ctx.vehicle_cfg),
           "cycle": artifact.cycle_hash(ctx.cycle), "settings": settings.model_dump(), "soc0": soc0,
           "source": source_digest(("emtmpc.model.emt", "emtmpc.model.components", "emtmpc.model.longitudinal",
                                    "emtmpc.cycles", "dp_offline.solver", "dp_offline.kernel",
                                    "emtmpc.calibration.accounting"))}

    def compute() -> dict[str, Any]:
        sol = run(ctx, settings)
        fuel, soc_f = dp_rollout(sol, ctx.model, ctx.stages, soc0)
        return {"g_per_soc": value_from_solution(sol), "dp_fuel_g": fuel, "dp_soc_final": soc_f}

    data = json_cache("dp-reference", key, compute) if use_cache else compute()
    g = float(data["g_per_soc"])
    return DPReference(dp_fuel_g=float(data["dp_fuel_g"]), dp_soc_final=float(data["dp_soc_final"]),
                       dp_fuel_equiv_g=fuel_equiv_g(data["dp_fuel_g"], soc0, data["dp_soc_final"], g),
                       g_per_soc=g, g_per_kwh=_g_per_kwh(bat, g, soc0), soc0=soc0, cycle=ctx.cycle.name)


def gap_pct(fuel_equiv: float | None, reference_fuel_equiv: float | None) -> float | None:
    """The gap of a corrected fuel to its reference, in percent of the reference (None if
    either is missing)."""
    if fuel_equiv is None or reference_fuel_equiv is None or not reference_fuel_equiv > 0:
        return None
    return 100.0 * (float(fuel_equiv) - float(reference_fuel_equiv)) / float(reference_fuel_equiv)
