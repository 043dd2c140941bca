"""The ECU's A2L (ASAM MCD-2 MC) as railcal needs it: where a characteristic or measurement lives,
how its bytes encode a physical value, its limits, a map's axes, the DAQ events and the XCP-on-CAN IDs.

The A2L grammar is pya2ldb's (``pya2l``): it parses the file into an SQLite database (``.a2ldb``) that
is cached under a state or temp directory keyed by the file's SHA-256 and pya2ldb's version, never
next to the A2L (which may sit on a read-only file system). This module only interprets the parsed objects:

* data types ``UBYTE`` .. ``A_INT64``, ``FLOAT32_IEEE``, ``FLOAT64_IEEE``; byte order from the object's
  ``BYTE_ORDER`` or else ``MOD_COMMON``; ``MSB_LAST`` = little-endian (Intel), ``MSB_FIRST`` =
  big-endian (Motorola); word-swapped orders are refused (pya2ldb itself rejects the deprecated
  ``LITTLE_ENDIAN``/``BIG_ENDIAN`` keywords as syntax errors).
* pya2ldb's C++ parser reports syntax errors on stdout and goes on; they are captured at import and
  refused as :class:`A2lError` with the parser's line:column, so a broken A2L never half-loads.
* ``COMPU_METHOD`` both ways through pya2ldb's evaluators (``IDENTICAL``, ``LINEAR``, ``RAT_FUNC``,
  ``FORM``, ``TAB_*``); a physical value is rounded to the nearest raw integer and must lie within the
  characteristic's limits (``lowerLimit``..``upperLimit``) and the data type's range.
* ``VALUE``, ``CURVE`` and ``MAP`` characteristics whose axes are ``COM_AXIS`` (breakpoints in ECU
  memory, an ``AXIS_PTS`` object: read them and pass the bytes to :meth:`Axis.breakpoints`) or
  ``FIX_AXIS`` (``FIX_AXIS_PAR``, ``FIX_AXIS_PAR_DIST``, ``FIX_AXIS_PAR_LIST``: breakpoints in the A2L,
  as raw values converted by the axis's ``COMPU_METHOD``). ``STD_AXIS``, ``RES_AXIS`` and
  ``CURVE_AXIS`` are refused with :class:`A2lUnsupportedError`.
* map storage: ``COLUMN_DIR`` stores one column (one X breakpoint, all Y breakpoints) after the other,
  so Y varies fastest; ``ROW_DIR`` stores one row (one Y, all X), X fastest. railcal's cell number
  for speed band i and fuel band j is ``i * n_fuel + j`` (``railcal.numerics.cells``), so a map with
  X = speed and Y = fuel stored ``COLUMN_DIR`` has its cells in railcal's order.

pya2ldb 1.0's IF_DATA parser drops tagged values equal to 0 (``pya2l/aml/ifdata_parser.py``,
``tagged_struct``: ``if tmp_value:``), so ``EVENT 0`` in a measurement's ``DAQ_EVENT`` list vanished.
:func:`_event_lists` therefore parses that block with every event number shifted by +1 and shifts the
result back; it checks at import whether the parser still has the defect and skips the shift if not.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import math
import os
import re
import shutil
import struct
import sys
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from railcal.xcp.errors import A2lError, A2lNotFoundError, A2lUnsupportedError, A2lValueError

log = logging.getLogger("railcal.xcp.a2l")

DATATYPES: dict[str, tuple[str, int]] = {
    "UBYTE": ("B", 1), "SBYTE": ("b", 1), "UWORD": ("H", 2), "SWORD": ("h", 2),
    "ULONG": ("I", 4), "SLONG": ("i", 4), "A_UINT64": ("Q", 8), "A_INT64": ("q", 8),
    "FLOAT32_IEEE": ("f", 4), "FLOAT64_IEEE": ("d", 8),
}
"""ASAM data type -> (struct format letter, size in bytes)."""

BYTE_ORDERS = {"MSB_LAST": "little", "MSB_FIRST": "big"}

PYXCP_TYPES = {"UBYTE": "U8", "SBYTE": "I8", "UWORD": "U16", "SWORD": "I16", "ULONG": "U32",
               "SLONG": "I32", "A_UINT64": "U64", "A_INT64": "I64", "FLOAT32_IEEE": "F32",
               "FLOAT64_IEEE": "F64"}
"""ASAM data type -> pyxcp's DAQ type name."""

TIME_UNIT_S = {0: 1e-9, 1: 1e-8, 2: 1e-7, 3: 1e-6, 4: 1e-5, 5: 1e-4, 6: 1e-3, 7: 1e-2, 8: 1e-1, 9: 1.0}
"""XCP event channel TIME_UNIT code -> seconds."""


# --------------------------------------------------------------------------- value codecs

@dataclass(frozen=True)
class Encoding:
    """How one element is stored: ASAM data type and byte order.

    :ivar datatype: ``"UWORD"``, ``"FLOAT32_IEEE"`` ...
    :ivar byte_order: ``"little"`` (MSB_LAST, Intel) or ``"big"`` (MSB_FIRST, Motorola).
    """

    datatype: str
    byte_order: str

    @property
    def size(self) -> int:
        return DATATYPES[self.datatype][1]

    @property
    def is_float(self) -> bool:
        return self.datatype.startswith("FLOAT")

    @property
    def _fmt(self) -> str:
        return ("<" if self.byte_order == "little" else ">") + DATATYPES[self.datatype][0]

    @property
    def raw_range(self) -> tuple[float, float]:
        """Smallest and largest raw value of the data type."""
        if self.is_float:
            big = np.finfo(np.float32 if self.size == 4 else np.float64).max
            return -float(big), float(big)
        bits = 8 * self.size
        if DATATYPES[self.datatype][0].isupper():
            return 0, (1 << bits) - 1
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1

    def pack(self, raw: int | float) -> bytes:
        """Raw value -> bytes (the caller checked the range)."""
        return struct.pack(self._fmt, raw)

    def unpack(self, data: bytes) -> int | float:
        """Bytes (exactly :attr:`size` of them) -> raw value."""
        return struct.unpack(self._fmt, bytes(data))[0]


@dataclass(frozen=True)
class Conversion:
    """A ``COMPU_METHOD`` (pya2ldb evaluator) with its name, kind and unit."""

    name: str
    kind: str
    unit: str
    _evaluator: Any = field(repr=False, compare=False, default=None)

    def to_physical(self, raw: int | float) -> float:
        """Raw -> physical. Verbal tables (``TAB_VERB``) give the raw number back."""
        if self._evaluator is None or self.kind == "TAB_VERB":
            return float(raw)
        return float(self._evaluator.int_to_physical(raw))

    def to_raw(self, physical: float) -> float:
        """Physical -> raw, unrounded (the inverse of the COMPU_METHOD)."""
        if self._evaluator is None or self.kind == "TAB_VERB":
            return float(physical)
        return float(self._evaluator.physical_to_int(physical))


def _to_raw(path: str, name: str, enc: Encoding, conv: Conversion, physical: float) -> int | float:
    """Physical -> raw in the data type: rounded for integers, range-checked."""
    raw = conv.to_raw(physical)
    if not math.isfinite(raw):
        raise A2lValueError(path, name, f"{physical!r} has no raw value ({conv.name})")
    if not enc.is_float:
        raw = int(round(raw))
    lo, hi = enc.raw_range
    if not lo <= raw <= hi:
        raise A2lValueError(path, name, f"{physical!r} gives raw {raw!r}, outside {enc.datatype} [{lo}, {hi}]")
    return raw


# --------------------------------------------------------------------------- objects

@dataclass(frozen=True)
class Axis:
    """One axis of a CURVE or MAP.

    :ivar kind: ``"COM_AXIS"`` (breakpoints in ECU memory at :attr:`address`) or ``"FIX_AXIS"``.
    :ivar input_quantity: the MEASUREMENT the axis is looked up with (``Eng_Speed``).
    :ivar count: number of breakpoints.
    :ivar address: start of the breakpoints in ECU memory (``COM_AXIS``), else ``None``.
    :ivar extension: address extension of :attr:`address`.
    :ivar encoding: storage of one breakpoint (``COM_AXIS``), else ``None``.
    :ivar conversion: the axis's COMPU_METHOD.
    :ivar fixed_raw: the raw breakpoints (``FIX_AXIS``), else ``()``.
    :ivar reversed_storage: breakpoints stored last first (``INDEX_DECR``).
    :ivar name: the AXIS_PTS object (``COM_AXIS``) or ``None``.
    """

    kind: str
    input_quantity: str
    count: int
    address: int | None
    extension: int
    encoding: Encoding | None
    conversion: Conversion
    fixed_raw: tuple[float, ...] = ()
    reversed_storage: bool = False
    name: str | None = None
    lower: float = -math.inf
    upper: float = math.inf

    @property
    def size(self) -> int:
        """Bytes of the breakpoints in memory (0 for a fixed axis)."""
        return 0 if self.encoding is None else self.count * self.encoding.size

    def breakpoints(self, raw: bytes | None = None) -> np.ndarray:
        """Physical breakpoints, increasing index order.

        :param raw: the :attr:`size` bytes at :attr:`address` (``COM_AXIS``; ignored for ``FIX_AXIS``).
        :raises ValueError: ``raw`` missing or of the wrong length for a ``COM_AXIS``.
        """
        if self.kind == "FIX_AXIS":
            return np.array([self.conversion.to_physical(r) for r in self.fixed_raw], dtype=float)
        if raw is None or len(raw) != self.size:
            raise ValueError(f"axis {self.name}: need {self.size} bytes, got {None if raw is None else len(raw)}")
        n = self.encoding.size
        values = [self.conversion.to_physical(self.encoding.unpack(raw[k * n:(k + 1) * n]))
                  for k in range(self.count)]
        if self.reversed_storage:
            values.reverse()
        return np.array(values, dtype=float)

    def encode_breakpoints(self, physical) -> bytes:
        """Physical breakpoints -> the bytes stored at :attr:`address` (for an ECU image)."""
        if self.encoding is None:
            raise ValueError(f"axis {self.input_quantity}: fixed axis has no memory")
        values = [float(v) for v in physical]
        if len(values) != self.count:
            raise ValueError(f"axis {self.name}: {self.count} breakpoints, got {len(values)}")
        if self.reversed_storage:
            values.reverse()
        return b"".join(self.encoding.pack(_to_raw("", self.name or "", self.encoding, self.conversion, v))
                        for v in values)


@dataclass(frozen=True)
class Characteristic:
    """A calibration object railcal can write.

    :ivar kind: ``"VALUE"``, ``"CURVE"`` or ``"MAP"``.
    :ivar address: ECU address of the first function value.
    :ivar extension: address extension.
    :ivar encoding: storage of one function value.
    :ivar conversion: COMPU_METHOD of the values.
    :ivar lower, upper: physical limits (the values railcal may write).
    :ivar read_only: ``READ_ONLY`` in the A2L.
    :ivar shape: ``()`` for a VALUE, ``(nx,)`` for a CURVE, ``(nx, ny)`` for a MAP.
    :ivar axes: the axes, X first.
    :ivar index_mode: ``"COLUMN_DIR"`` or ``"ROW_DIR"`` (storage order of a MAP).
    """

    path: str
    name: str
    kind: str
    address: int
    extension: int
    encoding: Encoding
    conversion: Conversion
    lower: float
    upper: float
    read_only: bool
    shape: tuple[int, ...]
    axes: tuple[Axis, ...]
    index_mode: str

    @property
    def count(self) -> int:
        """Number of function values (cells)."""
        return int(np.prod(self.shape)) if self.shape else 1

    @property
    def size(self) -> int:
        """Bytes of all function values."""
        return self.count * self.encoding.size

    def element_offset(self, index: tuple[int, ...] = ()) -> int:
        """Byte offset of one value from :attr:`address`.

        :param index: ``()`` for a VALUE, ``(i,)`` for a CURVE, ``(i, j)`` (X index, Y index) for a MAP.
        :raises IndexError: wrong number of indices or out of the shape.
        """
        if len(index) != len(self.shape) or any(not 0 <= k < n for k, n in zip(index, self.shape)):
            raise IndexError(f"{self.name}: index {index} outside shape {self.shape}")
        if not index:
            return 0
        if len(index) == 1:
            flat = index[0]
        else:
            (i, j), (nx, ny) = index, self.shape
            flat = i * ny + j if self.index_mode == "COLUMN_DIR" else j * nx + i
        return flat * self.encoding.size

    def cell_index(self, cell: int) -> tuple[int, ...]:
        """railcal's cell number (row-major: X band i, Y band j -> ``i * ny + j``) -> map index."""
        if not 0 <= cell < self.count:
            raise IndexError(f"{self.name}: cell {cell} outside 0..{self.count - 1}")
        if len(self.shape) == 2:
            return divmod(cell, self.shape[1])
        return (cell,) if self.shape else ()

    def encode(self, physical: float) -> bytes:
        """One physical value -> its bytes, after the limit check.

        :raises A2lValueError: outside ``[lower, upper]``, not finite, or not representable.
        """
        p = float(physical)
        if not math.isfinite(p) or not self.lower <= p <= self.upper:
            raise A2lValueError(self.path, self.name, f"{physical!r} outside limits [{self.lower}, {self.upper}]")
        return self.encoding.pack(_to_raw(self.path, self.name, self.encoding, self.conversion, p))

    def decode(self, data: bytes) -> float:
        """Bytes of one value -> physical value."""
        return self.conversion.to_physical(self.encoding.unpack(data))

    def quantize(self, physical: float) -> float:
        """The physical value the ECU will hold after writing ``physical`` (raw rounding)."""
        return self.decode(self.encode(physical))

    def resolution(self, physical: float) -> float:
        """The step of the stored value at ``physical``: the physical distance to the neighbouring
        raw values (the larger one, so a non-linear COMPU_METHOD is covered) in the data type; for a
        float type the distance to the next representable raw value.

        :raises A2lValueError: ``physical`` has no raw value.
        """
        conv, enc = self.conversion, self.encoding
        raw = conv.to_raw(float(physical))
        if not math.isfinite(raw):
            raise A2lValueError(self.path, self.name, f"{physical!r} has no raw value ({conv.name})")
        if enc.is_float:
            ftype = np.float32 if enc.size == 4 else np.float64
            r = ftype(raw)
            neighbours = [float(np.nextafter(r, ftype(np.inf))), float(np.nextafter(r, ftype(-np.inf)))]
            base = float(r)
        else:
            lo, hi = enc.raw_range
            base = float(min(max(int(round(raw)), lo), hi))
            neighbours = [v for v in (base + 1, base - 1) if lo <= v <= hi]
        p0 = conv.to_physical(base)
        return max(abs(conv.to_physical(v) - p0) for v in neighbours)


@dataclass(frozen=True)
class Measurement:
    """An ECU variable railcal can read.

    :ivar events: event channel numbers the A2L allows for DAQ (``DAQ_EVENT`` lists; may be empty).
    :ivar default_events: the A2L's default event(s) for DAQ.
    """

    path: str
    name: str
    address: int
    extension: int
    encoding: Encoding
    conversion: Conversion
    lower: float
    upper: float
    unit: str
    events: tuple[int, ...]
    default_events: tuple[int, ...]
    fixed_events: bool

    @property
    def size(self) -> int:
        return self.encoding.size

    @property
    def pyxcp_type(self) -> str:
        """pyxcp's DAQ type name of the *unsigned integer of the same size* (``"U16"``).

        DAQ decodes with the slave's byte order; railcal asks for the bytes and decodes them itself
        with this measurement's :attr:`encoding`, so a Motorola value in an Intel ECU reads right.
        """
        return {1: "U8", 2: "U16", 4: "U32", 8: "U64"}[self.size]

    def decode(self, data: bytes) -> float:
        return self.conversion.to_physical(self.encoding.unpack(data))

    def decode_unsigned(self, value: int, slave_byte_order: str) -> float:
        """A DAQ value delivered as an unsigned integer in the slave's byte order -> physical."""
        return self.decode(int(value).to_bytes(self.size, slave_byte_order))

    def encode(self, physical: float) -> bytes:
        """Physical -> bytes (ECU side: the simulator fills its measurement memory with this)."""
        return self.encoding.pack(_to_raw(self.path, self.name, self.encoding, self.conversion, physical))


@dataclass(frozen=True)
class Event:
    """A DAQ event channel of the ECU (IF_DATA XCP DAQ EVENT).

    :ivar cycle_s: period of a cyclic event, ``None`` for a sporadic one (e.g. per engine cycle).
    """

    number: int
    name: str
    short_name: str
    cycle_s: float | None
    priority: int
    max_daq_lists: int


@dataclass(frozen=True)
class Page:
    number: int
    xcp_writable: bool


@dataclass(frozen=True)
class Segment:
    """A MEMORY_SEGMENT; :attr:`pages` from its IF_DATA XCP SEGMENT (empty: no page switching)."""

    name: str
    address: int
    size: int
    kind: str
    memory: str
    segment_number: int | None
    pages: tuple[Page, ...]

    @property
    def writable(self) -> bool:
        """Data in RAM, or pages of which at least one is XCP-writable."""
        if self.pages:
            return any(p.xcp_writable for p in self.pages)
        return self.memory == "RAM"

    def contains(self, address: int, length: int = 1) -> bool:
        return self.address <= address and address + length <= self.address + self.size


@dataclass(frozen=True)
class CanSettings:
    """IF_DATA XCP_ON_CAN: identifiers as on the bus (29-bit flag separate) and the bit rate."""

    master_id: int
    master_extended: bool
    slave_id: int
    slave_extended: bool
    baudrate: int | None
    broadcast_id: int | None = None

    @staticmethod
    def pyxcp_id(can_id: int, extended: bool) -> int:
        """The identifier in XCP's A2L/pyxcp form: bit 31 set for a 29-bit identifier."""
        return can_id | (0x80000000 if extended else 0)


@dataclass(frozen=True)
class ProtocolLayer:
    """IF_DATA XCP PROTOCOL_LAYER (what an XCP master would use to check the slave)."""

    version: int
    max_cto: int
    max_dto: int
    byte_order: str
    address_granularity: int
    optional_commands: tuple[str, ...]
    timeouts_ms: tuple[int, ...]


# --------------------------------------------------------------------------- loading

_IMPORT_LOCK = threading.Lock()


@contextmanager
def _quiet_pya2l():
    """pya2l installs rich traceback hooks and rich log handlers; keep railcal's own (one log format)."""
    hook = sys.excepthook
    root = logging.getLogger()
    guard = logging.NullHandler()
    root.addHandler(guard)  # pya2l adds a RichHandler only when the root logger has none
    try:
        yield
    finally:
        root.removeHandler(guard)
        sys.excepthook = hook
        top = logging.getLogger("pya2l")
        top.propagate = False
        if not any(isinstance(h, logging.NullHandler) for h in top.handlers):
            top.addHandler(logging.NullHandler())
        for name, lg in list(logging.Logger.manager.loggerDict.items()):
            if name.startswith("pya2l.") and isinstance(lg, logging.Logger):
                lg.handlers[:] = [h for h in lg.handlers if isinstance(h, logging.NullHandler)]


with _quiet_pya2l():
    import pya2l  # noqa: E402
    from pya2l.api import inspect as _inspect  # noqa: E402
    import pya2l.model as _model  # noqa: E402


@contextmanager
def _native_output(lines: list[str]):
    """Capture what pya2l's C++ parser writes to file descriptors 1 and 2 (spdlog, ``std::cerr``).

    The parser reports syntax errors there and carries on; :class:`A2l` turns its ``[error]`` lines
    into an :class:`A2lError`. Process-wide while active (an A2L is loaded at start-up).
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            lines.extend(sink.read().decode("utf-8", "replace").splitlines())


try:
    _PYA2L_VERSION = importlib.metadata.version("pya2ldb")
except importlib.metadata.PackageNotFoundError:
    _PYA2L_VERSION = "unknown"


def default_cache_dir() -> Path:
    """``$RAILCAL_A2L_CACHE``, else ``$XDG_CACHE_HOME/railcal/a2ldb``, else a per-user temp dir."""
    env = os.environ.get("RAILCAL_A2L_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "railcal" / "a2ldb"
    return Path(tempfile.gettempdir()) / f"railcal-a2ldb-{os.getuid() if hasattr(os, 'getuid') else 'u'}"


_EVENT_NUMBER = re.compile(r"(?<![A-Za-z0-9_])EVENT(\s+)(0[xX][0-9A-Fa-f]+|\d+)")


def _shift_events(text: str, delta: int) -> str:
    return _EVENT_NUMBER.sub(lambda m: f"EVENT{m.group(1)}{int(m.group(2), 0) + delta}", text)


class A2l:
    """A parsed A2L file. Objects are read on demand and cached; thread-safe.

    :param path: the ``.a2l`` file.
    :param cache_dir: where the parsed ``.a2ldb`` goes (default :func:`default_cache_dir`).
    :raises A2lError: unreadable file, or pya2ldb cannot parse it (its message included).
    """

    def __init__(self, path: str | Path, cache_dir: str | Path | None = None) -> None:
        self.path = str(path)
        p = Path(path)
        try:  # the parsed database depends on the file and on the parser's version
            digest = hashlib.sha256(p.read_bytes() + _PYA2L_VERSION.encode()).hexdigest()[:20]
        except OSError as e:
            raise A2lError(self.path, None, f"cannot read: {e.strerror or e}") from None
        self._lock = threading.RLock()
        self._cache: dict[tuple[str, str], Any] = {}
        self.db_path = self._parse(p, Path(cache_dir) if cache_dir else default_cache_dir(), digest)
        with _quiet_pya2l(), _native_output([]):
            try:
                self._session = pya2l.open_existing(str(self.db_path), loglevel="ERROR")
            except Exception as e:  # pya2l raises plain exceptions of many kinds
                raise A2lError(self.path, None, f"cannot open parsed database {self.db_path}: {e}") from None
        self._zero_bug = _ifdata_drops_zero(self._session)
        mod_common = _inspect.ModCommon.get(self._session)
        self.byte_order = self._byte_order(mod_common.byteOrder or "MSB_LAST", "MOD_COMMON")

    # -- parsing and the cache

    def _parse(self, src: Path, cache_dir: Path, digest: str) -> Path:
        target_dir = cache_dir / digest
        db = target_dir / (src.stem + ".a2ldb")
        if db.exists():
            return db
        with _IMPORT_LOCK:
            if db.exists():
                return db
            try:
                cache_dir.mkdir(parents=True, exist_ok=True)
                work = Path(tempfile.mkdtemp(prefix=f".{digest}-", dir=cache_dir))
            except OSError as e:
                raise A2lError(self.path, None, f"cannot create A2L cache in {cache_dir}: {e.strerror or e}") from None
            native: list[str] = []
            try:
                with _quiet_pya2l(), _native_output(native):
                    session = pya2l.import_a2l(str(src), output_dir=str(work), progress_bar=False,
                                               loglevel="ERROR", encoding="utf-8", force_overwrite=True)
                    session.close()
                errors = [line.split("[error]", 1)[1].strip() for line in native if "[error]" in line]
                if errors:
                    more = f" (+{len(errors) - 3} more)" if len(errors) > 3 else ""
                    raise A2lError(self.path, None, "syntax: " + "; ".join(errors[:3]) + more)
                for line in native:
                    log.debug("pya2ldb", extra={"output": line})
                try:
                    work.rename(target_dir)  # atomic; another process may have won the race
                except OSError:
                    if not db.exists():
                        raise
            except A2lError:
                raise
            except Exception as e:
                raise A2lError(self.path, None, f"pya2ldb cannot parse it: {e}") from None
            finally:
                shutil.rmtree(work, ignore_errors=True)
        if not db.exists():
            raise A2lError(self.path, None, f"pya2ldb produced no database in {target_dir}")
        return db

    def close(self) -> None:
        with self._lock:
            self._session.close()

    def __enter__(self) -> "A2l":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _cached(self, kind: str, name: str, build):
        with self._lock:
            key = (kind, name)
            if key not in self._cache:
                self._cache[key] = build()
            return self._cache[key]

    # -- helpers

    def _byte_order(self, keyword: str | None, obj: str) -> str:
        if keyword is None:
            return self.byte_order
        if keyword in BYTE_ORDERS:
            return BYTE_ORDERS[keyword]
        raise A2lUnsupportedError(self.path, obj, f"BYTE_ORDER {keyword} not supported (MSB_FIRST or MSB_LAST)")

    def _encoding(self, datatype: str | None, byte_order: str | None, obj: str) -> Encoding:
        if datatype not in DATATYPES:
            raise A2lUnsupportedError(self.path, obj, f"data type {datatype} not supported")
        return Encoding(datatype, self._byte_order(byte_order, obj))

    def _conversion(self, cm, obj: str) -> Conversion:
        if cm is None or isinstance(cm, str) or cm.__class__.__name__ == "NoCompuMethod":
            return Conversion("NO_COMPU_METHOD", "IDENTICAL", "")
        if cm.conversionType == "TAB_VERB":
            return Conversion(cm.name, "TAB_VERB", cm.unit or "")
        if cm.conversionType == "FORM" and not cm.formula.get("formula_inv"):
            # physical -> raw needs FORMULA_INV; reading still works
            return Conversion(cm.name, "FORM", cm.unit or "", _OneWay(cm.evaluator, self.path, obj))
        return Conversion(cm.name, cm.conversionType, cm.unit or "", cm.evaluator)

    # -- public lookups

    def characteristic(self, name: str) -> Characteristic:
        """The CHARACTERISTIC ``name`` (VALUE, CURVE or MAP).

        :raises A2lNotFoundError: no such characteristic.
        :raises A2lUnsupportedError: another type, an unsupported axis or record layout.
        """
        return self._cached("characteristic", name, lambda: self._characteristic(name))

    def _characteristic(self, name: str) -> Characteristic:
        try:
            c = _inspect.Characteristic(self._session, name)
        except ValueError:
            raise A2lNotFoundError(self.path, name, "no such CHARACTERISTIC") from None
        if c.type not in ("VALUE", "CURVE", "MAP"):
            raise A2lUnsupportedError(self.path, name, f"CHARACTERISTIC type {c.type} (need VALUE, CURVE or MAP)")
        rl = c.deposit
        if rl is None or not rl.fncValues.valid():
            raise A2lUnsupportedError(self.path, name, "record layout has no FNC_VALUES")
        if rl.fncValues.addresstype not in (None, "DIRECT"):
            raise A2lUnsupportedError(self.path, name, f"FNC_VALUES addressing {rl.fncValues.addresstype}")
        axes = tuple(self._axis(name, a, i) for i, a in enumerate(c.axisDescriptions))
        expected = {"VALUE": 0, "CURVE": 1, "MAP": 2}[c.type]
        if len(axes) != expected:
            raise A2lError(self.path, name, f"{c.type} needs {expected} AXIS_DESCR, has {len(axes)}")
        for other in rl.axes:
            if rl.axes[other]:
                raise A2lUnsupportedError(self.path, name, f"record layout {rl.name} stores axis {other} inline (STD_AXIS)")
        return Characteristic(
            path=self.path, name=name, kind=c.type, address=int(c.address), extension=int(c.ecuAddressExtension or 0),
            encoding=self._encoding(rl.fncValues.data_type, c.byteOrder, name),
            conversion=self._conversion(c.compuMethod, name),
            lower=float(c.lowerLimit), upper=float(c.upperLimit), read_only=bool(c.readOnly),
            shape=tuple(a.count for a in axes), axes=axes,
            index_mode=rl.fncValues.indexMode or "COLUMN_DIR")

    def _axis(self, owner: str, ad, index: int) -> Axis:
        label = f"{owner} axis {'XYZ45'[index]}"
        conv = self._conversion(ad.compuMethod, label)
        if ad.attribute == "COM_AXIS":
            ap = ad.axisPtsRef
            if ap is None:
                raise A2lError(self.path, label, "COM_AXIS without AXIS_PTS_REF")
            apl = ap.depositAttr
            x = apl.axes.get("x", {}) if apl is not None else {}
            pts = x.get("axis_pts")
            if pts is None:
                raise A2lUnsupportedError(self.path, ap.name, "AXIS_PTS record layout without AXIS_PTS_X")
            if set(x) - {"axis_pts"} or apl.fncValues.valid():
                raise A2lUnsupportedError(self.path, ap.name, f"AXIS_PTS record layout {apl.name}: only AXIS_PTS_X supported")
            if pts.addressing not in (None, "DIRECT"):
                raise A2lUnsupportedError(self.path, ap.name, f"axis addressing {pts.addressing}")
            return Axis(kind="COM_AXIS", input_quantity=ap.inputQuantity or ad.inputQuantity or "",
                        count=int(ap.maxAxisPoints), address=int(ap.address),
                        extension=int(ap.ecuAddressExtension or 0),
                        encoding=self._encoding(pts.data_type, ap.byteOrder, ap.name),
                        conversion=self._conversion(ap.compuMethod, ap.name),
                        reversed_storage=pts.indexIncr == "INDEX_DECR", name=ap.name,
                        lower=float(ap.lowerLimit), upper=float(ap.upperLimit))
        if ad.attribute == "FIX_AXIS":
            n = int(ad.maxAxisPoints)
            if ad.fixAxisParDist.valid():
                f = ad.fixAxisParDist
                raw = tuple(float(f.offset + k * f.distance) for k in range(f.numberapo))
            elif ad.fixAxisPar.valid():
                f = ad.fixAxisPar
                raw = tuple(float(f.offset + k * 2 ** f.shift) for k in range(f.numberapo))
            elif ad.fixAxisParList:
                raw = tuple(float(v) for v in ad.fixAxisParList)
            else:
                raise A2lError(self.path, label, "FIX_AXIS without FIX_AXIS_PAR, _DIST or _LIST")
            if len(raw) != n:
                raise A2lError(self.path, label, f"FIX_AXIS has {len(raw)} points, MAX_AXIS_POINTS {n}")
            return Axis(kind="FIX_AXIS", input_quantity=ad.inputQuantity or "", count=n, address=None,
                        extension=0, encoding=None, conversion=conv, fixed_raw=raw,
                        lower=float(ad.lowerLimit), upper=float(ad.upperLimit))
        if ad.attribute == "STD_AXIS":
            raise A2lUnsupportedError(self.path, owner, f"axis {'XYZ45'[index]} is a STD_AXIS (breakpoints stored "
                                      "inside the characteristic's record layout): not supported; railcal writes "
                                      "CURVE/MAP characteristics with COM_AXIS (an AXIS_PTS object) or FIX_AXIS axes")
        raise A2lUnsupportedError(self.path, label, f"{ad.attribute} not supported (COM_AXIS or FIX_AXIS)")

    def axis_pts(self, name: str) -> Axis:
        """An AXIS_PTS object by name (as a COM_AXIS), e.g. to lay out an ECU image.

        :raises A2lNotFoundError: no such AXIS_PTS.
        """
        def build() -> Axis:
            try:
                _inspect.AxisPts(self._session, name)
            except ValueError:
                raise A2lNotFoundError(self.path, name, "no such AXIS_PTS") from None
            for c in self._session.query(_model.Characteristic).all():
                for ad in c.axis_descr:
                    if ad.axis_pts_ref is not None and ad.axis_pts_ref.axisPoints == name:
                        return self._axis(c.name, _inspect.AxisDescr.get(self._session, ad), 0)
            raise A2lNotFoundError(self.path, name, "AXIS_PTS not used by any CHARACTERISTIC")
        return self._cached("axis_pts", name, build)

    def measurement(self, name: str) -> Measurement:
        """The MEASUREMENT ``name`` (a scalar).

        :raises A2lNotFoundError: no such measurement.
        :raises A2lUnsupportedError: array, bit mask, no ECU_ADDRESS, unsupported type.
        """
        return self._cached("measurement", name, lambda: self._measurement(name))

    def _measurement(self, name: str) -> Measurement:
        try:
            m = _inspect.Measurement(self._session, name)
        except ValueError:
            raise A2lNotFoundError(self.path, name, "no such MEASUREMENT") from None
        if m.ecuAddress is None:
            raise A2lUnsupportedError(self.path, name, "MEASUREMENT without ECU_ADDRESS")
        if m.arraySize or (m.matrixDim is not None and m.matrixDim.valid()):
            raise A2lUnsupportedError(self.path, name, "array MEASUREMENT (need a scalar)")
        if m.bitMask is not None and m.bitMask != (1 << (8 * DATATYPES.get(m.datatype, ("", 8))[1])) - 1:
            raise A2lUnsupportedError(self.path, name, f"BIT_MASK 0x{m.bitMask:X} not supported")
        kind, available, default = self._event_lists(m.measurement.if_data, name)
        conv = self._conversion(m.compuMethod, name)
        return Measurement(
            path=self.path, name=name, address=int(m.ecuAddress), extension=int(m.ecuAddressExtension or 0),
            encoding=self._encoding(m.datatype, m.byteOrder, name), conversion=conv,
            lower=float(m.lowerLimit), upper=float(m.upperLimit), unit=m.physUnit or conv.unit,
            events=available, default_events=default, fixed_events=kind == "FIXED_EVENT_LIST")

    def _event_lists(self, if_data, name: str) -> tuple[str | None, tuple[int, ...], tuple[int, ...]]:
        """(kind, allowed events, default events) of a MEASUREMENT's IF_DATA XCP DAQ_EVENT."""
        shift = 1 if self._zero_bug else 0
        for section in if_data or []:
            raw = section.raw
            if "DAQ_EVENT" not in raw:
                continue
            parsed = self._session._ifdata_parser.parse(_shift_events(raw, shift)) or {}
            for item in parsed.get("XCP", []):
                de = item.get("DAQ_EVENT") if isinstance(item, dict) else None
                if not de:
                    continue
                kind, body = next(iter(de.items()))
                body = body or {}

                def ev(block) -> tuple[int, ...]:
                    return tuple(int(e) - shift for e in (block or {}).get("EVENT", []))
                if kind == "FIXED_EVENT_LIST":
                    fixed = ev(body)
                    return kind, fixed, fixed
                avail = ev(body.get("AVAILABLE_EVENT_LIST"))
                default = ev(body.get("DEFAULT_EVENT_LIST"))
                return kind, tuple(sorted(set(avail) | set(default))), default
        return None, (), ()

    def _module_ifdata(self) -> list:
        def build():
            mod = self._session.query(_model.Module).first()
            return self._session.parse_ifdata(mod.if_data) if mod is not None else []
        return self._cached("module", "if_data", build)

    def _xcp(self) -> dict:
        for block in self._module_ifdata():
            if isinstance(block, dict) and "XCP" in block:
                merged: dict = {}
                for part in block["XCP"]:
                    merged.update(part)
                return merged
        raise A2lNotFoundError(self.path, "IF_DATA XCP", "the MODULE has no IF_DATA XCP")

    @property
    def events(self) -> tuple[Event, ...]:
        """The DAQ event channels (IF_DATA XCP DAQ EVENT), by number."""
        def build():
            daq = self._xcp().get("DAQ")
            if not daq:
                return ()
            tagged = next((x for x in daq if isinstance(x, dict)), {})
            out = []
            for e in tagged.get("EVENT", []):
                name, short, number, _kind, max_daq, cycle, unit, prio = e[:8]
                cycle_s = None if int(cycle) == 0 else int(cycle) * TIME_UNIT_S.get(int(unit), math.nan)
                out.append(Event(int(number), str(name), str(short), cycle_s, int(prio), int(max_daq)))
            return tuple(sorted(out, key=lambda ev: ev.number))
        return self._cached("module", "events", build)

    def event(self, key: int | str) -> Event:
        """An event by number, name or short name.

        :raises A2lNotFoundError: no such event.
        """
        for e in self.events:
            if key in (e.number, e.name, e.short_name):
                return e
        raise A2lNotFoundError(self.path, f"EVENT {key!r}", f"known: {[e.short_name for e in self.events]}")

    @property
    def can(self) -> CanSettings:
        """IF_DATA XCP XCP_ON_CAN identifiers and bit rate.

        :raises A2lNotFoundError: no XCP_ON_CAN block, or it has no CAN_ID_MASTER/CAN_ID_SLAVE.
        """
        def build():
            blk = self._xcp().get("XCP_ON_CAN")
            if not blk:
                raise A2lNotFoundError(self.path, "IF_DATA XCP", "no XCP_ON_CAN")
            params = next((x for x in blk[0] if isinstance(x, dict)), {})
            if "CAN_ID_MASTER" not in params or "CAN_ID_SLAVE" not in params:
                raise A2lNotFoundError(self.path, "XCP_ON_CAN", "CAN_ID_MASTER and CAN_ID_SLAVE required")

            def split(v: int) -> tuple[int, bool]:
                return int(v) & 0x1FFFFFFF, bool(int(v) & 0x80000000)
            m, mx = split(params["CAN_ID_MASTER"])
            s, sx = split(params["CAN_ID_SLAVE"])
            b = params.get("CAN_ID_BROADCAST")
            return CanSettings(m, mx, s, sx, params.get("BAUDRATE"), None if b is None else split(b)[0])
        return self._cached("module", "can", build)

    @property
    def protocol_layer(self) -> ProtocolLayer:
        def build():
            pl = self._xcp().get("PROTOCOL_LAYER")
            if not pl:
                raise A2lNotFoundError(self.path, "IF_DATA XCP", "no PROTOCOL_LAYER")
            tagged = next((x for x in pl if isinstance(x, dict)), {})
            return ProtocolLayer(version=int(pl[0]), timeouts_ms=tuple(int(t) for t in pl[1:8]),
                                 max_cto=int(pl[8]), max_dto=int(pl[9]),
                                 byte_order="big" if pl[10] == "BYTE_ORDER_MSB_FIRST" else "little",
                                 address_granularity={"ADDRESS_GRANULARITY_BYTE": 1, "ADDRESS_GRANULARITY_WORD": 2,
                                                      "ADDRESS_GRANULARITY_DWORD": 4}[pl[11]],
                                 optional_commands=tuple(tagged.get("OPTIONAL_CMD", [])))
        return self._cached("module", "protocol", build)

    @property
    def segments(self) -> tuple[Segment, ...]:
        """The MEMORY_SEGMENTs with their XCP pages."""
        def build():
            out = []
            for ms in _inspect.ModPar.get(self._session).memorySegments:
                number, pages = None, ()
                for blk in ms.if_data.if_data_parsed or []:
                    for part in blk.get("XCP", []) if isinstance(blk, dict) else []:
                        seg = part.get("SEGMENT") if isinstance(part, dict) else None
                        if seg:
                            number = int(seg[0])
                            tagged = next((x for x in seg if isinstance(x, dict)), {})
                            pages = tuple(Page(int(p[0]), p[3] != "XCP_WRITE_ACCESS_NOT_ALLOWED")
                                          for p in tagged.get("PAGE", []))
                out.append(Segment(ms.name, int(ms.address), int(ms.size), ms.prgType.name, ms.memoryType.name,
                                   number, pages))
            return tuple(out)
        return self._cached("module", "segments", build)

    def names(self, kind: str) -> list[str]:
        """All names of ``"CHARACTERISTIC"``, ``"MEASUREMENT"`` or ``"AXIS_PTS"`` objects (for messages)."""
        table = {"CHARACTERISTIC": _model.Characteristic, "MEASUREMENT": _model.Measurement,
                 "AXIS_PTS": _model.AxisPts}[kind]
        with self._lock:
            return sorted(r.name for r in self._session.query(table).all())

    def epk(self) -> tuple[int, str] | None:
        """(ADDR_EPK, EPK) of MOD_PAR: where the ECU keeps its software identification, and its value."""
        with self._lock:
            mp = _inspect.ModPar.get(self._session)
        addrs = mp.addrEpk or []
        return (int(addrs[0]), mp.epk) if addrs and mp.epk else None


class _OneWay:
    """A FORM conversion without FORMULA_INV: reading works, writing names the missing inverse."""

    def __init__(self, evaluator, path: str, obj: str) -> None:
        self.evaluator, self.path, self.obj = evaluator, path, obj

    def int_to_physical(self, i):
        return self.evaluator.int_to_physical(i)

    def physical_to_int(self, p):
        raise A2lUnsupportedError(self.path, self.obj, "FORM conversion has no FORMULA_INV (cannot write)")


def _ifdata_drops_zero(session) -> bool:
    """True if pya2ldb's IF_DATA parser loses ``EVENT 0`` (the defect described in the module doc)."""
    probe = "/begin IF_DATA XCP /begin DAQ_EVENT FIXED_EVENT_LIST EVENT 0 EVENT 1 /end DAQ_EVENT /end IF_DATA"
    parser = getattr(session, "_ifdata_parser", None)
    if parser is None or not getattr(parser, "root", None):
        return False
    try:
        got = parser.parse(probe)["XCP"][0]["DAQ_EVENT"]["FIXED_EVENT_LIST"]["EVENT"]
    except Exception:
        return False
    return list(got) != [0, 1]


def edges_from_breakpoints(breakpoints) -> list[float]:
    """Cell edges that put each breakpoint in its own cell: the midpoints between neighbours.

    railcal's cells are bands split by edges (``[cells]``); a map cell belongs to a breakpoint, so
    the band of breakpoint k is the half-way range to its neighbours.
    """
    bp = [float(b) for b in breakpoints]
    if any(b <= a for a, b in zip(bp, bp[1:])):
        raise ValueError(f"breakpoints must be strictly increasing: {bp}")
    return [(a + b) / 2 for a, b in zip(bp, bp[1:])]
