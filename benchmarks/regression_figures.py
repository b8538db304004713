"""Record or check every strategy's closed-loop metrics on the shipped cycles.

``python benchmarks/regression_figures.py --record FILE`` runs each strategy of the default
comparison on each shipped cycle (and two estimator runs) and writes the metrics, without the
wall-clock step times, to FILE. ``--check FILE`` runs the same and compares every number to
the recorded one at ``--rtol`` (default 1e-9): the guard of a refactoring that must not change
results.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

STRATEGIES = ("dp", "dp-fuel", "mpc", "mpc-oracle", "rule")
CYCLES = ("reference", "hwfet_tracked", "udds_tracked", "us06_tracked")
EXTRA = (("rule", "reference", "ekf"), ("mpc", "reference", "ekf"))
DROP = ("step_time_ms", "startup_ms", "controller")


def _run(strategy: str, cycle: str, estimator: str) -> dict:
    from emtmpc.sim.loop import simulate
    from emtmpc.sim.spec import RunSpec

    res = simulate(RunSpec(strategy=strategy, cycle=cycle, estimator=estimator,
                           plant={"sensor_noise": estimator != "truth"}))
    return {k: v for k, v in res.metrics.items() if k not in DROP}


def collect() -> dict:
    out = {}
    runs = [(s, c, "truth") for c in CYCLES for s in STRATEGIES] + list(EXTRA)
    for s, c, e in runs:
        key = f"{s}/{c}/{e}"
        print(f"running {key}", file=sys.stderr, flush=True)
        out[key] = _run(s, c, e)
    return out


def _flatten(d, prefix=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _flatten(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _flatten(v, f"{prefix}[{i}]")
    else:
        yield prefix, d


def compare(old: dict, new: dict, rtol: float) -> list[str]:
    bad = []
    for run, m_old in old.items():
        a = dict(_flatten(m_old))
        b = dict(_flatten(new.get(run, {})))
        for key, va in a.items():
            vb = b.get(key, "<missing>")
            if isinstance(va, (int, float)) and isinstance(vb, (int, float)):
                if not math.isclose(va, vb, rel_tol=rtol, abs_tol=1e-12):
                    bad.append(f"{run} {key}: {va!r} -> {vb!r}")
            elif va != vb:
                bad.append(f"{run} {key}: {va!r} -> {vb!r}")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--record", type=Path)
    g.add_argument("--check", type=Path)
    ap.add_argument("--rtol", type=float, default=1e-9)
    args = ap.parse_args(argv)
    new = collect()
    if args.record:
        from emtmpc.io import write_atomic

        write_atomic(args.record, json.dumps(new, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(new)} runs to {args.record}")
        return 0
    bad = compare(json.loads(args.check.read_text()), new, args.rtol)
    for line in bad:
        print(line)
    print(f"{len(new)} runs, {len(bad)} differences at rtol {args.rtol}")
    return 1 if bad else 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "regression_figures")
