"""The exact chain solver against Clarabel (interior point) at tight tolerances, on the MPC's
own QPs and on random chain QPs that exercise every piece (unsorted slopes, fixed inputs,
active soft bounds, a SOC outside the window, one-step horizons)."""

import cvxpy as cp
import numpy as np
import pytest
from _util import rule_fallback

from emtmpc.control.mpc.chainqp import OK, ChainQP
from emtmpc.control.mpc.qp import (
    QPLayout,
    build_matrices,
    cvxpy_problem,
    p_diagonal,
    set_cvxpy_params,
    vectors,
)

# Clarabel at gap 1e-10 absolute / 1e-12 relative, feasibility 1e-11
CLARABEL = {"solver": cp.CLARABEL, "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-12, "tol_feas": 1e-11,
            "tol_ktratio": 1e-10, "max_iter": 400}


def _objective(L, c2, q, x):
    d = p_diagonal(L, c2)
    return 0.5 * float(d @ (x * x)) + float(q @ x)


def _check_exact(L, c2, q, lo, hi):
    """The chain solution is feasible, its objective is not above Clarabel's, and it is within
    the strong-convexity distance of Clarabel's solution."""
    res = ChainQP(L).solve(c2, q, lo, hi)
    assert res.status == OK, res.status_name
    x = np.array(res.x)
    A = build_matrices(L)
    ax = A @ x
    # feasible up to round-off of sums of O(100) per-mille values
    assert np.all(ax >= lo - 1e-9) and np.all(ax <= hi + 1e-9)
    prob, params, xv = cvxpy_problem(L)
    set_cvxpy_params(params, L, c2, q, lo, hi)
    prob.solve(**CLARABEL)
    assert prob.status == "optimal"
    f_chain, f_ref = _objective(L, c2, q, x), _objective(L, c2, q, xv.value)
    # Clarabel's optimum is within its gap tolerance (1e-10 + 1e-12 |f|) of the true one; the
    # exact solution cannot be worse than it beyond round-off (1e-12 |f|)
    assert f_chain <= f_ref + 1e-10 + 1e-11 * abs(f_ref)
    # strong convexity: P >= mu I (mu = the smallest diagonal entry), so two points within eps of
    # the optimum in objective are within sqrt(2 eps / mu) of it, hence of each other twice that
    mu = float(p_diagonal(L, c2).min())
    eps = 1e-10 + 1e-11 * abs(f_ref) + max(f_ref - f_chain, 0.0)
    assert np.max(np.abs(x - xv.value)) <= 2.0 * np.sqrt(2.0 * eps / mu) + 1e-7
    return x, xv.value


def _random_qp(rng, H, M=8, MT=12, sort_slopes=True, z_now=None):
    ur = 1.2
    L = QPLayout(H=H, M=M, MT=MT, b0=-ur, delta=2 * ur / M, w_t=H * ur + 1.0, slack_lin=100.0,
                 reg=0.01, reg_u=1.0)
    slopes = rng.normal(0.0, 8.0, (H, M))
    if sort_slopes:
        slopes = np.sort(slopes, axis=1)
    u_lo = rng.uniform(-1.2, 0.3, H)
    u_hi = np.minimum(u_lo + rng.uniform(0.0, 2.0, H), 1.2)
    fixed = rng.random(H) < 0.15                     # steps with one feasible increment only
    u_hi[fixed] = u_lo[fixed]
    z_min, z_max = -rng.uniform(0.5, 6.0), rng.uniform(0.5, 6.0)    # soft bounds close by
    if z_now is None:
        z_now = rng.uniform(z_min - 2.0, z_max + 2.0)
    t_slopes = np.sort(rng.normal(0.0, 20.0, MT))
    q, lo, hi = vectors(L, 100.0 * slopes, u_lo, u_hi, z_now, z_min, z_max, 100.0 * t_slopes)
    c2 = rng.uniform(0.0, 0.05, H) * (rng.random(H) < 0.7)
    return L, c2, q, lo, hi


@pytest.mark.parametrize("seed", range(12))
def test_random_chain_qps_equal_clarabel(seed):
    rng = np.random.default_rng(seed)
    H = [1, 2, 5, 20][seed % 4]
    L, c2, q, lo, hi = _random_qp(rng, H, sort_slopes=seed % 3 != 0)
    _check_exact(L, c2, q, lo, hi)


@pytest.mark.parametrize("seed", range(4))
def test_linear_terms_on_the_states_equal_clarabel(seed):
    """q's entries on the SOC states (the states' weight centred at the step's SOC puts
    -reg z_now there; here arbitrary ones, O(the stage slopes)) are part of g_j: the chain
    solution equals Clarabel's, which reads the whole q."""
    rng = np.random.default_rng(100 + seed)
    H = [1, 3, 8, 20][seed]
    L, c2, q, lo, hi = _random_qp(rng, H)
    q[L.iz:L.iz + H] = rng.normal(0.0, 50.0, H)
    _check_exact(L, c2, q, lo, hi)


def test_soc_outside_the_window_pays_the_soft_bound():
    """Starting above z_max the plan discharges as fast as its bounds allow when the slack
    price dominates, and the slacks equal the violation."""
    rng = np.random.default_rng(7)
    L, c2, q, lo, hi = _random_qp(rng, 10, z_now=30.0)
    x, _ = _check_exact(L, c2, q, lo, hi)
    z = x[L.iz:L.iz + L.H]
    z_max = hi[3 * L.H]
    np.testing.assert_allclose(x[L.ihi:L.ihi + L.H], np.maximum(z - z_max, 0.0), atol=1e-12)
    assert np.all(x[L.ihi:L.ihi + L.H] > 0)


def test_mpc_qps_equal_clarabel():
    """The QPs the controller builds (reference cycle, causal-free oracle-free: zero terminal)
    at SOCs across and beyond the window."""
    from emtmpc.context import make_context
    from emtmpc.control.mpc import MPCController, ZeroTerminal, load_mpc_config
    from emtmpc.control.preview import PerfectPreview

    ctx = make_context("reference")
    for objective in ("paper", "fuel"):
        mpc = MPCController(ctx, load_mpc_config(), ZeroTerminal(), objective=objective,
                            fallback=rule_fallback(ctx))
        pp = PerfectPreview(ctx.stages, mpc.layout.H)
        for k, soc in ((10, 0.5), (300, 0.31), (700, 0.79), (900, 0.27), (1200, 0.83)):
            d = mpc.convexifier.build(k, soc, pp.get(k, ctx.stages)).copy()
            _check_exact(mpc.layout, d.c2, d.q, d.l, d.u)


def test_bench_solver_adapters_pose_the_same_qp():
    """The solver comparison of `emt bench mpc --solvers` hands each solver the same QP: on a
    few of the controller's QPs every adapter's solution has the tight reference's objective."""
    from emtmpc.bench_mpc import compare_solvers
    from emtmpc.context import make_context
    from emtmpc.control.mpc import MPCController, ZeroTerminal, load_mpc_config
    from emtmpc.control.preview import PerfectPreview

    ctx = make_context("reference")
    mpc = MPCController(ctx, load_mpc_config(horizon=8), ZeroTerminal(), fallback=rule_fallback(ctx))
    pp = PerfectPreview(ctx.stages, 8)
    qps = [(mpc.convexifier.build(k, soc, pp.get(k, ctx.stages)).copy(), None)
           for k, soc in ((20, 0.5), (400, 0.33), (800, 0.78), (1100, 0.5))]
    res = compare_solvers([("sample", mpc.layout, qps)], ["chain", "daqp", "piqp", "clarabel", "osqp"],
                          mpc.cfg.osqp.model_dump())["solvers"]
    for name in ("chain", "daqp", "piqp", "clarabel"):
        assert res[name]["failures"] == 0
        # interior-point tolerances 1e-8 relative on O(10-1000) objectives; exact solvers 1e-9
        assert res[name]["objective_rel_diff_max"] < 1e-6, name
    # OSQP at the real-time settings (eps 3e-3, 120 iterations; here without the warm start of a
    # sequence) may stop unsolved; what it solves has at most a per-cent-level objective error
    o = res["osqp"]
    assert o["failures"] < 4 and o["objective_rel_diff_max"] < 0.1


@pytest.mark.parametrize("window", [(2.0, 0.2), (0.01, 0.0)])
def test_warm_started_windows_change_nothing(window):
    """A sequence of the controller's QPs solved with the warm-start windows (the shipped ones,
    and ones so tight that the second pass is needed) gives the cold solver's solutions."""
    from emtmpc.context import make_context
    from emtmpc.control.mpc import MPCController, ZeroTerminal, load_mpc_config
    from emtmpc.control.preview import PerfectPreview

    ctx = make_context("reference")
    mpc = MPCController(ctx, load_mpc_config(), ZeroTerminal(), fallback=rule_fallback(ctx))
    pp = PerfectPreview(ctx.stages, mpc.layout.H)
    warm, cold = ChainQP(mpc.layout, window), ChainQP(mpc.layout, None)
    passes = []
    for k in range(200, 260):
        d = mpc.convexifier.build(k, 0.5 + 0.0005 * (k - 200), pp.get(k, ctx.stages))
        a, b = warm.solve(d.c2, d.q, d.l, d.u), cold.solve(d.c2, d.q, d.l, d.u)
        assert a.ok and b.ok
        passes.append(warm.passes)
        # the same optimum; different graphs, so round-off of O(100) sums of O(1) values
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    assert passes[0] == 1                      # no previous plan: one pass on the whole reach
    if window[0] < 0.1:
        assert passes.count(2) > 0             # the tight windows were active and redone
    else:
        assert passes.count(1) >= 0.9 * len(passes)
