"""The ensemble on arrays of seeds (railcal.sim.offline.simulate_seeds) equals the scalar loop
(simulate_full, the reference) seed by seed, and the ensemble figures equal those of the loop."""

from __future__ import annotations

import numpy as np
import pytest

from railcal.scenario import load_scenario
from railcal.sim.metrics import ensemble_figures
from railcal.sim.offline import ensemble_summary, simulate_full, simulate_seeds, vectorisable
from railcal.sim.report import apply_overrides

FIELDS = ("theta", "actual_mg", "fe_predicted", "fe_measured", "error", "learning")


def _scenario(name: str, gains: str | None, o2_noise: float | None, **updates):
    scn = apply_overrides(load_scenario(name), gains, None, o2_noise)
    if updates:
        scn = scn.updated(**updates)
    return scn


CASES = {
    # auto gains, lambda-sensor noise: the ensemble of issue 18
    "case1-auto-noise": lambda: _scenario("paper-case1", "auto", 0.001),
    # exhaust-pressure noise in the model's signals (seed-dependent C), intake O2 bias
    "case2": lambda: _scenario("paper-case2", None, 0.001),
    # overrun adaptation and the diagnostic (latches at 213, cleared by the first overrun phase)
    "case2-overrun": lambda: _scenario("case2-overrun", None, 0.0005),
    # sensor delay and lag in plant and model, lead 2
    "sensor-delay": lambda: _scenario("case1-sensor-delay", None, 0.001),
    # three cells, cell changes, resume after a freeze
    "cells": lambda: _scenario("transient-cells", None, 0.0005),
    # noisy intake O2 and temperatures, a lambda bias, a theta rate limit
    "signals": lambda: _scenario("paper-case1", None, 0.001, lambda_sensor={"bias": 0.0005},
                                 measurement={"intake_o2": {"noise_sigma": 2e-4, "bias": 0.001},
                                              "intake_temp": {"noise_sigma": 0.5},
                                              "exhaust_temp": {"noise_sigma": 2.0, "bias": 3.0}},
                                 learning={"max_step_per_iteration": 0.004}),
}
CYCLES = {"case2-overrun": 1500, "cells": 3000}


@pytest.mark.parametrize("case", sorted(CASES))
def test_seed_arrays_equal_the_scalar_loop(case):
    scn = CASES[case]()
    assert vectorisable(scn)
    cycles = CYCLES.get(case, 800)
    first = simulate_full(scn, cycles)
    seeds = [scn.seed + 1, scn.seed + 2, scn.seed + 7]
    runs = simulate_seeds(scn, seeds, cycles, None, first.designs)
    for i, seed in enumerate(seeds):
        ref = simulate_full(scn.model_copy(update={"seed": seed}), cycles, designs=first.designs).trace
        for f in FIELDS:
            np.testing.assert_allclose(getattr(runs, f)[i], getattr(ref, f), rtol=1e-12, atol=1e-15,
                                       equal_nan=True, err_msg=f"{case} seed {seed} {f}")
    # the seeds really differ (the noise reached the loop), so equality is not trivial
    assert not np.array_equal(runs.actual_mg[0], runs.actual_mg[1])


def test_case2_overrun_arrays_see_the_diagnostic_and_the_adaptation():
    scn = CASES["case2-overrun"]()
    runs = simulate_seeds(scn, [scn.seed], 1500)
    ref = simulate_full(scn, 1500)
    assert 0 <= ref.diagnostic_cycle < ref.diagnostic_cleared_cycle
    learn = runs.learning[0].astype(bool)
    # frozen from the latch until the clear, learning again afterwards, exactly as the loop
    assert not learn[ref.diagnostic_cycle + 1:ref.diagnostic_cleared_cycle].any()
    assert learn[ref.diagnostic_cleared_cycle:].any()


def test_ensemble_summary_equals_the_loop_of_seeds():
    scn = CASES["case1-auto-noise"]()
    first = simulate_full(scn, 600)
    got = ensemble_summary(scn, 600, runs=6, first=first)
    rows = [first.trace.actual_mg] + [
        simulate_full(scn.model_copy(update={"seed": scn.seed + i}), 600, designs=first.designs).trace.actual_mg
        for i in range(1, 6)]
    want = ensemble_figures(first.trace.desired_mg, np.vstack(rows), scn.activation_cycle)
    assert got["runs"] == 6
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-12), k


def test_noisy_speed_runs_seed_by_seed():
    scn = _scenario("paper-case1", None, 0.001, measurement={"speed": {"noise_sigma": 2.0}})
    assert not vectorisable(scn)
    with pytest.raises(ValueError):
        simulate_seeds(scn, [1, 2], 300)
    first = simulate_full(scn, 400)
    got = ensemble_summary(scn, 400, runs=3, first=first)
    rows = [first.trace.actual_mg] + [
        simulate_full(scn.model_copy(update={"seed": scn.seed + i}), 400).trace.actual_mg for i in (1, 2)]
    want = ensemble_figures(first.trace.desired_mg, np.vstack(rows), scn.activation_cycle)
    assert got == want
