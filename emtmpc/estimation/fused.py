"""SOC from the BMS's reported SOC fused with the measured current and voltage: the SOC-signal
bias as a state (estimator ``fused``, filterpy's ExtendedKalmanFilter).

A BMS reports its SOC with an offset (``soc_sensor_bias`` of the true plant): the reading alone
cannot show it, because ``SOC + b`` is all it carries. The terminal voltage can: at a known
current it is ``V_oc(SOC) + U1 + R0(SOC) I``, and ``V_oc`` rises with SOC (60-80 V per unit
SOC between 0.4 and 0.6 on the shipped pack, ``dV_oc/dSOC`` of configs/vehicle/heavy_tracked.toml),
so a bias of 0.02 in the reading is a voltage residual of 1.2-1.6 V against the SOC it implies.
That slope is the observability argument: with ``z_soc = SOC + b`` and ``z_v`` depending on
``SOC`` through the slope ``s``, the pair ``(SOC, b)`` solves ``[[s, 0], [1, 1]] (SOC, b) =
(z_v - ..., z_soc)``, non-singular (determinant ``s``) wherever the OCV curve is not flat; the
information per sample on ``b`` is ``s^2 / var(z_v)``.

State ``x = [SOC, U1, b_i, b_soc, k_R, k_C]``: SOC, the RC-branch voltage and the current-sensor
bias as in the EKF (:mod:`emtmpc.estimation.ekf`), the SOC-signal bias ``b_soc``, and two scales
of the calibrated battery, ``k_R`` on the resistance (``R0`` and ``R1`` alike, as the pack ages
or warms) and ``k_C = C_cal / C_true`` on coulomb counting (the pack's true capacity), all random
walks. Without the two scales an aged pack's extra ohmic drop ``(k_R - 1) R_b I`` reads as a SOC
offset through the OCV slope and its faster SOC swing as a moving SOC-signal bias (measured in
docs/estimation.md). Input the measured current ``i_m``, ``i = i_m - b_i``, ``a = e^(-dt/tau)``::

    predict  SOC' = SOC + k_C i dt / C
             U1'  = a U1 + k_R R1(SOC) (1 - a) i
             b_i', b_soc', k_R', k_C' = b_i, b_soc, k_R, k_C
    update   z_v   = V_oc(SOC') + U1' + k_R R0(SOC') i                (end-of-step voltage)
             z_soc = SOC' + b_soc                                     (the BMS's SOC signal)

Noise (figures in ``[fused]`` of configs/estimator/default.toml, reasons in docs/estimation.md):
process ``Q = var_i g g^T + diag(q^2) dt`` with ``g = df/di_m = [k_C dt/C, k_R R1 (1 - a), 0, ...]``
and the ``q`` of ``[filter]`` (SOC, U1, b_i) and ``[fused]`` (b_soc, k_R, k_C); voltage
``sigma_v^2 + (k_R R0)^2 var_i + (eps R_b i)^2`` (``eps = voltage_model_rel_std``: what a single
resistance scale does not capture, the RC split and the time constant); SOC signal
``soc_signal_std^2``. Each update uses the rows that arrived (filterpy's generic ``update``):
a missing SOC reading drops its row, a missing current or voltage is handled as by the EKF (hold
the current with inflated noise, drop the voltage row). SOC is clamped to [0, 1] and the scales
to [0.2, 5] after each step, as a guard (the covariance is left as it is).

The first SOC reading initialises the state (:meth:`SocFusedEKF.start`): ``SOC = z_soc -
b_soc0`` with the variance ``sigma_b0^2 + sigma_z^2`` and the covariance ``-sigma_b0^2`` with the
bias (the limit of an uninformative SOC prior), so the guess the estimator was reset with does
not leak into the estimate; until a reading arrives the guess is the prior, as for the EKF.

What the fused filter cannot tell apart: a SOC-signal bias from an OCV offset of the true pack
(``ocv_offset_v``): both are a constant voltage residual at the SOC the reading implies, and the
filter reports ``b_soc`` for either.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from emtmpc.estimation.ekf import FilterConfig, FusedConfig, _check_dt, _check_guess, _KalmanBase, _Model
from emtmpc.model.components import Battery

log = logging.getLogger(__name__)

#: the state's entries
SOC, U1, B_I, B_SOC, K_R, K_C = range(6)
N_STATE = 6
#: the two measurement rows: the terminal voltage, the BMS's SOC signal
ROW_V, ROW_SOC = 0, 1
#: guard on the two scales (a scale outside means a broken filter, not a battery)
SCALE_MIN, SCALE_MAX = 0.2, 5.0


class SocFusedEKF(_KalmanBase):
    """EKF on ``[SOC, U1, b_i, b_soc, k_R, k_C]`` fusing the BMS's SOC signal with current and voltage."""

    name = "fused"
    #: the controller node hands this estimator the status's SOC signal (``soc_true``)
    reads_soc_sensor = True

    def __init__(self, battery: Battery, cfg: FilterConfig, fused: FusedConfig | None = None) -> None:
        self.fused = fused or FusedConfig()
        super().__init__(battery, cfg)

    def reset(self, soc0_guess: float) -> None:
        m, c, f = self.model, self.cfg, self.fused
        kf = _FusedZohEKF(m)
        kf.x = np.array([[_check_guess(soc0_guess)], [c.u1_0_v], [c.bias0_a], [f.soc_bias0], [1.0], [1.0]])
        kf.P = np.diag([c.sigma_soc0 ** 2, c.sigma_u1_0_v ** 2, c.sigma_bias0_a ** 2, f.sigma_soc_bias0 ** 2,
                        f.sigma_resistance_scale0 ** 2, f.sigma_charge_scale0 ** 2])
        kf.F, kf.Q = np.eye(N_STATE), np.zeros((N_STATE, N_STATE))
        self._qd = np.array([c.q_soc_per_sqrt_s, c.q_u1_v_per_sqrt_s, c.q_bias_a_per_sqrt_s,
                             f.q_soc_bias_per_sqrt_s, f.q_resistance_scale_per_sqrt_s,
                             f.q_charge_scale_per_sqrt_s]) ** 2
        self.kf = kf
        self.started = False
        self._reset_counters()
        self.n_soc_missing = 0

    # ------------------------------------------------------------------ steps
    def start(self, soc_reported: float | None) -> float:
        """Initialise SOC from the first reading (module docstring); the SOC estimate.

        Without a finite reading, or once started, the state is left as it is."""
        if soc_reported is None or not math.isfinite(soc_reported) or self.started:
            return self.soc
        kf, f = self.kf, self.fused
        kf.x[SOC, 0] = min(max(float(soc_reported) - kf.x[B_SOC, 0], 0.0), 1.0)
        # SOC = z - b_soc with z independent of the state: cov(SOC, .) = -cov(b_soc, .)
        row = -kf.P[B_SOC, :].copy()
        row[SOC] = kf.P[B_SOC, B_SOC] + f.soc_signal_std ** 2
        kf.P[SOC, :] = row
        kf.P[:, SOC] = row
        self.started = True
        return self.soc

    def step(self, i_meas: float, v_meas: float, valid: bool, dt: float,
             soc_reported: float | None = None) -> float:
        """One predict and the update with what arrived; returns the SOC estimate."""
        dt = _check_dt(dt)
        kf, f = self.kf, self.fused
        u, var_i, v_ok = self._input(i_meas, v_meas, valid)
        self._fill_f_q(kf.F, kf.Q, kf.x, u, dt, var_i)
        kf._dt = dt
        kf.predict(u=u)
        _clamp(kf.x)
        z_soc = None if soc_reported is None or not math.isfinite(soc_reported) else float(soc_reported)
        if z_soc is not None and not self.started:
            return self.start(z_soc)             # the first reading is the prior, not an update
        if z_soc is None:
            self.n_soc_missing += 1
        rows = ([ROW_V] if v_ok else []) + ([ROW_SOC] if z_soc is not None else [])
        if rows:
            var = {ROW_V: self._var_v(kf.x, u, var_i), ROW_SOC: f.soc_signal_std ** 2}
            meas = {ROW_V: float(v_meas) if v_ok else 0.0, ROW_SOC: 0.0 if z_soc is None else z_soc}
            kf.update(np.array([[meas[r]] for r in rows]), self._hjac, self._hx,
                      R=np.diag([var[r] for r in rows]), args=(u, rows), hx_args=(u, rows))
            _clamp(kf.x)
        return float(kf.x[SOC, 0])

    # ------------------------------------------------------------------ model
    def _fill_f_q(self, F: np.ndarray, Q: np.ndarray, x: np.ndarray, u: float, dt: float, var_i: float) -> None:
        """``F = df/dx`` and ``Q`` at the prior state, in place (module docstring)."""
        m = self.model
        soc, b, k_r, k_c = x[SOC, 0], x[B_I, 0], x[K_R, 0], x[K_C, 0]
        i = u - b
        a = math.exp(-dt / m.tau)
        r1, dr1 = m.r1.both(soc)
        k = dt / m.cap
        F[SOC, B_I] = -k_c * k
        F[SOC, K_C] = i * k
        F[U1, SOC] = k_r * dr1 * (1.0 - a) * i
        F[U1, U1] = a
        F[U1, B_I] = -k_r * r1 * (1.0 - a)
        F[U1, K_R] = r1 * (1.0 - a) * i
        g = np.zeros(N_STATE)
        g[SOC], g[U1] = k_c * k, k_r * r1 * (1.0 - a)
        Q[:, :] = var_i * np.outer(g, g)
        Q[np.diag_indices(N_STATE)] += self._qd * dt

    def _var_v(self, x: np.ndarray, u: float, var_i: float) -> float:
        m = self.model
        soc, i, k_r = x[SOC, 0], u - x[B_I, 0], x[K_R, 0]
        r0 = m.r0.value(soc)
        r_b = r0 + m.r1.value(soc)
        return m.var_v + (k_r * r0) ** 2 * var_i + (self.fused.voltage_model_rel_std * r_b * i) ** 2

    def _hjac(self, x: np.ndarray, u: float, rows: list[int]) -> np.ndarray:
        H = np.zeros((len(rows), N_STATE))
        m = self.model
        soc, i, k_r = x[SOC, 0], u - x[B_I, 0], x[K_R, 0]
        for j, r in enumerate(rows):
            if r == ROW_V:
                _, docv = m.ocv.both(soc)
                r0, dr0 = m.r0.both(soc)
                H[j, SOC] = docv + k_r * dr0 * i
                H[j, U1] = 1.0
                H[j, B_I] = -k_r * r0
                H[j, K_R] = r0 * i
            else:
                H[j, SOC] = H[j, B_SOC] = 1.0
        return H

    def _hx(self, x: np.ndarray, u: float, rows: list[int]) -> np.ndarray:
        return np.array([[_voltage(self.model, x, u) if r == ROW_V else x[SOC, 0] + x[B_SOC, 0]] for r in rows])

    # ------------------------------------------------------------------ state
    @property
    def x(self) -> np.ndarray:
        return self.kf.x[:, 0].copy()

    @property
    def soc_bias(self) -> float:
        """The estimated bias of the BMS's SOC signal (reading minus true SOC)."""
        return float(self.kf.x[B_SOC, 0])

    @property
    def soc_bias_std(self) -> float:
        return math.sqrt(max(float(self.kf.P[B_SOC, B_SOC]), 0.0))

    @property
    def resistance_scale(self) -> float:
        """The estimated true resistance over the calibrated one."""
        return float(self.kf.x[K_R, 0])

    @property
    def capacity_scale(self) -> float:
        """The estimated true capacity over the calibrated one (``1 / k_C``)."""
        return 1.0 / float(self.kf.x[K_C, 0])


def _voltage(m: _Model, x: np.ndarray, u: float) -> float:
    soc = x[SOC, 0]
    return m.ocv.value(soc) + x[U1, 0] + x[K_R, 0] * m.r0.value(soc) * (u - x[B_I, 0])


class _FusedZohEKF(ExtendedKalmanFilter):
    """filterpy's EKF (dim 6, up to 2 measurements) with the exact ZOH state propagation."""

    P: np.ndarray

    def __init__(self, model: _Model) -> None:
        super().__init__(dim_x=N_STATE, dim_z=2)
        self._model = model
        self._dt = 1.0

    def predict_x(self, u: float = 0) -> None:
        x, m, dt = self.x, self._model, self._dt
        soc, i, k_r = x[SOC, 0], float(u) - x[B_I, 0], x[K_R, 0]
        a = math.exp(-dt / m.tau)
        x[U1, 0] = a * x[U1, 0] + k_r * m.r1.value(soc) * (1.0 - a) * i
        x[SOC, 0] = soc + x[K_C, 0] * i * dt / m.cap


def _clamp(x: np.ndarray) -> None:
    x[SOC, 0] = min(max(x[SOC, 0], 0.0), 1.0)
    for j in (K_R, K_C):
        x[j, 0] = min(max(x[j, 0], SCALE_MIN), SCALE_MAX)
