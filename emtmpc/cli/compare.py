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
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from emtmpc.cli._common import (
    OutputFolder,
    ProgressReporter,
    check_out_file,
    dumps,
    echo_wrapped,
    pick_names,
    print_table,
)
from emtmpc.errors import ConfigError, EmtError
from emtmpc.io import write_atomic
from emtmpc.provenance import display_path, provenance

if TYPE_CHECKING:
    from emtmpc.sim.spec import RunSpec

#: strategies run by default, in this order, when their modules are importable
DEFAULT_STRATEGIES = ("dp", "mpc", "mpc-oracle", "ecms", "rule", "rule-paper")
#: figures of the paper (§6.2) quoted beside the results, never used as results
PAPER_REFERENCE = {"paper_dp_l": 68.69, "paper_rule_l": 81.38,
                   "paper_saving_pct": round((81.38 - 68.69) / 81.38 * 100.0, 2),
                   "source": "paper §6.2: DP 68.6906 L, rule-based 81.3792 L, '16 %'"}


def _note(msg: str) -> None:
    print(f"emt: {msg}", file=sys.stderr)


def _choose_strategies(requested: str | None) -> list[str]:
    from emtmpc.control import is_available, known_strategies

    if requested is not None:
        names = pick_names("--strategies", requested, known_strategies(), "strategy", "strategies")
        for n in names:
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


def build_spec(spec_file: Path | None = None, **options: Any) -> RunSpec:
    """The RunSpec of the CLI options: the spec file's (if any), then every option the user
    gave (None: not given) on top. Errors name what the user wrote: the spec file and its
    dotted key (its overrides of the MPC, vehicle and DP files checked here, before any work),
    or the option. Plant options go into ``plant``."""
    from emtmpc.sim.build import check_spec
    from emtmpc.sim.spec import RunSpec, spec_from_dict

    data: dict[str, Any] = {}
    if spec_file is not None:
        if not Path(spec_file).is_file():
            raise ConfigError(f"--spec {spec_file}: no such file")
        file_spec = RunSpec.load(spec_file)
        check_spec(file_spec, str(spec_file))
        data = file_spec.to_dict()
    plant = dict(data.get("plant", {}))
    given: dict[str, Any] = {}
    for key, value in options.items():
        if value is None:
            continue
        given[key] = value
        if key in PLANT_KEYS:
            plant[key] = value
        else:
            data[key] = value
    data["plant"] = plant
    try:
        return spec_from_dict(data, where=str(spec_file) if spec_file else "options")
    except ConfigError as exc:
        if spec_file is None:               # "options: key 'strategy' = 'x'" -> "--strategy 'x'"
            import re

            m = re.match(r"options: key '(\w+)' = (.*?): (.*)$", str(exc))
            if m and m.group(1) in given:
                raise ConfigError(f"--{m.group(1).replace('_', '-')} {m.group(2)}: {m.group(3)}") from None
            raise
        if not given:
            raise
        # the file alone was valid: an option (or its clash with the file) is at fault
        shown = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in given.items())
        raise ConfigError(f"{exc} (with the options {shown})") from None


def _results_json(ctx, metrics: dict[str, dict[str, Any]], options: dict[str, Any],
                  files: list[str], spec_hashes: dict[str, str] | None = None,
                  base_hash: str | None = None, complete: bool = True) -> dict[str, Any]:
    from emtmpc.report import dp_gaps

    gaps = dp_gaps(metrics)
    return {
        "complete": complete,
        "cycle": ctx.cycle.name,
        "cycle_path": display_path(ctx.cycle.path),
        "vehicle": ctx.vehicle_name,
        "ahp": ctx.ahp_name,
        "n_stages": ctx.n,
        "dt_s": ctx.dt,
        "options": options,
        "strategies": metrics,
        **gaps,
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


def _table(doc: dict[str, Any], title: str, *, wide: bool = False, tell: bool = True) -> None:
    from emtmpc.report import comparison_table, fmt_number, story

    headers, rows, _ = comparison_table(doc, wide=wide)
    print_table(headers, rows, title=title)
    typer.echo("")
    lines = list(story(doc)) if tell and "dp" in doc["strategies"] else []
    if any(not m.get("charge_sustaining", True) for m in doc["strategies"].values()):
        lines.append("* ends outside SOC_0 ± 0.01: not charge-sustaining (the SOC correction "
                     "carries the difference)")
    ref = doc["reference"]
    ap = doc.get("against_paper", {})
    for c in ap.get("comparisons", []):
        lines.append(f"here: {c['dp_label']} {c['dp_l']:.2f} L vs {c['rule']} {c['rule_l']:.2f} L: "
                     f"{fmt_number(c['saving_equiv_pct'], '+.1f')} % saving in SOC-corrected fuel")
    if "lossless_floor_l" in ap:
        lines.append(f"lossless floor of this cycle (traction + electric load at the best BSFC): "
                     f"{ap['lossless_floor_l']:.2f} L")
    lines.append(f"paper (§6.2, its own vehicle and cycle): DP {ref['paper_dp_l']} L, rule-based "
                 f"{ref['paper_rule_l']} L ({ref['paper_saving_pct']} % saving)")
    for line in lines:
        echo_wrapped(line)


def _run_options():
    """The options shared by compare and simulate (None: not given, the spec's default)."""
    return {
        "cycle": typer.Option(None, "--cycle", help="Cycle: a shipped name or a CSV path (default reference)."),
        "objective": typer.Option(None, "--objective",
            help="paper (V of eq 16, the default) or fuel (fuel only, charge-sustaining)."),
        "estimator": typer.Option(None, "--estimator",
                                  help="SOC the controllers see: truth (default), ekf, ukf or fused."),
        "preview": typer.Option(None, "--preview",
            help="auto (default: the oracle strategies perfect, the causal ones predicted), perfect or predicted."),
        "horizon": typer.Option(None, "--horizon", min=1, max=500,
                                help="Preview and MPC horizon [stages] (default 20)."),
        "vehicle": typer.Option(None, "--vehicle",
            help="Vehicle config: shipped name or TOML path (default heavy_tracked)."),
        "ahp": typer.Option(None, "--ahp", help="AHP preset: shipped name or TOML path (default paper)."),
        "mpc_config": typer.Option(None, "--mpc-config", help="MPC config: shipped name or TOML path (default mpc)."),
        "rule_config": typer.Option(None, "--rule-config",
                                    help="Rule config: shipped name or TOML path (default rule)."),
        "causal": typer.Option(None, "--causal", help="Causal cost-to-go file (emt dp --export-causal) for the MPC."),
        "sensor_noise": typer.Option(None, "--sensor-noise/--no-sensor-noise",
            help="Noisy battery sensors (with ekf/ukf)."),
        "engine_lag": typer.Option(None, "--engine-lag/--no-engine-lag", help="Plant: first-order engine-speed lag."),
        "rc_battery": typer.Option(None, "--rc-battery/--no-rc-battery",
            help="Plant: 1-RC battery (default: on with ekf/ukf, off with truth)."),
        "seed": typer.Option(None, "--seed", min=0, help="Sensor-noise seed (default 0)."),
        "soc0": typer.Option(None, "--soc0",
            help="Initial SOC of the run, inside the vehicle's SOC window (default: the vehicle's soc0)."),
        "spec_file": typer.Option(None, "--spec", help="A run spec (TOML or JSON); the options above override it."),
    }


_O = _run_options()


def _check_files(spec) -> None:
    """Every named input resolves before any work starts (one clear error otherwise)."""
    from emtmpc.resources import resolve

    resolve("cycles", spec.cycle)
    resolve("vehicle", spec.vehicle)
    resolve("ahp", spec.ahp)
    resolve("controllers", spec.mpc_config)
    resolve("controllers", spec.rule_config)
    if spec.causal:
        if not Path(spec.causal).is_file():
            raise ConfigError(f"--causal {spec.causal}: no such file")
        from emtmpc.control.mpc.terminal import CausalTerminal

        CausalTerminal.load(spec.causal)     # a bad file is refused before any work


def compare_command(
    strategies: str | None = typer.Option(
        None, "--strategies", help="Comma-separated strategies (default: every available one of "
                                   "dp, mpc, mpc-oracle, ecms, rule, rule-paper)."),
    out: Path | None = typer.Option(None, "--out", help="Output folder (default "
                                                           "results/compare-<cycle>)."),
    cycle: str | None = _O["cycle"], objective: str | None = _O["objective"],
    estimator: str | None = _O["estimator"], preview: str | None = _O["preview"],
    horizon: int | None = _O["horizon"], vehicle: str | None = _O["vehicle"],
    ahp: str | None = _O["ahp"], mpc_config: str | None = _O["mpc_config"],
    rule_config: str | None = _O["rule_config"], causal: str | None = _O["causal"],
    sensor_noise: bool | None = _O["sensor_noise"], engine_lag: bool | None = _O["engine_lag"],
    rc_battery: bool | None = _O["rc_battery"], seed: int | None = _O["seed"],
    soc0: float | None = _O["soc0"], spec_file: Path | None = _O["spec_file"],
    report: bool = typer.Option(False, "--report",
        help="Also write report.html: one self-contained interactive page (works offline)."),
    wide: bool = typer.Option(False, "--wide",
        help="Also the fuel in grams and the step-time columns (wider than 80 columns)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results JSON on stdout."),
) -> None:
    """Strategies in closed loop on one cycle: table, plots, JSON.

    Runs each strategy through the one closed loop on the same cycle, prints one table (the
    objective's own measure against the DP first: V-cost under paper, SOC-corrected fuel
    under fuel) and writes results.json, soc.png, powers.png,
    engine_map.png (and report.html with --report) into the output folder.
    """
    from emtmpc.plots import write_plots
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate

    base = build_spec(spec_file, cycle=cycle, objective=objective, estimator=estimator,
                      preview=preview, horizon=horizon, vehicle=vehicle, ahp=ahp,
                      mpc_config=mpc_config, rule_config=rule_config, causal=causal,
                      sensor_noise=sensor_noise, engine_lag=engine_lag, rc_battery=rc_battery,
                      seed=seed, soc0=soc0)
    _check_files(base)
    names = _choose_strategies(strategies)
    specs = {n: base.replace(strategy=n) for n in names}
    hashes = {n: sp.spec_hash() for n, sp in specs.items()}
    ctx = build_context(base)
    # checked before any work; written only whole (a staging folder inside, renamed at the end)
    folder = OutputFolder("--out", out if out is not None else Path("results") / f"compare-{ctx.cycle.name}",
                          default=out is None)
    options = dict(base.to_dict())
    options.pop("strategy", None)
    results: dict[str, Any] = {}
    metrics: dict[str, dict[str, Any]] = {}
    with folder:
        try:
            with ProgressReporter() as bar:
                for i, (name, spec) in enumerate(specs.items()):
                    _note(f"strategy {i + 1}/{len(specs)}: {name} on {ctx.cycle.name} ({ctx.n} stages)")
                    try:
                        res = simulate(spec, ctx=ctx, progress=bar.task(f"{name} [stages]", ctx.n))
                    except EmtError as exc:
                        if strategies is not None:
                            raise
                        _note(f"strategy {name!r} failed and is skipped: {exc}")
                        continue
                    results[name] = res
                    metrics[name] = res.metrics
            if not results:
                raise ConfigError("no strategy could be run")
            _note(f"writing the figures{' and the report' if report else ''}")
            files = [p.name for p in write_plots(results, ctx.model, folder.stage)] + ["results.json"]
            if report:
                files.append("report.html")
            doc = _results_json(ctx, metrics, options, files, hashes, base.spec_hash())
            if report:
                from emtmpc.report import write_report

                write_report(folder.stage / "report.html", doc, results, model=ctx.model)
            text = dumps(doc)
            write_atomic(folder.stage / "results.json", text)
            folder.commit()
        except BaseException:
            _save_partial(folder, ctx, metrics, options, hashes, base.spec_hash())
            raise
    _note(f"wrote {', '.join(str(folder.path / f) for f in files)}")
    if as_json:
        typer.echo(text)
    else:
        _table(doc, f"{ctx.cycle.name}: {ctx.n} stages, vehicle {ctx.vehicle_name}, "
                    f"estimator {base.estimator}, objective {base.objective}", wide=wide)


def _save_partial(folder, ctx, metrics, options, hashes, base_hash) -> None:
    """After an error or an interrupt: the strategies that finished, whole, in a results.json
    that says ``"complete": false`` (``results.partial.json`` when a results.json from an earlier
    run is there: a complete file is never replaced by a partial one). Nothing when none did."""
    if not metrics:
        return
    name = "results.partial.json" if "results.json" in folder.existing else "results.json"
    try:
        doc = _results_json(ctx, metrics, options, [name], hashes, base_hash, complete=False)
        write_atomic(folder.stage / name, dumps(doc))
        folder.commit([name])
    except (OSError, EmtError, KeyboardInterrupt) as exc:     # never hide the first error
        _note(f"could not save the partial results: {exc}")
        return
    _note(f"stopped: {', '.join(metrics)} finished, in {folder.path / name} (\"complete\": false)")


def simulate_command(
    strategy: str | None = typer.Option(None, "--strategy",
        help="Strategy name (e.g. rule, dp, mpc); required unless --spec names one."),
    cycle: str | None = _O["cycle"], objective: str | None = _O["objective"],
    estimator: str | None = _O["estimator"], preview: str | None = _O["preview"],
    horizon: int | None = _O["horizon"], vehicle: str | None = _O["vehicle"],
    ahp: str | None = _O["ahp"], mpc_config: str | None = _O["mpc_config"],
    rule_config: str | None = _O["rule_config"], causal: str | None = _O["causal"],
    sensor_noise: bool | None = _O["sensor_noise"], engine_lag: bool | None = _O["engine_lag"],
    rc_battery: bool | None = _O["rc_battery"], seed: int | None = _O["seed"],
    soc0: float | None = _O["soc0"], spec_file: Path | None = _O["spec_file"],
    link: str = typer.Option("inproc", "--link",
        help="inproc (a direct call) or dbc (every message encoded and decoded through "
             "configs/can/emt.dbc: what CAN quantisation alone does)."),
    write_spec: Path | None = typer.Option(None, "--write-spec",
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
                      seed=seed, soc0=soc0)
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
        write_atomic(check_out_file("--write-spec", write_spec), spec.to_toml())
    with ProgressReporter() as bar:
        res = simulate(spec, make_link=make_link, progress=bar.task(f"{spec.label} [stages]", 0))
    doc: dict[str, Any] = {"cycle": res.cycle, "vehicle": res.vehicle, "strategy": spec.label, "link": link,
                           "spec": spec.to_dict(), "spec_hash": spec.spec_hash(),
                           "options": dict(res.options), "metrics": res.metrics}
    if as_json:
        typer.echo(dumps(doc))
        return
    m = doc["metrics"]
    _table({"strategies": {spec.label: m}, "reference": PAPER_REFERENCE,
            "options": {"objective": spec.objective}},
           f"{res.cycle}: {m['n_stages']} stages, vehicle {res.vehicle}, estimator {spec.estimator}",
           tell=False)
    cv = m["constraint_violations"]
    sources = ", ".join(f"{k} {v}" for k, v in m["sources"].items())
    for line in (f"SOC {m['soc_initial']:.3f} -> {m['soc_final']:.4f} (range {m['soc_min']:.4f}-"
                 f"{m['soc_max']:.4f}), projections {cv['projections']}, SOC outside window "
                 f"{cv['soc_outside_window_s']:.0f} s", f"command sources (stages): {sources}"):
        echo_wrapped(line)


def register(app: typer.Typer) -> None:
    app.command("compare")(compare_command)
    app.command("simulate")(simulate_command)
