"""Convexified stage cost of one horizon step as a function of the SOC increment.

For one step's demand the model is evaluated on a grid of the two free decisions (engine speed
x engine torque). Each feasible decision d gives a SOC increment ``dsoc_d`` and a stage cost
``c_d`` (the AHP-weighted V of eq 16 without the SOC-only gamma2 term, which the QP carries
exactly, plus the shortfall penalty). The MPC's stage cost is the lower convex hull of the
points ``(dsoc_d, c_d)``: the convexification of J1bar (fuel along the best engine operating
points) together with J2bar and J3bar, which enter through the same decisions. The hull is
exact at its vertices, which are real decisions; :mod:`emtmpc.control.mpc.command` maps the QP's
SOC increment back to the nearest one. These numpy forms are the reference of the compiled ones
in :mod:`emtmpc.control.mpc.envelope_batch`.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def lower_hull(x: np.ndarray, y: np.ndarray, x_tol: float = 1e-9) -> np.ndarray:
    """Indices of the lower convex hull of points (x, y), by increasing x (monotone chain).

    Points whose x differ by at most ``x_tol`` count as one x and keep only the lowest y (two
    vertices a hair apart would give the hull an arbitrarily steep segment). Returns an int
    array of vertex indices.
    """
    order = np.argsort(x)
    hull = np.empty(order.size, dtype=np.int64)
    m = monotone_chain(x, y, order, order.size, x_tol, hull)
    return hull[:m]


@njit(cache=True, inline="always")
def monotone_chain(x: np.ndarray, y: np.ndarray, order: np.ndarray, n: int, x_tol: float,
                   hull: np.ndarray) -> int:
    """The walk of :func:`lower_hull` over the n points ``order[:n]`` (indices into x, y by
    increasing x): the hull's vertex indices into ``hull``; returns their number. Shared with
    the allocation-free form of :mod:`emtmpc.control.mpc.envelope_batch`, which sorts its own
    way."""
    m = 0
    for t in range(n):
        i = order[t]
        if m > 0 and x[i] - x[hull[m - 1]] <= x_tol:
            if y[i] < y[hull[m - 1]]:
                m -= 1
            else:
                continue
        while m >= 2:
            a = hull[m - 2]
            b = hull[m - 1]
            # cross product (b - a) x (i - a) <= 0  -> b is not below segment a-i
            cross = (x[b] - x[a]) * (y[i] - y[a]) - (y[b] - y[a]) * (x[i] - x[a])
            if cross <= 0.0:
                m -= 1
            else:
                break
        hull[m] = i
        m += 1
    return m


def hull_at(xv: np.ndarray, yv: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Piecewise-linear hull through vertices (xv, yv) evaluated at breakpoints ``b``;
    extended linearly beyond the vertices with the end slopes (flat if one vertex)."""
    if xv.size == 1:
        return np.full_like(b, yv[0], dtype=float)
    out = np.interp(b, xv, yv)
    s_lo = (yv[1] - yv[0]) / (xv[1] - xv[0])
    s_hi = (yv[-1] - yv[-2]) / (xv[-1] - xv[-2])
    out = np.where(b < xv[0], yv[0] + s_lo * (b - xv[0]), out)
    out = np.where(b > xv[-1], yv[-1] + s_hi * (b - xv[-1]), out)
    return out


def clamp_slopes(slopes: np.ndarray, breaks: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray) -> np.ndarray:
    """Replace the slopes of segments outside each row's feasible range [u_lo, u_hi] by the
    nearest in-range slope. Those segments are either always full or always empty, so their
    slope only shifts the objective by a constant; clamping keeps the slopes nondecreasing
    (the LP fills segments in order) and keeps the hull's steep extrapolation out of q."""
    out = slopes.copy()
    mid_lo, mid_hi = breaks[:-1], breaks[1:]
    for j in range(slopes.shape[0]):
        inside = (mid_hi > u_lo[j] + 1e-12) & (mid_lo < u_hi[j] - 1e-12)
        if not np.any(inside):
            m = int(np.clip(np.searchsorted(breaks, u_lo[j]) - 1, 0, slopes.shape[1] - 1))
            out[j] = slopes[j, m]
            continue
        first, last = np.flatnonzero(inside)[[0, -1]]
        out[j, :first] = slopes[j, first]
        out[j, last + 1:] = slopes[j, last]
    return out
