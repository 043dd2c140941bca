"""Issue 14 item 5: J1939 details. PDU1 messages match whatever the destination address, a DBC
whose IDs carry the null source address 0xFE without ``j1939 = true`` gets a hint naming file and
message, and ``[bus.options]`` reaches python-can (the real ``virtual`` interface)."""

from __future__ import annotations

import logging

import can
import pytest

from railcal.bus.edge import BusEdge
from railcal.codec.dbcload import j1939_match
from railcal.codec.inputs import InputCodec
from railcal.config import BusSection, DaemonConfig
from railcal.errors import ConfigError
from railcal.numerics.o2model import lambda_to_o2
from railcal.settings import load_toml_model

DBC = '''VERSION ""

NS_ :

BS_:

BU_: EMS LAMBDA RAILCAL

BO_ 2364540158 EEC1: 8 EMS
 SG_ EngineSpeed : 24|16@1+ (0.125,0) [0|8031.875] "rpm" RAILCAL

BO_ 2565800190 LAMBDA_TO_RAILCAL: 8 LAMBDA
 SG_ Lambda : 0|16@1+ (0.001,0) [0|65] "-" RAILCAL

'''
"""EEC1 (PGN 0xF004, PDU2) and a PDU1 message (PDU format 0xEF, destination 0x00 in the DBC), both
with the null source address 0xFE as J1939 DBC files often have it."""

FIXED = {"fuel_desired": 2e-5, "intake_pressure": 1.35e5, "intake_temp": 320.0, "exhaust_pressure": 1.55e5,
         "exhaust_temp": 700.0, "intake_o2": 0.21}


def config(tmp_path, j1939: bool) -> DaemonConfig:
    (tmp_path / "engine.dbc").write_text(DBC)
    inputs = {k: {"value": v} for k, v in FIXED.items()}
    inputs["engine_speed"] = {"message": "EEC1", "signal": "EngineSpeed", "j1939": j1939}
    inputs["exhaust_o2"] = {"message": "LAMBDA_TO_RAILCAL", "signal": "Lambda", "quantity": "lambda", "j1939": j1939}
    return DaemonConfig.model_validate({"dbc": [str(tmp_path / "engine.dbc")], "inputs": inputs,
                                        "cycle": {"source": "speed"}, "output": {"status_message": None,
                                                                                 "status2_message": None}})


def test_pdu1_matches_any_destination_pdu2_its_group_extension(tmp_path):
    codec = InputCodec(config(tmp_path, True))
    assert codec.warnings == []
    lam = codec.lookup(0x18EF3D00, True)  # to destination 0x3D, from source 0x00
    assert lam is not None and lam.message.name == "LAMBDA_TO_RAILCAL"
    assert codec.lookup(0x18EFFF17, True) is lam  # broadcast destination, another sender, priority kept
    assert codec.lookup(0x0CEF3D00, True) is lam  # another priority
    assert codec.lookup(0x18EE3D00, True) is None  # another PDU format
    eec1 = codec.lookup(0x0CF00400, True)
    assert eec1 is not None and eec1.message.name == "EEC1"
    assert codec.lookup(0x0CF00500, True) is None  # PDU2: the PS byte is the group extension, another PGN
    filters = {(f["can_id"], f["can_mask"]) for f in codec.kernel_filters()}
    assert filters == {(0x00EF0000, 0x03FF0000), (0x00F00400, 0x03FFFF00)}
    # decoded through the codec, sent to a destination the DBC does not name
    got = codec.decode(can.Message(arbitration_id=0x18EF3D00, is_extended_id=True,
                                   data=(2450).to_bytes(2, "little") + bytes(6), timestamp=1.0))
    assert [(ch.name, v) for ch, v in got] == [("exhaust_o2", pytest.approx(lambda_to_o2(2.45), rel=1e-9))]
    assert j1939_match(0x18EF00FE) == (0x00EF0000, 0x03FF0000)
    assert j1939_match(0x18FF10FE) == (0x00FF1000, 0x03FFFF00)


def test_null_source_address_without_j1939_gets_a_hint_naming_file_and_message(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="railcal.codec"):
        codec = InputCodec(config(tmp_path, False))
    assert len(codec.warnings) == 2
    first = codec.warnings[0]
    assert "engine.dbc" in first and "EEC1" in first and "0xFE" in first and "j1939 = true" in first
    assert any("LAMBDA_TO_RAILCAL" in w for w in codec.warnings)
    assert sum("null address 0xFE" in r.getMessage() or "null address 0xFE" in str(getattr(r, "warning", ""))
               for r in caplog.records) == 2
    assert codec.lookup(0x0CF00400, True) is None  # and indeed the ECU's frame would not match


def test_bus_options_reach_python_can(tmp_path):
    """``receive_own_messages`` is an option of python-can's virtual interface: with it, the bus
    edge receives the frame it sent itself."""
    cfg = BusSection(interface="virtual", channel=f"opts-{tmp_path.name}", options={"receive_own_messages": True})
    edge = BusEdge(cfg, [])
    edge.open()
    try:
        edge.bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        msg = edge.bus.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x123
    finally:
        edge.close()


@pytest.mark.parametrize("text,why", [
    ('port = [1, 2]', "a simple value"),
    ('channel = "can1"', "set by railcal"),
    ('bitrate = 250000', "set by railcal"),
    ('[bus.options.nested]\nx = 1', "a simple value"),
])
def test_bus_options_refused_naming_the_key(tmp_path, text, why):
    p = tmp_path / "c.toml"
    p.write_text(f"[bus.options]\n{text}\n")
    with pytest.raises(ConfigError) as exc:
        load_toml_model(BusHolder, p)
    assert "bus.options" in str(exc.value) and why in str(exc.value)


from railcal.settings import Strict  # noqa: E402


class BusHolder(Strict):
    """Just the [bus] section of a configuration file (the rest is not this test's subject)."""

    bus: BusSection
