"""Where emtmpc keeps what it caches: the user's cache folder, never the installed package.

The root is ``platformdirs.user_cache_dir("emtmpc")`` (``~/.cache/emtmpc`` on Linux, honouring
``XDG_CACHE_HOME``), or the folder named by ``EMTMPC_CACHE_DIR``. Each kind of cache has its own
sub-folder, ``cache_dir(kind)``: ``numba`` (compiled kernels; ``emtmpc/__init__.py`` points
``NUMBA_CACHE_DIR`` there before numba is imported) and the disk caches of other modules (the DP
value functions, the causal cost-to-go, ...). Writing into site-packages would leave files that
``pip uninstall`` does not remove, and fails on read-only installs.

Every folder made by :func:`cache_dir` carries a ``CACHEDIR.TAG`` (https://bford.info/cachedir/)
so that backup tools skip it; :func:`clear` removes only tagged folders and the known kinds, so
pointing ``EMTMPC_CACHE_DIR`` at a folder that holds other files never deletes them.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from emtmpc.errors import ConfigError

log = logging.getLogger(__name__)

ENV_ROOT = "EMTMPC_CACHE_DIR"
APP_NAME = "emtmpc"
NUMBA = "numba"
#: kinds :func:`clear` removes even without a tag (numba creates its folder itself)
KNOWN_KINDS = (NUMBA, "dp", "costtogo", "calibration")
TAG_NAME = "CACHEDIR.TAG"
TAG_TEXT = ("Signature: 8a477f597d28d172789f06886806bc55\n"
            "# This file is a cache directory tag created by emtmpc.\n"
            "# For information about cache directory tags see https://bford.info/cachedir/\n")
_KIND_RE = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")


def cache_root() -> Path:
    """The root of emtmpc's caches (not created here)."""
    env = os.environ.get(ENV_ROOT)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir(APP_NAME, appauthor=False))


def _check_kind(kind: str) -> str:
    if not isinstance(kind, str) or not _KIND_RE.match(kind):
        raise ConfigError(f"cache kind {kind!r}: use lower-case letters, digits, '_', '-' or '.' "
                          "(one folder name, at most 64 characters)")
    return kind


def numba_cache_dir() -> Path:
    """The folder for numba's on-disk kernels (numba creates it on first write)."""
    return cache_root() / NUMBA


def cache_dir(kind: str) -> Path:
    """The folder of one kind of cache, created (with its parents) and tagged on first use."""
    path = cache_root() / _check_kind(kind)
    path.mkdir(parents=True, exist_ok=True)
    tag = path / TAG_NAME
    if not tag.exists():
        try:
            tag.write_text(TAG_TEXT, encoding="ascii")
        except OSError as exc:       # a read-only cache still works; only the tag is missing
            log.debug("could not write %s: %s", tag, exc)
    return path


@dataclass(frozen=True)
class KindInfo:
    kind: str
    path: Path
    files: int
    bytes: int


def _usage(path: Path) -> tuple[int, int]:
    files = size = 0
    for root, _dirs, names in os.walk(path):
        for name in names:
            if name == TAG_NAME:          # the tag marks the folder; it is not a cached file
                continue
            try:
                size += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                continue
            files += 1
    return files, size


def _ours(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink() and (
        path.name in KNOWN_KINDS or (path / TAG_NAME).is_file())


def info() -> list[KindInfo]:
    """Every cache folder under the root (known kinds and tagged folders), with its usage."""
    root = cache_root()
    if not root.is_dir():
        return []
    out = []
    for sub in sorted(root.iterdir()):
        if _ours(sub):
            files, size = _usage(sub)
            out.append(KindInfo(sub.name, sub, files, size))
    return out


def clear(kind: str | None = None) -> list[KindInfo]:
    """Remove one kind of cache, or all of them; return what was removed (before removal)."""
    if kind is not None:
        _check_kind(kind)
    root = cache_root()
    targets = [k for k in info() if kind is None or k.kind == kind]
    for k in targets:
        shutil.rmtree(k.path)
        log.info("removed %s (%d files, %d bytes)", k.path, k.files, k.bytes)
    if kind is None and root.is_dir() and not any(root.iterdir()):
        root.rmdir()
    return targets


__all__ = ["ENV_ROOT", "KNOWN_KINDS", "KindInfo", "cache_dir", "cache_root", "clear", "info",
           "numba_cache_dir"]


def source_digest(modules: tuple[str, ...]) -> str:
    """Hash of the source files of ``modules``: a cache key part, so that a value computed by
    older code is not reused (a model fix changes every number derived from the model)."""
    import hashlib
    import importlib.util

    h = hashlib.sha256()
    for name in modules:
        spec = importlib.util.find_spec(name)
        origin = getattr(spec, "origin", None)
        h.update(name.encode())
        if origin and Path(origin).is_file():
            h.update(Path(origin).read_bytes())
    return h.hexdigest()[:16]
