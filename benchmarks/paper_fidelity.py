"""Figures of docs/dp.md "Against the paper": the DP (both objectives) against the paper's
rule (`rule-paper`), the tuned rule (`rule`) and adaptive ECMS on the four shipped cycles, in
raw fuel, dSOC and SOC-corrected fuel (emtmpc.calibration.accounting), with the lossless floor.

    python benchmarks/paper_fidelity.py [--cycles reference,...] [--json docs/paper_fidelity.json]

Quasi-static plant, true SOC (the DP's own conditions). The ECMS of each cycle is tuned on the
other three (never the cycle under test). Progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CYCLES = ("reference", "hwfet_tracked", "udds_tracked", "us06_tracked")


def _loop_compatible(ctrl):
    """The closed loop of today checks commands against emtmpc.control.base.Command; the ECMS
    returns emtmpc.messages.Command (the node split's). Convert where the two still differ."""
    from emtmpc.control import base
    from emtmpc.messages import Command as MsgCommand

    if base.Command is MsgCommand:
        return ctrl
    step = ctrl.step

    def adapted(obs, preview):
        c = step(obs, preview)
        return base.Command(w_e=c.w_e, t_e=c.t_e, source=c.source)

    ctrl.step = adapted
    return ctrl


def measure(cycle: str) -> dict:
    import numpy as np

    from dp_offline import DPSettings, run
    from emtmpc.calibration import accounting, prepare, setup_from_context
    from emtmpc.context import make_context
    from emtmpc.control.ecms import ECMSOptions, make_ecms
    from emtmpc.control.replay import DPReplay
    from emtmpc.control.rule import make_rule, make_rule_paper
    from emtmpc.sim.loop import run_on_context
    from emtmpc.units import fuel_g_to_l, rad_s_to_rpm

    ctx = make_context(cycle)
    value = accounting.charge_value(ctx)
    floor = accounting.lossless_floor_g(ctx)
    dens = ctx.vehicle_cfg.objective.diesel_density_kg_l
    train = [c for c in CYCLES if c != cycle]
    from emtmpc.control.rule import load_rule_config

    setup = setup_from_context(ctx, load_rule_config())
    ecms_opts = ECMSOptions(train=tuple(train))
    strategies = {
        "dp-fuel": lambda: DPReplay(run(ctx, DPSettings(mode="fuel"))),
        "dp-paper": lambda: DPReplay(run(ctx, DPSettings(mode="multi"))),
        "ecms": lambda: _loop_compatible(make_ecms(prepare(setup, ecms_opts.needs(setup), ctx, strategy="ecms"),
                                                   ecms_opts)),
        "rule": lambda: make_rule(ctx),
        "rule-paper": lambda: make_rule_paper(ctx),
    }
    out: dict = {"cycle": cycle, "lossless_floor_g": floor, "lossless_floor_l": float(fuel_g_to_l(floor, dens)),
                 "charge_value_g_per_soc": value.g_per_soc, "charge_value_g_per_kwh": value.g_per_kwh,
                 "best_bsfc_g_per_kwh": accounting.best_bsfc_g_per_kwh(ctx.model.engine),
                 "ecms_trained_on": train, "strategies": {}}
    for name, build in strategies.items():
        t0 = time.perf_counter()
        ctrl = build()
        res = run_on_context(ctx, ctrl, name=name)
        m = res.metrics
        acc = accounting.corrected(m["fuel_g"], res.soc0, m["soc_final"], value)
        n_e = rad_s_to_rpm(res.trace.w_e)
        load = res.trace.t_e / ctx.model.engine.t_max(res.trace.w_e)
        out["strategies"][name] = {
            **acc, "fuel_l": m["fuel_l"], "soc_final": m["soc_final"], "cost_v": m["cost_v"],
            "fuel_equiv_l": float(fuel_g_to_l(acc["fuel_equiv_g"], dens)),
            "engine_rpm_mean": float(np.mean(n_e)), "engine_rpm_p10_p90": [float(np.percentile(n_e, 10)),
                                                                           float(np.percentile(n_e, 90))],
            "engine_load_mean": float(np.mean(load)), "stages_in_band": int(np.sum((n_e > 2699) & (n_e < 4201))),
            "stages_below_band": int(np.sum(n_e < 2699)), "projections": m["constraint_violations"]["projections"],
            "controller_errors": m["controller_errors"], "params": m.get("controller"),
        }
        print(f"  {cycle} {name}: {m['fuel_l']:.2f} L, SOC {m['soc_final']:.4f}, corrected "
              f"{acc['fuel_equiv_g']:.0f} g ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
    dp = out["strategies"]["dp-fuel"]["fuel_equiv_g"]
    for s in out["strategies"].values():
        s["vs_dp_fuel_corrected"] = s["fuel_equiv_g"] / dp - 1.0
        s["vs_floor_corrected"] = s["fuel_equiv_g"] / floor - 1.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default=",".join(CYCLES))
    ap.add_argument("--json", default=str(ROOT / "docs" / "paper_fidelity.json"))
    args = ap.parse_args()
    from emtmpc.io import write_atomic

    results = []
    for cycle in args.cycles.split(","):
        print(f"{cycle} ...", file=sys.stderr, flush=True)
        results.append(measure(cycle))
    write_atomic(args.json, json.dumps({"quasi_static_plant": True, "estimator": "truth",
                                        "results": results}, indent=1) + "\n")
    for r in results:
        print(f"\n{r['cycle']}: floor {r['lossless_floor_l']:.2f} L, charge value "
              f"{r['charge_value_g_per_kwh']:.1f} g/kWh")
        print("| strategy | fuel L | dSOC | corrected g | vs DP-fuel | vs floor | V-cost | rpm mean |")
        for name, s in r["strategies"].items():
            print(f"| {name} | {s['fuel_l']:.2f} | {s['delta_soc']:+.4f} | {s['fuel_equiv_g']:.0f} | "
                  f"{100 * s['vs_dp_fuel_corrected']:+.1f} % | {100 * s['vs_floor_corrected']:+.1f} % | "
                  f"{s['cost_v']:.2f} | {s['engine_rpm_mean']:.0f} |")


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "paper_fidelity")
