"""What a strategy is built from: the ECU's calibration, and the one declared oracle input.

:class:`ControllerSetup` is everything an ECU would be flashed with before the vehicle moves: the
vehicle model and its configuration, the pattern division, the AHP weights per pattern, the
rule-based fallback's thresholds, the objective, the stage length, and the **calibration
artifacts** its strategy declared it needs (:class:`CalibrationArtifact`: the tuned A-ECMS
parameters, the causal cost-to-go). It holds no drive-cycle arrays and no plant.

The calibration is *prepared* offline, from whole cycles, by :mod:`emtmpc.calibration` (which
this package never imports): a strategy's options model says what it needs (the ``Need`` records
below), the calibration computes or loads the artifacts, and the setup carries them to the
factory. The records are defined here, on the ECU's side, as an ECU defines the format of the
data it is flashed with; the tool that produces them lives above it.

The only way a strategy sees the cycle under test is :class:`OracleInput`, which a run declares
explicitly for the strategies that need it (``dp`` replay, ``mpc-oracle``, the perfect preview):
the stages of the cycle under test and, for the DP-based ones, the DP solution of that cycle.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    from emtmpc.config import PatternConfig, VehicleConfig
    from emtmpc.control.rule import RuleConfig
    from emtmpc.cycles import Stages
    from emtmpc.model.emt import EMTModel

Objective = Literal["paper", "fuel"]


# ---------------------------------------------------------------------- artifacts
def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def _freeze_data(data: Mapping[str, Any]) -> Mapping[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, np.ndarray):
            v = np.array(v, copy=True)
            v.setflags(write=False)
        out[str(k)] = v
    return MappingProxyType(out)


def data_digest(data: Mapping[str, Any]) -> str:
    """SHA-256 of an artifact's values: arrays by dtype, shape and bytes, the rest as JSON."""
    h = hashlib.sha256()
    for k in sorted(data):
        v = data[k]
        h.update(k.encode())
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(_canonical(v).encode())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class CalibrationArtifact:
    """One piece of calibration, frozen and content-hashed.

    ``inputs`` names what it was computed from by content hash (the training cycles' stages, the
    vehicle configuration, the weights, the settings); ``code`` is the digest of the source that
    computed it; ``key`` (SHA-256 of kind, format, inputs and code) is its identity and its cache
    file name; ``digest`` the SHA-256 of its values ``data`` (floats, strings, read-only arrays).
    """

    kind: str
    format: str
    inputs: Mapping[str, Any]
    code: str
    data: Mapping[str, Any]
    key: str = ""
    digest: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", MappingProxyType(json.loads(_canonical(dict(self.inputs)))))
        object.__setattr__(self, "data", _freeze_data(self.data))
        if not self.key:
            object.__setattr__(self, "key", artifact_key(self.kind, self.format, self.inputs, self.code))
        if not self.digest:
            object.__setattr__(self, "digest", data_digest(self.data))

    def header(self) -> dict[str, Any]:
        """Everything but the values (JSON-able): what a report or a log names."""
        return {"kind": self.kind, "format": self.format, "key": self.key, "digest": self.digest,
                "code": self.code, "inputs": json.loads(_canonical(dict(self.inputs)))}


def artifact_key(kind: str, format: str, inputs: Mapping[str, Any], code: str) -> str:
    """The identity of an artifact: SHA-256 (24 hex digits) of kind, format, inputs and code."""
    blob = _canonical({"kind": kind, "format": format, "inputs": dict(inputs), "code": code})
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


# ---------------------------------------------------------------------- needs
@dataclass(frozen=True)
class ECMSTuningNeed:
    """The A-ECMS parameters (s0, kp, ki), tuned on ``train`` (None: the shipped cycles that are
    not the cycle under test) with the search of ``config`` (an ECMSConfig)."""

    config: Any
    train: tuple[str, ...] | None = None
    kind: str = "ecms-tuning"


@dataclass(frozen=True)
class PriceTuningNeed:
    """The time-to-go price law's (s0, gain, tau_min, gain_cap) for the MPC's priced terminal,
    tuned on ``train`` (None: the shipped cycles that are not the cycle under test) by A-ECMS's
    tuner and criterion (``config``, an ECMSConfig) over ``gains`` x ``tau_mins`` x ``caps``."""

    config: Any
    gains: tuple[float, ...]
    tau_mins: tuple[float, ...]
    tau_default_s: float
    caps: tuple[float, ...] = ()
    train: tuple[str, ...] | None = None
    kind: str = "price-tuning"


@dataclass(frozen=True)
class BalanceTuningNeed:
    """The charge-balance price law's (offset, gain, tau_min, gain_cap) and training SOC rate
    r(p) for the MPC's priced terminal (:class:`emtmpc.control.mpc.price.BalanceParams`), tuned on
    ``train`` (None: the shipped cycles that are not the cycle under test) by A-ECMS's tuner and
    criterion (``config``) over ``gains`` x ``tau_mins`` x ``caps`` and offsets up to
    ``offset_max``, with the training rate's weight ``prior_s``."""

    config: Any
    gains: tuple[float, ...]
    tau_mins: tuple[float, ...]
    tau_default_s: float
    caps: tuple[float, ...] = ()
    offset_max: float = 0.3
    train: tuple[str, ...] | None = None
    prior_s: float = math.inf
    kind: str = "balance-tuning"


@dataclass(frozen=True)
class CostToGoNeed:
    """The causal per-pattern cost-to-go, fitted from the DPs of ``train`` (None: the shipped
    cycles that are not the cycle under test), or loaded from an exported ``file``."""

    fit_exclude_end_s: float = 300.0
    train: tuple[str, ...] | None = None
    file: str = ""
    kind: str = "causal-costtogo"


@dataclass(frozen=True)
class OracleDPNeed:
    """The DP solution of the cycle under test (an oracle input): mode ``multi`` (V of eq 16)
    or ``fuel``, with DP settings ``overrides`` (sorted key/value pairs)."""

    mode: Literal["multi", "fuel"] = "multi"
    overrides: tuple[tuple[str, Any], ...] = ()
    kind: str = "oracle-dp"


Need = ECMSTuningNeed | PriceTuningNeed | BalanceTuningNeed | CostToGoNeed | OracleDPNeed


# ---------------------------------------------------------------------- oracle, setup
@dataclass(frozen=True, eq=False)
class OracleInput:
    """The declared non-causal input: the stages of the cycle under test (the perfect preview)
    and, for the DP-based oracle strategies, that cycle's DP solution (duck-typed: an object with
    ``value``, ``problem`` and ``decision(k, soc)``, from :mod:`dp_offline`)."""

    stages: Stages
    stages_hash: str
    solution: Any = None
    solution_artifact: CalibrationArtifact | None = None

    def require_solution(self, strategy: str) -> Any:
        from emtmpc.errors import ConfigError

        if self.solution is None:
            raise ConfigError(f"strategy {strategy!r} needs the DP solution of the cycle under test "
                              "(calibration 'oracle-dp'), which this setup does not carry")
        return self.solution


@dataclass(frozen=True, eq=False)
class ControllerSetup:
    """The calibration a controller node is built from (no cycle arrays, no plant)."""

    vehicle_cfg: VehicleConfig
    model: EMTModel
    pattern_cfg: PatternConfig
    ahp_weights: dict[str, np.ndarray]      # {"low": (3,), "medium": (3,), "high": (3,)}
    rule_cfg: RuleConfig                  # thresholds of the one rule-based fallback
    dt: float
    vehicle_name: str = "heavy_tracked"
    ahp_name: str = "paper"
    objective: Objective = "paper"
    cycle_name: str = ""                    # name of the cycle under test (a label, never its data)
    #: the calibration artifacts the strategy declared, by kind ("ecms-tuning", "causal-costtogo")
    calibration: Mapping[str, CalibrationArtifact] = field(default_factory=dict)
    oracle: OracleInput | None = None

    @property
    def soc0(self) -> float:
        return float(self.model.battery.soc0)

    def require_oracle(self, strategy: str) -> OracleInput:
        """The oracle input, or a ConfigError naming the strategy that needs it."""
        from emtmpc.errors import ConfigError

        if self.oracle is None:
            raise ConfigError(f"strategy {strategy!r} needs the oracle input (the cycle under "
                              f"test), which this run does not provide")
        return self.oracle

    def artifact(self, kind: str, strategy: str) -> CalibrationArtifact:
        """The calibration artifact ``kind``, or a ConfigError naming the strategy that needs it."""
        from emtmpc.errors import ConfigError

        art = self.calibration.get(kind)
        if art is None:
            raise ConfigError(f"strategy {strategy!r} needs the calibration {kind!r}, which this "
                              "setup does not carry (emtmpc.calibration.prepare makes it)")
        return art
