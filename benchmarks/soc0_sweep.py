"""Initial SOC is not special (issue 19, item 5): the causal MPC and A-ECMS at several SOC_0.

    python benchmarks/soc0_sweep.py                  # every shipped cycle at SOC_0 0.4, 0.5, 0.6
    python benchmarks/soc0_sweep.py --cycles a,b --pool a,b --soc0 0.4,0.6 --out-dir DIR

For each SOC_0 and each test cycle this runs, under ``--objective fuel``, exactly what
``emt crossval`` runs for those strategies (:func:`emtmpc.cli.crossval.crossval` with
``soc0``): the fuel DP on the test cycle (the lower bound), the causal MPC (predicted preview,
its cost-to-go trained on the DPs of the other cycles of the pool) and A-ECMS (tuned on the
other cycles), the training cycles chosen by content hash. Every part of a run is at that
SOC_0 (:func:`emtmpc.sim.build.build_context`): the DP's final window SOC_0 ± 0.01, the
marginal value of charge at SOC_0 (the SOC correction), the MPC's reference and the training
DPs of its cost-to-go, A-ECMS's tuning rollouts and its SOC reference. A run is
charge-sustaining when it ends within SOC_0 ± 0.01 of its own SOC_0.

Writes ``soc0.json`` (every figure) and ``soc0.md`` (the table) into ``--out-dir``
(default docs/results), the JSON after every SOC_0 so an interrupted sweep keeps what it did.
Cost: one DP per (cycle, SOC_0) for the test runs and the training (memoised per process),
the A-ECMS search per (test cycle, SOC_0); tens of minutes for the shipped cycles.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

STRATEGIES = ("dp", "mpc", "ecms")
LABELS = {"mpc": "causal MPC", "ecms": "A-ECMS"}
PER_RUN = ("fuel_g", "fuel_equiv_g", "soc_final", "delta_soc", "charge_sustaining")


def sweep(cycles: list[str], soc0s: list[float], pool: list[str] | None, out_dir: Path,
          progress=None) -> dict:
    from emtmpc.cli.crossval import crossval
    from emtmpc.io import write_atomic

    doc: dict = {"analysis": "causal MPC and A-ECMS at several SOC_0, leave-one-out training "
                             "(by content hash) as emt crossval does; objective fuel; "
                             "charge-sustaining and the SOC correction relative to each run's SOC_0",
                 "objective": "fuel", "soc0_values": soc0s, "cycles": cycles, "rows": [],
                 "elapsed_s": 0.0}
    t0 = time.perf_counter()
    for soc0 in soc0s:
        cv = crossval(cycles, "fuel", progress=progress, soc0=soc0, strategies=STRATEGIES, pool=pool)
        doc["training_pool"] = cv["training_pool"]
        for r in cv["rows"]:
            row = {"cycle": r["cycle"], "cycle_sha256": r["cycle_sha256"], "soc0": r["soc0"],
                   "n_stages": r["n_stages"], "trained_on": [t["cycle"] for t in r["trained_on"]],
                   "dp_fuel_equiv_g": r["metrics"]["dp"]["fuel_equiv_g"]}
            for s in ("dp", "mpc", "ecms"):
                m = r["metrics"][s]
                row[s] = {k: m.get(k) for k in PER_RUN}
                row[s]["fuel_equiv_vs_dp_pct"] = r["fuel_equiv_vs_dp_pct"][s]
            doc["rows"].append(row)
        doc["summary"] = summary(doc["rows"])
        doc["elapsed_s"] = round(time.perf_counter() - t0, 1)
        out_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(out_dir / "soc0.json", json.dumps(doc, indent=1))
        write_atomic(out_dir / "soc0.md", render(doc))
    return doc


def summary(rows: list[dict]) -> dict:
    """Per SOC_0 and overall: mean and worst gap to the DP, charge-sustaining counts, cycles
    where the MPC is below A-ECMS."""
    out: dict = {}
    groups = {f"{s:g}": [r for r in rows if r["soc0"] == s] for s in sorted({r["soc0"] for r in rows})}
    groups["all"] = rows
    for key, rs in groups.items():
        g: dict = {"n_runs": len(rs)}
        for s in ("mpc", "ecms"):
            xs = [r[s]["fuel_equiv_vs_dp_pct"] for r in rs]
            g[s] = {"mean_vs_dp_pct": sum(xs) / len(xs), "worst_vs_dp_pct": max(xs),
                    "charge_sustaining": sum(bool(r[s]["charge_sustaining"]) for r in rs)}
        g["mpc_below_ecms"] = sum(r["mpc"]["fuel_equiv_vs_dp_pct"] < r["ecms"]["fuel_equiv_vs_dp_pct"]
                                  for r in rs)
        out[key] = g
    return out


def render(doc: dict) -> str:
    lines = ["# Initial SOC is not special: the causal MPC and A-ECMS at SOC_0 "
             + ", ".join(f"{s:g}" for s in doc["soc0_values"]), "",
             "Written by `benchmarks/soc0_sweep.py` (objective fuel; leave-one-out training by content "
             "hash, as `emt crossval`). SOC-corrected fuel above the fuel DP on the same cycle at the "
             "same SOC_0, in %; ΔSOC = SOC_final − SOC_0; `*` = not charge-sustaining "
             "(|ΔSOC| > 0.01).", "",
             "| cycle | stages | SOC_0 | DP g | causal MPC | ΔSOC | A-ECMS | ΔSOC |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        cells = []
        for s in ("mpc", "ecms"):
            star = "" if r[s]["charge_sustaining"] else " *"
            cells += [f"{r[s]['fuel_equiv_vs_dp_pct']:+.2f} %{star}", f"{r[s]['delta_soc']:+.4f}"]
        name = Path(r["cycle"]).stem if r["cycle"].endswith(".csv") else r["cycle"]
        lines.append(f"| `{name}` | {r['n_stages']} | {r['soc0']:g} | {r['dp_fuel_equiv_g']:.0f} | "
                     + " | ".join(cells) + " |")
    lines += ["", "| SOC_0 | runs | MPC mean / worst | MPC charge-sustaining | A-ECMS mean / worst | "
              "A-ECMS charge-sustaining | MPC below A-ECMS |", "|---|---:|---:|---:|---:|---:|---:|"]
    for key, g in doc.get("summary", {}).items():
        m, e = g["mpc"], g["ecms"]
        lines.append(f"| {key} | {g['n_runs']} | {m['mean_vs_dp_pct']:+.2f} / {m['worst_vs_dp_pct']:+.2f} % | "
                     f"{m['charge_sustaining']}/{g['n_runs']} | {e['mean_vs_dp_pct']:+.2f} / "
                     f"{e['worst_vs_dp_pct']:+.2f} % | {e['charge_sustaining']}/{g['n_runs']} | "
                     f"{g['mpc_below_ecms']}/{g['n_runs']} |")
    lines += ["", f"Sweep time {doc['elapsed_s']:.0f} s."]
    return "\n".join(lines) + "\n"


def _names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise SystemExit(f"give a comma-separated list, got {text!r}")
    return names


def main() -> None:
    from emtmpc.errors import EmtError
    from emtmpc.resources import resolve, shipped_names
    from emtmpc.sim.spec import spec_from_dict

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", help="comma-separated test cycles (default: every shipped cycle)")
    ap.add_argument("--pool", help="comma-separated training pool (default: every shipped cycle)")
    ap.add_argument("--soc0", default="0.4,0.5,0.6", help="comma-separated SOC_0 values")
    ap.add_argument("--out-dir", type=Path, default=ROOT / "docs" / "results")
    args = ap.parse_args()
    from emtmpc.entry import progress_line

    try:
        cycles = _names(args.cycles) or shipped_names("cycles")
        pool = _names(args.pool)
        for n in [*cycles, *(pool or [])]:
            resolve("cycles", n)
        try:
            soc0s = [float(x) for x in _names(args.soc0) or []]
        except ValueError:
            raise SystemExit(f"--soc0 {args.soc0!r}: give numbers such as 0.4,0.5,0.6") from None
        for s in soc0s:
            spec_from_dict({"soc0": s}, where="--soc0")          # the SOC window, before any work
        doc = sweep(cycles, soc0s, pool, args.out_dir,
                    progress=progress_line("soc0_sweep: "))
    except EmtError as exc:
        print(f"soc0_sweep: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print(render(doc))


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "soc0_sweep")
