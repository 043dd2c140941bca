"""The per-cycle record: one schema, one writer, one reader, as CSV or MF4.

Every railcal tool that writes one row per engine cycle -- ``simulate --csv``, ``replay --csv``,
``record --csv``, the daemon's ``[record] cycles_csv`` and ``ecu-sim --csv`` -- writes it through
:class:`RecordWriter`, and every tool that reads one -- ``plot``, ``identify-sensor`` -- reads it
through :func:`read_record`. The columns are :data:`COLUMNS`, always all of them and in that order
in a CSV; a producer leaves empty what it does not know (simulate has no wall clock, a bus
recording no delivered fuel). Units are engineering units and are part of the column names
(``fuel_desired_mg``, ``intake_pressure_kpa``, ``intake_temp_degc``); railcal computes in SI
and converts only here (:data:`INPUT_COLUMNS`).

The format follows the file's suffix: ``.mf4`` is an ASAM MDF 4.10 file (asammdf, the optional
extra ``railcal[mdf]``) with one channel per column that has a value, named as the CSV column,
with its unit, over the master channel ``time`` (= ``time_s``); anything else is CSV.

A CSV is plain comma-separated UTF-8 text with one header line above the column names::

    # railcal cycle record; schema=1; producer=replay; railcal=0.1.0; start_epoch_s=1735732800.123456

naming the producer, the railcal version and, when the producer has a wall clock, the Unix time
``time_s`` counts from (MF4: the header's start time and description). Spreadsheets show it as
the first row; ``pandas.read_csv(path, comment="#")`` skips it. Files written before this schema
(the earlier per-tool layouts) are not read: make them again with the current railcal.
"""

from __future__ import annotations

import csv
import math
import os
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np

from railcal import __version__
from railcal.codec.status import Freeze
from railcal.diag.mf4 import EPOCH_2000, is_mf4, require_mdf
from railcal.errors import ConfigError
from railcal.numerics.timebase import cycle_time_s

SCHEMA = 1
TAG = "railcal cycle record"

Kind = Literal["float", "int", "text"]


@dataclass(frozen=True, slots=True)
class Column:
    """One column of the record."""

    name: str
    unit: str
    """as an MF4 channel shows it ("" = dimensionless or a code)"""
    kind: Kind
    fmt: str
    """CSV format of a float value"""
    doc: str
    """meaning, and which producers fill it"""


def _c(name: str, unit: str, kind: Kind, fmt: str, doc: str) -> Column:
    return Column(name, unit, kind, fmt, doc)


COLUMNS: tuple[Column, ...] = (
    _c("time_s", "s", "float", ".6f", "seconds since the record's start: the frames' clock (record, replay, "
                                      "daemon, ecu-sim: wall clock), engine time (simulate)"),
    _c("epoch_s", "s", "float", ".6f", "Unix time of the cycle boundary; empty without a wall clock (simulate, "
                                       "a log with relative timestamps)"),
    _c("cycle", "", "int", "", "engine cycle: the producer's running number, from 0"),
    _c("counter", "", "int", "", "the ECU's cycle counter value that closed this cycle (counter-delimited "
                                 "cycles; the daemon's RC_Theta.CycleRef for the cycle is its low byte)"),
    _c("rpm", "1/min", "float", ".3f", "engine speed"),
    _c("fuel_desired_mg", "mg", "float", ".6f", "desired fuel per cylinder and cycle (the ECU's demand)"),
    _c("fuel_actual_mg", "mg", "float", ".6f", "fuel delivered, the simulator's truth (simulate, ecu-sim)"),
    _c("fuel_estimated_mg", "mg", "float", ".6f", "fuel delivered, estimated from the O2 error (replay; the last "
                                                  "1 + sensor-delay cycles have none)"),
    _c("theta", "", "float", ".7f", "injector correction factor: computed for this cycle (simulate, replay, "
                                    "daemon), sent by the daemon for it (record), applied to it (ecu-sim)"),
    _c("cell", "", "int", "", "learning cell (speed x fuel grid)"),
    _c("learning", "", "int", "", "1 when the learning law ran this cycle (record: the daemon's learn_state "
                                  "is learning)"),
    _c("iteration", "", "int", "", "completed learning iterations of the cell"),
    _c("freeze", "", "int", "", "FreezeReason bit mask (0 = not frozen)"),
    _c("freeze_reasons", "", "text", "", "the set FreezeReason bits by name, |-separated"),
    _c("fe_predicted", "", "float", ".7f", "exhaust O2 mass fraction predicted by the model, F^_e, with the "
                                           "configured sensor dynamics"),
    _c("fe_measured", "", "float", ".7f", "exhaust O2 mass fraction measured by the lambda sensor, F_e (after a "
                                          "learned overrun offset)"),
    _c("o2_error", "", "float", ".6e", "e = fe_measured - fe_predicted, the error the learning law uses"),
    _c("fe_true", "", "float", ".7f", "true exhaust O2 mass fraction of the simulated engine (ecu-sim)"),
    _c("intake_pressure_kpa", "kPa", "float", ".4f", "intake manifold pressure (absolute)"),
    _c("intake_temp_degc", "°C", "float", ".3f", "intake manifold temperature"),
    _c("exhaust_pressure_kpa", "kPa", "float", ".4f", "exhaust manifold pressure (absolute)"),
    _c("exhaust_temp_degc", "°C", "float", ".3f", "exhaust manifold temperature"),
    _c("intake_o2", "", "float", ".6f", "intake O2 mass fraction (input intake_o2)"),
    _c("exhaust_o2", "", "float", ".7f", "exhaust O2 mass fraction as received (input exhaust_o2)"),
    _c("rail_pressure_mpa", "MPa", "float", ".4f", "rail pressure"),
    _c("lambda_state", "", "int", "", "lambda module state code (input lambda_state)"),
    _c("learn_enable", "", "int", "", "the ECU's learning enable (input learn_enable)"),
    _c("reset_learning", "", "int", "", "the bench's learning reset request, acts on 0 -> 1 (input reset_learning)"),
    _c("theta_applied", "", "float", ".6f", "theta the ECU reports applied (input theta_applied)"),
    _c("theta_applied_ref", "", "int", "", "cycle reference of the applied theta (input theta_applied_ref)"),
    _c("theta_source", "", "int", "", "where the ECU's theta came from: 0 default, 1 railcal, 2 fallback "
                                      "(timeout), 3 fallback (E2E) (input theta_source; ecu-sim)"),
    _c("stale", "", "text", "", "inputs older than their timeout at the boundary, |-separated"),
    _c("theta_valid", "", "int", "", "RC_Theta's valid flag (record)"),
    _c("theta_cycle_ref", "", "int", "", "RC_Theta's CycleRef: the cycle counter value the theta answers (record)"),
    _c("learn_state", "", "text", "", "the daemon's learn state from RC_Status (record)"),
    _c("fault_bits", "", "int", "", "the daemon's FaultBits from RC_Status (record)"),
    _c("faults", "", "text", "", "the set FaultBits by name, |-separated (record)"),
    _c("status_age_s", "s", "float", ".3f", "age of the RC_Status the row's status fields come from (record)"),
)
NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
BY_NAME: dict[str, Column] = {c.name: c for c in COLUMNS}
_LAYOUT = tuple((c.name, c.kind, c.fmt) for c in COLUMNS)

INPUT_COLUMNS: dict[str, tuple[str, float, float]] = {
    "engine_speed": ("rpm", 1.0, 0.0),
    "fuel_desired": ("fuel_desired_mg", 1e6, 0.0),
    "exhaust_o2": ("exhaust_o2", 1.0, 0.0),
    "intake_pressure": ("intake_pressure_kpa", 1e-3, 0.0),
    "intake_temp": ("intake_temp_degc", 1.0, -273.15),
    "exhaust_pressure": ("exhaust_pressure_kpa", 1e-3, 0.0),
    "exhaust_temp": ("exhaust_temp_degc", 1.0, -273.15),
    "intake_o2": ("intake_o2", 1.0, 0.0),
    "rail_pressure": ("rail_pressure_mpa", 1e-6, 0.0),
    "cycle_counter": ("counter", 1.0, 0.0),
    "lambda_state": ("lambda_state", 1.0, 0.0),
    "learn_enable": ("learn_enable", 1.0, 0.0),
    "reset_learning": ("reset_learning", 1.0, 0.0),
    "theta_applied": ("theta_applied", 1.0, 0.0),
    "theta_applied_ref": ("theta_applied_ref", 1.0, 0.0),
    "theta_source": ("theta_source", 1.0, 0.0),
}
"""Logical input (SI, :data:`railcal.config.INPUTS`) -> (column, scale, offset): column = SI * scale + offset."""

PRODUCERS = ("simulate", "replay", "record", "daemon", "ecu-sim")


def record_format(path: str | Path) -> Literal["csv", "mf4"]:
    """``"mf4"`` for a ``.mf4`` suffix, else ``"csv"``."""
    return "mf4" if is_mf4(path) else "csv"


def check_format(path: str | Path | None) -> None:
    """Refuse, before any work, a record path this installation cannot write (``.mf4`` without asammdf).

    :raises ConfigError: :data:`railcal.diag.mf4.MDF_HINT`, naming the path.
    """
    if path is not None and record_format(path) == "mf4":
        require_mdf(path)


def epoch_or_none(t: float | None) -> float | None:
    """``t`` if it is a Unix time (after 2000-01-01), else None (a relative clock)."""
    return float(t) if t is not None and math.isfinite(t) and t >= EPOCH_2000 else None


# -- rows ----------------------------------------------------------------------------------------------

def input_cells(values: Mapping[str, float], stale: Iterable[str] = ()) -> dict[str, Any]:
    """The input columns of a cycle from SI values (``CycleSample.values``) and its stale inputs."""
    row: dict[str, Any] = {}
    for name, (col, scale, offset) in INPUT_COLUMNS.items():
        v = values.get(name)
        if v is not None:
            row[col] = v * scale + offset
    row["stale"] = "|".join(sorted(stale))
    return row


def cycle_row(res: Any, sample: Any, t0: float) -> dict[str, Any]:
    """The row of one cycle of the daemon's input chain.

    :param res: the learner's :class:`railcal.daemon.learner.CycleResult` (None: a chain without learner).
    :param sample: the :class:`railcal.daemon.assembler.CycleSample`.
    :param t0: the time ``time_s`` counts from, on the sample's clock.
    """
    row = input_cells(sample.values, sample.stale)
    row.update({"time_s": sample.time - t0, "epoch_s": epoch_or_none(sample.time),
                "cycle": sample.index if res is None else res.index})
    if sample.counter is not None:
        row["counter"] = sample.counter
    if res is not None:
        row.update({"theta": res.theta, "cell": res.cell, "learning": int(res.learning), "iteration": res.iteration,
                    "freeze": res.freeze, "freeze_reasons": "|".join(Freeze.describe(res.freeze)),
                    "fe_predicted": res.fe_predicted, "fe_measured": res.fe_measured, "o2_error": res.error})
    return row


def cycle_times(rpm: np.ndarray) -> np.ndarray:
    """Start time of each cycle (s from the first), from the speed: a four-stroke cycle lasts 120/rpm s."""
    rpm = np.asarray(rpm, dtype=float)
    return np.concatenate(([0.0], np.cumsum(cycle_time_s(rpm))[:-1])) if len(rpm) else np.zeros(0)


def trace_rows(trace: Any) -> list[dict[str, Any]]:
    """Rows of an offline run (:class:`railcal.sim.offline.Trace`): engine time, the plant's delivered fuel."""
    t = cycle_times(trace.rpm)
    cols = {"cycle": trace.cycle, "rpm": trace.rpm, "fuel_desired_mg": trace.desired_mg,
            "fuel_actual_mg": trace.actual_mg, "theta": trace.theta, "fe_predicted": trace.fe_predicted,
            "fe_measured": trace.fe_measured, "o2_error": trace.error, "learning": trace.learning, "cell": trace.cell}
    return [{"time_s": t[k], **{c: v[k] for c, v in cols.items()}} for k in range(len(t))]


def ecu_rows(rec: Any) -> list[dict[str, Any]]:
    """Rows of the ECU simulator's ground truth (:class:`railcal.sim.ecu.EcuRecord`), on its wall
    clock (``time_s`` from its first injection; :func:`ecu_start` is that as a Unix time)."""
    t0 = rec.wall[0] if rec.wall else 0.0
    return [{"time_s": rec.wall[k] - t0, "epoch_s": epoch_or_none(rec.wall[k]), "cycle": k, "rpm": rec.rpm[k],
             "fuel_desired_mg": rec.desired_mg[k], "fuel_actual_mg": rec.actual_mg[k], "theta": rec.theta[k],
             "theta_source": rec.source[k], "fe_true": rec.fe_true[k]} for k in range(len(rec.actual_mg))]


def ecu_start(rec: Any) -> float | None:
    """The Unix time an ECU simulator record's ``time_s`` counts from."""
    return epoch_or_none(rec.wall[0]) if rec.wall else None


# -- writer ---------------------------------------------------------------------------------------------

def _is_empty(v: Any) -> bool:
    if v is None:
        return True
    if isinstance(v, str):
        return v == ""
    return isinstance(v, (float, np.floating)) and not math.isfinite(v)


_INF = (math.inf, -math.inf)


def csv_cells(row: Mapping[str, Any]) -> list[str]:
    """The CSV cells of a row, in :data:`COLUMNS` order: empty for None, "" and non-finite numbers."""
    get = row.get
    out = []
    for name, kind, fmt in _LAYOUT:
        v = get(name)
        if v is None or (kind != "text" and (v != v or v in _INF)):
            out.append("")
        elif kind == "float":
            out.append(format(float(v), fmt))
        elif kind == "int":
            out.append(str(int(v)))
        else:
            out.append(str(v))
    return out


def header_line(producer: str, start_epoch: float | None) -> str:
    """The comment line above the column names (no comma in it: a spreadsheet keeps it in one cell)."""
    parts = [TAG, f"schema={SCHEMA}", f"producer={producer}", f"railcal={__version__}"]
    if start_epoch is not None:
        iso = datetime.fromtimestamp(start_epoch, UTC).isoformat(timespec="microseconds")
        parts += [f"start_epoch_s={start_epoch:.6f}", f"start={iso}"]
    return "# " + "; ".join(parts)


def parse_header(line: str) -> dict[str, str] | None:
    """``{"schema": "1", "producer": ..., ...}`` from a header line (CSV or MF4 description), None if it is none."""
    text = line.strip().lstrip("#").strip().rstrip(",").strip().strip('"')
    if not text.startswith(TAG):
        return None
    return {m.group(1): m.group(2) for m in re.finditer(r"(\w+)=([^;]*)", text)}


def _next_free(path: Path) -> Path:
    """``name.N.suffix`` with the first N >= 1 that does not exist."""
    n = 1
    while True:
        cand = path.with_name(f"{path.stem}.{n}{path.suffix}")
        if not cand.exists():
            return cand
        n += 1


class RecordWriter:
    """Writes a record, one row (a dict keyed by column names) at a time.

    A CSV is streamed: the header line and the column names go out with the first row (or at
    :meth:`close`), each row as it comes. An MF4 collects the rows and is written by asammdf at
    :meth:`close`.

    :param path: the file; ``.mf4`` -> MF4, else CSV (``fmt`` overrides).
    :param producer: who writes it (:data:`PRODUCERS`), named in the header.
    :param start_epoch: the Unix time ``time_s`` counts from, if the producer has a wall clock
        (may also be set later, before the first row).
    :param append: CSV only (the daemon): continue an existing record of this schema, taking its
        ``start_epoch``; any other existing file is moved aside to ``name.N.suffix`` first.
    :param max_bytes: CSV only: past this size the file is moved to ``name.N.suffix`` and a new one
        begun (N: the first free number, so nothing is overwritten).
    :param flush_s: CSV only: hand the rows to the OS at least this often (s; 0: every row), so
        that a killed process loses at most the rows of the last ``flush_s`` (the daemon: 0.5 s).
    :raises ConfigError: MF4 without asammdf.
    :raises OSError: the file cannot be opened.
    """

    def __init__(self, path: str | Path, producer: str, *, start_epoch: float | None = None,
                 append: bool = False, max_bytes: int | None = None, flush_s: float | None = None,
                 fmt: Literal["csv", "mf4"] | None = None) -> None:
        self.path = Path(path)
        self.producer = producer
        self.start_epoch = start_epoch
        self.format = fmt or record_format(self.path)
        self.max_bytes = max_bytes
        self.flush_s = flush_s
        self._flushed = time.monotonic()
        self.rows = 0
        self.rotations = 0
        self._f: IO[str] | None = None
        self._w: Any = None
        self._started = False
        self._columns: dict[str, list] | None = None
        if self.format == "mf4":
            if append:
                raise ValueError("an MF4 record cannot be appended to")
            require_mdf(self.path)
            self._columns = {c: [] for c in NAMES}
            return
        if append:
            self._resume()
        else:
            self._open("w")

    # -- CSV ---------------------------------------------------------------------------------------
    def _open(self, mode: str) -> None:
        self._f = open(self.path, mode, newline="", encoding="utf-8")
        self._w = csv.writer(self._f, lineterminator="\n")
        self._started = mode == "a"

    def _resume(self) -> None:
        """Append to an existing record of this schema, or move any other file aside."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self.path.stat().st_size > 0:
            meta, names = _peek_csv_header(self.path)
            if meta is not None and names == NAMES:
                if self.start_epoch is None and meta.get("start_epoch_s"):
                    self.start_epoch = _float(meta["start_epoch_s"])
                self._open("a")
                return
            os.replace(self.path, _next_free(self.path))
        self._open("w")

    def _start(self) -> None:
        assert self._f is not None
        self._f.write(header_line(self.producer, self.start_epoch) + "\n")
        self._w.writerow(NAMES)
        self._started = True

    def write(self, row: Mapping[str, Any]) -> None:
        """One cycle; missing columns are empty, unknown keys are an error (a typo would lose a column).

        :raises KeyError: a key that is no column.
        """
        unknown = row.keys() - BY_NAME.keys()
        if unknown:
            raise KeyError(f"not record columns: {', '.join(sorted(unknown))}")
        self.rows += 1
        if self._columns is not None:
            for c in NAMES:
                self._columns[c].append(row.get(c))
            return
        if not self._started:
            self._start()
        f = self._f
        assert f is not None  # opened by _start()
        self._w.writerow(csv_cells(row))
        if self.flush_s is not None and (now := time.monotonic()) - self._flushed >= self.flush_s:
            f.flush()
            self._flushed = now
        if self.max_bytes and f.tell() > self.max_bytes:
            f.close()
            os.replace(self.path, _next_free(self.path))
            self.rotations += 1
            self._open("w")

    def write_all(self, rows: Iterable[Mapping[str, Any]]) -> RecordWriter:
        for r in rows:
            self.write(r)
        return self

    def close(self) -> None:
        """Complete the file (an MF4 is written now)."""
        if self._columns is not None:
            cols, self._columns = self._columns, None
            if cols is not None:
                _write_mf4(self.path, self.producer, self.start_epoch, cols, self.rows)
            return
        if self._f is not None:
            if not self._started:
                self._start()
            self._f.close()
            self._f = None

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._f is not None:
            self._f.close()
            self._f = None


def write_record(path: str | Path, producer: str, rows: Iterable[Mapping[str, Any]],
                 start_epoch: float | None = None) -> int:
    """Write a whole record; returns the number of rows."""
    with RecordWriter(path, producer, start_epoch=start_epoch) as w:
        w.write_all(rows)
    return w.rows


def _mf4_array(col: Column, values: list) -> np.ndarray | None:
    """The channel samples of one column, or None if it has no value at all."""
    empty = [_is_empty(v) for v in values]
    if all(empty):
        return None
    if col.kind == "text":
        return np.array([b"" if e else str(v).encode("utf-8") for v, e in zip(values, empty)])
    if col.kind == "int" and not any(empty):
        return np.array([int(v) for v in values], dtype=np.int64)
    if col.kind == "int":
        return np.array([math.nan if e else float(int(v)) for v, e in zip(values, empty)], dtype=np.float64)
    # the CSV's resolution, so that both forms of a record hold the same numbers
    return np.array([math.nan if e else float(format(float(v), col.fmt)) for v, e in zip(values, empty)],
                    dtype=np.float64)


def _write_mf4(path: Path, producer: str, start_epoch: float | None, cols: dict[str, list], n: int) -> None:
    """One channel group: master ``time`` = time_s, one channel per column that has a value."""
    from asammdf import MDF, Signal

    t = _mf4_array(BY_NAME["time_s"], cols["time_s"])
    t = np.full(n, math.nan) if t is None else t
    if n and not np.isfinite(t).all():
        raise ValueError("every row of an MF4 record needs time_s")
    mdf = MDF(version="4.10")
    if start_epoch is not None:
        mdf.header.start_time = datetime.fromtimestamp(start_epoch, UTC)
    mdf.header.comment = header_line(producer, start_epoch)
    mdf.header.author = f"railcal {__version__}"
    signals = []
    for col in COLUMNS:
        if col.name == "time_s":
            continue
        samples = _mf4_array(col, cols[col.name])
        if samples is None:
            continue
        signals.append(Signal(samples, t, name=col.name, unit=col.unit, comment=col.doc,
                              encoding="utf-8" if col.kind == "text" else None))
    if signals:
        mdf.append(signals, comment=f"{TAG}: one sample per engine cycle ({producer})", acq_name="railcal")
    with open(path, "wb") as f:  # a file object: asammdf would otherwise rename a non-.mf4 path
        mdf.save(f, overwrite=True, compression=2)
    mdf.close()


# -- reader ---------------------------------------------------------------------------------------------

@dataclass
class CycleRecord:
    """A record read back: every column of :data:`COLUMNS` as an array of one value per cycle.

    Numeric columns are float arrays (NaN = empty), text columns arrays of str ("" = empty); a
    column the file does not have is all empty.
    """

    path: Path
    producer: str | None
    """who wrote it (header), None if the header line is gone"""
    version: str | None
    """railcal version that wrote it"""
    start_epoch: float | None
    data: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.data["cycle"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def has(self, name: str) -> bool:
        """Whether the column holds at least one value."""
        a = self.data[name]
        return bool(np.any(a != "")) if a.dtype == object else bool(np.isfinite(a).any())

    def delivered_fuel(self) -> tuple[np.ndarray, str | None]:
        """(fuel delivered in mg, ``"actual"`` | ``"estimated"`` | None when the record has none)."""
        if self.has("fuel_actual_mg"):
            return self.data["fuel_actual_mg"], "actual"
        if self.has("fuel_estimated_mg"):
            return self.data["fuel_estimated_mg"], "estimated"
        return self.data["fuel_actual_mg"], None


def _float(s: str) -> float:
    return float(s) if s.strip() else math.nan


def _peek_csv_header(path: Path) -> tuple[dict[str, str] | None, tuple[str, ...]]:
    """(header fields or None, column names) of a CSV record."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = csv.reader(f)
        first = next(rows, [])
        meta = parse_header(",".join(first)) if first and first[0].startswith("#") else None
        names = next(rows, []) if meta is not None or (first and first[0].startswith("#")) else first
    return meta, tuple(n for n in (c.strip() for c in names) if n)


def read_record(path: str | Path) -> CycleRecord:
    """Read a record written by :class:`RecordWriter` (CSV or MF4, by suffix).

    :raises ConfigError: missing file, a directory, not a record of this schema (older railcal
        layouts included), a cell that is not a number, no rows; MF4 without asammdf or unreadable.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, not a cycle record")
    if not p.is_file():
        raise ConfigError(f"{p}: file not found")
    rec = _read_mf4(p) if is_mf4(p) else _read_csv(p)
    if not len(rec):
        raise ConfigError(f"{p}: no rows")
    return rec


def _not_a_record(p: Path, names: Iterable[str]) -> ConfigError:
    shown = ", ".join(list(names)[:12]) or "(none)"
    return ConfigError(f"{p}: not a railcal cycle record (needs the columns time_s, cycle, ...; it has {shown}). "
                       "Records of railcal versions before the one schema are not read: make them again")


def _read_csv(p: Path) -> CycleRecord:
    try:
        with open(p, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a CSV railcal wrote (not UTF-8 text at byte {exc.start})") from None
    except csv.Error as exc:
        raise ConfigError(f"{p}: not a valid CSV file: {exc}") from None
    meta = None
    if rows and rows[0] and rows[0][0].startswith("#"):
        meta = parse_header(",".join(rows[0]))
        rows = rows[1:]
    if not rows:
        raise _not_a_record(p, [])
    head = [c.strip() for c in rows[0]]
    while head and not head[-1]:
        head.pop()
    if not {"time_s", "cycle"} <= set(head):
        raise _not_a_record(p, head)
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    n = len(body)
    index = {name: i for i, name in enumerate(head)}
    data: dict[str, np.ndarray] = {}
    for col in COLUMNS:
        i = index.get(col.name)
        cells = [r[i].strip() if i is not None and i < len(r) else "" for r in body]
        if col.kind == "text":
            data[col.name] = np.array(cells, dtype=object)
            continue
        vals = np.empty(n)
        for k, s in enumerate(cells):
            try:
                vals[k] = _float(s)
            except ValueError:
                raise ConfigError(f"{p}: column {col.name}: not a number in data row {k + 1}: {s[:20]!r}") from None
        data[col.name] = vals
    if n and not np.isfinite(data["cycle"]).all():
        bad = int(np.argmax(~np.isfinite(data["cycle"])))
        raise ConfigError(f"{p}: column cycle: not a number in data row {bad + 1}")
    meta = meta or {}
    return CycleRecord(p, meta.get("producer"), meta.get("railcal"), _meta_epoch(meta), data)


def _meta_epoch(meta: Mapping[str, str]) -> float | None:
    try:
        return epoch_or_none(float(meta["start_epoch_s"]))
    except (KeyError, ValueError):
        return None


def _read_mf4(p: Path) -> CycleRecord:
    require_mdf(p)
    from asammdf import MDF

    try:
        mdf = MDF(p)
    except Exception as exc:  # noqa: BLE001 - asammdf raises many kinds on a damaged file
        raise ConfigError(f"{p}: cannot read MF4: {type(exc).__name__}: {exc}") from None
    try:
        meta = parse_header(mdf.header.description or "") or {}
        if "cycle" not in mdf.channels_db:
            raise _not_a_record(p, [n for n in mdf.channels_db if n != "time"])
        cyc = mdf.get("cycle")
        n = len(cyc.samples)
        data: dict[str, np.ndarray] = {"time_s": np.asarray(cyc.timestamps, dtype=float)}
        for col in COLUMNS:
            if col.name == "time_s":
                continue
            if col.name not in mdf.channels_db:
                data[col.name] = np.full(n, "", dtype=object) if col.kind == "text" else np.full(n, math.nan)
                continue
            s = mdf.get(col.name).samples
            if col.kind == "text":
                data[col.name] = np.array([x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in s],
                                          dtype=object)
            else:
                data[col.name] = np.asarray(s, dtype=float)
    finally:
        mdf.close()
    return CycleRecord(p, meta.get("producer"), meta.get("railcal"), _meta_epoch(meta), data)


def schema_markdown() -> str:
    """The column table of ``docs/records.md`` (a test keeps the file in step with :data:`COLUMNS`)."""
    lines = ["| column | unit (MF4) | meaning |", "| --- | --- | --- |"]
    for c in COLUMNS:
        kind = {"int": "integer", "text": "text", "float": ""}[c.kind]
        unit = c.unit or ("-" if not kind else kind)
        lines.append(f"| `{c.name}` | {unit} | {c.doc.replace('|', '&#124;')} |")
    return "\n".join(lines) + "\n"


__all__ = ["BY_NAME", "COLUMNS", "INPUT_COLUMNS", "NAMES", "PRODUCERS", "SCHEMA", "Column", "CycleRecord",
           "RecordWriter", "check_format", "cycle_row", "cycle_times", "ecu_rows", "ecu_start", "epoch_or_none",
           "header_line", "input_cells",
           "parse_header", "read_record", "record_format", "schema_markdown", "trace_rows", "write_record"]
