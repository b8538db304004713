"""Calibration: everything that looks at whole cycles to prepare a controller, offline.

* :mod:`.ecms` — the A-ECMS tuning (s0, kp, ki on training cycles);
* :mod:`.price` — the MPC's time-to-go price law (s0, gain, tau_min), by A-ECMS's tuner;
* :mod:`.costtogo` — the causal cost-to-go of the MPC (fitted from the DPs of training cycles);
* :mod:`.dp` — the DP of one cycle (the oracle strategies' input, the benchmark DP, the training
  DPs), cached per (cycle content, vehicle, DP settings, code version);
* :mod:`.accounting` — the cycle-level SOC accounting (marginal value of charge, lossless floor);
* :mod:`.training` and :mod:`.artifact` — training sets free of the cycle under test (by content,
  prefixes and renamed copies included), content hashes, the artifact store in the user cache.

Each produces a frozen, content-hashed :class:`~emtmpc.control.setup.CalibrationArtifact`.
:func:`prepare` turns a strategy's declared needs into the artifacts of its
:class:`~emtmpc.control.setup.ControllerSetup`; the controller package never imports this one.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable
from typing import Any

from emtmpc.calibration.artifact import overlaps, stages_hash
from emtmpc.control.setup import (
    BalanceTuningNeed,
    CalibrationArtifact,
    ControllerSetup,
    CostToGoNeed,
    ECMSTuningNeed,
    Need,
    Objective,
    OracleDPNeed,
    OracleInput,
    PriceTuningNeed,
)
from emtmpc.errors import ConfigError

log = logging.getLogger(__name__)

__all__ = ["overlaps", "prepare", "setup_from_context", "stages_hash"]


def setup_from_context(ctx: Any, rule_cfg: Any, *, objective: Objective = "paper") -> ControllerSetup:
    """The controller setup of a run on ``ctx`` without calibration and oracle input (what every
    strategy gets; :func:`prepare` adds what it declared)."""
    return ControllerSetup(vehicle_cfg=ctx.vehicle_cfg, model=ctx.model, pattern_cfg=ctx.pattern_cfg,
                           ahp_weights=ctx.ahp_weights, rule_cfg=rule_cfg, dt=float(ctx.dt),
                           vehicle_name=ctx.vehicle_name, ahp_name=ctx.ahp_name,
                           objective=objective, cycle_name=ctx.cycle.name)


def prepare(setup: ControllerSetup, needs: Iterable[Need], ctx: Any, *, oracle: bool = False,
            strategy: str = "", progress: Any = None) -> ControllerSetup:
    """``setup`` with the calibration artifacts of ``needs`` and, when ``oracle``, the oracle
    input (the stages of ``ctx``'s cycle, the cycle under test, and the DP solution an
    :class:`OracleDPNeed` asks for). ``ctx`` is the run's context: its stages are what the
    training sets must not overlap."""
    arts: dict[str, CalibrationArtifact] = dict(setup.calibration)
    solution = sol_art = None
    what = f"strategy {strategy!r}" if strategy else "calibration"
    for need in needs:
        if isinstance(need, ECMSTuningNeed):
            from emtmpc.calibration.ecms import tune_on
            from emtmpc.calibration.training import training_contexts

            ctxs = training_contexts(setup, ctx.stages, need.train, what=what)
            arts[need.kind] = tune_on(ctxs, need.config, progress=progress)
        elif isinstance(need, PriceTuningNeed):
            from emtmpc.calibration.price import tune_on as tune_price_on
            from emtmpc.calibration.training import training_contexts

            ctxs = training_contexts(setup, ctx.stages, need.train, what=what)
            arts[need.kind] = tune_price_on(ctxs, need.config, need.gains, need.tau_mins, need.tau_default_s,
                                            caps=need.caps)
        elif isinstance(need, BalanceTuningNeed):
            from emtmpc.calibration.price import tune_balance_on
            from emtmpc.calibration.training import training_contexts

            ctxs = training_contexts(setup, ctx.stages, need.train, what=what)
            arts[need.kind] = tune_balance_on(ctxs, need.config, need.gains, need.tau_mins, need.tau_default_s,
                                              caps=need.caps, offset_max=need.offset_max, prior_s=need.prior_s)
        elif isinstance(need, CostToGoNeed):
            arts[need.kind] = _costtogo(setup, need, ctx, what, progress)
        elif isinstance(need, OracleDPNeed):
            if not oracle:
                raise ConfigError(f"{what} needs the oracle input (the DP solution of the cycle under "
                                  "test), which this run does not provide")
            from dp_offline import DPSettings
            from emtmpc.calibration.dp import solve_dp

            settings = DPSettings(**{**dict(need.overrides), "mode": need.mode})
            solution, sol_art = solve_dp(ctx, settings, progress=progress)
            arts[need.kind] = sol_art
        else:
            raise ConfigError(f"{what}: unknown calibration need {need!r}")
    orc = None
    if oracle:
        orc = OracleInput(stages=ctx.stages, stages_hash=stages_hash(ctx.stages), solution=solution,
                          solution_artifact=sol_art)
    return dataclasses.replace(setup, calibration=arts, oracle=orc)


def _costtogo(setup: ControllerSetup, need: CostToGoNeed, ctx: Any, what: str, progress: Any) -> CalibrationArtifact:
    from emtmpc.calibration.costtogo import costtogo_artifact
    from emtmpc.calibration.training import training_contexts

    if need.file:
        return _exported_costtogo(need.file, ctx, what)
    ctxs = training_contexts(setup, ctx.stages, need.train, what=what)
    return costtogo_artifact(setup, ctxs, fit_exclude_end_s=need.fit_exclude_end_s,
                             progress=(lambda m: progress(m)) if callable(progress) else None)


def _exported_costtogo(path: str, ctx: Any, what: str) -> CalibrationArtifact:
    """An exported cost-to-go (``emt dp --export-causal``) as an artifact; a ConfigError when it
    was trained on the cycle under test (by content, where the file records its training hashes)."""
    import hashlib
    from pathlib import Path

    from emtmpc.calibration.costtogo import KIND
    from emtmpc.control.mpc.terminal import FORMAT, CausalTerminal

    term = CausalTerminal.load(path)
    test = stages_hash(ctx.stages)
    if test in term.meta.get("trained_hashes", []):
        raise ConfigError(f"{what}: causal cost-to-go {path} was trained on the cycle under test "
                          f"{ctx.cycle.name!r} (same stage content): training on it is not causal")
    if ctx.cycle.name in term.meta.get("trained_on", []):
        log.warning("causal cost-to-go %s names %s, the cycle under test, among its training cycles "
                    "(it records no content hashes to tell)", path, ctx.cycle.name)
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return CalibrationArtifact(kind=KIND, format=FORMAT, inputs={"file": digest}, code="",
                               data={"grid": term.grid, "phi": term.phi,
                                     "trained_on": ",".join(term.meta.get("trained_on", [])),
                                     "exclude_end_s": float(term.meta.get("exclude_end_s", 0.0))})
