"""Training sets: the cycles a causal calibration learns from, never the cycle under test.

:func:`training_contexts` loads the training cycles with the setup's vehicle, patterns and
weights and drops or refuses the ones that overlap the cycle under test by content
(:func:`~emtmpc.calibration.artifact.overlaps`): the default set (the shipped cycles) silently
loses them (logged); an explicit list that names one is a ConfigError, unless the caller asks
for it with ``allow_test=True`` (an oracle calibration, declared as such).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from emtmpc.calibration.artifact import overlaps
from emtmpc.errors import ConfigError

log = logging.getLogger(__name__)


def training_contexts(setup: Any, test_stages: Any, train: Sequence[str] | None, *, what: str,
                      allow_test: bool = False) -> list[Any]:
    """The contexts of ``train`` (None: every shipped cycle), with the setup's vehicle, pattern
    config and weights; overlap with ``test_stages`` (None: unknown, nothing excluded) is
    excluded (default set) or an error (explicit list, unless ``allow_test``)."""
    from emtmpc.context import make_context
    from emtmpc.resources import shipped_names

    explicit = train is not None
    names = list(train) if train is not None else shipped_names("cycles")
    out = []
    for name in names:
        c = make_context(name, vehicle=setup.vehicle_cfg, ahp=setup.ahp_name, patterns=setup.pattern_cfg,
                         ahp_weights=setup.ahp_weights, vehicle_name=setup.vehicle_name)
        if test_stages is not None and not allow_test and overlaps(c.stages, test_stages):
            if explicit:
                raise ConfigError(f"{what}: training cycle {name!r} contains the cycle under test "
                                  f"{getattr(setup, 'cycle_name', '')!r} (or is a part of it; compared by content): "
                                  "training on it is not causal")
            log.info("%s: %s left out of the training set (it overlaps the cycle under test %s)",
                     what, name, getattr(setup, "cycle_name", ""))
            continue
        out.append(c)
    if not out:
        raise ConfigError(f"{what}: no training cycle left"
                          + ("" if explicit else " (every shipped cycle overlaps the cycle under test)"))
    return out
