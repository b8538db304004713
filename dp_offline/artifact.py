"""The DP value-function artifact: V*(k, SOC) with the metadata that ties it to its inputs.

Saved as a compressed ``.npz``: ``value`` (N+1, S) float64, ``soc_grid`` (S,), ``policy``
(N, S) int32, and ``meta`` (a JSON string) holding the hashes of the vehicle configuration, the
cycle and the weights, the grids, the mode and the DP settings. :func:`load` refuses an artifact
whose hashes do not match what it is used with.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from emtmpc.errors import ArtifactError
from emtmpc.io import atomic_open

if TYPE_CHECKING:
    from dp_offline.solver import DPSolution
    from emtmpc.config import VehicleConfig
    from emtmpc.context import StrategyContext
    from emtmpc.cycles import Cycle

FORMAT = "emtmpc-dp-value/1"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def vehicle_hash(vehicle_cfg: VehicleConfig) -> str:
    """Hash of the validated vehicle configuration (insensitive to comments and layout)."""
    return _sha(vehicle_cfg.model_dump_json().encode())


def cycle_hash(cycle: Cycle) -> str:
    parts = [np.ascontiguousarray(getattr(cycle, n), dtype=float).tobytes()
             for n in ("t_s", "speed_m_s", "resistance_coeff", "grade_pct", "p_elec_w")]
    return _sha(b"".join(parts))


def weights_hash(weights: np.ndarray) -> str:
    return _sha(np.ascontiguousarray(weights, dtype=float).tobytes())


def metadata(solution: DPSolution, ctx: StrategyContext) -> dict[str, Any]:
    p = solution.problem
    return {
        "format": FORMAT,
        "vehicle_hash": vehicle_hash(ctx.vehicle_cfg),
        "cycle_hash": cycle_hash(ctx.cycle),
        "weights_hash": weights_hash(p.weights),
        "cycle": ctx.cycle.name,
        "vehicle": ctx.vehicle_name,
        "ahp": ctx.ahp_name,
        "mode": p.settings.mode,
        "settings": p.settings.model_dump(),
        "soc_grid": [float(p.soc_grid[0]), float(p.soc_grid[-1]), int(p.soc_grid.size)],
        "n_stages": int(p.n),
        "dt_s": float(np.mean(p.stages.dt)),
    }


def save(path: str | Path, solution: DPSolution, ctx: StrategyContext) -> Path:
    """Write the artifact atomically (temp file + rename); returns the path."""
    meta = metadata(solution, ctx)
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, value=solution.value, policy=solution.policy,
                            soc_grid=solution.problem.soc_grid, meta=np.array(json.dumps(meta)))
    return Path(path)


def load(path: str | Path, *, expect: dict | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Load ``(value, soc_grid, meta)``; every key of ``expect`` must equal the stored metadata."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            value, soc_grid, meta = z["value"], z["soc_grid"], json.loads(str(z["meta"]))
    except FileNotFoundError:
        raise ArtifactError(f"{path}: DP artifact not found") from None
    except (OSError, KeyError, ValueError) as exc:
        raise ArtifactError(f"{path}: not a DP value-function artifact ({exc})") from None
    if meta.get("format") != FORMAT:
        raise ArtifactError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if value.ndim != 2 or value.shape[1] != soc_grid.size or not np.all(np.isfinite(value)):
        raise ArtifactError(f"{path}: value array of shape {value.shape} does not match its SOC grid "
                            f"of {soc_grid.size} points or is not finite")
    for key, want in (expect or {}).items():
        have = meta.get(key)
        if have != want:
            raise ArtifactError(f"{path}: {key} is {str(have)[:16]}..., but the run uses "
                                f"{str(want)[:16]}...; the artifact was made for other inputs "
                                f"(cycle {meta.get('cycle')}, vehicle {meta.get('vehicle')}, "
                                f"mode {meta.get('mode')}) — recompute it with `emt dp`")
    return value, soc_grid, meta


def expectations(ctx: StrategyContext, weights: np.ndarray) -> dict[str, str]:
    """What an artifact used with ``ctx`` and ``weights`` must have been made from."""
    return {"vehicle_hash": vehicle_hash(ctx.vehicle_cfg), "cycle_hash": cycle_hash(ctx.cycle),
            "weights_hash": weights_hash(weights)}
