"""Issue 15: a cycle the O2 model rejects is frozen under its own reason ("model_rejects"), with the
quantity and the value logged, not "stale" (every signal is fresh). The mapping mistake of the
issue: a gauge boost pressure read as absolute (``relative = true`` forgotten)."""

from __future__ import annotations

import logging

from conftest import daemon_config
from test_stale_freeze import Bench

from railcal.codec.status import Freeze


class GaugeBench(Bench):
    """The bench of test_stale_freeze, its ECU_Intake frame carrying a gauge pressure when asked."""

    gauge = False

    def _feed(self, name, values, t):
        if name == "ECU_Intake" and self.gauge:
            values = {**values, "IntakePressure": values["IntakePressure"] - 101.325}  # 33.7 kPa: plausible as absolute
        super()._feed(name, values, t)


def test_gauge_boost_freezes_as_model_rejects_with_quantity_logged(scenario, bench_db, tmp_path, caplog):
    cfg = daemon_config(scenario, tmp_path, "unused", guard={"activation_cycles": 20})
    b = GaugeBench(cfg, bench_db)
    for _ in range(60):
        b.run_cycle()
    assert b.results[-1].learning and b.learner.model_rejections == 0
    b.gauge = True
    with caplog.at_level(logging.WARNING, logger="railcal.learner"):
        for _ in range(30):
            b.run_cycle()
    last = b.results[-20:]
    assert all(r.freeze & Freeze.MODEL_REJECTS and not r.learning for r in last)
    assert "model_rejects" in Freeze.describe(last[-1].freeze)
    assert not any(r.freeze & Freeze.STALE for r in last), "every signal is fresh: not 'stale'"
    assert b.learner.model_rejections >= 20
    recs = [r for r in caplog.records if "O2 model rejects" in r.getMessage()]
    # logged when the rejected quantity changes (and every 1000th time), not every cycle: here the
    # combustion (m_f: no O2 excess with that little air), then the model's restart (F_e)
    assert 1 <= len(recs) <= 3 < b.learner.model_rejections
    assert recs[0].quantity == "m_f" and recs[0].value == 2e-05 and "rich" in recs[0].reason
    assert abs(recs[0].inputs["intake_pressure"] - 33675.0) < 10.0  # the offending input, SI
    # mapping fixed: the model accepts the inputs again, learning resumes after the warm-up
    b.gauge = False
    for _ in range(30):
        b.run_cycle()
    assert not b.results[-1].freeze & Freeze.MODEL_REJECTS and b.results[-1].learning
