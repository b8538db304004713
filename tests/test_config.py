"""Configuration files are validated: every error names the file, the key, the value and the limit."""

import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from emtmpc.config import load_patterns, load_vehicle
from emtmpc.errors import ConfigError
from emtmpc.resources import configs_dir, resolve

REF = configs_dir() / "vehicle" / "heavy_tracked.toml"


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = REF.read_text()
    assert old in text, old
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_reference_vehicle_loads_and_is_frozen():
    cfg = load_vehicle("heavy_tracked")
    with pytest.raises(ValidationError):
        cfg.vehicle.mass_kg = 1.0  # frozen


def test_names_resolve_to_shipped_files_and_paths_work():
    assert resolve("vehicle", "heavy_tracked") == REF
    assert load_vehicle(str(REF)) == load_vehicle("heavy_tracked")


@pytest.mark.parametrize("old,new,key,value,limit", [
    ("mass_kg = 55000.0", "mass_kg = -5.0", "vehicle.mass_kg", "-5.0", "gt 1000"),
    ("capacity_ah = 88.0", "capacity_ah = 0.5", "battery.capacity_ah", "0.5", "gt 1"),
    ("soc_max = 0.8 ", "soc_max = 1.7 ", "battery.soc_max", "1.7", "le 1"),
    ("final_drive_efficiency = 0.97", "final_drive_efficiency = 1.2", "vehicle.final_drive_efficiency", "1.2", "le 1"),
])
def test_out_of_range_value_names_file_key_value_and_limit(tmp_path, old, new, key, value, limit):
    p = _variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as exc:
        load_vehicle(p)
    msg = str(exc.value)
    assert str(p) in msg and key in msg and value in msg and limit in msg
    assert "\n" not in msg


def test_unknown_key_rejected(tmp_path):
    p = _variant(tmp_path, "mass_kg = 55000.0", "mass_kg = 55000.0\nmass_lb = 3.0")
    with pytest.raises(ConfigError, match=r"unknown key 'vehicle.mass_lb'"):
        load_vehicle(p)


def test_missing_key_rejected(tmp_path):
    p = _variant(tmp_path, "capacity_ah = 88.0", "")
    with pytest.raises(ConfigError, match=r"missing key 'battery.capacity_ah'"):
        load_vehicle(p)


def test_inconsistent_tables_rejected(tmp_path):
    p = _variant(tmp_path, "ocv_v = [600.0, 630.0,", "ocv_v = [630.0,")
    with pytest.raises(ConfigError, match=r"ocv_v has 10 points, ocv_soc 11"):
        load_vehicle(p)
    p = _variant(tmp_path, "soc0 = 0.5 ", "soc0 = 0.9 ")
    with pytest.raises(ConfigError, match=r"soc_min < soc0 < soc_max"):
        load_vehicle(p)


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[vehicle\nmass_kg = 1")
    with pytest.raises(ConfigError, match=re.escape(str(p)) + ": not valid TOML"):
        load_vehicle(p)
    with pytest.raises(ConfigError, match="no such file and no shipped vehicle"):
        load_vehicle(tmp_path / "nope.toml")


def test_patterns_bounds_checked(tmp_path):
    p = tmp_path / "pat.toml"
    p.write_text("low_max_kmh = 70.0\nmedium_max_kmh = 60.0\n")
    with pytest.raises(ConfigError, match="low_max_kmh=70.0 must be below medium_max_kmh=60.0"):
        load_patterns(p)
    assert load_patterns().low_max_kmh == 35.0


# -- controller configs: bounds, Literals, overrides (issue 10 item 5) ---------------------------
@pytest.mark.parametrize("override, key, limit", [
    ({"horizon": 0}, "horizon", "ge 1"),
    ({"n_segments": -3}, "n_segments", "ge 1"),
    ({"time_budget_ms": -1}, "time_budget_ms", "gt 0"),
    ({"reg_u": 0.0}, "reg_u", "gt 0"),
    ({"osqp.max_iter": 0}, "osqp.max_iter", "ge 1"),
    ({"osqp.adaptive_rho_interval": 0}, "osqp.adaptive_rho_interval", "ge 1"),
])
def test_mpc_override_out_of_range_is_one_config_error(override, key, limit):
    from emtmpc.control.mpc import load_mpc_config

    with pytest.raises(ConfigError, match=re.escape(f"key '{key}'") + ".*" + re.escape(limit)):
        load_mpc_config(**override)


def test_mpc_literals_and_unknown_keys():
    from emtmpc.control.mpc import load_mpc_config

    with pytest.raises(ConfigError, match="'priced', 'causal', 'oracle' or 'none'"):
        load_mpc_config(terminal="causl")
    with pytest.raises(ConfigError, match="'chain' or 'osqp'"):
        load_mpc_config(solver="cvxpy")
    with pytest.raises(ConfigError, match="did you mean 'horizon'"):
        load_mpc_config(horizn=3)
    with pytest.raises(ConfigError, match="did you mean 'osqp.eps_abs'"):
        load_mpc_config(**{"osqp.epsabs": 1e-3})
    with pytest.raises(ConfigError, match="'foo' is not a section"):
        load_mpc_config(**{"foo.bar": 1})


def test_mpc_nested_override_applies_and_leaves_the_rest():
    from emtmpc.control.mpc import load_mpc_config

    base = load_mpc_config()
    cfg = load_mpc_config(**{"osqp.max_iter": 333, "horizon": 7})
    assert (cfg.osqp.max_iter, cfg.horizon) == (333, 7)
    assert cfg.osqp.eps_abs == base.osqp.eps_abs and cfg.n_segments == base.n_segments


def test_ecms_override_is_validated():
    from emtmpc.control.ecms import load_ecms_config

    with pytest.raises(ConfigError, match="key 's_min' = -1"):
        load_ecms_config(s_min=-1)


def test_frozen_tables_are_tuples():
    veh = load_vehicle()
    assert isinstance(veh.engine.full_load_torque_nm, tuple)
    with pytest.raises(AttributeError):
        veh.engine.full_load_torque_nm.append(1.0)    # type: ignore[attr-defined]
