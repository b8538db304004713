"""The strategy registry (issue 18, item 3): one typed entry per strategy, read by the run
builder, the sweeps, the CLI's labels and the CAN codec; a strategy added by one module
(tests/_constant_strategy.py) plus one entry runs in-process and over the ``dbc`` link."""

from __future__ import annotations

import cantools
import numpy as np
import pytest
from _util import short_cycle

from emtmpc.control import (
    REGISTRY,
    StrategyEntry,
    known_strategies,
    label,
    make_controller,
    register_strategy,
    unregister_strategy,
)
from emtmpc.errors import ConfigError
from emtmpc.messages import SOURCES
from emtmpc.resources import resolve
from emtmpc.sim.loop import simulate
from emtmpc.sim.spec import RunSpec
from emtmpc.units import rpm_to_rad_s
from hil.link import make_dbc_link

CONSTANT = StrategyEntry("constant", "_constant_strategy:make_constant", "_constant_strategy:ConstantOptions",
                         oracle=False, source="rule", label="constant engine point")


@pytest.fixture
def constant():
    register_strategy(CONSTANT)
    yield CONSTANT
    unregister_strategy("constant")


def test_a_registered_strategy_runs_in_process_and_over_the_dbc_link(constant, tmp_path):
    spec = RunSpec(cycle=str(short_cycle(tmp_path, 60)), strategy="constant")
    assert "constant" in known_strategies() and spec.preview_kind == "predicted"   # not an oracle
    here = simulate(spec)
    dbc = simulate(spec, make_link=make_dbc_link)
    for res in (here, dbc):
        assert res.trace.n == 60 and res.metrics["controller_errors"] == 0
        assert set(res.trace.source) == {"rule"}                    # its declared command source
    # the requested point is the options' default (2200 rpm, 800 N*m): exact in-process; over the
    # DBC quantised to the signal's resolution (0.1 rpm, 0.1 N*m: half of it at most)
    np.testing.assert_array_equal(here.trace.plant["w_e_req"], rpm_to_rad_s(2200.0))
    np.testing.assert_array_equal(here.trace.plant["t_e_req"], 800.0)
    assert np.max(np.abs(dbc.trace.plant["w_e_req"] - rpm_to_rad_s(2200.0))) <= rpm_to_rad_s(0.05) + 1e-12
    assert np.max(np.abs(dbc.trace.plant["t_e_req"] - 800.0)) <= 0.05 + 1e-9


def test_options_are_validated_by_the_entry_model(constant, tmp_path):
    from emtmpc.sim.build import base_setup, build_context

    spec = RunSpec(cycle=str(short_cycle(tmp_path, 60)), strategy="constant")
    setup = base_setup(spec, build_context(spec))
    ctrl = make_controller("constant", setup, {"speed_rpm": 1800.0})
    assert ctrl.w_e == rpm_to_rad_s(1800.0)
    with pytest.raises(ConfigError, match="speed_rpm"):
        make_controller("constant", setup, {"speed_rpm": -1.0})
    with pytest.raises(ConfigError, match="bogus"):
        make_controller("constant", setup, {"bogus": 1})
    with pytest.raises(ConfigError, match="has no CAN code"):
        register_strategy(StrategyEntry("x", "m:f", "m:O", oracle=False, source="mine", label="x"))


def test_dbc_command_source_table_matches_the_registry():
    """CmdSource and DiagSource of configs/can/emt.dbc name exactly messages.SOURCES (code 0:
    "unknown"), and every registered strategy's source has its code there."""
    db = cantools.database.load_file(str(resolve("can", "emt.dbc")))
    for msg, sig in (("EMS_Command", "CmdSource"), ("EMS_Diag", "DiagSource")):
        choices = {int(k): str(v) for k, v in db.get_message_by_name(msg).get_signal_by_name(sig).choices.items()}
        assert choices == {i: (s or "unknown") for i, s in enumerate(SOURCES)}, sig
        for name, entry in REGISTRY.items():
            assert choices[entry.source_code] == entry.source, name


def test_labels_and_oracle_flags_come_from_the_entries():
    assert label("dp", "fuel") == "DP (fuel only)" and label("dp", "paper") == "DP (V, the paper)"
    assert {n for n, e in REGISTRY.items() if e.oracle} >= {"dp", "dp-fuel", "mpc-oracle"}
    assert RunSpec(strategy="mpc-oracle").preview_kind == "perfect"
    assert RunSpec(strategy="mpc").preview_kind == "predicted"
