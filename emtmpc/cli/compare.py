"""`emt compare` and `emt simulate`: strategies in the one closed loop, metrics, plots, JSON.

``emt compare`` runs each strategy through :func:`emtmpc.sim.loop.simulate` on one cycle, prints
one table, writes ``soc.png``, ``powers.png``, ``engine_map.png`` and ``results.json`` into the
output folder. Every file is written to a temporary file and renamed (never half-written), and
``results.json`` is rewritten after every finished strategy, so a later failure never loses the
results already computed. With ``--json`` the results JSON goes to stdout; progress and notes
always go to stderr.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path
from typing import Any, Optional

import typer

from emtmpc.cli._common import ProgressReporter, dumps, prepare_out, print_table
from emtmpc.io import write_atomic
from emtmpc.provenance import display_path, provenance
from emtmpc.errors import ConfigError, EmtError

#: strategies run by default, in this order, when their modules are importable
DEFAULT_STRATEGIES = ("dp", "mpc", "mpc-oracle", "ecms", "rule", "rule-paper")
#: figures of the paper (§6.2) quoted beside the results, never used as results
PAPER_REFERENCE = {"paper_dp_l": 68.69, "paper_rule_l": 81.38,
                   "paper_saving_pct": round((81.38 - 68.69) / 81.38 * 100.0, 2),
                   "source": "paper §6.2: DP 68.6906 L, rule-based 81.3792 L, '16 %'"}


def _note(msg: str) -> None:
    print(f"emt: {msg}", file=sys.stderr)



def _parse_list(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise ConfigError(f"--strategies {text!r}: give a comma-separated list of strategies")
    seen: list[str] = []
    for n in names:
        if n not in seen:
            seen.append(n)
    return seen


def _choose_strategies(requested: Optional[str]) -> list[str]:
    from emtmpc.control import is_available, known_strategies

    if requested is not None:
        names = _parse_list(requested)
        known = known_strategies()
        for n in names:
            if n not in known:
                raise ConfigError(f"unknown strategy {n!r}; known strategies: {', '.join(known)}")
            ok, why = is_available(n)
            if not ok:
                raise ConfigError(why)
        return names
    names, missing = [], []
    for n in DEFAULT_STRATEGIES:
        ok, why = is_available(n)
        if ok:
            names.append(n)
        else:
            missing.append(n)
            _note(why)
    if missing:
        _note(f"not available: {', '.join(missing)}; running {', '.join(names)}")
    if not names:
        raise ConfigError("no strategy is available")
    return names


def _check_choice(option: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ConfigError(f"{option} {value!r}: choose one of {', '.join(allowed)}")
    return value


PLANT_KEYS = ("engine_lag", "rc_battery", "sensor_noise")


def build_spec(spec_file: Optional[Path] = None, **options: Any):
    """The RunSpec of the CLI options: the spec file's (if any), then every option the user
    gave (None: not given) on top, validated once. Plant options go into ``plant``."""
    from emtmpc.sim.spec import RunSpec, spec_from_dict

    data = RunSpec.load(spec_file).to_dict() if spec_file is not None else {}
    plant = dict(data.get("plant", {}))
    for key, value in options.items():
        if value is None:
            continue
        if key in PLANT_KEYS:
            plant[key] = value
        else:
            data[key] = value
    data["plant"] = plant
    return spec_from_dict(data, where=str(spec_file) if spec_file else "options")


def _results_json(ctx, metrics: dict[str, dict[str, Any]], options: dict[str, Any],
                  files: list[str], spec_hashes: dict[str, str] | None = None,
                  base_hash: str | None = None) -> dict[str, Any]:
    dp = metrics.get("dp")
    vs_dp = {n: (100.0 * (m["fuel_g"] - dp["fuel_g"]) / dp["fuel_g"] if dp else None)
             for n, m in metrics.items()}
    vs_dp_eq = {n: (100.0 * (m["fuel_equiv_g"] - dp["fuel_equiv_g"]) / dp["fuel_equiv_g"]
                    if dp else None) for n, m in metrics.items()}
    return {
        "cycle": ctx.cycle.name,
        "cycle_path": display_path(ctx.cycle.path),
        "vehicle": ctx.vehicle_name,
        "ahp": ctx.ahp_name,
        "n_stages": ctx.n,
        "dt_s": ctx.dt,
        "options": options,
        "strategies": metrics,
        "fuel_vs_dp_pct": vs_dp,
        "fuel_equiv_vs_dp_pct": vs_dp_eq,
        "reference": PAPER_REFERENCE,
        "against_paper": _against_paper(metrics, ctx, options.get("objective", "paper")),
        "files": files,
        "spec_hashes": spec_hashes or {},
        "provenance": provenance(base_hash),
    }


def _against_paper(metrics: dict[str, dict[str, Any]], ctx, objective: str) -> dict[str, Any]:
    """The paper's comparison (§6.2: DP against a rule-based strategy) on this cycle, in
    SOC-corrected fuel: each DP run of the comparison against each rule, and the lossless floor
    (the cycle's traction and electric energy at the engine's best BSFC: no strategy beats it)."""
    from emtmpc.calibration.accounting import lossless_floor_g
    from emtmpc.units import fuel_g_to_l

    density = ctx.vehicle_cfg.objective.diesel_density_kg_l
    floor = lossless_floor_g(ctx)
    out: dict[str, Any] = {"lossless_floor_g": floor, "lossless_floor_l": float(fuel_g_to_l(floor, density)),
                           "comparisons": []}
    from emtmpc.control import label

    dp_label = {d: label(d, objective) for d in ("dp", "dp-fuel")}
    for d in ("dp", "dp-fuel"):
        for r in ("rule-paper", "rule"):
            md, mr = metrics.get(d), metrics.get(r)
            if md is None or mr is None or md.get("fuel_equiv_g") is None or mr.get("fuel_equiv_g") is None:
                continue
            out["comparisons"].append({
                "dp": d, "dp_label": dp_label[d], "rule": r, "dp_l": md["fuel_l"], "rule_l": mr["fuel_l"],
                "saving_equiv_pct": 100.0 * (mr["fuel_equiv_g"] - md["fuel_equiv_g"]) / mr["fuel_equiv_g"]})
    return out


def _table(doc: dict[str, Any], title: str) -> None:
    from emtmpc.report import comparison_table

    headers, rows, _ = comparison_table(doc)
    for row, name in zip(rows, doc["strategies"]):
        if not doc["strategies"][name].get("charge_sustaining", True):
            row[0] = name + " *"
    print_table(headers, rows, title=title)
    lines = []
    if any(not m.get("charge_sustaining", True) for m in doc["strategies"].values()):
        lines.append("* ends outside SOC_0 ± 0.01: not charge-sustaining (the SOC correction "
                     "carries the difference)")
    ref = doc["reference"]
    ap = doc.get("against_paper", {})
    for c in ap.get("comparisons", []):
        lines.append(f"here: {c['dp_label']} {c['dp_l']:.2f} L vs {c['rule']} {c['rule_l']:.2f} L: "
                     f"{c['saving_equiv_pct']:+.1f} % saving in SOC-corrected fuel")
    if "lossless_floor_l" in ap:
        lines.append(f"lossless floor of this cycle (traction + electric load at the best BSFC): "
                     f"{ap['lossless_floor_l']:.2f} L")
    lines.append(f"paper (§6.2, its own vehicle and cycle): DP {ref['paper_dp_l']} L, rule-based "
                 f"{ref['paper_rule_l']} L ({ref['paper_saving_pct']} % saving)")
    for line in lines:
        typer.echo(textwrap.fill(line, width=_width(), subsequent_indent="  "))


def _width() -> int:
    import shutil

    return max(40, min(shutil.get_terminal_size((100, 24)).columns, 100))


def _run_options():
    """The options shared by compare and simulate (None: not given, the spec's default)."""
    return dict(
        cycle=typer.Option(None, "--cycle", help="Cycle: a shipped name or a CSV path (default reference)."),
        objective=typer.Option(None, "--objective",
            help="paper (V of eq 16, the default) or fuel (fuel only, charge-sustaining)."),
        estimator=typer.Option(None, "--estimator", help="SOC the controllers see: truth (default), ekf or ukf."),
        preview=typer.Option(None, "--preview",
            help="auto (default: the oracle strategies perfect, the causal ones predicted), perfect or predicted."),
        horizon=typer.Option(None, "--horizon", min=1, max=500, help="Preview and MPC horizon [stages] (default 20)."),
        vehicle=typer.Option(None, "--vehicle",
            help="Vehicle config: shipped name or TOML path (default heavy_tracked)."),
        ahp=typer.Option(None, "--ahp", help="AHP preset: shipped name or TOML path (default paper)."),
        mpc_config=typer.Option(None, "--mpc-config", help="MPC config: shipped name or TOML path (default mpc)."),
        rule_config=typer.Option(None, "--rule-config", help="Rule config: shipped name or TOML path (default rule)."),
        causal=typer.Option(None, "--causal", help="Causal cost-to-go file (emt dp --export-causal) for the MPC."),
        sensor_noise=typer.Option(None, "--sensor-noise/--no-sensor-noise",
            help="Noisy battery sensors (with ekf/ukf)."),
        engine_lag=typer.Option(None, "--engine-lag/--no-engine-lag", help="Plant: first-order engine-speed lag."),
        rc_battery=typer.Option(None, "--rc-battery/--no-rc-battery",
            help="Plant: 1-RC battery (default: on with ekf/ukf, off with truth)."),
        seed=typer.Option(None, "--seed", min=0, help="Sensor-noise seed (default 0)."),
        spec_file=typer.Option(None, "--spec", help="A run spec (TOML or JSON); the options above override it."),
    )


_O = _run_options()


def _check_files(spec) -> None:
    """Every named input resolves before any work starts (one clear error otherwise)."""
    from emtmpc.resources import resolve

    resolve("cycles", spec.cycle)
    resolve("vehicle", spec.vehicle)
    resolve("ahp", spec.ahp)
    resolve("controllers", spec.mpc_config)
    resolve("controllers", spec.rule_config)
    if spec.causal and not Path(spec.causal).is_file():
        raise ConfigError(f"--causal {spec.causal}: no such file")


def compare_command(
    strategies: Optional[str] = typer.Option(
        None, "--strategies", help="Comma-separated strategies (default: every available one of "
                                   "dp, mpc, mpc-oracle, ecms, rule, rule-paper)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default "
                                                           "results/compare-<cycle>)."),
    cycle: Optional[str] = _O["cycle"], objective: Optional[str] = _O["objective"],
    estimator: Optional[str] = _O["estimator"], preview: Optional[str] = _O["preview"],
    horizon: Optional[int] = _O["horizon"], vehicle: Optional[str] = _O["vehicle"],
    ahp: Optional[str] = _O["ahp"], mpc_config: Optional[str] = _O["mpc_config"],
    rule_config: Optional[str] = _O["rule_config"], causal: Optional[str] = _O["causal"],
    sensor_noise: Optional[bool] = _O["sensor_noise"], engine_lag: Optional[bool] = _O["engine_lag"],
    rc_battery: Optional[bool] = _O["rc_battery"], seed: Optional[int] = _O["seed"],
    spec_file: Optional[Path] = _O["spec_file"],
    report: bool = typer.Option(False, "--report",
        help="Also write report.html: one self-contained interactive page (works offline)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results JSON on stdout."),
) -> None:
    """Strategies in closed loop on one cycle: table, plots, JSON.

    Runs each strategy through the one closed loop on the same cycle, prints one table (SOC-
    corrected fuel against the DP) and writes results.json, soc.png, powers.png,
    engine_map.png (and report.html with --report) into the output folder.
    """
    from emtmpc.plots import write_plots
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate

    base = build_spec(spec_file, cycle=cycle, objective=objective, estimator=estimator,
                      preview=preview, horizon=horizon, vehicle=vehicle, ahp=ahp,
                      mpc_config=mpc_config, rule_config=rule_config, causal=causal,
                      sensor_noise=sensor_noise, engine_lag=engine_lag, rc_battery=rc_battery,
                      seed=seed)
    _check_files(base)
    names = _choose_strategies(strategies)
    specs = {n: base.replace(strategy=n) for n in names}
    hashes = {n: sp.spec_hash() for n, sp in specs.items()}
    ctx = build_context(base)
    out_dir = prepare_out(out, Path("results") / f"compare-{ctx.cycle.name}")
    options = dict(base.to_dict())
    options.pop("strategy", None)
    results: dict[str, Any] = {}
    metrics: dict[str, dict[str, Any]] = {}
    json_path = out_dir / "results.json"
    with ProgressReporter() as bar:
        for name, spec in specs.items():
            _note(f"running {name} on {ctx.cycle.name} ({ctx.n} stages)")
            try:
                res = simulate(spec, ctx=ctx, progress=bar.task(f"{name} [stages]", ctx.n))
            except EmtError as exc:
                if strategies is not None:
                    raise
                _note(f"strategy {name!r} failed and is skipped: {exc}")
                continue
            results[name] = res
            metrics[name] = res.metrics
            write_atomic(json_path, dumps(_results_json(ctx, metrics, options, ["results.json"],
                                                        hashes, base.spec_hash())))
    if not results:
        raise ConfigError("no strategy could be run")
    files = [p.name for p in write_plots(results, ctx.model, out_dir)] + ["results.json"]
    if report:
        files.append("report.html")
    doc = _results_json(ctx, metrics, options, files, hashes, base.spec_hash())
    if report:
        from emtmpc.report import write_report

        write_report(out_dir / "report.html", doc, results, model=ctx.model)
    text = dumps(doc)
    write_atomic(json_path, text)
    _note(f"wrote {', '.join(str(out_dir / f) for f in files)}")
    if as_json:
        typer.echo(text)
    else:
        _table(doc, f"{ctx.cycle.name}: {ctx.n} stages, vehicle {ctx.vehicle_name}, "
                    f"estimator {base.estimator}, objective {base.objective}")


def simulate_command(
    strategy: Optional[str] = typer.Option(None, "--strategy",
        help="Strategy name (e.g. rule, dp, mpc); required unless --spec names one."),
    cycle: Optional[str] = _O["cycle"], objective: Optional[str] = _O["objective"],
    estimator: Optional[str] = _O["estimator"], preview: Optional[str] = _O["preview"],
    horizon: Optional[int] = _O["horizon"], vehicle: Optional[str] = _O["vehicle"],
    ahp: Optional[str] = _O["ahp"], mpc_config: Optional[str] = _O["mpc_config"],
    rule_config: Optional[str] = _O["rule_config"], causal: Optional[str] = _O["causal"],
    sensor_noise: Optional[bool] = _O["sensor_noise"], engine_lag: Optional[bool] = _O["engine_lag"],
    rc_battery: Optional[bool] = _O["rc_battery"], seed: Optional[int] = _O["seed"],
    spec_file: Optional[Path] = _O["spec_file"],
    link: str = typer.Option("inproc", "--link",
        help="inproc (a direct call) or dbc (every message encoded and decoded through "
             "configs/can/emt.dbc: what CAN quantisation alone does)."),
    write_spec: Optional[Path] = typer.Option(None, "--write-spec",
        help="Also write the run's spec (TOML) to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics JSON on stdout."),
) -> None:
    """Run one strategy in closed loop and print its metrics."""
    from emtmpc.control import is_available
    from emtmpc.sim.loop import simulate

    if strategy is None and spec_file is None:
        raise ConfigError("give --strategy NAME (or --spec FILE naming one)")
    spec = build_spec(spec_file, strategy=strategy, cycle=cycle, objective=objective,
                      estimator=estimator, preview=preview, horizon=horizon, vehicle=vehicle,
                      ahp=ahp, mpc_config=mpc_config, rule_config=rule_config, causal=causal,
                      sensor_noise=sensor_noise, engine_lag=engine_lag, rc_battery=rc_battery,
                      seed=seed)
    _check_files(spec)
    _check_choice("--link", link, ("inproc", "dbc"))
    ok, why = is_available(spec.strategy)
    if not ok:
        raise ConfigError(why)
    make_link = None
    if link == "dbc":
        try:
            from hil.link import make_dbc_link
        except ImportError as exc:
            raise ConfigError(f"--link dbc is not available: {exc}") from None
        make_link = make_dbc_link
    if write_spec is not None:
        write_atomic(write_spec, spec.to_toml())
    with ProgressReporter() as bar:
        res = simulate(spec, make_link=make_link, progress=bar.task(f"{spec.label} [stages]", 0))
    doc = {"cycle": res.cycle, "vehicle": res.vehicle, "strategy": spec.label, "link": link,
           "spec": spec.to_dict(), "spec_hash": spec.spec_hash(),
           "options": dict(res.options), "metrics": res.metrics}
    if as_json:
        typer.echo(dumps(doc))
        return
    m = doc["metrics"]
    _table({"strategies": {spec.label: m}, "reference": PAPER_REFERENCE},
           f"{res.cycle}: {m['n_stages']} stages, vehicle {res.vehicle}, estimator {spec.estimator}")
    cv = m["constraint_violations"]
    print(f"SOC {m['soc_initial']:.3f} -> {m['soc_final']:.4f} (range {m['soc_min']:.4f}-"
          f"{m['soc_max']:.4f}), projections {cv['projections']}, SOC outside window "
          f"{cv['soc_outside_window_s']:.0f} s, sources {m['sources']}")


def register(app: typer.Typer) -> None:
    app.command("compare")(compare_command)
    app.command("simulate")(simulate_command)
