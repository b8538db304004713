"""MPC latency benchmark: the controller's per-step latency over a whole cycle, and the same QPs
re-solved through a plain cvxpy ``problem.solve()`` in the same run (``emt bench mpc``).

For each horizon H the causal MPC (causal terminal cost, predicted preview: the default) runs
the whole cycle in THE closed loop (:func:`emtmpc.sim.loop.simulate`). Per step it records

* ``step``: the wall time of ``controller.step`` as the loop measures it — linearisation (the
  horizon grid through the compiled model, stage costs, hulls, terminal slopes, QP vectors),
  OSQP's vector update and warm-started solve, and the command's decision selection;
* ``build`` and ``solve``: the linearisation and the OSQP update + solve alone.

Every QP (its P diagonal, q, l, u) is captured; afterwards each is re-solved in order through
the cvxpy twin (:func:`emtmpc.control.qp.cvxpy_problem`, DPP parameters, OSQP with the same
settings, cvxpy's warm start on). ``cvxpy_step`` = ``build`` + the cvxpy ``solve()`` call + the
command selection: what the controller would cost with cvxpy in its solve path. The ratio
``cvxpy_step / step`` of medians and of p99s is the figure. Step 0 (OSQP set-up, cvxpy's
canonicalisation) is reported separately and excluded from the statistics.
"""

from __future__ import annotations

import gc
import logging
import os
import platform
import time

import numpy as np

from emtmpc.timing import gc_off

log = logging.getLogger(__name__)

TARGET_P99_MS_H20 = 1.0


def _stats(ms: np.ndarray) -> dict[str, float]:
    ms = np.asarray(ms, dtype=float)
    return {"median_ms": round(float(np.median(ms)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "max_ms": round(float(ms.max()), 4), "mean_ms": round(float(ms.mean()), 4)}


def _cvxpy_resolve(layout, captured, osqp_settings: dict) -> tuple[np.ndarray, dict]:
    """Re-solve every captured QP through cvxpy; per-solve wall times [ms] and the agreement
    with the direct OSQP solutions over the steps both solved to tolerance."""
    import warnings

    import cvxpy as cp

    from emtmpc.control.qp import cvxpy_problem, p_diagonal, set_cvxpy_params

    prob, params, x = cvxpy_problem(layout)
    settings = {k: v for k, v in osqp_settings.items() if k not in ("time_limit", "verbose")}
    settings["polish"] = settings.pop("polishing", False)
    ts = np.empty(len(captured))
    du, dobj = [], []
    for i, (c2, q, lo, hi, x_direct, ok_direct) in enumerate(captured):
        t0 = time.perf_counter()
        set_cvxpy_params(params, layout, c2, q, lo, hi)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # "solution may be inaccurate": counted below
            prob.solve(solver=cp.OSQP, warm_start=True, **settings)
        ts[i] = (time.perf_counter() - t0) * 1e3
        if ok_direct and prob.status == cp.OPTIMAL and x.value is not None:
            du.append(abs(float(x.value[layout.iu]) - float(x_direct[layout.iu])))
            d = p_diagonal(layout, c2)
            f = lambda z: 0.5 * float(d @ (z * z)) + float(q @ z)  # noqa: E731
            dobj.append(abs(f(x.value) - f(x_direct)) / (1.0 + abs(f(x_direct))))
    du_a, do_a = np.asarray(du), np.asarray(dobj)
    agree = {"steps_both_solved": int(du_a.size),
             "u0_diff_permille_median": float(np.median(du_a)) if du_a.size else None,
             "u0_diff_permille_max": float(du_a.max()) if du_a.size else None,
             "objective_rel_diff_median": float(np.median(do_a)) if do_a.size else None,
             "objective_rel_diff_max": float(do_a.max()) if do_a.size else None}
    return ts, agree


def _calibration_us() -> float:
    """Median time of one fixed small numpy workload here (the machine's speed at that moment;
    on a shared VM it varies by 1.5-2x between runs, and so do the figures)."""
    a, b = np.eye(20), np.ones((20, 20))
    ts = []
    for _ in range(3000):
        t0 = time.perf_counter_ns()
        (a @ b).sum()
        ts.append(time.perf_counter_ns() - t0)
    return round(float(np.median(ts)) / 1e3, 3)


def bench_mpc(cycle: str = "reference", horizons=(10, 20, 50), preview: str = "predicted",
              terminal: str = "causal", progress=None, repeats: int = 3) -> dict:
    """Per horizon, ``repeats`` identical closed-loop runs (the controller is deterministic; only
    the timing varies); the run with the median step p99 is reported in full, every run's
    median and p99 beside it."""
    from emtmpc.context import make_context
    from emtmpc.control.mpc import make_causal_mpc
    from emtmpc.control.rule import load_rule_config
    from emtmpc.control.setup import setup_from_context
    from emtmpc.sim.loop import run_on_context

    ctx = make_context(cycle)
    setup = setup_from_context(ctx, load_rule_config())

    def one(H: int) -> dict:
        # the terminal cost (causal: trained once, cached; oracle: the memoised DP) is built
        # before the loop starts: it is not part of the timing
        mpc = make_causal_mpc(setup, {"overrides": {"horizon": int(H), "terminal": terminal,
                                                    "time_budget_ms": 1e9},
                                    "name": f"mpc-H{H}"})
        mpc.capture = []
        calibration = _calibration_us()      # the machine's speed just before this run
        gc.collect()
        with gc_off():
            res = run_on_context(ctx, mpc, preview=preview, horizon=int(H))
        step_ms = res.trace.step_time_s * 1e3
        build_ms = np.asarray(mpc.stats.build_ms)
        solve_ms = np.asarray(mpc.stats.solve_ms)
        command_ms = step_ms - build_ms - solve_ms     # decision selection + bookkeeping
        with gc_off():
            cvx_ms, agree = _cvxpy_resolve(mpc.layout, mpc.capture, mpc.qp.settings)
        cvx_step = build_ms + cvx_ms + command_ms
        s_step, s_cvx = _stats(step_ms[1:]), _stats(cvx_step[1:])
        it = np.asarray(mpc.stats.iterations)
        return {
            "horizon": int(H), "calibration_us": calibration, "steps": int(step_ms.size), "n_variables": mpc.layout.n,
            "n_constraints": int(mpc.qp.A.shape[0]),
            "step": s_step, "build": _stats(build_ms[1:]), "solve": _stats(solve_ms[1:]),
            "first_step_ms": round(float(step_ms[0]), 3),
            "osqp_iterations": {"median": float(np.median(it)), "p99": float(np.percentile(it, 99)),
                                "max": int(it.max())},
            "failures": dict(mpc.stats.failures), "fallbacks": dict(mpc.stats.fallbacks),
            "refactorisations": int(mpc.stats.refactorisations),
            "accepted_max_iter": int(mpc.stats.accepted_max_iter),
            "cvxpy_solve": _stats(cvx_ms[1:]), "cvxpy_step": s_cvx,
            "cvxpy_first_solve_ms": round(float(cvx_ms[0]), 3),
            "cvxpy_vs_direct": agree,
            "ratio_cvxpy_over_direct_median": round(s_cvx["median_ms"] / s_step["median_ms"], 2),
            "ratio_cvxpy_over_direct_p99": round(s_cvx["p99_ms"] / s_step["p99_ms"], 2),
            "fuel_equiv_g": res.metrics.get("fuel_equiv_g"), "cost_v": res.metrics.get("cost_v"),
        }

    runs = []
    for H in horizons:
        reps = [one(int(H)) for _ in range(max(1, int(repeats)))]
        order = np.argsort([r["step"]["p99_ms"] for r in reps])
        chosen = dict(reps[int(order[len(order) // 2])])
        chosen["repeats"] = [{"step_median_ms": r["step"]["median_ms"], "step_p99_ms": r["step"]["p99_ms"],
                              "step_max_ms": r["step"]["max_ms"],
                              "cvxpy_step_median_ms": r["cvxpy_step"]["median_ms"],
                              "calibration_us": r["calibration_us"]} for r in reps]
        runs.append(chosen)
        if progress is not None:
            progress(H)
        log.info("H=%d: step median %.3f ms p99 %.3f ms; cvxpy step median %.3f ms", H,
                 chosen["step"]["median_ms"], chosen["step"]["p99_ms"], chosen["cvxpy_step"]["median_ms"])
    h20 = [r for r in runs if r["horizon"] == 20]
    return {"benchmark": "mpc", "cycle": cycle, "preview": preview, "terminal": terminal,
            "target_p99_ms_h20": TARGET_P99_MS_H20,
            "target_met": bool(h20 and h20[0]["step"]["p99_ms"] <= TARGET_P99_MS_H20) if h20 else None,
            "repeats": int(repeats), "runs": runs, "python": platform.python_version(), "cpus": os.cpu_count(),
            "loadavg_1min": round(os.getloadavg()[0], 2)}
