"""Price laws of charge, leave-one-out, on A-ECMS's own rollout (docs/mpc.md, "A price that
sustains charge by itself").

    python benchmarks/price_law_study.py                          # every shipped cycle
    python benchmarks/price_law_study.py --cycles hwfet_tracked,udds_tracked --json

For every test cycle each law is tuned on the shipped cycles that do not overlap it (by content,
the calibration's rule) by A-ECMS's tuner and criterion, then rolled out on the test cycle with
A-ECMS's minimisation (:func:`emtmpc.calibration.ecms.rollout`: the quasi-static model, the true
SOC; that is the MPC with the priced terminal at H = 1 without the shape):

* ``pi``: A-ECMS's PI law, tuned as A-ECMS is (:func:`emtmpc.calibration.ecms.tune_on`, its cache);
* ``ttg``: the time-to-go law s = s0 + gain (SOC_0 - SOC) / max(tau, tau_min)
  (:func:`emtmpc.calibration.price.search`, the MPC config's gain grids);
* ``balance``: the shipped charge-balance law (:func:`emtmpc.calibration.price.tune_balance_on`,
  its cache: the artifacts the MPC's leave-one-out tuned).

The figure is the SOC-corrected fuel above the fuel DP's (the DP replayed in closed loop, as
``emt crossval`` does), in %, with ΔSOC. The rollouts of a cycle are shared by the folds (one
process; ``--fill CYCLE`` computes one cycle's coarse terms, so that they can be computed in
parallel and handed over with ``--memo-in``). Minutes on a quiet 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOC0_OTHER = (0.4, 0.6)
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))


def fill(cycle: str) -> list[list]:
    """The coarse search's criterion terms of one cycle, for every (s0, gain, tau_min) of the
    grid: what every fold that trains on the cycle needs first (run one process per cycle, in
    parallel; ``--memo-in`` hands them to :func:`run`)."""
    from emtmpc.calibration import price as price_cal
    from emtmpc.context import make_context
    from emtmpc.control.ecms import load_ecms_config
    from emtmpc.control.mpc import load_mpc_config
    from emtmpc.control.mpc.price import TimeToGoParams, cap_grid, stored_cap

    ecfg, mcfg = load_ecms_config(), load_mpc_config()
    item = price_cal.cycle_item(make_context(cycle))
    memo: price_cal.Memo = {}
    for g in mcfg.price_gain_values:
        for t in mcfg.price_tau_min_values:
            for c in cap_grid(mcfg.price_gain_cap_values):
                for s0 in price_cal.coarse_s0(ecfg):
                    law = TimeToGoParams(round(float(s0), 9), float(g), float(t),
                                         float(mcfg.price_tau_default_s), c)
                    price_cal.cycle_term(item, law, ecfg, memo)
    return [[h, s0, g, t, stored_cap(c), v] for (h, s0, g, t, c), v in memo.items()]


def run(cycles: list[str], progress=print, memo_in: list[Path] | None = None) -> dict:
    from emtmpc.calibration import accounting
    from emtmpc.calibration import ecms as ecms_cal
    from emtmpc.calibration import price as price_cal
    from emtmpc.calibration.artifact import overlaps
    from emtmpc.context import make_context
    from emtmpc.control.ecms import ECMSController, ECMSParams, load_ecms_config
    from emtmpc.control.mpc import load_mpc_config
    from emtmpc.control.mpc.price import BalanceECMS, BalanceParams, TimeToGoECMS, cap_of
    from emtmpc.resources import shipped_names
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    ecfg, mcfg = load_ecms_config(), load_mpc_config()
    pool = {n: make_context(n) for n in shipped_names("cycles")}
    memo: price_cal.Memo = {}
    for f in memo_in or []:
        for h, s0, g, t, c, v in json.loads(Path(f).read_text()):
            memo[(h, s0, g, t, cap_of(c))] = v
    out: dict = {}
    for name in cycles:
        ctx = pool[name] if name in pool else make_context(name)
        train = [c for n, c in pool.items() if not overlaps(c.stages, ctx.stages)]
        dp = simulate(RunSpec(cycle=name, objective="fuel", strategy="dp"), ctx=ctx).metrics["fuel_equiv_g"]
        lam = accounting.charge_value(ctx).g_per_soc
        soc0 = float(ctx.model.battery.soc0)
        pi = ecms_cal.params_of(ecms_cal.tune_on(train, ecfg))
        ttg = price_cal.params_of(price_cal.tune_on(train, ecfg, mcfg.price_gain_values,
                                                    mcfg.price_tau_min_values, mcfg.price_tau_default_s,
                                                    caps=mcfg.price_gain_cap_values, memo=memo))
        bal = BalanceParams.from_data(price_cal.tune_balance_on(
            train, ecfg, mcfg.price_balance_gain_values, mcfg.price_tau_min_values, mcfg.price_tau_default_s,
            caps=mcfg.price_balance_cap_values, offset_max=mcfg.price_offset_max,
            prior_s=mcfg.price_balance_prior_s).data)
        bal_params = {"offset": bal.offset, "gain": bal.gain, "tau_min_s": bal.tau_min_s, "gain_cap": bal.gain_cap,
                      "prior_s": bal.prior_s}
        row: dict = {"dp_fuel_equiv_g": dp, "trained_on": [c.cycle.name for c in train]}
        for label, ctrl in (("pi", ECMSController(ctx.model, ecfg, ECMSParams(pi.s0, pi.kp, pi.ki))),
                            ("ttg", TimeToGoECMS(ctx.model, ecfg, ttg, n_stages=ctx.stages.n)),
                            ("balance", BalanceECMS(ctx.model, ecfg, bal, n_stages=ctx.stages.n))):
            fuel, soc_f = ecms_cal.rollout(ctrl, ctx.stages, soc0)
            fe = accounting.fuel_equiv_g(fuel, soc0, soc_f, lam)
            row[label] = {"vs_dp_pct": 100.0 * (fe - dp) / dp, "delta_soc": soc_f - soc0,
                          "params": {"pi": ctrl.params.__dict__, "ttg": ttg.__dict__, "balance": bal_params}[label]}
            # charge sustaining from another SOC_0 (the same tuned law; ΔSOC only: the DP's
            # gap there would need the DPs at that SOC_0)
            for other in SOC0_OTHER:
                _, soc_o = ecms_cal.rollout(ctrl, ctx.stages, other)
                row[label][f"delta_soc_at_{other}"] = soc_o - other
        out[name] = row
        progress(f"{name:24s} pi {row['pi']['vs_dp_pct']:.3f} % ({row['pi']['delta_soc']:+.4f})  "
                 f"ttg {row['ttg']['vs_dp_pct']:.3f} % ({row['ttg']['delta_soc']:+.4f})  "
                 f"balance {row['balance']['vs_dp_pct']:.3f} % ({row['balance']['delta_soc']:+.4f}) {bal_params}")
    return out


def main() -> int:
    from emtmpc.resources import shipped_names

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default="")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--fill", default="", help="only compute one cycle's coarse terms (JSON on stdout)")
    ap.add_argument("--memo-in", nargs="*", type=Path, default=[], help="coarse terms from --fill runs")
    a = ap.parse_args()
    if a.fill:
        print(json.dumps(fill(a.fill)))
        return 0
    cycles = a.cycles.split(",") if a.cycles else shipped_names("cycles")
    from emtmpc.entry import progress_line

    res = run(cycles, progress=progress_line(), memo_in=a.memo_in)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print("| cycle | A-ECMS (PI) | ΔSOC | ΔSOC from 0.4 / 0.6 | time-to-go law | ΔSOC | ΔSOC from 0.4 / 0.6 "
          "| charge-balance law | ΔSOC | ΔSOC from 0.4 / 0.6 |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for c, r in res.items():
        cells = []
        for k in ("pi", "ttg", "balance"):
            o = " / ".join(f"{r[k][f'delta_soc_at_{x}']:+.4f}" for x in SOC0_OTHER)
            cells.append(f"{r[k]['vs_dp_pct']:.3f} | {r[k]['delta_soc']:+.4f} | {o}")
        print(f"| {c} | " + " | ".join(cells) + " |")
    for k in ("pi", "ttg", "balance"):
        v = [r[k]["vs_dp_pct"] for r in res.values()]
        print(f"{k}: mean {sum(v) / len(v):.3f} %, worst {max(v):.3f} %")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "price_law_study")
