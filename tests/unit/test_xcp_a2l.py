"""railcal.xcp.a2l on the shipped dbc/railcal-ecu.a2l and on small A2Ls written here; busload bits."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest

from railcal.xcp.a2l import A2l, edges_from_breakpoints
from railcal.xcp.busload import frame_bits, stuffed_section, worst_case_bits
from railcal.xcp.errors import A2lError, A2lNotFoundError, A2lUnsupportedError, A2lValueError

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ECU_A2L, cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


def a2ltool() -> str | None:
    exe = shutil.which("a2ltool") or str(Path(os.sys.executable).parent / "a2ltool")
    return exe if Path(exe).exists() else None


def test_a2ltool_strict_check_is_clean():
    exe = a2ltool()
    if exe is None:
        pytest.skip("a2ltool (pip install a2ltool) not installed")
    out = subprocess.run([exe, str(ECU_A2L), "--check", "--strict", "--show-xcp"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert "No problems found" in text
    assert "0x1E000101" in text and "0x1E000102" in text


def test_theta_value_codec_and_limits(a2l):
    c = a2l.characteristic("InjCorr_Theta")
    assert (c.kind, c.address, c.extension) == ("VALUE", 0x10000, 0)
    assert (c.encoding.datatype, c.encoding.byte_order) == ("UWORD", "little")
    assert (c.lower, c.upper, c.read_only, c.conversion.kind) == (0.5, 1.5, False, "RAT_FUNC")
    assert c.encode(1.0) == (32768).to_bytes(2, "little")
    assert c.decode(b"\x00\xa0") == pytest.approx(1.25)
    assert abs(c.quantize(1.1) - 1.1) <= 0.5 / 32768
    for bad in (0.49, 1.51, float("nan"), float("inf")):
        with pytest.raises(A2lValueError) as e:
            c.encode(bad)
        assert "railcal-ecu.a2l" in str(e.value) and "InjCorr_Theta" in str(e.value)


def test_motorola_float_characteristic_and_measurement(a2l):
    c = a2l.characteristic("InjCorr_ThetaBE")
    assert c.encoding.byte_order == "big" and c.encoding.datatype == "FLOAT32_IEEE"
    assert c.encode(1.25) == bytes.fromhex("3fa00000")
    m = a2l.measurement("Exh_Pressure")
    assert m.encoding.byte_order == "big"
    assert m.encode(150.5) == (15050).to_bytes(2, "big")
    # DAQ hands the value over as a U16 in the slave's (Intel) byte order
    as_intel = int.from_bytes((15050).to_bytes(2, "big"), "little")
    assert m.decode_unsigned(as_intel, "little") == pytest.approx(150.5)


def test_map_axes_and_storage_order(a2l):
    c = a2l.characteristic("InjCorr_ThetaMap")
    assert c.kind == "MAP" and c.shape == (4, 4) and c.index_mode == "COLUMN_DIR"
    speed, fuel = c.axes
    assert (speed.kind, speed.name, speed.address, speed.count, speed.input_quantity) == \
        ("COM_AXIS", "InjCorr_SpeedAxis", 0x10010, 4, "Eng_Speed")
    assert fuel.conversion.kind == "LINEAR"
    raw = b"".join(v.to_bytes(2, "little") for v in (1000, 2000, 3000, 4000))
    np.testing.assert_allclose(speed.breakpoints(raw), [1000, 2000, 3000, 4000])
    np.testing.assert_allclose(fuel.breakpoints(fuel.encode_breakpoints([10, 20, 30, 40])), [10, 20, 30, 40])
    with pytest.raises(ValueError):
        speed.breakpoints(raw[:6])
    # COLUMN_DIR: Y (fuel) fastest, so railcal's row-major cell i * 4 + j is the memory order
    assert [c.element_offset(c.cell_index(k)) for k in range(16)] == [2 * k for k in range(16)]
    assert c.element_offset((1, 2)) == 2 * 6
    with pytest.raises(IndexError):
        c.element_offset((4, 0))


def test_measurements_events_and_module_data(a2l):
    m = a2l.measurement("Eng_Speed")
    assert (m.address, m.encoding.datatype, m.unit, m.conversion.to_physical(4800)) == (0x20004, "UWORD", "rpm", 1200.0)
    assert m.events == (0,) and m.default_events == (0,)  # EVENT 0 survives pya2ldb's IF_DATA parser
    rail = a2l.measurement("Rail_Pressure")
    assert rail.events == (0, 1) and rail.default_events == (1,)
    assert a2l.measurement("Intake_O2").encoding.datatype == "FLOAT32_IEEE"
    assert [(e.number, e.short_name, e.cycle_s) for e in a2l.events] == [(0, "Cycle", None), (1, "10ms", 0.01)]
    assert a2l.event("Cycle").number == 0 and a2l.event(1).short_name == "10ms"
    can = a2l.can
    assert (can.master_id, can.master_extended, can.slave_id, can.baudrate) == (0x1E000101, True, 0x1E000102, 500000)
    assert can.pyxcp_id(can.master_id, True) == 0x9E000101
    pl = a2l.protocol_layer
    assert (pl.max_cto, pl.max_dto, pl.byte_order) == (8, 8, "little") and "SHORT_UPLOAD" in pl.optional_commands
    segs = {s.name: s for s in a2l.segments}
    assert [p.xcp_writable for p in segs["CAL"].pages] == [True, False]
    assert not segs["CONST"].writable and segs["MEAS"].writable
    assert a2l.epk() == (0x18008, "RCECU100")


def test_errors_name_file_and_object(a2l):
    with pytest.raises(A2lNotFoundError) as e:
        a2l.characteristic("NoSuchThing")
    assert "railcal-ecu.a2l: NoSuchThing" in str(e.value)
    with pytest.raises(A2lNotFoundError):
        a2l.measurement("InjCorr_Theta")
    with pytest.raises(A2lNotFoundError):
        a2l.event("100ms")
    with pytest.raises(A2lError):
        A2l("/nonexistent/ecu.a2l")


def test_cache_lives_outside_a_read_only_a2l_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    shutil.copy(ECU_A2L, ro / "ecu.a2l")
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        cache = tmp_path / "cache"
        with A2l(ro / "ecu.a2l", cache_dir=cache) as a:
            assert a.characteristic("InjCorr_Theta").address == 0x10000
        assert sorted(p.name for p in ro.iterdir()) == ["ecu.a2l"]
        dbs = list(cache.glob("*/ecu.a2ldb"))
        assert len(dbs) == 1
        with A2l(ro / "ecu.a2l", cache_dir=cache) as again:  # reuses the parsed database
            assert again.db_path == dbs[0]
    finally:
        ro.chmod(stat.S_IRWXU)


SMALL = """ASAP2_VERSION 1 71
/begin PROJECT P ""
  /begin MODULE M ""
    /begin MOD_COMMON "" BYTE_ORDER MSB_FIRST /end MOD_COMMON
    /begin COMPU_METHOD CM_Lin "" LINEAR "%6.2" "x" COEFFS_LINEAR 0.5 10 /end COMPU_METHOD
    /begin RECORD_LAYOUT RL_ROW FNC_VALUES 1 SWORD ROW_DIR DIRECT /end RECORD_LAYOUT
    /begin RECORD_LAYOUT RL_STD AXIS_PTS_X 1 UBYTE INDEX_INCR DIRECT
      FNC_VALUES 2 UBYTE ROW_DIR DIRECT /end RECORD_LAYOUT
    /begin CHARACTERISTIC RowMap "" MAP 0x100 RL_ROW 0 CM_Lin -100 100
      /begin AXIS_DESCR FIX_AXIS NO_INPUT_QUANTITY NO_COMPU_METHOD 3 0 10 FIX_AXIS_PAR_DIST 0 5 3 /end AXIS_DESCR
      /begin AXIS_DESCR FIX_AXIS NO_INPUT_QUANTITY NO_COMPU_METHOD 2 0 10
        /begin FIX_AXIS_PAR_LIST 1 7 /end FIX_AXIS_PAR_LIST
      /end AXIS_DESCR
    /end CHARACTERISTIC
    /begin CHARACTERISTIC StdCurve "" CURVE 0x200 RL_STD 0 NO_COMPU_METHOD 0 255
      /begin AXIS_DESCR STD_AXIS NO_INPUT_QUANTITY NO_COMPU_METHOD 4 0 255 /end AXIS_DESCR
    /end CHARACTERISTIC
  /end MODULE
/end PROJECT
"""


def test_row_dir_fix_axes_and_refusals(tmp_path):
    src = tmp_path / "small.a2l"
    src.write_text(SMALL)
    with A2l(src, cache_dir=tmp_path / "cache") as a:
        assert a.byte_order == "big"
        c = a.characteristic("RowMap")
        assert c.shape == (3, 2) and c.index_mode == "ROW_DIR" and c.encoding.byte_order == "big"
        np.testing.assert_allclose(c.axes[0].breakpoints(), [0, 5, 10])
        np.testing.assert_allclose(c.axes[1].breakpoints(), [1, 7])
        # ROW_DIR: X fastest -> element (i, j) at j * nx + i
        assert c.element_offset((1, 0)) == 2 and c.element_offset((0, 1)) == 6
        assert c.encode(11.0) == (2).to_bytes(2, "big", signed=True)  # phys = 0.5 raw + 10
        with pytest.raises(A2lUnsupportedError) as e:
            a.characteristic("StdCurve")
        assert "StdCurve" in str(e.value)
        with pytest.raises(A2lNotFoundError):
            _ = a.can  # no IF_DATA XCP


def test_edges_from_breakpoints():
    assert edges_from_breakpoints([1000, 2000, 4000]) == [1500, 3000]
    with pytest.raises(ValueError):
        edges_from_breakpoints([1, 1])


def _reference_stuff_count(bits):
    out, run, last = [], 0, None
    for b in bits:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            out.append(1 - b)
            last, run = 1 - b, 1
    return len(out) - len(bits)


@pytest.mark.parametrize("can_id,ext,data", [(0x1E000101, True, bytes(8)), (0x1E000102, True, b"\xff"),
                                             (0x7FF, False, bytes(8)), (0x0C0, False, b"\x12\x34"),
                                             (0x0, False, b""),
                                             (0x1E000101, True, b"\xf6\x00\x00\x00\x00\x00\x01\x00")])
def test_frame_bits_against_an_independent_stuffer(can_id, ext, data):
    section = stuffed_section(can_id, ext, data)
    assert len(section) == (54 if ext else 34) + 8 * len(data)
    bits = frame_bits(can_id, ext, data)
    assert bits == len(section) + _reference_stuff_count(section) + 13
    assert (67 if ext else 47) + 8 * len(data) <= bits <= worst_case_bits(ext, len(data))


def test_worst_cases_are_the_textbook_figures():
    assert worst_case_bits(False, 8) == 135 and worst_case_bits(True, 8) == 160
    assert frame_bits(0x7FF, False, bytes(8)) > 111


def test_a2l_with_syntax_errors_is_refused_with_the_parser_position(tmp_path, capfd):
    bad = tmp_path / "bad.a2l"
    bad.write_text(SMALL.replace("RL_ROW 0 CM_Lin -100 100", "RL_ROW CM_Lin -100 100"))
    with pytest.raises(A2lError) as e:
        A2l(bad, cache_dir=tmp_path / "cache")
    msg = str(e.value)
    assert str(bad) in msg and "syntax" in msg and "MaxDiff" in msg
    out, err = capfd.readouterr()
    assert "a2lparser" not in out + err  # the parser's own output is captured, not printed
    assert not list((tmp_path / "cache").glob("*/bad.a2ldb"))  # nothing half-parsed is cached
