"""Fault injection by profile (``configs/faults/*.toml``): a seeded schedule, applied by each
node to the frames it transmits, and the node stops.

A profile gives, per direction (``plant_to_ems``: the status frames; ``ems_to_plant``: the
command), how many frames to lose, delay, duplicate, corrupt, replay and send out of range, and
how many times each node stops (and for how many stages). :func:`schedule` places every
injection at its own stage, drawn with the profile's seed, at least ``gap_stages`` apart and
away from the first and last ``skip_stages`` stages, so that no two faults interact and the
receiver can tell each one apart: with a seed, the detected count equals the injected count for
every class (docs/hil.md). Both processes compute the same schedule from the same profile and
cycle length; each applies its own part (:class:`TxFaults`).

How each class is made (the receiver's verdicts are in :mod:`hil.receive`):

* ``lost``: the frame is not sent.
* ``delayed``: the frame is held back and sent right before the next frame of the same message,
  i.e. after its stage's deadline.
* ``duplicated``: the frame is sent twice in a row.
* ``corrupted``: one bit of the protected frame is flipped (the E2E CRC-8 detects every 1-bit
  error).
* ``replayed``: a copy of the same message's frame of 2 or 3 stages earlier is sent before the
  current one (a stale counter and stage).
* ``out_of_range``: one signal is set beyond its DBC range (within its raw bits) by cantools and
  the frame is protected again: a valid frame with an invalid value.
* ``plant_stop`` / ``controller_stop``: the node goes silent for ``stages`` stages, then
  restarts (fresh alive counters, a new boot counter, and for the controller a reset node).
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, cast

import can
import numpy as np
from pydantic import Field, model_validator

from emtmpc.config import _Frozen, load_model
from emtmpc.errors import ConfigError
from emtmpc.resources import configs_dir
from hil.codec import Codec
from hil.dbc import CLOCK, COMMAND, EMS, PLANT, STATUS_SET, load_database, protect
from hil.receive import FRAME_FAULTS

log = logging.getLogger(__name__)

DIRECTIONS = {"plant_to_ems": PLANT, "ems_to_plant": EMS}
_DEFAULT_MESSAGES = {"plant_to_ems": (*STATUS_SET, CLOCK), "ems_to_plant": (COMMAND,)}
_Count = Annotated[int, Field(ge=0, le=10000)]


class FrameFaults(_Frozen):
    """Frame faults of one direction: how many of each class."""

    lost: _Count = 0
    delayed: _Count = 0
    duplicated: _Count = 0
    corrupted: _Count = 0
    replayed: _Count = 0
    out_of_range: _Count = 0
    #: messages to pick the victims from (empty: every control message of the direction)
    messages: tuple[str, ...] = ()


class NodeStop(_Frozen):
    count: _Count = 0
    #: stages the node stays silent; at most 4 (a lockstep plant declares the controller lost
    #: after 5 silent stages and stops waiting for it, which would make the run timing-dependent)
    stages: Annotated[int, Field(ge=1, le=4)] = 1


class FaultProfile(_Frozen):
    """A fault-injection profile (see the module docstring)."""

    seed: Annotated[int, Field(ge=0)] = 0
    gap_stages: Annotated[int, Field(ge=4, le=10000)] = 4
    skip_stages: Annotated[int, Field(ge=5, le=10000)] = 5
    plant_to_ems: FrameFaults = FrameFaults()
    ems_to_plant: FrameFaults = FrameFaults()
    plant_stop: NodeStop = NodeStop()
    controller_stop: NodeStop = NodeStop()

    @model_validator(mode="after")
    def _messages_exist(self) -> FaultProfile:
        db = load_database()
        for direction, sender in DIRECTIONS.items():
            for name in getattr(self, direction).messages:
                try:
                    m = db.message(name)
                except KeyError:
                    raise ValueError(f"{direction}.messages: no message {name!r} in the DBC") from None
                if sender not in m.senders:
                    raise ValueError(f"{direction}.messages: {name} is sent by {m.senders[0]}, "
                                     f"not {sender}")
        return self

    def messages(self, direction: str) -> tuple[str, ...]:
        return getattr(self, direction).messages or _DEFAULT_MESSAGES[direction]

    def injections(self) -> int:
        n = sum(getattr(getattr(self, d), c) for d in DIRECTIONS for c in FRAME_FAULTS)
        return n + self.plant_stop.count + self.controller_stop.count


def load_profile(name_or_path: str | Path) -> FaultProfile:
    """A shipped profile name (``every-class``) or a TOML path."""
    p = Path(name_or_path)
    if not p.is_file():
        shipped = configs_dir() / "faults" / f"{p.name}{'' if p.suffix else '.toml'}"
        if not shipped.is_file():
            names = sorted(q.stem for q in (configs_dir() / "faults").glob("*.toml"))
            raise ConfigError(f"fault profile '{name_or_path}': no such file and no shipped "
                              f"profile of that name (shipped: {', '.join(names) or 'none'})")
        p = shipped
    return load_model(FaultProfile, p)


@dataclass(frozen=True)
class Event:
    stage: int
    kind: str          # a fault class of hil.receive.FAULT_CLASSES
    direction: str     # plant_to_ems, ems_to_plant; "" for node stops
    pick: float        # [0, 1): which frame of the stage is the victim
    arg: int           # corrupted: bit to flip; replayed: age in stages; out_of_range: signal
    stages: int = 1    # node stops: how long


def schedule(profile: FaultProfile, n_stages: int) -> list[Event]:
    """Every injection of ``profile`` on a run of ``n_stages`` stages, sorted by stage."""
    kinds: list[tuple[str, str, int]] = []
    for direction in DIRECTIONS:
        ff = getattr(profile, direction)
        for c in FRAME_FAULTS:
            kinds += [(c, direction, 1)] * getattr(ff, c)
    kinds += [("plant_stop", "", profile.plant_stop.stages)] * profile.plant_stop.count
    kinds += [("controller_stop", "", profile.controller_stop.stages)] * profile.controller_stop.count
    if not kinds:
        return []
    rng = np.random.default_rng(profile.seed)
    order = rng.permutation(len(kinds))
    kinds = [kinds[i] for i in order]
    spans = [span + profile.gap_stages for _, _, span in kinds]
    room = n_stages - 2 * profile.skip_stages
    free = room - sum(spans)
    if free < 0:
        raise ConfigError(f"fault profile: {len(kinds)} injections need {sum(spans)} stages "
                          f"(gap_stages {profile.gap_stages}) plus {2 * profile.skip_stages} "
                          f"skipped; the run has {n_stages} stages")
    # a random composition of the free stages into len(kinds) + 1 slacks (stars and bars)
    bars = np.sort(rng.choice(free + len(kinds), size=len(kinds), replace=False)) - np.arange(len(kinds))
    events, at = [], profile.skip_stages
    for i, (kind, direction, span) in enumerate(kinds):
        slack = int(bars[i] - (bars[i - 1] if i else 0))
        at += slack
        events.append(Event(stage=at, kind=kind, direction=direction, pick=float(rng.random()),
                            arg=int(rng.integers(0, 1 << 16)), stages=span))
        at += span + profile.gap_stages
    return events


@dataclass
class TxFaults:
    """The faults one node applies to what it transmits: its direction's frame faults and its
    own stops. ``apply(frames, stage)`` returns what actually goes on the bus."""

    events: list[Event]
    node: str                                   # "PLANT" or "EMS"
    codec: Codec
    messages: tuple[str, ...]
    injected: Counter[str] = field(default_factory=Counter)
    _held: dict[str, can.Message] = field(default_factory=dict)
    _history: dict[str, deque] = field(default_factory=dict)
    _by_stage: dict[int, Event] = field(default_factory=dict)
    _stops: dict[int, Event] = field(default_factory=dict)
    #: told of every injection and stop (one line of text): the bus log's fault markers
    on_event: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        direction = "plant_to_ems" if self.node == PLANT else "ems_to_plant"
        stop = "plant_stop" if self.node == PLANT else "controller_stop"
        for e in self.events:
            if e.direction == direction:
                self._by_stage[e.stage] = e
            elif e.kind == stop:
                self._stops[e.stage] = e

    @classmethod
    def for_node(cls, profile: FaultProfile, n_stages: int, node: str, codec: Codec) -> TxFaults:
        direction = "plant_to_ems" if node == PLANT else "ems_to_plant"
        return cls(events=schedule(profile, n_stages), node=node, codec=codec,
                   messages=profile.messages(direction))

    # ------------------------------------------------------------------ node stops
    def stop_starting(self, stage: int) -> int:
        """Stages of silence if a stop of this node starts at ``stage`` (counted), else 0."""
        e = self._stops.get(stage)
        if e is None:
            return 0
        self.injected[e.kind] += 1
        if self.on_event is not None:
            self.on_event(f"fault injected: {e.kind} for {e.stages} stage(s) at stage {stage}")
        return e.stages

    def restart(self) -> None:
        """The node restarted: what it held and remembered is gone."""
        self._held.clear()
        self._history.clear()

    # ------------------------------------------------------------------ frames
    def apply(self, frames: list[can.Message], stage: int) -> list[can.Message]:
        e = self._by_stage.get(stage)
        names = [self.codec.db.by_id[f.arbitration_id].name for f in frames]
        victims = [i for i, n in enumerate(names) if n in self.messages]
        target = victims[int(e.pick * len(victims))] if e is not None and victims else -1
        out: list[can.Message] = []
        for i, (f, name) in enumerate(zip(frames, names)):
            held = self._held.pop(name, None)
            if held is not None:
                out.append(held)
            if i == target:
                out += self._inject(e, f, name)   # type: ignore[arg-type]
            else:
                out.append(f)
            self._history.setdefault(name, deque(maxlen=4)).append(f)
        return out

    def _inject(self, e: Event, f: can.Message, name: str) -> list[can.Message]:
        kind = e.kind
        if kind == "lost":
            out: list[can.Message] = []
        elif kind == "delayed":
            self._held[name] = f
            out = []
        elif kind == "duplicated":
            out = [f, _copy(f)]
        elif kind == "corrupted":
            data = bytearray(f.data)
            bit = e.arg % (8 * len(data))
            data[bit // 8] ^= 1 << (bit % 8)
            out = [_copy(f, data)]
        elif kind == "replayed":
            age = 2 + e.arg % 2
            past = self._history.get(name, deque())
            if len(past) < age:
                log.info("stage %d: no %s frame %d stages old to replay; not injected",
                         e.stage, name, age)
                return [f]
            out = [_copy(past[-age]), f]
        elif kind == "out_of_range":
            out = [self._out_of_range(f, e.arg)]
        else:  # pragma: no cover - schedule() makes only the classes above
            raise ValueError(kind)
        self.injected[kind] += 1
        log.info("stage %d: injected %s on %s", e.stage, kind, name)
        if self.on_event is not None:
            self.on_event(f"fault injected: {kind} on {name} at stage {e.stage}")
        return out

    def _out_of_range(self, f: can.Message, arg: int) -> can.Message:
        m = self.codec.db.by_id[f.arbitration_id]
        values = dict(cast("dict[str, Any]", m.decode(bytes(f.data), decode_choices=False)))
        choices = _headroom(m)
        sig, value = choices[arg % len(choices)]
        values[sig] = value
        data = bytearray(m.encode(values, strict=False))
        protect(data, m.frame_id)
        return _copy(f, data)


def _copy(f: can.Message, data: bytes | bytearray | None = None) -> can.Message:
    return can.Message(arbitration_id=f.arbitration_id, is_extended_id=f.is_extended_id,
                       data=bytearray(f.data if data is None else data))


def _headroom(m) -> list[tuple[str, float]]:
    """Signals of ``m`` whose raw bits reach beyond the DBC range, with a value out there."""
    out = []
    for s in m.signals:
        if s.name.endswith(("_CRC", "_Counter", "_Stage")):
            continue
        n = s.length
        raw_lo, raw_hi = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if s.is_signed else (0, (1 << n) - 1)
        phys_hi, phys_lo = raw_hi * s.scale + s.offset, raw_lo * s.scale + s.offset
        if phys_hi > s.maximum + s.scale:
            out.append((s.name, s.maximum + round((phys_hi - s.maximum) / 2 / s.scale) * s.scale))
        elif phys_lo < s.minimum - s.scale:
            out.append((s.name, s.minimum - round((s.minimum - phys_lo) / 2 / s.scale) * s.scale))
    if not out:
        raise ConfigError(f"message {m.name}: no signal can carry an out-of-range value")
    return out
