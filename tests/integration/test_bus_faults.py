"""Bus faults at the edge (issue 5): a full transmit queue (ENOBUFS) is retried with bounded
backoff and counted; SocketCAN error frames (bus-off, error passive, controller restarted) are
decoded, counted and logged; the daemon has no network listener.

The ENOBUFS source is python-can's own virtual bus with a send that fails the way a full
socketcan TX queue does (CanOperationError with errno ENOBUFS); vcan itself never queues, so
there is no real way to fill it."""

from __future__ import annotations

import errno
import logging
import shutil
import subprocess
import sys
import time
import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus

from railcal.bus.edge import CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_RESTARTED, BusEdge, describe_error_frame
from railcal.config import BusSection


class QueueFullBus(VirtualBus):
    """A virtual bus whose first ``fail`` sends find the transmit queue full (ENOBUFS)."""

    fail = 0

    def send(self, msg, timeout=None):
        if QueueFullBus.fail > 0:
            QueueFullBus.fail -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        super().send(msg, timeout)


def edge(channel: str, retries: int = 5) -> BusEdge:
    cfg = BusSection(interface="virtual", channel=channel, send_retries=retries)
    e = BusEdge(cfg, None, factory=lambda **kw: QueueFullBus(channel=kw["channel"]))
    e.open()
    return e


def test_enobufs_is_retried_with_backoff_and_counted():
    ch = f"enobufs-{uuid.uuid4().hex[:6]}"
    e = edge(ch)
    with can.Bus(interface="virtual", channel=ch) as rx:
        QueueFullBus.fail = 3
        t0 = time.monotonic()
        assert e.send(can.Message(arbitration_id=0x3A0, is_extended_id=False, data=b"\x01" * 8))
        dt = time.monotonic() - t0
        got = rx.recv(1.0)
        assert got is not None and got.arbitration_id == 0x3A0
        assert e.stats.tx_retries == 3 and e.stats.tx == 1 and e.stats.tx_failed == 0
        assert 0.006 <= dt < 0.5  # 1 + 2 + 4 ms of backoff, bounded
        # more failures than retries: the frame is dropped and counted, never an exception
        QueueFullBus.fail = 10
        assert not e.send(can.Message(arbitration_id=0x3A0, is_extended_id=False, data=b"\x02" * 8))
        assert e.stats.tx_failed == 1 and e.stats.tx_retries == 3 + 5
        assert rx.recv(0.05) is None
    QueueFullBus.fail = 0
    e.close()


@pytest.mark.parametrize("cls, d1, expect", [
    (CAN_ERR_BUSOFF, 0, "bus_off"),
    (CAN_ERR_CRTL, 0x10, "error_passive"),
    (CAN_ERR_CRTL, 0x04, "error_warning"),
    (CAN_ERR_RESTARTED, 0, "controller_restarted"),
])
def test_error_frames_are_decoded_counted_and_logged(caplog, cls, d1, expect):
    ch = f"errf-{uuid.uuid4().hex[:6]}"
    e = edge(ch)
    with can.Bus(interface="virtual", channel=ch) as tx:
        frame = can.Message(arbitration_id=cls, is_error_frame=True, is_extended_id=False,
                            data=bytes([0, d1, 0, 0, 0, 0, 0, 0]))
        assert expect in describe_error_frame(frame)
        with caplog.at_level(logging.WARNING, logger="railcal.bus"):
            tx.send(frame)
            got = e.recv(1.0)
    assert got is not None and got.is_error_frame
    assert e.stats.error_frames == 1
    assert e.stats.bus_off == (expect == "bus_off")
    assert e.stats.error_passive == (expect == "error_passive")
    assert e.stats.restarted == (expect == "controller_restarted")
    assert any(expect in getattr(r, "conditions", "") for r in caplog.records)
    e.close()


@pytest.mark.skipif(shutil.which("ss") is None, reason="ss (iproute2) not installed")
def test_daemon_process_has_no_network_listener(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "railcal.cli.app", "demo", "--cycles", "100000", "--speed", "5",
                          "--state-dir", str(tmp_path), "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(4.0)  # up and running: bus open, cycles flowing
        assert p.poll() is None
        out = subprocess.run(["ss", "-H", "-l", "-n", "-p", "-t", "-u", "-w", "-x"], capture_output=True,
                             text=True).stdout
        assert f"pid={p.pid}," not in out, out
        # and no IP socket at all, listening or not
        inet = subprocess.run(["ss", "-H", "-a", "-n", "-p", "-t", "-u", "-w"], capture_output=True, text=True).stdout
        assert f"pid={p.pid}," not in inet, inet
    finally:
        p.kill()
        p.wait()


def test_ecu_sim_mute_silences_one_message_for_a_cycle_window():
    from railcal.scenario import load_scenario
    from railcal.sim.ecu import EcuSimulator

    class Collect:
        def __init__(self):
            self.frames = []

        def send(self, msg):
            self.frames.append(msg)

    col = Collect()
    sim = EcuSimulator(load_scenario("paper-case1"), col, mute={"LAMBDA_Status": (3, 5)})
    sim.initialise()
    t = 0.0
    per_cycle = []
    for k in range(8):
        col.frames.clear()
        t += sim.cycle_unpaced(k, t)
        per_cycle.append(sum(1 for m in col.frames if m.arbitration_id == 0xD0))
    assert per_cycle == [1, 1, 1, 0, 0, 0, 1, 1]
    with pytest.raises(ValueError, match="unknown message"):
        EcuSimulator(load_scenario("paper-case1"), col, mute={"NOPE": (0, 1)})


def _gone_edge(channel: str, backoff: tuple[float, float]) -> BusEdge:
    """An edge whose bus never comes back (adapter unplugged): every open fails."""
    cfg = BusSection(interface="virtual", channel=channel, reopen_backoff_s=backoff)

    def factory(**_kw):
        raise can.CanOperationError("No such device")
    return BusEdge(cfg, None, factory=factory)


def test_reopen_gives_up_at_the_deadline_and_feeds_the_watchdog():
    import threading

    e = _gone_edge(f"gone-{uuid.uuid4().hex[:6]}", (0.05, 0.4))
    ticks = []
    t0 = time.monotonic()
    assert e.reopen(threading.Event(), lambda: ticks.append(time.monotonic()), deadline=t0 + 1.0) is False
    dt = time.monotonic() - t0
    assert 1.0 <= dt < 1.6, dt  # the deadline (max_seconds of the daemon) is kept while the bus is gone
    assert e.stats.reopens == 0
    gaps = [b - a for a, b in zip([t0] + ticks, ticks)]
    assert len(ticks) >= 4 and max(gaps) <= 0.55, gaps  # the watchdog is fed at least every 0.5 s


def test_reopen_stops_on_stop_and_backs_off():
    import threading

    e = _gone_edge(f"gone-{uuid.uuid4().hex[:6]}", (0.05, 0.2))
    stop = threading.Event()
    threading.Timer(0.6, stop.set).start()
    attempts = []
    t0 = time.monotonic()
    assert e.reopen(stop, lambda: attempts.append(1)) is False
    assert time.monotonic() - t0 < 1.2
    # 0.05, 0.1, 0.2, 0.2 ... s between attempts: a handful, not a tight loop
    assert 2 <= len(attempts) <= 12, len(attempts)
