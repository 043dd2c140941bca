"""Issue 7 acceptance figures: auto gains, sensor delay, overrun adaptation, diagnostic, cells."""

from __future__ import annotations

import numpy as np
import pytest

from railcal.cli.simulate import apply_overrides
from railcal.numerics.adaptation import CorrectionDiagnostic, OverrunAdapter
from railcal.scenario import load_scenario
from railcal.sim.offline import design_for_point, simulate_full, summarise


def test_auto_gains_case1_fast_and_within_noise_budget():
    scn = apply_overrides(load_scenario("paper-case1"), "auto", None, 0.001)
    result, s = summarise(scn)
    assert s["criterion_holds"] and s["criterion_margin"] > 0.02
    assert s["noise_free"]["cycles_to_1pct"] != -1 and s["noise_free"]["cycles_to_1pct"] <= 80
    assert s["fuel_rms_mg_after"] <= 0.25
    assert abs(s["fuel_error_pct_after"]) < 0.2
    d = s["auto_gains"]["0"]
    assert d["expected_fuel_rms_mg"] <= 0.25 and d["margin"] > 0


def test_auto_gains_refuse_an_impossible_budget():
    scn = load_scenario("paper-case1")
    scn = scn.model_copy(update={"calibrator": scn.calibrator.model_copy(
        update={"o2_noise_sigma": 0.01, "fuel_noise_budget_mg": 0.01})})
    with pytest.raises(ValueError, match="budget"):
        design_for_point(scn, 0)


def test_sensor_delay_lead_matched_converges_lead1_diverges():
    scn = load_scenario("case1-sensor-delay")
    _, good = summarise(scn)
    _, bad = summarise(scn.model_copy(update={"calibrator": scn.calibrator.model_copy(update={"lead": 1})}))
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
    off = apply_overrides(scn, None, None, None, overrun=False)
    _, s_off = summarise(off)
    assert s_off["fuel_error_pct_after"] > 10.0  # the paper's method is blind to the bias


def test_diagnostic_fires_on_case2_before_theta_reaches_0_8_and_freezes():
    scn = apply_overrides(load_scenario("paper-case2"), None, None, None, diagnostic=True)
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
        assert not tr.learning[start: start + scn.calibrator.resume_cycles].any()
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
