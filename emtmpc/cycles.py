"""Drive cycles: CSV loading with validation, and the per-stage demand the strategies consume.

File format: a header line, then one row per sample::

    t_s,speed_kmh,resistance_coeff,grade_pct,p_elec_kw

``t_s`` starts at 0 and grows by a constant step; ``grade_pct`` and ``p_elec_kw`` may be
omitted (then 0); no other column is allowed. Every rejection is one :class:`CycleError` line
naming the file, the line (``line`` = physical line of the file, the header being line 1, and
``data row`` = 1-based row below the header), the column, the value and the limit.

A cycle of ``N + 1`` samples has ``N`` stages ``[t_k, t_k+1]``. :func:`make_stages` evaluates
each stage at its mean speed with ``a = (v_k+1 - v_k)/dt`` (energy-consistent, see
:mod:`emtmpc.model.longitudinal`); the resistance coefficient, the grade and the electric
demand of a stage are those of its first sample ``k`` (zero-order hold).
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emtmpc.config import PatternConfig
from emtmpc.errors import ConfigError, CycleError
from emtmpc.model.longitudinal import Longitudinal
from emtmpc.patterns import classify_offline
from emtmpc.resources import resolve
from emtmpc.units import KMH_TO_M_S, KW, M_S_TO_KMH

log = logging.getLogger(__name__)

REQUIRED_COLUMNS = ("t_s", "speed_kmh", "resistance_coeff")
OPTIONAL_COLUMNS = ("grade_pct", "p_elec_kw")
COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS

T0_TOL_S = 1e-6          # |t_0| and step deviations allowed [s]
STEP_TOL_S = 1e-6
RESISTANCE_MAX = 0.5     # plausibility: soft snow / swamp is ~0.25 (Wong, ch. 2); 0.5 is a typo
GRADE_MAX_PCT = 60.0     # the usual gradeability requirement of tracked vehicles (31 degrees)
SPEED_MARGIN = 1.05      # a trace may exceed the vehicle's top speed by 5 % (measurement noise)


@dataclass(frozen=True, eq=False)
class Cycle:
    """A validated drive cycle, SI inside. Arrays are read-only. (eq=False: arrays.)"""

    name: str
    path: Path
    t_s: np.ndarray
    speed_m_s: np.ndarray
    resistance_coeff: np.ndarray
    grade_pct: np.ndarray
    p_elec_w: np.ndarray
    dt: float
    duration_s: float

    @property
    def n_stages(self) -> int:
        return int(self.t_s.size - 1)

    @property
    def speed_kmh(self) -> np.ndarray:
        return self.speed_m_s / KMH_TO_M_S

    @property
    def distance_m(self) -> float:
        """Distance [m] with the speed linear within each stage (trapezoid)."""
        return float(np.sum(0.5 * (self.speed_m_s[:-1] + self.speed_m_s[1:])) * self.dt)


@dataclass(frozen=True, eq=False)
class Stages:
    """The N = len(t) - 1 stages of a cycle, SI. ``pattern``: 0 low, 1 medium, 2 high."""

    dt: float
    v: np.ndarray          # mean speed of the stage [m/s]
    a: np.ndarray          # acceleration [m/s^2]
    f: np.ndarray          # resistance coefficient [-]
    grade_pct: np.ndarray  # grade [%]
    p_c: np.ndarray        # electric demand [W]
    force: np.ndarray      # tractive force at the sprockets [N]
    p_d: np.ndarray        # driving power demand [W], negative when braking
    pattern: np.ndarray    # int8, offline classification of the stage mean speed

    @property
    def n(self) -> int:
        return int(self.v.size)


def _where(path: Path, line: int, row: int | None = None, column: str | None = None) -> str:
    s = f"{path}: line {line}"
    if row is not None:
        s += f" (data row {row})"
    if column is not None:
        s += f", column '{column}'"
    return s


def _read_rows(path: Path) -> tuple[int, list[str], list[tuple[int, list[str]]]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header: list[str] | None = None
            header_line = 1
            rows: list[tuple[int, list[str]]] = []
            for fields in reader:
                if not fields or all(not x.strip() for x in fields):
                    continue  # blank line
                if header is None:
                    header = [x.strip() for x in fields]
                    header_line = reader.line_num
                else:
                    rows.append((reader.line_num, fields))
    except UnicodeDecodeError as exc:
        raise CycleError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except csv.Error as exc:
        raise CycleError(f"{path}: not a valid CSV file: {exc}") from None
    except OSError as exc:
        raise CycleError(f"{path}: cannot read: {exc.strerror}") from None
    if header is None:
        raise CycleError(f"{path}: empty file: no header line; expected header '{','.join(COLUMNS)}' "
                         f"(grade_pct and p_elec_kw optional)")
    return header_line, header, rows


def _check_header(path: Path, line: int, header: list[str]) -> None:
    seen: set[str] = set()
    for i, name in enumerate(header, start=1):
        if name not in COLUMNS:
            raise CycleError(f"{_where(path, line)} (header), column {i}: unknown column '{name}'; "
                             f"allowed columns: {', '.join(COLUMNS)}")
        if name in seen:
            raise CycleError(f"{_where(path, line)} (header), column {i}: duplicate column '{name}'")
        seen.add(name)
    for name in REQUIRED_COLUMNS:
        if name not in seen:
            raise CycleError(f"{_where(path, line)} (header): missing column '{name}' (header is "
                             f"'{','.join(header)}'); required: {', '.join(REQUIRED_COLUMNS)}")


def _parse(path: Path, header: list[str], rows: list[tuple[int, list[str]]]) -> dict[str, np.ndarray]:
    n_col = len(header)
    data = np.empty((len(rows), n_col), dtype=float)
    for r, (line, fields) in enumerate(rows):
        if len(fields) != n_col:
            raise CycleError(f"{_where(path, line, r + 1)}: {len(fields)} field(s), the header has "
                             f"{n_col} ({','.join(header)})")
        for c, cell in enumerate(fields):
            text = cell.strip()
            try:
                x = float(text)
            except ValueError:
                raise CycleError(f"{_where(path, line, r + 1, header[c])}: value {text!r} is not a "
                                 f"number") from None
            if not math.isfinite(x):
                raise CycleError(f"{_where(path, line, r + 1, header[c])}: value {text!r} is not "
                                 f"finite (NaN and infinity are not allowed)")
            data[r, c] = x
    cols = {name: data[:, i] for i, name in enumerate(header)}
    for name in OPTIONAL_COLUMNS:
        cols.setdefault(name, np.zeros(len(rows)))
    return cols


def _step_problem(step: float, dt: float) -> str:
    """Name a step that differs from ``dt``: a gap (a whole number of steps missing, as between
    the trips of a day log) or a non-uniform step (a trace to resample)."""
    ratio = step / dt
    if ratio > 1.5 and abs(ratio - round(ratio)) * dt <= STEP_TOL_S:
        return f"a gap of {step:g} s ({round(ratio) - 1} sample(s) of {dt:g} s missing)"
    return f"a non-uniform step of {step:g} s"


def _validate(path: Path, cols: dict[str, np.ndarray], lines: list[int], max_accel: float | None,
              max_decel: float | None, max_speed_kmh: float | None) -> float:
    """Check the values; return the constant step [s]."""

    def at(i: int, column: str) -> str:
        return _where(path, lines[i], i + 1, column)

    t = cols["t_s"]
    if abs(t[0]) > T0_TOL_S:
        raise CycleError(f"{at(0, 't_s')}: value {t[0]:g} s; the first time must be 0 "
                         f"(tolerance {T0_TOL_S:g} s)")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0.0)
    if bad.size:
        i = int(bad[0]) + 1
        raise CycleError(f"{at(i, 't_s')}: value {t[i]:g} s is not greater than the previous "
                         f"{t[i - 1]:g} s; t_s must be strictly increasing")
    dt = float(steps[0])
    bad = np.flatnonzero(np.abs(steps - dt) > STEP_TOL_S)
    if bad.size:
        i = int(bad[0]) + 1
        raise CycleError(f"{at(i, 't_s')}: {_step_problem(steps[i - 1], dt)} from t_s = "
                         f"{t[i - 1]:g} s (line {lines[i - 1]}) to {t[i]:g} s; the step must be "
                         f"constant, {dt:g} s as in the first step (tolerance {STEP_TOL_S:g} s)")

    def range_check(column: str, lo: float | None, hi: float | None, unit: str, what: str) -> None:
        x = cols[column]
        mask = np.zeros(x.shape, dtype=bool)
        if lo is not None:
            mask |= x < lo
        if hi is not None:
            mask |= x > hi
        idx = np.flatnonzero(mask)
        if idx.size:
            i = int(idx[0])
            raise CycleError(f"{at(i, column)}: value {x[i]:g}{unit} is outside {what}")

    range_check("speed_kmh", 0.0, None, " km/h", "the allowed range: speed must be >= 0")
    range_check("resistance_coeff", 0.0, RESISTANCE_MAX, "",
                f"the plausible range [0, {RESISTANCE_MAX:g}]")
    range_check("grade_pct", -GRADE_MAX_PCT, GRADE_MAX_PCT, " %",
                f"the allowed range [-{GRADE_MAX_PCT:g}, {GRADE_MAX_PCT:g}] %")
    range_check("p_elec_kw", 0.0, None, " kW", "the allowed range: electric demand must be >= 0")
    if max_speed_kmh is not None:
        lim = SPEED_MARGIN * float(max_speed_kmh)
        range_check("speed_kmh", None, lim, " km/h",
                    f"the vehicle's range: at most {SPEED_MARGIN:g} x max_speed_kmh "
                    f"{float(max_speed_kmh):g} = {lim:g} km/h")

    v = cols["speed_kmh"] * KMH_TO_M_S
    acc = np.diff(v) / dt
    checks = []
    if max_accel is not None:
        checks.append((np.flatnonzero(acc > max_accel), max_accel, "acceleration", "max_accel_m_s2"))
    if max_decel is not None:
        checks.append((np.flatnonzero(-acc > max_decel), max_decel, "deceleration", "max_decel_m_s2"))
    for idx, lim, word, key in checks:
        if idx.size:
            i = int(idx[0]) + 1
            s = cols["speed_kmh"]
            raise CycleError(f"{at(i, 'speed_kmh')}: value {s[i]:g} km/h after {s[i - 1]:g} km/h "
                             f"over {dt:g} s is {'an' if word[0] == 'a' else 'a'} {word} of "
                             f"{abs(acc[i - 1]):.3g} m/s^2, above "
                             f"{key} = {lim:g} m/s^2")
    return dt


def load_cycle(name_or_path: str | Path, *, max_accel_m_s2: float | None = None,
               max_decel_m_s2: float | None = None, max_speed_kmh: float | None = None) -> Cycle:
    """Read and validate a cycle CSV (a shipped name such as ``reference`` or a path).

    Acceleration and deceleration are checked against the limits given (the vehicle's; no
    vehicle is loaded here), the speed against ``1.05 * max_speed_kmh``, each only when given.
    """
    try:
        path = resolve("cycles", name_or_path)
    except ConfigError as exc:
        raise CycleError(str(exc)) from None
    header_line, header, rows = _read_rows(path)
    _check_header(path, header_line, header)
    if len(rows) < 2:
        raise CycleError(f"{path}: {len(rows)} data row(s); a cycle needs at least 2 (one stage)")
    cols = _parse(path, header, rows)
    dt = _validate(path, cols, [line for line, _ in rows], max_accel_m_s2, max_decel_m_s2,
                   max_speed_kmh)

    def ro(x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=float)
        x.setflags(write=False)
        return x

    t = ro(cols["t_s"])
    cycle = Cycle(name=path.stem, path=path, t_s=t, speed_m_s=ro(cols["speed_kmh"] * KMH_TO_M_S),
                  resistance_coeff=ro(cols["resistance_coeff"]), grade_pct=ro(cols["grade_pct"]),
                  p_elec_w=ro(cols["p_elec_kw"] * KW), dt=dt, duration_s=float(t[-1] - t[0]))
    log.info("loaded cycle %s: %d samples, dt %g s, %g s", cycle.name, t.size, dt, cycle.duration_s)
    return cycle


def make_stages(cycle: Cycle, longitudinal: Longitudinal, patterns: PatternConfig) -> Stages:
    """Per-stage demand: mean speed, acceleration, force, P_d, electric demand and pattern."""
    v0, v1 = cycle.speed_m_s[:-1], cycle.speed_m_s[1:]
    f = cycle.resistance_coeff[:-1].copy()
    grade = cycle.grade_pct[:-1].copy()
    vm, a, force, p_d = longitudinal.stage(v0, v1, cycle.dt, f, grade)
    # Classified in km/h rounded to 1e-9 km/h: the km/h -> m/s -> km/h round trip must not move
    # a mean speed that lies exactly on a boundary (e.g. 30 and 40 km/h -> 35) off it.
    pattern = classify_offline(np.round(vm * M_S_TO_KMH, 9), patterns)
    arrays = {"v": vm, "a": a, "f": f, "grade_pct": grade, "p_c": cycle.p_elec_w[:-1].copy(), "force": force,
                  "p_d": p_d, "pattern": pattern}
    for x in arrays.values():
        x.setflags(write=False)
    return Stages(dt=cycle.dt, **arrays)
