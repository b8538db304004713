"""Replay of a bus log: the recorded PLANT frames fed to a controller node, in log order.

The frames go through the same :class:`~hil.endpoints.ControllerEndpoint` as in the live run
(set assembly, E2E and sequence checks, holds; with the run's fault profile, the controller's
own stops and injections too), so with the same deterministic strategy the EMS_Command frames
it produces equal the recorded ones bit for bit (data bytes, E2E CRC and counter included).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, cast

import can

from emtmpc.errors import CANError
from hil.codec import Codec, spec_hash28
from hil.dbc import COMMAND, EMS, PLANT, RUN, crc_ok, load_database
from hil.endpoints import ControllerEndpoint
from hil.faults import FaultProfile, TxFaults

log = logging.getLogger(__name__)


def read_log(path: str | Path) -> list[can.Message]:
    p = Path(path)
    if not p.is_file():
        raise CANError(f"replay: {p}: no such file")
    try:
        with can.LogReader(str(p)) as reader:
            return list(reader)
    except Exception as exc:  # noqa: BLE001 -- python-can's readers raise many types
        raise CANError(f"replay: {p}: not a readable CAN log ({exc})") from None


def logged_spec_hash(frames: list[can.Message]) -> int | None:
    """The spec hash the plant announced in the log (PLANT_Run), if any."""
    db = load_database()
    run = db.message(RUN)
    for m in frames:
        if m.arbitration_id == run.frame_id and crc_ok(m.data, run.frame_id):
            values = cast("dict[str, Any]", run.decode(bytes(m.data), decode_choices=False))
            return int(values["PlantSpecHash"])
    return None


def replay(path: str | Path, spec, profile: FaultProfile | None = None,
           progress=None) -> dict[str, Any]:
    """Feed the PLANT frames of the log at ``path`` to the controller node of ``spec``."""
    from emtmpc.sim.build import build_context, build_controller_node

    frames = read_log(path)
    db = load_database()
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
    identical = first is None and len(recorded) == len(produced)
    return {"log": str(path), "frames": len(frames), "plant_frames": n_plant,
            "commands_recorded": len(recorded), "commands_replayed": len(produced),
            "commands_equal": equal, "identical": identical, "first_difference": first,
            "spec_matches_log": logged == ours, "strategy": spec.label,
            "held": ep.held, "restarts": ep.restarts}
