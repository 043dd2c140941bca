"""railcal's XCP master: pyxcp on its own python-can bus, characteristics and measurements by A2L name.

Nothing of the protocol is written here; pyxcp builds and parses every packet. What this module adds:

* **Configuration in code.** pyxcp's traitlets application comes from
  ``create_application_from_config`` (never ``get_application``, which parses ``sys.argv`` and looks
  for a config file); the CAN identifiers come from the A2L's ``XCP_ON_CAN`` (pyxcp does not read
  IF_DATA). pyxcp's rich log handlers, rich traceback hook and pretty printer are removed again, its
  ``pyxcp`` logger does not propagate (railcal logs XCP errors itself, in its one format), and
  ``set_suppress_xcp_error_log(True)`` (thread-local in pyxcp) is set on every calling thread so no
  diagnostics table is printed.
* **Its own bus.** The master opens a python-can bus of its own on the daemon's channel and hands it
  to pyxcp (``transport_layer_interface``): pyxcp's listener consumes frames and replaces the bus's
  filters, so it must not share the daemon's bus.
* **Writes pyxcp gets right on classic CAN.** ``push()`` does not wait for each chunk's reply on a
  slave without master block mode, ``download()`` of 7 bytes and ``shortDownload()`` with data build
  frames over 8 bytes. So a write is SET_MTA + DOWNLOAD of at most MAX_CTO - 2 = 6 bytes per command
  (each answered before the next), then a read-back (SHORT_UPLOAD, or SET_MTA + UPLOAD) compared byte
  for byte; a difference raises :class:`XcpReadbackMismatch`.
* **Errors by name.** pyxcp raises its own ``SystemExit`` (an ordinary ``Exception`` with
  ``.error_code``) for negative responses, ``XcpTimeoutError`` then ``UnrecoverableError`` for a
  silent slave, ``NotImplementedError`` when its error matrix asks for an unlock pre-action; none is a
  ``can.CanError``. All become :class:`railcal.xcp.errors.XcpError` subclasses carrying the ``ERR_*``
  name; nothing escapes as a traceback. After a timeout the link is marked disconnected (a late reply
  would pair with the next command) and :meth:`XcpMaster.reconnect` starts a new session.
* **One pyxcp call at a time per process.** pyxcp's error-handling executor is a process-wide
  singleton with per-call state, so every pyxcp call runs under one module lock, and each public
  operation holds it throughout (no other thread's SHORT_UPLOAD moves the MTA between SET_MTA and
  DOWNLOAD).

DAQ: measurements named at construction are read by DAQ lists on their A2L events (pyxcp's dynamic
DAQ setup, ``DaqOnlinePolicy``); each list is requested as unsigned integers of the value's size and
decoded here with the A2L's byte order and COMPU_METHOD, so a Motorola value in an Intel ECU is read
right. Polling (:meth:`XcpMaster.read_measurement`) uses SHORT_UPLOAD.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import can
import numpy as np

from railcal.xcp.a2l import A2l, Characteristic, Measurement
from railcal.xcp.errors import (A2lValueError, XcpError, XcpLockedError, XcpNegativeResponse, XcpNotConnectedError,
                                XcpReadbackMismatch, XcpTimeoutError)

log = logging.getLogger("railcal.xcp")


@contextmanager
def _keep_interpreter_hooks():
    """pyxcp installs rich's traceback hook and pretty printer at import; railcal keeps its own."""
    hooks = sys.excepthook, sys.displayhook
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # pyxcp warns about any *.toml on argv
        try:
            yield
        finally:
            sys.excepthook, sys.displayhook = hooks


with _keep_interpreter_hooks():
    import pyxcp  # noqa: F401, E402
    from pyxcp import types as _types  # noqa: E402
    from pyxcp.config import create_application_from_config  # noqa: E402
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy  # noqa: E402
    from pyxcp.master import Master  # noqa: E402
    from pyxcp.master.errorhandler import SystemExit as PyxcpNegativeResponse  # noqa: E402
    from pyxcp.master.errorhandler import UnrecoverableError, set_suppress_xcp_error_log  # noqa: E402

_PYXCP_LOCK = threading.RLock()
_PYXCP_LOGGERS = ("pyxcp", "PyXCP")

RESOURCES = {"calpag": 0x01, "daq": 0x04, "stim": 0x08, "pgm": 0x10, "dbg": 0x20}


def _atomic(method):
    """Run a multi-command operation (SET_MTA + DOWNLOAD ...) without another thread's commands between."""
    import functools

    @functools.wraps(method)
    def inner(self, *args, **kwargs):
        with _PYXCP_LOCK:
            return method(self, *args, **kwargs)
    return inner


def _silence_pyxcp_logging() -> None:
    for name in _PYXCP_LOGGERS:
        lg = logging.getLogger(name)
        lg.handlers[:] = [logging.NullHandler()]
        lg.propagate = False


def build_pyxcp_config(a2l: A2l, timeout_s: float, connect_retries: int,
                       seed_key: Callable[[int, bytes], bytes] | None):
    """pyxcp's application (traitlets config), built in code: CAN IDs from the A2L, no config file, no argv.

    :param timeout_s: pyxcp's per-command response timeout.
    :param connect_retries: CONNECT repetitions after a timeout (pyxcp repeats forever when ``None``).
    :param seed_key: ``(resource, seed) -> key``, pyxcp's ``seed_n_key_function``.
    """
    ids = a2l.can
    app = create_application_from_config({
        "Transport": {"CAN": {
            "can_id_master": ids.pyxcp_id(ids.master_id, ids.master_extended),
            "can_id_slave": ids.pyxcp_id(ids.slave_id, ids.slave_extended),
            "max_dlc_required": False,
        }},
        "General": {"connect_retries": int(connect_retries), "disconnect_response_optional": True,
                    "diagnostics_on_failure": False},
    }, log_level=logging.WARNING)
    app.transport.timeout = float(timeout_s)
    app.transport.layer = "CAN"
    if seed_key is not None:
        app.general.seed_n_key_function = seed_key
    _silence_pyxcp_logging()
    return app


@dataclass
class MasterStats:
    """Counters of the link (the daemon reports them as ``xcp_writes`` etc.)."""

    writes: int = 0
    readbacks: int = 0
    readback_mismatches: int = 0
    reads: int = 0
    daq_samples: int = 0
    connects: int = 0
    errors: Counter = None  # by ERR_* name

    def __post_init__(self) -> None:
        if self.errors is None:
            self.errors = Counter()


class _DaqSink(DaqOnlinePolicy):
    """pyxcp's on-line DAQ policy feeding decoded samples to railcal's callback.

    pyxcp's receive thread hands every frame to the policy's C++ ``feed`` from the moment the
    master's transport starts, but the policy's decoder exists only once ``setup()`` has called
    ``set_parameters``. A DAQ packet in between (the slave still sending the lists of the previous
    session while railcal reconnects) crashed the process (SIGSEGV in pyxcp 0.29's
    ``process_response``). Frames are therefore dropped here until the decoder is set up.
    """

    def __init__(self, lists: list, on_list: Callable[[int, int, list], None]) -> None:
        super().__init__(lists, logger=logging.getLogger("pyxcp.daq_stim"))
        self.pid_off = False  # DaqProcessor sets it only on its get_application() path
        self._on_list = on_list
        self._ready = False
        self.dropped_before_setup = 0

    def set_parameters(self, params) -> None:
        super().set_parameters(params)
        self._ready = True

    def feed(self, category, counter, timestamp, payload) -> None:
        if not self._ready:
            self.dropped_before_setup += 1
            return
        super().feed(category, counter, timestamp, payload)

    def on_daq_list(self, daq_list_num: int, timestamp0: int, timestamp1: int, payload: list) -> None:
        try:
            self._on_list(daq_list_num, timestamp0, payload)
        except Exception as e:  # never let a sink error kill pyxcp's listener thread silently
            log.error("xcp daq sample dropped", extra={"error": f"{type(e).__name__}: {e}"})


class _TappedBus:
    """The master's bus as pyxcp sees it, every frame sent or received also handed to ``owner.frame_tap``
    (the daemon's frame recording): pyxcp only calls ``send``, ``recv``, ``set_filters``, ``filters``,
    ``state`` and ``shutdown``, all delegated. Sent frames are stamped with the wall clock (python-can
    leaves a sent message's timestamp 0) and marked ``is_rx = False``."""

    def __init__(self, bus: can.BusABC, owner: "XcpMaster") -> None:
        self._bus = bus
        self._owner = owner

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        self._tap(msg, False)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._tap(msg, True)
        return msg

    def _tap(self, msg: can.Message, rx: bool) -> None:
        tap = self._owner.frame_tap
        if tap is None:
            return
        copy = can.Message(timestamp=msg.timestamp if rx and msg.timestamp else time.time(),
                           arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           dlc=msg.dlc, data=bytes(msg.data), is_rx=rx,
                           channel=msg.channel if msg.channel is not None else self._owner.channel)
        try:
            tap(copy)
        except Exception as e:  # a recording problem must not break the link
            log.error("xcp frame recording failed", extra={"error": f"{type(e).__name__}: {e}"})

    def __getattr__(self, name: str):
        return getattr(self._bus, name)

    def __str__(self) -> str:
        return str(self._bus)


class XcpMaster:
    """XCP master for one ECU.

    :param a2l: the ECU's A2L.
    :param interface, channel: the CAN bus (a new python-can bus instance is opened on it).
    :param timeout_s: response timeout per command (pyxcp repeats after SYNCH, about 3x this in all).
    :param connect_retries: CONNECT repetitions after a timeout.
    :param seed_key: ``(resource, seed) -> key`` to unlock protected resources (pyxcp's mechanism).
    :param readback: ``"short_upload"`` (one command) or ``"upload"`` (SET_MTA + UPLOAD).
    :param daq: event (number, name or short name) -> MEASUREMENT names to read by DAQ on it.
    :param on_daq: called from pyxcp's receive thread with ``(event short name, {name: physical},
        pyxcp's receive time in s)`` for each DAQ sample; it must not call the master (the receive
        thread would wait for itself).
    :param bus_kwargs: extra ``can.Bus`` arguments (bitrate ...).
    """

    def __init__(self, a2l: A2l, interface: str, channel: str, *, timeout_s: float = 0.2,
                 connect_retries: int = 1, seed_key: Callable[[int, bytes], bytes] | None = None,
                 readback: str = "short_upload", daq: Mapping[int | str, Sequence[str]] | None = None,
                 on_daq: Callable[[str, dict[str, float], float], None] | None = None,
                 bus_kwargs: dict | None = None) -> None:
        if readback not in ("short_upload", "upload"):
            raise ValueError("readback must be 'short_upload' or 'upload'")
        self.a2l = a2l
        self.interface, self.channel, self.bus_kwargs = interface, channel, dict(bus_kwargs or {})
        self.timeout_s, self.connect_retries, self.seed_key = timeout_s, connect_retries, seed_key
        self.readback = readback
        self.stats = MasterStats()
        self._daq_spec = [(a2l.event(ev), [a2l.measurement(n) for n in names]) for ev, names in (daq or {}).items()]
        if self._daq_spec and on_daq is None:
            raise ValueError("daq needs on_daq")
        self._on_daq = on_daq
        for ev, ms in self._daq_spec:
            for m in ms:
                if m.events and ev.number not in m.events:
                    raise A2lValueError(a2l.path, m.name, f"event {ev.short_name} ({ev.number}) not in its DAQ_EVENT list {m.events}")
        self._bus: can.BusABC | None = None
        self._xcp: Master | None = None
        self._daq: _DaqSink | None = None
        self.connected = False
        self.protection: dict[str, bool] = {}
        self.slave_byte_order = "little"
        self.max_cto = 8
        self.frame_tap: Callable[[can.Message], None] | None = None
        """called with a copy of every frame the master sends or receives (any thread), if set"""

    # -- the call wrapper: one place where pyxcp's exceptions become railcal's

    def _call(self, command: str, fn, *args):
        if self._xcp is None:
            raise XcpNotConnectedError(command)
        with _PYXCP_LOCK:
            set_suppress_xcp_error_log(True)
            try:
                return fn(*args)
            except PyxcpNegativeResponse as e:
                code = str(getattr(e, "error_code", "ERR_GENERIC"))
                cls = XcpLockedError if code == "ERR_ACCESS_LOCKED" else XcpNegativeResponse
                raise self._fail(cls(code, command)) from None
            except (_types.XcpTimeoutError, UnrecoverableError):
                self.connected = False  # a late reply would pair with the next command
                raise self._fail(XcpTimeoutError("ERR_TIMEOUT", command, f"no answer within {self.timeout_s} s "
                                                 "and pyxcp's repetitions")) from None
            except NotImplementedError as e:  # pyxcp's error matrix wants an UNLOCK pre-action
                if "UNLOCK" in str(e):
                    raise self._fail(XcpLockedError("ERR_ACCESS_LOCKED", command, "resource locked (seed & key)")) from None
                raise self._fail(XcpError("PYXCP_ERROR", command, f"{type(e).__name__}: {e}")) from None
            except can.CanError as e:
                self.connected = False
                raise self._fail(XcpError("BUS_ERROR", command, str(e))) from None
            except XcpError:
                raise
            except Exception as e:  # pyxcp raises plain exceptions of many kinds; never a traceback
                raise self._fail(XcpError("PYXCP_ERROR", command, f"{type(e).__name__}: {e}")) from None

    def _fail(self, err: XcpError) -> XcpError:
        self.stats.errors[err.code] += 1
        log.warning("xcp error", extra={"code": err.code, "command": err.command, "detail": err.detail})
        return err

    # -- session

    @_atomic
    def connect(self) -> None:
        """Open the bus, CONNECT, read the communication mode and protection, start DAQ if configured.

        :raises XcpError: bus cannot be opened (``BUS_ERROR``), no answer (``ERR_TIMEOUT``), ...
        """
        self.close()
        ids = self.a2l.can
        filters = [{"can_id": ids.slave_id, "can_mask": 0x1FFFFFFF if ids.slave_extended else 0x7FF,
                    "extended": ids.slave_extended}]
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, can_filters=filters, **self.bus_kwargs)
        except (can.CanError, OSError, ValueError) as e:
            raise self._fail(XcpError("BUS_ERROR", "connect", f"cannot open {self.interface}:{self.channel}: {e}")) from None
        with _PYXCP_LOCK, _keep_interpreter_hooks():
            app = build_pyxcp_config(self.a2l, self.timeout_s, self.connect_retries, self.seed_key)
            self._daq = self._make_daq() if self._daq_spec else None
            try:
                self._xcp = Master("can", config=app, policy=self._daq, transport_layer_interface=_TappedBus(self._bus, self))
                self._xcp.__enter__()  # transport.connect(): filters, listener thread
            except Exception as e:
                self._teardown()
                raise self._fail(XcpError("PYXCP_ERROR", "connect", f"{type(e).__name__}: {e}")) from None
            _silence_pyxcp_logging()
        try:
            res = self._call("CONNECT", self._xcp.connect)
            self.slave_byte_order = "big" if str(res.commModeBasic.byteOrder) == "MOTOROLA" else "little"
            self.max_cto = int(res.maxCto)
            if res.commModeBasic.optional:
                self._call("GET_COMM_MODE_INFO", self._xcp.getCommModeInfo)
            status = self._call("GET_STATUS", self._xcp.getStatus)
            self.protection = {k: bool(getattr(status.resourceProtectionStatus, k)) for k in RESOURCES}
            self.connected = True
            self.stats.connects += 1
            if self._daq is not None:
                self._unlock_if_needed("daq")
                self._call("DAQ setup", self._daq.setup)
                self._call("START_STOP_SYNCH", self._daq.start)
        except XcpError:
            self._teardown()
            raise
        log.info("xcp connected", extra={"channel": self.channel, "max_cto": self.max_cto,
                                         "locked": [k for k, v in self.protection.items() if v]})

    def reconnect(self) -> None:
        """Close whatever is left of the session and connect again."""
        self.connect()

    @_atomic
    def close(self) -> None:
        """Stop DAQ, DISCONNECT (best effort) and release the bus. Never raises."""
        if self._xcp is not None and self.connected:
            try:
                if self._daq is not None:
                    self._call("START_STOP_SYNCH", self._daq.stop)
                self._call("DISCONNECT", self._xcp.disconnect)
            except XcpError:
                pass
        self._teardown()

    def _teardown(self) -> None:
        self.connected = False
        xcp, self._xcp = self._xcp, None
        if xcp is not None:
            with _PYXCP_LOCK:
                try:
                    xcp.close()
                except Exception as e:
                    log.debug("pyxcp close failed", extra={"error": f"{type(e).__name__}: {e}"})
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as e:
                log.debug("bus shutdown failed", extra={"error": str(e)})

    def __enter__(self) -> "XcpMaster":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require(self, command: str) -> Master:
        if self._xcp is None or not self.connected:
            raise XcpNotConnectedError(command)
        self._xcp.transport.resQueue.clear()  # nothing stale pairs with this command
        return self._xcp

    # -- protection

    def _unlock_if_needed(self, resource: str) -> None:
        if not self.protection.get(resource):
            return
        if self.seed_key is None:
            raise self._fail(XcpLockedError("ERR_ACCESS_LOCKED", resource.upper(),
                                            f"{resource.upper()} resource locked by seed & key; no key function configured"))
        xcp = self._require("UNLOCK")
        self._call("UNLOCK", xcp.cond_unlock, resource)
        status = self._call("GET_STATUS", xcp.getStatus)
        self.protection = {k: bool(getattr(status.resourceProtectionStatus, k)) for k in RESOURCES}
        if self.protection.get(resource):
            raise self._fail(XcpLockedError("ERR_ACCESS_LOCKED", "UNLOCK", f"{resource.upper()} still locked after unlock"))

    # -- identification and pages

    @_atomic
    def identify(self, mode: int = 0) -> str:
        """GET_ID (``mode`` 0: ASCII text, 1: A2L file name) read by UPLOAD."""
        xcp = self._require("GET_ID")
        return self._call("GET_ID", xcp.identifier, mode)

    @_atomic
    def set_cal_page(self, page: int, *, ecu: bool = True, xcp_access: bool = True, segment: int = 0,
                     all_segments: bool = True) -> None:
        """SET_CAL_PAGE: which page the ECU runs on and/or the master reads and writes."""
        mode = (0x01 if ecu else 0) | (0x02 if xcp_access else 0) | (0x80 if all_segments else 0)
        m = self._require("SET_CAL_PAGE")
        self._unlock_if_needed("calpag")
        self._call("SET_CAL_PAGE", m.setCalPage, mode, segment, page)

    @_atomic
    def get_cal_page(self, *, ecu: bool = True, segment: int = 0) -> int:
        """GET_CAL_PAGE: the page the ECU (``ecu=True``) or the XCP access uses."""
        m = self._require("GET_CAL_PAGE")
        return int(self._call("GET_CAL_PAGE", m.getCalPage, 0x01 if ecu else 0x02, segment))

    # -- memory

    @_atomic
    def download(self, address: int, data: bytes, extension: int = 0) -> None:
        """Write raw bytes: SET_MTA, then DOWNLOAD of at most MAX_CTO - 2 bytes per command."""
        m = self._require("DOWNLOAD")
        self._call("SET_MTA", m.setMta, address, extension)
        step = self.max_cto - 2
        for k in range(0, len(data), step):
            self._call("DOWNLOAD", m.download, bytes(data[k:k + step]))

    @_atomic
    def upload(self, address: int, length: int, extension: int = 0) -> bytes:
        """Read raw bytes: SHORT_UPLOAD per MAX_CTO - 1 bytes (``readback="short_upload"``) or SET_MTA + UPLOAD.

        :raises XcpError: ``SHORT_RESPONSE`` when a positive response carries fewer bytes than asked
            for (an answer to another command paired with this one: the link is marked disconnected,
            the session starts a new one); the link's errors as named codes.
        """
        m = self._require("UPLOAD")
        step = self.max_cto - 1
        out = bytearray()
        if self.readback == "short_upload":
            for k in range(0, length, step):
                n = min(step, length - k)
                out += self._checked_length("SHORT_UPLOAD", n, self._call("SHORT_UPLOAD", m.shortUpload, n,
                                                                        address + k, extension))
        else:
            self._call("SET_MTA", m.setMta, address, extension)
            for k in range(0, length, step):
                n = min(step, length - k)
                out += self._checked_length("UPLOAD", n, self._call("UPLOAD", m.upload, n))
        return bytes(out)

    def _checked_length(self, command: str, n: int, data) -> bytes:
        data = bytes(data or b"")
        if len(data) < n:
            self.connected = False  # a later answer would pair with the next command
            raise self._fail(XcpError("SHORT_RESPONSE", command, f"{len(data)} of {n} bytes in the response"))
        return data[:n]

    # -- characteristics

    def _target(self, name: str, cell: int | None) -> tuple[Characteristic, int, int]:
        c = self.a2l.characteristic(name)
        if cell is None:
            if c.kind != "VALUE":
                return c, c.address, c.size
            return c, c.address, c.encoding.size
        return c, c.address + c.element_offset(c.cell_index(cell)), c.encoding.size

    @_atomic
    def write_characteristic(self, name: str, value: float | Sequence[float], cell: int | None = None) -> float | list[float]:
        """Write a characteristic and read it back.

        :param value: one physical value (a VALUE, or one cell with ``cell``; for a CURVE/MAP without
            ``cell`` it goes to every cell) or a sequence with one value per cell (railcal order).
        :param cell: railcal's cell number (map row-major X, Y) for a single cell of a CURVE/MAP.
        :returns: the value(s) read back, physical.
        :raises A2lValueError: outside the A2L limits, not representable, or READ_ONLY (before sending).
        :raises XcpReadbackMismatch: the bytes read back differ from the bytes written.
        :raises XcpError: the link failed (named code).
        """
        c, address, size = self._target(name, cell)
        if c.read_only:
            raise A2lValueError(self.a2l.path, name, "READ_ONLY characteristic")
        if isinstance(value, (int, float)):
            data = c.encode(value) * (size // c.encoding.size)
        else:
            values = [float(v) for v in value]
            if cell is not None or len(values) != c.count:
                raise A2lValueError(self.a2l.path, name, f"{c.count} values needed, got {len(values)}")
            data = bytearray(c.size)
            for k, v in enumerate(values):
                off = c.element_offset(c.cell_index(k))
                data[off:off + c.encoding.size] = c.encode(v)
            data = bytes(data)
        self._require("DOWNLOAD")
        self._unlock_if_needed("calpag")
        self.download(address, data, c.extension)
        self.stats.writes += 1
        back = self.upload(address, len(data), c.extension)
        self.stats.readbacks += 1
        if back != data:
            self.stats.readback_mismatches += 1
            raise self._fail(XcpReadbackMismatch(name, address, data, back))
        return self._decode_values(c, address, back, cell)

    @_atomic
    def read_characteristic(self, name: str, cell: int | None = None) -> float | list[float]:
        """Physical value(s) of a characteristic as the XCP access page holds them (railcal cell order)."""
        c, address, size = self._target(name, cell)
        data = self.upload(address, size, c.extension)
        self.stats.reads += 1
        return self._decode_values(c, address, data, cell)

    @staticmethod
    def _decode_values(c: Characteristic, address: int, data: bytes, cell: int | None) -> float | list[float]:
        n = c.encoding.size
        if cell is not None or c.kind == "VALUE":
            return c.decode(data[:n])
        base = address - c.address
        return [c.decode(data[c.element_offset(c.cell_index(k)) - base:][:n]) for k in range(c.count)]

    @_atomic
    def read_axes(self, name: str) -> list[np.ndarray]:
        """Breakpoints of a CURVE/MAP's axes, physical (COM_AXIS read from ECU memory)."""
        c = self.a2l.characteristic(name)
        return [ax.breakpoints(self.upload(ax.address, ax.size, ax.extension) if ax.kind == "COM_AXIS" else None)
                for ax in c.axes]

    # -- measurements

    @_atomic
    def read_measurement(self, name: str) -> float:
        """Poll one MEASUREMENT (SHORT_UPLOAD), physical."""
        m = self.a2l.measurement(name)
        data = self.upload(m.address, m.size, m.extension)
        self.stats.reads += 1
        return m.decode(data)

    @_atomic
    def read_measurements(self, names: Sequence[str]) -> dict[str, float]:
        return {n: self.read_measurement(n) for n in names}

    # -- DAQ

    def _make_daq(self) -> _DaqSink:
        lists = [DaqList(name=f"railcal_{ev.short_name}", event_num=ev.number, stim=False, enable_timestamps=False,
                         measurements=[(m.name, m.address, m.extension, m.pyxcp_type) for m in ms],
                         priority=0, prescaler=1)
                 for ev, ms in self._daq_spec]
        return _DaqSink(lists, self._daq_received)

    def _daq_received(self, list_number: int, timestamp_ns: int, payload: list) -> None:
        ev, ms = self._daq_spec[list_number]
        by_name = {m.name: m for m in ms}
        # pyxcp reorders entries (merges adjacent addresses); headers give the payload order
        names = [h[0] for h in self._daq.daq_lists[list_number].headers]
        values = {n: by_name[n].decode_unsigned(v, self.slave_byte_order) for n, v in zip(names, payload)}
        self.stats.daq_samples += 1
        self._on_daq(ev.short_name, values, timestamp_ns / 1e9)

