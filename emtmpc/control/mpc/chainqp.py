"""An exact solver for the MPC's chain QP (:mod:`emtmpc.control.mpc.qp`), by dynamic programming
on derivative graphs.

Why a solver of our own: the QP has one state (the SOC ``z``) and per step one input (the SOC
increment ``u``); every other variable (segment fills, slacks, terminal fills) belongs to one
step and can be minimised out in closed form. What remains is the chain

    minimise  sum_j f_j(u_j) + sum_j g_j(z_j) + T(z_{H-1}),   z_j = z_{j-1} + u_j,  z_{-1} = z_now

with convex piecewise-quadratic scalar functions

* ``f_j(u) = reg_u u^2 / 2 + F_j(u)`` on ``[u_lo_j, u_hi_j]``, ``F_j`` the cheapest fill of the
  stage-cost segments: ``min { sum_m q_jm s_m + reg s_m^2 / 2 : s in [0, 1]^M, b0 + Delta sum s = u }``;
* ``g_j(z) = (2 c2_j + reg) z^2 / 2 + qz_j z`` (``qz_j`` = q's entry on ``z_j``) plus the
  soft-bound penalty ``slack_lin e + slack_quad e^2 / 2``
  of the violation ``e`` of ``[z_min, z_max]`` (the optimal slack is the violation itself);
* ``T`` the terminal fill cost, of the same form as ``F``, on ``[zT0, zT0 + MT DeltaT]``.

Every one of them is strictly convex (``reg``, ``reg_u``, ``slack_quad`` > 0), so the
minimiser is unique, and the DP is exact: a convex piecewise-quadratic function is held as the
graph of its (sub)derivative, a monotone polyline with vertical pieces at kinks. Three exact
operations on such graphs are all the DP needs:

* **inversion** (swap the axes) gives the derivative of the convex conjugate;
* **addition** in the horizontal variable adds two functions (``W_{j-1} = g_{j-1} + Q_j``);
* the cost-to-go ``Q_j(x) = min_u f_j(u) + W_j(x + u)`` is an infimal convolution, whose
  inverse derivative is a sum: ``(dQ_j)^-1 (p) = (dW_j)^-1 (p) - (df_j)^-1 (-p)``.

Backward: ``W_{H-1} = g_{H-1} + T``, then ``Q_j`` from ``W_j`` and ``f_j``, ``W_{j-1} = g_{j-1} + Q_j``.
Forward: at ``z_{j-1}`` the optimal marginal value is ``p = dQ_j(z_{j-1})`` and
``u_j = (df_j)^-1(-p)``. Each ``W_j`` is restricted to the SOC reachable at step ``j`` (an
indicator that no feasible plan touches, so the optimum is unchanged; it keeps the graphs
short), and warm-started, to a window around the previous plan (:class:`ChainQP`). The graphs
grow by the kinks of one step each, so the work is at most O(H^2 M), with no iteration and no
tolerance: the answer is the QP's optimum up to floating-point round-off
(``tests/test_chainqp.py`` checks it against Clarabel at 1e-10).

:class:`ChainQP` takes the very vectors the OSQP path takes (``c2, q, l, u`` of
:func:`emtmpc.control.mpc.qp.vectors`) and returns the full primal vector.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from emtmpc.control.mpc.qp import QPLayout

#: warm-start window half-width per mille at step j: [0] + [1] * (j + 1). Measured on the
#: reference cycle's closed-loop QPs: at H = 50 it halves the graphs' largest vertex count
#: (185 -> 112) and cuts the median solve by ~40 %; 0.2 % of the solves needed the second pass
#: (a window bound active), 0.5 % with (2, 0.2), 6 % with (1, 0.1).
WARM_WINDOW_PERMILLE = (3.0, 0.3)

# status codes of chain_solve
OK, EMPTY_DOMAIN, CAPACITY, NOT_FINITE = 0, 1, 2, 3
STATUS_NAMES = {OK: "solved", EMPTY_DOMAIN: "infeasible", CAPACITY: "capacity", NOT_FINITE: "nan"}

# A graph is (T, Y, n, d): vertices (T[i], Y[i]), i < n, both nondecreasing, and the end rays
# d = (dt_lo, dy_lo, dt_hi, dy_hi): the curve continues from the first vertex in the direction
# -(dt_lo, dy_lo) and from the last in +(dt_hi, dy_hi); dt = 0 is a vertical ray (the function
# is +inf beyond: a bounded domain), dy = 0 a flat one.

_INF = np.inf


class ChainLayout(NamedTuple):
    """The QP's shape and fixed weights (:class:`~emtmpc.control.mpc.qp.QPLayout`): ``H``
    steps, ``M`` stage segments, ``MT`` terminal segments; ``b0`` [per mille] and ``delta``
    [per mille] the stage segments' start and width, ``delta_t`` the terminal segments' width
    [per mille], ``reg``, ``reg_u`` the fills' and the increments' regularisation, ``slack_lin``,
    ``slack_quad`` the soft SOC bounds' linear and quadratic price (QP cost units)."""

    H: int
    M: int
    MT: int
    b0: float
    delta: float
    delta_t: float
    reg: float
    reg_u: float
    slack_lin: float
    slack_quad: float


class ChainScratch(NamedTuple):
    """The solver's arrays, allocated once per :class:`ChainQP` (C the graphs' vertex
    capacity): the primal solution ``x`` (n,) (output); scratch ``work`` (6, C), ``E``
    (2 max(M, MT),) int; fill graphs ``FT, FY`` (H, 2M); reflected input graphs ``fT, fY``
    (H, 2M + 4) with ``fn`` (H,) int and ``fd`` (H, 4); the cost-to-go graphs ``store``
    (2, H, C), ``store_n`` (H,) int, ``store_d`` (H, 4); the warm start's previous plan
    ``u_prev`` (H,) [per mille] and window half-widths ``half`` (H,) [per mille]; ``info`` (1,)
    int the passes (output); ``W_0``'s derivative graph ``w0T, w0Y`` (C,) and ``w0d`` (5,)
    (output)."""

    x: np.ndarray
    work: np.ndarray
    E: np.ndarray
    FT: np.ndarray
    FY: np.ndarray
    fT: np.ndarray
    fY: np.ndarray
    fn: np.ndarray
    fd: np.ndarray
    store: np.ndarray
    store_n: np.ndarray
    store_d: np.ndarray
    u_prev: np.ndarray
    half: np.ndarray
    info: np.ndarray
    w0T: np.ndarray
    w0Y: np.ndarray
    w0d: np.ndarray


@njit(cache=True, error_model="numpy")
def _add(T1, Y1, n1, d1, T2, Y2, n2, d2, To, Yo, do):
    """Sum of two monotone graphs in the horizontal variable, into (To, Yo, do). Returns the
    number of vertices, or -1 if the domains do not intersect, -2 if To is too short."""
    lo1 = T1[0] if d1[0] == 0.0 else -_INF
    lo2 = T2[0] if d2[0] == 0.0 else -_INF
    hi1 = T1[n1 - 1] if d1[2] == 0.0 else _INF
    hi2 = T2[n2 - 1] if d2[2] == 0.0 else _INF
    dlo = max(lo1, lo2)
    dhi = min(hi1, hi2)
    if dlo > dhi:
        return -1
    cap = To.shape[0]
    i1 = 0
    i2 = 0
    while i1 < n1 and T1[i1] < dlo:
        i1 += 1
    while i2 < n2 and T2[i2] < dlo:
        i2 += 1
    k = 0
    while True:
        t1 = T1[i1] if i1 < n1 else _INF
        t2 = T2[i2] if i2 < n2 else _INF
        tb = min(t1, t2)
        if tb > dhi or tb == _INF:
            break
        # graph 1 at tb: left and right limits
        if t1 == tb:
            a = i1
            while i1 < n1 and T1[i1] == tb:
                i1 += 1
            L1 = -_INF if (a == 0 and d1[0] == 0.0) else Y1[a]
            R1 = _INF if (i1 == n1 and d1[2] == 0.0) else Y1[i1 - 1]
        else:
            if i1 == 0:
                L1 = Y1[0] - (T1[0] - tb) * (d1[1] / d1[0])
            elif i1 == n1:
                L1 = Y1[n1 - 1] + (tb - T1[n1 - 1]) * (d1[3] / d1[2])
            else:
                L1 = Y1[i1 - 1] + (Y1[i1] - Y1[i1 - 1]) * ((tb - T1[i1 - 1]) / (T1[i1] - T1[i1 - 1]))
            R1 = L1
        if t2 == tb:
            a = i2
            while i2 < n2 and T2[i2] == tb:
                i2 += 1
            L2 = -_INF if (a == 0 and d2[0] == 0.0) else Y2[a]
            R2 = _INF if (i2 == n2 and d2[2] == 0.0) else Y2[i2 - 1]
        else:
            if i2 == 0:
                L2 = Y2[0] - (T2[0] - tb) * (d2[1] / d2[0])
            elif i2 == n2:
                L2 = Y2[n2 - 1] + (tb - T2[n2 - 1]) * (d2[3] / d2[2])
            else:
                L2 = Y2[i2 - 1] + (Y2[i2] - Y2[i2 - 1]) * ((tb - T2[i2 - 1]) / (T2[i2] - T2[i2 - 1]))
            R2 = L2
        L = L1 + L2
        R = R1 + R2
        if k + 2 > cap:
            return -2
        if L == -_INF and R == _INF:        # one-point domain: a vertical line
            To[k] = tb
            Yo[k] = 0.0
            k += 1
        elif L == -_INF:
            To[k] = tb
            Yo[k] = R
            k += 1
        elif R == _INF:
            To[k] = tb
            Yo[k] = L
            k += 1
        else:
            To[k] = tb
            Yo[k] = L
            k += 1
            if R > L:
                To[k] = tb
                Yo[k] = R
                k += 1
    if k == 0:
        return -1
    for i in range(1, k):                   # round-off must not break monotonicity
        Yo[i] = max(Yo[i], Yo[i - 1])
    if dlo > -_INF:
        do[0] = 0.0
        do[1] = 1.0
    else:
        do[0] = 1.0
        do[1] = d1[1] / d1[0] + d2[1] / d2[0]
    if dhi < _INF:
        do[2] = 0.0
        do[3] = 1.0
    else:
        do[2] = 1.0
        do[3] = d1[3] / d1[2] + d2[3] / d2[2]
    return k


@njit(cache=True, error_model="numpy")
def _add_continuous(T1, Y1, n1, d1, T2, Y2, n2, d2, To, Yo, do):
    """Sum of two continuous nondecreasing piecewise-linear functions on all of R (no vertical
    pieces or ends: the inverse derivative graphs of strictly convex functions), a plain merge
    of the breakpoints (written out: this is the solver's inner loop). Equal breakpoints of the
    two give one vertex; round-off cannot break monotonicity. Returns n, or -2 if To is too
    short."""
    if n1 + n2 > To.shape[0]:
        return -2
    s1 = d1[3] / d1[2]
    s2 = d2[3] / d2[2]
    i = 0
    j = 0
    k = 0
    while i < n1 or j < n2:
        if j >= n2 or (i < n1 and T1[i] <= T2[j]):
            t = T1[i]
            if j == 0:
                y = Y2[0] - (T2[0] - t) * (d2[1] / d2[0])
            elif j == n2:
                y = Y2[n2 - 1] + (t - T2[n2 - 1]) * s2
            else:
                w = T2[j] - T2[j - 1]
                y = Y2[j] if w <= 0.0 else Y2[j - 1] + (Y2[j] - Y2[j - 1]) * ((t - T2[j - 1]) / w)
            y += Y1[i]
            i += 1
        else:
            t = T2[j]
            if i == 0:
                y = Y1[0] - (T1[0] - t) * (d1[1] / d1[0])
            elif i == n1:
                y = Y1[n1 - 1] + (t - T1[n1 - 1]) * s1
            else:
                w = T1[i] - T1[i - 1]
                y = Y1[i] if w <= 0.0 else Y1[i - 1] + (Y1[i] - Y1[i - 1]) * ((t - T1[i - 1]) / w)
            y += Y2[j]
            j += 1
        if k > 0:
            if t == To[k - 1]:
                Yo[k - 1] = max(Yo[k - 1], y)
                continue
            y = max(y, Yo[k - 1])
        To[k] = t
        Yo[k] = y
        k += 1
    do[0] = 1.0
    do[1] = d1[1] / d1[0] + d2[1] / d2[0]
    do[2] = 1.0
    do[3] = s1 + s2
    return k


@njit(cache=True, error_model="numpy")
def _lookup(K, V, n, dk_lo, dv_lo, dk_hi, dv_hi, key):
    """A value of the graph at ``key`` (keys K, values V): on a vertical piece (several values
    at one key) the middle of the finite ones. Returns (value, outside-domain flag)."""
    if key < K[0]:
        if dk_lo == 0.0:
            return V[0], True
        return V[0] - (K[0] - key) * (dv_lo / dk_lo), False
    if key > K[n - 1]:
        if dk_hi == 0.0:
            return V[n - 1], True
        return V[n - 1] + (key - K[n - 1]) * (dv_hi / dk_hi), False
    lo = 0
    hi = n - 1
    while hi - lo > 1:                      # K[lo] <= key <= K[hi]
        mid = (lo + hi) >> 1
        if K[mid] <= key:
            lo = mid
        else:
            hi = mid
    if K[lo] < key < K[hi]:
        return V[lo] + (V[hi] - V[lo]) * ((key - K[lo]) / (K[hi] - K[lo])), False
    # key equals a vertex key: the run of equal keys [a, b]
    i = lo if K[lo] == key else hi
    a = i
    while a > 0 and K[a - 1] == key:
        a -= 1
    b = i
    while b < n - 1 and K[b + 1] == key:
        b += 1
    down = a == 0 and dk_lo == 0.0          # values unbounded below
    up = b == n - 1 and dk_hi == 0.0        # values unbounded above
    if down and not up:
        return V[b], False
    if up and not down:
        return V[a], False
    return 0.5 * (V[a] + V[b]), False


@njit(cache=True, error_model="numpy")
def _invert(T, Y, d):
    """Swap the axes of a graph in place (the inverse relation)."""
    tmp = d[0]
    d[0] = d[1]
    d[1] = tmp
    tmp = d[2]
    d[2] = d[3]
    d[3] = tmp
    return Y, T


@njit(cache=True, error_model="numpy")
def _limits(T, Y, n, d, t):
    """Left and right limit of the graph's value at ``t`` (inside its domain); -inf / +inf on a
    vertical end ray."""
    if t < T[0]:
        v = Y[0] - (T[0] - t) * (d[1] / d[0])
        return v, v
    if t > T[n - 1]:
        v = Y[n - 1] + (t - T[n - 1]) * (d[3] / d[2])
        return v, v
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if T[mid] <= t:
            lo = mid
        else:
            hi = mid
    if T[lo] < t < T[hi]:
        v = Y[lo] + (Y[hi] - Y[lo]) * ((t - T[lo]) / (T[hi] - T[lo]))
        return v, v
    i = lo if T[lo] == t else hi
    a = i
    while a > 0 and T[a - 1] == t:
        a -= 1
    b = i
    while b < n - 1 and T[b + 1] == t:
        b += 1
    left = -_INF if (a == 0 and d[0] == 0.0) else Y[a]
    right = _INF if (b == n - 1 and d[2] == 0.0) else Y[b]
    return left, right


@njit(cache=True, error_model="numpy")
def _restrict_line(T, Y, n, d, slope, offset, lo, hi, To, Yo, do):
    """The graph plus the line ``slope * t + offset``, restricted to ``[lo, hi]`` (vertical
    ends), into (To, Yo, do): a function plus ``slope t^2 / 2 + offset t`` plus the indicator of
    the interval. One pass, no merge (the line has no vertices). Returns n, -1 if the domains do
    not meet, -2 if To is too short."""
    a = max(lo, T[0] if d[0] == 0.0 else -_INF)
    b = min(hi, T[n - 1] if d[2] == 0.0 else _INF)
    if a > b:
        return -1
    if n + 2 > To.shape[0]:
        return -2
    do[0] = 0.0
    do[1] = 1.0
    do[2] = 0.0
    do[3] = 1.0
    _, ra = _limits(T, Y, n, d, a)
    if a == b:
        To[0] = a
        Yo[0] = 0.0
        return 1
    lb, _ = _limits(T, Y, n, d, b)
    To[0] = a
    Yo[0] = ra + slope * a + offset
    k = 1
    for i in range(n):
        t = T[i]
        if t <= a:
            continue
        if t >= b:
            break
        To[k] = t
        Yo[k] = Y[i] + slope * t + offset
        k += 1
    To[k] = b
    Yo[k] = lb + slope * b + offset
    k += 1
    for i in range(1, k):
        Yo[i] = max(Yo[i], Yo[i - 1])
    return k


@njit(cache=True, error_model="numpy")
def _fill_graph(q, reg, base, width, T, Y, E, d):
    """(dF)^-1 of a fill cost ``F(x) = min { sum q_m s_m + reg s_m^2/2 : s in [0,1]^M,
    base + width sum s = x }``: ``x(p) = base + width sum_m clip((width p - q_m)/reg, 0, 1)``, a
    continuous nondecreasing piecewise-linear function of p, flat at both ends: one ramp of
    height ``width`` per segment, from ``q_m/width`` to ``(q_m + reg)/width``. ``E`` (int, 2M)
    is scratch. Returns n = 2M."""
    M = q.shape[0]
    n = 2 * M
    for m in range(M):
        T[2 * m] = q[m] / width
        E[2 * m] = 1
        T[2 * m + 1] = (q[m] + reg) / width
        E[2 * m + 1] = -1
    # insertion sort of the 2M ramp ends (nearly sorted: q is nondecreasing in practice; a
    # ramp's start sorts before an end at the same p)
    for i in range(1, n):
        v = T[i]
        e = E[i]
        j = i - 1
        while j >= 0 and (T[j] > v or (T[j] == v and E[j] < e)):
            T[j + 1] = T[j]
            E[j + 1] = E[j]
            j -= 1
        T[j + 1] = v
        E[j + 1] = e
    rate = width * width / reg
    active = 0
    ended = 0
    Y[0] = base
    for i in range(1, n):
        active += E[i - 1]
        if E[i - 1] < 0:
            ended += 1
        if active == 0:                 # a plateau: exactly base + width * (ramps done)
            Y[i] = base + width * ended
        else:
            Y[i] = min(Y[i - 1] + active * rate * (T[i] - T[i - 1]), base + width * (ended + active))
    Y[n - 1] = base + width * M
    d[0] = 1.0
    d[1] = 0.0
    d[2] = 1.0
    d[3] = 0.0
    return n


@njit(cache=True, error_model="numpy")
def _fills(q, reg, width, FT, FY, n, x, s_out):
    """The optimal fills at ``x`` from the fill graph (FT, FY): the marginal cost p' with
    x(p') = x, then ``s_m = clip((width p' - q_m)/reg, 0, 1)``."""
    p, _ = _lookup(FY, FT, n, 0.0, 1.0, 0.0, 1.0, x)
    for m in range(q.shape[0]):
        s_out[m] = min(max((width * p - q[m]) / reg, 0.0), 1.0)


@njit(cache=True, error_model="numpy")
def chain_solve(lay_t: tuple, scr_t: tuple, c2: np.ndarray, q: np.ndarray, lo: np.ndarray,
                hi: np.ndarray, use_prev: bool, c_lo: float, c_hi: float, band: float) -> int:
    """Solve the chain QP given by the vectors of :func:`emtmpc.control.mpc.qp.vectors` exactly;
    the primal solution into ``x``. ``lay_t``, ``scr_t`` are a :class:`ChainLayout` and a
    :class:`ChainScratch` as plain tuples (numba types a plain tuple argument in its C
    dispatcher but a named one in Python, ~0.4 us a field; see docs/architecture.md), the
    scratch's arrays as listed there. With ``use_prev`` the DP is first tried on windows of half-width ``half`` (H,)
    around the previous plan ``u_prev`` (H,) shifted one step; its solution is used only if no
    window bound is active at it (then it is the unrestricted optimum, see :class:`ChainQP`),
    else the chain is solved again on the whole reach; ``info[0]`` is set to the number of
    passes (1 or 2).

    For the exact command (:meth:`ChainQP.choose`): ``[c_lo, c_hi]`` is the range of the
    stage-0 increments of the real decisions (+inf, -inf: none), by which the reach of every
    step is widened (the QP's own bounds are unchanged), so that the step-0 cost-to-go
    ``W_0 = g_0 + Q_1`` is exact at every decision; ``band`` > 0 is the largest distance of a
    decision's z_0 from the plan's: step 0 is then not windowed, and the windowed solution is
    accepted only if every window holds the plan's SOC +- ``band`` strictly inside (the optimal
    continuation from another z_0 moves by at most |dz_0|: the chain's policy is monotone and
    1-Lipschitz, so W_0 is then exact at every decision too). ``W_0``'s derivative graph is
    written to ``w0T, w0Y`` with ``w0d`` = (n, its four end-ray entries).
    Returns a status code (OK, EMPTY_DOMAIN, CAPACITY, NOT_FINITE)."""
    lay = ChainLayout(*lay_t)
    scr = ChainScratch(*scr_t)
    H, M = lay.H, lay.M
    b0, delta, reg, reg_u = lay.b0, lay.delta, lay.reg, lay.reg_u
    x, work, E, FT, FY = scr.x, scr.work, scr.E, scr.FT, scr.FY
    fT, fY, fn, fd = scr.fT, scr.fY, scr.fn, scr.fd
    u_prev, half, info = scr.u_prev, scr.half, scr.info
    i_s = H
    iz = H + H * M
    rb = 4 * H + 1                    # first variable-bound row (the u bounds)
    z_now = lo[H]
    Ta = work[0]
    Ya = work[1]
    da = np.empty(4)
    dF = np.empty(4)

    # ---- per-step input cost: reflected (df_j)^-1, df_j = dF_j + reg_u u on [u_lo_j, u_hi_j]
    for j in range(H):
        u_lo = lo[rb + j]
        u_hi = hi[rb + j]
        if not (u_lo <= u_hi):
            return EMPTY_DOMAIN
        qj = q[i_s + j * M:i_s + (j + 1) * M]
        nF = _fill_graph(qj, reg, b0, delta, FT[j], FY[j], E, dF)
        dF[0] = 0.0                   # as dF (u -> p): vertical ends at b0 and b0 + M delta
        dF[1] = 1.0
        dF[2] = 0.0
        dF[3] = 1.0
        n1 = _restrict_line(FY[j], FT[j], nF, dF, reg_u, 0.0, u_lo, u_hi, Ta, Ya, da)
        if n1 < 0:
            return EMPTY_DOMAIN if n1 == -1 else CAPACITY
        if n1 > fT.shape[1]:
            return CAPACITY
        # (df_j)^-1 is (Ya -> Ta); reflected: p -> -(df_j)^-1(-p)
        for i in range(n1):
            fT[j, i] = -Ya[n1 - 1 - i]
            fY[j, i] = -Ta[n1 - 1 - i]
        fn[j] = n1
        fd[j, 0] = da[3]
        fd[j, 1] = da[2]
        fd[j, 2] = da[1]
        fd[j, 3] = da[0]

    # ---- reachable SOC per step, intersected with the windows
    reach_lo = np.empty(H)
    reach_hi = np.empty(H)
    r_lo = np.empty(H)
    r_hi = np.empty(H)
    win_lo = np.empty(H)
    win_hi = np.empty(H)
    acc_lo = z_now
    acc_hi = z_now
    zc = z_now
    windowed = False
    for j in range(H):
        acc_lo += min(lo[rb], c_lo) if j == 0 else lo[rb + j]
        acc_hi += max(hi[rb], c_hi) if j == 0 else hi[rb + j]
        reach_lo[j] = acc_lo
        reach_hi[j] = acc_hi
        zc += u_prev[min(j + 1, H - 1)]
        win_lo[j] = zc - half[j] if use_prev and not (j == 0 and band > 0.0) else -_INF
        win_hi[j] = zc + half[j] if use_prev and not (j == 0 and band > 0.0) else _INF
        if win_lo[j] > acc_lo or win_hi[j] < acc_hi:
            windowed = True
    st = OK
    for attempt in range(2 if windowed else 1):
        use = windowed and attempt == 0
        info[0] = attempt + 1
        for j in range(H):
            r_lo[j] = max(reach_lo[j], win_lo[j]) if use else reach_lo[j]
            r_hi[j] = min(reach_hi[j], win_hi[j]) if use else reach_hi[j]
        st = _backward_forward(lay, scr, c2, q, lo, hi, r_lo, r_hi)
        if not use:
            break
        if st == OK:
            # with no window bound active at the solution it is the unrestricted optimum
            active = False
            for j in range(H):
                z = x[iz + j]
                tol = 1e-9 * (1.0 + abs(z))
                if (r_lo[j] > reach_lo[j] and z - band <= r_lo[j] + tol) or \
                        (r_hi[j] < reach_hi[j] and z + band >= r_hi[j] - tol):
                    active = True
                    break
            if not active:
                break
    if st != OK:
        return st
    for i in range(x.shape[0]):
        if not np.isfinite(x[i]):
            return NOT_FINITE
    return OK


@njit(cache=True, error_model="numpy")
def _backward_forward(lay: ChainLayout, scr: ChainScratch, c2: np.ndarray, q: np.ndarray,
                      lo: np.ndarray, hi: np.ndarray, r_lo: np.ndarray, r_hi: np.ndarray) -> int:
    """The DP proper on the SOC intervals [r_lo_j, r_hi_j]: backward over the cost-to-go
    graphs, forward over the plan, the full primal vector into ``scr.x``; W_0's derivative
    graph into ``scr.w0T, scr.w0Y, scr.w0d``. Returns a status."""
    H, M, MT = lay.H, lay.M, lay.MT
    delta, delta_t, reg, sl, sq = lay.delta, lay.delta_t, lay.reg, lay.slack_lin, lay.slack_quad
    x, work, E, FT, FY = scr.x, scr.work, scr.E, scr.FT, scr.FY
    fT, fY, fn, fd = scr.fT, scr.fY, scr.fn, scr.fd
    store, store_n, store_d = scr.store, scr.store_n, scr.store_d
    w0T, w0Y, w0d = scr.w0T, scr.w0Y, scr.w0d
    i_s = H
    iz = H + H * M
    ilo = iz + H
    ihi = ilo + H
    it = ihi + H
    rb = 4 * H + 1
    z_now = lo[H]
    zt0 = lo[4 * H]
    Ta = work[0]
    Ya = work[1]
    Tb = work[2]
    Yb = work[3]
    Tc = work[4]
    Yc = work[5]
    da = np.empty(4)
    db = np.empty(4)
    dc = np.empty(4)
    dcur = np.empty(4)
    dW_inv = np.empty(4)
    Tp = np.empty(4)
    Yp = np.empty(4)
    dp = np.empty(4)

    # ---- backward: dW_j = (dT or dQ_{j+1}) + (2 c2_j + reg) z + qz_j + soft-bound penalty, on the reach
    nT = _fill_graph(q[it:it + MT], reg, zt0, delta_t, Tb, Yb, E, db)
    cur_T = Yb                        # dT (z -> p), vertical ends at zt0 and zt0 + MT delta_t
    cur_Y = Tb
    nw = nT
    dcur[0] = 0.0
    dcur[1] = 1.0
    dcur[2] = 0.0
    dcur[3] = 1.0
    for j in range(H - 1, -1, -1):
        a = 2.0 * c2[j] + reg
        zmin = lo[2 * H + j]
        zmax = hi[3 * H + j]
        n1 = _restrict_line(cur_T, cur_Y, nw, dcur, a, q[iz + j], r_lo[j], r_hi[j], Ta, Ya, da)
        if n1 < 0:
            return EMPTY_DOMAIN if n1 == -1 else CAPACITY
        WT = Ta
        WY = Ya
        dW = da
        if r_lo[j] < zmin or r_hi[j] > zmax:
            # the soft bounds' penalty: slope jumps of slack_lin at z_min and z_max
            Tp[0] = zmin
            Yp[0] = -sl
            Tp[1] = zmin
            Yp[1] = 0.0
            Tp[2] = zmax
            Yp[2] = 0.0
            Tp[3] = zmax
            Yp[3] = sl
            dp[0] = 1.0
            dp[1] = sq
            dp[2] = 1.0
            dp[3] = sq
            n1 = _add(Ta, Ya, n1, da, Tp, Yp, 4, dp, Tc, Yc, dc)
            if n1 < 0:
                return EMPTY_DOMAIN if n1 == -1 else CAPACITY
            WT = Tc
            WY = Yc
            dW = dc
        if j == 0:                    # W_0 = g_0 + Q_1 (H = 1: g_0 + T), for the exact command
            if n1 > w0T.shape[0]:
                return CAPACITY
            for i in range(n1):
                w0T[i] = WT[i]
                w0Y[i] = WY[i]
            w0d[0] = n1
            for i in range(4):
                w0d[1 + i] = dW[i]
        # (dW_j)^-1 is (WY -> WT); (dQ_j)^-1 = (dW_j)^-1 + reflected (df_j)^-1
        dW_inv[0] = dW[1]
        dW_inv[1] = dW[0]
        dW_inv[2] = dW[3]
        dW_inv[3] = dW[2]
        nq = _add_continuous(WY, WT, n1, dW_inv, fT[j], fY[j], fn[j], fd[j], store[0, j], store[1, j],
                             store_d[j])
        if nq < 0:
            return EMPTY_DOMAIN if nq == -1 else CAPACITY
        store_n[j] = nq
        cur_T = store[1, j]          # dQ_j (z -> p)
        cur_Y = store[0, j]
        nw = nq
        dcur[0] = store_d[j, 1]
        dcur[1] = store_d[j, 0]
        dcur[2] = store_d[j, 3]
        dcur[3] = store_d[j, 2]

    # ---- forward: p = dQ_j(z_{j-1}), u_j = (df_j)^-1(-p)
    z = z_now
    for j in range(H):
        n = store_n[j]
        p, out = _lookup(store[1, j], store[0, j], n, store_d[j, 1], store_d[j, 0],
                         store_d[j, 3], store_d[j, 2], z)
        if out:
            tol = 1e-9 * (1.0 + abs(z))
            if z < store[1, j, 0] - tol or z > store[1, j, n - 1] + tol:
                return EMPTY_DOMAIN
        r, _ = _lookup(fT[j], fY[j], fn[j], fd[j, 0], fd[j, 1], fd[j, 2], fd[j, 3], p)
        u = min(max(-r, lo[rb + j]), hi[rb + j])
        z = z + u
        x[j] = u
        x[iz + j] = z
        x[ilo + j] = max(lo[2 * H + j] - z, 0.0)
        x[ihi + j] = max(z - hi[3 * H + j], 0.0)
        _fills(q[i_s + j * M:i_s + (j + 1) * M], reg, delta, FT[j], FY[j], 2 * M, u,
               x[i_s + j * M:i_s + (j + 1) * M])
    nT = _fill_graph(q[it:it + MT], reg, zt0, delta_t, Tb, Yb, E, db)
    _fills(q[it:it + MT], reg, delta_t, Tb, Yb, nT, z, x[it:it + MT])
    return OK


@njit(cache=True, error_model="numpy")
def choose_exact(px: np.ndarray, py: np.ndarray, n: int, z_now: float, scale: float,
                 w0T: np.ndarray, w0Y: np.ndarray, w0d: np.ndarray, C: np.ndarray) -> int:
    """The exact command: the index t < n minimising ``scale * py[t] + W_0(z_now + px[t])``
    (the first one on an exact tie), W_0 integrated from its derivative graph (``w0T`` SOC,
    ``w0Y`` marginal cost, ``w0d`` as :func:`chain_solve` writes it; W_0 is continuous and
    piecewise quadratic, so the trapezoid rule on each linear piece of its derivative is
    exact). ``C`` (>= n_w) is scratch. A decision outside W_0's domain (beyond round-off) is
    never chosen; returns -1 if every one is."""
    nw = int(w0d[0])
    C[0] = 0.0
    for i in range(1, nw):
        C[i] = C[i - 1] + (w0T[i] - w0T[i - 1]) * 0.5 * (w0Y[i] + w0Y[i - 1])
    lo_ray = w0d[1] != 0.0
    hi_ray = w0d[3] != 0.0
    best = -1
    best_v = _INF
    for t in range(n):
        z = z_now + px[t]
        tol = 1e-9 * (1.0 + abs(z))
        if z < w0T[0]:
            if not lo_ray and z < w0T[0] - tol:
                continue
            if lo_ray:
                p = w0Y[0] - (w0T[0] - z) * (w0d[2] / w0d[1])
                w = -(w0T[0] - z) * 0.5 * (w0Y[0] + p)
            else:
                w = 0.0
        elif z > w0T[nw - 1]:
            if not hi_ray and z > w0T[nw - 1] + tol:
                continue
            if hi_ray:
                p = w0Y[nw - 1] + (z - w0T[nw - 1]) * (w0d[4] / w0d[3])
                w = C[nw - 1] + (z - w0T[nw - 1]) * 0.5 * (w0Y[nw - 1] + p)
            else:
                w = C[nw - 1]
        else:
            a = 0
            b = nw - 1
            while b - a > 1:                # w0T[a] <= z <= w0T[b]
                m = (a + b) >> 1
                if w0T[m] <= z:
                    a = m
                else:
                    b = m
            wd = w0T[b] - w0T[a]
            if wd <= 0.0:
                w = C[a]
            else:
                p = w0Y[a] + (w0Y[b] - w0Y[a]) * ((z - w0T[a]) / wd)
                w = C[a] + (z - w0T[a]) * 0.5 * (w0Y[a] + p)
        v = scale * py[t] + w
        if v < best_v:
            best_v = v
            best = t
    return best


class ChainResult:
    """What :meth:`ChainQP.solve` returns: the primal vector (a view of the solver's buffer,
    overwritten by the next solve) and the status."""

    __slots__ = ("status", "x")

    def __init__(self, x: np.ndarray, status: int) -> None:
        self.x = x
        self.status = status

    @property
    def ok(self) -> bool:
        return self.status == OK

    @property
    def status_name(self) -> str:
        return STATUS_NAMES.get(self.status, str(self.status))


class ChainQP:
    """The exact chain solver bound to one :class:`~emtmpc.control.mpc.qp.QPLayout`, with its
    scratch allocated once. ``solve(c2, q, l, u)`` takes the vectors the OSQP path takes.

    Warm start: after a solved QP the next one is first solved with each SOC state restricted
    to a window around the previous plan shifted one step (half-width ``window[0] +
    window[1] * (j + 1)`` per mille at step j, :data:`WARM_WINDOW_PERMILLE`), which keeps the
    graphs short. The restriction
    changes nothing when no window bound is active at its solution: a convex problem's
    minimiser over a convex subset that lies in the subset's interior (with respect to the
    added bounds) satisfies the original KKT conditions, so it is the unrestricted optimum.
    If a bound is active the chain is solved again on the whole reach. Either way the answer is
    the QP's optimum; ``passes`` tells which (1 or 2). ``window=None``: no warm start."""

    def __init__(self, L: QPLayout, window: tuple[float, float] | None = WARM_WINDOW_PERMILLE) -> None:
        self.L = L
        self.lay = ChainLayout(H=int(L.H), M=int(L.M), MT=int(L.MT), b0=float(L.b0),
                               delta=float(L.delta), delta_t=float(L.delta_t), reg=float(L.reg),
                               reg_u=float(L.reg_u), slack_lin=float(L.slack_lin),
                               slack_quad=float(L.slack_quad))
        self._lay_t = tuple(self.lay)
        # vertex capacity of a cost-to-go graph: every step adds at most the vertices of its
        # input graph (2M + 2), of the soft-bound penalty (4) and the two reach ends, each
        # possibly doubled at a jump
        cap = 2 * (L.H + 1) * (2 * L.M + 8) + 2 * L.MT + 16
        H, M = L.H, L.M
        self.work = np.empty((6, cap))
        self.E = np.empty(2 * max(M, L.MT), dtype=np.int64)
        self.FT = np.empty((H, 2 * M))
        self.FY = np.empty((H, 2 * M))
        self.fT = np.empty((H, 2 * M + 4))
        self.fY = np.empty((H, 2 * M + 4))
        self.fn = np.empty(H, dtype=np.int64)
        self.fd = np.empty((H, 4))
        self.store = np.empty((2, H, cap))
        self.store_n = np.empty(H, dtype=np.int64)
        self.store_d = np.empty((H, 4))
        self.x = np.zeros(L.n)
        self.window = window
        self.half = (np.zeros(H) if window is None
                     else window[0] + window[1] * np.arange(1, H + 1, dtype=float))
        self.u_prev = np.zeros(H)
        self.has_prev = False
        self._info = np.zeros(1, dtype=np.int64)
        self.w0T = np.empty(cap)
        self.w0Y = np.empty(cap)
        self.w0d = np.zeros(5)
        self._C = np.empty(cap)
        # the kernel's scratch bundle, built once (a plain tuple: see chain_solve)
        self._scr_t = tuple(ChainScratch(
            x=self.x, work=self.work, E=self.E, FT=self.FT, FY=self.FY, fT=self.fT, fY=self.fY,
            fn=self.fn, fd=self.fd, store=self.store, store_n=self.store_n, store_d=self.store_d,
            u_prev=self.u_prev, half=self.half, info=self._info, w0T=self.w0T, w0Y=self.w0Y,
            w0d=self.w0d))
        #: the stage-0 decisions' increment range of the next solve (see :meth:`solve`)
        self.cmd_range: tuple[float, float] | None = None

    @property
    def passes(self) -> int:
        """1 if the last solve was the windowed one, 2 if it solved again on the whole reach."""
        return int(self._info[0])

    def forget(self) -> None:
        """No warm start for the next solve."""
        self.has_prev = False

    def solve(self, c2: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              cmd_range: tuple[float, float] | None = None) -> ChainResult:
        """Solve the QP. ``cmd_range`` = (lowest, highest) stage-0 increment of the real
        decisions [per mille] (default: the attribute ``cmd_range``, which the controller sets
        each step): then W_0 is made exact over it for :meth:`choose`."""
        L = self.L
        if cmd_range is None:
            cmd_range = self.cmd_range
        if cmd_range is None:
            c_lo, c_hi, band = _INF, -_INF, 0.0
        else:
            c_lo, c_hi = float(cmd_range[0]), float(cmd_range[1])
            rb = 4 * L.H + 1
            band = max(hi[rb], c_hi) - min(lo[rb], c_lo)
        st = chain_solve(self._lay_t, self._scr_t, c2, q, lo, hi,
                         self.has_prev and self.window is not None, c_lo, c_hi, band)
        if st == OK:
            self.u_prev[:] = self.x[:L.H]
        self.has_prev = st == OK
        return ChainResult(self.x, int(st))

    def choose(self, px: np.ndarray, py: np.ndarray, n: int, z_now: float, scale: float) -> int:
        """After a solved QP: the index t < n of the real stage-0 decision (increments ``px``
        [per mille], unscaled stage costs ``py``) minimising ``scale * py + W_0(z_now + px)``,
        W_0 the exact step-0 cost-to-go of the last solve (:func:`choose_exact`); -1 if none
        lies in its domain."""
        return int(choose_exact(px, py, n, z_now, scale, self.w0T, self.w0Y, self.w0d, self._C))
