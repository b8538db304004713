"""Progress of long library work (a DP, a training, a tuning) without a callback threaded
through every factory.

The library calls :func:`task` where long work starts (``update = task("DP fuel on reference
[stages]", n)``, then ``update(done, n)``); it costs nothing unless a front end has installed a
reporter with :func:`reporting` (the CLI does, on stderr). Library code never prints: the
reporter is the front end's.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

Update = Callable[[int, int], None]
Factory = Callable[[str, int], Update]

_factory: Factory | None = None


def _ignore(done: int, total: int) -> None:
    return None


def task(description: str, total: int) -> Update:
    """The ``update(done, total)`` of a task of ``total`` units (a no-op with no reporter)."""
    return _factory(description, total) if _factory is not None else _ignore


def active() -> bool:
    """Whether a reporter is installed."""
    return _factory is not None


@contextlib.contextmanager
def reporting(factory: Factory) -> Iterator[None]:
    """Route :func:`task` to ``factory(description, total)`` for the duration."""
    global _factory
    old, _factory = _factory, factory
    try:
        yield
    finally:
        _factory = old
