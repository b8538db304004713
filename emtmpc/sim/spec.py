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

from pydantic import Field, ValidationError, field_validator, model_validator

from emtmpc.config import _Frozen, format_validation, read_toml
from emtmpc.errors import ConfigError

Weights3 = tuple[Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)],
                 Annotated[float, Field(ge=0)]]
PATTERN_KEYS = ("low", "medium", "high")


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


class RunSpec(_Frozen):
    """Everything one closed-loop run depends on (see the module docstring)."""

    cycle: str = "reference"
    vehicle: str = "heavy_tracked"
    #: dotted vehicle-config keys to replace, e.g. {"battery.capacity_ah": 300}
    vehicle_overrides: dict[str, float | int | bool | str] = Field(default_factory=dict)
    ahp: str = "paper"
    #: explicit weights per pattern instead of the preset's, e.g. {"low": [0.5, 0.3, 0.2], ...}
    ahp_weights: dict[Literal["low", "medium", "high"], Weights3] | None = None
    patterns: str = "default"
    strategy: str = "rule"
    objective: Literal["paper", "fuel"] = "paper"
    estimator: Literal["truth", "ekf", "ukf"] = "truth"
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
    mpc: dict[str, float | int | bool | str] = Field(default_factory=dict)  # MPCConfig overrides
    dp: dict[str, float | int | str] = Field(default_factory=dict)   # DPSettings overrides
    causal: str = ""              # an exported causal cost-to-go (emt dp --export-causal)
    name: str = ""                # the run's label (default: the strategy)

    @field_validator("strategy")
    @classmethod
    def _known_strategy(cls, v: str) -> str:
        from emtmpc.control import known_strategies

        known = known_strategies()
        if v not in known:
            raise ValueError(f"unknown strategy {v!r}{_nearest(v, known)}; known: {', '.join(known)}")
        return v

    @model_validator(mode="after")
    def _check(self) -> "RunSpec":
        h = self.mpc.get("horizon")
        if h is not None and self.horizon is not None and int(h) != self.horizon:
            raise ValueError(f"horizon={self.horizon} and mpc.horizon={h} disagree; give one")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def effective_horizon(self) -> int:
        if self.horizon is not None:
            return self.horizon
        return int(self.mpc.get("horizon", 20))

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

    def replace(self, **changes: Any) -> "RunSpec":
        """A validated copy with ``changes`` (dotted keys such as ``plant.engine_lag`` or
        ``mpc.horizon`` reach into nested fields)."""
        return spec_from_dict(apply_dotted(self.to_dict(), changes), where="spec")

    @classmethod
    def load(cls, path: str | Path) -> "RunSpec":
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
