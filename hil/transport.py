"""Buses by configuration: ``remote`` (the multi-process default), ``socketcan`` (vcan0),
``virtual`` (one process) and ``udp_multicast`` (opt-in).

* ``remote``: python-can-remote 0.3.0. The plant process embeds :class:`Hub` (a
  ``can_remote.server.RemoteServer`` on **127.0.0.1**, port 0, bridging python-can's in-process
  ``virtual`` channel); the plant uses that ``virtual`` channel directly, the controller and any
  third-party tool connect with ``can.Bus(interface="remote", channel="ws://127.0.0.1:PORT/")``.
  The server would bind 0.0.0.0 without authentication if not told otherwise: :class:`Hub`
  refuses any other address unless the caller says ``allow_non_loopback``.
* ``socketcan`` on ``vcan0`` where the kernel has CAN (``modprobe vcan``,
  ``ip link add dev vcan0 type vcan``, ``ip link set up vcan0``).
* ``virtual``: both nodes in one process (it does not cross processes).
* ``udp_multicast``: only on explicit request, always with ``hop_limit=0`` (frames stay on the
  host); every sender receives its own frames, so :class:`BusPort` drops the frames whose DBC
  sender is its own node (the node tag). It still binds 0.0.0.0 and accepts unicast datagrams
  from anywhere as frames, and drops frames silently under load (docs/hil.md).

:func:`open_bus` turns each transport's failure into one :class:`~emtmpc.errors.CANError` naming
the transport, why, and what to use instead.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import json
import logging
import threading
import time
import uuid
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import can

from emtmpc.errors import CANError
from hil.dbc import Database, load_database
from hil.secoc import SecOC

log = logging.getLogger(__name__)

TRANSPORTS = ("remote", "socketcan", "virtual", "udp_multicast")
VCAN_SETUP = "modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0"


@dataclass(frozen=True)
class BusConfig:
    """python-can's own bus arguments (as ``python -m can.logger`` takes them)."""

    interface: str
    channel: str | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)

    def as_kwargs(self) -> dict[str, Any]:
        out = dict(self.kwargs)
        out["interface"] = self.interface
        if self.channel is not None:
            out["channel"] = self.channel
        return out

    def describe(self) -> str:
        extra = f" {json.dumps(self.kwargs)}" if self.kwargs else ""
        return f"{self.interface}:{self.channel}{extra}"


def parse_bus_kwargs(items: list[str] | None) -> dict[str, Any]:
    """``key=value`` pairs (as ``python -m can.logger --bus-kwargs``); values are read as JSON
    where they parse (numbers, true/false), else kept as strings."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CANError(f"--bus-kwargs {item!r}: expected key=value")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def new_virtual_channel() -> str:
    """A fresh virtual channel name (no two runs in one process share a channel)."""
    return f"emt-{uuid.uuid4().hex[:12]}"


class BusPort:
    """A node's port on a bus: send, receive (own frames dropped, transport errors turned into
    CANError), close. ``node`` is the DBC node this port sends for (None: a listener). With
    ``secoc`` every frame sent is followed by its authenticator and only frames that verify
    are received (:mod:`hil.secoc`)."""

    def __init__(self, bus: can.BusABC, config: BusConfig, node: str | None,
                 db: Database | None = None, secoc: SecOC | None = None) -> None:
        self.bus = bus
        self.config = config
        self.node = node
        db = db or load_database()
        self._own = db.ids_of(node) if node else frozenset()
        self._db = db
        self.secoc = secoc
        #: frames put on the bus, by message (after any fault injection; authenticators apart)
        self.sent: Counter[str] = Counter()
        self._closed = False
        #: frames of a verified group not yet handed out
        self._ready: deque[can.Message] = deque()

    def send(self, msg: can.Message) -> None:
        """Send one frame (with SecOC: a group of one, followed by its authenticator)."""
        self.send_all([msg])

    def send_all(self, msgs: list[can.Message]) -> None:
        """Send ``msgs`` in order; with SecOC followed by one authenticator covering them all
        (what a node sends at once is one group: :mod:`hil.secoc`)."""
        if not msgs:
            return
        by_id = self._db.by_id
        for msg in msgs:
            m = by_id.get(msg.arbitration_id)
            self.sent[m.name if m is not None else f"0x{msg.arbitration_id:X}"] += 1
        frames = msgs if self.secoc is None else self.secoc.secure(msgs)
        try:
            for f in frames:
                self.bus.send(f)
        except Exception as exc:  # noqa: BLE001 -- each transport raises its own types
            raise _bus_error(self.config, "send failed", exc) from None

    def recv(self, timeout: float) -> can.Message | None:
        """The next frame for this node within ``timeout`` seconds (with SecOC: the next
        authentic frame that verified; a group's frames come out one by one once its
        authenticator, which follows the group at once, has verified them all)."""
        if self._ready:
            return self._ready.popleft()
        end = time.perf_counter() + max(timeout, 0.0)
        while True:
            try:
                msg = self.bus.recv(max(end - time.perf_counter(), 0.0))
            except Exception as exc:  # noqa: BLE001 -- WebsocketClosed is no CanError (remote quirk)
                raise _bus_error(self.config, "receive failed", exc) from None
            if msg is None:
                return None
            if msg.arbitration_id in self._own:
                continue              # our own frame echoed (udp_multicast)
            if self.secoc is None:
                return msg
            out = self.secoc.accept(msg)
            if out:
                self._ready.extend(out[1:])
                return out[0]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.bus.shutdown()
        except Exception as exc:  # noqa: BLE001 -- closing a dead connection must not fail
            log.debug("closing %s: %s", self.config.describe(), exc)

    def __enter__(self) -> BusPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_bus(config: BusConfig, node: str | None, secoc: SecOC | None = None) -> BusPort:
    """Open the bus of ``config`` for ``node`` (see the module docstring), authenticated
    with ``secoc`` if given."""
    kw = config.as_kwargs()
    if config.interface not in TRANSPORTS:
        log.warning("interface %r is none of %s: passed to python-can as it is",
                    config.interface, ", ".join(TRANSPORTS))
    if config.interface == "udp_multicast":
        hop = kw.setdefault("hop_limit", 0)
        if hop != 0:
            raise CANError(f"transport udp_multicast: hop_limit={hop} would send frames off this "
                           "host; only hop_limit=0 is allowed (use remote to cross machines "
                           "through a tunnel you control)")
        log.warning("transport udp_multicast: binds 0.0.0.0 and accepts unicast UDP on its port "
                    "from anywhere as CAN frames, and drops frames under load; prefer remote")
    if config.interface == "remote":
        _check_loopback_url(str(config.channel))
    try:
        bus = can.Bus(**kw)
    except Exception as exc:  # noqa: BLE001 -- translated below
        raise _bus_error(config, "cannot open", exc) from None
    return BusPort(bus, config, node, secoc=secoc)


def _check_loopback_url(url: str) -> None:
    from urllib.parse import urlparse

    host = urlparse(url if "://" in url else f"ws://{url}").hostname or ""
    if host != "localhost" and not _is_loopback(host):
        log.warning("transport remote: connecting to %s (not this host): frames cross the "
                    "network unauthenticated", host)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _bus_error(config: BusConfig, what: str, exc: BaseException) -> CANError:
    """One clear error: the transport, why, and what to use instead."""
    name, chan = config.interface, config.channel
    code = getattr(exc, "errno", None)
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    why = f"{type(exc).__name__}: {exc}"
    if name == "socketcan":
        if code == errno.EAFNOSUPPORT:
            return CANError(f"transport socketcan ({chan}): this kernel has no CAN support "
                            f"(AF_CAN socket: errno 97, address family not supported); use "
                            f"--transport remote (the user-space bus), or on a kernel with CAN: "
                            f"{VCAN_SETUP}")
        if code in (errno.ENODEV, errno.ENXIO):
            return CANError(f"transport socketcan: no interface {chan!r} ({why}); create it: "
                            f"{VCAN_SETUP}; or use --transport remote")
        if code == errno.ENETDOWN:
            return CANError(f"transport socketcan: {chan!r} is down; ip link set up {chan}")
    if name == "remote":
        closed = type(exc).__name__ == "WebsocketClosed"
        if closed:
            return CANError(f"transport remote ({chan}): the hub closed the connection (the "
                            f"plant process ended?)")
        if isinstance(exc, (ConnectionRefusedError, TimeoutError)) or code == errno.ECONNREFUSED:
            return CANError(f"transport remote: no hub at {chan} ({why}); start the plant with "
                            f"its hub first (emt hil plant --serve 0), or let emt hil run start "
                            f"both nodes")
    if name == "udp_multicast" and code is not None:
        return CANError(f"transport udp_multicast ({chan}): {what}: {why}; use --transport remote")
    return CANError(f"transport {name} ({chan}): {what}: {why}")


class Hub:
    """The embedded python-can-remote server: a ``virtual`` channel bridged to websocket clients
    on ``host`` (127.0.0.1 unless ``allow_non_loopback``), ``port`` 0 = any free port."""

    def __init__(self, channel: str | None = None, host: str = "127.0.0.1", port: int = 0, *,
                 allow_non_loopback: bool = False) -> None:
        from can_remote.server import RemoteServer

        if not (host == "localhost" or _is_loopback(host)) and not allow_non_loopback:
            raise CANError(f"hub address {host}: the remote server has no authentication; it "
                           f"listens on 127.0.0.1 only unless asked explicitly "
                           f"(--allow-non-loopback)")
        self.channel = channel or new_virtual_channel()
        try:
            self.server = RemoteServer(host, port, interface="virtual", channel=self.channel)
        except OSError as exc:
            raise CANError(f"hub: cannot listen on {host}:{port}: {exc.strerror}") from None
        self.host, self.port = self.server.server_address[:2]
        self._thread = threading.Thread(target=self.server.serve_forever, name="emt-hub",
                                        kwargs={"poll_interval": 0.1}, daemon=True)
        self._thread.start()
        log.info("hub on ws://%s:%d/ (virtual channel %s)", self.host, self.port, self.channel)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/"

    @property
    def clients(self) -> int:
        return len(self.server.clients)

    def plant_config(self) -> BusConfig:
        """The plant's own bus: the hub's virtual channel, in process."""
        return BusConfig("virtual", self.channel)

    def client_config(self) -> BusConfig:
        return BusConfig("remote", self.url)

    def close(self, wait_clients_s: float = 3.0) -> None:
        """Stop serving; give connected clients ``wait_clients_s`` to go, then close."""
        import time

        if self._thread is None:
            return
        deadline = time.monotonic() + wait_clients_s
        while self.server.clients and time.monotonic() < deadline:
            time.sleep(0.02)
        self.server.shutdown()
        self.server.server_close()
        for proto in list(self.server.clients):   # still connected: close their sockets
            with contextlib.suppress(Exception):   # a socket already gone: nothing to close
                proto.close()
        self._thread.join(5.0)
        self._thread = None  # type: ignore[assignment]

    def __enter__(self) -> Hub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
