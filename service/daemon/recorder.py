"""The daemon's recording: raw frames through python-can's size-rotating logger (BLF/ASC/candump
log by suffix) and one CSV row per engine cycle, rotated by size as well."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import can

from railcal.config import INPUTS, RecordSection
from railcal.daemon.assembler import CycleSample
from railcal.daemon.guard import Freeze
from railcal.daemon.learner import CycleResult

log = logging.getLogger("railcal.record")

CYCLE_COLUMNS = ("cycle", "counter", "time", "theta", "cell", "learning", "freeze", "error", "fe_predicted",
                 "fe_measured", "iteration") + tuple(INPUTS)


class CycleCsv:
    """Per-cycle CSV with size rotation (``name.csv`` -> ``name.1.csv``, ``name.2.csv`` ...)."""

    def __init__(self, path: Path, max_bytes: int) -> None:
        self.base = Path(path)
        self.max_bytes = max_bytes
        self.rotations = 0
        self._open()

    def _open(self) -> None:
        self.base.parent.mkdir(parents=True, exist_ok=True)
        new = not self.base.exists() or self.base.stat().st_size == 0
        self._f = open(self.base, "a", newline="")
        self._w = csv.writer(self._f)
        if new:
            self._w.writerow(CYCLE_COLUMNS)

    def write(self, res: CycleResult, sample: CycleSample) -> None:
        v = sample.values
        self._w.writerow([res.index, sample.counter, f"{sample.time:.6f}", f"{res.theta:.6f}", res.cell,
                          int(res.learning), "|".join(Freeze.describe(res.freeze)),
                          "" if res.error is None else f"{res.error:.4e}",
                          "" if res.fe_predicted is None else f"{res.fe_predicted:.7f}",
                          "" if res.fe_measured is None else f"{res.fe_measured:.7f}", res.iteration]
                         + ["" if n not in v else f"{v[n]:.7g}" for n in INPUTS])
        if self._f.tell() > self.max_bytes:
            self._f.close()
            self.rotations += 1
            self.base.rename(self.base.with_suffix(f".{self.rotations}{self.base.suffix}"))
            self._open()

    def close(self) -> None:
        self._f.close()


class Recorder:
    """Both recordings of :class:`RecordSection`; each optional."""

    def __init__(self, cfg: RecordSection) -> None:
        self.frames = None
        self.cycles = None
        if cfg.frames is not None:
            cfg.frames.parent.mkdir(parents=True, exist_ok=True)
            self.frames = can.SizedRotatingLogger(base_filename=str(cfg.frames), max_bytes=cfg.max_bytes)
        if cfg.cycles_csv is not None:
            self.cycles = CycleCsv(cfg.cycles_csv, cfg.max_bytes)

    def frame(self, msg: can.Message) -> None:
        if self.frames is not None:
            self.frames.on_message_received(msg)

    def cycle(self, res: CycleResult, sample: CycleSample) -> None:
        if self.cycles is not None:
            self.cycles.write(res, sample)

    def close(self) -> None:
        if self.frames is not None:
            self.frames.stop()
        if self.cycles is not None:
            self.cycles.close()
