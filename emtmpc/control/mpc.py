"""The MPC: a receding-horizon QP with AHP-weighted convexified objectives and a DP-derived
SOC terminal cost (docs/mpc.md).

Each step:

1. **Convexify** (:mod:`emtmpc.control.envelope`): for every horizon step the model is evaluated
   on a grid of the two free decisions; the stage cost V (eq 16, the step's pattern weights,
   without the SOC-only gamma2 term) plus the shortfall penalty, against the SOC increment,
   is replaced by its lower convex hull — J1bar convexified along the best engine operating
   points, J2bar/J3bar entering through the same decisions; evaluated at fixed breakpoints it
   becomes segment slopes (only q changes).
2. **Terminal cost** on SOC_H: values of the DP-derived cost-to-go (oracle: V*(k+H, .) of the
   same cycle; causal: the stationary per-pattern fit) at breakpoints around the current SOC,
   convexified the same way.
3. **Solve** the QP of :mod:`emtmpc.control.qp` with OSQP (set up once, warm-started, vectors
   updated in place), at most ``osqp.max_iter`` iterations (the real-time bound). A solve that
   ends solved, or solved-inaccurate / at max_iter with residuals within ``accept_*``, is used;
   any other status, a solve over the time budget, or non-finite values is a failure.
4. **Command**: the hull vertex of stage 0 (a real decision) nearest to the planned SOC increment.
   On failure: the previous plan shifted by one step, else the rule-based command. Counted,
   logged; the controller never raises inside the loop.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emtmpc.config import _Frozen, load_model
from emtmpc.control.base import Command, Observation, Preview
from emtmpc.control.envelope_batch import (convex_slopes, envelopes, nearest_vertex_decision,
                                            stage_cost_grid)
from emtmpc.control.qp import OSQPProblem, QPLayout, vectors
from emtmpc.errors import ConfigError
from emtmpc.model.emt import SOC_WINDOW, decision_grid
from emtmpc.model.fast import FastGrid
from emtmpc.objectives import blended_weights, j1_max, normalised
from emtmpc.resources import resolve

log = logging.getLogger(__name__)


class OSQPSettings(_Frozen):
    eps_abs: float = 3e-3
    eps_rel: float = 3e-3
    max_iter: int = 120
    polishing: bool = False
    warm_starting: bool = True
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25
    verbose: bool = False


class MPCConfig(_Frozen):
    horizon: int = 20
    n_speed: int = 11
    n_torque: int = 15
    n_speed_cmd: int = 19
    n_torque_cmd: int = 21
    u_range_permille: float = 1.2
    n_segments: int = 8
    n_terminal_segments: int = 12
    cost_scale: float = 100.0
    shortfall_penalty_per_kw: float = 10.0
    slack_penalty: float = 100.0
    time_budget_ms: float = 50.0
    terminal: str = "causal"
    causal_file: str = ""
    blend_weights: bool = False
    fit_exclude_end_s: float = 300.0
    reg: float = 0.01
    reg_u: float = 1.0
    accept_max_iter: bool = True
    accept_prim_res: float = 1e-2
    accept_dual_res: float = 1.0
    slope_cap: float = 100.0
    fast_model: bool = True
    osqp: OSQPSettings = OSQPSettings()


def load_mpc_config(name_or_path: str | Path = "mpc", **overrides: Any) -> MPCConfig:
    cfg = load_model(MPCConfig, resolve("controllers", name_or_path))
    if overrides:
        cfg = MPCConfig.model_validate({**cfg.model_dump(), **overrides})
    if not 1 <= cfg.horizon <= 500:
        raise ConfigError(f"mpc horizon={cfg.horizon} outside 1..500")
    if cfg.terminal not in ("causal", "oracle", "none"):
        raise ConfigError(f"mpc terminal={cfg.terminal!r}; allowed: causal, oracle, none")
    return cfg


def _grid(model, n_speed, n_torque):
    w_e, _, t_e = decision_grid(model, n_speed, n_torque)
    return w_e, t_e


@dataclass
class MPCStats:
    solves: int = 0
    failures: dict = field(default_factory=dict)
    fallbacks: dict = field(default_factory=dict)
    refactorisations: int = 0
    accepted_max_iter: int = 0     # iteration-bounded solves used (primal residual in tolerance)
    iterations: list = field(default_factory=list)
    solve_ms: list = field(default_factory=list)     # OSQP update + solve
    build_ms: list = field(default_factory=list)     # linearisation: grid, hulls, terminal, vectors


class MPCController:
    """Receding-horizon QP controller (see module docstring)."""

    def __init__(self, ctx, cfg: MPCConfig, terminal, name: str = "mpc", fallback=None) -> None:
        from emtmpc.control.rule import RuleController, load_rule_config

        self.name = name
        self.cfg = cfg
        self.model = ctx.model
        self.obj = ctx.vehicle_cfg.objective
        self.soc0 = ctx.soc0
        self.j1max = j1_max(self.obj)
        self.terminal = terminal
        self.pattern_cfg = ctx.pattern_cfg
        self.ahp = ctx.ahp_weights
        self.wtable = np.stack([np.asarray(self.ahp[p], dtype=float) for p in ("low", "medium", "high")])
        self.fallback = fallback or RuleController(ctx.model, load_rule_config(), source="fallback-rule")
        H, M = cfg.horizon, cfg.n_segments
        ur = cfg.u_range_permille
        self.layout = QPLayout(H=H, M=M, MT=cfg.n_terminal_segments, b0=-ur, delta=2 * ur / M,
                               w_t=H * ur + 1.0, slack_lin=cfg.slack_penalty, reg=cfg.reg, reg_u=cfg.reg_u)
        self.breaks = self.layout.breakpoints()
        bat = self.model.battery
        self.z_min = 1000.0 * (bat.soc_min - self.soc0)
        self.z_max = 1000.0 * (bat.soc_max - self.soc0)
        self.w_env, self.t_env = _grid(self.model, cfg.n_speed, cfg.n_torque)
        self.w_cmd, self.t_cmd = _grid(self.model, cfg.n_speed_cmd, cfg.n_torque_cmd)
        self.fast_env = FastGrid(self.model, self.w_env, self.t_env)
        self.fast_cmd = FastGrid(self.model, self.w_cmd, self.t_cmd)
        self.qp = OSQPProblem(self.layout, cfg.osqp.model_dump())
        self.realtime = False    # the time budget acts only under a real-time clock (hil)
        self.stats = MPCStats()
        self._plan: np.ndarray | None = None
        self.force_failure: str | None = None    # test hook: "status" | "time" | "exception"
        self.capture: list | None = None         # benchmark hook: (c2, q, l, u, x, solved) per solve

    @property
    def realtime(self) -> bool:
        return self._realtime

    @realtime.setter
    def realtime(self, value: bool) -> None:
        """Set by the controller node: under a real-time clock OSQP's time limit and the
        ``time`` fallback apply; in simulation the iteration bound is the only bound."""
        self._realtime = bool(value)
        limit = self.cfg.time_budget_ms / 1e3 if self._realtime else 1e10   # 1e10: OSQP's "none"
        self.qp.settings["time_limit"] = limit
        if self.qp.solver is not None:
            self.qp.solver.update_settings(time_limit=limit)

    # ------------------------------------------------------------------ protocol
    def reset(self, soc0: float) -> None:
        self._plan = None
        self.stats = MPCStats()
        self.fallback.reset(soc0)

    def step(self, obs: Observation, preview: Preview) -> Command:
        try:
            return self._step(obs, preview)
        except Exception as exc:  # the MPC never raises inside the loop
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
            "solves": st.solves, "failures": dict(st.failures), "fallbacks": dict(st.fallbacks),
            "accepted_max_iter": st.accepted_max_iter, "refactorisations": st.refactorisations,
            "osqp_iterations_median": float(np.median(it)) if it.size else None,
            "osqp_iterations_p99": float(np.percentile(it, 99)) if it.size else None,
            "solve_ms_median": float(np.median(sm)) if sm.size else None,
            "solve_ms_p99": float(np.percentile(sm, 99)) if sm.size else None,
            "horizon": self.layout.H, "terminal": getattr(self.terminal, "name", "?"),
        }

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def _count(d: dict, key: str) -> None:
        d[key] = d.get(key, 0) + 1

    def _weights(self, preview: Preview) -> np.ndarray:
        H = self.layout.H
        if self.cfg.blend_weights and self.pattern_cfg.blend_width_kmh > 0:
            return blended_weights(preview.v[:H] * 3.6, self.ahp, self.pattern_cfg.low_max_kmh,
                                   self.pattern_cfg.medium_max_kmh, self.pattern_cfg.blend_width_kmh)
        return self.wtable[np.asarray(preview.pattern[:H], dtype=int)]

    def stage_costs(self, preview: Preview, soc: float, w_e, t_e, rows: int, fast=None):
        """SOC increment [per mille], stage cost (V of eq 16 without the SOC-only gamma2 term,
        plus the shortfall penalty, times dt) and feasibility on a decision grid.

        With ``cfg.fast_model`` and a compiled :class:`~emtmpc.model.fast.FastGrid` the grid is
        evaluated by the compiled model and :func:`stage_cost_grid`; otherwise by
        :meth:`EMTModel.evaluate` and :mod:`emtmpc.objectives` (the reference; tests check
        both give the same numbers).
        """
        m, dt = self.model, preview.dt
        w = self._weights(preview)[:rows]
        if fast is not None and self.cfg.fast_model:
            op = fast(preview.v[:rows], preview.force[:rows], preview.p_c[:rows], soc, dt)
            return stage_cost_grid(op.dsoc, op.fuel_rate, op.p_emax, op.p_amax, op.p_bmax,
                                   float(op.p_smax), op.shortfall, op.mask,
                                   np.ascontiguousarray(preview.v[:rows]),
                                   np.ascontiguousarray(preview.force[:rows]),
                                   np.ascontiguousarray(preview.p_c[:rows]),
                                   np.ascontiguousarray(w), dt, self.obj.gamma1_g, self.j1max,
                                   self.cfg.shortfall_penalty_per_kw / 1e3, SOC_WINDOW) + (w,)
        v = preview.v[:rows, None]
        f = preview.force[:rows, None]
        pc = preview.p_c[:rows, None]
        op = m.evaluate(v, f, pc, soc, w_e[None, :], t_e[None, :], dt)
        jn = normalised(op.fuel_rate, op.dsoc, self.soc0, op.p_emax, op.p_smax, op.p_d_demand,
                        op.p_amax, op.p_bmax, pc, self.obj, self.soc0, dt)  # soc0: no gamma2
        cost = dt * (np.einsum("hdk,hk->hd", jn, w)
                     + self.cfg.shortfall_penalty_per_kw * op.shortfall / 1e3)
        feas = (op.mask & ~SOC_WINDOW) == 0
        # Decisions that leave traction undelivered enter the hull only in steps where every
        # decision does (their penalty slopes would otherwise dominate the QP's conditioning).
        full = feas & (op.shortfall <= 0.0)
        feas = np.where(np.any(full, axis=1, keepdims=True), full, feas)
        return 1000.0 * op.dsoc, cost, feas, w

    def _terminal_slopes(self, k: int, soc: float, pattern_end: int) -> np.ndarray:
        L = self.layout
        zrel = -L.w_t + L.delta_t * np.arange(L.MT + 1)
        socs = soc + zrel / 1000.0
        vals = self.terminal.values(k, L.H, pattern_end, socs)
        return convex_slopes(zrel, np.ascontiguousarray(vals, dtype=float))

    def build_qp(self, k: int, soc: float, preview: Preview):
        """The QP's data for step ``k`` at SOC ``soc``: (P's gamma2 weights c2, q, l, u, and the
        unscaled stage-cost slopes)."""
        L, cfg = self.layout, self.cfg
        dsoc, cost, feas, w = self.stage_costs(preview, soc, self.w_env, self.t_env, L.H, self.fast_env)
        slopes, u_lo, u_hi, _ = envelopes(dsoc, cost, feas, self.breaks, 1e-6, cfg.slope_cap)
        t_slopes = self._terminal_slopes(k, soc, int(preview.pattern[min(L.H, preview.horizon) - 1]))
        z_now = 1000.0 * (soc - self.soc0)
        c2 = preview.dt * w[:, 0] * self.obj.gamma2_g / self.j1max / 1e6
        s = cfg.cost_scale
        q, lo, hi = vectors(L, s * slopes, u_lo, u_hi, z_now, self.z_min, self.z_max, s * t_slopes)
        return s * c2, q, lo, hi, slopes

    def _solve(self, obs: Observation, preview: Preview):
        t0 = time.perf_counter()
        c2, q, lo, hi, _ = self.build_qp(obs.k, float(obs.soc), preview)
        t1 = time.perf_counter()
        refac0 = self.qp.refactorisations
        res = self.qp.solve(c2, q, lo, hi)
        solve_ms = (time.perf_counter() - t1) * 1e3
        self.stats.build_ms.append((t1 - t0) * 1e3)
        self.stats.refactorisations += self.qp.refactorisations - refac0
        if self.capture is not None:
            import osqp

            self.capture.append((c2, q, lo, hi, None if res.x is None else np.array(res.x),
                                 res.info.status_val == osqp.SolverStatus.OSQP_SOLVED))
        return res, solve_ms

    def _ok(self, res, solve_ms: float) -> str | None:
        import osqp

        if self.force_failure in ("status", "time"):
            return self.force_failure
        st = res.info.status_val
        cfg = self.cfg
        if st == osqp.SolverStatus.OSQP_SOLVED:
            pass
        elif st == osqp.SolverStatus.OSQP_SOLVED_INACCURATE:
            if not (res.info.prim_res < cfg.accept_prim_res and res.info.dual_res < cfg.accept_dual_res):
                return "inaccurate"
        elif st == osqp.SolverStatus.OSQP_MAX_ITER_REACHED and cfg.accept_max_iter:
            # iteration-bounded ADMM (the real-time bound): the iterate is used when its plan is
            # primal feasible to tolerance; its optimality is then only approximate (counted)
            if not res.info.prim_res < cfg.accept_prim_res:
                return str(res.info.status)
            self.stats.accepted_max_iter += 1
        else:
            return str(res.info.status)
        if self.realtime and solve_ms > self.cfg.time_budget_ms:
            return "time"
        if res.x is None or not np.all(np.isfinite(res.x)):
            return "nan"
        return None

    def command_for(self, preview: Preview, soc: float, u0: float, source: str) -> Command:
        dsoc, cost, feas, _ = self.stage_costs(preview, soc, self.w_cmd, self.t_cmd, 1, self.fast_cmd)
        d = int(nearest_vertex_decision(dsoc[0], cost[0], feas[0], float(u0)))
        return Command(w_e=float(self.w_cmd[d]), t_e=float(self.t_cmd[d]), source=source)

    def _pad(self, preview: Preview) -> Preview:
        H = self.layout.H
        if preview.horizon >= H:
            return preview
        idx = np.minimum(np.arange(H), preview.horizon - 1)
        return Preview(v=preview.v[idx], a=preview.a[idx], force=preview.force[idx],
                       p_d=preview.p_d[idx], p_c=preview.p_c[idx], pattern=preview.pattern[idx],
                       dt=preview.dt, source=preview.source)

    def _step(self, obs: Observation, preview: Preview) -> Command:
        preview = self._pad(preview)
        if self.force_failure == "exception":
            raise RuntimeError("forced failure (test hook)")
        res, solve_ms = self._solve(obs, preview)
        self.stats.solves += 1
        self.stats.solve_ms.append(solve_ms)
        self.stats.iterations.append(int(res.info.iter))
        bad = self._ok(res, solve_ms)
        L = self.layout
        if bad is None:
            plan = np.array(res.x[L.iu:L.iu + L.H])
            self._plan = plan
            self.qp.warm_start(*shift_solution(L, res.x, res.y))
            return self.command_for(preview, obs.soc, float(plan[0]), "qp")
        self._count(self.stats.failures, bad)
        log.info("MPC step %d: solve failed (%s)", obs.k, bad)
        self.qp.reset_state()
        if self._plan is not None and self._plan.size > 1:
            self._plan = self._plan[1:]
            self._count(self.stats.fallbacks, "fallback-shift")
            return self.command_for(preview, obs.soc, float(self._plan[0]), "fallback-shift")
        self._plan = None
        self._count(self.stats.fallbacks, "fallback-rule")
        return self.fallback.step(obs, preview)


def shift_solution(L: QPLayout, x: np.ndarray, y: np.ndarray):
    """Primal/dual warm start for the next step: every per-step block moved one step earlier
    (the last step repeated); the terminal block kept."""
    xs = np.array(x, copy=True)
    for start, width in ((L.iu, 1), (L.i_s, L.M), (L.iz, 1), (L.ilo, 1), (L.ihi, 1)):
        blk = xs[start:start + L.H * width].reshape(L.H, width)
        blk[:-1] = blk[1:].copy()
    ys = np.array(y, copy=True)
    H = L.H
    row = 0
    for width in (1, 1, 1, 1):          # E1, dynamics, soft lo, soft hi rows
        blk = ys[row:row + H]
        blk[:-1] = blk[1:].copy()
        row += H
    return xs, ys


# ---------------------------------------------------------------------- factories
def _config(options: dict) -> MPCConfig:
    return options.get("config") or load_mpc_config(**options.get("overrides", {}))


def make_causal_mpc(setup, options: dict | None = None) -> MPCController:
    """The causal MPC: the terminal cost of ``cfg.terminal`` (``causal``: the stationary
    cost-to-go trained on the shipped cycles other than the one under test, or loaded from
    ``options["causal_file"]`` / ``cfg.causal_file``; ``none``; ``oracle``: V* of the same cycle,
    which needs the setup's oracle input)."""
    from emtmpc.control.costtogo import CausalTerminal, OracleTerminal, ZeroTerminal, causal_terminal_for

    options = dict(options or {})
    cfg = _config(options)
    terminal = options.get("terminal")
    causal_file = options.get("causal_file") or cfg.causal_file
    if terminal is None:
        if cfg.terminal == "causal" and causal_file:
            terminal = CausalTerminal.load(causal_file)
            if setup.cycle_name in terminal.meta.get("trained_on", []):
                log.warning("causal cost-to-go %s was trained on %s, the cycle under test: the "
                            "result is not causal", causal_file, setup.cycle_name)
        elif cfg.terminal == "causal":
            terminal = causal_terminal_for(setup, exclude_cycle=setup.cycle_name,
                                           fit_exclude_end_s=cfg.fit_exclude_end_s)
        elif cfg.terminal == "none":
            terminal = ZeroTerminal()
        else:
            from dp_offline import run

            terminal = OracleTerminal(run(setup.require_oracle("mpc with terminal = oracle")))
    return MPCController(setup, cfg, terminal, name=options.get("name", "mpc"),
                         fallback=options.get("fallback"))


def make_oracle_mpc(setup, options: dict | None = None) -> MPCController:
    """The oracle MPC: V* of the same cycle as terminal cost (the setup's oracle input)."""
    from dp_offline import run
    from emtmpc.control.costtogo import OracleTerminal

    options = dict(options or {})
    cfg = _config(options)
    sol = options.get("solution") or run(setup.require_oracle("mpc-oracle"))
    return MPCController(setup, cfg, OracleTerminal(sol), name=options.get("name", "mpc-oracle"),
                         fallback=options.get("fallback"))
