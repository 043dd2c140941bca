"""XCP inputs out of a recorded frame log: the master's DAQ setup and the slave's DAQ packets, read off.

A daemon on the XCP route records the XCP frames (CRO on the master's ID, DTO on the slave's) with
its other frames (:mod:`railcal.daemon.recorder`). To replay such a log, the values its inputs read
over XCP have to come out of those frames again. Nothing is asked of an ECU here: the decoder follows
the conversation as a bus monitor does (one outstanding command on XCP on CAN, so each positive
response confirms the command before it):

* **DAQ.** FREE_DAQ, ALLOC_DAQ/ODT/ODT_ENTRY, SET_DAQ_PTR + WRITE_DAQ (address and size of each ODT
  entry; pyxcp merges adjacent measurements into one entry), SET_DAQ_LIST_MODE (event, timestamp) and
  GET_DAQ_PROCESSOR_INFO / GET_DAQ_RESOLUTION_INFO
  (identification field type, timestamp size) rebuild the slave's ODT layout; each DAQ packet is then
  cut into its entries and every entry whose address is an input's MEASUREMENT is decoded with the
  A2L (byte order, data type, COMPU_METHOD). A list's sample is complete with its last ODT, as in
  pyxcp's on-line policy.
* **Polling.** A positive response to SHORT_UPLOAD of a polled MEASUREMENT's address is its value.

The protocol's byte order (multi-byte fields of commands) is the A2L's until a CONNECT response says
otherwise. DAQ packets seen before any setup cannot be decoded (the log began after the master set up
its lists): they are counted in :attr:`DaqLogStats.undecodable` and :meth:`XcpLogDecoder.problem` says
why.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

import can

from railcal.xcp.a2l import A2l, Measurement
from railcal.xcp.errors import A2lError

CMD = {0xFF: "CONNECT", 0xD6: "FREE_DAQ", 0xD5: "ALLOC_DAQ", 0xD4: "ALLOC_ODT", 0xD3: "ALLOC_ODT_ENTRY",
       0xE2: "SET_DAQ_PTR", 0xE1: "WRITE_DAQ", 0xE0: "SET_DAQ_LIST_MODE", 0xDA: "GET_DAQ_PROCESSOR_INFO",
       0xD9: "GET_DAQ_RESOLUTION_INFO", 0xF4: "SHORT_UPLOAD", 0xE3: "CLEAR_DAQ_LIST"}
"""The commands whose positive response changes what the decoder knows (XCP 1.x command codes)."""
_TS_SIZE = {0: 0, 1: 1, 2: 2, 4: 4}
"""GET_DAQ_RESOLUTION_INFO TIMESTAMP_MODE bits 0-2 -> timestamp bytes"""
_ID_FIELD = {0: 1, 1: 2, 2: 3, 3: 4}
"""DAQ_KEY_BYTE identification field type (bits 6-7) -> bytes before the data"""


@dataclass
class _List:
    odts: list[list[tuple[int, int]]] = field(default_factory=list)  # per ODT: (address, size)
    event: int | None = None
    timestamp: bool = False
    first_pid: int = 0
    values: dict[str, float] = field(default_factory=dict)
    next_odt: int = 0


@dataclass
class DaqLogStats:
    """What the decoder saw (the replay summary's ``xcp_*`` keys)."""

    setups: int = 0
    """DAQ configurations seen (ALLOC_DAQ: one per connect of a master with DAQ lists)"""
    daq_packets: int = 0
    samples: Counter = field(default_factory=Counter)
    """complete samples by mode (``daq``, ``poll``)"""
    undecodable: int = 0
    """DAQ packets for which the log holds no setup"""
    negative_responses: Counter = field(default_factory=Counter)
    """ERR_* codes by number, as received"""


class XcpLogDecoder:
    """Samples of the XCP inputs from logged CRO/DTO frames (see the module docstring).

    :param a2l: the ECU's A2L (CAN identifiers, byte order, the measurements).
    :param measurements: the MEASUREMENTs read over XCP (by DAQ or by polling); other addresses in
        the ECU's DAQ lists are skipped.
    """

    def __init__(self, a2l: A2l, measurements: Iterable[Measurement]) -> None:
        ids = a2l.can
        self.request = (ids.master_id, ids.master_extended)
        self.response = (ids.slave_id, ids.slave_extended)
        self.order: Literal["little", "big"] = "little"
        try:
            self.order = "big" if a2l.protocol_layer.byte_order == "big" else "little"
        except A2lError:
            pass
        self._measurements = list({m.name: m for m in measurements}.values())
        self._by_address: dict[int, Measurement] = {m.address: m for m in self._measurements}
        self._lists: list[_List] = []
        self._ptr: list[int] | None = None  # [list, odt, entry]
        self._pending: bytes | None = None
        self._id_bytes = 1
        self._ts_bytes = 0
        self._configured = False
        self.stats = DaqLogStats()

    def ids(self) -> set[tuple[int, bool]]:
        """The (CAN ID, extended) pairs this decoder reads."""
        return {self.request, self.response}

    def feed(self, msg: can.Message) -> tuple[str, dict[str, float]] | None:
        """One logged frame; returns ``(mode, {measurement: physical})`` when it completes a sample."""
        if msg.is_error_frame or msg.is_remote_frame or not msg.data:
            return None
        key = (msg.arbitration_id, msg.is_extended_id)
        data = bytes(msg.data)
        if key == self.request:
            self._pending = data if data[0] in CMD else None
            return None
        if key != self.response:
            return None
        pid = data[0]
        if pid == 0xFF:
            return self._positive(data)
        if pid == 0xFE:
            if self._pending is not None and len(data) > 1:
                self.stats.negative_responses[f"0x{data[1]:02X}"] += 1
            self._pending = None
            return None
        if pid >= 0xFC:  # EV, SERV
            return None
        return self._daq(data)

    def problem(self) -> str | None:
        """Why DAQ packets of this log could not be decoded, or None."""
        if not self.stats.undecodable:
            return None
        return (f"{self.stats.undecodable} XCP DAQ packets came before any DAQ setup in the log (the recording "
                "began after the master configured its DAQ lists): their inputs are missing until the next "
                "setup; record from before the daemon connects")

    # -- responses

    def _u16(self, d: bytes, at: int) -> int:
        return int.from_bytes(d[at:at + 2], self.order)

    def _positive(self, resp: bytes) -> tuple[str, dict[str, float]] | None:
        cmd, self._pending = self._pending, None
        if cmd is None:
            return None
        name = CMD[cmd[0]]
        if name == "CONNECT" and len(resp) >= 3:
            self.order = "big" if resp[2] & 0x01 else "little"
        elif name == "GET_DAQ_PROCESSOR_INFO" and len(resp) >= 8:
            self._id_bytes = _ID_FIELD[(resp[7] >> 6) & 0x03]
        elif name == "GET_DAQ_RESOLUTION_INFO" and len(resp) >= 6:
            self._ts_bytes = _TS_SIZE.get(resp[5] & 0x07, 0)
        elif name == "FREE_DAQ":
            self._lists, self._ptr, self._configured = [], None, False
        elif name == "ALLOC_DAQ" and len(cmd) >= 4:
            self._lists = [_List() for _ in range(self._u16(cmd, 2))]
            self.stats.setups += 1
        elif name == "ALLOC_ODT" and len(cmd) >= 5 and (dl := self._list(cmd)) is not None:
            dl.odts = [[] for _ in range(cmd[4])]
            first = 0
            for d in self._lists:  # absolute ODT numbers: the lists in order
                d.first_pid = first
                first += len(d.odts)
        elif name == "ALLOC_ODT_ENTRY" and len(cmd) >= 6 and (dl := self._list(cmd)) is not None:
            if cmd[4] < len(dl.odts):
                dl.odts[cmd[4]] = [(0, 0)] * cmd[5]
        elif name == "SET_DAQ_PTR" and len(cmd) >= 6:
            self._ptr = [self._u16(cmd, 2), cmd[4], cmd[5]]
        elif name == "WRITE_DAQ" and len(cmd) >= 8 and self._ptr is not None:
            n, odt, entry = self._ptr
            if n < len(self._lists) and odt < len(self._lists[n].odts) and entry < len(self._lists[n].odts[odt]):
                self._lists[n].odts[odt][entry] = (int.from_bytes(cmd[4:8], self.order), cmd[2])
                self._configured = True
            self._ptr[2] += 1
        elif name == "SET_DAQ_LIST_MODE" and len(cmd) >= 6 and (dl := self._list(cmd)) is not None:
            dl.event, dl.timestamp = self._u16(cmd, 4), bool(cmd[1] & 0x10)
        elif name == "CLEAR_DAQ_LIST" and (dl := self._list(cmd)) is not None:
            dl.odts = [[(0, 0)] * len(o) for o in dl.odts]
        elif name == "SHORT_UPLOAD" and len(cmd) >= 8:
            m = self._by_address.get(int.from_bytes(cmd[4:8], self.order))
            if m is not None and cmd[1] == m.size and len(resp) >= 1 + m.size:
                try:
                    value = m.decode(resp[1:1 + m.size])
                except (ValueError, OverflowError):
                    return None
                self.stats.samples["poll"] += 1
                return "poll", {m.name: value}
        return None

    def _list(self, cmd: bytes) -> _List | None:
        n = self._u16(cmd, 2)
        return self._lists[n] if n < len(self._lists) else None

    # -- DAQ packets

    def _daq(self, d: bytes) -> tuple[str, dict[str, float]] | None:
        self.stats.daq_packets += 1
        located = self._locate(d)
        if located is None:
            self.stats.undecodable += 1
            return None
        dl, odt = located
        at = self._id_bytes + (self._ts_bytes if dl.timestamp and odt == 0 else 0)
        if odt == 0 or odt != dl.next_odt:
            dl.values = {}
        for address, size in dl.odts[odt]:
            if at + size > len(d):
                break
            for m in self._measurements:  # an entry may cover several adjacent measurements (pyxcp merges them)
                off = m.address - address
                if 0 <= off and off + m.size <= size:
                    try:
                        dl.values[m.name] = m.decode(d[at + off:at + off + m.size])
                    except (ValueError, OverflowError):
                        pass
            at += size
        dl.next_odt = odt + 1
        if dl.next_odt < len(dl.odts):
            return None
        values, dl.values, dl.next_odt = dl.values, {}, 0
        if not values:
            return None
        self.stats.samples["daq"] += 1
        return "daq", values

    def _locate(self, d: bytes) -> tuple[_List, int] | None:
        if not self._configured:
            return None
        if self._id_bytes == 1:  # absolute ODT number
            pid = d[0]
            for dl in self._lists:
                if dl.first_pid <= pid < dl.first_pid + len(dl.odts):
                    return dl, pid - dl.first_pid
            return None
        odt = d[0]
        n = d[1] if self._id_bytes == 2 else int.from_bytes(d[self._id_bytes - 2:self._id_bytes], self.order)
        if n < len(self._lists) and odt < len(self._lists[n].odts):
            return self._lists[n], odt
        return None


__all__ = ["DaqLogStats", "XcpLogDecoder"]
