"""Controllers and their registry.

Every strategy implements :class:`~emtmpc.control.base.Controller`. A strategy is built by name
with :func:`make_controller` from a :class:`~emtmpc.context.StrategyContext` and an options
dict. Built-in strategies register here; heavy or optional ones are registered *lazily* as
``"module:function"`` strings (:data:`LAZY_CONTROLLERS`) and imported on first use, so that a
strategy whose module is missing or broken gives one clear :class:`~emtmpc.errors.ConfigError`
("strategy 'mpc' is not available: ...") instead of a traceback, and importing this package
stays cheap.
"""

from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING, Any, Callable

from emtmpc.control.base import Controller, Observation, Preview
from emtmpc.errors import ConfigError
from emtmpc.messages import Command

if TYPE_CHECKING:
    from emtmpc.control.setup import ControllerSetup

log = logging.getLogger(__name__)

Factory = Callable[["ControllerSetup", dict], Controller]

#: name -> factory(ctx, options) of the strategies registered so far
CONTROLLERS: dict[str, Factory] = {}

#: name -> "module:function" of strategies imported on demand (the lead's DP replay and MPC)
LAZY_CONTROLLERS: dict[str, str] = {
    "dp": "emtmpc.control.replay:make_dp_replay",
    "dp-fuel": "emtmpc.control.replay:make_dp_fuel_replay",
    "mpc": "emtmpc.control.mpc.controller:make_causal_mpc",
    "mpc-oracle": "emtmpc.control.mpc.controller:make_oracle_mpc",
    "ecms": "emtmpc.control.ecms:make_ecms",
    "rule-paper": "emtmpc.control.rule:make_rule_paper",
}

#: strategies that read the cycle under test (the declared oracle input of their setup)
ORACLE_STRATEGIES = frozenset({"dp", "dp-fuel", "mpc-oracle"})


def register_controller(name: str, factory: Factory) -> None:
    """Register (or replace) the factory of strategy ``name``."""
    if not name or not isinstance(name, str):
        raise ConfigError(f"strategy name {name!r} must be a non-empty string")
    CONTROLLERS[name] = factory
    LAZY_CONTROLLERS.pop(name, None)


def known_strategies() -> list[str]:
    """Every registered or lazily registered strategy name, sorted."""
    return sorted(set(CONTROLLERS) | set(LAZY_CONTROLLERS))


def _resolve(name: str) -> Factory:
    if name in CONTROLLERS:
        return CONTROLLERS[name]
    if name not in LAZY_CONTROLLERS:
        import difflib

        close = difflib.get_close_matches(name, known_strategies(), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown strategy {name!r}{hint} (known: {', '.join(known_strategies())})")
    target = LAZY_CONTROLLERS[name]
    module_name, _, func_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"strategy {name!r} is not available: module {module_name} cannot be "
                          f"imported ({exc})") from None
    factory = getattr(module, func_name, None)
    if factory is None:
        raise ConfigError(f"strategy {name!r} is not available: {module_name} has no "
                          f"function {func_name}")
    if name in CONTROLLERS:          # the module registered itself on import
        return CONTROLLERS[name]
    CONTROLLERS[name] = factory
    return factory


def is_available(name: str) -> tuple[bool, str]:
    """``(True, "")`` if strategy ``name`` can be built, else ``(False, reason)``."""
    try:
        _resolve(name)
    except ConfigError as exc:
        return False, str(exc)
    return True, ""


def make_controller(name: str, setup: "ControllerSetup", **options: Any) -> Controller:
    """Build strategy ``name`` from ``setup``; ConfigError naming the strategy on any failure."""
    factory = _resolve(name)
    try:
        return factory(setup, dict(options))
    except ImportError as exc:   # a dependency of the strategy is missing or not written yet
        raise ConfigError(f"strategy {name!r} is not available: {exc}") from None


def _make_rule(setup: "ControllerSetup", options: dict) -> Controller:
    from emtmpc.control.rule import make_rule

    return make_rule(setup, options)


register_controller("rule", _make_rule)

__all__ = ["CONTROLLERS", "LAZY_CONTROLLERS", "ORACLE_STRATEGIES", "Command", "Controller", "Observation", "Preview",
           "is_available", "known_strategies", "make_controller", "register_controller"]
