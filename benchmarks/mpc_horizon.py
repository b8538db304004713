"""What the horizon adds: the causal MPC's SOC-corrected fuel above the DP against the horizon,
with the predicted and the perfect preview (docs/mpc.md, "What the horizon adds"; the figure
docs/mpc_horizon.png).

    python benchmarks/mpc_horizon.py                      # H = 1, 5, 10, 20, 40; every shipped cycle
    python benchmarks/mpc_horizon.py --cycles reference --horizons 1,20

Objective ``fuel``. The terminal is the shipped causal one (config ``mpc``: the priced
terminal), trained leave-one-out on the shipped cycles other than the one under test exactly as
``emt crossval`` does, and built ONCE per cycle with the shipped configuration: only the horizon
and the preview change between the points, so the curve shows what the horizon itself adds. At
H = 1 the MPC is A-ECMS's structure (one step, exact command over the decision grid, the
price's slope at the present SOC) with the DP shape's curvature. A-ECMS's own figure is drawn
as a line. Writes docs/results/mpc_horizon.json and the PNG; minutes (the DPs and trainings are
cached).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))
DATA = ROOT / "docs" / "results" / "mpc_horizon.json"
PNG = ROOT / "docs" / "mpc_horizon.png"
CYCLES = ("reference", "hwfet_tracked", "udds_tracked", "us06_tracked")


def run(cycles, horizons, progress=print) -> dict:
    from emtmpc.control import make_controller
    from emtmpc.control.mpc import MPCController, load_mpc_config
    from emtmpc.control.rule import RuleController
    from emtmpc.sim.build import build_context, build_setup
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    out: dict = {"horizons": list(horizons), "cycles": {}}
    for cycle in cycles:
        base = RunSpec(cycle=cycle, objective="fuel")       # type: ignore[arg-type]
        ctx = build_context(base)
        dp = simulate(base.replace(strategy="dp"), ctx=ctx).metrics["fuel_equiv_g"]
        ecms = simulate(base.replace(strategy="ecms"), ctx=ctx).metrics
        setup = build_setup(base.replace(strategy="mpc"), ctx, oracle=False)
        shipped = make_controller("mpc", setup, {})
        terminal = shipped.terminal           # trained once, with the shipped configuration
        row: dict = {"ecms": 100.0 * (ecms["fuel_equiv_g"] - dp) / dp, "predicted": {}, "perfect": {}}
        for preview in ("predicted", "perfect"):
            for h in horizons:
                spec = base.replace(strategy="mpc", horizon=h, preview=preview)
                cfg = load_mpc_config(horizon=h)
                ctrl = MPCController(setup, cfg, terminal, name=f"mpc-H{h}",
                                     fallback=RuleController(setup.model, setup.rule_cfg), objective="fuel")
                m = simulate(spec, ctx=ctx, strategy=ctrl).metrics
                gap = 100.0 * (m["fuel_equiv_g"] - dp) / dp
                row[preview][str(h)] = {"vs_dp_pct": gap, "delta_soc": m["delta_soc"],
                                        "charge_sustaining": m["charge_sustaining"]}
                progress(f"{cycle:14s} {preview:9s} H={h:3d} {gap:7.3f} %  ΔSOC {m['delta_soc']:+.4f}")
        out["cycles"][cycle] = row
    return out


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    from emtmpc.io import write_atomic

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hs = doc["horizons"]
    cyc = doc["cycles"]
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, row) in enumerate(cyc.items()):
        c = colors[i % len(colors)]
        for preview, ls in (("predicted", "-"), ("perfect", "--")):
            ax.plot(hs, [row[preview][str(h)]["vs_dp_pct"] for h in hs], ls, marker="o", color=c,
                    label=f"{name}, {preview}")
        ax.axhline(row["ecms"], color=c, lw=0.8, ls=":")
    for preview, ls in (("predicted", "-"), ("perfect", "--")):
        mean = [sum(r[preview][str(h)]["vs_dp_pct"] for r in cyc.values()) / len(cyc) for h in hs]
        ax.plot(hs, mean, ls, color="k", lw=2.2, marker="s", label=f"mean, {preview}")
    ax.axhline(sum(r["ecms"] for r in cyc.values()) / len(cyc), color="k", lw=1.2, ls=":",
               label="A-ECMS (dotted: per cycle)")
    ax.set_xscale("log")
    ax.set_xticks(hs)
    ax.set_xticklabels([str(h) for h in hs])
    ax.set_xlabel("horizon H [steps of 1 s]")
    ax.set_ylabel("SOC-corrected fuel above the DP [%]")
    ax.set_title("Causal MPC (priced terminal, leave-one-out) against the horizon")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    write_atomic(path, lambda fh: fig.savefig(fh, dpi=110, format="png"))
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default=",".join(CYCLES))
    ap.add_argument("--horizons", default="1,5,10,20,40")
    ap.add_argument("--plot-only", action="store_true", help="redraw the PNG from the JSON")
    a = ap.parse_args()
    from emtmpc.io import write_atomic

    if a.plot_only:
        plot(json.loads(DATA.read_text()), PNG)
        return 0
    hs = [int(h) for h in a.horizons.split(",")]
    from emtmpc.entry import progress_line

    doc = run(a.cycles.split(","), hs, progress=progress_line())
    write_atomic(DATA, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    plot(doc, PNG)
    print(f"wrote {DATA} and {PNG}")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "mpc_horizon")
