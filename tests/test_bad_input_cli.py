"""Bad input as a new user meets it (issue 21): every case runs ``emt`` as a real process and
checks exit code 2, ONE line on stderr naming what the user wrote (the file, the key or option,
the value, the limit), and that nothing was left behind (the working folder and every output path
as they were)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _emt(argv: list[str], cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["COLUMNS"] = "80"
    return subprocess.run([sys.executable, "-m", "emtmpc.entry", *argv], capture_output=True,
                          text=True, env=env, cwd=cwd, timeout=timeout)


def _tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


def _one_line(argv: list[str], cwd: Path, *needles: str, absent: tuple[str, ...] = (),
              tree: bool = True) -> str:
    before = _tree(cwd) if tree else []
    proc = _emt(argv, cwd)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("emt: error: "), line
    for n in needles:
        assert n in line, (n, line)
    for n in absent:
        assert n not in line, (n, line)
    assert proc.stdout == "", proc.stdout
    if tree:
        assert _tree(cwd) == before, "something was left behind"
    return line


def _spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "my_run.toml"
    path.write_text(text)
    return path


# ------------------------------------------------------------------ a spec names the user's file
def test_spec_mpc_value_names_the_spec_file_key_value_and_limit(tmp_path):
    spec = _spec(tmp_path, 'strategy = "mpc"\n[mpc]\nhorizon = -5\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec), "'mpc.horizon'", "-5", "ge 1",
              absent=("site-packages", "configs/controllers", "overrides {"))


def test_spec_mpc_list_value_is_checked_by_the_mpc_config_bounds(tmp_path):
    # a list-valued MPC key (the price search's grids) reaches MPCConfig, whose bound speaks
    spec = _spec(tmp_path, 'strategy = "mpc"\n[mpc]\nprice_gain_cap_values = [50.0, 0.0]\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec), "'mpc.price_gain_cap_values.1'",
              "gt 0", absent=("valid number",))


@pytest.mark.parametrize("key", ["price_balance_gain_values", "price_gain_values", "price_tau_min_values"])
def test_spec_mpc_empty_search_grid_is_refused_before_any_work(tmp_path, key):
    # a price search needs a value on each axis: refused when the spec is read, not at tuning time
    spec = _spec(tmp_path, f'strategy = "mpc"\nobjective = "fuel"\n[mpc]\n{key} = []\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec), f"'mpc.{key}'", "at least 1",
              absent=("price tuning",))


def test_spec_mpc_list_value_is_accepted_and_reaches_the_config():
    from emtmpc.control import strategy
    from emtmpc.sim.spec import spec_from_dict

    spec = spec_from_dict({"strategy": "mpc", "mpc": {"price_gain_values": [3000.0]}})
    cfg = strategy("mpc").options_from_spec(spec).mpc_config()
    assert cfg.price_gain_values == [3000.0]       # the shipped file has three gains


def test_spec_typo_names_only_the_key_the_user_set(tmp_path):
    spec = _spec(tmp_path, 'strategy = "mpc"\n[mpc]\nhorizn = 5\n')
    line = _one_line(["compare", "--spec", str(spec), "--strategies", "mpc"], tmp_path, str(spec),
                     "'mpc.horizn'", "did you mean 'mpc.horizon'")
    # a horizon the user never set (the shipped 20), looked for in the message without the file's
    # path, whose pytest folder may hold the digits (pytest-120)
    message = line.replace(str(spec), "<spec>")
    assert "horizon': 20" not in message and "20" not in message


def test_spec_nested_osqp_typo(tmp_path):
    spec = _spec(tmp_path, 'strategy = "mpc"\n[mpc.osqp]\nmax_itr = 3\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec), "'mpc.osqp.max_itr'",
              "did you mean 'mpc.osqp.max_iter'")


def test_spec_vehicle_override_names_the_spec_not_the_shipped_vehicle(tmp_path):
    spec = _spec(tmp_path, 'strategy = "rule"\n[vehicle_overrides]\nbattery.soc0 = 1.7\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec),
              "'vehicle_overrides.battery.soc0'", "1.7", "le 1", absent=("heavy_tracked.toml",))


def test_spec_vehicle_override_cross_field_check(tmp_path):
    spec = _spec(tmp_path, 'strategy = "rule"\n[vehicle_overrides]\n"battery.soc0" = 0.95\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec),
              "'vehicle_overrides.battery.soc0'", "0.95", "soc_max", absent=("heavy_tracked.toml",))


def test_spec_vehicle_override_list_reaches_the_vehicle_check(tmp_path):
    # a list-valued vehicle key is accepted by the spec and checked by the vehicle config
    spec = _spec(tmp_path, 'strategy = "rule"\n[vehicle_overrides]\n'
                           '"engine.full_load_torque_nm" = [1700.0, 2300.0]\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec),
              "'vehicle_overrides.engine.full_load_torque_nm'", "2 points", "10",
              absent=("valid number",))


def test_spec_dp_setting(tmp_path):
    spec = _spec(tmp_path, 'strategy = "dp"\n[dp]\nsoc_points = 3\n')
    _one_line(["simulate", "--spec", str(spec)], tmp_path, str(spec), "'dp.soc_points'", "3", "ge 11",
              absent=("DP settings",))


def test_missing_spec_file(tmp_path):
    _one_line(["simulate", "--spec", str(tmp_path / "nope.toml")], tmp_path, "--spec", "nope.toml",
              "no such file")


# ------------------------------------------------------------------ emt crossval --train
def test_crossval_train_pool_is_checked_before_any_work(tmp_path):
    """A pool cycle that does not exist, a malformed one (its line), the same content twice, a
    pool that leaves a test cycle nothing to train on, an unknown strategy and the DP alone: one
    line each, before any work."""
    us06 = (ROOT / "configs/cycles/us06_tracked.csv").read_text()
    (tmp_path / "mine.csv").write_text(us06)
    (tmp_path / "bad.csv").write_text("t_s,speed_kmh,resistance_coeff\n0,0,0.1\n1,x,0.1\n")
    _one_line(["crossval", "--train", "udds_tracked,nosuch"], tmp_path, "--train",
              "'nosuch'", "udds_tracked")
    _one_line(["crossval", "--train", "bad.csv"], tmp_path, "bad.csv", "line 3", "'x'")
    _one_line(["crossval", "--train", "us06_tracked,mine.csv"], tmp_path, "--train",
              "us06_tracked and mine.csv have the same content")
    _one_line(["crossval", "--cycles", "us06_tracked", "--train", "mine.csv"], tmp_path,
              "--train", "no training cycle is left for us06_tracked")
    _one_line(["crossval", "--strategies", "ecms,mcp"], tmp_path, "--strategies", "'mcp'",
              "did you mean 'mpc'")
    _one_line(["crossval", "--strategies", "dp"], tmp_path, "--strategies 'dp'",
              "at least one strategy besides the DP")


# ------------------------------------------------------------------ output paths, before any work
@pytest.mark.parametrize("argv,option", [
    (["compare", "--strategies", "rule", "--out", "/proc/emt-x"], "--out"),
    (["dp", "--out", "/proc/emt-x"], "--out"),
    (["crossval", "--out", "/proc/emt-x.json"], "--out"),
    (["simulate", "--strategy", "rule", "--write-spec", "/proc/emt-x.toml"], "--write-spec"),
    (["dp", "--export-causal", "/proc/emt-x.npz"], "--export-causal"),
    (["bench", "mpc", "--plot", "/proc/emt-x.png"], "--plot"),
    (["sweep", "configs/sweeps/small.toml", "--out", "/proc/emt-x.csv"], "--out"),
])
def test_unwritable_output_fails_first_naming_the_option(tmp_path, argv, option):
    if argv[0] == "sweep":
        argv = ["sweep", str(ROOT / argv[1]), *argv[2:]]
    if os.access("/proc", os.W_OK) and sys.platform != "linux":
        pytest.skip("needs an unwritable /proc")
    _one_line(argv, tmp_path, option, "/proc/emt-x", "cannot write")


def test_out_that_is_a_file(tmp_path):
    (tmp_path / "taken").write_text("mine\n")
    _one_line(["compare", "--strategies", "rule", "--out", "taken"], tmp_path, "--out taken",
              "not a folder")
    assert (tmp_path / "taken").read_text() == "mine\n"


def test_out_below_a_missing_folder(tmp_path):
    _one_line(["compare", "--strategies", "rule", "--out", "no/such/out"], tmp_path, "--out",
              "does not exist")


def test_write_spec_into_a_missing_folder(tmp_path):
    _one_line(["simulate", "--strategy", "rule", "--write-spec", "nope/s.toml"], tmp_path,
              "--write-spec", "does not exist")


# ------------------------------------------------------------------ typer's range errors, one line
@pytest.mark.parametrize("argv,needle", [
    (["compare", "--horizon", "-5"], "--horizon -5"),
    (["compare", "--horizon", "abc"], "--horizon abc"),
    (["dp", "--soc-grid", "x"], "--soc-grid x"),
    (["hil", "run", "--period-ms", "0"], "--period-ms 0"),
    (["sweep", "configs/sweeps/small.toml", "--workers", "0"], "--workers 0"),
    (["compare", "--horizn", "5"], "--horizn"),
])
def test_range_errors_are_one_line(tmp_path, argv, needle):
    if argv[0] == "sweep":
        argv = ["sweep", str(ROOT / argv[1]), *argv[2:]]
    _one_line(argv, tmp_path, needle)


# ------------------------------------------------------------------ did you mean
def test_cycle_did_you_mean(tmp_path):
    _one_line(["compare", "--cycle", "referenc"], tmp_path, "'referenc'", "did you mean 'reference'")


def test_strategies_did_you_mean(tmp_path):
    _one_line(["compare", "--strategies", "rule,mcp"], tmp_path, "--strategies", "'mcp'",
              "did you mean 'mpc'")


def test_strategy_did_you_mean(tmp_path):
    _one_line(["simulate", "--strategy", "mcp"], tmp_path, "--strategy 'mcp'", "did you mean 'mpc'")


def test_option_choice_names_the_option(tmp_path):
    _one_line(["simulate", "--strategy", "rule", "--objective", "fule"], tmp_path,
              "--objective 'fule'", "'paper' or 'fuel'")


# ------------------------------------------------------------------ files of the wrong kind
def test_causal_file_that_is_no_archive(tmp_path):
    bad = tmp_path / "ctg.npz"
    bad.write_text("not numpy\n")
    _one_line(["simulate", "--strategy", "mpc", "--causal", str(bad)], tmp_path, str(bad),
              "not a causal cost-to-go artifact", absent=("allow_pickle", "pickle"))


@pytest.mark.parametrize("argv", [["compare", "--strategies", "rule"], ["dp"]])
def test_default_output_folder_that_cannot_be_written(argv):
    """In a folder where nothing can be created, the default results/ folder is refused before
    any work, naming --out."""
    if not Path("/proc").is_dir():
        pytest.skip("needs /proc")
    _one_line(argv, Path("/proc"), "default output folder results/", "cannot write in /proc",
              "--out", tree=False)          # nothing can be created in /proc: nothing was


# ------------------------------------------------------------------ emt hil: choices before anything
@pytest.mark.parametrize("argv,needles", [
    (["hil", "run", "--clock", "realtim", "--log", "run.blf", "--junit", "j.xml"],
     ("--clock 'realtim'", "lockstep, realtime", "did you mean 'realtime'")),
    (["hil", "run", "--transport", "remot", "--log", "run.blf"], ("--transport 'remot'", "did you mean 'remote'")),
    (["hil", "run", "--auth", "of", "--log", "run.blf"], ("--auth 'of'", "on, off")),
    (["hil", "run", "--faults", "every-clas", "--log", "run.blf"], ("every-clas", "every-class")),
    (["hil", "run", "--log", "run.txt"], ("--log run.txt", ".asc, .blf or .mf4")),
    (["hil", "plant", "--spec", "SPEC", "--serve", "0", "--clock", "realtim", "--log", "p.blf"],
     ("--clock 'realtim'",)),
    (["hil", "plant", "--spec", "SPEC", "--interface", "virtul", "--auth", "off"],
     ("--interface 'virtul'", "did you mean 'virtual'")),
    (["hil", "plant", "--spec", "SPEC", "--serve", "0", "--auth", "yes"], ("--auth 'yes'",)),
    (["hil", "controller", "--spec", "SPEC", "--interface", "remot", "--auth", "off"],
     ("--interface 'remot'", "did you mean 'remote'")),
    (["hil", "controller", "--spec", "SPEC", "--auth", "of"], ("--auth 'of'",)),
    (["hil", "controller", "--spec", "SPEC", "--auth", "off", "--faults", "nope"], ("fault profile 'nope'",)),
    (["hil", "replay", "run.blf", "--faults", "nope"], ("fault profile 'nope'",)),
    (["hil", "bench", "--transport", "virtul", "--png", "h.png"], ("--transport 'virtul'",)),
    (["hil", "bench", "--auth", "of", "--png", "h.png"], ("--auth 'of'",)),
])
def test_hil_choice_options_are_one_line_before_anything(tmp_path, argv, needles):
    """Every choice-like option of ``emt hil ...`` (clock, transport, auth, interface, fault
    profile, log format) is checked first: exit 2, one line, nothing on stdout (no banner), no
    file written (log, JUnit, histogram), no node process or hub started."""
    spec = tmp_path / "run.json"
    from emtmpc.sim.spec import RunSpec

    spec.write_text(RunSpec(strategy="rule").to_json())
    _one_line([str(spec) if a == "SPEC" else a for a in argv], tmp_path, *needles)
