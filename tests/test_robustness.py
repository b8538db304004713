"""A plant that is not the controller's model (issue 20): [plant.truth], the true-plant DP
reference, `emt robustness`.

Short cycles (the first 60-120 s of the reference cycle) keep every test to seconds; the CLI
tests run real processes.
"""

from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest
from _util import short_cycle

from emtmpc.config import load_vehicle
from emtmpc.context import make_context
from emtmpc.cycles import load_cycle
from emtmpc.errors import ConfigError
from emtmpc.sim.build import build_controller_node, build_plant_node
from emtmpc.sim.link import InProcessLink
from emtmpc.sim.loop import run_loop, simulate
from emtmpc.sim.plant import true_context
from emtmpc.sim.spec import PlantTruth, RunSpec, spec_from_dict

AGED = {"battery_capacity_scale": 0.8, "battery_resistance_scale": 1.3}


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = short_cycle(tmp_path_factory.mktemp("cyc"), 120)
    return RunSpec(cycle=str(path), objective="fuel"), make_context(path)


# ----------------------------------------------------------------------------- the truth table
@pytest.mark.parametrize("field", ["battery_capacity_scale", "battery_resistance_scale", "fuel_rate_scale",
                                   "mass_scale", "electric_load_scale"])
@pytest.mark.parametrize("value", [0.0, -0.5])
def test_a_scale_of_zero_or_below_is_refused_with_the_field_named(field, value):
    with pytest.raises(ConfigError) as err:
        spec_from_dict({"plant": {"truth": {field: value}}}, where="run.toml")
    msg = str(err.value)
    assert f"plant.truth.{field}" in msg and "greater than 0" in msg and "\n" not in msg


def test_an_unknown_truth_key_names_the_nearest_allowed_one():
    with pytest.raises(ConfigError) as err:
        spec_from_dict({"plant": {"truth": {"battery_capacity_scal": 0.8}}}, where="run.toml")
    msg = str(err.value)
    assert "unknown key 'plant.truth.battery_capacity_scal'" in msg
    assert "did you mean 'battery_capacity_scale'?" in msg


def test_a_soc_sensor_bias_needs_an_estimator_that_reads_the_soc_signal():
    spec_from_dict({"plant": {"truth": {"soc_sensor_bias": 0.02}}})            # estimator truth: fine
    spec_from_dict({"estimator": "fused", "plant": {"truth": {"soc_sensor_bias": 0.02}}})   # fused too
    for kind in ("ekf", "ukf"):                                                  # current and voltage only
        with pytest.raises(ConfigError) as err:
            spec_from_dict({"estimator": kind, "plant": {"truth": {"soc_sensor_bias": 0.02}}})
        assert "soc_sensor_bias" in str(err.value) and "current_bias_a" in str(err.value)


def test_no_truth_leaves_the_spec_hash_of_older_specs_unchanged():
    # truth None is left out of the canonical JSON: specs written before [plant.truth] keep their
    # hash (and a sweep its run keys)
    assert "truth" not in RunSpec().to_dict()["plant"]
    assert RunSpec().replace(**{"plant.truth": {}}).to_dict()["plant"]["truth"] == PlantTruth().model_dump()


def test_the_true_vehicle_is_the_calibrated_one_with_the_truth_applied(short):
    _, ctx = short
    truth = PlantTruth(battery_capacity_scale=0.8, battery_resistance_scale=1.3, ocv_offset_v=-5.0,
                       fuel_rate_scale=1.03, mass_scale=1.1)
    true = true_context(ctx, truth)
    nom = ctx.vehicle_cfg
    # an independent route for the scalar keys: the vehicle loader's own dotted overrides
    via_overrides = load_vehicle("heavy_tracked", {"battery.capacity_ah": nom.battery.capacity_ah * 0.8,
                                                   "vehicle.mass_kg": nom.vehicle.mass_kg * 1.1})
    # exact: the same one product of two floats on both routes
    assert true.vehicle_cfg.battery.capacity_ah == via_overrides.battery.capacity_ah
    assert true.vehicle_cfg.vehicle.mass_kg == via_overrides.vehicle.mass_kg
    rng = np.random.default_rng(0)
    soc = rng.uniform(0.3, 0.8, 50)
    # closed forms: R x 1.3 and V_oc - 5 V at every SOC; 1e-12: float round-off of one multiply
    np.testing.assert_allclose(true.model.battery.r(soc), 1.3 * ctx.model.battery.r(soc), rtol=1e-12)
    np.testing.assert_allclose(true.model.battery.v_oc(soc), ctx.model.battery.v_oc(soc) - 5.0, rtol=1e-12)
    eng = ctx.model.engine
    w = rng.uniform(eng.w_min, eng.w_max, 50)
    t = rng.uniform(0, 1, 50) * eng.t_max(w)
    # fuel map x 1.03 at every operating point (the Willans efficiency / 1.03); 1e-12: round-off
    np.testing.assert_allclose(true.model.engine.fuel_rate(w, t), 1.03 * eng.fuel_rate(w, t), rtol=1e-12)
    # the heavier vehicle needs more tractive force where it accelerates (m a grows by 10 %)
    acc = ctx.stages.a > 0.1
    assert np.all(true.stages.force[acc] > ctx.stages.force[acc])
    assert true_context(ctx, PlantTruth()) is ctx and true_context(ctx, PlantTruth(soc_sensor_bias=0.02)) is ctx


def test_a_truth_that_makes_the_vehicle_invalid_is_one_line_naming_the_truth(short):
    _, ctx = short
    with pytest.raises(ConfigError) as err:       # Willans e_max 0.46 / 0.6 = 0.77 > its limit 0.7
        true_context(ctx, PlantTruth(fuel_rate_scale=0.6))
    assert "plant.truth" in str(err.value) and "willans_e_max" in str(err.value)


# ----------------------------------------------------------------------------- the plant alone
def _reachable(root, limit: int = 200_000):
    seen: dict[int, object] = {}
    todo = [root]
    while todo and len(seen) < limit:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, (types.ModuleType, type, types.FunctionType,
                                                types.BuiltinFunctionType)):
            continue
        seen[id(obj)] = obj
        todo.extend(gc.get_referents(obj))
    return list(seen.values())


@pytest.mark.parametrize("strategy", ["rule", "mpc"])
def test_the_controller_nodes_model_is_untouched_by_the_truth(short, strategy):
    spec, ctx = short
    # objective paper: the causal MPC's cost-to-go is then the one tests/test_nodes.py trains on
    # the same short cycle (one training per cache)
    spec = spec.replace(strategy=strategy, objective="paper",
                        **{"plant.truth": {**AGED, "mass_scale": 1.1, "fuel_rate_scale": 1.03}})
    node = build_controller_node(spec, ctx)
    plant = build_plant_node(spec, ctx)
    run_loop(plant, InProcessLink(node))          # after a whole run, not only at construction
    # the plant runs on the true vehicle ... (1e-12: the Ah -> As conversion's round-off)
    assert plant.model.battery.capacity_as == pytest.approx(0.8 * ctx.model.battery.capacity_as, rel=1e-12)
    # ... the controller on the calibrated one: equal to a context loaded without any truth
    fresh = make_context(ctx.cycle.path)
    assert node.setup.model.battery.capacity_as == fresh.model.battery.capacity_as
    assert node.setup.model.longitudinal == fresh.model.longitudinal
    reach = _reachable(node)
    true_objects = {id(plant.ctx), id(plant.model), id(plant.ctx.vehicle_cfg), id(plant.model.battery),
                    id(plant.model.engine), id(plant.ctx.stages)}
    assert not [o for o in reach if id(o) in true_objects]
    cfgs = [o for o in reach if type(o).__name__ == "VehicleConfig"]
    assert cfgs and all(c == fresh.vehicle_cfg for c in cfgs)


def test_the_status_reports_the_announced_electric_load_and_the_biased_soc_sensor(short):
    spec, ctx = short
    spec = spec.replace(**{"plant.truth": {"electric_load_scale": 1.2, "soc_sensor_bias": 0.02}})
    plant = build_plant_node(spec, ctx)
    node = build_controller_node(spec, ctx)
    status = plant.reset()
    # the electric demand as the cycle file gives it, read independently of the stages
    p_c_file = load_cycle(ctx.cycle.path).p_elec_w[:-1]
    seen_p_c, soc_err = [], []
    while status is not None:
        seen_p_c.append(status.demand.p_c)
        soc_err.append(status.soc_true - plant.plant.soc)
        status = plant.step(node.step(status))
    np.testing.assert_array_equal(seen_p_c, p_c_file)                    # the announced load
    # what the plant drew: 1.2 x the file's; 1e-12: one multiply's round-off
    np.testing.assert_allclose(plant.record.plant["p_c"], 1.2 * p_c_file, rtol=1e-12)
    np.testing.assert_allclose(soc_err, 0.02, atol=1e-15)               # SOC + 0.02, exactly (round-off)


def test_an_identity_truth_reproduces_the_run_without_one(short):
    spec, ctx = short
    a = simulate(spec, ctx=ctx)
    b = simulate(spec.replace(**{"plant.truth": {}}), ctx=ctx)
    # bit-identical: a simulated run is deterministic, and the identity truth changes nothing
    np.testing.assert_array_equal(a.trace.soc_next, b.trace.soc_next)
    assert a.metrics["fuel_g"] == b.metrics["fuel_g"] and "true_dp" in b.metrics and "true_dp" not in a.metrics


# ----------------------------------------------------------------------------- the reference
def test_the_true_plant_dp_is_the_dp_replayed_on_a_controller_that_believes_the_truth(short):
    """Two routes to the DP of the aged plant: the run's own reference (the DP solved on the
    plant's true context, rolled out on the model), and the fuel-DP replay through the closed
    loop of a controller whose vehicle IS the aged one (vehicle_overrides change both sides)."""
    spec, ctx = short
    cap = ctx.vehicle_cfg.battery.capacity_ah * 0.8
    res = simulate(spec.replace(**{"plant.truth": {"battery_capacity_scale": 0.8}}), ctx=ctx)
    ref = res.metrics["true_dp"]
    believed = spec.replace(strategy="dp-fuel", **{"vehicle_overrides.battery.capacity_ah": cap})
    replay = simulate(believed)
    # same decisions on the same model: equal to round-off of the two summations (1e-9 relative)
    assert ref["dp_fuel_g"] == pytest.approx(replay.metrics["fuel_g"], rel=1e-9)
    assert ref["dp_soc_final"] == pytest.approx(replay.soc_final, abs=1e-9)
    # priced at the true plant's value of charge: the replay's own, computed on its (aged) context
    assert res.metrics["charge_value_g_per_kwh"] == pytest.approx(replay.metrics["charge_value_g_per_kwh"],
                                                                 rel=1e-12)
    nominal = simulate(spec.replace(**{"plant.truth": {}}), ctx=ctx).metrics["true_dp"]
    assert ref["dp_fuel_equiv_g"] != nominal["dp_fuel_equiv_g"]          # the truth reaches the DP


def test_a_fuel_map_scale_leaves_the_gap_of_a_fuel_blind_strategy_unchanged(short):
    """The rule never reads the fuel map, and a uniform scale of the fuel map moves neither the
    DP's argmin nor the value of charge's relation to fuel: fuel, DP and price all scale by 1.03,
    so the gap must not move. A property, computed through two independent runs."""
    spec, ctx = short
    g0 = simulate(spec.replace(**{"plant.truth": {}}), ctx=ctx).metrics
    g1 = simulate(spec.replace(**{"plant.truth": {"fuel_rate_scale": 1.03}}), ctx=ctx).metrics
    # the same trajectory, every fuel rate x 1.03 (1e-12: round-off of the sum over stages)
    assert g1["fuel_g"] == pytest.approx(1.03 * g0["fuel_g"], rel=1e-12)
    # 1e-3 points: the DP's near-tie decisions may break differently under the scaled values
    assert g1["gap_to_true_dp_pct"] == pytest.approx(g0["gap_to_true_dp_pct"], abs=1e-3)


def test_a_plant_only_scale_and_the_same_override_differ_for_an_mpc(short):
    spec, ctx = short
    # the oracle MPC: its terminal cost is the DP of the cycle under test (seconds), where the
    # causal one would train on every shipped cycle for each believed vehicle (minutes)
    spec = spec.replace(strategy="mpc-oracle")
    cap = ctx.vehicle_cfg.battery.capacity_ah * 0.8
    plant_only = simulate(spec.replace(**{"plant.truth": {"battery_capacity_scale": 0.8}}), ctx=ctx)
    believed = simulate(spec.replace(**{"vehicle_overrides.battery.capacity_ah": cap, "plant.truth": {}}))
    # the same physics on both plants; only the controller's belief differs
    # the same DP on the same true vehicle, built by two routes (1e-12: round-off)
    assert plant_only.metrics["true_dp"]["dp_fuel_g"] == pytest.approx(believed.metrics["true_dp"]["dp_fuel_g"],
                                                                       rel=1e-12)
    assert not np.array_equal(plant_only.trace.plant["t_e"], believed.trace.plant["t_e"])


# ----------------------------------------------------------------------------- the matrix
def test_the_shipped_matrix_has_the_issues_cases():
    from emtmpc.resources import resolve
    from emtmpc.robustness import load_cases

    m = load_cases(resolve("robustness", "default"))
    assert m.names == ["nominal", "aged", "capacity-20", "resistance+30", "resistance-20", "fuel-map+3",
                       "fuel-map-3", "mass+10", "mass-10", "electric-load+20", "soc-bias+2", "soc-bias-2",
                       "ekf-start-10"]
    by = {c.name: c for c in m.cases}
    assert by["aged"].truth == PlantTruth(**AGED)
    assert by["soc-bias-2"].truth.soc_sensor_bias == -0.02
    assert by["ekf-start-10"].estimator == "ekf" and by["ekf-start-10"].soc0_guess == pytest.approx(0.4)


def test_a_soc_bias_case_runs_the_commands_estimator_if_it_reads_the_soc_signal():
    from emtmpc.resources import resolve
    from emtmpc.robustness import build_sweep, case_estimator, load_cases

    m = load_cases(resolve("robustness", "default"))
    by = {c.name: c for c in m.cases}
    # no case of the shipped file pins the ideal sensor: --estimator fused reaches the SOC biases
    assert by["soc-bias+2"].estimator is None and by["soc-bias-2"].estimator is None
    assert case_estimator(by["soc-bias+2"], "fused") == "fused"
    assert case_estimator(by["soc-bias+2"], "ekf") == "truth"       # ekf never reads the SOC signal
    assert case_estimator(by["nominal"], "ekf") == "ekf"
    assert case_estimator(by["ekf-start-10"], "fused") == "ekf"    # a case's own estimator wins
    for est, want in (("fused", "fused"), ("ekf", "truth"), ("truth", "truth")):
        sweep = build_sweep(m, "reference", ["rule"], estimator=est)
        got = {r.spec.name: r.spec.estimator for r in sweep.runs}
        assert got["soc-bias-2:rule"] == want and got["ekf-start-10:rule"] == "ekf"
        assert got["aged:rule"] == est


def _rec(case, strategy, gap, cs=True, dp=1000.0, **kw):
    return {"case": case, "strategy": strategy, "status": "ok", "gap_to_true_dp": gap, "charge_sustaining": cs,
            "controller_errors": 0, "infeasible_stages": 0, "fallback_stages": 0, "dp_fuel_equiv_g": dp, **kw}


def test_the_targets_are_judged_as_the_issue_states_them():
    from emtmpc.robustness import check_targets

    recs = [_rec("nominal", "mpc", 1.0), _rec("nominal", "ecms", 2.0),
            _rec("aged", "mpc", 2.5, dp=1010.0), _rec("aged", "ecms", 2.4, dp=1010.0),
            _rec("x", "mpc", 1.5, cs=False), _rec("x", "ecms", 1.5, controller_errors=3)]
    t = {d["target"].split(" (")[0].split(":")[0]: d for d in check_targets(recs)}
    holds = {k: v["holds"] for k, v in t.items()}
    # by hand: x/ecms has errors; x/mpc not CS; aged/mpc 2.5 > 1.0 + 1.0; aged: 2.5 > 2.4 + 0.05;
    # means 5.0/3 < 5.9/3; the aged DP 1010 differs from 1000
    assert list(holds.values()) == [False, False, False, False, True, True]
    assert "x/ecms" in next(iter(t.values()))["detail"] and "aged" in list(t.values())[3]["detail"]


def test_the_heatmap_is_drawn_from_the_records(tmp_path):
    from emtmpc.robustness import heatmap_png, matrix_arrays

    recs = [_rec("nominal", "mpc", 1.0), _rec("nominal", "rule", 5.0), _rec("aged", "mpc", 1.2, cs=False),
            {**_rec("aged", "rule", None), "status": "error"}]
    cases, strategies, gap, cs = matrix_arrays(recs)
    assert cases == ["nominal", "aged"] and strategies == ["mpc", "rule"]
    np.testing.assert_array_equal(gap, [[1.0, 5.0], [1.2, np.nan]])
    np.testing.assert_array_equal(cs, [[True, True], [False, True]])
    png = heatmap_png({"records": recs, "cycle": "c", "estimator": "truth"}, tmp_path / "m.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_report_page_holds_the_heatmap_the_targets_and_every_record(tmp_path):
    from emtmpc.report import write_robustness_report
    from emtmpc.robustness import check_targets

    recs = [_rec("nominal", "mpc", 1.0), _rec("nominal", "ecms", 0.5), _rec("aged", "mpc", 1.2, cs=False),
            _rec("aged", "ecms", 0.6, dp=1001.0)]
    html = write_robustness_report(tmp_path / "m.html", {"records": recs, "targets": check_targets(recs),
                                                        "cycle": "c", "matrix": "m"}).read_text()
    assert 'id="plot-robustness"' in html and "<script src=" not in html          # offline
    assert html.count("<tr><td>") == len(recs) + len(check_targets(recs))         # a row each
    assert "FAILS" in html and "1.2*" in html                                     # MPC not CS in aged


# ----------------------------------------------------------------------------- the CLI
def _emt(*args, cwd, timeout=300):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, "-c", "from emtmpc.cli import main; main()", *args],
                          capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout)


BAD = {
    "unknown-field": ('[[cases]]\nname = "a"\ntruth = {}\nestimatr = "ekf"\n', "did you mean 'estimator'?"),
    "unknown-truth": ('[[cases]]\nname = "a"\ntruth = { mass_scal = 1.1 }\n', "did you mean 'mass_scale'?"),
    "zero-scale": ('[[cases]]\nname = "a"\ntruth = { battery_capacity_scale = 0 }\n',
                   "cases[0] ('a'): key 'truth.battery_capacity_scale' = 0"),
    "duplicate": ('[[cases]]\nname = "a"\n[[cases]]\nname = "b"\n[[cases]]\nname = "a"\n',
                  "duplicate case name 'a'"),
    "empty": ('name = "x"\n', "the matrix is empty"),
    "invalid-true-vehicle": ('[[cases]]\nname = "a"\ntruth = { fuel_rate_scale = 0.6 }\n',
                             "case 'a', strategy 'rule': plant.truth {'fuel_rate_scale': 0.6} gives a true vehicle"),
    "bias-with-ekf": ('[[cases]]\nname = "a"\ntruth = { soc_sensor_bias = 0.02 }\nestimator = "ekf"\n',
                      "cases[0] ('a'): truth.soc_sensor_bias = 0.02 biases the SOC signal that estimators "
                      "'truth' and 'fused' read"),
}


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_case_file_is_one_line_and_exit_2_before_any_run(tmp_path, kind):
    text, expect = BAD[kind]
    cases = tmp_path / "cases.toml"
    cases.write_text(text)
    out = tmp_path / "m.csv"
    p = _emt("robustness", "--cases", str(cases), "--strategies", "rule", "--out", str(out), cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and "Traceback" not in p.stderr
    assert not out.exists() and not out.with_suffix(".runs").exists()        # nothing ran


def test_emt_robustness_runs_the_matrix_and_resumes(tmp_path):
    cyc = short_cycle(tmp_path, 60)
    cases = tmp_path / "cases.toml"
    cases.write_text('[[cases]]\nname = "nominal"\n[[cases]]\nname = "aged"\n'
                     'truth = { battery_capacity_scale = 0.8, battery_resistance_scale = 1.3 }\n')
    args = ("robustness", "--cycle", str(cyc), "--strategies", "rule", "--cases", str(cases),
            "--out", str(tmp_path / "m.csv"), "--workers", "1", "--json")
    p = _emt(*args, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert [(r["case"], r["strategy"]) for r in doc["records"]] == [("nominal", "rule"), ("aged", "rule")]
    for r in doc["records"]:
        for k in ("case", "strategy", "fuel_equiv_g", "dp_fuel_equiv_g", "gap_to_true_dp", "delta_soc",
                  "charge_sustaining", "controller_errors"):
            assert k in r and r[k] is not None, k
        # the gap is the corrected fuel against the case's DP, in percent (recomputed here; 1e-9:
        # the JSON round trip and the order of the float operations)
        assert r["gap_to_true_dp"] == pytest.approx(100 * (r["fuel_equiv_g"] / r["dp_fuel_equiv_g"] - 1),
                                                    rel=1e-9)
    nominal, aged = doc["records"]
    assert aged["dp_fuel_equiv_g"] != nominal["dp_fuel_equiv_g"]
    assert doc["summary"]["executed"] == 2
    again = _emt(*args, cwd=tmp_path)                     # resumed: nothing is run twice
    assert again.returncode == 0 and json.loads(again.stdout)["summary"]["executed"] == 0
    assert json.loads(again.stdout)["records"] == doc["records"]


def test_emt_robustness_with_the_fused_estimator_sees_through_the_soc_bias(tmp_path):
    cyc = short_cycle(tmp_path, 120)
    cases = tmp_path / "cases.toml"
    cases.write_text('[[cases]]\nname = "soc-bias+2"\ntruth = { soc_sensor_bias = 0.02 }\n')
    docs, labels = {}, {}
    for est, extra in (("truth", ()), ("fused", ()), ("truth-rc", ("--rc-battery",)),
                       ("fused-noise", ("--sensor-noise",))):
        p = _emt("robustness", "--cycle", str(cyc), "--strategies", "rule", "--cases", str(cases),
                 "--estimator", est.split("-")[0], *extra, "--out", str(tmp_path / f"{est}.csv"),
                 "--workers", "1", "--json", cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        doc = json.loads(p.stdout)
        (docs[est],) = doc["records"]
        labels[est] = doc["estimator"]
    assert docs["truth"]["estimator"] == "truth" and docs["fused"]["estimator"] == "fused"
    # --rc-battery: the ideal sensor on the fused filter's plant (the baseline of docs/robustness.md)
    assert labels["truth-rc"] == "truth (1-RC plant)" and docs["truth-rc"]["estimator"] == "truth"
    assert docs["truth-rc"]["soc_final"] != docs["truth"]["soc_final"]          # another plant
    # --sensor-noise: the shipped sensors (noise, 2 A bias, dropouts) between plant and filter
    assert labels["fused-noise"] == "fused (sensor noise)"
    assert docs["fused-noise"]["soc_est_rms_error"] != docs["fused"]["soc_est_rms_error"]
    # the ideal sensor shows the controller SOC + 0.02 at every stage (round-off); the fused
    # filter starts from that reading and finds the bias from the voltage within the first
    # minute: its RMS error over the 120 s is a fraction of the bias
    assert docs["truth"]["soc_est_rms_error"] == pytest.approx(0.02, abs=1e-9)
    assert docs["fused"]["soc_est_rms_error"] < 0.01
    p = _emt("robustness", "--cycle", str(cyc), "--cases", str(cases), "--estimator", "kalman",
             "--out", str(tmp_path / "x.csv"), cwd=tmp_path)
    assert p.returncode == 2 and "choose truth, ekf, ukf or fused" in p.stderr
