"""pyxcp master (railcal.xcp.master) against the simulated ECU's XCP slave on python-can's virtual bus:
real frames, real threads. Frames are captured from a third bus on the channel."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest
from conftest import Capture, subprocess_env, wait_until

from railcal.sim.xcp_slave import RESOURCE_CALPAG, XcpSlave
from railcal.xcp.a2l import A2l
from railcal.xcp.busload import frame_bits
from railcal.xcp.errors import A2lValueError, XcpLockedError, XcpNegativeResponse, XcpNotConnectedError, XcpTimeoutError
from railcal.xcp.master import XcpMaster

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"
MASTER_ID, SLAVE_ID = 0x1E000101, 0x1E000102


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ECU_A2L, cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


@pytest.fixture
def slave(a2l, channel):
    with XcpSlave(a2l, "virtual", channel, fallback_timeout_s=0.5) as s:
        yield s


@pytest.fixture
def master(a2l, channel, slave):
    m = XcpMaster(a2l, "virtual", channel, timeout_s=0.1)
    m.connect()
    yield m
    m.close()


def xcp_frames(cap: Capture, start: int = 0) -> list:
    return [f for f in cap.messages[start:] if f.arbitration_id in (MASTER_ID, SLAVE_ID)]


def test_connect_identify_and_frames_fit_classic_can(a2l, channel, slave):
    with Capture(channel) as cap, XcpMaster(a2l, "virtual", channel, timeout_s=0.1) as m:
        assert m.connected and m.protection["calpag"] is False
        assert m.identify(0) == "railcal RC-ECU 1.0"
        assert m.identify(1) == "railcal-ecu"
        m.close()
        assert wait_until(lambda: slave.stats.commands["DISCONNECT"] == 1, 5)
    frames = xcp_frames(cap)
    assert frames and all(f.is_extended_id and len(f.data) <= 8 for f in frames)
    assert slave.stats.commands["CONNECT"] == 1 and slave.stats.commands["GET_ID"] == 2


def test_write_value_and_map_cell_read_back_and_count_frames(a2l, channel, slave, master):
    with Capture(channel) as cap:
        got = master.write_characteristic("InjCorr_Theta", 1.1)
        assert got == pytest.approx(1.1, abs=0.5 / 32768)
        assert slave.read_theta() == got
        assert wait_until(lambda: len(xcp_frames(cap)) >= 6, 5)
        n_value = len(xcp_frames(cap))
        before = len(cap.messages)
        cell = 2 * 4 + 3  # speed 3000 rpm, fuel 40 mg
        got = master.write_characteristic("InjCorr_ThetaMap", 0.9, cell=cell)
        assert slave.read_theta(cell) == got == pytest.approx(0.9, abs=0.5 / 32768)
        assert slave.read_theta(cell - 1) == 1.0
        assert wait_until(lambda: len(xcp_frames(cap, before)) >= 6, 5)
        cell_frames = xcp_frames(cap, before)
    assert n_value == 6 and len(cell_frames) == 6  # SET_MTA, DOWNLOAD, SHORT_UPLOAD, each answered
    # the commands in order, each answered positively (a listener on python-can's virtual bus may
    # see an answer before the command it answers: the sender puts its frame into the slave's queue
    # before the listener's, and the slave can answer in between)
    assert [f.data[0] for f in cell_frames if f.arbitration_id == MASTER_ID] == [0xF6, 0xF0, 0xF4]
    assert [f.data[0] for f in cell_frames if f.arbitration_id == SLAVE_ID] == [0xFF, 0xFF, 0xFF]
    assert all(len(f.data) <= 8 for f in cell_frames)
    assert master.stats.writes == 2 and master.stats.readbacks == 2 and master.stats.readback_mismatches == 0
    values = master.read_characteristic("InjCorr_ThetaMap")
    assert values[cell] == pytest.approx(0.9, abs=1e-4) and values.count(1.0) == 15
    speed, fuel = master.read_axes("InjCorr_ThetaMap")
    assert list(speed) == [1000, 2000, 3000, 4000] and list(fuel) == pytest.approx([10, 20, 30, 40])


def test_whole_map_write_uses_six_byte_downloads(a2l, channel, slave, master):
    cells = [1.0 + 0.01 * k for k in range(16)]
    with Capture(channel) as cap:
        back = master.write_characteristic("InjCorr_ThetaMap", cells)
        assert wait_until(lambda: slave.stats.commands["DOWNLOAD"] == 6, 5)
    assert back == pytest.approx(cells, abs=1e-4)
    assert [slave.read_theta(k) for k in range(16)] == pytest.approx(cells, abs=1e-4)
    downloads = [f for f in xcp_frames(cap) if f.arbitration_id == MASTER_ID and f.data[0] == 0xF0]
    assert [f.data[1] for f in downloads] == [6, 6, 6, 6, 6, 2]  # 32 bytes


def test_out_of_range_and_read_only_refused_before_sending(a2l, channel, slave, master):
    with Capture(channel) as cap:
        for bad in (0.3, 1.7, float("nan")):
            with pytest.raises(A2lValueError) as e:
                master.write_characteristic("InjCorr_Theta", bad)
            assert "InjCorr_Theta" in str(e.value) and "railcal-ecu.a2l" in str(e.value)
        with pytest.raises(A2lValueError) as e:
            master.write_characteristic("InjCorr_Theta_Neutral", 1.0)
        assert "READ_ONLY" in str(e.value)
        master.read_measurement("Eng_Speed")  # a marker: the first XCP frame after the refusals
        assert wait_until(lambda: len(xcp_frames(cap)) >= 2, 5)
    assert xcp_frames(cap)[0].data[0] == 0xF4
    assert slave.stats.commands["DOWNLOAD"] == 0


def test_write_protected_and_unmapped_addresses_give_named_errors(a2l, channel, slave, master):
    with pytest.raises(XcpNegativeResponse) as e:
        master.download(0x18000, b"\x00\x80")  # CONST segment
    assert e.value.code == "ERR_WRITE_PROTECTED" and e.value.command == "DOWNLOAD"
    with pytest.raises(XcpNegativeResponse) as e:
        master.upload(0x00030000, 2)
    assert e.value.code == "ERR_ACCESS_DENIED"
    master.set_cal_page(1, ecu=False, xcp_access=True)  # XCP access to the reference (FLASH) page
    with pytest.raises(XcpNegativeResponse) as e:
        master.write_characteristic("InjCorr_Theta", 1.2)
    assert e.value.code == "ERR_WRITE_PROTECTED"
    assert master.stats.errors["ERR_WRITE_PROTECTED"] == 2 and master.connected


def test_page_switch_to_reference_gives_reference_values(a2l, channel, slave, master):
    master.write_characteristic("InjCorr_Theta", 1.25)
    master.set_cal_page(1)
    assert master.get_cal_page(ecu=True) == 1 and master.get_cal_page(ecu=False) == 1
    assert master.read_characteristic("InjCorr_Theta") == 1.0
    assert slave.read_theta() == 1.0
    master.set_cal_page(0)
    assert master.read_characteristic("InjCorr_Theta") == 1.25 and slave.read_theta() == 1.25


def test_motorola_characteristic_round_trip(a2l, channel, slave, master):
    back = master.write_characteristic("InjCorr_ThetaBE", 1.375)
    assert back == 1.375
    assert slave.memory.read(0x10004, 4, 0) == bytes.fromhex("3fb00000")  # big-endian float
    assert slave.read_characteristic("InjCorr_ThetaBE") == 1.375


def test_polled_measurements_decode_each_byte_order(a2l, channel, slave, master):
    slave.publish({"Exh_Pressure": 180.25, "Intake_Temp": -12.5, "Intake_O2": 0.2095, "Lambda_State": 2}, "Cycle")
    got = master.read_measurements(["Exh_Pressure", "Intake_Temp", "Intake_O2", "Lambda_State"])
    assert got["Exh_Pressure"] == pytest.approx(180.25) and got["Intake_Temp"] == pytest.approx(-12.5)
    assert got["Intake_O2"] == pytest.approx(0.2095, rel=1e-6) and got["Lambda_State"] == 2


def test_muted_slave_times_out_falls_back_and_reconnect_works(a2l, channel, slave, master):
    master.write_characteristic("InjCorr_Theta", 1.2)
    slave.mute(1.0)
    with pytest.raises(XcpTimeoutError) as e:
        master.write_characteristic("InjCorr_Theta", 1.1)
    assert e.value.code == "ERR_TIMEOUT" and not master.connected
    with pytest.raises(XcpNotConnectedError):
        master.read_measurement("Eng_Speed")
    assert wait_until(lambda: slave.read_theta() == 1.0, 5)  # silence > 0.5 s: reference page
    assert slave.stats.fallbacks == 1 and slave.stats.dropped_muted >= 1
    assert wait_until(lambda: not slave.muted, 5)
    master.reconnect()
    assert master.connected and master.stats.connects == 2
    assert master.write_characteristic("InjCorr_Theta", 1.15) == pytest.approx(1.15, abs=1e-4)
    assert slave.read_theta() == pytest.approx(1.15, abs=1e-4)  # working page again
    assert master.stats.errors["ERR_TIMEOUT"] == 1


def test_no_slave_connect_times_out(a2l, channel):
    m = XcpMaster(a2l, "virtual", channel, timeout_s=0.05, connect_retries=0)
    with pytest.raises(XcpTimeoutError) as e:
        m.connect()
    assert e.value.code == "ERR_TIMEOUT" and not m.connected
    m.close()


def test_locked_calibration_is_reported_and_unlocks_with_a_key(a2l, channel):
    key = lambda seed: bytes(b ^ 0x3C for b in seed)  # noqa: E731
    with XcpSlave(a2l, "virtual", channel, locked=RESOURCE_CALPAG, key_function=key) as s:
        with XcpMaster(a2l, "virtual", channel, timeout_s=1.0) as m:  # answers expected: no tight timeout
            assert m.protection["calpag"]
            with pytest.raises(XcpLockedError) as e:
                m.write_characteristic("InjCorr_Theta", 1.1)
            assert e.value.code == "ERR_ACCESS_LOCKED" and "seed & key" in str(e.value)
            assert s.stats.commands["DOWNLOAD"] == 0
        with XcpMaster(a2l, "virtual", channel, timeout_s=1.0, seed_key=lambda resource, seed: key(seed)) as m:
            assert m.write_characteristic("InjCorr_Theta", 1.1) == pytest.approx(1.1, abs=1e-4)
            assert not m.protection["calpag"] and s.stats.commands["UNLOCK"] == 1


def test_daq_delivers_measurements_on_the_cycle_event(a2l, channel, slave):
    samples, lock = [], threading.Lock()

    def on_daq(event, values, t):
        with lock:
            samples.append((event, values))

    names = ["Eng_CycleCounter", "Eng_Speed", "Eng_FuelDesired", "Intake_Pressure", "Intake_Temp", "Exh_Pressure",
             "Exh_Temp", "Intake_O2", "Lambda", "InjCorr_ThetaApplied", "InjCorr_ThetaCycle"]
    with Capture(channel) as cap, XcpMaster(a2l, "virtual", channel, timeout_s=0.2, daq={"Cycle": names},
                                             on_daq=on_daq) as m:
        assert slave.stats.commands["START_STOP_SYNCH"] == 1
        for k in range(5):
            slave.publish({"Eng_CycleCounter": k, "Eng_Speed": 1200 + k, "Eng_FuelDesired": 20.0,
                           "Intake_Pressure": 101.3, "Intake_Temp": 35.0, "Exh_Pressure": 120.0 + k,
                           "Exh_Temp": 450.0, "Intake_O2": 0.2, "Lambda": 2.2, "InjCorr_ThetaApplied": 1.0,
                           "InjCorr_ThetaCycle": k}, "Cycle")
            slave.publish({"Rail_Pressure": 150.0}, "10ms")  # no DAQ list on that event
        assert wait_until(lambda: len(samples) == 5, 5)
        assert m.stats.daq_samples == 5
    assert [s[0] for s in samples] == ["Cycle"] * 5
    for k, (_, v) in enumerate(samples):
        assert v["Eng_CycleCounter"] == k and v["Eng_Speed"] == 1200 + k
        assert v["Exh_Pressure"] == pytest.approx(120.0 + k) and v["Intake_O2"] == pytest.approx(0.2, rel=1e-6)
        assert v["Intake_Temp"] == pytest.approx(35.0) and v["InjCorr_ThetaCycle"] == k
    daq = [f for f in cap.messages if f.arbitration_id == SLAVE_ID and f.data[0] < 0xFC]
    assert len(daq) == slave.stats.daq_frames and len(daq) % 5 == 0 and len(daq) // 5 >= 4  # ODTs per cycle
    assert all(len(f.data) <= 8 for f in daq)


def test_daq_on_an_event_the_measurement_does_not_allow_is_refused(a2l, channel):
    with pytest.raises(A2lValueError) as e:
        XcpMaster(a2l, "virtual", channel, daq={"10ms": ["Eng_Speed"]}, on_daq=lambda *a: None)
    assert "Eng_Speed" in str(e.value) and "10ms" in str(e.value)


@pytest.mark.parametrize("readback,frames_per_write", [("short_upload", 6), ("upload", 8)])
def test_xcp_load_at_6000_rpm(a2l, channel, slave, readback, frames_per_write):
    """Frames and bits of one theta write + read-back (VALUE and one MAP cell), on the IDs used."""
    results = {}
    with XcpMaster(a2l, "virtual", channel, timeout_s=0.1, readback=readback) as master:
        for name, cell in (("InjCorr_Theta", None), ("InjCorr_ThetaMap", 5)):
            with Capture(channel) as cap:
                master.write_characteristic(name, 1.05, cell=cell)
                assert wait_until(lambda: len(xcp_frames(cap)) >= frames_per_write, 5)
            frames = xcp_frames(cap)
            results[name] = (len(frames), sum(frame_bits(f.arbitration_id, f.is_extended_id, bytes(f.data))
                                              for f in frames))
    writes_per_s = 6000 / 60 / 2  # one write per four-stroke engine cycle
    for name, (n, bits) in results.items():
        assert n == frames_per_write
        share = bits * writes_per_s / 500_000
        assert 6 * 67 <= bits <= 6 * 160 and share < 0.1
        print(f"{readback} {name}: {n} frames, {bits} bits per write+read-back; "
              f"at 6000 rpm {n * writes_per_s:.0f} frames/s, "
              f"{bits * writes_per_s / 1000:.1f} kbit/s = {100 * share:.2f} % of 500 kbit/s")


SCRIPT = r"""
import sys
sys.argv = ["railcal", "run", "--config", "bench.toml", "-c", "x", "--log-level", "debug"]
from railcal.xcp.a2l import A2l
from railcal.xcp.master import XcpMaster
from railcal.xcp.errors import XcpError
from railcal.sim.xcp_slave import XcpSlave
import pyxcp.config
hooks = (sys.excepthook, sys.displayhook)
a = A2l({a2l!r}, cache_dir={cache!r})
with XcpSlave(a, "virtual", "argv-test") as s:
    with XcpMaster(a, "virtual", "argv-test", timeout_s=0.1, daq={{"Cycle": ["Eng_Speed"]}}, on_daq=print) as m:
        m.write_characteristic("InjCorr_Theta", 1.1)
m = XcpMaster(a, "virtual", "argv-test", timeout_s=0.05, connect_retries=0)
try:
    m.connect()
except XcpError as e:
    print("ERROR", e.code, e.command)
assert (sys.excepthook, sys.displayhook) == hooks, "interpreter hooks changed"
assert sys.argv[1:] == ["run", "--config", "bench.toml", "-c", "x", "--log-level", "debug"], sys.argv
assert pyxcp.config.application is None, "pyxcp's global application was created (argv parsed)"
print("ARGV OK")
"""


def test_pyxcp_neither_eats_argv_nor_prints_tables_or_tracebacks(tmp_path):
    code = SCRIPT.format(a2l=str(ECU_A2L), cache=str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=subprocess_env(), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "ERROR ERR_TIMEOUT CONNECT" in out.stdout and "ARGV OK" in out.stdout
    text = out.stdout + out.stderr
    assert "Traceback" not in text and "Diagnostics" not in text
    assert not any(ch in text for ch in "┏┃━╭│"), text  # no rich tables or panels


def test_concurrent_writes_and_polls_keep_their_addresses(a2l, channel, slave, master):
    """Writes (SET_MTA + DOWNLOAD) from one thread, SHORT_UPLOADs from another: no write lands elsewhere."""
    stop = threading.Event()
    errors = []

    def poll():
        while not stop.is_set():
            try:
                master.read_measurement("Eng_Speed")
            except Exception as e:  # pragma: no cover - reported below
                errors.append(e)
                return

    t = threading.Thread(target=poll)
    t.start()
    try:
        for k in range(40):
            cell = k % 16
            master.write_characteristic("InjCorr_ThetaMap", 1.0 + 0.01 * cell, cell=cell)
    finally:
        stop.set()
        t.join(5)
    assert not errors and master.stats.readback_mismatches == 0
    assert [slave.read_theta(k) for k in range(16)] == pytest.approx([1.0 + 0.01 * k for k in range(16)], abs=1e-4)
    assert slave.read_theta() == 1.0  # the VALUE next to the map was never hit
