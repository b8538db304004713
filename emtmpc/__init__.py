"""emtmpc: real-time energy management for EMT tracked vehicles."""

import os as _os
import sys as _sys
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("emtmpc")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"


def _point_numba_cache_at_user_cache() -> None:
    """numba's ``cache=True`` writes next to the source file (into site-packages, where the files
    outlive ``pip uninstall``) unless ``NUMBA_CACHE_DIR`` is set when a function is decorated.
    Set it to the user's cache folder unless the user chose one. Every module of the package
    imports this file before it imports numba; if numba was imported earlier by someone else,
    its configuration is re-read so that functions decorated from now on follow the setting."""
    if _os.environ.get("NUMBA_CACHE_DIR"):
        return
    from emtmpc.cache import numba_cache_dir

    _os.environ["NUMBA_CACHE_DIR"] = str(numba_cache_dir())
    numba = _sys.modules.get("numba")
    if numba is not None:
        numba.core.config.reload_config()


_point_numba_cache_at_user_cache()

__all__ = ["__version__"]
