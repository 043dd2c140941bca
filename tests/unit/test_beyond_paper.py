"""Issue 7 acceptance figures: auto gains, sensor delay, overrun adaptation, diagnostic, cells."""

from __future__ import annotations

import numpy as np
import pytest

from railcal.numerics.adaptation import CorrectionDiagnostic, OverrunAdapter
from railcal.scenario import Scenario, load_scenario
from railcal.sim.metrics import ensemble_figures
from railcal.sim.offline import design_for_point, ensemble_summary, run_summary, simulate_full, summarise


def noisy_case1(**learning) -> Scenario:
    """Paper case 1 with O2 sensor noise 0.001 (and the gains design told about it), as
    ``railcal simulate --o2-noise 0.001 [--gains auto]``."""
    return load_scenario("paper-case1").updated(lambda_sensor={"noise_sigma": 0.001},
                                                learning={"o2_noise_sigma": 0.001, **learning})


@pytest.fixture(scope="module")
def case1_auto_noisy():
    scn = noisy_case1(gains="auto")
    result, s = summarise(scn)
    return scn, result, s


def test_auto_gains_case1_fast_and_within_noise_budget(case1_auto_noisy):
    scn, result, s = case1_auto_noisy
    assert s["criterion_holds"] and s["criterion_margin"] > 0.02
    assert s["noise_free"]["cycles_to_1pct"] != -1 and s["noise_free"]["cycles_to_1pct"] <= 80
    assert s["fuel_rms_mg_after"] <= 0.25
    assert abs(s["fuel_error_pct_after"]) < 0.2
    d = s["auto_gains"]["0"]
    assert d["expected_fuel_rms_mg"] <= 0.25 and d["margin"] > 0


def test_ensemble_case1_auto_gains_converges_with_noise_present(case1_auto_noisy):
    """Issue 7: within 1 % in <= 80 cycles, fuel RMS <= 0.25 mg, judged on the noise ensemble."""
    scn, result, s = case1_auto_noisy
    en = s["ensemble"]
    assert en["runs"] == 100
    assert en["cycles_to_1pct"] != -1 and en["cycles_to_1pct"] <= 80
    assert en["fuel_rms_mg_after_mean"] <= 0.25
    assert en["fuel_rms_mg_after_max"] > en["fuel_rms_mg_after_mean"]  # the seeds differ
    assert s["cycles_to_1pct"] == -1  # the single noisy realisation alone does not show it


def test_ensemble_varies_the_noise_seed_only(case1_auto_noisy):
    scn, result, _ = case1_auto_noisy
    other = simulate_full(scn.model_copy(update={"seed": scn.seed + 1}), designs=result.designs)
    assert other.gains_by_cell == result.gains_by_cell
    assert not np.array_equal(other.trace.actual_mg, result.trace.actual_mg)
    # a larger ensemble approaches the noise-free twin's convergence
    big = ensemble_summary(scn, runs=100, first=result)
    assert big["cycles_to_1pct"] != -1 and big["cycles_to_1pct"] <= 80
    assert abs(big["cycles_to_1pct"] - summarise(scn, ensemble=0)[1]["noise_free"]["cycles_to_1pct"]) <= 10


def test_ensemble_absent_without_noise_and_off_with_zero():
    _, s = summarise(load_scenario("paper-case1"))
    assert "ensemble" not in s and "noise_free" not in s
    noisy = noisy_case1()
    _, s = summarise(noisy, ensemble=0)
    assert "ensemble" not in s and "noise_free" in s


def test_ensemble_of_a_deterministic_case_equals_the_single_run():
    scn = load_scenario("paper-case1")
    single = run_summary(scn, simulate_full(scn))
    en = ensemble_summary(scn, runs=4)
    assert en["runs"] == 4
    assert en["cycles_to_1pct"] == single["cycles_to_1pct"] != -1
    assert en["cycles_to_0_5pct"] == single["cycles_to_0_5pct"]
    assert en["fuel_rms_mg_after_mean"] == pytest.approx(single["fuel_rms_mg_after"], rel=1e-12)
    assert en["fuel_rms_mg_after_max"] == pytest.approx(single["fuel_rms_mg_after"], rel=1e-12)


def test_ensemble_figures_average_the_runs_before_the_band():
    n, k_on = 600, 10
    desired = np.full(n, 20.0)
    wobble = np.where(np.arange(n) % 2, 0.5, -0.5)  # +/- 2.5 %: each run outside 1 % everywhere
    runs = np.vstack([desired + wobble, desired - wobble])
    en = ensemble_figures(desired, runs, k_on)
    assert en["cycles_to_1pct"] == 0 and en["cycles_to_0_5pct"] == 0
    assert en["fuel_rms_mg_after_mean"] == pytest.approx(0.5) and en["fuel_rms_mg_after_max"] == pytest.approx(0.5)


def test_auto_gains_refuse_an_impossible_budget():
    scn = load_scenario("paper-case1").updated(learning={"o2_noise_sigma": 0.01, "fuel_noise_budget_mg": 0.01})
    with pytest.raises(ValueError, match="budget"):
        design_for_point(scn, 0)


def test_sensor_delay_lead_matched_converges_lead1_diverges():
    scn = load_scenario("case1-sensor-delay")
    _, good = summarise(scn)
    _, bad = summarise(scn.updated(learning={"lead": 1}))
    assert good["lead"] == 2 and good["criterion_holds"]
    assert abs(good["fuel_error_pct_after"]) < 0.05 and good["fuel_p2p_mg_after"] < 0.05
    assert bad["lead"] == 1 and not bad["criterion_holds"] and bad["criterion_max_rho"] > 1.0
    assert bad["fuel_p2p_mg_after"] > bad["fuel_p2p_mg_before"]  # the oscillation grows


def test_overrun_adaptation_removes_intake_o2_bias():
    scn = load_scenario("case2-overrun")
    result, s = summarise(scn)
    assert s["sensor_offsets"]["intake_o2"] == pytest.approx(-0.02, abs=5e-4)
    assert abs(s["sensor_offsets"]["exhaust_o2"]) < 5e-4
    assert abs(s["fuel_error_pct_after"]) <= 1.0
    off = scn.updated(learning={"overrun_adaptation": False})
    _, s_off = summarise(off)
    assert s_off["fuel_error_pct_after"] > 10.0  # the paper's method is blind to the bias


def test_diagnostic_fires_on_case2_before_theta_reaches_0_8_and_freezes():
    scn = load_scenario("paper-case2").updated(learning={"diagnostic": True})
    r = simulate_full(scn)
    assert r.diagnostic_cycle > 0 and "exceeds" in r.diagnostic_reason
    tr = r.trace
    assert tr.theta[: r.diagnostic_cycle + 1].min() > 0.8
    assert tr.learning[r.diagnostic_cycle + 1:].sum() == 0  # frozen
    assert np.ptp(tr.theta[r.diagnostic_cycle + 20:]) < 0.1  # held pattern, no drift


def test_transient_cells_learn_and_reuse_theta_per_cell():
    scn = load_scenario("transient-cells")
    r = simulate_full(scn)
    th = r.theta_by_cell
    assert set(th) == {0, 1, 2}
    assert len({round(v, 3) for v in th.values()}) == 3  # a different theta per cell
    tr = r.trace
    # frozen right after every step
    for start in (1200, 2400, 3600, 4800):
        assert not tr.learning[start: start + scn.guard.steady_window + scn.guard.resume_cycles].any()
    # returning to cell A at 3600 starts from cell A's theta, not from cell C's
    a_before = tr.theta[1190:1200].mean()
    a_back = tr.theta[3600:3610].mean()
    c_last = tr.theta[3590:3600].mean()
    assert abs(a_back - a_before) < 0.01 < abs(c_last - a_before)
    assert abs(tr.actual_mg[3600:3700].mean() / 20.0 - 1) < 0.01


def test_overrun_adapter_refuses_implausible_offsets():
    a = OverrunAdapter(settle_cycles=2, min_cycles=3, max_offset=0.03)
    for _ in range(10):
        a.update(True, 0.18, 0.232)  # exhaust reads 0.052 low in overrun: a broken sensor
    assert not a.update(False, 0.15, 0.2)
    assert a.implausible and a.exhaust_offset == 0.0


def test_correction_diagnostic_debounces():
    d = CorrectionDiagnostic(limit=0.15, debounce_cycles=5)
    for _ in range(4):
        assert not d.update(1.0, 0.8)
    d.update(1.0, 1.0)  # one good cycle resets the debounce
    for _ in range(4):
        assert not d.update(1.0, 0.8)
    assert d.update(1.0, 0.8) and "exceeds" in d.reason


def test_readme_beyond_the_paper_figures(case1_auto_noisy):
    """README "Beyond the paper", figure column, to the digits printed there (railcal simulate)."""
    _, _, s = case1_auto_noisy
    assert (s["auto_gains"]["0"]["L"], s["auto_gains"]["0"]["K"]) == (-6.0, 4.0)
    assert (round(s["criterion_max_rho"], 3), round(s["criterion_margin"], 3)) == (0.893, 0.107)
    en, nf = s["ensemble"], s["noise_free"]
    assert (en["cycles_to_1pct"], en["cycles_to_0_5pct"]) == (60, 80)
    assert (nf["cycles_to_1pct"], nf["cycles_to_0_5pct"]) == (60, 90)
    assert [round(v, 3) for v in (en["fuel_rms_mg_after_mean"], s["fuel_rms_mg_after"], en["fuel_rms_mg_after_max"])] \
        == [0.212, 0.186, 0.270]
    delayed = load_scenario("case1-sensor-delay")
    _, good = summarise(delayed)
    _, lead1 = summarise(delayed.updated(learning={"lead": 1}))
    assert good["lead"] == 2 and round(good["fuel_mg_after"], 3) == 20.000
    assert round(lead1["criterion_max_rho"], 3) == 1.015
    assert (round(lead1["fuel_p2p_mg_before"], 1), round(lead1["fuel_p2p_mg_after"], 1)) == (2.2, 4.8)
    _, overrun = summarise(load_scenario("case2-overrun"), ensemble=0)
    assert round(overrun["sensor_offsets"]["intake_o2"], 4) == -0.0200
    assert round(overrun["fuel_error_pct_after"], 3) == 0.002
    diag = simulate_full(load_scenario("paper-case2").updated(learning={"diagnostic": True}))
    assert diag.diagnostic_cycle == 225 and round(float(diag.trace.theta.min()), 3) == 0.807
    cells = simulate_full(load_scenario("transient-cells")).theta_by_cell
    assert [round(cells[c], 3) for c in (0, 1, 2)] == [1.070, 1.055, 1.026]
