"""The HIL processes: the plant node, the controller node, and :func:`run_hil`, which starts
the bus and both nodes as OS processes and stops everything cleanly.

* :func:`plant_main` (``emt hil plant``): the plant node on a bus (embedding the hub for the
  ``remote`` transport), the bus log, the one loop over a :class:`~hil.link.CanLink`.
* :func:`controller_main` (``emt hil controller``): the controller node behind a
  :class:`~hil.endpoints.ControllerEndpoint`.
* :func:`run_hil` (``emt hil run``): both as child processes (or, with the ``virtual``
  transport, in this process), watched until the end; on SIGINT/SIGTERM, or when either side
  dies, the other is stopped with SIGTERM (every process closes its log and bus on it) and the
  run fails with one clear error.

Each node process writes its report (JSON) to ``--stats FILE``; :func:`run_hil` merges them
into the run's document: the metrics of ``emt simulate`` and the HIL figures.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from emtmpc.errors import CANError, ConfigError, EmtError
from emtmpc.interrupt import on_signals
from hil.codec import Codec, spec_hash28
from hil.dbc import EMS, PLANT
from hil.endpoints import ControllerEndpoint, PlantEndpoint
from hil.faults import FaultProfile, TxFaults
from hil.link import CanLink, Interrupted, Lockstep, Realtime
from hil.receive import FAULT_CLASSES
from hil.record import BusRecorder, check_log_path, log_summary
from hil.secoc import AUTH_OFF, SecOC, new_key, write_key
from hil.serve import await_run_info, serve
from hil.transport import BusConfig, Hub, new_virtual_channel, open_bus

if TYPE_CHECKING:
    from emtmpc.sim.controller_node import ControllerNode
    from emtmpc.sim.spec import RunSpec

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


# ---------------------------------------------------------------------------------- signals
@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread for the duration, so
    that every ``finally`` runs (logs closed, buses shut down); the old handlers come back. A
    second signal is logged only (the clean-up must not be cut short); a third ends the process
    at once, with the first one's exit code (a clean-up that hangs). The handler is
    :func:`emtmpc.interrupt.on_signals`, the CLI's own."""

    def first(signum: int) -> None:
        raise Interrupted(signal.Signals(signum).name, signum)

    with on_signals(first):
        yield


def write_json(path: str | Path, doc: dict[str, Any]) -> None:
    """Atomically (a reader never sees half a file)."""
    from emtmpc.io import write_atomic

    write_atomic(Path(path), json.dumps(doc, indent=1, default=_plain))


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def make_clock(clock: str, period_ms: float, timeout_ms: float) -> Lockstep | Realtime:
    if clock == "lockstep":
        return Lockstep(timeout_s=timeout_ms / 1e3)
    if clock == "realtime":
        return Realtime(period_s=period_ms / 1e3)
    raise CANError(f"--clock {clock!r}: choose lockstep or realtime")


def _stats(xs: list[float]) -> dict[str, float | None]:
    a = np.asarray([x for x in xs if x is not None and np.isfinite(x)], dtype=float) * 1e3
    if a.size == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


#: the plant process's thread switch interval under the real-time clock [s]
REALTIME_SWITCH_S = 0.0005


def quiet_gc() -> None:
    """Collect once, then freeze what the node has built (models, tables, the solver, numba's
    and cvxpy's objects): the collector's full passes then scan only what the run itself
    creates. Measured after the MPC controller's set-up: 226,000 tracked objects, a full
    collection 0.1-1.7 s (by load), after the freeze 4 us; unfrozen, such a pass inside a
    10 ms stage is a deadline miss. It changes no result (a lockstep run stays bit-identical).
    The node's ``finally`` unfreezes (an in-process run must not leave its objects frozen)."""
    gc.collect()
    gc.freeze()


# ---------------------------------------------------------------------------------- plant
@dataclass
class PlantOptions:
    """How the plant process runs (the run itself is the spec)."""

    bus: BusConfig | None = None           # with serve: the hub's virtual channel (None: new)
    serve: tuple[str, int] | None = None   # embed the hub on (host, port)
    allow_non_loopback: bool = False
    clock: str = "lockstep"
    period_ms: float = 100.0
    timeout_ms: float = 1000.0
    faults: FaultProfile | None = None
    log_path: Path | None = None
    start_timeout_s: float = 600.0
    min_clients: int = 1                   # hub clients to wait for before stage 0
    port_file: Path | None = None
    parent_pid: int | None = None
    key: bytes | None = None               # the SecOC key (None: --auth off)


class ControllerLost(CANError):
    """The plant ended the run on its own policy: the controller went silent and never came
    back (``emt hil plant`` and ``emt hil run`` exit 4)."""

    exit_code = 4


def plant_main(spec: RunSpec, opts: PlantOptions, progress: Progress | None = None,
               on_hub: Callable[[Hub], None] | None = None) -> dict[str, Any]:
    """Run the plant node of ``spec`` on a bus; the plant's report (metrics and HIL figures)."""
    from emtmpc.sim.build import build_context, build_plant_node
    from emtmpc.sim.loop import assemble, run_loop

    clock = make_clock(opts.clock, opts.period_ms, opts.timeout_ms)
    if opts.log_path is not None:
        check_log_path(opts.log_path)
    ctx = build_context(spec)
    plant = build_plant_node(spec, ctx)
    spec_hash = spec_hash28(spec.spec_hash())
    codec = Codec(sender=PLANT)
    faults = (TxFaults.for_node(opts.faults, plant.n_stages, PLANT, codec)
              if opts.faults is not None else None)
    ep = PlantEndpoint(codec, spec_hash, realtime=clock.realtime, faults=faults,
                       authenticated=opts.key is not None)
    ep.n_stages, ep.dt = plant.n_stages, float(plant.dt)     # announced in PLANT_RunInfo
    secoc = SecOC(opts.key, PLANT) if opts.key is not None else None
    hub = recorder = port = link = None
    done = False
    switch = sys.getswitchinterval()
    with stop_on_signals():
        try:
            if opts.serve is not None:
                hub = Hub(opts.bus.channel if opts.bus else None, host=opts.serve[0],
                          port=opts.serve[1], allow_non_loopback=opts.allow_non_loopback)
                bus_cfg = hub.plant_config()
            elif opts.bus is not None:
                bus_cfg = opts.bus
            else:
                raise CANError("the plant needs a bus (--interface/--channel) or a hub (--serve)")
            if opts.log_path is not None:
                recorder = BusRecorder(bus_cfg, opts.log_path)
                ep.rx.on_event = recorder.mark          # markers: rejected frames, and
                if faults is not None:                  # the plant's own injections
                    faults.on_event = recorder.mark
            port = open_bus(bus_cfg, PLANT, secoc)
            if hub is not None:
                if opts.port_file is not None:      # atomic: a reader never sees half of it
                    from emtmpc.io import write_atomic

                    write_atomic(opts.port_file, hub.url)
                if on_hub is not None:
                    on_hub(hub)
            link = CanLink(port, ep, clock, parent_pid=opts.parent_pid)
            quiet_gc()
            if clock.realtime:
                # the hub's threads forward the frames: a thread waiting for the GIL gets it
                # after at most this long (Python's default is 5 ms, half a 10 ms period)
                sys.setswitchinterval(REALTIME_SWITCH_S)
            link.start(timeout_s=opts.start_timeout_s,
                       clients=(lambda: hub.clients) if hub is not None else None,
                       min_clients=opts.min_clients if hub is not None else 0)
            cpu0 = time.process_time()
            diags = run_loop(plant, link, progress)
            cpu_s = time.process_time() - cpu0
            link.finish("finished")
            done = True
        finally:
            sys.setswitchinterval(switch)
            gc.unfreeze()
            if link is not None and not done:
                link.finish("aborted")
            if recorder is not None:
                recorder.close()
            if port is not None:
                port.close()
            if hub is not None:
                hub.close()
    result = assemble(spec, ctx, plant, diags)
    wall = link.timing.ended_at - link.timing.started_at
    return {
        "strategy": spec.label, "cycle": result.cycle, "vehicle": result.vehicle,
        "spec": spec.to_dict(), "spec_hash": spec.spec_hash(), "options": dict(result.options),
        "metrics": result.metrics,
        "plant": {
            "transport": "remote" if hub is not None else opts.bus.interface,  # type: ignore[union-attr]
            "clock": clock.name,
            "period_ms": opts.period_ms if clock.realtime else None,
            "timeout_ms": None if clock.realtime else opts.timeout_ms,
            # the plant process's CPU time over the loop (every thread: the hub's too): a cost
            # figure that other work on the machine moves far less than the wall time
            "wall_s": wall, "cpu_s": cpu_s, "n_stages": plant.n_stages,
            "speed_x_realtime": plant.n_stages * plant.dt / wall if wall > 0 else None,
            "deadline_misses": dict(ep.misses), "sent": dict(port.sent),
            "saturated": dict(codec.saturated), "frames_in": ep.rx.frame_counts(),
            "detected": dict(ep.rx.detected),
            "injected": dict(faults.injected) if faults is not None else {},
            "rtt_s": link.timing.rtt_s,
            "log": str(opts.log_path) if opts.log_path else None,
            "log_frames": recorder.frames if recorder is not None else None,
            "auth": secoc.report() if secoc is not None else AUTH_OFF,
            "session_rejected": dict(ep.session.counts),
            "controller_lost": link.lost_report(),
            "jitter_s": link.timing.jitter_s,
        },
    }


# ---------------------------------------------------------------------------------- controller
@dataclass
class ControllerOptions:
    bus: BusConfig = field(default_factory=lambda: BusConfig("remote", "ws://127.0.0.1:54701/"))
    faults: FaultProfile | None = None
    idle_timeout_s: float = 600.0
    parent_pid: int | None = None
    warm_up: bool = False                  # real-time runs: pay the one-off costs before stage 0
    key: bytes | None = None               # the SecOC key (None: --auth off)
    #: the prepared controller setup (emtmpc.sim.build.write_controller_setup): the run's length and
    #: the calibration's artifact keys, so this process never opens the cycle file; None: the
    #: setup is prepared here from the spec's cycle
    setup_file: Path | None = None


def warm_up(node: ControllerNode, steps: int = 3) -> float:
    """A few steps on a made-up driving status, then reset; the wall time it took [s].

    The strategy's one-off costs (compiled code, the QP solver's set-up) are then paid before
    the run, not inside stage 0's deadline. Only for the real-time clock: the MPC keeps its
    solver (and its warm start) across a reset, so a lockstep run starts from the node as built
    to stay bit-identical to ``--link dbc``."""
    from emtmpc.messages import DriverDemand, PlantStatus
    from emtmpc.units import rpm_to_rad_s

    t0 = time.perf_counter()
    soc = float(node.setup.soc0)
    for k in range(steps):
        demand = DriverDemand(v=8.0, a=0.3, force=30e3, p_d=240e3, p_c=40e3, grade_pct=0.0,
                              resistance_coeff=0.05)
        node.step(PlantStatus(k=k, t=k * float(node.dt), v=8.0, w_e=rpm_to_rad_s(2000.0),
                              w_a=0.0, w_b=0.0, i_batt=0.0, v_batt=0.0, batt_valid=False,
                              speed_valid=True, demand=demand, soc_true=soc))
    node.reset()
    return time.perf_counter() - t0


def check_setup_free(spec: RunSpec) -> None:
    """A controller without a prepared setup (``emt hil controller`` without ``--setup``) builds
    its setup from the spec's configuration files and the run's length from PLANT_RunInfo: only
    for a strategy that declares no calibration and no oracle input. Otherwise one ConfigError
    naming what the strategy needs and ``emt hil setup`` (docs/hil.md)."""
    from emtmpc.control import strategy as strategy_entry
    from emtmpc.sim.build import needs_oracle, setup_from_spec

    entry = strategy_entry(spec.strategy)
    base = setup_from_spec(spec, dt=1.0)     # configuration only: the needs do not read dt
    needs = [n.kind for n in entry.needs(base, entry.options_from_spec(spec))]
    if needs_oracle(spec, base) and "oracle-dp" not in needs:
        needs.append("oracle input of the cycle under test")
    if needs:
        raise ConfigError(f"--setup: strategy {spec.strategy!r} needs {', '.join(needs)}, prepared "
                          f"from whole cycles: run `emt hil setup --spec SPEC --out SETUP` where "
                          f"the cycle is and give --setup SETUP (this process never opens the "
                          f"cycle file)")


def controller_main(spec: RunSpec, opts: ControllerOptions,
                    stop: threading.Event | None = None) -> dict[str, Any]:
    """Run the controller node of ``spec`` on a bus until the plant ends the run; its report.

    The process never opens the cycle file: the setup is the prepared one of ``--setup`` (the
    calibration and the run's length), or, for a strategy that needs no calibration, built
    from the spec's configuration files with the run's length and stage time that the plant
    announces in PLANT_RunInfo (:func:`check_setup_free`)."""
    from emtmpc.sim.build import controller_node_from_setup, read_controller_setup, setup_from_spec

    node: ControllerNode | None = None
    n_stages: int | None = None
    if opts.setup_file is not None:
        setup, handed = read_controller_setup(spec, opts.setup_file)
        n_stages = int(handed["n_stages"])
        node = controller_node_from_setup(spec, setup, n_stages=n_stages)
    else:
        check_setup_free(spec)
    codec = Codec(sender=EMS)
    # without --setup the node is built once PLANT_RunInfo has come (below); until then the
    # endpoint handles only the run announcement, never a status
    ep = ControllerEndpoint(cast("ControllerNode", node), codec, spec_hash28(spec.spec_hash()))
    ep.authenticated = opts.key is not None
    secoc = SecOC(opts.key, EMS) if opts.key is not None else None
    faults: TxFaults | None = None
    warm_s = 0.0
    port = None
    with stop_on_signals():
        try:
            port = open_bus(opts.bus, EMS, secoc)
            if node is None:
                n_stages, dt = await_run_info(port, ep, timeout_s=opts.idle_timeout_s,
                                              parent_pid=opts.parent_pid, stop=stop)
                if dt <= 0.0:
                    raise ConfigError("the plant's stage length is not a whole number of ms "
                                      "(PLANT_RunInfo StageTime_ms 0): prepare the setup with emt "
                                      "hil setup and give --setup")
                log.info("run of %d stages of %g s announced by the plant", n_stages, dt)
                node = controller_node_from_setup(spec, setup_from_spec(spec, dt=dt),
                                                  n_stages=n_stages)
                ep.node = node
            length = cast("int", n_stages)     # set on both paths above
            # the fault injector (not the node) needs the run's length to place its injections
            faults = (TxFaults.for_node(opts.faults, length, EMS, codec)
                      if opts.faults is not None else None)
            ep.faults, ep.n_stages = faults, length
            warm_s = warm_up(node) if opts.warm_up else 0.0
            quiet_gc()                         # after the set-up and the warm-up
            cpu0 = time.process_time()
            stats = serve(port, ep, idle_timeout_s=opts.idle_timeout_s,
                          parent_pid=opts.parent_pid, stop=stop)
            cpu_s = time.process_time() - cpu0
        finally:
            gc.unfreeze()
            if port is not None:
                with contextlib.suppress(CANError):
                    port.send(ep.alive_frame("stopped"))
                port.close()
    if node is None:                             # not reached: serve() needs the node
        raise CANError("the controller node was never built")
    return {
        "answered": ep.answered, "held": ep.held, "unanswered": ep.unanswered,
        "restarts": ep.restarts, "skipped": ep.skipped, "end": ep.finished,
        "realtime": ep.realtime, "warm_up_s": warm_s,
        "sent": dict(port.sent) if port is not None else {}, "saturated": dict(codec.saturated),
        "frames_in": ep.rx.frame_counts(), "detected": dict(ep.rx.detected),
        "injected": dict(faults.injected) if faults is not None else {},
        "auth": secoc.report() if secoc is not None else AUTH_OFF,
        "session_rejected": dict(ep.session.counts),
        "n_errors": node.n_errors, "errors": list(node.errors), "report": node.report(),
        "cpu_s": cpu_s,
        "timing": {"stage": stats.stage, "step_time_s": stats.step_time_s,
                   "processing_s": stats.processing_s},
    }


# ---------------------------------------------------------------------------------- merge
def merge_reports(plant: dict[str, Any], ctrl: dict[str, Any], *, transport: str) -> dict[str, Any]:
    """The run's document: ``emt simulate``'s keys (with the controller's own error count and
    report in the metrics) and ``hil``: per message frames sent, received, lost, rejected; per
    fault class injected and detected; deadline misses; timing."""
    doc = {k: v for k, v in plant.items() if k != "plant"}
    p = plant["plant"]
    metrics = dict(doc["metrics"])
    metrics["controller_errors"] = int(ctrl["n_errors"])
    if ctrl.get("report") is not None:
        metrics["controller"] = ctrl["report"]
    doc["metrics"] = metrics
    messages: dict[str, dict[str, int]] = {}
    for sent, frames_in in ((p["sent"], ctrl["frames_in"]), (ctrl["sent"], p["frames_in"])):
        for name in sorted(set(sent) | set(frames_in)):
            fi = frames_in.get(name, {})
            messages[name] = {"sent": int(sent.get(name, 0)), "received": fi.get("received", 0),
                              "lost": fi.get("lost", 0), "rejected": fi.get("rejected", 0)}
    injected = {**dict.fromkeys(FAULT_CLASSES, 0)}
    detected = {**dict.fromkeys(FAULT_CLASSES, 0)}
    for side in (p, ctrl):
        for k, v in side["injected"].items():
            injected[k] += v
        for k, v in side["detected"].items():
            detected[k] += v
    t = ctrl["timing"]
    processing = dict(zip(t["stage"], t["processing_s"]))
    transport_rtt = [r - processing[k] for k, r in enumerate(p["rtt_s"])
                     if r is not None and k in processing]
    doc["link"] = f"can:{transport}"
    doc["hil"] = {
        "transport": transport, "clock": p["clock"], "period_ms": p["period_ms"],
        "timeout_ms": p["timeout_ms"], "wall_s": p["wall_s"],
        "speed_x_realtime": p["speed_x_realtime"],
        # CPU time of each node process over the run (less moved by other work than wall_s)
        "cpu_s": {"plant": p.get("cpu_s"), "controller": ctrl.get("cpu_s")},
        "deadline_misses": sum(p["deadline_misses"].values()),
        "misses_by_reason": p["deadline_misses"],
        "messages": messages,
        "faults": {k: {"injected": injected[k], "detected": detected[k]} for k in FAULT_CLASSES},
        # under the real-time clock a deadline miss makes its command and diagnostics late (2
        # frames "delayed" per miss that no injector made): allowed beside the injected ones
        "faults_ok": all(injected[k] == detected[k] or (
            k == "delayed" and p["clock"] == "realtime"
            and injected[k] <= detected[k] <= injected[k] + 2 * p["deadline_misses"].get("timeout", 0))
            for k in FAULT_CLASSES),
        "controller": {k: ctrl[k] for k in ("answered", "held", "unanswered", "restarts",
                                            "skipped", "warm_up_s")},
        "saturated": {**p["saturated"], **{f"EMS:{k}": v for k, v in ctrl["saturated"].items()}},
        # controller_step: the node's whole step (status set complete -> command sent);
        # strategy_step: the strategy's own step inside it (what ControllerDiag reports)
        "timing_ms": {"controller_step": _stats(t["processing_s"]),
                      "strategy_step": _stats(t["step_time_s"]),
                      "status_to_command": _stats(p["rtt_s"]),
                      "transport_rtt": _stats(transport_rtt)},
        "jitter_ms": _stats(p.get("jitter_s", [])),
        "auth": _auth_summary(p["auth"], ctrl["auth"]),
        "session_rejected": {"plant": p["session_rejected"], "controller": ctrl["session_rejected"]},
        "log": p["log"], "log_frames": p["log_frames"],
    }
    return doc


def _auth_summary(plant: dict[str, Any], ctrl: dict[str, Any]) -> dict[str, Any]:
    """SecOC of both nodes: the mode, the unauthenticated frames each received (by message),
    and the cost per frame of signing and verifying (microseconds)."""
    if plant.get("mode") != "on" or ctrl.get("mode") != "on":
        return {"mode": "off"}
    return {"mode": "on", "mac_bits": plant["mac_bits"], "freshness_bits": plant["freshness_bits"],
            "unauthenticated": {"plant": plant["unauthenticated"], "controller": ctrl["unauthenticated"]},
            "unauthenticated_total": sum(plant["unauthenticated"].values())
            + sum(ctrl["unauthenticated"].values()),
            # per authenticator (one group of frames) ...
            "cost_us": {"plant_sign": plant["sign_us"], "plant_verify": plant["verify_us"],
                        "controller_sign": ctrl["sign_us"], "controller_verify": ctrl["verify_us"]},
            # ... and per frame it covers (the authenticator's cost over its frame count)
            "cost_us_per_frame": {"plant_sign": plant.get("sign_us_per_frame"),
                                  "plant_verify": plant.get("verify_us_per_frame"),
                                  "controller_sign": ctrl.get("sign_us_per_frame"),
                                  "controller_verify": ctrl.get("verify_us_per_frame")},
            "authenticators": {"plant_sent": plant.get("authenticators_sent"),
                               "controller_sent": ctrl.get("authenticators_sent")}}


# ---------------------------------------------------------------------------------- run
@dataclass
class RunOptions:
    transport: str = "remote"
    channel: str | None = None          # socketcan: vcan0; udp_multicast: the group
    clock: str = "lockstep"
    period_ms: float = 100.0
    timeout_ms: float = 1000.0
    faults: str | None = None           # a profile name or path
    log_path: Path | None = None
    start_timeout_s: float = 600.0
    stop_timeout_s: float = 10.0
    auth: bool = True                   # SecOC with a key drawn for this run (hil.secoc)


def run_hil(spec: RunSpec, opts: RunOptions, child: list[str], progress: Progress | None = None,
            keep: Path | None = None) -> dict[str, Any]:
    """Run ``spec`` as HIL: bus and both nodes, then the merged document.

    ``child`` is the command prefix that runs ``emt hil`` (the CLI passes
    ``[python, -c, "...main()", "hil"]``); ``keep`` keeps the processes' files there."""
    from hil.faults import load_profile

    profile = load_profile(opts.faults) if opts.faults else None   # bad profiles fail here
    if opts.log_path is not None:
        check_log_path(opts.log_path)
    make_clock(opts.clock, opts.period_ms, opts.timeout_ms)
    key = new_key() if opts.auth else None
    if key is not None and opts.log_path is not None:
        # beside the log, so that emt hil replay can verify its authenticators (the key
        # served this run only)
        key_path = Path(str(opts.log_path) + ".key")
        key_path.unlink(missing_ok=True)
        write_key(key_path, key)
    if opts.transport == "virtual":
        return _run_in_process(spec, opts, profile, progress, key)
    with contextlib.ExitStack() as stack:
        work = keep or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="emt-hil-")))
        spec_file = work / "spec.json"
        spec_file.write_text(spec.to_json())
        from emtmpc.sim.build import write_controller_setup

        setup_file = work / "setup.json"       # the controller process never opens the cycle
        write_controller_setup(spec, setup_file)
        pstats, cstats = work / "plant.json", work / "controller.json"
        common = ["--spec", str(spec_file), "--parent-pid", str(os.getpid())]
        if key is not None:      # in a file only the user may read; never on a command line
            common += ["--key-file", str(write_key(work / "run.key", key))]
        else:
            common += ["--auth", "off"]
        if opts.faults:
            common += ["--faults", str(opts.faults)]
        plant_cmd = [*child, "plant", *common, "--clock", opts.clock, "--period-ms", str(opts.period_ms),
                     "--timeout-ms", str(opts.timeout_ms), "--start-timeout-s", str(opts.start_timeout_s),
                     "--stats", str(pstats)]
        if opts.log_path is not None:
            plant_cmd += ["--log", str(opts.log_path)]
        ctrl_cmd = [*child, "controller", *common, "--stats", str(cstats), "--setup", str(setup_file)]
        if opts.clock == "realtime":
            ctrl_cmd.append("--warm-up")
        bus_args = _bus_args(opts)
        with _Children(opts.stop_timeout_s, opts.log_path, pstats) as kids:
            if opts.transport == "remote":
                port_file = work / "hub.url"
                kids.start("plant", [*plant_cmd, "--interface", "virtual", "--serve", "127.0.0.1:0",
                                     "--port-file", str(port_file)])
                url = kids.wait_file(port_file, opts.start_timeout_s, "plant")
                kids.start("controller", [*ctrl_cmd, "--interface", "remote", "--channel", url])
            else:
                kids.start("plant", plant_cmd + bus_args)
                kids.start("controller", ctrl_cmd + bus_args)
            kids.wait_all()
        plant = json.loads(pstats.read_text())
        ctrl = json.loads(cstats.read_text())
    return merge_reports(plant, ctrl, transport=opts.transport)


def _bus_args(opts: RunOptions) -> list[str]:
    if opts.transport == "socketcan":
        return ["--interface", "socketcan", "--channel", opts.channel or "vcan0"]
    if opts.transport == "udp_multicast":
        args = ["--interface", "udp_multicast", "--bus-kwargs", "hop_limit=0"]
        return args + (["--channel", opts.channel] if opts.channel else [])
    if opts.transport == "remote":
        return []
    raise CANError(f"--transport {opts.transport!r}: choose remote, socketcan, virtual or "
                   "udp_multicast")


def _run_in_process(spec, opts: RunOptions, profile: FaultProfile | None,
                    progress: Progress | None, key: bytes | None) -> dict[str, Any]:
    """Both nodes in this process on one ``virtual`` channel (the controller in a thread)."""
    from emtmpc.sim.build import write_controller_setup

    channel = opts.channel or new_virtual_channel()
    cfg = BusConfig("virtual", channel)
    work = tempfile.TemporaryDirectory(prefix="emt-hil-")
    setup_file = Path(work.name) / "setup.json"
    write_controller_setup(spec, setup_file)
    stop = threading.Event()
    out: dict[str, Any] = {}

    def controller() -> None:
        try:
            out["ctrl"] = controller_main(spec, ControllerOptions(
                bus=cfg, faults=profile, warm_up=opts.clock == "realtime", key=key,
                setup_file=setup_file), stop=stop)
        except BaseException as exc:  # noqa: BLE001 -- reported by the main thread
            out["error"] = exc

    thread = threading.Thread(target=controller, name="emt-hil-controller")
    thread.start()
    try:
        plant = plant_main(spec, PlantOptions(bus=cfg, clock=opts.clock, period_ms=opts.period_ms,
                                              timeout_ms=opts.timeout_ms, faults=profile,
                                              log_path=opts.log_path, key=key,
                                              start_timeout_s=opts.start_timeout_s), progress)
    finally:
        thread.join(opts.stop_timeout_s)
        if thread.is_alive():
            stop.set()
            thread.join(opts.stop_timeout_s)
        work.cleanup()
    if "error" in out:
        err = out["error"]
        if isinstance(err, (EmtError, Interrupted)):
            raise err
        raise CANError(f"controller node failed: {err!r}")
    return merge_reports(plant, out["ctrl"], transport="virtual")


class _Children:
    """Child processes watched together: any death stops the others (SIGTERM, then SIGKILL).

    A child stopped by SIGINT or SIGTERM (exit 130 / 143) is the stop path: the others are
    stopped and :class:`~hil.link.Interrupted` is raised with that signal. Every message says
    what the log holds, read back (:func:`hil.record.log_summary`).

    SIGINT and SIGTERM to this process are recorded, never raised where they land: the waits
    (:meth:`wait_file`, :meth:`wait_all`) raise :class:`~hil.link.Interrupted` at their next
    check, within one poll. An exception raised asynchronously inside :mod:`subprocess`'s own
    bookkeeping (``Popen.poll`` holds a lock while it reaps) could leave a child that can never
    be waited for, and the stop path would hang. A third signal kills the children and ends
    this process at once."""

    def __init__(self, stop_timeout_s: float, log_path: Path | None = None,
                 plant_stats: Path | None = None) -> None:
        self.stop_timeout_s = stop_timeout_s
        self.log_path = log_path
        self.plant_stats = plant_stats
        self.procs: dict[str, subprocess.Popen] = {}
        #: the signals received, in order (the first one is the run's exit code): recorded
        #: only (on_signals with no action for the first), acted on at the waits' checks
        self.signals: list[int] = []
        self._signals = on_signals(before_exit=self._kill_all)

    def __enter__(self) -> _Children:
        self.signals = self._signals.__enter__().received
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop_all()
        finally:
            self._signals.__exit__(None, None, None)

    def _kill_all(self) -> None:
        """The third signal: the stop hangs, so kill what is left (the process ends next)."""
        for p in self.procs.values():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGKILL)

    def start(self, name: str, cmd: list[str]) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([_code_root(), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        log.info("starting %s: %s", name, " ".join(cmd))
        self.procs[name] = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL,
                                            stdout=subprocess.DEVNULL, start_new_session=True)

    def saved(self) -> str:
        return log_summary(self.log_path) if self.log_path is not None else "no log asked for"

    def _check(self) -> None:
        if self.signals:
            self.stop_all()
            signum = signal.Signals(self.signals[0])
            raise Interrupted(signum.name, int(signum))
        for name, p in self.procs.items():
            rc = p.poll()
            if rc is None or rc == 0:
                continue
            others = " and ".join(n for n in self.procs if n != name) or "nothing else"
            self.stop_all()
            if rc in (130, 143, -signal.SIGINT, -signal.SIGTERM):
                signum = signal.SIGINT if rc in (130, -signal.SIGINT) else signal.SIGTERM
                raise Interrupted(f"the {name} process was stopped by {signum.name}; {others} "
                                  f"stopped; {self.saved()}", int(signum))
            if name == "plant" and rc == ControllerLost.exit_code:
                lost = {}
                with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
                    lost = json.loads(self.plant_stats.read_text())["plant"]["controller_lost"]  # type: ignore[union-attr]
                raise ControllerLost(f"the controller went silent at stage {lost.get('since_stage')} "
                                     f"and never came back: the plant ran the last "
                                     f"{lost.get('stages')} stage(s) on its own policy; {self.saved()}")
            what = (f"signal {-rc} (no message of its own)" if rc < 0
                    else f"exit code {rc} (its message is above)")
            raise CANError(f"the {name} process ended with {what}; {others} stopped; {self.saved()}")

    def wait_file(self, path: Path, timeout_s: float, name: str) -> str:
        deadline = time.monotonic() + timeout_s
        while not path.exists():
            self._check()
            if self.procs[name].poll() is not None:
                raise CANError(f"the {name} process ended before it was ready")
            if time.monotonic() > deadline:
                raise CANError(f"the {name} process was not ready within {timeout_s:g} s")
            time.sleep(0.02)
        return path.read_text().strip()

    def wait_all(self) -> None:
        while any(p.poll() is None for p in self.procs.values()):
            self._check()
            time.sleep(0.05)
        self._check()

    def stop_all(self) -> None:
        live = [p for p in self.procs.values() if p.poll() is None]
        for p in live:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for p in live:
            try:
                p.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                log.warning("process %d did not stop on SIGTERM: killed", p.pid)
                p.kill()
                p.wait()


def _code_root() -> str:
    """The folder holding the ``emtmpc`` and ``hil`` packages this process runs (the children
    must run the same code, e.g. a source checkout ahead of an installed copy)."""
    import emtmpc

    return str(Path(emtmpc.__file__).resolve().parent.parent)
