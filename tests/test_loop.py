"""Closed loop (issue 5): bookkeeping, determinism, robustness, causality, outputs.

Most tests run on the first 200 s of the reference cycle (written to a temporary CSV) to stay
fast; the SOC-window test runs the whole reference cycle once.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _util import short_cycle

from emtmpc.calibration import setup_from_context
from emtmpc.context import make_context
from emtmpc.control import make_controller
from emtmpc.control.preview import PerfectPreview, PredictedPreview, slice_stages
from emtmpc.control.rule import RuleConfig, RuleController
from emtmpc.cycles import Stages
from emtmpc.errors import ConfigError
from emtmpc.messages import Command
from emtmpc.sim.loop import run_on_context
from emtmpc.sim.metrics import energy_balance
from emtmpc.sim.plant import Plant

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
METRIC_KEYS = {"fuel_g", "fuel_l", "soc_final", "fuel_equiv_g", "soc_rms_dev", "cost_v",
               "j_mean_per_pattern", "time_per_pattern_s", "pattern_share", "shortfall_energy_kwh",
               "shortfall_s", "constraint_violations", "controller_errors", "fallbacks", "sources",
               "step_time_ms"}


@pytest.fixture(scope="module")
def short_ctx(tmp_path_factory):
    return make_context(short_cycle(tmp_path_factory.mktemp("cyc"), 200))


@pytest.fixture(scope="module")
def rule_run(short_ctx):
    return run_on_context(short_ctx, "rule")


def _without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in ("step_time_ms", "startup_ms")}


# ------------------------------------------------------------------------ bookkeeping
def test_energy_balance_closes(rule_run):
    # P_e = P_d + P_c + P_S + P' is an identity of the model at every evaluated point (eq 2 with
    # every loss in P'), so the cycle sums agree to rounding: rtol 1e-9.
    eb = energy_balance(rule_run)
    assert eb["engine"] > 0
    assert eb["engine"] == pytest.approx(eb["sinks"], rel=1e-9)
    assert abs(eb["residual_rel"]) < 1e-9


def test_soc_and_fuel_bookkeeping_against_the_model(rule_run, short_ctx):
    tr, m = rule_run.trace, short_ctx.model
    # SOC trace = SOC_0 + cumulative dSOC (quasi-static plant: the model's own update);
    # a cumulative sum of ~200 terms of 1e-4: atol 1e-12.
    np.testing.assert_allclose(tr.soc_next, rule_run.soc0 + np.cumsum(tr.dsoc), rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.soc[1:], tr.soc_next[:-1], rtol=0, atol=0)
    # Independent re-evaluation: the whole applied trajectory through the model at once
    # (vectorised) must give the same fuel, battery power and SOC change as the loop.
    s = short_ctx.stages
    op = m.evaluate(s.v, s.force, s.p_c, tr.soc, tr.w_e, tr.t_e, short_ctx.dt)
    np.testing.assert_allclose(op.fuel_rate, tr.fuel_rate, rtol=1e-12, atol=0)
    np.testing.assert_allclose(op.p_s, tr.p_s, rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(op.dsoc, tr.dsoc, rtol=1e-12, atol=1e-18)
    fuel_g = float(np.sum(op.fuel_rate) * short_ctx.dt)
    assert rule_run.metrics["fuel_g"] == pytest.approx(fuel_g, rel=1e-12)
    # diesel 0.835 kg/L (vehicle config)
    assert rule_run.metrics["fuel_l"] == pytest.approx(fuel_g / 1000.0 / 0.835, rel=1e-12)
    # SOC correction: the cycle's marginal value of charge (emtmpc.calibration.accounting; its value is
    # tested against the DP in test_accounting.py) times the charge used
    from emtmpc.calibration.accounting import charge_value

    d = rule_run.metrics
    lam = charge_value(short_ctx).g_per_soc
    assert 1e4 < lam < 1e5                     # g per unit SOC: ~100-300 g/kWh of ~100 kWh
    assert d["fuel_equiv_g"] == pytest.approx(d["fuel_g"] + lam * (0.5 - d["soc_final"]), rel=1e-12)


def test_balance_with_engine_lag_and_rc_battery(short_ctx):
    res = run_on_context(short_ctx, RuleController(short_ctx.model),
                         plant={"engine_lag": True, "rc_battery": True})
    eb = energy_balance(res)
    assert eb["engine"] == pytest.approx(eb["sinks"], rel=1e-9)   # identity per point, as above
    # RC battery: SOC by coulomb counting of the RC current
    np.testing.assert_allclose(np.diff(np.concatenate(([0.5], res.trace.soc_next))),
                               res.trace.i_batt * short_ctx.dt / short_ctx.model.battery.capacity_as,
                               rtol=0, atol=1e-12)


# ------------------------------------------------------------------------ determinism
def test_rule_is_deterministic(short_ctx, rule_run):
    again = run_on_context(short_ctx, "rule")
    a = json.dumps(_without_timing(rule_run.metrics), sort_keys=True)
    b = json.dumps(_without_timing(again.metrics), sort_keys=True)
    assert a == b
    np.testing.assert_array_equal(rule_run.trace.t_e, again.trace.t_e)


# ------------------------------------------------------------------------ robustness
class _Flaky:
    name = "flaky"

    def __init__(self, model, every: int = 3) -> None:
        self.rule = RuleController(model)
        self.every = every

    def reset(self, soc0: float) -> None:
        self.rule.reset(soc0)

    def step(self, obs, preview):
        if obs.k % self.every == 0:
            raise RuntimeError("solver exploded")
        if obs.k % self.every == 1:
            return Command(w_e=float("nan"), t_e=1.0, source="flaky")  # not a finite command
        return self.rule.step(obs, preview)


def test_controller_that_raises_is_survived(short_ctx):
    res = run_on_context(short_ctx, _Flaky(short_ctx.model))
    n = short_ctx.n
    expected = len(range(0, n, 3)) + len(range(1, n, 3))
    assert res.metrics["controller_errors"] == expected
    assert res.metrics["fallbacks"]["fallback-rule"] == expected
    assert res.trace.n == n and np.all(np.isfinite(res.trace.fuel_rate))


def test_demand_beyond_capability_is_shortfall(tmp_path):
    # 60 % grade at 20-30 km/h, accelerating: ~ 55 t * 9.81 * sin(31 deg) * 7 m/s > 1.9 MW,
    # far beyond the 1.15 MW engine + 220 kW battery.
    rows = ["t_s,speed_kmh,resistance_coeff,grade_pct,p_elec_kw"]
    for i in range(8):
        rows.append(f"{i},{20 + 1.5 * i:.1f},0.2,60,150")
    path = tmp_path / "wall.csv"
    path.write_text("\n".join(rows) + "\n")
    ctx = make_context(path)
    res = run_on_context(ctx, "rule")
    m = res.metrics
    assert m["shortfall_energy_kwh"] > 0.1
    assert m["shortfall_s"] == ctx.n
    assert m["controller_errors"] == 0
    eb = energy_balance(res)
    assert eb["driving"] + eb["shortfall"] == pytest.approx(eb["driving_demand"], rel=1e-9)


def test_plant_projects_bad_commands(short_ctx):
    plant = Plant(short_ctx.model)
    plant.reset(0.5)
    for cmd in (Command(w_e=float("nan"), t_e=float("inf")), Command(w_e=1e6, t_e=-50.0),
                Command(w_e=300.0, t_e=1e6)):
        st = plant.step(cmd, 5.0, 2e4, 5e4, 1.0)
        assert st.projected and st.violation
        assert short_ctx.model.engine.w_min <= st.w_e <= short_ctx.model.engine.w_max
        assert 0.0 <= st.t_e <= float(short_ctx.model.engine.t_max(st.w_e))
    # a feasible command is applied unchanged (a DP replay reproduces the DP)
    st = plant.step(Command(w_e=280.0, t_e=1200.0), 5.0, 2e4, 5e4, 1.0)
    assert not st.projected and st.w_e == 280.0 and st.t_e == 1200.0


def test_unknown_and_unavailable_strategies(short_ctx):
    setup = setup_from_context(short_ctx, RuleConfig())
    with pytest.raises(ConfigError, match=r"unknown strategy 'nope'.*rule"):
        make_controller("nope", setup)
    from emtmpc.control import StrategyEntry, register_strategy, unregister_strategy

    register_strategy(StrategyEntry("ghost", "emtmpc.control.no_such_module:make",
                                    "emtmpc.control.rule:RuleOptions", oracle=False, source="rule",
                                    label="ghost"))
    try:
        with pytest.raises(ConfigError, match="strategy 'ghost' is not available"):
            make_controller("ghost", setup)
    finally:
        unregister_strategy("ghost")


# ------------------------------------------------------------------------ causality
def test_predicted_preview_is_causal(short_ctx):
    s, k = short_ctx.stages, 80
    rng = np.random.default_rng(1)

    def altered(x):
        y = np.array(x, copy=True)
        y[k + 1:] = y[k + 1:] * rng.uniform(0.2, 3.0, y[k + 1:].shape) + 1.0
        return y.astype(x.dtype)

    other = Stages(dt=s.dt, v=altered(s.v), a=altered(s.a), f=altered(s.f),
                   grade_pct=altered(s.grade_pct), p_c=altered(s.p_c), force=altered(s.force),
                   p_d=altered(s.p_d), pattern=s.pattern[::-1].copy())
    other.pattern[: k + 1] = s.pattern[: k + 1]
    pp = PredictedPreview(20, short_ctx.model.longitudinal)
    a = pp.get(k, slice_stages(s, k + 1))
    b = pp.get(k, slice_stages(other, k + 1))
    for name in ("v", "a", "force", "p_d", "p_c", "pattern"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.v[0] == s.v[k] and a.p_d[0] == s.p_d[k]       # the current request is known
    with pytest.raises(ConfigError):                        # it refuses to be shown the future
        pp.get(k, slice_stages(s, k + 2))
    # the perfect preview does see the future, padded with the last stage
    perfect = PerfectPreview(s, 20)
    np.testing.assert_array_equal(perfect.get(k).v, s.v[k:k + 20])
    np.testing.assert_array_equal(perfect.get(s.n - 1).v, np.full(20, s.v[-1]))


def test_loop_runs_with_predicted_preview_and_ekf(short_ctx):
    # plant_options=None with a filter: the 1-RC plant battery, the model the EKF is built on
    res = run_on_context(short_ctx, RuleController(short_ctx.model), preview="predicted",
                         estimator="ekf", seed=3, **{"plant.sensor_noise": True})
    assert res.options["plant"]["rc_battery"] is True
    assert res.metrics["controller_errors"] == 0
    # noise 1 A / 0.5 V, 2 A bias, 1 % dropouts, exact initial SOC: the estimate stays within
    # 1 % SOC RMS over 200 s (issue 7 asks 0.5 % after 60 s; 1 % leaves margin for the seed)
    assert res.metrics["soc_est_rms_error"] < 0.01
    assert not np.array_equal(res.trace.soc_est, res.trace.soc)


# ------------------------------------------------------------------------ rule on the reference
def test_rule_keeps_soc_in_window_on_reference():
    ctx = make_context("reference")
    res = run_on_context(ctx, "rule")
    m = res.metrics
    bat = ctx.model.battery
    assert bat.soc_min <= m["soc_min"] and m["soc_max"] <= bat.soc_max
    assert m["constraint_violations"]["soc_outside_window_s"] == 0
    assert abs(m["soc_final"] - 0.5) <= 0.05           # charge sustaining (issue 5)
    assert m["shortfall_energy_kwh"] < 0.01            # the rule delivers the cycle


# ------------------------------------------------------------------------ CLI: JSON and plots
def _run_cli(argv: list[str]) -> int:
    from emtmpc.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    return int(exc.value.code or 0)


def test_compare_writes_json_and_plots(tmp_path, capsys):
    cyc = short_cycle(tmp_path, 200)
    out = tmp_path / "out"
    code = _run_cli(["compare", "--cycle", str(cyc), "--strategies", "rule", "--out", str(out),
                     "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    doc = json.loads(captured.out)
    assert doc == json.loads((out / "results.json").read_text())
    assert {"cycle", "vehicle", "strategies", "reference"} <= set(doc)
    assert doc["cycle"] == "ref200" and doc["vehicle"] == "heavy_tracked"
    assert doc["reference"]["paper_dp_l"] == 68.69 and doc["reference"]["paper_rule_l"] == 81.38
    assert set(doc["strategies"]) == {"rule"}
    metrics = doc["strategies"]["rule"]
    assert set(metrics) >= METRIC_KEYS
    assert set(metrics["j_mean_per_pattern"]) == {"low", "medium", "high"}
    assert all(set(v) == {"J1", "J2", "J3"} for v in metrics["j_mean_per_pattern"].values() if v)
    assert metrics["sources"] == {"rule": 200} and metrics["fallbacks"] == {}
    assert set(metrics["step_time_ms"]) == {"median", "p99", "max"}
    assert metrics["startup_ms"] >= 0
    for name in ("soc.png", "powers.png", "engine_map.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE
        assert len(data) > 10_000, name
    assert not list(out.glob(".*tmp"))  # no temporary file left behind


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert _run_cli(["compare", "--strategies", "rule,nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown strategy 'nope'" in err and len(err.strip().splitlines()) == 1
    assert _run_cli(["simulate", "--strategy", "rule", "--cycle", "no_such_cycle"]) == 2
    assert "no_such_cycle" in capsys.readouterr().err


@pytest.mark.parametrize("args,needle", [
    (["compare", "--bogus"], "No such option: --bogus"),
    (["dp", "--soc-grid", "abc"], "--soc-grid"),
    (["bench", "mpc", "--horizons", "x"], "--horizons 'x'"),
    (["bench", "mpc", "--horizons", "0"], "1..500"),
])
def test_cli_usage_errors_exit_2_without_traceback(args, needle):
    """Usage errors (unknown option, wrong type) come from typer's click, whichever it is (the
    click package or typer's vendored copy): one message, exit 2, no traceback. Run as a real
    process so that the console script's own handling is what is tested."""
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", *args],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr
