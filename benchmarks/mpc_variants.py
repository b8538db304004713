"""MPC variants against the DP under the fuel objective: the table of docs/mpc.md
("Where the 0.15 points go").

    python benchmarks/mpc_variants.py                   # every variant, every shipped cycle
    python benchmarks/mpc_variants.py --cycles reference --variants oracle-small-reg,ecms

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

SMALL = {"mpc.reg": 1e-4, "mpc.reg_u": 1e-4}
VARIANTS: dict[str, dict] = {
    "causal": {},
    "oracle": {"strategy": "mpc-oracle"},
    "oracle-small-reg": {"strategy": "mpc-oracle", **SMALL},
    "causal-small-reg": SMALL,
    "causal-reg_u-0.3": {"mpc.reg": 1e-4, "mpc.reg_u": 0.3},
    "causal-reg-1e-4": {"mpc.reg": 1e-4},
    "no-terminal-small-reg": {"mpc.terminal": "none", **SMALL},
    "oracle-H1": {"strategy": "mpc-oracle", "horizon": 1},
    "causal-cmd-37x41": {"mpc.n_speed_cmd": 37, "mpc.n_torque_cmd": 41},
    "ecms": {"strategy": "ecms"},
}
CYCLES = ("reference", "hwfet_tracked", "udds_tracked", "us06_tracked")


def run(cycles, variants, progress=print) -> dict:
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    out: dict = {}
    for cycle in cycles:
        base = RunSpec(cycle=cycle, objective="fuel")       # type: ignore[arg-type]
        ctx = build_context(base)
        dp = simulate(base.replace(strategy="dp"), ctx=ctx).metrics
        for label in variants:
            change = dict(VARIANTS[label])
            spec = base.replace(strategy=change.pop("strategy", "mpc"), name=label, **change)
            m = simulate(spec, ctx=ctx).metrics
            row = {"vs_dp_pct": 100.0 * (m["fuel_equiv_g"] - dp["fuel_equiv_g"]) / dp["fuel_equiv_g"],
                   "delta_soc": m["delta_soc"], "charge_sustaining": m["charge_sustaining"],
                   "fallbacks": m["fallbacks"]}
            out.setdefault(label, {})[cycle] = row
            progress(f"{cycle:15s} {label:24s} {row['vs_dp_pct']:7.3f} %  ΔSOC {row['delta_soc']:+.4f}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default=",".join(CYCLES))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--json", action="store_true", help="print the JSON instead of the table")
    a = ap.parse_args()
    cycles, variants = a.cycles.split(","), a.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        print(f"unknown variant(s) {unknown}; known: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    res = run(cycles, variants, progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print("| variant | " + " | ".join(cycles) + " | mean |")
    print("|---|" + "---:|" * (len(cycles) + 1))
    for label, rows in res.items():
        vals = [rows[c]["vs_dp_pct"] for c in cycles]
        cells = [f"{v:.3f}" + ("" if rows[c]["charge_sustaining"] else f" (ΔSOC {rows[c]['delta_soc']:+.3f})")
                 for v, c in zip(vals, cycles)]
        print(f"| {label} | " + " | ".join(cells) + f" | {sum(vals) / len(vals):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
