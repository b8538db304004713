"""docs/robustness.md's results: measured by `emt robustness`, rendered from its JSON, by this script.

    python benchmarks/robustness_results.py --run       # the matrices (minutes): docs/robustness/*.json, *.png
    python benchmarks/robustness_results.py --update    # rewrite docs/robustness.md's block from the JSON
    python benchmarks/robustness_results.py --render    # print the block

The matrices: the shipped case matrix (``configs/robustness/default.toml``), objective ``fuel``,
strategies ``mpc,ecms,rule``, on the reference cycle and two others, each with the ideal SOC
sensor (``truth``), the ideal sensor on the 1-RC battery plant every Kalman filter runs on
(``truth --rc-battery``: the like-for-like baseline of the filters) and the fused estimator;
on the reference cycle also the EKF, and both filters with sensor noise (``--sensor-noise``).
Each is one ``emt robustness --cycle C --estimator E [flags] --json --report`` run (a local pool
of 2 processes); its records and heatmap are committed as ``docs/robustness/<cycle>-<tag>.json``
and ``.png``. The block sits between ``<!-- robustness:begin -->`` and ``<!-- robustness:end -->``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))
DOC = ROOT / "docs" / "robustness.md"
DATA = ROOT / "docs" / "robustness"
BEGIN, END = "<!-- robustness:begin -->", "<!-- robustness:end -->"
#: (cycle, estimator, extra flags) of every matrix, in the block's order; the file's tag is the
#: estimator with the flags' short names
MATRICES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    *((c, e, f) for c in ("reference", "us06_tracked", "udds_tracked")
      for e, f in (("truth", ()), ("truth", ("--rc-battery",)), ("fused", ()))),
    ("reference", "ekf", ()), ("reference", "ekf", ("--sensor-noise",)),
    ("reference", "fused", ("--sensor-noise",)))
SHORT = {"--rc-battery": "rc", "--sensor-noise": "noise"}


def tag(est: str, flags: tuple[str, ...]) -> str:
    """The file tag: the estimator (its bare name: the records may say "truth (1-RC plant)") and
    the flags' short names."""
    return "-".join([est.split(" (")[0], *(SHORT[f] for f in flags)])


def _label(doc: dict) -> str:
    return " ".join([f"`{doc['estimator'].split(' (')[0]}`", *(f"`{f}`" for f in doc.get("flags", ()))])


def _available(estimator: str) -> bool:
    """Whether the run spec of this tree knows the estimator (``fused`` is newer than the rest)."""
    from typing import get_args

    from emtmpc.sim.spec import RunSpec

    return estimator in get_args(RunSpec.model_fields["estimator"].annotation)


def run(matrices: tuple[tuple[str, str, tuple[str, ...]], ...] = MATRICES) -> None:
    from emtmpc.io import write_atomic

    DATA.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for cycle, est, flags in matrices:
        name = f"{cycle}-{tag(est, flags)}"
        if not _available(est):
            print(f"robustness_results: estimator {est!r} not in this tree, skipped", file=sys.stderr)
            continue
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / f"{name}.parquet"
            t0 = time.perf_counter()
            load0 = os.getloadavg()
            cmd = [sys.executable, "-c", "from emtmpc.entry import main; main()", "robustness",
                   "--cycle", cycle, "--estimator", est, "--workers", "2", "--out", str(out),
                   *flags, "--json", "--report"]
            print(f"robustness_results: {name}", file=sys.stderr, flush=True)
            res = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, check=False)
            if res.returncode != 0:
                raise SystemExit(f"robustness_results: {' '.join(cmd[3:])} exited {res.returncode}")
            doc = json.loads(res.stdout)
            doc["flags"] = list(flags)
            doc["measured"] = {"date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
                               "wall_s": round(time.perf_counter() - t0, 1),
                               "loadavg_before": [round(x, 2) for x in load0],
                               "loadavg_after": [round(x, 2) for x in os.getloadavg()],
                               "python": platform.python_version()}
            for key in ("cases_file", "summary", "files"):     # machine-local paths
                doc.pop(key, None)
            write_atomic(DATA / f"{name}.json", json.dumps(doc, indent=1) + "\n")
            write_atomic(DATA / f"{name}.png", out.with_suffix(".png").read_bytes())


def _cell(r: dict) -> str:
    from emtmpc.robustness import cell

    text = cell(r).replace("*", "\\*")
    ds = r.get("delta_soc")
    return text if ds is None else f"{text} ({ds:+.4f})"


def render_one(doc: dict) -> str:
    name = f"{doc['cycle']}-{tag(doc['estimator'], tuple(doc.get('flags', ())))}"
    label = _label(doc)
    strategies = list(dict.fromkeys(r["strategy"] for r in doc["records"]))
    cases = list(dict.fromkeys(r["case"] for r in doc["records"]))
    by = {(r["case"], r["strategy"]): r for r in doc["records"]}
    lines = [f"**{doc['cycle']}** ({label}; measured {doc['measured']['date_utc']} UTC, "
             f"{doc['measured']['wall_s']:.0f} s, load average {doc['measured']['loadavg_before'][0]:.1f} before): "
             "gap to the case's true-plant DP [%], ΔSOC in brackets; `*` not charge-sustaining",
             "",
             f"![{doc['cycle']}, {label}](robustness/{name}.png)",
             "",
             "| case | " + " | ".join(strategies) + " | true-plant DP, corrected g |",
             "|---|" + "---:|" * (len(strategies) + 1)]
    for c in cases:
        dp = next((by[(c, s)].get("dp_fuel_equiv_g") for s in strategies if (c, s) in by), None)
        cells = [_cell(by[(c, s)]) if (c, s) in by else "—" for s in strategies]
        lines.append(f"| {c} | " + " | ".join(cells) + f" | {'—' if dp is None else f'{dp:.0f}'} |")
    lines.append("")
    for t in doc["targets"]:
        word = "holds" if t["holds"] else ("n/a" if t["holds"] is None else "FAILS")
        lines.append(f"* {word}: {t['target']} — {t['detail']}")
    return "\n".join(lines)


def render() -> str:
    docs = [json.loads(p.read_text()) for c, e, f in MATRICES
            if (p := DATA / f"{c}-{tag(e, f)}.json").exists()]
    docs = [d for d in docs if "measured" in d]
    out = ["Written by `python benchmarks/robustness_results.py --run` then `--update` (the shipped matrix, "
           "objective `fuel`, strategies `mpc` (causal, H = 20, the shipped price), `ecms` (A-ECMS), `rule`; "
           "one `emt robustness --cycle C --estimator E --json --report` per table, a local pool of 2 "
           "processes on a 2-core machine). The heatmaps' number is the gap, the colour each strategy's gap "
           "minus its own nominal gap.", ""]
    cols = (("runs to the end", "all clean"), ("charge-sustaining", "MPC charge-sustaining"),
            ("nominal gap", "MPC ≤ own nominal + 1.0 pt"), ("gap + 0.05", "MPC ≤ A-ECMS + 0.05 pt"),
            ("on the mean", "MPC below A-ECMS on the mean (MPC vs A-ECMS)"),
            ("aged case", "aged DP ≠ nominal DP"))
    summary = ["| matrix | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for d in docs:
        cells = []
        for key, _ in cols:
            t = next((t for t in d["targets"] if key in t["target"]), None)
            word = "—" if t is None else ("holds" if t["holds"] else "**FAILS**")
            if t is not None and key == "on the mean":
                word += " (" + t["detail"].replace("mean gap ", "").replace("mpc ", "").replace("ecms ", "") \
                    .replace(",", " vs") + ")"
            if t is not None and key == "charge-sustaining" and not t["holds"]:
                word += " (" + t["detail"].replace("not in: ", "") + ")"
            cells.append(word)
        summary.append(f"| {d['cycle']}, {_label(d)} | " + " | ".join(cells) + " |")
    out += ["**The targets, per matrix:**", "", *summary, ""]
    for d in docs:
        out += [render_one(d), ""]
    return "\n".join(out).rstrip() + "\n"


def update() -> None:
    from emtmpc.io import write_atomic

    text = DOC.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC}: markers {BEGIN} … {END} not found")
    a, b = text.index(BEGIN) + len(BEGIN), text.index(END)
    write_atomic(DOC, text[:a] + "\n" + render() + text[b:])
    print(f"updated {DOC}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", action="store_true")
    g.add_argument("--update", action="store_true")
    g.add_argument("--render", action="store_true")
    a = ap.parse_args()
    if a.run:
        run()
    elif a.update:
        update()
    else:
        print(render())
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "robustness_results")
