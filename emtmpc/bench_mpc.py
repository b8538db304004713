"""MPC latency benchmark (``emt bench mpc``): the controller's per-step latency over a whole
cycle, the same QPs re-solved by a plain cvxpy ``problem.solve()`` in the same run, and (with
``solvers``) the QP solvers compared on the QPs of whole closed-loop runs.

**Latency.** For each horizon H the MPC (``terminal``: none, the default, with no training;
``causal``, the DP shape; ``oracle``, V*; ``priced``, the shipped MPC under the fuel objective,
the DP shape with the charge-balance price, whose per-step price update is then timed too; the
predicted preview by default) runs the whole cycle in THE closed loop
(:func:`emtmpc.sim.loop.simulate`). Per step:

* ``step``: the wall time of ``controller.step`` as the loop measures it — the linearisation
  (one compiled pass: horizon grid, stage costs, hulls, terminal slopes, QP vectors, stage-0
  hull), the QP solve, and the command selection; ``step_cpu``: the same call's thread CPU time
  (what the step costs without the other processes of a shared machine preempting it);
* ``build`` and ``solve``: the linearisation and the solve alone.

Step 0 (first-call set-up: OSQP's factorisation when OSQP is the solver, numba's dispatch of
each compiled function's first call) is reported as ``setup_ms`` and excluded from the
statistics. ``calibration_us`` is a fixed small numpy workload timed just before each run (the
machine's speed at that moment, unchanged since the first benchmark so the figures stay
comparable); ``p99_over_calibration`` is the step p99 in units of it, the stable figure on a
shared VM whose speed varies by 2x. ``calibration_after_us`` is the same workload just after the
run; ``calibration_steady`` is false when the two differ by more than
``CALIBRATION_STEADY_TOL`` (the machine changed speed during the run, and its ratio is then not
comparable with other runs').

**cvxpy.** Every QP is captured and afterwards re-solved in order through the cvxpy twin
(:func:`emtmpc.control.mpc.qp.cvxpy_problem`, DPP parameters, OSQP with the configured settings,
cvxpy's warm start): ``cvxpy_step`` = ``build`` + the ``solve()`` call + the command selection,
what the controller would cost with cvxpy in its solve path.

**Solvers** (``solvers=...``): the QPs of whole closed-loop runs on ``cycle`` and
``other_cycle`` under both objectives (paper, fuel) are solved by each solver in the order the
controller met them: ``chain`` (the exact DP of :mod:`emtmpc.control.mpc.chainqp`), ``osqp``
(direct, set up once, warm-started from the previous solution shifted: the controller's OSQP
path), ``daqp`` (dense dual active set), ``piqp`` (sparse proximal interior point),
``clarabel`` (sparse interior point, default tolerances). Per solver: median, p99 and max solve
time (wall, and the thread CPU time beside it: on a shared machine the wall p99 of a fast solver
is set by the other processes' preemptions), failures, and the objective and u_0 differences
against Clarabel at tight tolerances.
"""

from __future__ import annotations

import gc
import logging
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from emtmpc.timing import gc_off

if TYPE_CHECKING:
    from emtmpc.context import StrategyContext
    from emtmpc.control.base import Command, Observation, Preview
    from emtmpc.control.mpc import MPCController
    from emtmpc.control.mpc.config import Terminal
    from emtmpc.control.mpc.controller import QPSolve
    from emtmpc.control.mpc.convexify import Objective, QPData
    from emtmpc.control.mpc.qp import QPLayout
    from emtmpc.control.mpc.qpsolve import QPOutcome
    from emtmpc.control.rule import RuleController
    from emtmpc.sim.result import SimResult

log = logging.getLogger(__name__)

#: step p99 targets in units of the calibration workload: H = 20 issue 19's (no regression from
#: its 69x: at most 100x; issue 13's was 150x), H = 50 issue 13's
TARGET_P99_OVER_CALIBRATION = {20: 100.0, 50: 300.0}
#: the calibration workload before and after a run within this fraction of each other: the
#: run's ratio to it is comparable. On these VMs the workload has two speeds, 2.6-2.9 and
#: 3.9-4.6 us, that alternate on the host's schedule (minutes), while the step's own time moves
#: by ~7 % between them (docs/mpc.md, "The calibration workload is bimodal"): a run across a
#: change is flagged, not re-timed.
CALIBRATION_STEADY_TOL = 0.25
#: the step at H = 20 at least this many times faster at p99 than through cvxpy's solve()
TARGET_CVXPY_RATIO_P99 = 10.0
SOLVERS = ("chain", "osqp", "daqp", "piqp", "clarabel")


def _rule_fallback(ctx: StrategyContext) -> RuleController:
    from emtmpc.control.rule import RuleController, load_rule_config

    return RuleController(ctx.model, load_rule_config(), source="fallback-rule")


def _stats(ms) -> dict[str, float]:
    ms = np.asarray(ms, dtype=float)
    return {"median_ms": round(float(np.median(ms)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "max_ms": round(float(ms.max()), 4), "mean_ms": round(float(ms.mean()), 4)}


def _calibration_us() -> float:
    """Median time of one fixed small numpy workload here (the machine's speed at that moment;
    on a shared VM it varies by 1.5-2x between runs, and so do the figures). Unchanged since
    the first MPC benchmark, so that ratios to it stay comparable."""
    a, b = np.eye(20), np.ones((20, 20))
    ts = []
    for _ in range(3000):
        t0 = time.perf_counter_ns()
        (a @ b).sum()
        ts.append(time.perf_counter_ns() - t0)
    return round(float(np.median(ts)) / 1e3, 3)


# ----------------------------------------------------------------------------- capture
class _Recorder:
    """Wraps a controller's QP stage: copies every QP it is given (and the solution used) and
    the thread CPU time of each controller step; the copying's own time is taken off the
    step's. The controller itself has no benchmark hooks."""

    def __init__(self, mpc: MPCController) -> None:
        self.mpc = mpc
        self.inner: QPSolve = mpc.qp
        self.qps: list[tuple[QPData, np.ndarray | None]] = []
        self.cpu_ms: list[float] = []
        self.copy_s: list[float] = []       # the copying's own wall time, taken off the step's
        self.copy_cpu_ms: list[float] = []
        self.step_copy_ms: list[float] = []
        mpc.qp = self

    def solve(self, d: QPData) -> QPOutcome:
        out = self.inner.solve(d)
        c0, t0 = time.thread_time_ns(), time.perf_counter()
        self.qps.append((d.copy(), None if out.x is None else np.array(out.x)))
        self.copy_s.append(time.perf_counter() - t0)
        self.copy_cpu_ms.append((time.thread_time_ns() - c0) / 1e6)
        return out

    # the rest of what the controller uses of its QP stage, forwarded
    @property
    def realtime(self) -> bool:
        return self.inner.realtime

    @realtime.setter
    def realtime(self, on: bool) -> None:
        self.inner.realtime = on

    @property
    def solver(self) -> str:
        return self.inner.solver

    @property
    def refactorisations(self) -> int:
        return self.inner.refactorisations


class _CpuTimed:
    """The controller seen by the loop, with the thread CPU time of each step recorded."""

    def __init__(self, mpc: MPCController, rec: _Recorder) -> None:
        self._mpc = mpc
        self._rec = rec
        self.name = mpc.name

    def reset(self, soc0: float) -> None:
        self._mpc.reset(soc0)

    def set_run_length(self, n_stages: int | None) -> None:
        self._mpc.set_run_length(n_stages)       # the priced terminal's time to go

    def step(self, obs: Observation, preview: Preview) -> Command:
        n = len(self._rec.copy_s)
        t0 = time.thread_time_ns()
        cmd = self._mpc.step(obs, preview)
        cpu = (time.thread_time_ns() - t0) / 1e6
        self._rec.cpu_ms.append(cpu - sum(self._rec.copy_cpu_ms[n:]))
        self._rec.step_copy_ms.append(1e3 * sum(self._rec.copy_s[n:]))
        return cmd

    def report(self) -> dict:
        return self._mpc.report()


class Shipped:
    """The benchmark's ``priced`` terminal: the shipped MPC (strategy ``mpc`` under the fuel
    objective: the DP shape with the charge-balance price of the MPC config), built by the
    strategy's own factory from ``setup``, its calibration prepared before any timing."""

    def __init__(self, setup: Any) -> None:
        self.setup = setup


def _closed_loop(ctx: StrategyContext, H: int, preview: str, terminal: Terminal | Shipped, objective: Objective,
                 solver: str | None = None) -> tuple[MPCController, _Recorder, SimResult]:
    """One whole-cycle closed-loop run; returns (controller, recorder, SimResult). With a
    :class:`Shipped` terminal the controller is the shipped MPC and the objective its setup's."""
    from emtmpc.calibration import setup_from_context
    from emtmpc.control.mpc import MPCController, load_mpc_config
    from emtmpc.control.rule import load_rule_config
    from emtmpc.sim.loop import run_on_context

    over: dict[str, Any] = {"horizon": int(H)} | ({"solver": solver} if solver else {})
    if isinstance(terminal, Shipped):
        from emtmpc.control import make_controller

        built = make_controller("mpc", terminal.setup, {"overrides": over, "name": f"mpc-H{H}"})
        if not isinstance(built, MPCController):
            raise TypeError(f"strategy mpc built a {type(built).__name__}")
        mpc = built
        objective = terminal.setup.objective
    else:
        setup = setup_from_context(ctx, load_rule_config(), objective=objective)
        mpc = MPCController(setup, load_mpc_config(**over), terminal, name=f"mpc-H{H}",
                            objective=objective, fallback=_rule_fallback(ctx))
    rec = _Recorder(mpc)
    gc.collect()
    with gc_off():
        res = run_on_context(ctx, _CpuTimed(mpc, rec), preview=preview, horizon=int(H), objective=objective)
    return mpc, rec, res


def terminal_for(ctx: StrategyContext, kind: str,
                 progress: Callable[[str], None] | None = None) -> Terminal | Shipped:
    """The terminal cost of the benchmark runs (built before any timing). ``priced``: the
    shipped MPC's (:class:`Shipped`), whose calibration — the shape's DPs and the price's tuning
    on the shipped cycles that do not overlap ``ctx``'s, from the calibration cache when there
    — is prepared here."""
    if kind == "priced":
        from emtmpc.sim.build import build_setup
        from emtmpc.sim.spec import RunSpec

        if progress:
            progress("calibration of the shipped MPC (fuel objective: the DP shape and the price's tuning)")
        spec = RunSpec(cycle=ctx.cycle.name, strategy="mpc", objective="fuel")
        return Shipped(build_setup(spec, ctx, oracle=False))
    if kind == "none":
        from emtmpc.control.mpc import ZeroTerminal

        return ZeroTerminal()
    if kind == "oracle":
        from emtmpc.calibration.dp import solve_dp
        from emtmpc.control.mpc import OracleTerminal

        return OracleTerminal(solve_dp(ctx)[0])
    from emtmpc.calibration.costtogo import causal_terminal_for

    return causal_terminal_for(ctx, test_stages=ctx.stages, progress=progress)


# ----------------------------------------------------------------------------- cvxpy
def _objective(layout: Any, d: Any, x: Any, p_diagonal: Any) -> float:
    pd = p_diagonal(layout, d.c2)
    return 0.5 * float(pd @ (x * x)) + float(d.q @ x)


def _cvxpy_resolve(layout, captured, osqp_settings: dict) -> tuple[np.ndarray, dict]:
    """Re-solve every captured QP through cvxpy; per-solve wall times [ms] and the agreement
    with the controller's solutions."""
    import warnings

    import cvxpy as cp

    from emtmpc.control.mpc.qp import cvxpy_problem, p_diagonal, set_cvxpy_params

    prob, params, x = cvxpy_problem(layout)
    settings = {k: v for k, v in osqp_settings.items() if k not in ("time_limit", "verbose")}
    settings["polish"] = settings.pop("polishing", False)
    ts = np.empty(len(captured))
    du, dobj = [], []
    for i, (d, x_used) in enumerate(captured):
        t0 = time.perf_counter()
        set_cvxpy_params(params, layout, d.c2, d.q, d.l, d.u)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # "solution may be inaccurate": counted below
            prob.solve(solver=cp.OSQP, warm_start=True, **settings)
        ts[i] = (time.perf_counter() - t0) * 1e3
        if x_used is not None and prob.status == cp.OPTIMAL and x.value is not None:
            du.append(abs(float(x.value[layout.iu]) - float(x_used[layout.iu])))
            f_cvx = _objective(layout, d, x.value, p_diagonal)
            f_used = _objective(layout, d, x_used, p_diagonal)
            dobj.append(abs(f_cvx - f_used) / (1.0 + abs(f_used)))
    du_a, do_a = np.asarray(du), np.asarray(dobj)
    agree = {"steps_both_solved": int(du_a.size),
             "u0_diff_permille_median": float(np.median(du_a)) if du_a.size else None,
             "u0_diff_permille_max": float(du_a.max()) if du_a.size else None,
             "objective_rel_diff_median": float(np.median(do_a)) if do_a.size else None,
             "objective_rel_diff_max": float(do_a.max()) if do_a.size else None}
    return ts, agree


# ----------------------------------------------------------------------------- solvers
class _QPMatrices:
    """The QP of a layout in the forms the solvers take: sparse A with l, u (OSQP), the rows
    split into equalities and inequalities (Clarabel, PIQP), dense (DAQP)."""

    def __init__(self, L: QPLayout) -> None:
        from emtmpc.control.mpc.qp import build_matrices, row_groups

        self.L = L
        self.A = build_matrices(L).tocsc()
        g = row_groups(L)
        self.eq = g["eq"]
        self.ineq_lo = np.concatenate([g["ge"], g["box"], g["nonneg"]])   # rows with a finite l
        self.ineq_hi = np.concatenate([g["le"], g["box"]])                 # rows with a finite u
        Acsr = self.A.tocsr()
        self.A_eq = Acsr[self.eq].tocsc()
        self.G = sp.vstack([-Acsr[self.ineq_lo], Acsr[self.ineq_hi]]).tocsc()   # G x <= h
        self.A_dense = self.A.toarray()

    def h(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        return np.concatenate([-lo[self.ineq_lo], hi[self.ineq_hi]])


def _solver_fns(L, M: _QPMatrices, osqp_settings: dict) -> dict[str, Callable]:
    """name -> solve(c2, q, lo, hi) -> (x or None, ok), each with its state set up once."""
    from emtmpc.control.mpc.chainqp import ChainQP
    from emtmpc.control.mpc.qp import OSQPProblem, p_diagonal, shift_solution

    fns: dict[str, Callable] = {}
    chain = ChainQP(L)

    def f_chain(c2, q, lo, hi):
        r = chain.solve(c2, q, lo, hi)
        return (np.array(r.x) if r.ok else None), r.ok

    fns["chain"] = f_chain

    osqp_state = {"p": OSQPProblem(L, {k: v for k, v in osqp_settings.items() if k != "time_limit"})}

    def f_osqp(c2, q, lo, hi):
        import osqp

        p = osqp_state["p"]
        res = p.solve(c2, q, lo, hi)
        st = res.info.status_val
        ok = st == osqp.SolverStatus.OSQP_SOLVED or (
            st in (osqp.SolverStatus.OSQP_SOLVED_INACCURATE, osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
            and res.info.prim_res < 1e-2)
        if ok:
            p.warm_start(*shift_solution(L, res.x, res.y))
        else:
            p.reset_state()
        return (np.array(res.x) if ok else None), ok

    fns["osqp"] = f_osqp

    def f_daqp(c2, q, lo, hi):
        import daqp

        H = np.diag(p_diagonal(L, c2))
        # DAQP takes dense rows; equalities as sense 5; infinite bounds as +-1e30
        bu = np.where(np.isfinite(hi), hi, 1e30)
        bl = np.where(np.isfinite(lo), lo, -1e30)
        sense = np.where(lo == hi, 5, 0).astype(np.int32)
        x, _, flag, _ = daqp.solve(H, q, M.A_dense, bu, bl, sense)
        ok = flag == 1 and np.all(np.isfinite(x))
        return (np.asarray(x) if ok else None), ok

    fns["daqp"] = f_daqp

    def f_piqp(c2, q, lo, hi):
        import piqp

        s = piqp.SparseSolver()
        s.settings.verbose = False
        s.setup(sp.diags(p_diagonal(L, c2), format="csc"), q, M.A_eq, lo[M.eq], M.G, None, M.h(lo, hi))
        st = s.solve()
        ok = st == piqp.PIQP_SOLVED
        return (np.array(s.result.x) if ok else None), ok

    fns["piqp"] = f_piqp

    def f_clarabel(c2, q, lo, hi, tight=False):
        import clarabel

        st = clarabel.DefaultSettings()
        st.verbose = False
        if tight:
            st.tol_gap_abs, st.tol_gap_rel, st.tol_feas, st.tol_ktratio = 1e-10, 1e-12, 1e-11, 1e-10
            st.max_iter = 400
        Aall = sp.vstack([M.A_eq, M.G]).tocsc()
        b = np.concatenate([lo[M.eq], M.h(lo, hi)])
        cones = [clarabel.ZeroConeT(M.eq.size), clarabel.NonnegativeConeT(M.G.shape[0])]
        sol = clarabel.DefaultSolver(sp.diags(p_diagonal(L, c2), format="csc"), q, Aall, b, cones, st).solve()
        ok = str(sol.status) == "Solved"
        return (np.array(sol.x) if ok else None), ok

    fns["clarabel"] = f_clarabel
    fns["_reference"] = lambda c2, q, lo, hi: f_clarabel(c2, q, lo, hi, tight=True)
    return fns


def compare_solvers(qp_sets: Sequence[tuple[str, object, list]], solvers: Sequence[str], osqp_settings: dict,
                    progress: Callable[[str], None] | None = None) -> dict:
    """Solve every captured QP of every set (label, layout, [(QPData, x), ...]) with each solver
    in order; per solver the figures of the module docstring."""
    from emtmpc.control.mpc.qp import p_diagonal

    out: dict[str, dict] = {}
    per: dict[str, dict[str, list]] = {s: {"ms": [], "cpu": [], "setup": [], "du": [], "dobj": [], "fail": []}
                                       for s in solvers}
    L: Any
    for label, L, captured in qp_sets:
        M = _QPMatrices(L)
        fns = _solver_fns(L, M, osqp_settings)
        if progress:
            progress(f"solvers: tight Clarabel reference on {label} ({len(captured)} QPs)")
        refs = [fns["_reference"](d.c2, d.q, d.l, d.u)[0] for d, _ in captured]
        for s in solvers:
            if progress:
                progress(f"solvers: {s} on {label}")
            fn = fns[s]
            rec = per[s]
            with gc_off():
                for i, ((d, _), xr) in enumerate(zip(captured, refs)):
                    c0 = time.thread_time_ns()
                    t0 = time.perf_counter()
                    x, ok = fn(d.c2, d.q, d.l, d.u)
                    ms = (time.perf_counter() - t0) * 1e3
                    # the first solve of a set is the set-up (OSQP's factorisation, a compiled
                    # function's first call), reported apart like the controller's step 0
                    rec["setup" if i == 0 else "ms"].append(ms)
                    if i > 0:
                        rec["cpu"].append((time.thread_time_ns() - c0) / 1e6)
                    if not ok or x is None:
                        rec["fail"].append(label)
                        continue
                    if xr is None:
                        continue
                    fx = _objective(L, d, x, p_diagonal)
                    fr = _objective(L, d, xr, p_diagonal)
                    rec["dobj"].append((fx - fr) / (1.0 + abs(fr)))
                    rec["du"].append(abs(float(x[L.iu]) - float(xr[L.iu])))
    for s in solvers:
        r = per[s]
        du, do = np.asarray(r["du"]), np.asarray(r["dobj"])
        out[s] = {"solves": len(r["ms"]) + len(r["setup"]), **_stats(r["ms"]),
                  "cpu_median_ms": round(float(np.median(r["cpu"])), 4),
                  "cpu_p99_ms": round(float(np.percentile(r["cpu"], 99)), 4),
                  "setup_ms_max": round(float(max(r["setup"])), 3), "failures": len(r["fail"]),
                  "objective_rel_diff_max": float(np.max(np.abs(do))) if do.size else None,
                  "objective_rel_diff_median": float(np.median(np.abs(do))) if do.size else None,
                  "objective_above_reference_max": float(do.max()) if do.size else None,
                  "u0_diff_permille_max": float(du.max()) if du.size else None,
                  "u0_diff_permille_median": float(np.median(du)) if du.size else None}
    ok = [s for s in solvers if out[s]["failures"] == 0]
    best = min(ok, key=lambda s: out[s]["p99_ms"]) if ok else None
    return {"sets": [f"{label} ({len(c)} QPs)" for label, _, c in qp_sets], "reference": "clarabel, "
            "gap 1e-10 abs / 1e-12 rel, feasibility 1e-11", "solvers": out,
            "best_p99_never_failing": best}


# ----------------------------------------------------------------------------- plots
def plot_latency(runs: list[dict], step_ms: dict[int, np.ndarray], cpu_ms: dict[int, np.ndarray],
                 path: Path) -> Path:
    """Histogram and CDF of the step latency per horizon (one PNG); the CDF also of the steps'
    CPU time (dashed: the step without the other processes' preemptions)."""
    from matplotlib.figure import Figure

    from emtmpc.plots import _save

    fig = Figure(figsize=(10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    for r in runs:
        H = r["horizon"]
        ms = np.sort(step_ms[H])
        ax1.hist(ms, bins=60, histtype="step", label=f"H = {H}")
        ax2.plot(ms, np.arange(1, ms.size + 1) / ms.size, label=f"H = {H}")
        color = ax2.lines[-1].get_color()
        cpu = np.sort(cpu_ms[H])
        ax2.plot(cpu, np.arange(1, cpu.size + 1) / cpu.size, ls="--", lw=0.9, color=color,
                 label=f"H = {H}, CPU time")
        ax2.axvline(r["step"]["p99_ms"], ls=":", lw=0.8, color=color)
    ax1.set_xlabel("step latency [ms]")
    ax1.set_ylabel("steps")
    ax1.set_yscale("log")
    ax2.set_xlabel("step latency [ms]")
    ax2.set_ylabel("fraction of steps")
    ax2.set_xscale("log")
    ax2.grid(True, which="both", alpha=0.3)
    for ax in (ax1, ax2):
        ax.legend()
    fig.suptitle(f"MPC step latency (wall, steps 1..N-1; dotted: wall p99), calibration "
                 f"{runs[0]['calibration_us']:.2f} us, load {os.getloadavg()[0]:.1f}")
    fig.tight_layout()
    return _save(fig, path)


# ----------------------------------------------------------------------------- the benchmark
def bench_mpc(cycle: str = "reference", horizons: Sequence[int] = (20, 50), preview: str = "predicted",
              terminal: str = "causal", repeats: int = 1, solvers: Sequence[str] = (),
              other_cycle: str = "us06_tracked", plot: Path | None = None,
              progress: Callable[[str], None] | None = None) -> dict:
    """Per horizon, ``repeats`` identical closed-loop runs (the controller is deterministic; only
    the timing varies); the run with the median step p99 is reported in full, every run's
    median and p99 beside it. ``progress(message)`` is called at every stage."""
    from emtmpc.context import make_context
    from emtmpc.control.mpc import load_mpc_config

    note = progress or (lambda msg: None)
    ctx = make_context(cycle)
    note(f"terminal cost ({terminal}) for {cycle}")
    term = terminal_for(ctx, terminal, progress=progress)
    cfg = load_mpc_config()
    step_ms: dict[int, np.ndarray] = {}
    cpu_ms: dict[int, np.ndarray] = {}

    def one(H: int, rep: int) -> dict:
        note(f"H={H}: closed-loop run {rep + 1}/{repeats} on {cycle} ({ctx.n} steps)")
        calibration = _calibration_us()      # the machine's speed just before this run
        mpc, rec, res = _closed_loop(ctx, H, preview, term, "paper")
        after = _calibration_us()            # ... and just after it: a mode change shows here
        steady = abs(after / calibration - 1.0) <= CALIBRATION_STEADY_TOL
        if not steady:
            log.warning("H=%d run %d: the calibration workload took %.2f us before the run and %.2f us "
                        "after it; this run's ratio to it is not comparable", H, rep + 1, calibration, after)
        # the loop's wall time of each step, less the benchmark's own copying of the QP
        wall = res.trace.step_time_s * 1e3 - np.asarray(rec.step_copy_ms)
        cpu = np.asarray(rec.cpu_ms)
        build_ms = np.asarray(mpc.stats.build_ms)
        solve_ms = np.asarray(mpc.stats.solve_ms)
        command_ms = wall - build_ms - solve_ms     # decision selection + bookkeeping
        note(f"H={H}: re-solving {len(rec.qps)} QPs through cvxpy")
        with gc_off():
            cvx_ms, agree = _cvxpy_resolve(mpc.layout, rec.qps, mpc.cfg.osqp.model_dump())
        cvx_step = build_ms + cvx_ms + command_ms
        s_step, s_cvx = _stats(wall[1:]), _stats(cvx_step[1:])
        target = TARGET_P99_OVER_CALIBRATION.get(int(H))
        ratio = s_step["p99_ms"] * 1e3 / calibration
        return {
            "horizon": int(H), "solver": mpc.qp.solver, "calibration_us": calibration,
            "calibration_after_us": after, "calibration_steady": bool(steady),
            "steps": int(wall.size), "n_variables": mpc.layout.n,
            "step": s_step, "p99_over_calibration": round(ratio, 1),
            "target_p99_over_calibration": target,
            "target_met": None if target is None else bool(ratio <= target),
            "step_cpu": _stats(cpu[1:]),
            "p99_cpu_over_calibration": round(float(np.percentile(cpu[1:], 99)) * 1e3 / calibration, 1),
            "build": _stats(build_ms[1:]), "solve": _stats(solve_ms[1:]),
            "setup_ms": round(float(wall[0]), 3),
            "iterations": {"median": float(np.median(mpc.stats.iterations)),
                           "max": int(np.max(mpc.stats.iterations))},
            "failures": dict(mpc.stats.failures), "fallbacks": dict(mpc.stats.fallbacks),
            "cvxpy_solve": _stats(cvx_ms[1:]), "cvxpy_step": s_cvx,
            "cvxpy_first_solve_ms": round(float(cvx_ms[0]), 3), "cvxpy_vs_controller": agree,
            "ratio_cvxpy_over_direct_median": round(s_cvx["median_ms"] / s_step["median_ms"], 2),
            "ratio_cvxpy_over_direct_p99": round(s_cvx["p99_ms"] / s_step["p99_ms"], 2),
            "fuel_equiv_g": res.metrics.get("fuel_equiv_g"), "cost_v": res.metrics.get("cost_v"),
            "_wall": wall[1:], "_cpu": cpu[1:],
        }

    runs = []
    for H in horizons:
        reps = [one(int(H), r) for r in range(max(1, int(repeats)))]
        order = np.argsort([r["step"]["p99_ms"] for r in reps])
        chosen = dict(reps[int(order[len(order) // 2])])
        step_ms[int(H)] = chosen.pop("_wall")
        cpu_ms[int(H)] = chosen.pop("_cpu")
        chosen["repeats"] = [{"step_median_ms": r["step"]["median_ms"], "step_p99_ms": r["step"]["p99_ms"],
                              "step_max_ms": r["step"]["max_ms"], "p99_over_calibration": r["p99_over_calibration"],
                              "calibration_us": r["calibration_us"],
                              "calibration_after_us": r["calibration_after_us"]} for r in reps]
        runs.append(chosen)
        log.info("H=%d: step median %.3f ms p99 %.3f ms (%.0fx calibration)", H,
                 chosen["step"]["median_ms"], chosen["step"]["p99_ms"], chosen["p99_over_calibration"])
    h20 = next((r for r in runs if r["horizon"] == 20), None)
    doc: dict[str, Any] = {"benchmark": "mpc", "cycle": cycle, "preview": preview, "terminal": terminal,
           "solver": cfg.solver, "targets": {"p99_over_calibration": TARGET_P99_OVER_CALIBRATION,
                                             "cvxpy_ratio_p99_h20": TARGET_CVXPY_RATIO_P99},
           "target_met": None if h20 is None else bool(
               h20["target_met"] and h20["ratio_cvxpy_over_direct_p99"] >= TARGET_CVXPY_RATIO_P99
               and all(r["target_met"] is not False for r in runs)),
           "repeats": int(repeats), "runs": runs}
    if plot is not None:
        doc["plot"] = str(plot_latency(runs, step_ms, cpu_ms, Path(plot)))
        note(f"wrote {doc['plot']}")
    if solvers:
        sets = []
        for cyc in dict.fromkeys((cycle, other_cycle)):
            c = ctx if cyc == cycle else make_context(cyc)
            t = term if cyc == cycle else terminal_for(c, terminal, progress=progress)
            objective: Objective
            # the shipped MPC runs under the fuel objective only (its price is the fuel objective's)
            objectives: tuple[Objective, ...] = ("fuel",) if isinstance(t, Shipped) else ("paper", "fuel")
            for objective in objectives:
                note(f"solvers: capturing the QPs of {cyc} ({objective}, H=20)")
                mpc, rec, _ = _closed_loop(c, 20, preview, t, objective)
                sets.append((f"{cyc}/{objective}", mpc.layout, rec.qps))
        doc["solver_comparison"] = compare_solvers(sets, list(solvers), cfg.osqp.model_dump(), note)
    doc.update({"python": platform.python_version(), "cpus": os.cpu_count(),
                "loadavg_1min": round(os.getloadavg()[0], 2)})
    return doc
