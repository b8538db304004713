"""The messages exchanged by the plant node and the controller node (one neutral module).

Both sides import this module and nothing of each other. Each message maps one-to-one onto a
CAN message of ``configs/can/emt.dbc`` (the CAN link encodes them with cantools). SI units
inside: m/s, rad/s, N, W, A, V, s.

Timing (docs/hil.md): at stage ``k`` the plant node sends a :class:`PlantStatus` with what the
vehicle's sensors read at ``t_k`` and the driver's demand for the stage ``[t_k, t_k + dt]``; the
controller node answers with the :class:`Command` for that stage (and a
:class:`ControllerDiag`); the plant applies it over the stage. The battery measurement in
status ``k`` is the one taken over stage ``k - 1`` (none at ``k = 0``: ``batt_valid`` False).
"""

from __future__ import annotations

from dataclasses import dataclass

#: command sources, in the order of their CAN code (EMS_Diag.Source)
SOURCES = ("", "rule", "qp", "dp", "ecms", "fallback-shift", "fallback-rule", "fallback-idle",
           "plant-safe", "hold")


@dataclass(frozen=True)
class DriverDemand:
    """The driver interface's request for the current stage (what the ECU is told)."""

    v: float            # stage mean speed [m/s]
    a: float            # acceleration over the stage [m/s^2]
    force: float        # tractive force at the sprockets [N]
    p_d: float          # driving power demand [W] (force * v)
    p_c: float          # on-board electric demand [W]
    grade_pct: float    # road grade [%] (inclinometer)
    resistance_coeff: float  # terrain rolling-resistance coefficient (terrain selector)


@dataclass(frozen=True)
class PlantStatus:
    """What the vehicle's sensors and driver interface give the ECU at the start of stage ``k``."""

    k: int              # stage counter
    t: float            # time at the start of the stage [s]
    v: float            # measured vehicle speed at t_k [m/s]
    w_e: float          # measured engine speed [rad/s]
    w_a: float          # measured machine A speed [rad/s]
    w_b: float          # measured machine B speed [rad/s]
    i_batt: float       # measured battery current over the last stage [A], discharge > 0
    v_batt: float       # measured battery terminal voltage over the last stage [V]
    batt_valid: bool    # the battery measurement is valid (False at k = 0 and on sensor dropout)
    speed_valid: bool   # the speed measurements are valid
    demand: DriverDemand
    #: the plant's true SOC, sent only when the run declares the ideal SOC sensor (estimator
    #: "truth"): an explicit oracle input, never read by a Kalman filter
    soc_true: float | None = None


@dataclass(frozen=True)
class Command:
    """The model's two free decisions; T_A and T_B follow in the plant (docs/model.md)."""

    w_e: float           # engine speed request [rad/s]
    t_e: float           # engine torque request [N*m]
    source: str = ""     # who produced it, e.g. "rule", "qp", "fallback-shift", "fallback-rule"
    k: int = -1          # the stage it is for (set by the controller node)


@dataclass(frozen=True)
class ControllerDiag:
    """The controller node's own record of a step (diagnostics, not used for control)."""

    k: int
    soc_est: float       # SOC estimate the decision used
    pattern: int         # causal driving pattern (0 low, 1 medium, 2 high)
    step_time_s: float   # wall time of the strategy's step [s]
    source: str          # source of the command sent


@dataclass(frozen=True)
class ControlReply:
    """What a link returns for one status: the command (None: nothing arrived in time) and the
    controller's diagnostics (None where the link does not carry them)."""

    command: Command | None
    diag: ControllerDiag | None = None
