"""Issue 14 item 3: ``lead = "auto"`` follows the measured actuation delay. The ECU simulator on the
virtual bus applies every answer one cycle late (``late_share = 1``, as ``--late-share 1``); the
daemon measures that from the echo's cycle reference and moves the lead from 1 to 2, once, logged.
Lockstepped on engine time (railcal.sim.demo.run_demo), so the figures do not depend on the load."""

from __future__ import annotations

import logging

import numpy as np

from railcal.daemon.applied import LATCH_MIN_ECHOES, AppliedTracker
from railcal.sim.demo import run_demo


def p2p_after(s: dict) -> float:
    f = np.asarray(s["_trace"]["actual_mg"])[-300:]
    return float(f.max() - f.min())


def test_auto_lead_adds_the_measured_latch_delay(scenario, tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="railcal.daemon"):
        auto = run_demo(scenario.updated(learning={"lead": "auto"}), 1500, 10.0, tmp_path / "auto", late_share=1.0)
    d = auto["daemon"]
    assert auto["ecu_late_injections"] > 1400 and auto["on_time_share"] == 0.0
    assert d["latch_delay_cycles"] == 1 and d["lead"] == 2
    changes = [r for r in caplog.records if r.getMessage() == "lead follows the measured latch delay"]
    assert len(changes) == 1 and (changes[0].lead_before, changes[0].lead) == (1, 2)
    # with the lead matched, one cycle late converges like on time (paper case 1: 422 / 542 cycles)
    assert abs(auto["fuel_error_pct_after"]) < 0.1 and p2p_after(auto) < 0.1
    assert auto["cycles_to_0_5pct"] is not None and 0 < auto["cycles_to_0_5pct"] < 700

    fixed = run_demo(scenario.updated(learning={"lead": 1}), 1500, 10.0, tmp_path / "fixed", late_share=1.0)
    assert fixed["daemon"]["lead"] == 1  # a configured lead is kept, the delay still measured
    assert fixed["daemon"]["latch_delay_cycles"] == 1
    assert p2p_after(fixed) > 10 * p2p_after(auto)  # the mismatched lead leaves the rail wave in the fuel


def test_latch_delay_hysteresis():
    t = AppliedTracker()
    k = 0

    def feed(n: int, late_every: int | None) -> None:
        nonlocal k
        for i in range(n):
            late = late_every is not None and i % late_every == 0
            t.echo(k, 1.0, (k - 1) % 256 if late else k % 256)
            k += 1

    feed(LATCH_MIN_ECHOES - 1, 1)  # all late, but too few echoes to judge
    assert t.latch_cycles == 0
    feed(1, 1)
    assert t.latch_cycles == 1
    feed(100, 2)  # half late: inside the hysteresis band, stays
    assert t.latch_cycles == 1 and 0.45 < t.mean_delay < 0.55
    feed(100, 5)  # 20 % late: below 0.3, back to on time
    assert t.latch_cycles == 0
    feed(100, 2)  # half late again: stays on time
    assert t.latch_cycles == 0
    t.echo(k, 1.0, (k - 40) % 256)  # an answer from before a gap is not a latch delay
    assert max(t._delays) <= 1
