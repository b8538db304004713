"""Adapt public speed traces (NREL FASTSim's cycle folder, Apache-2.0) to the tracked vehicle.

Sources, read from the folder given as ``--source`` (LICENSE-fastsim; README.md of this folder
lists each file, its origin and what is done to it):

* ``udds.csv``, ``hwfet.csv``, ``us06.csv`` (the ``fastsim`` 2.1.5 wheel) and ``NREL13.csv``
  (FASTSim repository): columns ``cycSecs, cycMps, cycGrade, cycRoadType``, 1 Hz;
* ``HHDDTCruiseSmooth.csv`` (same columns): its time is not uniform (a first step of 69.5 s,
  then 1 s on the half second), so the speed and the grade are resampled to t = 0, 1, 2, ... s
  by linear interpolation;
* ``TSDC_tripno_42648_cycle.csv`` (``time_s, mps, grade``): a recorded trip with its road grade;
* ``cmap_<vehicle>_1_<date>.csv`` (``timestamp, cycle_sec, timestep, speed_mph, ...``): a whole
  day of GPS speed of one vehicle, several trips with gaps in the log between them. The trips
  are JOINED into one cycle (see ``join_day``): a gap of at most IDLE_CAP_S at rest is kept as
  recorded (a wait with the engine on), a longer one (the vehicle parked) becomes a stop of
  IDLE_CAP_S, and a gap with the vehicle moving on either side (a GPS dropout while driving) is
  bridged by linear interpolation over its recorded length.

Writes ``<name>_tracked.csv`` beside this file. Deterministic rules, documented in README.md:

1. speed scaled by ``k = 0.92 * 72 km/h / max(speed)`` so the cycle tops out at 66.24 km/h
   (accelerations shrink by ``k`` too);
2. grade: rise/run to percent (only the TSDC trip has a grade; the others are flat, 0);
3. resistance coefficient from the scaled speed: 0.10 below 20 km/h (rough ground),
   0.05 from 20 to 60 km/h (dirt road), 0.03 above 60 km/h (paved road), smoothed by a
   centred 15 s moving average and rounded to 4 decimals;
4. electric demand: a 40 kW base load plus a seeded train of bursts (3-10 s, 40-100 kW every
   40-120 s; seed per cycle in SOURCES), 1 decimal;
5. where the scaled trace still asks more than the vehicle can do, the speed follows it as
   closely as the limits allow: a forward pass caps each stage's acceleration at the
   vehicle's max_accel_m_s2 and at the force and power margins (|F| <= 105 kN,
   P_d <= 620 kW, P_d + P_c <= 780 kW; hard bounds 110 kN / 650 kW / 800 kW), a backward
   pass caps decelerations at max_decel_m_s2 and the braking force at 105 kN.

Each file is then reloaded with :func:`emtmpc.cycles.load_cycle` under the vehicle's limits,
checked against the hard bounds and its figures printed.

Run: ``python configs/cycles/adapt_public.py --source DIR [--only NAME,...]``.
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
DT = 1.0
TOP_FRACTION = 0.92
#: a gap in a day log at rest up to this long is kept as recorded (a wait with the engine on:
#: the longest in the three logs is 94 s); a longer one (the shortest is 203 s: the vehicle
#: parked for an errand, at work, at home) becomes a stop this long. Hours of key-off time are
#: not driving, and idling through them would make the electric load the whole cycle.
IDLE_CAP_S = 120.0
MPH_TO_M_S = 0.44704


def read_fastsim(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A FASTSim trace (``cycSecs, cycMps, cycGrade``; a byte-order mark allowed), 1 Hz from 0.
    An empty grade is read as 0, flat (``wmtc_all.csv`` leaves it empty in its parts 2 and 3;
    none of the shipped sources has one)."""
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["cycSecs"]) for r in rows])
    v = np.array([float(r["cycMps"]) for r in rows])
    grade = np.array([float(r["cycGrade"] or 0.0) for r in rows])
    if not np.allclose(np.diff(t), DT) or t[0] != 0.0:
        raise SystemExit(f"{path}: expected a 1 Hz trace starting at 0 s")
    return t, v, grade


def read_fastsim_resampled(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A FASTSim trace with a non-uniform time, resampled to 0, 1, ... s (linear interpolation
    of speed and grade between the recorded samples; the last whole second ends the cycle)."""
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    t_raw = np.array([float(r["cycSecs"]) for r in rows])
    v_raw = np.array([float(r["cycMps"]) for r in rows])
    g_raw = np.array([float(r["cycGrade"]) for r in rows])
    if t_raw[0] != 0.0 or np.any(np.diff(t_raw) <= 0):
        raise SystemExit(f"{path}: expected a strictly increasing time from 0 s")
    t = np.arange(0.0, np.floor(t_raw[-1]) + DT, DT)
    return t, np.interp(t, t_raw, v_raw), np.interp(t, t_raw, g_raw)


def read_tsdc(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An NREL TSDC trip (``time_s, mps, grade``), 1 Hz from 0."""
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["time_s"]) for r in rows])
    v = np.array([float(r["mps"]) for r in rows])
    grade = np.array([float(r["grade"]) for r in rows])
    if not np.allclose(np.diff(t), DT) or t[0] != 0.0:
        raise SystemExit(f"{path}: expected a 1 Hz trace starting at 0 s")
    return t, v, grade


def join_day(cycle_sec: np.ndarray, v: np.ndarray, cap_s: float = IDLE_CAP_S
             ) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float, str]]]:
    """Join a day log's trips into one 1 Hz trace; returns time, speed and the gaps as
    ``(recorded s, shipped s, kind)``. See IDLE_CAP_S and the module docstring."""
    steps = np.diff(cycle_sec)
    if np.any(steps < DT) or not np.allclose(steps, np.round(steps)):
        raise SystemExit("day log: time steps must be whole seconds >= 1")
    out = [float(v[0])]
    gaps: list[tuple[float, float, str]] = []
    for i, step in enumerate(steps):
        v0, v1 = float(v[i]), float(v[i + 1])
        if step > DT:
            if v0 > 0.0 or v1 > 0.0:              # a dropout while driving: bridge it
                m = int(round(step))
                out.extend(v0 + (v1 - v0) * np.arange(1, m) / m)
                gaps.append((float(step), float(step), "bridged"))
            else:                                 # at rest: a stop, capped
                m = int(round(min(step, cap_s)))
                out.extend([0.0] * (m - 1))
                gaps.append((float(step), float(m), "stop kept" if step <= cap_s else "stop capped"))
        out.append(v1)
    speed = np.array(out)
    return np.arange(speed.size) * DT, speed, gaps


def read_cmap(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A whole-day GPS log (``cycle_sec``, ``speed_mph``), its trips joined (:func:`join_day`);
    no grade in the log (0)."""
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
    sec = np.array([float(r["cycle_sec"]) for r in rows])
    v = np.array([float(r["speed_mph"]) for r in rows]) * MPH_TO_M_S
    t, speed, gaps = join_day(sec, v)
    kinds = {k: sum(1 for g in gaps if g[2] == k) for k in ("stop kept", "stop capped", "bridged")}
    print(f"{path.name}: {len(rows)} samples over {sec[-1] - sec[0]:g} s, {len(gaps)} gap(s) "
          f"({', '.join(f'{n} {k}' for k, n in kinds.items())}): {t[-1]:g} s shipped")
    return t, speed, np.zeros_like(speed)


#: shipped name -> (source file, reader, seed of the electric-load bursts)
SOURCES = {
    "udds": ("udds.csv", read_fastsim, 1369),      # seeds: the cycles' durations, for memorability
    "hwfet": ("hwfet.csv", read_fastsim, 765),
    "us06": ("us06.csv", read_fastsim, 600),
    "nrel13": ("NREL13.csv", read_fastsim, 864),
    "hhddt_cruise": ("HHDDTCruiseSmooth.csv", read_fastsim_resampled, 2291),
    "tsdc42648": ("TSDC_tripno_42648_cycle.csv", read_tsdc, 300),
    "cmap4107032": ("cmap_4107032_1_2007-05-21.csv", read_cmap, 4107032),   # seeds: vehicle ids
    "cmap4109114": ("cmap_4109114_1_2007-05-17.csv", read_cmap, 4109114),
    "cmap4112082": ("cmap_4112082_1_2007-07-03.csv", read_cmap, 4112082),
}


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


def _traction_ok(lon: Longitudinal, v0: float, v1: float, f: float, grade: float,
                 p_c_w: float) -> bool:
    _, _, force, p_d = lon.stage(v0, v1, DT, f, grade)
    return bool(force <= F_AIM_N and p_d <= PD_AIM_W and p_d + p_c_w <= PTOT_AIM_W)


def _slow_down(lon: Longitudinal, v0: float, f: float, grade: float, p_c_w: float,
               d_max: float) -> float:
    """A speed after ``v0`` that keeps the traction margins (the bisection's feasible end)."""
    v1 = max(0.0, v0 - d_max * DT)
    if not _traction_ok(lon, v0, v1, f, grade, p_c_w):
        raise SystemExit(f"grade {grade:g} %: even slowing at {d_max:g} m/s^2 from "
                         f"{v0 * 3.6:.1f} km/h breaks the traction margins")
    return v1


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
            if not _feasible(lon, lo, lo, f[k], grade[k], p_c_w[k], a_max, np.inf):
                lo = _slow_down(lon, out[k], f[k], grade[k], p_c_w[k], d_max)
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _feasible(lon, out[k], mid, f[k], grade[k], p_c_w[k],
                                                a_max, np.inf) else (lo, mid)
            out[k + 1] = lo
            n_fwd += 1
        elif out[k + 1] <= out[k] and not _traction_ok(lon, out[k], out[k + 1], f[k], grade[k],
                                                       p_c_w[k]):
            # a climb the vehicle cannot hold at this speed (real grade): slow down as little
            # as the limits allow, as a power-limited heavy vehicle does
            lo, hi = _slow_down(lon, out[k], f[k], grade[k], p_c_w[k], d_max), out[k + 1]
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _traction_ok(lon, out[k], mid, f[k], grade[k],
                                                   p_c_w[k]) else (lo, mid)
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
    filename, reader, seed = SOURCES[name]
    t, v, grade_rr = reader(source / filename)
    k = TOP_FRACTION * body.max_speed_kmh / (v.max() * 3.6)
    v_kmh = v * 3.6 * k
    grade_pct = np.round(grade_rr * 100.0, 2)
    f = resistance_rule(v_kmh)
    p_kw = electric_rule(v.size, seed)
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
                    help="folder holding the source traces (see the module docstring)")
    ap.add_argument("--out-dir", type=Path, default=HERE)
    ap.add_argument("--only", default="", help=f"comma-separated subset of {', '.join(SOURCES)}")
    args = ap.parse_args()
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(SOURCES)
    unknown = sorted(set(names) - set(SOURCES))
    if unknown:
        raise SystemExit(f"--only: unknown cycle(s) {', '.join(unknown)}; known: {', '.join(SOURCES)}")
    for name in names:
        path = adapt(name, args.source, args.out_dir)
        for key, val in figures(path).items():
            print(f"  {key}: {val}")


if __name__ == "__main__":
    main()
