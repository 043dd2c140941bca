"""[output.xcp] and the XCP keys of [inputs.X]: validation, the input-source rule, seed & key plug-ins,
and check_xcp_config against the shipped A2L and small variants of it (no bus)."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError, model_validator

from railcal.config import CellsSection, InputSpec
from railcal.errors import ConfigError
from railcal.settings import Strict, load_toml_model
from railcal.xcp.a2l import A2l
from railcal.xcp.settings import (
    LibrarySeedKey,
    SeedKeySection,
    XcpInputSpec,
    XcpSection,
    a2l_path,
    check_xcp_config,
    expected_edges,
    input_source,
    load_a2l,
    load_seed_key,
)
from railcal.xcp.source import xcp_inputs

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"
MAP_CELLS = CellsSection(speed_edges_rpm=[1500, 2500, 3500], fuel_edges_mg=[15, 25, 35])
ONE_CELL = CellsSection()

EXTRA = """
    /begin CHARACTERISTIC Test_ThetaRam "theta in measurement RAM (no pages)"
      VALUE 0x00020018 RL_UWORD 0 CM_Theta 0.5 1.5
    /end CHARACTERISTIC
    /begin CHARACTERISTIC Test_ThetaConst "theta in the CONST segment, not marked READ_ONLY"
      VALUE 0x00018002 RL_UWORD 0 CM_Theta 0.5 1.5
    /end CHARACTERISTIC
    /begin CHARACTERISTIC Test_FixMap "3 x 3 map on fixed axes: speed x fuel"
      MAP 0x00020020 RL_MAP_UWORD 0 CM_Theta 0.5 1.5
      /begin AXIS_DESCR FIX_AXIS Eng_Speed CM_RpmAxis 3 0 6000
        /begin FIX_AXIS_PAR_LIST 1000 2000 3000 /end FIX_AXIS_PAR_LIST
      /end AXIS_DESCR
      /begin AXIS_DESCR FIX_AXIS Eng_FuelDesired CM_Mg 3 0 200
        /begin FIX_AXIS_PAR_LIST 1000 2000 3000 /end FIX_AXIS_PAR_LIST
      /end AXIS_DESCR
    /end CHARACTERISTIC
    /begin CHARACTERISTIC Test_SwappedMap "2 x 2 map: fuel (X) x speed (Y)"
      MAP 0x00020032 RL_MAP_UWORD 0 CM_Theta 0.5 1.5
      /begin AXIS_DESCR FIX_AXIS Eng_FuelDesired CM_Mg 2 0 200
        /begin FIX_AXIS_PAR_LIST 1000 2000 /end FIX_AXIS_PAR_LIST
      /end AXIS_DESCR
      /begin AXIS_DESCR FIX_AXIS Eng_Speed CM_RpmAxis 2 0 6000
        /begin FIX_AXIS_PAR_LIST 1000 2000 /end FIX_AXIS_PAR_LIST
      /end AXIS_DESCR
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


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ECU_A2L, cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


@pytest.fixture(scope="module")
def variant(tmp_path_factory):
    d = tmp_path_factory.mktemp("variant")
    group = "    /begin GROUP InjectorCorrection"
    text = ECU_A2L.read_text().replace(group, EXTRA + group)
    (d / "variant.a2l").write_text(text)
    with A2l(d / "variant.a2l", cache_dir=d / "cache") as a:
        yield a


def sec(characteristic: str = "InjCorr_Theta", **kw) -> XcpSection:
    return XcpSection(a2l="builtin:railcal-ecu.a2l", characteristic=characteristic, **kw)


# --------------------------------------------------------------------------- models

def test_section_defaults_and_unknown_keys(tmp_path):
    s = sec()
    assert (s.timeout_ms, s.connect_retries, s.reconnect_backoff_s, s.on_stop, s.neutral, s.readback) == \
        (100.0, 1, (0.2, 5.0), "neutral", 1.0, "short_upload")
    assert sec(neutral="InjCorr_Theta_Neutral").neutral == "InjCorr_Theta_Neutral"

    class Output(Strict):
        xcp: XcpSection

    class Top(Strict):
        output: Output

    f = tmp_path / "c.toml"
    f.write_text('[output.xcp]\na2l = "x.a2l"\ncharacteristic = "T"\ntimeout = 5\n'
                 '[output.xcp.seed_key]\npython = "m:f"\nlibrary = "k.so"\n')
    with pytest.raises(ConfigError) as e:
        load_toml_model(Top, f)
    text = str(e.value)
    assert "output.xcp.timeout: unknown key" in text
    assert "output.xcp.seed_key: give exactly one of 'python' and 'library'" in text


@pytest.mark.parametrize("kw, words", [
    ({"reconnect_backoff_s": (2.0, 1.0)}, "first <= longest"),
    ({"reconnect_backoff_s": (0.0, 1.0)}, "0.01 <= first"),
    ({"on_stop": "nothing"}, "neutral"),
    ({"neutral": 0.0}, "positive"),
    ({"neutral": " "}, "VALUE characteristic name"),
    ({"readback": "read"}, "short_upload"),
    ({"timeout_ms": 0}, "greater than 0"),
    ({"connect_retries": -1}, "greater than or equal to 0"),
    ({"readback_clear_writes": 0}, "greater than or equal to 1"),
])
def test_section_refuses(kw, words):
    with pytest.raises(ValidationError) as e:
        sec(**kw)
    assert words in str(e.value)


def test_seed_key_section():
    assert SeedKeySection(python="keys:compute").same_bit_width is True
    for kw in ({}, {"python": "m:f", "library": "k.so"}):
        with pytest.raises(ValidationError, match="exactly one"):
            SeedKeySection(**kw)
    with pytest.raises(ValidationError, match="module:function"):
        SeedKeySection(python="keys")


def test_xcp_input_keys_and_the_source_rule():
    s = XcpMappedInputSpec(a2l_measurement="Eng_Speed", mode="poll", poll_ms=50)
    assert input_source(s) == "xcp" and s.poll_ms == 50 and s.event is None
    assert input_source(XcpMappedInputSpec(message="ECU_Engine", signal="EngineSpeed")) == "dbc"
    assert input_source(XcpMappedInputSpec(value=1.0)) == "value"
    assert XcpMappedInputSpec(a2l_measurement="Eng_Speed", event="Cycle").mode == "daq"
    for spec in (s, XcpMappedInputSpec(a2l_measurement="Eng_Speed", event="Cycle"),
                 XcpMappedInputSpec(message="ECU_Engine", signal="EngineSpeed")):  # a dump validates again
        assert XcpMappedInputSpec.model_validate(spec.model_dump()) == spec
    cases = [({"message": "M", "signal": "S", "a2l_measurement": "X"}, "got dbc and xcp"),
             ({"value": 1.0, "a2l_measurement": "X"}, "got value and xcp"),
             ({}, "none given"),
             ({"message": "M"}, "give both message and signal"),
             ({"message": "M", "signal": "S", "mode": "poll"}, "mode: only for an input with a2l_measurement"),
             ({"value": 1.0, "event": 0, "poll_ms": 5}, "event, poll_ms: only for"),
             ({"a2l_measurement": "X", "mode": "poll", "event": "Cycle"}, "event only applies to mode = 'daq'"),
             ({"a2l_measurement": "X", "poll_ms": 10}, "poll_ms only applies to mode = 'poll'"),
             ({"a2l_measurement": "X", "mode": "stream"}, "'daq' or 'poll'"),
             ({"a2l_measurement": "X", "oops": 1}, "Extra inputs are not permitted")]
    for kw, words in cases:
        with pytest.raises(ValidationError) as e:
            XcpMappedInputSpec(**kw)
        assert words in str(e.value), (kw, str(e.value))


# --------------------------------------------------------------------------- check_xcp_config

def test_shipped_a2l_value_and_map_configurations_are_clean(a2l):
    assert check_xcp_config(sec(), a2l, ONE_CELL, theta_bounds=(0.8, 1.25)) == []
    assert check_xcp_config(sec(neutral="InjCorr_Theta_Neutral", on_stop="reference_page"), a2l, MAP_CELLS) == []
    assert check_xcp_config(sec("InjCorr_ThetaMap"), a2l, MAP_CELLS, theta_bounds=(0.8, 1.25)) == []


def test_characteristic_problems_are_named(a2l, variant):
    (p,) = check_xcp_config(sec("InjCorr_Thetta"), a2l, ONE_CELL)
    assert p.startswith("output.xcp.characteristic:") and "no such CHARACTERISTIC" in p and "InjCorr_ThetaMap" in p
    ro, seg = check_xcp_config(sec("InjCorr_Theta_Neutral"), a2l, ONE_CELL)
    assert ro == "output.xcp.characteristic: InjCorr_Theta_Neutral is READ_ONLY" and "CONST (FLASH)" in seg
    (p,) = check_xcp_config(sec("Test_ThetaConst"), variant, ONE_CELL)
    assert "MEMORY_SEGMENT CONST (FLASH), which XCP cannot write" in p
    (p,) = check_xcp_config(sec("Test_ThetaRam", on_stop="reference_page"), variant, ONE_CELL)
    assert p.startswith("output.xcp.on_stop:") and "MEMORY_SEGMENT MEAS" in p
    (p,) = check_xcp_config(sec(), a2l, ONE_CELL, theta_bounds=(0.4, 1.25))
    assert "learning.theta_min/theta_max [0.4, 1.25]" in p and "[0.5, 1.5]" in p
    (p,) = check_xcp_config(sec(neutral=1.6), a2l, ONE_CELL)
    assert p.startswith("output.xcp.neutral:") and "outside limits" in p
    (p,) = check_xcp_config(sec(neutral="InjCorr_ThetaMap"), a2l, ONE_CELL)
    assert "output.xcp.neutral: InjCorr_ThetaMap is a MAP, need a VALUE" == p
    (p,) = check_xcp_config(sec(neutral="Nope"), a2l, ONE_CELL)
    assert p.startswith("output.xcp.neutral:") and "Nope" in p
    assert check_xcp_config(sec("Nope"), a2l, ONE_CELL, route="bench") == []  # not on the XCP route
    (p,) = check_xcp_config(sec(cycle_ref_characteristic="InjCorr_ThetaBE"), a2l, ONE_CELL)
    assert p == ("output.xcp.cycle_ref_characteristic: InjCorr_ThetaBE must be a writable integer VALUE "
                 "(is VALUE FLOAT32_IEEE)")
    (p,) = check_xcp_config(sec(cycle_ref_characteristic="Nope"), a2l, ONE_CELL)
    assert p.startswith("output.xcp.cycle_ref_characteristic:") and "no such CHARACTERISTIC" in p


def test_map_in_ecu_memory_cells_are_checked_by_count(a2l):
    (p,) = check_xcp_config(sec("InjCorr_ThetaMap"), a2l, ONE_CELL)
    assert "4 x 4 breakpoints" in p and "InjCorr_SpeedAxis" in p and "at each connect" in p
    assert "3 speed_edges_rpm and 3 fuel_edges_mg" in p and "it has 0 and 0" in p


def test_map_on_fixed_axes_cells_must_be_the_midpoints(variant):
    good = CellsSection(speed_edges_rpm=[1500, 2500], fuel_edges_mg=[15, 25])
    assert check_xcp_config(sec("Test_FixMap"), variant, good) == []
    (p,) = check_xcp_config(sec("Test_FixMap"), variant, CellsSection(speed_edges_rpm=[2000], fuel_edges_mg=[15, 25]))
    assert "breakpoints [1000, 2000, 3000] x [10, 20, 30]" in p
    assert "speed_edges_rpm = [1500, 2500] and fuel_edges_mg = [15, 25]" in p and "[cells] has [2000] and [15, 25]" in p
    (p,) = check_xcp_config(sec("Test_SwappedMap"), variant, ONE_CELL)
    assert "X = engine speed and Y = fuel demand" in p and "X = fuel, Y = speed" in p


def test_expected_edges_are_in_rpm_and_mg(variant, a2l):
    c = variant.characteristic("Test_FixMap")
    assert expected_edges(c, [ax.breakpoints() for ax in c.axes]) == ([1500.0, 2500.0], [15.0, 25.0])
    assert expected_edges(a2l.characteristic("InjCorr_Theta"), []) == ([], [])
    m = a2l.characteristic("InjCorr_ThetaMap")
    with pytest.raises(ConfigError, match="strictly increasing"):
        expected_edges(m, [[1000, 1000, 2000, 3000], [10, 20, 30, 40]])


def test_inputs_over_xcp_are_checked(a2l):
    def spec(**kw):
        return XcpMappedInputSpec(**kw)

    good = {"engine_speed": spec(a2l_measurement="Eng_Speed"),
            "rail_pressure": spec(a2l_measurement="Rail_Pressure", event="10ms"),
            "intake_temp": spec(a2l_measurement="Intake_Temp", mode="poll"),
            "exhaust_o2": spec(a2l_measurement="Lambda", quantity="lambda"),
            "cycle_counter": spec(a2l_measurement="Eng_CycleCounter"),
            "exhaust_pressure": spec(message="ECU_Exhaust", signal="ExhPressure")}
    assert check_xcp_config(sec(), a2l, ONE_CELL, good) == []
    bad = {"engine_speed": spec(a2l_measurement="Eng_Sped"),
           "intake_pressure": spec(a2l_measurement="Eng_Speed"),
           "cycle_counter": spec(a2l_measurement="Intake_O2"),
           "fuel_desired": spec(a2l_measurement="Eng_FuelDesired", event="10ms"),
           "rail_pressure": spec(a2l_measurement="Rail_Pressure", event="Crank"),
           "intake_temp": spec(a2l_measurement="Intake_Temp", unit="bar", mode="poll")}
    problems = check_xcp_config(sec(), a2l, ONE_CELL, bad)
    text = "\n".join(problems)
    assert len(problems) == 6, text
    assert "inputs.engine_speed.a2l_measurement:" in text and "Eng_Sped" in text
    assert "inputs.intake_pressure.unit: A2L MEASUREMENT Eng_Speed: unit 'rpm' is a speed, expected a pressure" in text
    assert "inputs.cycle_counter.a2l_measurement: Intake_O2 is FLOAT32_IEEE; cycle_counter needs an integer" in text
    assert "inputs.fuel_desired.event: Eng_FuelDesired allows DAQ on events [0], not 10ms (1)" in text
    assert "inputs.rail_pressure.event:" in text and "Crank" in text and "'Cycle', '10ms'" in text
    assert "inputs.intake_temp.unit: A2L MEASUREMENT Intake_Temp: unit 'bar' is a pressure" in text


def test_xcp_inputs_resolve_units_bounds_and_timeouts(a2l):
    inputs = xcp_inputs({"engine_speed": XcpMappedInputSpec(a2l_measurement="Eng_Speed"),
                         "rail_pressure": XcpMappedInputSpec(a2l_measurement="Rail_Pressure", event="10ms",
                                                             max=2e8),
                         "intake_temp": XcpMappedInputSpec(a2l_measurement="Intake_Temp", mode="poll", poll_ms=40),
                         "exhaust_o2": XcpMappedInputSpec(a2l_measurement="Lambda", quantity="lambda",
                                                          timeout_ms=300),
                         "lambda_state": XcpMappedInputSpec(a2l_measurement="Lambda_State"),
                         "intake_o2": XcpMappedInputSpec(value=0.21)}, a2l)
    assert set(inputs) == {"engine_speed", "rail_pressure", "intake_temp", "exhaust_o2", "lambda_state"}
    sp, rail, temp, o2, state = (inputs[n] for n in ("engine_speed", "rail_pressure", "intake_temp", "exhaust_o2",
                                                     "lambda_state"))
    assert (sp.mode, sp.event.short_name, sp.channel.timeout_s, sp.channel.max_rate) == ("daq", "Cycle", 0.5, 6000.0)
    assert (rail.event.short_name, rail.channel.timeout_s, rail.channel.hi) == ("10ms", pytest.approx(0.05), 2e8)
    assert rail.channel.convert(150.0) == pytest.approx(150e6)  # MPa -> Pa
    assert (temp.mode, temp.poll_s, temp.channel.timeout_s) == ("poll", 0.04, pytest.approx(0.2))
    assert temp.channel.convert(40.0) == pytest.approx(313.15) and (temp.channel.lo, temp.channel.hi) == (230.0, 430.0)
    assert o2.channel.timeout_s == 0.3 and o2.channel.convert(0.9) == 0.0 and o2.channel.convert(2.0) > 0.1
    assert state.channel.convert(2.0) == 2.0
    with pytest.raises(ConfigError, match="inputs.engine_speed.event: Eng_Speed allows DAQ on events"):
        xcp_inputs({"engine_speed": XcpMappedInputSpec(a2l_measurement="Eng_Speed", event="10ms")}, a2l)
    with pytest.raises(ConfigError, match="inputs.intake_pressure.unit"):
        xcp_inputs({"intake_pressure": XcpMappedInputSpec(a2l_measurement="Lambda")}, a2l)


def test_missing_xcp_on_can_is_reported(tmp_path):
    text = ECU_A2L.read_text()
    start, end = text.index("      /begin XCP_ON_CAN"), text.index("/end XCP_ON_CAN") + len("/end XCP_ON_CAN")
    (tmp_path / "nocan.a2l").write_text(text[:start] + text[end:])
    with A2l(tmp_path / "nocan.a2l", cache_dir=tmp_path / "cache") as a:
        (p,) = check_xcp_config(sec(), a, ONE_CELL)
    assert p.startswith("output.xcp.a2l:") and "XCP_ON_CAN" in p and "CAN identifiers" in p


# --------------------------------------------------------------------------- files and plug-ins

def test_a2l_path_and_load(tmp_path):
    assert a2l_path(sec()) == ECU_A2L or a2l_path(sec()).read_bytes() == ECU_A2L.read_bytes()
    rel = XcpSection(a2l="ecu/x.a2l", characteristic="T")
    assert a2l_path(rel, tmp_path) == tmp_path / "ecu" / "x.a2l"
    with pytest.raises(ConfigError) as e:
        load_a2l(rel, tmp_path)
    assert str(e.value).startswith("output.xcp.a2l: ") and "cannot read" in str(e.value)


def test_seed_key_plugins_load_or_name_the_problem(tmp_path):
    (tmp_path / "keys.py").write_text("def key(resource, seed):\n    return bytes(reversed(seed))\n")
    fn = load_seed_key(SeedKeySection(python="keys.py:key"), tmp_path)
    assert fn(1, b"\x01\x02") == b"\x02\x01"
    assert load_seed_key(SeedKeySection(python="hmac:compare_digest"), tmp_path) is __import__("hmac").compare_digest
    (tmp_path / "broken.py").write_text("import no_such_module_here\n")
    for ref, words in (("no_such_pkg.keys:key", "cannot import 'no_such_pkg.keys': ModuleNotFoundError"),
                       ("keys.py:nokey", "has no function 'nokey'"),
                       ("missing.py:key", "missing.py: no such file"),
                       ("broken.py:key", "ModuleNotFoundError")):
        with pytest.raises(ConfigError) as e:
            load_seed_key(SeedKeySection(python=ref), tmp_path)
        assert str(e.value).startswith("output.xcp.seed_key.python: ") and words in str(e.value), str(e.value)
    with pytest.raises(ConfigError, match="output.xcp.seed_key.library: .*libnone.so: no such file"):
        load_seed_key(SeedKeySection(library="libnone.so"), tmp_path)
    (tmp_path / "libsk.so").write_bytes(b"")
    lib = load_seed_key(SeedKeySection(library="libsk.so", same_bit_width=False), tmp_path)
    assert isinstance(lib, LibrarySeedKey) and lib.path == tmp_path / "libsk.so" and not lib.same_bit_width


def test_check_config_reports_a_seed_key_that_does_not_load(a2l, tmp_path):
    s = sec(seed_key={"python": "nowhere:key"})
    (p,) = check_xcp_config(s, a2l, ONE_CELL, base_dir=tmp_path)
    assert p.startswith("output.xcp.seed_key.python: cannot import 'nowhere'")


def test_models_are_pydantic_strict():
    for model in (XcpSection, SeedKeySection, XcpInputSpec):
        assert issubclass(model, BaseModel) and model.model_config["extra"] == "forbid"
