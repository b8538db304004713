"""The CAN database (``configs/can/emt.dbc``) and its AUTOSAR E2E profile 1 convention.

Every message of the database carries, so that any node can check a frame from the DBC alone:

* byte 0: ``<Message>_CRC``, the E2E profile 1 CRC over the whole frame, data ID = the frame ID,
  ``E2E_P01_DATAID_BOTH`` (computed and checked by ``autosar-e2e``, ``import e2e``);
* low nibble of byte 1: ``<Message>_Counter`` (0..14, the profile's alive counter);
* ``<Message>_Stage``: the 16-bit stage counter.

cantools encodes and decodes every value (no byte is packed by hand); :func:`protect` and
:func:`crc_ok` wrap the profile. :func:`out_of_range` is the receivers' range check against the
DBC's ``[minimum, maximum]`` (a frame can carry raw values beyond them; cantools does not check
on decode).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cantools
import e2e  # autosar-e2e (never the unrelated PyPI package "e2e")

from emtmpc.errors import CANError
from emtmpc.resources import resolve

#: the profile's alive counter runs 0..14 (15 is not a valid value)
COUNTER_MODULO = 15
DATA_ID_MODE = e2e.p01.E2E_P01_DATAID_BOTH

EMS, PLANT = "EMS", "PLANT"

#: the status set of one stage, in the order the plant sends it (SetMask bit i = STATUS_SET[i]);
#: PLANT_Clock follows as the last frame of every set
STATUS_SET = ("PLANT_Speed", "PLANT_Machine", "PLANT_Battery", "PLANT_Demand",
              "PLANT_DemandForce", "PLANT_DemandElec", "PLANT_Grade", "PLANT_Oracle")
CLOCK = "PLANT_Clock"
RUN = "PLANT_Run"
#: the run's length and stage time, sent right before every PLANT_Run waiting / running
RUN_INFO = "PLANT_RunInfo"
COMMAND = "EMS_Command"
DIAG = "EMS_Diag"
ALIVE = "EMS_Alive"
#: the SecOC authenticator (cryptographic PDU) each node sends after each of its frames when
#: authentication is on (hil.secoc); not E2E-protected itself: the MAC covers it
AUTH = {EMS: "EMS_Auth", PLANT: "PLANT_Auth"}
#: the authenticator's signals, name -> (start bit, length): in this order in every authenticator
AUTH_LAYOUT = {"LinkId": (0, 11), "Count": (11, 5), "Freshness": (16, 16), "Mac": (32, 32)}


@dataclass(frozen=True)
class Database:
    """The loaded DBC with the look-ups the codec needs."""

    db: cantools.database.can.Database
    path: Path

    @functools.cached_property
    def by_id(self) -> dict[int, cantools.database.can.Message]:
        return {m.frame_id: m for m in self.db.messages}

    def message(self, name: str) -> cantools.database.can.Message:
        return self.db.get_message_by_name(name)

    def frame_id(self, name: str) -> int:
        return self.message(name).frame_id

    def sender(self, frame_id: int) -> str | None:
        m = self.by_id.get(frame_id)
        return m.senders[0] if m is not None and m.senders else None

    @functools.cached_property
    def auth_ids(self) -> frozenset[int]:
        """Frame IDs of the SecOC authenticators."""
        return frozenset(self.frame_id(n) for n in AUTH.values())

    def ids_of(self, node: str) -> frozenset[int]:
        """Frame IDs the node ``node`` sends."""
        return frozenset(m.frame_id for m in self.db.messages if node in m.senders)


@functools.lru_cache(maxsize=4)
def load_database(path: str | Path = "emt") -> Database:
    """Load the DBC (a shipped name or a path) with cantools' strict checks, and check that
    every message follows the E2E convention (CRC byte 0, counter in byte 1's low nibble, a
    16-bit stage counter, 8 bytes)."""
    file = resolve("can", path)
    try:
        db = cantools.database.load_file(str(file), strict=True)
    except Exception as exc:  # noqa: BLE001 -- cantools raises many types; one clear error
        raise CANError(f"{file}: not a valid DBC: {exc}") from None
    if not isinstance(db, cantools.database.can.Database):
        raise CANError(f"{file}: not a CAN database")
    names = {m.name for m in db.messages}
    for node, name in AUTH.items():
        if name not in names:
            raise CANError(f"{file}: no message {name} (the SecOC authenticator of {node})")
    for m in db.messages:
        sig = {s.name: s for s in m.signals}
        if m.name in AUTH.values():
            need = {f"{m.name}_{k}": v for k, v in AUTH_LAYOUT.items()}
        else:
            need = {f"{m.name}_CRC": (0, 8), f"{m.name}_Counter": (8, 4), f"{m.name}_Stage": (12, 16)}
        for name, (start, length) in need.items():
            s = sig.get(name)
            if s is None or s.start != start or s.length != length or s.byte_order != "little_endian":
                raise CANError(f"{file}: message {m.name}: signal {name} must be bits "
                               f"{start}..{start + length - 1} (little endian) for the E2E and "
                               f"SecOC convention")
        if m.length != 8:
            raise CANError(f"{file}: message {m.name}: length {m.length}, expected 8 bytes")
        if m.name not in AUTH.values():
            _check_attributes(file, m)
    return Database(db=db, path=file)


#: what every protected message must declare as a message attribute (tools read these):
#: name -> the value it must have (None: any positive number)
def required_attributes(m: cantools.database.can.Message) -> dict[str, object]:
    sender = m.senders[0] if m.senders else "?"
    return {"GenMsgCycleTime": None, "GenMsgTimeoutTime": None, "E2EProfile": "P01",
            "E2EDataId": m.frame_id, "E2ECrcStartBit": 0, "E2ECounterStartBit": 8,
            "E2ECounterLength": 4, "SecOCAuthenticator": AUTH.get(sender, "?")}


def _check_attributes(file: Path, m) -> None:
    attrs = m.dbc.attributes if m.dbc is not None else {}
    for name, want in required_attributes(m).items():
        a = attrs.get(name)
        if a is None:
            raise CANError(f"{file}: message {m.name} lacks the attribute {name} (every "
                           f"protected message declares {', '.join(required_attributes(m))}; "
                           f"see PROTOCOL.md)")
        ok = (isinstance(a.value, (int, float)) and a.value > 0) if want is None else a.value == want
        if not ok:
            raise CANError(f"{file}: message {m.name}: attribute {name} is {a.value!r}, expected "
                           f"{'a positive number' if want is None else repr(want)}")


def protect(data: bytearray, frame_id: int) -> None:
    """Write the E2E profile 1 CRC into byte 0 of ``data`` (the counter is already encoded)."""
    e2e.p01.e2e_p01_protect(data, frame_id, data_id_mode=DATA_ID_MODE, increment_counter=False)


def crc_ok(data: bytes | bytearray, frame_id: int) -> bool:
    """Whether ``data`` passes the E2E profile 1 CRC check for ``frame_id``."""
    if len(data) < 2:
        return False
    return bool(e2e.p01.e2e_p01_check(bytearray(data), frame_id, data_id_mode=DATA_ID_MODE))


#: one signal's range check: name, the bounds with half a quantum of slack, the DBC's bounds
Bound = tuple[str, float, float, float | None, float | None]


def range_bounds(message: cantools.database.can.Message) -> list[Bound]:
    """The range check of every bounded signal of ``message`` (what :func:`out_of_range`
    tests), computed once per message by its callers: a receiver checks every frame."""
    out = []
    for s in message.signals:
        lo, hi = s.minimum, s.maximum
        if lo is None and hi is None:
            continue
        # half a quantum of slack: a value sent saturated at the bound decodes as raw * scale,
        # which floating point may put a hair beyond it (1638.3 ms as 16383 * 0.1 = 1638.30..02)
        tol = abs(float(s.scale)) / 2
        out.append((s.name, -math.inf if lo is None else lo - tol,
                    math.inf if hi is None else hi + tol, lo, hi))
    return out


def outside(bounds: list[Bound], values: dict[str, float]) -> list[str]:
    """Signals of ``values`` outside ``bounds`` (:func:`range_bounds`), as 'name=value (min..max)'."""
    bad = []
    for name, lo_t, hi_t, lo, hi in bounds:
        v = values.get(name)
        if v is not None and (v < lo_t or v > hi_t):
            bad.append(f"{name}={v:g} ({lo:g}..{hi:g})")
    return bad


def out_of_range(message: cantools.database.can.Message, values: dict[str, float]) -> list[str]:
    """Signals of ``values`` outside the DBC's [minimum, maximum], as 'name=value (min..max)'."""
    return outside(range_bounds(message), values)
