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
import socket
import threading
import time
import uuid
from collections import Counter, deque
from collections.abc import Iterator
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
        #: remote: the websocket's TCP socket, corked while a group is written (one segment)
        self._tcp = tcp_socket(bus)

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
            with corked(self._tcp if len(frames) > 1 else None):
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


def tcp_socket(owner: object) -> socket.socket | None:
    """The TCP socket of a python-can-remote bus or websocket (its ``socket``), else None (any
    other transport, or no TCP_CORK on this system)."""
    sock = getattr(owner, "socket", None)
    if (_CORK is None or not isinstance(sock, socket.socket) or sock.type != socket.SOCK_STREAM
            or sock.family not in (socket.AF_INET, socket.AF_INET6)):
        return None
    return sock


_CORK = getattr(socket, "TCP_CORK", None)      # Linux
#: frames the hub writes or reads as one group at most
GROUP_MAX = 64


@contextlib.contextmanager
def corked(sock: socket.socket | None) -> Iterator[None]:
    """Hold back what is written to ``sock`` meanwhile and send it at the end, in as few TCP
    segments as it fills (TCP_CORK): the websocket messages are the same, byte for byte."""
    cork = _CORK
    if sock is None or cork is None:
        yield
        return
    try:
        sock.setsockopt(socket.IPPROTO_TCP, cork, 1)
    except OSError:
        yield
        return
    try:
        yield
    finally:
        with contextlib.suppress(OSError):      # a closed socket: nothing left to send
            sock.setsockopt(socket.IPPROTO_TCP, cork, 0)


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
    on ``host`` (127.0.0.1 unless ``allow_non_loopback``), ``port`` 0 = any free port.

    Per client, python-can-remote runs two threads: one takes the channel's frames and writes
    each to the websocket, one reads the websocket and puts each frame on the channel. Ours
    (:func:`_handler_class`) keep that protocol to the byte and change only how much each wake-up
    does: the writer takes every frame already queued and writes them under one TCP cork (one
    segment, so the client wakes once per group, not per frame); the reader reads every frame
    already received before it puts any on the channel (so the plant's thread wakes once per
    group, and the threads hand the interpreter lock back and forth once, not per frame).
    Clients see the same websocket messages in the same order; a third-party client needs
    nothing new. :class:`BusPort` corks a client's group the same way on its own socket."""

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
        self.server.RequestHandlerClass = _handler_class()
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


def _handler_class() -> type:
    """python-can-remote's client handler with both of its threads writing and reading a group
    at once (see :class:`Hub`)."""
    from can_remote.server import ClientRequestHandler, RemoteServerProtocol
    from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

    class GroupingProtocol(RemoteServerProtocol):
        def _send_to_client(self) -> None:
            """Upstream's loop, but what is queued for the client goes out at once under one
            TCP cork: the same websocket messages, in as few segments as they fill."""
            sock = tcp_socket(self._ws)
            while self.running:
                batch: list[can.Message] = []
                try:
                    msg = self.bus.recv(0.5)
                    while msg is not None:
                        batch.append(msg)
                        msg = self.bus.recv(0.0) if len(batch) < GROUP_MAX else None
                except Exception as exc:  # as upstream: logged and reported to the client
                    log.exception(exc)
                    self.send_error(exc)
                with corked(sock if len(batch) > 1 else None):
                    for m in batch:
                        self.send_msg(m)
            self.bus.shutdown()

        def _receive_from_client(self) -> None:
            """Upstream's loop, but the frames already received are read before any goes on the
            bus, so the plant's thread takes a group at one wake-up (not one per frame)."""
            while self.running:
                closed = False
                try:
                    event = self.recv()
                except WebsocketClosed as exc:
                    log.info("websocket closed: %s", exc)
                    break
                batch: list[can.Message] = []
                try:
                    while isinstance(event, can.Message):
                        batch.append(event)
                        if len(batch) >= GROUP_MAX:
                            event = None
                            break
                        try:
                            event = self.recv(0.0)
                        except WebsocketClosed as exc:
                            log.info("websocket closed: %s", exc)
                            closed, event = True, None
                finally:                    # what was received goes on the bus, whatever follows
                    for m in batch:
                        self.bus.send(m)
                if closed:
                    break
                if event is None:
                    continue
                if event["type"] == "periodic_start":      # upstream's handling, unchanged
                    msg = can.Message(**event["payload"]["msg"])
                    if msg.arbitration_id in self._send_tasks:
                        self._send_tasks[msg.arbitration_id].modify_data(msg)
                    else:
                        self._send_tasks[msg.arbitration_id] = self.bus.send_periodic(
                            msg, event["payload"]["period"], event["payload"].get("duration"))
                elif event["type"] == "periodic_stop":
                    self._send_tasks.pop(event["payload"]).stop()

    class GroupingHandler(ClientRequestHandler):
        def start_websocket(self) -> None:
            """Upstream's, with :class:`GroupingProtocol`."""
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            offered = self.headers.get("Sec-WebSocket-Protocol", "can.json.v1")
            protocols = [p.strip() for p in offered.split(",")]
            protocol = "can.binary+json.v1" if "can.binary+json.v1" in protocols else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", protocol)
            self.end_headers()
            proto = GroupingProtocol(self.server.config, WebSocket(None, protocol, sock=self.request))
            self.server.clients.append(proto)
            proto.run()
            self.server.clients.remove(proto)

    return GroupingHandler
