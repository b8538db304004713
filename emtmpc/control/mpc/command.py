"""Command selection: the QP's planned SOC increment u_0 back to a real decision.

The QP plans in SOC increments on the convexified stage cost; its u_0 generally lies between two
hull vertices. The command is the vertex of the stage-0 hull on the finer command grid nearest
to u_0 — a decision the model has evaluated as feasible at this demand and SOC, never an
interpolated one. The hull is taken in the same compiled pass as the QP
(:meth:`emtmpc.control.mpc.convexify.Convexifier.stage0`), so selecting is a scan of its vertices.
"""

from __future__ import annotations

import numpy as np

from emtmpc.control.base import Command
from emtmpc.control.mpc.convexify import Stage0Hull
from emtmpc.control.mpc.envelope_batch import nearest_of


class CommandSelector:
    """Maps a planned SOC increment to the nearest stage-0 hull vertex's (w_e, t_e)."""

    def __init__(self, w_cmd: np.ndarray, t_cmd: np.ndarray) -> None:
        self.w_cmd = np.asarray(w_cmd, dtype=float)
        self.t_cmd = np.asarray(t_cmd, dtype=float)

    def decision(self, hull: Stage0Hull, u0: float) -> int:
        """Index (into the command grid) of the hull vertex nearest to ``u0`` [per mille]."""
        return int(nearest_of(hull.dsoc_permille, hull.decision, hull.decision.size, float(u0)))

    def select(self, hull: Stage0Hull, u0: float, source: str) -> Command:
        d = self.decision(hull, u0)
        return Command(w_e=float(self.w_cmd[d]), t_e=float(self.t_cmd[d]), source=source)
