"""The PNG figures (issue 15): the helpers they are drawn from, and the files."""

from __future__ import annotations

import numpy as np
import pytest

from emtmpc.context import make_context
from emtmpc.plots import (
    PLOT_FILES,
    bsfc_map,
    dp_final_window,
    dwell_points,
    moving_average,
    run_facts,
    write_plots,
)
from emtmpc.resources import resolve
from emtmpc.sim.loop import run_on_context
from emtmpc.units import RAD_S_TO_RPM

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    lines = resolve("cycles", "reference").read_text().splitlines()
    path = tmp_path_factory.mktemp("cyc") / "ref200.csv"
    path.write_text("\n".join(lines[:202]) + "\n")
    ctx = make_context(path)
    return ctx, run_on_context(ctx, "rule")


def test_moving_average_against_a_loop():
    rng = np.random.default_rng(3)
    x = rng.normal(size=57)
    for window in (1, 2, 5, 15):
        got = moving_average(x, window)
        # brute force: the mean of the samples within the centred window that exist (an even
        # window reaches one sample further back than forward)
        half_lo, half_hi = (window - 1) - (window - 1) // 2, (window - 1) // 2
        ref = np.array([x[max(0, i - half_lo): i + half_hi + 1].mean() for i in range(x.size)])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)   # sums of ~15 terms: 1e-12


def test_dwell_points_weight_each_point_by_its_time():
    rpm_to_w = 1.0 / RAD_S_TO_RPM
    w = np.array([2000.0] * 10 + [3000.0] * 3 + [800.0] * 2) * rpm_to_w
    t = np.array([500.0] * 10 + [1000.0] * 3 + [0.0] * 2)
    p = dwell_points(w, t, dt=0.5)
    order = np.argsort(p["rpm"])
    # bins of 25 rpm x 25 N m: three occupied; times are count x dt exactly
    np.testing.assert_allclose(p["rpm"][order], [800.0, 2000.0, 3000.0], rtol=1e-12)
    np.testing.assert_allclose(p["torque_nm"][order], [0.0, 500.0, 1000.0], atol=1e-9)
    np.testing.assert_array_equal(p["seconds"][order], [1.0, 5.0, 1.5])
    np.testing.assert_array_equal(p["idle"][order], [True, False, False])
    assert p["seconds"].sum() == pytest.approx(15 * 0.5, rel=1e-12)   # the whole duration


def test_dwell_points_of_a_run_sum_to_the_cycle_duration(short):
    ctx, res = short
    p = dwell_points(res.trace.plant["w_e"], res.trace.plant["t_e"], res.dt)
    assert p["seconds"].sum() == pytest.approx(ctx.n * ctx.dt, rel=1e-12)
    assert p["seconds"].size < ctx.n          # the rule strategy revisits points


def test_bsfc_map_is_defined_below_full_load_only(short):
    ctx, _ = short
    m = bsfc_map(ctx.model)
    above = m["torque_nm"][:, None] > ctx.model.engine.t_max(m["rpm"] / RAD_S_TO_RPM)[None, :] + 1e-9
    assert np.all(np.isnan(m["bsfc"][above]))
    finite = m["bsfc"][np.isfinite(m["bsfc"])]
    # a diesel's best BSFC is 190-230 g/kWh (thermal efficiency 37-44 % at 42.8 MJ/kg);
    # at light load it rises far above: the map must span both
    assert 180.0 < finite.min() < 235.0 and finite.max() > 400.0


def test_dp_final_window_only_with_a_dp_run(short):
    _, res = short
    assert dp_final_window({"rule": res}) is None
    lo, hi = dp_final_window({"dp": res, "rule": res}, half_width=0.01)
    assert (lo, hi) == pytest.approx((res.soc0 - 0.01, res.soc0 + 0.01), abs=1e-15)
    facts = run_facts({"rule": res})
    assert facts["cycle"] == "ref200" and facts["estimator"] == "truth"
    assert facts["soc_window"] == pytest.approx((0.3, 0.8))   # configs/vehicle: SOC window


def test_write_plots_writes_three_pngs_and_no_parent_folders(short, tmp_path):
    ctx, res = short
    results = {"rule": res, "dp": res}       # a "dp" entry draws the DP final window too
    paths = write_plots(results, ctx.model, tmp_path / "out")
    assert [p.name for p in paths] == list(PLOT_FILES)
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 20_000   # a drawn figure, not a stub
    assert sorted(x.name for x in (tmp_path / "out").iterdir()) == sorted(PLOT_FILES)  # no temp files
    with pytest.raises(FileNotFoundError):
        write_plots(results, ctx.model, tmp_path / "missing" / "deeper")
    assert not (tmp_path / "missing").exists()
