"""Typed, validated, frozen configuration loaded from TOML.

Every model forbids unknown keys and is frozen after loading. Validation errors are turned into
one :class:`~emtmpc.errors.ConfigError` line naming the file, the key, the value and the limit.
Config keys carry their unit (``_kw``, ``_rpm``, ...); :mod:`emtmpc.units` converts to SI, and
the model classes read SI properties only.
"""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from emtmpc.errors import ConfigError
from emtmpc.resources import resolve

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Frac = Annotated[float, Field(gt=0, le=1)]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _increasing(name: str, xs: tuple[float, ...] | list[float]) -> None:
    if len(xs) < 2:
        raise ValueError(f"{name} needs at least 2 points, got {len(xs)}")
    if any(b <= a for a, b in itertools.pairwise(xs)):
        raise ValueError(f"{name} must be strictly increasing, got {list(xs)}")


class VehicleBody(_Frozen):
    mass_kg: Annotated[float, Field(gt=1000, le=200000)]
    rotating_mass_factor: Annotated[float, Field(ge=1.0, le=2.0)]
    sprocket_radius_m: Annotated[float, Field(gt=0.1, le=1.0)]
    final_drive_ratio: Annotated[float, Field(gt=0.5, le=50)]
    final_drive_efficiency: Frac
    drag_coeff: Annotated[float, Field(ge=0, le=3)]
    frontal_area_m2: Annotated[float, Field(ge=0, le=30)]
    air_density_kg_m3: Annotated[float, Field(gt=0, le=2)] = 1.2
    gravity_m_s2: Annotated[float, Field(gt=9, le=10.5)] = 9.81
    max_speed_kmh: Annotated[float, Field(gt=0, le=150)]
    max_accel_m_s2: Annotated[float, Field(gt=0, le=10)]
    max_decel_m_s2: Annotated[float, Field(gt=0, le=15)]


class Engine(_Frozen):
    n_idle_rpm: Annotated[float, Field(gt=0, le=3000)]
    n_max_rpm: Annotated[float, Field(gt=0, le=10000)]
    full_load_speed_rpm: tuple[float, ...]
    full_load_torque_nm: tuple[Annotated[float, Field(gt=0)], ...]
    fuel_lhv_mj_kg: Annotated[float, Field(gt=30, le=50)]
    willans_e_max: Annotated[float, Field(gt=0.1, lt=0.7)]
    willans_e_quad: Annotated[float, Field(ge=0, lt=0.5)]
    willans_n_opt_rpm: Pos
    friction_c1_w_per_rad_s: NonNeg
    friction_c2_w_per_rad_s2: NonNeg
    speed_time_constant_s: Annotated[float, Field(gt=0, le=10)] = 0.5

    @model_validator(mode="after")
    def _check(self) -> Engine:
        _increasing("full_load_speed_rpm", self.full_load_speed_rpm)
        if len(self.full_load_torque_nm) != len(self.full_load_speed_rpm):
            raise ValueError(f"full_load_torque_nm has {len(self.full_load_torque_nm)} points, "
                             f"full_load_speed_rpm has {len(self.full_load_speed_rpm)}; they must match")
        if not self.n_idle_rpm < self.n_max_rpm:
            raise ValueError(f"n_idle_rpm={self.n_idle_rpm} must be below n_max_rpm={self.n_max_rpm}")
        lo, hi = self.full_load_speed_rpm[0], self.full_load_speed_rpm[-1]
        if self.n_idle_rpm < lo or self.n_max_rpm > hi:
            raise ValueError(f"full-load curve covers {lo}-{hi} rpm but the speed range is "
                             f"{self.n_idle_rpm}-{self.n_max_rpm} rpm")
        return self


class Planetary(_Frozen):
    ring_sun_ratio: Annotated[float, Field(gt=1.2, le=5)]
    engine_carrier_ratio: Annotated[float, Field(gt=0.2, le=5)]


class Machine(_Frozen):
    t_max_nm: Pos
    p_max_kw: Pos
    n_max_rpm: Pos
    gear_ratio: Annotated[float, Field(gt=0.1, le=20)] = 1.0
    loss_copper_w_per_nm2: NonNeg
    loss_iron_w_per_rad_s: NonNeg
    loss_windage_w_per_rad_s3: NonNeg
    loss_const_w: NonNeg


class Battery(_Frozen):
    capacity_ah: Annotated[float, Field(gt=1, le=2000)]
    ocv_soc: tuple[Annotated[float, Field(ge=0, le=1)], ...]
    ocv_v: tuple[Pos, ...]
    r_soc: tuple[Annotated[float, Field(ge=0, le=1)], ...]
    r_internal_ohm: tuple[Annotated[float, Field(gt=0, le=5)], ...]
    rc_r1_fraction: Annotated[float, Field(ge=0, lt=1)]
    rc_tau_s: Pos
    p_discharge_max_kw: Pos
    p_charge_max_kw: Pos
    i_max_a: Pos
    soc_min: Annotated[float, Field(ge=0, lt=1)]
    soc_max: Annotated[float, Field(gt=0, le=1)]
    soc0: Annotated[float, Field(ge=0, le=1)]

    @model_validator(mode="after")
    def _check(self) -> Battery:
        _increasing("ocv_soc", self.ocv_soc)
        _increasing("r_soc", self.r_soc)
        if len(self.ocv_v) != len(self.ocv_soc):
            raise ValueError(f"ocv_v has {len(self.ocv_v)} points, ocv_soc {len(self.ocv_soc)}")
        if len(self.r_internal_ohm) != len(self.r_soc):
            raise ValueError(f"r_internal_ohm has {len(self.r_internal_ohm)} points, r_soc {len(self.r_soc)}")
        if not self.soc_min < self.soc0 < self.soc_max:
            raise ValueError(f"need soc_min < soc0 < soc_max, got {self.soc_min}, {self.soc0}, {self.soc_max}")
        if self.ocv_soc[0] > self.soc_min or self.ocv_soc[-1] < self.soc_max:
            raise ValueError(f"ocv table covers SOC {self.ocv_soc[0]}-{self.ocv_soc[-1]}, "
                             f"narrower than the window {self.soc_min}-{self.soc_max}")
        return self


class Electric(_Frozen):
    p_loss_const_kw: NonNeg
    p_loss_load_fraction: Annotated[float, Field(ge=0, lt=0.5)]


class Objective(_Frozen):
    gamma1_g: float = -12500.0
    gamma2_g: NonNeg = 2000.0
    fuel_max_g_s: Pos = 72.0
    dsoc_max: Pos = 0.001
    soc_dev_max: Pos = 0.3
    diesel_density_kg_l: Annotated[float, Field(gt=0.6, lt=1.0)] = 0.835
    #: P_emax of J2: "full_load" (the paper's external characteristic at n_e) or "deliverable"
    #: (capped by the torque machine A can react; docs/model.md §8)
    engine_reserve: Literal["full_load", "deliverable"] = "full_load"


class VehicleConfig(_Frozen):
    vehicle: VehicleBody
    engine: Engine
    planetary: Planetary
    machine_a: Machine
    machine_b: Machine
    battery: Battery
    electric: Electric
    objective: Objective


class PatternConfig(_Frozen):
    """Driving-pattern division (paper §3.3) and the causal classifier."""
    low_max_kmh: Pos = 35.0
    medium_max_kmh: Pos = 60.0
    window_s: Annotated[float, Field(ge=1, le=600)] = 10.0
    hysteresis_kmh: Annotated[float, Field(ge=0, le=20)] = 3.0
    min_dwell_s: Annotated[float, Field(ge=0, le=600)] = 5.0
    blend_width_kmh: Annotated[float, Field(ge=0, le=20)] = 0.0

    @model_validator(mode="after")
    def _check(self) -> PatternConfig:
        if not self.low_max_kmh < self.medium_max_kmh:
            raise ValueError(f"low_max_kmh={self.low_max_kmh} must be below medium_max_kmh={self.medium_max_kmh}")
        return self


M = TypeVar("M", bound=BaseModel)


def _allowed_keys(model: type[BaseModel] | None, loc: tuple) -> list[str]:
    """Field names of the (nested) model that holds the key at ``loc``."""
    import typing

    for key in loc[:-1]:
        if model is None:
            return []
        field = model.model_fields.get(str(key))
        if field is None:
            return []
        ann = field.annotation
        cand = [a for a in (ann, *typing.get_args(ann)) if isinstance(a, type) and issubclass(a, BaseModel)]
        model = cand[0] if cand else None
    return sorted(model.model_fields) if model is not None else []


def format_validation(where: str | Path, exc: ValidationError, data: dict[str, Any],
                      model: type[BaseModel] | None = None) -> str:
    """One line for a pydantic error: where, the key, the value, what is wrong and the limit;
    for an unknown key, the allowed keys and the nearest one."""
    import difflib

    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"])
    value: Any = data
    for key in err["loc"]:
        try:
            value = value[key]
        except (KeyError, IndexError, TypeError):
            value = err.get("input")
            break
    msg = err["msg"]
    extra = f"; {len(exc.errors()) - 1} more error(s)" if len(exc.errors()) > 1 else ""
    if err["type"] == "extra_forbidden":
        allowed = _allowed_keys(model, tuple(err["loc"]))
        name = str(err["loc"][-1])
        close = difflib.get_close_matches(name, allowed, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        listing = f" Allowed keys: {', '.join(allowed)}." if allowed else ""
        return f"{where}: unknown key '{loc}' (value {value!r}){hint}{listing}{extra}"
    if err["type"] == "missing":
        return f"{where}: missing key '{loc}'{extra}"
    if not err["loc"]:       # a check across keys (a model validator): its message names them
        return f"{where}: {msg.removeprefix('Value error, ')}{extra}"
    ctx = err.get("ctx") or {}
    limit = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in ("gt", "ge", "lt", "le"))
    limit_s = f" (allowed: {limit})" if limit else ""
    return f"{where}: key '{loc}' = {value!r}: {msg}{limit_s}{extra}"


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def load_model(model: type[M], path: str | Path, data: dict[str, Any] | None = None) -> M:
    """Validate ``data`` (or the TOML at ``path``) against ``model``; one-line error on failure."""
    data = read_toml(Path(path)) if data is None else data
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation(path, exc, data, model)) from None


def _blame_override(where: str, prefix: str, exc: ValidationError, overrides: dict[str, Any],
                    model: type[BaseModel]) -> str | None:
    """The one line for an error caused by an override: ``where`` (the user's spec file, or
    "override"), the key as the user wrote it (``prefix`` + dotted key), the user's value and the
    limit. None when the error is not in an override (the base file itself is wrong)."""
    import difflib

    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"])
    mine = [k for k in overrides if loc == k or loc.startswith(f"{k}.") or str(k).startswith(f"{loc}.")]
    if not mine:
        return None
    key = str(mine[0])
    value = overrides[mine[0]]
    shown = prefix + (loc if loc.startswith(key) and loc != key else key)
    if loc != key and loc.startswith(f"{key}.") and isinstance(value, dict):
        for part in loc[len(key) + 1:].split("."):        # a dict override: the inner value
            value = value.get(part, value) if isinstance(value, dict) else value
    extra = f"; {len(exc.errors()) - 1} more error(s)" if len(exc.errors()) > 1 else ""
    if err["type"] == "extra_forbidden":
        allowed = _allowed_keys(model, tuple(err["loc"]))
        close = difflib.get_close_matches(str(err["loc"][-1]), allowed, n=1)
        hint = (f"; did you mean '{prefix}{'.'.join([*map(str, err['loc'][:-1]), close[0]])}'?" if close
                else f"; allowed: {', '.join(allowed)}" if allowed else "")
        return f"{where}: unknown key '{shown}' (value {value!r}){hint}{extra}"
    ctx = err.get("ctx") or {}
    limit = ", ".join(f"{k} {v}" for k, v in ctx.items() if k in ("gt", "ge", "lt", "le"))
    limit_s = f" (allowed: {limit})" if limit else ""
    return f"{where}: key '{shown}' = {value!r}: {err['msg']}{limit_s}{extra}"


def load_with_overrides(model: type[M], path: Path, overrides: dict[str, Any], *,
                        where: str | None = None, prefix: str = "") -> M:
    """The config file at ``path``, then ``overrides`` on top, validated together: one
    :class:`ConfigError` names the key, the value and the limit. A nested key is dotted
    (``osqp.max_iter``), or a dict that changes only the keys it gives (``osqp={...}``).

    An error in an override names ``where`` (the file the user wrote the override in; default
    "override") and the key as the user wrote it (``prefix`` + the key, e.g. ``mpc.horizon``),
    never the shipped file nor keys the user did not set."""
    cfg = load_model(model, path)
    if not overrides:
        return cfg
    where = where or "override"
    data = cfg.model_dump()
    for key, value in overrides.items():
        node = data
        *heads, last = str(key).split(".")
        for head in heads:
            if not isinstance(node.get(head), dict):
                sections = [k for k, v in data.items() if isinstance(v, dict)]
                raise ConfigError(f"{where}: key '{prefix}{key}': '{head}' is not a section "
                                  f"(sections: {', '.join(sections) or 'none'})")
            node = node[head]
        if isinstance(value, dict) and isinstance(node.get(last), dict):
            node[last] = {**node[last], **value}
        else:
            node[last] = value
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        line = _blame_override(where, prefix, exc, overrides, model)
        raise ConfigError(line or format_validation(path, exc, data, model)) from None


def load_vehicle(name_or_path: str | Path = "heavy_tracked",
                 overrides: dict[str, Any] | None = None, *, where: str | None = None,
                 prefix: str = "") -> VehicleConfig:
    """The vehicle config; ``overrides`` replace dotted keys (``battery.capacity_ah``) first.
    An error in an override names ``where`` and ``prefix`` + the key (see
    :func:`load_with_overrides`)."""
    path = resolve("vehicle", name_or_path)
    if not overrides:
        return load_model(VehicleConfig, path)
    where = where or "vehicle override"
    data = read_toml(path)
    for key, value in overrides.items():
        node: Any = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node, dict) or p not in node:
                raise ConfigError(f"{where}: key '{prefix}{key}': no section '{p}'; sections: "
                                  f"{', '.join(sorted(VehicleConfig.model_fields))}")
            node = node[p]
        if len(parts) < 2 or not isinstance(node, dict):
            raise ConfigError(f"{where}: key '{prefix}{key}' must name a key inside a section, "
                              f"e.g. 'battery.capacity_ah'")
        node[parts[-1]] = value
    try:
        return VehicleConfig.model_validate(data)
    except ValidationError as exc:
        line = _blame_override(where, prefix, exc, overrides, VehicleConfig)
        raise ConfigError(line or format_validation(path, exc, data, VehicleConfig)) from None


def load_patterns(name_or_path: str | Path = "default") -> PatternConfig:
    return load_model(PatternConfig, resolve("patterns", name_or_path))


def as_array(xs: list[float]) -> np.ndarray:
    return np.asarray(xs, dtype=float)
