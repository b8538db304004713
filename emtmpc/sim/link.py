"""The seam between the plant node and the controller node: :class:`Link`.

A link carries a :class:`~emtmpc.messages.PlantStatus` to the controller node and brings back a
:class:`~emtmpc.messages.ControlReply` (the command, or None when nothing valid arrived in
time, and the controller's diagnostics). The one loop (:func:`emtmpc.sim.loop.run_loop`) drives
the plant node through a link and nothing else. Links here: :class:`InProcessLink` (a direct
call). The ``dbc`` link (every message encoded and decoded through the DBC, no bus) and the CAN
links live in :mod:`hil`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from emtmpc.messages import ControlReply, PlantStatus

if TYPE_CHECKING:
    from emtmpc.sim.controller_node import ControllerNode


@runtime_checkable
class Link(Protocol):
    name: str

    def exchange(self, status: PlantStatus) -> ControlReply:
        """Deliver ``status``; return the controller's reply for that stage."""

    def close(self) -> None:
        """Release what the link holds (buses, processes); idempotent."""


class InProcessLink:
    """The controller node called directly: the reply is the node's command and diagnostics."""

    name = "inproc"

    def __init__(self, node: ControllerNode) -> None:
        self.node = node

    def exchange(self, status: PlantStatus) -> ControlReply:
        command = self.node.step(status)
        return ControlReply(command=command, diag=self.node.last_diag)

    def close(self) -> None:
        return None
