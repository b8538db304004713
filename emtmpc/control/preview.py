"""Preview providers: the demand over the controller's horizon, index 0 = the current stage.

Both providers have one method, ``get(k, seen) -> Preview``, where ``seen`` is the cycle's
:class:`~emtmpc.cycles.Stages` sliced to ``[:k+1]`` by the loop: stages up to and including
the current one (the driver's request of stage ``k`` is known when the decision is taken).

* :class:`PerfectPreview` (oracle) holds the whole cycle from construction and returns stages
  ``k .. k+H-1``, padded by repeating the last stage beyond the end of the cycle.
* :class:`PredictedPreview` (causal) sees only ``seen``. It never receives the future: the
  causality is structural, not a promise. Stage 0 of the preview is the current stage as given;
  stages 1..H-1 are a forecast (see ``configs/controllers/preview.toml`` for the model and the
  choice of its two parameters).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Protocol

import numpy as np
from pydantic import Field

from emtmpc.config import PatternConfig, _Frozen, load_model
from emtmpc.control.base import Preview
from emtmpc.cycles import Stages
from emtmpc.errors import ConfigError
from emtmpc.model.longitudinal import Longitudinal
from emtmpc.patterns import classify_offline
from emtmpc.resources import resolve
from emtmpc.units import M_S_TO_KMH


class PreviewConfig(_Frozen):
    """Parameters of the predicted preview (see configs/controllers/preview.toml)."""

    window_s: Annotated[float, Field(ge=1, le=3600)] = 60.0   # mean speed over the last window_s
    tau_s: Annotated[float, Field(gt=0, le=3600)] = 20.0      # decay time constant towards it


def load_preview_config(name_or_path: str | Path = "preview") -> PreviewConfig:
    return load_model(PreviewConfig, resolve("controllers", name_or_path))


class PreviewProvider(Protocol):
    horizon: int

    def get(self, k: int, seen: Stages) -> Preview:
        """Preview for stage ``k``; ``seen`` = stages ``[:k+1]``."""


def slice_stages(stages: Stages, stop: int) -> Stages:
    """The stages ``[:stop]`` (views, read-only)."""
    return Stages(dt=stages.dt, v=stages.v[:stop], a=stages.a[:stop], f=stages.f[:stop],
                  grade_pct=stages.grade_pct[:stop], p_c=stages.p_c[:stop],
                  force=stages.force[:stop], p_d=stages.p_d[:stop], pattern=stages.pattern[:stop])


def _check_horizon(horizon: int) -> int:
    if not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ConfigError(f"preview horizon = {horizon!r}: must be an integer >= 1")
    return int(horizon)


class PerfectPreview:
    """Oracle preview: the true stages ``k .. k+H-1`` (the last stage repeated past the end)."""

    source = "perfect"

    def __init__(self, stages: Stages, horizon: int) -> None:
        self.stages = stages
        self.horizon = _check_horizon(horizon)

    def get(self, k: int, seen: Stages | None = None) -> Preview:
        s = self.stages
        idx = np.minimum(np.arange(k, k + self.horizon), s.n - 1)
        return Preview(v=s.v[idx], a=s.a[idx], force=s.force[idx], p_d=s.p_d[idx],
                       p_c=s.p_c[idx], pattern=s.pattern[idx].astype(np.int8), dt=float(s.dt),
                       source=self.source)


class PredictedPreview:
    """Causal preview from the stages seen so far (``[:k+1]``) only.

    Stage 0: the current stage exactly. Stages ``j >= 1``: mean speed of the exponential
    ``v(s) = v_mean + (v_now - v_mean) exp(-s/tau)`` over the stage (``s`` measured from the
    end of the current stage, ``v_now`` the speed there), the acceleration from its end points,
    resistance coefficient, grade and electric demand of the current stage held, force and
    power from the longitudinal model, pattern by the offline rule on the predicted speed.
    """

    source = "predicted"

    def __init__(self, horizon: int, longitudinal: Longitudinal, cfg: PreviewConfig | None = None,
                 patterns: PatternConfig | None = None) -> None:
        self.horizon = _check_horizon(horizon)
        self.longitudinal = longitudinal
        self.cfg = cfg or PreviewConfig()
        self.patterns = patterns or PatternConfig()

    def get(self, k: int, seen: Stages) -> Preview:
        if seen.n != k + 1:
            raise ConfigError(f"predicted preview at stage {k} was given {seen.n} stages; it must "
                              f"see exactly the stages 0..{k} (past and current)")
        dt = float(seen.dt)
        n_win = max(1, round(self.cfg.window_s / dt))
        v_k, a_k = float(seen.v[k]), float(seen.a[k])
        v_now = max(v_k + 0.5 * a_k * dt, 0.0)          # speed at the end of the current stage
        v_mean = float(np.mean(seen.v[max(0, k + 1 - n_win):k + 1]))
        h = self.horizon
        # end points s_j = j dt of future stage j = 1..H-1 span [(j-1) dt, j dt]
        e = np.exp(-np.arange(h) * dt / self.cfg.tau_s)           # e[j] = exp(-j dt / tau)
        u = v_mean + (v_now - v_mean) * e                          # speed at s = j dt
        coef = self.cfg.tau_s / dt * (1.0 - math.exp(-dt / self.cfg.tau_s))
        vm = v_mean + (v_now - v_mean) * e[:-1] * coef             # stage means, j = 1..H-1
        acc = np.diff(u) / dt
        f = np.full(h - 1, float(seen.f[k]))
        grade = np.full(h - 1, float(seen.grade_pct[k]))
        force = self.longitudinal.force(vm, acc, f, grade)
        v = np.concatenate(([v_k], vm))
        a = np.concatenate(([a_k], acc))
        force = np.concatenate(([float(seen.force[k])], np.asarray(force, dtype=float)))
        p_d = np.concatenate(([float(seen.p_d[k])], force[1:] * vm))
        p_c = np.full(h, float(seen.p_c[k]))
        pattern = classify_offline(v * M_S_TO_KMH, self.patterns)
        pattern[0] = seen.pattern[k]
        return Preview(v=v, a=a, force=force, p_d=p_d, p_c=p_c, pattern=pattern, dt=dt,
                       source=self.source)
