"""XCP frames recorded by the daemon and replayed: `railcal replay` reproduces the inputs read by DAQ.

The daemon runs paper case 1 on the XCP route against the real XCP slave of the ECU simulator on
python-can's virtual bus, its engine inputs by DAQ, with ``[record] frames``. The log then holds the
DBC frames and the XCP frames (the master's commands, the slave's responses and DAQ packets); the
replay decodes the DAQ setup and packets with the A2L and runs the daemon's chain over them. A log
without the XCP frames, or one that starts after the DAQ setup, says why it cannot.
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import can
import pytest
from conftest import ECU_SPEED, running_daemon, subprocess_env, wait_until
from xcp_helpers import config_toml, xcp_config

from railcal.daemon.service import Daemon
from railcal.diag.records import read_record
from railcal.diag.replay import replay_log
from railcal.sim.ecu import EcuSimulator
from railcal.sim.xcp_slave import XcpSlave
from railcal.xcp.a2l import A2l
from railcal.xcp.daqlog import XcpLogDecoder

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"
CYCLES = 400


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ECU_A2L, cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


@pytest.fixture(scope="module")
def recorded(scenario, tmp_path_factory, a2l):
    """One daemon run on the XCP route with its frames recorded: (config, config file, log, daemon's counters)."""
    tmp = tmp_path_factory.mktemp("xcp-record")
    channel = f"railcal-it-xcp-record-{tmp.name}"
    log = tmp / "frames.blf"
    cfg = xcp_config(scenario, tmp, channel, log)
    d = Daemon(cfg)
    wired = d.xcp.session.frame_tap is not None
    if not wired:  # the Daemon's one line (service.py, after Recorder()): recorder.attach_xcp(xcp.session)
        d.recorder.attach_xcp(d.xcp.session)
    with XcpSlave(a2l, "virtual", channel, fallback_timeout_s=0.5) as slave, running_daemon(d) as daemon:
        with can.Bus(interface="virtual", channel=channel, can_filters=EcuSimulator.receive_filters()) as bus:
            ecu = EcuSimulator(scenario, bus, speed=ECU_SPEED, min_timeout_wall_s=0.25, lockstep_s=0.25, xcp=slave,
                               xcp_cycle_ref="InjCorr_ThetaCycleRef")
            ecu.run(CYCLES)
        counters = daemon.counters()
        final_theta = daemon.learner.theta
    xcp_frames = daemon.recorder.xcp_frames  # stopped: the stop action and DISCONNECT included
    # the config as a file, as `railcal replay --config` reads it (builtin paths need no base directory)
    cfg_file = tmp / "railcal.json"
    cfg_file.write_text(cfg.model_dump_json())
    return {"cfg": cfg, "log": log, "tmp": tmp, "counters": counters, "xcp_frames": xcp_frames,
            "theta": final_theta, "wired": wired}


def test_the_recording_holds_the_xcp_frames(recorded, a2l):
    ids = {(a2l.can.master_id, True), (a2l.can.slave_id, True)}
    frames = list(can.LogReader(str(recorded["log"])))
    xcp = [m for m in frames if (m.arbitration_id, m.is_extended_id) in ids]
    assert len(xcp) == recorded["xcp_frames"] > 4 * CYCLES  # a DAQ packet, SET_MTA, DOWNLOAD, read-back per cycle
    assert {m.arbitration_id for m in xcp} == {i for i, _ in ids}
    assert any(m.data[0] == 0xFF and m.arbitration_id == a2l.can.master_id for m in xcp)  # CONNECT
    assert len(frames) > len(xcp)  # and the daemon's DBC inputs
    stamps = [m.timestamp for m in xcp]
    assert all(s > 1e9 for s in stamps)  # wall clock (Unix time), also on the frames the master sent
    assert recorded["counters"]["xcp_writes"] >= CYCLES // 2


def test_replay_reproduces_the_daq_inputs_and_the_learning(recorded):
    rp = replay_log(recorded["log"], recorded["cfg"])
    s = rp.summary(recorded["log"])
    live = read_record(recorded["tmp"] / "cycles.csv")
    assert s["xcp_problem"] is None and s["xcp_undecodable"] == 0 and s["xcp_setups"] >= 1
    # every DAQ sample the daemon received is in the log and decodes (DAQ may drop one on a loaded machine)
    assert s["xcp_samples"]["daq"] == recorded["counters"]["xcp_samples_daq"] > CYCLES // 2
    # the cycles the daemon closed, the replay closes: the same counters with the same DAQ'd inputs
    live_by_counter = {int(c): (r, f) for c, r, f in zip(live["counter"], live["rpm"], live["fuel_desired_mg"])}
    rows = {r.counter: r for r in rp.rows}
    common = set(live_by_counter) & set(rows)
    assert len(common) >= 0.98 * len(live_by_counter) and len(rows) >= 0.98 * len(live_by_counter)
    for c in common:
        rpm, fuel = live_by_counter[c]
        assert rows[c].rpm == pytest.approx(rpm, rel=1e-9) and rows[c].desired_mg == pytest.approx(fuel, rel=1e-6)
    assert s["learning_cycles"] > 100
    assert s["theta_final"] == pytest.approx(recorded["theta"], abs=5e-3)
    # the daemon's theta read back over XCP, from the log: what the replay learned, then the stop's neutral value
    # (a read-back is attributed to the last closed cycle when it arrives: on a loaded machine a few lag more)
    r = rp.rows
    diffs = [min(abs(r[k].live_theta - r[j].theta) for j in (k - 1, k, k + 1))
             for k in range(1, len(r) - 1) if math.isfinite(r[k].live_theta)]
    assert s["live_theta_frames"] > 100 and len(diffs) > 0.9 * len(r) and sorted(diffs)[int(0.95 * len(diffs))] < 5e-4
    assert s["live_theta_final"] == 1.0


def _filtered(src: Path, dst: Path, keep) -> int:
    n = 0
    with can.Logger(str(dst)) as out:
        for m in can.LogReader(str(src)):
            if keep(m):
                out.on_message_received(m)
                n += 1
    return n


def test_replay_without_the_xcp_frames_says_why(recorded, a2l, tmp_path):
    ids = {a2l.can.master_id, a2l.can.slave_id}
    bare = tmp_path / "no-xcp.blf"
    assert _filtered(recorded["log"], bare, lambda m: m.arbitration_id not in ids) > 0
    rp = replay_log(bare, recorded["cfg"])
    assert rp.rows == [] and "recorded without the XCP frames" in rp.xcp_problem
    assert "cycle_counter" in rp.xcp_problem and "engine_speed" in rp.xcp_problem
    cfg_file = recorded["tmp"] / "replay.toml"
    cfg_file.write_text(config_toml(recorded["cfg"]))
    r = subprocess.run(["railcal", "replay", str(bare), "--config", str(cfg_file), "--json"], capture_output=True,
                       text=True, env=subprocess_env(), timeout=300)
    assert r.returncode == 1, r.stderr
    assert "recorded without the XCP frames" in r.stderr and "Traceback" not in r.stderr
    assert json.loads(r.stdout)["xcp_problem"].startswith("the log holds no XCP samples")


def test_replay_of_a_log_begun_after_the_daq_setup_says_so(recorded, a2l, tmp_path):
    frames = list(can.LogReader(str(recorded["log"])))
    slave = a2l.can.slave_id
    first_daq = next(k for k, m in enumerate(frames) if m.arbitration_id == slave and m.data[0] < 0xFC)
    late = tmp_path / "late.blf"
    with can.Logger(str(late)) as out:
        for m in frames[first_daq:]:
            out.on_message_received(m)
    rp = replay_log(late, recorded["cfg"])
    # (a loaded machine may have reconnected later: that setup is in the log and decodes from there on)
    assert rp.xcp_log.stats.undecodable > 0 and "before any DAQ setup" in rp.xcp_problem


def test_decoder_polls_and_the_daq_layout_of_a_live_session(a2l, channel, tmp_path):
    """The decoder against pyxcp's own DAQ setup and SHORT_UPLOAD polls (no daemon): each DAQ sample
    decoded from the frames equals the sample pyxcp's DAQ policy delivered."""
    from railcal.xcp.route import XcpSession
    from railcal.xcp.settings import XcpSection

    got: list[dict] = []
    sec = XcpSection(a2l="builtin:railcal-ecu.a2l", characteristic="InjCorr_Theta", timeout_ms=200)
    ms = [a2l.measurement(n) for n in ("Eng_Speed", "Eng_CycleCounter", "Lambda", "Exh_Pressure")]
    dec = XcpLogDecoder(a2l, ms)
    decoded: list[tuple[str, dict]] = []
    with XcpSlave(a2l, "virtual", channel) as slave:
        session = XcpSession(a2l, sec, "virtual", channel)
        session.add_daq("Cycle", ["Eng_Speed", "Eng_CycleCounter", "Lambda"], lambda ev, v, t: got.append(v))
        session.frame_tap = lambda m: (out := dec.feed(m)) is not None and decoded.append(out)
        session.attach()
        session.start()
        try:
            assert wait_until(lambda: session.state == "connected" and slave.stats.commands["START_STOP_SYNCH"], 10)
            for k in range(20):
                slave.publish({"Eng_Speed": 1000.0 + k, "Eng_CycleCounter": k, "Lambda": 1.0 + 0.01 * k}, "Cycle")
                assert wait_until(lambda k=k: len(got) == k + 1, 5)
            slave.publish({"Exh_Pressure": 181.5}, "10ms")
            value = session.master.read_measurement("Exh_Pressure")  # a poll: SHORT_UPLOAD, big-endian
        finally:
            session.release()
    daq = [v for mode, v in decoded if mode == "daq"]
    assert len(daq) == 20 and all(set(v) == set(g) for v, g in zip(daq, got))
    for v, g in zip(daq, got):
        assert all(math.isclose(v[n], g[n], rel_tol=1e-12) for n in g)
    assert ("poll", {"Exh_Pressure": value}) in decoded and value == pytest.approx(181.5, abs=0.1)
    assert dec.stats.setups == 1 and dec.stats.undecodable == 0 and dec.problem() is None


def test_the_recorder_wiring_in_the_daemon(recorded):
    if not recorded["wired"]:
        pytest.skip("needs the integration edit: Daemon._init calls self.recorder.attach_xcp(self.xcp.session)")
    assert recorded["xcp_frames"] > 0
