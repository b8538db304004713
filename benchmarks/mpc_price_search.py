"""The measured alternative of the priced terminal (docs/mpc.md, "The causal MPC after issue
19"): the stationary cost-to-go's OWN level plus a PI law tuned with closed-loop MPC runs, by
A-ECMS's criterion, instead of A-ECMS's price.

    python benchmarks/mpc_price_search.py --cycle hwfet_tracked    # tune on the other three, run on it

For the test cycle the PI's s0 offset, kp, ki are searched on the other shipped cycles (each
candidate one closed-loop MPC run per training cycle, each run's shape fitted without that
training cycle: nested leave-one-out), then the MPC runs on the test cycle with the best; A-ECMS
beside it. Not shipped: it measured 0.02-0.07 points behind the shipped priced terminal.
Tens of minutes per fold on a loaded 2-core machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:     # the package is imported where used, under the entry's interrupt handlers
    from emtmpc.control.ecms import ECMSConfig, ECMSParams

#: candidates: kp = 0 is the shape's own level; A-ECMS's 25-50; ki from none to A-ECMS's 0.02
KP_VALUES = (0.0, 10.0, 25.0, 50.0)
KI_VALUES = (0.0, 0.005, 0.02)
S0_VALUES = (0.0,)


def rollout_mpc(spec, ctx, cfg, terminal) -> tuple[float, float]:
    """Fuel [g] and final SOC of the causal MPC with ``terminal`` on ``spec``'s cycle (a
    training cycle) in the closed loop of ``emt crossval``: quasi-static plant, true SOC,
    predicted preview."""
    from emtmpc.control.mpc.controller import MPCController
    from emtmpc.control.rule import RuleController
    from emtmpc.sim.build import build_setup
    from emtmpc.sim.loop import simulate

    setup = build_setup(spec, ctx, oracle=False)
    ctrl = MPCController(setup, cfg, terminal, fallback=RuleController(setup.model, setup.rule_cfg),
                         objective="fuel")
    m = simulate(spec, ctx=ctx, strategy=ctrl).metrics
    return float(m["fuel_g"]), float(m["soc_final"])


def search_price(train: list[str], cfg, shape, vehicle="heavy_tracked", ecms_cfg: ECMSConfig | None = None,
                 progress=None, kp_values=KP_VALUES, ki_values=KI_VALUES,
                 s0_values=S0_VALUES) -> tuple[ECMSParams, dict]:
    """The priced terminal's PI law tuned on the ``train`` cycles by A-ECMS's criterion
    (:func:`emtmpc.control.ecms._search`: the mean over the training cycles of
    ``fuel_equiv_g / lossless_floor_g`` + ``sustain_penalty_per_soc * max(|dSOC| -
    sustain_window, 0)``, penalty and window from the ECMS config) over the candidates
    ``s0_values`` x ``kp_values`` x ``ki_values`` (the offset on the shape's level and the
    gains; MPC config ``cfg``), each candidate a whole closed-loop MPC
    run per training cycle, its shape (if ``shape`` is not None) fitted on the other training
    cycles. Returns the best (the lowest score; ties: the smallest parameters) and every
    score."""
    from emtmpc.calibration import accounting
    from emtmpc.calibration.costtogo import causal_terminal_for
    from emtmpc.context import make_context
    from emtmpc.control.ecms import ECMSParams, load_ecms_config
    from emtmpc.control.mpc.price import PricedTerminal
    from emtmpc.objectives import j1_max
    from emtmpc.sim.build import base_setup, build_context
    from emtmpc.sim.spec import RunSpec

    ecms_cfg = ecms_cfg or load_ecms_config()
    items = []
    for name in train:
        spec = RunSpec(cycle=name, objective="fuel", strategy="mpc", horizon=cfg.horizon)
        ctx = build_context(spec) if isinstance(vehicle, str) else make_context(name, vehicle=vehicle)
        # the shape of each training run is fitted without that cycle (nested leave-one-out,
        # as emt crossval fits it without the test cycle): tuned in-sample, the price would
        # learn to trust a shape that already knows the cycle
        rest = [t for t in train if t != name]
        shp = (causal_terminal_for(base_setup(spec, ctx), train=rest, test_stages=ctx.stages,
                                   fit_exclude_end_s=cfg.fit_exclude_end_s) if rest and shape is not None
               else shape)
        items.append((spec, ctx, shp, accounting.charge_value(ctx).g_per_soc, accounting.lossless_floor_g(ctx)))
    scores: dict = {}
    for s0 in s0_values:
        for kp in kp_values:
            for ki in ki_values:
                params = ECMSParams(float(s0), float(kp), float(ki))
                total = 0.0
                for spec, ctx, shp, lam, floor in items:
                    term = PricedTerminal(shp, params, ctx.model, j1_max(ctx.vehicle_cfg.objective),
                                          ecms_cfg=ecms_cfg, level="shape")
                    soc0 = float(ctx.model.battery.soc0)
                    fuel, soc_f = rollout_mpc(spec, ctx, cfg, term)
                    excess = max(abs(soc_f - soc0) - ecms_cfg.sustain_window, 0.0)
                    total += (accounting.fuel_equiv_g(fuel, soc0, soc_f, lam) / floor
                              + ecms_cfg.sustain_penalty_per_soc * excess)
                scores[(float(s0), float(kp), float(ki))] = total / len(items)
                if progress is not None:
                    progress(f"price search {len(scores)}: s0 {s0} kp {kp} ki {ki}: {scores[(s0, kp, ki)]:.6f}")
    best = min(scores, key=lambda k: (scores[k], k))
    return ECMSParams(*best), scores


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", default="hwfet_tracked")
    a = ap.parse_args()
    from emtmpc.calibration.costtogo import causal_terminal_for
    from emtmpc.control.mpc import load_mpc_config
    from emtmpc.control.mpc.price import PricedTerminal
    from emtmpc.objectives import j1_max
    from emtmpc.resources import shipped_names
    from emtmpc.sim.build import base_setup, build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    train = [n for n in shipped_names("cycles") if n != a.cycle]
    base = RunSpec(cycle=a.cycle, objective="fuel")
    ctx = build_context(base)
    shape = causal_terminal_for(base_setup(base, ctx), test_stages=ctx.stages)
    cfg = load_mpc_config()
    from emtmpc.entry import progress_line

    best, _scores = search_price(train, cfg, shape, progress=progress_line())
    term = PricedTerminal(shape, best, ctx.model, j1_max(ctx.vehicle_cfg.objective), level="shape")
    fuel, soc_f = rollout_mpc(base.replace(strategy="mpc"), ctx, cfg, term)
    from emtmpc.calibration import accounting

    lam = accounting.charge_value(ctx).g_per_soc
    dp = simulate(base.replace(strategy="dp"), ctx=ctx).metrics["fuel_equiv_g"]
    ecms = simulate(base.replace(strategy="ecms"), ctx=ctx).metrics["fuel_equiv_g"]
    soc0 = float(ctx.model.battery.soc0)
    mine = accounting.fuel_equiv_g(fuel, soc0, soc_f, lam)
    print(f"{a.cycle}: best {best}; shape-level MPC {100 * (mine - dp) / dp:.3f} % (ΔSOC {soc_f - soc0:+.4f}), "
          f"A-ECMS {100 * (ecms - dp) / dp:.3f} %")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "mpc_price_search")
