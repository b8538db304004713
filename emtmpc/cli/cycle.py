"""`emt cycle`: inspect drive cycles (`show`) and list the shipped ones (`list`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from emtmpc.cli._common import echo_json
from emtmpc.config import load_patterns, load_vehicle
from emtmpc.cycles import Cycle, Stages, load_cycle, make_stages
from emtmpc.model.longitudinal import Longitudinal
from emtmpc.patterns import PATTERN_NAMES
from emtmpc.resources import shipped_names
from emtmpc.units import M_S_TO_KMH

J_PER_KWH = 3.6e6

cycle_app = typer.Typer(help="Drive cycles: a cycle's figures, the shipped ones.",
                        no_args_is_help=True)


def _load(name: str, vehicle: str, patterns: str) -> tuple[Cycle, Stages]:
    veh = load_vehicle(vehicle)
    body = veh.vehicle
    cyc = load_cycle(name, max_accel_m_s2=body.max_accel_m_s2, max_decel_m_s2=body.max_decel_m_s2,
                     max_speed_kmh=body.max_speed_kmh)
    return cyc, make_stages(cyc, Longitudinal.from_config(body), load_patterns(patterns))


def summary(cyc: Cycle, st: Stages) -> dict[str, Any]:
    """Figures of a cycle: distance, speeds, electric demand and per-pattern time and energy."""
    dt = st.dt
    traction = np.maximum(st.p_d, 0.0) * dt / J_PER_KWH
    braking = np.maximum(-st.p_d, 0.0) * dt / J_PER_KWH
    pats: dict[str, dict[str, float]] = {}
    for i, name in enumerate(PATTERN_NAMES):
        m = st.pattern == i
        count = int(np.count_nonzero(m))
        pats[name] = {"time_share": count / st.n, "time_s": count * dt,
                      "traction_energy_kwh": float(traction[m].sum()),
                      "braking_energy_kwh": float(braking[m].sum())}
    electric = float(st.p_c.sum() * dt / J_PER_KWH)
    return {
        "name": cyc.name,
        "duration_s": cyc.duration_s,
        "distance_km": cyc.distance_m / 1e3,
        "speed_mean_kmh": cyc.distance_m / cyc.duration_s * M_S_TO_KMH,
        "speed_max_kmh": float(cyc.speed_m_s.max() * M_S_TO_KMH),
        "p_elec_mean_kw": float(st.p_c.mean() / 1e3),
        "traction_energy_kwh": float(traction.sum()),
        "braking_energy_kwh": float(braking.sum()),
        "electric_energy_kwh": electric,
        "patterns": pats,
        "n_stages": st.n,
    }


@cycle_app.command("show")
def show(
    name_or_path: str = typer.Argument(..., metavar="NAME_OR_PATH",
                                       help="Shipped cycle name (e.g. reference) or a CSV path."),
    json_out: bool = typer.Option(False, "--json", help="Machine-readable JSON on stdout."),
    vehicle: str = typer.Option("heavy_tracked", "--vehicle", help="Vehicle config (name or path)."),
    patterns: str = typer.Option("default", "--patterns", help="Pattern config (name or path)."),
) -> None:
    """Figures of one cycle: distance, speeds, energies per pattern.

    Duration, distance, mean and maximum speed, electric demand, and the time and traction
    and braking energy of each driving pattern.
    """
    cyc, st = _load(name_or_path, vehicle, patterns)
    s = summary(cyc, st)
    if json_out:
        echo_json(s)
        return
    console = Console()
    # a shipped cycle by its name; a file as the user gave it (the install path helps no one)
    shown = s["name"] if not Path(name_or_path).is_file() else f"{s['name']} ({name_or_path})"
    head = Table(title=escape(f"cycle {shown}"), show_header=False)
    head.add_column("figure")
    head.add_column("value", justify="right")
    head.add_row("duration", f"{s['duration_s']:.0f} s ({s['n_stages']} stages of {cyc.dt:g} s)")
    head.add_row("distance", f"{s['distance_km']:.2f} km")
    head.add_row("mean / max speed", f"{s['speed_mean_kmh']:.1f} / {s['speed_max_kmh']:.1f} km/h")
    head.add_row("mean electric demand", f"{s['p_elec_mean_kw']:.1f} kW")
    head.add_row("traction / braking / electric energy",
                 f"{s['traction_energy_kwh']:.1f} / {s['braking_energy_kwh']:.1f} / "
                 f"{s['electric_energy_kwh']:.1f} kWh")
    console.print(head)
    tab = Table(title="per driving pattern (stage mean speed)")
    for col in ("pattern", "time (s)", "share", "traction (kWh)", "braking (kWh)"):
        tab.add_column(col, justify="left" if col == "pattern" else "right")
    for name, p in s["patterns"].items():
        tab.add_row(name, f"{p['time_s']:.0f}", f"{100 * p['time_share']:.1f} %",
                    f"{p['traction_energy_kwh']:.1f}", f"{p['braking_energy_kwh']:.1f}")
    console.print(tab)


@cycle_app.command("list")
def list_cycles(
    json_out: bool = typer.Option(False, "--json", help="Machine-readable JSON on stdout."),
    vehicle: str = typer.Option("heavy_tracked", "--vehicle", help="Vehicle config (name or path)."),
) -> None:
    """The shipped cycles with their duration, distance and maximum speed."""
    body = load_vehicle(vehicle).vehicle
    rows: list[dict[str, Any]] = []
    for name in shipped_names("cycles"):
        cyc = load_cycle(name, max_accel_m_s2=body.max_accel_m_s2,
                         max_decel_m_s2=body.max_decel_m_s2, max_speed_kmh=body.max_speed_kmh)
        rows.append({"name": name, "duration_s": cyc.duration_s, "distance_km": cyc.distance_m / 1e3,
                     "speed_max_kmh": float(cyc.speed_m_s.max() * M_S_TO_KMH), "path": str(cyc.path)})
    if json_out:
        echo_json(rows)
        return
    tab = Table(title="shipped cycles")
    for col in ("name", "duration (s)", "distance (km)", "max speed (km/h)"):
        tab.add_column(col, justify="left" if col == "name" else "right")
    for r in rows:
        tab.add_row(escape(r["name"]), f"{r['duration_s']:.0f}", f"{r['distance_km']:.2f}",
                    f"{r['speed_max_kmh']:.1f}")
    Console().print(tab)


def register(app: typer.Typer) -> None:
    app.add_typer(cycle_app, name="cycle")
