"""Counts of rejected frames by kind, logged at most once per kind every few seconds."""

from __future__ import annotations

import logging
import time
from collections import Counter

#: at most one log line per kind in this many seconds
LOG_EVERY_S = 5.0


class RateLimited:
    """``note(kind, why)`` counts one rejection of ``kind`` and logs it unless this kind was
    logged less than ``every_s`` ago (the log line gives the count so far)."""

    def __init__(self, logger: logging.Logger, what: str, every_s: float = LOG_EVERY_S) -> None:
        self.log, self.what, self.every_s = logger, what, every_s
        self.counts: Counter[str] = Counter()
        self._last: dict[str, float] = {}

    def note(self, kind: str, why: str) -> None:
        self.counts[kind] += 1
        now = time.monotonic()
        if now - self._last.get(kind, -self.every_s) >= self.every_s:
            self._last[kind] = now
            self.log.warning("%s %s ignored: %s (%d so far; logged at most every %g s per kind)",
                             self.what, kind, why, self.counts[kind], self.every_s)
