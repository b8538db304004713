"""``emt hil export LOG --mf4 FILE``: a bus log's frames decoded into signals, written as ASAM MDF 4
(asammdf), so that asammdf's viewer or any MDF tool opens a HIL run as measured signals.

Every frame of a message of the DBC that passes its E2E check (the authenticators and frames of
other IDs are left out; with a key, only frames that verify) is decoded by cantools; each
message becomes one channel group (named after the message, its frame ID in the comment), each
signal one channel with the DBC's unit and comment, on the frames' timestamps. Value tables are
kept as raw numbers (the DBC names them). asammdf is imported only here: it takes about 2 s.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from emtmpc.errors import CANError
from hil.dbc import EMS, PLANT, crc_ok, load_database
from hil.record import crash_copy
from hil.replay import read_log

log = logging.getLogger(__name__)


def _asammdf():
    try:
        import asammdf
    except ImportError:
        raise CANError("MF4 needs asammdf: pip install 'emtmpc[mf4]' (or pip install asammdf)") from None
    return asammdf


def export_mf4(log_path: str | Path, out: str | Path, key: bytes | None = None) -> dict[str, Any]:
    """Decode the log at ``log_path`` into ``out`` (.mf4); what was written."""
    out = Path(out)
    if out.suffix.lower() != ".mf4":
        raise CANError(f"--mf4 {out}: the file must end in .mf4")
    if not out.parent.exists():
        raise CANError(f"--mf4 {out}: folder {out.parent} does not exist")
    asammdf = _asammdf()
    log_path, note = crash_copy(log_path)     # an MF4 log killed before its close: its side BLF
    frames = read_log(log_path)
    db = load_database()
    if key is not None:
        from hil.secoc import SecOC

        sides = {PLANT: SecOC(key, EMS), EMS: SecOC(key, PLANT)}
        verified = []
        for m in frames:
            side = sides.get(db.sender(m.arbitration_id) or "")
            if side is not None:
                verified += side.accept(m)
        frames = verified
    rows: dict[int, list] = defaultdict(list)
    skipped = 0
    for m in frames:
        msg = db.by_id.get(m.arbitration_id)
        if (msg is None or m.arbitration_id in db.auth_ids or len(m.data) != msg.length
                or not crc_ok(m.data, m.arbitration_id)):
            skipped += 1
            continue
        rows[m.arbitration_id].append((float(m.timestamp),
                                       msg.decode(bytes(m.data), decode_choices=False)))
    if not rows:
        raise CANError(f"export: {log_path}: no frame of {db.path.name} in it")
    t0 = min(r[0][0] for r in rows.values())
    mdf = asammdf.MDF(version="4.10")
    n_signals = 0
    for fid in sorted(rows):
        msg = db.by_id[fid]
        t = np.array([r[0] for r in rows[fid]]) - t0
        sigs = []
        for s in msg.signals:
            values = np.array([r[1][s.name] for r in rows[fid]], dtype=float)
            comment = s.comment or ""
            sigs.append(asammdf.Signal(samples=values, timestamps=t, name=s.name, unit=s.unit or "",
                                       comment=comment))
        mdf.append(sigs, comment=f"{msg.name} (0x{fid:X}), sent by {', '.join(msg.senders)}",
                   acq_name=msg.name)
        n_signals += len(sigs)
    mdf.save(out, overwrite=True)
    mdf.close()
    written = {db.by_id[fid].name: len(r) for fid, r in sorted(rows.items())}
    log.info("export %s -> %s: %d messages, %d signals", log_path, out, len(written), n_signals)
    return {"log": str(log_path), "mf4": str(out), "messages": written, "signals": n_signals,
            "frames_left_out": skipped, "verified": key is not None, "note": note}
