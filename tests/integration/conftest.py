"""Shared fixtures of the integration tests: real python-can ``virtual`` buses, real threads,
real files, cantools frames with real E2E protection. No mocks.

Helpers:
    channel          -> a virtual-bus channel name unique to the test
    scenario         -> the shipped ``paper-case1`` scenario
    bench_db         -> cantools database of dbc/railcal.dbc (strict)
    FrameFactory     -> E2E-protected frames of a DBC, with controllable counter / CRC / DLC
    Capture          -> a listener bus in its own thread that records every frame on a channel
    running_daemon   -> context manager: a Daemon in a thread on its configured bus
    wait_until       -> poll a condition (e.g. the daemon has worked through its receive backlog)
    daemon_config    -> the bench config for a scenario on a virtual channel (guard/learning tweaks)
"""

from __future__ import annotations

import os
import re
import threading
import time
import uuid
from contextlib import contextmanager
from pathlib import Path

import can
import cantools
import pytest

from railcal.codec.e2e import COUNTER_MAX, E2EProtector, compute_crc, layout_from_message
from railcal.config import DaemonConfig
from railcal.daemon.service import Daemon
from railcal.scenario import Scenario, load_scenario
from railcal.sim.demo import config_for_scenario

ROOT = Path(__file__).resolve().parents[2]
BENCH_DBC = ROOT / "dbc" / "railcal.dbc"
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"
OTHER_DBC = ROOT / "tests" / "data" / "other_ecu.dbc"

ECU_SPEED = 10.0
"""EcuSimulator time scale: one 1200 rpm cycle (100 ms engine time) = 10 ms wall."""

ECU_PREFIXES = ("ECU_", "LAMBDA_", "BENCH_")
"""Messages of dbc/railcal.dbc that the ECU simulator (not the daemon) sends."""


def subprocess_env() -> dict[str, str]:
    """Environment for ``railcal`` subprocesses: wide, colourless rich output."""
    env = dict(os.environ)
    env.update({"COLUMNS": "250", "NO_COLOR": "1", "TERM": "dumb", "PYTHONUNBUFFERED": "1"})
    return env


def squash(text: str) -> str:
    """Collapse whitespace (rich may wrap long lines)."""
    return re.sub(r"\s+", " ", text)


@pytest.fixture
def channel(request) -> str:
    return f"railcal-it-{request.node.name}-{uuid.uuid4().hex[:8]}"


@pytest.fixture(scope="session")
def scenario() -> Scenario:
    return load_scenario("paper-case1")


@pytest.fixture(scope="session")
def bench_db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(BENCH_DBC), strict=True)


def daemon_config(scn: Scenario, state_dir: Path, channel: str, guard: dict | None = None,
                  learning: dict | None = None, **sections) -> DaemonConfig:
    """``config_for_scenario`` on a virtual channel, with optional section updates."""
    cfg = config_for_scenario(scn, state_dir, "virtual", channel)
    update = dict(sections)
    if guard:
        update["guard"] = cfg.guard.model_copy(update=guard)
    if learning:
        update["learning"] = cfg.learning.model_copy(update=learning)
    return cfg.model_copy(update=update) if update else cfg


class FrameFactory:
    """Builds frames of a DBC: cantools strict encode, then E2E counter + CRC where the message has them.

    Counters advance per message automatically; ``counter=`` forces a value (without advancing).
    """

    def __init__(self, db: cantools.database.can.Database) -> None:
        self.db = db
        self.counters: dict[str, int] = {}

    def message(self, name: str):
        return self.db.get_message_by_name(name)

    def payload(self, name: str, values: dict, counter: int | None = None) -> bytes:
        m = self.message(name)
        full = {s.name: 0 for s in m.signals if not s.multiplexer_ids}
        full.update(values)
        data = bytearray(m.encode(full, scaling=True, strict=True))
        layout = layout_from_message(m) if m.frame_id <= 0xFFFF else None
        if layout is not None:
            if counter is None:
                counter = self.counters.get(name, 0)
                self.counters[name] = (counter + 1) % (COUNTER_MAX + 1)
            data = bytearray(E2EProtector(layout, initial_counter=counter).protect(data))
            assert compute_crc(layout, data) == data[layout.crc_byte]
        return bytes(data)

    def frame(self, name: str, values: dict, t: float = 0.0, counter: int | None = None,
              data: bytes | None = None, arbitration_id: int | None = None) -> can.Message:
        m = self.message(name)
        if data is None:
            data = self.payload(name, values, counter)
        return can.Message(arbitration_id=m.frame_id if arbitration_id is None else arbitration_id,
                           is_extended_id=m.is_extended_frame, data=data, timestamp=t, check=False)


class Capture:
    """Records every frame on a virtual channel, from its own bus, in its own thread."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.messages: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self.messages.append(msg)

    def wait_for(self, predicate, timeout: float = 5.0) -> can.Message | None:
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            msgs = self.messages
            for m in msgs[seen:]:
                if predicate(m):
                    return m
            seen = len(msgs)
            time.sleep(0.002)
        return None

    def stop(self) -> list[can.Message]:
        if not self._stop.is_set():
            self._stop.set()
            self._thread.join(timeout=5.0)
            while (msg := self.bus.recv(timeout=0.0)) is not None:  # whatever is still queued
                self.messages.append(msg)
            self.bus.shutdown()
        return self.messages

    def __enter__(self) -> Capture:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_until(predicate, timeout: float = 10.0, poll: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` s passed; returns its last value."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return bool(predicate())
        time.sleep(poll)
    return True


@contextmanager
def running_daemon(cfg: DaemonConfig | Daemon, **kwargs):
    """A Daemon (built from ``cfg``, or the one given) running in its own thread; stopped and joined on exit."""
    daemon = cfg if isinstance(cfg, Daemon) else Daemon(cfg, **kwargs)
    thread = threading.Thread(target=daemon.run, name="railcal-daemon", daemon=True)
    thread.start()
    try:
        assert daemon.edge.up.wait(5.0), "daemon did not open its bus"
        yield daemon
    finally:
        daemon.stop()
        thread.join(timeout=10.0)
        assert not thread.is_alive(), "daemon thread did not stop"
