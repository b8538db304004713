"""The priced terminal (emtmpc.control.mpc.price) and the MPC's exact command.

* A-ECMS is the MPC's special case: with a horizon of one step, the linear terminal priced by
  A-ECMS's PI law and A-ECMS's decision grid, the MPC's exact command equals A-ECMS's decision
  at every stage of a whole (short) cycle, run in closed loop side by side.
* The exact command is the brute-force argmin over the command grid of stage cost + W_0, with
  W_0 from an independent evaluation of the QP's optimal value (Clarabel on the cvxpy twin with
  u_0 fixed).
* The priced terminal's PI law equals A-ECMS's closed form, and its shape is taken relative to
  the run's SOC_0.
"""

import math

import numpy as np
import pytest
from _util import rule_fallback

from emtmpc.context import make_context
from emtmpc.control.base import Observation
from emtmpc.control.ecms import ECMSController, ECMSParams, load_ecms_config
from emtmpc.control.mpc import MPCController, OracleTerminal, load_mpc_config
from emtmpc.control.mpc.price import (
    BalanceECMS,
    BalanceParams,
    ChargeBalance,
    PricedTerminal,
    TimeToGoECMS,
    TimeToGoParams,
    price_curve,
    price_grid,
)
from emtmpc.control.mpc.qp import cvxpy_problem, set_cvxpy_params
from emtmpc.control.preview import PerfectPreview
from emtmpc.cycles import Cycle
from emtmpc.objectives import j1_max


@pytest.fixture(scope="module")
def ctx300():
    ctx = make_context("reference")
    n = 300
    c = ctx.cycle
    short = Cycle(name="reference-300", path=c.path, t_s=c.t_s[:n + 1], speed_m_s=c.speed_m_s[:n + 1],
                  resistance_coeff=c.resistance_coeff[:n + 1], grade_pct=c.grade_pct[:n + 1],
                  p_elec_w=c.p_elec_w[:n + 1], dt=c.dt, duration_s=float(n * c.dt))
    return make_context(short)


@pytest.fixture(scope="module")
def oracle120(ctx300):
    from dp_offline import DPSettings, build_problem, solve

    return solve(build_problem(ctx300.model, ctx300.stages, ctx300.weights, ctx300.vehicle_cfg.objective,
                               DPSettings(mode="fuel")))


@pytest.mark.parametrize("k,soc", [(40, 0.55), (150, 0.42)])
def test_exact_command_is_the_brute_force_argmin(ctx300, oracle120, k, soc):
    """H = 8, the oracle V*: for each real stage-0 decision with an increment inside the QP's
    breakpoints, W_0(z_now + u) is computed independently as the optimal value of the QP with
    u_0 fixed to u and stage 0's own cost removed (Clarabel on the cvxpy twin; the fill
    regularisation of stage 0, reg/2 M (fill/M)^2 at equal fills, and reg_u u^2/2 subtracted in
    closed form). The exact command's decision attains the brute-force minimum of
    scale * stage cost + W_0 over 40 decisions spread over the grid and itself, within
    Clarabel's accuracy (1e-6 relative to costs of ~1e3)."""
    import cvxpy as cp

    cfg = load_mpc_config(horizon=8, reg=1e-4, reg_u=1e-4, command="exact")
    mpc = MPCController(ctx300, cfg, OracleTerminal(oracle120), fallback=rule_fallback(ctx300),
                        objective="fuel")
    mpc.reset(0.55)
    preview = PerfectPreview(ctx300.stages, 8).get(k)
    cmd = mpc.step(Observation(k=k, t=float(k), soc=soc, w_e=200.0, v=float(ctx300.stages.v[k]),
                               pattern=0), preview)
    assert cmd.source == "qp"
    d = mpc.convexifier.build(k, soc, preview).copy()      # the QP the step solved
    pts = mpc.convexifier.stage0_points()
    x_all, c_all, dec = pts.dsoc_permille.copy(), pts.cost.copy(), pts.decision.copy()
    L = mpc.layout
    q = d.q.copy()
    q[L.i_s:L.i_s + L.M] = 0.0                       # stage 0's segment costs removed
    prob, params, _ = cvxpy_problem(L)
    rb = 4 * L.H + 1
    inside = np.flatnonzero((x_all > L.b0 + 1e-6) & (x_all < L.b0 + L.M * L.delta - 1e-6))
    chosen = int(np.flatnonzero((mpc.convexifier.w_cmd == cmd.w_e) & (mpc.convexifier.t_cmd == cmd.t_e))[0])
    sel = inside[np.linspace(0, inside.size - 1, min(40, inside.size)).astype(int)]
    sel = np.union1d(sel, np.flatnonzero(dec == chosen))
    total = {}
    for t in sel:
        lo, hi = d.l.copy(), d.u.copy()
        lo[rb] = hi[rb] = x_all[t]
        set_cvxpy_params(params, L, d.c2, q, lo, hi)
        prob.solve(solver=cp.CLARABEL)
        assert prob.status == "optimal"
        fill = (x_all[t] - L.b0) / L.delta
        w0 = prob.value - L.reg / 2 * L.M * (fill / L.M) ** 2 - L.reg_u / 2 * x_all[t] ** 2
        total[int(dec[t])] = cfg.cost_scale * c_all[t] + w0
    best = min(total.values())
    assert chosen in total                        # the chosen decision was brute-forced too
    assert total[chosen] <= best + 1e-6 * abs(best)
    assert len(total) >= 20


def _ecms_cost(ctrl: ECMSController, r, d: int, soc: float, dt: float) -> float:
    """A-ECMS's equivalent consumption of decision ``d`` at its present s (written out)."""
    bat = ctrl.model.battery
    p_ech = -r.dsoc[0, d] * bat.capacity_as * float(bat.v_oc(soc)) / dt
    return float(r.fuel_rate[0, d] + ctrl.s / ctrl.model.engine.lhv_j_per_g * p_ech
                 + ctrl.cfg.shortfall_penalty_g_per_kj / 1e3 * r.shortfall[0, d])


@pytest.mark.parametrize("law", ["pi", "time-to-go", "balance"])
def test_a_ecms_is_the_mpc_with_one_step_and_a_priced_linear_terminal(ctx300, law):
    """Closed loop, both controllers fed the same SOC (the one A-ECMS's decisions lead to),
    300 stages of the reference cycle with SOC feedback active (kp, ki nonzero; or the
    time-to-go law with the run's length): the MPC's command equals A-ECMS's at every stage,
    or is an exact tie of A-ECMS's cost (to 1e-9 relative: the two compute the same sums in a
    different order and scale), and the price s(t) is the same number."""
    ecfg = load_ecms_config()
    params = ECMSParams(s0=2.4, kp=80.0, ki=0.02)
    jm = j1_max(ctx300.vehicle_cfg.objective)
    if law == "pi":
        ecms = ECMSController(ctx300.model, ecfg, params)
        term = PricedTerminal(None, params, ctx300.model, jm, ecms_cfg=ecfg)
    elif law == "time-to-go":
        ttg = TimeToGoParams(s0=2.4, gain=3e4, tau_min_s=60.0)
        ecms = TimeToGoECMS(ctx300.model, ecfg, ttg, n_stages=ctx300.stages.n)
        term = PricedTerminal(None, ECMSParams(2.4, 0.0, 0.0), ctx300.model, jm, ecms_cfg=ecfg, law=ttg)
    else:
        # the charge-balance law with a made-up training rate (linear in the price, zero at
        # 2.45): D_past comes from each controller's own stage (A-ECMS's grid, the MPC's stage-0
        # points), so the two agree only if both minimise the same costs at every price
        prices = price_grid(ecfg.s_min, ecfg.s_max)
        rate = tuple(3e-4 * (prices - 2.45))
        bal = BalanceParams(offset=-0.03, gain=1e4, tau_min_s=60.0, rate=rate, price_lo=float(prices[0]),
                            gain_cap=40.0)
        ecms = BalanceECMS(ctx300.model, ecfg, bal, n_stages=ctx300.stages.n)
        term = PricedTerminal(None, ECMSParams(2.4, 0.0, 0.0), ctx300.model, jm, ecms_cfg=ecfg, law=bal)
    # A-ECMS's grid and shortfall price (100 g/kJ = 100/J1max V-units per kJ); reg tiny so the
    # QP's strict-convexity terms (reg z^2 / 2 on the SOC, reg on the fills) cannot break a
    # near-tie the other way
    cfg = load_mpc_config(horizon=1, n_speed_cmd=ecfg.n_speed, n_torque_cmd=ecfg.n_torque,
                          shortfall_penalty_per_kw=ecfg.shortfall_penalty_g_per_kj / jm,
                          reg=1e-9, reg_u=1e-9, command="exact")
    mpc = MPCController(ctx300, cfg, term, fallback=rule_fallback(ctx300), objective="fuel")
    st = ctx300.stages
    soc0 = 0.55
    mpc.set_run_length(st.n)          # what the controller node does before reset
    mpc.reset(soc0)
    ecms.reset(soc0)
    prev = PerfectPreview(st, 1)
    soc, dt = soc0, float(st.dt)
    same = ties = 0
    prices: list[float] = []
    for k in range(st.n):
        obs = Observation(k=k, t=float(k), soc=soc, w_e=200.0, v=float(st.v[k]), pattern=int(st.pattern[k]))
        cmd = mpc.step(obs, prev.get(k))
        d, r = ecms.decide(float(st.v[k]), float(st.force[k]), float(st.p_c[k]), soc, dt)
        assert cmd.source == "qp"
        # the same price law, the same arithmetic (the balance law's D_past sums each side's
        # own stage curve: its costs are scaled differently, hence a relative tolerance)
        assert term.s == pytest.approx(ecms.s, rel=1e-12 if law != "balance" else 1e-9)
        prices.append(term.s)
        dm = int(np.flatnonzero((ecms.grid.w_e == cmd.w_e) & (ecms.grid.t_e == cmd.t_e))[0])
        if dm == d:
            same += 1
        else:
            best = _ecms_cost(ecms, r, d, soc, dt)
            assert _ecms_cost(ecms, r, dm, soc, dt) == pytest.approx(best, rel=1e-9, abs=1e-12), k
            ties += 1
        soc += float(r.dsoc[0, d])
    assert same + ties == st.n
    assert same >= st.n - 3          # a tie is the exception: the test is not vacuous
    assert np.ptp(prices) > 0.01     # and the price did adapt (the SOC moved)
    # the run's price as the MPC reports it: the prices recorded above, exactly; with the balance
    # law also the training price, the root of the made-up rate (2.45: linear, so the root's
    # interpolation is exact to round-off), and lambda at the last step, A-ECMS's twin's
    price = mpc.report()["price"]
    assert price["law"] == law
    assert (price["s_first"], price["s_end"], price["s_min"], price["s_max"]) == (
        prices[0], prices[-1], min(prices), max(prices))
    if law == "balance":
        assert price["lambda_train"] == pytest.approx(2.45, abs=1e-12)
        assert price["lambda_end"] == pytest.approx(ecms.balance.lam, rel=1e-9)


def test_priced_terminal_keeps_the_shape_and_prices_the_present_soc(ctx300):
    """A hand-made shape (per-pattern quadratics plus a cubic in SOC, about the nominal SOC_0):
    around the present SOC the priced terminal's slope is the price -s C V_oc / (Q_lhv J1max)
    (A-ECMS's, in V-units per unit SOC), and its curvature is the shape's at the SOC shifted by
    the run's SOC_0 against the nominal one. Checked by finite differences of ``values``
    (step 1e-4 SOC on a quadratic: exact up to round-off, tolerance 1e-6 relative)."""
    from emtmpc.control.mpc import CausalTerminal

    grid = np.linspace(0.3, 0.8, 501)
    curv = np.array([400.0, 900.0, 1600.0])                  # V-units per SOC^2, per pattern
    # + a cubic: the curvature depends on SOC (curv + 12000 (SOC - 0.5)), so the shift shows
    phi = (0.5 * curv[:, None] * (grid[None, :] - 0.5) ** 2 + 2000.0 * (grid[None, :] - 0.5) ** 3
           - 30.0 * grid[None, :])
    shape = CausalTerminal(grid, phi)
    m = ctx300.model
    jm = j1_max(ctx300.vehicle_cfg.objective)
    term = PricedTerminal(shape, ECMSParams(2.0, 40.0, 0.0), m, jm, level="ecms")
    term.reset(0.42)                                      # a run starting 0.08 below nominal
    s = term.advance(0.40, 1.0, pattern_end=1)
    assert s == pytest.approx(2.0 + 40.0 * 0.02, rel=1e-12)   # the PI law, closed form
    h = 1e-4
    socs = 0.40 + np.array([-h, 0.0, h])
    v = term.values(0, 20, 1, socs)
    price = -s * m.battery.capacity_as * float(m.battery.v_oc(0.40)) / (m.engine.lhv_j_per_g * jm)
    assert (v[2] - v[0]) / (2 * h) == pytest.approx(price, rel=1e-6)
    # the shape is piecewise linear on its grid (interpolated): its curvature over +-h around a
    # grid point is the quadratic's to O(grid step / h) -- compare over a wider stencil instead
    H2 = 0.01
    v2 = term.values(0, 20, 1, 0.40 + np.array([-H2, 0.0, H2]))
    # at the shifted SOC 0.40 + (0.5 - 0.42) = 0.48: 900 - 240 = 660 (unshifted it would be -300)
    assert (v2[2] - 2 * v2[1] + v2[0]) / H2 ** 2 == pytest.approx(curv[1] + 12000.0 * (0.48 - 0.5), rel=1e-3)


def test_priced_terminal_with_shape_soc_adds_the_shapes_rise_from_soc0(ctx300):
    """``shape_soc``: the applied price is the law's s(t) plus the shape's own rise of the price
    from SOC_0 to the present SOC. On a shape that is exactly quadratic in SOC, with the slope
    table's cells 0.001 wide, the shape's slope at x is the quadratic's derivative c (x - 0.5) + b
    to round-off (a difference quotient of a quadratic is exact at the cell's midpoint, and linear
    between midpoints it is the same line), so the rise is the closed form
    (c (x_now - 0.5) + b) / k(SOC_now) - (c (x_0 - 0.5) + b) / k(SOC_0), k(SOC) = -C V_oc(SOC) /
    (Q_lhv J1max), x = SOC + (0.5 - SOC_0). The law is a constant s0 (kp = ki = 0), so nothing
    else moves the price; at SOC_0 the rise is zero, and the terminal's slope at the present SOC
    is the applied price's (finite difference, tolerance 1e-6 relative as above). Without
    ``shape_soc`` the price is s0 wherever the SOC is."""
    from emtmpc.control.mpc import CausalTerminal

    m = ctx300.model
    bat = m.battery
    jm = j1_max(ctx300.vehicle_cfg.objective)

    def k(soc):
        return -bat.capacity_as * float(bat.v_oc(soc)) / (m.engine.lhv_j_per_g * jm)

    # in price units at the nominal SOC: a factor 2.45 at 0.5, falling by 1-3 per unit SOC
    b = 2.45 * k(0.5)
    curv = -np.array([1.0, 2.0, 3.0]) * k(0.5)
    grid = np.linspace(0.3, 0.8, 501)
    phi = 0.5 * curv[:, None] * (grid[None, :] - 0.5) ** 2 + b * grid[None, :]
    shape = CausalTerminal(grid, phi)

    soc0 = 0.45
    term = PricedTerminal(shape, ECMSParams(2.4, 0.0, 0.0), m, jm, level="ecms", shape_soc=True)
    plain = PricedTerminal(shape, ECMSParams(2.4, 0.0, 0.0), m, jm, level="ecms")
    term.reset(soc0)
    plain.reset(soc0)
    assert term.advance(soc0, 1.0, pattern_end=2) == pytest.approx(2.4, abs=1e-12)
    for soc, pat in ((0.38, 2), (0.52, 0), (0.33, 1)):
        x_now, x_0 = soc + 0.5 - soc0, 0.5
        rise = (curv[pat] * (x_now - 0.5) + b) / k(soc) - (curv[pat] * (x_0 - 0.5) + b) / k(soc0)
        s = term.advance(soc, 1.0, pattern_end=pat)
        assert s == pytest.approx(2.4 + rise, rel=1e-9)
        assert plain.advance(soc, 1.0, pattern_end=pat) == 2.4
        assert (rise > 0) == (soc < soc0)       # charge is worth more below SOC_0 (a convex shape)
        h = 1e-4
        v = term.values(0, 20, pat, soc + np.array([-h, 0.0, h]))
        assert (v[2] - v[0]) / (2 * h) == pytest.approx(s * k(soc), rel=1e-6)


def _law_pair(law, n, soc0):
    """A-ECMS with the time-to-go ``law`` and the priced linear terminal with it, both told the
    run's length ``n`` and reset at ``soc0``; with the ECMS config whose clip both apply."""
    from emtmpc.config import load_vehicle
    from emtmpc.model import EMTModel

    m = EMTModel.from_config(load_vehicle())
    ecfg = load_ecms_config()
    ecms = TimeToGoECMS(m, ecfg, law, n_stages=n)
    term = PricedTerminal(None, ECMSParams(law.s0, 0.0, 0.0), m, 1.0, ecms_cfg=ecfg, law=law)
    term.set_run_length(n)
    ecms.reset(soc0)
    term.reset(soc0)
    return ecfg, ecms, term


def test_time_to_go_law_is_its_closed_form():
    """s_k = clip(s0 + gain (SOC_0 - SOC_k) / max((n - k) dt, tau_min), s_min, s_max), written out,
    for A-ECMS with the law and for the priced terminal, stage for stage; the run's length
    unknown: tau_default in place of the time to go. Exact arithmetic on both sides (the same
    operations), so equality to 1e-12 relative."""
    law = TimeToGoParams(s0=2.3, gain=2e4, tau_min_s=50.0, tau_default_s=900.0)
    n, dt, soc0 = 120, 2.0, 0.5
    ecfg, ecms, term = _law_pair(law, n, soc0)
    rng = np.random.default_rng(3)
    clipped = 0
    for k in range(n):
        soc = soc0 + float(rng.uniform(-0.03, 0.03))
        want = 2.3 + 2e4 * (soc0 - soc) / max((n - k) * dt, 50.0)
        clipped += not ecfg.s_min < want < ecfg.s_max
        want = min(max(want, ecfg.s_min), ecfg.s_max)
        assert ecms.equivalence_factor(soc, dt) == pytest.approx(want, rel=1e-12)
        assert term.advance(soc, dt) == pytest.approx(want, rel=1e-12)
    assert clipped > 0          # the end's large gain reaches the clip: the clip is exercised
    term.set_run_length(None)
    term.reset(soc0)
    assert term.advance(0.49, dt) == pytest.approx(2.3 + 2e4 * 0.01 / 900.0, rel=1e-12)


def test_time_to_go_gain_cap_is_its_closed_form():
    """With a gain cap c the P gain is min(gain / max(tau, tau_min), c): written out, stage for
    stage, for A-ECMS with the law and for the priced terminal. The cap binds once the time to go
    is below gain / c (here 2e4 / 40 = 500 s, i.e. the last 250 of 400 stages at 2 s), so both
    branches run. Same operations on both sides: equality to 1e-12 relative."""
    law = TimeToGoParams(s0=2.3, gain=2e4, tau_min_s=50.0, tau_default_s=900.0, gain_cap=40.0)
    n, dt, soc0 = 400, 2.0, 0.5
    ecfg, ecms, term = _law_pair(law, n, soc0)
    rng = np.random.default_rng(5)
    capped = 0
    for k in range(n):
        soc = soc0 + float(rng.uniform(-0.01, 0.01))
        gain = 2e4 / max((n - k) * dt, 50.0)
        capped += gain > 40.0
        want = min(max(2.3 + min(gain, 40.0) * (soc0 - soc), ecfg.s_min), ecfg.s_max)
        assert ecms.equivalence_factor(soc, dt) == pytest.approx(want, rel=1e-12)
        assert term.advance(soc, dt) == pytest.approx(want, rel=1e-12)
    assert 0 < capped < n       # both branches


def test_the_price_is_tuned_on_the_shapes_training_set(tmp_path):
    """Issue 19 step 1a: the priced MPC's A-ECMS tuning (or the time-to-go law's) is declared on
    the same training cycles as the cost-to-go's shape: ``MPCOptions.train``, else the cycles an
    exported ``causal_file`` was trained on. Declarations only (nothing is tuned here)."""
    from emtmpc.calibration import setup_from_context
    from emtmpc.control.mpc import CausalTerminal
    from emtmpc.control.mpc.controller import MPCOptions
    from emtmpc.control.rule import load_rule_config
    from emtmpc.control.setup import BalanceTuningNeed, CostToGoNeed, ECMSTuningNeed, PriceTuningNeed

    setup = setup_from_context(make_context("reference"), load_rule_config(), objective="fuel")
    train = ("hwfet_tracked", "us06_tracked")
    shape, price = MPCOptions(train=train).needs(setup)         # the shipped charge-balance law
    assert isinstance(shape, CostToGoNeed) and isinstance(price, BalanceTuningNeed)
    assert shape.train == train and price.train == train
    from emtmpc.control.mpc import load_mpc_config

    cfg = load_mpc_config()
    assert price.gains == tuple(cfg.price_balance_gain_values)     # the config's grids reach the tuner
    assert price.caps == tuple(cfg.price_balance_cap_values) and price.offset_max == cfg.price_offset_max
    _, price = MPCOptions(train=train, overrides={"price_law": "time-to-go"}).needs(setup)
    assert isinstance(price, PriceTuningNeed) and price.train == train
    caps = tuple(cfg.price_gain_cap_values)
    assert caps and price.caps == caps                        # the config's cap grid reaches the tuner
    _, price = MPCOptions(train=train, overrides={"price_law": "pi"}).needs(setup)
    assert isinstance(price, ECMSTuningNeed) and price.train == train
    grid = np.linspace(0.3, 0.8, 11)
    f = CausalTerminal(grid, np.zeros((3, 11)), {"trained_on": ["udds_tracked", "hwfet_tracked"]}).save(
        tmp_path / "c.npz")
    shape, price = MPCOptions(causal_file=str(f)).needs(setup)
    assert shape.file == str(f) and price.train == ("udds_tracked", "hwfet_tracked")
    assert MPCOptions().needs(setup)[1].train is None        # the default set, excluded by content


def test_a_prebuilt_strategy_prepares_no_calibration(monkeypatch):
    """Issue 19 step 1b: a strategy object handed to the controller node is run as built; the
    spec's own calibration (here A-ECMS's tuning) is not computed for nothing."""
    from emtmpc.calibration import ecms as ecms_cal
    from emtmpc.sim.build import build_controller_node
    from emtmpc.sim.spec import RunSpec

    def boom(*a, **k):
        raise AssertionError("tuned although the strategy was prebuilt")

    monkeypatch.setattr(ecms_cal, "tune_on", boom)
    ctx = make_context("reference")
    ecms = ECMSController(ctx.model, load_ecms_config(), ECMSParams(2.4, 50.0, 0.0))
    node = build_controller_node(RunSpec(cycle="reference", strategy="ecms", objective="fuel"), ctx,
                                 strategy=ecms)
    assert node.strategy is ecms
    with pytest.raises(AssertionError):     # the monkeypatch acts on the spec's own path
        build_controller_node(RunSpec(cycle="reference", strategy="ecms", objective="fuel"), ctx)


@pytest.mark.parametrize("seed", range(4))
def test_price_curve_is_the_brute_force_argmin(seed):
    """The charge-balance law's stage curve (a lower-hull walk) against the brute-force argmin
    over every point at every price: the same minimum (to 1e-12), on random point sets with
    repeated SOC increments (ties in x) and with a single point."""
    rng = np.random.default_rng(seed)
    prices = price_grid(1.0, 5.0)
    for n in (1, 2, 7, 60, 400):
        x = np.round(rng.normal(size=n), 1 if seed % 2 else 6)        # seed 1, 3: many equal x
        cost = rng.normal(size=n)
        k = float(rng.uniform(0.1, 3.0))
        got = price_curve(x, cost, k, prices)
        brute = (cost[:, None] - prices[None, :] * k * x[:, None]).min(axis=0)
        at_got = np.array([cost[x == g].min() - p * k * g for g, p in zip(got, prices, strict=True)])
        assert np.all(np.isin(got, x))
        np.testing.assert_allclose(at_got, brute, rtol=0, atol=1e-12)
        assert np.all(np.diff(got) >= 0)      # a dearer charge never charges less


def test_charge_balance_price_is_its_closed_form():
    """With a training rate linear in the price, r(p) = a (p - p0), and a past whose D_past is
    linear too, D(p) = b (p - p1), lambda is the root of b (p - p1) + tau a (p - p0), i.e.
    (b p1 + tau a p0) / (b + tau a) (exact on the grid's linear interpolation); and s adds the
    offset and the residual's gain, min(g / max(tau, tau_min), cap) (SOC_0 + D(lambda) - SOC)."""
    prices = price_grid(1.0, 5.0)
    a, p0, b, p1 = 2e-4, 2.45, 0.03, 2.7
    law = BalanceParams(offset=0.05, gain=5000.0, tau_min_s=100.0, rate=tuple(a * (prices - p0)),
                        price_lo=1.0, gain_cap=30.0)
    cb = ChargeBalance(law, 1.0, 5.0)
    cb.reset(0.5)
    assert cb.balance_price(600.0) == pytest.approx(p0, abs=1e-12)      # no past: the training price
    cb.d_past[:] = b * (prices - p1)
    for tau, soc in ((600.0, 0.48), (50.0, 0.52), (3000.0, 0.5)):
        lam = (b * p1 + tau * a * p0) / (b + tau * a)
        assert cb.balance_price(tau) == pytest.approx(lam, abs=1e-9)
        want = lam + 0.05 + min(5000.0 / max(tau, 100.0), 30.0) * (0.5 + b * (lam - p1) - soc)
        assert cb.factor(soc, tau) == pytest.approx(min(max(want, 1.0), 5.0), abs=1e-9)


def test_charge_balance_prior_pools_the_runs_own_rate_in_closed_form():
    """With the prior weight T0 the future's rate is (T0 r(p) + D(p)) / (T0 + t): for the linear
    r and D above, lambda solves D(p) + tau (T0 r(p) + D(p)) / (T0 + t) = 0, i.e.
    (w b p1 + v a p0) / (w b + v a) with w = 1 + tau / (T0 + t), v = tau T0 / (T0 + t). Without a
    past it is the training price whatever T0; T0 = inf is the law without the prior, exactly; a
    shorter T0 moves lambda towards the run's own balancing price p1."""
    prices = price_grid(1.0, 5.0)
    a, p0, b, p1 = 2e-4, 2.45, 0.03, 2.7
    rate = tuple(a * (prices - p0))

    def law(t0: float) -> ChargeBalance:
        cb = ChargeBalance(BalanceParams(offset=0.0, gain=5000.0, tau_min_s=100.0, rate=rate, price_lo=1.0,
                                         prior_s=t0), 1.0, 5.0)
        cb.reset(0.5)
        return cb

    assert law(3000.0).balance_price(600.0, 0.0) == pytest.approx(p0, abs=1e-12)
    prev = None
    for t0 in (math.inf, 3000.0, 600.0):
        cb, ref = law(t0), law(math.inf)
        cb.d_past[:] = ref.d_past[:] = b * (prices - p1)
        tau, t = 600.0, 900.0
        w, v = (1.0, tau) if math.isinf(t0) else (1 + tau / (t0 + t), tau * t0 / (t0 + t))
        lam = (w * b * p1 + v * a * p0) / (w * b + v * a)
        got = cb.balance_price(tau, t)
        assert got == pytest.approx(lam, abs=1e-9)
        if math.isinf(t0):
            assert got == ref.balance_price(tau)         # bit for bit the law without the prior
        else:
            assert p0 < prev < got < p1                  # nearer the run's own price as T0 shrinks
        prev = got
        # a run's step k of n, 1 s each: tau = n - k left, t = k driven (step 900 of 1500 here)
        assert cb.factor_at(0.49, 900, 1500, 1.0) == cb.factor(0.49, tau, t)
