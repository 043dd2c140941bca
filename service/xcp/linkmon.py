"""The XCP link between a running daemon and its ECU, judged from the bus by a listener (``railcal status``).

The daemon's XCP master talks on its own bus; a listener on the same channel sees its commands (CRO,
the master's CAN ID) and the slave's answers (DTO, the slave's ID). Over a listening window this
counts CONNECT commands, positive and negative responses (by ``ERR_*`` name) and commands left
unanswered, and combines them with the daemon's own status bits (``Freeze.XCP`` and
``Fault.XCP_ERROR`` in ``RC_Status2``) into one link state:

``connected``     answers flow and the daemon reports no XCP error
``reconnecting``  the daemon reports an XCP error, or CONNECTs go unanswered / keep being repeated
``no_response``   commands seen, not one answered (a silent or absent ECU)
``silent``        no XCP frame at all within the window and no XCP error reported (no daemon on this
                  route, or it is stopped)

The XCP protocol is followed only as far as this needs (one outstanding command on XCP on CAN; the
first byte of a response is 0xFF positive, 0xFE error with the code next; DAQ packets, events and
service requests, PID < 0xFE, are no answers).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import can

from railcal.codec.status import Fault, Freeze

ERR_NAMES = {0x00: "ERR_CMD_SYNCH", 0x10: "ERR_CMD_BUSY", 0x11: "ERR_DAQ_ACTIVE", 0x12: "ERR_PGM_ACTIVE",
             0x20: "ERR_CMD_UNKNOWN", 0x21: "ERR_CMD_SYNTAX", 0x22: "ERR_OUT_OF_RANGE", 0x23: "ERR_WRITE_PROTECTED",
             0x24: "ERR_ACCESS_DENIED", 0x25: "ERR_ACCESS_LOCKED", 0x26: "ERR_PAGE_NOT_VALID",
             0x27: "ERR_MODE_NOT_VALID", 0x28: "ERR_SEGMENT_NOT_VALID", 0x29: "ERR_SEQUENCE",
             0x2A: "ERR_DAQ_CONFIG", 0x30: "ERR_MEMORY_OVERFLOW", 0x31: "ERR_GENERIC", 0x32: "ERR_VERIFY",
             0x33: "ERR_RESOURCE_TEMPORARY_NOT_ACCESSIBLE", 0x34: "ERR_SUBCMD_UNKNOWN"}
"""XCP 1.x error codes (the standard's table)."""


@dataclass
class LinkCounts:
    """What the listener saw of the XCP link."""

    commands: int = 0
    connects: int = 0
    positive: int = 0
    negative: Counter = field(default_factory=Counter)
    """negative responses by ``ERR_*`` name"""
    unanswered: int = 0
    """commands the slave did not answer (timeouts of the master): commands less answers, the
    last command of the window not counted (its answer may come after it). Counted, not paired:
    a listener may see the next command before the answer to the previous one (each receiver of a
    frame gets it in turn)."""
    daq_packets: int = 0
    connects_answered: int = 0
    last_answer: float | None = None


class XcpLinkMonitor:
    """Feed every frame of a listening window; :meth:`report` gives the link state and the counts.

    :param master_id, slave_id: ``(CAN ID, extended)`` of the master's commands and the slave's answers
        (the A2L's ``XCP_ON_CAN``, :attr:`railcal.xcp.a2l.A2l.can`).
    """

    def __init__(self, master_id: tuple[int, bool], slave_id: tuple[int, bool]) -> None:
        self.request, self.response = master_id, slave_id
        self.counts = LinkCounts()
        self._pending: int | None = None  # command code awaiting its answer

    def feed(self, msg: can.Message, t: float | None = None) -> None:
        if msg.is_error_frame or msg.is_remote_frame or not msg.data:
            return
        key = (msg.arbitration_id, msg.is_extended_id)
        d = bytes(msg.data)
        c = self.counts
        if key == self.request:
            c.commands += 1
            if d[0] == 0xFF:
                c.connects += 1
            self._pending = d[0]
        elif key == self.response:
            if d[0] == 0xFF:
                if self._pending == 0xFF:
                    c.connects_answered += 1
                c.positive += 1
            elif d[0] == 0xFE:
                c.negative[ERR_NAMES.get(d[1], f"0x{d[1]:02X}") if len(d) > 1 else "ERR_?"] += 1
            else:
                if d[0] < 0xFC:
                    c.daq_packets += 1
                return  # DAQ, events, service requests: not the answer to a command
            self._pending = None
            c.last_answer = msg.timestamp if t is None else t
        c.unanswered = max(0, c.commands - c.positive - sum(c.negative.values()) - (self._pending is not None))

    def state(self, freeze: int | None = None, faults: int | None = None) -> str:
        """The link state (module docstring) from the frames and the daemon's status bits, if seen."""
        c = self.counts
        reported_error = faults is not None and bool(faults & Fault.XCP_ERROR)
        if not c.commands and not c.positive and not c.daq_packets:
            return "reconnecting" if reported_error else "silent"  # a daemon between two CONNECT attempts
        if c.commands and not c.positive and not c.negative:
            return "reconnecting" if c.connects or reported_error else "no_response"
        if reported_error or (freeze is not None and freeze & Freeze.XCP and c.connects):
            return "reconnecting"
        if c.connects > c.connects_answered or (c.connects and c.unanswered):
            return "reconnecting"
        return "connected"

    def report(self, freeze: int | None = None, faults: int | None = None) -> dict:
        """JSON of ``railcal status``'s ``xcp`` section."""
        c = self.counts
        return {"link": self.state(freeze, faults), "commands": c.commands, "responses": c.positive,
                "connects": c.connects, "unanswered": c.unanswered, "daq_packets": c.daq_packets,
                "errors_by_code": dict(sorted(c.negative.items())),
                "errors": sum(c.negative.values()) + c.unanswered,
                "daemon_reports_xcp_error": None if faults is None else bool(faults & Fault.XCP_ERROR),
                "master_id": f"0x{self.request[0]:X}", "slave_id": f"0x{self.response[0]:X}"}


__all__ = ["ERR_NAMES", "LinkCounts", "XcpLinkMonitor"]
