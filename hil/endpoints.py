"""The two ends of the CAN protocol as state machines over frames (no bus, no wall clock).

:class:`ControllerEndpoint` turns the PLANT frames it receives into the EMS frames to send:
it assembles the status set of a stage, steps the controller node when PLANT_Clock completes
it, holds its last command when the set is incomplete or invalid, and re-enacts its own
scheduled stops. :class:`PlantEndpoint` makes the status set of a stage and collects the
controller's reply. The live processes (:mod:`hil.link`, :mod:`hil.serve`), the ``dbc`` link
and the log replay all drive these same two classes, which is why a lockstep run over a bus,
the ``dbc`` link and a replay agree bit for bit. The protocol is documented in docs/hil.md.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from emtmpc.errors import CANError
from emtmpc.messages import Command, ControllerDiag, ControlReply, PlantStatus
from hil.codec import EMS_STATES, RUN_STATES, Codec, Decoded
from hil.dbc import ALIVE, CLOCK, COMMAND, DIAG, EMS, PLANT, RUN, RUN_INFO
from hil.faults import TxFaults
from hil.ratelog import RateLimited
from hil.receive import Receiver

if TYPE_CHECKING:
    from emtmpc.sim.controller_node import ControllerNode

log = logging.getLogger(__name__)

#: unauthenticated mode: mismatched EMS_Alive heard before any matching one after which the
#: plant takes it that the controller truly runs another spec (2 s of its heartbeats)
SPEC_MISMATCH_FATAL = 20


def _check_hash(what: str, theirs: int, ours: int) -> None:
    if theirs != ours:
        raise CANError(f"{what} runs a different specification (spec hash {theirs:07x}, "
                       f"this node {ours:07x}): start both nodes from the same spec")


@dataclass
class ControllerEndpoint:
    """The EMS side: ``on_frame(msg) -> frames to send`` (see the module docstring)."""

    node: ControllerNode               # reset(), step(status), last_diag
    codec: Codec
    spec_hash: int
    faults: TxFaults | None = None
    sends_diag: bool = True
    #: sends a frame at once (the acknowledgement of a complete set, before the step); None:
    #: not acknowledged (a replay)
    send_now: Callable[[can.Message], None] | None = None
    boot: int = 0
    #: frames reach this endpoint only after SecOC verification (hil.secoc)
    authenticated: bool = False
    #: the run's number of stages, if known: a "finished" must come after the last one
    n_stages: int | None = None
    rx: Receiver = field(init=False)
    plant_boot: int | None = None
    started: bool = False
    #: unauthenticated mode: an "aborted" heard; the serve loop ends the run unless more of
    #: the run follows (then it was not the plant's)
    abort_pending: bool = False
    finished: str = ""                 # "finished" / "aborted" once the plant says so
    realtime: bool = False
    closed: int = -1                   # last stage answered or given up
    answered: int = 0
    held: int = 0
    unanswered: int = 0
    restarts: int = 0
    skipped: int = 0                   # real time: sets already overtaken by a newer one
    #: real time: the newest PLANT_Clock stage already received (set by the serve loop); a set
    #: older than it is past its deadline and is not worked on
    newest_clock: int = -1
    _collecting: int = -1
    _parts: dict[str, Decoded] = field(default_factory=dict)
    _last_cmd: Command | None = None
    _last_diag: ControllerDiag | None = None
    _down_until: int | None = None
    _heard_stage: int = -1             # newest stage of a plant frame taken
    #: the session's (n_stages, dt [s]) from the PLANT_RunInfo right before the first
    #: PLANT_Run of the session's spec hash (None until then; dt 0.0: not sent in whole ms)
    run_info: tuple[int, float] | None = None
    _info_heard: tuple[int, int, float] | None = None
    session: RateLimited = field(init=False)

    def __post_init__(self) -> None:
        self.rx = Receiver(self.codec, PLANT)
        self.session = RateLimited(log, "PLANT life-cycle frame (session)")
        db = self.codec.db
        self._run_id, self._info_id = db.frame_id(RUN), db.frame_id(RUN_INFO)
        self._plant_ids = frozenset(i for i in db.by_id if db.sender(i) == PLANT)

    def alive_frame(self, state: str = "ready", stage: int | None = None) -> can.Message:
        return self.codec.alive_frame(state, max(self.closed, 0) if stage is None else stage,
                                      boot=self.boot, sends_diag=self.sends_diag,
                                      spec_hash=self.spec_hash)

    @property
    def down(self) -> bool:
        return self._down_until is not None

    # ------------------------------------------------------------------ frames in
    def on_frame(self, msg: can.Message) -> list[can.Message]:
        mid = msg.arbitration_id
        if mid == self._run_id:
            self._on_run(msg)
            return []
        if mid == self._info_id:
            dec = self.rx.lifecycle(msg)
            if dec is not None:
                self._info_heard = (dec.stage, int(dec.values["RunStages"]),
                                    float(dec.values["StageTime_ms"]) / 1e3)
            return []
        if mid not in self._plant_ids:
            return []
        out: list[can.Message] = []
        if self._down_until is not None:
            if not self._restart_due(msg):
                return []            # a stopped node hears nothing
            out.append(self._restart())
        v = self.rx.check(msg, self.closed)
        f = v.frame
        if v.kind == "ok" and f is not None:
            if self.abort_pending and f.stage > self._heard_stage:
                self.abort_pending = False
                self.session.note("aborted", f"the run went on after it (stage {f.stage})")
            self._heard_stage = max(self._heard_stage, f.stage)
            if f.stage > self._collecting:
                self._new_set(f.stage)
            elif f.stage < self._collecting:
                return out           # an older stage after a newer one: nothing to do
            if v.name == CLOCK:
                out += self._close(f)
            else:
                self._parts[v.name] = f
        elif v.kind == "out_of_range" and f is not None and v.name == CLOCK:
            if f.stage > self._collecting:
                self._new_set(f.stage)
            out += self._give_up(f.stage, hold=True)
        elif v.kind == "corrupted" and v.name == CLOCK and self._collecting > self.closed:
            out += self._give_up(self._collecting, hold=True)   # the set's end came damaged
        return out

    def _on_run(self, msg: can.Message) -> None:
        dec = self.rx.lifecycle(msg)
        if dec is None:
            return
        v = dec.values
        theirs = int(v["PlantSpecHash"])
        if theirs != self.spec_hash:
            if self.authenticated:
                _check_hash("the plant", theirs, self.spec_hash)
            self.session.note("spec_hash", f"PLANT_Run with spec hash {theirs:07x} (this node "
                                           f"{self.spec_hash:07x})")
            return
        code = int(v["RunState"])
        if code >= len(RUN_STATES):
            self.session.note("state", f"PLANT_Run with RunState {code}")
            return
        state = RUN_STATES[code]
        info = self._info_heard
        if self.run_info is None and info is not None and info[0] == dec.stage:
            self.run_info = (info[1], info[2])      # bound to the session's first PLANT_Run
        boot = int(v["PlantBoot"])
        if self.plant_boot is not None and boot != self.plant_boot:
            restart = (boot == (self.plant_boot + 1) % 16 and dec.stage > self._heard_stage + 1
                       and state == "running")
            if not (self.authenticated or restart):
                self.session.note("boot", f"PLANT_Run of boot {boot} at stage {dec.stage} (the "
                                          f"session's plant: boot {self.plant_boot}, heard at "
                                          f"stage {self._heard_stage})")
                return
            self.rx.detected["plant_stop"] += 1
            self.rx.reset()
            log.info("plant restarted (boot %d) before stage %d", boot, dec.stage)
        self.plant_boot = boot
        if state == "running":
            self.started = True
            self.realtime = bool(v["RealtimeClock"])
            if hasattr(self.node, "realtime"):   # the strategy's time budget: real time only
                self.node.realtime = self.realtime
        elif state == "waiting":
            if self.started:
                self.session.note("state", f"PLANT_Run waiting at stage {dec.stage} in a "
                                           f"running session")
        elif state == "finished":
            early = dec.stage <= self._heard_stage or (
                self.n_stages is not None and dec.stage < self.n_stages)
            if early and not self.authenticated:
                self.session.note("finished", f"PLANT_Run finished at stage {dec.stage} (heard "
                                              f"stage {self._heard_stage}, run of "
                                              f"{self.n_stages} stages)")
                return
            self.finished = state
        elif self.authenticated:
            self.finished = state
        else:
            self.abort_pending = True

    def _new_set(self, stage: int) -> None:
        if self._collecting > self.closed:
            self.unanswered += 1     # the set before never completed (its last frame is missing)
            self.closed = self._collecting
        self._collecting = stage
        self._parts = {}

    def _close(self, clock: Decoded) -> list[can.Message]:
        k = clock.stage
        need = self.codec.expected_set(int(clock.values["SetMask"]))
        if not need <= set(self._parts):
            missing = ", ".join(sorted(need - set(self._parts)))
            log.info("stage %d: status set incomplete (%s); holding", k, missing)
            return self._give_up(k, hold=True)
        if self.realtime and k < self.newest_clock:
            self.skipped += 1
            return self._give_up(k, hold=False)
        stop = self.faults.stop_starting(k) if self.faults is not None else 0
        if stop:
            log.info("stage %d: controller node stops for %d stage(s)", k, stop)
            self._down_until = k + stop
            return self._give_up(k, hold=False)
        status = self.codec.status_from(self._parts, clock)
        # the acknowledgement, "working on stage k": a lockstep plant waits longer on it, so it
        # goes out at once; under the real-time clock it lengthens no wait, so it goes first in
        # the reply's group (one group, one authenticator and one hand-over less before the step)
        send_now = self.send_now
        ack = self.alive_frame("running", k) if send_now is not None else None
        if send_now is not None and ack is not None and not self.realtime:
            send_now(ack)
            ack = None
        command = self.node.step(status)
        diag = self.node.last_diag
        self.closed = k
        self.answered += 1
        self._last_cmd, self._last_diag = command, diag
        reply = self._send(self.codec.reply_frames(command, diag if self.sends_diag else None), k)
        return reply if ack is None else [ack, *reply]

    def _give_up(self, k: int, *, hold: bool) -> list[can.Message]:
        self.closed = max(self.closed, k)
        if not hold or self._last_cmd is None:
            return []
        self.held += 1
        last, d = self._last_cmd, self._last_diag
        cmd = Command(w_e=last.w_e, t_e=last.t_e, source="hold", k=k)
        diag = ControllerDiag(k=k, soc_est=d.soc_est if d else 0.0, pattern=d.pattern if d else 0,
                              step_time_s=0.0, source="hold")
        return self._send(self.codec.reply_frames(cmd, diag if self.sends_diag else None), k)

    def _send(self, frames: list[can.Message], k: int) -> list[can.Message]:
        return self.faults.apply(frames, k) if self.faults is not None else frames

    # ------------------------------------------------------------------ own stops
    def _restart_due(self, msg: can.Message) -> bool:
        """While stopped, only the stage counter is looked at, to end the stop on time (a
        simulation of a stop lasting a given number of stages)."""
        try:
            dec = self.codec.decode(msg)
        except CANError:
            return False
        return self._down_until is not None and dec.stage >= self._down_until

    def _restart(self) -> can.Message:
        self._down_until = None
        self.boot = (self.boot + 1) % 16
        self.restarts += 1
        self.node.reset()
        self.codec.restart()
        self.rx.reset()
        if self.faults is not None:
            self.faults.restart()
        self._last_cmd = self._last_diag = None
        self._parts = {}
        log.info("controller node restarted (boot %d)", self.boot)
        return self.alive_frame("running")


@dataclass
class PlantEndpoint:
    """The PLANT side: the status set of a stage out, the controller's reply in."""

    codec: Codec
    spec_hash: int
    realtime: bool = False
    faults: TxFaults | None = None
    boot: int = 0
    rx: Receiver = field(init=False)
    ems_boot: int | None = None
    ems_state: str = ""
    sends_diag: bool = False
    stage: int = -1                     # the stage whose reply is awaited
    closed: int = -1
    command: Command | None = None
    diag: ControllerDiag | None = None
    misses: Counter[str] = field(default_factory=Counter)
    heard: bool = False                 # a valid EMS frame arrived since the last stage
    #: a valid EMS frame arrived since the link last looked (late ones between two stages
    #: included: a late controller is not a silent one); the link clears it
    heard_any: bool = False
    acked: bool = False                 # the controller is working on this stage's set
    #: frames reach this endpoint only after SecOC verification (hil.secoc)
    authenticated: bool = False
    spec_mismatches: int = 0            # EMS_Alive with another spec hash
    #: the run's number of stages and stage length [s]: announced in PLANT_RunInfo before
    #: every PLANT_Run waiting / running (a controller without a prepared setup needs them)
    n_stages: int | None = None
    dt: float | None = None
    _heard_stage: int = -2              # the stage during which the controller was last heard
    session: RateLimited = field(init=False)

    def __post_init__(self) -> None:
        self.rx = Receiver(self.codec, EMS)
        self.session = RateLimited(log, "EMS life-cycle frame (session)")
        self._alive_id = self.codec.db.frame_id(ALIVE)

    def run_frame(self, state: str, stage: int) -> can.Message:
        return self.codec.run_frame(state, stage, boot=self.boot, realtime=self.realtime,
                                    spec_hash=self.spec_hash)

    def run_frames(self, state: str, stage: int) -> list[can.Message]:
        """PLANT_Run of ``state``, after PLANT_RunInfo when the run's length is known."""
        frames = [self.run_frame(state, stage)]
        if self.n_stages is not None and self.dt is not None:
            frames.insert(0, self.codec.run_info_frame(stage, n_stages=self.n_stages, dt=self.dt))
        return frames

    def begin(self, status: PlantStatus, frames: list[can.Message] | None = None) -> list[can.Message]:
        """Start stage ``status.k``: the frames to send (``frames``: made beforehand by
        :meth:`status_frames`, so that a real-time plant sends them at the slot's start)."""
        self.stage, self.command, self.diag, self.heard = status.k, None, None, False
        self.acked = False
        return self.status_frames(status) if frames is None else frames

    def status_frames(self, status: PlantStatus) -> list[can.Message]:
        """The frames of stage ``status.k``'s status set, after the fault injector."""
        frames = self.codec.status_frames(status)
        return self.faults.apply(frames, status.k) if self.faults is not None else frames

    @property
    def ended(self) -> bool:
        """The reply of the stage is complete: EMS_Diag came (it follows the command), or the
        command came from a controller that sends no diagnostics."""
        return self.diag is not None or (self.command is not None and not self.sends_diag)

    def on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._alive_id:
            self._on_alive(msg)
            return
        v = self.rx.check(msg, self.closed)
        if v.kind == "foreign" or v.frame is None:
            return
        if v.kind in ("ok", "late", "out_of_range"):
            self.heard, self.heard_any, self._heard_stage = True, True, self.stage
            if self.ems_state == "stopped":
                self.ems_state = "running"        # it said it stopped, yet it answers
        if v.kind != "ok" or v.frame.stage != self.stage:
            return
        if v.name == COMMAND and self.command is None:
            self.command = self.codec.command_from(v.frame)
        elif v.name == DIAG and self.diag is None:
            self.diag = self.codec.diag_from(v.frame)

    def _on_alive(self, msg: can.Message) -> None:
        dec = self.rx.lifecycle(msg)
        if dec is None:
            return
        v = dec.values
        theirs = int(v["EmsSpecHash"])
        if theirs != self.spec_hash:
            if self.authenticated or (self.ems_boot is None
                                      and self.spec_mismatches + 1 >= SPEC_MISMATCH_FATAL):
                _check_hash("the controller", theirs, self.spec_hash)
            self.spec_mismatches += 1
            self.session.note("spec_hash", f"EMS_Alive with spec hash {theirs:07x} (this node "
                                           f"{self.spec_hash:07x})")
            return
        code = int(v["EmsState"])
        if code >= len(EMS_STATES):
            self.session.note("state", f"EMS_Alive with EmsState {code}")
            return
        state = EMS_STATES[code]
        boot = int(v["EmsBoot"])
        if self.ems_boot is None:
            self.sends_diag = bool(v["SendsDiag"])
        elif boot != self.ems_boot:
            restart = boot == (self.ems_boot + 1) % 16 and self._heard_stage < self.stage - 1
            if not (self.authenticated or restart):
                self.session.note("boot", f"EMS_Alive of boot {boot} at stage {self.stage} (the "
                                          f"session's controller: boot {self.ems_boot}, heard "
                                          f"at stage {self._heard_stage})")
                return
            self.rx.detected["controller_stop"] += 1
            self.rx.reset()
            self.sends_diag = bool(v["SendsDiag"])
            log.info("controller restarted (boot %d) at stage %d", boot, self.stage)
        elif state == "ready" and self.ems_state in ("running", "stopped") and not self.authenticated:
            self.session.note("state", f"EMS_Alive ready at stage {self.stage} in a running "
                                       f"session")
            return
        self.ems_boot = boot
        self.ems_state = state
        if state == "running" and dec.stage == self.stage:
            self.acked = True
        self.heard, self.heard_any, self._heard_stage = True, True, self.stage

    def skip(self, stage: int, reason: str) -> ControlReply:
        """Stage ``stage`` passes without an exchange (the plant's own node is stopped)."""
        self.stage, self.command, self.diag, self.heard = stage, None, None, False
        return self.finish(reason)

    def finish(self, reason: str = "") -> ControlReply:
        """Close the stage: its reply (command None = a miss, counted under ``reason``)."""
        self.closed = self.stage
        if self.command is None:
            self.misses[reason or "no-command"] += 1
        return ControlReply(command=self.command, diag=self.diag)

    def restart(self) -> None:
        """The plant's CAN node restarts: fresh counters and sequence state, a new boot."""
        self.boot = (self.boot + 1) % 16
        self.codec.restart()
        self.rx.reset()
        if self.faults is not None:
            self.faults.restart()
