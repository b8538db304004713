"""Links of the node split over the CAN database: :class:`DbcLink` (no bus) and :class:`CanLink`.

Both implement :class:`emtmpc.sim.link.Link` (``exchange(status) -> ControlReply``), so the one
loop (:func:`emtmpc.sim.loop.run_loop`) drives them like the in-process link.

* :class:`DbcLink` (``emt simulate --link dbc``, built by :func:`make_dbc_link`): every message
  is encoded to frames and decoded again through the DBC with E2E protection, the controller's
  frame handling included, with no bus in between. It shows what CAN quantisation alone does to
  a result, and it is what a lockstep CAN run must equal bit for bit.
* :class:`CanLink`: the plant's end over a :class:`~hil.transport.BusPort`, with one of two
  clocks: :class:`Lockstep` (wait for the reply of stage k before stage k+1; deterministic) or
  :class:`Realtime` (``period_s`` of wall time per stage; a reply that is not there when the
  period ends is a deadline miss, and the plant applies its own safe policy).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from emtmpc.errors import CANError
from emtmpc.messages import ControlReply, PlantStatus
from hil.codec import Codec
from hil.dbc import EMS, PLANT
from hil.endpoints import ControllerEndpoint, PlantEndpoint
from hil.transport import BusPort

if TYPE_CHECKING:
    from emtmpc.sim.controller_node import ControllerNode

log = logging.getLogger(__name__)

#: lockstep: after this many consecutive stages without any reply the controller is taken for
#: lost and the plant stops waiting for it until it is heard again
LOST_AFTER = 5
#: frames still taken from the queue once a stage's deadline has passed
DRAIN_AFTER_DEADLINE = 256


class DbcLink:
    """Status -> frames -> controller endpoint -> frames -> reply, in process (no bus)."""

    name = "dbc"

    def __init__(self, node: ControllerNode, *, spec_hash: int = 0) -> None:
        self.plant = PlantEndpoint(Codec(sender=PLANT), spec_hash)
        self.controller = ControllerEndpoint(node, Codec(sender=EMS), spec_hash,
                                             send_now=self.plant.on_frame)
        self._started = False

    def _deliver(self, frames: list[can.Message], to_controller: bool) -> None:
        for f in frames:
            if to_controller:
                self._deliver(self.controller.on_frame(f), to_controller=False)
            else:
                self.plant.on_frame(f)

    def exchange(self, status: PlantStatus) -> ControlReply:
        if not self._started:    # the same hand-shake as on a bus
            self._started = True
            self._deliver([self.controller.alive_frame("ready")], to_controller=False)
            self._deliver([self.plant.run_frame("running", status.k)], to_controller=True)
        self._deliver(self.plant.begin(status), to_controller=True)
        return self.plant.finish("no-valid-command")

    def close(self) -> None:
        return None


def make_dbc_link(controller_node: ControllerNode) -> DbcLink:
    """The ``dbc`` link around an in-process controller node (``emt simulate --link dbc``)."""
    return DbcLink(controller_node)


# ---------------------------------------------------------------------------------- clocks
@dataclass(frozen=True)
class Lockstep:
    """Wait for the reply of stage k before stage k+1: up to ``timeout_s``, or, once the
    controller has acknowledged the stage's set (it is stepping), up to ``step_timeout_s``."""

    timeout_s: float = 1.0
    step_timeout_s: float = 300.0
    name: str = "lockstep"
    realtime: bool = False


@dataclass(frozen=True)
class Realtime:
    """Stage k owns the wall-time slot [t0 + k P, t0 + (k+1) P); the reply must come in it."""

    period_s: float = 0.1
    name: str = "realtime"
    realtime: bool = True


class Interrupted(BaseException):
    """The process was asked to stop (SIGINT/SIGTERM), its parent is gone, or a child of
    ``emt hil run`` was stopped: the documented stop path (exit ``128 + signum``: 130 on
    SIGINT, 143 on SIGTERM). A BaseException, so that no ``except Exception`` of a transport
    turns it into a transport failure."""

    def __init__(self, why: str, signum: int = 2) -> None:
        super().__init__(why)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


@dataclass
class Timing:
    """Per stage (seconds): status sent -> valid command in (None: none)."""

    rtt_s: list[float | None] = field(default_factory=list)
    #: real time: the status set's send time minus its slot's start, per stage [s]
    jitter_s: list[float] = field(default_factory=list)
    started_at: float = 0.0
    ended_at: float = 0.0


class CanLink:
    """The plant's end of the CAN protocol (docs/hil.md) over ``port``."""

    name = "can"

    def __init__(self, port: BusPort, endpoint: PlantEndpoint, clock: Lockstep | Realtime, *,
                 parent_pid: int | None = None) -> None:
        self.port = port
        self.ep = endpoint
        self.clock = clock
        self.timing = Timing()
        self._t0 = 0.0
        self._silent = 0                 # consecutive stages without a word from the controller
        self._stopped_until = -1         # own stop (fault): silent up to this stage (excl.)
        self._absent = False
        self._absent_since = -1
        self._parent = parent_pid
        self._next_watch = 0.0
        self.plant_stops = 0

    # ------------------------------------------------------------------ start and end
    def start(self, *, timeout_s: float = 300.0, clients: Callable[[], int] | None = None, min_clients: int = 0,
              heartbeat_s: float = 0.1) -> None:
        """Wait for the controller's EMS_Alive (and, through ``clients()``, for ``min_clients``
        hub clients: late clients miss frames), then announce the run."""
        deadline = time.monotonic() + timeout_s
        next_beat = 0.0
        while True:
            now = time.monotonic()
            if now >= next_beat:
                for f in self.ep.run_frames("waiting", 0):
                    self.port.send(f)
                next_beat = now + heartbeat_s
            msg = self.port.recv(min(0.05, max(deadline - now, 0.0)))
            if msg is not None:
                self.ep.on_frame(msg)
            ready = self.ep.ems_state in ("ready", "running")
            if ready and (clients is None or clients() >= min_clients):
                break
            if time.monotonic() >= deadline:
                raise CANError(f"no controller node answered within {timeout_s:g} s on "
                               f"{self.port.config.describe()} (python-can's virtual interface "
                               f"does not cross processes: use remote)")
            self._watch()
        for f in self.ep.run_frames("running", 0):
            self.port.send(f)
        self._t0 = time.perf_counter()
        self.timing.started_at = self._t0

    def finish(self, state: str = "finished") -> None:
        self.timing.ended_at = time.perf_counter()
        try:
            self.port.send(self.ep.run_frame(state, max(self.ep.stage + 1, 0)))
        except CANError as exc:
            log.info("could not announce the end (%s)", exc)

    def close(self) -> None:
        return None                      # the port belongs to whoever opened it

    # ------------------------------------------------------------------ one stage
    def exchange(self, status: PlantStatus) -> ControlReply:
        k = status.k
        faults = self.ep.faults
        if k < self._stopped_until:
            self.timing.rtt_s.append(None)
            return self.ep.skip(k, "plant-stopped")
        if k == self._stopped_until:
            self._restart(k)
        stop = faults.stop_starting(k) if faults is not None else 0
        if stop:
            log.info("stage %d: plant node stops for %d stage(s)", k, stop)
            self._stopped_until = k + stop
            self.plant_stops += 1
            self.timing.rtt_s.append(None)
            return self.ep.skip(k, "plant-stopped")

        clock = self.clock
        if isinstance(clock, Realtime):
            # the set is made while the slot has not begun, and sent at its start: encoding,
            # E2E and SecOC are not paid inside the slot (the period jitter measures the rest)
            ready = self.ep.status_frames(status)
            slot = self._t0 + k * clock.period_s
            self._pump_until(slot, stop_when_ended=False)
            deadline = slot + clock.period_s
            frames = self.ep.begin(status, ready)
            self.timing.jitter_s.append(time.perf_counter() - slot)
        else:
            frames = self.ep.begin(status)
        self.port.send_all(frames)         # one group: one authenticator
        sent = time.perf_counter()
        if isinstance(clock, Lockstep):
            deadline = sent + (0.0 if self._absent else clock.timeout_s)
        got = self._pump_until(deadline, stop_when_ended=True)
        if isinstance(clock, Lockstep) and not self.ep.ended and self.ep.acked:
            later = self._pump_until(sent + clock.step_timeout_s, stop_when_ended=True)
            got = got if got is not None else later
        self.timing.rtt_s.append(got - sent if got is not None else None)
        reason = "" if self.ep.command is not None else (
            "no-valid-command" if self.ep.ended or self.ep.diag is not None else "timeout")
        self._track_presence()
        return self.ep.finish(reason)

    def _pump_until(self, deadline: float, *, stop_when_ended: bool) -> float | None:
        """Receive until ``deadline`` (perf_counter) or, if asked, until the reply is complete;
        the time the valid command came, if it did. What is queued at the deadline is still
        taken, but at most ``DRAIN_AFTER_DEADLINE`` frames: a flood of frames (another node's)
        must not hold the stage."""
        got = None
        over = 0
        while True:
            if stop_when_ended and self.ep.ended:
                break
            remaining = deadline - time.perf_counter()
            msg = self.port.recv(max(min(remaining, 0.1), 0.0))
            self._watch()
            if msg is not None:
                had = self.ep.command is not None
                self.ep.on_frame(msg)
                if not had and self.ep.command is not None:
                    got = time.perf_counter()
                if remaining > 0:
                    continue
                over += 1
                if over < DRAIN_AFTER_DEADLINE:
                    continue
                break
            if remaining <= 0:
                break
        if got is None and self.ep.command is not None:
            got = time.perf_counter()
        return got

    def _track_presence(self) -> None:
        """Lockstep: stop waiting for a controller that is gone; wait again once heard. (Any
        word counts, a late reply that came between two stages too: late is not silent.)"""
        heard, self.ep.heard_any = self.ep.heard_any, False
        if heard:
            if self._absent:
                log.info("stage %d: controller heard again", self.ep.stage)
            self._silent, self._absent = 0, False
        else:
            self._silent += 1
            if not self._absent and (self._silent >= LOST_AFTER or self.ep.ems_state == "stopped"):
                log.warning("stage %d: no word from the controller for %d stage(s): running on "
                            "the plant's own policy without waiting", self.ep.stage, self._silent)
                self._absent = True
                self._absent_since = self.ep.stage - self._silent + 1

    def lost_report(self) -> dict[str, int] | None:
        """The controller went silent and never came back: since which stage, for how many
        stages (the plant's own policy ran them); None if it answered to the end."""
        if not self._absent:
            return None
        return {"since_stage": self._absent_since,
                "stages": self.ep.stage - self._absent_since + 1}

    def _restart(self, k: int) -> None:
        self.ep.restart()
        while self.port.recv(0.0) is not None:   # what arrived while stopped is not heard
            pass
        for f in self.ep.run_frames("running", k):
            self.port.send(f)
        log.info("stage %d: plant node restarted (boot %d)", k, self.ep.boot)

    def _watch(self) -> None:
        """Stop when the parent process is gone (an orphan must not run on)."""
        if self._parent is None:
            return
        now = time.monotonic()
        if now >= self._next_watch:
            self._next_watch = now + 0.5
            if os.getppid() != self._parent:
                raise Interrupted("parent process gone", 15)
