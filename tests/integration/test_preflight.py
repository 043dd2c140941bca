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


# -- criterion (54') of the fixed gains over where learning runs -----------------------------------------------

def gains(tmp_path: Path, l: float, k: float, **learning):
    return bench(tmp_path, learning={"gains": (l, k), **learning})


def test_gains_outside_the_criterion_are_refused_by_both(tmp_path):
    cfg = gains(tmp_path, -20.0, 0.0)
    with pytest.raises(ConfigError) as exc:
        preflight(cfg, BENCH_TOML.parent, source="bench.toml")
    msg = str(exc.value)
    assert msg.startswith("bench.toml: learning.gains: (-20, 0) with lead 1 violate criterion (54') at ")
    assert "max rho 2.8" in msg and "allow_outside_criterion = true" in msg and "\n" not in msg
    with pytest.raises(ConfigError, match="violate criterion"):
        Daemon(cfg, base_dir=BENCH_TOML.parent)


def test_allow_outside_criterion_turns_the_refusal_into_a_warning(tmp_path):
    pre = preflight(gains(tmp_path, -20.0, 0.0, allow_outside_criterion=True), BENCH_TOML.parent)
    assert any("violate criterion (54')" in w and "accepted: learning.allow_outside_criterion = true" in w
               for w in pre.warnings), pre.warnings
    assert pre.criterion["holds"] is False


def test_an_unstable_inner_loop_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"inner loop 1 \+ gamma K G unstable \(radius"):
        preflight(gains(tmp_path, -1.2, -20.0), BENCH_TOML.parent)


def test_the_paper_gains_hold_everywhere_without_an_edge_warning(tmp_path):
    from railcal.daemon.preflight import criterion_check

    pre = preflight(bench(tmp_path), BENCH_TOML.parent)
    c = pre.criterion
    assert c["holds"] and not c["near_edge"] and c["points_checked"] == 9 and c["points_skipped"] == 0
    assert not any("criterion" in w for w in pre.warnings)
    # the worst point is the slow one (little fuel, high speed): rho close to 1 from below
    assert c["worst_point"]["speed_rpm"] == 6000.0 and c["worst_point"]["fuel_mg"] == 1.0
    assert 0.99 < c["worst_max_rho"] < 1.0
    # independent: (54') of railcal.numerics.criterion at the paper's case-1 point, as `railcal criterion` does
    from railcal.scenario import load_scenario
    from railcal.sim.offline import point_criterion

    res, _ = point_criterion(load_scenario("paper-case1"), 0)
    assert res.holds and res.max_rho == pytest.approx(0.9764, abs=1e-4)
    assert criterion_check(bench(tmp_path)).holds


def test_gains_near_the_edge_warn_with_the_margin(tmp_path):
    """(-9, 0) holds at every checked point but not with the loop gain 1.25 times higher."""
    cfg_path = tmp_path / "edge.toml"
    text = BENCH_TOML.read_text().replace("gains = [-1.2, -1.2]", "gains = [-9.0, 0.0]")
    text = text.replace('directory = "/var/lib/railcal"', f'directory = "{tmp_path / "state"}"')
    cfg_path.write_text(text)
    from typer.testing import CliRunner

    from railcal.cli.app import app

    r = CliRunner().invoke(app, ["check-config", str(cfg_path)])
    assert r.exit_code == 0, r.stderr
    edge = [ln for ln in r.stderr.splitlines() if "close to the edge" in ln]
    assert len(edge) == 1 and edge[0].startswith(f"warning: {cfg_path}: learning.gains: (-9, 0) with lead 1 meet"), r.stderr
    assert "margin 0.0" in edge[0] and "1.25 times higher or lower" in edge[0]
    assert "criterion (54')    holds at 9 operating points" in r.stdout


def test_auto_gains_are_not_checked(tmp_path):
    pre = preflight(bench(tmp_path, learning={"gains": "auto"}), BENCH_TOML.parent)
    assert pre.criterion is None


def test_check_points_follow_cells_and_plausibility(tmp_path):
    from railcal.daemon.preflight import check_points

    cfg = bench(tmp_path, cells={"speed_edges_rpm": [1500.0, 7000.0], "fuel_edges_mg": [30.0]})
    pts, skipped = check_points(cfg, {})
    cells = {p.cell for p, _ in pts}
    assert cells == {0, 1, 2, 3} and skipped == 0  # speeds above 7000 rpm (cells 4, 5) are implausible: not checked
    assert {p.speed_rpm for p, _ in pts if p.cell == 0} == {300.0, 900.0, 1500.0}
    assert {p.fuel_mg for p, _ in pts if p.cell == 1} == {30.0, 165.0, 300.0}
    assert min(p.lambda_ for p, _ in pts) == pytest.approx(cfg.guard.lambda_min)  # MAP raised to the richest learned
    assert all(p.lambda_ >= cfg.guard.lambda_min - 1e-9 for p, _ in pts)
    # a fixed MAP is not raised: points richer than guard.lambda_min there are never learned, so skipped
    pts2, skipped2 = check_points(cfg, {"intake_pressure": 1.0e5})
    assert skipped2 > 0 and all(p.intake_pressure_pa == 1.0e5 for p, _ in pts2)
    # narrowing the plausible range narrows the check: -20/0 passes if learning only runs at light load
    inputs = dict(cfg.inputs)
    inputs["fuel_desired"] = inputs["fuel_desired"].model_copy(update={"max": 15e-6})
    narrow = cfg.model_copy(update={"inputs": inputs, "cells": cfg.cells.model_copy(update={"fuel_edges_mg": []}),
                                    "learning": cfg.learning.model_copy(update={"gains": (-20.0, 0.0)})})
    from railcal.daemon.preflight import criterion_check

    assert criterion_check(narrow).holds


def test_no_checkable_point_is_a_warning(tmp_path):
    """A fixed MAP at which every fuel of the plausible range is richer than guard.lambda_min: nothing to check."""
    cfg = bench(tmp_path)
    inputs = dict(cfg.inputs)
    inputs["intake_pressure"] = inputs["intake_pressure"].model_copy(update={"message": None, "signal": None,
                                                                              "value": 3.1e4, "unit": "Pa"})
    inputs["fuel_desired"] = inputs["fuel_desired"].model_copy(update={"min": 100e-6})
    pre = preflight(cfg.model_copy(update={"inputs": inputs}), BENCH_TOML.parent)
    assert pre.criterion["points_checked"] == 0 and pre.criterion["points_skipped"] == 9
    assert any("criterion (54') not checked: none of the 9 operating points" in w for w in pre.warnings), pre.warnings
