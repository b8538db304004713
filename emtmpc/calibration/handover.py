"""A prepared controller setup handed to another process: a small manifest plus the artifact store.

The process that holds the cycle under test (the parent of a CAN HIL run) prepares the setup
(:func:`emtmpc.calibration.prepare`) and writes :func:`manifest`: the stage length, the run's
length (the fault injector places its injections by it), the cycle's name (a label), and the key
of every calibration artifact, which it makes sure are in the store of the user cache folder. The
controller process rebuilds the setup from the run spec's configuration files (vehicle, patterns,
weights, rule thresholds: no cycle) and :func:`restore` loads the artifacts by key: it never opens
the cycle file. The oracle strategies' declared input travels the same way: the stages of the cycle
under test as an ``oracle-stages`` artifact, its DP solution as a ``dp-solution`` artifact.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from emtmpc.calibration.artifact import load, save, stages_hash
from emtmpc.control.setup import CalibrationArtifact, ControllerSetup, OracleInput
from emtmpc.cycles import Stages
from emtmpc.errors import ArtifactError, ConfigError

FORMAT = "emtmpc-controller-setup/1"
STAGES_KIND = "oracle-stages"
STAGES_FORMAT = "emtmpc-oracle-stages/1"
_FIELDS = ("v", "a", "f", "grade_pct", "p_c", "force", "p_d", "pattern")


def stages_artifact(stages: Stages) -> CalibrationArtifact:
    """The stages of the cycle under test as an artifact (the oracle's declared input)."""
    data: dict[str, Any] = {f: np.asarray(getattr(stages, f)) for f in _FIELDS}
    data["dt"] = float(stages.dt)
    return CalibrationArtifact(kind=STAGES_KIND, format=STAGES_FORMAT,
                               inputs={"stages": stages_hash(stages)}, code="", data=data)


def manifest(setup: ControllerSetup, n_stages: int) -> dict[str, Any]:
    """The manifest of a prepared setup; every artifact it names is saved in the store."""
    arts = dict(setup.calibration)
    doc: dict[str, Any] = {"format": FORMAT, "dt": float(setup.dt), "n_stages": int(n_stages),
                           "cycle_name": setup.cycle_name, "objective": setup.objective,
                           "calibration": {}, "oracle": None}
    for kind, art in arts.items():
        save(art)
        doc["calibration"][kind] = [art.kind, art.key]
    if setup.oracle is not None:
        st = stages_artifact(setup.oracle.stages)
        save(st)
        sol = setup.oracle.solution_artifact
        doc["oracle"] = {"stages": st.key, "dp": sol.key if sol is not None else None}
    return doc


def restore(setup: ControllerSetup, doc: dict[str, Any], *, where: str = "setup") -> ControllerSetup:
    """``setup`` (built from the spec's configuration, no cycle) with the stage length, the
    cycle's label and the artifacts of manifest ``doc`` (loaded from the store by key)."""
    from emtmpc.calibration.dp import solution_from_artifact
    from emtmpc.context import stage_weights

    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ConfigError(f"{where}: not a controller setup (format "
                          f"{doc.get('format') if isinstance(doc, dict) else None!r}, expected {FORMAT!r})")
    try:
        arts = {need: load(kind, key) for need, (kind, key) in doc["calibration"].items()}
    except ArtifactError as exc:
        raise ConfigError(f"{where}: {exc} (the cache was cleared since the setup was written? "
                          "prepare it again)") from None
    setup = dataclasses.replace(setup, dt=float(doc["dt"]), cycle_name=str(doc["cycle_name"]),
                                objective=doc.get("objective", setup.objective), calibration=arts)
    orc = doc.get("oracle")
    if orc:
        st = load(STAGES_KIND, orc["stages"]).data
        stages = Stages(dt=float(st["dt"]), **{f: np.array(st[f]) for f in _FIELDS})
        solution = sol_art = None
        if orc.get("dp"):
            sol_art = arts.get("oracle-dp") or load("dp-solution", orc["dp"])
            weights = stage_weights(stages.pattern, setup.ahp_weights)
            solution = solution_from_artifact(sol_art, setup.model, stages, weights, setup.vehicle_cfg.objective)
        setup = dataclasses.replace(setup, oracle=OracleInput(stages=stages, stages_hash=stages_hash(stages),
                                                              solution=solution, solution_artifact=sol_art))
    return setup
