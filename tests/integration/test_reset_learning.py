"""Issue 14 item 4, the reset: ``BENCH_Control.ResetLearning`` acts on its rising edge in the daemon
(virtual bus, the ECU simulator's own E2E-protected bench frame), ``railcal reset-learning``
asks a running ``railcal run`` (a real subprocess) by SIGUSR1 to the pid in the lock file, or sets
the stored state aside when no daemon runs; the diagnostic clears on a reset."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time

import can
from conftest import BENCH_TOML, ECU_SPEED, Capture, daemon_config, running_daemon, subprocess_env, wait_until
from test_stale_freeze import Bench

from railcal.config import InputSpec, load_config
from railcal.daemon.state import (
    LOCK_FILE,
    LearnedState,
    StateIdentity,
    StateStore,
    lock_holder,
    newest,
    read_generations,
)
from railcal.sim.ecu import EcuSimulator

THETA_ID = 0x3A0
RAILCAL = [sys.executable, "-m", "railcal.cli.app"]


class PulsingEcu(EcuSimulator):
    """The ECU simulator whose bench frame raises ResetLearning during the cycles in ``high``."""

    def __init__(self, *args, high: range = range(0), **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.high = high

    def _values(self, name):
        v = super()._values(name)
        if name == "BENCH_Control":
            v["ResetLearning"] = 1 if self.cycle in self.high else 0
        return v


def with_reset_input(cfg):
    inputs = dict(cfg.inputs)
    inputs["reset_learning"] = InputSpec(message="BENCH_Control", signal="ResetLearning")
    return cfg.model_copy(update={"inputs": inputs})


def run_pulsing(scenario, channel, cycles, high):
    with can.Bus(interface="virtual", channel=channel) as bus:
        return PulsingEcu(scenario, bus, speed=ECU_SPEED, high=high).run(cycles)


def test_rising_edge_of_reset_learning_resets_once_saves_and_learns_again(scenario, bench_db, channel, tmp_path,
                                                                         caplog):
    state_dir = tmp_path / "state"
    cfg = with_reset_input(daemon_config(scenario, state_dir, channel))
    with caplog.at_level(logging.INFO, logger="railcal.daemon"), Capture(channel) as cap:
        with running_daemon(cfg) as d:
            # high for 5 cycles (5 frames at the 100 ms bench period = 1 cycle at 1200 rpm): one edge, one reset
            run_pulsing(scenario, channel, 480, range(250, 255))
            assert wait_until(lambda: d.stats.cycles >= 479), d.counters()
        frames = cap.stop()
    assert d.stats.learning_resets == 1 and d.resets == 1 and d.learner.resets == 1
    rec = [r for r in caplog.records if r.getMessage().startswith("learning reset")]
    assert len(rec) == 1 and rec[0].source == "ResetLearning" and rec[0].cells == 1
    assert abs(rec[0].theta_before["0"] - 1.0) > 0.01, "nothing learned before the reset: it would prove nothing"
    thetas = [bench_db.decode_message(m.arbitration_id, m.data)["Theta"] for m in frames
              if m.arbitration_id == THETA_ID]
    learned = max(range(len(thetas)), key=lambda i: abs(thetas[i] - 1.0) if i < len(thetas) // 2 else 0)
    assert any(t == 1.0 for t in thetas[learned:]), "theta 1 sent after the reset"
    # learning started again after a fresh warm-up and the reset count is in the saved state
    assert d.learner.warmup.has_learned and d.learner.cells
    st = StateStore(state_dir).load().state
    assert st is not None and st.resets == 1


def test_reset_bit_held_high_from_the_start_does_not_reset(scenario, channel, tmp_path):
    cfg = with_reset_input(daemon_config(scenario, tmp_path / "state", channel))
    with running_daemon(cfg) as d:
        run_pulsing(scenario, channel, 150, range(0, 60))  # 1 at start, then 0: no rising edge
        assert wait_until(lambda: d.stats.cycles >= 149), d.counters()
    assert d.stats.learning_resets == 0


def test_reset_clears_the_diagnostic_and_learns_again(scenario, bench_db, tmp_path):
    cfg = daemon_config(scenario, tmp_path, "unused", guard={"activation_cycles": 20},
                        learning={"diagnostic": True, "diagnostic_limit": (0.9999, 1.0001),
                                  "diagnostic_debounce_cycles": 3})
    b = Bench(cfg, bench_db)
    for _ in range(80):
        b.run_cycle()
    assert b.learner.diag.active and "exceeds" in b.learner.diag.reason
    assert not b.results[-1].learning
    before = b.learner.reset_learning()
    assert set(before) == {0} and before[0] != 1.0
    assert not b.learner.diag.active and b.learner.cells == {} and b.learner.theta == 1.0
    for _ in range(40):
        b.run_cycle()
    assert any(r.learning for r in b.results[-20:]), "learning resumed after the reset's warm-up"


# -- railcal reset-learning ---------------------------------------------------------------------------

def write_config(tmp_path, state_dir):
    text = BENCH_TOML.read_text()
    text = text.replace('interface = "socketcan"', 'interface = "virtual"').replace('channel = "can0"',
                                                                                   f'channel = "reset-{os.getpid()}"')
    text = text.replace('directory = "/var/lib/railcal"', f'directory = "{state_dir}"')
    path = tmp_path / "railcal.toml"
    path.write_text(text)
    return path


def railcal(*args, timeout=60):
    return subprocess.run([*RAILCAL, *args], capture_output=True, text=True, env=subprocess_env(), timeout=timeout)


def test_reset_learning_command_asks_the_running_daemon_then_sets_aside_without_one(tmp_path):
    state_dir = tmp_path / "state"
    config = write_config(tmp_path, state_dir)
    cfg = load_config(config)
    store = StateStore(state_dir, StateIdentity.from_config(cfg, THETA_ID))
    seeded = LearnedState(10, {0: [0.08] * 10}, {0: 30}, {}, seq=4)
    store.save(seeded)
    del store

    # no daemon: --config alone is "no daemon" (exit 1), nothing touched
    r = railcal("reset-learning", "--config", str(config))
    assert r.returncode == 1 and "no railcal daemon runs" in r.stderr and "Traceback" not in r.stderr
    assert newest(read_generations(state_dir)).state.cells == {0: [0.08] * 10}

    daemon = subprocess.Popen([*RAILCAL, "run", "--config", str(config)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=subprocess_env())
    try:
        deadline = time.monotonic() + 60
        holder = None
        while time.monotonic() < deadline and daemon.poll() is None:
            holder = lock_holder(state_dir)
            if holder is not None and holder.pid == daemon.pid and holder.takes:
                break
            time.sleep(0.05)
        assert holder is not None and holder.takes == {"reset-learning": "SIGUSR1"}, daemon.poll()
        r = railcal("reset-learning", "--config", str(config))
        assert r.returncode == 0, r.stderr
        assert f"learning reset by the daemon (pid {daemon.pid})" in r.stdout and "theta = 1 in every cell" in r.stdout
        st = newest(read_generations(state_dir)).state
        assert st.cells == {} and st.resets == 1 and st.seq == seeded.seq + 1
        # a second request is a second reset
        assert railcal("reset-learning", "--state-dir", str(state_dir)).returncode == 0
        assert newest(read_generations(state_dir)).state.resets == 2
        assert daemon.poll() is None, "SIGUSR1 must not end the daemon"
    finally:
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=60)
    assert daemon.returncode == 0, err
    assert "state restored" in err and err.count("learning reset") == 2 and "source=SIGUSR1" in err
    assert (state_dir / LOCK_FILE).read_text() == ""

    # no daemon, --state-dir: the generations are set aside and named
    r = railcal("reset-learning", "--state-dir", str(state_dir))
    assert r.returncode == 0, r.stderr
    moved = [ln.split(": ", 1)[1] for ln in r.stdout.splitlines() if ln.startswith("set aside: ")]
    assert len(moved) == 2 and all(".reset-" in m and os.path.isfile(m) for m in moved)
    assert not (state_dir / "state-a.json").exists() and not (state_dir / "state-b.json").exists()
    r = railcal("reset-learning", "--state-dir", str(state_dir))
    assert r.returncode == 1 and "nothing to reset" in r.stderr
    r = railcal("reset-learning", "--state-dir", str(tmp_path), "--json")
    doc = json.loads(r.stdout)
    assert r.returncode == 1 and doc["reset"] is False and "no learned state" in doc["message"]
    assert not (tmp_path / LOCK_FILE).exists(), "no lock file made where nothing is stored"
    # bad input
    r = railcal("reset-learning")
    assert r.returncode == 2 and "give --config" in r.stderr
    r = railcal("reset-learning", "--state-dir", str(config))
    assert r.returncode == 2 and "not a directory" in r.stderr


def test_a_holder_that_does_not_take_resets_is_not_signalled(tmp_path):
    """A process holding the lock without advertising the request (an older daemon) is left alone:
    SIGUSR1's default action would end it."""
    holder = subprocess.Popen([sys.executable, "-c", "import sys; from railcal.daemon.state import StateStore; "
                               "s = StateStore(sys.argv[1]).lock(); print('locked', flush=True); sys.stdin.read()",
                               str(tmp_path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        r = railcal("reset-learning", "--state-dir", str(tmp_path))
        assert r.returncode == 1 and "does not take reset requests" in r.stderr
        assert holder.poll() is None
    finally:
        holder.stdin.close()
        assert holder.wait(timeout=30) == 0
