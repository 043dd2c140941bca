"""`railcal identify-sensor` on real recordings: `railcal simulate --csv`, and the daemon's own
cycle record written while the ECU simulator ran a fuel-demand step on a virtual bus."""

from __future__ import annotations

import json
import subprocess
import sys

import can
from conftest import ECU_SPEED, ROOT, daemon_config, running_daemon, subprocess_env, wait_until

from railcal.config import RecordSection
from railcal.scenario import load_scenario
from railcal.sim.ecu import EcuSimulator


def railcal(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "railcal.cli.app", *args], capture_output=True, text=True,
                          env=subprocess_env(), timeout=120)


def test_simulate_csv_then_identify(tmp_path):
    rec = tmp_path / "rec.csv"
    r = railcal("simulate", "-s", "sensor-step-test", "--csv", str(rec), "-q")
    assert r.returncode == 0, r.stderr
    r = railcal("identify-sensor", str(rec), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["delay_cycles"] == 1 and abs(out["lag_s"] - 0.1) < 0.03 and out["good"]
    assert out["suggested"] == {"model.sensor_delay_cycles": 1, "model.sensor_lag_s": out["lag_s"], "learning.lead": 2}
    table = railcal("identify-sensor", str(rec))
    assert table.returncode == 0 and "sensor_delay_cycles = 1" in table.stdout and "lead = 2" in table.stdout


def test_daemon_recording_then_identify(tmp_path, channel):
    scn = load_scenario("sensor-step-test")
    rec = tmp_path / "cycles.csv"
    cfg = daemon_config(scn, tmp_path / "state", channel, record=RecordSection(cycles_csv=rec))
    assert cfg.model.sensor_delay_cycles == 0 and cfg.model.sensor_lag_s == 0
    with running_daemon(cfg) as d:
        with can.Bus(interface="virtual", channel=channel) as bus:
            EcuSimulator(scn, bus, speed=ECU_SPEED).run(900)
        assert wait_until(lambda: d.stats.cycles >= 895), d.counters()
    assert d.stats.learning_cycles == 0  # the recording is open loop
    r = railcal("identify-sensor", str(rec), "--json")
    assert r.returncode == 0, r.stderr + r.stdout
    out = json.loads(r.stdout)
    assert out["producer"] == "daemon"
    # the daemon's sample of cycle k pairs the lambda frame of cycle k (the exhaust of cycle k - 1
    # through the sensor) with the prediction made from cycle k - 1's desired fuel, as the
    # simulation does: the same delay and lag as from `railcal simulate --csv`
    assert out["delay_cycles"] == 1 and abs(out["lag_s"] - 0.1) < 0.03, out
    assert out["suggested"]["model.sensor_delay_cycles"] == 1 and out["suggested"]["learning.lead"] == 2
    assert len(out["steps"]) == 2

    # the suggestion, put into the daemon, closes the loop on the delayed sensor
    text = (tmp_path / "x").parent.joinpath("exp.toml")
    src = load_scenario("case1-sensor-delay")
    toml = (ROOT / "service" / "scenarios" / "case1-sensor-delay.toml").read_text()
    toml = toml.replace('lead = "auto"               # 1 + the lambda transport delay',
                        f'lead = {out["suggested"]["learning.lead"]}')
    toml += (f'\n[model]\nsensor_delay_cycles = {out["suggested"]["model.sensor_delay_cycles"]}\n'
             f'sensor_lag_s = {out["lag_s"]}\n')
    assert toml.count("sensor_lag_s") == 1 and src.lambda_sensor.delay_cycles == 1
    text.write_text(toml)
    r = railcal("demo", "-s", str(text), "--cycles", "1500", "--speed", "20", "--json", "-q")
    assert r.returncode == 0, r.stderr
    demo = json.loads(r.stdout)
    assert abs(demo["fuel_error_pct_after"]) < 0.1 and demo["fuel_p2p_mg_after"] < 0.1, demo


def test_unusable_recordings_exit_2(tmp_path):
    flat = tmp_path / "flat.csv"
    r = railcal("simulate", "-s", "paper-case1", "--csv", str(flat), "-q", "--cycles", "300")
    assert r.returncode == 0
    r = railcal("identify-sensor", str(flat))
    assert r.returncode == 2 and "no step in the fuel demand" in r.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n3,4\n")
    r = railcal("identify-sensor", str(bad))
    assert r.returncode == 2 and "not a railcal cycle record" in r.stderr and "a, b" in r.stderr
    old = tmp_path / "old.csv"  # the layout simulate wrote before the one record schema
    old.write_text("cycle,rpm,desired_mg,actual_mg,theta,fe_predicted,fe_measured,error,learning,cell\n0,1200,20,22,1,"
                   "0.15,0.15,0,0,0\n")
    r = railcal("identify-sensor", str(old))
    assert r.returncode == 2 and "before the one schema" in r.stderr
    latin = tmp_path / "latin.csv"
    latin.write_bytes("time_s,cycle,Temp\u00e9\n1,2\n".encode("latin-1"))
    r = railcal("identify-sensor", str(latin))
    assert r.returncode == 2 and "not UTF-8" in r.stderr and "Traceback" not in r.stderr
    r = railcal("identify-sensor", str(tmp_path / "missing.csv"))
    assert r.returncode == 2 and "missing.csv" in r.stderr
