"""Convexification: the QP of one MPC step from the preview, the SOC and the terminal cost.

For every horizon step the model is evaluated on a grid of the two free decisions; the stage
cost (V of eq 16 with the step's pattern weights, without the SOC-only gamma2 term, plus the
shortfall penalty; objective ``"fuel"``: fuel alone) against the SOC increment is replaced by
its lower convex hull, evaluated at fixed breakpoints as segment slopes. The terminal cost on
SOC_H (values of the DP-derived cost-to-go around the current SOC) is convexified the same way.
Together with the gamma2 weights on the SOC states they give the QP's ``c2, q, l, u``
(:mod:`emtmpc.control.mpc.qp`); A never changes.

:meth:`Convexifier.build` does all of it in ONE compiled pass (:func:`linearise_step`): the
horizon grid through the compiled model (:func:`emtmpc.model.fast.grid_rows_into`), stage costs,
hulls, terminal slopes and the QP vectors, written into arrays allocated once, with no Python
between the stages. The same pass takes the stage-0 hull on the finer command grid, from which
:mod:`emtmpc.control.mpc.command` picks the command after the solve. Only the terminal's values
(a Python object: oracle, causal or none) are computed before the pass.

:meth:`Convexifier.reference` is the earlier path, kept as the cross-check: the numpy model
(:meth:`EMTModel.evaluate`) and :mod:`emtmpc.objectives` (or the compiled model), the
separate hull function, the terminal slopes and :func:`emtmpc.control.mpc.qp.vectors` in numpy.
``tests/test_mpc.py`` checks that both give the same q, l, u.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, NamedTuple

import numpy as np
from numba import njit

from emtmpc.control.base import Preview
from emtmpc.control.mpc.envelope_batch import (
    CostCoefs,
    DecisionGrid,
    Envelopes,
    HullScratch,
    Stage0Out,
    StageRows,
    convex_slopes,
    envelope_rows_into,
    envelopes,
    span,
    stage0_hull_into,
    stage_cost_grid,
)
from emtmpc.control.mpc.qp import QPLayout, vectors
from emtmpc.model.emt import SOC_WINDOW, decision_grid
from emtmpc.model.fast import (
    N_OUT,
    OUT_DSOC,
    OUT_FUEL_RATE,
    OUT_P_AMAX,
    OUT_P_BMAX,
    OUT_P_EMAX,
    OUT_SHORTFALL,
    FastGrid,
    grid_columns,
    grid_rows_into,
    pack,
)
from emtmpc.objectives import blended_weights, j1_max, normalised

if TYPE_CHECKING:
    from emtmpc.config import Objective as ObjectiveWeights
    from emtmpc.config import PatternConfig
    from emtmpc.control.mpc.config import MPCConfig, Terminal
    from emtmpc.model.emt import EMTModel

Objective = Literal["paper", "fuel"]

# layout of the constants vector of linearise_step
(C_GAMMA1, C_GAMMA2, C_J1MAX, C_SF_PEN, C_X_TOL, C_SLOPE_CAP, C_SCALE, C_DELTA, C_DELTA_T,
 C_W_T, C_SOC0) = range(11)
N_CONST = 11
HULL_X_TOL = 1e-6     # per-mille SOC: decisions closer than this count as one SOC increment
#: SOC step of the terminal's edge slope (Convexifier.terminal_values): 1e-3 per mille, far
#: inside the DP's and the causal fit's first grid cell (0.5 per mille)
TERMINAL_EDGE_SOC = 1e-6


class ModelGrids(NamedTuple):
    """The compiled model (:func:`emtmpc.model.fast.pack`) and its two decision grids
    (:func:`emtmpc.model.fast.grid_columns`), fixed per controller: ``params`` the model's
    float64 vector, ``bits`` its int vector, ``cols``, ``col_mask`` the hull grid's columns
    and their mask, ``cols_cmd``, ``col_mask_cmd`` the command grid's."""

    params: np.ndarray
    bits: np.ndarray
    cols: np.ndarray
    col_mask: np.ndarray
    cols_cmd: np.ndarray
    col_mask_cmd: np.ndarray


class StepSetup(NamedTuple):
    """What prices every step, fixed per controller: ``wtable`` (3, 3) the patterns' weights
    (low, medium, high by J1, J2, J3) [-], ``wblend`` (H, 3) the blended weights of the step
    (written before each call when ``use_blend``) [-], ``cst`` the constants vector (layout
    ``C_*``), ``ignore_bits`` mask bits that do not make a decision infeasible, ``breaks`` the
    stage hulls' breakpoints [per mille], ``zrel`` the terminal cost's SOC offsets [per mille].
    """

    wtable: np.ndarray
    wblend: np.ndarray
    use_blend: bool
    cst: np.ndarray
    ignore_bits: int
    breaks: np.ndarray
    zrel: np.ndarray


class StepBuffers(NamedTuple):
    """The arrays one step writes, allocated once per controller (H horizon, M segments, D and
    Dc decisions of the hull and command grids): ``rows`` (3, H) the padded preview
    (speed [m/s], force [N], auxiliary power [W]), ``w`` (H, 3) the rows' weights, ``grid``
    (N_OUT, H, D) and ``mask`` (H, D) the model's outputs, the hulls ``slopes`` (H, M),
    ``u_lo``, ``u_hi``, ``nv`` (H,), the QP's ``c2`` (H,), ``q``, ``lo``, ``hi``; the command
    grid's ``grid1``, ``mask1``; scratch ``fs`` (5, Dmax) float and ``isc`` (4, Dmax + 1) int;
    the stage-0 hull ``hull_d``, ``hull_x`` (Dc,) and ``npts`` (1,)."""

    rows: np.ndarray
    w: np.ndarray
    grid: np.ndarray
    mask: np.ndarray
    slopes: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    nv: np.ndarray
    c2: np.ndarray
    q: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    grid1: np.ndarray
    mask1: np.ndarray
    fs: np.ndarray
    isc: np.ndarray
    hull_d: np.ndarray
    hull_x: np.ndarray
    npts: np.ndarray


@njit(cache=True, error_model="numpy")
def linearise_step(model_t: tuple, setup_t: tuple, bufs_t: tuple, pv: np.ndarray,
                   pf: np.ndarray, ppc: np.ndarray, ppat: np.ndarray, soc: float, dt: float,
                   tvals: np.ndarray) -> int:
    """One step's linearisation into the preallocated arrays (see :class:`Convexifier`):
    preview rows (held at the last row beyond the preview), weights, model grid, stage costs
    and their hulls, terminal slopes, ``c2, q, l, u``; and the stage-0 hull on the command
    grid. ``model_t``, ``setup_t``, ``bufs_t`` are a :class:`ModelGrids`, :class:`StepSetup`
    and :class:`StepBuffers` as plain tuples (numba types a plain tuple argument in its C
    dispatcher but a named one in Python, ~0.4 us a field; see docs/architecture.md); the
    preview ``pv`` speed [m/s], ``pf`` force [N], ``ppc`` auxiliary power [W], ``ppat``
    pattern index; ``soc`` [-], ``dt`` [s]; ``tvals`` the terminal cost at ``soc + zrel``.
    After the call ``fs[0], fs[1], isc[0]`` hold the stage-0 decisions' increments, costs and
    indices, their number in ``npts[0]``. Returns the number of stage-0 hull vertices."""
    mg = ModelGrids(*model_t)
    su = StepSetup(*setup_t)
    b = StepBuffers(*bufs_t)
    params, bits = mg.params, mg.bits
    wtable, wblend, use_blend, cst = su.wtable, su.wblend, su.use_blend, su.cst
    rows, w, grid, mask = b.rows, b.w, b.grid, b.mask
    slopes, u_lo, u_hi = b.slopes, b.u_lo, b.u_hi
    c2, q, lo, hi = b.c2, b.q, b.lo, b.hi
    grid1, mask1, fs, isc = b.grid1, b.mask1, b.fs, b.isc
    H = rows.shape[1]
    M = slopes.shape[1]
    MT = su.zrel.size - 1
    hp = pv.shape[0]
    for j in range(H):
        i = min(j, hp - 1)
        rows[0, j] = pv[i]
        rows[1, j] = pf[i]
        rows[2, j] = ppc[i]
        for c in range(3):
            w[j, c] = wblend[j, c] if use_blend else wtable[ppat[i], c]
    gamma1 = cst[C_GAMMA1]
    j1max = cst[C_J1MAX]
    sf_pen = cst[C_SF_PEN]
    x_tol = cst[C_X_TOL]
    scale = cst[C_SCALE]
    delta = cst[C_DELTA]
    delta_t = cst[C_DELTA_T]
    w_t = cst[C_W_T]
    sc = HullScratch(fs[0], fs[1], isc[0], isc[1], isc[3], isc[2], fs[2], fs[3], fs[4])
    coefs = CostCoefs(dt, gamma1, j1max, sf_pen, su.ignore_bits)

    # stage costs and their hulls over the horizon
    p_smax = grid_rows_into(params, bits, mg.cols, mg.col_mask, rows[0], rows[1], rows[2], soc,
                            dt, grid, mask)
    envelope_rows_into(DecisionGrid(grid[OUT_DSOC], grid[OUT_FUEL_RATE], grid[OUT_P_EMAX],
                                    grid[OUT_P_AMAX], grid[OUT_P_BMAX], grid[OUT_SHORTFALL],
                                    mask, p_smax),
                       StageRows(rows[0], rows[1], rows[2], w), coefs, su.breaks, x_tol,
                       cst[C_SLOPE_CAP], Envelopes(slopes, u_lo, u_hi, b.nv), sc)
    t_slopes = convex_slopes(su.zrel, tvals)

    # QP vectors (the fixed entries were written once at set-up)
    z_now = 1000.0 * (soc - cst[C_SOC0])
    i_s = H
    it = H + H * M + 3 * H
    for j in range(H):
        c2[j] = scale * (dt * w[j, 0] * cst[C_GAMMA2] / j1max / 1e6)
        for m in range(M):
            q[i_s + j * M + m] = (scale * slopes[j, m]) * delta
        lo[4 * H + 1 + j] = u_lo[j]
        hi[4 * H + 1 + j] = u_hi[j]
    for m in range(MT):
        q[it + m] = (scale * t_slopes[m]) * delta_t
    lo[H] = z_now
    hi[H] = z_now
    lo[4 * H] = z_now - w_t
    hi[4 * H] = z_now - w_t

    # the stage-0 hull on the command grid
    p1 = grid_rows_into(params, bits, mg.cols_cmd, mg.col_mask_cmd, rows[0, :1], rows[1, :1],
                        rows[2, :1], soc, dt, grid1, mask1)
    return stage0_hull_into(DecisionGrid(grid1[OUT_DSOC], grid1[OUT_FUEL_RATE], grid1[OUT_P_EMAX],
                                         grid1[OUT_P_AMAX], grid1[OUT_P_BMAX],
                                         grid1[OUT_SHORTFALL], mask1, p1),
                            StageRows(rows[0, :1], rows[1, :1], rows[2, :1], w[:1]), coefs,
                            HULL_X_TOL, sc, Stage0Out(b.hull_d, b.hull_x, b.npts))


@dataclass(frozen=True)
class QPData:
    """One step's QP: the gamma2 weights ``c2`` (H,) of P and ``q, l, u``. From
    :meth:`Convexifier.build` these are views of its buffers, overwritten by the next step;
    whoever keeps them copies them."""

    c2: np.ndarray
    q: np.ndarray
    l: np.ndarray  # noqa: E741 -- the QP's lower bound, as OSQP names it
    u: np.ndarray

    def copy(self) -> QPData:
        return QPData(self.c2.copy(), self.q.copy(), self.l.copy(), self.u.copy())


@dataclass(frozen=True)
class Stage0Hull:
    """The vertices of the stage-0 hull on the command grid (decision indices and their SOC
    increments, by increasing increment): the decisions a command may be."""

    decision: np.ndarray
    dsoc_permille: np.ndarray


@dataclass(frozen=True)
class Stage0Points:
    """Every real stage-0 decision a command may be (the points the stage-0 hull is taken of:
    feasible, with full traction if any is): SOC increment [per mille], unscaled stage cost and
    decision index into the command grid, in decision order."""

    dsoc_permille: np.ndarray
    cost: np.ndarray
    decision: np.ndarray


class Convexifier:
    """Builds each step's QP (see the module docstring).

    ``objective="paper"``: the stage cost is V of eq (16) with the step's pattern weights
    (J1 with the gamma1 price of charge; gamma2's SOC-holding term exactly on the SOC states);
    ``"fuel"``: fuel alone (weights (1, 0, 0), no gamma1 price, no gamma2 term), so that only
    the terminal cost values charge. Both keep J1's normalisation (fuel / J1max), so costs stay
    in V-units and the configured scale and slope cap keep their meaning.
    """

    def __init__(self, model: EMTModel, objective_cfg: ObjectiveWeights, pattern_cfg: PatternConfig,
                 ahp_weights: dict[str, np.ndarray], cfg: MPCConfig, layout: QPLayout,
                 terminal: Terminal, soc0: float, objective: Objective = "paper") -> None:
        if objective not in ("paper", "fuel"):
            from emtmpc.errors import ConfigError

            raise ConfigError(f"MPC objective {objective!r}; allowed: paper, fuel")
        self.model = model
        self.obj = objective_cfg
        self.objective = objective
        self.pattern_cfg = pattern_cfg
        self.cfg = cfg
        self.layout = L = layout
        self.terminal = terminal
        self.soc0 = float(soc0)
        self.j1max = j1_max(objective_cfg)
        if objective == "fuel":
            self.wtable = np.tile([1.0, 0.0, 0.0], (3, 1))
            self.gamma1, self.gamma2 = 0.0, 0.0
            self.ahp = dict.fromkeys(("low", "medium", "high"), self.wtable[0])
        else:
            self.ahp = ahp_weights
            self.wtable = np.stack([np.asarray(ahp_weights[p], dtype=float)
                                    for p in ("low", "medium", "high")])
            self.gamma1, self.gamma2 = float(objective_cfg.gamma1_g), float(objective_cfg.gamma2_g)
        self.breaks = L.breakpoints()
        bat = model.battery
        self.z_min = 1000.0 * (bat.soc_min - self.soc0)
        self.z_max = 1000.0 * (bat.soc_max - self.soc0)
        self.soc_lo, self.soc_hi = float(bat.soc_min), float(bat.soc_max)
        self.w_env, _, self.t_env = decision_grid(model, cfg.n_speed, cfg.n_torque)
        self.w_cmd, _, self.t_cmd = decision_grid(model, cfg.n_speed_cmd, cfg.n_torque_cmd)
        self.zrel = -L.w_t + L.delta_t * np.arange(L.MT + 1)
        self._zrel_soc = self.zrel / 1000.0
        self._blend = bool(cfg.blend_weights and pattern_cfg.blend_width_kmh > 0)

        # the compiled pass's inputs and buffers, allocated once
        self._params, self._bits = pack(model)
        self._cols, self._col_mask = grid_columns(self._params, self._bits, self.w_env, self.t_env)
        self._cols_cmd, self._col_mask_cmd = grid_columns(self._params, self._bits, self.w_cmd, self.t_cmd)
        H, M, D, Dc = L.H, L.M, self.w_env.size, self.w_cmd.size
        self._cst = np.zeros(N_CONST)
        self._cst[[C_GAMMA1, C_GAMMA2, C_J1MAX, C_SF_PEN, C_X_TOL, C_SLOPE_CAP, C_SCALE, C_DELTA,
                   C_DELTA_T, C_W_T, C_SOC0]] = (
            self.gamma1, self.gamma2, self.j1max, cfg.shortfall_penalty_per_kw / 1e3, HULL_X_TOL,
            cfg.slope_cap, cfg.cost_scale, L.delta, L.delta_t, L.w_t, self.soc0)
        self._rows = np.empty((3, H))
        self._w = np.empty((H, 3))
        self._wblend = np.zeros((H, 3))
        self._grid = np.empty((N_OUT, H, D))
        self._mask = np.empty((H, D), dtype=np.int32)
        self._slopes = np.empty((H, M))
        self._u_lo = np.empty(H)
        self._u_hi = np.empty(H)
        self._nv = np.empty(H, dtype=np.int64)
        self._grid1 = np.empty((N_OUT, 1, Dc))
        self._mask1 = np.empty((1, Dc), dtype=np.int32)
        Dmax = max(D, Dc, L.M + 1)
        self._fs = np.empty((5, Dmax))
        self._isc = np.empty((4, Dmax + 1), dtype=np.int64)
        self._hull_d = np.empty(Dc, dtype=np.int64)
        self._hull_x = np.empty(Dc)
        self._npts = np.zeros(1, dtype=np.int64)
        self.n_hull = 0
        # q, l, u with their fixed entries (slack prices, fill and slack bounds, soft SOC
        # bounds) written once by the reference builder; the pass overwrites the rest
        q, lo, hi = vectors(L, np.zeros((H, M)), np.zeros(H), np.zeros(H), 0.0, self.z_min,
                            self.z_max, np.zeros(L.MT))
        self._c2 = np.zeros(H)
        self._q, self._lo, self._hi = q, lo, hi
        self.data = QPData(self._c2, self._q, self._lo, self._hi)
        # the compiled pass's bundles, built once (plain tuples: see linearise_step)
        self._model_t = tuple(ModelGrids(
            params=self._params, bits=self._bits, cols=self._cols, col_mask=self._col_mask,
            cols_cmd=self._cols_cmd, col_mask_cmd=self._col_mask_cmd))
        self._setup_t = tuple(StepSetup(
            wtable=self.wtable, wblend=self._wblend, use_blend=self._blend, cst=self._cst,
            ignore_bits=SOC_WINDOW, breaks=self.breaks, zrel=self.zrel))
        self._bufs_t = tuple(StepBuffers(
            rows=self._rows, w=self._w, grid=self._grid, mask=self._mask, slopes=self._slopes,
            u_lo=self._u_lo, u_hi=self._u_hi, nv=self._nv, c2=self._c2, q=self._q, lo=self._lo,
            hi=self._hi, grid1=self._grid1, mask1=self._mask1, fs=self._fs, isc=self._isc,
            hull_d=self._hull_d, hull_x=self._hull_x, npts=self._npts))

    # ------------------------------------------------------------------ the compiled path
    def build(self, k: int, soc: float, preview: Preview) -> QPData:
        """The QP of step ``k`` at SOC ``soc`` (views of the buffers; the stage-0 hull is
        :meth:`stage0`)."""
        L = self.layout
        hp = preview.horizon
        pattern_end = int(preview.pattern[min(L.H, hp) - 1])
        tvals = self.terminal_values(k, pattern_end, soc + self._zrel_soc)
        if self._blend:
            self._wblend[:] = self._weights(self._padded_v(preview))
        self.n_hull = linearise_step(
            self._model_t, self._setup_t, self._bufs_t, preview.v, preview.force, preview.p_c,
            preview.pattern, float(soc), float(preview.dt), tvals)
        # the states' strict-convexity weight centred at this step's SOC (qp.vectors)
        if self.cfg.reg_centre == "soc":
            self._q[L.iz:L.iz + L.H] = -L.reg * (1000.0 * (float(soc) - self.soc0))
        self.end_of_cycle(k, self.data)
        return self.data

    def end_of_cycle(self, k: int, data: QPData) -> None:
        """A terminal that is the cost-to-go of a finite cycle (the oracle's V*, whose ``n``
        stages it declares) is V*(n) at the cycle's end, not after stages past it: steps
        ``j >= n - k`` of the horizon are no stages (``u_j = 0`` at no cost), so ``z_H`` is the
        SOC at the cycle's end and V*(n)'s final-SOC window acts on it. Held at the last row
        (the perfect preview's rows past the end), those steps were planned as stages that
        never come: the plan counted on charging in them, and the run ended below the final
        window (the oracle MPC on the reference cycle: SOC_0 - 0.011). A terminal without ``n``
        (causal, priced, none) knows no end, and nothing changes."""
        n = getattr(self.terminal, "n", None)
        L = self.layout
        if n is None or k + L.H <= n or self.cfg.cycle_end == "hold":
            return
        rb = 4 * L.H + 1                  # the first u bound (qp.vectors)
        for j in range(max(int(n) - k, 1), L.H):
            data.q[L.i_s + j * L.M:L.i_s + (j + 1) * L.M] = 0.0
            data.l[rb + j] = data.u[rb + j] = 0.0
            data.c2[j] = 0.0

    def terminal_values(self, k: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        """The terminal cost at ``socs``, continued beyond the SOC window by its tangent at the
        window's edge.

        Every terminal is a function on the window (the DP's V* is defined on its SOC grid,
        which is the window; below it the DP has no state). ``np.interp`` would hold it flat
        outside, and the lower hull of a flat piece joined to a falling V* is a chord: with the
        horizon's breakpoints reaching past the edge, the slope of charge near the edge is then
        the chord's, not V*'s (at SOC_min + 2 per mille, H = 1: half of it). The tangent is the
        least convex continuation: the hull inside the window is the terminal's own, and beyond
        it the soft SOC bound's penalty (docs/mpc.md) adds to a cost that keeps rising. The
        edge slope is the terminal's one-sided difference over ``TERMINAL_EDGE_SOC`` (exact for
        the piecewise-linear terminals, whose grid cells are wider)."""
        socs = np.asarray(socs, dtype=float)
        H = self.layout.H
        lo, hi = self.soc_lo, self.soc_hi
        s_lo, s_hi = span(socs)
        if (lo <= s_lo and s_hi <= hi) or self.cfg.terminal_edge == "hold":
            return np.asarray(self.terminal.values(k, H, pattern_end, socs), dtype=float)
        below, above = socs < lo, socs > hi
        vals = np.asarray(self.terminal.values(k, H, pattern_end, np.clip(socs, lo, hi)), dtype=float)
        h = TERMINAL_EDGE_SOC
        e = np.asarray(self.terminal.values(k, H, pattern_end, np.array([lo, lo + h, hi - h, hi])),
                       dtype=float)
        return (vals + np.where(below, (e[1] - e[0]) / h * (socs - lo), 0.0)
                + np.where(above, (e[3] - e[2]) / h * (socs - hi), 0.0))

    def stage0(self) -> Stage0Hull:
        """The stage-0 hull of the last :meth:`build` (views)."""
        n = self.n_hull
        return Stage0Hull(self._hull_d[:n], self._hull_x[:n])

    def stage0_points(self) -> Stage0Points:
        """The stage-0 decisions of the last :meth:`build` (views)."""
        n = int(self._npts[0])
        return Stage0Points(self._fs[0, :n], self._fs[1, :n], self._isc[0, :n])

    @property
    def slopes(self) -> np.ndarray:
        """The unscaled stage-cost slopes of the last :meth:`build` (H, M)."""
        return self._slopes

    # ------------------------------------------------------------------ the reference path
    def _padded_v(self, preview: Preview) -> np.ndarray:
        idx = np.minimum(np.arange(self.layout.H), preview.horizon - 1)
        return preview.v[idx]

    def _weights(self, v: np.ndarray) -> np.ndarray:
        return blended_weights(v * 3.6, self.ahp, self.pattern_cfg.low_max_kmh,
                               self.pattern_cfg.medium_max_kmh, self.pattern_cfg.blend_width_kmh)

    def pad(self, preview: Preview) -> Preview:
        """The preview held at its last row up to the horizon."""
        H = self.layout.H
        if preview.horizon >= H:
            return preview
        idx = np.minimum(np.arange(H), preview.horizon - 1)
        return Preview(v=preview.v[idx], a=preview.a[idx], force=preview.force[idx],
                       p_d=preview.p_d[idx], p_c=preview.p_c[idx], pattern=preview.pattern[idx],
                       dt=preview.dt, source=preview.source)

    def reference_stage_costs(self, preview: Preview, soc: float, grid: Literal["env", "cmd"],
                              rows: int, numpy_model: bool = True,
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """SOC increment [per mille], stage cost and feasibility on a decision grid, and the
        weights, by the reference path: :meth:`EMTModel.evaluate` and :mod:`emtmpc.objectives`
        (``numpy_model``), or the compiled model and :func:`stage_cost_grid`."""
        preview = self.pad(preview)
        m, dt = self.model, preview.dt
        w_e, t_e = (self.w_env, self.t_env) if grid == "env" else (self.w_cmd, self.t_cmd)
        if self._blend:
            w = self._weights(preview.v[:rows])
        else:
            w = self.wtable[np.asarray(preview.pattern[:rows], dtype=int)]
        if not numpy_model:
            fop = FastGrid(m, w_e, t_e)(preview.v[:rows], preview.force[:rows], preview.p_c[:rows], soc, dt)
            x, cost, feas = stage_cost_grid(
                DecisionGrid(fop.dsoc, fop.fuel_rate, fop.p_emax, fop.p_amax, fop.p_bmax,
                             fop.shortfall, fop.mask, float(fop.p_smax)),
                StageRows(np.ascontiguousarray(preview.v[:rows]),
                          np.ascontiguousarray(preview.force[:rows]),
                          np.ascontiguousarray(preview.p_c[:rows]), np.ascontiguousarray(w)),
                CostCoefs(dt, self.gamma1, self.j1max, self.cfg.shortfall_penalty_per_kw / 1e3,
                          SOC_WINDOW))
            return x, cost, feas, w
        v = preview.v[:rows, None]
        f = preview.force[:rows, None]
        pc = preview.p_c[:rows, None]
        op = m.evaluate(v, f, pc, soc, w_e[None, :], t_e[None, :], dt)
        jn = normalised(op.fuel_rate, op.dsoc, self.soc0, op.p_emax, op.p_smax, op.p_d_demand,
                        op.p_amax, op.p_bmax, pc, self.obj, self.soc0, dt)  # soc0: no gamma2
        if self.objective == "fuel":        # fuel alone: J1 without the gamma1 price
            jn = jn.copy()
            jn[..., 0] = op.fuel_rate / self.j1max
        cost = dt * (np.einsum("hdk,hk->hd", jn, w)
                     + self.cfg.shortfall_penalty_per_kw * op.shortfall / 1e3)
        feas = (op.mask & ~SOC_WINDOW) == 0
        # Decisions that leave traction undelivered enter the hull only in steps where every
        # decision does (their penalty slopes would otherwise dominate the QP's conditioning).
        full = feas & (op.shortfall <= 0.0)
        feas = np.where(np.any(full, axis=1, keepdims=True), full, feas)
        return 1000.0 * op.dsoc, cost, feas, w

    def reference(self, k: int, soc: float, preview: Preview, numpy_model: bool = True,
                  ) -> tuple[QPData, np.ndarray]:
        """The QP of step ``k`` by the reference path: ``(QPData, unscaled slopes)``."""
        L, cfg = self.layout, self.cfg
        preview = self.pad(preview)
        dsoc, cost, feas, w = self.reference_stage_costs(preview, soc, "env", L.H, numpy_model)
        slopes, u_lo, u_hi, _ = envelopes(dsoc, cost, feas, self.breaks, HULL_X_TOL, cfg.slope_cap)
        pattern_end = int(preview.pattern[min(L.H, preview.horizon) - 1])
        socs = soc + self.zrel / 1000.0
        vals = self.terminal_values(k, pattern_end, socs)
        t_slopes = convex_slopes(self.zrel, np.ascontiguousarray(vals, dtype=float))
        z_now = 1000.0 * (soc - self.soc0)
        c2 = preview.dt * w[:, 0] * self.gamma2 / self.j1max / 1e6
        s = cfg.cost_scale
        q, lo, hi = vectors(L, s * slopes, u_lo, u_hi, z_now, self.z_min, self.z_max, s * t_slopes)
        if cfg.reg_centre == "soc0":
            q[L.iz:L.iz + L.H] = 0.0
        data = QPData(s * c2, q, lo, hi)
        self.end_of_cycle(k, data)
        return data, slopes
