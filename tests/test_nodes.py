"""The node split (issue 10): two nodes joined by a link, one run spec, strategy conformance.

The conformance check is written once, over (strategy, link); the CAN layer adds its links to
:data:`LINKS` (``tests/test_hil_*.py`` reuse :func:`check_conformance` unchanged).
"""

from __future__ import annotations

import gc
import json
import math

import numpy as np
import pytest
from _util import short_cycle

from emtmpc.context import StrategyContext, make_context
from emtmpc.control import known_strategies
from emtmpc.cycles import Cycle
from emtmpc.errors import ConfigError
from emtmpc.messages import Command, PlantStatus
from emtmpc.sim.build import build_controller_node, build_plant_node
from emtmpc.sim.link import InProcessLink
from emtmpc.sim.loop import run_loop, simulate
from emtmpc.sim.plant import Plant
from emtmpc.sim.plant_node import PlantNode
from emtmpc.sim.spec import RunSpec

TIMING = ("step_time_ms", "startup_ms", "controller")


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = short_cycle(tmp_path_factory.mktemp("cyc"), 120)
    return RunSpec(cycle=str(path)), make_context(path)


def _reachable(root, limit: int = 200_000):
    """Every object reachable from ``root`` through references (modules and classes excluded)."""
    import types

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
def test_controller_node_has_no_path_to_plant_or_cycle(short, strategy):
    spec, ctx = short
    spec = spec.replace(strategy=strategy)
    node = build_controller_node(spec, ctx)
    plant = build_plant_node(spec, ctx)
    run_loop(plant, InProcessLink(node))          # after a whole run, not only at construction
    objs = _reachable(node)
    bad = [type(o).__name__ for o in objs if isinstance(o, (Cycle, StrategyContext, Plant, PlantNode))]
    assert not bad, f"controller node reaches {sorted(set(bad))}"
    offline = [ctx.cycle.speed_m_s, ctx.cycle.t_s, ctx.stages.v, ctx.stages.force, ctx.stages.p_c,
               ctx.stages.pattern, ctx.weights]
    arrays = [o for o in objs if isinstance(o, np.ndarray)]
    shared = [a.shape for a in arrays for b in offline if np.shares_memory(a, b)]
    assert not shared, f"controller node holds views of the cycle's arrays: {shared}"
    # the oracle strategies hold the cycle, declared: a causal node built with oracle=False
    # refuses them with a clear error
    with pytest.raises(ConfigError, match="oracle input"):
        build_controller_node(spec.replace(strategy="mpc-oracle"), ctx, oracle=False)


def test_status_carries_only_sensor_and_driver_fields(short):
    spec, ctx = short
    status = build_plant_node(spec.replace(estimator="ekf"), ctx).reset()
    assert isinstance(status, PlantStatus)
    assert status.soc_true is None and status.batt_valid is False     # no SOC without the
    truth = build_plant_node(spec, ctx).reset()                       # declared ideal sensor
    assert truth.soc_true == pytest.approx(0.5, abs=0)                # SOC_0 of the vehicle


# ------------------------------------------------------------------------ run spec
def test_spec_round_trips_and_hash_is_stable(tmp_path):
    spec = RunSpec(strategy="mpc", cycle="udds_tracked", estimator="ekf", horizon=15,
                   mpc={"terminal": "none"}, vehicle_overrides={"battery.capacity_ah": 250.0},
                   ahp_weights={"low": (0.2, 0.5, 0.3), "medium": (0.4, 0.3, 0.3), "high": (0.6, 0.2, 0.2)},
                   plant={"engine_lag": True}, seed=7)
    for name, text in (("s.toml", spec.to_toml()), ("s.json", spec.to_json())):
        (tmp_path / name).write_text(text)
        back = RunSpec.load(tmp_path / name)
        assert back == spec and back.spec_hash() == spec.spec_hash()
    # a hash is of the content: any field changes it, a rebuilt equal spec keeps it
    assert spec.replace(seed=8).spec_hash() != spec.spec_hash()
    assert RunSpec.model_validate_json(spec.to_json()).spec_hash() == spec.spec_hash()
    # sha256 of the canonical JSON, computed independently
    import hashlib
    canon = json.dumps(json.loads(spec.to_json()), sort_keys=True, separators=(",", ":"))
    assert spec.spec_hash() == hashlib.sha256(canon.encode()).hexdigest()


@pytest.mark.parametrize("data,needle", [
    ({"strategy": "mcp"}, "did you mean 'mpc'"),
    ({"horizn": 3}, "did you mean 'horizon'"),
    ({"plant": {"engine_lagg": True}}, "did you mean 'engine_lag'"),
    ({"horizon": 0}, "greater than or equal to 1"),
    ({"estimator": "kalman"}, "estimator"),
    ({"horizon": 10, "mpc": {"horizon": 20}}, "disagree"),
])
def test_bad_spec_is_one_config_error(data, needle):
    from emtmpc.sim.spec import spec_from_dict

    with pytest.raises(ConfigError, match=needle):
        spec_from_dict(data)


def test_unknown_vehicle_key_names_the_nearest():
    from emtmpc.config import load_vehicle

    with pytest.raises(ConfigError, match=r"did you mean 'vehicle.mass_kg'"):
        load_vehicle("heavy_tracked", {"vehicle.mas_kg": 50000})
    cfg = load_vehicle("heavy_tracked", {"battery.capacity_ah": 321.0})
    assert cfg.battery.capacity_ah == 321.0
    with pytest.raises(AttributeError):           # frozen models hold tuples, not lists
        cfg.engine.full_load_torque_nm.append(1.0)  # type: ignore[attr-defined]


# ------------------------------------------------------------------------ conformance
LINKS: dict[str, object] = {"inproc": None}
try:                                 # the CAN layer's in-process DBC link, where it exists
    from hil.link import make_dbc_link
    LINKS["dbc"] = make_dbc_link
except ImportError:
    pass


def check_conformance(spec: RunSpec, ctx, make_link=None) -> None:
    """A strategy honours the contract over a link: reset/step, no exception escapes the node,
    a finite command every stage, and two runs give identical results."""
    results = []
    for _ in range(2):
        res = simulate(spec, ctx=ctx, make_link=make_link)
        tr, m = res.trace, res.metrics
        assert tr.n == ctx.n
        assert np.all(np.isfinite(tr.plant["w_e_req"])) and np.all(np.isfinite(tr.plant["t_e_req"]))
        assert m["controller_errors"] == 0, res.error_messages[:3]
        assert not any(s.startswith("plant") or s == "hold" for s in tr.source)
        results.append(res)
    a, b = results
    np.testing.assert_array_equal(a.trace.plant["t_e_req"], b.trace.plant["t_e_req"])
    np.testing.assert_array_equal(a.trace.plant["w_e_req"], b.trace.plant["w_e_req"])
    ma = {k: v for k, v in a.metrics.items() if k not in TIMING}
    mb = {k: v for k, v in b.metrics.items() if k not in TIMING}
    assert json.dumps(ma, sort_keys=True) == json.dumps(mb, sort_keys=True)


@pytest.mark.parametrize("link", sorted(LINKS))
@pytest.mark.parametrize("strategy", known_strategies())
def test_strategy_conformance(short, strategy, link):
    spec, ctx = short
    check_conformance(spec.replace(strategy=strategy), ctx, LINKS[link])


def test_node_step_contract_by_hand(short):
    """reset then step(status) -> Command with the status's stage, driven without the loop."""
    spec, ctx = short
    node = build_controller_node(spec, ctx)
    plant = build_plant_node(spec, ctx)
    status = plant.reset()
    node.reset()
    for _ in range(5):
        cmd = node.step(status)
        assert isinstance(cmd, Command) and cmd.k == status.k
        assert math.isfinite(cmd.w_e) and math.isfinite(cmd.t_e)
        assert node.last_diag is not None and node.last_diag.k == status.k
        status = plant.step(cmd)
