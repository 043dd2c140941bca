"""The daemon's recording (``[record]``): raw frames and one cycle-record row per engine cycle.

- ``frames``: ``.blf``, ``.asc``, ``.log`` (candump), ``.csv`` go through python-can's
  ``SizedRotatingLogger`` (a new file past ``max_bytes``). ``.mf4`` is written as closed segments
  (:class:`railcal.diag.mf4.SegmentedMF4Log`: one complete MDF file every ``segment_s`` seconds
  or ``max_bytes``), because python-can's MF4 writer keeps everything until it is stopped and a
  killed daemon would leave nothing.
- ``cycles_csv``: the cycle record of :mod:`railcal.diag.records` (producer ``daemon``), always
  CSV, handed to the OS every 0.5 s (a kill loses at most that much of it). It is
  continued across restarts (``time_s`` keeps counting from the file's start) and moved to
  ``name.N.csv`` past ``max_bytes``; an existing file of another layout is moved aside first.

On the XCP route (or with inputs read over XCP) the XCP frames do not reach the daemon's bus: the
master has a bus of its own (:mod:`railcal.xcp.master`). :meth:`Recorder.attach_xcp` records them
too (the master's commands and the slave's responses and DAQ packets, from the master's threads),
so ``railcal replay`` of the log reproduces the XCP inputs (:mod:`railcal.xcp.daqlog`).
"""

from __future__ import annotations

import logging
import threading

import can

from railcal.config import RecordSection
from railcal.daemon.assembler import CycleSample
from railcal.daemon.learner import CycleResult
from railcal.diag.mf4 import SegmentedMF4Log, is_mf4
from railcal.diag.records import RecordWriter, cycle_row, epoch_or_none

log = logging.getLogger("railcal.record")

MF4_SEGMENT_S = 10.0
"""Length of one MF4 frame segment (frame clock), s: what a SIGKILL can lose at most."""
CYCLES_FLUSH_S = 0.5
"""The cycle record reaches the OS at least this often, s: what a SIGKILL can lose of it."""


class Recorder:
    """Both recordings of :class:`RecordSection`; each optional.

    :param segment_s: MF4 frame segments' length, s (default: the section's ``segment_s`` if it
        has one, else :data:`MF4_SEGMENT_S`).
    """

    def __init__(self, cfg: RecordSection, segment_s: float | None = None) -> None:
        segment_s = segment_s or getattr(cfg, "segment_s", None) or MF4_SEGMENT_S
        self.frames: can.Listener | SegmentedMF4Log | None = None
        self.cycles: RecordWriter | None = None
        self._t0: float | None = None
        self._lock = threading.Lock()  # the daemon's receive thread and the XCP master's threads
        self.xcp_frames = 0
        self._closed = False
        if cfg.frames is not None:
            cfg.frames.parent.mkdir(parents=True, exist_ok=True)
            if is_mf4(cfg.frames):
                self.frames = SegmentedMF4Log(cfg.frames, segment_s=segment_s, max_bytes=cfg.max_bytes)
            else:
                self.frames = can.SizedRotatingLogger(base_filename=str(cfg.frames), max_bytes=cfg.max_bytes)
        if cfg.cycles_csv is not None:
            self.cycles = RecordWriter(cfg.cycles_csv, "daemon", append=True, max_bytes=cfg.max_bytes,
                                       flush_s=CYCLES_FLUSH_S, fmt="csv")
            self._t0 = self.cycles.start_epoch

    def frame(self, msg: can.Message) -> None:
        if self.frames is not None:
            with self._lock:
                if not self._closed:
                    self.frames.on_message_received(msg)

    def attach_xcp(self, session) -> None:
        """Record the frames of an XCP session (:class:`railcal.xcp.route.XcpSession`) with the others."""
        if self.frames is not None:
            session.frame_tap = self._xcp_frame

    def _xcp_frame(self, msg: can.Message) -> None:
        self.xcp_frames += 1
        self.frame(msg)

    def cycle(self, res: CycleResult, sample: CycleSample) -> None:
        if self.cycles is None:
            return
        if self._t0 is None or (epoch_or_none(self._t0) is not None and epoch_or_none(sample.time) is None):
            self._t0 = sample.time  # the first cycle (or a file continued on a clock that is no Unix time)
            if self.cycles.rows == 0 and self.cycles.start_epoch is None:
                self.cycles.start_epoch = epoch_or_none(sample.time)
        self.cycles.write(cycle_row(res, sample, self._t0))

    def close(self) -> None:
        if self.frames is not None:
            with self._lock:
                self._closed = True
                self.frames.stop()
        if self.cycles is not None:
            self.cycles.close()
