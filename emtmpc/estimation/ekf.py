"""SOC estimation with a Kalman filter on the 1-RC Thevenin model (filterpy).

State ``x = [SOC, U1, b]``: state of charge, RC-branch voltage [V] and the current-sensor bias
[A] as an augmented random-walk state. Input: the MEASURED current ``i_meas``; the filter's
current is ``i = i_meas - b`` (sign: positive charging). One step, with ``a = e^(-dt/tau)``
and the resistances frozen at the prior SOC (the same exact ZOH discretisation as the plant,
:mod:`emtmpc.model.battery_rc`)::

    predict  SOC' = SOC + (i_meas - b) dt / capacity_as
             U1'  = a U1 + R1(SOC) (1 - a) (i_meas - b)
             b'   = b
    update   V    = V_oc(SOC') + U1' + R0(SOC') (i_meas - b)      (end-of-step voltage)

Noise model:

* process ``Q = var_i g g^T + diag(q_soc^2, q_u1^2, q_b^2) dt`` with ``g = d f / d i_meas =
  [dt/C, R1 (1 - a), 0]``: the current-sensor noise enters through the input; the three
  ``q`` are random-walk densities (per sqrt(s)) for model error (SOC, U1) and bias drift.
* measurement ``R = sigma_v^2 + R0^2 var_i``: the same current noise also shows through the
  ohmic drop. The correlation between the two (one current sample feeds both) is neglected;
  with the default figures ``R0^2 sigma_i^2`` is 2 % of ``R``.

Missing samples (``valid = False`` or a non-finite value): a missing CURRENT is replaced by
the last valid current (hold), and the input variance is increased by
``hold_current_std_a^2`` to cover what the current may have done meanwhile; a missing VOLTAGE
skips the update (predict only). The covariance therefore grows during a gap and shrinks when
samples return. SOC is clamped to [0, 1] after each predict and update (the covariance is left
as it is: clamping is a guard against a bad start, not part of the model).

:class:`SocEKF` uses ``filterpy.kalman.ExtendedKalmanFilter``: ``predict_x`` is overridden
with the nonlinear ZOH model above, ``F`` and ``Q`` are written in place before each filterpy
``predict()``, and ``update()`` is given ``HJacobian``/``Hx``. Jacobians come from scalar table
look-ups (no generic differentiation). ``update`` is filterpy's, specialised to the scalar
measurement (the 1x1 ``S`` is inverted by a division, not ``scipy.linalg.inv``; Joseph form
kept, because P spans 1e-8 (SOC) to 10 (bias A^2)); a test checks it against filterpy's generic
``update``. This is what keeps one step near 50 us (`emt bench ekf`, emtmpc/bench_ekf.py).
:class:`SocUKF` (filterpy's ``UnscentedKalmanFilter``
with ``MerweScaledSigmaPoints``) and :class:`TruthEstimator` (pass-through of the plant's SOC)
have the same interface; :func:`emtmpc.estimation.factory.make_estimator` builds any of them.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from pydantic import Field

from emtmpc.config import NonNeg, Pos, _Frozen, load_model
from emtmpc.errors import EstimationError
from emtmpc.estimation.sensors import SensorConfig
from emtmpc.model.components import Battery
from emtmpc.resources import resolve

log = logging.getLogger(__name__)

KINDS = ("ekf", "ukf", "truth", "fused")


# -- configuration -----------------------------------------------------------------------------
class FilterConfig(_Frozen):
    """Noise parameters of the filter (what the filter assumes, not what the sensors do)."""

    sigma_soc0: Annotated[float, Field(gt=0, le=1)] = 0.15
    sigma_u1_0_v: Pos = 2.0
    sigma_bias0_a: Pos = 3.0
    u1_0_v: Annotated[float, Field(ge=-50, le=50)] = 0.0
    bias0_a: Annotated[float, Field(ge=-100, le=100)] = 0.0
    q_soc_per_sqrt_s: NonNeg = 1e-5
    q_u1_v_per_sqrt_s: NonNeg = 0.01
    q_bias_a_per_sqrt_s: NonNeg = 0.002
    current_noise_std_a: NonNeg = 1.0
    voltage_noise_std_v: Pos = 0.5
    hold_current_std_a: NonNeg = 30.0
    ukf_alpha: Annotated[float, Field(gt=0, le=1)] = 1.0
    ukf_beta: NonNeg = 2.0
    ukf_kappa: Annotated[float, Field(ge=-2.9, le=10)] = 0.0


class FusedConfig(_Frozen):
    """What the fused filter (:mod:`emtmpc.estimation.fused`) assumes beyond :class:`FilterConfig`:
    the BMS's SOC signal and its bias, and the pack's resistance and capacity as scales of the
    calibrated ones (reasons in configs/estimator/default.toml and docs/estimation.md). A scale's
    ``sigma_*0 = 0`` (with its ``q_* = 0``) pins it at 1: the filter then does not learn it."""

    sigma_soc_bias0: Annotated[float, Field(gt=0, le=0.5)] = 0.03
    soc_bias0: Annotated[float, Field(ge=-0.5, le=0.5)] = 0.0
    q_soc_bias_per_sqrt_s: NonNeg = 2e-5
    soc_signal_std: Annotated[float, Field(gt=0, le=0.1)] = 0.002
    sigma_resistance_scale0: Annotated[float, Field(ge=0, le=2)] = 0.3
    q_resistance_scale_per_sqrt_s: NonNeg = 2e-3
    sigma_charge_scale0: Annotated[float, Field(ge=0, le=2)] = 0.25
    q_charge_scale_per_sqrt_s: NonNeg = 1e-5
    voltage_model_rel_std: Annotated[float, Field(ge=0, le=2)] = 0.05


class EstimatorConfig(_Frozen):
    filter: FilterConfig = FilterConfig()
    sensors: SensorConfig = SensorConfig()
    fused: FusedConfig = FusedConfig()


def load_estimator_config(name_or_path: str | Path = "default") -> EstimatorConfig:
    """Load ``configs/estimator/<name>.toml`` (or a path); one-line ConfigError when invalid."""
    return load_model(EstimatorConfig, resolve("estimator", name_or_path))


# -- fast scalar tables --------------------------------------------------------------------------
class _Table:
    """Piecewise-linear table for scalars: value as ``np.interp`` (held beyond the ends), slope
    as :meth:`Battery.dv_oc_dsoc` (right-hand slope, end segments beyond the ends)."""

    __slots__ = ("fp", "n", "slopes", "xp")

    def __init__(self, xp: np.ndarray, fp: np.ndarray, scale: float = 1.0) -> None:
        self.xp = [float(v) for v in xp]
        self.fp = [float(v) * scale for v in fp]
        self.slopes = [(self.fp[k + 1] - self.fp[k]) / (self.xp[k + 1] - self.xp[k])
                       for k in range(len(self.xp) - 1)]
        self.n = len(self.xp)

    def _seg(self, x: float) -> int:
        k = bisect.bisect_right(self.xp, x) - 1
        return 0 if k < 0 else (self.n - 2 if k > self.n - 2 else k)

    def value(self, x: float) -> float:
        if x <= self.xp[0]:
            return self.fp[0]
        if x >= self.xp[-1]:
            return self.fp[-1]
        k = self._seg(x)
        return self.fp[k] + self.slopes[k] * (x - self.xp[k])

    def slope(self, x: float) -> float:
        return self.slopes[self._seg(x)]

    def both(self, x: float) -> tuple[float, float]:
        """(value, slope) with one segment search."""
        k = self._seg(x)
        xc = self.xp[0] if x < self.xp[0] else (self.xp[-1] if x > self.xp[-1] else x)
        return self.fp[k] + self.slopes[k] * (xc - self.xp[k]), self.slopes[k]


class _Model:
    """The filter's battery model: scalar look-ups and the ZOH step, shared by EKF and UKF.

    The tables are the battery's own (``ocv_soc``/``ocv_v``, ``r_soc``/``r_ohm`` split by
    ``r1_fraction``), evaluated as :class:`Battery` does but on Python floats (a numpy call per
    scalar costs more than the whole look-up).
    """

    def __init__(self, battery: Battery, cfg: FilterConfig) -> None:
        self.battery = battery
        self.cfg = cfg
        self.ocv = _Table(battery.ocv_soc, battery.ocv_v)
        self.r0 = _Table(battery.r_soc, battery.r_ohm, 1.0 - battery.r1_fraction)
        self.r1 = _Table(battery.r_soc, battery.r_ohm, battery.r1_fraction)
        self.tau = float(battery.tau_rc)
        self.cap = float(battery.capacity_as)
        self.qd = (cfg.q_soc_per_sqrt_s ** 2, cfg.q_u1_v_per_sqrt_s ** 2, cfg.q_bias_a_per_sqrt_s ** 2)
        self.var_v = cfg.voltage_noise_std_v ** 2

    def fx(self, soc: float, u1: float, b: float, u: float, dt: float) -> tuple[float, float, float]:
        a = math.exp(-dt / self.tau)
        i = u - b
        return soc + i * dt / self.cap, a * u1 + self.r1.value(soc) * (1.0 - a) * i, b

    def hx(self, soc: float, u1: float, b: float, u: float) -> float:
        return self.ocv.value(soc) + u1 + self.r0.value(soc) * (u - b)

    def fill_f_q(self, F: np.ndarray, Q: np.ndarray, soc: float, b: float, u: float, dt: float,
                 var_i: float) -> None:
        """Write ``F = df/dx`` and ``Q`` (module docstring) at the prior state, in place.

        ``F = [[1, 0, -k], [R1' (1-a) i, a, -R1 (1-a)], [0, 0, 1]]``, ``k = dt/C``;
        ``g = [k, R1 (1-a), 0]``; the entries of F and Q not written here are constant
        (set by :meth:`new_f_q`).
        """
        a = math.exp(-dt / self.tau)
        r1, dr1 = self.r1.both(soc)
        k = dt / self.cap
        g1 = r1 * (1.0 - a)
        F[0, 2] = -k
        F[1, 0] = dr1 * (1.0 - a) * (u - b)
        F[1, 1] = a
        F[1, 2] = -g1
        qd = self.qd
        Q[0, 0] = var_i * k * k + qd[0] * dt
        Q[0, 1] = Q[1, 0] = var_i * k * g1
        Q[1, 1] = var_i * g1 * g1 + qd[1] * dt
        Q[2, 2] = qd[2] * dt

    @staticmethod
    def new_f_q() -> tuple[np.ndarray, np.ndarray]:
        return np.eye(3), np.zeros((3, 3))

    def q_matrix(self, soc: float, b: float, u: float, dt: float, var_i: float) -> np.ndarray:
        F, Q = self.new_f_q()
        self.fill_f_q(F, Q, soc, b, u, dt, var_i)
        return Q

    def fill_h(self, H: np.ndarray, soc: float, b: float, u: float) -> None:
        """``H = [dV_oc/dSOC + R0'(SOC) i, 1, -R0(SOC)]`` in place (``H[0, 1] = 1`` is constant)."""
        _, docv = self.ocv.both(soc)
        r0, dr0 = self.r0.both(soc)
        H[0, 0] = docv + dr0 * (u - b)
        H[0, 2] = -r0

    def r_scalar(self, soc: float, var_i: float) -> float:
        r0 = self.r0.value(soc)
        return self.var_v + r0 * r0 * var_i

    def p0(self) -> np.ndarray:
        c = self.cfg
        return np.diag([c.sigma_soc0 ** 2, c.sigma_u1_0_v ** 2, c.sigma_bias0_a ** 2])


def _check_guess(soc0_guess: float) -> float:
    s = float(soc0_guess)
    if not (math.isfinite(s) and 0.0 <= s <= 1.0):
        raise EstimationError(f"initial SOC guess {soc0_guess!r} must be in [0, 1]")
    return s


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise EstimationError(f"estimator step dt = {dt!r} s must be > 0")
    return dt


class _KalmanBase:
    """Input handling shared by the EKF and the UKF: hold a missing current, count gaps."""

    name = "base"
    kf: Any          # the filterpy filter each subclass builds in reset()

    def __init__(self, battery: Battery, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self.model = _Model(battery, cfg)
        self.reset(battery.soc0)

    def reset(self, soc0_guess: float) -> None:
        raise NotImplementedError

    @property
    def x(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def P(self) -> np.ndarray:
        """The state covariance (a copy): every filter keeps filterpy's in ``kf.P``."""
        return self.kf.P.copy()

    def _reset_counters(self) -> None:
        self._last_i = 0.0
        self.n_steps = 0
        self.n_held = 0
        self.n_skipped = 0

    def _input(self, i_meas: float, v_meas: float, valid: bool) -> tuple[float, float, bool]:
        """Current to use, its variance, and whether the voltage can be used."""
        var_i = self.cfg.current_noise_std_a ** 2
        if valid and math.isfinite(i_meas):
            self._last_i = float(i_meas)
        else:
            self.n_held += 1
            var_i += self.cfg.hold_current_std_a ** 2
        v_ok = bool(valid) and math.isfinite(v_meas)
        if not v_ok:
            self.n_skipped += 1
        self.n_steps += 1
        return self._last_i, var_i, v_ok

    @property
    def soc(self) -> float:
        return float(self.x[0])

    @property
    def soc_std(self) -> float:
        return math.sqrt(max(float(self.P[0, 0]), 0.0))


class SocEKF(_KalmanBase):
    """Extended Kalman filter on ``[SOC, U1, b]`` built on filterpy's ExtendedKalmanFilter."""

    name = "ekf"

    def reset(self, soc0_guess: float) -> None:
        m, c = self.model, self.cfg
        kf = _ZohEKF(m)
        kf.x = np.array([[_check_guess(soc0_guess)], [c.u1_0_v], [c.bias0_a]])
        kf.P = m.p0()
        kf.F, kf.Q = m.new_f_q()
        kf.R = np.array([[m.r_scalar(soc0_guess, c.current_noise_std_a ** 2)]])
        self.kf = kf
        self._H = np.array([[0.0, 1.0, 0.0]])  # filled in place by _hjac / _hx (no allocation)
        self._hxv = np.zeros((1, 1))
        self._reset_counters()

    def step(self, i_meas: float, v_meas: float, valid: bool, dt: float) -> float:
        """One predict (+ update when the voltage is valid); returns the SOC estimate."""
        if not dt > 0:
            _check_dt(dt)
        kf, m = self.kf, self.model
        u, var_i, v_ok = self._input(i_meas, v_meas, valid)
        x = kf.x
        m.fill_f_q(kf.F, kf.Q, x[0, 0], x[2, 0], u, dt, var_i)
        kf._dt = dt
        kf.predict(u=u)
        _clamp_col(kf.x)
        if v_ok:
            kf.R[0, 0] = m.r_scalar(kf.x[0, 0], var_i)
            kf.update(v_meas, self._hjac, self._hx, args=(u,), hx_args=(u,))
            _clamp_col(kf.x)
        return float(kf.x[0, 0])

    def _hjac(self, x: np.ndarray, u: float) -> np.ndarray:
        self.model.fill_h(self._H, x[0, 0], x[2, 0], u)
        return self._H

    def _hx(self, x: np.ndarray, u: float) -> np.ndarray:
        self._hxv[0, 0] = self.model.hx(x[0, 0], x[1, 0], x[2, 0], u)
        return self._hxv

    @property
    def x(self) -> np.ndarray:
        return self.kf.x[:, 0].copy()

    @property
    def P_prior(self) -> np.ndarray:
        """A-priori covariance of the last step (after predict, before update)."""
        return self.kf.P_prior.copy()


class _ZohEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the exact ZOH state propagation in place of ``F x + B u``."""

    P: np.ndarray          # filterpy's state covariance (set in its __init__)

    def __init__(self, model: _Model) -> None:
        super().__init__(dim_x=3, dim_z=1)
        self._model = model
        self._dt = 1.0
        self.z = np.full((1, 1), np.nan)

    def predict_x(self, u: float = 0) -> None:
        x = self.x
        x[0, 0], x[1, 0], x[2, 0] = self._model.fx(x[0, 0], x[1, 0], x[2, 0], float(u), self._dt)

    def update(self, z: np.ndarray | float | None, HJacobian: Callable[..., np.ndarray],
               Hx: Callable[..., np.ndarray], R: np.ndarray | float | None = None,
               args: Any = (), hx_args: Any = (),     # filterpy: a tuple of extra arguments, or one
               residual: Callable[[np.ndarray, np.ndarray], np.ndarray] = np.subtract) -> None:
        """filterpy's ``update`` specialised to one scalar measurement.

        The same equations and the same side effects (``y``, ``S``, ``SI``, ``K``, ``z``,
        ``x_post``, ``P_post``, Joseph-form ``P``), with the 1x1 innovation covariance inverted
        as a division instead of ``scipy.linalg.inv`` (which costs more than the rest of the
        step). Anything but a scalar measurement goes to filterpy's own ``update``.
        """
        if z is None or self.dim_z != 1 or residual is not np.subtract:
            return super().update(z, HJacobian, Hx, R=R, args=args, hx_args=hx_args, residual=residual)
        if not isinstance(args, tuple):
            args = (args,)
        if not isinstance(hx_args, tuple):
            hx_args = (hx_args,)
        R = self.R if R is None else (np.array([[float(np.asarray(R).item())]]) if np.isscalar(R) else np.asarray(R))
        r = float(np.asarray(R, dtype=float)[0, 0].item())
        zf = float(np.asarray(z).item()) if np.isscalar(z) else float(np.asarray(z).ravel()[0].item())
        H = HJacobian(self.x, *args)
        PHT = self.P @ H.T
        s = (H @ PHT)[0, 0] + r
        self.S[0, 0] = s          # S, SI, y, z: 1x1 arrays written in place (no allocation)
        self.SI[0, 0] = 1.0 / s
        self.K = K = PHT * (1.0 / s)
        y = zf - Hx(self.x, *hx_args)[0, 0]
        self.y[0, 0] = y
        self.x += K * y
        I_KH = self._I - K @ H
        self.P = I_KH @ self.P @ I_KH.T + (r * K) @ K.T
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None
        self.z[0, 0] = zf
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()


def _clamp_col(x: np.ndarray) -> None:
    if x[0, 0] < 0.0:
        x[0, 0] = 0.0
    elif x[0, 0] > 1.0:
        x[0, 0] = 1.0


class SocUKF(_KalmanBase):
    """Unscented Kalman filter (filterpy, Merwe scaled sigma points) with the EKF's interface.

    Same model and same additive ``Q``/``R`` as :class:`SocEKF`; the nonlinearity of
    ``V_oc(SOC)`` and ``R(SOC)`` is propagated through the sigma points instead of Jacobians.
    """

    name = "ukf"

    def reset(self, soc0_guess: float) -> None:
        m, c = self.model, self.cfg
        points = MerweScaledSigmaPoints(3, alpha=c.ukf_alpha, beta=c.ukf_beta, kappa=c.ukf_kappa)
        ukf = UnscentedKalmanFilter(dim_x=3, dim_z=1, dt=1.0, hx=self._hx, fx=self._fx, points=points)
        ukf.x = np.array([_check_guess(soc0_guess), c.u1_0_v, c.bias0_a])
        ukf.P = m.p0()
        self.kf = ukf
        self._reset_counters()

    def _fx(self, x: np.ndarray, dt: float, u: float = 0.0) -> np.ndarray:
        return np.array(self.model.fx(x[0], x[1], x[2], u, dt))

    def _hx(self, x: np.ndarray, u: float = 0.0) -> np.ndarray:
        return np.array([self.model.hx(x[0], x[1], x[2], u)])

    def step(self, i_meas: float, v_meas: float, valid: bool, dt: float) -> float:
        dt = _check_dt(dt)
        kf, m = self.kf, self.model
        u, var_i, v_ok = self._input(i_meas, v_meas, valid)
        kf.Q = m.q_matrix(kf.x[0], kf.x[2], u, dt, var_i)
        kf.predict(dt=dt, u=u)
        kf.x[0] = min(max(kf.x[0], 0.0), 1.0)
        if v_ok:
            kf.update(np.array([float(v_meas)]), R=np.array([[m.r_scalar(kf.x[0], var_i)]]), u=u)
            kf.x[0] = min(max(kf.x[0], 0.0), 1.0)
            kf.P = 0.5 * (kf.P + kf.P.T)
        return float(kf.x[0])

    @property
    def x(self) -> np.ndarray:
        return np.asarray(self.kf.x, dtype=float).copy()

    @property
    def P_prior(self) -> np.ndarray:
        return self.kf.P_prior.copy()


class TruthEstimator:
    """Pass-through "estimator": returns the true SOC it is given (perfect-knowledge runs)."""

    name = "truth"

    def __init__(self, battery: Battery, cfg: FilterConfig | None = None) -> None:
        self.reset(battery.soc0)

    def reset(self, soc0_guess: float) -> None:
        self._soc = _check_guess(soc0_guess)
        self.n_steps = self.n_held = self.n_skipped = 0

    def step(self, i_meas: float, v_meas: float, valid: bool, dt: float,
             soc_true: float | None = None) -> float:
        """The ideal SOC sensor: returns ``soc_true`` (the measurements are ignored)."""
        if soc_true is None or not math.isfinite(soc_true):
            raise EstimationError("estimator 'truth' needs soc_true at every step")
        self._soc = float(soc_true)
        self.n_steps += 1
        return self._soc

    @property
    def soc(self) -> float:
        return self._soc

    @property
    def soc_std(self) -> float:
        return 0.0

    @property
    def x(self) -> np.ndarray:
        return np.array([self._soc, np.nan, np.nan])

    @property
    def P(self) -> np.ndarray:
        return np.zeros((3, 3))
