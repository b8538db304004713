"""`emt estimate`: open-loop SOC-estimation run on a cycle's battery-power profile.

The profile is the cycle's electric demand plus a seeded +-150 kW charge/discharge pattern
(:func:`emtmpc.sim.estimation_run.power_profile_from_cycle`) until the closed loop provides the
battery power a controller actually commands.
"""

from __future__ import annotations

import math

import typer

from emtmpc.cli._common import echo_json
from emtmpc.errors import EmtError

MAX_SOC0_ERROR = 0.5
MAX_BIAS_A = 100.0


def register(app: typer.Typer) -> None:
    app.command("estimate", help="Kalman-filter SOC estimation: accuracy, consistency.")(estimate)


def estimate(
    cycle: str = typer.Option("reference", "--cycle", help="Cycle name (configs/cycles) or CSV path."),
    soc0_error: float = typer.Option(0.1, "--soc0-error", help="Error of the filter's initial SOC guess."),
    bias_a: float = typer.Option(2.0, "--bias-a", help="Current-sensor bias [A]."),
    filter_kind: str = typer.Option("ekf", "--estimator",
                                    help="ekf | ukf | truth (the same option as on compare and simulate)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the sensor noise and the charge pattern."),
    vehicle: str = typer.Option("heavy_tracked", "--vehicle", help="Vehicle config name or path."),
    estimator: str = typer.Option("default", "--estimator-config", help="Estimator config name or path."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output on stdout."),
    traces: bool = typer.Option(False, "--traces", help="With --json: include the time traces."),
) -> None:
    from emtmpc.config import load_vehicle
    from emtmpc.estimation.ekf import KINDS, load_estimator_config
    from emtmpc.model.components import Battery
    from emtmpc.sim.estimation_run import power_profile_from_cycle, run_estimation

    if filter_kind not in KINDS:
        raise EmtError(f"--estimator {filter_kind!r}: unknown; choose one of {', '.join(KINDS)}")
    if not (math.isfinite(soc0_error) and abs(soc0_error) <= MAX_SOC0_ERROR):
        raise EmtError(f"--soc0-error {soc0_error}: must be within +-{MAX_SOC0_ERROR}")
    if not (math.isfinite(bias_a) and abs(bias_a) <= MAX_BIAS_A):
        raise EmtError(f"--bias-a {bias_a}: must be within +-{MAX_BIAS_A} A")
    if seed < 0:
        raise EmtError(f"--seed {seed}: must be >= 0")
    battery = Battery.from_config(load_vehicle(vehicle).battery)
    cfg = load_estimator_config(estimator)
    profile, dt, name = power_profile_from_cycle(cycle, seed=seed)
    res = run_estimation(profile, battery, cfg, kind=filter_kind, soc0_error=soc0_error,
                         bias_a=bias_a, dt=dt, seed=seed)
    res["cycle"] = name
    if not traces:
        res.pop("traces")
    if as_json:
        echo_json(res)
        return

    def pct(v: float | None) -> str:
        return "n/a" if v is None or not math.isfinite(v) else f"{100.0 * v:.3f} %"

    def num(v: float | None, fmt: str = ".2f") -> str:
        return "n/a" if v is None or not math.isfinite(v) else format(v, fmt)

    conv = res["convergence_time_s"]
    rows = [
        ("cycle", f"{name} ({res['n_steps']} steps of {dt:g} s)"),
        ("estimator", filter_kind),
        ("initial SOC true / guess", f"{res['soc0_true']:.3f} / {res['soc0_guess']:.3f}"),
        ("current bias true / final estimate", f"{res['bias_true_a']:.2f} A / {res['bias_est_final_a']:.2f} A"),
        ("samples dropped", str(res["n_invalid"])),
        (f"SOC RMSE after {res['settle_s']:g} s", pct(res["rmse"])),
        (f"SOC max error after {res['settle_s']:g} s", pct(res["max_error"])),
        ("convergence time (|e| < 1 %)", "not converged" if conv is None else f"{conv:g} s"),
        ("NEES mean (dof 3)", num(res["nees_mean"])),
        (f"NEES <= {res['nees_bound']:.2f} (95 %)", pct(res["nees_in_bounds_fraction"])),
        ("SOC-only NEES mean (dof 1)", num(res["nees_soc_mean"])),
        ("target RMSE <= 0.5 %", "met" if res["targets_met"] else "NOT met"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        typer.echo(f"{k:<{width}}  {v}")
