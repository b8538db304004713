"""The package's one atomic-write helper: a file is either the old one or the whole new one.

Writes go to a temporary file in the target's folder and are renamed over the target, so an
interrupted run never leaves a half-written result. The target's folder must exist: nothing
here creates folders (the caller decides which folders it may create).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

from emtmpc.errors import EmtError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", suffix: str = ".tmp") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; on success rename it to ``path``.

    ``mode`` is ``"w"`` (text, UTF-8) or ``"wb"``. ``suffix`` is the temporary file's suffix (a
    library that appends its own extension, such as numpy's ``.npz``, needs it to end with it).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise EmtError(f"{path}: folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    try:
        if "b" in mode:
            fh: IO[Any] = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding="utf-8")
        with fh:
            yield fh
        os.chmod(tmp, 0o666 & ~_umask())   # mkstemp creates 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        with suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | Path, data: str | bytes | Callable[[IO[bytes]], None]) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path. Text is written as UTF-8 with a
    final newline added if missing; bytes as they are; a callable is given the binary file
    (``lambda fh: fig.savefig(fh)``)."""
    if isinstance(data, str):
        with atomic_open(path, "w") as fh:
            fh.write(data)
            if not data.endswith("\n"):
                fh.write("\n")
    else:
        with atomic_open(path, "wb") as fh:
            if callable(data):
                data(fh)
            else:
                fh.write(data)
    return Path(path)
