"""Evidence that the DP is correct: exhaustive enumeration on tiny problems, V*(0) against the
rolled-out cost, grid refinement, artifact hashing."""

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from dp_offline import DPSettings, artifact, build_problem, solve
from dp_offline.solver import terminal_cost
from emtmpc.config import load_vehicle
from emtmpc.errors import ArtifactError, ConfigError
from emtmpc.model import EMTModel
from emtmpc.objectives import comprehensive, j1_max, normalised_from_point

CFG = load_vehicle()
M = EMTModel.from_config(CFG)


def tiny_stages(n: int, seed: int):
    rng = np.random.default_rng(seed)
    v = rng.uniform(3.0, 15.0, n)
    a = rng.uniform(-0.8, 0.8, n)
    f = rng.uniform(0.03, 0.12, n)
    force = M.longitudinal.force(v, a, f)
    return SimpleNamespace(n=n, dt=1.0, v=v, a=a, f=f, force=force, p_d=force * v,
                           p_c=rng.uniform(20e3, 180e3, n), pattern=np.zeros(n, dtype=np.int8))


def exact_stage_cost(prob, k, soc, d):
    """Stage cost straight from the model and the objectives module (not the kernel): V of
    eq (16) in mode multi, fuel / J1max alone in mode fuel (no SOC term)."""
    st, s = prob.stages, prob.settings
    op = M.evaluate(st.v[k], st.force[k], st.p_c[k], soc, prob.w_e[d], prob.t_e[d], 1.0)
    if s.mode == "fuel":
        cost = float(op.fuel_rate) / j1_max(CFG.objective)
    else:
        jn = normalised_from_point(op, soc, CFG.objective, M.battery.soc0, 1.0)
        cost = float(comprehensive(jn, prob.weights[k]))
    cost += s.shortfall_penalty_per_kw * float(op.shortfall) / 1e3
    return cost, float(op.soc_next), bool(prob.feasible[k, d]) and int(op.mask) == 0


def enumerate_best(prob, n, soc0):
    """Exhaustive enumeration of every decision sequence from ``soc0`` with the terminal
    penalty written out (the DP's final window as a closed form)."""
    s = prob.settings
    best, best_seq = np.inf, None
    for seq in itertools.product(range(prob.w_e.size), repeat=n):
        soc, total, ok = soc0, 0.0, True
        for k, d in enumerate(seq):
            c, soc, feas = exact_stage_cost(prob, k, soc, d)
            if not feas:
                ok = False
                break
            total += c
        if ok:
            total += s.terminal_penalty_per_soc * max(abs(soc - (prob.soc0 + s.final_offset)) - s.final_window, 0.0)
            if total < best:
                best, best_seq = total, seq
    return best, best_seq


@pytest.mark.parametrize("n,seed,mode", [(3, 0, "multi"), (4, 1, "multi"), (5, 2, "multi"),
                                         (3, 0, "fuel"), (4, 1, "fuel")])
def test_dp_equals_exhaustive_enumeration(n, seed, mode):
    stages = tiny_stages(n, seed)
    weights = np.tile([0.3, 0.3, 0.4], (n, 1))
    settings = DPSettings(soc_points=20001, n_speed=3, n_torque=3, final_window=0.2, mode=mode)
    prob = build_problem(M, stages, weights, CFG.objective, settings)
    sol = solve(prob)
    soc0 = M.battery.soc0
    best, best_seq = enumerate_best(prob, n, soc0)
    assert best_seq is not None
    v0 = float(np.interp(soc0, prob.soc_grid, sol.value[0]))
    # The DP's value at SOC_0 equals the enumerated optimum. Tolerance 1e-5 relative: the
    # kernel compares in float32 (~1e-7 per stage) and interpolates on a 20001-point grid
    # (h = 2.5e-5; the cost-to-go is smooth in SOC over these few stages).
    assert v0 == pytest.approx(best, rel=1e-5, abs=1e-6)
    # And the DP's own decisions, replayed exactly, reach the same cost.
    soc, total = soc0, 0.0
    for k in range(n):
        d, _ = sol.decide(k, soc)
        c, soc, _ = exact_stage_cost(prob, k, soc, d)
        total += c
    assert total == pytest.approx(best, rel=1e-5, abs=1e-6)


def braking_stages(n: int, seed: int):
    """Hard braking (1-2 MW at the sprockets) with light traction in between."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(8.0, 16.0, n)
    a = np.where(np.arange(n) % 2 == 0, rng.uniform(-3.0, -2.0, n), rng.uniform(0.0, 0.3, n))
    f = rng.uniform(0.03, 0.06, n)
    force = M.longitudinal.force(v, a, f)
    return SimpleNamespace(n=n, dt=1.0, v=v, a=a, f=f, force=force, p_d=force * v,
                           p_c=rng.uniform(20e3, 60e3, n), pattern=np.zeros(n, dtype=np.int8))


@pytest.mark.parametrize("soc_start,mode", [(0.7995, "fuel"), (0.7995, "multi"), (0.799, "fuel")])
def test_dp_braking_at_the_top_of_the_window_equals_enumeration(soc_start, mode):
    """Braking near SOC 0.8: the kernel's regeneration limit (what the battery may take, the
    rest shed to the friction brake) against exhaustive enumeration through the numpy model.
    Before the model fix every decision of such a stage was infeasible (value BIG)."""
    n = 4
    stages = braking_stages(n, 7)
    weights = np.tile([0.3, 0.3, 0.4], (n, 1))
    # final window 0.54..0.94 (centre 0.74, half-width 0.2): never binding here
    settings = DPSettings(soc_points=20001, n_speed=3, n_torque=3, final_window=0.2,
                          final_offset=0.24, mode=mode)
    prob = build_problem(M, stages, weights, CFG.objective, settings)
    sol = solve(prob)
    best, best_seq = enumerate_best(prob, n, soc_start)
    assert best_seq is not None and best < 1e3
    v0 = float(np.interp(soc_start, prob.soc_grid, sol.value[0]))
    # 1e-5 relative as in the unconstrained enumeration test (float32 kernel, 20001-point grid);
    # the kernel's regeneration limit aims 2e-7 SOC below 0.8 (float32 margin), worth < 1e-5
    assert v0 == pytest.approx(best, rel=1e-5, abs=1e-5)
    soc, total = soc_start, 0.0
    for k in range(n):
        d, _ = sol.decide(k, soc)
        c, soc, feas = exact_stage_cost(prob, k, soc, d)
        assert feas and soc <= M.battery.soc_max + 1e-12
        total += c
    assert total == pytest.approx(best, rel=1e-5, abs=1e-5)


def test_fuel_mode_stage_cost_carries_no_soc_terms(reference_dp):
    """Mode fuel prices neither the SOC change (gamma1) nor the SOC deviation (gamma2): the
    kernel's SOC coefficients are zero and its per-decision constant is dt * fuel / J1max."""
    ctx, _ = reference_dp
    prob = build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective,
                         DPSettings(mode="fuel"))
    for k in (0, 400, 900):
        idx, a = prob.stage_args(k)
        assert a.fuel_coef_dsoc == 0.0 and a.gamma2_coef == 0.0
        assert a.a2pd == 0.0 and a.a3pc == 0.0
        ok = prob.feasible[k, idx] & (prob.shortfall[k, idx] == 0)
        # exact: the same two float64 operations
        np.testing.assert_array_equal(a.c0[ok], (1.0 * (prob.fuel[k, idx] / prob.j1max))[ok])


def test_no_nan_or_inf_and_infeasible_states_are_finite():
    stages = tiny_stages(6, 3)
    prob = build_problem(M, stages, np.tile([0.67, 0.27, 0.06], (6, 1)), CFG.objective,
                         DPSettings(soc_points=101, n_speed=5, n_torque=5))
    sol = solve(prob)
    assert np.all(np.isfinite(sol.value))
    # near the window edges only some decisions keep SOC inside: still finite values
    assert np.all(sol.value[0] < 1e7)


def test_terminal_window_penalty_shape():
    prob = build_problem(M, tiny_stages(3, 0), np.tile([1.0, 0, 0], (3, 1)), CFG.objective,
                         DPSettings(soc_points=1001, n_speed=3, n_torque=3, final_window=0.01))
    tc = terminal_cost(prob)
    inside = np.abs(prob.soc_grid - 0.5) <= 0.01 - 1e-12
    assert np.all(tc[inside] == 0.0)
    assert np.all(tc[~inside] >= 0.0) and tc[0] > 0 and tc[-1] > 0


def test_settings_are_validated():
    with pytest.raises(ConfigError, match=r"'soc_points' = 5: .*greater than or equal to 11"):
        DPSettings(soc_points=5)
    with pytest.raises(ConfigError, match=r"'mode' = 'cheap': Input should be 'multi' or 'fuel'"):
        DPSettings(mode="cheap")
    with pytest.raises(ConfigError, match=r"unknown key 'soc_point'.*did you mean 'soc_points'"):
        DPSettings(soc_point=501)


@pytest.fixture(scope="module")
def reference_dp():
    from emtmpc.context import make_context
    ctx = make_context("reference")
    return ctx, solve(build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective))


def test_value_at_stage0_equals_rolled_out_cost(reference_dp):
    from emtmpc.control.replay import DPReplay
    from emtmpc.sim.loop import run_on_context
    ctx, sol = reference_dp
    res = run_on_context(ctx, DPReplay(sol))
    v0 = float(np.interp(ctx.soc0, sol.problem.soc_grid, sol.value[0]))
    # Interpolation error of the 1001-point grid accumulated over 1486 stages; measured ~3e-6
    # relative, bound 1e-4.
    assert res.metrics["cost_v"] == pytest.approx(v0, rel=1e-4)
    lo, hi = ctx.soc0 - 0.01, ctx.soc0 + 0.01
    assert lo - 1e-9 <= res.metrics["soc_final"] <= hi + 1e-9


def _numpy_full_scan(prob, k, v_next):
    """Bellman minimisation of stage k over every (SOC, feasible decision) pair in float64
    numpy, eq (11) from the battery model: the reference for the kernel's float32 branch and
    bound."""
    _idx, a = prob.stage_args(k)
    b = prob.battery_window()
    bat = prob.model.battery
    g = prob.soc_grid
    soc = g[:, None]
    pm = prob.p_smax[:, None]
    ps = a.p_s[None, :]
    # regeneration limit: the current that ends the stage at the kernel's target SOC (soc_max
    # less its float32 margin) written out, I = (target - SOC) C / dt, P = V_oc I + R I^2; a
    # braking decision above it charges that much, but not less than with B's recovery shed
    i_cap = (b.soc_regen - soc) * b.cap_as / a.dt
    cap = np.minimum(b.p_ch_max, bat.v_oc(soc) * i_cap + bat.r(soc) * i_cap ** 2)
    ps = np.where(ps > cap, np.maximum(cap, a.p_floor[None, :]), ps)
    over = np.maximum(-pm - ps, 0.0)
    dsoc = bat.dsoc(ps + over, soc, a.dt)
    s1 = soc + dsoc
    cost = (a.c0[None, :] + a.a2pd / (a.pemax[None, :] + pm) + a.a3pc / (a.pab[None, :] + pm)
            + a.p_discharge_pen * over + a.fuel_coef_dsoc * dsoc + np.interp(s1, g, v_next)
            + a.gamma2_coef * (soc - b.soc0) ** 2)
    cost = np.where((s1 >= b.soc_lo) & (s1 <= b.soc_hi), cost, np.inf)
    return cost.min(axis=1), cost


def test_branch_and_bound_kernel_equals_float64_full_scan(reference_dp):
    """The kernel prunes decisions by a lower bound; at stages across the reference cycle
    (including the last ones, where V* is steep from the final-SOC penalty) its minimum equals
    a float64 full scan, and the decision it picks costs the same to float32 accuracy."""
    from dp_offline.kernel import SocStates, stage_min
    _ctx, sol = reference_dp
    prob = sol.problem
    g = prob.soc_grid
    for k in (0, 300, 700, 1100, 1400, prob.n - 5, prob.n - 1):
        ref, cost = _numpy_full_scan(prob, k, sol.value[k + 1])
        idx, terms = prob.stage_args(k)
        best, arg, nev = stage_min(SocStates(g, prob.v_oc, prob.r_b, prob.p_smax),
                                   sol.value[k + 1], prob.value_grid(), terms,
                                   prob.battery_window())
        ok = np.isfinite(ref) & (ref < 1e5)
        # float32 inner loop: values O(1e3) resolved to ~1e-4 (measured 1.5e-5 relative)
        np.testing.assert_allclose(best[ok], ref[ok], rtol=1e-4, atol=1e-3)
        picked = cost[np.flatnonzero(ok), arg[ok]]
        np.testing.assert_allclose(picked, ref[ok], rtol=1e-4, atol=1e-3)
        assert nev < g.size * idx.size          # it did prune


def test_artifact_roundtrip_and_hash_refusal(reference_dp, tmp_path):
    ctx, sol = reference_dp
    path = artifact.save(tmp_path / "v.npz", sol, ctx)
    value, _grid, meta = artifact.load(path, expect=artifact.expectations(ctx, sol.problem.weights))
    assert np.array_equal(value, sol.value) and meta["mode"] == "multi"
    other = np.array(sol.problem.weights, copy=True)
    other[0] = [1.0, 0.0, 0.0]
    with pytest.raises(ArtifactError, match="weights_hash"):
        artifact.load(path, expect=artifact.expectations(ctx, other))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ArtifactError, match="not a DP value-function artifact"):
        artifact.load(bad)


def test_grid_refinement_changes_fuel_little():
    """SOC 501 -> 1001 -> 2001 and decision grid x2 change fuel by < 0.5 % (issue 4 (c))."""
    from emtmpc.context import make_context
    from emtmpc.control.replay import DPReplay
    from emtmpc.sim.loop import run_on_context
    ctx = make_context("reference")
    fuel = {}
    for name, s in {"501": DPSettings(soc_points=501), "1001": DPSettings(),
                    "2001": DPSettings(soc_points=2001),
                    "dec2": DPSettings(n_speed=37, n_torque=41)}.items():
        sol = solve(build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, s))
        fuel[name] = run_on_context(ctx, DPReplay(sol)).metrics["fuel_equiv_g"]
    ref = fuel["1001"]
    for f in fuel.values():
        assert abs(f - ref) <= 0.005 * ref, fuel


def test_dp_v_cost_is_no_worse_than_every_other_strategy(reference_dp):
    """Evidence (d): on the same cycle and model (quasi-static plant, true SOC) no other strategy
    that also ends inside the final-SOC window reaches a lower V-cost than the DP. Strategies:
    rule-based, the DP of mode fuel, the oracle MPC (its terminal cost is this DP's V*)."""
    import dataclasses

    from emtmpc.calibration import setup_from_context
    from emtmpc.calibration.artifact import stages_hash
    from emtmpc.control.mpc import MPCOracleOptions, make_oracle_mpc
    from emtmpc.control.replay import DPReplay
    from emtmpc.control.rule import load_rule_config
    from emtmpc.control.setup import OracleInput
    from emtmpc.sim.loop import run_on_context

    ctx, sol = reference_dp
    # the oracle MPC's setup: the declared oracle input carries this DP solution
    setup = dataclasses.replace(setup_from_context(ctx, load_rule_config()),
                                oracle=OracleInput(ctx.stages, stages_hash(ctx.stages), solution=sol))
    dp = run_on_context(ctx, DPReplay(sol)).metrics
    others = {
        "rule": run_on_context(ctx, "rule").metrics,
        "dp-fuel": run_on_context(ctx, "dp-fuel").metrics,
        "mpc-oracle": run_on_context(ctx, make_oracle_mpc(setup, MPCOracleOptions()),
                                     preview="perfect").metrics,
    }
    lo, hi = ctx.soc0 - 0.01, ctx.soc0 + 0.01
    for name, m in others.items():
        assert lo - 1e-9 <= m["soc_final"] <= hi + 1e-9, name     # same end condition as the DP
        # 1e-4 relative: 30x the DP's measured interpolation error (previous test); a strategy
        # with off-grid decisions may beat the gridded DP by at most that much.
        assert dp["cost_v"] <= m["cost_v"] + 1e-4 * abs(dp["cost_v"]), name
    # and the fuel-mode DP burns the least SOC-corrected fuel of them all, corrected with its own
    # marginal value of charge (emtmpc.calibration.accounting). 0.1 %: the correction is first order and
    # V*_fuel(0, .) is linear around SOC_0 to 1.3 % in slope over +-0.05 (docs/dp.md), so for
    # |dSOC| <= 0.01 the second-order error is < 0.01 * 0.013 * 12400 g ~ 2 g of ~45 kg
    from dp_offline import run
    from emtmpc.calibration.accounting import fuel_equiv_g, value_from_solution
    lam = value_from_solution(run(ctx, DPSettings(mode="fuel")))
    eq = {name: fuel_equiv_g(m["fuel_g"], ctx.soc0, m["soc_final"], lam) for name, m in others.items()}
    for name in ("rule", "mpc-oracle"):
        assert eq["dp-fuel"] <= eq[name] * 1.001, (name, eq)
