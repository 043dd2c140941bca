"""A second, different ECU (tests/data/other_ecu.dbc): J1939 by PGN, gauge pressure, Motorola byte
order, a multiplexed frame, fixed values and speed-based cycles, mapped by configuration only."""

from __future__ import annotations

import json
import subprocess
import threading
import time
from pathlib import Path

import can
import cantools
import pytest
from conftest import OTHER_DBC, running_daemon, subprocess_env
from typer.testing import CliRunner

from railcal.cli.app import app
from railcal.codec.dbcload import J1939_PGN_MASK
from railcal.codec.inputs import InputCodec
from railcal.config import load_config
from railcal.numerics.constants import AFR_ST, LAMBDA_S

COMMON = """\
dbc = ["builtin:railcal.dbc", "{dbc}"]

[bus]
interface = "virtual"
channel = "{channel}"

[cycle]
source = "speed"

[inputs.engine_speed]
message = "EEC1"
signal = "EngSpeed"
j1939 = true

{intake_pressure}

[inputs.intake_temp]
message = "SENS_Mux"
signal = "ManifoldAirTemp"
unit = "degC"

[inputs.exhaust_o2]
message = "SENS_Mux"
signal = "Lambda"
quantity = "lambda"

[inputs.rail_pressure]
message = "EMS_FuelSystem"
signal = "RailPressAct"
unit = "bar"

[inputs.fuel_desired]
value = 20.0
unit = "mg"

[inputs.exhaust_pressure]
value = 155.0
unit = "kPa"

[inputs.exhaust_temp]
value = 426.85
unit = "degC"

[inputs.intake_o2]
value = 0.2
unit = "-"

[guard]
activation_cycles = 5

[state]
directory = "{state}"
"""

INTAKE_IC1 = """\
[inputs.intake_pressure]
message = "IC1"
signal = "EngIntakeManifold1Press"
relative = true
j1939 = true
"""

INTAKE_MUX = """\
[inputs.intake_pressure]
message = "SENS_Mux"
signal = "BoostPressAbs"
unit = "bar"
"""

EEC1_PGN_BITS = 0x0CF00400 & J1939_PGN_MASK  # 0x00F00400
IC1_PGN_BITS = 0x18FEF600 & J1939_PGN_MASK


def write_config(tmp_path: Path, intake: str = "ic1", channel: str = "other-ecu") -> Path:
    text = COMMON.format(dbc=OTHER_DBC.resolve(), channel=channel, state=tmp_path / "state",
                         intake_pressure=INTAKE_IC1 if intake == "ic1" else INTAKE_MUX)
    path = tmp_path / f"other-{intake}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def other_db():
    return cantools.database.load_file(str(OTHER_DBC), strict=True)


def frame(arbitration_id: int, data: bytes, extended: bool, t: float = 0.0) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data, timestamp=t)


def eec1(other_db, rpm: float, sa: int = 0x17, priority: int = 3) -> can.Message:
    m = other_db.get_message_by_name("EEC1")
    data = m.encode({"EngTorqueMode": 1, "DriversDemandEngPercentTorque": 30, "ActualEngPercentTorque": 30,
                     "EngSpeed": rpm, "SrcAddrCtrlDevEngCtrl": 0, "EngStarterMode": 0,
                     "EngDemandPercentTorque": 30})
    return frame((priority << 26) | EEC1_PGN_BITS | sa, data, True)


def mux_page0(lam: float) -> bytes:
    raw = round(lam / 0.0005)
    return bytes([0x00, raw & 0xFF, raw >> 8, 0xE8, 0x03, 0, 0, 2])  # MuxId 0, Lambda, O2Conc 10 %, status 2


def mux_page1(bar: float, degc: float) -> bytes:
    p = round(bar / 0.0001)
    t = round((degc + 40.0) / 0.1)
    return bytes([0x01, p & 0xFF, p >> 8, t & 0xFF, t >> 8, 0, 0, 2])


def rail_motorola(bar: float) -> bytes:
    raw = round(bar / 0.1)
    return bytes([raw >> 8, raw & 0xFF, raw >> 8, raw & 0xFF, 0x50, 0x07, 0xD0, 0x00])  # big-endian


# -- check-config ----------------------------------------------------------------------------------

@pytest.mark.parametrize("intake", ["ic1", "mux"])
def test_check_config_accepts_the_other_ecu_mapping(tmp_path, intake):
    path = write_config(tmp_path, intake)
    result = CliRunner().invoke(app, ["check-config", "--json", str(path)])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["valid"] is True
    assert info["inputs"]["engine_speed"]["j1939"] is True
    assert info["inputs"]["engine_speed"]["extended"] is True
    assert info["inputs"]["rail_pressure"]["to_si"] == [1e5, 0.0]
    assert info["inputs"]["fuel_desired"] == {"fixed_si": pytest.approx(20e-6)}
    assert info["inputs"]["exhaust_temp"] == {"fixed_si": pytest.approx(700.0)}
    if intake == "ic1":
        assert info["inputs"]["intake_pressure"]["to_si"] == [1e3, 101325.0]  # gauge kPa -> absolute Pa
    else:
        assert info["inputs"]["intake_pressure"]["to_si"] == [1e5, 0.0]
    assert {"can_id": EEC1_PGN_BITS, "can_mask": 0x03FFFF00, "extended": True} in info["kernel_filters"]
    assert info["sends"] == ["0x3A0", "0x3A1", "0x3A2"]


def test_check_config_subprocess_exits_0(tmp_path):
    path = write_config(tmp_path, "ic1")
    proc = subprocess.run(["railcal", "check-config", str(path)], capture_output=True, text=True, timeout=60,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout and "EEC1.EngSpeed" in proc.stdout
    assert "Traceback" not in proc.stderr


# -- decoding --------------------------------------------------------------------------------------

@pytest.fixture
def codec(tmp_path):
    return InputCodec(load_config(write_config(tmp_path, "ic1")))


def test_kernel_filters_have_the_j1939_pgn_filter(codec):
    filters = codec.kernel_filters()
    assert {"can_id": EEC1_PGN_BITS, "can_mask": 0x03FFFF00, "extended": True} in filters
    assert {"can_id": IC1_PGN_BITS, "can_mask": 0x03FFFF00, "extended": True} in filters
    assert {"can_id": 0x210, "can_mask": 0x7FF, "extended": False} in filters
    assert {"can_id": 0x520, "can_mask": 0x7FF, "extended": False} in filters
    assert not any(f["can_id"] in (0x0CF00400, 0x18FEF600) for f in filters)  # no exact-ID filter for J1939


@pytest.mark.parametrize("sa,priority", [(0x17, 3), (0x00, 3), (0xF9, 6)])
def test_j1939_eec1_from_any_source_address_decodes_to_rpm(codec, other_db, sa, priority):
    msg = eec1(other_db, 1523.375, sa=sa, priority=priority)
    assert msg.arbitration_id != 0x0CF00400 or sa == 0
    got = codec.decode(msg)
    assert [(ch.name, v) for ch, v in got] == [("engine_speed", pytest.approx(1523.375))]
    assert codec.rejections.total == 0


def test_j1939_other_pgn_is_not_taken_for_eec1(codec, other_db):
    data = eec1(other_db, 1500.0).data
    assert codec.decode(frame(0x0CF00317, data, True)) == []  # PGN 0xF003
    assert codec.decode(frame(0x0CF00417 & 0x7FF, data, False)) == []  # an 11-bit frame
    assert codec.unknown_frames == 2


def test_ic1_gauge_pressure_gets_ambient_added(codec, other_db):
    m = other_db.get_message_by_name("IC1")
    data = m.encode({"EngIntakeManifold1Press": 34.0, "EngIntakeManifold1Temp": 45, "EngAirInletPress": 100,
                     "EngExhGasTemp": 400})
    got = {ch.name: v for ch, v in codec.decode(frame(0x18FEF603, data, True))}
    assert got == {"intake_pressure": pytest.approx(34e3 + 101325.0)}


def test_motorola_rail_pressure_decodes_to_pa(codec):
    # bytes 3A 98: big-endian 15000 x 0.1 bar = 1.5e8 Pa (little-endian would be 0x983A -> 3.9e8 Pa)
    got = {ch.name: v for ch, v in codec.decode(frame(0x210, rail_motorola(1500.0), False))}
    assert got == {"rail_pressure": pytest.approx(1.5e8)}
    got = {ch.name: v for ch, v in codec.decode(frame(0x210, rail_motorola(123.4), False, t=1.0))}
    assert got == {"rail_pressure": pytest.approx(1.234e7)}


def test_both_mux_pages_decode_to_their_inputs(codec):
    lam = 1.5
    got0 = {ch.name: v for ch, v in codec.decode(frame(0x520, mux_page0(lam), False, t=0.0))}
    fe = LAMBDA_S * (lam - 1.0) / (lam * AFR_ST + 1.0)
    assert got0 == {"exhaust_o2": pytest.approx(fe)}
    got1 = {ch.name: v for ch, v in codec.decode(frame(0x520, mux_page1(1.8, 45.0), False, t=0.01))}
    assert got1 == {"intake_temp": pytest.approx(318.15)}  # intake_pressure comes from IC1 in this config
    assert codec.rejections.total == 0


def test_mux_page_with_boost_pressure(tmp_path):
    codec = InputCodec(load_config(write_config(tmp_path, "mux")))
    got1 = {ch.name: v for ch, v in codec.decode(frame(0x520, mux_page1(1.8, 45.0), False))}
    assert got1 == {"intake_pressure": pytest.approx(1.8e5), "intake_temp": pytest.approx(318.15)}
    got0 = {ch.name: v for ch, v in codec.decode(frame(0x520, mux_page0(2.0), False, t=0.01))}
    assert set(got0) == {"exhaust_o2"}
    bad = codec.decode(frame(0x520, bytes([0x05]) + mux_page1(1.8, 45.0)[1:], False, t=0.02))  # MuxId 5
    assert bad == [] and codec.rejections.by_reason["decode"] == 1
    assert {f["can_id"] for f in codec.kernel_filters()} >= {EEC1_PGN_BITS, 0x520, 0x210}
    assert codec.fixed["fuel_desired"] == pytest.approx(20e-6)
    assert codec.fixed["intake_o2"] == pytest.approx(0.2)


def test_j1939_flag_on_a_later_input_of_the_same_message(tmp_path, other_db):
    """Regression (fixed in 2e46ee3): j1939 = true on the second input mapped to IC1 used to be ignored, so IC1
    was matched by exact ID only and a frame from another source address was dropped."""
    text = write_config(tmp_path, "ic1").read_text()
    text = text.replace('[inputs.exhaust_temp]\nvalue = 426.85\nunit = "degC"\n', "")
    text = text.replace("[inputs.intake_pressure]\n",
                        '[inputs.exhaust_temp]\nmessage = "IC1"\nsignal = "EngExhGasTemp"\n\n'
                        '[inputs.intake_pressure]\n')
    path = tmp_path / "order.toml"
    path.write_text(text)
    cfg = load_config(path)
    assert list(cfg.inputs).index("exhaust_temp") < list(cfg.inputs).index("intake_pressure")
    assert cfg.inputs["intake_pressure"].j1939
    codec = InputCodec(cfg)
    m = other_db.get_message_by_name("IC1")
    data = m.encode({"EngIntakeManifold1Press": 34.0, "EngIntakeManifold1Temp": 45, "EngAirInletPress": 100,
                     "EngExhGasTemp": 400})
    got = {ch.name: v for ch, v in codec.decode(frame(0x18FEF603, data, True))}
    assert got.get("intake_pressure") == pytest.approx(34e3 + 101325.0)
    assert {"can_id": IC1_PGN_BITS, "can_mask": 0x03FFFF00, "extended": True} in codec.kernel_filters()


# -- the daemon on a virtual bus, cycles from rpm -------------------------------------------------

def test_daemon_runs_the_other_ecu_with_speed_cycles(tmp_path, channel, other_db):
    cfg = load_config(write_config(tmp_path, "mux", channel=channel))
    samples = []
    with can.Bus(interface="virtual", channel=channel) as bus:
        with running_daemon(cfg, on_cycle=lambda res, s: samples.append((res, s))) as daemon:
            stop = threading.Event()

            def sender():
                t0 = time.monotonic()
                i = 0
                while not stop.is_set():
                    bus.send(eec1(other_db, 3000.0, sa=0x17))  # 40 ms cycles
                    bus.send(frame(0x210, rail_motorola(1500.0), False))
                    if i % 2 == 0:
                        bus.send(frame(0x520, mux_page0(2.4) if i % 4 == 0 else mux_page1(1.8, 45.0), False))
                    i += 1
                    time.sleep(max(0.0, t0 + 0.01 * i - time.monotonic()))

            th = threading.Thread(target=sender, daemon=True)
            th.start()
            time.sleep(1.2)
            stop.set()
            th.join(2.0)
            counters = daemon.counters()
    assert counters["frames_rejected"] == 0
    assert counters["frames_unknown"] == 0  # kernel filters let only subscribed IDs through
    n = counters["cycles"]
    elapsed = n + counters["missed_cycles"]  # a lagging daemon closes fewer samples but counts the gaps
    assert 24 <= elapsed <= 33, f"{n} cycles + {counters['missed_cycles']} missed, of 40 ms in about 1.2 s"
    assert n >= 10
    res, s = samples[-1]
    v = s.values
    assert v["engine_speed"] == pytest.approx(3000.0)
    assert v["rail_pressure"] == pytest.approx(1.5e8)
    assert v["intake_pressure"] == pytest.approx(1.8e5)
    assert v["intake_temp"] == pytest.approx(318.15)
    assert v["exhaust_o2"] == pytest.approx(LAMBDA_S * 1.4 / (2.4 * AFR_ST + 1.0), rel=1e-3)
    assert v["exhaust_temp"] == pytest.approx(700.0)
    steady = samples[5:-1]  # the last one may be a timer tick after the sender stopped
    assert sum(not smp.stale for _, smp in steady) >= 0.5 * len(steady)  # (an overloaded machine delays frames)
    t0 = steady[0][1].time
    for (_, prev), (_, smp) in zip(steady, steady[1:]):  # boundaries on one 40 ms grid, gaps counted
        assert (smp.time - prev.time) == pytest.approx(0.04 * (smp.missed_cycles + 1), abs=1e-5)
        assert (smp.time - t0) / 0.04 == pytest.approx(round((smp.time - t0) / 0.04), abs=1e-4)
    assert any(r.model_valid for r, _ in samples)
    assert counters["frames_tx"] >= n  # a theta frame per cycle at least
