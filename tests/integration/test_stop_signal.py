"""A stop signal always stops the daemon (the VM's "stop hang", issue 4).

Root cause: on CPython 3.11, ``queue.SimpleQueue.get(timeout=t)`` blocks *forever* when a signal
handler, run from inside the wait after EINTR, finishes after the wait's deadline: the remaining
time comes out negative and the C code passes it on as "no timeout". The daemon's main thread
waits exactly there and takes SIGTERM; under QEMU emulation the handler regularly finished late.
With the bus idle or in reopen backoff nothing else woke the queue, so the daemon hung until the
20 s stop watchdog. ``Daemon.stop()`` now puts a wake-up item in the queue (``SimpleQueue.put``
is reentrant) and the reader ticks while idle.

Each case runs in a real subprocess so that a regression shows as a timeout, not a hung suite."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import uuid

import pytest

PRELUDE = textwrap.dedent("""
    import queue, signal, sys, time
    from pathlib import Path
    import can
    from can.interfaces.virtual import VirtualBus
    from railcal.daemon.service import Daemon
    from railcal.scenario import load_scenario
    from railcal.sim.demo import config_for_scenario

    def slow_stop(daemon):
        def handler(signum, frame):
            time.sleep(0.15)   # longer than any 0.05 s wait of the main loop: the CPython trap
            daemon.stop()
        return handler
""")


def run_child(body: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PRELUDE + textwrap.dedent(body)], capture_output=True,
                          text=True, timeout=timeout)


def test_the_cpython_trap_is_real_here():
    """Guard the test's premise: if a future CPython fixes SimpleQueue, this says so (and the
    daemon's protection becomes belt-and-braces rather than a fix)."""
    try:
        r = run_child("""
            q = queue.SimpleQueue()
            signal.signal(signal.SIGALRM, lambda s, f: time.sleep(0.1))
            signal.setitimer(signal.ITIMER_REAL, 0.02)
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                print("empty")
        """, timeout=5.0)
    except subprocess.TimeoutExpired:
        return  # the trap: get() never returned
    if sys.version_info < (3, 12):
        pytest.fail(f"SimpleQueue.get returned on {sys.version}: {r.stdout!r} {r.stderr!r}")


def test_slow_signal_handler_on_an_idle_bus_stops_the_daemon(tmp_path):
    ch = f"stop-idle-{uuid.uuid4().hex[:8]}"
    r = run_child(f"""
        cfg = config_for_scenario(load_scenario("paper-case1"), Path({str(tmp_path)!r}), "virtual", {ch!r})
        d = Daemon(cfg)
        signal.signal(signal.SIGALRM, slow_stop(d))
        signal.setitimer(signal.ITIMER_REAL, 0.5, 0.3)   # repeated: lands inside many waits
        t0 = time.monotonic()
        rc = d.run()
        signal.setitimer(signal.ITIMER_REAL, 0)
        print("stopped", rc, round(time.monotonic() - t0, 3))
    """)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("stopped 0"), r.stdout


def test_slow_signal_handler_while_the_bus_is_lost_stops_the_daemon(tmp_path):
    """No frames and no idle ticks: the reader sits in a long reopen backoff. Only stop()'s own
    wake-up can end the main loop's wait."""
    ch = f"stop-lost-{uuid.uuid4().hex[:8]}"
    r = run_child(f"""
        opened = []
        class Gone(VirtualBus):
            def _recv_internal(self, timeout):
                raise can.CanOperationError("Network is down")
        def factory(**kw):
            if opened:
                raise can.CanOperationError("No such device")
            opened.append(1)
            return Gone(channel=kw["channel"])
        cfg = config_for_scenario(load_scenario("paper-case1"), Path({str(tmp_path)!r}), "virtual", {ch!r})
        cfg = cfg.model_copy(update={{"bus": cfg.bus.model_copy(update={{"reopen_backoff_s": (30.0, 60.0)}})}})
        d = Daemon(cfg, bus_factory=factory)
        signal.signal(signal.SIGALRM, slow_stop(d))
        signal.setitimer(signal.ITIMER_REAL, 1.0)
        t0 = time.monotonic()
        rc = d.run()
        print("stopped", rc, round(time.monotonic() - t0, 3), d.edge.stats.lost)
    """, timeout=25.0)
    assert r.returncode == 0, r.stderr[-2000:]
    words = r.stdout.split()
    assert words[:2] == ["stopped", "0"], r.stdout
    assert float(words[2]) < 10.0, r.stdout     # far below the 30 s backoff
    assert int(words[3]) == 1, r.stdout         # the bus really was lost during the wait
