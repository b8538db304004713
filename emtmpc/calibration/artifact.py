"""Content hashes of cycles, the exclusion of the cycle under test, and the artifact store.

**Content, not names.** A cycle is identified by the stages a controller would see: the rows
``(v, a, f, grade_pct, p_c, force, p_d)`` of its :class:`~emtmpc.cycles.Stages` (float64, in that
order) and its stage length. :func:`stages_hash` is the SHA-256 of those bytes, so a renamed copy
of a cycle has the same hash, and a vehicle whose parameters change the force has another.

**Overlap** (:func:`overlaps`). A training cycle overlaps the cycle under test when one's stage
rows contain the other's as a contiguous run, bit for bit, at the same stage length: a prefix, a
suffix, a window or a renamed copy of the test cycle (the test cycle inside a training cycle),
and a training cycle that is a piece of the test cycle (then the test cycle would be trained on
a part of itself). Stage ``k`` of a cycle depends only on its samples ``k`` and ``k + 1``, so the
first ``n`` stages of a prefix equal the first ``n`` stages of the whole cycle exactly. What is
not caught: a copy whose values were changed (re-sampled, rounded to other digits, scaled): that
is another cycle, and training on it is allowed.

**Store.** Artifacts are saved in the user cache folder (:func:`emtmpc.cache.cache_dir`), kind
``calibration``, one ``<kind>-<key>.npz`` per artifact: the values as arrays, the header (kind,
format, inputs, code, key, digest) as JSON. A file whose header does not match what was asked
for, or whose values do not match their digest, is ignored and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from emtmpc.cache import cache_dir
from emtmpc.control.setup import CalibrationArtifact, artifact_key, data_digest
from emtmpc.cycles import Stages
from emtmpc.errors import ArtifactError, EmtError
from emtmpc.io import atomic_open

log = logging.getLogger(__name__)

#: the cache kind (sub-folder of the user cache folder) of every calibration artifact
CACHE_KIND = "calibration"
ROW_FIELDS = ("v", "a", "f", "grade_pct", "p_c", "force", "p_d")


def stage_rows(stages: Stages) -> np.ndarray:
    """(N, 7) float64 rows ``(v, a, f, grade_pct, p_c, force, p_d)`` of ``stages``."""
    return np.ascontiguousarray(np.stack([np.asarray(getattr(stages, f), dtype=np.float64)
                                          for f in ROW_FIELDS], axis=1))


def stages_hash(stages: Stages) -> str:
    """SHA-256 of a cycle's stages as a controller sees them (rows and stage length)."""
    h = hashlib.sha256(np.float64(stages.dt).tobytes())
    h.update(stage_rows(stages).tobytes())
    return h.hexdigest()


def contains(outer: Stages, inner: Stages) -> bool:
    """Whether ``outer``'s stage rows hold ``inner``'s as a contiguous run (same stage length)."""
    if float(outer.dt) != float(inner.dt) or inner.n == 0 or inner.n > outer.n:
        return False
    a, b = stage_rows(outer).tobytes(), stage_rows(inner).tobytes()
    row = 8 * len(ROW_FIELDS)
    start = a.find(b)
    while start >= 0:
        if start % row == 0:        # aligned on a row, not a match across fields
            return True
        start = a.find(b, start + 1)
    return False


def overlaps(a: Stages, b: Stages) -> bool:
    """Either cycle's stages contain the other's (see the module docstring)."""
    return contains(a, b) or contains(b, a)


def vehicle_hash(vehicle_cfg: Any) -> str:
    """SHA-256 of the validated vehicle configuration (insensitive to comments and layout)."""
    return hashlib.sha256(vehicle_cfg.model_dump_json().encode()).hexdigest()


def weights_hash(weights: Mapping[str, Any]) -> str:
    """SHA-256 of AHP weights per pattern."""
    doc = {k: [float(x) for x in np.ravel(v)] for k, v in sorted(weights.items())}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


# ---------------------------------------------------------------------- store
def store_dir() -> Path:
    """The folder of cached calibration artifacts (created and tagged on first use)."""
    return cache_dir(CACHE_KIND)


def _path(kind: str, key: str) -> Path:
    return store_dir() / f"{kind}-{key}.npz"


def save(art: CalibrationArtifact) -> Path:
    """Write ``art`` atomically into the store; its path."""
    arrays: dict[str, Any] = {f"d_{k}": v for k, v in art.data.items() if isinstance(v, np.ndarray)}
    scalars = {k: v for k, v in art.data.items() if not isinstance(v, np.ndarray)}
    path = _path(art.kind, art.key)
    with atomic_open(path, "wb") as fh:
        arrays["header"] = np.array(json.dumps({**art.header(), "scalars": scalars}))
        np.savez_compressed(fh, **arrays)
    return path


def load(kind: str, key: str) -> CalibrationArtifact:
    """The stored artifact ``kind``/``key``; ArtifactError when it is missing or inconsistent."""
    path = _path(kind, key)
    try:
        with np.load(path, allow_pickle=False) as z:
            head = json.loads(str(z["header"]))
            data = {**head.get("scalars", {}),
                    **{n[2:]: z[n] for n in z.files if n.startswith("d_")}}
    except FileNotFoundError:
        raise ArtifactError(f"{path}: calibration artifact not found") from None
    except (OSError, KeyError, ValueError) as exc:
        raise ArtifactError(f"{path}: not a calibration artifact ({exc})") from None
    if head.get("kind") != kind or head.get("key") != key:
        raise ArtifactError(f"{path}: header names {head.get('kind')}/{head.get('key')}")
    if artifact_key(kind, head["format"], head["inputs"], head["code"]) != key:
        raise ArtifactError(f"{path}: its inputs do not hash to its key {key}")
    if data_digest(data) != head.get("digest"):
        raise ArtifactError(f"{path}: its values do not match their digest")
    return CalibrationArtifact(kind=kind, format=head["format"], inputs=head["inputs"],
                               code=head["code"], data=data, key=key, digest=head["digest"])


_MEMO: dict[tuple[str, str], CalibrationArtifact] = {}


def cached(kind: str, format: str, inputs: Mapping[str, Any], code: str,
           compute: Callable[[], Mapping[str, Any]], *, use_cache: bool = True,
           memo: bool = True) -> CalibrationArtifact:
    """The artifact of ``(kind, format, inputs, code)``: from memory, else from the store, else
    ``compute()`` (its values) saved to the store (``memo=False``: not kept in memory, for the
    large ones whose user keeps its own memo). An unreadable or unwritable store costs time,
    not correctness (a warning)."""
    key = artifact_key(kind, format, inputs, code)
    if use_cache:
        if (kind, key) in _MEMO:
            return _MEMO[(kind, key)]
        try:
            art = load(kind, key)
            log.info("calibration %s %s from the cache", kind, key)
            if memo:
                _MEMO[(kind, key)] = art
            return art
        except ArtifactError as exc:
            if "not found" not in str(exc):
                log.warning("cached calibration unreadable (%s); computing it again", exc)
        except OSError as exc:
            log.warning("no calibration cache (%s)", exc)
    art = CalibrationArtifact(kind=kind, format=format, inputs=inputs, code=code, data=compute())
    if use_cache:
        try:
            save(art)
        except (OSError, EmtError) as exc:
            log.warning("cannot cache calibration %s %s: %s", kind, key, exc)
        if memo:
            if len(_MEMO) > 64:
                _MEMO.clear()
            _MEMO[(kind, key)] = art
    return art
