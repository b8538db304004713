"""MPC variants against the DP: the tables of docs/mpc.md ("Where the oracle's 0.2-0.5 % went",
"The causal MPC").

    python benchmarks/mpc_variants.py                   # every variant, every shipped cycle
    python benchmarks/mpc_variants.py --cycles reference --variants oracle-old,oracle,ecms
    python benchmarks/mpc_variants.py --objective paper --metric cost_v_vs_dp_pct --variants oracle

Each causal MPC is trained on the shipped cycles other than the one under test (what
``emt crossval`` does); the figure is the SOC-corrected fuel above the fuel DP's, in %, with
ΔSOC and the charge-sustaining flag beside it. Minutes on a laptop (the DPs and the cost-to-go
trainings are cached in the user cache folder after the first run).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

#: the formulation before issue 19: the QP weights sized for OSQP, the nearest hull vertex as the
#: command, the stationary causal cost-to-go
#: before docs/mpc.md's "The last 0.1 %": the states' weight centred at SOC_0, the terminal held
#: flat beyond the SOC window, the horizon held past a finite cycle's end
EDGE_OLD = {"mpc.reg_centre": "soc0", "mpc.terminal_edge": "hold", "mpc.cycle_end": "hold"}
OLD = {"mpc.reg": 0.01, "mpc.reg_u": 1.0, "mpc.command": "nearest", "mpc.terminal": "causal", **EDGE_OLD}
SMALL = {"mpc.reg": 1e-4, "mpc.reg_u": 1e-4}
ORACLE = {"strategy": "mpc-oracle"}
VARIANTS: dict[str, dict] = {
    # the oracle MPC (V* terminal, perfect preview), term by term (docs/mpc.md, "Where the
    # oracle's 0.2-0.5 % went")
    "oracle-old": {**ORACLE, **OLD},
    "oracle-small-reg-nearest": {**ORACLE, **OLD, **SMALL},
    "oracle-old-reg-exact": {**ORACLE, **OLD, "mpc.command": "exact"},
    "oracle": dict(ORACLE),                                      # shipped: small reg, exact command
    "oracle-reg-1e-6": {**ORACLE, "mpc.reg": 1e-6, "mpc.reg_u": 1e-6},
    "oracle-hull-19x21": {**ORACLE, "mpc.n_speed": 19, "mpc.n_torque": 21},
    "oracle-segments-16": {**ORACLE, "mpc.n_segments": 16},
    "oracle-terminal-24": {**ORACLE, "mpc.n_terminal_segments": 24},
    "oracle-H1": {**ORACLE, "horizon": 1},
    # "The last 0.1 %" (hhddt_cruise): the three changes one by one from the earlier form
    "oracle-edge-old": {**ORACLE, **EDGE_OLD},
    "oracle-edge-old-H1": {**ORACLE, **EDGE_OLD, "horizon": 1},
    "oracle-edge-old-H5": {**ORACLE, **EDGE_OLD, "horizon": 5},
    "oracle-edge-old-reg-1e-6": {**ORACLE, **EDGE_OLD, "mpc.reg": 1e-6, "mpc.reg_u": 1e-6},
    "oracle-edge-old-terminal-100": {**ORACLE, **EDGE_OLD, "mpc.n_terminal_segments": 100},
    "oracle-centred": {**ORACLE, **EDGE_OLD, "mpc.reg_centre": "soc"},
    "oracle-centred-H1": {**ORACLE, **EDGE_OLD, "mpc.reg_centre": "soc", "horizon": 1},
    "oracle-centred-tangent": {**ORACLE, "mpc.cycle_end": "hold"},
    "oracle-centred-tangent-H1": {**ORACLE, "mpc.cycle_end": "hold", "horizon": 1},
    # the causal MPC (predicted preview, trained leave-one-out)
    "causal-old": dict(OLD),
    "causal-stationary": {"mpc.terminal": "causal"},              # small reg, exact, no price
    "causal": {},                                                 # shipped: the priced terminal
    "no-terminal": {"mpc.terminal": "none"},
    "ecms": {"strategy": "ecms"},
}
CYCLES = ("reference", "hwfet_tracked", "udds_tracked", "us06_tracked")


def stage_account(ctx, trace, block_s: float = 120.0) -> dict:
    """Where a run's excess over the fuel DP goes, stage by stage (docs/mpc.md, "The last 0.1 %"):
    A_k = fuel_k dt + V*(k+1, SOC_{k+1}) - V*(k, SOC_k) in grams, V* of the fuel DP interpolated
    as the DP's replay does. The sum telescopes to the run's fuel + V*(n, SOC_end) - V*(0, SOC_0):
    the whole gap to the DP's optimum (V*(n) is the final window's penalty, 0 inside it).
    Returned: the total, V*(n, SOC_end) and the sum per block of ``block_s`` seconds."""
    import numpy as np

    import dp_offline
    from dp_offline import DPSettings

    sol = dp_offline.run(ctx, DPSettings(mode="fuel"))
    g, val, j1 = sol.problem.soc_grid, sol.value, sol.problem.j1max
    dt = float(np.mean(ctx.stages.dt))
    s0, s1, fuel = trace.soc, trace.soc_next, trace.fuel_rate * dt
    n = s0.size
    a = np.array([fuel[k] + j1 * (np.interp(s1[k], g, val[k + 1]) - np.interp(s0[k], g, val[k]))
                  for k in range(n)])
    step = max(round(block_s / dt), 1)
    return {"total_g": float(a.sum()), "final_penalty_g": float(j1 * np.interp(s1[-1], g, val[n])),
            "blocks_g": {f"{k * dt:.0f}": float(a[k:k + step].sum()) for k in range(0, n, step)}}


def run(cycles, variants, progress=print, objective: str = "fuel", account: bool = False) -> dict:
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    out: dict = {}
    for cycle in cycles:
        base = RunSpec(cycle=cycle, objective=objective)     # type: ignore[arg-type]
        ctx = build_context(base)
        dp = simulate(base.replace(strategy="dp"), ctx=ctx).metrics
        for label in variants:
            change = dict(VARIANTS[label])
            spec = base.replace(strategy=change.pop("strategy", "mpc"), name=label, **change)
            res = simulate(spec, ctx=ctx)
            m = res.metrics
            row = {"vs_dp_pct": 100.0 * (m["fuel_equiv_g"] - dp["fuel_equiv_g"]) / dp["fuel_equiv_g"],
                   "cost_v_vs_dp_pct": 100.0 * (m["cost_v"] - dp["cost_v"]) / abs(dp["cost_v"]),
                   "delta_soc": m["delta_soc"], "charge_sustaining": m["charge_sustaining"],
                   "soc_min": m["soc_min"], "fallbacks": m["fallbacks"]}
            if account:
                row["account"] = stage_account(ctx, res.trace)
            out.setdefault(label, {})[cycle] = row
            progress(f"{cycle:15s} {label:24s} {row['vs_dp_pct']:7.3f} %  V {row['cost_v_vs_dp_pct']:+.4f} %  "
                     f"ΔSOC {row['delta_soc']:+.4f}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default=",".join(CYCLES))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--objective", default="fuel", choices=("fuel", "paper"))
    ap.add_argument("--metric", default="vs_dp_pct", choices=("vs_dp_pct", "cost_v_vs_dp_pct"),
                    help="the table's figure: SOC-corrected fuel or V-cost against the DP")
    ap.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    ap.add_argument("--account", action="store_true",
                    help="add each run's stage-by-stage excess over the fuel DP (grams per 120 s; in the JSON)")
    a = ap.parse_args()
    cycles, variants = a.cycles.split(","), a.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"unknown variant(s) {unknown}; known: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    from emtmpc.entry import progress_line

    res = run(cycles, variants, progress=progress_line(),
              objective=a.objective, account=a.account)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print("| variant | " + " | ".join(cycles) + " | mean |")
    print("|---|" + "---:|" * (len(cycles) + 1))
    for label, rows in res.items():
        vals = [rows[c][a.metric] for c in cycles]
        cells = [f"{v:.3f}" + ("" if rows[c]["charge_sustaining"] else f" (ΔSOC {rows[c]['delta_soc']:+.3f})")
                 for v, c in zip(vals, cycles)]
        print(f"| {label} | " + " | ".join(cells) + f" | {sum(vals) / len(vals):.3f} |")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "mpc_variants")
