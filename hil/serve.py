"""The controller node's process loop: a :class:`~hil.endpoints.ControllerEndpoint` on a bus.

:func:`serve` announces the node (EMS_Alive every ``heartbeat_s`` until the plant starts the
run), then answers every status set until the plant says the run is over. It records, per
answered stage, the strategy's step time and the node's processing time (PLANT_Clock in ->
reply out), the figures of ``emt hil bench``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field

from emtmpc.errors import CANError
from hil.dbc import CLOCK, COMMAND, RUN, RUN_INFO, crc_ok
from hil.endpoints import ControllerEndpoint
from hil.link import Interrupted
from hil.transport import BusPort

log = logging.getLogger(__name__)

#: unauthenticated mode: how long an "aborted" must stand (no more of the run after it) before
#: the controller takes it as the plant's (hil.endpoints, the session)
ABORT_GRACE_S = 0.5
#: frames taken from the queue at once (real time: the newest PLANT_Clock among them decides
#: which older sets are skipped); about 3 stages' frames with authentication
MAX_BATCH = 64


@dataclass
class ServeStats:
    stage: list[int] = field(default_factory=list)
    step_time_s: list[float] = field(default_factory=list)      # the strategy's step
    processing_s: list[float] = field(default_factory=list)     # clock frame in -> command sent


def _check_stop(stop: threading.Event | None, parent_pid: int | None, now: float,
                next_watch: float) -> float:
    """Raise :class:`Interrupted` when ``stop`` is set or (checked every 0.5 s) the parent
    process is gone; the next time the parent is to be checked."""
    if stop is not None and stop.is_set():
        raise Interrupted("stop requested", 15)
    if parent_pid is not None and now >= next_watch:
        if os.getppid() != parent_pid:
            raise Interrupted("parent process gone", 15)
        return now + 0.5
    return next_watch


def serve(port: BusPort, ep: ControllerEndpoint, *, heartbeat_s: float = 0.1,
          idle_timeout_s: float = 600.0, parent_pid: int | None = None,
          stop: threading.Event | None = None) -> ServeStats:
    """Run the controller's end of the protocol on ``port`` until the plant ends the run.

    Raises :class:`CANError` when nothing comes from the plant for ``idle_timeout_s`` and
    :class:`~hil.link.Interrupted` when ``stop`` is set or the parent process is gone."""
    stats = ServeStats()
    ep.send_now = port.send
    clock_id = ep.codec.db.frame_id(CLOCK)
    command_id = ep.codec.db.frame_id(COMMAND)
    last_heard = time.monotonic()
    next_beat = 0.0
    next_watch = 0.0
    abort_seen = None
    while not ep.finished:
        now = time.monotonic()
        if ep.abort_pending:
            abort_seen = abort_seen or now
            if now - abort_seen >= ABORT_GRACE_S:
                ep.finished = "aborted"
                break
        else:
            abort_seen = None
        if not ep.started and now >= next_beat:
            port.send(ep.alive_frame("ready"))
            next_beat = now + heartbeat_s
        msg = port.recv(0.05)
        if msg is not None:
            last_heard = time.monotonic()
            batch = [msg]
            # what is queued, in order, but at most MAX_BATCH frames: a controller slower than
            # the frames coming in would otherwise never stop draining, never answer
            while len(batch) < MAX_BATCH and (more := port.recv(0.0)) is not None:
                batch.append(more)
            if ep.realtime:
                ep.newest_clock = max([ep.newest_clock] + [_clock_stage(ep, m, clock_id)
                                                           for m in batch])
            for m in batch:
                _answer(port, ep, m, stats, clock_id, command_id)
            continue
        now = time.monotonic()
        if now - last_heard > idle_timeout_s:
            raise CANError(f"no frame from the plant for {idle_timeout_s:g} s on "
                           f"{port.config.describe()}")
        next_watch = _check_stop(stop, parent_pid, now, next_watch)
    log.info("controller: run %s after %d answered, %d held, %d unanswered stage(s)",
             ep.finished, ep.answered, ep.held, ep.unanswered)
    return stats


def await_run_info(port: BusPort, ep: ControllerEndpoint, *, timeout_s: float = 600.0,
                   parent_pid: int | None = None,
                   stop: threading.Event | None = None) -> tuple[int, float]:
    """The run's (number of stages, stage length [s]) from the plant's PLANT_RunInfo, heard
    before this node announces itself (no EMS_Alive yet: the plant waits for it, repeating
    PLANT_RunInfo and PLANT_Run waiting every 100 ms). Only the life-cycle frames are taken;
    what else arrives meanwhile belongs to no session of this node yet."""
    run_id, info_id = ep.codec.db.frame_id(RUN), ep.codec.db.frame_id(RUN_INFO)
    deadline = time.monotonic() + timeout_s
    next_watch = 0.0
    while ep.run_info is None:
        msg = port.recv(0.05)
        if msg is not None and msg.arbitration_id in (run_id, info_id):
            ep.on_frame(msg)
            continue
        now = time.monotonic()
        if now > deadline:
            raise CANError(f"no PLANT_RunInfo from a plant of this spec within {timeout_s:g} s on "
                           f"{port.config.describe()}: a controller without --setup learns the "
                           f"run's length from it (prepare a setup with emt hil setup for a plant "
                           f"that does not send it)")
        next_watch = _check_stop(stop, parent_pid, now, next_watch)
    return ep.run_info


def _clock_stage(ep: ControllerEndpoint, msg, clock_id: int) -> int:
    if msg.arbitration_id != clock_id or not crc_ok(msg.data, clock_id):
        return -1
    return ep.codec.decode(msg).stage


def _answer(port: BusPort, ep: ControllerEndpoint, msg, stats: ServeStats, clock_id: int,
            command_id: int) -> None:
    """One frame through the endpoint; what it answers goes out; the timing of a step."""
    t_in = time.perf_counter()
    answered = ep.answered
    t_out = None
    frames = ep.on_frame(msg)
    if frames:
        port.send_all(frames)             # one group: one authenticator
        if any(f.arbitration_id == command_id for f in frames):
            t_out = time.perf_counter()
    if msg.arbitration_id == clock_id and ep.answered > answered and t_out is not None:
        stats.stage.append(ep.closed)
        diag = ep.node.last_diag
        stats.step_time_s.append(float(diag.step_time_s) if diag else float("nan"))
        stats.processing_s.append(t_out - t_in)
