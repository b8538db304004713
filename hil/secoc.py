"""Frame authentication in the manner of AUTOSAR SecOC: one truncated AES-128-CMAC per group
of frames, in a separate authenticator frame.

Why a separate authenticator frame (SecOC's "secured I-PDU collection": the authentic PDUs and a
cryptographic PDU that names them through a message linker) and not the other two ways:

* **no room in the classic frames:** the 8 bytes of every message are taken (E2E CRC, alive
  counter, stage, signals); a MAC of at least 24 bits would have to push signals out;
* **CAN FD** would change every frame's length and format, so the unauthenticated protocol of
  today (``--auth off``, what third-party tools without SecOC speak) would need a second
  database, and classic-CAN hardware could no longer join;
* **a separate frame** leaves every authentic frame exactly as it is (one DBC, both modes; a
  node without SecOC ignores ``EMS_Auth`` / ``PLANT_Auth``) and works on any classic CAN bus.

**One authenticator per group, not per frame.** A node sends its frames in bursts: the plant the
status set of a stage (eight or nine frames), the controller its acknowledgement, then its
command and diagnostics. One authenticator follows each burst and covers every frame of it, in
order: per stage 3 authenticators instead of 11 or 12 (lockstep: 22 frames per stage became 14;
with ``PLANT_Oracle`` 24 became 15). A receiver acts on none of a group's frames before the
authenticator that covers them has verified, so every frame that changes what a node does is
still covered by a MAC checked before it acts.

The authenticator (``<NODE>_Auth``, 8 bytes) carries ``LinkId`` (the 11-bit ID of the group's
last frame), ``Count`` (the frames in the group, 1..31), ``Freshness`` (the low 16 bits of the
group's freshness value FV) and ``Mac``: the first 32 bits of AES-128-CMAC over FV (8 bytes, big
endian) || Count (1 byte) || for each frame of the group in send order its ID (2 bytes, big
endian) and its 8 data bytes. FV counts the sender's authenticators: 1 for the first of the run,
+1 for each one sent; it never repeats within a run. A receiver accepts a group only with an FV
above the last one it accepted from that sender (the complete value is rebuilt from its low 16
bits as the smallest value above the last one with those bits), so a group (or any part of it)
recorded earlier in the run and sent again fails. The stage and the E2E counter could not serve
as the freshness: they repeat within a run (the start-up heartbeats all carry stage 0; the 4-bit
counter wraps every 15 frames; a restarted node's counters start over).

**Frames slipped in by another node.** The receiver keeps the sender's frames that wait for an
authenticator, in arrival order (at most ``PENDING``). It tries the ``Count`` frames right before
the newest waiting frame with ID ``LinkId`` first (what a genuine group is); if that fails, the
same with up to ``MAX_INTRUDERS`` frames between them left out, and the next older frame with
that ID as the group's end, at most ``MAC_BUDGET`` MACs in all. So a forged or stray frame that
another node slips into a group does not cost the genuine group; only a node that floods the bus
can, which on a CAN bus it can in any case (by bus load). Frames older than a verified group, the
ones left out of it, an authenticator that verifies nothing and a frame that no authenticator
covers are **unauthenticated**: counted, logged (rate limited) and otherwise ignored.

MAC length: 32 bits (AUTOSAR's minimum advice is 24): one forgery in 2^32 tries per candidate
group, so with at most ``MAC_BUDGET`` (64) candidates per authenticator one in 2^26 per forged
authenticator, and every try is counted (``unauthenticated``) and logged.

Keys: 16 bytes (AES-128). ``emt hil run`` draws one per run and hands it to its children in a
file readable by the user only; standalone nodes read ``--key-file`` (:func:`load_key`). The
freshness counters start over with every process, so a key used for more than one run lets
frames of an earlier run be replayed at the start of a later one: give each run its own key.
"""

from __future__ import annotations

import logging
import os
import secrets
import stat
import time
from collections import Counter, deque
from itertools import combinations
from pathlib import Path
from typing import Any, cast

import can
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from emtmpc.errors import CANError
from hil.dbc import AUTH, AUTH_LAYOUT, Database, load_database
from hil.ratelog import RateLimited

log = logging.getLogger(__name__)

KEY_BYTES = 16
MAC_BITS = AUTH_LAYOUT["Mac"][1]
FRESHNESS_BITS = AUTH_LAYOUT["Freshness"][1]
COUNT_BITS = AUTH_LAYOUT["Count"][1]
#: the most frames one authenticator covers (the Count field)
MAX_GROUP = (1 << COUNT_BITS) - 1
_FV_MASK = (1 << FRESHNESS_BITS) - 1
#: frames a receiver keeps waiting for their authenticator: a genuine group (at most
#: ``MAX_GROUP``) must survive the frames another node slips in around it
PENDING = 64
#: frames of another node inside a genuine group that the receiver still sees through
MAX_INTRUDERS = 2
#: MACs one authenticator may cost the receiver when the group is not the plain one (about 8 us
#: each): what a flood can make a node spend per authenticator
MAC_BUDGET = 64


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def write_key(path: str | Path, key: bytes) -> Path:
    """``key`` into a new file readable and writable by the user only (mode 0600)."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key.hex().encode() + b"\n")
    return p


def load_key(path: str | Path) -> bytes:
    """A key file: 16 raw bytes or 32 hex digits (a newline may follow); refused if anyone but
    its owner may read or write it, or of another size."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise CANError(f"--key-file {p}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise CANError(f"--key-file {p}: not a regular file")
    if st.st_mode & 0o077:
        raise CANError(f"--key-file {p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read or "
                       f"write it (at most 0600 allowed): chmod 600 {p}")
    data = p.read_bytes()
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise CANError(f"--key-file {p}: {len(data)} bytes; expected a 128-bit AES key: 16 raw bytes "
                   f"or 32 hex digits")


class SecOC:
    """One node's SecOC layer: :meth:`secure` a group of frames to send (the frames and their
    authenticator), :meth:`accept` each frame received (the authentic frames once verified)."""

    def __init__(self, key: bytes | None, node: str, db: Database | None = None, *,
                 peer: str | None = None) -> None:
        #: no key (a log read without its key): authenticators are paired with their frames
        #: and their freshness checked, but no MAC can be verified
        self.checks_mac = key is not None
        key = key if key is not None else bytes(KEY_BYTES)
        if len(key) != KEY_BYTES:
            raise CANError(f"SecOC key: {len(key)} bytes, expected {KEY_BYTES}")
        self.db = db or load_database()
        self.node = node
        self._alg = algorithms.AES(key)
        self._cmac = cmac.CMAC(self._alg)
        self._auth = self.db.message(AUTH[node])
        self._tx_names = tuple(f"{self._auth.name}_{k}" for k in AUTH_LAYOUT)
        peers = [n for n in AUTH if n != node]
        self.peer = peer or peers[0]
        peer_auth = self.db.message(AUTH[self.peer])
        self._peer_auth_id = peer_auth.frame_id
        self._peer_auth = peer_auth
        self._rx_names = tuple(f"{peer_auth.name}_{k}" for k in AUTH_LAYOUT)
        #: the peer's authentic frame IDs (everything it sends but its authenticator)
        self._peer_ids = self.db.ids_of(self.peer) - {self._peer_auth_id}
        self._tx_fv = 0
        self._rx_fv = 0
        self._pending: deque[can.Message] = deque()
        self._rejects = RateLimited(log, "unauthenticated")
        self.unauthenticated: Counter[str] = self._rejects.counts
        self.secured = 0                 # frames sent under an authenticator
        self.verified = 0                # frames received that verified
        self.groups_sent = 0
        self.groups_verified = 0
        #: per authenticator: its cost [s] and the frames it covers (cost per frame = ratio)
        self.sign_s: list[float] = []
        self.sign_n: list[int] = []
        self.verify_s: list[float] = []
        self.verify_n: list[int] = []

    # ------------------------------------------------------------------ the MAC
    def mac(self, fv: int, frames: list[tuple[int, bytes]]) -> int:
        """The truncated CMAC of a group: FV, the count, then each frame's ID and data."""
        c = self._cmac.copy()            # keyed once: a copy is half the cost of a new one
        c.update(fv.to_bytes(8, "big") + len(frames).to_bytes(1, "big")
                 + b"".join(fid.to_bytes(2, "big") + data for fid, data in frames))
        return int.from_bytes(c.finalize()[: MAC_BITS // 8], "big")

    # ------------------------------------------------------------------ sending
    def secure(self, msgs: list[can.Message]) -> list[can.Message]:
        """``msgs`` and the authenticator(s) covering them, to be sent in this order (one
        authenticator per ``MAX_GROUP`` frames)."""
        out: list[can.Message] = []
        for i in range(0, len(msgs), MAX_GROUP):
            group = msgs[i:i + MAX_GROUP]
            t0 = time.perf_counter()
            self._tx_fv += 1
            fv = self._tx_fv
            a = self._auth
            link_name, count_name, fresh_name, mac_name = self._tx_names
            last = group[-1].arbitration_id
            # every value fits its field by construction (an 11-bit ID, a count of at most
            # MAX_GROUP, masked freshness, a 32-bit MAC): cantools' strict check would only
            # cost time
            data = a.encode({link_name: last, count_name: len(group),
                             fresh_name: fv & _FV_MASK,
                             mac_name: self.mac(fv, [(m.arbitration_id, bytes(m.data))
                                                     for m in group])}, strict=False)
            out += group
            out.append(can.Message(arbitration_id=a.frame_id, data=data, is_extended_id=False))
            self.secured += len(group)
            self.groups_sent += 1
            self.sign_s.append(time.perf_counter() - t0)
            self.sign_n.append(len(group))
        return out

    # ------------------------------------------------------------------ receiving
    def accept(self, msg: can.Message) -> list[can.Message]:
        """The authentic frames this frame verifies, in order (an authenticator's group), or
        none (held, rejected, or not the peer's). Frames of neither node (unknown IDs) pass
        unchanged: they are the caller's to judge."""
        fid = msg.arbitration_id
        if fid == self._peer_auth_id:
            return self._verify(msg)
        if fid in self._peer_ids:
            q = self._pending
            if len(q) >= PENDING:
                self._reject(q.popleft(), "no authenticator followed it")
            q.append(msg)
            return []
        if fid in self.db.by_id:          # our own frames, or the other authenticator
            return []
        return [msg]

    def _verify(self, auth: can.Message) -> list[can.Message]:
        t0 = time.perf_counter()
        try:
            if len(auth.data) != self._peer_auth.length:
                raise ValueError(f"{len(auth.data)} bytes")
            v = cast("dict[str, Any]", self._peer_auth.decode(bytes(auth.data), decode_choices=False))
        except Exception as exc:  # noqa: BLE001 -- cantools raises several types
            self._count(self._peer_auth.name, f"undecodable authenticator ({exc})")
            return []
        link_name, count_name, fresh_name, mac_name = self._rx_names
        link, count = int(v[link_name]), int(v[count_name])
        tv, mac = int(v[fresh_name]), int(v[mac_name])
        last = self._rx_fv
        fv = (last & ~_FV_MASK) | tv
        if fv <= last:
            fv += _FV_MASK + 1
        found = self._find(link, count, fv, mac) if count >= 1 else None
        self.verify_s.append(time.perf_counter() - t0)
        self.verify_n.append(max(count, 1))
        if found is None:
            linked = self.db.by_id.get(link)
            self._count(linked.name if linked is not None else self._peer_auth.name,
                        f"authenticator for {count} frame(s) ending with 0x{link:X} (freshness "
                        f"{tv}) verifies no frames received (forged, replayed or a frame lost)")
            return []
        q = self._pending
        first, chosen = found[0], set(found)
        group = [q[i] for i in found]
        kept = [q[i] for i in range(found[-1] + 1, len(q))]   # newer: not this group's
        for i in range(found[-1] + 1):
            if i not in chosen:           # older ones and the ones slipped in
                self._reject(q[i], "its authenticator never came" if i < first
                             else "slipped into another node's group")
        q.clear()
        q.extend(kept)
        self._rx_fv = fv
        self.verified += len(group)
        self.groups_verified += 1
        return group

    def _find(self, link: int, count: int, fv: int, mac: int) -> list[int] | None:
        """Indices (into the waiting frames) of the group the authenticator covers, or None."""
        q = self._pending
        ends = [i for i in range(len(q) - 1, -1, -1) if q[i].arbitration_id == link][:2]
        budget = MAC_BUDGET
        for skip in range(MAX_INTRUDERS + 1):
            for end in ends:
                lo = end - (count - 1) - skip
                if lo < 0:
                    continue
                # the group's end is fixed; ``skip`` of the frames before it are left out
                for left_out in combinations(range(lo, end), skip):
                    idx = [i for i in range(lo, end) if i not in left_out] + [end]
                    if not self.checks_mac:
                        return idx
                    budget -= 1
                    if self.mac(fv, [(q[i].arbitration_id, bytes(q[i].data)) for i in idx]) == mac:
                        return idx
                    if budget <= 0:
                        return None
        return None

    def _reject(self, msg: can.Message, why: str) -> None:
        m = self.db.by_id.get(msg.arbitration_id)
        self._count(m.name if m is not None else f"0x{msg.arbitration_id:X}", why)

    def _count(self, kind: str, why: str) -> None:
        self._rejects.note(kind, why)

    def finish(self) -> None:
        """Count what still waits for an authenticator (at the end of the run)."""
        q = self._pending
        while q:
            self._reject(q.popleft(), "no authenticator followed it")

    def report(self) -> dict:
        self.finish()
        return {"mode": "on", "mac_bits": MAC_BITS, "freshness_bits": FRESHNESS_BITS,
                "secured": self.secured, "verified": self.verified,
                "authenticators_sent": self.groups_sent,
                "authenticators_verified": self.groups_verified,
                "unauthenticated": dict(self.unauthenticated),
                # per authenticator (one group) and per frame it covers
                "sign_us": _us(self.sign_s), "verify_us": _us(self.verify_s),
                "sign_us_per_frame": _us(_per_frame(self.sign_s, self.sign_n)),
                "verify_us_per_frame": _us(_per_frame(self.verify_s, self.verify_n))}


def _per_frame(costs: list[float], counts: list[int]) -> list[float]:
    return [c / max(n, 1) for c, n in zip(costs, counts)]


def _us(xs: list[float]) -> dict[str, float | None]:
    import numpy as np

    if not xs:
        return {"n": 0, "median": None, "p99": None, "max": None}
    a = np.asarray(xs) * 1e6
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


AUTH_OFF = {"mode": "off"}
