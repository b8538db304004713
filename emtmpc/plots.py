"""Figures of a strategy comparison (matplotlib, Agg canvas; no pyplot global state).

The quick look for papers and terminals; ``emtmpc.report`` is the interactive one.

* ``soc.png``: SOC against time for every strategy: the whole SOC window on the left, the
  trajectories zoomed on the right with SOC_0 and the DP's final window; cycle and estimator
  named; the SOC the controllers saw dashed when it is an estimate;
* ``powers.png``: the cycle's demand (driving demand, electric demand P_c, speed) on top, then
  engine, machine A, machine B and battery power per strategy on one shared power axis, signs
  in the legend (outside the traces); the lines are the 1 s values, what the plant did (a moving
  average hid every switch of the strategies: ``plot_powers(smooth_s=15)`` draws one, dashed);
* ``engine_map.png``: the engine operating points of each strategy over the BSFC map with the
  external characteristic and the rule-based speed band, every point weighted by the time the
  engine spent there (the paper's fig 10; the DP's grid decisions repeat, so unweighted dots
  hide where the engine works).

Every file is written completely to a temporary file beside the target and then renamed, so a
failure never leaves a half-written PNG behind.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from emtmpc.io import write_atomic
from emtmpc.units import KW, M_S_TO_KMH, RAD_S_TO_RPM

if TYPE_CHECKING:
    from emtmpc.model.emt import EMTModel
    from emtmpc.sim.loop import SimResult

log = logging.getLogger(__name__)

PLOT_FILES = ("soc.png", "powers.png", "engine_map.png")
DPI = 110
SMOOTH_S = 0.0                       # moving-average window of powers.png [s]; 0: none
BIN_RPM, BIN_NM = 25.0, 25.0         # dwell-time bins of engine_map.png
IDLE_TORQUE_NM = 1.0                 # below this the engine counts as idling (no load)
BSFC_LEVELS = (205, 210, 215, 220, 230, 240, 255, 275, 300, 350, 450)   # g/kWh
POWER_TRACES = (   # (plant field, legend label with its sign convention, colour)
    ("p_e", "engine $P_e$ (brake power)", "C3"),
    ("p_a_el", "machine A, electric (< 0: generating)", "C0"),
    ("p_b_el", "machine B, electric (> 0: motoring, < 0: recuperating)", "C2"),
    ("p_s", "battery $P_S$ (> 0: charging)", "C1"),
)


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    path = write_atomic(path, lambda fh: fig.savefig(fh, format="png", dpi=DPI))
    log.info("wrote %s", path)
    return path


# ------------------------------------------------------------------------------ shared facts
def run_facts(results: Mapping[str, SimResult]) -> dict[str, Any]:
    """Cycle, estimator, SOC_0, SOC window and time step shared by the runs (first run's)."""
    res = next(iter(results.values()))
    options = getattr(res, "options", None) or {}
    return {"cycle": getattr(res, "cycle", None), "estimator": options.get("estimator"),
            "soc0": float(res.soc0), "soc_window": tuple(getattr(res, "soc_window", (0.0, 1.0))),
            "dt": float(res.dt), "vehicle": getattr(res, "vehicle", None)}


def dp_final_window(results: Mapping[str, SimResult], half_width: float | None = None
                    ) -> tuple[float, float] | None:
    """The DP's final-SOC window ``SOC_0 +- final_window`` when a DP strategy is among the runs
    (``half_width`` default: :class:`dp_offline.DPSettings`'s), else ``None``."""
    if not any(name.startswith("dp") for name in results):
        return None
    if half_width is None:
        from dp_offline import DPSettings

        half_width = DPSettings().final_window
    soc0 = run_facts(results)["soc0"]
    return soc0 - half_width, soc0 + half_width


def rule_band_rpm() -> tuple[float, float] | None:
    """The rule-based strategy's engine-speed band (the paper's 2700-4200 rpm, fig 10b)."""
    try:
        from emtmpc.control.rule import load_rule_config

        cfg = load_rule_config()
    except Exception as exc:  # noqa: BLE001 -- a figure without the band beats no figure
        from emtmpc.interrupt import reraise_if_interrupted

        reraise_if_interrupted(exc)     # never an interrupt in disguise
        log.warning("rule config unreadable, no speed band drawn: %s", exc)
        return None
    return float(cfg.band_min_rpm), float(cfg.band_max_rpm)


def soc_edges(res: SimResult) -> tuple[np.ndarray, np.ndarray]:
    """SOC at the stage edges t_0 .. t_N (N+1 values) and those times."""
    tr = res.trace
    t = np.concatenate((tr.t, [tr.t[-1] + res.dt])) if tr.t.size else np.zeros(1)
    return t, np.concatenate(([res.soc0], tr.soc_next))


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples, the window shrunk at the ends (so the
    first and last values are averages of the samples that exist, not of zero padding)."""
    x = np.asarray(x, dtype=float)
    if window <= 1 or x.size == 0:
        return x.copy()
    kernel = np.ones(int(window))
    num = np.convolve(x, kernel, mode="same")
    den = np.convolve(np.ones_like(x), kernel, mode="same")
    return num / den


def dwell_points(w_e: np.ndarray, t_e: np.ndarray, dt: float, bin_rpm: float = BIN_RPM,
                 bin_nm: float = BIN_NM) -> dict[str, np.ndarray]:
    """Engine points binned on a (speed, torque) grid: per occupied bin the time-weighted mean
    speed [rpm] and torque [N m] and the time spent there [s]. The stages' times sum to the
    cycle duration; idling (torque below :data:`IDLE_TORQUE_NM`) is flagged per bin."""
    rpm = np.asarray(w_e, dtype=float) * RAD_S_TO_RPM
    t = np.asarray(t_e, dtype=float)
    idle = t < IDLE_TORQUE_NM
    key = np.stack((np.floor(rpm / bin_rpm), np.floor(t / bin_nm), idle.astype(float)), axis=1)
    uniq, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    return {"rpm": np.bincount(inv, weights=rpm) / counts,
            "torque_nm": np.bincount(inv, weights=t) / counts,
            "seconds": counts * float(dt), "idle": uniq[:, 2] > 0.5}


def bsfc_map(model: EMTModel, n_speed: int = 160, n_torque: int = 140) -> dict[str, np.ndarray]:
    """BSFC [g/kWh] of the model's engine on a speed x torque grid below full load (NaN
    elsewhere): fuel rate [g/s] over brake power [kW h/s]."""
    eng = model.engine
    w = np.linspace(eng.w_min, eng.w_max, n_speed)
    t_full = eng.t_max(w)
    tt = np.linspace(0.0, float(np.max(t_full)) * 1.02, n_torque)
    W, T = np.meshgrid(w, tt)
    p = W * T
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = np.where(p > 1.0, eng.fuel_rate(W, T) / p * 3.6e6, np.nan)   # g/s / W -> g/kWh
    bsfc = np.where(eng.t_max(W) >= T, bsfc, np.nan)
    return {"rpm": w * RAD_S_TO_RPM, "torque_nm": tt, "bsfc": bsfc, "full_load_nm": t_full}


def _title_suffix(facts: Mapping[str, Any]) -> str:
    parts = []
    if facts.get("cycle"):
        parts.append(f"cycle {facts['cycle']}")
    if facts.get("estimator"):
        parts.append(f"estimator {facts['estimator']}")
    return ", ".join(parts)


# ----------------------------------------------------------------------------------- soc.png
def plot_soc(results: Mapping[str, SimResult], path: Path,
             dp_window: tuple[float, float] | None = None) -> Path:
    """SOC of every strategy: the whole window (left) and zoomed on the trajectories (right)."""
    facts = run_facts(results)
    lo, hi = facts["soc_window"]
    soc0 = facts["soc0"]
    show_est = facts.get("estimator") not in (None, "truth")
    fig = Figure(figsize=(12, 5.4), layout="constrained")
    ax_all, ax = fig.subplots(1, 2, width_ratios=[1, 4.2])
    s_min, s_max, t_end = soc0, soc0, 0.0
    for i, (name, res) in enumerate(results.items()):
        t, soc = soc_edges(res)
        color = f"C{i}"
        ax.plot(t, soc, lw=1.2, color=color, label=f"{name} (final {soc[-1]:.3f})")
        ax_all.plot(t, soc, lw=0.8, color=color)
        if show_est:
            ax.plot(res.trace.t, res.trace.soc_est, lw=0.8, ls="--", color=color,
                    label=f"{name}: SOC the controller saw")
        s_min, s_max = min(s_min, float(soc.min())), max(s_max, float(soc.max()))
        t_end = max(t_end, float(t[-1]))
    if dp_window is not None:
        s_min, s_max = min(s_min, dp_window[0]), max(s_max, dp_window[1])

    # left: the whole SOC window on a 0..1 scale, the zoomed band marked
    ax_all.axhspan(lo, hi, color="tab:green", alpha=0.12, lw=0)
    for b in (lo, hi):
        ax_all.axhline(b, color="tab:green", lw=1.0)
    pad = max(0.004, 0.08 * (s_max - s_min))
    y0, y1 = s_min - pad, s_max + pad
    ax_all.axhspan(y0, y1, color="k", alpha=0.12, lw=0)
    ax_all.set_ylim(max(0.0, lo - 0.1), min(1.0, hi + 0.1))
    ax_all.set_xlim(0.0, t_end)
    ax_all.set_title(f"SOC window {lo:.2f}-{hi:.2f}", fontsize=10)
    ax_all.set_xlabel("time [s]")
    ax_all.set_ylabel("SOC [-]")
    ax_all.grid(True, alpha=0.3)

    # right: zoomed on the trajectories, SOC_0, the DP's final window, the window if in view
    ax.set_ylim(y0, y1)
    ax.set_xlim(0.0, t_end * 1.05)
    ax.axhline(soc0, color="0.3", ls=":", lw=0.9, label=f"SOC_0 = {soc0:.2f}")
    if dp_window is not None:     # a final condition: a bar just after the last stage, named
        x_win = [t_end * 1.01, t_end * 1.045]          # in the legend (it covers no trajectory)
        ax.fill_between(x_win, *dp_window, color="tab:purple", alpha=0.18, lw=0,
                        label=f"DP final window {dp_window[0]:.2f}-{dp_window[1]:.2f}\n(bar after the end)")
        for b in dp_window:
            ax.plot(x_win, [b, b], color="tab:purple", lw=1.0)
    for b in (lo, hi):
        if y0 <= b <= y1:
            ax.axhline(b, color="tab:green", lw=1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("SOC [-]")
    ax.set_title("zoomed on the trajectories (grey band on the left)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.suptitle("Battery state of charge — " + _title_suffix(facts))
    return _save(fig, path)


# -------------------------------------------------------------------------------- powers.png
def plot_powers(results: Mapping[str, SimResult], path: Path,
                smooth_s: float = SMOOTH_S) -> Path:
    """The cycle's demand on top, then the component powers of each strategy (shared axes)."""
    facts = run_facts(results)
    n = len(results)
    window = max(1, round(smooth_s / facts["dt"])) if smooth_s > 0 else 1
    fig = Figure(figsize=(13, 2.1 * (n + 1) + 1.0), layout="constrained")
    gs = fig.add_gridspec(n + 1, 1)
    top = fig.add_subplot(gs[0])
    # one power axis for the demand and every strategy, so panels compare at a glance
    axes = [fig.add_subplot(gs[i + 1], sharex=top, sharey=top) for i in range(n)]

    first = next(iter(results.values())).trace
    t = first.t
    top.plot(t, first.plant["p_d_demand"] / KW, color="0.15", lw=0.9,
             label="driving demand $P_d$ at the sprockets")
    top.plot(t, first.plant["p_c"] / KW, color="C4", lw=1.2, label="electric demand $P_c$")
    top.axhline(0.0, color="k", lw=0.5)
    top.set_ylabel("power [kW]")
    top.grid(True, alpha=0.3)
    speed = top.twinx()
    speed.plot(t, first.v * M_S_TO_KMH, color="C9", lw=1.0, ls="--", label="speed (right axis)")
    speed.set_ylabel("speed [km/h]")
    handles = top.get_legend_handles_labels()[0] + speed.get_legend_handles_labels()[0]
    top.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.06, 1.0), fontsize=8,
               frameon=False)
    top.set_title(f"demand of {facts.get('cycle') or 'the cycle'} (the same for every strategy)",
                  fontsize=10, loc="left")

    for ax, (name, res) in zip(axes, results.items()):
        tr = res.trace
        for key, label, color in POWER_TRACES:
            y = tr.plant[key] / KW       # the 1 s values: what the plant did, every switch in view
            ax.plot(tr.t, y, lw=0.6, color=color, alpha=0.9, label=label)
            if window > 1:               # the trend, thin and dark, on top
                ax.plot(tr.t, moving_average(y, window), lw=0.8, color=color, alpha=0.9, ls=(0, (4, 2)))
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("power [kW]")
        fuel = (res.metrics or {}).get("fuel_l")
        ax.set_title(name + ("" if fuel is None else f" (fuel {fuel:.2f} L)"), fontsize=10, loc="left")
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelbottom=False)
    if axes:
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False,
                       title=(f"{facts['dt']:g} s values" + (f"; dashed: {smooth_s:g} s moving average"
                                                               if window > 1 else "")),
                       title_fontsize=8)
        axes[-1].tick_params(labelbottom=True)
        axes[-1].set_xlabel("time [s]")
    top.tick_params(labelbottom=False)
    top.set_xlim(float(t[0]) if t.size else 0.0, float(t[-1] + facts["dt"]) if t.size else 1.0)
    fig.suptitle("Powers — " + _title_suffix(facts))
    return _save(fig, path)


# ---------------------------------------------------------------------------- engine_map.png
def _bubble_area(seconds: np.ndarray, s_ref: float) -> np.ndarray:
    return 4.0 + 260.0 * np.asarray(seconds, dtype=float) / s_ref   # marker area [pt^2]


def plot_engine_map(results: Mapping[str, SimResult], model: EMTModel, path: Path,
                    band_rpm: tuple[float, float] | str | None = "rule") -> Path:
    """Per strategy: dwell-time-weighted engine points over the BSFC map. ``band_rpm`` "rule"
    draws the rule-based strategy's speed band from its config; ``None`` draws none."""
    facts = run_facts(results)
    band = rule_band_rpm() if band_rpm == "rule" else band_rpm
    n = max(1, len(results))
    cols = min(n, 2)
    rows = int(np.ceil(n / cols))
    fig = Figure(figsize=(6.4 * cols, 4.6 * rows + 1.1), layout="constrained")
    m = bsfc_map(model)
    eng = model.engine
    pts = {name: dwell_points(res.trace.plant["w_e"], res.trace.plant["t_e"], res.dt)
           for name, res in results.items()}
    s_ref = max(float(p["seconds"].max()) for p in pts.values()) if pts else 1.0
    x0 = eng.w_min * RAD_S_TO_RPM - 150.0      # room for the idle bubbles left of idle speed
    x1 = eng.w_max * RAD_S_TO_RPM + 60.0
    t_top = float(np.max(m["full_load_nm"]))
    axes = []
    for i, (name, res) in enumerate(results.items()):
        ax = fig.add_subplot(rows, cols, i + 1)
        axes.append(ax)
        cs = ax.contour(m["rpm"], m["torque_nm"], m["bsfc"], levels=list(BSFC_LEVELS),
                        colors="0.55", linewidths=0.7, zorder=1)
        ax.plot(m["rpm"], m["full_load_nm"], "k-", lw=1.6, zorder=2)
        p = pts[name]
        spots = _label_spots(cs, p, s_ref, (x0, x1), (-0.06 * t_top, t_top * 1.08))
        ax.clabel(cs, fmt="%d", fontsize=7, inline=True, inline_spacing=2, manual=spots)
        if isinstance(band, tuple):
            ax.axvspan(band[0], band[1], color="0.5", alpha=0.08, lw=0, zorder=0)
            for b in band:
                ax.axvline(b, color="0.35", ls="--", lw=0.8, zorder=1)
        load, idle = ~p["idle"], p["idle"]
        ax.scatter(p["rpm"][load], p["torque_nm"][load], s=_bubble_area(p["seconds"][load], s_ref),
                   color=f"C{i}", alpha=0.55, edgecolors="k", linewidths=0.3, zorder=3)
        ax.scatter(p["rpm"][idle], np.zeros(int(idle.sum())), s=_bubble_area(p["seconds"][idle], s_ref),
                   facecolors="none", edgecolors=f"C{i}", linewidths=1.2, zorder=3)
        idle_s = float(p["seconds"][idle].sum())
        ax.set_xlim(x0, x1)
        ax.set_ylim(-0.06 * t_top, t_top * 1.08)
        ax.set_xlabel("engine speed [rpm]")
        ax.set_ylabel("engine torque [N m]")
        fuel = (res.metrics or {}).get("fuel_l")
        ax.set_title(f"{name}: " + ("" if fuel is None else f"fuel {fuel:.2f} L, ")
                     + f"no load {idle_s:.0f} s", fontsize=10)
        ax.grid(True, alpha=0.25)

    # one legend for the whole figure, below the maps (nothing covers a trace or a label)
    handles = [Line2D([], [], color="k", lw=1.6, label="external characteristic (full load)"),
               Line2D([], [], color="0.55", lw=0.7, label="BSFC contours [g/kWh]")]
    if isinstance(band, tuple):
        handles.append(Line2D([], [], color="0.35", ls="--", lw=0.8,
                              label=f"rule-based speed band {band[0]:.0f}-{band[1]:.0f} rpm"))
    handles.append(Line2D([], [], ls="", marker="o", markerfacecolor="none", markeredgecolor="0.3",
                          markersize=7, label=f"no load (torque < {IDLE_TORQUE_NM:g} N m)"))
    for sec in _reference_seconds(s_ref):
        handles.append(Line2D([], [], ls="", marker="o", color="0.5", alpha=0.6,
                              markersize=float(np.sqrt(_bubble_area(np.array(sec), s_ref))),
                              label=f"{sec:g} s at one point"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(4, len(handles)), fontsize=8,
               frameon=False)
    fig.suptitle(f"Engine operating points, area = time spent ({BIN_RPM:g} rpm x {BIN_NM:g} N m "
                 "bins) — " + _title_suffix(facts))
    return _save(fig, path)


def _label_spots(cs, pts: Mapping[str, np.ndarray], s_ref: float, xlim: tuple[float, float],
                 ylim: tuple[float, float]) -> list[tuple[float, float]]:
    """One label position per contour level: the point of its line farthest from every
    operating-point bubble (distance less the bubble's radius, in axes fractions) and from the
    plot's edges, so that no label sits on a marker."""
    px = (pts["rpm"] - xlim[0]) / (xlim[1] - xlim[0])
    py = (np.where(pts["idle"], 0.0, pts["torque_nm"]) - ylim[0]) / (ylim[1] - ylim[0])
    # bubble radius in axes fractions: area [pt^2] -> radius [pt], over an axes ~330 pt wide
    pr = np.sqrt(_bubble_area(pts["seconds"], s_ref) / np.pi) / 330.0
    # the full-load curve (where every line ends) is avoided too, and so are the labels placed
    fx, fy = _full_load_fractions(cs, xlim, ylim)
    px, py, pr = np.concatenate([px, fx]), np.concatenate([py, fy]), np.concatenate([pr, np.full(fx.size, 0.02)])
    spots: list[tuple[float, float]] = []
    for segs in cs.allsegs:
        verts = [v for v in segs if len(v) > 2]
        if not verts:
            continue
        v = np.concatenate(verts)
        vx = (v[:, 0] - xlim[0]) / (xlim[1] - xlim[0])
        vy = (v[:, 1] - ylim[0]) / (ylim[1] - ylim[0])
        inside = (vx > 0.06) & (vx < 0.94) & (vy > 0.06) & (vy < 0.94)
        if not inside.any():
            continue
        d = np.hypot(vx[:, None] - px[None, :], vy[:, None] - py[None, :]) - pr[None, :]
        clear = d.min(axis=1) if px.size else np.ones(vx.size)
        clear = np.where(inside, clear, -np.inf)
        k = int(np.argmax(clear))
        spots.append((float(v[k, 0]), float(v[k, 1])))
        px, py, pr = np.append(px, vx[k]), np.append(py, vy[k]), np.append(pr, 0.03)
    return spots


def _full_load_fractions(cs, xlim, ylim) -> tuple[np.ndarray, np.ndarray]:
    """The full-load curve drawn on the contour's axes (the thick black line), in axes fractions."""
    ax = cs.axes
    for line in ax.get_lines():
        if line.get_linewidth() >= 1.5:
            x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
            return (x - xlim[0]) / (xlim[1] - xlim[0]), (y - ylim[0]) / (ylim[1] - ylim[0])
    return np.empty(0), np.empty(0)


def _reference_seconds(s_max: float) -> list[float]:
    """Round durations (about s_max/20, s_max/4 and s_max) for the bubble-size legend."""
    nice = np.array([1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000], dtype=float)
    top = float(nice[nice <= max(s_max, 1.0)].max())
    return sorted({float(nice[np.argmin(np.abs(np.log(nice * f / top)))]) for f in (20, 4, 1)})


def write_plots(results: Mapping[str, SimResult], model: EMTModel, out_dir: Path,
                dp_window: tuple[float, float] | str | None = "auto") -> list[Path]:
    """Write the three PNGs of :data:`PLOT_FILES` into ``out_dir`` (created if missing, its
    parent must exist); return their paths. ``dp_window`` "auto": :func:`dp_final_window`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(exist_ok=True)
    if dp_window == "auto":
        dp_window = dp_final_window(results)
    return [plot_soc(results, out_dir / "soc.png", dp_window=dp_window),  # type: ignore[arg-type]
            plot_powers(results, out_dir / "powers.png"),
            plot_engine_map(results, model, out_dir / "engine_map.png")]


__all__ = ["PLOT_FILES", "bsfc_map", "dp_final_window", "dwell_points", "moving_average",
           "plot_engine_map", "plot_powers", "plot_soc", "rule_band_rpm", "run_facts",
           "soc_edges", "write_plots"]
