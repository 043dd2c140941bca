"""systemd integration: the notify protocol (READY, STATUS, WATCHDOG).

The unit and install-service: tests/integration/test_install_service.py; the daemon under the
unit's sandbox: tests/integration/test_unit_sandbox.py.
"""

from __future__ import annotations

import socket
import threading
import time
import uuid

import can

from railcal.daemon.notify import Notifier
from railcal.daemon.service import Daemon
from railcal.scenario import load_scenario
from railcal.sim.demo import config_for_scenario
from railcal.sim.ecu import EcuSimulator


class NotifySocket:
    """A fake $NOTIFY_SOCKET: a unix datagram socket collecting (time, message) pairs."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def close(self):
        self._stop.set()
        self._t.join(1)
        self.sock.close()

    def times(self, prefix: str) -> list[float]:
        return [t for t, m in self.messages if any(line.startswith(prefix) for line in m.splitlines())]


def test_notify_ready_status_watchdog_and_stall(tmp_path):
    ns = NotifySocket(tmp_path / "notify.sock")
    stall = threading.Event()
    stalled_at: list[float] = []

    def on_cycle(res, sample):
        if stall.is_set() and not stalled_at:
            stalled_at.append(time.monotonic())
            time.sleep(1.5)  # a hung cycle loop

    channel = f"notify-{uuid.uuid4().hex[:6]}"
    scn = load_scenario("paper-case1")
    cfg = config_for_scenario(scn, tmp_path / "state", "virtual", channel)
    notifier = Notifier({"NOTIFY_SOCKET": ns.path, "WATCHDOG_USEC": "200000"})
    daemon = Daemon(cfg, on_cycle=on_cycle, notifier=notifier)
    th = threading.Thread(target=daemon.run, daemon=True)
    t_start = time.monotonic()
    th.start()
    daemon.edge.up.wait(5)
    with can.Bus(interface="virtual", channel=channel) as bus:
        ecu = EcuSimulator(scn, bus, speed=10)
        et = threading.Thread(target=ecu.run, args=(None,), daemon=True)
        et.start()
        time.sleep(1.0)
        stall.set()
        time.sleep(2.5)
        ecu.stop()
        et.join(5)
    daemon.stop()
    th.join(10)
    ns.close()
    ready = ns.times("READY=1")
    assert len(ready) == 1 and ready[0] > t_start
    assert ns.times("STATUS=") and any("theta=" in m for _, m in ns.messages)
    pings = ns.times("WATCHDOG=1")
    assert len(pings) >= 5
    # pings every ~0.1 s while alive, none while the loop hangs for 1.5 s
    t0 = stalled_at[0]
    during = [t for t in pings if t0 + 0.05 < t < t0 + 1.45]
    assert during == []
    assert any(t > t0 + 1.5 for t in pings)  # and they resume when the loop does
    assert ns.times("STOPPING=1")


def test_notifier_is_silent_without_systemd():
    n = Notifier({})
    assert not n.enabled and n.watchdog_interval is None
    n.ready("x")
    n.watchdog()
    assert n.sent == []
