"""railcal.daemon.preflight: check-config and the daemon refuse the same things, naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from railcal.config import load_config
from railcal.daemon.preflight import preflight
from railcal.daemon.service import Daemon
from railcal.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"


def bench(tmp_path: Path, **updates):
    cfg = load_config(BENCH_TOML)
    cfg = cfg.model_copy(update={"state": cfg.state.model_copy(update={"directory": tmp_path / "state"})})
    for section, values in updates.items():
        cfg = cfg.model_copy(update={section: getattr(cfg, section).model_copy(update=values)})
    return cfg


@pytest.mark.parametrize("section, values, words", [
    ("bus", {"interface": "socketcam"}, ["bus.interface", "'socketcam' is not a python-can interface"]),
    ("record", {"frames": Path("x.mf9")}, ["record.frames", "unsupported suffix '.mf9'"]),
])
def test_what_run_cannot_use_is_refused_by_both(tmp_path, section, values, words):
    cfg = bench(tmp_path, **{section: values})
    with pytest.raises(ConfigError) as exc:
        preflight(cfg, BENCH_TOML.parent, source="bench.toml")
    for w in words:
        assert w in str(exc.value)
    assert str(exc.value).startswith("bench.toml: ")
    with pytest.raises(ConfigError):  # the daemon meets the same check at start instead of retrying forever
        Daemon(cfg, base_dir=BENCH_TOML.parent)


def test_non_physical_fixed_value(tmp_path):
    cfg = load_config(BENCH_TOML)
    inputs = dict(cfg.inputs)
    inputs["exhaust_temp"] = inputs["exhaust_temp"].model_copy(
        update={"message": None, "signal": None, "value": -5000.0, "unit": "K"})
    cfg = cfg.model_copy(update={"inputs": inputs})
    with pytest.raises(ConfigError, match=r"inputs.exhaust_temp.value: -5000 \(SI\) is outside the physical range"):
        preflight(cfg, BENCH_TOML.parent)


@pytest.mark.skipif(__import__("os").geteuid() == 0, reason="root may write anywhere")
def test_unwritable_state_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    with pytest.raises(ConfigError, match="state.directory: .* is not writable"):
        preflight(bench(tmp_path, state={"directory": ro / "state"}), BENCH_TOML.parent)


def test_a_state_directory_below_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ConfigError, match="state.directory: .* is not a directory"):
        preflight(bench(tmp_path, state={"directory": f / "state"}), BENCH_TOML.parent)


def test_the_default_engine_is_a_warning_not_an_error(tmp_path):
    pre = preflight(bench(tmp_path), BENCH_TOML.parent)
    assert any("6.4 L V8" in w for w in pre.warnings)
    assert pre.sent_ids() == {(0x3A0, False), (0x3A1, False), (0x3A2, False)}
