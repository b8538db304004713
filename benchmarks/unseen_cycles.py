"""Public cycles that are not in the repository, and the causal strategies on them
(docs/mpc.md, "Cycles the repository does not ship").

    python benchmarks/unseen_cycles.py --source DIR --write OUT      # the adapted CSVs only
    python benchmarks/unseen_cycles.py --source DIR --run [--out FILE] [--plot PNG]
                                         # adapt them into a temporary folder and run them
                                         # (docs/results/unseen.json: --out's last run)
    python benchmarks/unseen_cycles.py --plot-only FILE --plot PNG    # redraw from a JSON

``DIR`` is a checkout of NREL's FASTSim (https://github.com/NREL/fastsim, Apache-2.0; measured
at commit bd9111bb), or its ``python/fastsim/resources/cycles`` folder. The shipped public
cycles came from there too; this takes every further trace of that folder that is a whole
drive cycle, by a fixed rule that looks at no result:

* the standard cycles not shipped, one per family: ``wltc_3b.csv`` (WLTC class 3b),
  ``wmtc_all.csv`` (the motorcycle WMTC, all three parts), ``ftpmc1b.csv`` (the motorcycle FTP,
  class 1b). Left out: the WLTC and WMTC phases (parts of those), ``wltc_3a.csv`` (class 3b's
  sibling) and ``accel.csv`` (an acceleration test, 201 s);
* ``longHaulDriveCycle.csv``, a day of a long-haul truck with its real road grade (83 043 s,
  beyond the shipped cycles' limit of 3600 stages): cut into consecutive hours from its start,
  each hour in which the truck is at rest (below 0.5 m/s) less than half the time kept as a
  cycle of 3600 stages (``longhaul_h<NN>``, NN the hour from 0). The day's last eleven hours are
  parked;
* the Chicago travel survey's day logs (``cmap_subset/<vehicle>_<n>/<date>.csv``): the first
  day of every vehicle whose first day is not shipped, its trips joined by the shipped rule
  (:func:`adapt_public.join_day`), kept if it has 300 to 3600 stages.

Each is adapted to the tracked vehicle by exactly the rules of the shipped public cycles
(``configs/cycles/adapt_public.py``: speed scaled to top out at 66.24 km/h, resistance by
speed, the seeded electric bursts (seed: the cycle's duration in seconds for a standard cycle,
the vehicle folder's digits for a day log, the hour's last second for a long-haul hour), the
vehicle's limits). ``--run`` then runs, for each,
what ``emt crossval --objective fuel`` runs for the DP, the causal MPC and A-ECMS
(:func:`emtmpc.cli.crossval.crossval`): both causal strategies trained or tuned on the ten
shipped cycles, the fuel DP as the reference. Prints the table; a few minutes with the training
cached. ``--plot`` draws each cycle's MPC gap against A-ECMS's (docs/unseen.png), with the shipped
cycles' leave-one-out figures of ``docs/results/readme.json`` beside them.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

#: name -> (file in the cycles folder, seed of the electric bursts: its duration [s])
STANDARD = {"wltc3b": ("wltc_3b.csv", 1800), "wmtc": ("wmtc_all.csv", 1801), "ftpmc1b": ("ftpmc1b.csv", 1874)}
FILES = tuple(f for f, _ in STANDARD.values())
#: the day-log vehicles whose first day is shipped (configs/cycles/README.md)
SHIPPED_DAYS = ("4107032_1", "4109114_1", "4112082_1")
MIN_STAGES, MAX_STAGES = 300, 3600
LONG_HAUL = "longHaulDriveCycle.csv"
#: a long-haul hour is a cycle when the truck is at rest (below REST_M_S) less than this share of it
HOUR_S, REST_M_S, MAX_REST_SHARE = 3600, 0.5, 0.5


def cycles_folder(source: Path) -> Path:
    """The FASTSim cycles folder under ``source`` (a checkout or the folder itself)."""
    from emtmpc.errors import ConfigError

    for cand in (source, source / "python" / "fastsim" / "resources" / "cycles"):
        if (cand / "cmap_subset").is_dir() and all((cand / f).is_file() for f in (*FILES, LONG_HAUL)):
            return cand
    missing = [f for f in (*FILES, LONG_HAUL) if not (source / f).is_file()]
    raise ConfigError(f"--source {source}: not a FASTSim checkout nor its cycles folder (no "
                      f"python/fastsim/resources/cycles; here: missing {', '.join(missing) or 'cmap_subset/'})")


def write(source: Path, out_dir: Path) -> list[Path]:
    """The selected traces, adapted by the shipped cycles' rules, as ``<name>_tracked.csv``
    (the adaptation's report goes to stderr)."""
    import numpy as np

    sys.path.insert(0, str(ROOT / "configs" / "cycles"))
    import adapt_public

    folder = cycles_folder(source)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    with contextlib.redirect_stdout(sys.stderr):
        # name -> (source file, its trace (time, speed, grade), seed); each file is read once
        traces: dict[str, tuple[Path, Any, int]] = {
            name: (folder / f, _source(adapt_public.read_fastsim, folder / f), seed)
            for name, (f, seed) in STANDARD.items()}
        for vehicle in sorted(p for p in (folder / "cmap_subset").iterdir() if p.is_dir()):
            days = sorted(d for d in vehicle.glob("*.csv") if d.name != "trips.csv")
            if vehicle.name in SHIPPED_DAYS or not days:
                continue
            name = "cmap" + vehicle.name.replace("_", "")
            day = _source(adapt_public.read_cmap, days[0])
            if not MIN_STAGES <= day[0].size - 1 <= MAX_STAGES:
                print(f"{name}: {day[0].size - 1} stages, outside {MIN_STAGES}..{MAX_STAGES}: left out")
                continue
            traces[name] = (days[0], day, int(vehicle.name.replace("_", "")))
        t, v, grade = _source(adapt_public.read_fastsim, folder / LONG_HAUL)
        for h in range(t.size // HOUR_S):
            cut = slice(h * HOUR_S, (h + 1) * HOUR_S + 1)       # 3601 samples: 3600 stages
            if np.mean(v[cut] < REST_M_S) < MAX_REST_SHARE:
                traces[f"longhaul_h{h:02d}"] = (folder / LONG_HAUL, (t[cut] - t[cut][0], v[cut], grade[cut]),
                                                (h + 1) * HOUR_S)
        for name, (path, trace, seed) in traces.items():
            adapt_public.SOURCES[name] = (path.name, lambda _p, x=trace: x, seed)
            paths.append(_source(lambda p, n=name: adapt_public.adapt(n, p.parent, out_dir), path))
    return paths


def _source(read: Callable[[Path], Any], path: Path) -> Any:
    """``read(path)``, a source file that cannot be read or adapted as one error naming it (the
    adaptation's own checks end in SystemExit, a malformed row in ValueError or KeyError)."""
    from emtmpc.errors import ConfigError

    try:
        return read(path)
    except (SystemExit, ValueError, KeyError, OSError) as exc:
        raise ConfigError(f"--source: {path}: cannot be adapted: {type(exc).__name__}: {exc}") from None


def run(paths: list[Path], progress=None) -> dict:
    """DP, causal MPC and A-ECMS on each path, the causal ones trained on the shipped cycles."""
    from emtmpc.cli.crossval import crossval

    doc: dict = {"analysis": "public cycles not in the repository (FASTSim's cycle folder), adapted by "
                             "the shipped rules; causal MPC and A-ECMS trained or tuned on the ten shipped "
                             "cycles; objective fuel; SOC-corrected fuel above the fuel DP",
                 "fastsim_commit_measured": "bd9111bb", "rows": []}
    for path in paths:
        cv = crossval([str(path)], "fuel", progress=progress, strategies=("dp", "mpc", "ecms"))
        r = cv["rows"][0]
        doc["training_pool"] = cv["training_pool"]
        doc["rows"].append({
            "cycle": path.stem, "cycle_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "n_stages": r["n_stages"], "trained_on": [t["cycle"] for t in r["trained_on"]],
            "dp_fuel_equiv_g": r["metrics"]["dp"]["fuel_equiv_g"],
            **{s: {"fuel_equiv_vs_dp_pct": r["fuel_equiv_vs_dp_pct"][s],
                   "delta_soc": r["metrics"][s].get("delta_soc"),
                   "charge_sustaining": r["metrics"][s].get("charge_sustaining")} for s in ("mpc", "ecms")}})
    rows = doc["rows"]
    if rows:
        mpc = [r["mpc"]["fuel_equiv_vs_dp_pct"] for r in rows]
        ecms = [r["ecms"]["fuel_equiv_vs_dp_pct"] for r in rows]
        doc["summary"] = {"cycles": len(rows), "mpc_mean_pct": sum(mpc) / len(mpc), "mpc_worst_pct": max(mpc),
                          "ecms_mean_pct": sum(ecms) / len(ecms), "ecms_worst_pct": max(ecms),
                          "mpc_below_ecms": sum(m < e for m, e in zip(mpc, ecms)),
                          "charge_sustaining": {s: sum(bool(r[s]["charge_sustaining"]) for r in rows)
                                                for s in ("mpc", "ecms")}}
    return doc


def table(doc: dict) -> str:
    lines = ["| cycle | stages | causal MPC | ΔSOC | A-ECMS | ΔSOC | MPC − A-ECMS, points |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        m, e = r["mpc"], r["ecms"]
        lines.append(f"| {r['cycle']} | {r['n_stages']} | {m['fuel_equiv_vs_dp_pct']:.3f} | {m['delta_soc']:+.4f} | "
                     f"{e['fuel_equiv_vs_dp_pct']:.3f} | {e['delta_soc']:+.4f} | "
                     f"{m['fuel_equiv_vs_dp_pct'] - e['fuel_equiv_vs_dp_pct']:+.3f} |")
    s = doc.get("summary")
    if s:
        lines.append(f"| mean / worst ({s['cycles']} cycles) | | {s['mpc_mean_pct']:.3f} / "
                     f"{s['mpc_worst_pct']:.3f} | | {s['ecms_mean_pct']:.3f} / {s['ecms_worst_pct']:.3f} | | "
                     f"MPC below A-ECMS on {s['mpc_below_ecms']} of {s['cycles']} |")
    return "\n".join(lines)


def plot(doc: dict, path: Path, shipped: Path | None = None) -> None:
    """Each cycle's causal-MPC gap to the DP against A-ECMS's, log-log, with the diagonal: below
    it the MPC is the closer to the DP. The shipped cycles' leave-one-out figures (the README's
    run, ``shipped``) are drawn beside the unseen ones."""
    import matplotlib

    from emtmpc.io import write_atomic

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[tuple[str, float, float]]] = {}
    for r in doc["rows"]:
        g = "long-haul truck hours (real grade)" if r["cycle"].startswith("longhaul") else "standard and survey cycles"
        groups.setdefault(g, []).append((r["cycle"], r["ecms"]["fuel_equiv_vs_dp_pct"],
                                         r["mpc"]["fuel_equiv_vs_dp_pct"]))
    if shipped is not None and shipped.is_file():
        rows = json.loads(shipped.read_text())["crossval"]["fuel"]["rows"]
        groups["shipped cycles (leave-one-out)"] = [(r["cycle"], r["vs_dp"]["ecms"], r["vs_dp"]["mpc"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6.5, 6.0))
    losses = []                             # the cycles where A-ECMS is the closer, named
    for (name, pts), marker in zip(groups.items(), ("o", "^", "s"), strict=False):
        xs, ys = [p[1] for p in pts], [p[2] for p in pts]
        below = sum(y < x for x, y in zip(xs, ys, strict=True))
        ax.scatter(xs, ys, marker=marker, s=36, label=f"{name}: MPC closer on {below} of {len(pts)}")
        losses += [p for p in pts if p[2] >= p[1]]
    # their names stacked in the empty corner above the diagonal, each with an arrow to its point
    # (close points' labels would overlap beside them), the highest point first
    for i, (c, x, y) in enumerate(sorted(losses, key=lambda p: -p[2])):
        ax.annotate(c.replace("_tracked", ""), (x, y), xytext=(0.03, 0.72 - 0.045 * i), textcoords="axes fraction",
                    fontsize=7, arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "0.4"})
    lo, hi = 0.04, 1.0
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="equal gap")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ticks = [0.05, 0.1, 0.2, 0.5, 1.0]
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_ticks(ticks, labels=[f"{t:g}" for t in ticks])
    ax.set_xlabel("A-ECMS: SOC-corrected fuel above the DP [%]")
    ax.set_ylabel("causal MPC: SOC-corrected fuel above the DP [%]")
    ax.set_title("Causal MPC against A-ECMS, per cycle (below the diagonal: MPC closer)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    write_atomic(path, lambda fh: fig.savefig(fh, dpi=110, format="png"))
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path,
                    help="a FASTSim checkout (https://github.com/NREL/fastsim) or its cycles folder")
    ap.add_argument("--write", type=Path, help="write the adapted CSVs to this folder")
    ap.add_argument("--run", action="store_true", help="run the DP, the causal MPC and A-ECMS on them")
    ap.add_argument("--out", type=Path, help="with --run: also write the JSON here")
    ap.add_argument("--plot", type=Path, help="with --run or --plot-only: draw the figure here (PNG)")
    ap.add_argument("--plot-only", type=Path, metavar="JSON", help="redraw --plot from this JSON; no run")
    args = ap.parse_args()
    shipped = ROOT / "docs" / "results" / "readme.json"
    if args.plot_only:
        if not args.plot:
            ap.error("--plot-only needs --plot PNG")
        try:
            doc = json.loads(args.plot_only.read_text())
            doc["rows"]
        except (ValueError, KeyError, TypeError) as exc:
            from emtmpc.errors import ConfigError

            raise ConfigError(f"--plot-only {args.plot_only}: not this script's JSON ({type(exc).__name__}: "
                              f"{exc})") from None
        plot(doc, args.plot, shipped)
        return 0
    if args.source is None:
        ap.error("--source is required (with --write or --run)")
    if not args.write and not args.run:
        ap.error("give --write DIR or --run")
    from emtmpc.entry import progress_line

    with tempfile.TemporaryDirectory() as tmp:
        paths = write(args.source, args.write or Path(tmp))
        if not args.run:
            return 0
        doc = run(paths, progress=progress_line())
        if args.out:
            from emtmpc.io import write_atomic

            write_atomic(args.out, json.dumps(doc, indent=1) + "\n")
        if args.plot:
            plot(doc, args.plot, shipped)
        print(table(doc))
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "unseen_cycles")
