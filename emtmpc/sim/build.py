"""From a :class:`~emtmpc.sim.spec.RunSpec` to the two nodes of a run.

:func:`build_context` loads what the plant side runs on (cycle, vehicle, weights);
:func:`build_setup` the controller side's calibration (no cycle arrays; the oracle input only for
the strategies and previews that declare it); :func:`build_plant_node` and
:func:`build_controller_node` the nodes. The CAN processes call the same functions on the same
spec, each on its own side.
"""

from __future__ import annotations

import logging
from typing import Any

from emtmpc.context import StrategyContext, make_context
from emtmpc.control import ORACLE_STRATEGIES, make_controller
from emtmpc.control.base import Controller
from emtmpc.control.rule import RuleController, load_rule_config
from emtmpc.control.setup import ControllerSetup, setup_from_context
from emtmpc.errors import ConfigError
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
        from emtmpc.control.mpc.controller import MPCConfig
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


def needs_oracle(spec: RunSpec) -> bool:
    """Whether the run's controller reads the cycle under test (declared, never implicit)."""
    return (spec.strategy in ORACLE_STRATEGIES or spec.preview_kind == "perfect"
            or (spec.strategy.startswith("mpc") and spec.mpc.get("terminal") == "oracle"))


def build_setup(spec: RunSpec, ctx: StrategyContext, *, oracle: bool | None = None) -> ControllerSetup:
    """The controller's calibration; the oracle input when the spec needs it (``oracle=False``
    refuses it: the strategy then fails with a ConfigError naming what it needs)."""
    want = needs_oracle(spec) if oracle is None else oracle
    return setup_from_context(ctx, load_rule_config(spec.rule_config), objective=spec.objective,
                              oracle=want)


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
                     send_soc_true=spec.estimator == "truth", hold_stages=spec.plant.hold_stages,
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


def strategy_options(spec: RunSpec, fallback: RuleController, horizon: int | None = None) -> dict[str, Any]:
    """The options the spec gives the strategy's factory (``horizon``: the run's, see
    :func:`run_horizon`; default the spec's)."""
    name = spec.strategy
    if name.startswith("mpc"):
        from emtmpc.control.mpc import load_mpc_config

        overrides = {**spec.mpc, "horizon": spec.effective_horizon if horizon is None else horizon}
        opts: dict[str, Any] = {"config": load_mpc_config(spec.mpc_config, **overrides),
                                "fallback": fallback}
        if spec.causal:
            opts["causal_file"] = spec.causal
        return opts
    if name in ("rule",):
        return {"config": spec.rule_config}
    if name in ("dp", "dp-fuel"):
        return {"dp": dict(spec.dp), "objective": spec.objective}
    return {}


def build_controller_node(spec: RunSpec, ctx: StrategyContext | None = None, *,
                          oracle: bool | None = None, realtime: bool = False,
                          strategy: Controller | None = None) -> ControllerNode:
    """The controller node of ``spec`` (strategy, estimator, preview, the one fallback);
    ``strategy`` replaces the spec's strategy by an object the caller built."""
    ctx = ctx or build_context(spec)
    setup = build_setup(spec, ctx, oracle=oracle)
    fallback = RuleController(setup.model, setup.rule_cfg, source="fallback-rule")
    horizon = run_horizon(spec, ctx.n)
    if strategy is None:
        strategy = make_controller(spec.strategy, setup, **strategy_options(spec, fallback, horizon))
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
                          name=spec.label, realtime=realtime)
