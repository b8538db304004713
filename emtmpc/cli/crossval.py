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
    from emtmpc.control.costtogo import causal_terminal_for
    from emtmpc.resources import shipped_names
    from emtmpc.sim.build import build_context, build_setup
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    shipped = shipped_names("cycles")
    rows = []
    for name in cycles:
        base = RunSpec(cycle=name)
        ctx = build_context(base)
        # trained on the shipped cycles other than this one (what the mpc strategy does)
        term = causal_terminal_for(build_setup(base, ctx, oracle=False), exclude_cycle=name)
        specs = {s: base.replace(strategy=s) for s in STRATEGIES}
        # ablation: the same MPC without a terminal cost
        specs["mpc-no-terminal"] = base.replace(strategy="mpc", name="mpc-no-terminal",
                                                **{"mpc.terminal": "none"})
        res = {}
        for label, spec in specs.items():
            if progress:
                progress(f"{label} on {name}")
            res[label] = simulate(spec, ctx=ctx).metrics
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
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Train the causal cost-to-go on all shipped cycles but one, test on that one, for each."""
    from emtmpc.io import write_atomic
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
