"""Unit conversions: the one place where edge units (kW, rpm, km/h, ...) become SI."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from typing import TypeAlias

    import numpy as np
    import numpy.typing as npt

    # A quantity the vectorised model code takes: a scalar or an array, broadcast elementwise.
    Floats: TypeAlias = float | np.ndarray

# A scalar or a float array: each conversion returns what it is given.
F = TypeVar("F", float, "npt.NDArray[np.float64]")

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
RAD_S_TO_RPM = 1.0 / RPM_TO_RAD_S
KMH_TO_M_S = 1.0 / 3.6
M_S_TO_KMH = 3.6
KW = 1000.0


def rpm_to_rad_s(n: F) -> F:
    return n * RPM_TO_RAD_S


def rad_s_to_rpm(w: F) -> F:
    return w * RAD_S_TO_RPM


def kmh_to_m_s(v: F) -> F:
    return v * KMH_TO_M_S


def m_s_to_kmh(v: F) -> F:
    return v * M_S_TO_KMH


def kw_to_w(p: F) -> F:
    return p * KW


def w_to_kw(p: F) -> F:
    return p / KW


def fuel_g_to_l(fuel_g: float, density_kg_l: float) -> float:
    return fuel_g / 1000.0 / density_kg_l
