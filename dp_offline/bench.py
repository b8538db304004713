"""DP benchmark: wall time, stage-cost evaluations per second and peak memory of one solve.

Run as ``python -m dp_offline.bench --soc-grid N`` (one configuration per process, so that the
peak resident set size belongs to that configuration); prints one JSON object. ``emt bench dp``
runs it for the default and a 2001-point grid.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux: KiB


def run_one(cycle: str, soc_grid: int, n_speed: int, n_torque: int, repeats: int) -> dict:
    from dp_offline import DPSettings, build_problem, solve
    from emtmpc.context import make_context

    ctx = make_context(cycle)
    settings = DPSettings(soc_points=soc_grid, n_speed=n_speed, n_torque=n_torque)
    rss_before = _rss_mib()
    t0 = time.perf_counter()
    problem = build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, settings)
    t_build = time.perf_counter() - t0
    # first solve includes loading the cached numba kernel (compiled once, cache=True)
    t0 = time.perf_counter()
    sol = solve(problem)
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        problem.__dict__.pop("_args_cache", None)
        t0 = time.perf_counter()
        sol = solve(problem)
        times.append(time.perf_counter() - t0)
    t_solve = min(times) if times else t_first
    return {
        "cycle": cycle, "soc_points": soc_grid, "decisions": int(problem.w_e.size),
        "n_stages": problem.n, "pairs": int(sol.pairs_evaluated),
        "build_s": round(t_build, 4), "first_solve_s": round(t_first, 4),
        "solve_s": round(t_solve, 4), "wall_s": round(t_build + t_solve, 4),
        "pairs_per_s": float(sol.pairs_evaluated / t_solve),
        "evaluations": int(sol.evaluations),
        "evaluated_fraction": round(sol.evaluations / max(sol.pairs_evaluated, 1), 4),
        "evaluations_per_s": float(sol.evaluations / t_solve),
        "peak_rss_mib": round(_rss_mib(), 1), "rss_before_dp_mib": round(rss_before, 1),
        "value_array_mib": round(sol.value.nbytes / 2**20, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dp_offline.bench")
    ap.add_argument("--cycle", default="reference")
    ap.add_argument("--soc-grid", type=int, default=1001)
    ap.add_argument("--n-speed", type=int, default=19)
    ap.add_argument("--n-torque", type=int, default=21)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    print(json.dumps(run_one(a.cycle, a.soc_grid, a.n_speed, a.n_torque, a.repeats)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
