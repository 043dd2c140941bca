"""Configuration errors name the key and the reason, in the library (ConfigError) and in
``railcal check-config`` (exit 2, message on stderr, no traceback)."""

from __future__ import annotations

import os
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


# -- issue 15: what run cannot use is refused by the schema, naming the key -----------------------------------

def _bool_keys(model: type, prefix: str = "") -> list[tuple[str, type]]:
    """Every boolean key of a section model (and of its sub-sections), dotted, with its section model."""
    from typing import get_args

    from pydantic import BaseModel

    from railcal.settings import _plain_types

    out = []
    for name, f in model.model_fields.items():
        kinds = _plain_types(f.annotation)
        if bool in kinds:
            out.append((prefix + name, model))
        for sub in kinds | set(get_args(f.annotation)):
            if isinstance(sub, type) and issubclass(sub, BaseModel):
                out.extend(_bool_keys(sub, f"{prefix}{name}."))
    return out


def test_every_boolean_key_refuses_a_string():
    """pydantic's lax mode would read "yes"/"off"/1 as booleans: every boolean key of the daemon's
    configuration and of a scenario refuses them, naming the key (found by walking the models)."""
    from railcal.scenario import Scenario

    keys = _bool_keys(DaemonConfig) + _bool_keys(Scenario)
    names = {k for k, _ in keys}
    assert {"bus.fd", "bus.kernel_filters", "learning.overrun_adaptation", "learning.allow_outside_criterion",
            "output.e2e", "learning.diagnostic"} <= names, names
    for dotted, model in keys:
        field = dotted.rsplit(".", 1)[-1]
        for bad in ("yes", "off", 1, "true"):
            with pytest.raises(Exception) as exc:
                model.model_validate({field: bad})
            assert f"{field}\n  Value error, must be true or false (a TOML boolean), got {bad!r}" in str(exc.value), \
                (dotted, bad, str(exc.value))


@pytest.mark.parametrize("line, words", [
    ('fd = "yes"', "bus.fd: must be true or false (a TOML boolean), got 'yes'"),
    ("fd = 1", "bus.fd: must be true or false (a TOML boolean), got 1"),
    ("bitrate = true", "bus.bitrate: must be a number, got the boolean true"),
])
def test_strict_booleans_in_a_file(tmp_path, line, words):
    path = write(tmp_path, "b", set_in_section(replace(BASE, "bitrate = 500000", ""), "bus", line))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert f"{path}: {words}" in str(exc.value)


def test_plausibility_bounds_must_leave_room(tmp_path):
    ok = write(tmp_path, "ok", set_in_section(BASE, "inputs.intake_temp", "min = 250.0\nmax = 400.0"))
    assert load_config(ok).inputs["intake_temp"].max == 400.0
    for lines, words in [("min = 400.0\nmax = 300.0", "inputs.intake_temp: plausibility min (400) must be below max (300)"),
                         ("min = 300.0\nmax = 300.0", "inputs.intake_temp: plausibility min (300) must be below max (300)"),
                         ("max = 200.0", "intake_temp.max: 200 (SI) leaves no plausible value against the default min 230"),
                         ("min = 500.0", "intake_temp.min: 500 (SI) leaves no plausible value against the default max 430")]:
        path = write(tmp_path, "bad", set_in_section(BASE, "inputs.intake_temp", lines))
        with pytest.raises(ConfigError) as exc:
            load_config(path)
        assert words in str(exc.value), str(exc.value)


def test_theta_bounds_must_differ(tmp_path):
    path = write(tmp_path, "t", replace(replace(BASE, "theta_min = 0.8", "theta_min = 1.0"), "theta_max = 1.25",
                                        "theta_max = 1.0"))
    with pytest.raises(ConfigError, match=r"learning: theta_min \(1\) must be below theta_max \(1\)"):
        load_config(path)


def test_the_cell_grid_is_bounded(tmp_path):
    from railcal.settings import MAX_CELLS, CellsSection

    assert CellsSection(speed_edges_rpm=[1000.0 + i for i in range(15)],
                        fuel_edges_mg=[1.0 + i for i in range(15)]).count == MAX_CELLS == 256
    with pytest.raises(Exception, match="16 x 17 = 272 cells: at most 256"):
        CellsSection(speed_edges_rpm=[1000.0 + i for i in range(15)], fuel_edges_mg=[1.0 + i for i in range(16)])
    # a 50 MB grid is refused by its edge count (and quickly), in the file as in the model
    edges = ", ".join(f"{1000 + i * 0.01:.2f}" for i in range(300_000))
    path = write(tmp_path, "huge", BASE + f"\n[cells]\nspeed_edges_rpm = [{edges}]\n")
    assert path.stat().st_size > 2_000_000
    with pytest.raises(ConfigError, match=r"cells.speed_edges_rpm: 300000 edges: at most 255"):
        load_config(path)


def test_record_section_documents_mf4_segments():
    from railcal.config import RecordSection
    from railcal.daemon.recorder import MF4_SEGMENT_S

    f = RecordSection.model_fields
    assert ".mf4" in f["frames"].description and "segment_s" in f["frames"].description
    assert f"default {MF4_SEGMENT_S:g} s" in f["segment_s"].description
    assert RecordSection(segment_s=2.0).segment_s == 2.0
    with pytest.raises(Exception, match="segment_s"):
        RecordSection(segment_s=0.0)


# -- reading TOML: every failure is a ConfigError naming the file ---------------------------------------

BAD_DIR = BENCH_TOML.parents[1] / "tests" / "data" / "bad"


@pytest.mark.parametrize("name, words", [
    ("latin1.toml", "not UTF-8 text (byte 0xe9"),
    ("directory.toml", "is a directory, not a TOML file"),
    ("deep-array.toml", "nested too deeply to read"),
    ("syntax.toml", "TOML syntax error"),
    ("missing.toml", "file not found"),
])
def test_the_toml_loader_names_file_and_reason(name, words):
    """railcal.settings.load_toml_model itself (the daemon, scenarios and every command use it)."""
    from railcal.scenario import Scenario
    from railcal.settings import load_toml_model

    path = BAD_DIR / name
    for model in (DaemonConfig, Scenario):
        with pytest.raises(ConfigError) as exc:
            load_toml_model(model, path)
        assert str(exc.value).startswith(f"{path}: ") and words in str(exc.value), str(exc.value)
        assert "\n" not in str(exc.value)


def test_an_unreadable_file_is_a_config_error(tmp_path):
    from railcal.settings import read_toml

    candidates = []
    if os.geteuid() != 0:
        p = tmp_path / "secret.toml"
        p.write_text("[bus]\n")
        p.chmod(0)
        candidates.append(p)
    if Path("/proc/sys/vm/compact_memory").exists():  # write-only even for root
        candidates.append(Path("/proc/sys/vm/compact_memory"))
    if not candidates:
        pytest.skip("no unreadable file available")
    for p in candidates:
        with pytest.raises(ConfigError, match=rf"^{re.escape(str(p))}: permission denied"):
            read_toml(p)
        r = CliRunner().invoke(app, ["check-config", str(p)])  # typer's own readability check, or ours
        assert r.exit_code == 2 and ("readable" in r.stderr or "permission denied" in r.stderr), r.stderr
        assert "Traceback" not in r.output


def test_a_negative_scenario_seed_is_refused_by_the_model(tmp_path):
    from importlib import resources

    from railcal.scenario import load_scenario as load

    text = (resources.files("railcal.scenarios") / "paper-case1.toml").read_text()
    p = tmp_path / "s.toml"
    p.write_text(re.sub(r"(?m)^seed\s*=.*$", "", text).replace("name =", "seed = -1\nname =", 1))
    with pytest.raises(ConfigError, match=r"s.toml: seed: Input should be greater than or equal to 0"):
        load(p)


# -- check-config --show ------------------------------------------------------------------------------------

SHIPPED_CONFIGS = [BENCH_TOML, BENCH_TOML.parents[1] / "tests" / "data" / "demo-case1.toml",
                   BAD_DIR / "valid-base.toml"]


@pytest.mark.parametrize("path", SHIPPED_CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_pass_and_show_their_effective_configuration(path, tmp_path):
    import json
    import tomllib

    r = CliRunner().invoke(app, ["check-config", str(path)])
    assert r.exit_code == 0, r.stderr
    assert "criterion (54')    holds at" in r.stdout
    assert all(ln.startswith("warning: ") for ln in r.stderr.splitlines()), r.stderr
    shown = CliRunner().invoke(app, ["check-config", str(path), "--show"])
    assert shown.exit_code == 0, shown.stderr
    effective = tomllib.loads(shown.stdout)
    cfg = load_config(path)
    again = DaemonConfig.model_validate(effective)
    assert again == cfg  # the same configuration ...
    assert again.model_dump(mode="json") == cfg.model_dump(mode="json")
    for section in ("bus", "output", "learning", "guard", "model", "engine", "record", "state", "log", "cycle"):
        assert f"\n[{section}]\n" in shown.stdout  # ... with every section and default written out
    assert "theta_period_ms = " in shown.stdout and "allow_outside_criterion = false" in shown.stdout
    assert "# cycles_csv: not set" in shown.stdout
    # the shown text is itself a configuration check-config passes (relative paths resolved alike)
    copy = path.parent / f".shown-{os.getpid()}.toml" if path.parent == BAD_DIR else tmp_path / "shown.toml"
    try:
        copy.write_text(shown.stdout)
        assert CliRunner().invoke(app, ["check-config", str(copy)]).exit_code == 0
    finally:
        copy.unlink(missing_ok=True)
    j = CliRunner().invoke(app, ["check-config", str(path), "--show", "--json"])
    assert j.exit_code == 0, j.stderr
    doc = json.loads(j.stdout)
    assert doc["effective"] == cfg.model_dump(mode="json") and doc["valid"] is True
    assert doc["criterion"]["holds"] is True and doc["criterion"]["points_checked"] >= 9
    plain = json.loads(CliRunner().invoke(app, ["check-config", str(path), "--json"]).stdout)
    assert "effective" not in plain


def test_show_as_a_real_process(tmp_path):
    import tomllib

    p = subprocess.run(["railcal", "check-config", str(BENCH_TOML), "--show"], capture_output=True, text=True,
                       timeout=120, env=subprocess_env())
    assert p.returncode == 0, p.stderr
    assert DaemonConfig.model_validate(tomllib.loads(p.stdout)) == load_config(BENCH_TOML)
    assert "warning:" in p.stderr and "6.4 L V8" in p.stderr  # the default-engine warning stays on stderr


def test_toml_text_round_trips_awkward_values():
    import tomllib

    from railcal.tomltext import dumps

    doc = {"a": 1, "b": -0.5, "c": "q\"uote\\ \u00e9\n", "d": [1.5, 2.0], "e": None, "f": True, "g": {},
           "h": {"x y": {"k": 1}, "z": [{"p": 1, "q": None}]}, "i": float("inf")}
    back = tomllib.loads(dumps(doc))
    assert back == {"a": 1, "b": -0.5, "c": "q\"uote\\ \u00e9\n", "d": [1.5, 2.0], "f": True, "g": {},
                    "h": {"x y": {"k": 1}, "z": [{"p": 1}]}, "i": float("inf")}
