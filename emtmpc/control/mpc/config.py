"""The MPC's configuration (configs/controllers/mpc.toml, every field explained there) and the
terminal cost's interface: what the controller's parts (:mod:`.convexify`, :mod:`.qpsolve`,
:mod:`.controller`) all read, kept apart from them so that none of them imports another for it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol

import numpy as np
from pydantic import Field

from emtmpc.config import _Frozen, load_with_overrides
from emtmpc.resources import resolve


class Terminal(Protocol):
    """The SOC terminal cost the MPC convexifies (:mod:`~emtmpc.control.mpc.terminal`,
    :class:`~emtmpc.control.mpc.price.PricedTerminal`): its values at the horizon's end."""

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray: ...


class OSQPSettings(_Frozen):
    """OSQP's settings for ``solver = "osqp"`` (configs/controllers/mpc.toml gives the reasons)."""

    eps_abs: Annotated[float, Field(gt=0, le=1)] = 3e-3       # per-mille SOC
    eps_rel: Annotated[float, Field(ge=0, le=1)] = 3e-3
    max_iter: Annotated[int, Field(ge=1, le=100_000)] = 120
    polishing: bool = False
    warm_starting: bool = True
    adaptive_rho: bool = True
    #: >= 1: OSQP's 0 adapts rho on measured time, which makes a simulated run depend on the clock
    adaptive_rho_interval: Annotated[int, Field(ge=1, le=100_000)] = 25
    verbose: bool = False


#: a price search's gain grid: at least one value (an empty axis has nothing to search)
_SearchGains = Annotated[list[Annotated[float, Field(ge=0, le=1e9)]], Field(min_length=1)]


class MPCConfig(_Frozen):
    """The receding-horizon MPC; every field is explained in configs/controllers/mpc.toml.

    The bounds are what the formulation can mean, not tuning advice: grids need two points per
    axis for a hull, a horizon is 1..500 stages (500 s: past that the preview is noise and the
    QP's size grows for nothing), and the quadratic weights must stay positive for the QP to be
    strictly convex."""

    horizon: Annotated[int, Field(ge=1, le=500)] = 20
    n_speed: Annotated[int, Field(ge=2, le=201)] = 11
    n_torque: Annotated[int, Field(ge=2, le=201)] = 15
    n_speed_cmd: Annotated[int, Field(ge=2, le=401)] = 19
    n_torque_cmd: Annotated[int, Field(ge=2, le=401)] = 21
    #: per-mille SOC per 1 s step; eq (11) at the battery's power limits is ~1.1
    u_range_permille: Annotated[float, Field(gt=0, le=20)] = 1.2
    n_segments: Annotated[int, Field(ge=1, le=64)] = 8
    n_terminal_segments: Annotated[int, Field(ge=1, le=256)] = 12
    cost_scale: Annotated[float, Field(gt=0, le=1e6)] = 100.0
    shortfall_penalty_per_kw: Annotated[float, Field(ge=0, le=1e6)] = 10.0
    slack_penalty: Annotated[float, Field(gt=0, le=1e9)] = 100.0
    #: acts only under a real-time clock (the CAN HIL); 60 s is far beyond any stage period
    time_budget_ms: Annotated[float, Field(gt=0, le=60_000)] = 50.0
    terminal: Literal["priced", "causal", "oracle", "none"] = "priced"
    causal_file: str = ""
    blend_weights: bool = False
    fit_exclude_end_s: Annotated[float, Field(ge=0, le=100_000)] = 300.0
    #: the priced terminal's price law: A-ECMS's PI law, the time-to-go law or the
    #: charge-balance law (price.py)
    price_law: Literal["pi", "time-to-go", "balance"] = "pi"
    #: the charge-balance law's residual gains and largest offset to search
    price_balance_gain_values: _SearchGains = [3e3, 1e4, 3e4]  # noqa: RUF012 -- pydantic copies defaults
    price_offset_max: Annotated[float, Field(ge=0, le=2)] = 0.3
    #: the charge-balance law's T0: the training rate's weight in seconds of the run's own driving
    #: (inf: the training rate alone)
    price_balance_prior_s: Annotated[float, Field(gt=0)] = math.inf
    #: the priced terminal keeps the shape's own rise of the price from SOC_0 (price.py)
    price_shape_soc: bool = False
    #: the charge-balance law's gain caps to search (per unit SOC; empty: no cap)
    price_balance_cap_values: list[Annotated[float, Field(gt=0, le=1e6)]] = [25.0]  # noqa: RUF012 -- pydantic copies defaults
    price_gain_values: _SearchGains = [1e4, 3e4]  # noqa: RUF012 -- pydantic copies defaults
    price_tau_min_values: Annotated[list[Annotated[float, Field(gt=0, le=1e6)]], Field(min_length=1)] = [120.0]  # noqa: RUF012 -- pydantic copies defaults
    price_tau_default_s: Annotated[float, Field(gt=0, le=1e6)] = 1500.0
    #: the time-to-go law's gain caps to search (per unit SOC; empty: no cap)
    price_gain_cap_values: list[Annotated[float, Field(gt=0, le=1e6)]] = []  # noqa: RUF012 -- pydantic copies defaults
    reg: Annotated[float, Field(gt=0, le=1e3)] = 0.01
    reg_u: Annotated[float, Field(gt=0, le=1e3)] = 1.0
    solver: Literal["chain", "osqp"] = "chain"
    command: Literal["exact", "nearest"] = "exact"
    #: docs/mpc.md, "The last 0.1 %": the states' strict-convexity weight centred at the step's
    #: SOC ("soc") or at SOC_0 ("soc0", the earlier form); the terminal beyond the SOC window
    #: continued by its edge tangent ("tangent") or held flat ("hold", np.interp's, earlier);
    #: a finite cycle's end stops the horizon ("stop") or is held ("hold", earlier)
    reg_centre: Literal["soc", "soc0"] = "soc"
    terminal_edge: Literal["tangent", "hold"] = "tangent"
    cycle_end: Literal["stop", "hold"] = "stop"
    accept_max_iter: bool = True
    accept_prim_res: Annotated[float, Field(ge=0, le=1e3)] = 1e-2
    accept_dual_res: Annotated[float, Field(ge=0, le=1e9)] = 1.0
    slope_cap: Annotated[float, Field(gt=0, le=1e6)] = 100.0
    fast_model: bool = True
    osqp: OSQPSettings = OSQPSettings()


def load_mpc_config(name_or_path: str | Path = "mpc", **overrides: Any) -> MPCConfig:
    """The MPC config file, then ``overrides`` (``horizon=8``; nested keys dotted:
    ``**{"osqp.max_iter": 200}`` or ``osqp={"max_iter": 200}``). Any bad value or unknown key
    is one :class:`ConfigError`."""
    return load_with_overrides(MPCConfig, resolve("controllers", name_or_path), overrides)
