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
frames (CAN_DataFrame). asammdf writes an MF4 file only when its writer stops, so a SIGKILL would
lose all of it. The recorder therefore writes the frames to a crash-safe BLF beside it,
``run.mf4.blf`` (:func:`side_log`, flushed every 0.5 s like any BLF log), and on every orderly
stop (the normal end, SIGINT, SIGTERM, the other side dying) converts it to ``run.mf4`` with
python-can's own reader and writer (:func:`convert_log`: to a temporary name, then renamed) and
removes it. After a SIGKILL the side file remains: it opens with ``can.LogReader`` and holds every
frame up to at most 0.5 s before the kill; :func:`log_summary` (the run's message) and
``emt hil export run.mf4`` say so and how to convert it (``python -m can.logconvert run.mf4.blf
run.mf4``, the same conversion).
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


def side_log(path: str | Path) -> Path | None:
    """The crash-safe BLF an MF4 log is recorded into until its orderly close (``run.mf4`` ->
    ``run.mf4.blf``); None for the other formats, which are written directly."""
    p = Path(path)
    return p.with_name(p.name + ".blf") if p.suffix.lower() == ".mf4" else None


def crash_copy(path: str | Path) -> tuple[Path, str]:
    """The file to read for the log ``path``: itself, or, for an MF4 log that its process never
    converted (killed), the side BLF it left (:func:`side_log`), with a sentence saying so."""
    p = Path(path)
    side = side_log(p)
    if side is not None and not p.exists() and side.is_file():
        return side, (f"log {p} was not written (its process was killed before the orderly "
                      f"close); read from its crash-safe copy {side}; convert that with "
                      f"`python -m can.logconvert {side} {p}`")
    return p, ""


def convert_log(src: Path, dst: Path) -> int:
    """``src`` (any log python-can reads) into ``dst`` (the format of its suffix), through a
    temporary name so that ``dst`` is whole or absent; the number of frames.

    python-can's reader reads; an MF4 of data frames is written in one piece (:func:`_write_mf4`:
    python-can's ``MF4Writer`` appends frame by frame, about 0.4 ms each on these machines, 15 s
    for a whole cycle: longer than the 10 s a stopping run waits for its processes); anything
    else, and a log with error or remote frames, through python-can's writer frame by frame."""
    tmp = dst.with_name(f".{dst.stem}.part{dst.suffix}")
    try:
        with can.LogReader(str(src)) as reader:
            frames = list(reader)
        if dst.suffix.lower() == ".mf4" and not any(m.is_error_frame or m.is_remote_frame for m in frames):
            _write_mf4(frames, tmp)
        else:
            with can.Logger(str(tmp)) as writer:
                for msg in frames:
                    writer.on_message_received(msg)
        tmp.replace(dst)
    finally:
        tmp.unlink(missing_ok=True)
    return len(frames)


def _write_mf4(frames: list[can.Message], path: Path) -> None:
    """Data frames as python-can's ``MF4Writer`` lays them out (ASAM MDF 4.10, a bus-event
    channel group ``CAN_DataFrame`` of python-can's record type with its CAN source, and the
    empty error and remote frame groups), appended at once; the measurement starts at the
    first frame, so the timestamps read back are the recorded ones. ``can.LogReader`` reads it
    (tests/test_hil_run.py)."""
    from datetime import UTC, datetime

    import numpy as np
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS
    from can.io.mf4 import ERR_DTYPE, RTR_DTYPE, STD_DTYPE

    start = min((m.timestamp for m in frames), default=time.time())
    rec = np.zeros(len(frames), dtype=STD_DTYPE)
    columns = {"BusChannel": [m.channel if isinstance(m.channel, int) else 0 for m in frames],
               "ID": [m.arbitration_id for m in frames], "IDE": [m.is_extended_id for m in frames],
               "Dir": [0 if m.is_rx else 1 for m in frames], "DataLength": [len(m.data) for m in frames],
               "DLC": [m.dlc for m in frames], "EDL": [m.is_fd for m in frames],
               "BRS": [m.bitrate_switch for m in frames], "ESI": [m.error_state_indicator for m in frames]}
    for name, values in columns.items():
        rec[f"CAN_DataFrame.{name}"] = values
    payload = rec["CAN_DataFrame.DataBytes"]
    for i, m in enumerate(frames):
        payload[i, :len(m.data)] = np.frombuffer(bytes(m.data), dtype=np.uint8)
    ts = np.array([m.timestamp - start for m in frames], dtype="<f8")
    mdf = MDF(version="4.10")
    mdf.header.start_time = datetime.fromtimestamp(start, UTC)
    source = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
    for name, samples, stamps in (("CAN_DataFrame", rec, ts),
                                  ("CAN_ErrorFrame", np.array([], dtype=ERR_DTYPE), ts[:0]),
                                  ("CAN_RemoteFrame", np.array([], dtype=RTR_DTYPE), ts[:0])):
        mdf.append(Signal(name=name, samples=samples, timestamps=stamps, source=source))
    try:
        mdf.save(path, overwrite=True, compression=2)
    finally:
        mdf.close()


def log_summary(path: str | Path) -> str:
    """What the log at ``path`` holds, read back with ``can.LogReader`` (one line)."""
    p = Path(path)
    side = side_log(p)
    if not p.exists() and side is not None and side.exists():
        return (f"log {p}: not converted (killed before its orderly close); "
                f"{log_summary(side)[4:]}, its crash-safe copy: convert it with "
                f"`python -m can.logconvert {side} {p}`")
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
        #: what the frames go to while recording: the path itself, or an MF4's side BLF
        self.recording = side_log(self.path) or self.path
        self.port: BusPort = open_bus(config, node=None)
        try:
            self.writer = can.Logger(str(self.recording))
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
        injected or a frame rejected. MF4 has no markers: they stay in its side BLF, which the
        orderly close converts without them."""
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
        log.info("log %s: %d frames", self.recording, self.frames)
        if self.write_errors:
            raise CANError(f"--log {self.path}: {self.write_errors} of {self.frames} frames could "
                           f"not be written ({self.first_error})")
        if self.recording != self.path:
            try:
                n = convert_log(self.recording, self.path)
            except Exception as exc:  # noqa: BLE001 -- asammdf and python-can raise many types
                raise CANError(f"--log {self.path}: the conversion to MF4 failed ({type(exc).__name__}: "
                               f"{exc}); every frame is in {self.recording}") from None
            if n != self.frames:
                raise CANError(f"--log {self.path}: {n} of {self.frames} frames converted; every "
                               f"frame is in {self.recording}")
            self.recording.unlink()

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
