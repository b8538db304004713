"""Adapt the public EPA cycles shipped with NREL FASTSim 2.1.5 to the tracked vehicle.

Sources: ``udds.csv``, ``hwfet.csv``, ``us06.csv`` (columns ``cycSecs, cycMps, cycGrade,
cycRoadType``; Apache-2.0, see LICENSE-fastsim), read from the folder given as ``--source``
(the cycle folder of the ``fastsim`` 2.1.5 wheel). Writes ``<name>_tracked.csv`` beside this file. Deterministic rules,
documented in README.md:

1. speed scaled by ``k = 0.92 * 72 km/h / max(speed)`` so the cycle tops out at 66.24 km/h
   (accelerations shrink by ``k`` too);
2. grade: rise/run to percent (all three EPA cycles are flat, grade 0);
3. resistance coefficient from the scaled speed: 0.10 below 20 km/h (rough ground),
   0.05 from 20 to 60 km/h (dirt road), 0.03 above 60 km/h (paved road), smoothed by a
   centred 15 s moving average and rounded to 4 decimals;
4. electric demand: a 40 kW base load plus a seeded train of bursts (3-10 s, 40-100 kW every
   40-120 s; seed per cycle in SEEDS), 1 decimal;
5. where the scaled trace still asks more than the vehicle can do, the speed follows it as
   closely as the limits allow: a forward pass caps each stage's acceleration at the
   vehicle's max_accel_m_s2 and at the force and power margins (|F| <= 105 kN,
   P_d <= 620 kW, P_d + P_c <= 780 kW; hard bounds 110 kN / 650 kW / 800 kW), a backward
   pass caps decelerations at max_decel_m_s2 and the braking force at 105 kN.

Each file is then reloaded with :func:`emtmpc.cycles.load_cycle` under the vehicle's limits,
checked against the hard bounds and its figures printed.

Run: ``python configs/cycles/adapt_public.py --source DIR``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from emtmpc.config import load_vehicle
from emtmpc.model.longitudinal import Longitudinal

from make_reference import F_AIM_N, PD_AIM_W, PTOT_AIM_W, figures  # same folder

HERE = Path(__file__).resolve().parent
SOURCES = ("udds", "hwfet", "us06")
SEEDS = {"udds": 1369, "hwfet": 765, "us06": 600}   # the cycles' durations, for memorability
TOP_FRACTION = 0.92
DT = 1.0


def read_fastsim(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["cycSecs"]) for r in rows])
    v = np.array([float(r["cycMps"]) for r in rows])
    grade = np.array([float(r["cycGrade"]) for r in rows])
    if not np.allclose(np.diff(t), DT) or t[0] != 0.0:
        raise SystemExit(f"{path}: expected a 1 Hz trace starting at 0 s")
    return t, v, grade


def resistance_rule(v_kmh: np.ndarray) -> np.ndarray:
    f = np.where(v_kmh < 20.0, 0.10, np.where(v_kmh <= 60.0, 0.05, 0.03))
    f = np.convolve(np.pad(f, 7, mode="edge"), np.ones(15) / 15, mode="valid")
    return np.round(f, 4)


def electric_rule(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.full(n, 40.0)
    k = int(rng.integers(40, 120)) // 2
    while k < n:
        m = int(rng.integers(3, 11))
        a = float(rng.uniform(40.0, 100.0))
        seg = np.full(m, a)
        seg[0] = seg[-1] = 0.5 * a
        p[k:k + m] += seg[: max(0, min(m, n - k))]
        k += m + int(rng.integers(40, 120))
    return np.round(p, 1)


def _feasible(lon: Longitudinal, v0: float, v1: float, f: float, grade: float, p_c_w: float,
              a_max: float, d_max: float) -> bool:
    a = (v1 - v0) / DT
    if a > a_max or -a > d_max:
        return False
    _, _, force, p_d = lon.stage(v0, v1, DT, f, grade)
    return bool(abs(force) <= F_AIM_N and p_d <= PD_AIM_W and p_d + p_c_w <= PTOT_AIM_W)


def limit_trace(v: np.ndarray, f: np.ndarray, grade: np.ndarray, p_c_w: np.ndarray,
                lon: Longitudinal, a_max: float, d_max: float) -> tuple[np.ndarray, int, int]:
    """Follow the trace as closely as the limits allow; return the speeds and the number of
    stages capped by the forward (acceleration) and backward (deceleration) passes."""
    out = v.copy()
    n_fwd = n_bwd = 0
    for k in range(v.size - 1):                       # forward: cap accelerations
        if out[k + 1] > out[k] and not _feasible(lon, out[k], out[k + 1], f[k], grade[k], p_c_w[k],
                                                 a_max, np.inf):
            lo, hi = out[k], out[k + 1]               # lo is feasible (a = 0 at cruise)
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _feasible(lon, out[k], mid, f[k], grade[k], p_c_w[k],
                                                a_max, np.inf) else (lo, mid)
            out[k + 1] = lo
            n_fwd += 1
    for k in range(v.size - 2, -1, -1):               # backward: cap decelerations
        if out[k] > out[k + 1] and not _feasible(lon, out[k], out[k + 1], f[k], grade[k], p_c_w[k],
                                                 np.inf, d_max):
            lo, hi = out[k + 1], out[k]
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _feasible(lon, mid, out[k + 1], f[k], grade[k], p_c_w[k],
                                                np.inf, d_max) else (lo, mid)
            out[k] = lo
            n_bwd += 1
    return out, n_fwd, n_bwd


def adapt(name: str, source: Path, out_dir: Path) -> Path:
    veh = load_vehicle()
    body = veh.vehicle
    lon = Longitudinal.from_config(body)
    t, v, grade_rr = read_fastsim(source / f"{name}.csv")
    k = TOP_FRACTION * body.max_speed_kmh / (v.max() * 3.6)
    v_kmh = v * 3.6 * k
    grade_pct = np.round(grade_rr * 100.0, 2)
    f = resistance_rule(v_kmh)
    p_kw = electric_rule(v.size, SEEDS[name])
    v_lim, n_fwd, n_bwd = limit_trace(v_kmh / 3.6, f, grade_pct, p_kw * 1e3, lon,
                                      body.max_accel_m_s2, body.max_decel_m_s2)
    v_out = np.round(v_lim * 3.6, 3)
    # Rounding may lift a capped stage by < 0.5e-3 km/h: the hard bounds keep 5 % margin.
    path = out_dir / f"{name}_tracked.csv"
    with open(path, "w", newline="\n") as fh:
        fh.write("t_s,speed_kmh,resistance_coeff,grade_pct,p_elec_kw\n")
        for i in range(t.size):
            fh.write(f"{t[i]:g},{v_out[i]:.3f},{f[i]:.4f},{grade_pct[i]:.2f},{p_kw[i]:.1f}\n")
    print(f"wrote {path}: scale {k:.4f}, {n_fwd} stage(s) acceleration-capped, {n_bwd} "
          f"deceleration-capped, max |speed change| vs scaled trace "
          f"{np.max(np.abs(v_out - v_kmh)):.2f} km/h")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, required=True,
                    help="folder holding FASTSim's udds.csv, hwfet.csv and us06.csv")
    ap.add_argument("--out-dir", type=Path, default=HERE)
    args = ap.parse_args()
    for name in SOURCES:
        path = adapt(name, args.source, args.out_dir)
        for key, val in figures(path).items():
            print(f"  {key}: {val}")


if __name__ == "__main__":
    main()
