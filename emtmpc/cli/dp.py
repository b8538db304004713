"""`emt dp`: the paper's DP on one cycle — solve, roll out through the closed loop, save V*."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from emtmpc.cli._common import (
    OutputFolder,
    ProgressReporter,
    check_out_file,
    cycle_list,
    dumps,
    echo_json,
    echo_wrapped,
)
from emtmpc.errors import ConfigError


def dp_command(
    cycle: str = typer.Option("reference", "--cycle", help="Shipped cycle name or CSV path."),
    mode: str = typer.Option("multi", "--mode", help="multi (AHP-weighted V, the paper) or fuel (J1 alone)."),
    soc_grid: int = typer.Option(1001, "--soc-grid", help="SOC grid points over the SOC window."),
    n_speed: int = typer.Option(19, "--n-speed", help="Engine-speed decision points (idle..max)."),
    n_torque: int = typer.Option(21, "--n-torque", help="Engine-torque decision points (0..full load)."),
    vehicle: str = typer.Option("heavy_tracked", "--vehicle", help="Vehicle config name or path."),
    ahp: str = typer.Option("paper", "--ahp", help="AHP preset name or path."),
    out: Path | None = typer.Option(None, "--out", help="Output folder (default results/dp-<cycle>-<mode>)."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
    export_causal: Path | None = typer.Option(
        None, "--export-causal", help="Also fit the MPC's causal SOC cost-to-go from the DP on the "
                                      "--train cycles and write it (.npz) here."),
    train: str | None = typer.Option(
        None, "--train", help="Training cycles for --export-causal, comma-separated (default: every "
                              "shipped cycle except --cycle)."),
) -> None:
    """The paper's DP on a cycle: solve, roll out, save V*.

    Solves the DP (paper eq 18) backwards, rolls its policy out through the closed loop from
    SOC_0 and saves the value function V*(k, SOC), the MPC's oracle terminal cost.
    """
    from dp_offline import DPSettings, artifact, build_problem, solve
    from emtmpc.control.replay import DPReplay
    from emtmpc.io import write_atomic
    from emtmpc.sim.build import build_context
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import spec_from_dict

    settings = DPSettings(soc_points=soc_grid, n_speed=n_speed, n_torque=n_torque, mode=mode)
    train_names = _train_list(train, export_causal, settings)     # checked before any work
    if export_causal is not None:
        check_out_file("--export-causal", export_causal)
    spec = spec_from_dict({"strategy": "dp", "cycle": cycle, "vehicle": vehicle, "ahp": ahp,
                           "objective": "fuel" if mode == "fuel" else "paper"}, where="options")
    ctx = build_context(spec)
    # checked before the DP runs; written only whole (staged inside, renamed at the end)
    folder = OutputFolder("--out", out if out is not None else Path("results") / f"dp-{ctx.cycle.name}-{mode}",
                          default=out is None)
    t0 = time.perf_counter()
    with ProgressReporter() as bar:
        backward = bar.task("DP backward [stages]", ctx.n)
        problem = build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, settings)
        sol = solve(problem, progress=backward)
        backward(ctx.n, ctx.n)
        t_dp = time.perf_counter() - t0
        res = simulate(spec, ctx=ctx, strategy=DPReplay(sol), progress=bar.task("rollout [stages]", ctx.n))
    out = folder.path
    path = out / "value.npz"
    m = res.metrics
    soc0 = ctx.soc0
    v0 = float(__import__("numpy").interp(soc0, problem.soc_grid, sol.value[0]))
    doc = {
        "cycle": ctx.cycle.name, "mode": mode, "soc_points": soc_grid,
        "decisions": int(problem.w_e.size), "n_stages": ctx.n,
        "fuel_g": m["fuel_g"], "fuel_l": m["fuel_l"], "fuel_equiv_g": m["fuel_equiv_g"],
        "soc_final": m["soc_final"],
        "soc_final_in_window": bool(abs(m["soc_final"] - soc0) <= settings.final_window + 1e-9),
        "final_window": [soc0 - settings.final_window, soc0 + settings.final_window],
        "cost_v": m["cost_v"], "value_at_soc0": v0,
        "shortfall_energy_kwh": m.get("shortfall_energy_kwh"),
        "dp_time_s": round(t_dp, 3), "solve_time_s": round(sol.solve_time_s, 3),
        "pairs_per_s": sol.pairs_evaluated / max(sol.solve_time_s, 1e-9),
        "artifact": str(path), "metrics": m,
    }
    if export_causal is not None:
        with ProgressReporter() as bar:      # one DP per training cycle, each with its stages
            bar.note("fitting the causal cost-to-go (one DP per training cycle)")
            doc["causal_costtogo"] = _export_causal(export_causal, ctx, train_names, settings)
    with folder:
        artifact.save(folder.stage / "value.npz", sol, ctx)
        write_atomic(folder.stage / "dp.json", dumps(doc))
        folder.commit()
    if as_json:
        echo_json(doc)
        return
    echo_wrapped(f"DP ({mode}) on {ctx.cycle.name}: {ctx.n} stages x {soc_grid} SOC x {problem.w_e.size} decisions")
    echo_wrapped(f"  fuel {m['fuel_l']:.2f} L ({m['fuel_g']:.0f} g), SOC-corrected {m['fuel_equiv_g']:.0f} g")
    echo_wrapped(f"  final SOC {m['soc_final']:.4f} (window {soc0 - settings.final_window:.2f}-"
               f"{soc0 + settings.final_window:.2f}: {'inside' if doc['soc_final_in_window'] else 'OUTSIDE'})")
    echo_wrapped(f"  V-cost {m['cost_v']:.3f} (V*(0, SOC_0) = {v0:.3f})")
    echo_wrapped(f"  DP {t_dp:.2f} s (solve {sol.solve_time_s:.2f} s, {doc['pairs_per_s']:.3g} pairs/s)")
    echo_wrapped(f"  wrote {path} and {out / 'dp.json'}")


def _train_list(train: str | None, export_causal: Path | None, settings) -> list[str] | None:
    """The --train cycles, validated (each must resolve) before any work starts."""
    if train is None:
        return None
    if export_causal is None:
        raise ConfigError("--train is used only with --export-causal")
    names = cycle_list("--train", train)
    if settings.mode != "multi":
        raise ConfigError(f"--export-causal needs --mode multi (the MPC's objective), not {settings.mode!r}")
    return names


def _export_causal(path: Path, ctx, names: list[str] | None, settings) -> dict:
    """Fit the stationary per-pattern cost-to-go (emtmpc.calibration.costtogo) and save it; its
    metadata records the training cycles' content hashes (a run on one of them refuses it)."""
    from emtmpc.calibration.costtogo import causal_terminal_for

    if settings.mode != "multi":
        raise ConfigError(f"--export-causal needs --mode multi (the MPC's objective), not {settings.mode!r}")
    term = causal_terminal_for(ctx, names, test_stages=ctx.stages, settings=settings)
    saved = term.save(path)
    return {"path": str(saved), "trained_on": term.meta["trained_on"], "hash": term.meta["hash"]}


def register(app: typer.Typer) -> None:
    app.command("dp")(dp_command)
