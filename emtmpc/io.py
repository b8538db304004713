"""The package's one atomic-write helper: a file is either the old one or the whole new one.

Writes go to a temporary file in the target's folder and are renamed over the target, so an
interrupted run never leaves a half-written result. The target's folder must exist: nothing
here creates folders (the caller decides which folders it may create).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any, TypeVar

from emtmpc.errors import EmtError

T = TypeVar("T")


def _reserve(folder: Path, prefix: str, suffix: str, made: list[Path], make: Callable[[Path], T]) -> T:
    """``make(path)`` on a new random name ``prefix…suffix`` in ``folder``. The path is appended
    to ``made`` before it exists, so that the caller's clean-up removes it even when a signal
    lands between the creation and the return (``tempfile.mkstemp`` and ``mkdtemp`` hand the
    name back only afterwards). After any error but ``FileExistsError`` the path stays in
    ``made``: it may exist, and removing a path that does not is harmless."""
    while True:
        candidate = Path(folder) / f"{prefix}{secrets.token_hex(6)}{suffix}"
        made.append(candidate)
        try:
            return make(candidate)
        except FileExistsError:
            made.pop()          # somebody else's: never removed


def create_new(folder: Path, prefix: str, suffix: str, made: list[Path]) -> int:
    """A new file of a random name in ``folder`` (mode 0666 less the umask, as ``open`` gives):
    its descriptor; its path recorded in ``made`` first (:func:`_reserve`)."""
    return _reserve(folder, prefix, suffix, made,
                    lambda p: os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666))


def create_new_folder(folder: Path, prefix: str, made: list[Path]) -> Path:
    """A new folder of a random name in ``folder`` (mode 0700, as ``mkdtemp`` gives): its path,
    recorded in ``made`` first (:func:`_reserve`)."""

    def mkdir(p: Path) -> Path:
        p.mkdir(mode=0o700)
        return p

    return _reserve(folder, prefix, "", made, mkdir)


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", suffix: str = ".tmp") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; on success rename it to ``path``.

    ``mode`` is ``"w"`` (text, UTF-8) or ``"wb"``. ``suffix`` is the temporary file's suffix (a
    library that appends its own extension, such as numpy's ``.npz``, needs it to end with it).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise EmtError(f"{path}: folder {path.parent} does not exist")
    made: list[Path] = []
    try:
        fd = create_new(path.parent, f".{path.name}.", suffix, made)
        if "b" in mode:
            fh: IO[Any] = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding="utf-8")
        with fh:
            yield fh
        os.replace(made[0], path)
    except BaseException:
        for tmp in made:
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
