"""The DP of one cycle as a cached calibration artifact (kind ``dp-solution``).

:func:`solve_dp` is the one way the calibration, the oracle strategies, the benchmark DP of
``emt compare`` and the SOC accounting get a DP solution: keyed by the content of the cycle's
stages (:func:`~emtmpc.calibration.artifact.stages_hash`), the vehicle configuration, the
per-stage weights (mode ``multi`` only), the DP settings and the source of the model and the DP.
The artifact holds V*(k, SOC) (float64, as solved) and the policy; on a hit the problem is rebuilt
(:func:`dp_offline.build_problem`, deterministic and cheap next to the recursion) and joined with
the stored V*, so a cached solution decides exactly as the solved one.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from emtmpc.cache import source_digest
from emtmpc.calibration.artifact import cached, stages_hash, vehicle_hash
from emtmpc.control.setup import CalibrationArtifact, artifact_key

log = logging.getLogger(__name__)

KIND = "dp-solution"
FORMAT = "emtmpc-dp-solution/1"
#: the source a DP solution depends on: a change of any of them solves again
SOURCES = ("emtmpc.model.emt", "emtmpc.model.components", "emtmpc.model.fast", "emtmpc.model.longitudinal",
           "emtmpc.cycles", "emtmpc.objectives", "dp_offline.solver", "dp_offline.kernel")

#: key -> (solution, artifact) of the last few solutions of this process
_SOLUTIONS: dict[str, tuple[Any, CalibrationArtifact]] = {}


def dp_inputs(ctx: Any, settings: Any) -> dict[str, Any]:
    """What a DP solution of ``ctx`` under ``settings`` depends on, by content hash."""
    import hashlib

    multi = settings.mode == "multi"
    w = hashlib.sha256(np.ascontiguousarray(ctx.weights, dtype=float).tobytes()).hexdigest() if multi else None
    return {"stages": stages_hash(ctx.stages), "vehicle": vehicle_hash(ctx.vehicle_cfg),
            "stage_weights": w, "settings": settings.model_dump()}


def solve_dp(ctx: Any, settings: Any = None, *, progress: Any = None,
             use_cache: bool = True) -> tuple[Any, CalibrationArtifact]:
    """The DP solution of ``ctx`` (a StrategyContext) under ``settings`` (default
    ``DPSettings()``), and its artifact; solved once per content key, then reused from memory or
    the user cache folder."""
    from dp_offline import DPSettings, run

    settings = settings or DPSettings()
    inputs = dp_inputs(ctx, settings)
    holder: dict[str, Any] = {}

    def compute() -> dict[str, Any]:
        sol = run(ctx, settings, progress=progress)
        holder["sol"] = sol
        return {"value": sol.value, "policy": sol.policy.astype(np.int16),
                "solve_time_s": float(sol.solve_time_s), "pairs_evaluated": int(sol.pairs_evaluated),
                "evaluations": int(sol.evaluations), "n_stages": int(sol.problem.n)}

    code = source_digest(SOURCES)
    key = artifact_key(KIND, FORMAT, inputs, code)
    if use_cache and key in _SOLUTIONS:
        return _SOLUTIONS[key]
    art = cached(KIND, FORMAT, inputs, code, compute, use_cache=use_cache, memo=False)
    if "sol" in holder:
        sol = holder["sol"]
    else:
        sol = solution_from_artifact(art, ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective)
        log.info("DP (%s) of %s from the cache", settings.mode, getattr(ctx.cycle, "name", "?"))
    if use_cache:
        if len(_SOLUTIONS) > 8:
            _SOLUTIONS.clear()
        _SOLUTIONS[key] = (sol, art)
    return sol, art


def solution_from_artifact(art: CalibrationArtifact, model: Any, stages: Any, weights: Any,
                           objective_cfg: Any) -> Any:
    """The DP solution of a ``dp-solution`` artifact: the problem rebuilt from the model, the
    stages and the per-stage weights it was solved on (deterministic), joined with its V*."""
    from dp_offline import DPSettings, DPSolution, build_problem

    settings = DPSettings(**dict(art.inputs["settings"]))
    problem = build_problem(model, stages, weights, objective_cfg, settings)
    d = art.data
    if int(d["n_stages"]) != problem.n:
        from emtmpc.errors import ArtifactError

        raise ArtifactError(f"DP solution {art.key}: {d['n_stages']} stages, the cycle has {problem.n}")
    return DPSolution(problem=problem, value=np.array(d["value"]), policy=np.asarray(d["policy"]).astype(np.int32),
                      solve_time_s=float(d["solve_time_s"]), pairs_evaluated=int(d["pairs_evaluated"]),
                      evaluations=int(d["evaluations"]), meta={"cached": art.key})
