"""`emt crossval`: leave-one-cycle-out cross-validation of the causal SOC cost-to-go.

For every test cycle the causal terminal cost is trained on the DP value functions of the other
shipped cycles only (what the default MPC does), and DP, causal MPC (predicted preview), oracle
MPC (V* of the test cycle, perfect preview) and the rule-based strategy run on the test cycle.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from emtmpc.cli._common import dumps, echo_json
from emtmpc.errors import ConfigError

STRATEGIES = ("dp", "mpc", "mpc-oracle", "rule")


def _pct(a: float, b: float) -> float:
    return 100.0 * (a - b) / abs(b)


def crossval(cycles: list[str], progress=None) -> dict[str, Any]:
    from emtmpc.cli.compare import _run_one
    from emtmpc.control.mpc import causal_terminal_for, make_causal_mpc
    from emtmpc.resources import shipped_names
    from emtmpc.sim.context import make_context
    from emtmpc.sim.loop import simulate

    shipped = shipped_names("cycles")
    rows = []
    for name in cycles:
        ctx = make_context(name)
        term = causal_terminal_for(ctx)        # trained on the shipped cycles other than this one
        res = {}
        for s in STRATEGIES:
            if progress:
                progress(f"{s} on {name}")
            r = _run_one(s, ctx, preview="auto", horizon=20, estimator="truth", plant_options=None,
                         sensor_noise=False, seed=0, progress=None)
            res[s] = r.metrics
        # ablation: the same MPC without a terminal cost
        if progress:
            progress(f"mpc-no-terminal on {name}")
        flat = make_causal_mpc(ctx, {"overrides": {"terminal": "none"}, "name": "mpc-no-terminal"})
        res["mpc-no-terminal"] = simulate(flat, ctx, preview="predicted", horizon=20).metrics
        dp = res["dp"]
        rows.append({
            "cycle": name, "trained_on": list(term.meta.get("trained_on", [])),
            "test_cycle_in_training": name in term.meta.get("trained_on", []),
            "n_stages": ctx.n,
            "metrics": {s: {k: m[k] for k in ("fuel_g", "fuel_l", "fuel_equiv_g", "soc_final", "cost_v",
                                               "shortfall_energy_kwh", "controller_errors")}
                        for s, m in res.items()},
            "fuel_equiv_vs_dp_pct": {s: _pct(m["fuel_equiv_g"], dp["fuel_equiv_g"]) for s, m in res.items()},
            "cost_v_vs_dp_pct": {s: _pct(m["cost_v"], dp["cost_v"]) for s, m in res.items()},
        })
    return {"analysis": "causal cost-to-go, leave-one-cycle-out", "shipped_cycles": shipped,
            "strategies": [*STRATEGIES, "mpc-no-terminal"], "rows": rows}


def crossval_command(
    cycles: Optional[str] = typer.Option(None, "--cycles", help="Comma-separated test cycles (default: every shipped cycle)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write the JSON to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON on stdout."),
) -> None:
    """Leave-one-cycle-out test of the MPC's causal cost-to-go.

    For each test cycle the cost-to-go is trained on all the other shipped cycles, and DP,
    causal MPC, oracle MPC, rule-based and an MPC without terminal cost run on the test cycle.
    """
    from emtmpc.cli.compare import write_atomic
    from emtmpc.resources import shipped_names

    names = [c.strip() for c in cycles.split(",")] if cycles else shipped_names("cycles")
    if not names or any(not n for n in names):
        raise ConfigError(f"--cycles {cycles!r}: give a comma-separated list of cycle names")
    doc = crossval(names, progress=lambda msg: typer.echo(f"emt: running {msg}", err=True))
    if out is not None:
        write_atomic(out, dumps(doc) + "\n")
    if as_json:
        echo_json(doc)
        return
    typer.echo("SOC-corrected fuel and V-cost against the DP on each test cycle (causal cost-to-go "
               "trained on the others)")
    typer.echo(f"{'cycle':16s} {'DP g':>8s} {'mpc %':>8s} {'oracle %':>9s} {'rule %':>8s}   "
               f"{'no-term %':>9s} {'V mpc %':>8s} {'V oracle %':>10s} {'V rule %':>9s} {'V no-term %':>11s}   trained on")
    for r in doc["rows"]:
        f, v = r["fuel_equiv_vs_dp_pct"], r["cost_v_vs_dp_pct"]
        typer.echo(f"{r['cycle']:16s} {r['metrics']['dp']['fuel_equiv_g']:8.0f} {f['mpc']:+8.2f} "
                   f"{f['mpc-oracle']:+9.2f} {f['rule']:+8.2f} {f['mpc-no-terminal']:+9.2f} {v['mpc']:+8.2f} "
                   f"{v['mpc-oracle']:+10.2f} {v['rule']:+9.2f} {v['mpc-no-terminal']:+11.2f}   "
                   f"{', '.join(r['trained_on'])}")


def register(app: typer.Typer) -> None:
    app.command("crossval")(crossval_command)
