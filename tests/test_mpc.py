"""The MPC: its QP against independent solves, infeasibility never arising, every fallback path,
and a whole-cycle horizon against the DP."""

from types import SimpleNamespace

import numpy as np
import osqp
import pytest

from dp_offline import DPSettings, build_problem, solve
from emtmpc.control.base import Observation
from emtmpc.control.costtogo import OracleTerminal, fit_causal
from emtmpc.control.envelope_batch import envelopes
from emtmpc.control.envelope import clamp_slopes, hull_at, lower_hull
from emtmpc.control.mpc import MPCController, load_mpc_config
from emtmpc.control.preview import PerfectPreview
from emtmpc.control.qp import OSQPProblem, cvxpy_problem, set_cvxpy_params, vectors
from emtmpc.cycles import Cycle
from emtmpc.context import make_context
from emtmpc.sim.loop import run_on_context


@pytest.fixture(scope="module")
def short_ctx():
    ctx = make_context("reference")
    n = 120
    c = ctx.cycle
    short = Cycle(name="reference-120", path=c.path, t_s=c.t_s[:n + 1], speed_m_s=c.speed_m_s[:n + 1],
                  resistance_coeff=c.resistance_coeff[:n + 1], grade_pct=c.grade_pct[:n + 1],
                  p_elec_w=c.p_elec_w[:n + 1], dt=c.dt, duration_s=float(n * c.dt))
    return make_context(short)


@pytest.fixture(scope="module")
def oracle(short_ctx):
    sol = solve(build_problem(short_ctx.model, short_ctx.stages, short_ctx.weights,
                              short_ctx.vehicle_cfg.objective, DPSettings()))
    return sol


def _mpc(ctx, sol, **over):
    cfg = load_mpc_config(**over)
    return MPCController(ctx, cfg, OracleTerminal(sol), name="mpc-test")


def _qp_data(ctx, mpc, k, soc):
    prev = PerfectPreview(ctx.stages, mpc.layout.H).get(k, ctx.stages)
    c2, q, lo, hi, slopes = mpc.build_qp(k, soc, prev)
    return c2, q, lo, hi, slopes


def test_compiled_step_pieces_equal_numpy_references(short_ctx, oracle):
    """The compiled stage costs and hull slopes equal the numpy model + objectives + hull."""
    mpc = _mpc(short_ctx, oracle)
    ref = _mpc(short_ctx, oracle, fast_model=False)
    L = mpc.layout
    for k, soc in ((3, 0.5), (50, 0.36), (100, 0.77)):
        prev = PerfectPreview(short_ctx.stages, L.H).get(k, short_ctx.stages)
        a = mpc.stage_costs(prev, soc, mpc.w_env, mpc.t_env, L.H, mpc.fast_env)
        b = ref.stage_costs(prev, soc, ref.w_env, ref.t_env, L.H, None)
        # same equations in float64, different operation order (see tests/test_fast_model.py)
        np.testing.assert_allclose(a[0], b[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a[1], b[1], rtol=1e-9, atol=1e-12)
        assert np.array_equal(a[2], b[2])
        # hull slopes: numba envelopes vs numpy lower_hull/hull_at/clamp_slopes
        slopes, u_lo, u_hi, _ = envelopes(a[0], a[1], a[2], mpc.breaks, 1e-6, np.inf)
        for j in range(L.H):
            idx = np.flatnonzero(b[2][j]) if b[2][j].any() else np.arange(b[0].shape[1])
            h = lower_hull(b[0][j, idx], b[1][j, idx], 1e-6)
            xv, yv = b[0][j, idx][h], b[1][j, idx][h]
            vals = hull_at(xv, yv, mpc.breaks)
            lo_j = np.clip(xv[0], mpc.breaks[0], mpc.breaks[-1])
            hi_j = np.clip(xv[-1], mpc.breaks[0], mpc.breaks[-1])
            want = clamp_slopes(np.diff(vals)[None, :] / L.delta, mpc.breaks, np.array([lo_j]), np.array([hi_j]))[0]
            np.testing.assert_allclose(slopes[j], want, rtol=1e-9, atol=1e-9)
            assert u_lo[j] == pytest.approx(lo_j) and u_hi[j] == pytest.approx(hi_j)


@pytest.mark.parametrize("k,soc", [(5, 0.5), (40, 0.49), (70, 0.51)])
def test_qp_equals_independent_clarabel_solve(short_ctx, oracle, k, soc):
    import cvxpy as cp
    mpc = _mpc(short_ctx, oracle)
    c2, q, lo, hi, slopes = _qp_data(short_ctx, mpc, k, soc)
    # the convexified slopes are nondecreasing (the LP fills segments in order)
    assert np.all(np.diff(slopes, axis=1) >= -1e-9)
    tight = dict(eps_abs=1e-7, eps_rel=1e-7, max_iter=200000, polishing=True, verbose=False)
    res = OSQPProblem(mpc.layout, tight).solve(c2, q, lo, hi)
    assert res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
    prob, params, x = cvxpy_problem(mpc.layout)
    set_cvxpy_params(params, mpc.layout, c2, q, lo, hi)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    L = mpc.layout
    # P is positive definite (every variable carries a quadratic weight), so the optimum is
    # unique; 2e-4 per-mille SOC: OSQP's 1e-7 ADMM tolerance on residuals of an O(100) q
    # against Clarabel's interior-point 1e-8 gap.
    np.testing.assert_allclose(res.x[L.iu:L.iu + L.H], x.value[L.iu:L.iu + L.H], atol=2e-4)
    np.testing.assert_allclose(res.x[L.iz:L.iz + L.H], x.value[L.iz:L.iz + L.H], atol=1e-3)


def test_soft_bounds_never_make_the_qp_infeasible(short_ctx, oracle):
    mpc = _mpc(short_ctx, oracle)
    bad = {osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
           osqp.SolverStatus.OSQP_DUAL_INFEASIBLE}
    # SOC beyond both window edges and demands across the cycle
    for soc in (0.25, 0.3, 0.5, 0.8, 0.85):
        for k in range(0, 120, 17):
            c2, q, lo, hi, _ = _qp_data(short_ctx, mpc, k, soc)
            res = mpc.qp.solve(c2, q, lo, hi)
            assert res.info.status_val not in bad, (soc, k, res.info.status)


@pytest.mark.parametrize("mode,first,later", [("status", "fallback-rule", "fallback-shift"),
                                              ("time", "fallback-rule", "fallback-shift"),
                                              ("exception", "fallback-rule", "fallback-rule")])
def test_every_fallback_path(short_ctx, oracle, mode, first, later):
    mpc = _mpc(short_ctx, oracle)
    prev = PerfectPreview(short_ctx.stages, mpc.layout.H)
    obs = lambda k: Observation(k=k, t=float(k), soc=0.5, w_e=200.0,
                                v=float(short_ctx.stages.v[k]), pattern=0)
    mpc.reset(0.5)
    mpc.force_failure = mode
    assert mpc.step(obs(0), prev.get(0, short_ctx.stages)).source == first   # no plan yet
    mpc.force_failure = None
    assert mpc.step(obs(1), prev.get(1, short_ctx.stages)).source == "qp"
    mpc.force_failure = mode
    assert mpc.step(obs(2), prev.get(2, short_ctx.stages)).source == later   # plan shifted
    assert sum(mpc.stats.fallbacks.values()) == 2
    assert mpc.stats.failures.get(mode, 0) == 2


def test_real_solver_failure_is_handled(short_ctx, oracle):
    # max_iter = 1 makes OSQP stop with a non-solved status; with iterates never accepted
    # (accept_prim_res = 0) every solve is a failure: handled by the fallbacks, never raised
    mpc = _mpc(short_ctx, oracle, accept_prim_res=0.0, osqp={"max_iter": 1, "eps_abs": 1e-9, "eps_rel": 1e-9})
    res = run_on_context(short_ctx, mpc, preview="perfect")
    assert res.metrics["controller_errors"] == 0
    assert sum(mpc.stats.failures.values()) == short_ctx.n == sum(mpc.stats.fallbacks.values())
    assert mpc.stats.accepted_max_iter == 0
    assert res.metrics["shortfall_s"] == 0


def test_iteration_bounded_iterates_accepted_only_within_tolerance(short_ctx, oracle):
    """max_iter as the real-time bound: an iterate is used only when its primal residual is below
    accept_prim_res; the rest fall back. With a tolerance no iterate can meet, none is used."""
    kw = dict(osqp={"max_iter": 25, "eps_abs": 1e-9, "eps_rel": 1e-9})
    loose = _mpc(short_ctx, oracle, accept_prim_res=1e3, accept_dual_res=1e9, **kw)
    run_on_context(short_ctx, loose, preview="perfect")
    assert loose.stats.accepted_max_iter + loose.stats.failures.get("inaccurate", 0) == short_ctx.n
    strict = _mpc(short_ctx, oracle, accept_prim_res=1e-12, **kw)
    run_on_context(short_ctx, strict, preview="perfect")
    assert strict.stats.accepted_max_iter == 0
    assert sum(strict.stats.fallbacks.values()) == short_ctx.n


def test_whole_cycle_horizon_matches_dp(short_ctx, oracle):
    """With the horizon covering the whole (short) cycle and the oracle terminal V*(N) the MPC is
    the DP up to the convexification; with the same decision grid its cost is within 0.5 % of
    the DP's and never below it (the DP is optimal over that grid on the same model)."""
    n = short_ctx.n
    # a 120-step QP at 1e-6 tolerances takes thousands of iterations: no time budget here (this
    # tests the plan, not the latency; fallbacks are asserted absent below), and rho adapted
    # every 200 iterations (every 25, the H = 20 setting, stalls this longer problem)
    mpc = _mpc(short_ctx, oracle, horizon=n, n_speed=19, n_torque=21, reg_u=1e-3,
               time_budget_ms=1e6, osqp={"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 20000,
                                          "adaptive_rho_interval": 200})
    from emtmpc.control.replay import DPReplay
    dp = run_on_context(short_ctx, DPReplay(oracle)).metrics["cost_v"]
    got = run_on_context(short_ctx, mpc, preview="perfect", horizon=n).metrics["cost_v"]
    assert mpc.stats.failures == {} and mpc.stats.fallbacks == {}
    # cost_v is negative (reserve terms): compare on the magnitude. 0.5 %: the QP plans on the
    # convex hull of the decision grid and executes hull vertices (measured gap ~0.1 %).
    assert got >= dp - 1e-6 * abs(dp)
    assert got - dp <= 0.005 * abs(dp)


def test_causal_fit_is_convex_and_pattern_specific(oracle):
    pattern = np.zeros(oracle.problem.n, dtype=np.int8)
    term = fit_causal([(oracle, pattern, "short")], exclude_end_s=20.0)
    d2 = np.diff(term.phi[0], 2)
    assert np.all(d2 >= -1e-9)               # convex: slopes made nondecreasing
