"""The causal MPC's price laws leave-one-out, by `emt crossval`'s machinery (docs/mpc.md, "A price
that sustains charge by itself").

    python benchmarks/price_crossval.py                                   # all shipped cycles
    python benchmarks/price_crossval.py --cycles hwfet_tracked,udds_tracked --laws time-to-go
    python benchmarks/price_crossval.py --out docs/results/mpc_price.json

For each law (``pi``: A-ECMS's PI law, the shipped priced terminal; ``time-to-go``) one
:func:`emtmpc.cli.crossval.crossval` over the cycles under the fuel objective: the MPC's shape
and price trained on the shipped cycles that do not overlap the cycle under test; A-ECMS (tuned
as always) beside them, with the first law. SOC-corrected fuel above the fuel DP in %, ΔSOC,
``*`` = outside SOC_0 ± 0.01.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

LAWS = ("pi", "time-to-go")


def run(cycles: list[str], laws: list[str], soc0: float | None = None, progress=None) -> dict:
    from emtmpc.cli.crossval import crossval

    out: dict = {"cycles": cycles, "soc0": soc0, "laws": {}}
    for i, law in enumerate(laws):
        strategies = ("mpc", "ecms") if i == 0 else ("mpc",)
        doc = crossval(cycles, "fuel", progress=progress, soc0=soc0, strategies=strategies,
                       mpc={"price_law": law})
        out["laws"][law] = {r["cycle"]: {s: {"vs_dp_pct": r["fuel_equiv_vs_dp_pct"][s],
                                             "delta_soc": r["metrics"][s]["delta_soc"],
                                             "charge_sustaining": r["metrics"][s]["charge_sustaining"]}
                                         for s in strategies} for r in doc["rows"]}
    return out


def table(res: dict) -> str:
    laws = list(res["laws"])
    cols = [(law, "mpc") for law in laws] + [(laws[0], "ecms")]
    names = {("pi", "mpc"): "MPC, PI price (shipped)", ("time-to-go", "mpc"): "MPC, time-to-go price"}
    head = [names.get(c, "A-ECMS" if c[1] == "ecms" else f"MPC, {c[0]}") for c in cols]
    lines = ["| cycle | " + " | ".join(f"{h} | ΔSOC" for h in head) + " |",
             "|---|" + "---:|---:|" * len(cols)]
    vals: dict = {c: [] for c in cols}
    for cyc in res["cycles"]:
        cells = []
        for law, s in cols:
            r = res["laws"][law][cyc][s]
            vals[(law, s)].append(r["vs_dp_pct"])
            star = "" if r["charge_sustaining"] else " \\*"
            cells.append(f"{r['vs_dp_pct']:.3f} | {r['delta_soc']:+.4f}{star}")
        lines.append(f"| {cyc} | " + " | ".join(cells) + " |")
    lines.append("| mean | " + " | ".join(f"**{sum(v) / len(v):.3f}** | " for v in vals.values()) + " |")
    lines.append("| worst | " + " | ".join(f"{max(v):.3f} | " for v in vals.values()) + " |")
    return "\n".join(lines)


def main() -> int:
    from emtmpc.resources import shipped_names

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default="")
    ap.add_argument("--laws", default=",".join(LAWS))
    ap.add_argument("--soc0", type=float, default=None)
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--memo-in", nargs="*", type=Path, default=[],
                    help="the time-to-go tuning's coarse terms (benchmarks/price_law_study.py --fill)")
    a = ap.parse_args()
    if a.memo_in:
        from emtmpc.calibration.price import preload
        from emtmpc.config import load_vehicle
        from emtmpc.control.ecms import load_ecms_config

        for f in a.memo_in:
            preload(load_vehicle(), load_ecms_config(), json.loads(f.read_text()))
    cycles = a.cycles.split(",") if a.cycles else shipped_names("cycles")
    laws = a.laws.split(",")
    bad = [law for law in laws if law not in LAWS]
    if bad:
        print(f"--laws: unknown {bad}; known: {', '.join(LAWS)}", file=sys.stderr)
        return 2
    from emtmpc.entry import progress_line

    res = run(cycles, laws, a.soc0, progress=progress_line())
    if a.out is not None:
        from emtmpc.io import write_atomic

        write_atomic(a.out, json.dumps(res, indent=1) + "\n")
    print(table(res))
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "price_crossval")
