"""The MPC: a receding-horizon QP with AHP-weighted convexified objectives and a DP-derived
SOC terminal cost (docs/mpc.md).

:class:`MPCController` composes three parts, one module each:

1. **Convexification** (:class:`~emtmpc.control.mpc.convexify.Convexifier`): for every horizon
   step the model is evaluated on a grid of the two free decisions; the stage cost (V of eq 16
   with the step's pattern weights without the SOC-only gamma2 term, plus the shortfall
   penalty; objective ``"fuel"``: fuel alone) against the SOC increment is replaced by its
   lower convex hull at fixed breakpoints (only q changes); the terminal cost on SOC_H (the
   DP-derived cost-to-go: oracle V*(k+H, .) of the same cycle, or the causal per-pattern fit)
   is convexified the same way. One compiled pass per step.
2. **The QP with its status policy** (:class:`~emtmpc.control.mpc.qpsolve.QPStage`): the exact
   chain solver (default) or OSQP (iteration-bounded, warm-started); which results are used,
   and the time budget only under a real-time clock.
3. **Command selection** (:class:`~emtmpc.control.mpc.command.CommandSelector`): ``command =
   "exact"`` (the default) the real stage-0 decision on the command grid minimising its true
   stage cost plus the chain solver's exact step-0 cost-to-go W_0 at the SOC it leads to;
   ``"nearest"`` the stage-0 hull vertex nearest to the planned SOC increment.

On failure: the previous plan shifted by one step, else the rule-based command. Counted,
logged; the controller never raises inside the loop.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import model_validator

from emtmpc.config import _Frozen
from emtmpc.control.base import Command, Controller, Observation, Preview
from emtmpc.control.mpc.chainqp import ChainQP
from emtmpc.control.mpc.command import CommandSelector
from emtmpc.control.mpc.config import MPCConfig, Terminal, load_mpc_config
from emtmpc.control.mpc.convexify import Convexifier, Objective, QPData, Stage0Points
from emtmpc.control.mpc.envelope_batch import span
from emtmpc.control.mpc.qp import QPLayout
from emtmpc.control.mpc.qpsolve import ChainBackend, QPOutcome, QPStage
from emtmpc.control.setup import (
    BalanceTuningNeed,
    ControllerSetup,
    CostToGoNeed,
    ECMSTuningNeed,
    Need,
    OracleDPNeed,
    PriceTuningNeed,
)
from emtmpc.interrupt import reraise_if_interrupted

log = logging.getLogger(__name__)


class QPSolve(Protocol):
    """What the controller uses of its QP stage (:class:`~emtmpc.control.mpc.qpsolve.QPStage`;
    a benchmark may put a recording wrapper in its place)."""

    realtime: bool

    @property
    def solver(self) -> str: ...

    @property
    def refactorisations(self) -> int: ...

    def solve(self, d: QPData) -> QPOutcome: ...


@dataclass
class MPCStats:
    solves: int = 0
    failures: dict = field(default_factory=dict)
    fallbacks: dict = field(default_factory=dict)
    accepted_max_iter: int = 0     # iteration-bounded OSQP iterates used (primal residual in tolerance)
    iterations: list = field(default_factory=list)
    solve_ms: list = field(default_factory=list)     # the QP solve (OSQP: update + solve)
    build_ms: list = field(default_factory=list)     # linearisation: grid, hulls, terminal, vectors


class MPCController:
    """Receding-horizon QP controller (see the module docstring).

    ``objective``: ``"paper"`` (V of eq 16) or ``"fuel"`` (fuel alone in the stage cost; the
    terminal object then carries the value of charge). ``realtime``: the controller runs under a
    real-time clock (the CAN HIL sets it); only then does ``cfg.time_budget_ms`` act. In
    simulation the solver's own bound is the only one, so the wall clock never changes a
    trajectory. ``fast_model = false`` in the config builds each QP by the reference path
    (numpy model, :meth:`Convexifier.reference`) instead of the compiled pass.
    """

    def __init__(self, setup: ControllerSetup, cfg: MPCConfig, terminal: Terminal, name: str = "mpc", *,
                 fallback: Controller, objective: Objective = "paper", realtime: bool = False) -> None:
        self.name = name
        self.cfg = cfg
        self.objective = objective
        self.model = setup.model
        self.terminal = terminal
        #: the controller node's one fallback policy (a RuleController), passed in, never loaded here
        self.fallback = fallback
        H, M = cfg.horizon, cfg.n_segments
        ur = cfg.u_range_permille
        self.layout = QPLayout(H=H, M=M, MT=cfg.n_terminal_segments, b0=-ur, delta=2 * ur / M,
                               w_t=H * ur + 1.0, slack_lin=cfg.slack_penalty, reg=cfg.reg, reg_u=cfg.reg_u)
        self.convexifier = Convexifier(setup.model, setup.vehicle_cfg.objective, setup.pattern_cfg,
                                       setup.ahp_weights, cfg, self.layout, terminal, setup.soc0, objective)
        stage = QPStage(self.layout, cfg, cfg.solver, realtime=realtime)
        self.qp: QPSolve = stage
        self.selector = CommandSelector(self.convexifier.w_cmd, self.convexifier.t_cmd)
        #: the chain solver whose W_0 the exact command uses (None: nearest vertex; OSQP has no
        #: W_0, so with solver = "osqp" the command is always the nearest vertex)
        backend = stage.backend
        self._chain: ChainQP | None = (backend.solver if cfg.command == "exact"
                                       and isinstance(backend, ChainBackend) else None)
        #: the terminal learns from each step's stage-0 decisions (the charge-balance price)
        self._observe = (getattr(self.terminal, "observe_stage", None)
                         if getattr(self.terminal, "observes", False) else None)
        if cfg.command == "exact" and self._chain is None:
            log.info("command = exact needs the chain solver's cost-to-go; solver %s: nearest "
                     "hull vertex", cfg.solver)
        self.stats = MPCStats()
        self._plan: np.ndarray | None = None

    @property
    def realtime(self) -> bool:
        """Whether the controller runs under a real-time clock (settable: the CAN HIL sets it)."""
        return self.qp.realtime

    @realtime.setter
    def realtime(self, on: bool) -> None:
        self.qp.realtime = on

    # ------------------------------------------------------------------ protocol
    def set_run_length(self, n_stages: int | None) -> None:
        """The run's length in stages (the controller node's): the time-to-go price law's tau."""
        if hasattr(self.terminal, "set_run_length"):
            self.terminal.set_run_length(n_stages)

    def reset(self, soc0: float) -> None:
        self._plan = None
        self.stats = MPCStats()
        self.fallback.reset(soc0)
        if hasattr(self.terminal, "reset"):        # a terminal with state (price.PricedTerminal)
            self.terminal.reset(soc0)

    def step(self, obs: Observation, preview: Preview) -> Command:
        try:
            return self._step(obs, preview)
        except Exception as exc:  # noqa: BLE001 -- the MPC never raises inside the loop
            reraise_if_interrupted(exc)     # except for the user's interrupt
            log.warning("MPC step %d raised %s: %s; rule-based fallback", obs.k, type(exc).__name__, exc)
            self._count(self.stats.failures, "exception")
            self._count(self.stats.fallbacks, "fallback-rule")
            self._plan = None
            return self.fallback.step(obs, preview)

    def report(self) -> dict:
        """Solver statistics of the last run (in the metrics JSON under ``controller``)."""
        st = self.stats
        it = np.asarray(st.iterations, dtype=float)
        sm = np.asarray(st.solve_ms, dtype=float)
        return {
            "solver": self.qp.solver, "objective": self.objective,
            "solves": st.solves, "failures": dict(st.failures), "fallbacks": dict(st.fallbacks),
            "accepted_max_iter": st.accepted_max_iter, "refactorisations": self.qp.refactorisations,
            "osqp_iterations_median": float(np.median(it)) if it.size and self.qp.solver == "osqp" else None,
            "osqp_iterations_p99": float(np.percentile(it, 99)) if it.size and self.qp.solver == "osqp" else None,
            "solve_ms_median": float(np.median(sm)) if sm.size else None,
            "solve_ms_p99": float(np.percentile(sm, 99)) if sm.size else None,
            "horizon": self.layout.H, "terminal": getattr(self.terminal, "name", "?"),
            # the priced terminal's price of charge over the run (price.PricedTerminal.report)
            **({"price": self.terminal.report()} if hasattr(self.terminal, "report") else {}),
        }

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def _count(d: dict, key: str) -> None:
        d[key] = d.get(key, 0) + 1

    def build_qp(self, k: int, soc: float, preview: Preview) -> QPData:
        """The QP's data for step ``k`` at SOC ``soc``: the compiled pass, or with
        ``fast_model = false`` the reference path (then the stage-0 hull is taken by the
        reference path too)."""
        if self.cfg.fast_model:
            return self.convexifier.build(k, soc, preview)
        return self.convexifier.reference(k, soc, preview, numpy_model=True)[0]

    def _stage0(self, preview: Preview, soc: float):
        if self.cfg.fast_model:
            return self.convexifier.stage0()
        from emtmpc.control.mpc.convexify import HULL_X_TOL, Stage0Hull
        from emtmpc.control.mpc.envelope import lower_hull

        x, cost, feas, _ = self.convexifier.reference_stage_costs(preview, soc, "cmd", 1, True)
        idx = np.flatnonzero(feas[0]) if feas[0].any() else np.arange(x.shape[1])
        h = lower_hull(x[0, idx], cost[0, idx], HULL_X_TOL)
        return Stage0Hull(idx[h], x[0, idx[h]])

    def _stage0_points(self, preview: Preview, soc: float) -> Stage0Points:
        if self.cfg.fast_model:
            return self.convexifier.stage0_points()
        x, cost, feas, _ = self.convexifier.reference_stage_costs(preview, soc, "cmd", 1, True)
        idx = np.flatnonzero(feas[0]) if feas[0].any() else np.arange(x.shape[1])
        return Stage0Points(np.ascontiguousarray(x[0, idx]), np.ascontiguousarray(cost[0, idx]), idx)

    def _step(self, obs: Observation, preview: Preview) -> Command:
        t0 = time.perf_counter()
        if hasattr(self.terminal, "advance"):      # the price's online adaptation, once a step
            self.terminal.advance(float(obs.soc), float(preview.dt),
                                  int(preview.pattern[min(self.layout.H, preview.horizon) - 1]))
        data = self.build_qp(obs.k, float(obs.soc), preview)
        pts = None
        if self._chain is not None or self._observe is not None:
            pts = self._stage0_points(preview, float(obs.soc))
            if self._observe is not None:     # the charge-balance law's D_past
                self._observe(pts.dsoc_permille, pts.cost, float(obs.soc))
            if self._chain is not None:
                self._chain.cmd_range = span(pts.dsoc_permille) if pts.decision.size else None
        t1 = time.perf_counter()
        out = self.qp.solve(data)
        st = self.stats
        st.build_ms.append((t1 - t0) * 1e3)
        st.solve_ms.append(out.solve_s * 1e3)
        st.solves += 1
        st.iterations.append(out.iterations)
        st.accepted_max_iter += int(out.inexact)
        hull = self._stage0(preview, float(obs.soc))
        L = self.layout
        if out.failure is None and out.x is not None:
            self._plan = np.array(out.x[L.iu:L.iu + L.H])
            if pts is not None and pts.decision.size and self._chain is not None:
                t = self._chain.choose(pts.dsoc_permille, pts.cost, pts.decision.size,
                                       float(data.l[L.H]), self.cfg.cost_scale)
                if t >= 0:
                    return self.selector.command(int(pts.decision[t]), "qp")
            return self.selector.select(hull, float(self._plan[0]), "qp")
        self._count(st.failures, out.failure or "unknown")
        log.info("MPC step %d: solve failed (%s)", obs.k, out.failure)
        if self._plan is not None and self._plan.size > 1:
            self._plan = self._plan[1:]
            self._count(st.fallbacks, "fallback-shift")
            return self.selector.select(hull, float(self._plan[0]), "fallback-shift")
        self._plan = None
        self._count(st.fallbacks, "fallback-rule")
        return self.fallback.step(obs, preview)


# ---------------------------------------------------------------------- factories
class MPCOptions(_Frozen):
    """Options of strategies ``mpc`` and ``mpc-oracle``: the MPC config file (name or path) and
    its ``overrides`` (RunSpec's ``mpc`` dict, with the run's horizon), validated together; an
    exported causal cost-to-go ``causal_file`` (RunSpec's ``causal``); ``name``."""

    config: str = "mpc"
    overrides: dict[str, float | int | bool | str | list[float | int | str]] = {}  # noqa: RUF012 -- pydantic copies defaults
    causal_file: str = ""
    #: the training cycles (names or paths) of the cost-to-go's shape AND of the price's A-ECMS
    #: tuning; None: the shipped cycles that do not overlap the cycle under test, or, with a
    #: ``causal_file``, the cycles that file was trained on
    train: tuple[str, ...] | None = None
    name: str = ""

    @model_validator(mode="after")
    def _valid_config(self) -> MPCOptions:
        self.mpc_config()                 # a ConfigError naming the key, value and limit
        return self

    def config_files(self) -> dict[str, tuple[str, str]]:
        """The files these options read, by role (a sweep's input hashes)."""
        return {"mpc_config": ("controllers", self.config)}

    def mpc_config(self) -> MPCConfig:
        return load_mpc_config(self.config, **self.overrides)

    def needs(self, setup: ControllerSetup) -> tuple[Need, ...]:
        """The causal MPC's terminal cost: the fitted cost-to-go (``causal``; from
        ``causal_file`` if given), none, or the DP of the cycle under test (``oracle``)."""
        cfg = self.mpc_config()
        if cfg.terminal in ("causal", "priced"):
            file = self.causal_file or (str(cfg.causal_file) if cfg.causal_file else "")
            shape = CostToGoNeed(fit_exclude_end_s=cfg.fit_exclude_end_s, train=self.train, file=file)
            if cfg.terminal == "priced" and setup.objective == "fuel":
                from emtmpc.control.ecms import load_ecms_config

                # A-ECMS's own tuning (the same tuner, search and cache as 'ecms'), or the
                # time-to-go law's by the same tuner, on the shape's training set: the price
                # never learns from a cycle the shape did not
                train = self.train if file == "" else _file_train(file, self.train)
                if cfg.price_law == "balance":
                    return (shape, BalanceTuningNeed(config=load_ecms_config(),
                                                     gains=tuple(cfg.price_balance_gain_values),
                                                     tau_mins=tuple(cfg.price_tau_min_values),
                                                     tau_default_s=cfg.price_tau_default_s,
                                                     caps=tuple(cfg.price_balance_cap_values),
                                                     offset_max=cfg.price_offset_max, train=train,
                                                     prior_s=cfg.price_balance_prior_s))
                if cfg.price_law == "time-to-go":
                    return (shape, PriceTuningNeed(config=load_ecms_config(),
                                                   gains=tuple(cfg.price_gain_values),
                                                   tau_mins=tuple(cfg.price_tau_min_values),
                                                   tau_default_s=cfg.price_tau_default_s,
                                                   caps=tuple(cfg.price_gain_cap_values), train=train))
                return (shape, ECMSTuningNeed(config=load_ecms_config(), train=train))
            return (shape,)
        if cfg.terminal == "oracle":
            return (OracleDPNeed(mode=_dp_mode(setup)),)
        return ()


def _file_train(path: str, train: tuple[str, ...] | None) -> tuple[str, ...] | None:
    """The training set of the price when the shape comes from an exported cost-to-go: ``train``
    if given, else the cycles the file names (``trained_on``; the calibration then checks them
    against the cycle under test by content). A file that names none: None, the default set
    (logged)."""
    if train is not None:
        return train
    from emtmpc.control.mpc.terminal import CausalTerminal

    names = tuple(n for n in CausalTerminal.load(path).meta.get("trained_on", []) if n)
    if not names:
        log.warning("causal cost-to-go %s names no training cycles: the price is tuned on the "
                    "default training set", path)
        return None
    return names


class MPCOracleOptions(MPCOptions):
    def needs(self, setup: ControllerSetup) -> tuple[Need, ...]:
        return (OracleDPNeed(mode=_dp_mode(setup)),)


def _dp_mode(setup: ControllerSetup) -> Literal["multi", "fuel"]:
    """The DP whose V* is the oracle terminal cost: the run's objective (fuel: the fuel-only DP)."""
    return "fuel" if setup.objective == "fuel" else "multi"


def make_causal_mpc(setup: ControllerSetup, options: MPCOptions) -> MPCController:
    """The causal MPC: the terminal cost of ``cfg.terminal`` (``causal``: the setup's
    ``causal-costtogo`` artifact, trained on cycles other than the one under test or exported;
    ``none``; ``oracle``: V* of the same cycle, the setup's oracle input)."""
    from emtmpc.control.mpc.terminal import CausalTerminal, OracleTerminal, ZeroTerminal

    cfg = options.mpc_config()
    name = options.name or "mpc"
    terminal: Any
    if cfg.terminal in ("causal", "priced"):
        terminal = CausalTerminal.from_artifact(setup.artifact("causal-costtogo", name))
        if cfg.terminal == "priced" and setup.objective == "fuel":
            # the shape's curvature with A-ECMS's adaptive price of charge (.price); under the
            # paper objective the stage cost's gamma1 and gamma2 terms price and hold charge, and
            # the price would count it twice (docs/mpc.md): the stationary cost-to-go alone
            from emtmpc.control.ecms import ECMSParams
            from emtmpc.control.mpc.price import PricedTerminal
            from emtmpc.objectives import j1_max

            if cfg.price_law == "balance":
                from emtmpc.control.mpc.price import BalanceParams

                art = setup.artifact("balance-tuning", name)
                blaw = BalanceParams.from_data(art.data)
                terminal = PricedTerminal(terminal, ECMSParams(float(blaw.prices[0]), 0.0, 0.0), setup.model,
                                          j1_max(setup.vehicle_cfg.objective), level="ecms", law=blaw,
                                          shape_soc=cfg.price_shape_soc)
                terminal.meta["price"] = {"law": "balance", "offset": blaw.offset, "gain": blaw.gain,
                                          "tau_min_s": blaw.tau_min_s, "gain_cap": art.data.get("gain_cap"),
                                          "prior_s": art.data.get("prior_s"), "shape_soc": cfg.price_shape_soc}
            elif cfg.price_law == "time-to-go":
                from emtmpc.control.mpc.price import TimeToGoParams

                art = setup.artifact("price-tuning", name)
                law = TimeToGoParams.from_data(art.data)
                terminal = PricedTerminal(terminal, ECMSParams(law.s0, 0.0, 0.0), setup.model,
                                          j1_max(setup.vehicle_cfg.objective), level="ecms", law=law,
                                          shape_soc=cfg.price_shape_soc)
                terminal.meta["price"] = {"law": "time-to-go", "s0": law.s0, "gain": law.gain,
                                          "tau_min_s": law.tau_min_s,
                                          "gain_cap": art.data.get("gain_cap"), "shape_soc": cfg.price_shape_soc}
            else:
                art = setup.artifact("ecms-tuning", name)
                params = ECMSParams(**{k: float(art.data[k]) for k in ("s0", "kp", "ki")})
                terminal = PricedTerminal(terminal, params, setup.model, j1_max(setup.vehicle_cfg.objective),
                                          level="ecms", shape_soc=cfg.price_shape_soc)
                terminal.meta["price"] = {"law": "pi", "s0": params.s0, "kp": params.kp, "ki": params.ki,
                                          "shape_soc": cfg.price_shape_soc}
    elif cfg.terminal == "none":
        terminal = ZeroTerminal()
    else:
        terminal = OracleTerminal(setup.require_oracle(f"{name} with terminal = oracle").require_solution(name))
    return MPCController(setup, cfg, terminal, name=name, fallback=_fallback(setup),
                         objective=setup.objective)


def _fallback(setup: ControllerSetup) -> Any:
    """The rule-based fallback of the setup's rule config (stateless: the node's own fallback and
    this one decide alike)."""
    from emtmpc.control.rule import RuleController

    return RuleController(setup.model, setup.rule_cfg, source="fallback-rule")


def make_oracle_mpc(setup: ControllerSetup, options: MPCOptions) -> MPCController:
    """The oracle MPC: V* of the same cycle as terminal cost (the setup's oracle input)."""
    from emtmpc.control.mpc.terminal import OracleTerminal

    name = options.name or "mpc-oracle"
    sol = setup.require_oracle(name).require_solution(name)
    return MPCController(setup, options.mpc_config(), OracleTerminal(sol), name=name,
                         fallback=_fallback(setup), objective=setup.objective)
