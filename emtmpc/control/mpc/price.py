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
"""

from __future__ import annotations

import logging

import numpy as np

from emtmpc.control.ecms import ECMSConfig, ECMSParams, load_ecms_config

log = logging.getLogger(__name__)


class PricedTerminal:
    """The DP-derived shape with an adaptive price of charge (module docstring).

    ``shape``: a terminal with ``values`` and ``slope`` (:class:`CausalTerminal`), or None
    (linear: the pure price, A-ECMS's special case). ``params``: the PI law's ``s0`` (added to
    the shape's level; with no shape, the nominal factor itself), ``kp``, ``ki``;
    ``ecms_cfg`` gives the clip ``[s_min, s_max]``. ``level``: ``"ecms"`` (s(t) is A-ECMS's
    law itself, s0 its nominal factor) or ``"shape"`` (s0 is an offset on the shape's own price
    at the present SOC). ``soc0_shape``: the initial SOC the
    shape's training DPs were solved from. ``j1max``: the MPC's V-units per g/s of fuel. The
    price state is reset by :meth:`reset` (the run's SOC_0) and advanced by :meth:`advance`,
    once per step, before :meth:`values` is asked."""

    name = "priced"

    def __init__(self, shape, params: ECMSParams, model, j1max: float, *,
                 soc0_shape: float | None = None, ecms_cfg: ECMSConfig | None = None,
                 level: str = "ecms") -> None:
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
        self.reset(float(model.battery.soc0))

    def reset(self, soc0: float) -> None:
        self.soc_ref = float(soc0)
        self.soc_now = float(soc0)
        self._integral = 0.0
        self.s = self.params.s0
        self._slope = self.price_slope(self.s, self.soc_now)

    def _per_s(self, soc: float) -> float:
        """dT/dSOC [V-units per unit SOC] per unit of the factor s at ``soc``: charge worth
        s C V_oc / Q_lhv grams of fuel per unit SOC (A-ECMS's P_ech / Q_lhv per step)."""
        bat = self.battery
        return -bat.capacity_as * float(bat.v_oc(soc)) / (self.lhv * self.j1max)

    def price_slope(self, s: float, soc: float) -> float:
        return s * self._per_s(soc)

    def level(self, pattern_end: int, soc: float) -> float:
        """The level s0 is added to: the shape's price of charge at ``soc`` as an equivalence
        factor (``level = "shape"``), or 0 (``"ecms"``, or no shape: s0 is A-ECMS's nominal
        factor and s(t) is exactly A-ECMS's)."""
        if self.shape is None or self.level_source == "ecms":
            return 0.0
        x = soc + self.soc0_shape - self.soc_ref
        return float(self.shape.slope(int(pattern_end), x)) / self._per_s(soc)

    def advance(self, soc: float, dt: float, pattern_end: int = 0) -> float:
        """One step of the PI law at the SOC estimate ``soc`` (the shape's level at the
        horizon end's pattern ``pattern_end``); returns s(t). The law of
        :meth:`emtmpc.control.ecms.ECMSController.equivalence_factor`, with the shape's level
        added to s0: the integral is frozen while s is clipped (anti-windup)."""
        p = self.params
        e = self.soc_ref - soc
        s = self.level(pattern_end, soc) + p.s0 + p.kp * e + p.ki * self._integral
        if self.s_min < s < self.s_max:
            self._integral += e * dt
        self.s = min(max(s, self.s_min), self.s_max)
        self.soc_now = float(soc)
        self._slope = self.price_slope(self.s, self.soc_now)
        return self.s

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        socs = np.asarray(socs, dtype=float)
        rel = socs - self.soc_now
        out = self._slope * rel
        if self.shape is not None:
            # the shape's curvature around the present SOC; its level is replaced by s(t)
            shift = self.soc0_shape - self.soc_ref
            phi = np.asarray(self.shape.values(k, horizon, pattern_end, socs + shift), dtype=float)
            out = out + phi - self.shape.slope(int(pattern_end), self.soc_now + shift) * rel
        return out

