"""Configuration errors name the key and the reason, in the library (ConfigError) and in
``railcal check-config`` (exit 2, message on stderr, no traceback)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from conftest import BENCH_TOML, FrameFactory, squash, subprocess_env
from typer.testing import CliRunner

from railcal.cli.app import app
from railcal.codec.inputs import InputCodec
from railcal.config import DaemonConfig, load_config
from railcal.daemon.assembler import CycleAssembler
from railcal.daemon.preflight import preflight
from railcal.errors import ConfigError
from railcal.scenario import load_scenario
from railcal.sim.demo import EXHAUST_O2_CONCENTRATION, config_for_scenario

BASE = BENCH_TOML.read_text()


def drop_section(text: str, header: str) -> str:
    out = re.sub(rf"^\[{re.escape(header)}\]\n(?:(?!\[).*\n)*", "", text, flags=re.M)
    assert out != text, header
    return out


def set_in_section(text: str, header: str, line: str) -> str:
    marker = f"[{header}]\n"
    assert marker in text, header
    return text.replace(marker, marker + line + "\n", 1)


def replace(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


# name -> (config text, fragments the message must contain)
LOAD_ERRORS = {
    "unknown_key": (set_in_section(BASE, "bus", 'chanel = "x"'), ["bus.chanel", "unknown key"]),
    "missing_input": (drop_section(BASE, "inputs.intake_temp"), ["inputs", "intake_temp", "missing"]),
    "wrong_dimension": (set_in_section(BASE, "inputs.intake_temp", 'unit = "kPa"'),
                        ["intake_temp.unit", "'kPa'", "pressure", "expected a temperature"]),
    "unknown_unit": (set_in_section(BASE, "inputs.intake_temp", 'unit = "furlong"'),
                     ["intake_temp.unit", "unknown unit", "furlong"]),
    "unknown_input": (BASE + '\n[inputs.intake_tmp]\nvalue = 300.0\n', ["inputs", "intake_tmp", "unknown input"]),
    "bad_type": (replace(BASE, "bitrate = 500000", 'bitrate = "fast"'), ["bus.bitrate"]),
    "out_of_range": (replace(BASE, "activation_cycles = 110", "activation_cycles = -1"),
                     ["guard.activation_cycles", "greater than or equal to 0"]),
    "quantity_missing": (replace(BASE, 'quantity = "lambda"\n', ""), ["exhaust_o2.quantity", "required"]),
    "unknown_quantity": (replace(BASE, 'quantity = "lambda"', 'quantity = "afr"'),
                         ["inputs.exhaust_o2.quantity"]),
    "counter_needed": (drop_section(BASE, "inputs.cycle_counter"), ["cycle_counter", "counter"]),
    "signal_and_value": (set_in_section(BASE, "inputs.intake_temp", "value = 300.0"),
                         ["inputs.intake_temp", "not both"]),
    "toml_syntax": (BASE + "\n[bus\n", ["TOML syntax error"]),
    "backoff_zero": (set_in_section(BASE, "bus", "reopen_backoff_s = [0.0, 5.0]"),
                     ["bus.reopen_backoff_s", "0.01 <= first <= longest"]),
    "backoff_reversed": (set_in_section(BASE, "bus", "reopen_backoff_s = [5.0, 1.0]"),
                         ["bus.reopen_backoff_s", "0.01 <= first <= longest"]),
    # the engine cycle at which learning starts belongs to a simulation scenario, not to the daemon
    "activation_cycle_is_scenario_only": (set_in_section(BASE, "learning", "activation_cycle = 110"),
                                          ["learning.activation_cycle", "unknown key"]),
    "overrun_adaptation_needs_o2": (set_in_section(BASE, "learning", "overrun_adaptation = true"),
                                    ["overrun_adaptation", "O2 concentration"]),
}

# errors found when the DBC mapping is resolved (railcal.daemon.preflight), not by the schema
CODEC_ERRORS = {
    "signal_not_in_message": (replace(BASE, 'signal = "EngineSpeed"', 'signal = "EngSpeed"'),
                              ["inputs.engine_speed.signal", "EngSpeed", "ECU_Engine"]),
    "dbc_unit_wrong_dimension": (replace(BASE, 'signal = "IntakeTemp"', 'signal = "IntakePressure"'),
                                 ["inputs.intake_temp.unit", "kPa", "expected a temperature"]),
    "j1939_on_11_bit": (set_in_section(BASE, "inputs.cycle_counter", "j1939 = true"),
                        ["inputs.cycle_counter.j1939", "29-bit"]),
    "dbc_missing": (replace(BASE, 'dbc = ["builtin:railcal.dbc"]', 'dbc = ["nothere.dbc"]'),
                    ["dbc", "nothere.dbc", "file not found"]),
    "theta_limits_beyond_signal": (replace(BASE, "theta_max = 1.25", "theta_max = 8.0"),
                                   ["theta_max", "6.5535"]),
    "status_message_lacks_signals": (replace(BASE, 'status_message = "RC_Status"', 'status_message = "ECU_Rail"'),
                                     ["output.status_message", "ECU_Rail", "LearnState"]),
}


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return p


def resolve(path: Path) -> None:
    """What check-config does after loading: resolve the DBC mapping."""
    cfg = load_config(path)
    preflight(cfg, base_dir=path.parent)


def test_the_shipped_bench_config_is_valid():
    cfg = load_config(BENCH_TOML)
    assert cfg.cycle.source == "counter" and "cycle_counter" in cfg.inputs
    resolve(BENCH_TOML)
    result = CliRunner().invoke(app, ["check-config", str(BENCH_TOML)])
    assert result.exit_code == 0, result.output


def test_the_bench_counter_completes_a_cycle_with_its_own_frame_speed_and_fuel(bench_db):
    # the ECU_Engine frame that carries a new counter value carries the new cycle's speed and fuel
    # demand; the signals of a frame reach the assembler in the order of [inputs], so the counter
    # is listed after them and the sample it completes holds that frame's values
    cfg = load_config(BENCH_TOML)
    codec = InputCodec(cfg)
    asm = CycleAssembler({n: c.timeout_s for n, c in codec.channels.items()}, codec.fixed, cfg.cycle.source)
    ff = FrameFactory(bench_db)
    samples = []
    for k, (rpm, fuel) in enumerate([(1200.0, 20.0)] * 3 + [(1800.0, 30.0)]):
        for ch, v in codec.decode(ff.frame("ECU_Engine", {"EngineSpeed": rpm, "CycleCounter": k, "FuelDesired": fuel},
                                           t=0.1 * k)):
            sample = asm.update(ch.name, v, 0.1 * k)
            if sample is not None:
                samples.append(sample)
    step = samples[-1]
    assert step.counter == 3 and step.values["engine_speed"] == 1800.0
    assert step.values["fuel_desired"] == pytest.approx(30e-6)


def test_a_scenario_carries_the_daemon_sections_and_the_demo_substitutes_them(tmp_path):
    bench = load_config(BENCH_TOML)
    scn = load_scenario("case2-overrun")
    cfg = config_for_scenario(scn, tmp_path, "virtual", "x")
    assert cfg.learning == scn.learning and cfg.cells == scn.cells and cfg.model == scn.calibrator_model
    assert cfg.guard == scn.calibrator_guard and cfg.guard.activation_cycles == scn.activation_cycle - 10
    assert cfg.engine == scn.engine and cfg.injector == scn.model_injector
    assert (cfg.bus.interface, cfg.bus.channel, cfg.state.directory) == ("virtual", "x", tmp_path)
    # overrun adaptation needs the O2 concentration: the lambda module's O2 signal instead of lambda
    assert cfg.inputs["exhaust_o2"].model_dump(exclude_unset=True) == EXHAUST_O2_CONCENTRATION
    assert bench.inputs["exhaust_o2"].quantity == "lambda"
    rest = {k for k in DaemonConfig.model_fields} - {"learning", "guard", "cells", "model", "engine", "injector",
                                                      "bus", "state", "inputs"}
    for key in rest:
        assert getattr(cfg, key) == getattr(bench, key), key
    assert {k: v for k, v in cfg.inputs.items() if k != "exhaust_o2"} == \
        {k: v for k, v in bench.inputs.items() if k != "exhaust_o2"}
    plain = config_for_scenario(load_scenario("paper-case1"), tmp_path)
    assert plain.inputs == bench.inputs and plain.learning.theta_min == 0.3


@pytest.mark.parametrize("case", sorted(LOAD_ERRORS))
def test_load_errors_name_key_and_reason(tmp_path, case):
    text, fragments = LOAD_ERRORS[case]
    path = write(tmp_path, case, text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    msg = str(exc.value)
    assert str(path) in msg  # which file
    for f in fragments:
        assert f in msg, f"{case}: {f!r} not in {msg!r}"


@pytest.mark.parametrize("case", sorted(CODEC_ERRORS))
def test_mapping_errors_name_key_and_reason(tmp_path, case):
    text, fragments = CODEC_ERRORS[case]
    path = write(tmp_path, case, text)
    with pytest.raises(ConfigError) as exc:
        resolve(path)
    msg = str(exc.value)
    for f in fragments:
        assert f in msg, f"{case}: {f!r} not in {msg!r}"


@pytest.mark.parametrize("case", sorted(LOAD_ERRORS) + sorted(CODEC_ERRORS))
def test_check_config_cli_exits_2_with_the_key_on_stderr(tmp_path, case):
    text, fragments = {**LOAD_ERRORS, **CODEC_ERRORS}[case]
    path = write(tmp_path, case, text)
    result = CliRunner().invoke(app, ["check-config", str(path)])
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    err = squash(result.stderr)
    assert "error:" in err
    for f in fragments:
        assert f in err, f"{case}: {f!r} not in stderr {err!r}"
    assert "Traceback" not in result.output
    assert result.stdout.strip() == ""


@pytest.mark.parametrize("case", ["unknown_key", "missing_input", "wrong_dimension"])
def test_check_config_subprocess_exits_2_without_traceback(tmp_path, case):
    text, fragments = LOAD_ERRORS[case]
    path = write(tmp_path, case, text)
    proc = subprocess.run(["railcal", "check-config", str(path)], capture_output=True, text=True, timeout=60,
                          env=subprocess_env())
    assert proc.returncode == 2, proc.stderr
    err = squash(proc.stderr)
    for f in fragments:
        assert f in err, f"{case}: {f!r} not in stderr {err!r}"
    assert "Traceback" not in proc.stderr
    assert proc.stdout.strip() == ""


# -- regressions: bugs found by these tests, fixed in 2e46ee3 ------------------------------------------

def test_unknown_message_names_the_input_key(tmp_path):
    """An unknown DBC message names the input key (the message used to lack inputs.engine_speed.message)."""
    text = replace(BASE, 'message = "ECU_Engine"\nsignal = "EngineSpeed"',
                   'message = "ECU_Engin"\nsignal = "EngineSpeed"')
    path = write(tmp_path, "unknown_message", text)
    result = CliRunner().invoke(app, ["check-config", str(path)])
    assert result.exit_code == 2
    err = squash(result.stderr)
    assert "ECU_Engin" in err and "not found" in err
    assert "inputs.engine_speed.message" in err


NON_P1_DBC = """\
VERSION ""

NS_ :

BS_:

BU_: ECU

BO_ 256 ODD_Engine: 8 ECU
 SG_ CRC : 0|16@1+ (1,0) [0|65535] "" ECU
 SG_ Counter : 16|4@1+ (1,0) [0|14] "" ECU
 SG_ Speed : 24|16@1+ (0.25,0) [0|16383.75] "rpm" ECU

"""


def test_non_profile1_crc_signal_is_a_config_error(tmp_path):
    """CRC/Counter signals that do not fit profile 1: exit 2 naming the input (was: ValueError traceback, exit 1)."""
    (tmp_path / "odd.dbc").write_text(NON_P1_DBC)
    text = replace(BASE, 'dbc = ["builtin:railcal.dbc"]', 'dbc = ["builtin:railcal.dbc", "odd.dbc"]')
    text = replace(text, 'message = "ECU_Engine"\nsignal = "EngineSpeed"', 'message = "ODD_Engine"\nsignal = "Speed"')
    path = write(tmp_path, "odd", text)
    result = CliRunner().invoke(app, ["check-config", str(path)])
    assert result.exit_code == 2, (result.exit_code, repr(result.exception))
    err = squash(result.stderr)
    assert "inputs.engine_speed" in err and "CRC" in err


def test_j1939_on_the_second_input_of_a_message_is_validated(tmp_path):
    """j1939 = true on a later input of an 11-bit message is an error too (was: silently ignored)."""
    path = write(tmp_path, "j1939_second", set_in_section(BASE, "inputs.engine_speed", "j1939 = true"))
    with pytest.raises(ConfigError, match=r"inputs\.engine_speed\.j1939"):
        resolve(path)
