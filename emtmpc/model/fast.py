"""Compiled fast path of :meth:`EMTModel.evaluate` on a demand x decision grid.

The MPC evaluates the model every control step on H demands (rows: sprocket speed, force,
electric load) x D decisions (columns: engine speed and torque) at one SOC. The numpy model
pays a per-operation overhead (~100 array temporaries per call); :func:`evaluate_grid` is one
numba loop over the grid that computes the same equations and branch logic as
``EMTModel.evaluate(v[:, None], force[:, None], p_c[:, None], soc, w_e[None, :], t_e[None, :],
dt, limit_discharge=True)``, operation by operation in the same order, in float64.

Differences to the numpy model, all at round-off level:

* ``|w| ** 3`` of the machine loss is ``|w| * |w| * |w|`` here. numpy's ``power`` is not
  portable bit for bit either (libm ``pow`` on most hosts, SVML on AVX-512 hosts); the two
  differ by an ulp or so of one loss term.
* every other operation is an IEEE-exact float64 add/multiply/divide/sqrt evaluated in the
  numpy model's order (numba without ``fastmath`` neither reassociates nor fuses into FMA), and
  ``np.interp`` is reproduced exactly (clamping, exact-knot and last-knot rules).

Quantities that depend only on a row or a column (demand-side kinematics, engine fuel rate,
the battery at the given SOC) are computed once per row/column, not per point; that changes
no value, only the count of operations.

:func:`pack` flattens an :class:`EMTModel` into the arrays the kernel takes; :class:`FastGrid`
binds them to a fixed decision grid. The mask bit values are passed at run time (in the pack)
rather than frozen into the numba on-disk cache, so a change of the bits in
:mod:`emtmpc.model.emt` cannot leave a stale compiled kernel behind.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit

from emtmpc.model.emt import (
    A_SPEED,
    A_TORQUE,
    B_GEN_LIMIT,
    B_SPEED,
    BATT_CHARGE,
    BATT_DISCHARGE,
    ENGINE_SPEED,
    ENGINE_TORQUE,
    SOC_WINDOW,
    EMTModel,
)

if TYPE_CHECKING:
    from emtmpc.units import Floats

logger = logging.getLogger(__name__)

__all__ = ["FastGrid", "GridResult", "Packed", "evaluate_grid", "evaluate_grid_into", "grid_columns",
           "grid_rows_into", "pack"]

# ----------------------------------------------------------------------------- packed layout
# ``params`` is one float64 vector: the scalars below (indices are module constants, frozen
# into the kernel), then the tables curve_w, curve_t, ocv_soc, ocv_v, r_soc, r_ohm back to back
# (lengths N_CURVE, N_OCV, N_R). One vector rather than seven arrays: each argument costs the
# numba dispatcher ~0.2 us per call. Derived constants (``w_min - 1e-9``, ``1 + k``, ...) are
# computed in Python exactly as the numpy model computes them (a Python float expression
# evaluated before it meets an array), so the kernel uses the very same float64 values.
_S_NAMES = (
    # table lengths
    "n_curve", "n_ocv", "n_r",
    # engine
    "eng_w_lo", "eng_w_hi", "c1", "c2", "w_opt", "e_max", "e_quad", "lhv",
    # kinematics / final drive
    "radius", "i_final", "eta_final", "i_eta_final", "i_e", "k", "one_plus_k",
    # machine A
    "a_gear", "a_tmax", "a_pmax", "a_wlim", "a_kc", "a_ki", "a_kw", "a_c0",
    # machine B
    "b_gear", "b_tmax", "b_pmax", "b_wlim", "b_kc", "b_kc4", "b_ki", "b_kw", "b_c0",
    # electric loss P_l
    "p_l0", "p_l_frac",
    # battery
    "p_dis_rated", "p_ch_max", "p_ch_lim", "i_max", "i_max_sq", "capacity_as", "soc_lo", "soc_hi",
    "soc_max",
    # P_emax of J2: 1.0 = capped by machine A's reaction torque (EMTModel.deliverable_reserve)
    "deliverable",
)
_S = {name: i for i, name in enumerate(_S_NAMES)}
(N_CURVE, N_OCV, N_R,
 ENG_W_LO, ENG_W_HI, C1, C2, W_OPT, E_MAX, E_QUAD, LHV,
 RADIUS, I_FINAL, ETA_FINAL, I_ETA_FINAL, I_E, K, ONE_PLUS_K,
 A_GEAR, A_TMAX, A_PMAX, A_WLIM, A_KC, A_KI, A_KW, A_C0,
 B_GEAR, B_TMAX, B_PMAX, B_WLIM, B_KC, B_KC4, B_KI, B_KW, B_C0,
 P_L0, P_L_FRAC,
 P_DIS_RATED, P_CH_MAX, P_CH_LIM, I_MAX, I_MAX_SQ, CAPACITY_AS, SOC_LO, SOC_HI, SOC_MAX,
 DELIVERABLE) = range(len(_S_NAMES))
N_SCALARS = len(_S_NAMES)
_TABLES = ("curve_w", "curve_t", "ocv_soc", "ocv_v", "r_soc", "r_ohm")

# Order of the mask bits in Packed.bits.
_BITS = (ENGINE_SPEED, ENGINE_TORQUE, A_SPEED, A_TORQUE, B_SPEED, B_GEN_LIMIT, BATT_CHARGE,
         BATT_DISCHARGE, SOC_WINDOW)
(_BI_ENGINE_SPEED, _BI_ENGINE_TORQUE, _BI_A_SPEED, _BI_A_TORQUE, _BI_B_SPEED, _BI_B_GEN_LIMIT,
 _BI_BATT_CHARGE, _BI_BATT_DISCHARGE, _BI_SOC_WINDOW) = range(len(_BITS))

_TOL = 1.0 + 1e-9   # the numpy model's relative envelope tolerance ``(1 + 1e-9)``


class Packed(NamedTuple):
    """Everything the kernel needs: ``evaluate_grid(*packed, v, force, p_c, soc, w_e, t_e, dt)``."""

    params: np.ndarray     # float64: scalars, then the six tables (see the layout note above)
    bits: np.ndarray       # int32 mask bits in the order of ``_BITS``

    def scalar(self, name: str) -> float:
        return float(self.params[_S[name]])

    def table(self, name: str) -> np.ndarray:
        """One of ``curve_w, curve_t, ocv_soc, ocv_v, r_soc, r_ohm`` (a view)."""
        lengths = {"curve_w": N_CURVE, "curve_t": N_CURVE, "ocv_soc": N_OCV, "ocv_v": N_OCV,
                   "r_soc": N_R, "r_ohm": N_R}
        o = N_SCALARS
        for t in _TABLES:
            n = int(self.params[lengths[t]])
            if t == name:
                return self.params[o:o + n]
            o += n
        raise KeyError(name)


def _table(x, y, what: str) -> tuple[np.ndarray, np.ndarray]:
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    if x.ndim != 1 or y.ndim != 1 or x.size == 0 or x.size != y.size:
        raise ValueError(f"{what}: need two 1-d tables of equal non-zero length, "
                         f"got shapes {x.shape} and {y.shape}")
    return x, y


def pack(model: EMTModel) -> Packed:
    """Flatten ``model`` into the parameters of :func:`evaluate_grid`."""
    eng, ma, mb, bat, pg, lon = (model.engine, model.machine_a, model.machine_b, model.battery,
                                 model.planetary, model.longitudinal)
    curve_w, curve_t = _table(eng.curve_w, eng.curve_t, "engine full-load curve")
    ocv_soc, ocv_v = _table(bat.ocv_soc, bat.ocv_v, "battery OCV table")
    r_soc, r_ohm = _table(bat.r_soc, bat.r_ohm, "battery resistance table")
    vals = {
        "n_curve": curve_w.size, "n_ocv": ocv_soc.size, "n_r": r_soc.size,
        "eng_w_lo": eng.w_min - 1e-9, "eng_w_hi": eng.w_max + 1e-9,
        "c1": eng.c1, "c2": eng.c2, "w_opt": eng.w_opt, "e_max": eng.e_max, "e_quad": eng.e_quad,
        "lhv": eng.lhv_j_per_g,
        "radius": lon.radius, "i_final": model.i_final, "eta_final": model.eta_final,
        "i_eta_final": model.i_final * model.eta_final,
        "i_e": pg.i_e, "k": pg.k, "one_plus_k": 1.0 + pg.k,
        "a_gear": ma.gear, "a_tmax": ma.t_max, "a_pmax": ma.p_max, "a_wlim": ma.w_max * _TOL,
        "a_kc": ma.kc, "a_ki": ma.ki, "a_kw": ma.kw, "a_c0": ma.c0,
        "b_gear": mb.gear, "b_tmax": mb.t_max, "b_pmax": mb.p_max, "b_wlim": mb.w_max * _TOL,
        "b_kc": mb.kc, "b_kc4": 4.0 * mb.kc, "b_ki": mb.ki, "b_kw": mb.kw, "b_c0": mb.c0,
        "p_l0": model.p_l0, "p_l_frac": model.p_l_frac,
        "p_dis_rated": bat.p_dis_rated, "p_ch_max": bat.p_ch_max, "p_ch_lim": bat.p_ch_max * _TOL,
        "i_max": bat.i_max, "i_max_sq": bat.i_max ** 2, "capacity_as": bat.capacity_as,
        "soc_lo": bat.soc_min - 1e-12, "soc_hi": bat.soc_max + 1e-12, "soc_max": bat.soc_max,
        "deliverable": 1.0 if model.deliverable_reserve else 0.0,
    }
    params = np.concatenate([np.array([float(vals[n]) for n in _S_NAMES], dtype=np.float64),
                             curve_w, curve_t, ocv_soc, ocv_v, r_soc, r_ohm])
    logger.debug("packed EMT model: %d scalars, %d table entries", N_SCALARS, params.size - N_SCALARS)
    return Packed(params, np.array(_BITS, dtype=np.int32))


# ----------------------------------------------------------------------------- kernel helpers
@njit(cache=True, inline="always", error_model="numpy")
def _interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one float, bit for bit (numpy's arr_interp rules)."""
    n = xp.size
    if n == 1:                 # numpy's one-point table: fp[0] everywhere, even for nan
        return fp[0]
    if np.isnan(x):
        return x
    if x > xp[n - 1]:
        return fp[n - 1]
    if x < xp[0]:
        return fp[0]
    # largest j with xp[j] <= x (numpy's binary_search_with_guess)
    lo = 0
    hi = n
    while lo < hi:
        mid = lo + ((hi - lo) >> 1)
        if x >= xp[mid]:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1
    if j == n - 1:
        return fp[j]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    res = slope * (x - xp[j]) + fp[j]
    if np.isnan(res):
        res = slope * (x - xp[j + 1]) + fp[j + 1]
        if np.isnan(res) and fp[j] == fp[j + 1]:
            res = fp[j]
    return res


@njit(cache=True, inline="always", error_model="numpy")
def _t_envelope(aw, t_max, p_max):
    """Machine.t_envelope for |w| = aw: min(t_max, p_max / max(aw, 1e-300)), t_max at aw = 0."""
    if aw > 0.0:
        return min(t_max, p_max / max(aw, 1e-300))
    return min(t_max, np.inf)


@njit(cache=True, inline="always", error_model="numpy")
def _torque_for_p_elec(w, w_fb, ki_aw, kw_aw3, c0, kc4, p_el):
    """Machine.torque_for_p_elec (smallest-magnitude root); nan where there is no real root.

    ``ki_aw`` / ``kw_aw3`` are the machine's ``ki |w|`` and ``kw |w|^3`` at this speed, ``kc4``
    its ``4 kc`` and ``w_fb`` is ``inf`` if ``w == 0`` else ``w`` (the fallback divisor).
    Branch-free (both sides of each ``np.where`` are computed and one is selected, as numpy does).
    """
    c = ki_aw + kw_aw3 + c0 - p_el
    disc = w * w - kc4 * c
    sq = np.sqrt(max(disc, 0.0))        # = sqrt(disc) wherever the result is used
    s = 1.0 if w >= 0.0 else -1.0
    denom = -w - s * sq
    root = 2.0 * c / denom if abs(denom) > 0.0 else -c / w_fb
    return root if disc >= 0.0 else np.nan


# ----------------------------------------------------------------------------- the kernel
# Planes of the float output block of evaluate_grid_into.
OUT_DSOC, OUT_FUEL_RATE, OUT_P_EMAX, OUT_P_AMAX, OUT_P_BMAX, OUT_SHORTFALL, OUT_P_S = range(7)
N_OUT = 7
# Planes of the per-decision (column) block of grid_columns.
(COL_FUEL_RATE, COL_P_EMAX, COL_WC1K, COL_T_A, COL_ABS_T_A, COL_KC_TA2, COL_T_RING, COL_T_MAX,
 COL_W_E) = range(9)
N_COL = 9


@njit(cache=True, error_model="numpy")
def grid_columns(params: np.ndarray, bits: np.ndarray, w_e: np.ndarray, t_e: np.ndarray,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Everything that depends on the decision (w_e, t_e)[d] only: ``(cols (N_COL, D), col_mask
    (D,) int32)`` with the engine bits, fuel rate, full-load power, ``(1 + k) w_c``, ``t_a``,
    ``|t_a|``, ``kc_A t_a^2``, the ring torque, the full-load torque and ``w_e``."""
    D = w_e.shape[0]
    p = params
    n_curve = int(p[N_CURVE])
    curve_w = p[N_SCALARS:N_SCALARS + n_curve]
    curve_t = p[N_SCALARS + n_curve:N_SCALARS + 2 * n_curve]
    eng_w_lo = p[ENG_W_LO]
    eng_w_hi = p[ENG_W_HI]
    c1 = p[C1]
    c2 = p[C2]
    w_opt = p[W_OPT]
    e_max = p[E_MAX]
    e_quad = p[E_QUAD]
    lhv = p[LHV]
    i_e = p[I_E]
    k = p[K]
    one_plus_k = p[ONE_PLUS_K]
    a_gear = p[A_GEAR]
    a_kc = p[A_KC]
    b_engine_speed = bits[_BI_ENGINE_SPEED]
    b_engine_torque = bits[_BI_ENGINE_TORQUE]
    cols = np.empty((N_COL, D))
    col_mask = np.empty(D, dtype=np.int32)
    for d in range(D):
        w = w_e[d]
        t = t_e[d]
        m = 0
        if (w < eng_w_lo) or (w > eng_w_hi):
            m |= b_engine_speed
        tmax = _interp(w, curve_w, curve_t)
        if (t < -1e-9) or (t > tmax * (1.0 + 1e-9)):
            m |= b_engine_torque
        col_mask[d] = m
        x = (w - w_opt) / w_opt
        p_fuel = (t * w + (c1 * w + c2 * w * w)) / (e_max - e_quad * x * x)
        cols[COL_FUEL_RATE, d] = p_fuel / lhv
        cols[COL_P_EMAX, d] = tmax * w
        cols[COL_WC1K, d] = one_plus_k * (w / i_e)
        t_c = i_e * t
        t_a = -t_c / one_plus_k / a_gear
        cols[COL_T_A, d] = t_a
        cols[COL_ABS_T_A, d] = abs(t_a)
        cols[COL_KC_TA2, d] = a_kc * t_a * t_a
        cols[COL_T_RING, d] = k * t_c / one_plus_k
        cols[COL_T_MAX, d] = tmax
        cols[COL_W_E, d] = w
    return cols, col_mask


@njit(cache=True, error_model="numpy")
def grid_rows_into(params: np.ndarray, bits: np.ndarray, cols: np.ndarray, col_mask: np.ndarray,
                   v: np.ndarray, force: np.ndarray, p_c: np.ndarray, soc: float, dt: float,
                   out: np.ndarray, mask: np.ndarray) -> float:
    """The grid for precomputed decision columns (:func:`grid_columns`), written into ``out``
    (N_OUT, H, D) float64 (planes OUT_DSOC, ...) and ``mask`` (H, D) int32. Returns ``p_smax``.

    Per row the grid is swept three times, each sweep branch-free so that it vectorises:
    (1) machines and bus power at the envelope-clipped B torque, flagging the points where a
    battery power limit applies; (2) only if a point of the row is flagged, machine B's torque
    reduced to the regeneration limit (charge power, or SOC at ``soc_max`` after ``dt``:
    ``EMTModel.regen_limit``, the same for every point at this SOC) or the discharge limit there;
    (3) friction brake, shortfall, battery current and SOC. Per point this is the numpy model's
    sequence of operations.
    """
    H = v.shape[0]
    D = cols.shape[1]
    p = params
    b_a_speed = bits[_BI_A_SPEED]
    b_a_torque = bits[_BI_A_TORQUE]
    b_b_speed = bits[_BI_B_SPEED]
    b_b_gen = bits[_BI_B_GEN_LIMIT]
    b_batt_ch = bits[_BI_BATT_CHARGE]
    b_batt_dis = bits[_BI_BATT_DISCHARGE]
    b_soc = bits[_BI_SOC_WINDOW]

    o = N_SCALARS + 2 * int(p[N_CURVE])
    n_ocv = int(p[N_OCV])
    n_r = int(p[N_R])
    ocv_soc = p[o:o + n_ocv]
    ocv_v = p[o + n_ocv:o + 2 * n_ocv]
    o += 2 * n_ocv
    r_soc = p[o:o + n_r]
    r_ohm = p[o + n_r:o + 2 * n_r]

    radius = p[RADIUS]
    i_final = p[I_FINAL]
    eta_final = p[ETA_FINAL]
    i_eta_final = p[I_ETA_FINAL]
    k = p[K]
    a_gear = p[A_GEAR]
    a_tmax = p[A_TMAX]
    a_pmax = p[A_PMAX]
    a_wlim = p[A_WLIM]
    a_ki = p[A_KI]
    a_kw = p[A_KW]
    a_c0 = p[A_C0]
    b_gear = p[B_GEAR]
    b_tmax = p[B_TMAX]
    b_pmax = p[B_PMAX]
    b_wlim = p[B_WLIM]
    b_kc = p[B_KC]
    b_kc4 = p[B_KC4]
    b_ki = p[B_KI]
    b_kw = p[B_KW]
    b_c0 = p[B_C0]
    p_l0 = p[P_L0]
    p_l_frac = p[P_L_FRAC]
    p_ch_lim = p[P_CH_LIM]
    deliverable = p[DELIVERABLE] != 0.0
    one_plus_k = p[ONE_PLUS_K]
    capacity_as = p[CAPACITY_AS]
    soc_lo = p[SOC_LO]
    soc_hi = p[SOC_HI]

    # ---- battery at this SOC (the same for every point)
    v_oc = _interp(soc, ocv_soc, ocv_v)
    r_b = _interp(soc, r_soc, r_ohm)
    p_smax = min(p[P_DIS_RATED], p[I_MAX] * v_oc - r_b * p[I_MAX_SQ])
    neg_p_smax = -p_smax
    dis_lim = -p_smax * (1.0 + 1e-9)
    vv = v_oc * v_oc
    two_r = 2.0 * r_b
    # regeneration limit EMTModel.regen_limit: charge power, or SOC at soc_max after dt
    i_cap = (p[SOC_MAX] - soc) * capacity_as / dt
    p_regen = min(p[P_CH_MAX], v_oc * i_cap + r_b * i_cap * i_cap)
    i_e = p[I_E]

    col_fuel = cols[COL_FUEL_RATE]
    col_pemax = cols[COL_P_EMAX]
    col_wc1k = cols[COL_WC1K]
    col_ta = cols[COL_T_A]
    col_ata = cols[COL_ABS_T_A]
    col_ta_pa = cols[COL_KC_TA2]
    col_tring = cols[COL_T_RING]
    col_tmax = cols[COL_T_MAX]
    col_w = cols[COL_W_E]
    rest_row = np.empty(D)
    t_b_row = np.empty(D)
    lim_row = np.empty(D, dtype=np.bool_)

    for h in range(H):
        dsoc_r = out[OUT_DSOC, h]
        pamax_r = out[OUT_P_AMAX, h]
        pemax_r = out[OUT_P_EMAX, h]
        sf_r = out[OUT_SHORTFALL, h]
        ps_r = out[OUT_P_S, h]
        mask_r = mask[h]

        # ---- row: demand side, machine B speed terms
        vh = v[h]
        fh = force[h]
        w_out = vh / radius * i_final
        t_spr = fh * radius
        t_out_req = t_spr / i_eta_final if t_spr >= 0.0 else t_spr * eta_final / i_final
        p_d_demand = fh * vh
        pdd_tol = 1e-6 * abs(p_d_demand) + 1e-6
        k_wout = k * w_out
        w_b = w_out * b_gear
        aw_b = abs(w_b)
        row_mask = b_b_speed if aw_b > b_wlim else 0
        standstill = w_out <= 1e-9
        braking = (t_out_req < 0.0) or standstill
        t_b_env = _t_envelope(aw_b, b_tmax, b_pmax)
        neg_t_b_env = -t_b_env
        gen_bit = 0 if braking else b_b_gen
        b_ki_aw = b_ki * aw_b
        b_kw_aw3 = b_kw * (aw_b * aw_b * aw_b)
        w_b_fb = np.inf if w_b == 0.0 else w_b
        p_l = p_l0 + p_l_frac * p_c[h]
        pc_pl = p_c[h] + p_l
        out[OUT_FUEL_RATE, h, :] = col_fuel
        out[OUT_P_EMAX, h, :] = col_pemax
        out[OUT_P_BMAX, h, :] = t_b_env * aw_b

        # (1) machines A and B, bus power (branch-free)
        n_lim = 0
        for d in range(D):
            w_a = (col_wc1k[d] - k_wout) * a_gear
            aw_a = abs(w_a)
            e_a = a_pmax / max(aw_a, 1e-300)
            t_a_env = min(a_tmax, e_a) if aw_a > 0.0 else a_tmax
            t_b_req = (t_out_req - col_tring[d]) / b_gear
            t_b = 0.0 if standstill else min(max(t_b_req, neg_t_b_env), t_b_env)
            m = (col_mask[d] | row_mask
                 | (b_a_speed if aw_a > a_wlim else 0)
                 | (b_a_torque if col_ata[d] > t_a_env * (1.0 + 1e-9) else 0)
                 | (gen_bit if t_b_req < neg_t_b_env else 0))
            p_a_el = col_ta[d] * w_a + (col_ta_pa[d] + a_ki * aw_a + a_kw * (aw_a * aw_a * aw_a) + a_c0)
            rest = pc_pl + p_a_el
            p_b_el = t_b * w_b + (b_kc * t_b * t_b + b_ki_aw + b_kw_aw3 + b_c0)
            p_s = -(rest + p_b_el)
            ps_r[d] = p_s
            rest_row[d] = rest
            t_b_row[d] = t_b
            mask_r[d] = m
            pamax_r[d] = t_a_env * aw_a
            if deliverable:    # EMTModel.engine_power_reserve: full load capped by A's reaction
                pemax_r[d] = min(col_tmax[d], t_a_env * a_gear * one_plus_k / i_e) * col_w[d]
            # a battery limit applies (see (2)): charge while braking, or discharge
            lim = ((p_s > p_regen) & braking & (t_b < 0.0)) | ((p_s < neg_p_smax) & (t_b > 0.0))
            lim_row[d] = lim
            n_lim += lim

        # (2) battery power limits on machine B's torque at the points flagged in (1), branch-free.
        # A charge-limited point ends with t_b <= 0, so it is never discharge-limited as well;
        # the discharge test of every other point sees the unchanged p_s and t_b. So the flag of
        # (1) is the numpy model's ``over | under`` and each flagged point takes one of the two.
        if n_lim > 0:
            for d in range(D):
                lim = lim_row[d]
                p_s = ps_r[d]
                t_b = t_b_row[d]
                rest = rest_row[d]
                over = (p_s > p_regen) & braking & (t_b < 0.0)
                # charge limit: recover less with B while braking (the brake takes the rest);
                # discharge limit: deliver less traction with B (shortfall)
                p_el = -(rest + p_regen) if over else p_smax - rest
                t_lim = _torque_for_p_elec(w_b, w_b_fb, b_ki_aw, b_kw_aw3, b_c0, b_kc4, p_el)
                t_clip = min(max(t_lim, t_b), 0.0) if over else min(max(t_lim, 0.0), t_b)
                t_new = t_clip if np.isfinite(t_lim) else 0.0
                p_s_new = -(rest + (t_new * w_b + (b_kc * t_new * t_new + b_ki_aw + b_kw_aw3 + b_c0)))
                t_b_row[d] = t_new if lim else t_b
                ps_r[d] = p_s_new if lim else p_s

        # (3) brake, shortfall, battery current, SOC (branch-free)
        for d in range(D):
            p_s = ps_r[d]
            t_mech = col_tring[d] + b_gear * t_b_row[d]
            t_brake_b = min(t_out_req - t_mech, 0.0) if braking else 0.0
            t_brake = -t_mech if standstill else t_brake_b
            p_out = (t_mech + t_brake) * w_out
            p_d = p_out * eta_final if p_out >= 0.0 else p_out / eta_final
            sf = max(p_d_demand - p_d, 0.0)
            sf_r[d] = 0.0 if (braking or sf < pdd_tol) else sf
            disc = vv + 4.0 * p_s * r_b
            i_raw = (np.sqrt(max(disc, 0.0)) - v_oc) / two_r
            ok = (disc >= 0.0) and np.isfinite(i_raw)
            i_b = i_raw if ok else 0.0
            ds = i_b * dt / capacity_as
            soc_next = soc + ds
            dsoc_r[d] = ds
            mask_r[d] = (mask_r[d]
                         | (b_batt_ch if p_s > p_ch_lim else 0)
                         | (b_batt_dis if (p_s < dis_lim) or not ok else 0)
                         | (b_soc if (soc_next < soc_lo) or (soc_next > soc_hi) else 0))
    return p_smax


@njit(cache=True, error_model="numpy")
def evaluate_grid_into(params: np.ndarray, bits: np.ndarray, v: np.ndarray, force: np.ndarray,
                       p_c: np.ndarray, soc: float, w_e: np.ndarray, t_e: np.ndarray, dt: float,
                       out: np.ndarray, mask: np.ndarray) -> float:
    """:func:`evaluate_grid` written into ``out`` (N_OUT, H, D) and ``mask`` (H, D) int32;
    returns ``p_smax``."""
    cols, col_mask = grid_columns(params, bits, w_e, t_e)
    return grid_rows_into(params, bits, cols, col_mask, v, force, p_c, soc, dt, out, mask)


@njit(cache=True, error_model="numpy")
def evaluate_grid(params: np.ndarray, bits: np.ndarray, v: np.ndarray, force: np.ndarray,
                  p_c: np.ndarray, soc: float, w_e: np.ndarray, t_e: np.ndarray, dt: float,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float,
                             np.ndarray, np.ndarray, np.ndarray]:
    """EMTModel.evaluate on the grid rows (v, force, p_c)[h] x columns (w_e, t_e)[d] at one SOC,
    with ``limit_discharge=True`` (``params, bits = pack(model)``). Equals
    ``model.evaluate(v[:, None], force[:, None], p_c[:, None], soc, w_e[None, :], t_e[None, :], dt)``.

    Returns ``(dsoc, fuel_rate, p_emax, p_amax, p_bmax, p_smax, shortfall, mask, p_s)``: (H, D)
    float64 arrays, ``p_smax`` a float, ``mask`` int32. Called from Python, returning nine
    arrays costs ~1 us each of boxing; :class:`FastGrid` avoids that (and the per-decision
    work, done once for its fixed grid).
    """
    H = v.shape[0]
    D = w_e.shape[0]
    out = np.empty((N_OUT, H, D))
    mask = np.empty((H, D), dtype=np.int32)
    p_smax = evaluate_grid_into(params, bits, v, force, p_c, soc, w_e, t_e, dt, out, mask)
    return (out[OUT_DSOC], out[OUT_FUEL_RATE], out[OUT_P_EMAX], out[OUT_P_AMAX], out[OUT_P_BMAX],
            p_smax, out[OUT_SHORTFALL], mask, out[OUT_P_S])


# ----------------------------------------------------------------------------- wrapper
class GridResult(NamedTuple):
    """Result of :class:`FastGrid`; (H, D) arrays except the float ``p_smax``."""

    dsoc: np.ndarray
    fuel_rate: np.ndarray
    p_emax: np.ndarray
    p_amax: np.ndarray
    p_bmax: np.ndarray
    p_smax: float
    shortfall: np.ndarray
    mask: np.ndarray
    p_s: np.ndarray

    @property
    def feasible(self) -> np.ndarray:
        return self.mask == 0


def _vec(x, name: str, n: int | None = None) -> np.ndarray:
    a = np.ascontiguousarray(x, dtype=np.float64)
    if a.ndim == 0:
        a = a.reshape(1)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-d array, got shape {a.shape}")
    if n is not None and a.size != n:
        raise ValueError(f"{name}: expected length {n}, got {a.size}")
    return a


class FastGrid:
    """The compiled model bound to one decision grid (``w_e``, ``t_e``: flat arrays of length D).

    ``FastGrid(model, w_e, t_e)(v, force, p_c, soc, dt)`` equals
    ``model.evaluate(v[:, None], force[:, None], p_c[:, None], soc, w_e[None, :], t_e[None, :], dt)``
    on the returned fields (see the module docstring for the round-off-level differences).
    Every call returns fresh arrays (views into one new block).
    """

    def __init__(self, model: EMTModel, w_e: Floats, t_e: Floats) -> None:
        self.model = model
        self.packed = pack(model)
        # private read-only copies: the precomputed decision columns must stay in step with them
        self.w_e = _vec(w_e, "w_e").copy()
        self.t_e = _vec(t_e, "t_e", self.w_e.size).copy()
        self.w_e.flags.writeable = False
        self.t_e.flags.writeable = False
        self._params, self._bits = self.packed
        self._cols, self._col_mask = grid_columns(self._params, self._bits, self.w_e, self.t_e)

    @property
    def n_decisions(self) -> int:
        return self.w_e.size

    def __call__(self, v, force, p_c, soc: float, dt: float = 1.0) -> GridResult:
        v = _vec(v, "v")
        force = _vec(force, "force", v.size)
        p_c = _vec(p_c, "p_c", v.size)
        d = self.w_e.size
        out = np.empty((N_OUT, v.size, d))
        mask = np.empty((v.size, d), dtype=np.int32)
        p_smax = grid_rows_into(self._params, self._bits, self._cols, self._col_mask, v, force, p_c,
                                float(soc), float(dt), out, mask)
        return GridResult(out[OUT_DSOC], out[OUT_FUEL_RATE], out[OUT_P_EMAX], out[OUT_P_AMAX],
                          out[OUT_P_BMAX], p_smax, out[OUT_SHORTFALL], mask, out[OUT_P_S])
