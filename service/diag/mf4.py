"""MDF4 (``.mf4``) frame logs through python-can and asammdf, the optional extra ``railcal[mdf]``.

python-can reads and writes CAN bus logs in MDF4 (``can.MF4Reader`` / ``can.MF4Writer``, the ASAM
bus-logging layout that asammdf and CANape open as ``CAN_DataFrame`` channel groups). Two of its
properties matter on a bench:

- ``MF4Writer`` extends asammdf's channel group once per frame, about 0.1 ms each: at a few
  thousand frames per second that is most of a core. :class:`BatchedMF4Writer` is the same writer
  (python-can builds every record) that hands asammdf the records in batches (a few µs a frame).
- ``MF4Writer`` writes nothing to its file until it is stopped: a process killed with SIGKILL
  leaves 0 bytes, and ``can.SizedRotatingLogger`` refuses ``.mf4``. :class:`SegmentedMF4Log` is
  the daemon's continuous MF4 recording as a series of *closed* files, so a kill loses only the
  segment that was open.

asammdf brings pandas; it is optional. :func:`require_mdf` turns its absence into the one-line
hint :data:`MDF_HINT` (a :class:`ConfigError`, exit 2).
"""

from __future__ import annotations

import copy
import logging
import os
import queue
import threading
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
from can.io.mf4 import MF4Writer
from can.util import channel2int

from railcal.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger("railcal.record")

MDF_HINT = "MF4 needs the optional extra: pip install 'railcal[mdf]'"
MF4_SUFFIX = ".mf4"
EPOCH_2000 = 946684800.0
"""Timestamps below this (2000-01-01) are not Unix times (a relative clock)."""
RECORD_BYTES = 84
"""Bytes of one MF4Writer data-frame record (timestamp + ``CAN_DataFrame`` fields, 64 data bytes)."""


def have_mdf() -> bool:
    """Whether asammdf (the ``railcal[mdf]`` extra) can be imported."""
    try:
        import asammdf  # noqa: F401
    except ImportError:
        return False
    return True


def require_mdf(what: str | Path) -> None:
    """:raises ConfigError: ``what: MF4 needs the optional extra ...`` when asammdf is missing."""
    if not have_mdf():
        raise ConfigError(f"{what}: {MDF_HINT}")


def is_mf4(path: str | Path) -> bool:
    return Path(path).suffix.lower() == MF4_SUFFIX


class BatchedMF4Writer(MF4Writer):
    """``can.MF4Writer``, with its records handed to asammdf ``batch`` frames at a time.

    python-can fills one record per frame and calls ``MDF4.extend(group, [(timestamps, None),
    (record, None)])``; here those calls are collected and issued once per channel group and
    batch, so the file holds what ``MF4Writer`` would write (same groups, channels and records).
    Nothing reaches the file before :meth:`stop` (as with ``MF4Writer``). A channel that is no
    integer 0..255 (python-can derives the MF4 ``BusChannel`` byte from a name's trailing
    digits) is logged without one.

    :raises ConfigError: asammdf is missing (:data:`MDF_HINT`).
    """

    def __init__(self, file: Any, batch: int = 4096, compression_level: int = 2, **kwargs: Any) -> None:
        require_mdf(getattr(file, "name", file))
        super().__init__(file, compression_level=compression_level, **kwargs)
        self.batch = batch
        self.frames = 0
        self._pending: dict[int, tuple[list, list]] = {}
        self._queued = 0
        self._extend = self._mdf.extend
        # MF4Writer's per-frame extend lands here: an instance attribute shadowing MDF's method on
        # purpose, which mypy reports for any assignment to a method.
        self._mdf.extend = self._collect  # type: ignore[method-assign]

    def _collect(self, index: int, signals: Sequence[tuple[np.ndarray, np.ndarray | None]]) -> None:
        (ts, _), (record, _) = signals
        times, records = self._pending.setdefault(index, ([], []))
        times.append(ts)
        records.append(record)
        self._queued += 1

    def flush_batch(self) -> None:
        """Hand every collected record to asammdf (one ``extend`` per channel group)."""
        import numpy as np

        pending, self._pending, self._queued = self._pending, {}, 0
        for index, (times, records) in sorted(pending.items()):
            self._extend(index, [(np.concatenate(times), None), (np.concatenate(records), None)])

    def on_message_received(self, msg: can.Message) -> None:
        ch = msg.channel
        n = ch if isinstance(ch, int) or ch is None else channel2int(ch)
        if ch is not None and (n is None or not 0 <= n <= 255):
            msg = copy.copy(msg)
            msg.channel = None
        super().on_message_received(msg)
        self.frames += 1
        if self._queued >= self.batch:
            self.flush_batch()

    def file_size(self) -> int:
        """Bytes of records so far (asammdf's uncompressed temporary file plus those collected)."""
        try:
            size = int(super().file_size())
        except AttributeError:  # an asammdf without the temporary file python-can looks at
            size = (self.frames - self._queued) * RECORD_BYTES
        return size + self._queued * RECORD_BYTES

    def stop(self) -> None:
        self.flush_batch()
        super().stop()


class SegmentedMF4Log:
    """A continuous MF4 frame recording written as closed segments.

    Frames go to a :class:`BatchedMF4Writer` on a hidden temporary file ``.NAME.part`` beside the
    configured path. A segment is closed when its frames span ``segment_s`` seconds (frame clock),
    when its records exceed ``max_bytes``, or when no frame came for ``segment_s`` seconds of wall
    time: the writer is stopped (asammdf saves a complete MDF), the file fsync-ed and renamed to
    ``<stem>_<UTC start>_<n>.mf4`` (``frames.mf4`` -> ``frames_20250101T120000Z_0001.mf4``),
    and the directory fsync-ed. Closing runs in a background thread, so the caller's loop never
    waits for asammdf's compression.

    A SIGKILL therefore loses the open segment (at most ``segment_s`` seconds of frames) and a
    segment whose close was under way; every file with the final name is a complete MDF. The
    ``.part`` files such a kill leaves (empty, or a save cut short) are removed by the next start.

    :param path: the configured recording (``[record] frames``); its suffix is ``.mf4``.
    :raises ConfigError: asammdf is missing.
    """

    def __init__(self, path: str | Path, segment_s: float = 10.0, max_bytes: int | None = None,
                 compression_level: int = 2) -> None:
        require_mdf(path)
        self.path = Path(path)
        self.segment_s = float(segment_s)
        self.max_bytes = max_bytes
        self.compression_level = compression_level
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.segments: list[Path] = []
        """closed segments of this run, oldest first"""
        self.frames = 0
        """frames handed to the recording"""
        self.failed = 0
        """segments that could not be closed (an I/O error; logged)"""
        self._lock = threading.Lock()
        self._seq = 0
        self._writer: Any = None
        self._tmp: Path | None = None
        self._final: Path | None = None
        self._first_ts: float | None = None
        self._last_wall = 0.0
        self._closing: queue.SimpleQueue = queue.SimpleQueue()
        self._stopped = threading.Event()
        self._remove_leftovers()
        self._closer = threading.Thread(target=self._close_loop, name="railcal-mf4-close", daemon=True)
        self._closer.start()

    # -- naming ------------------------------------------------------------------------------------
    def _pattern_stem(self) -> str:
        return self.path.name[: -len(self.path.suffix)] if self.path.suffix else self.path.name

    def _remove_leftovers(self) -> None:
        stem = self._pattern_stem()
        for p in self.path.parent.glob(f".{stem}_*{MF4_SUFFIX}.part"):
            try:
                p.unlink()
                log.warning("removed an unfinished MF4 segment of an earlier run", extra={"file": str(p)})
            except OSError:
                pass

    def _names(self, first_ts: float) -> tuple[Path, Path]:
        t = first_ts if first_ts >= EPOCH_2000 else time.time()
        stamp = datetime.fromtimestamp(t, UTC).strftime("%Y%m%dT%H%M%SZ")
        stem = self._pattern_stem()
        while True:
            self._seq += 1
            final = self.path.with_name(f"{stem}_{stamp}_{self._seq:04d}{MF4_SUFFIX}")
            tmp = final.with_name(f".{final.name}.part")
            if not final.exists() and not tmp.exists():
                return final, tmp

    # -- frames ------------------------------------------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        """Log one frame (thread-safe against the idle close)."""
        ts = msg.timestamp
        with self._lock:
            w = self._writer
            if w is not None and self._first_ts is not None and (
                    ts - self._first_ts >= self.segment_s
                    or (self.max_bytes and w.frames % 1024 == 0 and w.file_size() >= self.max_bytes)):
                self._rotate()
            if self._writer is None:
                self._final, self._tmp = self._names(ts)
                self._writer = BatchedMF4Writer(self._tmp, compression_level=self.compression_level)
                self._first_ts = ts
            self._writer.on_message_received(msg)
            self._last_wall = time.monotonic()
            self.frames += 1

    __call__ = on_message_received

    def _rotate(self) -> None:
        """Hand the open segment to the closer (with the lock held)."""
        if self._writer is not None:
            self._closing.put((self._writer, self._tmp, self._final))
        self._writer = self._tmp = self._final = self._first_ts = None

    def _close_loop(self) -> None:
        while True:
            try:
                item = self._closing.get(timeout=min(1.0, max(self.segment_s / 4, 0.05)))
            except queue.Empty:
                item = None
            if item is None:
                if self._stopped.is_set():
                    return
                with self._lock:  # an idle open segment: close it so that it survives a kill
                    if self._writer is not None and time.monotonic() - self._last_wall >= self.segment_s:
                        self._rotate()
                continue
            if item == "stop":
                return
            self._close(*item)

    def _close(self, writer: Any, tmp: Path, final: Path) -> None:
        try:
            writer.stop()
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, final)
            dfd = os.open(final.parent, os.O_RDONLY | os.O_DIRECTORY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
            self.segments.append(final)
        except Exception as exc:  # noqa: BLE001 - a failed segment must not stop the daemon
            self.failed += 1
            log.error("MF4 segment could not be written", extra={"file": str(final), "error": str(exc)})
            try:
                tmp.unlink()
            except OSError:
                pass

    def stop(self) -> None:
        """Close the open segment and wait until every segment is on disk."""
        with self._lock:
            self._rotate()
            self._stopped.set()
            self._closing.put("stop")
        self._closer.join()
        while True:  # segments queued after the closer saw "stop" (none in normal use)
            try:
                item = self._closing.get_nowait()
            except queue.Empty:
                break
            if item != "stop":
                self._close(*item)


__all__ = ["MDF_HINT", "BatchedMF4Writer", "SegmentedMF4Log", "have_mdf", "is_mf4", "require_mdf"]
