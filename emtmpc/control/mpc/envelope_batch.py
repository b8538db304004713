"""Compiled pieces of one MPC step (numba): stage costs on the decision grid, their convex
hulls as segment slopes, the terminal slopes, and the stage-0 hull vertices.

Each mirrors a numpy reference kept beside it for the tests: :func:`stage_cost_grid` is
``objectives.normalised`` + ``comprehensive`` + the shortfall penalty; :func:`envelopes` is
``envelope.lower_hull`` + ``hull_at`` + ``envelope.clamp_slopes``. The ``*_into`` forms write
into preallocated arrays; the compiled step (:mod:`emtmpc.control.mpc.convexify`) calls them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from emtmpc.control.mpc.envelope import lower_hull, monotone_chain


class DecisionGrid(NamedTuple):
    """The compiled model's outputs on one decision grid, rows j (horizon steps) by columns d
    (decisions), all (H, D) float unless said: ``dsoc`` SOC increment over the step [-],
    ``fuel`` fuel rate [g/s], ``pemax``, ``pamax``, ``pbmax`` the engine's and machines A's and
    B's power reserves [W], ``shortfall`` undelivered traction power [W], ``mask`` (H, D) int
    the infeasibility bits; ``psmax`` the battery's discharge limit P_Smax [W] (one SOC)."""

    dsoc: np.ndarray
    fuel: np.ndarray
    pemax: np.ndarray
    pamax: np.ndarray
    pbmax: np.ndarray
    shortfall: np.ndarray
    mask: np.ndarray
    psmax: float


class StageRows(NamedTuple):
    """The preview rows the stage costs are priced for, (H,): ``v`` speed [m/s], ``force``
    traction force [N], ``pc`` auxiliary power demand [W]; ``w`` (H, 3) the rows' weights of
    J1, J2, J3 [-]."""

    v: np.ndarray
    force: np.ndarray
    pc: np.ndarray
    w: np.ndarray


class CostCoefs(NamedTuple):
    """The stage cost's coefficients: ``dt`` step length [s], ``gamma1`` the price of SOC
    [g per unit SOC], ``j1max`` J1's normaliser [g/s], ``sf_pen_per_w`` shortfall penalty
    [V-units per W s], ``ignore_bits`` mask bits that do not make a decision infeasible."""

    dt: float
    gamma1: float
    j1max: float
    sf_pen_per_w: float
    ignore_bits: int


class HullScratch(NamedTuple):
    """Preallocated scratch of the hull passes: ``px, py, xv, yv`` (D,) float (points' SOC
    increments [per mille] and costs [V-units s], hull vertices), ``pidx, order, hull`` (D,)
    int, ``counts`` (D + 1,) int, ``vals`` (B,) float (hull values at the breakpoints)."""

    px: np.ndarray
    py: np.ndarray
    pidx: np.ndarray
    order: np.ndarray
    counts: np.ndarray
    hull: np.ndarray
    xv: np.ndarray
    yv: np.ndarray
    vals: np.ndarray


class Envelopes(NamedTuple):
    """The horizon's hulls as the QP takes them (outputs): ``slopes`` (H, B - 1) segment
    slopes [V-units s per mille], ``u_lo``, ``u_hi`` (H,) the feasible SOC-increment range
    clipped to the breakpoints [per mille], ``nv`` (H,) int vertex counts."""

    slopes: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    nv: np.ndarray


class Stage0Out(NamedTuple):
    """The stage-0 hull on the command grid (outputs): vertices' decision indices ``hull_d``
    and SOC increments ``hull_x`` [per mille] (Dc,), the number of candidate points in
    ``npts[0]``."""

    hull_d: np.ndarray
    hull_x: np.ndarray
    npts: np.ndarray


@njit(cache=True)
def stage_cost_into(g: DecisionGrid, r: StageRows, k: CostCoefs, x: np.ndarray,
                    cost: np.ndarray, feas: np.ndarray) -> None:
    """:func:`stage_cost_grid` written into preallocated ``x``, ``cost``, ``feas`` (H, D)."""
    dsoc, fuel, pemax, pamax, pbmax = g.dsoc, g.fuel, g.pemax, g.pamax, g.pbmax
    psmax, shortfall, mask = g.psmax, g.shortfall, g.mask
    v, force, pc, w = r.v, r.force, r.pc, r.w
    dt, gamma1, j1max, sf_pen_per_w, ignore_bits = k.dt, k.gamma1, k.j1max, k.sf_pen_per_w, k.ignore_bits
    H, D = dsoc.shape
    for j in range(H):
        p_d = v[j] * force[j]
        any_full = False
        for d in range(D):
            ok = (mask[j, d] & ~ignore_bits) == 0
            feas[j, d] = ok
            if ok and shortfall[j, d] <= 0.0:
                any_full = True
            j1 = (fuel[j, d] + gamma1 * dsoc[j, d] / dt) / j1max
            j2 = -1.0 + p_d / (pemax[j, d] + psmax)
            j3 = -1.0 + pc[j] / (pamax[j, d] + pbmax[j, d] + psmax)
            cost[j, d] = dt * (w[j, 0] * j1 + w[j, 1] * j2 + w[j, 2] * j3
                               + sf_pen_per_w * shortfall[j, d])
            x[j, d] = 1000.0 * dsoc[j, d]
        if any_full:
            for d in range(D):
                if shortfall[j, d] > 0.0:
                    feas[j, d] = False


@njit(cache=True)
def stage_cost_grid(g: DecisionGrid, r: StageRows,
                    k: CostCoefs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stage cost V (eq 16, without the SOC-only gamma2 term) + shortfall penalty, times dt,
    the SOC increment in per mille, and feasibility (decisions with shortfall count only in
    rows where every feasible decision has shortfall)."""
    H, D = g.dsoc.shape
    cost = np.empty((H, D))
    x = np.empty((H, D))
    feas = np.empty((H, D), dtype=np.bool_)
    stage_cost_into(g, r, k, x, cost, feas)
    return x, cost, feas


@njit(cache=True)
def _hull_value(xv, yv, m, xb):
    if m == 1:
        return yv[0]
    if xb <= xv[0]:
        return yv[0] + (yv[1] - yv[0]) / (xv[1] - xv[0]) * (xb - xv[0])
    if xb >= xv[m - 1]:
        return yv[m - 1] + (yv[m - 1] - yv[m - 2]) / (xv[m - 1] - xv[m - 2]) * (xb - xv[m - 1])
    k = 0
    while xv[k + 1] < xb:
        k += 1
    t = (xb - xv[k]) / (xv[k + 1] - xv[k])
    return yv[k] * (1.0 - t) + yv[k + 1] * t


@njit(cache=True, error_model="numpy")
def _row_slopes(j, xv, yv, m, breaks, slope_cap, slopes, u_lo, u_hi, vals):
    """Row ``j`` from its hull vertices ``(xv, yv)[:m]``: the feasible range clipped to the
    breakpoints into ``u_lo[j], u_hi[j]``; the hull's segment slopes between breakpoints into
    ``slopes[j]``, those outside the range replaced by the nearest in-range slope, all clipped
    to ``+-slope_cap``; ``vals`` (B,) is scratch. Shared by both compiled passes."""
    B = breaks.size
    M = B - 1
    lo = min(max(xv[0], breaks[0]), breaks[M])
    hi = min(max(xv[m - 1], breaks[0]), breaks[M])
    u_lo[j] = lo
    u_hi[j] = hi
    for b in range(B):
        vals[b] = _hull_value(xv, yv, m, breaks[b])
    first = -1
    last = -1
    for s in range(M):
        slopes[j, s] = (vals[s + 1] - vals[s]) / (breaks[s + 1] - breaks[s])
        if breaks[s + 1] > lo + 1e-12 and breaks[s] < hi - 1e-12:
            if first < 0:
                first = s
            last = s
    if first < 0:          # zero-width range: one segment's slope everywhere
        s0 = 0
        while s0 < M - 1 and breaks[s0 + 1] <= lo:
            s0 += 1
        first = s0
        last = s0
    for s in range(first):
        slopes[j, s] = slopes[j, first]
    for s in range(last + 1, M):
        slopes[j, s] = slopes[j, last]
    for s in range(M):
        slopes[j, s] = min(max(slopes[j, s], -slope_cap), slope_cap)


@njit(cache=True)
def envelopes_into(dsoc: np.ndarray, cost: np.ndarray, feasible: np.ndarray, breaks: np.ndarray,
                   x_tol: float, slope_cap: float, slopes: np.ndarray, u_lo: np.ndarray,
                   u_hi: np.ndarray, nv: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> None:
    """:func:`envelopes` written into preallocated ``slopes`` (H, B-1), ``u_lo``, ``u_hi``,
    ``nv`` (H,), with ``xs``, ``ys`` (D,) as scratch."""
    H, D = dsoc.shape
    vals = np.empty(breaks.size)
    for j in range(H):
        cnt = 0
        for d in range(D):
            if feasible[j, d]:
                cnt += 1
        use_all = cnt == 0
        if use_all:
            cnt = D
        c = 0
        for d in range(D):
            if use_all or feasible[j, d]:
                xs[c] = dsoc[j, d]
                ys[c] = cost[j, d]
                c += 1
        x = xs[:cnt]
        y = ys[:cnt]
        h = lower_hull(x, y, x_tol)
        m = h.size
        nv[j] = m
        xv = x[h]
        yv = y[h]
        _row_slopes(j, xv, yv, m, breaks, slope_cap, slopes, u_lo, u_hi, vals)


@njit(cache=True)
def envelopes(dsoc: np.ndarray, cost: np.ndarray, feasible: np.ndarray, breaks: np.ndarray,
              x_tol: float = 1e-6, slope_cap: float = np.inf,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each row j: lower convex hull of the feasible (dsoc, cost) points, evaluated at
    ``breaks``; segment slopes; the feasible dsoc range clipped to the breakpoints; slopes of
    segments outside the range replaced by the nearest in-range slope (always-full or
    always-empty segments: only a constant changes, the order stays nondecreasing); slopes
    capped at ``slope_cap``. Rows without a feasible point use every point.

    Returns (slopes (H, B-1), u_lo (H,), u_hi (H,), n_vertices (H,)).
    """
    H, D = dsoc.shape
    M = breaks.size - 1
    slopes = np.empty((H, M))
    u_lo = np.empty(H)
    u_hi = np.empty(H)
    nv = np.empty(H, dtype=np.int64)
    envelopes_into(dsoc, cost, feasible, breaks, x_tol, slope_cap, slopes, u_lo, u_hi, nv,
                   np.empty(D), np.empty(D))
    return slopes, u_lo, u_hi, nv


# ----------------------------------------------------------------------------- the fused rows
# The compiled MPC step (emtmpc.control.mpc.convexify) takes each row's hull in one pass: the
# feasibility rule and the stage cost of stage_cost_into evaluated only at the points that
# enter the hull (the same float64 expressions), the hull by a counting sort on x plus an
# insertion pass (numba's argsort of 60-160 points costs ~60 ns a point, this ~15)
# and the monotone chain of envelope.lower_hull, with no allocation.


@njit(cache=True, error_model="numpy")
def sort_by_x(x: np.ndarray, n: int, order: np.ndarray, counts: np.ndarray) -> None:
    """Indices 0..n-1 of ``x[:n]`` by increasing x into ``order`` (ties in index order): a
    counting sort on n equal-width buckets, then an insertion pass. ``counts`` (>= n + 1) is
    scratch."""
    if n == 0:
        return
    if n <= 32:                        # small: insertion sort alone
        for i in range(n):
            order[i] = i
        for i in range(1, n):
            v = order[i]
            xv = x[v]
            j = i - 1
            while j >= 0 and x[order[j]] > xv:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = v
        return
    lo = x[0]
    hi = x[0]
    for i in range(1, n):
        v = x[i]
        lo = min(lo, v)
        hi = max(hi, v)
    if not hi > lo:
        for i in range(n):
            order[i] = i
        return
    scale = n / (hi - lo)
    for b in range(n + 1):
        counts[b] = 0
    for i in range(n):
        b = min(int((x[i] - lo) * scale), n - 1)
        counts[b + 1] += 1
    for b in range(n):
        counts[b + 1] += counts[b]
    for i in range(n):
        b = min(int((x[i] - lo) * scale), n - 1)
        order[counts[b]] = i
        counts[b] += 1
    for i in range(1, n):
        v = order[i]
        xv = x[v]
        j = i - 1
        while j >= 0 and (x[order[j]] > xv or (x[order[j]] == xv and order[j] > v)):
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = v


@njit(cache=True, error_model="numpy")
def lower_hull_into(x: np.ndarray, y: np.ndarray, n: int, x_tol: float, order: np.ndarray,
                    counts: np.ndarray, hull: np.ndarray) -> int:
    """:func:`emtmpc.control.mpc.envelope.lower_hull` of the first n points without allocating:
    vertex indices into ``hull``; returns their number."""
    sort_by_x(x, n, order, counts)
    return monotone_chain(x, y, order, n, x_tol, hull)


@njit(cache=True, error_model="numpy")
def row_points_into(j: int, g: DecisionGrid, r: StageRows, k: CostCoefs,
                    sc: HullScratch) -> int:
    """The points of row ``j`` that enter its hull, as stage_cost_into selects and prices them
    (feasible decisions; of those only the ones with full traction if there are any; every
    decision if none is feasible): SOC increment [per mille] into ``sc.px``, cost into
    ``sc.py``, decision index into ``sc.pidx``. Returns their number."""
    dsoc, fuel, pemax, pamax, pbmax = g.dsoc, g.fuel, g.pemax, g.pamax, g.pbmax
    psmax, shortfall, mask = g.psmax, g.shortfall, g.mask
    v, force, pc, w = r.v, r.force, r.pc, r.w
    dt, gamma1, j1max, sf_pen_per_w, ignore_bits = k.dt, k.gamma1, k.j1max, k.sf_pen_per_w, k.ignore_bits
    px, py, pidx = sc.px, sc.py, sc.pidx
    D = dsoc.shape[1]
    any_ok = False
    any_full = False
    for d in range(D):
        if (mask[j, d] & ~ignore_bits) == 0:
            any_ok = True
            if shortfall[j, d] <= 0.0:
                any_full = True
    p_d = v[j] * force[j]
    n = 0
    for d in range(D):
        ok = (mask[j, d] & ~ignore_bits) == 0
        if any_full:
            ok = ok and shortfall[j, d] <= 0.0
        if any_ok and not ok:
            continue
        j1 = (fuel[j, d] + gamma1 * dsoc[j, d] / dt) / j1max
        j2 = -1.0 + p_d / (pemax[j, d] + psmax)
        j3 = -1.0 + pc[j] / (pamax[j, d] + pbmax[j, d] + psmax)
        py[n] = dt * (w[j, 0] * j1 + w[j, 1] * j2 + w[j, 2] * j3 + sf_pen_per_w * shortfall[j, d])
        px[n] = 1000.0 * dsoc[j, d]
        pidx[n] = d
        n += 1
    return n


@njit(cache=True, error_model="numpy")
def envelope_rows_into(g: DecisionGrid, r: StageRows, k: CostCoefs, breaks: np.ndarray,
                       x_tol: float, slope_cap: float, out: Envelopes, sc: HullScratch) -> None:
    """stage_cost_into + envelopes_into in one pass per row (the same numbers; see the note
    above), into the preallocated ``out``, with the preallocated scratch ``sc``; ``breaks``
    (B,) the hull's breakpoints [per mille], ``x_tol`` [per mille] increments closer than this
    count as one, ``slope_cap`` the slopes' bound [V-units s per mille]."""
    slopes, u_lo, u_hi, nv = out.slopes, out.u_lo, out.u_hi, out.nv
    px, py, order, counts, hull = sc.px, sc.py, sc.order, sc.counts, sc.hull
    xv, yv, vals = sc.xv, sc.yv, sc.vals
    H = g.dsoc.shape[0]
    for j in range(H):
        n = row_points_into(j, g, r, k, sc)
        m = lower_hull_into(px, py, n, x_tol, order, counts, hull)
        nv[j] = m
        for t in range(m):
            xv[t] = px[hull[t]]
            yv[t] = py[hull[t]]
        _row_slopes(j, xv, yv, m, breaks, slope_cap, slopes, u_lo, u_hi, vals)


@njit(cache=True, error_model="numpy")
def stage0_hull_into(g: DecisionGrid, r: StageRows, k: CostCoefs, x_tol: float,
                     sc: HullScratch, out: Stage0Out) -> int:
    """Row 0's hull vertices as decision indices (``out.hull_d``) and SOC increments
    (``out.hull_x``), by increasing increment: the lower hull (envelope.lower_hull) of the
    points stage_cost_into selects and prices. Returns their number; the points themselves
    stay in ``sc.px, sc.py, sc.pidx`` (in decision order), their number in ``out.npts[0]``
    (the exact command's candidates)."""
    px, py, pidx, order, counts, hull = sc.px, sc.py, sc.pidx, sc.order, sc.counts, sc.hull
    hull_d, hull_x, npts = out.hull_d, out.hull_x, out.npts
    n = row_points_into(0, g, r, k, sc)
    npts[0] = n
    m = lower_hull_into(px, py, n, x_tol, order, counts, hull)
    for t in range(m):
        hull_d[t] = pidx[hull[t]]
        hull_x[t] = px[hull[t]]
    return m


@njit(cache=True)
def convex_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Slopes of the lower convex hull of (x, y) (x increasing, equally spaced or not) on the
    segments between consecutive x."""
    h = lower_hull(x, y, 0.0)
    n = x.size
    out = np.empty(n - 1)
    m = h.size
    xv = x[h]
    yv = y[h]
    for s in range(n - 1):
        out[s] = (_hull_value(xv, yv, m, x[s + 1]) - _hull_value(xv, yv, m, x[s])) / (x[s + 1] - x[s])
    return out


@njit(cache=True)
def nearest_of(hull_x: np.ndarray, hull_d: np.ndarray, n: int, u0: float) -> int:
    """The decision of the first vertex (in hull order) whose x is nearest to ``u0``."""
    best = hull_d[0]
    bd = np.inf
    for t in range(n):
        dist = abs(hull_x[t] - u0)
        if dist < bd:
            bd = dist
            best = hull_d[t]
    return best


@njit(cache=True)
def span(x: np.ndarray) -> tuple[float, float]:
    """(min, max) of a non-empty ``x`` in one compiled pass (two numpy reductions from Python
    cost ~4 us a step)."""
    lo = x[0]
    hi = x[0]
    for i in range(1, x.size):
        v = x[i]
        if v < lo:
            lo = v
        if v > hi:
            hi = v
    return lo, hi
