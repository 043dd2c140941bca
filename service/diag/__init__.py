"""Bench-engineer diagnostics: DBC dump, offline replay of recorded logs, recording, live monitor, status.

The pieces every tool shares live here: opening the configured bus (with command-line overrides),
decoding what a running daemon reports on the bus (``RC_Theta`` and ``RC_Status``), and the
names of the FreezeReason / FaultBits / LearnState codes. The tools themselves only listen: none
of them ever sends a frame.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

import can
from can.typechecking import CanFilters

from railcal.codec.dbcload import DbcSet
from railcal.codec.routes import OutputRoute, ThetaReport, build_route
from railcal.codec.status import (
    FAULT_TABLE,
    FREEZE_TABLE,
    LEARN_STATES,
    StatusCodec,
    StatusReport,
    describe_faults,
    describe_freeze,
)
from railcal.config import BusSection, DaemonConfig
from railcal.errors import BusError

# the one status table (re-exported for the tools)
__all__ = ["LEARN_STATES", "FAULT_TABLE", "FREEZE_TABLE", "describe_faults", "describe_freeze", "DaemonFrames",
           "ThetaReport", "StatusReport", "bus_section", "open_bus", "sigterm_sets"]


def bus_section(cfg: DaemonConfig, interface: str | None = None, channel: str | None = None) -> BusSection:
    """The configured bus with command-line ``--interface``/``--channel`` overrides applied."""
    upd = {k: v for k, v in (("interface", interface), ("channel", channel)) if v}
    return cfg.bus.model_copy(update=upd) if upd else cfg.bus


def open_bus(bus: BusSection, can_filters: CanFilters | None = None) -> can.BusABC:
    """Open a python-can bus for listening, with the same arguments the daemon's bus edge uses.

    No kernel filters by default: the tools want every frame on the bus.

    :raises BusError: the interface or channel cannot be opened.
    """
    kwargs: dict = {**bus.options, "interface": bus.interface, "channel": bus.channel}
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


class DaemonFrames:
    """Decodes what a running railcal daemon sends: its theta route's frames (through the route's
    own decode) and its status frames (:class:`railcal.codec.status.StatusCodec`).

    Frames whose length or E2E CRC do not match are counted in ``crc_errors`` and ignored; the
    alive counter is not judged (a listener may legitimately miss frames).
    """

    def __init__(self, route: OutputRoute, status: StatusCodec) -> None:
        self.route = route
        self.status_codec = status
        self.theta: ThetaReport | None = None
        self.theta_frames = 0
        self.crc_errors = 0
        # the XCP route sends nothing of its own: its theta is the read-back among the XCP frames
        self._xcp = route.kind == "xcp"
        self._theta_ids = route.sent_ids() or {(f["can_id"], f["extended"]) for f in route.receive_filters()}

    @classmethod
    def from_config(cls, cfg: DaemonConfig, dbcs: DbcSet, base_dir=None) -> DaemonFrames:
        out = cfg.output
        lc = cfg.learning
        if out.route == "xcp":
            from railcal.xcp.route import XcpRoute
            from railcal.xcp.settings import load_a2l

            assert out.xcp is not None  # DaemonConfig's validator requires [output.xcp] for this route
            route: OutputRoute = XcpRoute(load_a2l(out.xcp, base_dir), out.xcp, (lc.theta_min, lc.theta_max))
        else:
            route = build_route(out, dbcs, (lc.theta_min, lc.theta_max))
        return cls(route, StatusCodec(dbcs, out.status_message, out.status2_message, out.data_ids))

    @property
    def status(self) -> StatusReport | None:
        return self.status_codec.report

    @property
    def status_frames(self) -> int:
        return sum(self.status_codec.frames.values())

    def kind(self, msg: can.Message) -> str | None:
        """``"theta"``, ``"status"`` (either status layout) or None (not a railcal frame)."""
        if (msg.arbitration_id, msg.is_extended_id) in self._theta_ids:
            return "theta"
        return "status" if self.status_codec.kind(msg) else None

    def feed(self, msg: can.Message, t: float | None = None) -> str | None:
        """Take one frame; returns ``"theta"``/``"status"`` if it was a valid railcal frame, else None."""
        kind = self.kind(msg)
        if kind is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        if kind == "theta":
            rep = self.route.decode(msg, t)
            if rep is None:
                if not self._xcp:  # most XCP frames are other commands, not an error
                    self.crc_errors += 1
                return None
            self.theta_frames += 1
            self.theta = rep
            return kind
        bad = self.status_codec.bad_frames
        if self.status_codec.decode(msg, t) is None:
            self.crc_errors += self.status_codec.bad_frames - bad
            return None
        return kind
