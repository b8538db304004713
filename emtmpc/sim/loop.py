"""THE closed loop: one loop for every controller and every link.

:func:`run_loop` drives a :class:`~emtmpc.sim.plant_node.PlantNode` through a
:class:`~emtmpc.sim.link.Link` and nothing else::

    status = plant.reset()
    while status is not None:
        reply  = link.exchange(status)        # controller node: estimator, classifier, preview,
        status = plant.step(reply.command)    # strategy, fallback -> command (+ diagnostics)

:func:`simulate` runs one :class:`~emtmpc.sim.spec.RunSpec`: it builds both nodes, joins them
with the in-process link (or the link ``make_link`` builds around the controller node: the
``dbc`` link of :mod:`hil`), runs the loop, and assembles the truth record and the controller's
diagnostics into a :class:`~emtmpc.sim.result.SimResult` with its metrics. A simulated run never
depends on the wall clock: the controller's time budget acts only under a real-time clock
(:mod:`hil`), and step times are recorded, never acted on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from emtmpc.context import StrategyContext
from emtmpc.control.base import Controller
from emtmpc.messages import ControllerDiag, PlantStatus
from emtmpc.objectives import comprehensive, normalised
from emtmpc.sim.build import build_context, build_controller_node, build_plant_node
from emtmpc.sim.link import InProcessLink, Link
from emtmpc.sim.metrics import compute_metrics
from emtmpc.sim.plant_node import PlantNode
from emtmpc.sim.result import SimResult, Trace
from emtmpc.sim.spec import RunSpec

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


def run_loop(plant: PlantNode, link: Link, progress: Progress | None = None) -> list[ControllerDiag | None]:
    """Run the plant node over its cycle through ``link``; returns the controller's diagnostics
    per stage (None where the link brought none). The truth is in ``plant.record``."""
    diags: list[ControllerDiag | None] = []
    status: PlantStatus | None = plant.reset()
    n = plant.n_stages
    while status is not None:
        reply = link.exchange(status)
        diags.append(reply.diag)
        status = plant.step(reply.command)
        if progress is not None:
            progress(len(diags), n)
    return diags


def simulate(spec: RunSpec, *, ctx: StrategyContext | None = None,
             make_link: Callable[[Any], Link] | None = None,
             progress: Progress | None = None, strategy: Controller | None = None) -> SimResult:
    """Run ``spec`` in closed loop and return the trace and metrics.

    ``ctx`` reuses a loaded context (it must be the spec's: cycle, vehicle, weights);
    ``make_link(controller_node)`` builds the link (default: in-process); ``progress(k, n)`` is
    called after every stage; ``strategy`` runs a strategy object built by the caller (a
    benchmark's instrumented MPC, a test's failing controller) in place of the spec's.
    """
    ctx = ctx or build_context(spec)
    plant = build_plant_node(spec, ctx)
    node = build_controller_node(spec, ctx, strategy=strategy)
    link = make_link(node) if make_link is not None else InProcessLink(node)
    try:
        diags = run_loop(plant, link, progress)
    finally:
        link.close()
    return assemble(spec, ctx, plant, diags, errors=(node.n_errors, node.errors),
                    report=node.report())


def assemble(spec: RunSpec, ctx: StrategyContext, plant: PlantNode,
             diags: list[ControllerDiag | None], *, errors: tuple[int, list[str]] = (0, []),
             report: dict | None = None) -> SimResult:
    """The result of a run from the plant's truth record and the controller's diagnostics."""
    rec, n, dt = plant.record, plant.n_stages, plant.dt
    soc_est = np.full(n, np.nan)
    pattern = np.full(n, -1, dtype=np.int8)
    step_time = np.full(n, np.nan)
    for k, d in enumerate(diags):
        if d is not None:
            soc_est[k], pattern[k], step_time[k] = d.soc_est, d.pattern, d.step_time_s
    arrays = dict(rec.plant)
    arrays["mask"] = arrays["mask"].astype(np.int32)
    obj = ctx.vehicle_cfg.objective
    a = arrays   # the plant's record: the fields of an OperatingPoint (normalised_from_point's)
    jn = normalised(a["fuel_rate"], a["dsoc"], a["soc"], a["p_emax"], a["p_smax"], a["p_d_demand"],
                    a["p_amax"], a["p_bmax"], a["p_c"], obj, plant.soc0, dt)
    v_cost = comprehensive(jn, ctx.weights)
    stages = ctx.stages
    trace = Trace(t=np.asarray(ctx.cycle.t_s[:n], dtype=float), v=np.asarray(stages.v, dtype=float),
                  soc=arrays["soc"], soc_next=arrays["soc_next"], soc_est=soc_est,
                  w_e_meas=rec.w_e_meas, pattern=pattern,
                  pattern_offline=np.asarray(stages.pattern, dtype=np.int8),
                  source=np.asarray(rec.source, dtype=str), step_time_s=step_time, jn=jn,
                  v_cost=v_cost, projected=rec.projected, plant=arrays)
    bat = ctx.model.battery
    n_errors, messages = errors
    result = SimResult(strategy=spec.label, cycle=ctx.cycle.name, vehicle=ctx.vehicle_name, dt=dt,
                       soc0=plant.soc0, trace=trace, controller_errors=n_errors,
                       violations=list(rec.violations), error_messages=list(messages),
                       options={"preview": spec.preview_kind, "horizon": min(spec.effective_horizon, n),
                                    "estimator": spec.estimator,
                                    "plant": plant.plant.options.model_dump(),
                                    "sensor_noise": spec.plant.sensor_noise, "seed": spec.seed},
                       soc_window=(bat.soc_min, bat.soc_max), spec=spec)
    # the SOC change is priced by the plant's own marginal value of charge (the true plant's,
    # when the plant is not the controller's model; else the same context)
    result.metrics = compute_metrics(result, obj, _charge_value(plant.ctx))
    if spec.plant.truth is not None:
        _true_dp(result.metrics, plant.ctx)
    if rec.safe_stages:
        result.metrics["plant_safe_stages"] = rec.safe_stages
    if report is not None:        # a controller's own figures (the MPC's solver statistics)
        result.metrics["controller"] = report
    log.info("%s on %s: fuel %.1f g, SOC %.4f -> %.4f, %d controller error(s), %d projection(s)",
             spec.label, ctx.cycle.name, result.metrics["fuel_g"], plant.soc0, result.soc_final,
             n_errors, int(rec.projected.sum()))
    return result


def run_on_context(ctx: StrategyContext, strategy: str | Controller, **spec_fields: Any) -> SimResult:
    """Run a strategy (a name, or an object built by the caller) on a loaded context: the
    shorthand of tests and benchmarks. ``spec_fields`` are the other RunSpec fields (dotted keys
    such as ``plant.rc_battery`` reach into nested ones)."""
    from emtmpc.sim.spec import apply_dotted, spec_from_dict

    base: dict[str, Any] = {"cycle": str(ctx.cycle.path or ctx.cycle.name)}
    if isinstance(strategy, str):
        base["strategy"] = strategy
        obj = None
    else:
        base["strategy"] = "rule"          # the spec's strategy name is unused: obj runs
        base["name"] = getattr(strategy, "name", type(strategy).__name__)
        obj = strategy
    spec = spec_from_dict(apply_dotted(base, spec_fields), where="run_on_context")
    return simulate(spec, ctx=ctx, strategy=obj)


def _true_dp(metrics: dict[str, Any], plant_ctx: StrategyContext) -> None:
    """``metrics["true_dp"]``: the fuel DP of the plant the run drove (docs/robustness.md), and
    the run's gap to it in percent (``gap_to_true_dp_pct``); a DP that cannot be solved is a
    warning and no entry."""
    from emtmpc.calibration.accounting import dp_reference, gap_pct
    from emtmpc.errors import EmtError

    try:
        ref = dp_reference(plant_ctx)
    except EmtError as exc:
        log.warning("no true-plant DP for %s: %s", plant_ctx.cycle.name, exc)
        return
    metrics["true_dp"] = ref.to_dict()
    metrics["gap_to_true_dp_pct"] = gap_pct(metrics.get("fuel_equiv_g"), ref.dp_fuel_equiv_g)


def _charge_value(ctx: StrategyContext):
    """The cycle's marginal value of charge (disk-cached fuel-mode DP); None, with a warning,
    where the DP cannot give one (e.g. a cycle the vehicle cannot drive)."""
    from emtmpc.calibration.accounting import charge_value
    from emtmpc.errors import EmtError

    try:
        value = charge_value(ctx)
    except EmtError as exc:
        log.warning("no SOC-corrected fuel for %s: %s", ctx.cycle.name, exc)
        return None
    if not (np.isfinite(value.g_per_kwh) and 0.0 < value.g_per_kwh < 1000.0):
        log.warning("no SOC-corrected fuel for %s: marginal value of charge %.4g g/kWh is not "
                    "plausible (the fuel DP found no feasible charge-sustaining policy)",
                    ctx.cycle.name, value.g_per_kwh)
        return None
    return value
