"""Offline closed loop (railcal.sim.offline, railcal.sim.metrics), scenarios (railcal.scenario) and the
``railcal simulate`` command: the figures of SPEC section 9 / appendix A."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from importlib import resources

import numpy as np
import pytest
from typer.testing import CliRunner

import railcal
from railcal.cli.app import app
from railcal.diag import records
from railcal.errors import ConfigError
from railcal.numerics.injector import flow_ratio
from railcal.scenario import LambdaSensorSection, SignalFault, load_scenario, shipped_scenarios
from railcal.sim.metrics import cycles_to_band, fuel_summary
from railcal.sim.offline import expected_theta, run_summary, simulate

runner = CliRunner()

SUMMARY_KEYS = {
    "desired_fuel_mg", "fuel_mg_before", "fuel_mg_after", "fuel_error_pct_after", "theta_final",
    "cycles_to_1pct", "cycles_to_0_5pct", "criterion_max_rho", "criterion_holds",
}


def shipped_text(name: str) -> str:
    return (resources.files("railcal.scenarios") / f"{name}.toml").read_text()


def check_case1_summary(s: dict) -> None:
    assert SUMMARY_KEYS <= set(s)
    assert s["desired_fuel_mg"] == pytest.approx(20.0)
    assert s["fuel_mg_before"] == pytest.approx(22.30, abs=0.05)
    assert s["fuel_mg_after"] == pytest.approx(20.00, abs=0.02)
    assert s["fuel_error_pct_after"] == pytest.approx(0.0, abs=0.1)
    assert abs(s["cycles_to_1pct"] - 422) <= 42.2
    assert abs(s["cycles_to_0_5pct"] - 542) <= 54.2
    assert s["criterion_max_rho"] == pytest.approx(0.976, abs=0.002)
    assert s["criterion_holds"] is True
    assert 0.3 <= s["theta_final"] <= 3.0


# --- case 1 through the CLI ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def case1_cli(tmp_path_factory):
    d = tmp_path_factory.mktemp("case1")
    out_json, out_csv = d / "out.json", d / "out.csv"
    r = runner.invoke(app, ["simulate", "--scenario", "paper-case1", "--cycles", "1500", "--json-file", str(out_json),
                            "--csv", str(out_csv)])
    return r, out_json, out_csv


def test_cli_simulate_case1_reproduces_spec9(case1_cli):
    r, out_json, _ = case1_cli
    assert r.exit_code == 0, r.output
    s = json.loads(out_json.read_text())
    check_case1_summary(s)
    assert s["cycles"] == 1500
    assert s["scenario"] == "paper-case1"
    # the learned pattern's mean is the mean real/model flow ratio (1.1150, appendix A)
    assert s["theta_mean_last_iteration"] == pytest.approx(s["theta_expected"], abs=0.002)
    assert s["theta_expected"] == pytest.approx(1.1150, abs=0.0001)
    # table on stdout
    assert "criterion (54) max rho" in r.output and "holds" in r.output


def test_cli_simulate_case1_csv(case1_cli):
    r, _, out_csv = case1_cli
    assert r.exit_code == 0, r.output
    with out_csv.open() as f:
        lines = f.read().splitlines()
    assert lines[0] == "# railcal cycle record; schema=1; producer=simulate; railcal=" + railcal.__version__
    assert lines[1].split(",") == list(records.NAMES) and len(lines) == 1502
    rec = records.read_record(out_csv)
    assert rec.producer == "simulate" and len(rec) == 1500 and rec.start_epoch is None
    np.testing.assert_array_equal(rec["cycle"], np.arange(1500))
    assert np.all(rec["rpm"] == 1200)
    np.testing.assert_allclose(rec["time_s"], np.arange(1500) * 0.1, atol=1e-6)  # engine time, 100 ms per cycle
    assert not rec.has("epoch_s") and not rec.has("fuel_estimated_mg")  # no wall clock, fuel known
    assert np.all(rec["fuel_desired_mg"] == 20)
    np.testing.assert_array_equal(rec["learning"], (np.arange(1500) >= 110).astype(float))
    assert np.all(rec["theta"][:110] == 1.0)
    # the error column is measured minus predicted
    # (the record carries 7 significant digits for the error and 7 decimals for the fractions)
    np.testing.assert_allclose(rec["o2_error"], rec["fe_measured"] - rec["fe_predicted"], rtol=1e-4, atol=2e-7)
    assert np.mean(rec["fuel_actual_mg"][20:110]) == pytest.approx(22.30, abs=0.05)
    assert np.mean(rec["fuel_actual_mg"][-300:]) == pytest.approx(20.00, abs=0.02)
    assert np.all((rec["fe_measured"] > 0) & (rec["fe_measured"] < 0.232))


def test_cli_simulate_json_to_stdout():
    r = runner.invoke(app, ["simulate", "--cycles", "400", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)  # no table mixed in
    assert SUMMARY_KEYS <= set(s)
    assert s["cycles"] == 400


def test_console_script_subprocess(tmp_path):
    exe = shutil.which("railcal")
    assert exe, "the railcal console script is not installed"
    env = {**os.environ, "COLUMNS": "200"}
    p = subprocess.run([exe, "simulate", "--scenario", "paper-case1", "--cycles", "1500", "--json-file", "out.json"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    check_case1_summary(json.loads((tmp_path / "out.json").read_text()))
    bad = tmp_path / "bad.toml"
    bad.write_text(shipped_text("paper-case1").replace("[learning]\n", "[learning]\nlearning_rate = 3\n"))
    p = subprocess.run([exe, "simulate", "--scenario", "bad.toml", "-q"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120, env=env)
    assert p.returncode == 2
    assert "learning.learning_rate: unknown key" in p.stderr
    assert "Traceback" not in p.stderr + p.stdout


# --- library level --------------------------------------------------------------------------------


def test_library_case1_matches_cli(case1_cli):
    _, out_json, _ = case1_cli
    scn = load_scenario("paper-case1")
    s = run_summary(scn, simulate(scn, 1500))
    cli = json.loads(out_json.read_text())
    for k in SUMMARY_KEYS:
        assert s[k] == pytest.approx(cli[k], rel=1e-12)
    assert {"paper-case1", "paper-case2"} <= set(shipped_scenarios())


def test_case2_as_specified_has_intake_o2_bias_error():
    scn = load_scenario("paper-case2")
    s = run_summary(scn, simulate(scn))
    assert s["fuel_mg_before"] == pytest.approx(19.76, abs=0.05)
    assert s["fuel_error_pct_after"] == pytest.approx(35.8, abs=1.0)
    assert s["fuel_mg_after"] == pytest.approx(27.16, abs=0.2)
    assert s["cycles_to_1pct"] == -1 and s["cycles_to_0_5pct"] == -1
    assert s["criterion_max_rho"] == pytest.approx(0.976, abs=0.002)
    assert s["criterion_holds"] is True


def test_case2_without_intake_o2_bias_converges():
    scn = load_scenario("paper-case2")
    unbiased = scn.model_copy(update={"measurement": {k: v for k, v in scn.measurement.items() if k != "intake_o2"}})
    assert unbiased.fault("intake_o2") == SignalFault()
    assert unbiased.fault("exhaust_pressure").noise_sigma == 5e3  # p_e noise kept
    s = run_summary(unbiased, simulate(unbiased))
    assert s["fuel_mg_after"] == pytest.approx(20.00, abs=0.05)
    assert s["theta_mean_last_iteration"] == pytest.approx(expected_theta(unbiased), abs=0.003)


def test_case2_without_bias_via_toml_file_and_cli(tmp_path):
    text = shipped_text("paper-case2")
    new, n = re.subn(r"\[measurement\.intake_o2\]\nbias = [^\n]*\n", "", text)
    assert n == 1
    path = tmp_path / "case2-unbiased.toml"
    path.write_text(new)
    out = tmp_path / "s.json"
    r = runner.invoke(app, ["simulate", "-s", str(path), "--json-file", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["fuel_mg_after"] == pytest.approx(20.00, abs=0.05)


def test_wave_free_case1_learns_the_injector_ratio():
    # no rail waves: the converged theta is exactly the real/model ratio of the injector data, 1.0991
    scn = load_scenario("paper-case1")
    calm = scn.model_copy(update={"rail": scn.rail.model_copy(update={"waves": []})})
    theta_star = flow_ratio(scn.real_injector.to_injector(), scn.model_injector.to_injector(), 144e6, 144e6)
    assert expected_theta(calm) == pytest.approx(theta_star, rel=1e-12)
    tr = simulate(calm, 4000)  # long enough for the slow w = pi mode (0.976 per iteration) to die out
    assert float(np.mean(tr.actual_mg[20:110])) == pytest.approx(20.0 * theta_star, rel=1e-9)
    assert float(np.mean(tr.actual_mg[20:110])) == pytest.approx(21.98, abs=0.01)
    assert tr.theta[-1] == pytest.approx(theta_star, abs=1e-5)
    np.testing.assert_allclose(tr.actual_mg[-300:], 20.0, rtol=1e-5)
    assert np.max(np.abs(tr.error[-100:])) < 1e-7


def test_matched_injectors_give_zero_error_from_the_start():
    # real == model injector, no waves, no sensor offset, learning as early as possible: theta* = 1
    # and the plant and the model are the same system with the same fuel, so every error is zero
    # (cycle 0 is not a calibrator sample; cycle 1 starts the model, so its error does not exist)
    scn = load_scenario("paper-case1")
    same = scn.updated(real_injector=scn.model_injector, rail={"waves": []}, activation_cycle=0)
    tr = simulate(same, 300)
    assert np.isnan(tr.error[:2]).all() and np.isnan(tr.fe_predicted[:2]).all()
    assert np.all(tr.error[2:] == 0.0)
    assert np.all(tr.theta == 1.0)
    assert not tr.learning[:10].any() and tr.learning[10:].all()  # from the first full steady window
    np.testing.assert_allclose(tr.actual_mg, 20.0, rtol=1e-12)


def test_sensor_delay_with_matching_lead_converges():
    scn = load_scenario("paper-case1")
    delayed = scn.model_copy(update={"lambda_sensor": LambdaSensorSection(delay_cycles=1, lag_s=0.1)})
    s1 = run_summary(delayed, simulate(delayed, 1500))
    assert s1["criterion_holds"] is False
    assert s1["criterion_max_rho"] == pytest.approx(1.015, abs=0.002)
    lead2 = delayed.updated(learning={"lead": 2})
    s2 = run_summary(lead2, simulate(lead2, 1500))
    assert s2["criterion_holds"] is True
    assert s2["fuel_mg_after"] == pytest.approx(20.0, abs=0.05)


def test_gains_override_reaches_the_loop():
    scn = load_scenario("paper-case1")
    fast = run_summary(scn, simulate(scn, 600, (-4.5, 0.0)), (-4.5, 0.0))
    assert fast["gains"] == [-4.5, 0.0]
    assert fast["fuel_mg_after"] == pytest.approx(20.0, abs=0.05)
    assert 0 <= fast["cycles_to_1pct"] < 250  # SPEC 9: L = -4.5, K = 0 settles in about 120 cycles


# --- scenario / config errors ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "edit, key",
    [
        (("seed = 1\n", 'seed = 1\ncolour = "red"\n'), "colour"),
        (("[learning]\n", "[learning]\nlearning_rate = 3\n"), "learning.learning_rate"),
        (("[engine]\n", "[engine]\nturbo = true\n"), "engine.turbo"),
        (("rail_pressure_pa = 150e6\n", "rail_pressure_pa = 150e6\nboost_pa = 1\n"), "points.0.boost_pa"),
        (("frequency_hz = 1\n", "frequency_hz = 1\nshape = 'sine'\n"), "rail.waves.1.shape"),
    ],
)
def test_unknown_key_names_dotted_path(tmp_path, monkeypatch, edit, key):
    text = shipped_text("paper-case1")
    assert edit[0] in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert f"{key}: unknown key" in str(info.value)
    # the CLI prints it and exits 2, no traceback
    monkeypatch.chdir(tmp_path)
    for cmd in (["simulate", "-s", "bad.toml", "-q"], ["criterion", "-s", "bad.toml"]):
        r = runner.invoke(app, cmd)
        assert r.exit_code == 2, r.output
        assert isinstance(r.exception, SystemExit)
        out = " ".join(r.output.split())
        assert f"{key}: unknown key" in out
        assert "Traceback" not in r.output


@pytest.mark.parametrize(
    "edit, key, reason",
    [
        (("cycles = 1500\n", 'cycles = "many"\n'), "cycles", "integer"),
        (("cylinders = 8\n", 'cylinders = "eight"\n'), "engine.cylinders", "integer"),
        (("speed_rpm = 1200\n", 'speed_rpm = "fast"\n'), "points.0.speed_rpm", "number"),
        (("gains = [-1.2, -1.2]\n", "gains = [5.0, 0.0]\n"), "learning.gains", "negative"),
        (("amplitude_pa = 15e6\n", "amplitude_pa = -15e6\n"), "rail.waves.0.amplitude_pa", "greater than"),
        (("[real_injector]\n", "[real_injector_x]\n"), "real_injector", "missing"),
    ],
)
def test_wrong_value_names_key_and_reason(tmp_path, monkeypatch, edit, key, reason):
    text = shipped_text("paper-case1")
    assert edit[0] in text
    (tmp_path / "bad.toml").write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "bad.toml")
    msg = str(info.value)
    line = next(ln for ln in msg.splitlines() if f": {key}: " in ln)
    assert reason in line
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["simulate", "-s", "bad.toml", "-q"])
    assert r.exit_code == 2
    assert f"{key}:" in " ".join(r.output.split())
    assert "Traceback" not in r.output


def test_toml_syntax_error_and_missing_file(tmp_path):
    (tmp_path / "broken.toml").write_text("name = \n")
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_scenario(tmp_path / "broken.toml")
    with pytest.raises(ConfigError, match="no such scenario"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="paper-case1"):
        load_scenario("paper-case9")


def test_only_last_point_may_run_to_the_end(tmp_path):
    text = shipped_text("paper-case1")
    block = text[text.index("[[points]]"):text.index("[real_injector]")]
    (tmp_path / "two.toml").write_text(text.replace(block, block + block))
    with pytest.raises(ConfigError, match="points"):
        load_scenario(tmp_path / "two.toml")


def test_model_error_in_cli_exits_2_with_message(tmp_path, monkeypatch):
    # a rich operating point is a ModelInputError: clear message naming the quantity, exit 2
    text = shipped_text("paper-case1").replace("desired_fuel_mg = 20.0", "desired_fuel_mg = 100.0")
    (tmp_path / "rich.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["simulate", "-s", "rich.toml", "-q"])
    assert r.exit_code == 2
    out = " ".join(r.output.split())
    assert "m_f" in out and "rich" in out
    assert "Traceback" not in r.output


def test_rail_pressure_below_cylinder_pressure_is_a_clear_error(tmp_path, monkeypatch):
    text = shipped_text("paper-case1").replace("rail_pressure_pa = 150e6", "rail_pressure_pa = 5e6")
    (tmp_path / "lowrail.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    for cmd in (["simulate", "-s", "lowrail.toml", "-q"], ["criterion", "-s", "lowrail.toml"]):
        r = runner.invoke(app, cmd)
        assert isinstance(r.exception, SystemExit), repr(r.exception)
        assert r.exit_code == 2
        assert "Traceback" not in r.output


# --- metrics --------------------------------------------------------------------------------------


def test_cycles_to_band_basic():
    ratio = np.ones(1000)
    ratio[:250] = 1.05
    assert cycles_to_band(ratio, 100, 0.01) == 150
    # in band from the start: counts from activation
    assert cycles_to_band(np.ones(1000), 100, 0.01) == 0
    # the band edge itself is inside (|r - 1| > band is outside)
    r = np.full(500, 1.0)
    r[:100] = 1.25  # exactly representable: |r - 1| = 0.25 is on the edge
    assert cycles_to_band(r, 0, 0.25) == 0
    assert cycles_to_band(r, 0, 0.2) == 100


def test_cycles_to_band_short_tail_is_minus_one():
    ratio = np.ones(1000)
    ratio[:801] = 1.02  # last outside sample 800: final stretch 199 < 200
    assert cycles_to_band(ratio, 110, 0.01) == -1
    ratio[800] = 1.0  # stretch of exactly 200
    assert cycles_to_band(ratio, 110, 0.01) == 800 - 110
    # outside at the last cycle: never
    ratio = np.ones(1000)
    ratio[-1] = 0.9
    assert cycles_to_band(ratio, 0, 0.01) == -1
    # activation so late that fewer than 200 cycles remain
    assert cycles_to_band(np.ones(1000), 850, 0.01) == -1
    assert cycles_to_band(np.ones(1000), 850, 0.01, min_tail=100) == 0
    # never in band
    assert cycles_to_band(np.full(1000, 1.5), 0, 0.01) == -1


def test_cycles_to_band_nan_is_not_in_band():
    assert cycles_to_band(np.full(500, np.nan), 0, 0.01) == -1


def test_fuel_summary_definitions():
    n, k_on = 1500, 110
    desired = np.full(n, 20.0)
    actual = np.full(n, 20.0)
    actual[:k_on] = np.where(np.arange(k_on) % 2, 22.0, 23.0)
    actual[k_on:700] = 21.0
    s = fuel_summary(desired, actual, k_on)
    assert s["fuel_mg_before"] == pytest.approx(22.5)  # mean over cycles 20..109
    assert s["fuel_p2p_mg_before"] == pytest.approx(1.0)
    assert s["fuel_mg_after"] == pytest.approx(20.0)
    assert s["fuel_error_pct_after"] == pytest.approx(0.0)
    assert s["cycles_to_1pct"] == 700 - k_on
    assert s["cycles_to_0_5pct"] == 700 - k_on
    assert s["desired_fuel_mg"] == 20.0
    # fuel cut-off cycles (desired 0) count as in band and are ignored for the residual
    desired[-50:] = 0.0
    actual[-50:] = 0.0
    s = fuel_summary(desired, actual, k_on)
    assert s["cycles_to_1pct"] == 700 - k_on
    assert s["fuel_rms_mg_after"] == pytest.approx(0.0)


# --- the calibrator sections: the daemon's own ----------------------------------------------------


def test_an_old_calibrator_section_says_where_its_keys_went(tmp_path):
    old = shipped_text("paper-case1").replace("[learning]\n", "[calibrator]\nresume_cycles = 10\n")
    (tmp_path / "old.toml").write_text(old)
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "old.toml")
    msg = str(info.value)
    for where in ("[learning]", "[guard]", "[cells]", "[model]", "activation_cycle"):
        assert where in msg, msg


def test_a_scenario_gives_the_engine_cycle_not_the_daemons_valid_cycle_count(tmp_path):
    text = shipped_text("paper-case1") + "\n[guard]\nactivation_cycles = 50\n"
    (tmp_path / "g.toml").write_text(text)
    with pytest.raises(ConfigError, match="guard: activation_cycles: a scenario gives the engine cycle"):
        load_scenario(tmp_path / "g.toml")
    scn = load_scenario("paper-case1")
    # the first good cycle fills the steady window (10 samples from cycle 1): 110 - 10 valid cycles
    assert scn.activation_cycle == 110 and scn.calibrator_guard.activation_cycles == 100
    assert scn.updated(activation_cycle=4).calibrator_guard.activation_cycles == 0
    assert scn.updated(guard={"steady_window": 1}, activation_cycle=4).calibrator_guard.activation_cycles == 2


def test_the_calibrator_model_defaults_to_the_true_engine_only_when_omitted(tmp_path):
    delayed = load_scenario("case1-sensor-delay")
    assert delayed.model is None
    m = delayed.calibrator_model
    assert (m.sensor_delay_cycles, m.sensor_lag_s, m.volumetric_efficiency) == (1, 0.1, 0.92)
    # it follows the lambda sensor, also through model_copy (no re-validation)
    moved = delayed.model_copy(update={"lambda_sensor": LambdaSensorSection(delay_cycles=3, lag_s=0.2)})
    assert (moved.calibrator_model.sensor_delay_cycles, moved.calibrator_model.sensor_lag_s) == (3, 0.2)
    # given, it is the daemon's [model] with the daemon's defaults
    given = delayed.updated(model={"volumetric_efficiency": 0.9})
    assert (given.calibrator_model.sensor_delay_cycles, given.calibrator_model.sensor_lag_s) == (0, 0.0)
    assert load_scenario("sensor-step-test").calibrator_model.sensor_delay_cycles == 0
    # points that differ in volumetric efficiency need an explicit one: the model has a single value
    text = shipped_text("transient-cells").replace("volumetric_efficiency = 0.92    #",
                                                   "volumetric_efficiency = 0.90    #")
    (tmp_path / "eta.toml").write_text(text)
    with pytest.raises(ConfigError, match="model: the points differ in volumetric_efficiency"):
        load_scenario(tmp_path / "eta.toml")
    (tmp_path / "eta.toml").write_text(text + "\n[model]\nvolumetric_efficiency = 0.92\n")
    assert load_scenario(tmp_path / "eta.toml").calibrator_model.volumetric_efficiency == 0.92


def test_updated_validates_like_the_toml():
    scn = load_scenario("paper-case1")
    assert scn.updated(learning={"lead": 2}).learning.lead == 2
    assert scn.updated(learning={"lead": 2}).learning.theta_min == 0.3  # the rest of the section is kept
    with pytest.raises(ConfigError, match="learning.gains"):
        scn.updated(learning={"gains": [1.0, 0.0]})
    with pytest.raises(ConfigError, match="learning.activation_cycle: unknown key"):
        scn.updated(learning={"activation_cycle": 5})
    with pytest.raises(ConfigError, match="learning.cyl_pressure_pa"):  # the sensed dP must stay > 0
        scn.updated(rail={"sensor_offset_pa": -146e6})


def test_readme_the_paper_reproduced_figures():
    """README "The paper, reproduced", railcal column, to the digits printed there."""
    from railcal.sim.offline import point_criterion

    s1 = run_summary(load_scenario("paper-case1"), simulate(load_scenario("paper-case1")))
    assert (round(s1["fuel_mg_before"], 3), round(s1["fuel_mg_after"], 4)) == (22.300, 20.0005)
    assert (s1["cycles_to_1pct"], s1["cycles_to_0_5pct"]) == (422, 542)
    crit, _ = point_criterion(load_scenario("paper-case1"))
    assert (round(crit.max_rho, 4), round(crit.rho_dc, 4)) == (0.9764, 0.9381)
    s2 = run_summary(load_scenario("paper-case2"), simulate(load_scenario("paper-case2")))
    assert (round(s2["fuel_mg_after"], 3), round(s2["fuel_error_pct_after"], 2)) == (27.162, 35.81)
