"""Numba kernel of the Bellman minimisation (paper eq 18) for one stage.

The SOC-independent part of every decision (battery power, fuel, reserves, shortfall) is
precomputed by the vectorised model; this kernel adds what depends on SOC — the battery current
and SOC change of eq (11), P_Smax(SOC) in J2bar/J3bar and in the discharge limit, the
regeneration limit of a braking stage near the top of the window (the model's
``EMTModel.regen_limit``: what B would recover beyond it goes to the friction brake), the gamma2
term — and the linearly interpolated cost-to-go on the uniform SOC grid. Compiled once and
cached on disk (``cache=True``).

Speed: P_Smax(SOC) is constant (the rated 220 kW) over most of the window, so for those states
the J2bar/J3bar terms and the discharge clipping depend on the decision only; they are folded
into one per-decision constant, by which the decisions are sorted once per stage; a branch and
bound over that order evaluates ~27 % of the (state, decision) pairs (docs/dp.md).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

BIG = 1.0e6   # cost of a state from which no decision is feasible ("MyInf" of ETH's DPM)


class SocStates(NamedTuple):
    """The SOC states a stage is minimised for, with the battery's values there (all (n,)):
    ``socs`` SOC [-], ``v_oc`` open-circuit voltage [V], ``r_b`` internal resistance [Ohm],
    ``p_smax`` discharge limit P_Smax(SOC) [W]. Built once per solve (the SOC grid) or per
    off-grid decision."""

    socs: np.ndarray
    v_oc: np.ndarray
    r_b: np.ndarray
    p_smax: np.ndarray


class ValueGrid(NamedTuple):
    """The uniform SOC grid of the cost-to-go ``v_next``: first node ``lo`` [-], spacing
    ``step`` [-], ``n`` nodes."""

    lo: float
    step: float
    n: int


class StageTerms(NamedTuple):
    """One stage's feasible decisions (arrays (nd,)) and the stage's cost coefficients, SI:
    ``p_s`` battery power before the discharge limit [W], ``p_floor`` the same with machine
    B's recovery shed to the friction brake [W], ``c0`` the decision's SOC-independent cost
    times dt [V-units], ``pemax`` P_Emax [W], ``pab`` P_Amax + P_Bmax [W]; ``a2pd`` =
    dt w2 P_d [V-units W], ``a3pc`` = dt w3 P_c [V-units W], ``fuel_coef_dsoc`` gamma1's price
    of SOC [V-units per unit SOC], ``gamma2_coef`` the SOC-holding weight times dt [V-units per
    SOC^2], ``p_discharge_pen`` the shortfall penalty times dt [V-units per W], ``dt`` the
    stage length [s]."""

    p_s: np.ndarray
    p_floor: np.ndarray
    c0: np.ndarray
    pemax: np.ndarray
    pab: np.ndarray
    a2pd: float
    a3pc: float
    fuel_coef_dsoc: float
    gamma2_coef: float
    p_discharge_pen: float
    dt: float


class BatteryWindow(NamedTuple):
    """The battery's SOC window and charge limits, fixed per problem: ``soc_lo``, ``soc_hi``
    the window [-], ``soc0`` the SOC gamma2 holds to [-], ``cap_as`` capacity [A s],
    ``p_ch_max`` charge power limit [W], ``soc_regen`` the SOC the regeneration limit aims at
    (``soc_max`` less a float32 margin) [-]."""

    soc_lo: float
    soc_hi: float
    soc0: float
    cap_as: float
    p_ch_max: float
    soc_regen: float


@njit(cache=True, fastmath=True, parallel=True)
def stage_min(states: SocStates, v_next: np.ndarray, grid: ValueGrid, stage: StageTerms,
              battery: BatteryWindow) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimise stage cost + interpolated cost-to-go over decisions for every SOC in ``socs``.

    Per state i of ``states`` (SOC ``socs[i]`` with battery values ``v_oc[i]``, ``r_b[i]``,
    ``p_smax[i]``) and decision d of ``stage`` the stage cost is
    ``c0[d] + fuel_coef_dsoc*dsoc + gamma2_coef*(soc-soc0)^2 + a2pd/(pemax[d]+P_Smax)
    + a3pc/(pab[d]+P_Smax) + pen*max(0, -P_Smax - p_s[d])`` (rates already times dt), with dsoc
    from eq (11) written in its cancellation-free form ``2 P dt / ((sqrt(V^2+4RP) + V) C)``.
    A decision needing more discharge than P_Smax(SOC) is evaluated at P_Smax (the plant
    delivers its maximum) with the excess penalised. A decision charging more than the
    regeneration limit ``min(p_ch_max, P to reach soc_regen over dt)`` of the state is evaluated
    at that limit, but not below ``p_floor[d]`` (its battery power with machine B's recovery shed
    entirely to the friction brake; ``p_floor = p_s`` where nothing can be shed), as the model
    does. ``soc_regen`` is ``soc_max`` less a float32 margin. Next SOC outside the window:
    skipped.
    Returns (cost, index, evaluations); index -1 and cost BIG where nothing is feasible;
    evaluations = the (state, decision) pairs the branch and bound below actually evaluated.

    The inner loop runs in float32; to keep its resolution the cost-to-go is shifted by its
    minimum first, so values compared are O(1-100) and resolved to ~1e-6. Stage results are
    accumulated in float64.
    """
    socs, v_oc, r_b, p_smax = states.socs, states.v_oc, states.r_b, states.p_smax
    grid_lo, grid_step, n_grid = grid.lo, grid.step, grid.n
    p_s, p_floor, c0, pemax, pab = stage.p_s, stage.p_floor, stage.c0, stage.pemax, stage.pab
    a2pd, a3pc, fuel_coef_dsoc = stage.a2pd, stage.a3pc, stage.fuel_coef_dsoc
    gamma2_coef, p_discharge_pen, dt = stage.gamma2_coef, stage.p_discharge_pen, stage.dt
    soc_lo, soc_hi, soc0 = battery.soc_lo, battery.soc_hi, battery.soc0
    cap_as, p_ch_max, soc_regen = battery.cap_as, battery.p_ch_max, battery.soc_regen
    n = socs.shape[0]
    nd = p_s.shape[0]
    best = np.empty(n)
    arg = np.empty(n, dtype=np.int32)
    nev = np.zeros(n, dtype=np.int64)     # decisions evaluated per state (branch and bound)
    vmin = np.inf
    for j in range(n_grid):
        if v_next[j] < vmin:
            vmin = v_next[j]
    vn32 = np.empty(n_grid, dtype=np.float32)
    for j in range(n_grid):
        vn32[j] = v_next[j] - vmin
    inv_step = np.float32(1.0 / grid_step)
    lo32 = np.float32(grid_lo)
    top = np.float32(n_grid - 1.0001)
    zero = np.float32(0.0)
    s_lo = np.float32(soc_lo)
    s_hi = np.float32(soc_hi)
    fcd = np.float32(fuel_coef_dsoc)
    # Per-decision constants for the (common) rated-P_Smax states.
    ps_ref = -1.0
    for i in range(n):
        if p_smax[i] > ps_ref:
            ps_ref = p_smax[i]
    ps_max_all = -np.inf
    for d in range(nd):
        if p_s[d] > ps_max_all:
            ps_max_all = p_s[d]
    ceff = np.empty(nd, dtype=np.float32)
    ps_c = np.empty(nd, dtype=np.float32)
    for d in range(nd):
        ps = p_s[d]
        pen = 0.0
        if ps < -ps_ref:
            pen = p_discharge_pen * (-ps_ref - ps)
            ps = -ps_ref
        ps_c[d] = ps
        ceff[d] = c0[d] + a2pd / (pemax[d] + ps_ref) + a3pc / (pab[d] + ps_ref) + pen
    # Branch and bound. ceff[d] (the per-decision constant of the rated-P_Smax states) does not
    # depend on the state, so decisions are visited in increasing ceff. For a derated state the
    # constant is cvar[d] = ceff[d] + delta[d] with delta >= delta_i (below), so ceff + delta_i is
    # a lower bound there too. The rest of the cost, fcd*dsoc + V(soc + dsoc), is bounded below
    # per state by hmin: the smallest grid value of V over the cells reachable from that state
    # (linear interpolation never goes below its nodes) plus the smaller end of the linear
    # fcd*dsoc. The scan stops at the first decision whose bound exceeds the best cost found:
    # exact up to one float32 rounding (the margin below); tests/test_dp.py checks it against a
    # float64 numpy full scan and against exhaustive enumeration.
    order = np.argsort(ceff)
    ceff_s = np.empty(nd, dtype=np.float32)
    ps_s = np.empty(nd, dtype=np.float32)
    ps_raw_s = np.empty(nd, dtype=np.float32)
    floor_s = np.empty(nd, dtype=np.float32)
    c0_s = np.empty(nd, dtype=np.float32)
    pe_s = np.empty(nd, dtype=np.float32)
    pab_s = np.empty(nd, dtype=np.float32)
    ps_lo_all = np.float32(np.inf)
    ps_hi_all = np.float32(-np.inf)
    pe_min = np.inf
    pab_min = np.inf
    for t in range(nd):
        d = order[t]
        ceff_s[t] = ceff[d]
        ps_s[t] = ps_c[d]
        ps_raw_s[t] = p_s[d]
        floor_s[t] = p_floor[d]
        c0_s[t] = c0[d]
        pe_s[t] = pemax[d]
        pab_s[t] = pab[d]
        ps_lo_all = min(ps_lo_all, ps_c[d])
        ps_hi_all = max(ps_hi_all, ps_c[d])
        pe_min = min(pe_min, pemax[d])
        pab_min = min(pab_min, pab[d])
    a2 = np.float32(a2pd)
    a3 = np.float32(a3pc)
    pen32 = np.float32(p_discharge_pen)
    one = np.float32(1.0)
    margin = np.float32(1e-6)
    n_blocks = (n + 15) // 16
    # Blocks are visited zig-zag (0, last, 1, last-1, ...): the derated low-SOC states (the
    # slower path) are contiguous, and numba's static split would give them all to one thread.
    for b in prange(n_blocks):
        blk = b // 2 if b % 2 == 0 else n_blocks - 1 - b // 2
        for i in range(blk * 16, min(n, (blk + 1) * 16)):
            soc = np.float32(socs[i])
            v = np.float32(v_oc[i])
            v2 = v * v
            four_r = np.float32(4.0 * r_b[i])
            # eq (11) in its cancellation-free form (the form c (sqrt(V^2 + 4 R P) - V), without
            # the division, was measured to cost 3e-4 in V near the final-SOC penalty in float32)
            k_i = np.float32(2.0 * dt / cap_as)
            ps_max = p_smax[i]
            rated = ps_max == ps_ref
            pm = np.float32(ps_max)
            # lower bound of delta[d] = cvar[d] - ceff[d] for a derated state: the J3bar and
            # discharge-penalty parts only grow when P_Smax shrinks; the J2bar part shrinks only
            # when a2pd < 0 (braking), by at most a2pd (ref - pm) / ((pe_min + pm)(pe_min + ref))
            # (and likewise the J3bar part if the electric demand were negative)
            delta_i = np.float32(0.0)
            hi_ps = ps_hi_all
            if not rated:
                dl = 0.0
                if a2pd < 0.0:
                    dl += a2pd * (ps_ref - ps_max) / ((pe_min + ps_max) * (pe_min + ps_ref))
                if a3pc < 0.0:
                    dl += a3pc * (ps_ref - ps_max) / ((pab_min + ps_max) * (pab_min + ps_ref))
                delta_i = np.float32(dl)
                hi_ps = max(ps_hi_all, -pm)
            # regeneration limit of this state (EMTModel.regen_limit; float64, then float32)
            i_cap = (soc_regen - socs[i]) * cap_as / dt
            p_cap64 = min(p_ch_max, v_oc[i] * i_cap + r_b[i] * i_cap * i_cap)
            capped = p_cap64 < ps_max_all
            p_cap = np.float32(p_cap64)
            lo_ps = ps_lo_all
            if capped:        # a capped decision charges at least min(p_cap, its own p_s)
                lo_ps = min(ps_lo_all, p_cap)
            d_lo = k_i * lo_ps / (math.sqrt(max(v2 + four_r * lo_ps, zero)) + v)
            d_hi = k_i * hi_ps / (math.sqrt(max(v2 + four_r * hi_ps, zero)) + v)
            x0 = min(max((soc + d_lo - lo32) * inv_step, zero), top)
            x1 = min(max((soc + d_hi - lo32) * inv_step, zero), top)
            vloc = np.float32(np.inf)
            for j in range(int(x0), int(x1) + 2):
                vloc = min(vloc, vn32[j])
            hmin = vloc + min(fcd * d_lo, fcd * d_hi) + delta_i
            bc = np.float32(np.inf)
            bd = -1
            for t in range(nd):
                ct = ceff_s[t]
                if ct + hmin > bc + margin * (one + abs(bc)):
                    break
                nev[i] += 1
                if rated:
                    ps = ps_s[t]
                    if capped and ps > p_cap:
                        ps = max(p_cap, floor_s[t])
                else:
                    ps = ps_raw_s[t]
                    if capped and ps > p_cap:
                        ps = max(p_cap, floor_s[t])
                    over = max(-pm - ps, zero)
                    ps = ps + over
                    ct = c0_s[t] + a2 / (pe_s[t] + pm) + a3 / (pab_s[t] + pm) + pen32 * over
                dsoc = k_i * ps / (math.sqrt(max(v2 + four_r * ps, zero)) + v)
                s1 = soc + dsoc
                if s1 < s_lo or s1 > s_hi:
                    continue
                x = min(max((s1 - lo32) * inv_step, zero), top)
                j = int(x)
                w = x - np.float32(j)
                c = ct + fcd * dsoc + vn32[j] + w * (vn32[j + 1] - vn32[j])
                if c < bc:
                    bc = c
                    bd = order[t]
            base = gamma2_coef * (socs[i] - soc0) * (socs[i] - soc0)
            if bd >= 0 and bc + vmin < BIG:
                best[i] = np.float64(bc) + vmin + base
                arg[i] = bd
            else:
                best[i] = BIG
                arg[i] = -1
    return best, arg, nev.sum()
