"""The CAN links honour the node split's Link contract (issue 11, item 9): over ``dbc`` (no
bus), ``virtual``, ``remote`` (embedded hub and a websocket client) and ``socketcan`` (where vcan0
exists) the one loop gives the same run, bit for bit; the strategy-conformance test of the node
split passes over the CAN link; faults of every class are detected as injected.

Runs on the first 120 s of the reference cycle (a temporary CSV) to stay fast.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _util import short_cycle
from test_nodes import TIMING, check_conformance

from emtmpc.context import make_context
from emtmpc.control import known_strategies
from emtmpc.sim.loop import simulate
from emtmpc.sim.spec import RunSpec
from hil.faults import FaultProfile, FrameFaults, NodeStop
from hil.link import Lockstep, make_dbc_link
from hil.local import can_link_factory
from hil.receive import FAULT_CLASSES, FRAME_FAULTS

HAS_VCAN0 = Path("/sys/class/net/vcan0").exists()
TRANSPORTS = ["virtual", "remote", pytest.param("socketcan", marks=pytest.mark.skipif(
    not HAS_VCAN0, reason="no vcan0 here (kernel without CAN: AF_CAN errno 97); set up with "
    "modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0"))]


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = short_cycle(tmp_path_factory.mktemp("cyc"), 120)
    return RunSpec(cycle=str(path), strategy="rule"), make_context(path)


def _untimed(metrics: dict) -> str:
    return json.dumps({k: v for k, v in metrics.items() if k not in TIMING}, sort_keys=True)


@pytest.fixture(scope="module")
def dbc_run(short):
    spec, ctx = short
    return simulate(spec, ctx=ctx, make_link=make_dbc_link)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_can_link_equals_dbc_link(short, dbc_run, transport):
    spec, ctx = short
    res = simulate(spec, ctx=ctx, make_link=can_link_factory(transport))
    for name in ("w_e_req", "t_e_req", "fuel_rate", "soc_next"):
        np.testing.assert_array_equal(res.trace.plant[name], dbc_run.trace.plant[name])
    np.testing.assert_array_equal(res.trace.soc_est, dbc_run.trace.soc_est)
    assert _untimed(res.metrics) == _untimed(dbc_run.metrics)


def test_dbc_link_is_close_to_the_in_process_link(short, dbc_run):
    """What quantisation alone does: the DBC's resolutions (0.1 rpm, 0.1 N*m, 5 N, ...) move
    the fuel of the rule strategy by far less than 0.1 % (the issue's bound for lockstep)."""
    spec, ctx = short
    inproc = simulate(spec, ctx=ctx)
    assert dbc_run.metrics["fuel_g"] == pytest.approx(inproc.metrics["fuel_g"], rel=1e-3)


@pytest.mark.parametrize("strategy", known_strategies())
def test_strategy_conformance_over_can(short, strategy):
    spec, ctx = short
    check_conformance(spec.replace(strategy=strategy), ctx, can_link_factory("virtual"))


def test_every_fault_class_detected_as_injected(tmp_path):
    """Each class injected twice per direction (stops: twice each), seeded, on 200 stages; the
    receivers know nothing of the schedule. Nothing crashes, and the run finishes."""
    path = short_cycle(tmp_path, 200)
    spec, ctx = RunSpec(cycle=str(path), strategy="rule"), make_context(path)
    frames = FrameFaults(**dict.fromkeys(FRAME_FAULTS, 2))
    profile = FaultProfile(seed=3, plant_to_ems=frames, ems_to_plant=frames,
                           plant_stop=NodeStop(count=2, stages=2),
                           controller_stop=NodeStop(count=2, stages=1))
    expected = {c: (4 if c in FRAME_FAULTS else 2) for c in FAULT_CLASSES}
    links = []

    def make(node):
        links.append(can_link_factory("virtual", clock=Lockstep(timeout_s=0.3), faults=profile,
                                      n_stages=ctx.n)(node))
        return links[0]

    res = simulate(spec, ctx=ctx, make_link=make)
    rep = links[0].report()
    assert rep["injected"] == expected
    assert rep["detected"] == expected
    assert res.trace.n == ctx.n and res.metrics["controller_errors"] == 0
    # the plant ran its own policy on every stage without a valid command: its own stops
    # (2 x 2 stages), the command faults that leave none (lost, delayed, corrupted, out of
    # range: 4 x 2, ended at once by EMS_Diag), and the stages it waited out: the controller's
    # stops (2 x 1) and a PLANT_Clock lost or delayed (0 to 4 of the 4 such status faults)
    m = rep["plant_misses"]
    assert m["plant-stopped"] == 4 and m["no-valid-command"] == 8
    assert 2 <= m["timeout"] <= 2 + 4
    assert res.metrics["plant_safe_stages"] == sum(m.values())


class _Slow:
    """A controller node whose steps at some stages take longer than the plant's timeout."""

    def __init__(self, node, slow: set[int], seconds: float) -> None:
        self._node, self._slow, self._s = node, slow, seconds

    def __getattr__(self, name):
        return getattr(self._node, name)

    def step(self, status):
        if status.k in self._slow:
            import time

            time.sleep(self._s)
        return self._node.step(status)


def test_lockstep_waits_out_a_slow_step(short, dbc_run):
    """A step slower than the timeout is no miss: the controller acknowledged the set first
    (lockstep must not depend on the wall clock)."""
    spec, ctx = short
    links = []

    def make(node):
        links.append(can_link_factory("virtual", clock=Lockstep(timeout_s=0.25))(_Slow(node, {3, 40}, 1.0)))
        return links[0]

    res = simulate(spec, ctx=ctx, make_link=make)
    assert links[0].report()["plant_misses"] == {}
    assert _untimed(res.metrics) == _untimed(dbc_run.metrics)
