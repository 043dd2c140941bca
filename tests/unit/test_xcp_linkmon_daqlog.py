"""railcal.xcp.linkmon (the link judged from the bus) and railcal.xcp.daqlog (DAQ out of a log) on
hand-built XCP-on-CAN frames: the cases a live slave does not produce (relative ODT numbers with a
DAQ byte, timestamps, negative responses by name)."""

from __future__ import annotations

import struct
from pathlib import Path

import can
import pytest

from railcal.codec.status import Fault, Freeze
from railcal.xcp.a2l import A2l
from railcal.xcp.daqlog import XcpLogDecoder
from railcal.xcp.linkmon import XcpLinkMonitor

ROOT = Path(__file__).resolve().parents[2]
M, S = (0x1E000101, True), (0x1E000102, True)


def cro(*data: int) -> can.Message:
    return can.Message(arbitration_id=M[0], is_extended_id=True, data=bytes(data))


def dto(*data: int) -> can.Message:
    return can.Message(arbitration_id=S[0], is_extended_id=True, data=bytes(data))


def test_link_states():
    mon = XcpLinkMonitor(M, S)
    assert mon.state() == "silent"
    for _ in range(3):  # SHORT_UPLOAD answered
        mon.feed(cro(0xF4, 2, 0, 0, 0, 0, 1, 0))
        mon.feed(dto(0xFF, 0, 0x80))
    assert mon.state(0, 0) == "connected"
    mon.feed(cro(0xF0, 2, 1, 2))  # DOWNLOAD refused
    mon.feed(dto(0xFE, 0x23))
    rep = mon.report(0, 0)
    assert rep["link"] == "connected" and rep["errors_by_code"] == {"ERR_WRITE_PROTECTED": 1} and rep["errors"] == 1
    assert mon.state(int(Freeze.XCP), int(Fault.XCP_ERROR)) == "reconnecting"  # the daemon says so

    silent = XcpLinkMonitor(M, S)
    for _ in range(4):  # CONNECT, CONNECT ... never answered
        silent.feed(cro(0xFF, 0))
    rep = silent.report()
    assert rep["link"] == "reconnecting" and rep["connects"] == 4 and rep["unanswered"] == 3
    none = XcpLinkMonitor(M, S)
    none.feed(cro(0xF4, 2, 0, 0, 0, 0, 1, 0))
    none.feed(cro(0xF4, 2, 0, 0, 0, 0, 1, 0))
    assert none.state() == "no_response"
    back = XcpLinkMonitor(M, S)  # a reconnect that worked within the window
    back.feed(cro(0xFF, 0))
    back.feed(dto(0xFF, 0x15, 0xC0, 8, 8, 0, 1, 1))
    back.feed(dto(0x00, 1, 2, 3))  # a DAQ packet: not an answer
    assert back.state(0, 0) == "connected" and back.counts.daq_packets == 1


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ROOT / "dbc" / "railcal-ecu.a2l", cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


def _setup(dec: XcpLogDecoder, key_byte: int, ts_mode: int, mode: int, entries: list[list[tuple[int, int]]]):
    """A master's dynamic DAQ setup of one list, each command answered positively."""
    def cmd(*d):
        dec.feed(cro(*d))
        dec.feed(dto(0xFF))

    dec.feed(cro(0xFF, 0))
    dec.feed(dto(0xFF, 0x15, 0xC0, 8, 8, 0, 1, 1))  # CONNECT: Intel byte order
    dec.feed(cro(0xDA))
    dec.feed(dto(0xFF, 0x03, 8, 0, 3, 0, 0, key_byte))  # GET_DAQ_PROCESSOR_INFO
    dec.feed(cro(0xD9))
    dec.feed(dto(0xFF, 1, 6, 1, 0, ts_mode, 1, 0))  # GET_DAQ_RESOLUTION_INFO
    cmd(0xD6)  # FREE_DAQ
    cmd(0xD5, 0, 1, 0)  # ALLOC_DAQ 1
    cmd(0xD4, 0, 0, 0, len(entries))  # ALLOC_ODT list 0
    for k, odt in enumerate(entries):
        cmd(0xD3, 0, 0, 0, k, len(odt))
    for k, odt in enumerate(entries):
        cmd(0xE2, 0, 0, 0, k, 0)  # SET_DAQ_PTR
        for address, size in odt:
            cmd(0xE1, 0xFF, size, 0, *struct.pack("<I", address))
    cmd(0xE0, mode, 0, 0, 0, 0, 1, 0)  # SET_DAQ_LIST_MODE list 0, event 0


def test_daq_absolute_pid_two_odts_and_merged_entries(a2l):
    speed, counter, lam = (a2l.measurement(n) for n in ("Eng_Speed", "Eng_CycleCounter", "Lambda"))
    dec = XcpLogDecoder(a2l, [speed, counter, lam])
    assert dec.feed(dto(0x00, 1, 2, 3)) is None and dec.problem() is not None  # before any setup
    _setup(dec, 0x00, 0, 0x00, [[(counter.address, 6)], [(lam.address, 2)]])  # counter + speed in one entry
    assert dec.feed(dto(0x00, *counter.encode(7), *speed.encode(1500.0))) is None  # ODT 0 of 2
    mode, values = dec.feed(dto(0x01, *lam.encode(2.2)))
    assert mode == "daq" and values == {"Eng_CycleCounter": 7.0, "Eng_Speed": 1500.0, "Lambda": pytest.approx(2.2)}
    assert dec.stats.setups == 1 and dec.stats.samples["daq"] == 1 and dec.stats.undecodable == 1


def test_daq_relative_odt_with_daq_byte_and_timestamp(a2l):
    speed = a2l.measurement("Eng_Speed")
    dec = XcpLogDecoder(a2l, [speed])
    _setup(dec, 0x40, 0x08 | 0x02, 0x10, [[(speed.address, 2)]])  # ODT + DAQ byte, 2-byte timestamps on
    mode, values = dec.feed(dto(0x00, 0x00, 0x34, 0x12, *speed.encode(2400.0)))
    assert mode == "daq" and values == {"Eng_Speed": 2400.0}


def test_poll_and_negative_responses(a2l):
    exh = a2l.measurement("Exh_Pressure")  # big-endian in this ECU
    dec = XcpLogDecoder(a2l, [exh])
    dec.feed(cro(0xF4, exh.size, 0, 0, *struct.pack("<I", exh.address)))
    assert dec.feed(dto(0xFF, *exh.encode(181.5))) == ("poll", {"Exh_Pressure": pytest.approx(181.5, abs=0.01)})
    dec.feed(cro(0xF4, exh.size, 0, 0, *struct.pack("<I", exh.address)))
    assert dec.feed(dto(0xFE, 0x22)) is None and dec.stats.negative_responses == {"0x22": 1}
