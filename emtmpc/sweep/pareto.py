"""The Pareto view of a weight sweep: corrected fuel against the power and generating reserves.

The paper picks one AHP weight vector per driving pattern (eq 15) and never shows what another
choice would cost. Over a sweep of weights, every run gives the SOC-corrected fuel
(``fuel_equiv_g``) and, per pattern, the mean normalised objectives J̄2 (power reserve) and J̄3
(generating reserve) of eq (13)-(14) (``metrics["j_mean_per_pattern"]``). All three are
minimised (J̄2 and J̄3 are minus the reserve over its maximum: more reserve is lower), so a run
is *non-dominated* when no other run is at least as good in every one and better in one.

Runs are compared within a group: the same values of every parameter that is not a weight
(cycle, strategy, horizon, ...). The objective patterns are the spec's ``[pareto] patterns``, by
default those whose weights vary in the group; ``tolerance_fuel_g`` and ``tolerance_j`` make
differences below them ties (a fraction of a percent more reserve is not worth a kilogram of
fuel, yet it keeps a run non-dominated under exact dominance). The run with the paper's weights (the shipped
``paper`` preset, eq 15) is marked, with the runs that dominate it, if any.

Outputs beside the table: ``<stem>.pareto.<csv|parquet>`` (one row per run and group) and
``<stem>.pareto.png`` (one figure per group; ``<stem>.pareto-<n>.png`` when there are several).
The plot shows the reserves as -J̄2 and -J̄3 (higher: more reserve) against fuel in kg.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emtmpc.errors import ConfigError
from emtmpc.io import atomic_open
from emtmpc.sim.spec import PATTERN_KEYS
from emtmpc.sweep.spec import Sweep

log = logging.getLogger(__name__)

#: weights equal to the paper's within this are the paper's choice (they are given to 2 digits)
PAPER_ATOL = 1e-9
DPI = 110


def j_triple(value: Any) -> tuple[float, float, float] | None:
    """(J1, J2, J3) from a per-pattern entry of ``j_mean_per_pattern``: a list ``[J1, J2, J3]``
    or a dict ``{"J1": .., "J2": .., "J3": ..}``; None for a pattern the cycle never visits."""
    if value is None:
        return None
    if isinstance(value, dict):
        return float(value["J1"]), float(value["J2"]), float(value["J3"])
    a, b, c = value
    return float(a), float(b), float(c)


def paper_weights() -> dict[str, tuple[float, ...]]:
    """The eq (15) weights: the shipped ``paper`` preset through :func:`emtmpc.ahp.pattern_weights`."""
    from emtmpc.ahp import load_ahp, pattern_weights

    return {p: tuple(float(x) for x in w) for p, w in pattern_weights(load_ahp("paper")).items()}


def effective_weights(spec: dict[str, Any]) -> dict[str, tuple[float, ...]]:
    """The weights a run used: its explicit ``ahp_weights``, else its preset's."""
    aw = spec.get("ahp_weights")
    if aw:
        return {p: tuple(float(x) for x in aw[p]) for p in PATTERN_KEYS}
    from emtmpc.ahp import load_ahp, pattern_weights

    return {p: tuple(float(x) for x in w) for p, w in pattern_weights(load_ahp(spec.get("ahp", "paper"))).items()}


def dominators(points: np.ndarray, i: int, eps: np.ndarray | None = None) -> np.ndarray:
    """Mask of the rows that dominate row ``i`` (all columns minimised): no worse than it by
    more than ``eps`` in every column and better by more than ``eps`` in one (``eps`` None or 0:
    exact dominance; equal rows never dominate each other)."""
    p = np.asarray(points, dtype=float)
    e = np.zeros(p.shape[1]) if eps is None else np.broadcast_to(np.asarray(eps, dtype=float), (p.shape[1],))
    return np.all(p <= p[i] + e, axis=1) & np.any(p < p[i] - e, axis=1)


def non_dominated(points: np.ndarray, eps: np.ndarray | None = None) -> np.ndarray:
    """Mask of the rows of ``points`` (n, m) that no other row dominates (see :func:`dominators`)."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2:
        raise ValueError(f"points must be 2-D, got shape {p.shape}")
    return np.array([not dominators(p, i, eps).any() for i in range(p.shape[0])], dtype=bool)


def _is_weight_param(name: str) -> bool:
    return name == "ahp" or name == "ahp_weights" or name.startswith("ahp_weights.")


@dataclass
class ParetoGroup:
    """The runs of one group and their Pareto status."""

    label: str
    params: dict[str, Any]
    patterns: list[str]
    rows: list[dict[str, Any]] = field(default_factory=list)
    paper_index: int | None = None        # the sweep index of the paper's run, if in the group
    paper_dominated_by: list[int] = field(default_factory=list)
    tolerance: tuple[float, float] = (0.0, 0.0)     # (fuel g, J) below which differences tie

    def summary(self) -> dict[str, Any]:
        nd = [r["index"] for r in self.rows if r["non_dominated"]]
        return {"group": self.label, "params": self.params, "patterns": self.patterns,
                "runs": len(self.rows), "non_dominated": nd, "paper_index": self.paper_index,
                "paper_non_dominated": None if self.paper_index is None else not self.paper_dominated_by,
                "paper_dominated_by": self.paper_dominated_by,
                "tolerance": {"fuel_g": self.tolerance[0], "j": self.tolerance[1]}}


def pareto_view(sweep: Sweep, records: dict[str, dict[str, Any]],
                patterns: list[str] | None = None) -> list[ParetoGroup]:
    """The Pareto groups of the finished runs of ``sweep`` (``records`` by run key)."""
    if patterns is None and sweep.pareto is not None:
        patterns = sweep.pareto.patterns
    tol_fuel = sweep.pareto.tolerance_fuel_g if sweep.pareto is not None else 0.0
    tol_j = sweep.pareto.tolerance_j if sweep.pareto is not None else 0.0
    paper = paper_weights()
    groups: dict[str, list[tuple[Any, dict[str, Any], dict[str, tuple[float, ...]]]]] = {}
    gparams: dict[str, dict[str, Any]] = {}
    for run in sweep.runs:
        rec = records.get(run.key)
        if rec is None or rec.get("status") != "ok" or not rec.get("metrics"):
            continue
        if rec["metrics"].get("fuel_equiv_g") is None:   # no marginal value of charge: no corrected fuel
            log.warning("pareto: run %d has no SOC-corrected fuel; left out", run.index)
            continue
        gp = {k: v for k, v in run.params.items() if not _is_weight_param(k)}
        gk = json.dumps(gp, sort_keys=True, default=str)
        gparams[gk] = gp
        groups.setdefault(gk, []).append((run, rec["metrics"], effective_weights(run.spec.to_dict())))
    out = []
    for gk, members in groups.items():
        gp = gparams[gk]
        label = ", ".join(f"{k}={Path(str(v)).stem if k == 'cycle' else v}" for k, v in gp.items()) or sweep.name
        pats = list(patterns) if patterns else [p for p in PATTERN_KEYS
                                                if len({w[p] for _, _, w in members}) > 1]
        visited = [p for p in PATTERN_KEYS if all(j_triple(m["j_mean_per_pattern"].get(p)) is not None
                                                  for _, m, _ in members)]
        if not pats:
            pats = visited
        missing = [p for p in pats if p not in visited]
        if missing:
            if patterns:
                raise ConfigError(f"pareto: pattern(s) {', '.join(missing)} never visited by the "
                                  f"cycle of group {label}")
            pats = [p for p in pats if p in visited]
        g = ParetoGroup(label=label, params=gp, patterns=pats, tolerance=(tol_fuel, tol_j))
        obj = []
        for run, m, w in members:
            row: dict[str, Any] = {"group": label, "index": run.index, "run_key": run.key}
            for p in PATTERN_KEYS:
                row[f"w.{p}"] = list(w[p])
            row["fuel_equiv_g"] = float(m["fuel_equiv_g"])
            row["fuel_g"] = float(m["fuel_g"])
            row["cost_v"] = float(m["cost_v"])
            vec = [row["fuel_equiv_g"]]
            for p in pats:
                _, j2, j3 = j_triple(m["j_mean_per_pattern"][p])  # type: ignore[misc]
                row[f"J2.{p}"], row[f"J3.{p}"] = j2, j3
                vec += [j2, j3]
            row["paper"] = all(np.allclose(w[p], paper[p], rtol=0, atol=PAPER_ATOL) for p in PATTERN_KEYS)
            obj.append(vec)
            g.rows.append(row)
        pts = np.asarray(obj, dtype=float)
        eps = np.array([tol_fuel] + [tol_j] * (pts.shape[1] - 1))
        for i, row in enumerate(g.rows):
            dom = dominators(pts, i, eps)
            row["non_dominated"] = not dom.any()
            row["dominated_by"] = int(dom.sum())
            if row["paper"] and g.paper_index is None:
                g.paper_index = row["index"]
                g.paper_dominated_by = [g.rows[j]["index"] for j in np.flatnonzero(dom)]
        out.append(g)
    return out


def pareto_paths(table: Path, n_groups: int) -> tuple[Path, list[Path]]:
    table = Path(table)
    tab = table.with_name(f"{table.stem}.pareto{table.suffix}")
    if n_groups == 1:
        return tab, [table.with_name(f"{table.stem}.pareto.png")]
    return tab, [table.with_name(f"{table.stem}.pareto-{i}.png") for i in range(n_groups)]


def write_pareto(groups: list[ParetoGroup], table: Path) -> list[Path]:
    """The Pareto table (the main table's format) and one PNG per group; returns the paths."""
    from emtmpc.sweep.table import write_table

    tab, pngs = pareto_paths(table, len(groups))
    rows = [r for g in groups for r in g.rows]
    write_table(tab, rows, [])
    written = [tab]
    for g, png in zip(groups, pngs):
        if g.patterns:
            written.append(plot_group(g, png))
        else:
            log.warning("pareto group %s: no pattern to trade against fuel; no plot", g.label)
    return written


def plot_group(g: ParetoGroup, path: Path) -> Path:
    """Fuel against -J̄2 and -J̄3 per objective pattern: dominated runs grey, non-dominated
    blue, the paper's choice a red star. Dominance is in every objective at once (fuel and J̄2,
    J̄3 of each pattern), so each panel is a 2-D view of it: no front line is drawn (a 2-D
    staircase would claim a dominance the panel does not decide), and a blue point may sit
    behind grey ones in a panel while it is better in another objective."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = max(1, len(g.patterns))
    fig = Figure(figsize=(10, 3.6 * n))
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 2, squeeze=False)
    fuel = np.array([r["fuel_equiv_g"] for r in g.rows]) / 1e3
    nd = np.array([r["non_dominated"] for r in g.rows], dtype=bool)
    paper = np.array([r["paper"] for r in g.rows], dtype=bool)
    names = {"J2": "power reserve  -J̄2", "J3": "generating reserve  -J̄3"}
    for i, p in enumerate(g.patterns):
        for j, obj in enumerate(("J2", "J3")):
            ax = axes[i][j]
            y = -np.array([r[f"{obj}.{p}"] for r in g.rows])
            ax.scatter(fuel[~nd], y[~nd], s=14, color="0.7", label="dominated")
            ax.scatter(fuel[nd], y[nd], s=22, color="tab:blue",
                       label=f"non-dominated in all {1 + 2 * len(g.patterns)} objectives")
            if paper.any():
                ax.scatter(fuel[paper], y[paper], s=160, marker="*", color="tab:red", zorder=5,
                           label="paper eq (15)")
            ax.set_xlabel("SOC-corrected fuel [kg]")
            ax.set_ylabel(f"{names[obj]}, {p} speed")
            ax.grid(alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(fontsize=8, loc="best")
    where = ("paper's weights: not among the runs" if g.paper_index is None else
             "paper's weights: non-dominated" if not g.paper_dominated_by else
             f"paper's weights: dominated by {len(g.paper_dominated_by)} run(s)")
    tol = (f" (ties within {g.tolerance[0]:g} g, {g.tolerance[1]:g} in J)" if any(g.tolerance) else "")
    dims = "fuel, " + ", ".join(f"J̄2 and J̄3 {p}" for p in g.patterns)
    fig.suptitle(f"{g.label}: {len(g.rows)} runs, {int(nd.sum())} non-dominated{tol}; {where}\n"
                 f"dominance in ({dims}) together; each panel shows two of them", fontsize=10)
    fig.tight_layout()
    with atomic_open(path, "wb", suffix=".png") as fh:
        fig.savefig(fh, format="png", dpi=DPI)
    log.info("wrote %s", path)
    return Path(path)
