"""The causal cost-to-go of the MPC, fitted from the DPs of training cycles (kind ``causal-costtogo``).

For each training stage k (except the last ``exclude_end_s`` seconds, where the final-SOC window
dominates) the marginal value of charge dV*(k, SOC)/dSOC is taken on the SOC grid; per pattern
its median over stages and cycles is the stationary marginal value lambda_p(SOC), made
nondecreasing (so the cost-to-go is convex) and integrated to Phi_p(SOC). The runtime side is
:class:`~emtmpc.control.mpc.terminal.CausalTerminal`.

The artifact is keyed by the training cycles' stage content, the vehicle configuration, the
weights, the pattern config, the DP settings, ``exclude_end_s`` and the code version; each
training DP comes from :func:`~emtmpc.calibration.dp.solve_dp` (cached per cycle).
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from emtmpc.cache import source_digest
from emtmpc.calibration.artifact import cached, stages_hash, vehicle_hash, weights_hash
from emtmpc.control.mpc.terminal import CausalTerminal
from emtmpc.control.setup import CalibrationArtifact
from emtmpc.errors import ArtifactError

log = logging.getLogger(__name__)

KIND = "causal-costtogo"
FORMAT = "emtmpc-causal-costtogo-artifact/1"
#: the sources a cost-to-go depends on: a change of any of them retrains
SOURCES = ("emtmpc.model.emt", "emtmpc.model.components", "emtmpc.model.fast", "emtmpc.model.longitudinal",
           "emtmpc.cycles", "emtmpc.objectives", "dp_offline.solver", "dp_offline.kernel",
           "emtmpc.calibration.costtogo")


def fit_phi(solutions_and_patterns: Sequence[tuple[Any, Any, str]], exclude_end_s: float = 300.0,
            dt: float = 1.0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(grid, phi, names)``: per-pattern stationary cost-to-go from ``[(dp_solution,
    stage_patterns, name), ...]``."""
    grid = None
    per_pattern: list[list[np.ndarray]] = [[], [], []]
    names = []
    for sol, pattern, name in solutions_and_patterns:
        g = sol.problem.soc_grid
        if grid is None:
            grid = g
        elif g.size != grid.size or not np.allclose(g, grid):
            raise ArtifactError("training DP solutions use different SOC grids")
        n = sol.problem.n
        last = max(1, n - round(exclude_end_s / dt))
        grad = np.diff(sol.value[:last], axis=1) / np.diff(g)[None, :]      # (last, S-1)
        pat = np.asarray(pattern[:last], dtype=int)
        ok = np.all(sol.value[:last] < 1e5, axis=1)                        # skip BIG states' rows
        for p in range(3):
            rows = grad[(pat == p) & ok]
            if rows.size:
                per_pattern[p].append(rows)
        names.append(name)
    if grid is None:
        raise ArtifactError("causal cost-to-go: no training solution")
    phi = np.zeros((3, grid.size))
    lam_all = np.median(np.concatenate([r for rows in per_pattern for r in rows]), axis=0)
    for p in range(3):
        if per_pattern[p]:
            lam = np.median(np.concatenate(per_pattern[p]), axis=0)
        else:
            log.warning("no training stages of pattern %d; using all patterns", p)
            lam = lam_all
        lam = np.maximum.accumulate(lam)                   # nondecreasing slope: convex Phi
        phi[p, 1:] = np.cumsum(lam * np.diff(grid))
    return np.asarray(grid), phi, names


def fit_causal(solutions_and_patterns: Sequence[tuple[Any, Any, str]], exclude_end_s: float = 300.0,
               dt: float = 1.0) -> CausalTerminal:
    """The runtime cost-to-go fitted from ``[(dp_solution, stage_patterns, name), ...]``."""
    grid, phi, names = fit_phi(solutions_and_patterns, exclude_end_s, dt)
    digest = hashlib.sha256(phi.tobytes()).hexdigest()[:16]
    return CausalTerminal(grid, phi, {"trained_on": names, "exclude_end_s": exclude_end_s, "hash": digest})


def costtogo_artifact(setup: Any, train_ctxs: Sequence[Any], settings: Any = None,
                      fit_exclude_end_s: float = 300.0,
                      progress: Callable[[str], None] | None = None) -> CalibrationArtifact:
    """The cost-to-go artifact of the training contexts (already free of the cycle under test)
    with the DP ``settings`` (default: mode ``fuel`` under the fuel objective, else ``multi``)."""
    from dp_offline import DPSettings
    from emtmpc.calibration.dp import solve_dp

    if settings is None:
        settings = DPSettings(mode="fuel" if getattr(setup, "objective", "paper") == "fuel" else "multi")
    if not train_ctxs:
        raise ArtifactError("causal cost-to-go: no training cycle left")
    inputs = {"train": [stages_hash(c.stages) for c in train_ctxs],
              "vehicle": vehicle_hash(setup.vehicle_cfg), "weights": weights_hash(setup.ahp_weights),
              "patterns": setup.pattern_cfg.model_dump(), "settings": settings.model_dump(),
              "exclude_end_s": float(fit_exclude_end_s), "dt": float(setup.dt)}

    def compute() -> dict[str, Any]:
        items = []
        for i, c in enumerate(train_ctxs):
            msg = f"training the causal cost-to-go: DP on {c.cycle.name} ({i + 1}/{len(train_ctxs)})"
            log.info(msg)
            if progress:
                progress(msg)
            items.append((solve_dp(c, settings)[0], c.stages.pattern, c.cycle.name))
        grid, phi, names = fit_phi(items, exclude_end_s=fit_exclude_end_s, dt=float(setup.dt))
        log.info("causal cost-to-go trained on %s", ", ".join(names))
        return {"grid": grid, "phi": phi, "trained_on": ",".join(names),
                "exclude_end_s": float(fit_exclude_end_s)}

    return cached(KIND, FORMAT, inputs, source_digest(SOURCES), compute)


def causal_terminal_for(setup: Any, train: Sequence[str] | None = None, *, test_stages: Any = None,
                        settings: Any = None, fit_exclude_end_s: float = 300.0,
                        progress: Callable[[str], None] | None = None) -> CausalTerminal:
    """The runtime cost-to-go of ``setup`` (a ControllerSetup or a context) trained on ``train``
    (None: the shipped cycles that do not overlap ``test_stages``, the cycle under test)."""
    from emtmpc.calibration.training import training_contexts

    ctxs = training_contexts(setup, test_stages, train, what="causal cost-to-go")
    return CausalTerminal.from_artifact(costtogo_artifact(setup, ctxs, settings, fit_exclude_end_s, progress))
