"""DP replay: the DP's optimal policy as a :class:`~emtmpc.control.base.Controller`.

At step k and the observed SOC it takes the decision that minimises stage cost plus the
interpolated cost-to-go V*(k+1, .) (the DP's own Bellman step, at the off-grid SOC), so a
replay through the closed loop is the DP's forward rollout, and it stays optimal-in-feedback
when the plant or the estimate differs from the model.
"""

from __future__ import annotations

import logging

from emtmpc.control.base import Observation, Preview
from emtmpc.messages import Command

log = logging.getLogger(__name__)


class DPReplay:
    name = "dp"

    def __init__(self, solution) -> None:
        self.solution = solution

    def reset(self, soc0: float) -> None:
        return None

    def step(self, obs: Observation, preview: Preview) -> Command:
        k = min(obs.k, self.solution.problem.n - 1)
        w_e, t_e = self.solution.decision(k, obs.soc)
        return Command(w_e=w_e, t_e=t_e, source="dp")


def make_dp_replay(setup, options: dict | None = None) -> DPReplay:
    """Solve the DP on the cycle under test (the setup's declared oracle input; or reuse
    ``options['solution']``) and replay it. The DP minimises the run's objective: V of eq (16)
    under ``paper``, fuel alone under ``fuel`` (``options['mode']`` overrides)."""
    from dp_offline import DPSettings, run

    options = dict(options or {})
    solution = options.get("solution")
    if solution is None:
        ctx = setup.require_oracle("dp")
        settings = options.get("settings")
        if settings is None:
            objective = options.get("objective", getattr(setup, "objective", "paper"))
            mode = options.get("mode", "fuel" if objective == "fuel" else "multi")
            settings = DPSettings(**{**options.get("dp", {}), "mode": mode})
        solution = run(ctx, settings, progress=options.get("progress"))
    replay = DPReplay(solution)
    replay.name = options.get("name", "dp" if solution.problem.settings.mode == "multi" else "dp-fuel")
    return replay


def make_dp_fuel_replay(setup, options: dict | None = None) -> DPReplay:
    """The DP of mode ``fuel`` (the fuel-optimal benchmark) replayed."""
    return make_dp_replay(setup, {**(options or {}), "mode": "fuel"})
