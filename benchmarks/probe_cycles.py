"""Five synthetic probe cycles unlike the shipped ones, and the causal strategies on them
(docs/mpc.md, "A prior worth T0 seconds" and "Where the MPC still loses").

    python benchmarks/probe_cycles.py --write DIR            # the five CSVs only
    python benchmarks/probe_cycles.py --run [--out FILE]     # write them to a temporary folder, run them
                                                             # (docs/results/probes.json: --out's last run)

The shipped cycles are recorded or standard traces; all ten of them train the causal strategies
for a cycle outside the set. These probes test what the leave-one-out study cannot: driving that
no training cycle resembles. Each is built from constant-acceleration segments (duration [s],
speed at the segment's end [km/h]) and adapted to the tracked vehicle by exactly the rules of the
shipped public cycles (``configs/cycles/adapt_public.py``: speed scaled to top out at 66.24
km/h, resistance by speed, the seeded electric bursts, the vehicle's limits):

* ``probe_modal``: four urban modules (plateaus 15 / 32 / 50 km/h) and an extra-urban one
  (70 / 50 / 70 / 100 / 120 km/h) in the manner of the European modal cycle, 1180 s; the
  segment table is written here, not taken from a regulation's trace;
* ``probe_cruise``: two long cruises at constant speed with one stop, 1100 s;
* ``probe_stopgo``: thirty repetitions of 15 s at rest, 10 s up to 40 km/h, 10 s at 40 km/h and
  8 s down to rest (scaled to 66 km/h, then limited by the vehicle), 1290 s: stationary driving
  whose price of charge is far below the training cycles';
* ``probe_bus``: twenty stops of a bus route, 30 s at rest, 12 s up to 30 km/h, 20 s at it,
  10 s down and 45 s at rest (scaled to 66 km/h, then limited by the vehicle), 2370 s: long
  standstills with the on-board electric load, a price of charge below the training cycles';
* ``probe_hill``: a cruise at 50 km/h (scaled to 66, limited by the vehicle) over a road that
  climbs at 3 % and descends at 3 % in turns of 300 s, 1920 s: a price far above the training
  cycles'.

``--run`` is ``emt crossval --objective fuel`` on the five files (every causal strategy trained
on the ten shipped cycles, the DP as the reference; minutes), and prints its table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:       # numpy is imported where used, under the entry's interrupt handlers
    import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # run from a checkout: the checkout's package first
    sys.path.insert(0, str(ROOT))

_ECE = [(11, 0), (4, 15), (8, 15), (5, 0), (21, 0), (5, 15), (2, 15), (5, 32), (24, 32), (11, 0), (21, 0),
        (5, 15), (2, 15), (9, 35), (2, 35), (8, 50), (12, 50), (8, 35), (13, 35), (12, 0), (7, 0)]
_EXTRA = [(20, 0), (41, 70), (50, 70), (8, 50), (69, 50), (13, 70), (50, 70), (35, 100), (30, 100),
          (20, 120), (10, 120), (34, 0), (20, 0)]
#: a road grade: (start [s], period [s], amplitude [rise/run]) of a square wave, up first
Grade = tuple[float, float, float]
#: name -> (segments, seed of the electric bursts (the duration), road grade or None: flat)
PROBES: dict[str, tuple[list[tuple[int, float]], int, Grade | None]] = {
    "probe_modal": (_ECE * 4 + _EXTRA, 1180, None),
    "probe_cruise": ([(20, 0), (40, 100), (600, 100), (40, 0), (20, 0), (30, 80), (300, 80), (30, 0), (20, 0)], 1100,
                     None),
    "probe_stopgo": ([(15, 0), (10, 40), (10, 40), (8, 0)] * 30, 1290, None),
    "probe_bus": ([(30, 0), (12, 30), (20, 30), (10, 0), (45, 0)] * 20 + [(30, 0)], 2370, None),
    "probe_hill": ([(20, 0), (40, 50)] + [(600, 50)] * 3 + [(40, 0), (20, 0)], 1920, (60.0, 600.0, 0.03)),
}


def trace(segments: list[tuple[int, float]], grade: Grade | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time [s], speed [m/s] and grade [rise/run] at 1 Hz from rest through ``segments``; the
    grade 0, or from ``grade``'s start a square wave of its period and amplitude (up in the first
    half of each period, down in the second)."""
    import numpy as np

    v = [0.0]
    for dur, v_end in segments:
        v0 = v[-1]
        v.extend(v0 + (v_end - v0) * i / dur for i in range(1, int(dur) + 1))
    speed = np.asarray(v) / 3.6
    t = np.arange(speed.size, dtype=float)
    g = np.zeros(speed.size)
    if grade is not None:
        start, period, amp = grade
        on = t >= start
        g[on] = np.where((t[on] - start) % period < period / 2.0, amp, -amp)
    return t, speed, g


def write(out_dir: Path) -> list[Path]:
    """The five probes, adapted by the shipped cycles' rules, as ``<name>_tracked.csv``."""
    sys.path.insert(0, str(ROOT / "configs" / "cycles"))
    import adapt_public

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (segments, seed, grade) in PROBES.items():
        adapt_public.SOURCES[name] = (name, lambda _path, s=segments, g=grade: trace(s, g), seed)
        paths.append(adapt_public.adapt(name, out_dir, out_dir))
    return paths


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", type=Path, help="write the five CSVs to this folder")
    ap.add_argument("--run", action="store_true", help="run emt crossval --objective fuel on them")
    ap.add_argument("--out", type=Path, help="with --run: also write crossval's JSON here")
    args = ap.parse_args()
    if not args.write and not args.run:
        ap.error("give --write DIR or --run")
    with tempfile.TemporaryDirectory() as tmp:
        paths = write(args.write or Path(tmp))
        if not args.run:
            return 0
        cmd = [sys.executable, "-m", "emtmpc.entry", "crossval", "--objective", "fuel",
               "--cycles", ",".join(str(p) for p in paths), "--json"]
        done = subprocess.run(cmd, check=False, capture_output=True, text=True, cwd=ROOT)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            return done.returncode
        doc = json.loads(done.stdout)
        for row in doc["rows"]:         # the probe's name: its CSV lived in a temporary folder
            row["cycle"] = Path(row["cycle"]).stem
        if args.out:
            from emtmpc.io import write_atomic

            write_atomic(args.out, json.dumps(doc, indent=1) + "\n")
        print("| probe | causal MPC | ΔSOC | A-ECMS | ΔSOC | oracle MPC |")
        print("|---|---:|---:|---:|---:|---:|")
        for row in doc["rows"]:
            m, dp = row["metrics"], row["metrics"]["dp"]["fuel_equiv_g"]

            def gap(k: str, m=m, dp=dp) -> str:
                return f"{100 * (m[k]['fuel_equiv_g'] - dp) / dp:.3f} %"

            print(f"| {row['cycle']} | {gap('mpc')} | {m['mpc']['delta_soc']:+.4f} | {gap('ecms')} | "
                  f"{m['ecms']['delta_soc']:+.4f} | {gap('mpc-oracle')} |")
    return 0


if __name__ == "__main__":
    from emtmpc.entry import run_script

    run_script(main, "probe_cycles")
