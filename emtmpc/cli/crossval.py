"""`emt crossval`: leave-one-cycle-out cross-validation of every causal strategy.

For every test cycle, each causal strategy is trained or tuned on the OTHER shipped cycles only:
the MPC's stationary SOC cost-to-go (DP value functions of the training cycles), A-ECMS's
equivalence-factor calibration. On the test cycle run: the DP (the lower bound of the run's
objective), the causal MPC (predicted preview), the oracle MPC (V* of the test cycle, perfect
preview), A-ECMS, the tuned rule, the paper's rule, and two ablations of the causal MPC: without
a terminal cost (``mpc-no-terminal``) and greedy (horizon 1, no terminal cost,
``mpc-greedy``). Every comparison is on SOC-corrected fuel (``fuel_equiv_g``) and, under the
``paper`` objective, on V-cost too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer

from emtmpc.cli._common import dumps, echo_json
from emtmpc.errors import ConfigError

#: strategies of the comparison, in order (those not available are left out, with a note)
STRATEGIES = ("dp", "mpc", "mpc-oracle", "ecms", "rule", "rule-paper")
#: the causal MPC's ablations: label -> spec changes
ABLATIONS: dict[str, dict[str, Any]] = {"mpc-no-terminal": {"mpc.terminal": "none"},
             "mpc-greedy": {"mpc.terminal": "none", "horizon": 1}}
KEYS = ("fuel_g", "fuel_l", "fuel_equiv_g", "delta_soc", "soc_final", "charge_sustaining", "cost_v",
        "shortfall_energy_kwh", "controller_errors")


def _pct(a: float, b: float) -> float:
    return 100.0 * (a - b) / abs(b)


def crossval(cycles: list[str], objective: str = "paper", progress=None) -> dict[str, Any]:
    from emtmpc.control import is_available
    from emtmpc.control.mpc import causal_terminal_for
    from emtmpc.resources import shipped_names
    from emtmpc.sim.build import build_context, build_setup
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    shipped = shipped_names("cycles")
    names = [s for s in STRATEGIES if is_available(s)[0]]
    rows = []
    for name in cycles:
        base = RunSpec(cycle=name, objective=objective)      # type: ignore[arg-type]
        ctx = build_context(base)
        # trained on the shipped cycles other than this one (what the mpc strategy does)
        term = causal_terminal_for(build_setup(base, ctx, oracle=False), exclude_cycle=name)
        specs = {s: base.replace(strategy=s) for s in names}
        for label, change in ABLATIONS.items():
            specs[label] = base.replace(strategy="mpc", name=label, **change)
        res = {}
        for label, spec in specs.items():
            if progress:
                progress(f"{label} on {name} (objective {objective})")
            res[label] = simulate(spec, ctx=ctx).metrics
        dp = res["dp"]
        rows.append({
            "cycle": name, "trained_on": list(term.meta.get("trained_on", [])),
            "test_cycle_in_training": name in term.meta.get("trained_on", []),
            "n_stages": ctx.n,
            "metrics": {s: {k: m.get(k) for k in KEYS} for s, m in res.items()},
            "fuel_equiv_vs_dp_pct": {s: _pct(m["fuel_equiv_g"], dp["fuel_equiv_g"]) for s, m in res.items()},
            "cost_v_vs_dp_pct": {s: _pct(m["cost_v"], dp["cost_v"]) for s, m in res.items()},
        })
    return {"analysis": "leave-one-cycle-out: causal strategies trained or tuned on the other cycles",
            "objective": objective, "shipped_cycles": shipped,
            "strategies": [*names, *ABLATIONS], "rows": rows, "targets": targets(rows)}


def targets(rows: list[dict]) -> dict[str, Any]:
    """The figures the comparison is judged by (SOC-corrected fuel against the DP)."""
    def col(s: str) -> list[float]:
        return [r["fuel_equiv_vs_dp_pct"][s] for r in rows if s in r["fuel_equiv_vs_dp_pct"]]

    def mean(xs: list[float]) -> float | None:
        return sum(xs) / len(xs) if xs else None

    mpc, ecms, flat = col("mpc"), col("ecms"), col("mpc-no-terminal")
    out: dict[str, Any] = {
        "mpc_max_vs_dp_pct": max(mpc) if mpc else None,
        "mpc_within_2pct_on_every_cycle": bool(mpc) and max(mpc) <= 2.0,
        "mpc_mean_vs_dp_pct": mean(mpc),
        "mpc_no_terminal_mean_vs_dp_pct": mean(flat),
        "terminal_cost_gain_pct": (mean(flat) - mean(mpc)) if mpc and flat else None,   # type: ignore[operator]
    }
    if ecms:
        out["ecms_mean_vs_dp_pct"] = mean(ecms)
        out["mpc_ahead_of_ecms_on_average"] = mean(mpc) < mean(ecms)      # type: ignore[operator]
    # issue 19's targets: the oracle within 0.08 % on every cycle; the causal MPC
    # charge-sustaining everywhere, mean <= 0.15 %, worst <= 0.30 %, below A-ECMS on every cycle
    oracle = col("mpc-oracle")
    if oracle:
        out["oracle_max_vs_dp_pct"] = max(oracle)
        out["oracle_within_0_08pct_on_every_cycle"] = max(oracle) <= 0.08
    if mpc:
        sustained = [bool(r["metrics"]["mpc"].get("charge_sustaining")) for r in rows if "mpc" in r["metrics"]]
        out["mpc_charge_sustaining_on_every_cycle"] = all(sustained)
        out["mpc_mean_within_0_15pct"] = mean(mpc) <= 0.15             # type: ignore[operator]
        out["mpc_worst_within_0_30pct"] = max(mpc) <= 0.30
    if mpc and ecms and len(mpc) == len(ecms):
        out["mpc_below_ecms_on_every_cycle"] = all(a < b for a, b in zip(mpc, ecms))
    return out


def crossval_command(
    cycles: Optional[str] = typer.Option(None, "--cycles",
                                         help="Comma-separated test cycles (default: every shipped cycle)."),
    objective: str = typer.Option("paper", "--objective",
                                  help="paper (V of eq 16) or fuel (fuel only, charge-sustaining)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write the JSON to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print the JSON on stdout."),
) -> None:
    """Leave-one-cycle-out test of every causal strategy.

    For each test cycle the causal strategies are trained (the MPC's cost-to-go) or tuned
    (A-ECMS) on the other shipped cycles; the DP, both MPCs, A-ECMS, both rules and two MPC
    ablations run on the test cycle.
    """
    from emtmpc.io import write_atomic
    from emtmpc.resources import resolve, shipped_names

    names = [c.strip() for c in cycles.split(",")] if cycles else shipped_names("cycles")
    if not names or any(not n for n in names):
        raise ConfigError(f"--cycles {cycles!r}: give a comma-separated list of cycle names")
    for n in names:
        resolve("cycles", n)
    if objective not in ("paper", "fuel"):
        raise ConfigError(f"--objective {objective!r}: choose paper or fuel")
    if out is not None and not Path(out).parent.is_dir():
        raise ConfigError(f"--out {out}: folder {Path(out).parent} does not exist")
    doc = crossval(names, objective, progress=lambda msg: typer.echo(f"emt: running {msg}", err=True))
    if out is not None:
        write_atomic(out, dumps(doc))
    if as_json:
        echo_json(doc)
        return
    _print(doc)


def _print(doc: dict[str, Any]) -> None:
    strategies = [s for s in doc["strategies"] if s != "dp"]
    typer.echo(f"SOC-corrected fuel against the DP, % (objective {doc['objective']}; causal "
               f"strategies trained on the other cycles; * = not charge-sustaining)")
    width = max(9, *(len(s) + 1 for s in strategies))
    typer.echo(f"{'cycle':14s} {'DP g':>7s}" + "".join(f"{s:>{width}s}" for s in strategies))
    for r in doc["rows"]:
        cells = []
        for s in strategies:
            v = r["fuel_equiv_vs_dp_pct"].get(s)
            star = "" if r["metrics"][s].get("charge_sustaining", True) else "*"
            cells.append(f"{'—' if v is None else f'{v:+.2f}' + star:>{width}s}")
        typer.echo(f"{r['cycle']:14s} {r['metrics']['dp']['fuel_equiv_g']:7.0f}" + "".join(cells))
    if doc["objective"] == "paper":
        typer.echo("V-cost against the DP, %")
        for r in doc["rows"]:
            typer.echo(f"{r['cycle']:14s} {'':7s}" + "".join(
                f"{r['cost_v_vs_dp_pct'][s]:>+{width}.2f}" for s in strategies))
    t = doc["targets"]
    typer.echo(f"causal MPC: worst {t['mpc_max_vs_dp_pct']:+.2f} %, mean {t['mpc_mean_vs_dp_pct']:+.2f} %; "
               f"without terminal cost mean {t['mpc_no_terminal_mean_vs_dp_pct']:+.2f} % "
               f"(terminal cost worth {t['terminal_cost_gain_pct']:+.2f} points)")
    if "ecms_mean_vs_dp_pct" in t:
        typer.echo(f"A-ECMS mean {t['ecms_mean_vs_dp_pct']:+.2f} %: MPC "
                   f"{'ahead' if t['mpc_ahead_of_ecms_on_average'] else 'behind'} on average")


def register(app: typer.Typer) -> None:
    app.command("crossval")(crossval_command)
