"""dp_offline: the paper's dynamic programming (§5) — the benchmark every strategy is measured
against and the source of the MPC's SOC cost-to-go."""

from __future__ import annotations

from typing import TYPE_CHECKING

# emtmpc first: it points NUMBA_CACHE_DIR at the user's cache folder before numba is imported
import emtmpc  # noqa: F401
from dp_offline.solver import DPProblem, DPSettings, DPSolution, build_problem, solve

if TYPE_CHECKING:
    from emtmpc.context import StrategyContext
    from emtmpc.progress import Update

__all__ = ["DPProblem", "DPSettings", "DPSolution", "build_problem", "run", "solve"]


_MEMO: dict[tuple[str, str, str | None, DPSettings], DPSolution] = {}


def run(ctx: StrategyContext, settings: DPSettings | None = None, progress: Update | None = None,
        ) -> DPSolution:
    """Build and solve the DP for a :class:`~emtmpc.context.StrategyContext`.

    Solutions are memoised per process by (vehicle, cycle, weights) hashes and settings, so a
    comparison that needs the DP for several strategies (DP replay, oracle MPC, causal training)
    solves each cycle once.
    """
    from dp_offline import artifact

    settings = settings or DPSettings()
    weights = ctx.weights if settings.mode == "multi" else None
    key = (artifact.vehicle_hash(ctx.vehicle_cfg), artifact.cycle_hash(ctx.cycle),
           None if weights is None else artifact.weights_hash(weights), settings)
    if key not in _MEMO:
        from emtmpc import progress as ambient

        if progress is None:      # the front end's reporter, if it installed one
            progress = ambient.task(f"DP {settings.mode} on {ctx.cycle.name} [stages]", ctx.n)
        problem = build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, settings)
        _MEMO.clear() if len(_MEMO) > 8 else None
        _MEMO[key] = solve(problem, progress=progress)
        progress(ctx.n, ctx.n)
    return _MEMO[key]
