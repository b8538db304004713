"""Bus logging through python-can's own writers: ``can.Logger`` (ASC or BLF by extension).

:class:`BusRecorder` listens on its own bus instance (every frame of both nodes, in bus order)
and writes them with ``can.Logger`` from a ``can.Notifier``. :meth:`BusRecorder.close` stops the
notifier, drains what is still queued, then stops the writer, which flushes it and, for BLF,
writes the file's header and last container: a BLF file is complete only after that. The
processes call it on every way out (normal end, SIGINT, SIGTERM, the other side crashing);
that is why the log is written through the API and not by a background ``python -m can.logger``
(which ignores SIGINT when started from a script, and leaves BLF unflushed on SIGTERM).
"""

from __future__ import annotations

import logging
from pathlib import Path

import can

from emtmpc.errors import CANError
from hil.transport import BusConfig, BusPort, open_bus

log = logging.getLogger(__name__)

LOG_SUFFIXES = (".asc", ".blf")


def check_log_path(path: str | Path) -> Path:
    p = Path(path)
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise CANError(f"--log {p}: the log format follows the extension; use .asc or .blf")
    if not p.parent.exists():
        raise CANError(f"--log {p}: folder {p.parent} does not exist")
    return p


class BusRecorder:
    """Every frame on the bus of ``config`` into ``path`` (see the module docstring)."""

    def __init__(self, config: BusConfig, path: str | Path) -> None:
        self.path = check_log_path(path)
        self.port: BusPort = open_bus(config, node=None)
        try:
            self.writer = can.Logger(str(self.path))
        except Exception as exc:  # noqa: BLE001
            self.port.close()
            raise CANError(f"--log {self.path}: cannot write: {exc}") from None
        self.frames = 0
        self.write_errors = 0
        self.first_error = ""
        self._notifier = can.Notifier(self.port.bus, [self._on_message], timeout=0.1)
        self._closed = False

    def _on_message(self, msg: can.Message) -> None:
        self.frames += 1
        # One bus is logged: the writer's own channel (1) labels it. The bus's channel name
        # would be parsed for a number (python-can's channel2int takes the trailing digits):
        # a virtual channel such as 'emt-159d93c71640' gave 71640, which BLF's 16-bit channel
        # field cannot hold, and the writer then lost every frame of the run.
        msg.channel = None
        try:
            self.writer.on_message_received(msg)
        except Exception as exc:  # noqa: BLE001 -- reported by close(), never lost silently
            self.write_errors += 1
            self.first_error = self.first_error or f"{type(exc).__name__}: {exc}"

    def close(self) -> None:
        """Stop, drain, flush and close (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._notifier.stop(timeout=2.0)
            while True:
                msg = self.port.bus.recv(0.0)
                if msg is None:
                    break
                self._on_message(msg)
        finally:
            self.writer.stop()
            self.port.close()
        log.info("log %s: %d frames", self.path, self.frames)
        if self.write_errors:
            raise CANError(f"--log {self.path}: {self.write_errors} of {self.frames} frames could "
                           f"not be written ({self.first_error})")

    def __enter__(self) -> "BusRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
