"""From a :class:`~emtmpc.sim.spec.RunSpec` to the two nodes of a run.

:func:`build_context` loads what the plant side runs on (cycle, vehicle, weights);
:func:`build_setup` the controller side's setup: the calibration its strategy's registry entry
declares (:func:`emtmpc.calibration.prepare`; no cycle arrays; the oracle input only for the
strategies and previews that declare it); :func:`build_plant_node` and
:func:`build_controller_node` the nodes. The CAN processes call the same functions on the same
spec, each on its own side.
"""

from __future__ import annotations

import logging
from typing import Any

from emtmpc.calibration import prepare, setup_from_context
from emtmpc.context import StrategyContext, make_context
from emtmpc.control import make_controller
from emtmpc.control import strategy as strategy_entry
from emtmpc.control.base import Controller
from emtmpc.control.rule import RuleController, load_rule_config
from emtmpc.control.setup import ControllerSetup, OracleDPNeed
from emtmpc.errors import ConfigError
from emtmpc.estimation import READS_SOC_SENSOR
from emtmpc.sim.controller_node import ControllerNode
from emtmpc.sim.plant import PlantOptions, true_context
from emtmpc.sim.plant_node import PlantNode
from emtmpc.sim.spec import RunSpec

log = logging.getLogger(__name__)


def build_context(spec: RunSpec) -> StrategyContext:
    """Cycle, vehicle (with its overrides), pattern config and weights of ``spec``.

    The spec's ``soc0`` becomes the vehicle's ``battery.soc0``: the run's own SOC_0 is then the
    one of every part (the DP and its final window, the marginal value of charge, the MPC's
    reference and its trained cost-to-go, A-ECMS's tuning), not only the plant's start."""
    overrides = dict(spec.vehicle_overrides)
    if spec.soc0 is not None:
        overrides["battery.soc0"] = spec.soc0
    return make_context(spec.cycle, vehicle=spec.vehicle, ahp=spec.ahp, patterns=spec.patterns,
                        vehicle_overrides=overrides or None,
                        ahp_weights={str(k): v for k, v in spec.ahp_weights.items()} if spec.ahp_weights else None)


def check_spec(spec: RunSpec, where: str) -> None:
    """Validate what the spec changes in the files it names (``mpc.*`` on the MPC config,
    ``vehicle_overrides.*`` on the vehicle, ``dp.*`` on the DP settings) before any work: one
    ConfigError naming ``where`` (the user's spec file), the key as written there, the value
    and the limit."""
    from emtmpc.config import load_vehicle

    if spec.vehicle_overrides:
        load_vehicle(spec.vehicle, dict(spec.vehicle_overrides), where=where, prefix="vehicle_overrides.")
    if spec.mpc:
        from emtmpc.config import load_with_overrides
        from emtmpc.control.mpc.config import MPCConfig
        from emtmpc.resources import resolve

        load_with_overrides(MPCConfig, resolve("controllers", spec.mpc_config), dict(spec.mpc),
                            where=where, prefix="mpc.")
    if spec.dp:
        from pydantic import BaseModel, ValidationError

        from dp_offline import DPSettings
        from emtmpc.config import _blame_override

        class _Plain(DPSettings):              # DPSettings' own __init__ words the error itself
            def __init__(self, **data: Any) -> None:
                BaseModel.__init__(self, **data)

        try:
            _Plain(**dict(spec.dp))
        except ValidationError as exc:
            line = _blame_override(where, "dp.", exc, dict(spec.dp), DPSettings)
            raise ConfigError(line or f"{where}: dp: {exc.errors()[0]['msg']}") from None


def needs_oracle(spec: RunSpec, setup: ControllerSetup | None = None) -> bool:
    """Whether the run's controller reads the cycle under test (declared, never implicit): an
    oracle strategy, the perfect preview, or options whose calibration needs the DP of the cycle
    under test (the causal MPC with ``terminal = "oracle"``)."""
    entry = strategy_entry(spec.strategy)
    if entry.oracle or spec.preview_kind == "perfect":
        return True
    if setup is None:
        return False
    opts = entry.options_from_spec(spec)
    return any(isinstance(n, OracleDPNeed) for n in entry.needs(setup, opts))


def base_setup(spec: RunSpec, ctx: StrategyContext) -> ControllerSetup:
    """The controller's setup without calibration (model, patterns, weights, rule thresholds)."""
    return setup_from_context(ctx, load_rule_config(spec.rule_config), objective=spec.objective)


def build_setup(spec: RunSpec, ctx: StrategyContext, *, oracle: bool | None = None,
                progress: Any = None) -> ControllerSetup:
    """The controller's setup with the calibration its strategy declared (computed or loaded by
    :func:`emtmpc.calibration.prepare`, the cycle under test excluded from every training set by
    content) and the oracle input when the spec needs it (``oracle=False`` refuses it: the
    strategy then fails with a ConfigError naming what it needs)."""
    setup = base_setup(spec, ctx)
    entry = strategy_entry(spec.strategy)
    opts = entry.options_from_spec(spec)
    want = needs_oracle(spec, setup) if oracle is None else oracle
    return prepare(setup, entry.needs(setup, opts), ctx, oracle=want, strategy=spec.strategy,
                   progress=progress)


# ---------------------------------------------------------------------- handing a setup over
def setup_from_spec(spec: RunSpec, *, dt: float, cycle_name: str = "") -> ControllerSetup:
    """The controller's setup from the spec's configuration files alone (vehicle with its
    overrides, pattern config, AHP weights, rule thresholds) and the given stage length: what a
    controller process builds without the cycle file (the calibration comes from a manifest)."""
    from pathlib import Path

    from emtmpc.ahp import load_ahp, pattern_weights
    from emtmpc.config import load_patterns, load_vehicle
    from emtmpc.context import explicit_weights
    from emtmpc.model.emt import EMTModel

    vcfg = load_vehicle(spec.vehicle, spec.vehicle_overrides or None)
    aw = (pattern_weights(load_ahp(spec.ahp)) if spec.ahp_weights is None
          else explicit_weights({str(k): v for k, v in spec.ahp_weights.items()}))
    for w in aw.values():
        w.setflags(write=False)
    return ControllerSetup(vehicle_cfg=vcfg, model=EMTModel.from_config(vcfg), pattern_cfg=load_patterns(spec.patterns),
                           ahp_weights=aw, rule_cfg=load_rule_config(spec.rule_config), dt=float(dt),
                           vehicle_name=Path(str(spec.vehicle)).stem, ahp_name=Path(str(spec.ahp)).stem,
                           objective=spec.objective, cycle_name=cycle_name)


def write_controller_setup(spec: RunSpec, path: Any, ctx: StrategyContext | None = None,
                           progress: Any = None) -> dict[str, Any]:
    """Prepare the controller's setup of ``spec`` here (where the cycle is) and write its
    manifest to ``path`` (JSON; the artifacts go to the store of the user cache folder): what
    the parent of a CAN HIL run hands to the controller process. Returns the manifest."""
    import json

    from emtmpc.calibration.handover import manifest
    from emtmpc.io import write_atomic

    ctx = ctx or build_context(spec)
    doc = manifest(build_setup(spec, ctx, progress=progress), ctx.stages.n)
    doc["spec_hash"] = spec.spec_hash()
    write_atomic(path, json.dumps(doc, indent=1, sort_keys=True))
    return doc


def read_controller_setup(spec: RunSpec, path: Any) -> tuple[ControllerSetup, dict[str, Any]]:
    """The setup a manifest of :func:`write_controller_setup` describes, rebuilt without the
    cycle file; a ConfigError when it was written for another spec."""
    import json

    from emtmpc.calibration.handover import restore

    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.loads(fh.read())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the controller setup: {exc.strerror}") from None
    except ValueError as exc:
        raise ConfigError(f"{path}: not a controller setup (JSON: {exc})") from None
    if doc.get("spec_hash") != spec.spec_hash():
        raise ConfigError(f"{path}: written for spec {str(doc.get('spec_hash'))[:12]}..., the run's "
                          f"spec is {spec.spec_hash()[:12]}...")
    base = setup_from_spec(spec, dt=float(doc.get("dt", 1.0)))
    return restore(base, doc, where=str(path)), doc


def plant_options(spec: RunSpec) -> PlantOptions:
    return PlantOptions(engine_lag=spec.plant.engine_lag, rc_battery=spec.rc_battery,
                        torque_grid_points=spec.plant.torque_grid_points)


def build_plant_node(spec: RunSpec, ctx: StrategyContext | None = None) -> PlantNode:
    """The plant node of ``spec`` on ``ctx`` (the spec's context: the controller's vehicle);
    with ``[plant.truth]`` the node runs on the true context (:func:`true_context`) and reports
    the calibrated electric demand of ``ctx`` and the biased SOC sensor."""
    ctx = ctx or build_context(spec)
    truth = spec.plant.truth
    plant_ctx = true_context(ctx, truth)
    options = plant_options(spec)
    if spec.estimator != "truth" and not options.rc_battery:
        log.warning("estimator %r on a quasi-static plant: its 1-RC model does not match the "
                    "plant's DC voltage, expect large SOC errors (use rc_battery=True)", spec.estimator)
    sensors = None
    if spec.plant.sensor_noise and spec.estimator != "truth":
        from emtmpc.estimation import BatterySensors, load_estimator_config

        sensors = BatterySensors(load_estimator_config(spec.estimator_config).sensors, seed=spec.seed)
    return PlantNode(plant_ctx, options, soc0=spec.soc0, sensors=sensors,
                     send_soc_true=spec.estimator in READS_SOC_SENSOR, hold_stages=spec.plant.hold_stages,
                     safe_speed_rpm=spec.plant.safe_speed_rpm,
                     reported_p_c=None if plant_ctx is ctx else ctx.stages.p_c,
                     soc_sensor_bias=0.0 if truth is None else truth.soc_sensor_bias)


def run_horizon(spec: RunSpec, n_stages: int) -> int:
    """The preview and MPC horizon of the run: the spec's, clipped to the cycle's ``n_stages``
    with a warning (a horizon past the cycle's end would plan over stages that do not exist)."""
    h = spec.effective_horizon
    if h > n_stages:
        log.warning("horizon %d is longer than the cycle %s (%d stages): clipped to %d",
                    h, spec.cycle, n_stages, n_stages)
        return int(n_stages)
    return h


def build_controller_node(spec: RunSpec, ctx: StrategyContext | None = None, *,
                          oracle: bool | None = None, realtime: bool = False,
                          strategy: Controller | None = None) -> ControllerNode:
    """The controller node of ``spec`` (strategy, estimator, preview, the one fallback);
    ``strategy`` replaces the spec's strategy by an object the caller built (the spec's
    calibration is then not prepared: only the oracle stages where the preview needs them)."""
    ctx = ctx or build_context(spec)
    if strategy is None:
        setup = build_setup(spec, ctx, oracle=oracle)
    else:
        # the caller built the strategy from its own calibration: preparing the spec's would
        # tune or train what nobody uses (crossval's A-ECMS was tuned twice). The node itself
        # needs only the oracle stages, for the perfect preview.
        want = spec.preview_kind == "perfect" if oracle is None else oracle
        setup = prepare(base_setup(spec, ctx), (), ctx, oracle=want, strategy=spec.strategy)
    return controller_node_from_setup(spec, setup, realtime=realtime, strategy=strategy, n_stages=ctx.n)


def controller_node_from_setup(spec: RunSpec, setup: ControllerSetup, *, realtime: bool = False,
                               strategy: Controller | None = None,
                               n_stages: int | None = None) -> ControllerNode:
    """The controller node of ``spec`` from a prepared setup (no cycle: what a controller
    process builds from the setup its parent hands over). ``n_stages``, the run's length where
    known, clips the horizon (:func:`run_horizon`)."""
    if n_stages is not None:
        h = run_horizon(spec, n_stages)
        if h != spec.effective_horizon:
            spec = spec.replace(horizon=h)
    horizon = spec.effective_horizon
    fallback = RuleController(setup.model, setup.rule_cfg, source="fallback-rule")
    if strategy is None:
        entry = strategy_entry(spec.strategy)
        strategy = make_controller(spec.strategy, setup, entry.options_from_spec(spec))
    if spec.name:
        strategy.name = spec.name
    estimator = None
    if spec.estimator != "truth":
        from emtmpc.estimation import load_estimator_config, make_estimator

        estimator = make_estimator(spec.estimator, setup.model.battery,
                                   load_estimator_config(spec.estimator_config))
    soc0 = float(setup.soc0 if spec.soc0 is None else spec.soc0)
    guess = soc0 if spec.soc0_guess is None else spec.soc0_guess
    if spec.preview_kind not in ("perfect", "predicted"):
        raise ConfigError(f"preview {spec.preview!r} unknown")
    return ControllerNode(strategy, setup, preview=spec.preview_kind, horizon=horizon,
                          estimator=estimator, soc0_guess=guess, fallback=fallback,
                          name=spec.label, realtime=realtime, soc0=soc0, n_stages=n_stages)
