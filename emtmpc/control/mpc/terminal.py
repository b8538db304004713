"""Terminal-cost sources for the MPC: SOC cost-to-go functions derived from the DP.

* :class:`OracleTerminal` — the DP solved on the same cycle: V*(k+H, .) (non-causal).
* :class:`CausalTerminal` — a stationary cost-to-go per driving pattern, fitted from the DP value
  functions of *training* cycles that exclude the test cycle. For each training stage k (except
  the last ``exclude_end_s`` seconds, where the final-SOC window dominates) the marginal value of
  charge dV*(k, SOC)/dSOC is taken on the SOC grid; per pattern its median over stages and cycles
  is the stationary marginal value lambda_p(SOC), made nondecreasing (so the cost-to-go is
  convex) and integrated to Phi_p(SOC). Saved/loaded as a small ``.npz``.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Callable

import numpy as np

from emtmpc.errors import ArtifactError
from emtmpc.cache import cache_dir, source_digest
from emtmpc.io import atomic_open

log = logging.getLogger(__name__)

FORMAT = "emtmpc-causal-costtogo/1"


class OracleTerminal:
    name = "oracle"

    def __init__(self, solution) -> None:
        self.value = solution.value
        self.grid = solution.problem.soc_grid
        self.n = solution.problem.n

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        return np.interp(socs, self.grid, self.value[min(k + horizon, self.n)])


class ZeroTerminal:
    """No terminal cost (``terminal = "none"``): the ablation that shows what the DP-derived
    cost-to-go is worth; the horizon alone then decides how charge is used."""

    name = "none"

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        return np.zeros_like(np.asarray(socs, dtype=float))


class CausalTerminal:
    name = "causal"

    def __init__(self, grid: np.ndarray, phi: np.ndarray, meta: dict | None = None) -> None:
        self.grid = np.asarray(grid, dtype=float)
        self.phi = np.asarray(phi, dtype=float)      # (3, S): one curve per pattern
        self.meta = meta or {}

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        return np.interp(socs, self.grid, self.phi[int(pattern_end)])

    def slope(self, pattern: int, soc: float) -> float:
        return float(np.interp(soc, self.grid[:-1] + 0.5 * np.diff(self.grid),
                               np.diff(self.phi[pattern]) / np.diff(self.grid)))

    def save(self, path: str | Path) -> Path:
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, grid=self.grid, phi=self.phi,
                                meta=np.array(json.dumps({"format": FORMAT, **self.meta})))
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "CausalTerminal":
        import zipfile

        if not zipfile.is_zipfile(path):      # numpy would suggest unpickling it: never
            raise ArtifactError(f"{path}: not a causal cost-to-go artifact (not a .npz archive; "
                                f"write one with emt dp --export-causal FILE)")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                grid, phi = z["grid"], z["phi"]
        except KeyError:
            raise ArtifactError(f"{path}: not a causal cost-to-go artifact (it lacks the arrays "
                                f"meta, grid, phi; write one with emt dp --export-causal FILE)") from None
        except (OSError, ValueError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"{path}: not a causal cost-to-go artifact ({type(exc).__name__})") from None
        if meta.get("format") != FORMAT or phi.shape != (3, grid.size):
            raise ArtifactError(f"{path}: format {meta.get('format')!r} / shape {phi.shape} unexpected")
        return cls(grid, phi, meta)


def fit_causal(solutions_and_patterns, exclude_end_s: float = 300.0, dt: float = 1.0) -> CausalTerminal:
    """Fit per-pattern stationary cost-to-go from ``[(dp_solution, stage_patterns, name), ...]``."""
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
        last = max(1, n - int(round(exclude_end_s / dt)))
        grad = np.diff(sol.value[:last], axis=1) / np.diff(g)[None, :]      # (last, S-1)
        pat = np.asarray(pattern[:last], dtype=int)
        ok = np.all(sol.value[:last] < 1e5, axis=1)                        # skip BIG states' rows
        for p in range(3):
            rows = grad[(pat == p) & ok]
            if rows.size:
                per_pattern[p].append(rows)
        names.append(name)
    assert grid is not None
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
    digest = hashlib.sha256(phi.tobytes()).hexdigest()[:16]
    return CausalTerminal(grid, phi, {"trained_on": names, "exclude_end_s": exclude_end_s, "hash": digest})


# ---------------------------------------------------------------------- training, cached
#: the sources a cost-to-go depends on: a change of any of them retrains
_SOURCES = ("emtmpc.model.emt", "emtmpc.model.components", "emtmpc.model.fast", "emtmpc.model.longitudinal",
            "emtmpc.cycles", "emtmpc.objectives", "dp_offline.solver", "dp_offline.kernel",
            "emtmpc.control.mpc.terminal")


def causal_cache_dir() -> Path:
    """The folder of cached causal cost-to-go artifacts (the user's cache folder)."""
    return cache_dir("costtogo")


def causal_terminal_for(setup, exclude_cycle: str | None = None, train: list[str] | None = None,
                        settings=None, fit_exclude_end_s: float = 300.0,
                        progress: Callable[[str], None] | None = None) -> CausalTerminal:
    """The stationary per-pattern cost-to-go fitted from the DP (``settings``, default
    ``DPSettings()``; mode ``fuel`` under the fuel objective) on the ``train`` cycles — by default
    the shipped cycles other than ``exclude_cycle``.

    ``setup`` gives the vehicle, the pattern division and the weights (a
    :class:`~emtmpc.control.setup.ControllerSetup` or a context). The result is cached in
    memory and on disk (:func:`causal_cache_dir`), keyed by everything it depends on: the
    training cycles' contents, the vehicle configuration, the weights, the pattern config, the
    DP settings, ``fit_exclude_end_s`` and the code version. Training (one DP per cycle, tens
    of seconds each) is announced through ``progress(message)`` and the log.
    """
    from dp_offline import DPSettings, artifact, run
    from emtmpc.context import make_context
    from emtmpc.resources import resolve, shipped_names

    if settings is None:
        settings = DPSettings(mode="fuel" if getattr(setup, "objective", "paper") == "fuel" else "multi")
    if train is None:
        train = [n for n in shipped_names("cycles") if n != exclude_cycle]
    if not train:
        raise ArtifactError("causal cost-to-go: no training cycle left")
    parts = {
        "train": [[n, hashlib.sha256(resolve("cycles", n).read_bytes()).hexdigest()] for n in train],
        "vehicle": artifact.vehicle_hash(setup.vehicle_cfg),
        "weights": {k: [float(x) for x in v] for k, v in sorted(setup.ahp_weights.items())},
        "patterns": setup.pattern_cfg.model_dump(),
        "settings": repr(settings),
        "exclude_end_s": float(fit_exclude_end_s),
        "code": source_digest(_SOURCES),
    }
    key = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:24]
    if key in _CAUSAL_MEMO:
        return _CAUSAL_MEMO[key]
    path = causal_cache_dir() / f"causal-{key}.npz"
    if path.is_file():
        try:
            term = CausalTerminal.load(path)
            _CAUSAL_MEMO[key] = term
            log.info("causal cost-to-go from the cache %s", path)
            return term
        except ArtifactError as exc:
            log.warning("cached cost-to-go %s unreadable (%s); training again", path, exc)
    items = []
    for i, name in enumerate(train):
        msg = f"training the causal cost-to-go: DP on {name} ({i + 1}/{len(train)})"
        log.info(msg)
        if progress:
            progress(msg)
        c = make_context(name, vehicle=setup.vehicle_cfg, ahp=setup.ahp_name,
                         patterns=setup.pattern_cfg, ahp_weights=setup.ahp_weights,
                         vehicle_name=setup.vehicle_name)
        items.append((run(c, settings), c.stages.pattern, c.cycle.name))
    term = fit_causal(items, exclude_end_s=fit_exclude_end_s, dt=float(setup.dt))
    term.meta["cache_key"] = key
    log.info("causal cost-to-go trained on %s", ", ".join(train))
    try:
        term.save(path)
    except OSError as exc:   # a read-only cache folder costs time, not correctness
        log.warning("cannot cache the cost-to-go in %s: %s", path, exc)
    _CAUSAL_MEMO[key] = term
    return term


_CAUSAL_MEMO: dict[str, CausalTerminal] = {}
