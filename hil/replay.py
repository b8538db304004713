"""Replay of a bus log: the recorded PLANT frames fed to a controller node, in log order.

The frames go through the same :class:`~hil.endpoints.ControllerEndpoint` as in the live run
(set assembly, E2E and sequence checks, holds; with the run's fault profile, the controller's
own stops and injections too), so with the same deterministic strategy the EMS_Command frames
it produces equal the recorded ones bit for bit (data bytes, E2E CRC and counter included).

A log of an authenticated run holds the authenticators: with the run's key (``--key-file``,
by default ``LOG.key``, which ``emt hil run --log LOG`` writes) only frames that verify are
replayed and compared, so frames another node put on the bus do not count; without the key
each frame is paired with the authenticator that names it, unverified (said in the result).
A log is **complete** when it holds the plant's ``PLANT_Run`` finished; otherwise the run was
interrupted and the replay says so (``emt hil replay`` exits 3).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import can

from emtmpc.errors import CANError
from hil.codec import RUN_STATES, Codec, spec_hash28
from hil.dbc import COMMAND, EMS, PLANT, RUN, crc_ok, load_database
from hil.endpoints import ControllerEndpoint

if TYPE_CHECKING:
    from emtmpc.sim.spec import RunSpec
from hil.faults import FaultProfile, TxFaults
from hil.secoc import SecOC, load_key

log = logging.getLogger(__name__)


def read_log(path: str | Path) -> list[can.Message]:
    p = Path(path)
    if not p.is_file():
        raise CANError(f"log {p}: no such file")
    try:
        with can.LogReader(str(p)) as reader:
            return list(reader)
    except Exception as exc:  # noqa: BLE001 -- python-can's readers raise many types
        raise CANError(f"log {p}: not a readable CAN log ({exc}); python-can reads .asc, .blf, "
                       f".mf4 (with asammdf), .csv, .db, .log, .trc") from None


def logged_spec_hash(frames: list[can.Message]) -> int | None:
    """The spec hash the plant announced in the log (PLANT_Run), if any."""
    db = load_database()
    run = db.message(RUN)
    for m in frames:
        if m.arbitration_id == run.frame_id and crc_ok(m.data, run.frame_id):
            values = cast("dict[str, Any]", run.decode(bytes(m.data), decode_choices=False))
            return int(values["PlantSpecHash"])
    return None


def replay(path: str | Path, spec: RunSpec, profile: FaultProfile | None = None,
           progress: Callable[[int, int], None] | None = None, key_file: str | Path | None = None,
           ) -> dict[str, Any]:
    """Feed the PLANT frames of the log at ``path`` to the controller node of ``spec``."""
    from emtmpc.sim.build import build_context, build_controller_node

    frames = read_log(path)
    db = load_database()
    secured = any(m.arbitration_id in db.auth_ids for m in frames)
    if key_file is None and Path(str(path) + ".key").is_file():
        key_file = Path(str(path) + ".key")
    key = load_key(key_file) if key_file is not None else None
    auth = "off"
    if secured:
        auth = "verified" if key is not None else "paired, not verified (no key)"
        from_plant, from_ems = SecOC(key, EMS), SecOC(key, PLANT)
        frames = [f for m in frames for f in (from_plant.accept(m) if db.sender(m.arbitration_id) == PLANT
                                                else from_ems.accept(m))]
    logged = logged_spec_hash(frames)
    ours = spec_hash28(spec.spec_hash())
    if logged is None:
        raise CANError(f"replay: {path}: no PLANT_Run frame: not a log of emt hil")
    ctx = build_context(spec)
    node = build_controller_node(spec, ctx)
    codec = Codec(sender=EMS)
    faults = TxFaults.for_node(profile, ctx.stages.n, EMS, codec) if profile is not None else None
    ep = ControllerEndpoint(node, codec, logged, faults=faults)
    command_id = db.frame_id(COMMAND)
    recorded: list[can.Message] = []
    produced: list[can.Message] = []
    n_plant = 0
    for i, msg in enumerate(frames):
        sender = db.sender(msg.arbitration_id)
        if sender == PLANT:
            n_plant += 1
            produced += [f for f in ep.on_frame(msg) if f.arbitration_id == command_id]
        elif sender == EMS and msg.arbitration_id == command_id:
            recorded.append(msg)
        if progress is not None and i % 500 == 0:
            progress(i, len(frames))
    first = None
    equal = 0
    for i, (a, b) in enumerate(zip(recorded, produced)):
        if bytes(a.data) == bytes(b.data):
            equal += 1
        elif first is None:
            first = {"index": i, "recorded": bytes(a.data).hex(), "replayed": bytes(b.data).hex(),
                     "stage": codec.decode(a).stage}
    end = _run_end(frames)
    # a log that stops mid-run (end None) may hold a status set whose recorded reply was cut off
    # (the reply's group waits for its authenticator): commands replayed beyond the last
    # recorded one are then not compared, only counted
    beyond = len(produced) - len(recorded) if end is None and len(produced) > len(recorded) else 0
    identical = first is None and len(recorded) == len(produced) - beyond
    unauth = (sum(from_plant.unauthenticated.values()) + sum(from_ems.unauthenticated.values())
              if secured else 0)
    return {"log": str(path), "frames": len(frames), "plant_frames": n_plant,
            "complete": end == "finished", "end": end, "auth": auth, "unauthenticated": unauth,
            "commands_recorded": len(recorded), "commands_replayed": len(produced),
            "commands_equal": equal, "identical": identical, "first_difference": first,
            "commands_beyond_log": beyond,
            "spec_matches_log": logged == ours, "strategy": spec.label,
            "held": ep.held, "restarts": ep.restarts}


def _run_end(frames: list[can.Message]) -> str | None:
    """How the logged run ended: the last PLANT_Run's state if finished or aborted, else None
    (the log stops mid-run: a crash or a kill)."""
    db = load_database()
    run = db.message(RUN)
    end = None
    for m in frames:
        if m.arbitration_id == run.frame_id and crc_ok(m.data, run.frame_id):
            code = int(cast("dict[str, Any]", run.decode(bytes(m.data), decode_choices=False))["RunState"])
            state = RUN_STATES[code] if code < len(RUN_STATES) else ""
            if state in ("finished", "aborted"):
                end = state
    return end
