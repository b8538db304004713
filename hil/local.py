"""Both nodes in one process over a real python-can bus: :class:`LocalCanLink`.

The plant's :class:`~hil.link.CanLink` in the caller's thread, the controller node's serve loop
(:func:`hil.serve.serve`) in a second thread, on ``virtual``, ``remote`` (an embedded hub and a
websocket client, as between processes) or ``socketcan``. It is a
:class:`~emtmpc.sim.link.Link`, so ``simulate(spec, make_link=can_link_factory("remote"))``
runs the one loop over the bus: the link contract tests and ``emt hil run --transport
virtual`` use it.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from emtmpc.errors import CANError
from emtmpc.messages import ControlReply, PlantStatus
from hil.codec import Codec
from hil.dbc import EMS, PLANT
from hil.endpoints import ControllerEndpoint, PlantEndpoint
from hil.faults import FaultProfile, TxFaults
from hil.link import CanLink, Lockstep, Realtime
from hil.secoc import SecOC
from hil.serve import ServeStats, serve
from hil.transport import BusConfig, Hub, new_virtual_channel, open_bus

if TYPE_CHECKING:
    from emtmpc.sim.controller_node import ControllerNode

log = logging.getLogger(__name__)


class LocalCanLink:
    """The CAN link with the controller node served from a thread of this process."""

    def __init__(self, node: ControllerNode, transport: str = "virtual", *, clock: Lockstep | Realtime | None = None,
                 spec_hash: int = 0, channel: str | None = None, faults: FaultProfile | None = None,
                 n_stages: int | None = None, start_timeout_s: float = 30.0,
                 key: bytes | None = None) -> None:
        self.name = f"can-{transport}"
        self.clock = clock or Lockstep()
        self.hub: Hub | None = None
        self._ports: list = []
        self._thread: threading.Thread | None = None
        self._started = self._closed = False
        if transport == "remote":
            self.hub = Hub(channel)
            plant_cfg, ctrl_cfg = self.hub.plant_config(), self.hub.client_config()
        elif transport in ("virtual", "socketcan", "udp_multicast"):
            default = {"virtual": new_virtual_channel(), "socketcan": "vcan0"}.get(transport)
            plant_cfg = ctrl_cfg = BusConfig(transport, channel or default)
        else:
            raise CANError(f"transport {transport!r}: choose virtual, remote, socketcan or udp_multicast")
        if faults is not None and n_stages is None:
            raise CANError("a fault profile needs the run's number of stages")
        pc, cc = Codec(sender=PLANT), Codec(sender=EMS)
        pf = TxFaults.for_node(faults, n_stages, PLANT, pc) if faults else None  # type: ignore[arg-type]
        cf = TxFaults.for_node(faults, n_stages, EMS, cc) if faults else None    # type: ignore[arg-type]
        self.plant_cfg, self.ctrl_cfg = plant_cfg, ctrl_cfg
        try:
            self.plant_port = open_bus(plant_cfg, PLANT, SecOC(key, PLANT) if key else None)
            self._ports.append(self.plant_port)
            self.ctrl_port = open_bus(ctrl_cfg, EMS, SecOC(key, EMS) if key else None)
            self._ports.append(self.ctrl_port)
        except Exception:
            self.close()
            raise
        self.controller = ControllerEndpoint(node, cc, spec_hash, faults=cf,
                                             authenticated=key is not None, n_stages=n_stages)
        self.plant = PlantEndpoint(pc, spec_hash, realtime=self.clock.realtime, faults=pf,
                                   authenticated=key is not None)
        self.link = CanLink(self.plant_port, self.plant, self.clock)
        self.stats: ServeStats | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._start_timeout_s = start_timeout_s
        self._thread = threading.Thread(target=self._serve, name=f"emt-{self.name}-controller")
        self._thread.start()

    def _serve(self) -> None:
        try:
            self.stats = serve(self.ctrl_port, self.controller, stop=self._stop)
        except BaseException as exc:  # noqa: BLE001 -- reported to the plant's thread
            self.error = exc

    def exchange(self, status: PlantStatus) -> ControlReply:
        if self.error is not None:
            raise CANError(f"controller node failed: {self.error!r}") from self.error
        if not self._started:
            self._started = True
            hub = self.hub
            self.link.start(timeout_s=self._start_timeout_s,
                            clients=(lambda: hub.clients) if hub else None,
                            min_clients=1 if hub else 0)
        return self.link.exchange(status)

    def close(self) -> None:
        """End the run (the controller's loop ends on PLANT_Run), join it, close everything."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._started:
                self.link.finish("finished")
            elif self._thread is not None:
                self._stop.set()
            if self._thread is not None:
                self._thread.join(5.0)
                if self._thread.is_alive():
                    self._stop.set()
                    self._thread.join(5.0)
        finally:
            for p in self._ports:
                p.close()
            if self.hub is not None:
                self.hub.close()

    def report(self) -> dict[str, Any]:
        """Misses at the plant; fault classes injected and detected, both directions summed."""
        injected: Counter[str] = Counter()
        for side in (self.controller.faults, self.plant.faults):
            if side is not None:
                injected.update(side.injected)
        unauth: Counter[str] = Counter()
        for port in (self.plant_port, self.ctrl_port):
            if port.secoc is not None:
                port.secoc.finish()
                unauth.update(port.secoc.unauthenticated)
        return {"plant_misses": dict(self.plant.misses),
                "detected": dict(self.controller.rx.detected + self.plant.rx.detected),
                "injected": dict(injected), "unauthenticated": dict(unauth),
                "session_rejected": dict(self.controller.session.counts + self.plant.session.counts)}


def can_link_factory(transport: str = "virtual", **kwargs: Any) -> Callable[[ControllerNode], LocalCanLink]:
    """``make_link`` for :func:`emtmpc.sim.loop.simulate`: a :class:`LocalCanLink`."""
    def make(node: ControllerNode) -> LocalCanLink:
        return LocalCanLink(node, transport, **kwargs)
    return make
