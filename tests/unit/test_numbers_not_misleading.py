"""Issue 16, "numbers that do not mislead": one gain-design rule for ``tune``, ``gains = "auto"``
and the daemon's design call; the learned correction shown as the pattern's mean and spread; a
DIAGNOSTIC row that always names its reason."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from railcal.cli.app import app
from railcal.numerics.criterion import evaluate
from railcal.numerics.tuning import DESIGN_THETA, design_for_fuel, design_gains, design_gamma
from railcal.scenario import load_scenario
from railcal.sim.offline import (
    MG,
    assumed_sensor,
    design_for_point,
    expected_theta,
    point_coefficients,
    simulate_full,
    summarise,
)
from railcal.sim.report import apply_overrides, fuel_rows, theta_figures

runner = CliRunner()


def _json(args: list[str]) -> dict:
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.mark.parametrize("sigma,budget", [(0.001, 0.25), (0.0005, 0.15)])
def test_tune_prints_exactly_the_gains_auto_uses(sigma, budget):
    tuned = _json(["tune", "-s", "paper-case1", "--o2-noise", str(sigma), "--budget-mg", str(budget), "--json"])
    scn = load_scenario("paper-case1").updated(learning={"gains": "auto", "o2_noise_sigma": sigma,
                                                         "fuel_noise_budget_mg": budget})
    run = simulate_full(scn, 400)
    assert run.gains_by_cell[0] == (tuned["L"], tuned["K"])
    assert tuned["theta_design"] == DESIGN_THETA == 1.0
    assert tuned["gamma_mg"] == pytest.approx(20.0)
    # the daemon's learner designs with the same call at the same operating point
    c = point_coefficients(scn, 0)
    d = design_for_fuel(c, 20.0 * MG, 10, 1, sigma, budget * MG, assumed_sensor(scn, 0))
    assert (d.learning_gain, d.compensation_gain) == (tuned["L"], tuned["K"])


def test_the_rule_is_gamma_equal_to_desired_fuel_and_differs_from_theta_star():
    scn = load_scenario("paper-case1").updated(learning={"o2_noise_sigma": 0.001, "fuel_noise_budget_mg": 0.25})
    assert design_gamma(20.0 * MG) == 20.0 * MG
    c = point_coefficients(scn, 0)
    at_star = design_gains(c, 20.0 * MG / expected_theta(scn, 0), 10, 1, 0.001, 0.25 * MG)
    rule = design_for_point(scn, 0)
    # the rule is a choice: at theta* the search would pick other gains (the old tune's -7.5, 2)
    assert (at_star.learning_gain, at_star.compensation_gain) != (rule.learning_gain, rule.compensation_gain)


@pytest.mark.parametrize("name", ["paper-case1", "paper-case2", "case1-sensor-delay"])
def test_gains_designed_at_theta_one_hold_the_criterion_at_theta_star(name):
    scn = load_scenario(name).updated(learning={"o2_noise_sigma": 0.001, "fuel_noise_budget_mg": 0.25})
    d = design_for_point(scn, 0)
    sensor = assumed_sensor(scn, 0)
    lead = scn.learning.resolved_lead(sensor.delay_cycles if sensor else 0)
    gamma_star = scn.points[0].desired_fuel_mg * MG / expected_theta(scn, 0)
    res = evaluate(point_coefficients(scn, 0), gamma_star, d.learning_gain, d.compensation_gain, lead, sensor)
    assert res.holds and res.inner_loop_stable


def test_tune_table_says_which_theta_the_design_and_the_criterion_use():
    res = runner.invoke(app, ["tune", "-s", "paper-case1"])
    assert res.exit_code == 0, res.output
    assert "theta 1" in res.stdout and "expected theta 1.1150" in res.stdout


def test_theta_figures_are_the_last_iterations_mean_and_spread():
    theta = np.concatenate([np.ones(20), 1.1 + 0.01 * np.sin(np.arange(10))])
    f = theta_figures(theta, 10)
    last = theta[-10:]
    assert f["theta_learned"] == pytest.approx(last.mean())
    assert f["theta_pattern_min"] == pytest.approx(last.min())
    assert f["theta_pattern_max"] == pytest.approx(last.max())
    assert f["theta_pattern_std"] == pytest.approx(last.std())
    assert f["theta_final"] == theta[-1]


def test_simulate_table_shows_the_learned_factor_as_mean_and_spread():
    res = runner.invoke(app, ["simulate", "-s", "paper-case1"])
    assert res.exit_code == 0, res.output
    assert "theta final" not in res.stdout
    line = next(ln for ln in res.stdout.splitlines() if "theta learned" in ln)
    s = _json(["simulate", "-s", "paper-case1", "--json"])
    assert f"{s['theta_learned']:.5f}" in line
    assert f"{s['theta_pattern_min']:.4f}..{s['theta_pattern_max']:.4f}" in line
    # the 1 Hz wave is learned as a pattern: its spread is far from nothing, the last value is one phase
    assert s["theta_pattern_max"] - s["theta_pattern_min"] > 0.01
    assert s["theta_learned"] == pytest.approx(s["theta_expected"], abs=0.002)


def test_fuel_rows_without_spread_keys_still_label_the_mean():
    rows = dict(fuel_rows({"desired_fuel_mg": 20.0, "fuel_mg_before": 22.3, "fuel_mg_after": 20.0,
                           "fuel_error_pct_after": 0.0, "cycles_to_1pct": 10, "cycles_to_0_5pct": 20,
                           "theta_final": 1.2, "theta_mean_last_iteration": 1.1}))
    label = next(k for k in rows if k.startswith("theta learned"))
    assert rows[label].startswith("1.10000")


def test_case2_overrun_diagnostic_names_its_reason():
    scn = load_scenario("case2-overrun")
    _, s = summarise(scn, ensemble=0)
    assert s["diagnostic_cycle"] >= 0
    assert "learned theta" in s["diagnostic_reason"] and "plausible band" in s["diagnostic_reason"]
    assert s["diagnostic_cleared_cycle"] > s["diagnostic_cycle"]
    res = runner.invoke(app, ["simulate", "-s", "case2-overrun", "--ensemble", "0"])
    assert res.exit_code == 0, res.output
    row = next(ln for ln in res.stdout.splitlines() if "DIAGNOSTIC" in ln)
    assert "exceeds" in row and "cleared at cycle" in row


def test_no_diagnostic_no_reason():
    scn = apply_overrides(load_scenario("paper-case1"), None, None, None, diagnostic=True)
    run = simulate_full(scn, 600)
    assert run.diagnostic_cycle == -1 and run.diagnostic_reason == "" and run.diagnostic_cleared_cycle == -1


def _reference_design(c, gamma, n, lead, sigma, budget, sensor, l_grid, k_grid, min_margin=0.02):
    """The per-candidate loop design_gains replaced: evaluate (801 points) and noise_rms (4096) each."""
    from railcal.numerics.tuning import _dc_rate, noise_rms, step_cycles

    feasible = []
    for k in k_grid:
        for l in l_grid:
            res = evaluate(c, gamma, float(l), float(k), lead, sensor, points=801)
            if not res.inner_loop_stable or res.margin < min_margin:
                continue
            rms = noise_rms(c, gamma, float(l), float(k), n, lead, sigma, sensor, points=4096)
            if rms <= budget:
                feasible.append((res.max_rho, float(l), float(k), rms))
    scored = sorted((_dc_rate(c, gamma, l, k, lead, sensor), mr, l, k, rms) for mr, l, k, rms in feasible)
    best = min(((step_cycles(c, gamma, l, k, n, lead, sensor), rms), l, k, mr) for _, mr, l, k, rms in scored[:40])
    return best[1], best[2], best[3], len(feasible)


@pytest.mark.parametrize("name", ["paper-case1", "case1-sensor-delay"])
def test_design_on_rows_of_candidates_equals_the_candidate_loop(name):
    scn = load_scenario(name)
    sensor = assumed_sensor(scn, 0)
    lead = scn.learning.resolved_lead(sensor.delay_cycles if sensor else 0)
    c = point_coefficients(scn, 0)
    l_grid, k_grid = np.linspace(-30.0, -0.5, 24), np.linspace(-16.0, 6.0, 12)
    got = design_gains(c, 20.0 * MG, 10, lead, 0.001, 0.25 * MG, sensor, l_grid=l_grid, k_grid=k_grid)
    l, k, max_rho, admissible = _reference_design(c, 20.0 * MG, 10, lead, 0.001, 0.25 * MG, sensor, l_grid, k_grid)
    assert (got.learning_gain, got.compensation_gain, got.admissible) == (l, k, admissible)
    assert got.max_rho == pytest.approx(max_rho, abs=1e-14)
