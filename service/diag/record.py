"""Record a live bench run: every raw frame into a log file, one row per engine cycle into a cycle record.

The frame log is written by ``can.Logger`` (format by suffix: ``.blf``, ``.asc``, ``.log`` =
candump ``-l``, ``.csv``, ``.trc``, ...) or, for ``.mf4``, by python-can's MF4 writer through
asammdf (:class:`railcal.diag.mf4.BatchedMF4Writer`), so ``railcal replay`` and any CAN tool can
read it back.

The cycle record (:mod:`railcal.diag.records`, CSV or MF4 by suffix, producer ``record``) has, per
engine cycle as railcal delimits it (``InputCodec`` + ``CycleAssembler``, the daemon's own chain):

- the validated inputs in engineering units and the inputs that were stale at the boundary;
- ``fe_predicted``, ``fe_measured``, ``o2_error``: the daemon's O2 model run over the same inputs
  in the recorder (the prediction uses the desired fuel, not theta, so it is the daemon's own);
- what the running daemon reported on the bus in its ``RC_Theta``/``RC_Status`` frames (decoded
  with cantools from the configured DBC): ``theta``, ``cell``, ``theta_valid``,
  ``theta_cycle_ref``, and from the latest ``RC_Status`` (``status_age_s`` says how old)
  ``learn_state``, ``learning``, ``freeze``/``freeze_reasons``, ``fault_bits``/``faults``,
  ``iteration``. Without a daemon on the bus these stay empty.

A cycle's row is written when the *next* cycle closes, so it carries the theta the daemon sent in
reaction to that cycle (matched by ``RC_Theta.CycleRef`` when the DBC has it, else the latest theta
seen). The daemon tags that theta with the counter value that closed the cycle, the record's
``counter``, so ``theta_cycle_ref`` = ``counter`` mod 256: the theta computed from this cycle and
applied in the next. ``time_s`` counts from the first frame of the recording; ``epoch_s`` is the boundary's
frame timestamp when the interface gives Unix times. The delivered fuel is not on the bus:
``fuel_actual_mg`` and ``fuel_estimated_mg`` stay empty (``railcal replay`` of the frame log
estimates it).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
from can.util import channel2int

from railcal.codec.routes import ThetaReport
from railcal.config import DaemonConfig
from railcal.daemon.assembler import CycleSample
from railcal.daemon.chain import InputChain
from railcal.daemon.learner import CycleResult
from railcal.diag import DaemonFrames
from railcal.diag.mf4 import BatchedMF4Writer, is_mf4
from railcal.diag.records import RecordWriter, cycle_row, epoch_or_none
from railcal.errors import ConfigError

DAEMON_FIELDS = ("theta", "cell", "learning", "iteration", "freeze", "freeze_reasons", "theta_valid", "theta_cycle_ref",
                 "learn_state", "fault_bits", "faults", "status_age_s")
"""Record columns that come from the daemon's frames (empty without a daemon on the bus)."""


class FrameLog:
    """A ``can.Logger`` that accepts frames from any interface.

    Some writers need an integer channel (BLF: 0..65535, ASC: 1..255); python-can derives it from
    the trailing digits of the channel name, which fails for names like ``bench-3f2a9c41``. Such
    frames are logged on the writer's default channel instead.

    :raises ConfigError: unknown log suffix or unwritable path.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.writer = BatchedMF4Writer(self.path) if is_mf4(self.path) else can.Logger(str(self.path))
        except ValueError as exc:
            raise ConfigError(f"--log {self.path}: {exc} (use .blf, .asc, .log, .csv, .trc, .mf4)") from None
        except OSError as exc:
            raise ConfigError(f"--log {self.path}: {exc}") from None
        self.frames = 0

    def write(self, msg: can.Message) -> None:
        ch = msg.channel
        if ch is not None and not isinstance(ch, int):
            n = channel2int(ch)
            if n is None or n > 254:
                msg.channel = None  # python-can buses hand every receiver its own copy
        self.writer.on_message_received(msg)
        self.frames += 1

    def close(self) -> None:
        self.writer.stop()


@dataclass
class RecordStats:
    frames: int = 0
    cycles: int = 0
    rows: int = 0
    theta_frames: int = 0
    status_frames: int = 0
    rc_crc_errors: int = 0
    rejected: int = 0
    duration_s: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class CycleRecorder:
    """Frames in, per-cycle rows of the cycle record out (dicts keyed by record column names).

    :param cfg: the daemon configuration (inputs, DBC, output messages, the O2 model's sections).
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.chain = InputChain(cfg, base_dir, on_cycle=self._on_cycle)  # its learner: the O2 model columns
        self.codec = self.chain.codec
        self.assembler = self.chain.assembler
        self.daemon = DaemonFrames.from_config(cfg, self.codec.dbcs)
        self._closed_rows: list[dict] = []
        self._pending: tuple[CycleResult | None, CycleSample] | None = None
        self._theta_by_ref: dict[int, ThetaReport] = {}
        self.cycles = 0
        self.t0: float | None = None
        """timestamp of the first frame: ``time_s`` counts from it"""

    def feed(self, msg: can.Message) -> list[dict]:
        """One frame; returns the rows completed by it (usually none, one at a cycle boundary)."""
        out: list[dict] = []
        if self.t0 is None:
            self.t0 = msg.timestamp
        kind = self.daemon.feed(msg)
        if kind is not None:
            th = self.daemon.theta
            if kind == "theta" and th is not None and th.cycle_ref is not None:
                self._theta_by_ref[th.cycle_ref] = th  # the latest theta answering each cycle
            return out
        self._closed_rows = out
        self.chain.feed(msg)
        self.chain.tick(msg.timestamp)
        return out

    def _on_cycle(self, res: CycleResult | None, s: CycleSample) -> None:
        self.cycles += 1
        if s.counter is not None:  # CycleRef wraps every 256 cycles: forget the answer to cycle c - 256
            self._theta_by_ref.pop(s.counter & 0xFF, None)
        prev, self._pending = self._pending, (res, s)
        if prev is not None:
            self._closed_rows.append(self.row(*prev))

    def finish(self) -> list[dict]:
        """The row of the last closed cycle (written at the end of the recording)."""
        prev, self._pending = self._pending, None
        return [self.row(*prev)] if prev is not None else []

    def row(self, res: CycleResult | None, s: CycleSample) -> dict:
        r = cycle_row(res, s, self.t0 if self.t0 is not None else s.time)
        r["cycle"] = s.index
        for k in DAEMON_FIELDS:
            r.pop(k, None)
        th, st = self.daemon.theta, self.daemon.status
        if s.counter is not None and (s.counter & 0xFF) in self._theta_by_ref:
            th = self._theta_by_ref[s.counter & 0xFF]  # the theta the daemon computed for this very cycle
        if th is not None:
            r.update({"theta": th.theta, "cell": th.cell,
                      "theta_valid": None if th.valid is None else int(th.valid), "theta_cycle_ref": th.cycle_ref})
        if st is not None:
            r.update({"learn_state": st.learn_state, "learning": int(st.learn_state == "learning"),
                      "freeze": st.freeze_reason, "freeze_reasons": "|".join(st.freeze), "fault_bits": st.fault_bits,
                      "faults": "|".join(st.faults), "iteration": st.iteration,
                      "status_age_s": max(s.time - st.time, 0.0)})
        return r


def record(bus: can.BusABC, cfg: DaemonConfig, log_path: str | Path, csv_path: str | Path,
           duration_s: float | None = None, cycles: int | None = None, base_dir: Path | None = None,
           stop: threading.Event | None = None, progress: Callable[[RecordStats], None] | None = None) -> RecordStats:
    """Listen on ``bus`` until ``duration_s``, ``cycles`` cycles (record rows) or ``stop`` is set.

    Every received frame goes to the log; every engine cycle to the cycle record ``csv_path``
    (CSV, or MF4 for ``.mf4``). Both files are complete and closed when this returns (also on
    KeyboardInterrupt).

    :raises ConfigError: a log suffix no writer knows, MF4 without the ``railcal[mdf]`` extra.
    """
    rec = CycleRecorder(cfg, base_dir)
    flog = FrameLog(log_path)
    stats = RecordStats()
    stop = stop or threading.Event()
    t_start = time.monotonic()
    t_end = t_start + duration_s if duration_s else None
    last_progress = 0.0
    try:
        w = RecordWriter(csv_path, "record")
        try:
            while not stop.is_set():
                now = time.monotonic()
                if t_end is not None and now >= t_end:
                    break
                if cycles is not None and stats.rows >= cycles:
                    break
                msg = bus.recv(timeout=0.05 if t_end is None else max(0.0, min(0.05, t_end - now)))
                if msg is not None:
                    flog.write(msg)
                    stats.frames += 1
                    if w.start_epoch is None and not w.rows:
                        w.start_epoch = epoch_or_none(msg.timestamp)
                    for row in rec.feed(msg):
                        if cycles is None or stats.rows < cycles:
                            w.write(row)
                            stats.rows += 1
                if progress is not None and now - last_progress >= 0.2:
                    last_progress = now
                    _fill(stats, rec, t_start)
                    progress(stats)
        except KeyboardInterrupt:  # Ctrl-C ends the recording; the files are completed below
            pass
        finally:
            if cycles is None or stats.rows < cycles:
                for row in rec.finish():
                    w.write(row)
                    stats.rows += 1
            w.close()
    finally:
        flog.close()
    _fill(stats, rec, t_start)
    return stats


def _fill(stats: RecordStats, rec: CycleRecorder, t_start: float) -> None:
    stats.cycles = rec.cycles
    stats.theta_frames = rec.daemon.theta_frames
    stats.status_frames = rec.daemon.status_frames
    stats.rc_crc_errors = rec.daemon.crc_errors
    stats.rejected = rec.codec.rejections.total
    stats.duration_s = round(time.monotonic() - t_start, 3)
