"""The bus edge: open a python-can bus with kernel filters, receive, send with bounded retries,
and reopen it with bounded backoff when it disappears.

On socketcan the receive path reads the raw socket python-can set up (``recvmsg`` with
SO_TIMESTAMPNS and SO_RXQ_OVFL), so the kernel's drop counter is known and no frame is lost
to a slow Python reader without it being counted. It makes one system call per frame: a
blocking ``recvmsg`` whose wait is bounded by SO_RCVTIMEO (no ``select`` first), called in the
daemon's own thread (:meth:`BusEdge.recv_inline`), and builds an :class:`RxFrame` (a
``can.Message`` created without ``Message.__init__``) per frame. Other interfaces are read by
python-can's ``recv`` in a reader thread that feeds a queue (:meth:`BusEdge.start_reader`).
"""

from __future__ import annotations

import errno
import logging
import queue
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import can

from railcal.config import BusSection
from railcal.errors import BusError

log = logging.getLogger("railcal.bus")

SO_RXQ_OVFL = 40
SO_TIMESTAMPNS = 35
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_ERR_CRTL = 0x00000004
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_RESTARTED = 0x00000100
_FRAME = struct.Struct("=IB3x8s")
_FDFRAME = struct.Struct("=IBB2x64s")
_TS = struct.Struct("@ll")
_U32 = struct.Struct("@I")
_ANC = socket.CMSG_SPACE(_TS.size) + socket.CMSG_SPACE(_U32.size)
_TIMEVAL = struct.Struct("@ll")
_TXFRAME = struct.Struct("=IBB1xB8s")  # python-can's build_can_frame() layout for a classic frame
_SOL_SOCKET = socket.SOL_SOCKET
RX_WAIT_S = 0.2
"""longest a reader thread waits in one receive call before it looks at its stop flag"""
INLINE_WAIT_S = 0.01
"""SO_RCVTIMEO of the inline (single-thread) socketcan receive: the daemon's periodic work
(theta every 100 ms, status, watchdog) runs at least this often on a quiet bus"""


BUS_LOST = "bus-lost"
BUS_BACK = "bus-back"


@dataclass
class BusStats:
    rx: int = 0
    tx: int = 0
    tx_retries: int = 0
    tx_failed: int = 0
    tx_bus_down: int = 0
    kernel_drops: int = 0
    error_frames: int = 0
    bus_off: int = 0
    error_passive: int = 0
    restarted: int = 0
    reopens: int = 0
    lost: int = 0


class RxFrame(can.Message):
    """A received classic CAN frame: a :class:`can.Message` built field by field (about 5x cheaper
    than ``can.Message(...)``). ``data`` is ``bytes``; ``is_fd``, ``is_rx``, ``bitrate_switch`` and
    ``error_state_indicator`` are fixed by the class (False, True, False, False) and read-only."""

    __slots__ = ()
    is_fd = False
    is_rx = True
    bitrate_switch = False
    error_state_indicator = False


_new_frame = object.__new__


def describe_error_frame(msg: can.Message) -> list[str]:
    """Names of the conditions an SocketCAN error frame reports (linux/can/error.h)."""
    cls = msg.arbitration_id
    out = []
    if cls & CAN_ERR_BUSOFF:
        out.append("bus_off")
    if cls & CAN_ERR_RESTARTED:
        out.append("controller_restarted")
    if cls & CAN_ERR_CRTL and len(msg.data) > 1:
        d1 = msg.data[1]
        if d1 & 0x30:
            out.append("error_passive")
        if d1 & 0x0C:
            out.append("error_warning")
        if d1 & 0x03:
            out.append("controller_overflow")
    return out or [f"error_class_0x{cls:x}"]


class BusEdge:
    """One CAN bus, opened from :class:`BusSection`.

    :param cfg: bus settings.
    :param can_filters: python-can filters (kernel filters on socketcan).
    :param factory: builds the bus (default ``can.Bus``); tests pass their own.
    """

    def __init__(self, cfg: BusSection, can_filters: list[dict] | None = None,
                 factory: Callable[..., can.BusABC] | None = None) -> None:
        self.cfg = cfg
        self.filters = can_filters if cfg.kernel_filters else None
        self.factory = factory or can.Bus
        self.bus: can.BusABC | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.stats = BusStats()
        self._ovfl_last = 0
        self._blocking_rx = False
        self.rx_wait_s = RX_WAIT_S
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.up = threading.Event()

    # -- open / close --------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the bus. :raises BusError: the interface does not exist or cannot be opened."""
        c = self.cfg
        kwargs: dict = {**c.options, "interface": c.interface, "channel": c.channel, "can_filters": self.filters}
        if c.interface not in ("socketcan", "virtual") and c.bitrate:
            kwargs["bitrate"] = c.bitrate
        if c.fd:
            kwargs["fd"] = True
        if c.interface == "socketcan":
            self._check_link_up()
        try:
            bus = self.factory(**kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            raise BusError(f"cannot open {c.interface}:{c.channel}: {exc}") from exc
        sock = getattr(bus, "socket", None) if c.interface == "socketcan" else None
        if sock is not None:
            try:
                if c.receive_buffer_bytes:
                    self._set_receive_buffer(sock, c.receive_buffer_bytes)
                sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            except OSError as exc:
                bus.shutdown()
                raise BusError(f"{c.channel}: socket options SO_RCVBUF/SO_RXQ_OVFL refused: {exc}") from exc
        blocking_rx = False
        if sock is not None and sock.gettimeout() is None:
            try:  # bounded blocking receive: the reader needs no select() per frame
                w = self.rx_wait_s
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _TIMEVAL.pack(int(w), int(w % 1 * 1e6)))
                blocking_rx = True
            except OSError:
                pass
        with self._lock:
            self.bus, self._sock, self._ovfl_last = bus, sock, 0
            self._blocking_rx = blocking_rx
        self.up.set()
        log.info("bus open", extra={"interface": c.interface, "channel": c.channel,
                                    "filters": len(self.filters or [])})

    def _set_receive_buffer(self, sock: socket.socket, want: int) -> None:
        """SO_RCVBUF of ``want`` bytes. The kernel caps SO_RCVBUF at ``net.core.rmem_max`` (often
        212,992 B: a few hundred frames, less than one stalled second at a busy bus's rate); with
        CAP_NET_ADMIN SO_RCVBUFFORCE goes past the cap, otherwise the granted size is logged with the
        sysctl that raises it. (Linux reports twice the requested size: its bookkeeping overhead.)"""
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if got >= 2 * want:
            return
        force = getattr(socket, "SO_RCVBUFFORCE", 33)
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, want)
            got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        except OSError:  # EPERM without CAP_NET_ADMIN: keep what SO_RCVBUF granted
            pass
        if got < 2 * want:
            log.warning("receive buffer smaller than configured: raise net.core.rmem_max "
                        "(sysctl -w net.core.rmem_max=N) or run with CAP_NET_ADMIN",
                        extra={"channel": self.cfg.channel, "requested_bytes": want, "granted_bytes": got // 2})

    def _check_link_up(self) -> None:
        flags = Path(f"/sys/class/net/{self.cfg.channel}/flags")
        try:
            if not int(flags.read_text(), 16) & 0x1:  # IFF_UP
                raise BusError(f"{self.cfg.channel}: interface is down")
        except FileNotFoundError:
            raise BusError(f"{self.cfg.channel}: no such network interface") from None
        except ValueError:
            pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._shutdown_bus()

    def _shutdown_bus(self) -> None:
        with self._lock:
            bus, self.bus, self._sock = self.bus, None, None
        self.up.clear()
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - a dying bus may fail in many ways; nothing to save
                pass

    # -- receive ---------------------------------------------------------------------------------------
    def recv(self, timeout: float) -> can.Message | None:
        """One frame or None on timeout. :raises BusError: the bus went away."""
        bus, sock = self.bus, self._sock
        if bus is None:
            raise BusError("bus is not open")
        try:
            msg = self._recv_raw(sock, timeout) if sock is not None else bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise BusError(f"receive failed: {exc}") from exc
        if msg is not None:
            self.stats.rx += 1
            if msg.is_error_frame:
                self._error_frame(msg)
        return msg

    def _recv_raw(self, sock: socket.socket, timeout: float) -> can.Message | None:
        r, _, _ = select.select([sock], [], [], timeout)
        if not r:
            return None
        return self._frame(*sock.recvmsg(72, _ANC))

    def _frame(self, cf: bytes, anc: list, _flags: int = 0, _addr: object = None) -> can.Message:
        """The frame of one ``recvmsg`` result (timestamp and kernel drop count from its ancillary data)."""
        ts = None
        for level, typ, data in anc:
            if level == _SOL_SOCKET:
                if typ == SO_TIMESTAMPNS:
                    sec, ns = _TS.unpack_from(data)
                    ts = sec + ns * 1e-9
                elif typ == SO_RXQ_OVFL:
                    total = _U32.unpack_from(data)[0]
                    if total != self._ovfl_last:
                        self.stats.kernel_drops += (total - self._ovfl_last) & 0xFFFFFFFF
                        self._ovfl_last = total
        if len(cf) == 72:
            can_id, length, fdflags, data = _FDFRAME.unpack(cf)
            return can.Message(
                timestamp=ts if ts is not None else time.time(),
                arbitration_id=can_id & CAN_EFF_MASK,
                is_extended_id=bool(can_id & CAN_EFF_FLAG),
                is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                is_error_frame=bool(can_id & CAN_ERR_FLAG),
                is_fd=True,
                dlc=length,
                data=data[:length],
                channel=self.cfg.channel,
                check=False,
            )
        can_id, length, data = _FRAME.unpack(cf)
        m = _new_frame(RxFrame)
        m.timestamp = ts if ts is not None else time.time()
        m.arbitration_id = can_id & CAN_EFF_MASK
        m.is_extended_id = can_id & CAN_EFF_FLAG != 0
        m.is_remote_frame = can_id & CAN_RTR_FLAG != 0
        m.is_error_frame = can_id & CAN_ERR_FLAG != 0
        m.dlc = length
        m.data = data if length == 8 else data[:length]
        m.channel = self.cfg.channel
        return m

    def _error_frame(self, msg: can.Message) -> None:
        self.stats.error_frames += 1
        what = describe_error_frame(msg)
        self.stats.bus_off += "bus_off" in what
        self.stats.error_passive += "error_passive" in what
        self.stats.restarted += "controller_restarted" in what
        log.warning("CAN error frame", extra={"conditions": ",".join(what), "data": msg.data.hex()})

    # -- send ----------------------------------------------------------------------------------------
    def send(self, msg: can.Message) -> bool:
        """Send with up to ``send_retries`` retries on a full transmit queue (ENOBUFS), backing off
        1, 2, 4 ... ms. Returns False (counted) if the frame could not be sent."""
        delay = 0.001
        for attempt in range(self.cfg.send_retries + 1):
            bus = self.bus
            if bus is None:
                self.stats.tx_bus_down += 1
                return False
            try:
                sock = self._sock
                if sock is not None and not (msg.is_fd or msg.is_remote_frame or msg.is_error_frame) \
                        and len(msg.data) <= 8:
                    self._send_raw(sock, msg)
                else:
                    bus.send(msg)
                self.stats.tx += 1
                return True
            except (can.CanError, OSError) as exc:
                code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
                if code == errno.ENOBUFS and attempt < self.cfg.send_retries:
                    self.stats.tx_retries += 1
                    time.sleep(delay)
                    delay = min(delay * 2, 0.05)
                    continue
                self.stats.tx_failed += 1
                if code in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF):
                    log.warning("send failed: bus down", extra={"error": str(exc)})
                else:
                    log.warning("send failed", extra={"error": str(exc), "id": f"{msg.arbitration_id:X}"})
                return False
        return False

    @staticmethod
    def _send_raw(sock: socket.socket, msg: can.Message) -> None:
        """What python-can's ``SocketcanBus.send(msg)`` does for a classic data frame (same bytes, same
        errno on failure), without its select() for writability and its per-frame debug logging:
        one non-blocking send()."""
        can_id = msg.arbitration_id | CAN_EFF_FLAG if msg.is_extended_id else msg.arbitration_id
        data = bytes(msg.data)
        try:
            sent = sock.send(_TXFRAME.pack(can_id, len(data), 0, msg.dlc, data), socket.MSG_DONTWAIT)
        except BlockingIOError:  # python-can: the socket is not writable -> "Transmit buffer full"
            raise can.CanOperationError("Transmit buffer full") from None
        if sent != _TXFRAME.size:
            raise can.CanOperationError("Transmit buffer full")

    # -- inline receive (socketcan, the daemon's own thread) ------------------------------------------
    @property
    def inline(self) -> bool:
        """True when frames can be read in the caller's thread: a socketcan socket with a bounded
        blocking receive (SO_RCVTIMEO). One thread and one ``recvmsg`` per frame, as candump: no
        reader thread, no queue, no second wake-up per frame (which under emulation cost 15 %
        of the daemon's CPU)."""
        return self._sock is not None and self._blocking_rx

    def recv_inline(self) -> can.Message | None:
        """One frame, or None when ``rx_wait_s`` passed without one. :raises BusError: the bus went away."""
        sock = self._sock
        if sock is None:
            raise BusError("bus is not open")
        try:
            cf, anc, _flags, _addr = sock.recvmsg(72, _ANC)
        except (BlockingIOError, InterruptedError):  # SO_RCVTIMEO expired
            return None
        except OSError as exc:
            raise BusError(f"receive failed: {exc}") from exc
        self.stats.rx += 1
        msg = self._frame(cf, anc)
        if msg.is_error_frame:
            self._error_frame(msg)
        return msg

    def lose(self, exc: Exception) -> None:
        """The bus went away: count, log, close it (:meth:`reopen` brings it back)."""
        self.stats.lost += 1
        log.error("bus lost", extra={"error": str(exc)})
        self._shutdown_bus()

    def open_with_backoff(self, stop: threading.Event, idle: Callable[[], None] | None = None,
                          deadline: float | None = None, wait_first: bool = False) -> bool:
        """Open, retrying with bounded exponential backoff (``reopen_backoff_s``), until it works
        (True), or ``stop`` is set or the ``time.monotonic()`` ``deadline`` passes (False).
        ``idle`` runs at least every 0.5 s and once per attempt meanwhile (watchdog);
        ``wait_first``: wait the first backoff before the first attempt (a bus that just went away)."""
        lo, hi = self.cfg.reopen_backoff_s
        delay, waiting = lo, wait_first
        while not stop.is_set():
            if waiting:
                end = time.monotonic() + delay if deadline is None else min(time.monotonic() + delay, deadline)
                while not stop.is_set() and (left := end - time.monotonic()) > 0:
                    stop.wait(min(left, 0.5))
                    if idle is not None:
                        idle()
                if stop.is_set() or (deadline is not None and time.monotonic() >= deadline):
                    return False
            if idle is not None:
                idle()
            try:
                self.open()
                return True
            except BusError as exc:
                delay = min(delay * 2, hi) if waiting else delay
                waiting = True
                log.error("cannot open bus", extra={"error": str(exc), "retry_in_s": delay})
        return False

    def reopen(self, stop: threading.Event, idle: Callable[[], None] | None = None,
               deadline: float | None = None) -> bool:
        """After :meth:`lose`: :meth:`open_with_backoff`, counted and logged when it works."""
        t0 = time.monotonic()
        if not self.open_with_backoff(stop, idle, deadline, wait_first=True):
            return False
        self.stats.reopens += 1
        log.info("bus reopened", extra={"after_s": round(time.monotonic() - t0, 3)})
        return True

    # -- reader thread -------------------------------------------------------------------------------
    def start_reader(self, out: "queue.SimpleQueue") -> None:
        """Read continuously into ``out`` (frames, plus BUS_LOST/BUS_BACK markers, plus ``None``
        after every RX_WAIT_S without a frame).

        The ``None`` idle tick bounds every wait of a consumer in ``out.get(timeout=...)``: on
        CPython 3.11 that call can block forever after a signal handler overran its deadline (see
        :meth:`railcal.daemon.service.Daemon.stop`). Consumers treat ``None`` as "nothing received"."""
        self._thread = threading.Thread(target=self._reader, args=(out,), name="railcal-rx", daemon=True)
        self._thread.start()

    def _pump(self, out: "queue.SimpleQueue") -> None:
        """Move frames from the bus into ``out`` until stopped. :raises BusError: the bus went away."""
        recv = self.recv_inline if self.inline else (lambda: self.recv(RX_WAIT_S))
        while not self._stop.is_set():
            out.put(recv())  # None after an idle wait: see start_reader()

    def _reader(self, out: "queue.SimpleQueue") -> None:
        while not self._stop.is_set():
            try:
                self._pump(out)
                return
            except BusError as exc:
                if self._stop.is_set():
                    return
                self.lose(exc)
                out.put(BUS_LOST)
                if self.reopen(self._stop, lambda: out.put(None)):  # idle ticks while it is gone
                    out.put(BUS_BACK)
