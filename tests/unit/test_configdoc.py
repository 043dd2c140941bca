"""docs/configuration.md is generated from the pydantic models and must not be stale."""

from __future__ import annotations

import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel

from railcal.config import DaemonConfig
from railcal.diag import configdoc
from railcal.errors import ConfigError
from railcal.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "configuration.md"


def test_configuration_md_is_not_stale():
    assert DOC.is_file(), f"docs/configuration.md is missing: run {configdoc.REGENERATE}"
    assert DOC.read_text() == configdoc.render(), (
        f"docs/configuration.md is stale (a config model changed): run `{configdoc.REGENERATE}` "
        "from the repository root and commit the result")


def test_every_key_has_a_description():
    missing = configdoc.undocumented()
    assert not missing, (f"config keys without a description: {missing}; give them Field(description=...) in "
                         "the model (or an entry in railcal.diag.configdoc.DESCRIPTIONS)")


def test_every_section_has_a_worked_example():
    missing = configdoc.missing_examples()
    assert not missing, f"sections without a worked example: {missing}; add one to railcal.diag.configdoc"


def _leaf_keys(model: type[BaseModel], seen: set | None = None) -> set[tuple[str, str]]:
    """(model name, key) of every non-section key, found independently of the generator's walk."""
    seen = seen if seen is not None else set()
    if model in seen:
        return set()
    seen.add(model)
    out = set()
    for name, info in model.model_fields.items():
        subs = [a for a in [info.annotation, *typing.get_args(info.annotation),
                            *(x for y in typing.get_args(info.annotation) for x in typing.get_args(y))]
                if isinstance(a, type) and issubclass(a, BaseModel)]
        if subs:
            for s in subs:
                out |= _leaf_keys(s, seen)
        else:
            out.add((model.__name__, name))
    return out


@pytest.mark.parametrize("root", [DaemonConfig, Scenario])
def test_every_key_of_every_model_is_a_table_row(root):
    text = configdoc.render()
    rows = set(re.findall(r"^\| `([a-z0-9_]+)` \|", text, re.M))
    keys = _leaf_keys(root)
    assert len(keys) > 40 if root is DaemonConfig else len(keys) > 20
    missing = sorted(f"{m}.{k}" for m, k in keys if k not in rows)
    assert not missing


def test_bounds_defaults_and_units_come_from_the_models():
    text = configdoc.render()
    row = next(ln for ln in text.splitlines() if ln.startswith("| `theta_period_ms` |"))
    assert "`100.0`" in row and "0 < x ≤ 1000" in row and "| ms |" in row
    row = next(ln for ln in text.splitlines() if ln.startswith("| `route` |"))
    assert '`"bench"`' in row and '`"ecu-message"`' in row and '`"xcp"`' in row
    row = next(ln for ln in text.splitlines() if ln.startswith("| `fuel_density_kg_m3` |"))
    assert "**required**" in row and "500 < x < 1200" in row and "kg/m³" in row
    assert "mm3/st" in text and "EN 590" in text


def test_a_refused_example_stops_the_generator():
    bad = configdoc.Example("[bus]\nsend_retries = 1000\n", "too many")
    with pytest.raises(ConfigError, match="bus.send_retries"):
        configdoc.check_example(DaemonConfig, configdoc._bench_config(), "bus", bad)


def test_main_check_and_write(tmp_path):
    target = tmp_path / "configuration.md"
    target.write_text("old\n")
    assert configdoc.main(["--check", "--output", str(target)]) == 1
    assert target.read_text() == "old\n"
    assert configdoc.main(["--output", str(target)]) == 0
    assert configdoc.main(["--check", "--output", str(target)]) == 0
    assert target.read_text() == DOC.read_text()


def test_regenerate_command_runs_as_a_module(tmp_path):
    target = tmp_path / "c.md"
    r = subprocess.run([sys.executable, "-m", "railcal.diag.configdoc", "-o", str(target)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert target.read_text().startswith("# Configuration reference")
