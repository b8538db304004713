"""The calibration package (issue 18, item 1): content identity of cycles, the exclusion of the
cycle under test, the artifact store, and the DP solution cached per (cycle content, vehicle,
settings, code). Short cycles (60-120 stages): seconds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _util import short_cycle

from emtmpc.calibration import artifact
from emtmpc.calibration.artifact import contains, overlaps, stages_hash
from emtmpc.context import make_context
from emtmpc.control.setup import CalibrationArtifact


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cal")
    return make_context(short_cycle(folder, 120)), make_context(short_cycle(folder, 60))


def _window(stages, lo: int, hi: int):
    return dataclasses.replace(stages, **{f: getattr(stages, f)[lo:hi] for f in
                                          ("v", "a", "f", "grade_pct", "p_c", "force", "p_d", "pattern")})


def test_prefixes_windows_and_copies_overlap_by_content(short, tmp_path):
    long, prefix = short
    ref = make_context("reference")
    # a prefix written as its own file has the first stages of the whole cycle, bit for bit
    assert contains(ref.stages, prefix.stages) and contains(long.stages, prefix.stages)
    assert overlaps(prefix.stages, ref.stages) and overlaps(ref.stages, prefix.stages)
    assert contains(ref.stages, _window(ref.stages, 300, 420))            # a window inside
    assert not contains(prefix.stages, long.stages)                      # longer: not inside
    # a renamed copy: same content hash, whatever the name
    copy = tmp_path / "renamed.csv"
    copy.write_bytes(short_cycle(tmp_path, 120).read_bytes())
    assert stages_hash(make_context(copy).stages) == stages_hash(long.stages)
    # other shipped cycles do not overlap the reference, nor a changed copy of it
    assert not overlaps(make_context("us06_tracked").stages, ref.stages)
    changed = dataclasses.replace(prefix.stages, v=prefix.stages.v + 1e-9)
    assert not contains(ref.stages, changed)
    # the same bytes one field off a stage row are not a match: build stages whose rows are the
    # reference's rows read from the second field on
    flat = artifact.stage_rows(ref.stages).ravel()
    m = 50
    shifted = flat[1:1 + 7 * m].reshape(m, 7)
    odd = dataclasses.replace(_window(ref.stages, 0, m), **{f: shifted[:, i].copy()
                                                           for i, f in enumerate(artifact.ROW_FIELDS)})
    assert artifact.stage_rows(ref.stages).tobytes().find(artifact.stage_rows(odd).tobytes()) == 8
    assert not contains(ref.stages, odd)


def test_default_training_set_leaves_out_the_cycle_under_test(short):
    from emtmpc.calibration.training import training_contexts

    long, _ = short
    names = [c.cycle.name for c in training_contexts(long, long.stages, None, what="test")]
    assert "reference" not in names and names                         # reference contains it


def test_artifact_store_round_trip_and_tamper(tmp_path, monkeypatch):
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(artifact, "_MEMO", {})
    calls = []

    def compute():
        calls.append(1)
        return {"x": np.arange(5.0), "s": 2.5, "names": "a,b"}

    a = artifact.cached("t-kind", "f/1", {"in": "h"}, "code", compute)
    artifact._MEMO.clear()
    b = artifact.cached("t-kind", "f/1", {"in": "h"}, "code", compute)
    assert len(calls) == 1 and b.key == a.key and b.digest == a.digest
    np.testing.assert_array_equal(b.data["x"], np.arange(5.0))
    assert not b.data["x"].flags.writeable                               # frozen values
    with pytest.raises(TypeError):
        b.data["s"] = 3.0                                                # type: ignore[index]
    # other inputs or other code: another key
    assert CalibrationArtifact("t-kind", "f/1", {"in": "h2"}, "code", {}).key != a.key
    assert CalibrationArtifact("t-kind", "f/1", {"in": "h"}, "code2", {}).key != a.key
    # a file whose values do not match their digest is recomputed, not used
    path = artifact._path("t-kind", a.key)
    with np.load(path) as z:
        parts = {k: z[k] for k in z.files}
    parts["d_x"] = parts["d_x"] + 1.0
    np.savez_compressed(path, **parts)
    artifact._MEMO.clear()
    artifact.cached("t-kind", "f/1", {"in": "h"}, "code", compute)
    assert len(calls) == 2


def test_dp_solution_is_solved_once_and_decides_alike_from_the_cache(short, tmp_path, monkeypatch):
    """A cached DP solution: the same V* bit for bit and the same decisions as the solved one
    (the problem is rebuilt, deterministic); another settings value is another artifact."""
    import dp_offline
    from dp_offline import DPSettings
    from emtmpc.calibration import dp as cal_dp

    _, ctx = short
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(cal_dp, "_SOLUTIONS", {})
    settings = DPSettings(soc_points=101, mode="fuel")
    solved, art = cal_dp.solve_dp(ctx, settings)
    cal_dp._SOLUTIONS.clear()

    def boom(*a, **k):
        raise AssertionError("the DP was solved again")

    monkeypatch.setattr(dp_offline, "run", boom)
    cached, art2 = cal_dp.solve_dp(ctx, settings)
    assert art2.key == art.key and cached is not solved
    np.testing.assert_array_equal(cached.value, solved.value)
    for k, soc in ((0, 0.5), (17, 0.47), (59, 0.52)):
        assert cached.decision(k, soc) == solved.decision(k, soc)
    monkeypatch.undo()
    monkeypatch.setenv("EMTMPC_CACHE_DIR", str(tmp_path))
    other = cal_dp.dp_inputs(ctx, DPSettings(soc_points=101, mode="multi"))
    assert other != art.inputs and other["stage_weights"] is not None
