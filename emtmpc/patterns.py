"""Driving-pattern division (paper §3.3): offline and causal classification by speed.

Three patterns, numbered as in :data:`PATTERN_NAMES`::

    0 low     speed <  low_max_kmh                      (paper: 0-35 km/h)
    1 medium  low_max_kmh <= speed <= medium_max_kmh    (paper: 35-60 km/h)
    2 high    speed >  medium_max_kmh                   (paper: > 60 km/h)

The paper gives the ranges as "0-35", "35-60" and "higher than 60" without saying where the
boundaries themselves belong; here both boundaries belong to *medium*: 35 km/h is medium
(the first speed of the "35-60" range) and 60 km/h is medium (its last speed, since high is
"higher than 60").

:func:`classify_offline` labels a known trace sample by sample (what the paper's DP uses).
:class:`CausalClassifier` decides from past and present samples only, as a controller must
online: it classifies the moving mean of the last ``window_s`` seconds, moves across a boundary
only once the mean has passed it by ``hysteresis_kmh`` and holds a new pattern for at least
``min_dwell_s`` seconds. With ``window_s = dt``, ``hysteresis_kmh = 0`` and ``min_dwell_s = 0``
it reduces to :func:`classify_offline` of the current sample.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from emtmpc.config import PatternConfig
from emtmpc.errors import ConfigError, CycleError

if TYPE_CHECKING:
    from emtmpc.units import Floats

log = logging.getLogger(__name__)

PATTERN_NAMES: tuple[str, str, str] = ("low", "medium", "high")
LOW, MEDIUM, HIGH = 0, 1, 2


def classify_offline(speed_kmh: Floats, cfg: PatternConfig) -> np.ndarray:
    """Pattern (int8: 0 low, 1 medium, 2 high) of each speed [km/h]; boundaries are medium."""
    s = np.asarray(speed_kmh, dtype=float)
    out = np.full(s.shape, MEDIUM, dtype=np.int8)
    out[s < cfg.low_max_kmh] = LOW
    out[s > cfg.medium_max_kmh] = HIGH
    return out


def _classify_one(speed_kmh: float, cfg: PatternConfig) -> int:
    if speed_kmh < cfg.low_max_kmh:
        return LOW
    if speed_kmh > cfg.medium_max_kmh:
        return HIGH
    return MEDIUM


class CausalClassifier:
    """Online pattern classifier that uses past and present samples only.

    Rules, applied at each :meth:`update` to the mean ``m`` of the last ``window_s / dt``
    samples (the current one included):

    * up across the low/medium boundary ``b1`` when ``m >= b1 + h``, down when ``m < b1 - h``;
    * up across the medium/high boundary ``b2`` when ``m > b2 + h``, down when ``m <= b2 - h``
      (with ``h = 0`` these are exactly the offline boundaries); a jump over two patterns is
      allowed when the mean passes both thresholds;
    * after a switch the pattern is held for ``ceil(min_dwell_s / dt)`` samples before the
      next switch is allowed. After :meth:`reset` a switch is allowed at once.
    """

    def __init__(self, cfg: PatternConfig, dt: float) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ConfigError(f"pattern classifier: step dt = {dt!r} s must be a finite number > 0")
        self.cfg = cfg
        self.dt = float(dt)
        self.n_window = max(1, round(cfg.window_s / self.dt))
        self.n_dwell = math.ceil(cfg.min_dwell_s / self.dt - 1e-9) if cfg.min_dwell_s > 0 else 0
        self._buf: deque[float] = deque(maxlen=self.n_window)
        self._pattern = LOW
        self._since_switch = 0
        self.switches = 0
        self.reset()

    @property
    def pattern(self) -> int:
        return self._pattern

    @property
    def mean_kmh(self) -> float:
        return math.fsum(self._buf) / len(self._buf)

    def reset(self, speed_kmh: float = 0.0) -> None:
        """Start afresh as if the vehicle had driven at ``speed_kmh`` for a whole window."""
        s = float(speed_kmh)
        self._buf.clear()
        self._buf.extend([s] * self.n_window)
        self._pattern = _classify_one(s, self.cfg)
        self._since_switch = self.n_dwell  # a switch is allowed at once after a reset
        self.switches = 0

    def _target(self, m: float) -> int:
        cfg, h, p = self.cfg, self.cfg.hysteresis_kmh, self._pattern
        b1, b2 = cfg.low_max_kmh, cfg.medium_max_kmh
        if p == LOW:
            if m > b2 + h:
                return HIGH
            return MEDIUM if m >= b1 + h else LOW
        if p == HIGH:
            if m < b1 - h:
                return LOW
            return MEDIUM if m <= b2 - h else HIGH
        if m < b1 - h:
            return LOW
        if m > b2 + h:
            return HIGH
        return MEDIUM

    def update(self, speed_kmh: float) -> int:
        """Feed the next speed sample [km/h]; return the pattern decided for this sample."""
        s = float(speed_kmh)
        if not math.isfinite(s):
            raise CycleError(f"pattern classifier: speed sample {speed_kmh!r} km/h is not finite")
        self._buf.append(s)
        self._since_switch += 1
        target = self._target(self.mean_kmh)
        if target != self._pattern and self._since_switch >= self.n_dwell:
            log.debug("pattern %s -> %s at mean %.2f km/h", PATTERN_NAMES[self._pattern],
                      PATTERN_NAMES[target], self.mean_kmh)
            self._pattern = target
            self._since_switch = 0
            self.switches += 1
        return self._pattern


def classify_causal(speed_kmh: Floats, cfg: PatternConfig, dt: float, initial_kmh: float | None = None,
                    ) -> np.ndarray:
    """Array in, array out: run a :class:`CausalClassifier` over a speed trace [km/h].

    The classifier is reset to ``initial_kmh`` (default: the first sample) before the first
    sample. The state machine is sequential by nature; the result equals calling
    :meth:`CausalClassifier.update` sample by sample.
    """
    s = np.asarray(speed_kmh, dtype=float).ravel()
    out = np.empty(s.shape, dtype=np.int8)
    if s.size == 0:
        return out
    clf = CausalClassifier(cfg, dt)
    clf.reset(float(s[0]) if initial_kmh is None else float(initial_kmh))
    for i, x in enumerate(s.tolist()):
        out[i] = clf.update(x)
    return out
