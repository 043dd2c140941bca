"""Bench-engineer diagnostics: DBC dump, offline replay of recorded logs, recording, live monitor, status.

The pieces every tool shares live here: opening the configured bus (with command-line overrides),
decoding what a running daemon reports on the bus (``RC_Theta`` and ``RC_Status``), and the
names of the FreezeReason / FaultBits / LearnState codes. The tools themselves only listen: none
of them ever sends a frame.
"""

from __future__ import annotations

import math
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field

import can
from cantools.database.can import Message

from railcal.codec.dbcload import DbcSet
from railcal.codec.e2e import compute_crc, layout_from_message
from railcal.config import BusSection, DaemonConfig
from railcal.daemon.guard import Freeze
from railcal.errors import BusError

LEARN_STATES = {0: "init", 1: "learning", 2: "frozen", 3: "fault", 4: "disabled"}
"""RC_Status.LearnState codes (the inverse of railcal.daemon.service.LEARN_STATE)."""

FAULT_BITS = {0x01: "bus_off", 0x02: "input_e2e", 0x04: "input_timeout", 0x08: "theta_at_limit",
              0x10: "numerical", 0x20: "config", 0x40: "theta_tx", 0x80: "internal"}
"""RC_Status.FaultBits (docs/bench-interface.md, RC_Status bit table)."""


def describe_faults(mask: int) -> list[str]:
    """Names of the set FaultBits bits, lowest bit first."""
    return [name for bit, name in FAULT_BITS.items() if mask & bit]


def describe_freeze(mask: int) -> list[str]:
    """Names of the set FreezeReason bits (railcal.daemon.guard.Freeze)."""
    return Freeze.describe(mask)


def bus_section(cfg: DaemonConfig, interface: str | None = None, channel: str | None = None) -> BusSection:
    """The configured bus with command-line ``--interface``/``--channel`` overrides applied."""
    upd = {k: v for k, v in (("interface", interface), ("channel", channel)) if v}
    return cfg.bus.model_copy(update=upd) if upd else cfg.bus


def open_bus(bus: BusSection, can_filters: list[dict] | None = None) -> can.BusABC:
    """Open a python-can bus for listening, with the same arguments the daemon's bus edge uses.

    No kernel filters by default: the tools want every frame on the bus.

    :raises BusError: the interface or channel cannot be opened.
    """
    kwargs: dict = {"interface": bus.interface, "channel": bus.channel}
    if can_filters:
        kwargs["can_filters"] = can_filters
    if bus.interface not in ("socketcan", "virtual") and bus.bitrate:
        kwargs["bitrate"] = bus.bitrate
    if bus.fd:
        kwargs["fd"] = True
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusError(f"cannot open {bus.interface}:{bus.channel}: {exc}") from exc


@contextmanager
def sigterm_sets(event: threading.Event):
    """While inside: SIGTERM sets ``event`` (a clean stop, files completed); the previous handler is
    restored on exit. Outside the main thread (where signals cannot be handled) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, lambda *_: event.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@dataclass
class ThetaReport:
    """The last RC_Theta frame seen."""

    theta: float
    cell: int | None
    valid: bool | None
    time: float
    cycle_ref: int | None = None
    """RC_Theta.CycleRef: low byte of the ECU cycle counter this theta answers (if the DBC has it)"""


@dataclass
class StatusReport:
    """The last RC_Status frame seen, decoded."""

    learn_state: str
    freeze_reason: int
    fault_bits: int
    iteration: int
    last_error: float
    time: float

    @property
    def freeze(self) -> list[str]:
        return describe_freeze(self.freeze_reason)

    @property
    def faults(self) -> list[str]:
        return describe_faults(self.fault_bits)

    def as_dict(self) -> dict:
        return {"learn_state": self.learn_state, "freeze_reason": self.freeze_reason, "freeze": self.freeze,
                "fault_bits": self.fault_bits, "faults": self.faults, "iteration": self.iteration,
                "last_error": self.last_error}


@dataclass
class _Rc:
    message: Message
    layout: object | None


@dataclass
class DaemonFrames:
    """Decodes the frames a running railcal daemon sends (``output.theta_message``/``status_message``).

    Frames whose E2E CRC does not match are counted in ``crc_errors`` and ignored; the alive
    counter is not judged (a listener may legitimately miss frames).
    """

    theta_msg: _Rc
    status_msg: _Rc | None
    cfg_theta_signal: str
    cfg_cell_signal: str | None
    cfg_valid_signal: str | None
    theta: ThetaReport | None = None
    status: StatusReport | None = None
    theta_frames: int = 0
    status_frames: int = 0
    crc_errors: int = 0
    _ids: dict = field(default_factory=dict)

    @classmethod
    def from_config(cls, cfg: DaemonConfig, dbcs: DbcSet) -> "DaemonFrames":
        out = cfg.output

        def rc(name: str) -> _Rc:
            m = dbcs.message(name)
            return _Rc(m, layout_from_message(m, data_id=out.data_ids.get(m.name)) if m.frame_id <= 0xFFFF else None)

        theta = rc(out.theta_message)
        status = rc(out.status_message) if out.status_message else None
        self = cls(theta, status, out.theta_signal, out.cell_signal, out.valid_signal)
        self._ids[(theta.message.frame_id, theta.message.is_extended_frame)] = "theta"
        if status is not None:
            self._ids[(status.message.frame_id, status.message.is_extended_frame)] = "status"
        return self

    def kind(self, msg: can.Message) -> str | None:
        """``"theta"``, ``"status"`` or None (not a railcal frame)."""
        return self._ids.get((msg.arbitration_id, msg.is_extended_id))

    def feed(self, msg: can.Message, t: float | None = None) -> str | None:
        """Take one frame; returns ``"theta"``/``"status"`` if it was a valid railcal frame, else None."""
        kind = self.kind(msg)
        if kind is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        rc = self.theta_msg if kind == "theta" else self.status_msg
        data = bytes(msg.data)
        if rc is None or len(data) != rc.message.length:
            self.crc_errors += 1
            return None
        if rc.layout is not None and compute_crc(rc.layout, data) != data[rc.layout.crc_byte]:
            self.crc_errors += 1
            return None
        try:
            v = rc.message.decode(data, decode_choices=False)
        except Exception:  # cantools DecodeError and friends
            self.crc_errors += 1
            return None
        t = msg.timestamp if t is None else t
        if kind == "theta":
            self.theta_frames += 1
            cell = v.get(self.cfg_cell_signal) if self.cfg_cell_signal else None
            valid = v.get(self.cfg_valid_signal) if self.cfg_valid_signal else None
            ref = v.get("CycleRef")
            self.theta = ThetaReport(float(v[self.cfg_theta_signal]), None if cell is None else int(cell),
                                     None if valid is None else bool(valid), t, None if ref is None else int(ref))
        else:
            self.status_frames += 1
            err = float(v.get("LastError", math.nan))
            self.status = StatusReport(LEARN_STATES.get(int(v.get("LearnState", -1)), f"code_{v.get('LearnState')}"),
                                       int(v.get("FreezeReason", 0)), int(v.get("FaultBits", 0)),
                                       int(v.get("Iteration", 0)), err, t)
        return kind
