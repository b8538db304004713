"""The package's on-disk caches live in the user's cache folder (platformdirs), never in
site-packages: ``cache_dir(kind)``."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$EMTMPC_CACHE_DIR`` if set, else the user's cache folder for emtmpc."""
    env = os.environ.get("EMTMPC_CACHE_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("emtmpc"))


def cache_dir(kind: str) -> Path:
    """The cache folder of ``kind`` (``costtogo``, ``dp``, ``numba``, ...), created if missing."""
    path = cache_root() / kind
    path.mkdir(parents=True, exist_ok=True)
    return path
