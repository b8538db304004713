"""The receding-horizon MPC (docs/mpc.md), one module per part:

* :mod:`~emtmpc.control.mpc.controller` — :class:`MPCController` and its factories;
  :mod:`.config` its config and the terminal cost's interface;
* :mod:`~emtmpc.control.mpc.convexify` — each step's stage costs on the decision grid, their lower
  convex hulls, the terminal cost's hull (one compiled pass, :mod:`.envelope_batch`; the numpy
  reference path, :mod:`.envelope`);
* :mod:`~emtmpc.control.mpc.qp` — the QP's variable layout and matrices (OSQP, cvxpy);
* :mod:`~emtmpc.control.mpc.chainqp` — the exact chain solver; :mod:`.qpsolve` the status policy
  over it and OSQP;
* :mod:`~emtmpc.control.mpc.command` — from the plan's first increment to a real decision;
* :mod:`~emtmpc.control.mpc.terminal` — the SOC terminal costs (oracle V*, causal per-pattern
  cost-to-go, none; the causal one is fitted offline by :mod:`emtmpc.calibration.costtogo`).

What other packages use is exported here; the modules are the package's own business.
"""

from emtmpc.control.mpc.config import MPCConfig, OSQPSettings, load_mpc_config
from emtmpc.control.mpc.controller import (
    MPCController,
    MPCOptions,
    MPCOracleOptions,
    MPCStats,
    make_causal_mpc,
    make_oracle_mpc,
)
from emtmpc.control.mpc.terminal import CausalTerminal, OracleTerminal, ZeroTerminal

__all__ = ["CausalTerminal", "MPCConfig", "MPCController", "MPCOptions", "MPCOracleOptions", "MPCStats",
           "OSQPSettings", "OracleTerminal", "ZeroTerminal", "load_mpc_config", "make_causal_mpc",
           "make_oracle_mpc"]
