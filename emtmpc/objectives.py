"""Objectives of the comprehensive cost (paper §3.2, §4.3) and their per-pattern weights."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from emtmpc.errors import AHPError, ConfigError, EmtError

if TYPE_CHECKING:
    from emtmpc.config import Objective
    from emtmpc.model.emt import OperatingPoint
    from emtmpc.units import Floats

# --------------------------------------------------------------------------------------------
# Weights of V = a1*J1 + a2*J2 + a3*J3 as a function of vehicle speed (paper §3.3, eq 15)
# --------------------------------------------------------------------------------------------


def blended_weights(speed_kmh: object, weights: dict[str, object], low_max_kmh: float = 35.0,
                    medium_max_kmh: float = 60.0, width_kmh: float = 0.0) -> np.ndarray:
    """Objective weights at ``speed_kmh``, vectorised: returns shape ``speed.shape + (3,)``.

    ``weights`` maps ``"low"``, ``"medium"``, ``"high"`` to a weight vector of 3 (as from
    :func:`emtmpc.ahp.pattern_weights`); each must be nonnegative and sum to 1 within 1e-6.

    Pattern boundaries (paper §3.3: low 0-35 km/h, medium 35-60 km/h, high above 60 km/h),
    with ``width_kmh = 0`` a step:

    * low    for ``|v| <  low_max_kmh``,
    * medium for ``low_max_kmh <= |v| <= medium_max_kmh``,
    * high   for ``|v| >  medium_max_kmh``

    (the paper gives 35 to both low and medium and says "higher than 60" for high; this
    function gives both shared boundary speeds to medium). The speed is taken by magnitude:
    reversing at 10 km/h is low-speed driving.

    With ``width_kmh > 0`` the weights change linearly from one pattern's vector to the
    next's over ``[bound - width/2, bound + width/2]`` (the midpoint, exactly at the bound,
    gets the mean of the two). The result is ``(1 - t1) w_low + (t1 - t2) w_medium + t2 w_high``
    with the ramps ``t1 >= t2`` in [0, 1]: a convex combination, so the weights stay
    nonnegative and sum to 1 for any width -- if the two ramps overlap
    (``width > medium_max - low_max``) the medium vector is never reached in full.
    """
    v = np.abs(np.asarray(speed_kmh, dtype=float))
    if not np.all(np.isfinite(v)):
        bad = np.flatnonzero(~np.isfinite(v.ravel()))[0]
        raise EmtError(f"speed_kmh has a non-finite value {v.ravel()[bad]} at flat index {bad}")
    if not (np.isfinite(low_max_kmh) and np.isfinite(medium_max_kmh)
            and 0 < low_max_kmh < medium_max_kmh):
        raise ConfigError(f"pattern bounds must satisfy 0 < low_max_kmh < medium_max_kmh, got "
                          f"low_max_kmh={low_max_kmh}, medium_max_kmh={medium_max_kmh}")
    if not (np.isfinite(width_kmh) and width_kmh >= 0):
        raise ConfigError(f"blend width_kmh must be >= 0, got {width_kmh}")

    vec = {}
    for name in ("low", "medium", "high"):
        if name not in weights:
            raise AHPError(f"weights has no entry {name!r} (has: {', '.join(map(str, weights))})")
        w = np.asarray(weights[name], dtype=float)
        if w.shape != (3,):
            raise AHPError(f"weights[{name!r}] must have shape (3,), got {w.shape}")
        if not np.all(np.isfinite(w)) or w.min() < 0:
            raise AHPError(f"weights[{name!r}] = {w.tolist()} must be finite and >= 0")
        if abs(w.sum() - 1.0) > 1e-6:
            raise AHPError(f"weights[{name!r}] sums to {w.sum():.9g}; must be 1 within 1e-6")
        vec[name] = w

    if width_kmh == 0:
        t1 = (v >= low_max_kmh).astype(float)
        t2 = (v > medium_max_kmh).astype(float)
    else:
        with np.errstate(over="ignore"):   # a tiny width overflows to +-inf: clipped to a step
            t1 = np.clip((v - low_max_kmh) / width_kmh + 0.5, 0.0, 1.0)
            t2 = np.clip((v - medium_max_kmh) / width_kmh + 0.5, 0.0, 1.0)
    c_low, c_med, c_high = 1.0 - t1, t1 - t2, t2
    return (c_low[..., None] * vec["low"] + c_med[..., None] * vec["medium"]
            + c_high[..., None] * vec["high"])


# --------------------------------------------------------------------------------------------
# Objectives J1..J3 (paper eq 3-5), normalised forms (12)-(14) and the comprehensive V (15)/(16)
# --------------------------------------------------------------------------------------------


def j1_max(obj: Objective) -> float:
    """Denominator of eq (12): fuel_max + gamma1 dSOC_max + gamma2 (SOC - SOC_0)^2_max."""
    return obj.fuel_max_g_s + obj.gamma1_g * obj.dsoc_max + obj.gamma2_g * obj.soc_dev_max ** 2


def objectives(fuel_rate: Floats, dsoc: Floats, soc: Floats, p_emax: Floats, p_smax: Floats, p_d: Floats,
               p_amax: Floats, p_bmax: Floats, p_c: Floats, obj: Objective, soc0: float, dt: float = 1.0,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw objectives (J1 in g/s-equivalent, J2 and J3 in W) of eq (3)-(5), vectorised.

    ``dsoc`` is the SOC change over the stage of length ``dt``; eq (3) is written for 1 s
    stages, so ``gamma1 * dsoc / dt`` is used (identical for dt = 1 s). ``soc`` is the SOC at the
    start of the stage.
    """
    fuel_rate = np.asarray(fuel_rate, dtype=float)
    soc = np.asarray(soc, dtype=float)
    j1 = fuel_rate + obj.gamma1_g * np.asarray(dsoc, dtype=float) / dt + obj.gamma2_g * (soc - soc0) ** 2
    j2 = np.asarray(p_emax) + np.asarray(p_smax) - np.asarray(p_d)
    j3 = np.asarray(p_amax) + np.asarray(p_bmax) + np.asarray(p_smax) - np.asarray(p_c)
    return j1, j2, j3


def normalised(fuel_rate: Floats, dsoc: Floats, soc: Floats, p_emax: Floats, p_smax: Floats, p_d: Floats,
               p_amax: Floats, p_bmax: Floats, p_c: Floats, obj: Objective, soc0: float, dt: float = 1.0,
               ) -> np.ndarray:
    """Normalised objectives J1bar, J2bar, J3bar of eq (12)-(14), stacked on the last axis."""
    j1, j2, j3 = objectives(fuel_rate, dsoc, soc, p_emax, p_smax, p_d, p_amax, p_bmax, p_c, obj, soc0, dt)
    j1n = j1 / j1_max(obj)
    j2n = -j2 / (np.asarray(p_emax) + np.asarray(p_smax))
    j3n = -j3 / (np.asarray(p_amax) + np.asarray(p_bmax) + np.asarray(p_smax))
    return np.stack(np.broadcast_arrays(j1n, j2n, j3n), axis=-1)


def normalised_from_point(op: OperatingPoint, soc: Floats, obj: Objective, soc0: float,
                          dt: float = 1.0) -> np.ndarray:
    """Normalised objectives of an :class:`~emtmpc.model.emt.OperatingPoint` (demand P_d)."""
    return normalised(op.fuel_rate, op.dsoc, soc, op.p_emax, op.p_smax, op.p_d_demand,
                      op.p_amax, op.p_bmax, op.p_c, obj, soc0, dt)


def comprehensive(jn: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """V = alpha . Jbar (eq 15/16); ``weights`` broadcast against ``jn`` on the last axis."""
    return np.sum(np.asarray(jn) * np.asarray(weights), axis=-1)
