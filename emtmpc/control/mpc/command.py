"""Command selection: from the QP back to a real decision.

``command = "exact"`` (the default; :meth:`emtmpc.control.mpc.chainqp.ChainQP.choose`): the
decision of the command grid minimising its true stage cost plus the chain solver's exact
step-0 cost-to-go W_0 at the SOC it leads to: the stage-0 problem is solved on the real decision
grid, not relaxed. ``"nearest"`` (also every fallback-shift): the QP plans in SOC increments on
the convexified stage cost and its u_0 generally lies between two hull vertices; the command is
the vertex of the stage-0 hull on the command grid nearest to u_0. Either way it is a decision
the model has evaluated as feasible at this demand and SOC, never an interpolated one. The
stage-0 points and their hull are taken in the same compiled pass as the QP
(:meth:`emtmpc.control.mpc.convexify.Convexifier.stage0`, ``stage0_points``).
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
        return self.command(self.decision(hull, u0), source)

    def command(self, d: int, source: str) -> Command:
        """The command of decision ``d`` of the command grid."""
        return Command(w_e=float(self.w_cmd[d]), t_e=float(self.t_cmd[d]), source=source)
