"""The causal terminal cost with an adaptive price of charge (docs/mpc.md, "The priced terminal").

The stationary cost-to-go Phi_p(SOC) fitted from the training DPs (:class:`CausalTerminal`)
has the right *shape* — how the value of charge changes over the SOC a horizon reaches, per
driving pattern — but its *level*, the price of charge at the present SOC, is the training
cycles' median: on a cycle that needs more or less charge than they did it does not hold
SOC_0 (docs/mpc.md measures hwfet ending 0.08 low). :class:`PricedTerminal` keeps the shape and
replaces the level by A-ECMS's adaptive equivalence factor:

    T(SOC) = Phi_p(x) - Phi_p'(x_now) (SOC - SOC_now) - s(t) C V_oc(SOC_now) / (Q_lhv J1max) (SOC - SOC_now)

with ``x = SOC + (SOC_0,train - SOC_0)`` (the shape is taken relative to the run's own
initial SOC: the training DPs all start and end at the vehicle's nominal SOC_0) and

    s(t) = clip(s0 + kp (SOC_0 - SOC) + ki integral (SOC_0 - SOC) dt, s_min, s_max),

A-ECMS's PI law, advanced once per control step by the very code of
:meth:`emtmpc.control.ecms.ECMSController.equivalence_factor` (anti-windup included). The
marginal value of charge at the present SOC is then exactly A-ECMS's: with ``shape=None`` and a
horizon of one step, on A-ECMS's decision grid, the MPC's exact command
(:meth:`emtmpc.control.mpc.chainqp.ChainQP.choose`) minimises fuel + s P_ech / Q_lhv, i.e. it
*is* A-ECMS (``tests/test_price.py`` checks it stage for stage). A longer horizon adds the
preview's stage costs and the shape's curvature.

``s0, kp, ki`` are A-ECMS's own tuned parameters, the setup's ``ecms-tuning`` calibration
artifact (:mod:`emtmpc.calibration.ecms`, on the training cycles, never the cycle under test):
the same tuner, search, training set and cache as A-ECMS's; the MPC factory
(:func:`~emtmpc.control.mpc.controller.make_causal_mpc`) builds the terminal from it and the
``causal-costtogo`` artifact (the shape). (``level="shape"`` — the shape's own level plus a PI
tuned with the MPC — is the measured alternative, ``benchmarks/mpc_price_search.py``.)

Two laws replace the PI law's s(t) (``price_law`` in the MPC config): the time-to-go law
(:class:`TimeToGoParams`) and the shipped charge-balance law (:class:`BalanceParams`), whose
base price is the constant price that balances charge over the run's past stages plus its
expected future, and whose SOC feedback acts only on what that constant price does not explain.
Each has its A-ECMS twin (:class:`TimeToGoECMS`, :class:`BalanceECMS`), the MPC at H = 1 without
the shape, which is what :mod:`emtmpc.calibration.price` tunes it with.

``shape_soc`` (the MPC config's ``price_shape_soc``) keeps the rest of the shape's level too:
the law's s(t) is then the price at SOC_0, and the price at the present SOC adds the shape's own
rise from SOC_0 to it at the horizon end's pattern p,

    s_applied = clip(s(t) + Phi_p'(x_now) / k(SOC_now) - Phi_p'(x_0) / k(SOC_0), s_min, s_max),

k(SOC) = -C V_oc(SOC) / (Q_lhv J1max) the price's slope per unit factor: the training DPs' own
knowledge that charge is worth more near the SOC window's floor and less near its ceiling
(docs/mpc.md, "The shape's own rise of the price"). Without a shape there is none (A-ECMS's
special case is unchanged).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit

from emtmpc.control.ecms import ECMSConfig, ECMSController, ECMSParams, load_ecms_config
from emtmpc.control.mpc.envelope_batch import sort_by_x
from emtmpc.model.emt import EMTModel

if TYPE_CHECKING:
    from emtmpc.control.mpc.terminal import CausalTerminal

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TimeToGoParams:
    """The time-to-go price law (docs/mpc.md, "A price that sustains charge by itself"):

        s(t) = clip(s0 + min(gain / max(tau, tau_min), gain_cap) (SOC_0 - SOC), s_min, s_max)

    with tau the time left in the run. The correction is the price change that would bring SOC
    back to SOC_0 exactly at the end if spread evenly over the time left, ``gain = 1 / r`` with r
    the SOC rate per unit of price; ``tau_min`` bounds the gain near the end, ``gain_cap`` (a P
    gain per unit SOC, A-ECMS's kp scale) bounds it wherever the time left is short: with the
    cap, the law is A-ECMS's P law once tau < gain / gain_cap, and weaker before.
    ``tau_default_s`` stands in for tau when the run's length is unknown (a plain P law,
    min(gain / tau_default, gain_cap))."""

    s0: float                 # [-] the base equivalence factor
    gain: float               # [s per unit SOC per unit s]: 1 / r
    tau_min_s: float          # [s]
    tau_default_s: float = 1500.0
    gain_cap: float = math.inf   # [per unit SOC]: the largest P gain the law reaches

    @classmethod
    def from_data(cls, data: Mapping[str, Any]) -> TimeToGoParams:
        """The law of a ``price-tuning`` artifact's data (its ``gain_cap`` in stored form)."""
        return cls(float(data["s0"]), float(data["gain"]), float(data["tau_min_s"]),
                   float(data["tau_default_s"]), cap_of(data.get("gain_cap")))


def cap_of(stored: float | None) -> float:
    """A gain cap from its stored form: JSON has no infinity, so no cap is stored as None."""
    return math.inf if stored is None else float(stored)


def stored_cap(cap: float) -> float | None:
    """A gain cap in its stored form (None: no cap; :func:`cap_of` reads it back)."""
    return None if math.isinf(cap) else float(cap)


def cap_grid(caps: Sequence[float]) -> list[float]:
    """The gain caps a tuning searches: ``caps``, or no cap where none are given."""
    return [float(c) for c in caps] or [math.inf]


def time_to_go_s(k: int, n_stages: int | None, dt: float, tau_default_s: float) -> float:
    """The time left [s] at step ``k`` (0-based) of a run of ``n_stages`` stages, this step
    included; ``tau_default_s`` when the length is unknown."""
    if n_stages is None:
        return float(tau_default_s)
    return max(float(n_stages - k), 1.0) * float(dt)


def time_to_go_factor(p: TimeToGoParams, error: float, tau_s: float, s_min: float, s_max: float) -> float:
    """s of the time-to-go law for the SOC error ``error = SOC_0 - SOC`` and time left ``tau_s``."""
    s = p.s0 + min(p.gain / max(tau_s, p.tau_min_s), p.gain_cap) * error
    return min(max(s, s_min), s_max)


class TimeToGoECMS(ECMSController):
    """A-ECMS's minimisation with the time-to-go price law instead of the PI law: the MPC with
    the time-to-go priced terminal at H = 1 (no shape), and what the law is tuned with
    (:mod:`emtmpc.calibration.price`, A-ECMS's tuner and criterion). The run's length comes from
    :meth:`set_run_length` (the controller node's ``n_stages``) or ``n_stages``."""

    name = "ecms-ttg"

    def __init__(self, model: EMTModel, cfg: ECMSConfig, law: TimeToGoParams,
                 n_stages: int | None = None) -> None:
        self.law = law
        self.n_stages = n_stages
        self._k = 0
        super().__init__(model, cfg, ECMSParams(law.s0, 0.0, 0.0), source="ecms")

    def set_run_length(self, n_stages: int | None) -> None:
        self.n_stages = None if n_stages is None else int(n_stages)

    def reset(self, soc0: float) -> None:
        super().reset(soc0)
        self.s = self.law.s0
        self._k = 0

    def equivalence_factor(self, soc: float, dt: float) -> float:
        tau = time_to_go_s(self._k, self.n_stages, dt, self.law.tau_default_s)
        self._k += 1
        self.s = time_to_go_factor(self.law, self.soc_ref - soc, tau, self.cfg.s_min, self.cfg.s_max)
        return self.s


# ---------------------------------------------------------------------- the charge-balance law
#: the price grid's step of the charge-balance law: A-ECMS's fine s0 step (0.02), on [s_min, s_max]
PRICE_STEP = 0.02


def price_grid(lo: float, hi: float, step: float = PRICE_STEP) -> np.ndarray:
    """The prices the charge-balance law evaluates, lo..hi by ``step`` (rounded: 2.42, not
    2.4200000000000004)."""
    n = round((hi - lo) / step) + 1
    return np.round(lo + step * np.arange(n), 9)


@njit(cache=True, error_model="numpy")
def _curve(x: np.ndarray, cost: np.ndarray, k: float, prices: np.ndarray, out: np.ndarray,
           scale: float, add: bool) -> None:
    # argmin_j cost_j - p k x_j for every p of ``prices`` (increasing, k > 0): the lower convex
    # hull of (x, cost) walked from the lowest x, a vertex further each time its slope < p k;
    # out[i] = x there (add: out[i] += x scale)
    n = x.size
    if n == 0:
        if not add:
            out[:] = 0.0
        return
    # by increasing x; ties in any order: the cheaper point is kept, and a vertex the dearer of
    # two tied points pops the cheaper pops too (the chord test is monotone in the cost)
    order = np.empty(n, dtype=np.int64)
    sort_by_x(x, n, order, np.empty(n + 1, dtype=np.int64))
    hx = np.empty(n)
    hc = np.empty(n)
    m = 0
    for t in range(n):
        xi = x[order[t]]
        ci = cost[order[t]]
        if m > 0 and xi == hx[m - 1]:
            if ci >= hc[m - 1]:
                continue
            m -= 1                 # the same increment, cheaper: it replaces the vertex
        while m >= 2 and ((hc[m - 1] - hc[m - 2]) * (xi - hx[m - 1])
                          >= (ci - hc[m - 1]) * (hx[m - 1] - hx[m - 2])):
            m -= 1                 # the last vertex is not below the chord: not on the hull
        hx[m] = xi
        hc[m] = ci
        m += 1
    h = 0
    for i in range(prices.size):
        pk = prices[i] * k
        while h + 1 < m and hc[h + 1] - hc[h] < pk * (hx[h + 1] - hx[h]):
            h += 1
        if add:
            out[i] += hx[h] * scale
        else:
            out[i] = hx[h]


@njit(cache=True, error_model="numpy")
def _balance_root(d: np.ndarray, r: np.ndarray, p: np.ndarray, tau: float, prior: float, elapsed: float) -> float:
    # the root of g = w_d d + w_r r (increasing), linear between grid prices; the grid's end where
    # it has none (ChargeBalance.balance_price). prior = inf: w_d = 1, w_r = tau, exactly
    n = d.size
    w_d = 1.0
    w_r = tau
    if prior < np.inf:
        w_d = 1.0 + tau / (prior + elapsed)
        w_r = tau * prior / (prior + elapsed)
    g_prev = w_d * d[0] + w_r * r[0]
    if g_prev >= 0.0:
        return p[0]
    if w_d * d[n - 1] + w_r * r[n - 1] <= 0.0:
        return p[n - 1]
    for i in range(1, n):
        g = w_d * d[i] + w_r * r[i]
        if g > 0.0:
            return p[i - 1] + (p[i] - p[i - 1]) * (-g_prev) / (g - g_prev)
        g_prev = g
    return p[n - 1]


@njit(cache=True, error_model="numpy")
def _balance_factor(d: np.ndarray, r: np.ndarray, p: np.ndarray, tau: float, prior: float, elapsed: float,
                    soc_ref: float, soc: float, offset: float, gain: float, tau_min: float, cap: float,
                    s_min: float, s_max: float) -> tuple[float, float]:
    # (lambda, s(t)) of ChargeBalance.factor: the root, the residual at lambda, the clipped factor
    lam = _balance_root(d, r, p, tau, prior, elapsed)
    resid = soc_ref + np.interp(lam, p, d) - soc
    s = lam + offset + min(gain / max(tau, tau_min), cap) * resid
    return lam, min(max(s, s_min), s_max)


@njit(cache=True, error_model="numpy")
def _shaped_values(socs: np.ndarray, slope: float, soc_now: float, shift: float, grid: np.ndarray,
                   phi: np.ndarray, mid: np.ndarray, dphi: np.ndarray) -> np.ndarray:
    # PricedTerminal.values with a shape: the price's line plus the shape's curvature around SOC_now
    # (the shape's values at socs + shift, less its own slope at SOC_now + shift times the offset)
    s_shape = np.interp(soc_now + shift, mid, dphi)
    out = np.empty(socs.size)
    for i in range(socs.size):
        rel = socs[i] - soc_now
        out[i] = slope * rel + np.interp(socs[i] + shift, grid, phi) - s_shape * rel
    return out


def price_curve(x: np.ndarray, cost: np.ndarray, k: float, prices: np.ndarray) -> np.ndarray:
    """For every price p (increasing), the ``x`` of the point minimising ``cost - p k x`` (k > 0):
    a stage's SOC increment as a function of the price of charge, where ``cost`` is the
    decisions' cost without the price and ``p k x`` the price's credit for the charge ``x``. On
    an exact tie, the lower x. Empty ``x``: zeros."""
    out = np.empty(prices.size)
    _curve(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(cost, dtype=float), float(k),
           np.ascontiguousarray(prices, dtype=float), out, 1.0, False)
    return out


@dataclass(frozen=True)
class BalanceParams:
    """The charge-balance price law (docs/mpc.md, "The charge-balance price"):

        lambda(t) = the price p at which D_past(p) + tau r_hat(p) = 0,
        r_hat(p) = (T0 r(p) + D_past(p)) / (T0 + t)
        s(t) = clip(lambda + offset + min(gain / max(tau, tau_min), gain_cap) * residual, s_min, s_max)
        residual = SOC_0 + D_past(lambda) - SOC

    D_past(p): the SOC change the stages driven so far would have had at the constant price p
    (each stage's decision grid minimised at p, exactly, at the SOC it was driven at); r(p): the
    training cycles' SOC rate per second at p (the same minimisation over their stages at their
    SOC_0), the expected future; tau the time left. lambda is the constant price that balances
    charge over the run's past plus its expected future: early in a run the training price,
    at its end the price that would have balanced this very run. The feedback acts on the
    residual between the actual SOC and the SOC the constant price lambda would have given, not
    on SOC_0 - SOC: a swing the cycle's driving causes at a constant price is not read as a price
    error. r_hat is the future's rate: the training rate counted as ``prior_s`` = T0 seconds of
    driving, pooled with the run's own rate over the t seconds driven so far (an empirical-Bayes
    shrinkage of the run's rate towards the training cycles'; T0 = inf: the training rate alone).
    A run whose own price is far from the training cycles' then learns it sooner: once t = T0,
    its own rate weighs as much as the training one (docs/mpc.md, "A prior worth T0 seconds"). ``offset``, ``gain``,
    ``tau_min_s`` and ``gain_cap`` are tuned as A-ECMS's s0 and gains are; ``rate`` is on the
    price grid ``price_lo + price_step * i``."""

    offset: float             # [-] added to lambda
    gain: float               # [s per unit SOC per unit s] on the residual
    tau_min_s: float          # [s]
    rate: tuple[float, ...]   # [1/s] the training SOC rate at each price of the grid
    price_lo: float
    price_step: float = PRICE_STEP
    tau_default_s: float = 1500.0
    gain_cap: float = math.inf
    prior_s: float = math.inf   # [s] T0, the training rate's weight (inf: the training rate alone)

    @classmethod
    def from_data(cls, data: Mapping[str, Any]) -> BalanceParams:
        """The law of a ``balance-tuning`` artifact's data (``gain_cap`` and ``prior_s`` in stored
        form: None for inf)."""
        return cls(float(data["offset"]), float(data["gain"]), float(data["tau_min_s"]),
                   tuple(float(r) for r in data["rate"]), float(data["price_lo"]),
                   float(data["price_step"]), float(data["tau_default_s"]), cap_of(data.get("gain_cap")),
                   cap_of(data.get("prior_s")))

    @property
    def prices(self) -> np.ndarray:
        return price_grid(self.price_lo, self.price_lo + self.price_step * (len(self.rate) - 1), self.price_step)


class ChargeBalance:
    """The state of the charge-balance law (:class:`BalanceParams`): D_past on the price grid.
    :meth:`factor` gives s(t) before a step, :meth:`observe` adds the step's stage after it."""

    def __init__(self, law: BalanceParams, s_min: float, s_max: float) -> None:
        self.law = law
        self.prices = law.prices
        self.rate = np.asarray(law.rate, dtype=float)
        self.s_min, self.s_max = float(s_min), float(s_max)
        self.d_past = np.zeros(self.prices.size)
        self.soc_ref = 0.5
        self.lam = float(self.prices[0])
        #: the training cycles' own balancing price: lambda with no past (the root of r alone)
        self.lam_train = float(_balance_root(self.d_past, self.rate, self.prices, 1.0, math.inf, 0.0))

    def reset(self, soc0: float) -> None:
        self.soc_ref = float(soc0)
        self.d_past[:] = 0.0

    def balance_price(self, tau_s: float, elapsed_s: float = 0.0) -> float:
        """lambda: the root of D_past(p) + tau r_hat(p) (increasing in p), linear between grid
        prices; the grid's end where it has none. ``elapsed_s``: the time driven so far."""
        return float(_balance_root(self.d_past, self.rate, self.prices, float(tau_s), float(self.law.prior_s),
                                   float(elapsed_s)))

    def factor_at(self, soc: float, k: int, n_stages: int | None, dt: float) -> float:
        """s(t) before step ``k`` (0-based) of a run of ``n_stages`` stages of ``dt``: the time to go
        (:func:`time_to_go_s`) and the time driven, ``k dt``."""
        tau = time_to_go_s(k, n_stages, dt, self.law.tau_default_s)
        return self.factor(soc, tau, k * float(dt))

    def factor(self, soc: float, tau_s: float, elapsed_s: float = 0.0) -> float:
        """s(t) at the SOC ``soc`` with ``tau_s`` left and ``elapsed_s`` driven."""
        law = self.law
        # one compiled call: lambda, then s = clip(lambda + offset + min(gain / max(tau, tau_min),
        # gain_cap) (SOC_0 + D_past(lambda) - SOC), s_min, s_max)
        self.lam, s = _balance_factor(self.d_past, self.rate, self.prices, float(tau_s), float(law.prior_s),
                                      float(elapsed_s), self.soc_ref, float(soc), law.offset, law.gain,
                                      law.tau_min_s, law.gain_cap, self.s_min, self.s_max)
        return s

    def observe(self, x: np.ndarray, cost: np.ndarray, k: float, scale: float = 1.0) -> None:
        """Add one stage: its decisions' SOC increments ``x`` (``x * scale`` in unit SOC), costs
        without the price, and ``k`` the price's credit per unit price and unit ``x``."""
        _curve(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(cost, dtype=float), float(k),
               self.prices, self.d_past, float(scale), True)


class BalanceECMS(ECMSController):
    """A-ECMS's minimisation with the charge-balance price law: the MPC with the balance-priced
    terminal at H = 1 (no shape), and what the law is tuned with (:mod:`emtmpc.calibration.price`).
    The run's length comes from :meth:`set_run_length` or ``n_stages``."""

    name = "ecms-balance"

    def __init__(self, model: EMTModel, cfg: ECMSConfig, law: BalanceParams,
                 n_stages: int | None = None) -> None:
        self.n_stages = n_stages
        self._k = 0
        self.balance = ChargeBalance(law, cfg.s_min, cfg.s_max)
        super().__init__(model, cfg, ECMSParams(float(law.prices[0]), 0.0, 0.0), source="ecms")

    @property
    def law(self) -> BalanceParams:
        return self.balance.law

    @law.setter
    def law(self, law: BalanceParams) -> None:
        self.balance = ChargeBalance(law, self.cfg.s_min, self.cfg.s_max)

    def set_run_length(self, n_stages: int | None) -> None:
        self.n_stages = None if n_stages is None else int(n_stages)

    def reset(self, soc0: float) -> None:
        super().reset(soc0)
        self._k = 0
        if hasattr(self, "balance"):
            self.balance.reset(soc0)

    def equivalence_factor(self, soc: float, dt: float) -> float:
        self.s = self.balance.factor_at(soc, self._k, self.n_stages, dt)
        self._k += 1
        return self.s

    def decide(self, v: float, force: float, p_c: float, soc: float, dt: float) -> tuple[int, Any]:
        d, r, ok, c_dt = self._decide(v, force, p_c, soc, dt)
        add_stage_curve(self, r, ok, c_dt, self.balance.prices, self.balance.d_past)   # D_past gains it
        return d, r


def add_stage_curve(ctrl: ECMSController, r: Any, ok: np.ndarray, c_dt: float, prices: np.ndarray,
                    out: np.ndarray) -> None:
    """Add to ``out`` the stage's SOC increment at every price of ``prices``, as the
    charge-balance law sees a stage on A-ECMS's grid (:meth:`ECMSController.stage`'s ``r``,
    ``ok``, ``c_dt``): the decisions A-ECMS may take, their costs without the price (fuel +
    shortfall penalty, g/s), minimised at each price with its credit C V_oc / (Q_lhv dt) per unit
    price and unit SOC (:func:`price_curve`)."""
    _observe_grid(r.dsoc[0], r.fuel_rate[0], r.shortfall[0], ok, ctrl._sf, c_dt * ctrl._per_j, prices, out)


@njit(cache=True, error_model="numpy")
def _observe_grid(dsoc: np.ndarray, fuel: np.ndarray, shortfall: np.ndarray, ok: np.ndarray, sf: float, k: float,
                  prices: np.ndarray, d_past: np.ndarray) -> None:
    # add_stage_curve in one call: the feasible decisions' increments and costs without the
    # price, in decision order, through the hull walk
    n = 0
    for i in range(ok.size):
        n += ok[i]
    x = np.empty(n)
    cost = np.empty(n)
    j = 0
    for i in range(ok.size):
        if ok[i]:
            x[j] = dsoc[i]
            cost[j] = fuel[i] + sf * shortfall[i]
            j += 1
    _curve(x, cost, k, prices, d_past, 1.0, True)


class PricedTerminal:
    """The DP-derived shape with an adaptive price of charge (module docstring).

    ``shape``: the fitted cost-to-go (:class:`CausalTerminal`: its grid, curves and slope table), or None
    (linear: the pure price, A-ECMS's special case). ``params``: the PI law's ``s0`` (added to
    the shape's level; with no shape, the nominal factor itself), ``kp``, ``ki``;
    ``ecms_cfg`` gives the clip ``[s_min, s_max]``. ``level``: ``"ecms"`` (s(t) is A-ECMS's
    law itself, s0 its nominal factor) or ``"shape"`` (s0 is an offset on the shape's own price
    at the present SOC). ``shape_soc``: with ``level = "ecms"`` and a shape, the shape's own
    rise of the price from SOC_0 is added to s(t) (module docstring). ``soc0_shape``: the initial
    SOC the shape's training DPs were solved from. ``j1max``: the MPC's V-units per g/s of fuel. The
    price state is reset by :meth:`reset` (the run's SOC_0) and advanced by :meth:`advance`,
    once per step, before :meth:`values` is asked."""

    name = "priced"

    def __init__(self, shape: CausalTerminal | None, params: ECMSParams, model: EMTModel, j1max: float, *,
                 soc0_shape: float | None = None, ecms_cfg: ECMSConfig | None = None,
                 level: str = "ecms", law: TimeToGoParams | BalanceParams | None = None,
                 shape_soc: bool = False) -> None:
        if level not in ("ecms", "shape"):
            from emtmpc.errors import ConfigError

            raise ConfigError(f"priced terminal: level {level!r}; allowed: ecms, shape")
        self.shape = shape
        self.level_source = level
        self.params = params
        cfg = ecms_cfg or load_ecms_config()
        self.s_min, self.s_max = float(cfg.s_min), float(cfg.s_max)
        self.battery = model.battery
        self.lhv = float(model.engine.lhv_j_per_g)
        self.j1max = float(j1max)
        self.soc0_shape = float(model.battery.soc0 if soc0_shape is None else soc0_shape)
        self.meta = dict(getattr(shape, "meta", {}) or {})
        #: the shape's own rise of the price from SOC_0 added to s(t) (module docstring)
        self.shape_soc = bool(shape_soc) and shape is not None and level == "ecms"
        self._rise_ref = np.zeros(0)     # the shape's price at SOC_0 per pattern (reset)
        #: the time-to-go or charge-balance law replacing the PI law (None: the PI law of ``params``)
        self.law = law
        self._balance = ChargeBalance(law, self.s_min, self.s_max) if isinstance(law, BalanceParams) else None
        self.n_stages: int | None = None
        self._per_s_at = math.nan        # the SOC of the last _per_s (nan: none yet)
        self._per_s_value = 0.0
        self.reset(float(model.battery.soc0))

    @property
    def observes(self) -> bool:
        """Whether the price learns from each step's stage (:meth:`observe_stage`)."""
        return self._balance is not None

    def observe_stage(self, dsoc_permille: np.ndarray, cost: np.ndarray, soc: float) -> None:
        """The charge-balance law's D_past gains the step's stage: its decisions' SOC increments
        [per mille] and unscaled stage costs (the MPC's stage-0 points), at the step's SOC. The
        price's credit per unit price and per mille is -dT/dSOC / 1000 (:meth:`_per_s`), so the
        minimisation is the exact command's at H = 1 with a linear terminal."""
        if self._balance is not None:
            self._balance.observe(dsoc_permille, cost, -self._per_s(soc) / 1000.0, scale=1e-3)

    def set_run_length(self, n_stages: int | None) -> None:
        """The run's length in stages (the time-to-go law's tau; the PI law ignores it)."""
        self.n_stages = None if n_stages is None else int(n_stages)

    def reset(self, soc0: float) -> None:
        self.soc_ref = float(soc0)
        self.soc_now = float(soc0)
        self._integral = 0.0
        self._k = 0
        self._s_seen: tuple[float, float, float] | None = None     # s(t): first, lowest, highest
        if self._balance is not None:
            self._balance.reset(soc0)
            self.s = self._balance.factor(soc0, self._balance.law.tau_default_s)
        else:
            self.s = self.law.s0 if isinstance(self.law, TimeToGoParams) else self.params.s0
        if self.shape_soc and self.shape is not None:
            self._rise_ref = np.array([self._shape_price(self.shape, p, self.soc0_shape, self.soc_ref)
                                       for p in range(self.shape.dphi.shape[0])])
        self._slope = self.price_slope(self.s, self.soc_now)

    def _per_s(self, soc: float) -> float:
        """dT/dSOC [V-units per unit SOC] per unit of the factor s at ``soc``: charge worth
        s C V_oc / Q_lhv grams of fuel per unit SOC (A-ECMS's P_ech / Q_lhv per step)."""
        if soc != self._per_s_at:       # once a step: advance and observe_stage ask at the same SOC
            bat = self.battery
            self._per_s_value = -bat.capacity_as * float(bat.v_oc(soc)) / (self.lhv * self.j1max)
            self._per_s_at = soc
        return self._per_s_value

    def price_slope(self, s: float, soc: float) -> float:
        return s * self._per_s(soc)

    def level(self, pattern_end: int, soc: float) -> float:
        """The level s0 is added to: the shape's price of charge at ``soc`` as an equivalence
        factor (``level = "shape"``), or 0 (``"ecms"``, or no shape: s0 is A-ECMS's nominal
        factor and s(t) is exactly A-ECMS's)."""
        if self.shape is None or self.level_source == "ecms":
            return 0.0
        return self._shape_price(self.shape, int(pattern_end), soc + self.soc0_shape - self.soc_ref, soc)

    def _shape_price(self, shape: CausalTerminal, pattern: int, x: float, soc: float) -> float:
        # the shape's price of charge as an equivalence factor: its slope at the shape's SOC x
        # over the price's slope per unit factor at the run's SOC
        return float(shape.slope(pattern, x)) / self._per_s(soc)

    def advance(self, soc: float, dt: float, pattern_end: int = 0) -> float:
        """One step of the price law at the SOC estimate ``soc`` (the shape's level at the
        horizon end's pattern ``pattern_end``); returns the price applied, s(t) plus the shape's
        rise with ``shape_soc``, which :meth:`report` summarises."""
        s = self._next_price(soc, dt, pattern_end)
        if self.shape_soc and self.shape is not None:    # the shape's rise from SOC_0 to the present SOC
            p = int(pattern_end)
            x = soc + self.soc0_shape - self.soc_ref
            rise = self._shape_price(self.shape, p, x, soc) - float(self._rise_ref[p])
            s = min(max(s + rise, self.s_min), self.s_max)
        self.s = s
        self.soc_now = float(soc)
        self._slope = self.price_slope(s, self.soc_now)
        self._s_seen = (s, s, s) if self._s_seen is None else (self._s_seen[0], min(self._s_seen[1], s),
                                                                max(self._s_seen[2], s))
        return s

    def report(self) -> dict[str, Any]:
        """The price of charge over the run so far (the MPC's report, ``price``): the law, the
        first, last, lowest and highest s(t); with the charge-balance law also the training
        cycles' balancing price and the run's own lambda at its last step. Far apart, the run
        drives unlike the training cycles, where the law learns late (docs/mpc.md, "Where the
        MPC still loses")."""
        law = ("balance" if self._balance is not None else
               "time-to-go" if isinstance(self.law, TimeToGoParams) else "pi")
        first, lo, hi = self._s_seen if self._s_seen is not None else (None, None, None)
        out: dict[str, Any] = {"law": law, "s_first": first, "s_end": self.s if first is not None else None,
                               "s_min": lo, "s_max": hi}
        if self._balance is not None:
            out["lambda_train"] = self._balance.lam_train
            out["lambda_end"] = self._balance.lam if first is not None else None
        return out

    def _next_price(self, soc: float, dt: float, pattern_end: int) -> float:
        # s(t) of the law at the SOC estimate ``soc``. The PI law is
        # :meth:`emtmpc.control.ecms.ECMSController.equivalence_factor`'s, with the shape's level
        # added to s0: the integral is frozen while s is clipped (anti-windup)
        if self._balance is not None:     # the charge-balance law (level "ecms")
            s = self._balance.factor_at(soc, self._k, self.n_stages, dt)
            self._k += 1
            return s
        e = self.soc_ref - soc
        if isinstance(self.law, TimeToGoParams):     # the time-to-go law (level "ecms": no shape level)
            tau = time_to_go_s(self._k, self.n_stages, dt, self.law.tau_default_s)
            self._k += 1
            return time_to_go_factor(self.law, e, tau, self.s_min, self.s_max)
        p = self.params
        s = self.level(pattern_end, soc) + p.s0 + p.kp * e + p.ki * self._integral
        if self.s_min < s < self.s_max:
            self._integral += e * dt
        return min(max(s, self.s_min), self.s_max)

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        socs = np.asarray(socs, dtype=float)
        if self.shape is None:
            return self._slope * (socs - self.soc_now)
        # the shape's curvature around the present SOC; its level is replaced by s(t): the
        # shape's values at socs + shift less its slope at SOC_now + shift times (SOC - SOC_now)
        sh, p = self.shape, int(pattern_end)
        return _shaped_values(socs, self._slope, self.soc_now, self.soc0_shape - self.soc_ref, sh.grid,
                              sh.phi[p], sh.mid, sh.dphi[p])

