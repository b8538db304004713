"""Controllers and their registry: one typed :class:`StrategyEntry` per strategy.

Every strategy implements :class:`~emtmpc.control.base.Controller` and is built by its entry's
factory ``(ControllerSetup, Options) -> Controller`` from a
:class:`~emtmpc.control.setup.ControllerSetup` and a validated options model (pydantic). The
entry is the only place a strategy is named: the run builder (:mod:`emtmpc.sim.build`), the
sweeps, the CLI's labels and the CAN codec's command-source codes all read it.

Heavy modules are named as ``"module:attribute"`` strings and imported on first use (the lazy
registry of python-can's interfaces), so that a strategy whose module is missing or broken gives
one clear :class:`~emtmpc.errors.ConfigError` ("strategy 'mpc' is not available: ...") instead of
a traceback, and importing this package stays cheap.

Adding a strategy is one module (the controller, its options model, its factory) plus one
:func:`register_strategy` call (``tests/test_registry.py`` does it with a trivial one).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from emtmpc.control.base import Controller, Observation, Preview
from emtmpc.errors import ConfigError
from emtmpc.messages import SOURCES, Command

if TYPE_CHECKING:
    from emtmpc.control.setup import ControllerSetup, Need

log = logging.getLogger(__name__)

Factory = Callable[["ControllerSetup", Any], Controller]
#: from a run spec (duck-typed: emtmpc.sim.spec.RunSpec) to the raw options of the entry's model
SpecOptions = Callable[[Any], dict[str, Any]]


def _no_spec_options(spec: Any) -> dict[str, Any]:
    return {}


@dataclass(frozen=True)
class StrategyEntry:
    """Everything the rest of the code knows about one strategy."""

    name: str
    #: ``(ControllerSetup, Options) -> Controller``, or ``"module:function"`` imported on first use
    factory: Factory | str
    #: the pydantic options model, or ``"module:Class"``; its ``needs(setup)`` (if any) returns
    #: the calibration a run with these options needs
    options: type[BaseModel] | str
    #: reads the cycle under test (its setup gets the declared oracle input, the perfect preview)
    oracle: bool
    #: the command source its commands carry (a name of :data:`emtmpc.messages.SOURCES`, whose
    #: index is the CAN code ``CmdSource``)
    source: str
    #: display label (``{objective}`` is replaced by the objective's description)
    label: str
    #: the calibration kinds it may need ("ecms-tuning", "causal-costtogo", "oracle-dp")
    calibration: tuple[str, ...] = ()
    #: the RunSpec's fields for this strategy, as raw options of the model
    spec_options: SpecOptions = _no_spec_options

    @property
    def source_code(self) -> int:
        """The CAN code of :attr:`source` (``EMS_Command.CmdSource``)."""
        return SOURCES.index(self.source)

    def display_label(self, objective: str = "paper") -> str:
        text = {"paper": "V, the paper", "fuel": "fuel only"}.get(objective, objective)
        return self.label.replace("{objective}", text)

    def options_model(self) -> type[BaseModel]:
        model = _load(self.name, self.options)
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise ConfigError(f"strategy {self.name!r}: options {self.options!r} is not a pydantic model")
        return model

    def factory_function(self) -> Factory:
        return _load(self.name, self.factory)

    def make_options(self, raw: BaseModel | Mapping[str, Any] | None = None, *,
                     where: str = "") -> BaseModel:
        """``raw`` validated by the options model (one ConfigError naming the option)."""
        model = self.options_model()
        if isinstance(raw, model):
            return raw
        data = dict(raw or {})
        try:
            return model.model_validate(data)
        except ValidationError as exc:
            from emtmpc.config import format_validation

            raise ConfigError(format_validation(where or f"strategy {self.name!r} options", exc, data,
                                                model)) from None

    def options_from_spec(self, spec: Any) -> BaseModel:
        """The options of a run spec's strategy, validated through the model."""
        return self.make_options(self.spec_options(spec), where=f"strategy {self.name!r} (from the run spec)")

    def needs(self, setup: ControllerSetup, options: BaseModel) -> tuple[Need, ...]:
        fn = getattr(options, "needs", None)
        return tuple(fn(setup)) if callable(fn) else ()


def _load(strategy: str, target: Any) -> Any:
    if not isinstance(target, str):
        return target
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"strategy {strategy!r} is not available: module {module_name} cannot be "
                          f"imported ({exc})") from None
    value = getattr(module, attr, None)
    if value is None:
        raise ConfigError(f"strategy {strategy!r} is not available: {module_name} has no {attr}")
    return value


#: name -> entry of every registered strategy
REGISTRY: dict[str, StrategyEntry] = {}


def register_strategy(entry: StrategyEntry) -> StrategyEntry:
    """Register (or replace) ``entry``; a ConfigError for a bad name or an unknown source."""
    if not entry.name or not isinstance(entry.name, str):
        raise ConfigError(f"strategy name {entry.name!r} must be a non-empty string")
    if entry.source not in SOURCES or not entry.source:
        raise ConfigError(f"strategy {entry.name!r}: command source {entry.source!r} has no CAN code; "
                          f"choose one of {', '.join(s for s in SOURCES if s)}")
    REGISTRY[entry.name] = entry
    return entry


def unregister_strategy(name: str) -> None:
    REGISTRY.pop(name, None)


def strategy(name: str) -> StrategyEntry:
    """The entry of ``name``; a ConfigError listing the known ones."""
    entry = REGISTRY.get(name)
    if entry is None:
        import difflib

        close = difflib.get_close_matches(name, known_strategies(), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown strategy {name!r}{hint} (known: {', '.join(known_strategies())})")
    return entry


def known_strategies() -> list[str]:
    """Every registered strategy name, sorted."""
    return sorted(REGISTRY)


def oracle_strategies() -> frozenset[str]:
    """The strategies that read the cycle under test (their setup's declared oracle input)."""
    return frozenset(n for n, e in REGISTRY.items() if e.oracle)


def is_available(name: str) -> tuple[bool, str]:
    """``(True, "")`` if strategy ``name`` can be built, else ``(False, reason)``."""
    try:
        entry = strategy(name)
        entry.factory_function()
        entry.options_model()
    except ConfigError as exc:
        return False, str(exc)
    return True, ""


def make_controller(name: str, setup: ControllerSetup,
                    options: BaseModel | Mapping[str, Any] | None = None) -> Controller:
    """Build strategy ``name`` from ``setup`` and ``options`` (a model or a raw dict, validated);
    a ConfigError naming the strategy on any failure."""
    entry = strategy(name)
    factory = entry.factory_function()
    opts = entry.make_options(options)
    try:
        return factory(setup, opts)
    except ImportError as exc:   # a dependency of the strategy is missing
        raise ConfigError(f"strategy {name!r} is not available: {exc}") from None


def label(name: str, objective: str = "paper") -> str:
    """The display label of strategy ``name`` (its own name when it is not registered)."""
    entry = REGISTRY.get(name)
    return entry.display_label(objective) if entry is not None else name


# ---------------------------------------------------------------------- the built-in strategies
def _rule_spec(spec: Any) -> dict[str, Any]:
    return {"config": spec.rule_config}


def _mpc_spec(spec: Any) -> dict[str, Any]:
    return {"config": spec.mpc_config, "overrides": {**spec.mpc, "horizon": spec.effective_horizon},
            "causal_file": spec.causal}


def _dp_spec(spec: Any) -> dict[str, Any]:
    return {"dp": dict(spec.dp)}


for _entry in (
    StrategyEntry("rule", "emtmpc.control.rule:make_rule", "emtmpc.control.rule:RuleOptions",
                  oracle=False, source="rule", label="rule-based (tuned)", spec_options=_rule_spec),
    StrategyEntry("rule-paper", "emtmpc.control.rule:make_rule_paper", "emtmpc.control.rule:RulePaperOptions",
                  oracle=False, source="rule", label="rule-based (the paper's)"),
    StrategyEntry("ecms", "emtmpc.control.ecms:make_ecms", "emtmpc.control.ecms:ECMSOptions",
                  oracle=False, source="ecms", label="A-ECMS", calibration=("ecms-tuning",)),
    StrategyEntry("mpc", "emtmpc.control.mpc.controller:make_causal_mpc",
                  "emtmpc.control.mpc.controller:MPCOptions", oracle=False, source="qp",
                  label="MPC (causal cost-to-go)",
                  calibration=("causal-costtogo", "ecms-tuning", "price-tuning", "oracle-dp"),
                  spec_options=_mpc_spec),
    StrategyEntry("mpc-oracle", "emtmpc.control.mpc.controller:make_oracle_mpc",
                  "emtmpc.control.mpc.controller:MPCOracleOptions", oracle=True, source="qp",
                  label="MPC (oracle V*)", calibration=("oracle-dp",), spec_options=_mpc_spec),
    StrategyEntry("dp", "emtmpc.control.replay:make_dp_replay", "emtmpc.control.replay:DPOptions",
                  oracle=True, source="dp", label="DP ({objective})", calibration=("oracle-dp",),
                  spec_options=_dp_spec),
    StrategyEntry("dp-fuel", "emtmpc.control.replay:make_dp_replay", "emtmpc.control.replay:DPFuelOptions",
                  oracle=True, source="dp", label="DP (fuel only)", calibration=("oracle-dp",),
                  spec_options=_dp_spec),
):
    register_strategy(_entry)

__all__ = ["REGISTRY", "Command", "Controller", "Observation", "Preview", "StrategyEntry", "is_available",
           "known_strategies", "label", "make_controller", "oracle_strategies", "register_strategy", "strategy",
           "unregister_strategy"]
