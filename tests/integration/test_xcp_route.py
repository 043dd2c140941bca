"""The XCP theta route and the XCP input source against the real XCP slave on python-can's virtual bus.

XcpRoute: theta each cycle into a VALUE and into the map cell of the operating point, read-back
mismatch (a characteristic whose address the ECU itself overwrites), a write-protected
characteristic (named error), a slave muted 2 s (freeze, reconnect, writes resume), the stop actions
(neutral value, reference page), seed & key (Python function, a compiled library in-process and
through pyxcp's loader), bus listeners decoding theta from the frames. XcpSource: polling and DAQ
into a real InputChain built from dbc/railcal-bench.toml. Figures: wall time per write + read-back.
"""

from __future__ import annotations

import inspect
import logging
import math
import shutil
import statistics
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import ECU_SPEED, Capture, daemon_config, running_daemon, wait_until
from pydantic import model_validator

from railcal.codec.status import Fault, Freeze
from railcal.config import CellsSection, DaemonConfig, InputSpec, OutputSection, load_config
from railcal.daemon.chain import InputChain
from railcal.errors import ConfigError
from railcal.numerics.cells import cell_index
from railcal.numerics.constants import AFR_ST, LAMBDA_S
from railcal.sim.ecu import THETA_FALLBACK_TIMEOUT, THETA_RAILCAL, EcuSimulator
from railcal.sim.xcp_slave import RESOURCE_CALPAG, XcpSlave, default_reference
from railcal.xcp.a2l import A2l
from railcal.xcp.route import XcpRoute, XcpSession, open_xcp
from railcal.xcp.settings import SeedKeySection, XcpInputSpec, XcpSection, input_source
from railcal.xcp.source import XcpSource, xcp_inputs

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"
MASTER_ID, SLAVE_ID = 0x1E000101, 0x1E000102
MAP_CELLS = CellsSection(speed_edges_rpm=[1500, 2500, 3500], fuel_edges_mg=[15, 25, 35])
KEY = 0x3C

EXTRA = """
    /begin CHARACTERISTIC Test_ThetaRam "theta at an address the ECU overwrites (InjCorr_ThetaApplied)"
      VALUE 0x00020018 RL_UWORD 0 CM_Theta 0.5 1.5
    /end CHARACTERISTIC
    /begin CHARACTERISTIC Test_ThetaConst "theta in the CONST segment, not marked READ_ONLY"
      VALUE 0x00018002 RL_UWORD 0 CM_Theta 0.5 1.5
    /end CHARACTERISTIC
    /begin RECORD_LAYOUT RL_UBYTE
      FNC_VALUES 1 UBYTE COLUMN_DIR DIRECT
    /end RECORD_LAYOUT
    /begin CHARACTERISTIC Test_CycleRef "low byte of the cycle counter the last theta answers (test bench)"
      VALUE 0x00010002 RL_UBYTE 0 CM_Ident 0 255
    /end CHARACTERISTIC
"""


if issubclass(InputSpec, XcpInputSpec):
    XcpMappedInputSpec = InputSpec
else:
    class XcpMappedInputSpec(XcpInputSpec, InputSpec):
        """railcal.config.InputSpec as the integration makes it: XcpInputSpec's keys, input_source's rule."""

        @model_validator(mode="after")
        def _source(self) -> XcpMappedInputSpec:
            input_source(self)
            return self


class Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def named(self, event: str) -> list[logging.LogRecord]:
        return [r for r in self.records if r.getMessage() == event]


@pytest.fixture
def xcp_log():
    h = Records()
    lg = logging.getLogger("railcal.xcp")
    level = lg.level
    lg.addHandler(h)
    lg.setLevel(logging.DEBUG)
    yield h
    lg.removeHandler(h)
    lg.setLevel(level)
    assert all(r.exc_info is None for r in h.records), "a traceback was logged"


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ECU_A2L, cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


@pytest.fixture(scope="module")
def test_a2l(tmp_path_factory):
    """The shipped A2L plus two characteristics no real ECU should have (a read-back and a refusal)."""
    d = tmp_path_factory.mktemp("variant")
    group = '    /begin GROUP InjectorCorrection'
    text = ECU_A2L.read_text().replace(group, EXTRA + group)
    (d / "test-ecu.a2l").write_text(text)
    with A2l(d / "test-ecu.a2l", cache_dir=d / "cache") as a:
        yield a


@pytest.fixture
def slave(a2l, channel):
    with XcpSlave(a2l, "virtual", channel, fallback_timeout_s=0.5) as s:
        yield s


def section(characteristic: str = "InjCorr_Theta", **kw) -> XcpSection:
    base = {"a2l": str(ECU_A2L), "characteristic": characteristic, "timeout_ms": 100,
            "reconnect_backoff_s": (0.1, 0.5)}
    base.update(kw)
    return XcpSection(**base)


@contextmanager
def xcp_route(a2l, channel, characteristic="InjCorr_Theta", cells=None, bounds=(0.8, 1.25), seed_key=None, **kw):
    sec = section(characteristic, **kw)
    session = XcpSession(a2l, sec, "virtual", channel, seed_key=seed_key)
    route = XcpRoute(a2l, sec, bounds, cells, session)
    session.start()
    try:
        yield route
    finally:
        route.close()


def no_frames(frame: can.Message) -> bool:
    raise AssertionError(f"the XCP route sent a frame through the daemon's bus: {frame}")


def connected(route) -> bool:
    return wait_until(lambda: route.link == "connected", 10)


# --------------------------------------------------------------------------- writes

def test_value_written_each_cycle_and_the_ecu_applies_it(a2l, channel, slave, xcp_log):
    c = a2l.characteristic("InjCorr_Theta")
    with xcp_route(a2l, channel) as route:
        assert connected(route)
        assert (route.kind, route.target, route.sent_ids()) == ("xcp", "xcp:InjCorr_Theta", set())
        for k in range(30):
            theta = 0.95 + 0.01 * k
            assert route.deliver(theta, 0, True, k, no_frames)
            assert wait_until(lambda theta=theta: slave.read_theta() == c.quantize(theta), 5), (k, slave.read_theta())
        assert wait_until(lambda: route.writes == 30, 5)
        assert route.readback_mismatches == 0 and not route.errors and route.refused == 0
        assert route.last_readback[0] == c.quantize(0.95 + 0.29)
        assert route.freeze_bits() == 0 and route.fault_bits() == 0
        assert slave.stats.commands["DOWNLOAD"] == 30 and slave.stats.commands["SHORT_UPLOAD"] == 30
        # a theta outside the bounds (or NaN) never reaches the ECU: the neutral value does
        for bad in (1.4, math.nan):
            route.deliver(bad, 0, True, None, no_frames)
            assert wait_until(lambda: slave.read_theta() == 1.0, 5)
            route.deliver(1.1, 0, True, None, no_frames)
            assert wait_until(lambda: slave.read_theta() == c.quantize(1.1), 5)
        assert route.refused == 2
        counters = route.counters()
    assert counters["xcp_writes"] == 34 and counters["xcp_readback_mismatches"] == 0 and counters["xcp_errors"] == 0
    assert counters["xcp_link"] == "connected"
    assert route.link == "closed" and not route.deliver(1.0, 0, True, None, no_frames)
    assert [r.getMessage() for r in xcp_log.records if r.levelno >= logging.WARNING] == []


def test_cycle_reference_written_after_theta_for_a_lockstep_ecu(test_a2l, channel):
    c, ref = test_a2l.characteristic("InjCorr_Theta"), test_a2l.characteristic("Test_CycleRef")
    with XcpSlave(test_a2l, "virtual", channel) as slave, \
            xcp_route(test_a2l, channel, cycle_ref_characteristic="Test_CycleRef") as route:
        assert connected(route)
        for k in (1, 2, 255, 256, 300):
            route.deliver(1.0 + 0.001 * (k % 100), 0, True, k, no_frames)
            assert wait_until(lambda k=k: slave.read_characteristic("Test_CycleRef") == k % 256, 5)
            assert slave.read_theta() == c.quantize(1.0 + 0.001 * (k % 100))  # theta landed first
        route.deliver(1.05, 0, True, None, no_frames)  # no cycle reference (a periodic repeat): theta only
        assert wait_until(lambda: slave.read_theta() == c.quantize(1.05), 5)
        assert slave.read_characteristic("Test_CycleRef") == 300 % 256 and route.writes == 6
        assert slave.stats.commands["DOWNLOAD"] == 11 and ref.encoding.size == 1
    with pytest.raises(ConfigError, match="must be a writable integer VALUE"):
        XcpRoute(test_a2l, section(cycle_ref_characteristic="InjCorr_ThetaBE"), (0.8, 1.25))


def test_map_cell_follows_the_operating_point(a2l, channel, slave):
    c = a2l.characteristic("InjCorr_ThetaMap")
    points = [(1000, 10), (1200, 22), (2600, 31), (3900, 39), (3100, 18), (1490, 14.9), (1500, 15)]
    written = {}
    with xcp_route(a2l, channel, "InjCorr_ThetaMap", cells=MAP_CELLS) as route:
        assert connected(route)
        for k, (rpm, mg) in enumerate(points):
            cell = cell_index(MAP_CELLS.speed_edges_rpm, MAP_CELLS.fuel_edges_mg, rpm, mg)
            assert cell == slave.theta_map_cell(rpm, mg)  # railcal's cell is the ECU's nearest breakpoint
            theta = 0.9 + 0.02 * k
            route.deliver(theta, cell, True, k, no_frames)
            written[cell] = c.quantize(theta)
            assert wait_until(lambda cell=cell: slave.read_theta(cell) == written[cell], 5)
        assert [slave.read_theta(k) for k in range(16)] == [written.get(k, 1.0) for k in range(16)]
        assert route.freeze_bits() == 0 and route.last_readback_cell == cell_index(MAP_CELLS.speed_edges_rpm,
                                                                                  MAP_CELLS.fuel_edges_mg, 1500, 15)
        assert slave.read_theta() == 1.0  # the VALUE next to the map untouched


def test_map_axes_in_ecu_memory_must_give_the_cells(a2l, channel, slave, xcp_log):
    with pytest.raises(ConfigError) as e:
        XcpRoute(a2l, section("InjCorr_ThetaMap"), (0.8, 1.25), CellsSection(speed_edges_rpm=[2500]))
    assert "3 speed_edges_rpm" in str(e.value) and "3 fuel_edges_mg" in str(e.value)
    wrong = CellsSection(speed_edges_rpm=[1000, 2000, 3000], fuel_edges_mg=[15, 25, 35])
    with xcp_route(a2l, channel, "InjCorr_ThetaMap", cells=wrong) as route:
        assert wait_until(lambda: route.link == "axis_mismatch", 10)
        route.deliver(1.1, 5, True, None, no_frames)
        assert route.freeze_bits() & Freeze.XCP and route.fault_bits() & Fault.XCP_ERROR
        time.sleep(0.3)
        assert route.writes == 0 and slave.stats.commands["DOWNLOAD"] == 0
        assert route.errors["AXIS_MISMATCH"] >= 1
    (rec,) = xcp_log.named("xcp map axes do not give [cells]; not writing")
    assert "[1500, 2500, 3500]" in rec.detail and "[1000, 2000, 3000]" in rec.detail


def test_readback_mismatch_freezes_with_its_fault(test_a2l, channel, xcp_log):
    """Test_ThetaRam lies on RAM the ECU writes itself: the value read back is the ECU's, not railcal's."""
    stop = threading.Event()
    with XcpSlave(test_a2l, "virtual", channel) as slave:
        def ecu_task():
            while not stop.is_set():
                slave.publish({"InjCorr_ThetaApplied": 0.9}, "10ms")
                time.sleep(0)

        ecu = threading.Thread(target=ecu_task, daemon=True)
        with xcp_route(test_a2l, channel, "Test_ThetaRam", readback_clear_writes=3) as route:
            assert connected(route)
            ecu.start()
            try:
                assert wait_until(lambda: route.deliver(1.1, 0, True, None, no_frames) is not None
                                  and route.readback_mismatches >= 1, 20, poll=0.01)
            finally:
                stop.set()
                ecu.join(5)
            assert route.freeze_bits() & Freeze.READBACK
            assert route.fault_bits() & Fault.XCP_READBACK_MISMATCH
            assert route.errors["READBACK_MISMATCH"] == route.readback_mismatches
            assert route.link == "connected"  # the link is fine; the value is not
            mismatches = route.readback_mismatches
            good = route.writes
            for _ in range(3):  # the ECU task stopped: three writes read back right clear it
                route.deliver(1.1, 0, True, None, no_frames)
                assert wait_until(lambda good=good: route.writes > good, 5)
                good = route.writes
            assert route.freeze_bits() == 0 and route.fault_bits() == 0
            assert route.readback_mismatches == mismatches
    (rec,) = xcp_log.named("xcp read-back mismatch; learning frozen")
    assert rec.characteristic == "Test_ThetaRam" and rec.wrote == "cd8c" and rec.read == "3373"  # 1.1, 0.9
    assert len(xcp_log.named("xcp read-back matches again")) == 1


def test_write_protected_characteristic_gives_the_named_error(test_a2l, channel, xcp_log):
    with XcpSlave(test_a2l, "virtual", channel) as slave, \
            xcp_route(test_a2l, channel, "Test_ThetaConst", reconnect_backoff_s=(0.05, 0.2)) as route:
        assert connected(route)
        assert wait_until(lambda: route.deliver(1.1, 0, True, None, no_frames) is False
                          and route.write_refusals >= 3, 10)
        assert route.link == "write_refused" and route.session.state == "connected"
        assert route.errors["ERR_WRITE_PROTECTED"] == route.write_refusals
        assert route.freeze_bits() & Freeze.XCP and route.fault_bits() & Fault.XCP_ERROR
        assert route.writes == 0 and slave.stats.errors["ERR_WRITE_PROTECTED"] == route.write_refusals
    (rec,) = xcp_log.named("xcp write refused by the ECU; learning frozen")  # once, not per retry
    assert rec.code == "ERR_WRITE_PROTECTED" and rec.command == "DOWNLOAD"


# --------------------------------------------------------------------------- link faults

def test_slave_muted_two_seconds_freezes_reconnects_and_writes_resume(a2l, channel, slave, xcp_log, capfd):
    c = a2l.characteristic("InjCorr_Theta")
    applied: list[float] = []
    theta = [1.1]
    stop = threading.Event()
    with xcp_route(a2l, channel) as route:
        def cycles():  # the daemon's cycle thread at 3000 rpm: one theta per 40 ms, and the ECU's injection
            while not stop.is_set():
                route.deliver(theta[0], 0, True, None, no_frames)
                applied.append(slave.read_theta())
                time.sleep(0.04)

        assert connected(route)
        t = threading.Thread(target=cycles, daemon=True)
        t.start()
        try:
            assert wait_until(lambda: slave.read_theta() == c.quantize(1.1), 5)
            slave.mute(2.0)
            assert wait_until(lambda: route.link == "reconnecting", 5)
            assert route.freeze_bits() & Freeze.XCP and route.fault_bits() & Fault.XCP_ERROR
            assert wait_until(lambda: slave.read_theta() == 1.0, 5)  # the ECU on its reference page
            assert wait_until(lambda: route.link == "connected", 15)
            assert route.reconnects == 1 and route.freeze_bits() == 0 and route.fault_bits() == 0
            theta[0] = 1.15
            assert wait_until(lambda: slave.read_theta() == c.quantize(1.15), 5)
        finally:
            stop.set()
            t.join(5)
        assert route.errors["ERR_TIMEOUT"] >= 1
    assert set(applied) <= {c.quantize(1.1), 1.0, c.quantize(1.15)} and 1.0 in applied  # a defined value throughout
    assert len(xcp_log.named("xcp link down")) == 1 and xcp_log.named("xcp link down")[0].code == "ERR_TIMEOUT"
    ups = xcp_log.named("xcp link up")
    assert len(ups) == 2 and ups[1].reconnects == 1 and ups[1].down_s > 0
    out = capfd.readouterr()
    assert "Traceback" not in out.out + out.err and "Diagnostics" not in out.out + out.err


def test_close_writes_the_neutral_value_read_from_the_ecu(a2l, channel, xcp_log):
    ref = dict(default_reference(a2l), InjCorr_Theta_Neutral=0.98)
    with XcpSlave(a2l, "virtual", channel, reference=ref) as slave:
        c = a2l.characteristic("InjCorr_Theta")
        with xcp_route(a2l, channel, neutral="InjCorr_Theta_Neutral") as route:
            assert connected(route)
            route.deliver(1.2, 0, True, None, no_frames)
            assert wait_until(lambda: slave.read_theta() == c.quantize(1.2), 5)
            route.deliver(float("nan"), 0, True, None, no_frames)  # refused: the neutral value instead
            assert wait_until(lambda: slave.read_theta() == c.quantize(0.98), 5)
            route.deliver(1.2, 0, True, None, no_frames)
            assert wait_until(lambda: slave.read_theta() == c.quantize(1.2), 5)
        assert wait_until(lambda: slave.stats.commands["DISCONNECT"] == 1, 5)
        assert slave.read_theta() == c.quantize(0.98) and route.link == "closed"
        assert c.decode(slave.memory.read(c.address, 2, 0)) == c.quantize(0.98)  # on the working page
    assert len(xcp_log.named("xcp stop: neutral value written")) == 1


def test_close_neutral_on_a_map_writes_every_cell(a2l, channel, slave):
    with xcp_route(a2l, channel, "InjCorr_ThetaMap", cells=MAP_CELLS) as route:
        assert connected(route)
        for cell in (0, 5, 15):
            route.deliver(1.2, cell, True, None, no_frames)
        assert wait_until(lambda: [slave.read_theta(k) for k in (0, 5, 15)] == [slave.read_theta(0)] * 3
                          and slave.read_theta(0) != 1.0, 5)
    assert [slave.read_theta(k) for k in range(16)] == [1.0] * 16
    assert slave.stats.commands["DISCONNECT"] == 1


def test_close_with_reference_page_switches_the_ecu(a2l, channel, slave, xcp_log):
    c = a2l.characteristic("InjCorr_Theta")
    with xcp_route(a2l, channel, on_stop="reference_page") as route:
        assert connected(route)
        route.deliver(1.2, 0, True, None, no_frames)
        assert wait_until(lambda: slave.read_theta() == c.quantize(1.2), 5)
    assert slave.ecu_page == 1 and slave.read_theta() == 1.0  # the reference value
    assert c.decode(slave.memory.read(c.address, 2, 0)) == c.quantize(1.2)  # the working page kept railcal's
    assert slave.stats.commands["DISCONNECT"] == 1
    (rec,) = xcp_log.named("xcp stop: ECU on its reference page")
    assert rec.page == 1


def test_close_with_the_link_down_leaves_it_to_the_ecu(a2l, channel, slave, xcp_log):
    with xcp_route(a2l, channel, close_timeout_ms=5000) as route:
        assert connected(route)
        route.deliver(1.2, 0, True, None, no_frames)
        slave.mute(30.0)
        assert wait_until(lambda: route.link == "reconnecting", 5)
    assert route.session.state == "closed"
    assert len(xcp_log.named("xcp stop action not run, link down: the ECU's own timeout governs")) == 1
    assert wait_until(lambda: slave.read_theta() == 1.0, 5)  # the ECU's fallback to its reference page


# --------------------------------------------------------------------------- seed & key

def test_locked_calibration_is_reported_by_resource(a2l, channel, xcp_log):
    with XcpSlave(a2l, "virtual", channel, locked=RESOURCE_CALPAG,
                  key_function=lambda s: bytes(b ^ KEY for b in s)) as slave:
        with xcp_route(a2l, channel) as route:
            assert wait_until(lambda: route.deliver(1.1, 0, True, None, no_frames) is not None
                              and route.link == "locked", 10)
            assert route.freeze_bits() & Freeze.XCP and route.fault_bits() & Fault.XCP_ERROR
            assert slave.stats.commands["DOWNLOAD"] == 0
        with xcp_route(a2l, channel, seed_key=lambda resource, seed: bytes(b ^ 0x55 for b in seed)) as route:
            assert wait_until(lambda: route.deliver(1.1, 0, True, None, no_frames) is not None
                              and route.link == "locked", 10)  # a wrong key
    recs = xcp_log.named("xcp resource locked")
    assert len(recs) == 2 and {r.resource for r in recs} == {"CAL/PAG"}
    assert recs[0].code == "ERR_ACCESS_LOCKED" and recs[0].seed_key is False and recs[1].seed_key is True


def _unlocks(a2l, channel, seed_key: SeedKeySection, base_dir: Path) -> None:
    c = a2l.characteristic("InjCorr_Theta")
    with XcpSlave(a2l, "virtual", channel, locked=RESOURCE_CALPAG,
                  key_function=lambda s: bytes(b ^ KEY for b in s)) as slave:
        sec = section(seed_key=seed_key)
        session = XcpSession(a2l, sec, "virtual", channel, base_dir=base_dir)
        route = XcpRoute(a2l, sec, (0.8, 1.25), None, session)
        session.start()
        try:
            assert connected(route)
            route.deliver(1.1, 0, True, None, no_frames)
            assert wait_until(lambda: slave.read_theta() == c.quantize(1.1), 5), route.link
            assert slave.stats.commands["UNLOCK"] == 1 and route.link == "connected"
        finally:
            route.close()


def test_seed_key_python_function_from_a_file(a2l, channel, tmp_path):
    (tmp_path / "bench_keys.py").write_text(f"def key(resource, seed):\n    return bytes(b ^ {KEY} for b in seed)\n")
    _unlocks(a2l, channel, SeedKeySection(python="bench_keys.py:key"), tmp_path)


@pytest.mark.parametrize("same_bit_width", [True, False], ids=["ctypes", "asamkeydll-loader"])
def test_seed_key_library_through_pyxcp(a2l, channel, tmp_path, same_bit_width):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build the seed & key library")
    (tmp_path / "sk.c").write_text(
        "#include <stdint.h>\n"
        "uint32_t XCP_ComputeKeyFromSeed(uint8_t privilege, uint8_t n, const uint8_t *seed, uint8_t *key_len,"
        " uint8_t *key) {\n"
        f"  if (privilege != 1 || *key_len < n) return 1;\n"
        f"  for (int i = 0; i < n; i++) key[i] = seed[i] ^ {KEY};\n"
        "  *key_len = n; return 0;\n}\n")
    subprocess.run([cc, "-shared", "-fPIC", "-o", str(tmp_path / "libsk.so"), str(tmp_path / "sk.c")], check=True,
                   timeout=60)
    _unlocks(a2l, channel, SeedKeySection(library="libsk.so", same_bit_width=same_bit_width), tmp_path)


# --------------------------------------------------------------------------- listeners

def test_listeners_decode_theta_from_the_read_back(a2l, channel, slave):
    c = a2l.characteristic("InjCorr_ThetaMap")
    listener = XcpRoute(a2l, section("InjCorr_ThetaMap"), (0.8, 1.25))  # status/monitor: no session
    filters = listener.receive_filters()
    assert {(f["can_id"], f["extended"]) for f in filters} == {(MASTER_ID, True), (SLAVE_ID, True)}
    assert listener.sent_ids() == set() and not listener.deliver(1.1, 0, True, None, no_frames)
    plan = [(3, 1.05), (3, 1.06), (9, 0.93), (14, 1.2)]
    with can.Bus(interface="virtual", channel=channel, can_filters=filters) as bus, Capture(channel) as cap:
        with xcp_route(a2l, channel, "InjCorr_ThetaMap", cells=MAP_CELLS) as route:
            assert connected(route)
            route.session.master.read_measurement("Eng_Speed")  # an upload of something else
            for cell, theta in plan:
                route.deliver(theta, cell, True, None, no_frames)
                assert wait_until(lambda cell=cell, theta=theta: slave.read_theta(cell) == c.quantize(theta), 5)
        frames = []
        while (m := bus.recv(timeout=0.2)) is not None:
            frames.append(m)
    assert frames and {(f.arbitration_id, f.is_extended_id) for f in frames} == {(MASTER_ID, True), (SLAVE_ID, True)}
    reports = [r for r in (listener.decode(f) for f in cap.messages) if r is not None]
    assert [(r.cell, r.theta, r.valid) for r in reports[:4]] == [(cell, c.quantize(t), True) for cell, t in plan]
    # close: the neutral map, 32 bytes read back in five SHORT_UPLOADs; values split between two are joined
    assert len(reports) == 4 + 5 and all(r.theta == 1.0 for r in reports[4:])
    assert listener.decoder.values == {k: 1.0 for k in range(16)}


# --------------------------------------------------------------------------- inputs over XCP

def swapped(cfg, specs: dict[str, dict]):
    """The bench config with some inputs read over XCP: (chain config without them, the XCP specs)."""
    xcp = {name: XcpMappedInputSpec(**spec) for name, spec in specs.items()}
    rest = {k: v for k, v in cfg.inputs.items() if k not in xcp}
    return cfg.model_copy(update={"inputs": rest}), xcp


def test_polled_inputs_reach_the_chain_in_si_with_the_codecs_checks(a2l, channel, slave):
    cfg = load_config(BENCH_TOML)
    chain_cfg, specs = swapped(cfg, {
        "engine_speed": {"a2l_measurement": "Eng_Speed", "mode": "poll", "poll_ms": 20, "max_rate_per_s": 1.0},
        "intake_pressure": {"a2l_measurement": "Intake_Pressure", "mode": "poll", "poll_ms": 20},
        "intake_temp": {"a2l_measurement": "Intake_Temp", "mode": "poll", "poll_ms": 20},
        "exhaust_pressure": {"a2l_measurement": "Exh_Pressure", "mode": "poll", "poll_ms": 50},  # big-endian
    })
    chain = InputChain(chain_cfg, ROOT / "dbc", learner=False)
    session = XcpSession(a2l, section(), "virtual", channel)
    source = XcpSource(session, xcp_inputs(specs, a2l))
    source.attach(chain)
    assert chain.assembler.timeouts["engine_speed"] == pytest.approx(0.1)
    assert chain.assembler.timeouts["exhaust_pressure"] == pytest.approx(0.25)
    woken = threading.Event()
    source.wake = woken.set
    slave.publish({"Eng_Speed": 1800.0, "Intake_Pressure": 150.0, "Intake_Temp": 40.0, "Exh_Pressure": 180.0},
                  "10ms")
    session.start()
    values = chain.assembler.values

    def drained(pred) -> bool:
        def step():
            woken.wait(0.05)
            woken.clear()
            source.drain(chain)
            return pred()
        return wait_until(step, 10, poll=0)

    try:
        assert drained(lambda: {"engine_speed", "intake_pressure", "intake_temp", "exhaust_pressure"} <= set(values))
        assert values["engine_speed"] == 1800.0 and values["intake_pressure"] == pytest.approx(150e3)
        assert values["intake_temp"] == pytest.approx(313.15) and values["exhaust_pressure"] == pytest.approx(180e3)
        slave.publish({"Intake_Temp": 190.0}, "10ms")  # 463 K: beyond the plausible 430 K
        assert drained(lambda: chain.rejections.by_reason["range"] >= 3)
        assert chain.rejections.by_input["intake_temp"] >= 3 and values["intake_temp"] == pytest.approx(313.15)
        slave.publish({"Eng_Speed": 4800.0}, "10ms")  # faster than 1 rpm/s: refused twice, then the new level
        assert drained(lambda: values["engine_speed"] == 4800.0)
        assert chain.rejections.by_reason["rate"] == 2
        assert source.counters()["xcp_samples_poll"] >= 10 and source.stats.values_fed >= 10
    finally:
        source.close()
    assert session.state == "closed" and slave.stats.commands["DISCONNECT"] == 1


def test_daq_inputs_close_cycles_in_a_real_chain_while_the_route_writes(a2l, channel, slave):
    cfg = load_config(BENCH_TOML)
    cfg = cfg.model_copy(update={"output": cfg.output.model_copy(update={"route": "xcp"}), "cells": MAP_CELLS})
    daq = {"cycle_counter": "Eng_CycleCounter", "engine_speed": "Eng_Speed", "fuel_desired": "Eng_FuelDesired",
           "exhaust_o2": "Lambda", "intake_o2": "Intake_O2", "lambda_state": "Lambda_State"}
    chain_cfg, specs = swapped(cfg, {n: {"a2l_measurement": m, "mode": "daq", **({"quantity": "lambda"} if
                                         n == "exhaust_o2" else {})} for n, m in daq.items()})
    samples = []
    chain = InputChain(chain_cfg, ROOT / "dbc", learner=False, on_cycle=lambda res, s: samples.append(s))
    xcfg = cfg.model_copy(update={"inputs": {**chain_cfg.inputs, **specs},
                                  "bus": cfg.bus.model_copy(update={"interface": "virtual", "channel": channel})})
    stack = open_xcp(xcfg, section("InjCorr_ThetaMap"), a2l)
    route, source = stack.route, stack.source
    source.attach(chain)
    stop = threading.Event()
    c = a2l.characteristic("InjCorr_ThetaMap")

    def ecu():  # the ECU: one Cycle event per engine cycle (10 ms wall), DAQ of that cycle's values
        k = 0
        while not stop.is_set():
            slave.publish({"Eng_CycleCounter": k, "Eng_Speed": 1200.0 + k, "Eng_FuelDesired": 20.0 + 0.01 * k,
                           "Lambda": 2.2, "Intake_O2": 0.2, "Lambda_State": 2}, "Cycle")
            k += 1
            time.sleep(0.01)

    try:
        assert connected(route) and wait_until(lambda: slave.stats.commands["START_STOP_SYNCH"] >= 1, 10)
        t = threading.Thread(target=ecu, daemon=True)
        t.start()

        def daemon_step():  # the daemon's periodic work: drain, and answer each closed cycle with theta
            n = len(samples)
            source.drain(chain)
            for s in samples[n:]:
                rpm, mg = s.values["engine_speed"], s.values["fuel_desired"] * 1e6
                route.deliver(1.0 + 0.001 * (s.counter % 100), cell_index(MAP_CELLS.speed_edges_rpm,
                                                                          MAP_CELLS.fuel_edges_mg, rpm, mg),
                              True, s.counter, no_frames)
            time.sleep(0.005)
            return len(samples) >= 30

        assert wait_until(daemon_step, 30, poll=0)
    finally:
        stop.set()
        stack.close()
    for s in samples[1:]:  # the counter that closes a cycle comes with that cycle's values
        k = s.counter
        assert s.values["engine_speed"] == 1200.0 + k
        assert s.values["fuel_desired"] == pytest.approx((20.0 + 0.01 * k) * 1e-6)
        assert s.values["exhaust_o2"] == pytest.approx(LAMBDA_S * 1.2 / (2.2 * AFR_ST + 1.0))
        assert s.values["intake_o2"] == pytest.approx(0.2, rel=1e-6) and s.values["lambda_state"] == 2
        assert not set(daq) & s.stale
    counters = [s.counter for s in samples]
    assert counters == sorted(counters) and chain.assembler.missed_cycles <= len(samples)  # DAQ may drop a sample
    assert route.writes >= 1 and route.readback_mismatches == 0 and not route.errors
    assert [slave.read_theta(k) for k in range(c.count)] == [1.0] * 16  # stopped: the neutral map
    assert stack.session.state == "closed" and slave.stats.commands["DISCONNECT"] == 1
    assert source.stats.samples["daq"] >= 30 and source.stats.samples["poll"] == 0


# --------------------------------------------------------------------------- the daemon on this route

INTEGRATED = "xcp" in OutputSection.model_fields and "xcp" in inspect.signature(EcuSimulator.__init__).parameters
needs_integration = pytest.mark.skipif(not INTEGRATED, reason="needs the integration edits (config.py "
                                       "OutputSection.xcp, Daemon wiring, EcuSimulator XCP mode)")


@needs_integration
def test_daemon_learns_over_xcp_freezes_while_the_ecu_is_mute_and_resumes(scenario, tmp_path, channel, a2l):
    """Paper case 1 with theta in InjCorr_Theta and the engine inputs by DAQ; the slave silent 2 s mid-run."""
    cfg = daemon_config(scenario, tmp_path / "state", channel)
    d = cfg.model_dump()
    for name, meas in (("cycle_counter", "Eng_CycleCounter"), ("engine_speed", "Eng_Speed"),
                       ("fuel_desired", "Eng_FuelDesired"), ("exhaust_o2", "Lambda"), ("lambda_state", "Lambda_State")):
        d["inputs"][name] = {"a2l_measurement": meas, **({"quantity": "lambda"} if name == "exhaust_o2" else {})}
    d["output"].update(route="xcp", xcp={"a2l": "builtin:railcal-ecu.a2l", "characteristic": "InjCorr_Theta",
                                         "timeout_ms": 100, "reconnect_backoff_s": [0.1, 0.5],
                                         "cycle_ref_characteristic": "InjCorr_ThetaCycleRef"})
    d["learning"].update(theta_min=0.5, theta_max=1.5)  # InjCorr_Theta's A2L limits
    for echo in ("theta_applied", "theta_applied_ref", "theta_source"):  # the bench frame's echo: not this ECU's
        d["inputs"].pop(echo, None)
    cfg = DaemonConfig.model_validate(d)
    seen: list[tuple[int, str, int]] = []
    with XcpSlave(a2l, "virtual", channel, fallback_timeout_s=0.5) as slave, running_daemon(cfg) as daemon:
        def progress(k: int) -> None:
            if k == 700:
                slave.mute(2.0)
            seen.append((k, daemon.xcp.session.state, int(daemon.learner.external_freeze)))

        with can.Bus(interface="virtual", channel=channel, can_filters=EcuSimulator.receive_filters()) as bus:
            # lockstep on the answer to each cycle (the test bench's cycle-reference characteristic):
            # the ECU's echo then says which answer it used, as on the bench route
            ecu = EcuSimulator(scenario, bus, speed=ECU_SPEED, min_timeout_wall_s=0.25, lockstep_s=0.25, xcp=slave,
                               xcp_cycle_ref="InjCorr_ThetaCycleRef")
            rec = ecu.run(1500, progress)
        counters = daemon.counters()
    actual, source = np.array(rec.actual_mg), np.array(rec.source)
    assert abs(actual[600:700].mean() - 20.0) < 0.2  # learned (paper case 1: 22.3 mg before)
    assert any(state == "reconnecting" and f & Freeze.XCP for _, state, f in seen)
    muted = source == THETA_FALLBACK_TIMEOUT
    assert muted.any() and (np.array(rec.theta)[muted] == 1.0).all()  # the ECU on its reference value
    assert set(np.round(rec.theta, 6)) <= {1.0} | set(np.round(rec.theta, 6)[source == THETA_RAILCAL])
    assert abs(actual[-100:].mean() - 20.0) < 0.2 and source[-1] == THETA_RAILCAL  # learning resumed
    # the mute costs one reconnect; a loaded machine may add a late answer (a timeout) of its own
    # (a late answer paired with a read-back: SHORT_RESPONSE from the master's length check, or a
    # mismatch of the right length, OUT_OF_SEQUENCE)
    assert counters["xcp_reconnects"] >= 1 and set(counters["xcp_errors_by_code"]) <= {
        "ERR_TIMEOUT", "OUT_OF_SEQUENCE", "READBACK_MISMATCH", "SHORT_RESPONSE"}
    assert counters["xcp_readback_mismatches"] <= counters["xcp_errors_by_code"].get("OUT_OF_SEQUENCE", 0)
    assert counters["xcp_writes"] >= 1000 and daemon.xcp.session.state == "closed"
    assert slave.read_theta() == 1.0  # the daemon stopped: the neutral value


# --------------------------------------------------------------------------- figures

def test_wall_time_per_write_and_read_back(a2l, channel, slave):
    """Figures (printed, not asserted): deliver() on the cycle thread, and one write + read-back."""
    c = a2l.characteristic("InjCorr_ThetaMap")
    deliver_s = []
    with xcp_route(a2l, channel, "InjCorr_ThetaMap", cells=MAP_CELLS) as route:
        assert connected(route)
        for k in range(300):
            theta = 0.9 + 0.001 * k
            t0 = time.perf_counter()
            route.deliver(theta, k % 16, True, k, no_frames)
            deliver_s.append(time.perf_counter() - t0)
            assert wait_until(lambda k=k, theta=theta: slave.read_theta(k % 16) == c.quantize(theta), 5,
                              poll=0.0005)
        assert wait_until(lambda: route.writes == 300, 5)  # the last read-back answered
        writes = list(route.write_times_s)
        # 6000 rpm: one theta per 20 ms cycle, for 3 s; the latest per cell is written, none waits behind
        n0, t_end = route.writes, time.monotonic() + 3.0
        k = 0
        while time.monotonic() < t_end:
            route.deliver(1.0 + 0.001 * (k % 100), 5, True, k, no_frames)
            k += 1
            time.sleep(0.02)
        assert wait_until(lambda: route.writes >= n0 + 1, 5)
        at_6000 = (k, route.writes - n0)
    assert len(writes) == 300
    med_w, med_d = statistics.median(writes), statistics.median(deliver_s)
    q90 = sorted(writes)[int(0.9 * len(writes))]
    print(f"\nXCP route on the virtual bus, this machine: write + read-back median {1e3 * med_w:.2f} ms "
          f"(90 % {1e3 * q90:.2f} ms, n={len(writes)}); deliver() median {1e6 * med_d:.1f} us; "
          f"at 6000 rpm {at_6000[0]} thetas delivered -> {at_6000[1]} writes in 3 s")
