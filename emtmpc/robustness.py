"""Robustness to a plant that is not the controller's model: the case matrix of ``emt robustness``.

A case file (TOML, ``configs/robustness/default.toml``) lists named cases; each is a
``[plant.truth]`` table (:class:`~emtmpc.sim.spec.PlantTruth`: what the true plant does
differently from the vehicle config the controllers were calibrated on) and optionally the
estimator and its initial SOC guess::

    [[cases]]
    name = "aged"
    about = "capacity x 0.8, resistance x 1.3"
    truth = { battery_capacity_scale = 0.8, battery_resistance_scale = 1.3 }

    [[cases]]
    name = "ekf-start-10"
    estimator = "ekf"
    soc0_guess = 0.4

A case without an estimator runs with the command's ``--estimator`` (:func:`case_estimator`: a
SOC-sensor bias keeps the ideal sensor under ``ekf``/``ukf``, which never read the SOC signal).

:func:`build_sweep` turns (cases x strategies) on one cycle into a sweep of the sweep machinery
(:mod:`emtmpc.sweep`: local process pool or Dask, one record per finished run, resumable); each
run reports its own true-plant DP (``metrics.true_dp``, :func:`emtmpc.calibration.accounting.dp_reference`).
:func:`collect` makes one record per (case, strategy) with the gap to that case's true-plant DP;
:func:`check_targets` evaluates the issue's targets on them; :func:`heatmap_png` and
:func:`heatmap_figure` draw the matrix. See docs/robustness.md.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from emtmpc.config import _Frozen, format_validation, read_toml
from emtmpc.errors import ConfigError
from emtmpc.estimation import READS_SOC_SENSOR
from emtmpc.sim.spec import PlantTruth
from emtmpc.sweep.spec import Sweep, expand

if TYPE_CHECKING:
    import plotly.graph_objects as go

log = logging.getLogger(__name__)

#: strategies of the matrix unless told otherwise (the three causal controllers)
DEFAULT_STRATEGIES = ("mpc", "ecms", "rule")
#: the issue's targets: the MPC's gap in every case at most its nominal gap + this [points] ...
TARGET_VS_NOMINAL_PTS = 1.0
#: ... and at most A-ECMS's gap + this [points]
TARGET_VS_ECMS_PTS = 0.05
NOMINAL = "nominal"


class Case(_Frozen):
    """One row of the matrix: a named true plant (and the estimator that watches it)."""

    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.+\-]+$")]
    about: str = ""
    truth: PlantTruth = PlantTruth()
    #: the estimator of this case (default: the command's --estimator, see :func:`case_estimator`);
    #: a SOC-sensor bias needs an estimator that reads the SOC signal it biases: "truth" or "fused"
    estimator: Literal["truth", "ekf", "ukf", "fused"] | None = None
    #: the estimator's initial SOC (default: the plant's SOC_0)
    soc0_guess: Annotated[float, Field(ge=0, le=1)] | None = None

    @model_validator(mode="after")
    def _check(self) -> Case:
        if self.truth.soc_sensor_bias != 0 and self.estimator not in (None, *READS_SOC_SENSOR):
            raise ValueError(f"truth.soc_sensor_bias = {self.truth.soc_sensor_bias} biases the SOC signal "
                             f"that estimators 'truth' and 'fused' read, but the case sets estimator = "
                             f"{self.estimator!r}")
        return self


def case_estimator(case: Case, default: str) -> str:
    """The estimator of ``case`` in a matrix run with ``--estimator default``: the case's own, else
    the command's; a case with a SOC-sensor bias and no estimator of its own keeps the ideal
    sensor (``truth``) when the command's estimator does not read the SOC signal (``ekf``,
    ``ukf``: the bias would not reach it)."""
    if case.estimator is not None:
        return case.estimator
    if case.truth.soc_sensor_bias != 0 and default not in READS_SOC_SENSOR:
        return "truth"
    return default


class CaseFile(_Frozen):
    """A case file as written (see the module docstring)."""

    name: str = ""
    about: str = ""
    cases: list[dict[str, Any]] = Field(default_factory=list)   # each validated as a Case


@dataclass(frozen=True)
class Matrix:
    """The validated cases of one file."""

    name: str
    path: Path | None
    cases: tuple[Case, ...]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cases]


def load_cases(path: str | Path) -> Matrix:
    """Read and validate a case file: one ConfigError (file, case, key, value, limit) for an
    unknown case field (the nearest one named), a duplicate case name or an empty matrix."""
    path = Path(path)
    return parse_cases(read_toml(path), where=str(path), path=path)


def parse_cases(data: dict[str, Any], *, where: str = "cases", path: Path | None = None) -> Matrix:
    try:
        doc = CaseFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation(where, exc, data, CaseFile)) from None
    if not doc.cases:
        raise ConfigError(f"{where}: the matrix is empty: give at least one [[cases]] table "
                          f"(e.g. name = \"{NOMINAL}\")")
    cases: list[Case] = []
    for i, raw in enumerate(doc.cases):     # one by one: the message names the case and its key
        label = f"{where}: cases[{i}]" + (f" ('{raw['name']}')" if isinstance(raw.get("name"), str) else "")
        try:
            cases.append(Case.model_validate(raw))
        except ValidationError as exc:
            raise ConfigError(format_validation(label, exc, raw, Case)) from None
    seen: dict[str, int] = {}
    for i, c in enumerate(cases):
        if c.name in seen:
            raise ConfigError(f"{where}: cases[{i}]: duplicate case name '{c.name}' (also cases[{seen[c.name]}]); "
                              f"names must be unique")
        seen[c.name] = i
    return Matrix(name=doc.name or (path.stem if path else "cases"), path=path, cases=tuple(cases))


def parse_strategies(text: str) -> list[str]:
    """``"mpc,ecms,rule"`` -> the list, each a known strategy (the nearest named), no repeats."""
    from emtmpc.control import known_strategies
    from emtmpc.sim.spec import _nearest

    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise ConfigError(f"--strategies {text!r}: give at least one strategy, e.g. mpc,ecms,rule")
    known = known_strategies()
    for s in names:
        if s not in known:
            raise ConfigError(f"--strategies: unknown strategy {s!r}{_nearest(s, known)}; known: {', '.join(known)}")
    dup = sorted({s for s in names if names.count(s) > 1})
    if dup:
        raise ConfigError(f"--strategies {text!r}: {', '.join(dup)} given twice")
    return names


def run_name(case: str, strategy: str) -> str:
    """The label of one run of the matrix (also makes equal specs of two cases distinct runs)."""
    return f"{case}:{strategy}"


def build_sweep(matrix: Matrix, cycle: str, strategies: list[str], *, estimator: str = "truth",
                base: dict[str, Any] | None = None) -> Sweep:
    """The sweep of ``matrix`` on ``cycle``: one run per (strategy, case), strategy-major (the
    workers of a pool start on different cases, so no two of them solve the same true-plant DP
    at once), objective ``fuel`` (the benchmark the DP reference is the lower bound of). Every
    spec is validated before anything runs (a ConfigError names the case)."""
    runs: list[dict[str, Any]] = []
    for s in strategies:
        for c in matrix.cases:
            point: dict[str, Any] = {"strategy": s, "name": run_name(c.name, s),
                                     "plant.truth": c.truth.model_dump(exclude_defaults=True),
                                     "estimator": case_estimator(c, estimator)}
            if c.soc0_guess is not None:
                point["soc0_guess"] = c.soc0_guess
            runs.append(point)
    name = f"robustness-{matrix.name}"
    data: dict[str, Any] = {"name": name, "base": {"objective": "fuel", "cycle": cycle, **(base or {})},
                            "runs": runs}
    where = str(matrix.path or matrix.name)
    try:
        return expand(data, where=where, default_name=name)
    except ConfigError as exc:
        raise ConfigError(_case_named(str(exc), where, runs)) from None


def _case_named(msg: str, where: str, runs: list[dict[str, Any]]) -> str:
    """A sweep error names its run by index and every parameter; name the case and strategy."""
    for i, p in enumerate(runs):
        label = ", ".join(f"{k}={v!r}" for k, v in p.items())
        for prefix in (f"{where}: run {i} ({label}): ", f"{where}: run ({label}): "):
            if msg.startswith(prefix):
                case, strategy = p["name"].split(":", 1)
                tail = msg[len(prefix):].removeprefix("run.toml: ")
                return f"{where}: case '{case}', strategy '{strategy}': {tail}"
    return msg


def collect(sweep: Sweep, records: dict[str, dict[str, Any]], matrix: Matrix,
            strategies: list[str]) -> list[dict[str, Any]]:
    """One record per (case, strategy), in the matrix's order (cases, then strategies)."""
    by_name = {r.spec.name: r for r in sweep.runs}
    out: list[dict[str, Any]] = []
    for c in matrix.cases:
        for s in strategies:
            run = by_name[run_name(c.name, s)]
            rec = records.get(run.key) or {"status": "pending"}
            m = rec.get("metrics") or {}
            ref = m.get("true_dp") or {}
            viol = m.get("constraint_violations") or {}
            row: dict[str, Any] = {
                "case": c.name, "strategy": s, "status": rec.get("status"), "error": rec.get("error"),
                "estimator": run.spec.estimator, "truth": c.truth.model_dump(),
                "fuel_g": m.get("fuel_g"), "fuel_equiv_g": m.get("fuel_equiv_g"),
                "dp_fuel_equiv_g": ref.get("dp_fuel_equiv_g"), "dp_fuel_g": ref.get("dp_fuel_g"),
                "dp_soc_final": ref.get("dp_soc_final"),
                "charge_value_g_per_kwh": m.get("charge_value_g_per_kwh"),
                "gap_to_true_dp": m.get("gap_to_true_dp_pct"),
                "delta_soc": m.get("delta_soc"), "soc_final": m.get("soc_final"),
                "charge_sustaining": m.get("charge_sustaining"),
                "controller_errors": m.get("controller_errors"),
                "infeasible_stages": viol.get("infeasible_applied"),
                "projections": viol.get("projections"),
                "fallback_stages": sum((m.get("fallbacks") or {}).values()) if m else None,
                "soc_est_rms_error": m.get("soc_est_rms_error"),
                "run_key": run.key,
            }
            out.append(row)
    return out


def ran_clean(r: dict[str, Any]) -> bool:
    """The run finished with no controller error, no infeasible stage applied, no fallback."""
    return (r.get("status") == "ok" and r.get("controller_errors") == 0 and r.get("infeasible_stages") == 0
            and r.get("fallback_stages") == 0)


def check_targets(records: list[dict[str, Any]], mpc: str = "mpc", ecms: str = "ecms") -> list[dict[str, Any]]:
    """The issue's targets on the matrix, each ``{"target", "holds", "detail"}`` (``holds`` None
    where the matrix lacks what the target needs)."""
    out: list[dict[str, Any]] = []
    bad = [f"{r['case']}/{r['strategy']}" for r in records if not ran_clean(r)]
    out.append({"target": "every case runs to the end for every strategy (no controller error, "
                          "no infeasible stage, no fallback)",
                "holds": not bad, "detail": "all clean" if not bad else "not clean: " + ", ".join(bad)})
    gap = {(r["case"], r["strategy"]): r.get("gap_to_true_dp") for r in records}
    cases = list(dict.fromkeys(r["case"] for r in records))
    m_rows = [r for r in records if r["strategy"] == mpc]
    if m_rows:
        not_cs = [r["case"] for r in m_rows if r.get("charge_sustaining") is not True]
        out.append({"target": f"{mpc} charge-sustaining in every case", "holds": not not_cs,
                    "detail": "every case" if not not_cs else "not in: " + ", ".join(not_cs)})
        nominal = gap.get((NOMINAL, mpc))
        if nominal is None:
            out.append({"target": f"{mpc} gap <= nominal gap + {TARGET_VS_NOMINAL_PTS} point", "holds": None,
                        "detail": f"no '{NOMINAL}' case"})
        else:
            over = [(c, g) for c in cases if (g := gap.get((c, mpc))) is None
                    or g > nominal + TARGET_VS_NOMINAL_PTS + 1e-9]
            out.append({"target": f"{mpc} gap <= nominal gap ({nominal:.2f} %) + {TARGET_VS_NOMINAL_PTS} point "
                                  f"in every case",
                        "holds": not over, "detail": "every case" if not over else
                        "over in: " + ", ".join(f"{c} ({_pct(g)})" for c, g in over)})
    if m_rows and any(r["strategy"] == ecms for r in records):
        pairs = [(c, gap.get((c, mpc)), gap.get((c, ecms))) for c in cases]
        worse = [(c, g, e) for c, g, e in pairs if g is None or e is None or g > e + TARGET_VS_ECMS_PTS + 1e-9]
        out.append({"target": f"{mpc} gap <= {ecms} gap + {TARGET_VS_ECMS_PTS} point in every case",
                    "holds": not worse, "detail": "every case" if not worse else
                    "over in: " + ", ".join(f"{c} ({_pct(g)} vs {_pct(e)})" for c, g, e in worse)})
        gm = [g for _, g, _ in pairs if g is not None]
        ge = [e for _, _, e in pairs if e is not None]
        if len(gm) == len(pairs) and len(ge) == len(pairs):
            mm, me = float(np.mean(gm)), float(np.mean(ge))
            out.append({"target": f"{mpc} below {ecms} on the mean gap over the cases", "holds": mm < me,
                        "detail": f"mean gap {mpc} {mm:.3f} %, {ecms} {me:.3f} %"})
    refs = {r["case"]: r.get("dp_fuel_equiv_g") for r in records}
    nom_ref, aged_ref = refs.get(NOMINAL), refs.get("aged")
    if nom_ref is not None and aged_ref is not None:
        d = float(aged_ref) - float(nom_ref)
        out.append({"target": "the aged case's true-plant DP differs from the nominal DP",
                    "holds": abs(d) > 1e-6 * abs(float(nom_ref)),
                    "detail": f"{aged_ref:.1f} g vs {nom_ref:.1f} g ({d:+.1f} g)"})
    return out


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{x:.2f} %"


def cell(r: dict[str, Any]) -> str:
    """The table cell of one record: the gap in points, ``*`` when the run did not sustain
    charge, ``!`` when it did not run clean (error, infeasible stage or fallback)."""
    g = r.get("gap_to_true_dp")
    if r.get("status") != "ok":
        return "failed" if r.get("status") == "error" else "—"
    text = "—" if g is None or not math.isfinite(g) else f"{g:.2f}"
    if r.get("charge_sustaining") is not True:
        text += "*"
    if not ran_clean(r):
        text += "!"
    return text


def matrix_arrays(records: list[dict[str, Any]]) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """(cases, strategies, gap [case, strategy] with NaN where missing, charge-sustaining mask)."""
    cases = list(dict.fromkeys(r["case"] for r in records))
    strategies = list(dict.fromkeys(r["strategy"] for r in records))
    gap = np.full((len(cases), len(strategies)), np.nan)
    cs = np.zeros_like(gap, dtype=bool)
    for r in records:
        i, j = cases.index(r["case"]), strategies.index(r["strategy"])
        g = r.get("gap_to_true_dp")
        if g is not None and r.get("status") == "ok":
            gap[i, j] = g
        cs[i, j] = r.get("charge_sustaining") is True
    return cases, strategies, gap, cs


def _shade(cases: list[str], gap: np.ndarray) -> tuple[np.ndarray, str]:
    """What the heatmap's colour shows: each strategy's gap minus its own nominal gap (what the
    mismatch costs it, in points), or the gap itself where the matrix has no nominal case. (The
    gaps themselves differ by strategy far more than by case: coloured alike, a rule 4 points
    above the DP would hide every difference of the others.)"""
    if NOMINAL in cases:
        return gap - gap[cases.index(NOMINAL)][None, :], "gap - own nominal gap [points]"
    return gap, "gap to true-plant DP [%]"


def heatmap_png(doc: dict[str, Any], path: Path) -> Path:
    """The matrix as a heatmap PNG (matplotlib, Agg): rows cases, columns strategies; the number is
    the gap to the case's true-plant DP [%] (``*``: the run did not sustain charge), the colour
    what the mismatch costs (:func:`_shade`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.figure import Figure

    from emtmpc.io import write_atomic

    cases, strategies, gap, cs = matrix_arrays(doc["records"])
    shade, label = _shade(cases, gap)
    fig = Figure(figsize=(2.4 + 1.2 * len(strategies), 1.2 + 0.36 * len(cases)), layout="constrained")
    ax = fig.add_subplot()
    finite = shade[np.isfinite(shade)]
    span = max(float(np.max(np.abs(finite))) if finite.size else 0.0, 0.05)
    im = ax.imshow(np.ma.masked_invalid(shade), cmap="RdBu_r", aspect="auto",
                   norm=TwoSlopeNorm(vcenter=0.0, vmin=-span, vmax=span))
    for i in range(len(cases)):
        for j in range(len(strategies)):
            g = gap[i, j]
            txt = "—" if not np.isfinite(g) else f"{g:.2f}{'' if cs[i, j] else '*'}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=8,
                    color="white" if np.isfinite(shade[i, j]) and abs(shade[i, j]) > 0.6 * span else "black")
    ax.set_xticks(range(len(strategies)), strategies)
    ax.set_yticks(range(len(cases)), cases, fontsize=8)
    ax.xaxis.tick_top()
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title(f"{doc.get('cycle', '')}, estimator {doc.get('estimator', '')}: gap to the case's "
                 "true-plant DP [%]\n(* not charge-sustaining)", fontsize=9, pad=24)
    FigureCanvasAgg(fig)
    out = write_atomic(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=110))
    log.info("wrote %s", out)
    return out


def heatmap_figure(doc: dict[str, Any]) -> go.Figure:
    """The matrix as a plotly heatmap (the HTML report's figure): the number is the gap, the
    colour what the mismatch costs (:func:`_shade`); hover gives both."""
    import plotly.graph_objects as go

    cases, strategies, gap, cs = matrix_arrays(doc["records"])
    shade, label = _shade(cases, gap)
    text = [[("—" if not np.isfinite(gap[i, j]) else f"{gap[i, j]:.2f}{'' if cs[i, j] else '*'}")
             for j in range(len(strategies))] for i in range(len(cases))]
    finite = shade[np.isfinite(shade)]
    span = max(float(np.max(np.abs(finite))) if finite.size else 0.0, 0.05)
    z = [[float(v) if np.isfinite(v) else None for v in row] for row in shade]
    fig = go.Figure(go.Heatmap(z=z, x=strategies, y=cases, text=text, texttemplate="%{text}",
                               colorscale="RdBu", reversescale=True, zmin=-span, zmax=span,
                               colorbar={"title": {"text": label}},
                               hovertemplate="%{y} / %{x}: gap %{text} %, shade %{z:.3f}<extra></extra>"))
    fig.update_yaxes(autorange="reversed")
    fig.update_layout(height=160 + 28 * len(cases), margin={"l": 120, "r": 20, "t": 40, "b": 40},
                      title={"text": f"{doc.get('cycle', '')}: gap to each case's true-plant DP [%] "
                                     "(* not charge-sustaining)"})
    return fig
