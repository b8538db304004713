"""The interactive report of a comparison: ONE self-contained HTML file that works offline.

:func:`write_report` renders the results document of ``emt compare`` (the ``results.json``
dict) and the runs behind it (strategy name -> :class:`~emtmpc.sim.loop.SimResult`) into one
HTML file with plotly.js embedded (no CDN, no network request):

* the comparison table, with units and the definitions of its figures;
* SOC with the SOC window and the DP's final window;
* powers of every strategy on shared axes with the driving demand, P_c and the speed, zoomable
  (one zoom moves every panel);
* the engine map: dwell-time-weighted operating points over the BSFC contours;
* the objectives J1, J2, J3 per driving pattern;
* the controllers' step-latency histograms (the MPC's is the one that matters);
* provenance (version, commit, spec hash, date) and every other figure the document holds,
  rendered generically, so that keys added to ``results.json`` later appear without a change
  here.

From a run only ``result.trace`` fields (t, v, soc_next, soc_est, pattern, source,
step_time_s, jn, v_cost), ``trace.plant[...]`` arrays and ``dt``, ``soc0``, ``soc_window``,
``cycle``, ``options``, ``metrics`` are read.
"""

from __future__ import annotations

import html
import json
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from emtmpc.io import write_atomic
from emtmpc.patterns import PATTERN_NAMES
from emtmpc.provenance import git_commit, provenance
from emtmpc.units import KW, M_S_TO_KMH

if TYPE_CHECKING:
    from emtmpc.model.emt import EMTModel
    from emtmpc.sim.loop import SimResult

log = logging.getLogger(__name__)

#: the criteria of V = a1 J1 + a2 J2 + a3 J3 (paper §3.2, configs/ahp): normalised, lower is better
OBJECTIVES = (("J1", "fuel economy"), ("J2", "power reserve"), ("J3", "generating reserve"))
PLOT_IDS = ("plot-soc", "plot-powers", "plot-engine-map", "plot-objectives", "plot-latency")
#: shown when the comparison has a DP and a rule run (or a lossless floor)
OPTIONAL_PLOT_IDS = ("plot-paper",)
_PLOTLY_CONFIG = {"displaylogo": False, "responsive": True,
                  "toImageButtonOptions": {"format": "png", "scale": 2}}


# ------------------------------------------------------------------------ comparison table
@dataclass(frozen=True)
class Column:
    """One column of the comparison table: where its figure is, how it is printed, what it is.
    ``definition`` is a text or ``definition(doc)`` (a text with the run's own figures);
    ``wide``: shown by the CLI only with ``--wide`` (the report shows every column)."""

    key: str
    header: str
    unit: str
    definition: str | Callable[[Mapping[str, Any]], str]
    get: Callable[[str, Mapping[str, Any], Mapping[str, Any]], Any]   # (name, metrics, doc)
    fmt: str
    wide: bool = False

    def cell(self, name: str, m: Mapping[str, Any], doc: Mapping[str, Any]) -> str:
        try:
            value = self.get(name, m, doc)
        except (KeyError, TypeError):
            value = None
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            return "—"
        return fmt_number(value, self.fmt)

    def define(self, doc: Mapping[str, Any]) -> str:
        return self.definition(doc) if callable(self.definition) else self.definition


def fmt_number(value: Any, fmt: str) -> str:
    """``format(value, fmt)`` without a signed zero: "-0.0" and "+0.0" print as "0.0" (a figure
    that rounds to zero has no direction)."""
    text = format(value, fmt)
    if text[:1] in "+-" and not any(ch in "123456789" for ch in text):
        return text[1:]
    return text


def _metric(key: str, *sub: str):
    def get(_name, m, _doc):
        v = m[key]
        for s in sub:
            v = v[s]
        return v
    return get


def _vs(key: str):
    return lambda name, _m, doc: (doc.get(key) or {}).get(name)


def _startup(_name, m, _doc):
    return m.get("startup_ms", m.get("step_time_ms", {}).get("startup"))


def charge_value_g_per_kwh(doc: Mapping[str, Any]) -> float | None:
    """λ of the comparison [g/kWh] (every strategy's metrics carry the same one)."""
    for m in (doc.get("strategies") or {}).values():
        if m.get("charge_value_g_per_kwh") is not None:
            return float(m["charge_value_g_per_kwh"])
    return None


def _equiv_definition(doc: Mapping[str, Any]) -> str:
    from emtmpc.calibration.accounting import fuel_equiv_definition

    return fuel_equiv_definition(charge_value_g_per_kwh(doc))


def _sustain_definition(doc: Mapping[str, Any]) -> str:
    from emtmpc.calibration.accounting import SUSTAIN_WINDOW

    return (f"SOC_end − SOC_0; a run is charge-sustaining when it ends within SOC_0 ± "
            f"{SUSTAIN_WINDOW:g} (the DP's final window); * marks one that is not")


COLUMNS = (
    Column("fuel_g", "fuel", "g", "fuel burnt over the cycle; lower is better", _metric("fuel_g"), ".0f",
           wide=True),
    Column("fuel_l", "fuel", "L", "fuel burnt over the cycle in litres (diesel density of the vehicle "
           "config); lower is better", _metric("fuel_l"), ".2f"),
    Column("cost_v", "V-cost", "-",
           "sum over the cycle of the paper's comprehensive objective V = a1·J1 + a2·J2 + a3·J3 "
           "(normalised J, AHP weights of each stage's offline driving pattern) times dt; the "
           "same yardstick for every strategy, the DP's is its lower bound; lower is better",
           _metric("cost_v"), ".2f"),
    Column("cost_v_vs_dp_pct", "V vs DP", "%",
           "V-cost above the DP's, in % of |V-cost of the DP| (the paper objective's own measure: "
           "the DP minimised V, so no run is below it but by the DP's grid error)",
           _vs("cost_v_vs_dp_pct"), "+.2f"),
    Column("fuel_equiv_g", "corr. fuel", "g", _equiv_definition, _metric("fuel_equiv_g"), ".0f"),
    Column("fuel_equiv_vs_dp_pct", "corr. vs DP", "%",
           "SOC-corrected fuel against the DP's, in % (the fuel objective's own measure; under the "
           "paper objective the DP did not minimise fuel, and a run may burn less by spending the "
           "power and generating reserves V also prices)", _vs("fuel_equiv_vs_dp_pct"), "+.2f"),
    Column("delta_soc", "ΔSOC", "-", _sustain_definition, _metric("delta_soc"), "+.4f"),
    Column("shortfall_energy_kwh", "shortfall", "kWh",
           "driving energy demanded but not delivered (0: the cycle was driven)",
           _metric("shortfall_energy_kwh"), ".3f"),
    Column("controller_errors", "errors", "-",
           "controller steps that raised or returned an invalid command (rule-based fallback used)",
           _metric("controller_errors"), "d"),
    Column("step_median_ms", "step median", "ms", "median wall time of one controller step",
           _metric("step_time_ms", "median"), ".2f", wide=True),
    Column("step_p99_ms", "step p99", "ms", "99th percentile of the controller step time",
           _metric("step_time_ms", "p99"), ".2f", wide=True),
    Column("startup_ms", "startup", "ms",
           "the first step's set-up (solver set-up, compilation), apart from the step statistics",
           _startup, ".1f", wide=True),
)

#: the columns of each objective's own measure, which lead the table under that objective
_LEAD = {"paper": ("cost_v", "cost_v_vs_dp_pct"), "fuel": ("fuel_equiv_g", "fuel_equiv_vs_dp_pct")}


def dp_gaps(metrics: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Each strategy against the run named ``dp``, in %: ``fuel_vs_dp_pct``,
    ``fuel_equiv_vs_dp_pct`` (SOC-corrected fuel) and ``cost_v_vs_dp_pct`` (V-cost, in % of
    |V of the DP|: V is negative when reserve is left). None where there is no DP or no figure."""
    dp = metrics.get("dp")

    def gap(key: str, absolute: bool = False) -> dict[str, float | None]:
        ref = None if dp is None else dp.get(key)
        return {n: (100.0 * (m[key] - ref) / (abs(ref) if absolute else ref)
                    if ref and m.get(key) is not None else None) for n, m in metrics.items()}

    return {"fuel_vs_dp_pct": gap("fuel_g"), "fuel_equiv_vs_dp_pct": gap("fuel_equiv_g"),
            "cost_v_vs_dp_pct": gap("cost_v", absolute=True)}


def objective_of(doc: Mapping[str, Any]) -> str:
    return str((doc.get("options") or {}).get("objective") or doc.get("objective") or "paper")


def comparison_table(doc: Mapping[str, Any], *, wide: bool = True,
                     ) -> tuple[list[str], list[list[str]], list[Column]]:
    """Headers (with units), rows of formatted cells and the columns used, for the strategies of
    ``doc``. The objective's own measure against the DP leads (V-cost under ``paper``, the
    SOC-corrected fuel under ``fuel``), the other beside it. Columns no strategy has a figure
    for are left out; ``wide=False`` leaves out the timing columns and the fuel in grams (the
    CLI's default, to fit 80 columns). A run that is not charge-sustaining is marked ``*``. The
    CLI's table and the report's are this one, so the two never disagree."""
    strategies = doc.get("strategies") or {}
    lead = _LEAD.get(objective_of(doc), _LEAD["paper"])
    ordered = sorted(COLUMNS, key=lambda c: 0 if c.key in ("fuel_g", "fuel_l") else 1 if c.key in lead else 2)
    cols = [c for c in ordered if (wide or not c.wide)
            and any(c.cell(n, m, doc) != "—" for n, m in strategies.items())]
    headers = ["strategy"] + [f"{c.header} {c.unit}" if c.unit != "-" else c.header for c in cols]
    rows = [[name + ("" if m.get("charge_sustaining", True) else " *")]
            + [c.cell(name, m, doc) for c in cols] for name, m in strategies.items()]
    return headers, rows, cols


def story(doc: Mapping[str, Any]) -> list[str]:
    """Two or three sentences that tell what the comparison found, from its own figures: the
    objective and the benchmark's DP; who is how far from the DP in the objective's own measure
    (V-cost under ``paper``, SOC-corrected fuel under ``fuel``), the other beside it; which runs
    do not sustain charge; λ and where it came from."""
    from emtmpc.calibration.accounting import SUSTAIN_WINDOW

    objective = objective_of(doc)
    paper = objective != "fuel"
    st = doc.get("strategies") or {}
    dp = st.get("dp")
    cyc = doc.get("cycle") or "the cycle"

    def pct(x: Any) -> str:
        return "—" if x is None else fmt_number(float(x), "+.2f") + " %"

    if paper:
        first = (f"Objective paper: every run is measured by V = a1·J1 + a2·J2 + a3·J3 (AHP preset "
                 f"{doc.get('ahp') or 'paper'}), which the DP minimised on {cyc}")
    else:
        first = (f"Objective fuel: the DP minimised fuel alone on {cyc}, ending within SOC_0 ± "
                 f"{SUSTAIN_WINDOW:g}")
    if dp:
        eq = dp.get("fuel_equiv_g")
        first += (f" (V-cost {fmt_number(dp['cost_v'], '.2f')}, SOC-corrected fuel "
                  + (f"{eq:.0f} g, " if eq is not None else "") + f"fuel {dp['fuel_l']:.2f} L).")
    else:
        first += "; no DP ran in this comparison, so no gap to it is given."
    out = [first]
    others = [n for n in st if n != "dp"]
    if dp and others:
        own_key, other_key = (("cost_v_vs_dp_pct", "fuel_equiv_vs_dp_pct") if paper
                              else ("fuel_equiv_vs_dp_pct", "cost_v_vs_dp_pct"))
        own, other = doc.get(own_key) or {}, doc.get(other_key) or {}
        other_name = "corrected fuel" if paper else "V-cost"
        gaps = ", ".join(f"{n} {pct(own.get(n))} ({pct(other.get(n))} {other_name})" for n in others)
        second = f"Against the DP in {'V-cost' if paper else 'SOC-corrected fuel'}: {gaps}."
        below = [n for n in others if paper and (other.get(n) is not None and other[n] < 0)]
        if below:
            second += (f" {', '.join(below)} burn{'s' if len(below) == 1 else ''} less corrected fuel "
                       f"than the DP without beating it: the DP minimised V, which prices the power "
                       f"and generating reserves (J2, J3) as well as fuel.")
        out.append(second)
    not_cs = [f"{n} (ΔSOC {fmt_number(m['delta_soc'], '+.4f')})" for n, m in st.items()
              if not m.get("charge_sustaining", True)]
    third = (f"Not charge-sustaining (ending outside SOC_0 ± {SUSTAIN_WINDOW:g}): {', '.join(not_cs)}"
             if not_cs else f"Every run sustains charge (ends within SOC_0 ± {SUSTAIN_WINDOW:g})")
    lam = charge_value_g_per_kwh(doc)
    if lam is not None:
        third += (f"; λ = {lam:.1f} g/kWh, the marginal value of charge of the fuel-optimal DP on "
                  f"this cycle, prices each run's SOC change in the corrected fuel.")
    else:
        third += "; no λ (the fuel DP gave no value of charge), so no corrected fuel."
    out.append(third)
    return out


def j_per_pattern(metrics: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """``j_mean_per_pattern`` as {pattern: {"J1": .., "J2": .., "J3": ..}}, from either form:
    the bare list [J1, J2, J3] per pattern (results.json before the clean-up) or the named
    dict; patterns without stages (None) are left out."""
    out: dict[str, dict[str, float]] = {}
    for pattern, j in (metrics.get("j_mean_per_pattern") or {}).items():
        if j is None:
            continue
        if isinstance(j, Mapping):
            out[pattern] = {k: float(j[k]) for k, _ in OBJECTIVES if j.get(k) is not None}
        else:
            out[pattern] = {k: float(v) for (k, _), v in zip(OBJECTIVES, j) if v is not None}
    return out


# ------------------------------------------------------------------------------- provenance
# ------------------------------------------------------------------------------------ figures
def _facts(doc: Mapping[str, Any], results: Mapping[str, SimResult]) -> dict[str, Any]:
    from emtmpc.plots import run_facts

    facts = run_facts(results) if results else {}
    facts["cycle"] = doc.get("cycle") or facts.get("cycle")
    options = doc.get("options") or {}
    facts["estimator"] = options.get("estimator") or facts.get("estimator")
    return facts


def _layout(**kw: Any) -> dict[str, Any]:
    base = {"template": "plotly_white", "margin": {"l": 60, "r": 20, "t": 60, "b": 50},
            "legend": {"orientation": "h", "y": -0.15}, "hovermode": "x unified"}
    base.update(kw)
    return base


def _soc_figure(results, facts, dp_window):
    import plotly.graph_objects as go

    fig = go.Figure()
    lo, hi = facts["soc_window"]
    soc0 = facts["soc0"]
    s_min = s_max = soc0
    t_end = 0.0
    from emtmpc.plots import soc_edges

    show_est = facts.get("estimator") not in (None, "truth")
    for i, (name, res) in enumerate(results.items()):
        t, soc = soc_edges(res)
        color = _color(i)
        fig.add_trace(go.Scatter(x=t, y=soc, mode="lines", name=f"{name} (final {soc[-1]:.3f})",
                                 line={"color": color, "width": 1.6}, legendgroup=name))
        if show_est:
            fig.add_trace(go.Scatter(x=res.trace.t, y=res.trace.soc_est, mode="lines",
                                     name=f"{name}: SOC the controller saw", legendgroup=name,
                                     line={"color": color, "width": 1, "dash": "dash"}))
        s_min, s_max = min(s_min, float(soc.min())), max(s_max, float(soc.max()))
        t_end = max(t_end, float(t[-1]))
    fig.add_hrect(y0=lo, y1=hi, fillcolor="green", opacity=0.07, line_width=0, layer="below")
    for b, txt in ((lo, f"SOC window min {lo:.2f}"), (hi, f"SOC window max {hi:.2f}")):
        fig.add_hline(y=b, line={"color": "green", "width": 1.5}, annotation_text=txt,
                      annotation_position="top left" if b == lo else "bottom left")
    # SOC_0 and the DP's final window are named in the legend, never by a label on the plot
    # (a label there sits on the trajectories, which all start at SOC_0 and end near the window)
    fig.add_hline(y=soc0, line={"color": "grey", "width": 1, "dash": "dot"})
    fig.add_trace(go.Scatter(x=[None], y=[None], mode="lines", name=f"SOC_0 = {soc0:.2f}",
                             line={"color": "grey", "width": 1, "dash": "dot"}))
    if dp_window is not None:      # a bar just right of the last stage: where the runs end
        fig.add_shape(type="rect", x0=t_end * 1.01, x1=t_end * 1.045, y0=dp_window[0],
                      y1=dp_window[1], fillcolor="purple", opacity=0.25, line_width=1,
                      line_color="purple")
        fig.add_trace(go.Scatter(x=[None], y=[None], mode="markers",
                                 name=f"DP final window {dp_window[0]:.2f}–{dp_window[1]:.2f} (bar at the end)",
                                 marker={"symbol": "square", "size": 12, "color": "rgba(128,0,128,0.35)",
                                         "line": {"color": "purple", "width": 1}}))
        s_min, s_max = min(s_min, dp_window[0]), max(s_max, dp_window[1])
    pad = max(0.004, 0.08 * (s_max - s_min))
    zoom = [s_min - pad, s_max + pad]
    whole = [max(0.0, lo - 0.05), min(1.0, hi + 0.05)]
    fig.update_layout(**_layout(
        title=f"Battery SOC — cycle {facts.get('cycle')}, estimator {facts.get('estimator')}",
        height=480, xaxis={"title": "time [s]", "range": [0, t_end * 1.05]},
        yaxis={"title": "SOC [-]", "range": zoom},
        updatemenus=[{"type": "buttons", "direction": "right", "x": 1.0, "xanchor": "right",
                      "y": 1.12, "buttons": [
                          {"label": "zoom on the trajectories", "method": "relayout",
                           "args": [{"yaxis.range": zoom}]},
                          {"label": "whole SOC window", "method": "relayout",
                           "args": [{"yaxis.range": whole}]}]}]))
    return fig


_POWER_TRACES = (("p_e", "engine P_e"),
                 ("p_a_el", "machine A el. (< 0 generating)"),
                 ("p_b_el", "machine B el. (> 0 motoring)"),
                 ("p_s", "battery P_S (> 0 charging)"))
_POWER_COLORS = {"p_e": "#d62728", "p_a_el": "#1f77b4", "p_b_el": "#2ca02c", "p_s": "#ff7f0e"}


def _powers_figure(results, facts):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    names = list(results)
    n = len(names)
    fig = make_subplots(rows=n + 1, cols=1, shared_xaxes=True, vertical_spacing=0.035,
                        specs=[[{"secondary_y": True}]] + [[{}]] * n,
                        subplot_titles=[(f"demand of {facts.get('cycle') or 'the cycle'} "
                                         "(the same for every strategy)")]
                        + [f"{nm}: component powers" for nm in names])
    first = results[names[0]].trace
    fig.add_trace(go.Scatter(x=first.t, y=first.plant["p_d_demand"] / KW, name="driving demand P_d",
                             line={"color": "#222", "width": 1}), row=1, col=1)
    fig.add_trace(go.Scatter(x=first.t, y=first.plant["p_c"] / KW, name="electric demand P_c",
                             line={"color": "#9467bd", "width": 1.5}), row=1, col=1)
    fig.add_trace(go.Scatter(x=first.t, y=first.v * M_S_TO_KMH, name="speed [km/h] (right axis)",
                             line={"color": "#17becf", "width": 1, "dash": "dash"}),
                  row=1, col=1, secondary_y=True)
    for r, name in enumerate(names, start=2):
        tr = results[name].trace
        for key, label in _POWER_TRACES:
            fig.add_trace(go.Scatter(x=tr.t, y=tr.plant[key] / KW, name=label, legendgroup=key,
                                     showlegend=r == 2, line={"color": _POWER_COLORS[key], "width": 1},
                                     hovertemplate=f"{name}: %{{y:.0f}} kW<extra>{label}</extra>"),
                          row=r, col=1)
    for r in range(1, n + 2):   # one power axis: every panel zooms and scales with the first
        fig.update_yaxes(title_text="power [kW]", row=r, col=1, **({"matches": "y"} if r > 1 else {}))
    v_max = float(np.max(first.v)) * M_S_TO_KMH if first.n else 1.0
    fig.update_yaxes(title_text="speed [km/h]", row=1, col=1, secondary_y=True, showgrid=False,
                     range=[0.0, 1.05 * max(v_max, 1.0)], tickmode="auto")
    fig.update_xaxes(title_text="time [s]", row=n + 1, col=1)
    fig.update_layout(**_layout(height=230 * (n + 1) + 80, margin={"l": 60, "r": 20, "t": 40, "b": 50},
                                legend={"orientation": "v", "x": 1.06, "y": 1.0, "yanchor": "top"}))
    return fig


def _engine_figure(results, model, band_rpm):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from emtmpc.plots import (
        BIN_NM,
        BIN_RPM,
        BSFC_LEVELS,
        IDLE_TORQUE_NM,
        bsfc_map,
        dwell_points,
    )

    names = list(results)
    cols = min(2, len(names))
    rows = math.ceil(len(names) / cols)
    pts = {nm: dwell_points(results[nm].trace.plant["w_e"], results[nm].trace.plant["t_e"],
                            results[nm].dt) for nm in names}
    s_ref = max(float(p["seconds"].max()) for p in pts.values())
    fig = make_subplots(rows=rows, cols=cols, shared_xaxes="all", shared_yaxes="all",
                        horizontal_spacing=0.06, vertical_spacing=0.12 / rows,
                        subplot_titles=[f"{nm}: no load {float(pts[nm]['seconds'][pts[nm]['idle']].sum()):.0f} s"
                                        for nm in names])
    m = bsfc_map(model) if model is not None else None
    every = (np.concatenate([p["rpm"] for p in pts.values()]),
             np.concatenate([np.where(p["idle"], 0.0, p["torque_nm"]) for p in pts.values()]))
    iso = _iso_lines(m, BSFC_LEVELS, avoid=every) if m is not None else None
    sizeref = 2.0 * s_ref / 40.0 ** 2           # plotly "area" mode: the longest dwell ~40 px wide
    for i, nm in enumerate(names):
        r, c = i // cols + 1, i % cols + 1
        first = i == 0
        if m is not None:
            assert iso is not None            # computed above whenever there is a map
            fig.add_trace(go.Scatter(x=iso["x"], y=iso["y"], mode="lines",
                                     line={"color": "#aaa", "width": 0.8}, hoverinfo="skip",
                                     name="BSFC contours [g/kWh]", showlegend=first,
                                     legendgroup="bsfc"), row=r, col=c)
            fig.add_trace(go.Scatter(x=iso["label_x"], y=iso["label_y"], mode="text",
                                     text=iso["label"], textfont={"size": 10, "color": "#666"},
                                     hoverinfo="skip", showlegend=False, legendgroup="bsfc"),
                          row=r, col=c)
            fig.add_trace(go.Scatter(x=m["rpm"], y=m["full_load_nm"], mode="lines",
                                     line={"color": "black", "width": 2}, legendgroup="full",
                                     name="external characteristic (full load)", showlegend=first),
                          row=r, col=c)
        if band_rpm is not None:
            y_top = float(np.max(m["full_load_nm"])) if m is not None else 1.0
            for k, b in enumerate(band_rpm):
                fig.add_trace(go.Scatter(x=[b, b], y=[0, y_top * 1.05], mode="lines",
                                         line={"color": "#555", "dash": "dash", "width": 1},
                                         legendgroup="band", showlegend=first and k == 0,
                                         name=f"rule-based speed band {band_rpm[0]:.0f}–{band_rpm[1]:.0f} rpm",
                                         hoverinfo="skip"), row=r, col=c)
        p = pts[nm]
        for idle, label, symbol in ((False, "operating points", "circle"),
                                    (True, f"no load (< {IDLE_TORQUE_NM:g} N m)", "circle-open")):
            sel = p["idle"] == idle
            if not np.any(sel):
                continue
            fig.add_trace(go.Scatter(
                x=p["rpm"][sel], y=np.where(idle, 0.0, p["torque_nm"][sel]), mode="markers",
                name=f"{nm}: {label}", legendgroup=nm,
                marker={"size": p["seconds"][sel], "sizemode": "area", "sizeref": sizeref,
                        "sizemin": 2, "color": _color(i), "opacity": 0.6, "symbol": symbol,
                        "line": {"width": 1 if idle else 0.5, "color": _color(i) if idle else "#333"}},
                customdata=p["seconds"][sel],
                hovertemplate="%{x:.0f} rpm, %{y:.0f} N m: %{customdata:.0f} s<extra>" + nm + "</extra>"),
                row=r, col=c)
    if m is not None:
        t_top = float(np.max(m["full_load_nm"]))
        fig.update_yaxes(range=[-0.06 * t_top, 1.08 * t_top])
        fig.update_xaxes(range=[float(m["rpm"][0]) - 150.0, float(m["rpm"][-1]) + 60.0])
    fig.update_xaxes(title_text="engine speed [rpm]", row=rows)
    fig.update_yaxes(title_text="engine torque [N m]", col=1)
    fig.update_layout(**_layout(
        title=f"Engine operating points over the BSFC map; marker area = time spent "
              f"({BIN_RPM:g} rpm × {BIN_NM:g} N m bins)", height=430 * rows + 160,
        hovermode="closest"))
    return fig


def _iso_lines(m: Mapping[str, np.ndarray], levels,
               avoid: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, list]:
    """BSFC contour lines as one polyline (None-separated) and a label per level. Lines rather
    than plotly contour traces: plotly spaces contour levels evenly, and one contour trace per
    level per panel would embed the whole BSFC grid dozens of times. Each label sits at the
    point of its line farthest from the operating points ``avoid`` (rpm, N m) and from the
    edges, so that no label covers a marker."""
    import contourpy

    gen = contourpy.contour_generator(m["rpm"], m["torque_nm"], np.ma.masked_invalid(m["bsfc"]),
                                      line_type=contourpy.LineType.Separate)
    xs: list = []
    ys: list = []
    lx: list[float] = []
    ly: list[float] = []
    lab: list[str] = []
    for level in levels:
        lines = [np.asarray(seg, dtype=float) for seg in gen.lines(float(level))
                 if seg is not None and len(seg) > 1]
        for seg in lines:
            xs += [*np.round(seg[:, 0], 1).tolist(), None]
            ys += [*np.round(seg[:, 1], 1).tolist(), None]
        if lines:
            v = np.concatenate(lines)
            sx = float(np.ptp(m["rpm"])) or 1.0
            sy = float(np.nanmax(m["torque_nm"])) or 1.0
            fx = (v[:, 0] - float(m["rpm"][0])) / sx
            fy = v[:, 1] / sy
            inside = (fx > 0.05) & (fx < 0.95) & (fy > 0.05) & (fy < 0.95)
            # away from the operating points, the full-load curve (where the lines end) and the
            # labels placed so far
            ax_ = np.concatenate([avoid[0] if avoid is not None else np.empty(0), m["rpm"], lx])
            ay_ = np.concatenate([avoid[1] if avoid is not None else np.empty(0), m["full_load_nm"], ly])
            d = np.hypot(fx[:, None] - (ax_[None, :] - float(m["rpm"][0])) / sx,
                         fy[:, None] - ay_[None, :] / sy).min(axis=1)
            score = np.where(inside, d, -1.0 + d)
            at = v[int(np.argmax(score))] if score.size else v[0]
            lx.append(float(at[0]))
            ly.append(float(at[1]))
            lab.append(f"{level:g}")
    return {"x": xs, "y": ys, "label_x": lx, "label_y": ly, "label": lab}


def _objectives_figure(doc):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=1, cols=3, subplot_titles=[f"{k} {label}" for k, label in OBJECTIVES])
    for i, (name, m) in enumerate((doc.get("strategies") or {}).items()):
        per = j_per_pattern(m)
        patterns = [p for p in PATTERN_NAMES if p in per] + [p for p in per if p not in PATTERN_NAMES]
        for c, (k, _label) in enumerate(OBJECTIVES, start=1):
            fig.add_trace(go.Bar(x=patterns, y=[per[p].get(k) for p in patterns], name=name,
                                 legendgroup=name, showlegend=c == 1, marker_color=_color(i),
                                 hovertemplate=f"{name}, %{{x}}: {k} = %{{y:.4f}}<extra></extra>"),
                          row=1, col=c)
    fig.update_xaxes(title_text="driving pattern")
    fig.update_yaxes(title_text="mean normalised objective (lower is better)", col=1)
    fig.update_layout(**_layout(title="Objectives per driving pattern: mean of the normalised J over "
                                      "the pattern's stages (J2, J3 < 0: reserve left)",
                                barmode="group", height=440, hovermode="closest"))
    return fig


def _latency_figure(results):
    import plotly.graph_objects as go

    fig = go.Figure()
    any_mpc = any("mpc" in nm for nm in results)
    samples = {nm: res.trace.step_time_s[1:] * 1e3 for nm, res in results.items()}
    pos = np.concatenate([s[s > 0] for s in samples.values()] or [np.ones(1)])
    lo = max(float(pos.min()) if pos.size else 1e-3, 1e-4)
    hi = max(float(pos.max()) if pos.size else 1.0, lo * 10)
    edges = np.geomspace(lo, hi * 1.0001, 61)
    for i, (nm, ms) in enumerate(samples.items()):
        counts, _ = np.histogram(np.clip(ms, lo, None), bins=edges)
        first_ms = float(results[nm].trace.step_time_s[0] * 1e3) if results[nm].trace.n else 0.0
        fig.add_trace(go.Scatter(
            x=edges, y=np.append(counts, counts[-1] if counts.size else 0), mode="lines",
            line={"shape": "hv", "color": _color(i), "width": 1.5}, fill="tozeroy", opacity=0.5,
            name=f"{nm} (median {_ms(np.median(ms))}, p99 {_ms(np.percentile(ms, 99))}; "
                 f"first step {_ms(first_ms)}, not counted)" if ms.size else nm,
            visible=True if (not any_mpc or "mpc" in nm) else "legendonly"))
    fig.update_layout(**_layout(
        title="Controller step latency (wall time of one step, the first step left out)"
              + ("; click a legend entry to show the others" if any_mpc else ""),
        xaxis={"title": "step time [ms]", "type": "log"}, yaxis={"title": "steps"}, height=420,
        hovermode="closest"))
    return fig


def _paper_figure(doc):
    """The paper-fidelity figures as a chart: fuel [L] of each DP and rule run of this cycle and
    the lossless floor, beside the paper's DP and rule (its own vehicle and cycle), with the
    saving of the DP over each rule."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    ap = doc.get("against_paper") or {}
    ref = doc.get("reference") or {}
    comps = ap.get("comparisons") or []
    if not comps and "lossless_floor_l" not in ap:
        return None
    st = doc.get("strategies") or {}
    here = {}
    for c in comps:
        here[c["dp_label"]] = c["dp_l"]
        here[c["rule"]] = c["rule_l"]
    names = list(here) + (["lossless floor"] if "lossless_floor_l" in ap else [])
    values = list(here.values()) + ([ap["lossless_floor_l"]] if "lossless_floor_l" in ap else [])
    equiv = [None] * len(names)
    for i, nm in enumerate(names):
        key = {"lossless floor": None}.get(nm, nm)
        m = st.get(key) or (st.get("dp") if nm.startswith("DP (") and "fuel only" not in nm else
                            st.get("dp-fuel") if nm.startswith("DP (fuel") else None)
        if m and m.get("fuel_equiv_g") is not None and m.get("fuel_g"):
            equiv[i] = m["fuel_l"] * m["fuel_equiv_g"] / m["fuel_g"]
    fig = make_subplots(rows=1, cols=2, column_widths=[0.65, 0.35], horizontal_spacing=0.12,
                        subplot_titles=[f"this cycle ({doc.get('cycle')})",
                                        "the paper (§6.2, its own vehicle and cycle)"])
    colors = ["#7f7f7f" if n == "lossless floor" else "#9467bd" if n.startswith("DP") else "#ff7f0e"
              for n in names]
    fig.add_trace(go.Bar(x=names, y=values, marker_color=colors, name="fuel [L]",
                         text=[f"{v:.2f} L" for v in values], textposition="outside",
                         hovertemplate="%{x}: %{y:.2f} L<extra></extra>"), row=1, col=1)
    if any(e is not None for e in equiv):
        fig.add_trace(go.Scatter(x=names, y=equiv, mode="markers", name="SOC-corrected fuel [L]",
                                 marker={"symbol": "diamond", "size": 11, "color": "#222"},
                                 hovertemplate="%{x}: %{y:.2f} L corrected<extra></extra>"), row=1, col=1)
    if ref:
        fig.add_trace(go.Bar(x=["paper DP", "paper rule-based"], y=[ref["paper_dp_l"], ref["paper_rule_l"]],
                             marker_color=["#9467bd", "#ff7f0e"], name="paper [L]", showlegend=False,
                             text=[f"{ref['paper_dp_l']:.2f} L", f"{ref['paper_rule_l']:.2f} L"],
                             textposition="outside"), row=1, col=2)
        fig.add_annotation(text=f"saving {ref['paper_saving_pct']:.1f} %", showarrow=False, row=1, col=2,
                           x=0.5, y=ref["paper_rule_l"] * 1.12, xref="x2", yref="y2")
    lines = [f"{c['dp_label']} vs {c['rule']}: {fmt_number(c['saving_equiv_pct'], '+.1f')} % saving "
             "(SOC-corrected)" for c in comps]
    top = max([*values, ref.get("paper_rule_l", 0.0)]) if values else 1.0
    fig.update_yaxes(title_text="fuel [L]", range=[0, max(values or [1.0]) * 1.25], row=1, col=1)
    fig.update_yaxes(range=[0, ref.get("paper_rule_l", top) * 1.25], row=1, col=2)
    fig.update_layout(**_layout(title={"text": "<br>".join(lines) or "fuel against the paper", "y": 0.98,
                                       "yanchor": "top"}, height=500, hovermode="closest",
                                margin={"l": 60, "r": 20, "t": 40 + 24 * max(1, len(lines)) + 30, "b": 60}))
    return fig


def _ms(x: float) -> str:
    return f"{x:.3g} ms" if x < 1000 else f"{x / 1e3:.1f} s"


def _color(i: int) -> str:
    palette = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
               "#7f7f7f", "#bcbd22", "#17becf")
    return palette[i % len(palette)]


# --------------------------------------------------------------------------------- HTML parts
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _scalar(v: Any) -> str:
    if isinstance(v, float):
        return "—" if not math.isfinite(v) else format(v, ".6g")
    if v is None:
        return "—"
    return str(v)


def _kv_table(d: Mapping[str, Any], cls: str = "kv") -> str:
    """A nested dict as nested key/value tables (lists of scalars inline)."""
    rows = []
    for k, v in d.items():
        if isinstance(v, Mapping):
            cell = _kv_table(v, cls) if v else "—"
        elif isinstance(v, (list, tuple)) and all(not isinstance(x, (Mapping, list, tuple)) for x in v):
            cell = _e(", ".join(_scalar(x) for x in v)) or "—"
        elif isinstance(v, (list, tuple)):
            cell = "<br>".join(_kv_table(x, cls) if isinstance(x, Mapping) else _e(_scalar(x)) for x in v)
        else:
            cell = _e(_scalar(v))
        rows.append(f"<tr><th>{_e(k)}</th><td>{cell}</td></tr>")
    return f'<table class="{cls}">' + "".join(rows) + "</table>"


def _comparison_html(doc) -> str:
    headers, rows, cols = comparison_table(doc)
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(
        f'<td class="{"name" if j == 0 else "num"}" data-key="{_e("strategy" if j == 0 else cols[j - 1].key)}">'
        f"{_e(cell)}</td>" for j, cell in enumerate(row)) + "</tr>" for row in rows)
    defs = "".join(f"<dt>{_e(h)}</dt><dd>{_e(c.define(doc))}</dd>" for h, c in zip(headers[1:], cols))
    return (f'<table id="comparison-table" class="cmp"><thead><tr>{head}</tr></thead>'
            f"<tbody>{body}</tbody></table><dl class=\"defs\">{defs}</dl>")


def _sources_html(results) -> str:
    """How each strategy's commands came about (the controller's path, fallbacks), from the trace."""
    counts = {nm: dict(zip(*np.unique(res.trace.source.astype(str), return_counts=True)))
              for nm, res in results.items()}
    kinds = sorted({k for c in counts.values() for k in c})
    head = "".join(f"<th>{_e(k)}</th>" for k in kinds)
    body = "".join(f"<tr><td class=\"name\">{_e(nm)}</td>"
                   + "".join(f'<td class="num">{int(c.get(k, 0))}</td>' for k in kinds) + "</tr>"
                   for nm, c in counts.items())
    return (f'<table id="sources-table" class="cmp"><thead><tr><th>strategy</th>{head}</tr></thead>'
            f"<tbody>{body}</tbody></table>")


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1400px;
padding:0 1.5em 3em;color:#222;line-height:1.4}
h1{font-size:1.5em;margin-top:1em}h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #ddd}
table.cmp{border-collapse:collapse;margin:.5em 0}table.cmp th,table.cmp td{padding:.25em .7em;
border-bottom:1px solid #e3e3e3}table.cmp th{background:#f4f4f4;text-align:right}
table.cmp th:first-child{text-align:left}td.num{text-align:right;font-variant-numeric:tabular-nums;
white-space:nowrap}td.name{font-weight:600}table.kv{border-collapse:collapse;font-size:.9em}
table.kv th{text-align:left;font-weight:500;color:#555;padding:.1em .8em .1em 0;vertical-align:top}
table.kv td{padding:.1em 0}dl.defs{display:grid;grid-template-columns:max-content auto;gap:.2em 1em;
font-size:.9em}dl.defs dt{font-weight:600}dl.defs dd{margin:0}.plot{width:100%}
details{margin:.5em 0}summary{cursor:pointer;color:#1f5fa0}pre{background:#f7f7f7;padding:1em;
overflow:auto;font-size:.8em}.note{color:#666;font-size:.9em}
#story{background:#f3f6fa;border-left:4px solid #1f5fa0;padding:.4em 1em;margin:1em 0}
#story p{margin:.4em 0}.sub{color:#555;margin-top:-.6em}
"""


def render_report(doc: Mapping[str, Any], results: Mapping[str, SimResult], *,
                  model: EMTModel | None = None,
                  dp_window: tuple[float, float] | str | None = "auto",
                  band_rpm: tuple[float, float] | str | None = "rule") -> str:
    """The report's HTML text (see :func:`write_report`)."""
    import plotly.io as pio
    import plotly.offline

    from emtmpc.plots import dp_final_window, rule_band_rpm

    if not results:
        raise ValueError("write_report needs at least one run")
    facts = _facts(doc, results)
    if dp_window == "auto":
        dp_window = doc.get("dp_final_window") or dp_final_window(results)
    if band_rpm == "rule":
        band_rpm = rule_band_rpm()
    if model is None:
        model = _model_for(doc)
    figures = {
        "plot-soc": _soc_figure(results, facts, dp_window),
        "plot-powers": _powers_figure(results, facts),
        "plot-engine-map": _engine_figure(results, model, band_rpm),
        "plot-objectives": _objectives_figure(doc),
        "plot-latency": _latency_figure(results),
    }
    paper_fig = _paper_figure(doc)
    if paper_fig is not None:
        figures["plot-paper"] = paper_fig
    div = {pid: pio.to_html(fig, include_plotlyjs=False, full_html=False, div_id=pid,
                            config=_PLOTLY_CONFIG, default_width="100%")
           for pid, fig in figures.items()}

    prov = doc.get("provenance")
    prov_note = ""
    if not prov:
        prov = provenance()
        prov_note = ('<p class="note">results.json has no provenance block; these figures were '
                     "taken when the report was written.</p>")
    title = f"emtmpc comparison — {facts.get('cycle') or 'cycle'}"
    run_facts = {k: v for k, v in doc.items() if not isinstance(v, (Mapping, list, tuple))}
    known = {"strategies", "fuel_vs_dp_pct", "fuel_equiv_vs_dp_pct", "cost_v_vs_dp_pct", "provenance"}
    others = {k: v for k, v in doc.items() if isinstance(v, (Mapping, list, tuple)) and k not in known}
    per_strategy = "".join(f"<details><summary>{_e(nm)}: every figure</summary>{_kv_table(m)}</details>"
                           for nm, m in (doc.get("strategies") or {}).items())
    raw = json.dumps(doc, indent=2, default=_json_default)

    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{_CSS}</style>",
        # plotly.js itself, once, inline: the file needs no network
        f'<script type="text/javascript">{plotly.offline.get_plotlyjs()}</script>',
        "</head><body>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="sub">objective <b>{_e(objective_of(doc))}</b> · {_e(doc.get("n_stages", "?"))} stages · '
        f'vehicle {_e(doc.get("vehicle", "?"))} · estimator {_e(facts.get("estimator"))}</p>',
        '<section id="story">' + "".join(f"<p>{_e(line)}</p>" for line in story(doc)) + "</section>",
        '<section id="comparison"><h2>Comparison</h2>', _comparison_html(doc),
        "<h3>Command sources (stages per source)</h3>", _sources_html(results), "</section>",
        f'<section id="run"><h2>Run</h2>{_kv_table(run_facts)}</section>',
        f'<section id="provenance"><h2>Provenance</h2>{_kv_table(prov)}{prov_note}</section>',
        '<section id="soc"><h2>State of charge</h2>', div["plot-soc"], "</section>",
        ('<section id="powers"><h2>Powers</h2><p class="note">Drag to zoom: every panel follows '
         "(one time axis, one power axis); double-click to reset; click a legend entry to hide "
         "that power in every panel.</p>"), div["plot-powers"], "</section>",
        '<section id="engine"><h2>Engine map</h2>', div["plot-engine-map"], "</section>",
        '<section id="objectives"><h2>Objectives per driving pattern</h2>',
        ('<p class="note">J1 fuel economy (fuel and SOC terms), J2 power reserve, J3 generating '
         "reserve, normalised as in the paper (eq 12-14); V = a1·J1 + a2·J2 + a3·J3.</p>"),
        div["plot-objectives"], "</section>",
        '<section id="latency"><h2>Step latency</h2>', div["plot-latency"], "</section>",
        ('<section id="paper"><h2>Against the paper</h2><p class="note">The paper (§6.2) compares '
         "its DP with a rule-based strategy on its own vehicle and cycle; here the same comparison "
         "on this cycle, in SOC-corrected fuel, with the lossless floor no strategy can beat.</p>"
         + div["plot-paper"] + "</section>") if "plot-paper" in div else "",
        f'<section id="details"><h2>Every figure</h2>{per_strategy}'
        + "".join(f"<details><summary>{_e(k)}</summary>{_kv_table(v) if isinstance(v, Mapping) else _e(v)}"
                  "</details>" for k, v in others.items())
        + f"<details><summary>results.json</summary><pre>{_e(raw)}</pre></details></section>",
        "</body></html>",
    ]
    return "\n".join(parts)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _model_for(doc: Mapping[str, Any]) -> EMTModel | None:
    """The vehicle model named in ``doc`` (for the BSFC map), or None if it cannot be loaded."""
    name = doc.get("vehicle")
    if not name:
        return None
    try:
        from emtmpc.config import load_vehicle
        from emtmpc.model.emt import EMTModel

        return EMTModel.from_config(load_vehicle(name))
    except Exception as exc:  # noqa: BLE001 -- the report goes on without the BSFC contours
        from emtmpc.interrupt import reraise_if_interrupted

        reraise_if_interrupted(exc)     # never an interrupt in disguise
        log.warning("vehicle %r not loadable, engine map without BSFC contours: %s", name, exc)
        return None


def write_report(path: Path | str, doc: Mapping[str, Any], results: Mapping[str, SimResult], *,
                 model: EMTModel | None = None,
                 dp_window: tuple[float, float] | str | None = "auto",
                 band_rpm: tuple[float, float] | str | None = "rule") -> Path:
    """Write the comparison report to ``path`` (one HTML file, plotly.js inline, works offline).

    ``doc``: the results.json dict of ``emt compare``; ``results``: strategy name ->
    SimResult of the same runs. ``model``: the vehicle model for the BSFC map (default: loaded
    from ``doc["vehicle"]``). ``dp_window``: the DP's final SOC window (lo, hi) to draw; "auto"
    takes ``doc["dp_final_window"]`` or SOC_0 +- DPSettings().final_window when a "dp*" strategy
    ran; None draws none. ``band_rpm``: the rule-based speed band; "rule" reads it from the rule
    config. The file is written to a temporary file and renamed (never half-written); its folder
    must exist.
    """
    text = render_report(doc, results, model=model, dp_window=dp_window, band_rpm=band_rpm)
    out = write_atomic(Path(path), text)
    log.info("wrote %s (%.1f MB)", out, len(text) / 1e6)
    return out


# ------------------------------------------------------------------------ robustness matrix
def write_robustness_report(path: Path | str, doc: Mapping[str, Any]) -> Path:
    """The case matrix of ``emt robustness`` (its JSON document) as one self-contained HTML
    page: the heatmap of the gaps to each case's true-plant DP, the targets, every record."""
    import plotly.io as pio
    import plotly.offline

    from emtmpc.robustness import heatmap_figure

    div = pio.to_html(heatmap_figure(dict(doc)), include_plotlyjs=False, full_html=False,
                      div_id="plot-robustness", config=_PLOTLY_CONFIG, default_width="100%")
    title = f"emtmpc robustness — {doc.get('matrix', '')} on {doc.get('cycle', '')}"
    targets = "".join(f"<tr><td>{_e({True: 'holds', False: 'FAILS', None: 'n/a'}[t['holds']])}</td>"
                      f"<td>{_e(t['target'])}</td><td>{_e(t['detail'])}</td></tr>" for t in doc.get("targets", []))
    keys = ("case", "strategy", "status", "fuel_equiv_g", "dp_fuel_equiv_g", "gap_to_true_dp", "delta_soc",
            "charge_sustaining", "controller_errors", "infeasible_stages", "fallback_stages")
    rows = "".join("<tr>" + "".join(f"<td>{_e(_scalar(r.get(k)))}</td>" for k in keys) + "</tr>"
                   for r in doc.get("records", []))
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(title)}</title><style>{_CSS}</style>",
        f'<script type="text/javascript">{plotly.offline.get_plotlyjs()}</script>', "</head><body>",
        f"<h1>{_e(title)}</h1>",
        f'<section id="provenance"><h2>Provenance</h2>{_kv_table(provenance())}</section>',
        '<section id="robustness"><h2>Gap to each case\'s true-plant DP</h2>',
        ('<p class="note">Each case\'s reference is the fuel-optimal DP solved on that case\'s true '
         "plant; each run's SOC change is priced at that plant's own marginal value of charge. "
         "* marks a run that did not sustain charge (|ΔSOC| &gt; 0.01).</p>"), div, "</section>",
        f'<section id="targets"><h2>Targets</h2><table class="kv">{targets}</table></section>',
        '<section id="records"><h2>Records</h2><table class="kv"><tr>'
        + "".join(f"<th>{_e(k)}</th>" for k in keys) + f"</tr>{rows}</table></section>",
        "</body></html>",
    ]
    out = write_atomic(Path(path), "\n".join(parts))
    log.info("wrote %s", out)
    return out


__all__ = ["COLUMNS", "OBJECTIVES", "PLOT_IDS", "Column", "comparison_table", "dp_gaps", "fmt_number",
           "git_commit", "j_per_pattern", "provenance", "render_report", "story", "write_report",
           "write_robustness_report"]
