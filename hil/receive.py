"""What a receiving node makes of each frame: the E2E check, the alive counter, the stage.

:class:`Receiver` classifies every frame of one sending node, per message, without knowing what
(if anything) a fault injector did. The verdicts, in the order they are tested:

``corrupted``     the frame is not the DBC's length, its E2E profile 1 CRC fails (data ID =
                  frame ID) or its counter is 15: the content is not trusted;
``duplicated``    the alive counter and the stage equal those of the last frame taken
                  (E2E status REPEATED);
``replayed``      a stale frame: its stage is older than that of the last frame taken, or its
                  counter repeats with another stage (a copy of an old frame);
``late``          in counter sequence but for a stage the receiver has already closed (the
                  frame came after its deadline: a delayed frame, or a deadline miss);
``out_of_range``  protected and in sequence, but a signal lies outside the DBC's range;
``ok``            taken.

``lost`` is counted on every in-sequence frame: the counter gap minus one, minus the frames of
that message rejected as corrupted since the last one taken (those were received, only
damaged). A sender's restart (new boot counter) resets the sequence state: its counters start
over and no gap is counted across it.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from hil.codec import Codec, Decoded
from hil.dbc import COUNTER_MODULO, Bound, crc_ok, outside, range_bounds
from hil.ratelog import RateLimited

log = logging.getLogger(__name__)

#: frame fault classes (injected by :mod:`hil.faults`, detected here) and node fault classes
FRAME_FAULTS = ("lost", "delayed", "duplicated", "corrupted", "replayed", "out_of_range")
NODE_FAULTS = ("plant_stop", "controller_stop")
FAULT_CLASSES = FRAME_FAULTS + NODE_FAULTS

#: receiver verdict -> the fault class it detects
VERDICT_CLASS = {"late": "delayed", "duplicated": "duplicated", "corrupted": "corrupted",
                 "replayed": "replayed", "out_of_range": "out_of_range"}


@dataclass
class _Seq:
    counter: int | None = None
    stage: int = -1
    crc_rejects: int = 0


@dataclass
class Verdict:
    kind: str                  # ok, late, duplicated, replayed, corrupted, out_of_range, foreign
    name: str                  # message name ("" if unknown)
    frame: Decoded | None      # None when corrupted or foreign
    detail: str = ""


@dataclass
class Receiver:
    """Classifies frames sent by ``sender`` (see the module docstring)."""

    codec: Codec
    sender: str
    received: Counter[str] = field(default_factory=Counter)
    accepted: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    lost: Counter[str] = field(default_factory=Counter)
    detected: Counter[str] = field(default_factory=Counter)   # fault class -> count
    _seq: dict[int, _Seq] = field(default_factory=dict)
    #: per frame ID, looked up once: the sender's message (name, length, range check), or None
    #: for a frame this receiver does not take (another sender's, an authenticator, unknown)
    _msgs: dict[int, tuple[str, int, list[Bound]] | None] = field(default_factory=dict)
    _log: RateLimited = field(init=False, repr=False)
    #: told of every rejected frame (one line of text): the bus log's markers
    on_event: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        self._log = RateLimited(log, f"{self.sender} frame")

    def reset(self) -> None:
        """The sender restarted: forget the sequence state (counts are kept)."""
        self._seq.clear()

    def lifecycle(self, msg: can.Message) -> Decoded | None:
        """A life-cycle frame (PLANT_Run, EMS_Alive): CRC-checked only, never sequence-checked
        (it announces the restarts that reset the sequence state). None if it fails."""
        m = self.codec.db.by_id.get(msg.arbitration_id)
        if m is None or len(msg.data) != m.length or not crc_ok(msg.data, m.frame_id):
            return None
        self.received[m.name] += 1
        self.accepted[m.name] += 1
        return self.codec.decode(msg)

    def _message(self, frame_id: int) -> tuple[str, int, list[Bound]] | None:
        db = self.codec.db
        m = db.by_id.get(frame_id)
        info = None
        if m is not None and self.sender in m.senders and m.frame_id not in db.auth_ids:
            info = (m.name, m.length, range_bounds(m))
        self._msgs[frame_id] = info
        return info

    def check(self, msg: can.Message, closed_stage: int) -> Verdict:
        """Classify ``msg``; ``closed_stage`` is the last stage this receiver has finished."""
        fid = msg.arbitration_id
        info = self._msgs[fid] if fid in self._msgs else self._message(fid)
        if info is None or msg.is_error_frame or msg.is_remote_frame:
            return Verdict("foreign", "", None)
        name, length, bounds = info
        self.received[name] += 1
        seq = self._seq.get(fid)
        if seq is None:
            seq = self._seq[fid] = _Seq()
        if len(msg.data) != length or not crc_ok(msg.data, fid):
            seq.crc_rejects += 1
            return self._reject("corrupted", name, None, "E2E CRC check failed")
        dec = self.codec.decode(msg)
        if dec.counter >= COUNTER_MODULO:       # 15: no valid profile 1 counter
            seq.crc_rejects += 1
            return self._reject("corrupted", name, None, f"counter {dec.counter}")
        if seq.counter is not None:
            delta = (dec.counter - seq.counter) % COUNTER_MODULO
            if delta == 0 and dec.stage == seq.stage:
                return self._reject("duplicated", name, dec, f"counter {dec.counter} repeated")
            if dec.stage < seq.stage or delta == 0:
                return self._reject("replayed", name, dec,
                                    f"stage {dec.stage} after stage {seq.stage}")
            gap = delta - 1 - seq.crc_rejects
            if gap > 0:
                self.lost[name] += gap
                self.detected["lost"] += gap
        seq.counter, seq.stage, seq.crc_rejects = dec.counter, dec.stage, 0
        if dec.stage <= closed_stage:
            return self._reject("late", name, dec, f"stage {dec.stage} already closed")
        bad = outside(bounds, dec.values)
        if bad:
            return self._reject("out_of_range", name, dec, ", ".join(bad))
        self.accepted[name] += 1
        return Verdict("ok", name, dec)

    def _reject(self, kind: str, name: str, dec: Decoded | None, detail: str) -> Verdict:
        self.rejected[name] += 1
        self.detected[VERDICT_CLASS[kind]] += 1
        self._log.note(kind, f"{name}: {detail}")
        if self.on_event is not None:
            self.on_event(f"{self.sender} frame rejected: {kind} {name} ({detail})")
        return Verdict(kind, name, dec, detail)

    def frame_counts(self) -> dict[str, dict[str, int]]:
        names = sorted(set(self.received) | set(self.lost))
        return {n: {"received": self.received[n], "accepted": self.accepted[n],
                    "rejected": self.rejected[n], "lost": self.lost[n]} for n in names}
