"""The MPC: the compiled linearisation against the reference path, its QP against independent
solves, infeasibility never arising, every fallback path, the wall clock never changing a
simulated run, the fuel objective, and a whole-cycle horizon against the DP."""

import numpy as np
import osqp
import pytest
from _util import rule_fallback

from dp_offline import DPSettings, build_problem, solve
from emtmpc.calibration.costtogo import fit_causal
from emtmpc.context import make_context
from emtmpc.control.base import Observation
from emtmpc.control.mpc import MPCController, OracleTerminal, load_mpc_config
from emtmpc.control.mpc.convexify import HULL_X_TOL, QPData
from emtmpc.control.mpc.envelope import clamp_slopes, hull_at, lower_hull
from emtmpc.control.mpc.envelope_batch import envelopes
from emtmpc.control.mpc.qp import OSQPProblem, cvxpy_problem, set_cvxpy_params
from emtmpc.control.preview import PerfectPreview
from emtmpc.cycles import Cycle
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


def _mpc(ctx, sol, objective="paper", realtime=False, **over):
    cfg = load_mpc_config(**over)
    return MPCController(ctx, cfg, OracleTerminal(sol), name="mpc-test", objective=objective,
                         realtime=realtime, fallback=rule_fallback(ctx))


def _preview(ctx, mpc, k):
    return PerfectPreview(ctx.stages, mpc.layout.H).get(k, ctx.stages)


# ----------------------------------------------------------------------- linearisation
@pytest.mark.parametrize("objective", ["paper", "fuel"])
def test_compiled_pass_equals_reference_path(short_ctx, oracle, objective):
    """The one compiled pass gives the QP vectors of the reference path: the numpy model,
    objectives and hull in numpy, the terminal slopes and ``qp.vectors``. Near the end of the
    cycle the preview is shorter than the horizon (held at its last row)."""
    mpc = _mpc(short_ctx, oracle, objective)
    cx = mpc.convexifier
    for k, soc in ((3, 0.5), (50, 0.36), (100, 0.77), (112, 0.52)):
        prev = _preview(short_ctx, mpc, k)
        got = cx.build(k, soc, prev).copy()
        ref, _ = cx.reference(k, soc, prev, numpy_model=True)
        # the model's equations in float64 in a different operation order (tests/test_fast_model
        # shows 1e-12 relative); the hull slopes divide differences of O(1) costs over 0.3
        # per mille, which amplifies that to ~1e-10: 1e-8 absolute on q (slopes x 30) is
        # far below any decision it could change
        np.testing.assert_allclose(got.q, ref.q, rtol=1e-9, atol=1e-8)
        np.testing.assert_allclose(got.l, ref.l, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.u, ref.u, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got.c2, ref.c2, rtol=1e-12, atol=0.0)
        # with the compiled model the reference path does the same arithmetic in the same order
        ref_fast, _ = cx.reference(k, soc, prev, numpy_model=False)
        for a, b in zip((got.c2, got.q, got.l, got.u), (ref_fast.c2, ref_fast.q, ref_fast.l, ref_fast.u)):
            assert np.array_equal(a, b)
        # the stage-0 hull on the command grid: the same decisions as the numpy model's hull
        x, cost, feas, _ = cx.reference_stage_costs(prev, soc, "cmd", 1, numpy_model=True)
        idx = np.flatnonzero(feas[0]) if feas[0].any() else np.arange(x.shape[1])
        h = lower_hull(x[0, idx], cost[0, idx], HULL_X_TOL)
        assert np.array_equal(cx.stage0().decision, idx[h])
    if objective == "fuel":
        assert np.all(got.c2 == 0.0)             # no gamma2 SOC-holding term


def test_fuel_objective_is_fuel_alone(short_ctx, oracle):
    """Under ``objective="fuel"`` the stage cost of every decision is dt (fuel / J1max + the
    shortfall penalty), computed here from the numpy model's fuel rate alone."""
    mpc = _mpc(short_ctx, oracle, "fuel")
    cx = mpc.convexifier
    prev = cx.pad(_preview(short_ctx, mpc, 40))
    _, cost, _, w = cx.reference_stage_costs(prev, 0.5, "env", mpc.layout.H, numpy_model=True)
    assert np.all(w == [1.0, 0.0, 0.0])
    op = short_ctx.model.evaluate(prev.v[:, None], prev.force[:, None], prev.p_c[:, None], 0.5,
                                  cx.w_env[None, :], cx.t_env[None, :], prev.dt)
    want = prev.dt * (op.fuel_rate / cx.j1max + mpc.cfg.shortfall_penalty_per_kw * op.shortfall / 1e3)
    np.testing.assert_allclose(cost, want, rtol=1e-12, atol=1e-15)   # the same float64 terms


def test_compiled_hull_slopes_equal_numpy_hull(short_ctx, oracle):
    """The compiled hull (envelope_batch.envelopes) equals the numpy hull of envelope.py on the
    numpy model's stage costs."""
    mpc = _mpc(short_ctx, oracle)
    cx = mpc.convexifier
    L = mpc.layout
    for k, soc in ((3, 0.5), (50, 0.36), (100, 0.77)):
        b = cx.reference_stage_costs(_preview(short_ctx, mpc, k), soc, "env", L.H, numpy_model=True)
        slopes, u_lo, u_hi, _ = envelopes(b[0], b[1], b[2], cx.breaks, HULL_X_TOL, np.inf)
        for j in range(L.H):
            idx = np.flatnonzero(b[2][j]) if b[2][j].any() else np.arange(b[0].shape[1])
            h = lower_hull(b[0][j, idx], b[1][j, idx], HULL_X_TOL)
            xv, yv = b[0][j, idx][h], b[1][j, idx][h]
            vals = hull_at(xv, yv, cx.breaks)
            lo_j = np.clip(xv[0], cx.breaks[0], cx.breaks[-1])
            hi_j = np.clip(xv[-1], cx.breaks[0], cx.breaks[-1])
            want = clamp_slopes(np.diff(vals)[None, :] / L.delta, cx.breaks, np.array([lo_j]), np.array([hi_j]))[0]
            # the same hull: interpolation in a different order (1e-12 of O(10) slopes)
            np.testing.assert_allclose(slopes[j], want, rtol=1e-9, atol=1e-9)
            assert u_lo[j] == pytest.approx(lo_j) and u_hi[j] == pytest.approx(hi_j)


# ----------------------------------------------------------------------- the QP
@pytest.mark.parametrize("k,soc", [(5, 0.5), (40, 0.49), (70, 0.51)])
def test_qp_equals_independent_clarabel_solve(short_ctx, oracle, k, soc):
    """On the QP with strong quadratic weights (reg 0.01, reg_u 1: the solution distance a
    solver tolerance allows is small; with the shipped 1e-4 the chain solver is checked against
    Clarabel by objective and strong-convexity distance in tests/test_chainqp.py)."""
    import cvxpy as cp
    mpc = _mpc(short_ctx, oracle, reg=0.01, reg_u=1.0)
    d = mpc.convexifier.build(k, soc, _preview(short_ctx, mpc, k)).copy()
    # the convexified slopes are nondecreasing (the LP fills segments in order)
    assert np.all(np.diff(mpc.convexifier.slopes, axis=1) >= -1e-9)
    tight = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 200000, "polishing": True, "verbose": False}
    res = OSQPProblem(mpc.layout, tight).solve(d.c2, d.q, d.l, d.u)
    assert res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
    prob, params, x = cvxpy_problem(mpc.layout)
    set_cvxpy_params(params, mpc.layout, d.c2, d.q, d.l, d.u)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    L = mpc.layout
    # P is positive definite (every variable carries a quadratic weight), so the optimum is
    # unique; 2e-4 per-mille SOC: OSQP's 1e-7 ADMM tolerance on residuals of an O(100) q
    # against Clarabel's interior-point 1e-8 gap.
    np.testing.assert_allclose(res.x[L.iu:L.iu + L.H], x.value[L.iu:L.iu + L.H], atol=2e-4)
    np.testing.assert_allclose(res.x[L.iz:L.iz + L.H], x.value[L.iz:L.iz + L.H], atol=1e-3)
    # the controller's own solver (exact chain DP) on the same QP: within the same 2e-4
    out = mpc.qp.solve(d)
    assert out.failure is None
    np.testing.assert_allclose(out.x[L.iu:L.iu + L.H], x.value[L.iu:L.iu + L.H], atol=2e-4)


@pytest.mark.parametrize("solver", ["chain", "osqp"])
def test_soft_bounds_never_make_the_qp_infeasible(short_ctx, oracle, solver):
    mpc = _mpc(short_ctx, oracle, solver=solver)
    # SOC beyond both window edges and demands across the cycle: the exact solver uses every
    # solve; OSQP (iteration-bounded) may stop inaccurate, never infeasible
    for soc in (0.25, 0.3, 0.5, 0.8, 0.85):
        for k in range(0, 120, 17):
            out = mpc.qp.solve(mpc.convexifier.build(k, soc, _preview(short_ctx, mpc, k)))
            if solver == "chain":
                assert out.failure is None, (soc, k, out.failure)
            else:
                assert out.failure is None or "infeasible" not in out.failure, (soc, k, out.failure)


# ----------------------------------------------------------------------- fallbacks
class _Flaky:
    """A QP backend that fails on demand: ``mode`` None (pass through), "status" (the solver
    reports a failed status) or "exception" (it raises)."""

    def __init__(self, inner):
        self.inner = inner
        self.mode = None
        self.name = inner.name
        self.checks_finite = inner.checks_finite

    def solve(self, d):
        if self.mode == "exception":
            raise RuntimeError("solver crashed")
        x, bad, it, inexact = self.inner.solve(d)
        return (None, "forced", it, False) if self.mode == "status" else (x, bad, it, inexact)

    def accepted(self, x):
        self.inner.accepted(x)

    def failed(self):
        self.inner.failed()


class _SlowClock:
    """A wall clock on which every solve takes ``step_s`` seconds (deterministic)."""

    def __init__(self, step_s):
        self.t = 0.0
        self.step_s = step_s

    def __call__(self):
        self.t += self.step_s / 2
        return self.t


def _obs(ctx, k):
    return Observation(k=k, t=float(k), soc=0.5, w_e=200.0, v=float(ctx.stages.v[k]), pattern=0)


@pytest.mark.parametrize("mode,failure,first,later", [
    ("status", "forced", "fallback-rule", "fallback-shift"),
    ("exception", "exception", "fallback-rule", "fallback-rule")])
def test_every_fallback_path(short_ctx, oracle, mode, failure, first, later):
    mpc = _mpc(short_ctx, oracle)
    flaky = _Flaky(mpc.qp.backend)
    mpc.qp.backend = flaky
    mpc.reset(0.5)
    flaky.mode = mode
    assert mpc.step(_obs(short_ctx, 0), _preview(short_ctx, mpc, 0)).source == first   # no plan yet
    flaky.mode = None
    assert mpc.step(_obs(short_ctx, 1), _preview(short_ctx, mpc, 1)).source == "qp"
    flaky.mode = mode
    assert mpc.step(_obs(short_ctx, 2), _preview(short_ctx, mpc, 2)).source == later   # plan shifted
    assert sum(mpc.stats.fallbacks.values()) == 2
    assert mpc.stats.failures.get(failure, 0) == 2


def test_time_budget_acts_only_under_a_real_time_clock(short_ctx, oracle):
    """Every solve 'takes' 1 s on the injected clock (budget 50 ms): under a real-time clock
    each is a "time" failure (the rule, then the shifted plan); in simulation none is, and the
    commands are the ones of a normal clock."""
    rt = _mpc(short_ctx, oracle, realtime=True)
    rt.qp.clock = _SlowClock(1.0)
    sim = _mpc(short_ctx, oracle)
    sim.qp.clock = _SlowClock(1.0)
    normal = _mpc(short_ctx, oracle)
    for c in (rt, sim, normal):
        c.reset(0.5)
    assert rt.step(_obs(short_ctx, 0), _preview(short_ctx, rt, 0)).source == "fallback-rule"
    assert rt.stats.failures == {"time": 1}
    for k in range(5):
        a = sim.step(_obs(short_ctx, k), _preview(short_ctx, sim, k))
        b = normal.step(_obs(short_ctx, k), _preview(short_ctx, normal, k))
        assert a == b and a.source == "qp"
    assert sim.stats.failures == {}


def test_osqp_gets_time_limit_only_in_real_time(short_ctx, oracle):
    assert "time_limit" not in _mpc(short_ctx, oracle, solver="osqp").qp.backend.problem.settings
    rt = _mpc(short_ctx, oracle, solver="osqp", realtime=True)
    assert rt.qp.backend.problem.settings["time_limit"] == pytest.approx(rt.cfg.time_budget_ms / 1e3)
    # the attribute the CAN HIL sets after construction switches it too
    sim = _mpc(short_ctx, oracle, solver="osqp")
    sim.step(_obs(short_ctx, 0), _preview(short_ctx, sim, 0))      # OSQP set up
    sim.realtime = True
    assert sim.qp.backend.problem.solver.settings.time_limit == pytest.approx(sim.cfg.time_budget_ms / 1e3)
    assert sim.qp.realtime and sim.qp.backend.problem.settings["time_limit"] > 0
    sim.realtime = False
    assert "time_limit" not in sim.qp.backend.problem.settings
    assert sim.qp.backend.problem.solver.settings.time_limit == 1e10     # OSQP's "none"


def test_real_solver_failure_is_handled(short_ctx, oracle):
    # max_iter = 1 makes OSQP stop with a non-solved status; with iterates never accepted
    # (accept_prim_res = 0) every solve is a failure: handled by the fallbacks, never raised
    mpc = _mpc(short_ctx, oracle, solver="osqp", accept_prim_res=0.0,
               osqp={"max_iter": 1, "eps_abs": 1e-9, "eps_rel": 1e-9})
    res = run_on_context(short_ctx, mpc, preview="perfect")
    assert res.metrics["controller_errors"] == 0
    assert sum(mpc.stats.failures.values()) == short_ctx.n == sum(mpc.stats.fallbacks.values())
    assert mpc.stats.accepted_max_iter == 0
    assert res.metrics["shortfall_s"] == 0


def test_iteration_bounded_iterates_accepted_only_within_tolerance(short_ctx, oracle):
    """max_iter as OSQP's real-time bound: an iterate is used only when its primal residual is
    below accept_prim_res; the rest fall back. With a tolerance no iterate can meet, none is."""
    kw = {"solver": "osqp", "osqp": {"max_iter": 25, "eps_abs": 1e-9, "eps_rel": 1e-9}}
    loose = _mpc(short_ctx, oracle, accept_prim_res=1e3, accept_dual_res=1e9, **kw)
    run_on_context(short_ctx, loose, preview="perfect")
    assert loose.stats.accepted_max_iter + loose.stats.failures.get("inaccurate", 0) == short_ctx.n
    strict = _mpc(short_ctx, oracle, accept_prim_res=1e-12, **kw)
    run_on_context(short_ctx, strict, preview="perfect")
    assert strict.stats.accepted_max_iter == 0
    assert sum(strict.stats.fallbacks.values()) == short_ctx.n


def test_two_runs_are_identical(short_ctx, oracle):
    a = run_on_context(short_ctx, _mpc(short_ctx, oracle), preview="perfect")
    b = run_on_context(short_ctx, _mpc(short_ctx, oracle), preview="perfect")
    for f in ("w_e", "t_e", "soc_next"):
        assert np.array_equal(getattr(a.trace, f), getattr(b.trace, f))
    assert list(a.trace.source) == list(b.trace.source)


# ----------------------------------------------------------------------- against the DP
def test_whole_cycle_horizon_matches_dp(short_ctx, oracle):
    """With the horizon covering the whole (short) cycle and the oracle terminal V*(N) the MPC is
    the DP up to the convexification; with the same decision grid its cost is within 0.5 % of
    the DP's and never below it (the DP is optimal over that grid on the same model)."""
    n = short_ctx.n
    mpc = _mpc(short_ctx, oracle, horizon=n, n_speed=19, n_torque=21, reg_u=1e-3)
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


def test_qpdata_copy_is_independent(short_ctx, oracle):
    mpc = _mpc(short_ctx, oracle)
    a = mpc.convexifier.build(3, 0.5, _preview(short_ctx, mpc, 3))
    kept = a.copy()
    mpc.convexifier.build(60, 0.4, _preview(short_ctx, mpc, 60))
    assert isinstance(kept, QPData) and not np.array_equal(kept.q, a.q)


# ----------------------------------------------------------------------- exact to grid resolution
class _LinearTerminal:
    """V(SOC) = a + b SOC on the SOC window, held flat outside it as ``np.interp`` holds the
    DP's V* (OracleTerminal): the closed form the edge continuation is checked against."""

    name = "linear"

    def __init__(self, lo, hi, a, b):
        self.grid = np.linspace(lo, hi, 1001)
        self.v = a + b * self.grid

    def values(self, k, horizon, pattern_end, socs):
        return np.interp(socs, self.grid, self.v)


def test_terminal_continues_beyond_the_window_by_its_edge_tangent(short_ctx):
    """Near SOC_min the horizon's terminal breakpoints reach below the window. There the
    terminal continues as its tangent at the edge, so a terminal linear on the window stays the
    same line beyond it (closed form), and every terminal slope the QP gets is its slope: the
    flat hold of np.interp made the hull a chord through the window (slope 12 per mille of a
    24-per-mille drop, not b)."""
    bat = short_ctx.model.battery
    a, b = 5.0, -3000.0                        # V-units, V-units per unit SOC (falling: charge is worth)
    mpc = MPCController(short_ctx, load_mpc_config(), _LinearTerminal(bat.soc_min, bat.soc_max, a, b),
                        objective="fuel", fallback=rule_fallback(short_ctx))
    L, cx = mpc.layout, mpc.convexifier
    for soc in (bat.soc_min + 0.002, bat.soc_max - 0.003):
        socs = soc + cx.zrel / 1000.0
        assert socs.min() < bat.soc_min or socs.max() > bat.soc_max     # the window is crossed
        # the edge slope is a difference over 1e-6 SOC of values O(1e3): round-off ~1e-7 per
        # unit SOC relative, times at most 0.03 SOC beyond the edge
        np.testing.assert_allclose(cx.terminal_values(40, 0, socs), a + b * socs, rtol=0, atol=1e-6)
        d = cx.build(40, soc, _preview(short_ctx, mpc, 40))
        # q's terminal entries are scale * slope [per mille] * segment width; 1e-6 relative: the
        # edge slope is a difference over 1e-6 SOC of values O(1e3)
        np.testing.assert_allclose(d.q[L.it:L.it + L.MT], mpc.cfg.cost_scale * b / 1000.0 * L.delta_t,
                                   rtol=1e-6)


def test_plan_does_not_depend_on_where_soc0_is(short_ctx):
    """Under the fuel objective nothing in the QP is a function of SOC_0 but its coordinate
    origin: the same SOC, preview and terminal give the same plan for any SOC_0. The states'
    strict-convexity weight is centred at the step's own SOC; centred at SOC_0 it pulled the plan
    towards SOC_0 by reg per per-mille of distance and per step (reg = 0.01 here makes that pull
    large enough to move the plan measurably: with reg_centre = "soc0" the two plans differ by
    0.29 per mille). The terminal's price of charge, 50 V-units per unit SOC (0.05 per mille),
    is of the stage costs' order, so the plan is not pinned at its bounds."""
    bat = short_ctx.model.battery
    term = _LinearTerminal(bat.soc_min, bat.soc_max, 0.0, -50.0)
    plans, commands = [], []
    for soc0 in (0.5, 0.65):
        ctx = make_context(short_ctx.cycle, vehicle_overrides={"battery.soc0": soc0})
        mpc = MPCController(ctx, load_mpc_config(reg=0.01, reg_u=1e-4), term, objective="fuel",
                            fallback=rule_fallback(ctx))
        pv = _preview(ctx, mpc, 30)
        out = mpc.qp.solve(mpc.convexifier.build(30, 0.42, pv))
        assert out.failure is None
        L = mpc.layout
        plans.append(np.array(out.x[L.iu:L.iu + L.H]))
        cmd = mpc.step(Observation(k=30, t=30.0, soc=0.42, w_e=100.0, v=float(ctx.stages.v[30]),
                                   pattern=int(pv.pattern[0])), pv)
        commands.append((cmd.w_e, cmd.t_e))
    # the chain solver is exact up to round-off on sums of O(100) per-mille values
    np.testing.assert_allclose(plans[0], plans[1], rtol=0, atol=1e-7)
    assert commands[0] == commands[1]


def test_horizon_stops_at_the_end_of_a_finite_cycle(short_ctx):
    """Fuel objective, the fuel DP's V* (flat inside its final window SOC_0 +- 0.01, nothing else
    values charge), five stages before the end of the 120-s cycle, 12.5 per mille below SOC_0,
    H = 20: V*(n) acts on the SOC at the cycle's end, so the plan reaches the window within the
    five real stages and plans nothing after them (u = 0). Held at the last row, the plan
    spreads the charging over the 15 stages past the end that never come (convex stage costs),
    and the SOC at the end stays below the window."""
    sol = solve(build_problem(short_ctx.model, short_ctx.stages, short_ctx.weights,
                              short_ctx.vehicle_cfg.objective, DPSettings(mode="fuel")))
    n = short_ctx.n
    k, soc = n - 5, short_ctx.soc0 - 0.0125
    for cycle_end in ("stop", "hold"):
        mpc = _mpc(short_ctx, sol, "fuel", horizon=20, cycle_end=cycle_end)
        out = mpc.qp.solve(mpc.convexifier.build(k, soc, _preview(short_ctx, mpc, k)))
        assert out.failure is None
        L = mpc.layout
        u, z = out.x[L.iu:L.iu + L.H], out.x[L.iz:L.iz + L.H]
        at_end = float(z[n - k - 1])                  # per mille from SOC_0 after stage n - 1
        if cycle_end == "stop":
            # the window's edge is -10 per mille; the chain solver is exact to round-off
            assert at_end >= -10.0 - 1e-6
            np.testing.assert_array_equal(u[n - k:], 0.0)
        else:
            assert at_end < -10.0 - 1e-3


def test_bench_times_the_shipped_controller_as_the_loop_runs_it():
    """``emt bench mpc --terminal priced`` times the product's MPC (the fuel objective, the DP
    shape and the charge-balance price): its wrapped closed loop — QP recorder, CPU timer —
    drives the same trajectory as the strategy run plainly, to the bit (the price's time to go
    reaches the controller through the wrappers). Trained on us06 alone, to stay cheap."""
    from emtmpc.bench_mpc import Shipped, _closed_loop
    from emtmpc.calibration import prepare
    from emtmpc.context import make_context
    from emtmpc.control import make_controller, strategy
    from emtmpc.sim.build import base_setup
    from emtmpc.sim.loop import run_on_context
    from emtmpc.sim.spec import RunSpec

    ctx = make_context("tsdc42648_tracked")
    base = base_setup(RunSpec(cycle="tsdc42648_tracked", strategy="mpc", objective="fuel"), ctx)
    entry = strategy("mpc")
    setup = prepare(base, entry.needs(base, entry.make_options({"train": ("us06_tracked",)})), ctx)
    mpc, _, timed = _closed_loop(ctx, 20, "predicted", Shipped(setup), "paper")
    assert mpc.terminal.meta["price"]["law"] == "balance" and setup.objective == "fuel"
    plain = run_on_context(ctx, make_controller("mpc", setup, {}), preview="predicted", horizon=20,
                           objective="fuel")
    assert timed.metrics["fuel_equiv_g"] == plain.metrics["fuel_equiv_g"]
    assert np.array_equal(timed.trace.soc, plain.trace.soc)


def test_bench_flags_a_run_across_which_the_calibration_changed(monkeypatch):
    """``emt bench mpc`` times the calibration workload before and after each run; a run across
    which it changed by more than the tolerance is flagged (its ratio is not comparable), one
    within it is not. The readings are injected: 2.0 then 4.0 us (a change of 100 %), and 3.0
    then 3.3 us (10 %, inside the 25 % tolerance)."""
    import emtmpc.bench_mpc as bm

    for readings, steady in (([2.0, 4.0], False), ([3.0, 3.3], True)):
        it = iter(readings)
        monkeypatch.setattr(bm, "_calibration_us", lambda it=it: next(it))
        doc = bm.bench_mpc("tsdc42648_tracked", [3], terminal="none", repeats=1)
        r = doc["runs"][0]
        assert (r["calibration_us"], r["calibration_after_us"]) == tuple(readings)
        assert r["calibration_steady"] is steady
        assert r["p99_over_calibration"] == pytest.approx(r["step"]["p99_ms"] * 1e3 / readings[0], abs=0.05)
