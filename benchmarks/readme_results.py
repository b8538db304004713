"""The README's results tables: measured by this script, rendered from its JSON, checked by a test.

    python benchmarks/readme_results.py --run        # measure (minutes): docs/results/readme.json
    python benchmarks/readme_results.py --render     # print the markdown tables
    python benchmarks/readme_results.py --update     # rewrite the README block from the JSON

The README holds the rendered tables between ``<!-- results:begin -->`` and
``<!-- results:end -->``; ``tests/test_readme.py`` renders the committed JSON again and fails
when the README's block differs, so the README cannot go stale.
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
DATA = ROOT / "docs" / "results" / "readme.json"
README = ROOT / "README.md"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
COMPARE = ("dp", "mpc", "mpc-oracle", "ecms", "rule", "rule-paper")


def run() -> dict:
    from emtmpc.cli.crossval import crossval
    from emtmpc.control import is_available
    from emtmpc.entry import progress_line
    from emtmpc.resources import shipped_names
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    doc: dict = {"compare": {}, "crossval": {}}
    t0 = time.perf_counter()
    for objective in OBJECTIVES:
        base = RunSpec(cycle="reference", objective=objective)    # type: ignore[arg-type]
        ctx = build_context(base)
        rows = {}
        for s in COMPARE:
            if is_available(s)[0]:
                print(f"compare {objective} {s}", file=sys.stderr, flush=True)
                m = simulate(base.replace(strategy=s), ctx=ctx).metrics
                rows[s] = {k: m.get(k) for k in ("fuel_l", "fuel_g", "delta_soc", "fuel_equiv_g",
                                                  "charge_sustaining", "cost_v", "shortfall_energy_kwh",
                                                  "controller_errors")}
        doc["compare"][objective] = rows
        print(f"crossval {objective}", file=sys.stderr, flush=True)
        cv = crossval(CROSSVAL_CYCLES[objective](shipped_names), objective,
                      progress=progress_line("  "))
        doc["crossval"][objective] = {"strategies": cv["strategies"], "targets": cv["targets"],
                                      "rows": [{"cycle": r["cycle"], "vs_dp": r["fuel_equiv_vs_dp_pct"],
                                                "cost_v_vs_dp": r["cost_v_vs_dp_pct"]} for r in cv["rows"]]}
    doc["elapsed_s"] = round(time.perf_counter() - t0, 1)
    return doc


def _pct(x) -> str:
    from emtmpc.report import fmt_number

    return "—" if x is None else fmt_number(x, "+.2f") + " %"


#: the cycles of each leave-one-out table: under ``fuel`` (the standard benchmark, where the
#: issue's targets are set) every shipped cycle; under ``paper`` the four original ones (the DP
#: of the other six under V costs another half hour; ``emt crossval --objective paper`` runs all)
CROSSVAL_CYCLES = {"fuel": lambda shipped: shipped("cycles"),
                   "paper": lambda shipped: ["reference", "hwfet_tracked", "udds_tracked", "us06_tracked"]}

#: the objectives in the CLI's order: its default (RunSpec().objective, "paper") first
OBJECTIVES = {"paper": "the paper's V of eq (16), eq (15) weights; the CLI's default",
              "fuel": "fuel only, charge-sustaining (the standard benchmark)"}


def _md(cell: str) -> str:
    return cell.replace("*", "\\*")


def render(doc: dict) -> str:
    """The tables as `emt compare` and `emt crossval` print them: the CLI's strategy names in the
    CLI's order, the CLI's columns (comparison_table, the objective's own measure first)."""
    from emtmpc.cli.compare import DEFAULT_STRATEGIES
    from emtmpc.report import comparison_table, dp_gaps

    out: list[str] = []
    for objective, title in OBJECTIVES.items():
        saved = doc["compare"].get(objective, {})
        if not saved:
            continue
        rows = {s: saved[s] for s in DEFAULT_STRATEGIES if s in saved}
        table = {"options": {"objective": objective}, "strategies": rows, **dp_gaps(rows)}
        headers, cells, _ = comparison_table(table, wide=False)
        out.append(f"**`emt compare --objective {objective}`, reference cycle (1486 s): {title}.**")
        out.append("")
        out.append("| " + " | ".join(headers) + " |")
        out.append("|---|" + "---:|" * (len(headers) - 1))
        for row in cells:
            out.append("| " + " | ".join(_md(c) for c in row) + " |")
        out.append("")
    for objective in OBJECTIVES:
        cv = doc["crossval"].get(objective)
        if not cv:
            continue
        strategies = [s for s in cv["strategies"] if s != "dp"]
        paper = objective == "paper"
        what = ("V-cost against the DP (SOC-corrected fuel against the DP beside it)" if paper
                else "SOC-corrected fuel against the DP")
        out.append(f"**`emt crossval --objective {objective}`: {what}; each causal strategy trained "
                   f"or tuned on the other shipped cycles (the cycle under test left out by content).**")
        out.append("")
        out.append("| cycle | " + " | ".join(strategies) + " |")
        out.append("|---|" + "---:|" * len(strategies))
        for r in cv["rows"]:
            if paper:
                cells = [f"{_pct(r['cost_v_vs_dp'].get(s))} ({_pct(r['vs_dp'].get(s))})" for s in strategies]
            else:
                cells = [_pct(r["vs_dp"].get(s)) for s in strategies]
            out.append(f"| {r['cycle']} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


def readme_block(text: str) -> str:
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{README}: markers {BEGIN} / {END} not found")
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n") + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", action="store_true")
    g.add_argument("--render", action="store_true")
    g.add_argument("--update", action="store_true")
    args = ap.parse_args(argv)
    from emtmpc.io import write_atomic

    if args.run:
        doc = run()
        write_atomic(DATA, json.dumps(doc, indent=1, sort_keys=True) + "\n")
        print(f"wrote {DATA} ({doc['elapsed_s']} s)")
        return 0
    doc = json.loads(DATA.read_text())
    if args.render:
        print(render(doc), end="")
        return 0
    text = README.read_text()
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    write_atomic(README, f"{head}{BEGIN}\n{render(doc)}{END}{tail}")
    print(f"updated {README}")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "readme_results")
