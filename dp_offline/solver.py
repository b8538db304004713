"""Backward Bellman recursion (paper eq 18), forward rollout, and the DP policy.

State: SOC on a uniform grid over the SOC window (default 1001 points). Decisions: the model's
two free decisions (docs/model.md) on a grid — engine speed ``n_speed`` points from idle to
maximum, engine torque as ``n_torque`` fractions 0..1 of the full-load torque at that speed (so
every grid decision lies on or inside the external characteristic); machine A's torque and
machine B's torque follow from the planetary and the output-torque balance. Stage cost: the
comprehensive V of eq (16) with that stage's pattern weights (mode ``multi``, the paper) or
fuel alone (mode ``fuel``, the standard charge-sustaining benchmark: ``dt * fuel / J1max``, i.e.
J1bar without the gamma1 SOC price and the gamma2 SOC-holding term, so the final-SOC window is
the only thing that sustains charge; V* is then in grams / J1max, see :data:`DPProblem.j1max`).
Cost-to-go interpolated linearly between grid points.

Infeasibility is explicit and finite: a decision that violates a component limit is removed for
that stage; a decision whose battery discharge would exceed P_Smax(SOC) is evaluated at P_Smax
with the excess penalised; traction the powertrain cannot deliver (shortfall) is penalised per
kW; a state from which nothing is feasible costs ``BIG`` (ETH DPM's ``MyInf``); the final-SOC
window is a steep finite penalty outside ``soc0 + final_offset ± final_window`` so
interpolation stays smooth. Braking energy the battery may not take (charge limit, or SOC at
``soc_max`` at the end of the stage) goes to the friction brake, as in the model. No nan or inf
reaches a result.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError

from dp_offline.kernel import BIG, BatteryWindow, SocStates, StageTerms, ValueGrid, stage_min
from emtmpc.config import _Frozen, format_validation
from emtmpc.errors import ConfigError
from emtmpc.model.emt import BATT_DISCHARGE, SOC_WINDOW, EMTModel, decision_grid
from emtmpc.objectives import j1_max

if TYPE_CHECKING:
    from emtmpc.config import Objective
    from emtmpc.cycles import Stages
    from emtmpc.progress import Update

log = logging.getLogger(__name__)

MODES = ("multi", "fuel")
#: the kernel's regeneration limit aims at soc_max less this: its float32 SOC (ulp 6e-8 near 0.8)
#: must not round a capped decision out of the window
SOC_REGEN_MARGIN = 2e-7


class DPSettings(_Frozen):
    """Grids, final-SOC window, mode and penalties of the DP (validated, frozen, hashable)."""

    soc_points: Annotated[int, Field(ge=11, le=20001)] = 1001
    n_speed: Annotated[int, Field(ge=2, le=400)] = 19
    n_torque: Annotated[int, Field(ge=2, le=400)] = 21
    final_window: Annotated[float, Field(gt=0, lt=0.25)] = 0.01
    #: centre of the final-SOC window relative to SOC_0 (0: charge sustaining; the accounting
    #: tests move it to measure the fuel value of charge independently)
    final_offset: Annotated[float, Field(gt=-0.25, lt=0.25)] = 0.0
    mode: Literal["multi", "fuel"] = "multi"
    #: V-units per kW not delivered (dominates any V)
    shortfall_penalty_per_kw: Annotated[float, Field(gt=0, le=1e6)] = 10.0
    #: V-units per unit SOC outside the final window
    terminal_penalty_per_soc: Annotated[float, Field(gt=0, le=1e9)] = 1.0e4

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise ConfigError(format_validation("DP settings", exc, data, DPSettings)) from None


@dataclass
class DPProblem:
    """Everything the recursion needs, precomputed once per cycle (SI units)."""

    settings: DPSettings
    model: EMTModel
    stages: Stages
    weights: np.ndarray          # (N, 3) per-stage weights actually used
    w_e: np.ndarray              # (D,) decision engine speed
    u: np.ndarray                # (D,) decision torque fraction
    t_e: np.ndarray              # (D,)
    p_s: np.ndarray              # (N, D) battery power before the discharge limit
    p_floor: np.ndarray          # (N, D) battery power with B's regeneration shed to the brake
    fuel: np.ndarray             # (N, D) g/s
    pemax: np.ndarray            # (N, D)
    pab: np.ndarray              # (N, D) P_Amax + P_Bmax
    shortfall: np.ndarray        # (N, D) W
    feasible: np.ndarray         # (N, D) bool, SOC-independent feasibility
    soc_grid: np.ndarray
    v_oc: np.ndarray
    r_b: np.ndarray
    p_smax: np.ndarray
    j1max: float                 # V-units per g/s of fuel (mode fuel: V* x j1max = grams)
    soc0: float
    gamma1: float
    gamma2: float

    @property
    def n(self) -> int:
        return int(self.p_s.shape[0])

    def stage_args(self, k: int) -> tuple[np.ndarray, StageTerms]:
        """Compressed per-stage arrays for the kernel (feasible decisions only), cached: the
        decision indices and the stage's :class:`~dp_offline.kernel.StageTerms`."""
        cache = self.__dict__.setdefault("_args_cache", {})
        if k not in cache:
            cache[k] = self._stage_args(k)
        return cache[k]

    def _stage_args(self, k: int) -> tuple[np.ndarray, StageTerms]:
        st, s, a = self.stages, self.settings, self.weights[k]
        dt = float(st.dt)                      # Stages.dt: one step for the whole cycle
        idx = np.flatnonzero(self.feasible[k])
        if idx.size == 0:                      # nothing feasible at all: keep every decision
            idx = np.arange(self.p_s.shape[1])
        c0 = dt * (a[0] * self.fuel[k, idx] / self.j1max - a[1] - a[2]
                   + s.shortfall_penalty_per_kw * self.shortfall[k, idx] / 1e3)
        c0 = c0 + np.where(self.feasible[k, idx], 0.0, BIG)
        soc_terms = 0.0 if s.mode == "fuel" else 1.0     # mode fuel: no gamma1, no gamma2 term
        return idx, StageTerms(
            p_s=np.ascontiguousarray(self.p_s[k, idx]),
            p_floor=np.ascontiguousarray(self.p_floor[k, idx]), c0=np.ascontiguousarray(c0),
            pemax=np.ascontiguousarray(self.pemax[k, idx]), pab=np.ascontiguousarray(self.pab[k, idx]),
            a2pd=float(dt * a[1] * st.p_d[k]), a3pc=float(dt * a[2] * st.p_c[k]),
            fuel_coef_dsoc=float(soc_terms * a[0] * self.gamma1 / self.j1max),
            gamma2_coef=float(soc_terms * dt * a[0] * self.gamma2 / self.j1max),
            p_discharge_pen=float(dt * s.shortfall_penalty_per_kw / 1e3), dt=dt)

    def battery_window(self) -> BatteryWindow:
        """The kernel's battery bundle (the same for every stage)."""
        bat = self.model.battery
        return BatteryWindow(soc_lo=float(bat.soc_min), soc_hi=float(bat.soc_max),
                             soc0=float(self.soc0), cap_as=float(bat.capacity_as),
                             p_ch_max=float(bat.p_ch_max),
                             soc_regen=float(bat.soc_max) - SOC_REGEN_MARGIN)

    def value_grid(self) -> ValueGrid:
        """The uniform SOC grid of the cost-to-go, as the kernel takes it."""
        g = self.soc_grid
        return ValueGrid(lo=float(g[0]), step=float(g[1] - g[0]), n=int(g.size))


def build_problem(model: EMTModel, stages: Stages, weights: np.ndarray, objective_cfg: Objective,
                  settings: DPSettings = DPSettings()) -> DPProblem:
    """Precompute the SOC-independent part of every (stage, decision) pair."""
    n = stages.n
    weights = np.asarray(weights, dtype=float)
    if settings.mode == "fuel":
        weights = np.tile([1.0, 0.0, 0.0], (n, 1))
    if weights.shape != (n, 3):
        raise ValueError(f"weights must have shape ({n}, 3), got {weights.shape}")
    w_e, u, t_e = decision_grid(model, settings.n_speed, settings.n_torque)
    bat = model.battery
    op = model.evaluate(stages.v[:, None], stages.force[:, None], stages.p_c[:, None], bat.soc0,
                        w_e[None, :], t_e[None, :], dt=float(np.mean(stages.dt)), limit_discharge=False)
    feasible = (op.mask & ~(BATT_DISCHARGE | SOC_WINDOW)) == 0
    # braking with machine B regenerating: its recovery can be shed to the friction brake down to
    # zero torque, where the battery gets -(P_c + P_l + P_A,el + P_B,el(w_B, 0)) (docs/model.md §6)
    shed = (np.asarray(stages.force, dtype=float)[:, None] < 0) & (op.t_b < 0)
    p_floor = np.where(shed, -(op.p_c + op.p_l + op.p_a_el + model.machine_b.loss(op.w_b, 0.0)), op.p_s)
    soc_grid = np.linspace(bat.soc_min, bat.soc_max, settings.soc_points)
    prob = DPProblem(settings=settings, model=model, stages=stages, weights=weights, w_e=w_e, u=u,
                     t_e=t_e, p_s=op.p_s, p_floor=p_floor, fuel=op.fuel_rate, pemax=op.p_emax,
                     pab=op.p_amax + op.p_bmax,
                     shortfall=op.shortfall, feasible=feasible, soc_grid=soc_grid,
                     v_oc=bat.v_oc(soc_grid), r_b=bat.r(soc_grid), p_smax=bat.p_dis_max(soc_grid),
                     j1max=j1_max(objective_cfg), soc0=bat.soc0, gamma1=objective_cfg.gamma1_g,
                     gamma2=objective_cfg.gamma2_g)
    return prob


@dataclass
class DPSolution:
    problem: DPProblem
    value: np.ndarray            # (N+1, S) cost-to-go V*(k, SOC) on the grid
    policy: np.ndarray           # (N, S) decision index (into the full decision grid)
    solve_time_s: float
    pairs_evaluated: int          # (state, feasible decision) pairs the recursion minimised over
    meta: dict = field(default_factory=dict)
    evaluations: int = 0          # of those, the pairs the branch and bound evaluated

    def terminal_value(self) -> np.ndarray:
        return self.value[-1]

    def decide(self, k: int, soc: float) -> tuple[int, float]:
        """Optimal decision index and its expected cost at an arbitrary (off-grid) SOC."""
        p = self.problem
        idx, terms = p.stage_args(k)
        bat = p.model.battery
        socs = np.array([soc], dtype=float)
        states = SocStates(socs, bat.v_oc(socs), bat.r(socs), bat.p_dis_max(socs))
        best, arg, _ = stage_min(states, self.value[k + 1], p.value_grid(), terms,
                                 p.battery_window())
        if arg[0] < 0:
            # Nothing keeps SOC in the window: choose the decision whose SOC lands nearest to it.
            return self._nearest_window(k, soc), float(best[0])
        return int(idx[arg[0]]), float(best[0])

    def _nearest_window(self, k: int, soc: float) -> int:
        p = self.problem
        bat = p.model.battery
        dt = float(np.mean(p.stages.dt))
        regen = float(p.model.regen_limit(soc, dt))
        ps = np.where(p.p_s[k] > regen, np.maximum(regen, p.p_floor[k]), p.p_s[k])
        ds = bat.dsoc(np.maximum(ps, -bat.p_dis_max(soc)), soc, dt)
        s1 = soc + np.nan_to_num(ds, nan=-1.0)
        dist = np.maximum(bat.soc_min - s1, 0) + np.maximum(s1 - bat.soc_max, 0)
        dist = dist + np.where(p.feasible[k], 0.0, 1.0)
        return int(np.argmin(dist))

    def decision(self, k: int, soc: float) -> tuple[float, float]:
        d, _ = self.decide(k, soc)
        return float(self.problem.w_e[d]), float(self.problem.t_e[d])


def terminal_cost(problem: DPProblem) -> np.ndarray:
    s = problem.settings
    dev = np.abs(problem.soc_grid - (problem.soc0 + s.final_offset)) - s.final_window
    return s.terminal_penalty_per_soc * np.maximum(dev, 0.0)


def solve(problem: DPProblem, progress: Update | None = None) -> DPSolution:
    """Backward recursion over all stages. ``progress(k_done, n)`` is called now and then."""
    n = problem.n
    g = problem.soc_grid
    S = g.size
    value = np.empty((n + 1, S))
    policy = np.empty((n, S), dtype=np.int32)
    value[n] = terminal_cost(problem)
    states = SocStates(g, problem.v_oc, problem.r_b, problem.p_smax)
    grid = problem.value_grid()
    battery = problem.battery_window()
    pairs = 0
    evals = 0
    t0 = time.perf_counter()
    for k in range(n - 1, -1, -1):
        idx, terms = problem.stage_args(k)
        best, arg, nev = stage_min(states, value[k + 1], grid, terms, battery)
        value[k] = best
        policy[k] = np.where(arg >= 0, idx[np.maximum(arg, 0)], -1)
        pairs += S * idx.size
        evals += int(nev)
        if progress is not None and (k % 50 == 0):
            progress(n - k, n)
    dt = time.perf_counter() - t0
    log.info("DP: %d stages x %d SOC x %d decisions in %.2f s", n, S, problem.p_s.shape[1], dt)
    return DPSolution(problem=problem, value=value, policy=policy, solve_time_s=dt, pairs_evaluated=pairs,
                      evaluations=evals)
