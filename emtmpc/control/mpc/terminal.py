"""Terminal-cost sources for the MPC: SOC cost-to-go functions derived from the DP.

* :class:`OracleTerminal` — the DP solved on the same cycle: V*(k+H, .) (non-causal).
* :class:`CausalTerminal` — a stationary cost-to-go per driving pattern Phi_p(SOC), fitted offline
  from the DP value functions of *training* cycles that exclude the test cycle
  (:mod:`emtmpc.calibration.costtogo`); the controller receives it as the setup's
  ``causal-costtogo`` artifact (:meth:`CausalTerminal.from_artifact`). Exported/loaded as a small
  ``.npz`` (``emt dp --export-causal``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from emtmpc.control.setup import CalibrationArtifact
from emtmpc.errors import ArtifactError
from emtmpc.io import atomic_open

log = logging.getLogger(__name__)

FORMAT = "emtmpc-causal-costtogo/1"


class OracleTerminal:
    name = "oracle"

    def __init__(self, solution: Any) -> None:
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
        #: the slope's table (:meth:`slope`): the cells' midpoints and each cell's difference
        #: quotient (3, S - 1), computed once (the MPC asks for it every step)
        self.mid = self.grid[:-1] + 0.5 * np.diff(self.grid)
        self.dphi = np.diff(self.phi, axis=1) / np.diff(self.grid)

    def values(self, k: int, horizon: int, pattern_end: int, socs: np.ndarray) -> np.ndarray:
        return np.interp(socs, self.grid, self.phi[int(pattern_end)])

    @classmethod
    def from_artifact(cls, art: CalibrationArtifact) -> CausalTerminal:
        """The runtime cost-to-go of a ``causal-costtogo`` calibration artifact."""
        meta = {"trained_on": str(art.data.get("trained_on", "")).split(","), "key": art.key,
                "hash": art.digest[:16], "exclude_end_s": float(art.data.get("exclude_end_s", 0.0)),
                "trained_hashes": list(art.inputs.get("train", []))}
        return cls(np.asarray(art.data["grid"]), np.asarray(art.data["phi"]), meta)

    def slope(self, pattern: int, soc: float) -> float:
        """dPhi_p/dSOC at ``soc``: the cells' difference quotients, linear between midpoints."""
        return float(np.interp(soc, self.mid, self.dphi[pattern]))

    def save(self, path: str | Path) -> Path:
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, grid=self.grid, phi=self.phi,
                                meta=np.array(json.dumps({"format": FORMAT, **self.meta})))
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> CausalTerminal:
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
