"""How much of a causal controller's gap to the DP is the information it lacks (docs/mpc.md,
"What information costs").

    python benchmarks/causal_bound.py                           # every shipped cycle, minutes
    python benchmarks/causal_bound.py --cycles hhddt_cruise_tracked --fork-s 1516 --json

The DP knows the whole cycle; a causal controller knows only what it has driven so far. To
measure what that costs, each cycle A gets a *twin* B: the same first ``fork`` seconds, then the
stretch of A just before the fork once more (the future is like the recent past) instead of A's
own ending. On the shared part a causal controller (any deterministic one) takes the same
decisions on A and on B, so no causal controller can be better on both than

    LB = min over one shared prefix policy of  max(gap_A, gap_B),

gap_X = the SOC-corrected fuel above X's fuel DP (the figure ``emt crossval`` reports), for a
run that ends charge-sustaining (within SOC_0 +- 0.01). LB is computed by weak duality, to the
DP's grid resolution, from three DPs:

* for X in A, B: the fuel DP with the terminal cost ``lambda_X (SOC_0 - SOC)`` plus the DP's
  final-window penalty (the corrected fuel of a charge-sustaining run: lambda_X is X's marginal
  value of charge, :func:`emtmpc.calibration.accounting.dp_reference`), giving V_X(fork, SOC);
* for a weight w in [0, 1], the DP of the shared stages with the terminal cost
  ``(w V_A / DP_A + (1-w) V_B / DP_B) / c``, ``c = w / DP_A + (1-w) / DP_B``: its value
  ``c V(0, SOC_0) - 1`` is the least ``w gap_A + (1-w) gap_B`` of any such run, a lower bound of
  max(gap_A, gap_B) for every w. The largest over w (a concave function: ternary search) is LB.

A small LB says the twin's futures do not need different prefixes: a causal controller *could*
be that close to the DP on both, and what it loses above LB is the controller's, not the
information's. It is a bound against one alternative future, not against every one: another
twin can give a larger LB.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:       # numpy is imported where used, under the entry's interrupt handlers
    import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))


def twin_rows(rows: list[dict], fork: int | None, lo: float = 0.55, hi: float = 0.75) -> tuple[list[dict], int]:
    """B's rows and the fork row: the first ``fork`` rows of A, then A's rows
    ``2 fork - n .. fork - 1`` (as many as A has after the fork). Without ``fork``, the row in
    ``lo..hi`` of the cycle where the splice's speed and acceleration jump least."""
    import numpy as np

    n = len(rows)
    v = np.array([float(r["speed_kmh"]) for r in rows])
    if fork is None:
        cands = [(abs(v[k] - v[2 * k - n]) + abs((v[k] - v[k - 1]) - (v[2 * k - n + 1] - v[2 * k - n])), k)
                 for k in range(max(int(lo * n), (n + 1) // 2 + 1), int(hi * n))]
        fork = min(cands)[1]
    j = 2 * fork - n
    if not 0 <= j < fork:
        raise SystemExit(f"fork {fork} must be past half of the cycle's {n} rows")
    return rows[:fork] + rows[j:j + (n - fork)], fork


def _solve(prob, terminal: np.ndarray, k_end: int, keep: tuple[int, ...]) -> dict[int, np.ndarray]:
    """The backward recursion of :func:`dp_offline.solver.solve` from ``terminal`` at stage
    ``k_end``, keeping the value at the stages ``keep``."""
    from dp_offline.kernel import SocStates, stage_min

    states = SocStates(prob.soc_grid, prob.v_oc, prob.r_b, prob.p_smax)
    grid, window = prob.value_grid(), prob.battery_window()
    value, out = terminal, {}
    for k in range(k_end - 1, -1, -1):
        _, terms = prob.stage_args(k)
        value, _, _ = stage_min(states, value, grid, terms, window)
        if k in keep:
            out[k] = value
    return out


def bound(cycle: str, fork: int | None = None, progress=print) -> dict:
    import numpy as np

    from dp_offline.solver import DPSettings, build_problem, terminal_cost
    from emtmpc.calibration import accounting
    from emtmpc.context import make_context
    from emtmpc.resources import resolve

    ctx_a = make_context(cycle)
    with open(resolve("cycles", ctx_a.cycle.name) if Path(cycle).suffix != ".csv" else cycle, newline="") as f:
        rows = list(csv.DictReader(f))
    b_rows, fork = twin_rows(rows, fork)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{ctx_a.cycle.name}_twin.csv"
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            for t, r in enumerate(b_rows):
                w.writerow({**r, "t_s": str(t)})
        ctx_b = make_context(path)
    m = fork - 1          # stages 0..m-1 use rows 0..m: the shared ones
    if not np.array_equal(ctx_a.stages.v[:m], ctx_b.stages.v[:m]):
        raise AssertionError("the twin's first stages differ from the cycle's")
    settings = DPSettings(mode="fuel")
    side = {}
    for name, ctx in (("A", ctx_a), ("B", ctx_b)):
        prob = build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, settings)
        ref = accounting.dp_reference(ctx)
        term = ref.g_per_soc * (prob.soc0 - prob.soc_grid) / prob.j1max + terminal_cost(prob)
        vals = _solve(prob, term, prob.n, (m, 0))
        side[name] = {"prob": prob, "v_fork_g": vals[m] * prob.j1max, "dp_g": ref.dp_fuel_equiv_g,
                      "own_g": float(np.interp(prob.soc0, prob.soc_grid, vals[0])) * prob.j1max}
    a, b = side["A"], side["B"]
    prob = a["prob"]

    def weighted(wa: float) -> float:
        c = wa / a["dp_g"] + (1 - wa) / b["dp_g"]
        term = (wa * a["v_fork_g"] / a["dp_g"] + (1 - wa) * b["v_fork_g"] / b["dp_g"]) / c / prob.j1max
        v0 = float(np.interp(prob.soc0, prob.soc_grid, _solve(prob, term, m, (0,))[0])) * prob.j1max
        return 100.0 * (c * v0 - 1.0)

    lo, hi, memo = 0.0, 1.0, {}

    def f(x: float) -> float:
        if x not in memo:
            memo[x] = weighted(x)
        return memo[x]

    for _ in range(14):                      # concave in w: ternary search, interval 0.68**14
        x1, x2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        if f(x1) < f(x2):
            lo = x1
        else:
            hi = x2
    w_best = max(memo, key=memo.get)
    out = {"cycle": ctx_a.cycle.name, "n_stages": ctx_a.stages.n, "fork_s": fork,
           "twin_repeats_s": [2 * fork - len(rows), fork],
           "dp_g": {"A": a["dp_g"], "B": b["dp_g"]},
           # the grid DP's own gap at w = 1 and 0 (~0: the bound's resolution)
           "resolution_pct": {"A": 100 * (a["own_g"] / a["dp_g"] - 1), "B": 100 * (b["own_g"] / b["dp_g"] - 1)},
           "lower_bound_pct": memo[w_best], "w": w_best, "evaluations": len(memo)}
    progress(f"{out['cycle']}: fork at {fork} s of {ctx_a.stages.n}, twin repeats {out['twin_repeats_s']}: "
             f"LB {out['lower_bound_pct']:.3f} % (w {w_best:.3f}; grid resolution "
             f"{out['resolution_pct']['A']:+.3f} / {out['resolution_pct']['B']:+.3f} %)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", default="", help="comma-separated (default: every shipped cycle)")
    ap.add_argument("--fork-s", type=int, default=None, help="the fork [s] (one cycle only)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from emtmpc.resources import shipped_names

    cycles = [c for c in args.cycles.split(",") if c] or shipped_names("cycles")
    if args.fork_s is not None and len(cycles) != 1:
        ap.error("--fork-s needs exactly one cycle")
    say = (lambda s: print(s, file=sys.stderr)) if args.json else print
    res = [bound(c, args.fork_s, progress=say) for c in cycles]
    if args.json:
        print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "causal_bound")
