"""A stale input freezes learning within one cycle and theta is held at theta(k-N).

Real frames (cantools + E2E) with engine-time timestamps go through the real InputCodec,
CycleAssembler and Learner, exactly as the daemon chains them.
"""

from __future__ import annotations

import math

from conftest import FrameFactory, daemon_config

from railcal.codec.inputs import InputCodec
from railcal.codec.status import Freeze
from railcal.daemon.assembler import CycleAssembler
from railcal.daemon.learner import CycleResult, Learner

CYCLE_S = 0.1  # 1200 rpm


class Bench:
    """The bench ECU's frames at their DBC rates, in engine time, fed into codec -> assembler -> learner."""

    def __init__(self, cfg, bench_db) -> None:
        self.codec = InputCodec(cfg)
        self.asm = CycleAssembler({n: c.timeout_s for n, c in self.codec.channels.items()}, self.codec.fixed,
                                  cfg.cycle.source)
        self.learner = Learner(cfg)
        self.frames = FrameFactory(bench_db)
        self.results: list[CycleResult] = []
        self.k = 0
        self.lambda_on = True
        self.silent: set[str] = set()  # messages that stopped

    def _feed(self, name: str, values: dict, t: float) -> None:
        if name in self.silent:
            return
        for ch, v in self.codec.decode(self.frames.frame(name, values, t)):
            s = self.asm.update(ch.name, v, t)
            if s is not None:
                self.results.append(self.learner.cycle(s))

    def run_cycle(self) -> None:
        k = self.k
        lam = 2.45 + 0.03 * math.sin(2 * math.pi * k / 7)  # lean, near the model's 2.49, with a shape
        for j in range(10):  # 10 ms slots
            t = CYCLE_S * k + 0.01 * j
            if self.lambda_on:
                self._feed("LAMBDA_Status", {"Lambda": lam, "SensorState": 2}, t)
            self._feed("ECU_Engine", {"EngineSpeed": 1200, "CycleCounter": k % 65536, "FuelDesired": 20.0},
                       t + 0.0002)
            self._feed("ECU_Rail", {"RailPressure": 150.0, "RailPressureSetpoint": 150.0}, t + 0.0003)
            if j % 2 == 0:
                self._feed("ECU_Intake", {"IntakePressure": 135.0, "IntakeTemp": 46.85, "IntakeO2": 0.20},
                           t + 0.0004)
                self._feed("ECU_Exhaust", {"ExhPressure": 155.0, "ExhTemp": 426.85}, t + 0.0005)
            if j == 0:
                self._feed("BENCH_Control", {"LearnEnable": 1, "BenchState": 2}, t + 0.0006)
        self.k += 1


def test_stale_lambda_freezes_learning_within_one_cycle_and_holds_theta(scenario, bench_db, tmp_path):
    cfg = daemon_config(scenario, tmp_path, "unused", guard={"activation_cycles": 20})
    n = cfg.learning.cycles_per_iteration
    b = Bench(cfg, bench_db)
    for _ in range(80):
        b.run_cycle()
    assert b.codec.rejections.by_reason.keys() == {"e2e_not_trusted"}  # only the E2E start-up frames
    learning = [r for r in b.results if r.learning]
    assert len(learning) >= 3 * n, "the learner must be learning before the fault"
    assert b.results[-1].learning and b.results[-1].freeze == 0
    thetas_before = [r.theta for r in b.results[-n:]]
    assert len({round(t, 6) for t in thetas_before}) > 1, "want a learned pattern, not a constant"
    pattern_before = b.learner.patterns()[0]
    assert max(abs(1.0 + d - th) for d, th in zip(pattern_before, thetas_before)) < 1e-12

    # lambda frames stop at the start of cycle k_stop
    n_before = len(b.results)
    b.lambda_on = False
    b.run_cycle()  # closes the last cycle that still had lambda data (its counter frame comes at k_stop)
    assert len(b.results) == n_before + 1
    pattern_ref, n_ref = b.learner.patterns()[0], len(b.results)
    b.run_cycle()  # first cycle entirely without lambda: it closes > 50 ms after the last lambda frame
    frozen_first = b.results[n_before + 1]
    assert not frozen_first.learning
    assert frozen_first.freeze & Freeze.STALE
    assert frozen_first.error is None and frozen_first.fe_measured is None
    # held: theta(k) == theta(k-N)
    assert frozen_first.theta == b.results[n_before + 1 - n].theta

    for _ in range(2 * n - 2):
        b.run_cycle()
    frozen = b.results[n_before + 1:]
    assert len(frozen) >= 2 * n - 1
    assert all(not r.learning and r.freeze & Freeze.STALE for r in frozen)
    for i, r in enumerate(b.results[n_before + 1:], start=n_before + 1):
        assert r.theta == b.results[i - n].theta, f"cycle {r.index}: theta changed while frozen"
    # after a whole number of iterations the stored pattern is exactly the one before the freeze
    shift = (len(b.results) - n_ref) % n
    pattern_after = b.learner.patterns()[0]
    assert pattern_after == pattern_ref[shift:] + pattern_ref[:shift]
    assert b.codec.rejections.total == 12  # a stale input is not a rejection

    # lambda comes back: learning resumes after the resume window, not before
    b.lambda_on = True
    first_back = len(b.results)
    for _ in range(40):
        b.run_cycle()
    back = b.results[first_back:]
    assert not any(r.learning for r in back[:cfg.guard.resume_cycles])
    assert any(r.learning for r in back), "learning never resumed after the lambda frames returned"


def test_stale_required_input_sets_the_stale_bit_for_each_model_input(scenario, bench_db, tmp_path):
    """Intake frames (MAP, MAT, intake O2) stop: frozen with STALE, theta held."""
    cfg = daemon_config(scenario, tmp_path, "unused", guard={"activation_cycles": 20})
    n = cfg.learning.cycles_per_iteration
    b = Bench(cfg, bench_db)
    for _ in range(60):
        b.run_cycle()
    assert b.results[-1].learning

    b.silent.add("ECU_Intake")
    n_before = len(b.results)
    for _ in range(4):  # ECU_Intake timeout: 5 x 20 ms = 100 ms; the last frame was 20 ms before the stop
        b.run_cycle()
    after = b.results[n_before:]
    assert after[0].learning  # closes at the stop: its data were complete
    for r in after[1:]:  # the next boundary is 120 ms after the last intake frame
        assert not r.learning and r.freeze & Freeze.STALE
        i = b.results.index(r)
        assert r.theta == b.results[i - n].theta
