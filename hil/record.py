"""Bus logging through python-can's own writers: ``can.Logger`` (ASC or BLF by extension).

:class:`BusRecorder` listens on its own bus instance (every frame of both nodes, in bus order)
and writes them with ``can.Logger`` from a ``can.Notifier``. :meth:`BusRecorder.close` stops the
notifier, drains what is still queued, then stops the writer, which flushes it and, for BLF,
writes the file's header and last container: a BLF file is complete only after that. The
processes call it on every way out (normal end, SIGINT, SIGTERM, the other side crashing);
that is why the log is written through the API and not by a background ``python -m can.logger``
(which ignores SIGINT when started from a script, and leaves BLF unflushed on SIGTERM).

**Crash safety.** A process killed with SIGKILL runs no ``finally``. So the recorder also
flushes on a timer, every ``FLUSH_EVERY_S`` (0.5 s): the ASC writer's file buffer, and for BLF
the container being filled (python-can's ``BLFWriter`` keeps up to 128 KiB in memory and writes
the file's header at the start, with counts it corrects on close; ``can.LogReader`` reads the
containers up to the end of the file and needs no counts). After a SIGKILL the log then opens
with ``can.LogReader`` and holds every frame up to at most 0.5 s before the kill (plus what the
operating system had not yet been handed: nothing, as a killed process's written data stays in
the page cache). :func:`log_summary` reads a log back to say truly what it holds.

**MF4** (``--log run.mf4``, python-can's ``MF4Writer`` on asammdf) is ASAM MDF 4 with the raw
frames (CAN_DataFrame); asammdf writes the file only when the writer stops, so an MF4 log is
complete after every clean stop (the normal end, SIGINT, SIGTERM, the other side dying) but
**lost on a SIGKILL** of the plant: where a crash must not lose the log, use BLF or ASC and
convert afterwards (``emt hil export LOG --mf4 FILE`` writes the decoded signals).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import can

from emtmpc.errors import CANError
from hil.transport import BusConfig, BusPort, open_bus

log = logging.getLogger(__name__)

LOG_SUFFIXES = (".asc", ".blf", ".mf4")
#: the recorder's flush period [s]: after a SIGKILL the log holds every frame older than this
FLUSH_EVERY_S = 0.5


def log_summary(path: str | Path) -> str:
    """What the log at ``path`` holds, read back with ``can.LogReader`` (one line)."""
    p = Path(path)
    if not p.exists():
        return f"log {p}: not written"
    try:
        with can.LogReader(str(p)) as reader:
            n = sum(1 for _ in reader)
    except Exception as exc:  # noqa: BLE001 -- python-can's readers raise many types
        return f"log {p}: {p.stat().st_size} bytes, unreadable ({type(exc).__name__}: {exc})"
    return f"log {p}: {n} frames (read back)"


def check_log_path(path: str | Path) -> Path:
    p = Path(path)
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise CANError(f"--log {p}: the log format follows the extension; use .asc, .blf or .mf4")
    if p.suffix.lower() == ".mf4":
        try:
            import asammdf  # noqa: F401 -- python-can's MF4 writer needs it
        except ImportError:
            raise CANError(f"--log {p}: MF4 needs asammdf: pip install 'emtmpc[mf4]'") from None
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
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._flusher = threading.Thread(target=self._flush_loop, name="emt-log-flush", daemon=True)
        self._flusher.start()
        self._notifier = can.Notifier(self.port.bus, [self._on_message], timeout=0.1)

    def _flush_loop(self) -> None:
        while not self._stop.wait(FLUSH_EVERY_S):
            self.flush()

    def flush(self) -> None:
        """Hand every frame received so far to the operating system (see the module docstring)."""
        with self._lock:
            if self._closed:
                return
            w: Any = self.writer
            try:
                inner = getattr(w, "_flush", None)     # BLF: the container being filled
                if callable(inner):
                    inner()
                w.file.flush()
            except Exception as exc:  # noqa: BLE001 -- reported by close()
                log.debug("log flush: %s", exc)

    def mark(self, text: str) -> None:
        """A marker in the log (BLF global marker, ASC comment line): where a fault was
        injected or a frame rejected. MF4 has no markers: nothing is written."""
        with self._lock:
            if self._closed or not hasattr(self.writer, "log_event"):
                return
            try:
                self.writer.log_event(text, time.time())
            except Exception as exc:  # noqa: BLE001 -- a marker must never cost a frame
                log.debug("log marker: %s", exc)

    def _on_message(self, msg: can.Message) -> None:
        with self._lock:
            self._write(msg)

    def _write(self, msg: can.Message) -> None:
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
        self._stop.set()
        try:
            self._notifier.stop(timeout=2.0)
            while True:
                msg = self.port.bus.recv(0.0)
                if msg is None:
                    break
                self._on_message(msg)
        finally:
            with self._lock:
                self._closed = True
                self.writer.stop()
            self._flusher.join(2.0)
            self.port.close()
        log.info("log %s: %d frames", self.path, self.frames)
        if self.write_errors:
            raise CANError(f"--log {self.path}: {self.write_errors} of {self.frames} frames could "
                           f"not be written ({self.first_error})")

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
