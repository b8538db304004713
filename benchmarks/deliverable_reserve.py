"""What the deliverable engine reserve (``objective.engine_reserve = "deliverable"``) changes:
docs/model.md §8. The paper's DP (mode multi) and the two rules on the reference cycle, with
J2's P_emax the full-load curve (the paper) or capped by what machine A can react.

    python benchmarks/deliverable_reserve.py [--cycle reference]

Quasi-static plant, true SOC. Progress on stderr.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    import numpy as np

    from dp_offline import DPSettings, run
    from emtmpc.context import make_context
    from emtmpc.control.replay import DPReplay
    from emtmpc.control.rule import make_rule, make_rule_paper
    from emtmpc.model import EMTModel
    from emtmpc.objectives import comprehensive, normalised_from_point
    from emtmpc.sim.loop import run_on_context
    from emtmpc.units import rad_s_to_rpm

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", default="reference")
    args = ap.parse_args()
    base = make_context(args.cycle)
    cfg_d = base.vehicle_cfg.model_copy(update={"objective": base.vehicle_cfg.objective.model_copy(
        update={"engine_reserve": "deliverable"})})
    ctxs = {"full_load": base,
            "deliverable": replace(base, vehicle_cfg=cfg_d, model=EMTModel.from_config(cfg_d))}
    low = base.stages.pattern == 0
    print("| objective P_emax | strategy | fuel L | V own | V full-load | V deliverable | J2bar low | "
          "rpm low | rpm all |")
    for obj_name, ctx in ctxs.items():
        strategies = {"dp-paper": lambda c=ctx: DPReplay(run(c, DPSettings(mode="multi"))),
                      "rule": lambda c=ctx: make_rule(c), "rule-paper": lambda c=ctx: make_rule_paper(c)}
        for name, build in strategies.items():
            print(f"{obj_name} {name} ...", file=sys.stderr, flush=True)
            res = run_on_context(ctx, build(), name=name)
            tr = res.trace
            v_under = {}
            for other, octx in ctxs.items():     # the same trajectory under both objectives
                op = octx.model.evaluate(tr.v, base.stages.force, tr.p_c, tr.soc, tr.w_e, tr.t_e, res.dt)
                jn = normalised_from_point(op, tr.soc, base.vehicle_cfg.objective, res.soc0, res.dt)
                v_under[other] = float(np.sum(comprehensive(jn, base.weights)) * res.dt)
            n = rad_s_to_rpm(tr.w_e)
            print(f"| {obj_name} | {name} | {res.metrics['fuel_l']:.2f} | {res.metrics['cost_v']:.2f} | "
                  f"{v_under['full_load']:.2f} | {v_under['deliverable']:.2f} | "
                  f"{tr.jn[low, 1].mean():.3f} | {n[low].mean():.0f} | {n.mean():.0f} |", flush=True)


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "deliverable_reserve")
