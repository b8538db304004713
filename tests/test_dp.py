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
from emtmpc.objectives import comprehensive, normalised_from_point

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
    """Stage cost straight from the model and the objectives module (not the kernel)."""
    st, s = prob.stages, prob.settings
    op = M.evaluate(st.v[k], st.force[k], st.p_c[k], soc, prob.w_e[d], prob.t_e[d], 1.0)
    jn = normalised_from_point(op, soc, CFG.objective, M.battery.soc0, 1.0)
    cost = float(comprehensive(jn, prob.weights[k])) + s.shortfall_penalty_per_kw * float(op.shortfall) / 1e3
    return cost, float(op.soc_next), bool(prob.feasible[k, d]) and int(op.mask) == 0


@pytest.mark.parametrize("n,seed", [(3, 0), (4, 1), (5, 2)])
def test_dp_equals_exhaustive_enumeration(n, seed):
    stages = tiny_stages(n, seed)
    weights = np.tile([0.3, 0.3, 0.4], (n, 1))
    settings = DPSettings(soc_points=20001, n_speed=3, n_torque=3, final_window=0.2)
    prob = build_problem(M, stages, weights, CFG.objective, settings)
    sol = solve(prob)
    soc0 = M.battery.soc0
    best = np.inf
    best_seq = None
    D = prob.w_e.size
    for seq in itertools.product(range(D), repeat=n):
        soc, total, ok = soc0, 0.0, True
        for k, d in enumerate(seq):
            c, soc, feas = exact_stage_cost(prob, k, soc, d)
            if not feas:
                ok = False
                break
            total += c
        if ok and total < best:
            best, best_seq = total, seq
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
    with pytest.raises(ConfigError, match="soc_points=5 outside"):
        DPSettings(soc_points=5)
    with pytest.raises(ConfigError, match="mode 'cheap' unknown"):
        DPSettings(mode="cheap")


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
    idx, a = prob.stage_args(k)
    bat = prob.model.battery
    g = prob.soc_grid
    soc = g[:, None]
    pm = prob.p_smax[:, None]
    ps = a["p_s"][None, :]
    over = np.maximum(-pm - ps, 0.0)
    dsoc = bat.dsoc(ps + over, soc, a["dt"])
    s1 = soc + dsoc
    cost = (a["c0"][None, :] + a["a2pd"] / (a["pemax"][None, :] + pm) + a["a3pc"] / (a["pab"][None, :] + pm)
            + a["p_discharge_pen"] * over + a["fuel_coef_dsoc"] * dsoc + np.interp(s1, g, v_next)
            + a["gamma2_coef"] * (soc - a["soc0"]) ** 2)
    cost = np.where((s1 >= a["soc_lo"]) & (s1 <= a["soc_hi"]), cost, np.inf)
    return cost.min(axis=1), cost


def test_branch_and_bound_kernel_equals_float64_full_scan(reference_dp):
    """The kernel prunes decisions by a lower bound; at stages across the reference cycle
    (including the last ones, where V* is steep from the final-SOC penalty) its minimum equals
    a float64 full scan, and the decision it picks costs the same to float32 accuracy."""
    from dp_offline.kernel import stage_min
    ctx, sol = reference_dp
    prob = sol.problem
    g = prob.soc_grid
    for k in (0, 300, 700, 1100, 1400, prob.n - 5, prob.n - 1):
        ref, cost = _numpy_full_scan(prob, k, sol.value[k + 1])
        idx, args = prob.stage_args(k)
        best, arg, nev = stage_min(g, prob.v_oc, prob.r_b, prob.p_smax, sol.value[k + 1],
                                   float(g[0]), float(g[1] - g[0]), g.size, **args)
        ok = np.isfinite(ref) & (ref < 1e5)
        # float32 inner loop: values O(1e3) resolved to ~1e-4 (measured 1.5e-5 relative)
        np.testing.assert_allclose(best[ok], ref[ok], rtol=1e-4, atol=1e-3)
        picked = cost[np.flatnonzero(ok), arg[ok]]
        np.testing.assert_allclose(picked, ref[ok], rtol=1e-4, atol=1e-3)
        assert nev < g.size * idx.size          # it did prune


def test_artifact_roundtrip_and_hash_refusal(reference_dp, tmp_path):
    ctx, sol = reference_dp
    path = artifact.save(tmp_path / "v.npz", sol, ctx)
    value, grid, meta = artifact.load(path, expect=artifact.expectations(ctx, sol.problem.weights))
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
    from emtmpc.control.replay import DPReplay
    from emtmpc.context import make_context
    from emtmpc.sim.loop import run_on_context
    ctx = make_context("reference")
    fuel = {}
    for name, s in {"501": DPSettings(soc_points=501), "1001": DPSettings(),
                    "2001": DPSettings(soc_points=2001),
                    "dec2": DPSettings(n_speed=37, n_torque=41)}.items():
        sol = solve(build_problem(ctx.model, ctx.stages, ctx.weights, ctx.vehicle_cfg.objective, s))
        fuel[name] = run_on_context(ctx, DPReplay(sol)).metrics["fuel_equiv_g"]
    ref = fuel["1001"]
    for name, f in fuel.items():
        assert abs(f - ref) <= 0.005 * ref, fuel


def test_dp_v_cost_is_no_worse_than_every_other_strategy(reference_dp):
    """Evidence (d): on the same cycle and model (quasi-static plant, true SOC) no other strategy
    that also ends inside the final-SOC window reaches a lower V-cost than the DP. Strategies:
    rule-based, the DP of mode fuel, the oracle MPC (its terminal cost is this DP's V*)."""
    from emtmpc.control.mpc import make_oracle_mpc
    from emtmpc.control.replay import DPReplay
    from emtmpc.sim.loop import run_on_context

    ctx, sol = reference_dp
    dp = run_on_context(ctx, DPReplay(sol)).metrics
    others = {
        "rule": run_on_context(ctx, "rule").metrics,
        "dp-fuel": run_on_context(ctx, "dp-fuel").metrics,
        "mpc-oracle": run_on_context(ctx, make_oracle_mpc(ctx, {"solution": sol}), preview="perfect").metrics,
    }
    lo, hi = ctx.soc0 - 0.01, ctx.soc0 + 0.01
    for name, m in others.items():
        assert lo - 1e-9 <= m["soc_final"] <= hi + 1e-9, name     # same end condition as the DP
        # 1e-4 relative: 30x the DP's measured interpolation error (previous test); a strategy
        # with off-grid decisions may beat the gridded DP by at most that much.
        assert dp["cost_v"] <= m["cost_v"] + 1e-4 * abs(dp["cost_v"]), name
    # and the fuel-mode DP burns the least SOC-corrected fuel of them all (its own objective is
    # J1, whose SOC terms the correction approximates: 0.5 % margin)
    for name in ("rule", "mpc-oracle"):
        assert others["dp-fuel"]["fuel_equiv_g"] <= others[name]["fuel_equiv_g"] * 1.005, name
