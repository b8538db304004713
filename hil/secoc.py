"""Frame authentication in the manner of AUTOSAR SecOC: a truncated AES-128-CMAC per frame.

Why a separate authenticator frame (SecOC's "secured I-PDU collection": the authentic PDU and a
cryptographic PDU that names it through a message linker) and not the other two ways:

* **no room in the classic frames:** the 8 bytes of every message are taken (E2E CRC, alive
  counter, stage, signals); a MAC of at least 24 bits would have to push signals out;
* **CAN FD** would change every frame's length and format, so the unauthenticated protocol of
  today (``--auth off``, what third-party tools without SecOC speak) would need a second
  database, and classic-CAN hardware could no longer join;
* **a separate frame** leaves every authentic frame exactly as it is (one DBC, both modes; a
  node without SecOC ignores ``EMS_Auth`` / ``PLANT_Auth``), works on any classic CAN bus, and
  is robust to frames interleaved by other nodes: the authenticator names the frame ID it
  belongs to, and the receiver holds the last few unauthenticated frames of that ID until one
  of them verifies. The price is twice the frames on the bus.

The authenticator (``<NODE>_Auth``, 8 bytes) carries ``LinkId`` (the authentic frame's 11-bit
ID), ``Freshness`` (the low 21 bits of the freshness value) and ``Mac``: the first 32 bits of
AES-128-CMAC over ``LinkId`` (2 bytes big endian) || the authentic frame's 8 data bytes || the
complete 64-bit freshness value (big endian). The freshness value is a counter per frame ID,
1 for the first frame of that ID in a run, +1 for every frame sent; a receiver accepts only a
value above the last one it accepted for that ID (the complete value is rebuilt from its low 21
bits as the smallest value above the last one with those bits), so a frame recorded earlier in
the run and sent again fails. The stage and the E2E counter could not serve as the freshness:
they repeat within a run (the heartbeats of the start-up phase all carry stage 0 and wrap the
4-bit counter every 15 frames; a restarted node's counters start over).

MAC length: 32 bits (AUTOSAR's minimum advice is 24): one forgery in 2^32 tries, and every try
is counted (``unauthenticated``) and logged.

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
_FV_MASK = (1 << FRESHNESS_BITS) - 1
#: unauthenticated frames a receiver keeps per frame ID, waiting for their authenticator: the
#: genuine frame must survive the frames another node slips in between it and its
#: authenticator (on a CAN bus a few; on a software hub a flooding process could send many);
#: an authenticator costs at most this many MACs (about 7 us each)
PENDING = 64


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
    """One node's SecOC layer: :meth:`secure` a frame to send (the frame and its
    authenticator), :meth:`accept` each frame received (the authentic frame once verified)."""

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
        self._auth = self.db.message(AUTH[node])
        peers = [n for n in AUTH if n != node]
        self.peer = peer or peers[0]
        peer_auth = self.db.message(AUTH[self.peer])
        self._peer_auth_id = peer_auth.frame_id
        self._peer_auth = peer_auth
        #: the peer's authentic frame IDs (everything it sends but its authenticator)
        self._peer_ids = self.db.ids_of(self.peer) - {self._peer_auth_id}
        self._tx_fv: dict[int, int] = {}
        self._rx_fv: dict[int, int] = {}
        self._pending: dict[int, deque[can.Message]] = {}
        self._rejects = RateLimited(log, "unauthenticated")
        self.unauthenticated: Counter[str] = self._rejects.counts
        self.secured = 0
        self.verified = 0
        self.sign_s: list[float] = []
        self.verify_s: list[float] = []

    # ------------------------------------------------------------------ the MAC
    def mac(self, frame_id: int, data: bytes | bytearray, fv: int) -> int:
        c = cmac.CMAC(self._alg)
        c.update(frame_id.to_bytes(2, "big") + bytes(data) + fv.to_bytes(8, "big"))
        return int.from_bytes(c.finalize()[: MAC_BITS // 8], "big")

    # ------------------------------------------------------------------ sending
    def secure(self, msg: can.Message) -> list[can.Message]:
        """``msg`` and its authenticator, to be sent in this order."""
        t0 = time.perf_counter()
        fid = msg.arbitration_id
        fv = self._tx_fv.get(fid, 0) + 1
        self._tx_fv[fid] = fv
        a = self._auth
        data = a.encode({f"{a.name}_LinkId": fid, f"{a.name}_Freshness": fv & _FV_MASK,
                         f"{a.name}_Mac": self.mac(fid, msg.data, fv)})
        self.secured += 1
        self.sign_s.append(time.perf_counter() - t0)
        return [msg, can.Message(arbitration_id=a.frame_id, data=data, is_extended_id=False)]

    # ------------------------------------------------------------------ receiving
    def accept(self, msg: can.Message) -> can.Message | None:
        """The authentic frame this frame verifies, or None (held, rejected, or not the peer's).
        Frames of neither node (unknown IDs) pass unchanged: they are the caller's to judge."""
        fid = msg.arbitration_id
        if fid == self._peer_auth_id:
            return self._verify(msg)
        if fid in self._peer_ids:
            q = self._pending.setdefault(fid, deque())
            if len(q) >= PENDING:
                self._reject(q.popleft(), "no authenticator followed it")
            q.append(msg)
            return None
        if fid in self.db.by_id:          # our own frames, or the other authenticator
            return None
        return msg

    def _verify(self, auth: can.Message) -> can.Message | None:
        t0 = time.perf_counter()
        try:
            if len(auth.data) != self._peer_auth.length:
                raise ValueError(f"{len(auth.data)} bytes")
            v = cast("dict[str, Any]", self._peer_auth.decode(bytes(auth.data), decode_choices=False))
        except Exception as exc:  # noqa: BLE001 -- cantools raises several types
            self._count(self._peer_auth.name, f"undecodable authenticator ({exc})")
            return None
        name = self._peer_auth.name
        link = int(v[f"{name}_LinkId"])
        tv = int(v[f"{name}_Freshness"])
        mac = int(v[f"{name}_Mac"])
        last = self._rx_fv.get(link, 0)
        fv = (last & ~_FV_MASK) | tv
        if fv <= last:
            fv += _FV_MASK + 1
        q = self._pending.get(link)
        found = -1
        if q:
            for i in range(len(q) - 1, -1, -1):      # the newest first: it came right before
                if not self.checks_mac or self.mac(link, q[i].data, fv) == mac:
                    found = i
                    break
        self.verify_s.append(time.perf_counter() - t0)
        if found < 0:
            linked = self.db.by_id.get(link)
            self._count(linked.name if linked is not None else name,
                        f"authenticator for 0x{link:X} (freshness {tv}) verifies no frame "
                        f"received (forged, replayed or its frame lost)")
            return None
        assert q is not None
        for _ in range(found):                       # older ones never got an authenticator
            self._reject(q.popleft(), "its authenticator never came")
        out = q.popleft()
        self._rx_fv[link] = fv
        self.verified += 1
        return out

    def _reject(self, msg: can.Message, why: str) -> None:
        m = self.db.by_id.get(msg.arbitration_id)
        self._count(m.name if m is not None else f"0x{msg.arbitration_id:X}", why)

    def _count(self, kind: str, why: str) -> None:
        self._rejects.note(kind, why)

    def finish(self) -> None:
        """Count what still waits for an authenticator (at the end of the run)."""
        for q in self._pending.values():
            while q:
                self._reject(q.popleft(), "no authenticator followed it")

    def report(self) -> dict:
        self.finish()
        return {"mode": "on", "mac_bits": MAC_BITS, "freshness_bits": FRESHNESS_BITS,
                "secured": self.secured, "verified": self.verified,
                "unauthenticated": dict(self.unauthenticated),
                "sign_us": _us(self.sign_s), "verify_us": _us(self.verify_s)}


def _us(xs: list[float]) -> dict[str, float | None]:
    import numpy as np

    if not xs:
        return {"n": 0, "median": None, "p99": None, "max": None}
    a = np.asarray(xs) * 1e6
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


AUTH_OFF = {"mode": "off"}
