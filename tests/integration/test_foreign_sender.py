"""Integrity on the bus: a second node sending railcal's output IDs is detected, counted, reported
(FaultBits/FreezeReason foreign_sender in RC_Status2) and stops learning; optionally theta too."""

from __future__ import annotations

import threading

import can
import pytest
from conftest import ECU_SPEED, FrameFactory, daemon_config, running_daemon, wait_until

from railcal.codec.dbcload import DbcSet
from railcal.codec.status import Fault, Freeze, StatusCodec
from railcal.sim.ecu import EcuSimulator, bench_dbc_path


def forged_theta(bench_db) -> can.Message:
    """RC_Theta with theta 1.6 and a VALID E2E CRC/counter: what a second calibrator would send."""
    return FrameFactory(bench_db).frame("RC_Theta", {"Theta": 1.6, "Cell": 0, "ThetaValid": 1, "CycleRef": 0})


@pytest.mark.parametrize("mode", ["freeze", "stop_sending"])
def test_a_foreign_rc_theta_freezes_learning_and_is_reported(scenario, bench_db, channel, tmp_path, mode):
    cfg = daemon_config(scenario, tmp_path / "state", channel)
    cfg = cfg.model_copy(update={"output": cfg.output.model_copy(update={"on_foreign_sender": mode})})
    status = StatusCodec(DbcSet.load([bench_dbc_path()]), "RC_Status", "RC_Status2")
    with running_daemon(cfg) as daemon:
        with can.Bus(interface="virtual", channel=channel) as ecu_bus, \
                can.Bus(interface="virtual", channel=channel) as intruder, \
                can.Bus(interface="virtual", channel=channel) as listener:
            ecu = EcuSimulator(scenario, ecu_bus, speed=ECU_SPEED)
            t = threading.Thread(target=lambda: ecu.run(None), daemon=True)
            t.start()
            try:
                assert wait_until(lambda: daemon.stats.learning_cycles > 20, timeout=60), daemon.counters()
                intruder.send(forged_theta(bench_db))
                assert wait_until(lambda: daemon.stats.foreign_frames == 1, timeout=10)
                theta_frames_before = daemon.stats.theta_frames
                learning_at = daemon.stats.learning_cycles
                cycles_at = daemon.stats.cycles
                assert wait_until(lambda: daemon.stats.cycles > cycles_at + 30, timeout=60)
                # no learning after the foreign frame (the cycle in flight may still count)
                assert daemon.stats.learning_cycles <= learning_at + 1
                assert daemon.last_result.freeze & Freeze.FOREIGN_SENDER
                assert daemon.fault_bits() & Fault.FOREIGN_SENDER
                # RC_Status2 on the bus says so, by name
                rep = None
                while rep is None or not rep.wide or not rep.fault_bits & Fault.FOREIGN_SENDER:
                    msg = listener.recv(timeout=5.0)
                    assert msg is not None, "no status frame"
                    rep = status.decode(msg) or rep
                assert "foreign_sender" in rep.faults and "foreign_sender" in rep.freeze
                sent_after = daemon.stats.theta_frames - theta_frames_before
                if mode == "stop_sending":
                    assert sent_after <= 1  # at most the one in flight at the detection
                else:
                    assert sent_after > 20  # the held theta keeps going out
            finally:
                ecu.stop()
                t.join(timeout=10)
    assert daemon.counters()["foreign_frames"] == 1
