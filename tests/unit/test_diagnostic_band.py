"""Issue 14 item 4: the implausible-correction diagnostic with default settings stays quiet on an
honest engine whose theta settles anywhere in [0.85, 1.20], and still catches paper case 2's
intake-O2 bias (theta heading to 0.73). Closed loop of railcal.sim.offline (the daemon's learner
on arrays)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from railcal.errors import ConfigError
from railcal.numerics.adaptation import DEFAULT_BAND, CorrectionDiagnostic, diagnostic_band
from railcal.scenario import load_scenario
from railcal.settings import LearningSection
from railcal.sim.offline import expected_theta, simulate_full

DEFAULT_LEARNING = {k: v for k, v in LearningSection().model_dump().items() if k != "gains"}


def honest(theta_star: float, gains, cycles: int = 2500, **extra):
    """Paper case 1 (rail waves, no measurement fault) with the real injector scaled so that the
    converged theta is ``theta_star``, and the daemon's default [learning] (clamp, diagnostic)."""
    scn = load_scenario("paper-case1")
    cd = scn.real_injector.discharge_coefficient * theta_star / expected_theta(scn)
    scn = scn.updated(real_injector={"discharge_coefficient": cd}, cycles=cycles,
                      learning={**DEFAULT_LEARNING, "gains": gains}, **extra)
    assert expected_theta(scn) == pytest.approx(theta_star, abs=1e-6)
    return scn


@pytest.mark.parametrize("gains", [[-1.2, -1.2], "auto", [-30.0, -16.0]], ids=["paper", "auto", "fastest"])
@pytest.mark.parametrize("theta_star", [0.85, 0.90, 1.00, 1.10, 1.15, 1.20])
def test_honest_theta_across_the_band_does_not_latch(theta_star, gains):
    r = simulate_full(honest(theta_star, gains))
    assert r.diagnostic_cycle == -1, r.diagnostic_reason
    th = r.trace.theta
    assert abs(np.mean(th[-100:]) - theta_star) < 0.01  # and it learned the correction (not frozen short of it)


@pytest.mark.parametrize("theta_star", [0.85, 1.20])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_honest_band_edges_with_o2_noise_do_not_latch(theta_star, seed):
    """Auto gains at the O2 noise they are designed for (sigma 0.001): the learned mean wanders
    +/-0.015 around an edge of the honest range; the band leaves 0.03."""
    scn = honest(theta_star, "auto", cycles=4000).updated(lambda_sensor={"noise_sigma": 0.001}, seed=seed)
    r = simulate_full(scn)
    assert r.diagnostic_cycle == -1, r.diagnostic_reason


def test_old_limit_latched_on_an_honest_1_2():
    """The default the issue reported (|theta - 1| > 15 %) freezes an honest engine at 1.20."""
    r = simulate_full(honest(1.20, [-1.2, -1.2]).updated(learning={"diagnostic_limit": 0.15}))
    assert r.diagnostic_cycle > 0 and np.mean(r.trace.theta[-100:]) < 1.17


@pytest.mark.parametrize("gains", [[-1.2, -1.2], "auto"], ids=["paper", "auto"])
@pytest.mark.parametrize("clamp", ["default", "wide"])
def test_paper_case2_sensor_bias_is_caught(gains, clamp):
    """The intake-O2 bias -0.02 drives theta towards 0.73: latched, learning frozen, pattern held,
    theta never below 0.8 -- with the default clamp [0.8, 1.25] and with the paper's wide one."""
    scn = load_scenario("paper-case2")
    learning = {**DEFAULT_LEARNING, "gains": gains}
    if clamp == "wide":
        learning.update(theta_min=0.3, theta_max=3.0)
    free = simulate_full(scn.updated(learning={**learning, "diagnostic": False}))
    assert np.mean(free.trace.theta[-100:]) < (0.75 if clamp == "wide" else 0.805)  # what it would learn
    r = simulate_full(scn.updated(learning=learning))
    assert r.diagnostic_cycle > 0, "case 2 not caught"
    assert "exceeds the plausible band [0.82, 1.23]" in r.diagnostic_reason
    tr = r.trace
    assert tr.theta.min() > 0.79
    assert tr.learning[r.diagnostic_cycle + 1:].sum() == 0  # frozen from the latch on
    assert np.ptp(tr.theta[r.diagnostic_cycle + 20:]) < 0.1
    assert r.diagnostic_cycle < 400


def test_band_and_bound_rules():
    d = CorrectionDiagnostic(debounce_cycles=3)
    assert d.band == DEFAULT_BAND
    for _ in range(2):
        assert not d.update(0.9, 0.815)
    assert d.update(0.9, 0.815) and "exceeds" in d.reason and d.latches == 1
    d.clear()
    assert not d.active and d.reason == ""
    # asymmetric: 1.22 is plausible, 0.84 too; a learned mean at the clamp is "at its bound" even
    # when the cycle's own theta is not at it (a pattern only partly on the clamp)
    d = CorrectionDiagnostic(debounce_cycles=1, bounds=(0.85, 1.25))
    assert not d.update(1.22, 1.22) and not d.update(0.9, 0.86)
    assert d.update(0.87, 0.852) and "at its bound" in d.reason
    assert diagnostic_band(0.15) == (0.85, 1.15)


def test_diagnostic_limit_validated():
    assert LearningSection(diagnostic_limit=[0.8, 1.3]).diagnostic_limit == (0.8, 1.3)
    assert LearningSection(diagnostic_limit=0.2).diagnostic_limit == 0.2
    for bad in ([1.1, 1.3], [0.8, 0.9], 1.0, 0.0):
        with pytest.raises(ValidationError):
            LearningSection(diagnostic_limit=bad)
    with pytest.raises(ConfigError):
        load_scenario("paper-case2").updated(learning={"diagnostic_limit": [1.2, 0.9]})


def test_trend_rule_latches_a_fast_outward_drift_at_once():
    d = CorrectionDiagnostic(debounce_cycles=20)
    means = [0.86 - 0.004 * i for i in range(20)]  # through 0.82 at 0.004 a cycle
    latched = next(i for i, m in enumerate(means) if d.update(m, m))
    assert means[latched] < 0.82 and latched < 13
    d = CorrectionDiagnostic(debounce_cycles=20)  # beyond the band but not moving: the debounce
    assert not any(d.update(0.81, 0.81) for _ in range(19)) and d.update(0.81, 0.81)
    d = CorrectionDiagnostic(debounce_cycles=20)  # a cell change restarts the trend
    for _ in range(10):
        d.update(0.9, 0.9, cell=0)
    assert not d.update(0.81, 0.81, cell=1)


def test_array_form_is_the_scalar_diagnostic_run_by_run():
    """railcal.sim.offline's ensemble judges many seeds at once: DiagnosticArrays must latch on the
    same cycle as one CorrectionDiagnostic per seed."""
    from railcal.numerics.adaptation import DiagnosticArrays

    rng = np.random.default_rng(7)
    runs, n = 40, 400
    # learned means drifting out of the band at different speeds, with noise; some honest
    drift = rng.uniform(-0.002, 0.002, runs)
    mean = 1.0 + np.cumsum(np.tile(drift, (n, 1)), axis=0) + rng.normal(0, 0.003, (n, runs))
    theta = np.clip(mean + rng.normal(0, 0.02, (n, runs)), 0.8, 1.25)
    learn = rng.random((n, runs)) < 0.9
    scalars = [CorrectionDiagnostic(debounce_cycles=20) for _ in range(runs)]
    arrays = DiagnosticArrays(CorrectionDiagnostic(debounce_cycles=20), runs)
    first_s, first_a = np.full(runs, -1), np.full(runs, -1)
    for k in range(n):
        if k == 200:  # a clear halfway (an overrun adaptation) for every other run
            for i in range(0, runs, 2):
                scalars[i].clear()
            arrays.clear(np.arange(runs) % 2 == 0)
        act = arrays.update(theta[k], mean[k], learn[k])
        for i, d in enumerate(scalars):
            if learn[k, i]:
                d.update(theta[k, i], mean[k, i])
            if d.active and first_s[i] < 0:
                first_s[i] = k
            if act[i] and first_a[i] < 0:
                first_a[i] = k
        assert [d.active for d in scalars] == act.tolist(), k
    assert (first_s >= 0).sum() > 10 and (first_s < 0).sum() > 3  # both kinds of run were there
    assert np.array_equal(first_s, first_a)
