"""One run specification: :class:`RunSpec`, frozen and validated.

A spec names everything a closed-loop run depends on: cycle, vehicle (and overrides of its
parameters), AHP preset (or explicit weights per pattern), strategy and its options, objective,
estimator, preview, horizon, plant options, seed. :func:`emtmpc.sim.loop.simulate` runs one;
the CLI builds them, the CAN processes load them from a file, sweeps generate them. A spec
serialises to TOML or JSON and back losslessly, and :meth:`RunSpec.spec_hash` is stable (the
SHA-256 of its canonical JSON, defaults included).

Names (``reference``, ``heavy_tracked``, ``paper``, ``mpc``) resolve to shipped files; a path
works in their place.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator

from emtmpc.config import _Frozen, format_validation, read_toml
from emtmpc.errors import ConfigError

Weights3 = tuple[Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)],
                 Annotated[float, Field(ge=0)]]
PATTERN_KEYS = ("low", "medium", "high")


class PlantTruth(_Frozen):
    """How the true plant differs from the vehicle config the controller was calibrated on.

    Every entry reaches the plant node alone (:func:`emtmpc.sim.plant.true_context`); the
    controller side keeps the spec's vehicle (and ``vehicle_overrides``, which change both).
    The defaults are the identity. Bounds: a scale is > 0 (0 or below is refused, the field
    named) and at most the upper bound given, chosen to keep the true vehicle a valid config
    (docs/robustness.md).
    """

    battery_capacity_scale: Annotated[float, Field(gt=0, le=2)] = 1.0    # C_b x (ageing < 1)
    battery_resistance_scale: Annotated[float, Field(gt=0, le=5)] = 1.0  # R_b(SOC) x (ageing > 1)
    ocv_offset_v: Annotated[float, Field(ge=-100, le=100)] = 0.0         # V_oc(SOC) + offset [V]
    #: the whole fuel map x (fuel power and fuel rate at every operating point)
    fuel_rate_scale: Annotated[float, Field(gt=0, le=1.5)] = 1.0
    mass_scale: Annotated[float, Field(gt=0, le=3)] = 1.0                # vehicle mass x (payload)
    #: the electric load the plant draws x; the status still reports the nominal demand
    electric_load_scale: Annotated[float, Field(gt=0, le=5)] = 1.0
    #: added to the SOC the BMS's SOC signal reports (read by estimators "truth" and "fused")
    soc_sensor_bias: Annotated[float, Field(ge=-0.2, le=0.2)] = 0.0

    @property
    def changes_physics(self) -> bool:
        """Whether the true plant's physics differ from the calibrated vehicle's (the SOC
        sensor's bias does not: the true-plant DP is then the nominal one)."""
        return any(getattr(self, f) != PlantTruth.model_fields[f].default
                   for f in PlantTruth.model_fields if f != "soc_sensor_bias")


class PlantSpec(_Frozen):
    """Options of the software plant (see :mod:`emtmpc.sim.plant`)."""

    engine_lag: bool = False        # first-order engine-speed dynamics (tau_speed of the engine)
    #: 1-RC Thevenin battery; None: on with a Kalman filter (the battery the filter is built
    #: for), off with the ideal SOC sensor (then a DP replay reproduces the DP exactly)
    rc_battery: bool | None = None
    sensor_noise: bool = False      # battery sensor noise, bias, quantisation, dropouts
    torque_grid_points: Annotated[int, Field(ge=3, le=2001)] = 121
    #: the plant's own safe policy when no valid command arrives: the last command is held for
    #: this many stages, then the engine runs at safe_speed_rpm with the torque the plant allows
    hold_stages: Annotated[int, Field(ge=0, le=100)] = 2
    safe_speed_rpm: Annotated[float, Field(gt=0, le=10000)] = 3000.0
    #: ``[plant.truth]``: the true plant's scales and offsets (None: the plant is the
    #: controller's model; ``{}``: the same, but the run reports its true-plant DP reference)
    truth: PlantTruth | None = None


class RunSpec(_Frozen):
    """Everything one closed-loop run depends on (see the module docstring)."""

    cycle: str = "reference"
    vehicle: str = "heavy_tracked"
    #: dotted vehicle-config keys to replace, e.g. {"battery.capacity_ah": 300}; a list for the
    #: list-valued keys (``engine.full_load_torque_nm``)
    vehicle_overrides: dict[str, float | int | bool | str | list[float | int | str]] = Field(default_factory=dict)
    ahp: str = "paper"
    #: explicit weights per pattern instead of the preset's, e.g. {"low": [0.5, 0.3, 0.2], ...}
    ahp_weights: dict[Literal["low", "medium", "high"], Weights3] | None = None
    patterns: str = "default"
    strategy: str = "rule"
    objective: Literal["paper", "fuel"] = "paper"
    estimator: Literal["truth", "ekf", "ukf", "fused"] = "truth"
    estimator_config: str = "default"
    #: auto: the oracle strategies (dp, dp-fuel, mpc-oracle) get the perfect preview, every
    #: causal strategy the predicted one (built from the demands received so far)
    preview: Literal["auto", "perfect", "predicted"] = "auto"
    #: preview (and MPC) horizon [stages]; None: mpc.horizon if given, else 20
    horizon: Annotated[int, Field(ge=1, le=500)] | None = None
    plant: PlantSpec = PlantSpec()
    seed: Annotated[int, Field(ge=0)] = 0
    soc0: Annotated[float, Field(gt=0, lt=1)] | None = None          # plant's initial SOC
    soc0_guess: Annotated[float, Field(ge=0, le=1)] | None = None    # estimator's initial SOC
    rule_config: str = "rule"     # thresholds of the rule strategy and of the one fallback
    mpc_config: str = "mpc"
    #: MPCConfig overrides; a list for the list-valued keys (``price_gain_values = [3000.0]``)
    mpc: dict[str, float | int | bool | str | list[float | int | str]] = Field(default_factory=dict)
    dp: dict[str, float | int | str] = Field(default_factory=dict)   # DPSettings overrides
    causal: str = ""              # an exported causal cost-to-go (emt dp --export-causal)
    name: str = ""                # the run's label (default: the strategy)

    @field_validator("vehicle_overrides", "mpc", "dp", mode="before")
    @classmethod
    def _dotted(cls, v: Any) -> Any:
        """TOML's ``[vehicle_overrides] battery.soc0 = 0.6`` (or ``[mpc.osqp] max_iter = 200``)
        is a nested table: the same keys, dotted."""
        if not isinstance(v, dict):
            return v
        out: dict[str, Any] = {}

        def walk(prefix: str, node: dict) -> None:
            for k, x in node.items():
                if isinstance(x, dict):
                    walk(f"{prefix}{k}.", x)
                else:
                    out[f"{prefix}{k}"] = x

        walk("", v)
        return out

    @field_validator("strategy")
    @classmethod
    def _known_strategy(cls, v: str) -> str:
        from emtmpc.control import known_strategies

        known = known_strategies()
        if v not in known:
            raise ValueError(f"unknown strategy {v!r}{_nearest(v, known)}; known: {', '.join(known)}")
        return v

    @field_validator("soc0")
    @classmethod
    def _soc0_in_window(cls, v: float | None, info: ValidationInfo) -> float | None:
        """The plant's initial SOC lies inside the vehicle's SOC window (strictly, as the vehicle
        config's own soc0 must): a run started outside it would spend its first stages there."""
        if v is None:
            return v
        from emtmpc.config import load_vehicle

        vehicle = info.data.get("vehicle", "heavy_tracked")
        overrides = dict(info.data.get("vehicle_overrides") or {})
        given = overrides.pop("battery.soc0", None)
        if given is not None and float(given) != float(v):
            raise ValueError(f"soc0 = {v} and vehicle_overrides battery.soc0 = {given} disagree; give one")
        try:
            bat = load_vehicle(vehicle, overrides or None).battery
        except ConfigError:
            return v          # the vehicle itself is bad: building the run names that
        if not bat.soc_min < v < bat.soc_max:
            raise ValueError(f"outside the SOC window ({bat.soc_min:g}, {bat.soc_max:g}) of "
                             f"vehicle {vehicle}: need battery.soc_min {bat.soc_min:g} < soc0 < "
                             f"battery.soc_max {bat.soc_max:g}")
        return v

    @model_validator(mode="after")
    def _check(self) -> RunSpec:
        h = self.mpc.get("horizon")
        if isinstance(h, list):     # a list where a number belongs: MPCConfig names the key
            raise ValueError(f"mpc.horizon = {h}: need one whole number of stages, not a list")
        if h is not None and self.horizon is not None and int(h) != self.horizon:
            raise ValueError(f"horizon={self.horizon} and mpc.horizon={h} disagree; give one")
        truth = self.plant.truth
        if truth is not None and truth.soc_sensor_bias != 0 and self.estimator not in ("truth", "fused"):
            raise ValueError(f"plant.truth.soc_sensor_bias = {truth.soc_sensor_bias} biases the SOC "
                             f"signal that estimators 'truth' and 'fused' read, but the estimator is "
                             f"{self.estimator!r}, which reads only current and voltage (its sensor "
                             f"errors are the estimator config's [sensors], e.g. current_bias_a)")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def effective_horizon(self) -> int:
        if self.horizon is not None:
            return self.horizon
        h = self.mpc.get("horizon", 20)
        return int(h) if not isinstance(h, list) else 20     # a list is refused by _check

    @property
    def label(self) -> str:
        return self.name or self.strategy

    @property
    def preview_kind(self) -> str:
        if self.preview != "auto":
            return self.preview
        from emtmpc.control import strategy

        return "perfect" if strategy(self.strategy).oracle else "predicted"

    @property
    def rc_battery(self) -> bool:
        rc = self.plant.rc_battery
        return self.estimator != "truth" if rc is None else rc

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain data, defaults included, None left out (TOML has no null)."""
        return self.model_dump(mode="json", exclude_none=True)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def spec_hash(self) -> str:
        """SHA-256 (hex) of the canonical JSON: equal specs have equal hashes across runs."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    def replace(self, **changes: Any) -> RunSpec:
        """A validated copy with ``changes`` (dotted keys such as ``plant.engine_lag`` or
        ``mpc.horizon`` reach into nested fields)."""
        return spec_from_dict(apply_dotted(self.to_dict(), changes), where="spec")

    @classmethod
    def load(cls, path: str | Path) -> RunSpec:
        """Read a spec from a ``.toml`` or ``.json`` file (one clear ConfigError on bad input)."""
        path = Path(path)
        if path.suffix == ".json":
            try:
                data = json.loads(path.read_text())
            except OSError as exc:
                raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{path}: not valid JSON: {exc}") from None
        else:
            data = read_toml(path)
        return spec_from_dict(data, where=str(path))


def _nearest(name: str, choices: list[str]) -> str:
    import difflib

    close = difflib.get_close_matches(name, choices, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def spec_from_dict(data: dict[str, Any], where: str = "spec") -> RunSpec:
    """Validate ``data`` as a RunSpec; a ConfigError naming ``where``, the key and the value."""
    try:
        return RunSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation(where, exc, data, RunSpec)) from None


def apply_dotted(data: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``data`` with dotted keys replaced: ``plant.engine_lag`` sets ``data["plant"]["engine_lag"]``;
    ``mpc.*``, ``dp.*`` and ``vehicle_overrides.*`` set one entry of those dicts (a vehicle key
    itself is dotted: ``vehicle_overrides.battery.capacity_ah``)."""
    out = json.loads(json.dumps(data))
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if head in ("mpc", "dp", "vehicle_overrides", "ahp_weights") and rest:
            out.setdefault(head, {})
            if out[head] is None:
                out[head] = {}
            out[head][rest] = value
        elif rest:
            node = out.setdefault(head, {})
            parts = rest.split(".")
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = value
        else:
            out[key] = value
    return out
