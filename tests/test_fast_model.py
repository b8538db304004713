"""The compiled grid kernel (emtmpc.model.fast) against the numpy model EMTModel.evaluate.

Tolerances. Both compute the same equations in float64; the kernel hoists row-only and
column-only terms and writes ``|w|**3`` as ``|w|*|w|*|w|`` (numpy's ``power`` is libm ``pow`` or
SVML depending on the host), so values may differ by a few ulp of the largest term of a sum.
Powers are ~1e5..1e6 W, hence rtol 1e-9 with atol 1e-6 W (1e-12 W relative to a MW) and, for
dsoc (~1e-3), atol 1e-15. The shortfall round-off rule zeroes residues below
``1e-6 |p_d_demand| + 1e-6``; an ulp-level difference can only move a value across that
threshold, so shortfall gets that threshold as its atol. The mask must be identical: its
comparisons carry 1e-9/1e-12 margins that absorb ulp differences.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import emtmpc.config
from emtmpc.model import EMTModel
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
)
from emtmpc.model.fast import FastGrid, evaluate_grid, pack

CFG = emtmpc.config.load_vehicle()
M = EMTModel.from_config(CFG)
# the same vehicle with J2's deliverable engine reserve (P_emax capped by machine A)
M_DELIVERABLE = EMTModel.from_config(CFG.model_copy(update={
    "objective": CFG.objective.model_copy(update={"engine_reserve": "deliverable"})}))
ENG = M.engine
ALL_BITS = (ENGINE_SPEED | ENGINE_TORQUE | A_SPEED | A_TORQUE | B_SPEED | B_GEN_LIMIT | BATT_CHARGE
            | BATT_DISCHARGE | SOC_WINDOW)
FIELDS = ("dsoc", "fuel_rate", "p_emax", "p_amax", "p_bmax", "p_s")
ATOL = {"dsoc": 1e-15, "fuel_rate": 1e-12, "p_emax": 1e-6, "p_amax": 1e-6, "p_bmax": 1e-6,
        "p_s": 1e-6}


def mpc_grid(n_speed, n_torque):
    """The MPC's decision grid (engine speed x torque fraction of full load)."""
    w = np.linspace(ENG.w_min, ENG.w_max, n_speed)
    u = np.linspace(0.0, 1.0, n_torque)
    W, U = np.meshgrid(w, u, indexing="ij")
    W = W.ravel()
    return W, U.ravel() * ENG.t_max(W)


def wild_grid(rng, n):
    """Decisions incl. speeds below idle / above max (full-load curve clamping of np.interp),
    exact curve knots, negative torque and torque above full load."""
    w = rng.uniform(0.6 * ENG.w_min, 1.08 * ENG.w_max, n)
    w[: ENG.curve_w.size] = ENG.curve_w            # exact knots: np.interp's knot rule
    w[ENG.curve_w.size] = ENG.w_min - 1e-3
    w[ENG.curve_w.size + 1] = ENG.w_max + 1e-3
    u = rng.uniform(-0.05, 1.1, n)
    u[::7] = 1.0                                   # exactly at full load: inside the 1e-9 margin
    u[3::7] = 0.0
    return w, u * ENG.t_max(w)


def demands(rng, h):
    """Sprocket speed, force, electric load: standstill, crawl, cruise, overspeed; hard braking
    to traction beyond the powertrain's capability."""
    v = rng.uniform(0.0, 28.0, h)            # > ~21.5 m/s: machine B overspeed
    v[rng.random(h) < 0.15] = 0.0            # standstill
    v[rng.random(h) < 0.05] = 1e-12          # numerically at rest (w_out <= 1e-9)
    v[rng.random(h) < 0.1] = rng.uniform(0.0, 1.0)
    kind = rng.integers(0, 4, h)
    force = np.select([kind == 0, kind == 1, kind == 2],
                      [rng.uniform(-4.0e5, -1e3, h),          # braking, up to ~0.7 g
                       rng.uniform(0.0, 1.5e5, h),            # moderate traction
                       rng.uniform(1.5e5, 6.0e5, h)],         # beyond capability
                      rng.uniform(-2e4, 2e4, h))              # coasting near zero
    p_c = rng.uniform(0.0, 2.2e5, h)
    p_c[rng.random(h) < 0.1] = 0.0
    return v, force, p_c


def reference(v, force, p_c, soc, w_e, t_e, dt, model=M):
    return model.evaluate(v[:, None], force[:, None], p_c[:, None], soc, w_e[None, :], t_e[None, :], dt,
                      limit_discharge=True)


def assert_same(res, op):
    for name in FIELDS:
        np.testing.assert_allclose(getattr(res, name), getattr(op, name), rtol=1e-9,
                                   atol=ATOL[name], err_msg=name)
    sf_tol = 1e-6 * np.abs(op.p_d_demand) + 1e-6
    np.testing.assert_array_less(np.abs(res.shortfall - op.shortfall),
                                 1e-9 * np.abs(op.shortfall) + sf_tol + 1e-12, err_msg="shortfall")
    np.testing.assert_allclose(res.p_smax, op.p_smax, rtol=1e-9, atol=1e-6, err_msg="p_smax")
    np.testing.assert_array_equal(res.mask, op.mask, err_msg="mask")
    assert res.mask.dtype == np.int32


SOCS = [0.3, 0.3 + 2e-4, 0.8, 0.8 - 2e-4, 0.5, 0.31, 0.79, 0.2, 0.9, 0.0, 1.0, -0.05, 1.05]


@pytest.mark.parametrize("seed", range(12))
def test_kernel_equals_numpy_model_on_random_grids(seed):
    rng = np.random.default_rng(seed)
    grids = [mpc_grid(13, 17), mpc_grid(19, 21), wild_grid(rng, 257)]
    seen = 0
    n_charge_limited = n_discharge_limited = n_window_limited = 0
    for model in (M, M_DELIVERABLE):
        for w_e, t_e in grids:
            fg = FastGrid(model, w_e, t_e)
            for soc in SOCS + list(rng.uniform(0.28, 0.82, 4)):
                v, force, p_c = demands(rng, 24)
                dt = float(rng.choice([1.0, 0.5, 2.0, 30.0]))
                res = fg(v, force, p_c, soc, dt)
                op = reference(v, force, p_c, soc, w_e, t_e, dt, model)
                assert_same(res, op)
                seen |= int(np.bitwise_or.reduce(op.mask, axis=None))
                moving = op.w_out > 1e-9
                regen = float(model.regen_limit(soc, dt))
                n_charge_limited += int(np.count_nonzero(
                    np.isclose(op.p_s, M.battery.p_ch_max, rtol=1e-9) & (op.t_b < 0)))
                if 0 < regen < M.battery.p_ch_max:     # the SOC window limits regeneration
                    n_window_limited += int(np.count_nonzero(
                        np.isclose(op.p_s, regen, rtol=1e-9) & (op.t_b < 0)))
                n_discharge_limited += int(np.count_nonzero(
                    np.isclose(op.p_s, -op.p_smax, rtol=1e-9) & (op.t_b > 0) & moving))
    # the sample exercises every branch of the model
    assert seen == ALL_BITS, f"bits never hit: {ALL_BITS & ~seen:#x}"
    assert n_charge_limited > 0 and n_discharge_limited > 0 and n_window_limited > 0


def test_evaluate_grid_function_matches_wrapper_and_model():
    rng = np.random.default_rng(99)
    w_e, t_e = wild_grid(rng, 64)
    v, force, p_c = demands(rng, 16)
    params, bits = pack(M)
    out = evaluate_grid(params, bits, v, force, p_c, 0.45, w_e, t_e, 1.0)
    res = FastGrid(M, w_e, t_e)(v, force, p_c, 0.45, 1.0)
    names = ("dsoc", "fuel_rate", "p_emax", "p_amax", "p_bmax", "p_smax", "shortfall", "mask", "p_s")
    for name, a in zip(names, out):
        np.testing.assert_array_equal(a, getattr(res, name), err_msg=name)   # same compiled code
    assert_same(res, reference(v, force, p_c, 0.45, w_e, t_e, 1.0))
    assert isinstance(res.p_smax, float)


rows = st.tuples(
    # v [m/s]; speeds below 1e-12 are covered by test_speeds_numerically_at_rest
    st.one_of(st.sampled_from([0.0, 1e-12, 1e-9]), st.floats(1e-6, 1.0), st.floats(1e-6, 30.0)),
    st.one_of(st.floats(-5e5, -1.0), st.floats(-1e4, 1e4), st.floats(1.0, 7e5)),  # force [N]
    st.floats(0.0, 2.5e5))                                                        # p_c [W]


@settings(max_examples=150, deadline=None)
@given(st.lists(rows, min_size=1, max_size=12),
       st.one_of(st.floats(0.25, 0.85), st.sampled_from([0.3, 0.8, 0.3 + 1e-4, 0.8 - 1e-4])),
       st.sampled_from([0.5, 1.0, 2.0]),
       st.integers(0, 2**31 - 1))
def test_kernel_equals_numpy_model_hypothesis(rs, soc, dt, seed):
    v, force, p_c = (np.array(x, dtype=float) for x in zip(*rs))
    w_e, t_e = wild_grid(np.random.default_rng(seed), 40)
    res = FastGrid(M, w_e, t_e)(v, force, p_c, soc, dt)
    assert_same(res, reference(v, force, p_c, soc, w_e, t_e, dt))


def test_speeds_numerically_at_rest():
    """Speeds of 1e-300 m/s are standstill (w_out <= 1e-9) in both. The numpy model's
    ``Machine.torque_for_p_elec`` is evaluated on the whole batch once any point is charge
    limited and its ``-c / w`` fallback overflows for such speeds (a RuntimeWarning outside its
    errstate, which only silences divide/invalid); the value is discarded, so ignore it here."""
    w_e, t_e = mpc_grid(13, 17)
    v = np.array([1e-300, 5e-324, 0.0, 1e-12, 1.0, 8.0])
    force = np.array([-1.0, -3e5, 2e5, -5e4, -1.0, -3e5])
    p_c = np.zeros(6)
    res = FastGrid(M, w_e, t_e)(v, force, p_c, 0.5, 1.0)
    with np.errstate(over="ignore"):
        op = reference(v, force, p_c, 0.5, w_e, t_e, 1.0)
    assert np.any(np.isclose(op.p_s[4:], M.battery.p_ch_max, rtol=1e-9))   # some are charge limited
    assert_same(res, op)


def test_pack_rejects_inconsistent_tables():
    from dataclasses import replace
    bad = replace(M, battery=replace(M.battery, ocv_v=M.battery.ocv_v[:-1]))
    with pytest.raises(ValueError, match="OCV"):
        pack(bad)


def test_wrapper_checks_shapes():
    w_e, t_e = mpc_grid(3, 3)
    fg = FastGrid(M, w_e, t_e)
    with pytest.raises(ValueError):
        fg(np.zeros(3), np.zeros(2), np.zeros(3), 0.5)
    with pytest.raises(ValueError):
        FastGrid(M, w_e, t_e[:-1])
