"""The XCP theta route: theta written into the ECU's calibration characteristic over XCP on CAN.

Three parts:

* :class:`XcpSession` -- the one XCP session railcal holds with the ECU: an
  :class:`railcal.xcp.master.XcpMaster` (pyxcp, on its own bus) owned by one worker thread, which
  connects, reconnects with backoff, runs the clients' work (the route's writes, the source's polls)
  and the stop action. One session per ECU because a second master on the same CAN identifiers
  would read the other's responses, and a second CONNECT resets the slave's session (its DAQ lists).
* :class:`XcpRoute` -- the :class:`railcal.codec.routes.OutputRoute` on the session.
  :meth:`XcpRoute.deliver` only records the latest theta (per map cell) and wakes the worker: the
  daemon's cycle thread never waits for XCP. The worker writes (SET_MTA + DOWNLOAD), reads back
  (SHORT_UPLOAD or UPLOAD) and compares byte for byte; a theta delivered while a write is under way
  replaces the one waiting (the latest per cell is written, none is queued behind a slow link).
* :class:`XcpBusDecoder` -- follows SET_MTA/DOWNLOAD/UPLOAD/SHORT_UPLOAD and their responses on the
  bus, so ``railcal status``/``monitor`` and recordings see the theta the ECU holds (from the read-back).

Link states (:attr:`XcpSession.state`) and what the daemon gets from them:

================  ===========================================================  ==========================
``connecting``    before the first CONNECT answered                             Freeze.XCP
``connected``     session up, writes and polls run                              --
``reconnecting``  timeout, disconnect, bus error: CONNECT again after           Freeze.XCP, Fault.XCP_ERROR
                  ``reconnect_backoff_s`` (first, doubling, longest)
``locked``        CAL/PAG or DAQ protected by seed & key and not unlocked      Freeze.XCP, Fault.XCP_ERROR
                  (retried at the longest backoff); the log names the resource
``axis_mismatch`` a map's breakpoints in ECU memory do not give ``[cells]``     Freeze.XCP, Fault.XCP_ERROR
``closed``        after :meth:`XcpRoute.close`                                  Freeze.XCP
================  ===========================================================  ==========================

On the route itself: a write refused by the ECU (a negative response such as
``ERR_WRITE_PROTECTED``) sets Freeze.XCP + Fault.XCP_ERROR until a write is accepted, retried with the
same backoff (``write_refused``); a read-back that differs from the bytes written sets Freeze.READBACK +
Fault.XCP_READBACK_MISMATCH until ``readback_clear_writes`` writes in a row read back right.
Every transition is one structured log line naming the ``ERR_*`` code (the master adds one line per
XCP error); no traceback.

Stop: :meth:`XcpRoute.close` writes the neutral value into every cell (``on_stop = "neutral"``) or
switches the ECU to its reference page (``"reference_page"``), then disconnects, within
``close_timeout_ms``. With the link down the action cannot run: the ECU's own timeout governs (the
simulated ECU runs its reference page after ``fallback_timeout_s`` of master silence).
"""

from __future__ import annotations

import logging
import math
import statistics
import threading
import time
from collections import Counter, deque
from contextlib import contextmanager
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import can

from railcal.codec.routes import OutputRoute, ThetaReport
from railcal.codec.status import Fault, Freeze
from railcal.errors import ConfigError
from railcal.xcp.a2l import A2l, Characteristic
from railcal.xcp.errors import (A2lError, A2lValueError, XcpError, XcpLockedError, XcpNegativeResponse,
                                XcpReadbackMismatch)
from railcal.xcp.settings import (XcpSection, edges_problems, load_seed_key, reference_page, segment_of,
                                  working_page)

log = logging.getLogger("railcal.xcp.route")

RESOURCE_NAMES = {"CALPAG": "CAL/PAG", "DAQ": "DAQ", "STIM": "STIM", "PGM": "PGM", "DBG": "DBG"}
SESSION_CODES = ("AXIS_MISMATCH", "OUT_OF_SEQUENCE", "PROTOCOL_ERROR")
"""Error codes the session or route raise themselves (the master counts its own ERR_* codes)."""


class SessionClient(Protocol):
    """What the session's worker asks of a user (the route, the source)."""

    def due(self, now: float) -> float | None:
        """Seconds until there is work (<= 0: now), None: nothing to do."""

    def work(self, master, now: float) -> None:
        """Do the work that is due; link-level :class:`XcpError` propagate (the session reconnects)."""

    def on_connect(self, master) -> None:
        """After each CONNECT (pages, axis check, neutral); may raise :class:`XcpError`."""


class XcpSession:
    """The XCP session with one ECU and the worker thread that owns its master.

    :param a2l: the ECU's A2L.
    :param section: ``[output.xcp]`` (timeouts, retries, backoff, read-back, seed & key).
    :param interface, channel: the CAN bus (``section.interface``/``channel`` take precedence).
    :param bus_kwargs: extra ``can.Bus`` arguments for the master's own bus.
    :param seed_key: ``(resource, seed) -> key``; default: from ``section.seed_key``.
    :param base_dir: where a relative seed & key plug-in path is resolved.

    Users register before :meth:`start`: :meth:`attach` (clients with work), :meth:`add_daq`
    (measurements on an event, delivered to a sink in pyxcp's receive thread).
    """

    def __init__(self, a2l: A2l, section: XcpSection, interface: str, channel: str, *,
                 bus_kwargs: dict | None = None, seed_key: Callable[[int, bytes], bytes] | None = None,
                 base_dir: Path | None = None) -> None:
        self.a2l = a2l
        self.section = section
        self.interface = section.interface or interface
        self.channel = section.channel or channel
        self.bus_kwargs = dict(bus_kwargs or {})
        if seed_key is None and section.seed_key is not None:
            seed_key = load_seed_key(section.seed_key, base_dir)
        self.seed_key = seed_key
        self.state = "connecting"
        self.reconnects = 0
        """successful CONNECTs after the link was lost"""
        self.connect_attempts = 0
        self.errors: Counter = Counter()
        """errors of the session's own (:data:`SESSION_CODES`), besides the master's by ERR_* name"""
        self.last_error: XcpError | None = None
        self.master = None
        self._frame_tap: Callable[[can.Message], None] | None = None
        self._clients: list[SessionClient] = []
        self._daq: dict[int, list[str]] = {}
        self._daq_sinks: dict[str, list[Callable[[str, dict[str, float], float], None]]] = {}
        self._users = 0
        self._finals: list[Callable] = []
        self._cond = threading.Condition()
        self._kick = False
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="xcp-session", daemon=True)

    # -- registration and lifecycle

    def attach(self, client: SessionClient | None = None) -> None:
        """A user of the session; the session disconnects when the last one :meth:`release`\\ s it."""
        with self._cond:
            self._users += 1
            if client is not None:
                self._clients.append(client)

    def add_daq(self, event: int | str, names: Sequence[str],
                sink: Callable[[str, dict[str, float], float], None]) -> None:
        """Read ``names`` by DAQ on ``event``; ``sink(event short name, {name: physical}, t)`` runs in
        pyxcp's receive thread and must not call the master."""
        if self._thread.is_alive():
            raise RuntimeError("add_daq before start()")
        ev = self.a2l.event(event)
        have = self._daq.setdefault(ev.number, [])
        have += [n for n in names if n not in have]
        self._daq_sinks.setdefault(ev.short_name, []).append(sink)

    def start(self) -> "XcpSession":
        """Build the master (DAQ lists as registered) and start the worker; it connects in the background.

        :raises A2lValueError: a DAQ measurement on an event its A2L entry does not allow.
        """
        from railcal.xcp.master import XcpMaster

        s = self.section
        self.master = XcpMaster(self.a2l, self.interface, self.channel, timeout_s=s.timeout_ms / 1000.0,
                                connect_retries=s.connect_retries, seed_key=self.seed_key, readback=s.readback,
                                daq=dict(self._daq) or None, on_daq=self._on_daq if self._daq else None,
                                bus_kwargs=self.bus_kwargs)
        self.master.frame_tap = self._frame_tap
        self._thread.start()
        return self

    @property
    def frame_tap(self) -> Callable[[can.Message], None] | None:
        """Called with every XCP frame sent or received (a copy, from the master's threads), e.g.
        the daemon's recording; may be set before or after :meth:`start`."""
        return self._frame_tap

    @frame_tap.setter
    def frame_tap(self, tap: Callable[[can.Message], None] | None) -> None:
        self._frame_tap = tap
        if self.master is not None:
            self.master.frame_tap = tap

    def notify(self) -> None:
        """Wake the worker (new work)."""
        with self._cond:
            self._kick = True
            self._cond.notify()

    def release(self, final: Callable | None = None, timeout_s: float | None = None) -> bool:
        """A user is done; ``final(master)`` runs on the worker if the link is up. The last user's
        release disconnects. Waits at most ``timeout_s`` (default ``close_timeout_ms``).

        :returns: True if the worker finished (or the final action ran) in time.
        """
        timeout = self.section.close_timeout_ms / 1000.0 if timeout_s is None else timeout_s
        done = threading.Event()
        with self._cond:
            self._users -= 1
            last = self._users <= 0
            if final is not None:
                self._finals.append((final, done))
            if last:
                self._closing = True
            self._kick = True
            self._cond.notify()
        if not self._thread.is_alive():
            if last:
                self.state = "closed"
            return True
        if last:
            self._thread.join(timeout)
            ok = not self._thread.is_alive()
        else:
            ok = done.wait(timeout) if final is not None else True
        if not ok:
            log.warning("xcp close timed out: the ECU's own timeout governs",
                        extra={"timeout_s": timeout, "link": self.state})
        return ok

    @property
    def connected(self) -> bool:
        return self.state == "connected"

    def freeze_bits(self) -> int:
        return 0 if self.state == "connected" else int(Freeze.XCP)

    def fault_bits(self) -> int:
        return int(Fault.XCP_ERROR) if self.state in ("reconnecting", "locked", "axis_mismatch") else 0

    def error_counts(self) -> Counter:
        """Errors by name: the master's (ERR_* codes, READBACK_MISMATCH, BUS_ERROR ...) and the session's."""
        out = Counter(self.errors)
        if self.master is not None:
            out.update(self.master.stats.errors)
        return out

    # -- DAQ (pyxcp's receive thread)

    def _on_daq(self, event: str, values: dict[str, float], t: float) -> None:
        for sink in self._daq_sinks.get(event, ()):
            sink(event, values, t)

    # -- the worker

    def _wait(self, timeout: float | None) -> None:
        with self._cond:
            if not self._kick and not self._closing:
                self._cond.wait(timeout)
            self._kick = False

    def _run(self) -> None:
        first, longest = self.section.reconnect_backoff_s
        delay = 0.0  # wait before the next CONNECT
        down_since: float | None = None
        try:
            while not self._closing:
                if self.state != "connected":
                    if delay > 0:
                        with self._cond:
                            self._cond.wait_for(lambda: self._closing, delay)
                        if self._closing:
                            break
                    self.connect_attempts += 1
                    try:
                        self._connect()
                    except XcpError as e:
                        hard = self._down(e, "connect")
                        down_since = down_since or time.monotonic()
                        delay = longest if hard else first if delay == 0 else min(delay * 2, longest)
                        self._run_finals()  # a stop action waits for no reconnect
                        continue
                    self._up(down_since)
                    delay, down_since = 0.0, None
                wait = self._work()
                self._run_finals()
                if self.state != "connected":
                    down_since = time.monotonic()
                    delay = longest if self.state in ("locked", "axis_mismatch") else first
                    continue
                self._wait(0.5 if wait is None else max(wait, 0.0))
        finally:
            self._run_finals()
            if self.master is not None:
                self.master.close()
            self.state = "closed"
            log.info("xcp disconnected", extra={"channel": self.channel})

    def _connect(self) -> None:
        m = self.master
        try:
            m.connect()
            for c in list(self._clients):
                c.on_connect(m)
        except XcpError:
            raise
        except Exception as e:  # an answer out of step (short data, wrong type) from pyxcp: never a traceback
            raise XcpError("PROTOCOL_ERROR", "connect", f"{type(e).__name__}: {e}") from None

    def _up(self, down_since: float | None) -> None:
        if down_since is not None:
            self.reconnects += 1
            log.info("xcp link up", extra={"reconnects": self.reconnects, "attempts": self.connect_attempts,
                                           "down_s": round(time.monotonic() - down_since, 3)})
        else:
            log.info("xcp link up", extra={"channel": self.channel, "attempts": self.connect_attempts})
        self.state = "connected"
        self.connect_attempts = 0

    def _work(self) -> float | None:
        """Run every client's due work; returns seconds until the next is due (None: idle)."""
        now = time.monotonic()
        wait: float | None = None
        for c in list(self._clients):
            d = c.due(now)
            if d is None:
                continue
            if d <= 0:
                try:
                    c.work(self.master, now)
                except XcpError as e:
                    self._down(e, "work")
                    return None
                except Exception as e:  # e.g. a measurement decoded from an answer out of step
                    self._down(XcpError("PROTOCOL_ERROR", "work", f"{type(e).__name__}: {e}"), "work")
                    return None
                d = c.due(time.monotonic())
                if d is None:
                    continue
            wait = d if wait is None else min(wait, d)
        return wait

    def _down(self, e: XcpError, context: str) -> bool:
        """The link failed: state, one log line per transition, session torn down. True: retry at the longest backoff."""
        self.last_error = e
        before = self.state
        if e.code in SESSION_CODES:
            self.errors[e.code] += 1  # the master counts the ones it raises
        if isinstance(e, XcpLockedError):
            state = "locked"
        elif e.code == "AXIS_MISMATCH":
            state = "axis_mismatch"
        else:
            state = "reconnecting"
        self.state = state
        if state != before:
            if state == "locked":
                log.error("xcp resource locked", extra={"resource": _resource(e, context), "code": e.code,
                                                        "command": e.command, "detail": e.detail,
                                                        "seed_key": self.seed_key is not None})
            elif state == "axis_mismatch":
                log.error("xcp map axes do not give [cells]; not writing", extra={"detail": e.detail})
            else:
                log.warning("xcp link down", extra={"code": e.code, "command": e.command, "while": context,
                                                    "freeze": "xcp"})
        else:
            log.debug("xcp reconnect failed", extra={"code": e.code, "attempt": self.connect_attempts})
        if self.master is not None:
            self.master.close()
        return state in ("locked", "axis_mismatch")

    def _run_finals(self) -> None:
        """Stop actions of released users: run on a live link, else skipped (logged)."""
        with self._cond:
            finals, self._finals = self._finals, []
        for fn, done in finals:
            if self.state == "connected" and self.master is not None:
                try:
                    fn(self.master)
                except XcpError as e:
                    log.warning("xcp stop action failed: the ECU's own timeout governs",
                                extra={"code": e.code, "command": e.command})
            else:
                log.warning("xcp stop action not run, link down: the ECU's own timeout governs",
                            extra={"link": self.state})
            done.set()


@contextmanager
def _resource_tag(resource: str):
    """Name the resource on a lock error raised inside (the slave's answer to UNLOCK does not say)."""
    try:
        yield
    except XcpLockedError as e:
        e.resource = resource  # type: ignore[attr-defined]
        raise


def _resource(e: XcpError, context: str) -> str:
    tagged = getattr(e, "resource", None)
    if tagged:
        return tagged
    if e.command in RESOURCE_NAMES:
        return RESOURCE_NAMES[e.command]
    for key, name in RESOURCE_NAMES.items():
        if key in e.detail.upper():
            return name
    return "CAL/PAG" if context == "work" else "DAQ"


# --------------------------------------------------------------------------- the bus decoder

class XcpBusDecoder:
    """Theta as the ECU holds it, read off the bus: the master's requests and the slave's responses.

    Tracks the MTA (SET_MTA, DOWNLOAD, UPLOAD) and the one outstanding request (XCP on CAN has one);
    a positive response to SHORT_UPLOAD or UPLOAD covering the characteristic gives its value(s).
    Uploads that continue each other without another command between (a whole map read back in
    7-byte pieces) are joined, so a value split over two responses is decoded too. The protocol's
    byte order (addresses in SET_MTA/SHORT_UPLOAD) comes from the A2L and is updated from each
    CONNECT response.

    :ivar values: latest read-back value per cell (key None for a VALUE), physical.
    """

    def __init__(self, c: Characteristic, a2l: A2l) -> None:
        self.c = c
        ids = a2l.can
        self.request = (ids.master_id, ids.master_extended)
        self.response = (ids.slave_id, ids.slave_extended)
        try:
            self.order = a2l.protocol_layer.byte_order
        except A2lError:
            self.order = "little"
        self._elements = sorted((c.address + c.element_offset(c.cell_index(k)), None if c.kind == "VALUE" else k)
                                for k in range(c.count))
        self._mta: int | None = None
        self._pending: tuple | None = None
        self._run_start: int | None = None
        self._run = bytearray()
        self.values: dict[int | None, float] = {}

    def feed(self, msg: can.Message, t: float | None = None) -> ThetaReport | None:
        if msg.is_error_frame or msg.is_remote_frame or not msg.data:
            return None
        key = (msg.arbitration_id, msg.is_extended_id)
        data = bytes(msg.data)
        t = msg.timestamp if t is None else t
        if key == self.request:
            self._request(data)
        elif key == self.response:
            return self._response(data, t)
        return None

    def _addr(self, d: bytes) -> int:
        return int.from_bytes(d[4:8], self.order)

    def _request(self, d: bytes) -> None:
        cmd = d[0]
        mta = self._mta
        if cmd not in (0xF4, 0xF5):
            self._run_start = None  # memory may change: no join across other commands
        if cmd == 0xF6 and len(d) >= 8:  # SET_MTA
            self._mta, self._pending = self._addr(d), ("SET_MTA",)
        elif cmd == 0xF0 and len(d) >= 2:  # DOWNLOAD
            self._pending = ("DOWNLOAD",)
            self._mta = None if mta is None else mta + d[1]
        elif cmd == 0xF4 and len(d) >= 8:  # SHORT_UPLOAD
            n, a = d[1], self._addr(d)
            self._pending, self._mta = ("UPLOAD", a, n), a + n
        elif cmd == 0xF5 and len(d) >= 2:  # UPLOAD
            n = d[1]
            self._pending = ("UPLOAD", mta, n)
            self._mta = None if mta is None else mta + n
        elif cmd == 0xFF:
            self._pending = ("CONNECT",)
        else:
            self._pending = ("OTHER", cmd)

    def _response(self, d: bytes, t: float) -> ThetaReport | None:
        pid = d[0]
        if pid < 0xFE:  # DAQ, EV or SERV: not the answer to the outstanding command
            return None
        p, self._pending = self._pending, None
        if pid != 0xFF or p is None:
            self._run_start = None
            return None
        if p[0] == "CONNECT" and len(d) >= 3:
            self.order = "big" if d[2] & 0x01 else "little"
        elif p[0] == "UPLOAD" and p[1] is not None:
            return self._upload(p[1], d[1:1 + p[2]], t)
        return None

    def _upload(self, a: int, data: bytes, t: float) -> ThetaReport | None:
        if self._run_start is not None and a == self._run_start + len(self._run) and len(self._run) < 4096:
            self._run += data
        else:
            self._run_start, self._run = a, bytearray(data)
        base, run, n = self._run_start, self._run, self.c.encoding.size
        first: ThetaReport | None = None
        for addr, cell in self._elements:
            if base <= addr and addr + n <= base + len(run) and addr + n > a:  # completed by this response
                try:
                    v = self.c.decode(bytes(run[addr - base:addr - base + n]))
                except (ValueError, OverflowError):
                    continue
                self.values[cell] = v
                if first is None:
                    first = ThetaReport(v, cell, True, t)
        return first


# --------------------------------------------------------------------------- the route

@dataclass
class _Pending:
    theta: float
    cell: int | None
    cycle_ref: int | None
    t: float


class XcpRoute(OutputRoute):
    """Theta into an A2L characteristic over XCP (see the module docstring).

    :param a2l: the ECU's A2L.
    :param section: ``[output.xcp]``.
    :param bounds: ``(learning.theta_min, learning.theta_max)``: a theta outside (or NaN) is refused
        and the neutral value written instead.
    :param cells: ``[cells]`` (``speed_edges_rpm``, ``fuel_edges_mg``); for a CURVE/MAP they must give
        its cells (checked here by count, and against the ECU's breakpoints at each connect).
    :param session: the XCP session (None: a decode-only route for listeners, ``deliver`` returns False).
    :raises ConfigError: unknown or READ_ONLY characteristic, bounds outside its limits, cells that
        do not fit.

    The neutral value (invalid thetas, stop action) is ``section.neutral``; a characteristic named
    there is read from the ECU at each connect (1.0 until the first).
    """

    kind = "xcp"

    def __init__(self, a2l: A2l, section: XcpSection, bounds: tuple[float, float], cells=None,
                 session: XcpSession | None = None) -> None:
        self.a2l, self.section, self.bounds = a2l, section, bounds
        try:
            self.c = a2l.characteristic(section.characteristic)
        except A2lError as e:
            raise ConfigError(f"output.xcp.characteristic: {e}") from None
        c = self.c
        if c.read_only:
            raise ConfigError(f"output.xcp.characteristic: {c.name} is READ_ONLY")
        if bounds[0] < c.lower - 1e-12 or bounds[1] > c.upper + 1e-12:
            raise ConfigError(f"learning.theta_min/theta_max [{bounds[0]:g}, {bounds[1]:g}] are outside "
                              f"{c.name}'s limits [{c.lower:g}, {c.upper:g}]")
        self.cells = cells
        if cells is not None:
            problems = edges_problems(c, cells)  # FIX_AXIS: the breakpoints; COM_AXIS: the counts
            if problems:
                raise ConfigError(problems[0])
        self.ref: Characteristic | None = None
        """``cycle_ref_characteristic``: where the cycle reference of each theta goes (test benches)"""
        self._ref_modulo = 256
        if section.cycle_ref_characteristic is not None:
            try:
                self.ref = a2l.characteristic(section.cycle_ref_characteristic)
            except A2lError as e:
                raise ConfigError(f"output.xcp.cycle_ref_characteristic: {e}") from None
            if self.ref.kind != "VALUE" or self.ref.encoding.is_float or self.ref.read_only:
                raise ConfigError(f"output.xcp.cycle_ref_characteristic: {self.ref.name} must be a writable "
                                  f"integer VALUE")
            self._ref_modulo = min(256, int(self.ref.upper) + 1)
        self.target = f"xcp:{c.name}"
        self.refused = 0
        self.decoder = XcpBusDecoder(c, a2l)
        seg = segment_of(a2l, c.address, c.size)
        self._segment = seg
        self._neutral = float(section.neutral) if not isinstance(section.neutral, str) else 1.0
        self.writes = 0
        self.readback_mismatches = 0
        self.write_refusals = 0
        self.last_readback: tuple[float, float] | None = None
        """(theta read back, epoch time) of the last write"""
        self.last_readback_cell: int | None = None
        self.write_times_s: deque[float] = deque(maxlen=4096)
        """wall time of each write + read-back (worker thread)"""
        self._pending: dict[int | None, _Pending] = {}
        self._lock = threading.Lock()
        self._refused_until = 0.0
        self._refuse_delay = section.reconnect_backoff_s[0]
        self._write_failed = False
        self._mismatch = False
        self._good_in_row = 0
        self._own_errors: Counter = Counter()
        self._closed = False
        self._echoes: deque[tuple[int, float]] = deque(maxlen=256)
        self.applied_tolerance = self._applied_tolerance()
        """largest |theta the ECU holds - theta sent| of a correct write (see :meth:`_applied_tolerance`)"""
        self.session = session
        if session is not None:
            session.attach(self)

    # -- OutputRoute

    def encode(self, theta: float, cell: int, valid: bool = True, cycle_ref: int | None = None) -> list[can.Message]:
        """No frames of railcal's own: the writes are XCP commands of the session (see :meth:`deliver`)."""
        return []

    def deliver(self, theta: float, cell: int, valid: bool, cycle_ref: int | None,
                send: Callable[[can.Message], bool]) -> bool:
        """Hand the latest theta of ``cell`` to the session's worker (never waits for XCP).

        An invalid, non-finite or out-of-bounds theta becomes the neutral value (counted in
        :attr:`refused` unless merely marked invalid). ``send`` is not used.

        :returns: True when the link is up and the last write was accepted.
        """
        if self.session is None or self._closed:
            return False
        lo, hi = self.bounds
        if not (math.isfinite(theta) and lo <= theta <= hi):
            self.refused += 1
            theta = self._neutral
        elif not valid:
            theta = self._neutral
        key: int | None = None
        if self.c.kind != "VALUE":
            if not 0 <= cell < self.c.count:
                self.refused += 1
                return False
            key = cell
        with self._lock:
            self._pending[key] = _Pending(theta, key, cycle_ref, time.time())
        self.session.notify()
        return self.session.connected and not self._write_failed

    def applied_echoes(self) -> list[tuple[int, float]]:
        """The read-backs since the last call, as ``(cycle reference, theta the ECU holds)`` (the cycle
        reference the theta was delivered with): on this route the read-back is ``theta_applied``,
        for :class:`railcal.daemon.applied.AppliedTracker` with :attr:`applied_tolerance`
        (``tracker.echo(ref, theta, None)``: the read-back cannot tell on time from late)."""
        out = []
        while self._echoes:
            out.append(self._echoes.popleft())
        return out

    def _applied_tolerance(self) -> float:
        """The characteristic's resolution (COMPU_METHOD and data type step) over the theta bounds.

        A correct write holds the raw value nearest to the theta sent, within half a step of it; one
        full step also covers an ECU that rounds the other way. The step is taken at the bounds,
        the neutral value and 63 points between (a non-linear COMPU_METHOD has no single step)."""
        lo, hi = (max(self.bounds[0], self.c.lower), min(self.bounds[1], self.c.upper))
        points = [lo + (hi - lo) * k / 64 for k in range(65)] + [self._neutral]
        steps = []
        for p in points:
            try:
                steps.append(self.c.resolution(p))
            except A2lValueError:
                continue
        return max(steps) * (1 + 1e-9) if steps else 0.0

    def decode(self, msg: can.Message, t: float | None = None) -> ThetaReport | None:
        """The read-back of the characteristic on the bus (theta the ECU holds, ``valid=True``)."""
        return self.decoder.feed(msg, t)

    def sent_ids(self) -> set[tuple[int, bool]]:
        """Empty. The daemon listens to the IDs its routes send in order to detect another sender
        (its own socket does not receive its own frames). The XCP frames come from the master's bus,
        a different socket of the same process; socketcan and python-can's virtual bus deliver them
        to the daemon's socket, so listing the XCP request ID here would make railcal's own XCP
        traffic look like a foreign sender. A foreign writer of the characteristic shows up as a
        read-back mismatch instead."""
        return set()

    def receive_filters(self) -> list[dict]:
        """Filters for both XCP identifiers (master requests and slave responses), for listeners."""
        out = []
        for fid, ext in (self.decoder.request, self.decoder.response):
            out.append({"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
        return out

    def close(self) -> None:
        """Run the stop action (neutral value or reference page) and disconnect, bounded in time."""
        if self.session is None or self._closed:
            return
        self._closed = True
        with self._lock:
            self._pending.clear()
        self.session.release(self._stop_action)

    # -- state for the daemon

    @property
    def link(self) -> str:
        """The link state: ``connecting``, ``connected``, ``reconnecting``, ``locked``,
        ``axis_mismatch``, ``write_refused`` (connected, writes refused by the ECU), ``closed``."""
        if self.session is None or self._closed:
            return "closed"
        if self.session.state == "connected" and self._write_failed:
            return "write_refused"
        return self.session.state

    @property
    def reconnects(self) -> int:
        return self.session.reconnects if self.session is not None else 0

    @property
    def errors(self) -> Counter:
        """Errors by name (``ERR_TIMEOUT``, ``ERR_WRITE_PROTECTED``, ``READBACK_MISMATCH``, ``A2L_VALUE`` ...)."""
        out = Counter(self._own_errors)
        if self.session is not None:
            out.update(self.session.error_counts())
        return out

    def freeze_bits(self) -> int:
        """Freeze reasons to OR into the daemon's (Freeze.XCP, Freeze.READBACK)."""
        bits = self.session.freeze_bits() if self.session is not None and not self._closed else int(Freeze.XCP)
        if self._write_failed:
            bits |= Freeze.XCP
        if self._mismatch:
            bits |= Freeze.READBACK
        return int(bits)

    def fault_bits(self) -> int:
        """Fault bits to OR into the daemon's (Fault.XCP_ERROR, Fault.XCP_READBACK_MISMATCH)."""
        bits = self.session.fault_bits() if self.session is not None else 0
        if self._write_failed:
            bits |= Fault.XCP_ERROR
        if self._mismatch:
            bits |= Fault.XCP_READBACK_MISMATCH
        return int(bits)

    def counters(self) -> dict:
        """``xcp_*`` counters for the daemon's summary, ``status --json`` and the demo."""
        errors = self.errors
        times = list(self.write_times_s)
        return {"xcp_writes": self.writes, "xcp_readback_mismatches": self.readback_mismatches,
                "xcp_errors": sum(errors.values()) - errors.get("READBACK_MISMATCH", 0),
                "xcp_errors_by_code": dict(errors), "xcp_reconnects": self.reconnects, "xcp_link": self.link,
                "xcp_write_refusals": self.write_refusals, "theta_refused": self.refused,
                "xcp_last_readback": None if self.last_readback is None else self.last_readback[0],
                "xcp_write_median_ms": round(1000 * statistics.median(times), 3) if times else None}

    # -- SessionClient (the session's worker thread)

    def due(self, now: float) -> float | None:
        if not self._pending or self._closed:
            return None
        return self._refused_until - now

    def on_connect(self, master) -> None:
        seg = self._segment
        if seg is not None and seg.pages and seg.segment_number is not None:
            page = working_page(seg)
            if page is not None:
                with _resource_tag("CAL/PAG"):
                    master.set_cal_page(page, ecu=True, xcp_access=True, segment=seg.segment_number,
                                        all_segments=False)
        if self.cells is not None and any(ax.kind == "COM_AXIS" for ax in self.c.axes):
            bps = master.read_axes(self.c.name)
            problems = edges_problems(self.c, self.cells, breakpoints=bps)
            if problems:
                raise XcpError("AXIS_MISMATCH", "read_axes", problems[0])
        if isinstance(self.section.neutral, str):
            try:
                v = float(master.read_characteristic(self.section.neutral))
                self.c.encode(v)
            except A2lError as e:
                log.error("xcp neutral value unusable; using 1.0", extra={"error": str(e)})
                v = 1.0
            if v != self._neutral:
                log.info("xcp neutral value", extra={"characteristic": self.section.neutral, "theta": v})
            self._neutral = v

    def work(self, master, now: float) -> None:
        with self._lock:
            jobs, self._pending = list(self._pending.values()), {}
        for k, job in enumerate(jobs):
            try:
                self._write(master, job)
            except XcpError:
                self._requeue(jobs[k:])
                raise
            if self._write_failed:  # refused: keep the rest for the retry
                self._requeue(jobs[k + 1:])
                return

    def _requeue(self, jobs: list[_Pending]) -> None:
        with self._lock:
            for j in jobs:
                self._pending.setdefault(j.cell, j)  # a newer theta delivered meanwhile wins

    def _write(self, master, job: _Pending) -> None:
        """Theta (then the cycle reference, if configured), each read back; failures recorded here,
        link-level errors raised to the session."""
        t0 = time.perf_counter()
        back = self._checked_write(master, self.c, job.theta, job.cell, job)
        if back is None:
            return
        self.last_readback, self.last_readback_cell = (float(back), time.time()), job.cell
        if job.cycle_ref is not None:
            self._echoes.append((job.cycle_ref, float(back)))
        if self.ref is not None and job.cycle_ref is not None:
            if self._checked_write(master, self.ref, job.cycle_ref % self._ref_modulo, None, job) is None:
                return
        self.write_times_s.append(time.perf_counter() - t0)
        self.writes += 1
        if self._write_failed:
            self._write_failed = False
            self._refuse_delay = self.section.reconnect_backoff_s[0]
            self._refused_until = 0.0
            log.info("xcp writes accepted again", extra={"characteristic": self.c.name})
        if self._mismatch:
            self._good_in_row += 1
            if self._good_in_row >= self.section.readback_clear_writes:
                self._mismatch = False
                log.info("xcp read-back matches again", extra={"writes": self._good_in_row})

    def _checked_write(self, master, c: Characteristic, value: float, cell: int | None, job: _Pending) -> float | None:
        """One characteristic written and read back; None when it failed (counted, logged, frozen)."""
        try:
            with _resource_tag("CAL/PAG"):
                return master.write_characteristic(c.name, value, cell=cell)
        except XcpReadbackMismatch as e:
            self.readback_mismatches += 1
            self._good_in_row = 0
            n = c.encoding.size
            if c is self.c:
                read = c.decode(e.read[:n]) if len(e.read) >= n else math.nan
                self.last_readback, self.last_readback_cell = (read, time.time()), cell
                if job.cycle_ref is not None and math.isfinite(read):
                    self._echoes.append((job.cycle_ref, read))
            if not self._mismatch:
                log.error("xcp read-back mismatch; learning frozen",
                          extra={"characteristic": c.name, "cell": cell, "value": value,
                                 "wrote": e.written.hex(), "read": e.read.hex(), "count": self.readback_mismatches})
            self._mismatch = True
            if len(e.read) != len(e.written):
                # fewer bytes than asked for: an answer paired with the wrong command (pyxcp took a late
                # answer for its repetition's); the session is out of step, a new one is clean
                raise XcpError("OUT_OF_SEQUENCE", "UPLOAD", f"read back {len(e.read)} of {len(e.written)} bytes") from None
            return None
        except XcpLockedError:
            raise
        except XcpNegativeResponse as e:
            self._refused(e)
            self._requeue([job])
            return None
        except A2lValueError as e:
            self.refused += 1
            self._own_errors["A2L_VALUE"] += 1
            log.error("xcp write refused before sending", extra={"error": str(e)})
            return None

    def _refused(self, e: XcpNegativeResponse) -> None:
        self.write_refusals += 1
        first, longest = self.section.reconnect_backoff_s
        if not self._write_failed:
            log.error("xcp write refused by the ECU; learning frozen",
                      extra={"code": e.code, "command": e.command, "characteristic": self.c.name})
            self._refuse_delay = first
        else:
            self._refuse_delay = min(self._refuse_delay * 2, longest)
        self._write_failed = True
        self._refused_until = time.monotonic() + self._refuse_delay

    def _stop_action(self, master) -> None:
        c = self.c
        if self.section.on_stop == "reference_page":
            seg = self._segment
            page = reference_page(seg) if seg is not None else None
            if page is None or seg.segment_number is None:
                log.error("xcp stop: no reference page; writing the neutral value", extra={"characteristic": c.name})
            else:
                master.set_cal_page(page, ecu=True, xcp_access=False, segment=seg.segment_number, all_segments=False)
                got = master.get_cal_page(ecu=True, segment=seg.segment_number)
                log.info("xcp stop: ECU on its reference page", extra={"page": got, "segment": seg.name})
                return
        value = self._neutral if c.kind == "VALUE" else [self._neutral] * c.count
        try:
            back = master.write_characteristic(c.name, value)
        except XcpReadbackMismatch as e:
            log.error("xcp stop: neutral value read back wrong", extra={"wrote": e.written.hex(), "read": e.read.hex()})
            return
        self.writes += 1
        first = back if isinstance(back, float) else back[0]
        self.last_readback, self.last_readback_cell = (float(first), time.time()), None
        log.info("xcp stop: neutral value written", extra={"characteristic": c.name, "theta": self._neutral,
                                                          "cells": c.count})


# --------------------------------------------------------------------------- wiring

@dataclass
class XcpStack:
    """What :func:`open_xcp` builds for the daemon: one session, the route and/or the source on it."""

    session: XcpSession
    route: XcpRoute | None
    source: object | None
    """:class:`railcal.xcp.source.XcpSource` when inputs are read over XCP"""

    def freeze_bits(self) -> int:
        """Freeze.XCP / Freeze.READBACK to OR into the daemon's (the route's, else the session's)."""
        return self.route.freeze_bits() if self.route is not None else self.session.freeze_bits()

    def fault_bits(self) -> int:
        return self.route.fault_bits() if self.route is not None else self.session.fault_bits()

    def counters(self) -> dict:
        out = {"xcp_link": self.session.state, "xcp_reconnects": self.session.reconnects,
               "xcp_errors_by_code": dict(self.session.error_counts())}
        if self.route is not None:
            out.update(self.route.counters())
        if self.source is not None:
            out.update(self.source.counters())  # type: ignore[attr-defined]
        return out

    def close(self) -> None:
        """Stop action, then disconnect (route first: its stop action needs the link)."""
        if self.route is not None:
            self.route.close()
        if self.source is not None:
            self.source.close()  # type: ignore[attr-defined]
        if self.route is None and self.source is None:
            self.session.release()


def open_xcp(cfg, section: XcpSection, a2l: A2l, *, base_dir: Path | None = None, start: bool = True,
             with_route: bool | None = None) -> XcpStack:
    """The session, route (``output.route == "xcp"``) and source (inputs with ``a2l_measurement``)
    of a daemon configuration. The master's bus is opened like the daemon's (``[bus]``; the bit
    rate on interfaces other than socketcan and virtual), or on ``section.interface``/``channel``.

    :param start: start the session (it connects in the background); else call ``stack.session.start()``.
    :param with_route: build the XCP route (default: ``cfg.output.route == "xcp"``; False: inputs only).
    :raises ConfigError: as :class:`XcpRoute`, :func:`railcal.xcp.source.xcp_inputs`, seed & key loading.
    """
    from railcal.xcp.source import XcpSource, xcp_inputs

    b = cfg.bus
    interface = section.interface or b.interface
    bus_kwargs = {"bitrate": b.bitrate} if interface not in ("socketcan", "virtual") and b.bitrate else {}
    session = XcpSession(a2l, section, b.interface, b.channel, bus_kwargs=bus_kwargs, base_dir=base_dir)
    lc = cfg.learning
    if with_route is None:
        with_route = cfg.output.route == "xcp"
    route = XcpRoute(a2l, section, (lc.theta_min, lc.theta_max), cfg.cells, session) if with_route else None
    inputs = xcp_inputs(cfg.inputs, a2l)
    source = XcpSource(session, inputs) if inputs else None
    if route is None and source is None:
        session.attach()  # held by the stack itself
    if start:
        session.start()
    return XcpStack(session, route, source)
