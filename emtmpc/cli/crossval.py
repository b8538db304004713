"""`emt crossval`: leave-one-cycle-out cross-validation of every causal strategy.

For every test cycle, each causal strategy is trained or tuned on the OTHER cycles of the
training pool only (default: the shipped cycles; ``--train``):
the MPC's stationary SOC cost-to-go (DP value functions of the training cycles), A-ECMS's
equivalence-factor calibration. On the test cycle run: the DP (the lower bound of the run's
objective), the causal MPC (predicted preview), the oracle MPC (V* of the test cycle, perfect
preview), A-ECMS, the tuned rule, the paper's rule, and two ablations of the causal MPC: without
a terminal cost (``mpc-no-terminal``) and greedy (horizon 1, no terminal cost,
``mpc-greedy``). Every comparison is on SOC-corrected fuel (``fuel_equiv_g``) and, under the
``paper`` objective, on V-cost too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from emtmpc.cli._common import (
    ProgressReporter,
    check_out_file,
    cycle_list,
    dumps,
    echo_json,
    echo_wrapped,
    pick_names,
    print_table,
)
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


def content_hash(name_or_path: str | Path) -> str:
    """The content hash of a cycle: SHA-256 of its arrays (time, speed, resistance, grade,
    electric demand), so a renamed or reformatted copy has the same hash."""
    from dp_offline.artifact import cycle_hash
    from emtmpc.cycles import load_cycle

    return cycle_hash(load_cycle(name_or_path))


def _facts(name: str | Path) -> tuple[str, Any]:
    """What the training-set rule looks at: a cycle's content hash and its stages."""
    from emtmpc.context import make_context

    return content_hash(name), make_context(name).stages


def _left_out(test: tuple[str, Any], pool: list[tuple[str, tuple[str, Any]]]) -> list[tuple[str, str]]:
    from emtmpc.calibration.artifact import overlaps

    return [(n, h) for n, (h, stages) in pool if h != test[0] and not overlaps(stages, test[1])]


def training_set(test: str | Path, pool: list[str] | None = None) -> list[tuple[str, str]]:
    """``(name, content hash)`` of the cycles of ``pool`` (default: every shipped cycle) whose
    CONTENT differs from the test cycle's and whose stages do not overlap it (the calibration's
    rule, :func:`emtmpc.calibration.artifact.overlaps`): a copy of the test cycle under another
    name, a cycle it is a prefix or a window of, and one that is a piece of it are all left out."""
    from emtmpc.resources import shipped_names

    names = shipped_names("cycles") if pool is None else pool
    return _left_out(_facts(test), [(n, _facts(n)) for n in names])


def training_sets(cycles: list[str], pool: list[str] | None = None) -> dict[str, list[tuple[str, str]]]:
    """:func:`training_set` of each test cycle, every cycle loaded once, and checked: the pool
    holds no two cycles of the same content (one would count twice), and each test cycle keeps
    at least one training cycle. A cycle that does not load fails here, with its line."""
    from emtmpc.resources import shipped_names

    facts = [(n, _facts(n)) for n in (shipped_names("cycles") if pool is None else pool)]
    seen: dict[str, str] = {}
    for n, (h, _) in facts:
        if pool is not None and h in seen:
            raise ConfigError(f"--train: {seen[h]} and {n} have the same content; "
                              "each cycle may be in the pool once")
        seen.setdefault(h, n)
    known = dict(facts)                 # a test cycle of the pool is not loaded twice
    sets = {}
    for c in cycles:
        sets[c] = _left_out(known[c] if c in known else _facts(c), facts)
        if not sets[c]:
            where = "--train" if pool is not None else "the shipped cycles"
            raise ConfigError(f"{where}: no training cycle is left for {c} once its own content "
                              "(and any cycle overlapping it) is left out; give at least one other cycle")
    return sets


def choose_strategies(value: str) -> tuple[str, ...]:
    """``--strategies``: the comma-separated runs of the comparison (the DP always runs), each
    one of :data:`STRATEGIES` or :data:`ABLATIONS`, at least one besides the DP."""
    from emtmpc.control import is_available

    names = pick_names("--strategies", value, [*STRATEGIES, *ABLATIONS], "strategy", "strategies")
    for n in names:
        ok, why = is_available(n if n in STRATEGIES else "mpc")
        if not ok:
            raise ConfigError(why)
    if not [n for n in names if n != "dp"]:
        raise ConfigError(f"--strategies {value!r}: name at least one strategy besides the DP "
                          "(it always runs: every run is measured against it)")
    return tuple(names)


def crossval(cycles: list[str], objective: str = "paper", progress: Callable[[str], None] | None = None,
             soc0: float | None = None, strategies: tuple[str, ...] | None = None,
             pool: list[str] | None = None, mpc: dict[str, Any] | None = None) -> dict[str, Any]:
    """The leave-one-out comparison on ``cycles``: every run at ``soc0`` (default the vehicle's);
    ``strategies`` restricts the runs (the DP always runs; an ablation only if named); ``pool`` is where
    the training cycles come from (default every shipped cycle); ``mpc``: MPC config overrides
    of every run (RunSpec's ``mpc``, e.g. ``{"price_law": "time-to-go"}``)."""
    from emtmpc.control import is_available
    from emtmpc.resources import shipped_names

    pool_names = shipped_names("cycles") if pool is None else list(pool)
    sets = training_sets(cycles, pool)          # before any work: a bad pool fails here
    names = [s for s in STRATEGIES if is_available(s)[0] and (strategies is None or s in strategies
                                                             or s == "dp")]
    ablations = {k: v for k, v in ABLATIONS.items() if strategies is None or k in strategies}
    rows = [_one_cycle(name, objective, soc0, sets[name], names, ablations, progress, mpc or {})
            for name in cycles]
    return {"analysis": "leave-one-cycle-out: causal strategies trained or tuned on the other cycles "
                        "(excluded by content hash)",
            "objective": objective, "shipped_cycles": shipped_names("cycles"), "training_pool": pool_names,
            "strategies": [*names, *ablations], "mpc_overrides": dict(mpc or {}), "rows": rows,
            "targets": targets(rows)}


def _one_cycle(name: str, objective: str, soc0: float | None, train: list[tuple[str, str]], names: list[str],
               ablations: dict[str, dict[str, Any]], progress: Any,
               mpc: dict[str, Any]) -> dict[str, Any]:
    """One test cycle: the causal MPC (its cost-to-go's shape and its price) and A-ECMS trained
    on ``train`` (:func:`training_sets`), both handed to the runs as built strategies, so no
    default training set acts."""
    from emtmpc.calibration import prepare
    from emtmpc.control import make_controller
    from emtmpc.control import strategy as strategy_entry
    from emtmpc.control.ecms import load_ecms_config
    from emtmpc.control.setup import ECMSTuningNeed
    from emtmpc.sim.build import base_setup, build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    base = RunSpec(cycle=name, objective=objective, soc0=soc0, mpc=mpc)      # type: ignore[arg-type]
    ctx = build_context(base)
    train_names = [n for n, _ in train]
    setup = base_setup(base, ctx)
    specs = {s: base.replace(strategy=s) for s in names}
    for label, change in ablations.items():
        specs[label] = base.replace(strategy="mpc", name=label, **change)
    res = {}
    for label, spec in specs.items():
        if progress:
            progress(f"running {label} on {name} (objective {objective})")
        strategy = None
        if label == "ecms":
            need = ECMSTuningNeed(config=load_ecms_config("ecms"), train=tuple(train_names))
            strategy = make_controller("ecms", prepare(setup, [need], ctx, strategy="ecms"),
                                       {"train": train_names})
        elif label == "mpc":
            # the shape AND the price (A-ECMS's tuning) on the same training set
            entry = strategy_entry("mpc")
            opts = entry.options_from_spec(spec).model_copy(update={"train": tuple(train_names)})
            strategy = make_controller("mpc", prepare(setup, entry.needs(setup, opts), ctx, strategy="mpc"),
                                       opts)
        res[label] = simulate(spec, ctx=ctx, strategy=strategy).metrics
    dp = res["dp"]
    test_hash = content_hash(name)
    return {
        "cycle": name, "cycle_sha256": test_hash, "soc0": float(ctx.soc0),
        "trained_on": [{"cycle": n, "sha256": h} for n, h in train],
        "test_cycle_in_training": any(h == test_hash for _, h in train),
        "n_stages": ctx.n,
        "metrics": {s: {k: m.get(k) for k in KEYS} for s, m in res.items()},
        "fuel_equiv_vs_dp_pct": {s: _pct(m["fuel_equiv_g"], dp["fuel_equiv_g"]) for s, m in res.items()},
        "cost_v_vs_dp_pct": {s: _pct(m["cost_v"], dp["cost_v"]) for s, m in res.items()},
    }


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
        if mpc:
            out["mpc_ahead_of_ecms_on_average"] = mean(mpc) < mean(ecms)  # type: ignore[operator]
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
    cycles: str | None = typer.Option(None, "--cycles",
        help="Comma-separated test cycles, shipped names or CSV files (default: every shipped cycle)."),
    objective: str = typer.Option("paper", "--objective",
                                  help="paper (V of eq 16) or fuel (fuel only, charge-sustaining)."),
    soc0: float | None = typer.Option(None, "--soc0",
        help="Initial SOC of every run, inside the vehicle's SOC window (default: the vehicle's "
             "soc0); charge-sustaining and the SOC correction are relative to it."),
    strategies: str | None = typer.Option(None, "--strategies",
        help=f"Comma-separated runs (default: all of {', '.join([*STRATEGIES, *ABLATIONS])}); the DP "
             "always runs."),
    train: str | None = typer.Option(None, "--train",
        help="Comma-separated cycles (shipped names or CSV files) the causal strategies train on "
             "(default: every shipped cycle); each test cycle's own content is left out of it."),
    out: Path | None = typer.Option(None, "--out", help="Also write the JSON to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print the JSON on stdout."),
) -> None:
    """Leave-one-cycle-out test of every causal strategy.

    For each test cycle the causal strategies are trained (the MPC's cost-to-go) or tuned
    (A-ECMS) on the other cycles of the training pool (default: the shipped cycles); the DP,
    both MPCs, A-ECMS, both rules and two MPC ablations run on the test cycle.
    """
    from emtmpc.io import write_atomic
    from emtmpc.resources import shipped_names

    names = cycle_list("--cycles", cycles) if cycles else shipped_names("cycles")
    pool = cycle_list("--train", train) if train is not None else None
    chosen = choose_strategies(strategies) if strategies is not None else None
    if objective not in ("paper", "fuel"):
        raise ConfigError(f"--objective {objective!r}: choose paper or fuel")
    if soc0 is not None:
        from emtmpc.sim.spec import spec_from_dict

        spec_from_dict({"soc0": soc0}, where="--soc0")      # the SOC window, before any work
    if out is not None:
        check_out_file("--out", out)
    with ProgressReporter() as bar:
        doc = crossval(names, objective, progress=bar.note, soc0=soc0, pool=pool, strategies=chosen)
    if out is not None:
        write_atomic(out, dumps(doc))
    if as_json:
        echo_json(doc)
        return
    _print(doc)


def _print(doc: dict[str, Any]) -> None:
    """The tables of the JSON: the objective's own measure against the DP first (V-cost under
    paper, SOC-corrected fuel under fuel), the other after it; tables that fit the width."""
    from emtmpc.report import fmt_number

    strategies = [s for s in doc["strategies"] if s != "dp"]
    paper = doc["objective"] == "paper"
    keys = (("cost_v_vs_dp_pct", "V-cost"), ("fuel_equiv_vs_dp_pct", "SOC-corrected fuel"))
    for key, what in (keys if paper else keys[::-1]):
        rows = []
        for r in doc["rows"]:
            cells = [r["cycle"]]
            for s in strategies:
                v = r[key].get(s)
                star = "" if r["metrics"][s].get("charge_sustaining", True) else " *"
                cells.append("—" if v is None else fmt_number(v, "+.2f") + star)
            rows.append(cells)
        print_table(["cycle", *strategies], rows,
                    title=f"{what} against the DP, % (objective {doc['objective']})")
    pool = doc["training_pool"]
    where = ("the other shipped cycles" if pool == doc["shipped_cycles"]
             else f"the other cycles of --train ({', '.join(pool)})")
    echo_wrapped(f"Causal strategies trained or tuned on {where}; * = not charge-sustaining.")
    t = doc["targets"]

    def f(v: float | None) -> str:
        return "—" if v is None else fmt_number(v, "+.2f")

    if t["mpc_mean_vs_dp_pct"] is not None:
        flat = (f"; without terminal cost mean {f(t['mpc_no_terminal_mean_vs_dp_pct'])} % (terminal "
                f"cost worth {f(t['terminal_cost_gain_pct'])} points)"
                if t["mpc_no_terminal_mean_vs_dp_pct"] is not None else "")
        echo_wrapped(f"causal MPC, SOC-corrected fuel: worst {f(t['mpc_max_vs_dp_pct'])} %, "
                     f"mean {f(t['mpc_mean_vs_dp_pct'])} %{flat}")
    if "mpc_ahead_of_ecms_on_average" in t:
        echo_wrapped(f"A-ECMS mean {f(t['ecms_mean_vs_dp_pct'])} %: MPC "
                     f"{'ahead' if t['mpc_ahead_of_ecms_on_average'] else 'behind'} on average")


def register(app: typer.Typer) -> None:
    app.command("crossval")(crossval_command)
