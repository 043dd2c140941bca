"""The daemon and the ECU simulator on python-can's in-process virtual bus: real frames, real
threads, real state files."""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time

import can
import pytest
from conftest import (
    ECU_PREFIXES,
    ECU_SPEED,
    Capture,
    FrameFactory,
    daemon_config,
    running_daemon,
    subprocess_env,
    wait_until,
)

from railcal.codec.e2e import E2EChecker, E2EStatus, layout_from_message, read_counter
from railcal.daemon.service import Daemon
from railcal.daemon.state import StateStore
from railcal.sim.ecu import THETA_FALLBACK_TIMEOUT, THETA_RAILCAL, EcuSimulator

THETA_ID, STATUS_ID = 0x3A0, 0x3A1


def run_ecu(scenario, channel, cycles, progress=None, **kwargs):
    with can.Bus(interface="virtual", channel=channel) as bus:
        ecu = EcuSimulator(scenario, bus, speed=ECU_SPEED, **kwargs)
        return ecu.run(cycles, progress)


def theta_of(bench_db, msg: can.Message) -> dict:
    return bench_db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)


# -- 4. restart ------------------------------------------------------------------------------------

def test_restart_restores_the_persisted_theta_exactly(scenario, bench_db, channel, tmp_path):
    state_dir = tmp_path / "state"
    cfg = daemon_config(scenario, state_dir, channel)
    with Capture(channel) as cap1:
        with running_daemon(cfg) as d1:
            rec = run_ecu(scenario, channel, 300)
            # on a loaded machine the daemon may lag the 10x simulator: let it finish the received cycles
            assert wait_until(lambda: d1.stats.cycles >= 299), d1.counters()
        frames1 = cap1.stop()
    assert d1.stats.learning_cycles > 50, d1.counters()
    thetas1 = [theta_of(bench_db, m) for m in frames1 if m.arbitration_id == THETA_ID]
    last = thetas1[-1]
    assert last["ThetaValid"] == 1
    assert abs(last["Theta"] - 1.0) > 0.01, "nothing learned: the restart test would prove nothing"
    assert rec.theta_rx > 100 and rec.theta_rejected == 0

    report = StateStore(state_dir).load()
    assert report.problems == [] and report.state is not None
    assert report.state.cells == d1.learner.patterns()
    assert 1.0 + report.state.cells[0][-1] == pytest.approx(last["Theta"], abs=5e-5)  # newest entry = theta

    d2 = Daemon(cfg)
    assert d2.restored.state is not None and d2.restored.state.seq == report.state.seq
    assert d2.learner.patterns() == report.state.cells  # restored exactly, not re-initialised
    with Capture(channel) as cap2:
        with running_daemon(d2):
            first = cap2.wait_for(lambda m: m.arbitration_id == THETA_ID, timeout=5.0)
    assert first is not None, "the restarted daemon sent no theta frame"
    got = theta_of(bench_db, first)
    assert got["Theta"] == pytest.approx(last["Theta"], abs=1e-4)
    assert got["ThetaValid"] == 1 and got["Cell"] == last["Cell"]
    # the second daemon saved on shutdown without corrupting anything
    again = StateStore(state_dir).load()
    assert again.problems == [] and again.state.cells == report.state.cells
    assert again.state.seq == report.state.seq + 1


# -- 5. the ECU falls back when the daemon stops ----------------------------------------------------

CYCLE_WALL_S = 0.1 / ECU_SPEED  # one 1200 rpm cycle of the simulator, in wall time


def cycle_at(wall: dict[int, float], t: float) -> int:
    """The cycle the simulator was handling at wall time ``t`` (its clock is the event it processes)."""
    return max(k for k, tk in wall.items() if tk <= t)


def lag_cycles(wall: dict[int, float], ks) -> int:
    """How many cycles the simulator was behind its schedule, at worst, at the cycle starts ``ks``."""
    base = min(t - k * CYCLE_WALL_S for k, t in wall.items())
    late = max(wall[k] - base - k * CYCLE_WALL_S for k in ks if k in wall)
    return math.ceil(max(0.0, late - 0.002) / CYCLE_WALL_S)  # 2 ms of slack for the measurement


def test_ecu_reverts_to_theta_1_when_the_daemon_stops(scenario, bench_db, channel, tmp_path):
    # learning from cycle ~40, so that theta != 1 long before the stop (even if a loaded daemon lags)
    cfg = daemon_config(scenario, tmp_path / "state", channel, guard={"activation_cycles": 30})
    k_stop, after = 150, 40  # 40 cycles = 4 s engine time after the stop
    wall: dict[int, float] = {}
    daemon = Daemon(cfg)
    thread = threading.Thread(target=daemon.run, daemon=True)
    with Capture(channel) as cap:
        thread.start()
        assert daemon.edge.up.wait(5.0)

        def progress(k):
            wall[k] = time.time()
            if k == k_stop:
                daemon.stop()

        rec = run_ecu(scenario, channel, k_stop + after, progress)
        thread.join(10.0)
        assert not thread.is_alive()
        frames = cap.stop()
    theta_frames = [m for m in frames if m.arbitration_id == THETA_ID]
    k_last = cycle_at(wall, theta_frames[-1].timestamp)  # cycle in which the last theta frame came
    # (stop() ends the loop at its next turn; a descheduled daemon may finish the turn in flight later,
    # and a daemon behind its receive queue on a loaded machine stops with cycles still queued)
    assert k_stop - 15 <= k_last <= k_stop + 15

    src = rec.source
    assert len(src) == k_stop + after
    # before: theta from railcal. (On an idle machine every cycle; tolerance because at 10x the ECU's 500 ms
    # timeout is 50 ms of wall time, which an overloaded machine exceeds by descheduling the daemon.)
    before = src[20:k_last + 1]
    assert sum(s == THETA_RAILCAL for s in before) >= 0.5 * len(before), before
    assert any(abs(th - 1.0) > 1e-3 for th in rec.theta[20:k_last + 1]), "theta from railcal was never != 1"
    last_railcal = max(k for k, s in enumerate(src) if s == THETA_RAILCAL)
    fb = last_railcal + 1
    # after: fallback (timeout) with theta exactly 1 until the end, >= 1 s engine time
    assert all(s == THETA_FALLBACK_TIMEOUT for s in src[fb:]), src[fb:]
    assert all(th == 1.0 for th in rec.theta[fb:])
    assert len(src) - fb >= 10
    # within the 500 ms engine-time timeout = 5 cycles of 100 ms, + 1 for where in its cycle the last frame
    # came. Behind schedule the simulator's clock is the event it handles (injection at mid-cycle), so a
    # frame that came after an injection counts from the next one: one cycle more at most
    # (test_ecu_sim_times_theta_frames_by_arrival).
    on_schedule = lag_cycles(wall, range(k_last, fb + 1)) == 0
    assert fb <= k_last + 6 + (0 if on_schedule else 1), (k_last, fb, on_schedule, src[k_last - 2:fb + 2])
    if on_schedule:  # and not before the timeout
        assert fb >= k_last + 5, (k_last, fb, src[k_last - 2:fb + 2])
    # the ECU says so on the bus, too
    inj_id = bench_db.get_message_by_name("ECU_Injection").frame_id
    inj = [bench_db.decode_message(inj_id, m.data, decode_choices=False) for m in frames if m.arbitration_id == inj_id]
    assert inj[-1]["ThetaSource"] == THETA_FALLBACK_TIMEOUT and inj[-1]["ThetaApplied"] == pytest.approx(1.0)
    assert any(d["ThetaSource"] == THETA_RAILCAL for d in inj)


class ThetaSender:
    """A minimal stand-in for the daemon's output: valid RC_Theta frames every ``period`` s of wall time
    (the subject of these tests is the simulator, so nothing heavy runs next to it)."""

    def __init__(self, bench_db, channel: str, period: float = 0.005, theta: float = 1.05) -> None:
        self.ff = FrameFactory(bench_db)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.period, self.theta = period, theta
        self.sent: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.bus.send(self.ff.frame("RC_Theta", {"Theta": self.theta, "Cell": 0, "ThetaValid": 1}))
            self.sent.append(time.time())
            self._stop.wait(self.period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()


def test_ecu_sim_does_not_fall_back_while_theta_frames_are_queued(scenario, bench_db, channel):
    """Regression: a simulator that runs behind schedule must still take the theta frames already
    received (HEAD 07fae91^ handled overdue cycles without reading the bus and fell back to theta = 1
    although RC_Theta kept coming)."""

    def progress(k):
        if k == 60:
            time.sleep(0.6)  # the simulator's thread is descheduled for 6 s of engine time (CPU contention)

    timeout_s = 3.0  # engine time = 300 ms wall: shorter than the stall, far longer than the sender's period
    sender = ThetaSender(bench_db, channel)
    try:
        rec = run_ecu(scenario, channel, 110, progress, theta_timeout_s=timeout_s)
    finally:
        sender.close()
    gaps = [b - a for a, b in zip(sender.sent, sender.sent[1:])]
    if max(gaps) >= 0.5 * timeout_s / ECU_SPEED:
        pytest.skip(f"the theta sender itself paused {max(gaps) * 1e3:.0f} ms: machine too loaded for this test")
    assert rec.theta_rejected == 0
    assert all(s == THETA_RAILCAL for s in rec.source[5:]), \
        [k for k, s in enumerate(rec.source) if k >= 5 and s != THETA_RAILCAL]
    assert all(th == pytest.approx(1.05) for th in rec.theta[5:])


def test_ecu_sim_times_theta_frames_by_arrival(scenario, bench_db, channel):
    """Regression: a theta frame that waited in the simulator's queue while it was behind schedule must not
    be credited as fresh when it is finally processed (07fae91 stamped it with the processing time and
    fell back ~55 cycles after the last frame instead of <= 6)."""
    k_stop = 80
    wall: dict[int, float] = {}
    sender = ThetaSender(bench_db, channel, period=0.002)

    def progress(k):
        wall[k] = time.time()
        if k == k_stop:
            time.sleep(0.005)  # a frame or two arrive and wait in the queue
            sender.stop()
            time.sleep(0.3)  # then the simulator's thread is descheduled for 300 ms (3 s engine time)

    try:
        rec = run_ecu(scenario, channel, k_stop + 70, progress)
    finally:
        sender.close()
    k_last = cycle_at(wall, sender.sent[-1])
    assert k_last == k_stop
    fb = max(k for k, s in enumerate(rec.source) if s == THETA_RAILCAL) + 1
    assert fb <= k_last + 7, (k_last, fb)  # behind schedule: counted from the next injection at worst
    assert all(s == THETA_FALLBACK_TIMEOUT for s in rec.source[fb:])


# -- 6. every frame the daemon sends -----------------------------------------------------------------

def test_every_daemon_frame_is_valid_and_only_theta_and_status_ids(scenario, bench_db, channel, tmp_path):
    cfg = daemon_config(scenario, tmp_path / "state", channel)
    with Capture(channel) as cap:
        with running_daemon(cfg) as daemon:
            rec = run_ecu(scenario, channel, 200)
            assert wait_until(lambda: daemon.stats.cycles >= 199), daemon.counters()
            time.sleep(0.25)  # a couple more periodic frames without the ECU
        frames = cap.stop()
    counters = daemon.counters()
    ecu_ids = {m.frame_id for m in bench_db.messages if m.name.startswith(ECU_PREFIXES)}
    assert len(ecu_ids) == 7
    ecu_frames = [m for m in frames if m.arbitration_id in ecu_ids and not m.is_extended_id]
    ours = [m for m in frames if not (m.arbitration_id in ecu_ids and not m.is_extended_id)]
    assert len(ecu_frames) == rec.frames_tx
    assert {m.arbitration_id for m in ours} == {THETA_ID, STATUS_ID, STATUS_ID + 1}  # RC_Status2 = 0x3A2
    assert len(ours) == counters["frames_tx"]
    assert counters["tx_failed"] == 0

    checkers = {}
    refs = []
    statuses = {THETA_ID: [], STATUS_ID: [], STATUS_ID + 1: []}
    counters_seen = {THETA_ID: [], STATUS_ID: [], STATUS_ID + 1: []}
    for m in ours:
        assert not m.is_extended_id and not m.is_remote_frame and not m.is_error_frame and not m.is_fd
        msg = bench_db.get_message_by_frame_id(m.arbitration_id)
        assert m.dlc == msg.length == len(m.data) == 8
        decoded = msg.decode(m.data, decode_choices=False)  # raises on anything cantools cannot decode
        for sig in msg.signals:
            if sig.minimum is not None:
                assert sig.minimum <= decoded[sig.name] <= sig.maximum, (msg.name, sig.name, decoded)
        layout = layout_from_message(msg)
        chk = checkers.setdefault(m.arbitration_id, E2EChecker(layout, max_delta_counter=1))
        statuses[m.arbitration_id].append(chk.check(m.data))
        counters_seen[m.arbitration_id].append(read_counter(layout, m.data))
        if m.arbitration_id == THETA_ID:
            refs.append(decoded["CycleRef"])
            assert decoded["ThetaValid"] == 1
            assert cfg.learning.theta_min <= decoded["Theta"] <= cfg.learning.theta_max
            assert decoded["Cell"] == 0
        elif m.arbitration_id == STATUS_ID:
            assert decoded["LearnState"] in (0, 1, 2, 3, 4)
        else:  # RC_Status2: the 16-bit masks agree with RC_Status's low bytes
            assert decoded["LayoutVersion"] == 1
    for fid in (THETA_ID, STATUS_ID, STATUS_ID + 1):
        assert set(statuses[fid]) == {E2EStatus.OK}, (hex(fid), statuses[fid])
        seq = counters_seen[fid]
        assert seq[0] == 0  # a fresh daemon starts its alive counters at 0
        assert all((b - a) % 15 == 1 for a, b in zip(seq, seq[1:])), hex(fid)
        assert 15 not in seq
    n_theta = len(statuses[THETA_ID])
    assert n_theta >= counters["cycles"] >= 195
    # CycleRef: the low byte of the cycle counter each theta answers; every cycle gets its own theta
    assert len(set(refs)) >= 0.95 * min(counters["cycles"], 256)
    last_counter = len(rec.source) - 1  # the ECU's last ECU_Engine.CycleCounter
    assert refs[-1] in (last_counter & 0xFF, (last_counter - 1) & 0xFF)
    assert len(statuses[STATUS_ID]) >= 5 and len(statuses[STATUS_ID + 1]) == len(statuses[STATUS_ID])
    status = [bench_db.decode_message(STATUS_ID, m.data, decode_choices=False)
              for m in ours if m.arbitration_id == STATUS_ID]
    assert any(s["LearnState"] == 1 and s["Iteration"] > 0 for s in status)  # it did learn
    assert rec.theta_rejected == 0 and rec.theta_rx > 0
    assert counters["frames_rejected"] == 2 * 7  # only the E2E start-up frames of the seven input messages


# -- 10. railcal demo ---------------------------------------------------------------------------------

def test_demo_subprocess_json(tmp_path):
    proc = subprocess.run(["railcal", "demo", "--cycles", "300", "--json"], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    s = json.loads(proc.stdout)
    for key in ("frames_rx", "frames_tx", "frames_rejected", "fuel_mg_before", "theta_final", "daemon"):
        assert key in s
    assert s["cycles"] == 300
    assert s["fuel_mg_before"] == pytest.approx(22.30, abs=0.02)
    assert s["desired_fuel_mg"] == pytest.approx(20.0)
    assert s["frames_rx"] > 300 * 10
    assert s["frames_tx"] >= 300
    assert s["frames_rejected"] == 14  # E2E start-up: 2 frames of each of the 7 input messages
    assert s["daemon"]["rejected_by_reason"] == {"e2e_not_trusted": 14}
    assert s["ecu_theta_rx"] > 0 and s["ecu_theta_rejected"] == 0 and s["ecu_fallbacks"] == 0
    assert s["activation_cycle"] == 110  # lockstepped on engine time: the same on any machine load
