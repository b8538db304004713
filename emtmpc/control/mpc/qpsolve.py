"""The MPC's QP solve with its status policy: which solver, which results are used.

Two solvers take the same QP (:class:`~emtmpc.control.mpc.convexify.QPData`, the vectors of
:mod:`emtmpc.control.mpc.qp`):

* ``"chain"`` (the default, chosen by ``emt bench mpc --solvers``, docs/mpc.md):
  :class:`~emtmpc.control.mpc.chainqp.ChainQP`, exact dynamic programming on the chain; no
  iterations, no tolerance, a fixed amount of work per step.
* ``"osqp"``: OSQP called directly (set up once, vectors updated in place, warm-started from
  the previous plan shifted one step), iteration-bounded; the reference path.

Status policy, one place for both: a result is **used** when the solver reports it solved
(OSQP also: solved-inaccurate with primal residual below ``accept_prim_res`` and dual residual
below ``accept_dual_res``, or stopped at ``max_iter`` with primal residual below
``accept_prim_res`` when ``accept_max_iter``; counted), its values are finite, and — only when
the controller runs under a real-time clock (``realtime``) — the solve took at most
``time_budget_ms``. In simulation the iteration bound is the only bound: the wall clock never
changes a simulated trajectory. Anything else is a failure named by kind; after one the OSQP
state is cold-started, so one bad problem cannot poison the next through the warm start.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from emtmpc.control.mpc.chainqp import ChainQP
from emtmpc.control.mpc.convexify import QPData
from emtmpc.control.mpc.qp import OSQPProblem, QPLayout, shift_solution

if TYPE_CHECKING:
    from emtmpc.control.mpc.config import MPCConfig

log = logging.getLogger(__name__)

Solver = Literal["chain", "osqp"]
_OSQP_NO_TIME_LIMIT_S = 1e10          # OSQP's own default (it refuses 0)


@dataclass(frozen=True)
class QPOutcome:
    """One solve as the controller sees it: the primal vector (None on failure), the failure
    kind (None when the result is used), iterations (0 for the chain solver), the solve's wall
    time and whether an iteration-bounded (inexact) OSQP iterate was accepted."""

    x: np.ndarray | None
    failure: str | None
    iterations: int
    solve_s: float
    inexact: bool = False


class ChainBackend:
    name = "chain"
    checks_finite = True            # the kernel itself reports a non-finite solution

    def __init__(self, L: QPLayout) -> None:
        self.solver = ChainQP(L)

    def solve(self, d: QPData) -> tuple[np.ndarray | None, str | None, int, bool]:
        """(x or None, failure kind or None, iterations, inexact)."""
        res = self.solver.solve(d.c2, d.q, d.l, d.u)
        return res.x, None if res.ok else res.status_name, 0, False

    def accepted(self, x: np.ndarray) -> None:
        pass                        # the solver keeps its own solution for the next warm start

    def failed(self) -> None:
        self.solver.forget()


class OSQPBackend:
    name = "osqp"
    checks_finite = False

    def __init__(self, L: QPLayout, settings: dict[str, Any], policy: MPCConfig) -> None:
        self.L = L
        self.problem = OSQPProblem(L, settings)
        self.policy = policy
        self._y: np.ndarray | None = None

    def solve(self, d: QPData) -> tuple[np.ndarray | None, str | None, int, bool]:
        """(x or None, failure kind or None, iterations, inexact)."""
        import osqp

        res = self.problem.solve(d.c2, d.q, d.l, d.u)
        info = res.info
        st = info.status_val
        p = self.policy
        inexact = False
        bad: str | None = None
        if st == osqp.SolverStatus.OSQP_SOLVED:
            pass
        elif st == osqp.SolverStatus.OSQP_SOLVED_INACCURATE:
            if not (info.prim_res < p.accept_prim_res and info.dual_res < p.accept_dual_res):
                bad = "inaccurate"
        elif st == osqp.SolverStatus.OSQP_MAX_ITER_REACHED and p.accept_max_iter:
            # iteration-bounded ADMM: the iterate is used when its plan is primal feasible to
            # tolerance; its optimality is then only approximate (counted)
            if not info.prim_res < p.accept_prim_res:
                bad = str(info.status)
            else:
                inexact = True
        else:
            bad = str(info.status)
        self._y = res.y
        return res.x, bad, int(info.iter), inexact

    def accepted(self, x: np.ndarray) -> None:
        if self._y is not None:
            self.problem.warm_start(*shift_solution(self.L, x, self._y))

    def failed(self) -> None:
        self.problem.reset_state()


class QPStage:
    """Solves each step's QP with the configured solver and applies the status policy.

    ``realtime``: the controller runs under a real-time clock (the CAN HIL sets it); only then
    does ``time_budget_ms`` act, as a failure of a solve that took longer and as OSQP's
    ``time_limit``. ``clock`` is the wall clock the budget is measured with."""

    def __init__(self, L: QPLayout, cfg: MPCConfig, solver: Solver = "chain", realtime: bool = False,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.L = L
        self.cfg = cfg
        self.clock = clock
        if solver == "chain":
            self.backend: ChainBackend | OSQPBackend = ChainBackend(L)
        elif solver == "osqp":
            self.backend = OSQPBackend(L, cfg.osqp.model_dump(), cfg)
        else:
            from emtmpc.errors import ConfigError

            raise ConfigError(f"MPC solver {solver!r}; allowed: chain, osqp")
        self.solver = solver
        self.realtime = bool(realtime)

    @property
    def realtime(self) -> bool:
        return self._realtime

    @realtime.setter
    def realtime(self, on: bool) -> None:
        """Switch the time budget on or off (also OSQP's ``time_limit``; off: OSQP's default
        1e10 s, i.e. none)."""
        self._realtime = bool(on)
        b = self.backend
        if isinstance(b, OSQPBackend):
            limit = self.cfg.time_budget_ms / 1e3 if self._realtime else _OSQP_NO_TIME_LIMIT_S
            if self._realtime:
                b.problem.settings["time_limit"] = limit
            else:
                b.problem.settings.pop("time_limit", None)
            if b.problem.solver is not None:
                b.problem.solver.update_settings(time_limit=limit)

    def solve(self, d: QPData) -> QPOutcome:
        t0 = self.clock()
        x, bad, iters, inexact = self.backend.solve(d)
        dt = self.clock() - t0
        if bad is None and (x is None or not (self.backend.checks_finite or np.all(np.isfinite(x)))):
            bad = "nan"
        if bad is None and self.realtime and dt * 1e3 > self.cfg.time_budget_ms:
            bad = "time"
        if bad is None and x is not None:    # (x None has bad = "nan" above)
            self.backend.accepted(x)
            return QPOutcome(x, None, iters, dt, inexact)
        self.backend.failed()
        return QPOutcome(None, bad, iters, dt, False)

    @property
    def refactorisations(self) -> int:
        b = self.backend
        return b.problem.refactorisations if isinstance(b, OSQPBackend) else 0
