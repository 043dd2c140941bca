"""docs/ecu-message.md: its example J1939 configuration is what check-config passes, against the
example engine DBC (tests/data/j1939-engine.dbc) and the shipped trim message."""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import ROOT, subprocess_env

from railcal.config import load_config
from railcal.daemon.preflight import preflight

DOC = ROOT / "docs" / "ecu-message.md"
ENGINE_DBC = ROOT / "tests" / "data" / "j1939-engine.dbc"


def doc_config(tmp_path, drop: str | None = None):
    text = re.search(r"```toml\n(.*?)```", DOC.read_text(), re.S).group(1)
    text = text.replace("/etc/railcal/engine.dbc", str(ENGINE_DBC))
    text = text.replace('directory = "/var/lib/railcal"', f'directory = "{tmp_path / "state"}"')
    if drop:
        text = re.sub(rf"(?m)^{re.escape(drop)}\n", "", text)
    path = tmp_path / "j1939.toml"
    path.write_text(text)
    return path


def test_the_example_config_passes_check_config(tmp_path):
    path = doc_config(tmp_path)
    pre = preflight(load_config(path), path.parent)
    assert pre.codec.warnings == []
    assert pre.route.target == "INJ_TRIM.InjQtyTrim"
    assert pre.codec.counter_wrap("cycle_counter") == 256  # the 8-bit counter of PROP_ENGINE
    # every J1939 input matched by PGN, whatever the sender's address
    dec = pre.codec.lookup(0x0CF00400, True)  # EEC1 from the engine ECU at SA 0x00
    assert dec is not None and dec.message.name == "EEC1"
    r = subprocess.run([sys.executable, "-m", "railcal.cli.app", "check-config", str(path)], capture_output=True,
                       text=True, env=subprocess_env(), timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_without_j1939_the_null_address_hint_names_file_and_message(tmp_path):
    path = doc_config(tmp_path)
    path.write_text(path.read_text().replace("j1939 = true\n", ""))
    pre = preflight(load_config(path), path.parent)
    assert any("j1939-engine.dbc" in w and "EEC1" in w and "0xFE" in w for w in pre.codec.warnings)
    assert not any("AT1IG1" in w for w in pre.codec.warnings)  # its ID carries the sensor's SA 0x51
