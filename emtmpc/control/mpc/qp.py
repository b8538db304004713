"""The MPC's quadratic programme: built once, only vectors change between steps.

Variables (scaled: SOC in per-mille, i.e. ``z = 1000 (SOC - SOC_0)`` and ``u = 1000 dSOC``),
for a horizon of H steps, M stage-cost segments and MT terminal segments::

    x = [ u (H) | s (H*M) | z (H) | sl_lo (H) | sl_hi (H) | t (MT) ]

* stage cost: convex piecewise linear in ``u_j`` with FIXED breakpoints ``b_0 + m*Delta`` and
  segment fills ``s_jm in [0, 1]`` (``u_j = b_0 + sum_m Delta s_jm``); the segment slopes (from
  :mod:`emtmpc.control.mpc.envelope`) are nondecreasing, so the LP fills segments in order and only
  ``q`` carries them;
* SOC dynamics ``z_1 = z_0 + u_0``, ``z_{j+1} = z_j + u_j`` (the battery's eq 11 is in the
  envelope: ``u_j`` is the SOC increment itself, so the dynamics are exact and fixed);
* the gamma2 term of J1 exactly: ``c2_j z_j^2`` on the diagonal of P;
* the strict-convexity weight on the SOC states centred at the step's own SOC:
  ``reg (z_j - z_now)^2 / 2``, i.e. ``reg`` on P's diagonal and ``-reg z_now`` in ``q``
  (centred at ``z = 0``, i.e. SOC_0, it pulled every plan towards SOC_0 by ``reg`` per
  per-mille of SOC_0 deviation and per step: docs/mpc.md, "Where the oracle's loss went");
* soft SOC bounds ``z_min - sl_lo <= z_j <= z_max + sl_hi`` with linear + small quadratic
  penalty on the slacks (a hard bound could make the QP infeasible; with slacks every
  ``u`` inside its bounds is feasible, so it never is);
* terminal cost on ``z_H``: convex piecewise linear with breakpoints around the current SOC
  (``z_H = z_T0 + sum_m DeltaT t_m``), slopes from the DP value function.

A, the sparsity of P and the breakpoints are fixed; per step only q, l, u change (and P's
values when the gamma2 weights change with the driving pattern, which triggers one
refactorisation). :class:`OSQPProblem` updates OSQP's vectors directly and warm-starts;
:func:`cvxpy_problem` builds the same QP with cvxpy ``Parameter``s (DPP) for the independent
solves and the plain-cvxpy benchmark.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

if TYPE_CHECKING:
    import cvxpy as cp

log = logging.getLogger(__name__)

INF = np.inf


@dataclass(frozen=True)
class QPLayout:
    H: int
    M: int
    MT: int
    b0: float          # first stage-cost breakpoint (per-mille)
    delta: float       # stage-cost segment width (per-mille)
    w_t: float         # terminal half-window (per-mille)
    reg: float = 1e-4  # small quadratic regularisation of s, t (strict convexity)
    reg_u: float = 1e-4  # quadratic weight on the SOC increment u (tie-breaking, see docs/mpc.md)
    slack_lin: float = 1e3
    slack_quad: float = 1.0

    @property
    def delta_t(self) -> float:
        return 2.0 * self.w_t / self.MT

    # variable offsets
    @property
    def iu(self) -> int: return 0
    @property
    def i_s(self) -> int: return self.H
    @property
    def iz(self) -> int: return self.H + self.H * self.M
    @property
    def ilo(self) -> int: return self.iz + self.H
    @property
    def ihi(self) -> int: return self.ilo + self.H
    @property
    def it(self) -> int: return self.ihi + self.H
    @property
    def n(self) -> int: return self.it + self.MT

    def breakpoints(self) -> np.ndarray:
        return self.b0 + self.delta * np.arange(self.M + 1)


def build_matrices(L: QPLayout) -> sp.csc_matrix:
    """Constant A (CSC) and the sparsity pattern of P (upper-triangular diagonal)."""
    H, M, MT = L.H, L.M, L.MT
    rows, cols, vals = [], [], []
    r = 0

    def add(row: int, col: int, val: float) -> None:
        rows.append(row)
        cols.append(col)
        vals.append(val)

    # E1: u_j - sum_m delta s_jm = b0
    for j in range(H):
        add(r, L.iu + j, 1.0)
        for m in range(M):
            add(r, L.i_s + j * M + m, -L.delta)
        r += 1
    # Dynamics: z_0 - u_0 = z_now ; z_j - z_{j-1} - u_j = 0
    for j in range(H):
        add(r, L.iz + j, 1.0)
        if j > 0:
            add(r, L.iz + j - 1, -1.0)
        add(r, L.iu + j, -1.0)
        r += 1
    # Soft bounds: z_j + lo_j >= zmin ; z_j - hi_j <= zmax
    for j in range(H):
        add(r, L.iz + j, 1.0)
        add(r, L.ilo + j, 1.0)
        r += 1
    for j in range(H):
        add(r, L.iz + j, 1.0)
        add(r, L.ihi + j, -1.0)
        r += 1
    # Terminal: z_{H-1} - sum_m deltaT t_m = zT0
    add(r, L.iz + H - 1, 1.0)
    for m in range(MT):
        add(r, L.it + m, -L.delta_t)
    r += 1
    # Variable bounds (identity rows): u, s, lo, hi, t
    for idx in list(range(L.iu, L.iu + H)) + list(range(L.i_s, L.i_s + H * M)) \
            + list(range(L.ilo, L.it + MT)):
        add(r, idx, 1.0)
        r += 1
    A = sp.csc_matrix((vals, (rows, cols)), shape=(r, L.n))
    return A


def p_diagonal(L: QPLayout, c2: np.ndarray) -> np.ndarray:
    """Diagonal of P: reg on u, s, t; 2*c2_j on z_j; slack_quad on the slacks."""
    d = np.full(L.n, L.reg)
    d[L.iu:L.iu + L.H] = L.reg_u
    d[L.iz:L.iz + L.H] = 2.0 * np.asarray(c2, dtype=float) + L.reg
    d[L.ilo:L.it] = L.slack_quad
    return d


def vectors(L: QPLayout, slopes: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray, z_now: float,
            z_min: float, z_max: float, t_slopes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, l, u of the QP for one step. ``slopes`` (H, M), ``t_slopes`` (MT,)."""
    H, M, MT = L.H, L.M, L.MT
    q = np.zeros(L.n)
    q[L.i_s:L.i_s + H * M] = (np.asarray(slopes) * L.delta).ravel()
    q[L.ilo:L.it] = L.slack_lin
    q[L.it:L.it + MT] = np.asarray(t_slopes) * L.delta_t
    q[L.iz:L.iz + H] = -L.reg * z_now       # reg (z_j - z_now)^2 / 2: no pull towards SOC_0
    zt0 = z_now - L.w_t
    lo = np.concatenate([np.full(H, L.b0), [z_now], np.zeros(H - 1), np.full(H, z_min),
                         np.full(H, -INF), [zt0], u_lo, np.zeros(H * M), np.zeros(2 * H), np.zeros(MT)])
    hi = np.concatenate([np.full(H, L.b0), [z_now], np.zeros(H - 1), np.full(H, INF),
                         np.full(H, z_max), [zt0], u_hi, np.ones(H * M), np.full(2 * H, INF), np.ones(MT)])
    return q, lo, hi


class OSQPProblem:
    """OSQP set up once; each solve updates q, l, u (and P only when it changed).

    The set-up is deferred to the first solve so that OSQP's Ruiz scaling (including the cost
    scaling) is computed from representative data: scaling computed from a zero q leaves the
    real q (slopes up to ~1e2) badly scaled and ADMM stalls (measured: 1/3 of the reference
    cycle's QPs hit max_iter that way, none with the deferred set-up).
    """

    def __init__(self, L: QPLayout, settings: dict) -> None:
        self.L = L
        self.A = build_matrices(L)
        self.settings = dict(settings)
        self._pdiag: np.ndarray | None = None
        self.solver: Any = None
        self.refactorisations = 0

    def _setup(self, d: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        import osqp

        self.solver = osqp.OSQP()
        self.solver.setup(P=sp.diags(d, format="csc"), q=q, A=self.A, l=lo, u=hi, **self.settings)
        self._pdiag = d

    def solve(self, c2: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> SimpleNamespace:
        """One solve; OSQP's result (a SimpleNamespace: x, y, info)."""
        d = p_diagonal(self.L, c2)
        if self.solver is None:
            self._setup(d, q, lo, hi)
        else:
            if self._pdiag is None or not np.array_equal(d, self._pdiag):
                self.solver.update(Px=d)       # diagonal P: data order = diagonal order
                self._pdiag = d
                self.refactorisations += 1
            self.solver.update(q=q, l=lo, u=hi)
        return self.solver.solve(raise_error=False)

    def reset_state(self) -> None:
        """After a failed solve: cold-start the next one (zero iterates, initial rho), so one
        bad problem cannot poison the following ones through the warm start or an adapted rho."""
        if self.solver is None:
            return
        self.solver.warm_start(x=np.zeros(self.L.n), y=np.zeros(self.A.shape[0]))
        self.solver.update_settings(rho=self.settings.get("rho", 0.1))

    def warm_start(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        if self.solver is None:
            return
        if y is None:
            self.solver.warm_start(x=x)
        else:
            self.solver.warm_start(x=x, y=y)


def row_groups(L: QPLayout) -> dict[str, np.ndarray]:
    """Row indices of A by kind: equalities, one-sided (>= / <=) and two-sided bounds."""
    H, M = L.H, L.M
    r = np.arange(build_matrices(L).shape[0])
    eq = np.concatenate([r[:2 * H], [4 * H]])
    ge = r[2 * H:3 * H]
    le = r[3 * H:4 * H]
    b0 = 4 * H + 1
    box = np.concatenate([r[b0:b0 + H + H * M], r[b0 + H + H * M + 2 * H:]])   # u, s, t
    nonneg = r[b0 + H + H * M:b0 + H + H * M + 2 * H]                            # slacks
    return {"eq": eq, "ge": ge, "le": le, "box": box, "nonneg": nonneg}


def cvxpy_problem(L: QPLayout) -> tuple[cp.Problem, dict[str, cp.Parameter], cp.Variable]:
    """The same QP in cvxpy with Parameters (DPP): (problem, params, x).

    Rows are grouped by kind so that no infinite bound appears (interior-point solvers such as
    Clarabel lose accuracy with huge finite stand-ins).
    """
    import cvxpy as cp

    A = build_matrices(L).tocsr()
    g = row_groups(L)
    x = cp.Variable(L.n)
    params = {"pd": cp.Parameter(L.n, nonneg=True), "q": cp.Parameter(L.n),
              "b_eq": cp.Parameter(g["eq"].size), "b_ge": cp.Parameter(g["ge"].size),
              "b_le": cp.Parameter(g["le"].size), "box_lo": cp.Parameter(g["box"].size),
              "box_hi": cp.Parameter(g["box"].size)}
    obj = 0.5 * cp.sum(cp.multiply(params["pd"], cp.square(x))) + params["q"] @ x
    cons = [A[g["eq"]] @ x == params["b_eq"], A[g["ge"]] @ x >= params["b_ge"],
            A[g["le"]] @ x <= params["b_le"], A[g["box"]] @ x >= params["box_lo"],
            A[g["box"]] @ x <= params["box_hi"], A[g["nonneg"]] @ x >= 0]
    return cp.Problem(cp.Minimize(obj), cons), params, x


def set_cvxpy_params(params: dict[str, cp.Parameter], L: QPLayout, c2: np.ndarray, q: np.ndarray,
                     lo: np.ndarray, hi: np.ndarray) -> None:
    g = row_groups(L)
    params["pd"].value = p_diagonal(L, c2)
    params["q"].value = q
    params["b_eq"].value = lo[g["eq"]]
    params["b_ge"].value = lo[g["ge"]]
    params["b_le"].value = hi[g["le"]]
    params["box_lo"].value = lo[g["box"]]
    params["box_hi"].value = hi[g["box"]]


def shift_solution(L: QPLayout, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Primal/dual warm start for the next step: every per-step block moved one step earlier
    (the last step repeated); the terminal block kept."""
    xs = np.array(x, copy=True)
    for start, width in ((L.iu, 1), (L.i_s, L.M), (L.iz, 1), (L.ilo, 1), (L.ihi, 1)):
        blk = xs[start:start + L.H * width].reshape(L.H, width)
        blk[:-1] = blk[1:].copy()
    ys = np.array(y, copy=True)
    H = L.H
    row = 0
    for _ in range(4):                  # E1, dynamics, soft lo, soft hi rows
        blk = ys[row:row + H]
        blk[:-1] = blk[1:].copy()
        row += H
    return xs, ys
