"""One cycle record from every producer, read by every consumer; MF4 for records and frame logs.

A live bench on a python-can ``virtual`` bus (the daemon and the ECU simulator in threads, the
``sensor-step-test`` scenario: fuel steps 20 -> 25 -> 18 mg, learning off) is recorded at once by
``railcal record`` (frames as MF4, cycles as CSV) and by the daemon's own ``[record]`` (cycles_csv,
frames as MF4 segments). ``railcal replay`` runs over the MF4 frame log, ``simulate`` and
``ecu-sim`` write theirs offline. Each file then goes through ``railcal plot`` and
``railcal identify-sensor``, and the MF4 forms of the per-cycle record are read back with asammdf
and compared with the CSV of the same run. Commands run in-process (typer's CliRunner on the real
application); nothing is mocked.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import ECU_SPEED, daemon_config, subprocess_env, wait_until
from typer.testing import CliRunner

from railcal.cli.app import app
from railcal.config import RecordSection, load_config
from railcal.daemon.service import Daemon
from railcal.diag.records import COLUMNS, read_record
from railcal.scenario import load_scenario
from railcal.sim.ecu import EcuSimulator

PNG = b"\x89PNG\r\n\x1a\n"
runner = CliRunner()


def invoke(*args, code: int | None = 0):
    r = runner.invoke(app, [str(a) for a in args])
    if code is not None:
        assert r.exit_code == code, f"{args}: exit {r.exit_code}\n{r.stdout}\n{r.stderr}\n{r.exception!r}"
    return r


def toml_text(d: dict, prefix: tuple[str, ...] = ()) -> list[str]:
    """A pydantic JSON dump as TOML (scalars, lists, nested tables)."""
    scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
    tables = [(k, v) for k, v in d.items() if isinstance(v, dict)]
    lines = [f"[{'.'.join(prefix)}]"] if prefix and (scalars or not tables) else []
    lines += [f"{k} = {json.dumps(v)}" for k, v in scalars]
    for k, v in tables:
        lines += [""] + toml_text(v, prefix + (k,))
    return lines


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("records")
    out: dict[str, Path] = {}
    # offline producers
    out["simulate"] = d / "simulate.csv"
    invoke("simulate", "-s", "sensor-step-test", "--csv", out["simulate"], "-q")
    out["simulate.mf4"] = d / "simulate.mf4"
    invoke("simulate", "-s", "sensor-step-test", "--csv", out["simulate.mf4"], "-q")
    out["ecu-sim"] = d / "ecu.csv"
    invoke("ecu-sim", "-s", "sensor-step-test", "--interface", "virtual",
           "--channel", f"railcal-ecu-{uuid.uuid4().hex[:8]}", "--cycles", "700", "--speed", "50",
           "--csv", out["ecu-sim"])
    # the live bench: the daemon records itself while `railcal record` listens
    scn = load_scenario("sensor-step-test")
    channel = f"railcal-rec-{uuid.uuid4().hex[:8]}"
    out["daemon"] = d / "daemon.csv"
    cfg = daemon_config(scn, d / "state", channel,
                        record=RecordSection(cycles_csv=out["daemon"], frames=d / "segments" / "frames.mf4"))
    assert cfg.model.sensor_delay_cycles == 0 and cfg.model.sensor_lag_s == 0  # an identification recording
    cfg_path = d / "bench.toml"
    dump = cfg.model_dump(mode="json", exclude_none=True)
    del dump["record"]  # `railcal record` and `replay` use the same bench, without the daemon's own recording
    cfg_path.write_text("\n".join(toml_text(dump)) + "\n")
    out["config"] = cfg_path
    daemon = Daemon(cfg)
    dthread = threading.Thread(target=daemon.run, name="railcal-daemon", daemon=True)
    dthread.start()
    assert daemon.edge.up.wait(5.0)
    bus = can.Bus(interface="virtual", channel=channel)
    ecu = EcuSimulator(scn, bus, speed=ECU_SPEED, min_timeout_wall_s=0.25)
    ethread = threading.Thread(target=ecu.run, args=(1100,), name="ecu-sim", daemon=True)
    ethread.start()
    try:
        out["record"], out["record.mf4"] = d / "record.csv", d / "record.mf4"
        invoke("record", "--config", cfg_path, "--csv", out["record"], "--log", out["record.mf4"], "--cycles", "850",
               "--duration", "300", "--json-file", d / "record.json", "--quiet")
    finally:
        ethread.join(60.0)
        bus.shutdown()
        daemon.stop()
        dthread.join(10.0)
    assert not dthread.is_alive() and not ethread.is_alive()
    out["segments"] = d / "segments"
    # replay of the MF4 frame log, its cycle record as CSV and as MF4
    out["replay"], out["replay.mf4"] = d / "replay.csv", d / "replay.mf4"
    invoke("replay", out["record.mf4"], "--config", cfg_path, "--csv", out["replay"], "--json-file", d / "replay.json",
           "-q")
    invoke("replay", out["record.mf4"], "--config", cfg_path, "--csv", out["replay.mf4"], "-q")
    return out


PRODUCERS = ["simulate", "simulate.mf4", "replay", "replay.mf4", "record", "daemon", "ecu-sim"]


@pytest.mark.parametrize("producer", PRODUCERS)
def test_every_record_is_one_schema_and_plots(files, producer, tmp_path):
    rec = read_record(files[producer])
    assert rec.producer == producer.split(".")[0] and len(rec) > 500
    assert np.all(np.diff(rec["time_s"]) > 0) and np.all(np.diff(rec["cycle"]) == 1)
    assert np.allclose(rec["rpm"][np.isfinite(rec["rpm"])], 1200.0)
    assert set(np.unique(rec["fuel_desired_mg"][np.isfinite(rec["fuel_desired_mg"])])) <= {18.0, 20.0, 25.0}
    if producer in ("record", "daemon", "ecu-sim"):  # wall-clock producers: time_s counts from start_epoch
        assert rec.start_epoch is not None
        np.testing.assert_allclose(rec["epoch_s"] - rec.start_epoch, rec["time_s"], atol=2e-6)
    elif producer.startswith("simulate"):
        assert rec.start_epoch is None and not rec.has("epoch_s")
    png = tmp_path / "out.png"
    r = invoke("plot", files[producer], "-o", png, "--json")
    info = json.loads(r.stdout)
    assert info["rows"] == len(rec) and png.read_bytes()[:8] == PNG and png.stat().st_size > 10_000
    fuel = {"simulate": "actual", "ecu-sim": "actual", "replay": "estimated"}
    assert info["fuel"] == fuel.get(producer.split(".")[0])


@pytest.mark.parametrize("producer", ["simulate", "simulate.mf4", "replay", "replay.mf4", "record", "daemon"])
def test_identify_sensor_reads_every_record_with_a_fuel_step(files, producer):
    r = invoke("identify-sensor", files[producer], "--json", code=None)
    assert r.exit_code in (0, 1), f"{producer}: exit {r.exit_code}\n{r.stderr}"
    out = json.loads(r.stdout)
    assert out["producer"] == producer.split(".")[0]
    assert len(out["steps"]) == 2 and out["steps"][1] - out["steps"][0] == 300  # 20 -> 25 -> 18 mg, 300 cycles apart
    # every producer, simulation or bus: the scenario's sensor, 1 cycle and 0.1 s (the model's own O2
    # dynamics make it ~0.015 s short); the bus series align like the simulation's since the codec
    # takes a frame's speed and fuel before its cycle counter closes the cycle
    assert out["delay_cycles"] == 1 and abs(out["lag_s"] - 0.1) < 0.04 and out["suggested"]["learning.lead"] == 2, out


def test_identify_sensor_on_the_ecu_ground_truth_says_what_is_missing(files):
    r = invoke("identify-sensor", files["ecu-sim"], code=2)
    assert "fe_predicted, fe_measured are empty" in r.stderr and "written by ecu-sim" in r.stderr


def test_record_and_daemon_agree_on_the_bus_cycles(files):
    """Two recorders of one bus: the same cycles (by counter), inputs and O2 model values."""
    rec, dmn = read_record(files["record"]), read_record(files["daemon"])
    by_counter = {int(c): k for k, c in enumerate(dmn["counter"]) if math.isfinite(c)}
    common = [(k, by_counter[int(c)]) for k, c in enumerate(rec["counter"]) if int(c) in by_counter][20:]
    assert len(common) > 700
    a, b = (np.array([i for i, _ in common]), np.array([j for _, j in common]))
    for col in ("fuel_desired_mg", "rpm", "intake_pressure_kpa", "exhaust_o2", "fe_measured"):
        np.testing.assert_allclose(rec[col][a], dmn[col][b], rtol=1e-6, err_msg=col)
    np.testing.assert_allclose(rec["fe_predicted"][a], dmn["fe_predicted"][b], rtol=1e-5, err_msg="fe_predicted")
    np.testing.assert_allclose(rec["epoch_s"][a], dmn["epoch_s"][b], atol=1e-5)  # one frame clock
    # the daemon's theta as sent on the bus (4 decimals on RC_Theta) is the theta it recorded
    ok = np.isfinite(rec["theta"][a])
    assert ok.sum() > 600
    np.testing.assert_allclose(rec["theta"][a][ok], dmn["theta"][b][ok], atol=1e-4)


@pytest.mark.parametrize("pair", [("simulate", "simulate.mf4"), ("replay", "replay.mf4")])
def test_mf4_record_matches_the_csv_of_the_same_run(files, pair):
    from asammdf import MDF

    csv_rec, mf4_rec = read_record(files[pair[0]]), read_record(files[pair[1]])
    assert len(csv_rec) == len(mf4_rec)
    for col in COLUMNS:
        a, b = csv_rec[col.name], mf4_rec[col.name]
        if col.kind == "text":
            assert list(a) == list(b), col.name
            continue
        np.testing.assert_array_equal(a, b, err_msg=col.name)  # both at the CSV's resolution
    mdf = MDF(files[pair[1]])  # what asammdf (and CANape) show: names, units, the master time
    try:
        assert mdf.get("fuel_desired_mg").unit == "mg" and mdf.get("rpm").unit == "1/min"
        np.testing.assert_allclose(mdf.get("theta").timestamps, csv_rec["time_s"], atol=1e-6)
        assert "epoch_s" not in mdf.channels_db or pair[0] == "replay"
    finally:
        mdf.close()


def test_replay_of_the_mf4_log_is_the_replay_of_the_same_frames_as_blf(files, tmp_path):
    frames = list(can.LogReader(str(files["record.mf4"])))
    blf = tmp_path / "same.blf"
    with can.Logger(str(blf)) as w:
        for m in frames:
            w.on_message_received(m)
    js = tmp_path / "blf.json"
    invoke("replay", blf, "--config", files["config"], "--json-file", js, "-q")
    ref = json.loads(files["replay"].with_name("replay.json").read_text())
    other = json.loads(js.read_text())
    assert ref["frames"] == other["frames"] == len(frames) > 20000
    diff = {k: (ref[k], other[k]) for k in ref if k not in ("log", "duration_s") and ref[k] != other[k]}
    assert not diff
    stats = json.loads(files["record"].with_name("record.json").read_text())
    assert stats["frames"] == len(frames)  # every frame `railcal record` received is in its MF4 log


def test_daemon_mf4_segments_are_complete_files_that_replay(files, tmp_path):
    segs = sorted(files["segments"].glob("frames_*.mf4"))
    assert segs and not list(files["segments"].glob(".*.part"))
    counts = [sum(1 for _ in can.LogReader(str(p))) for p in segs]
    assert all(n > 0 for n in counts)
    stamps = [m.timestamp for p in segs for m in can.LogReader(str(p))]
    assert stamps == sorted(stamps)  # segments follow each other, oldest first by name
    js = tmp_path / "seg.json"
    invoke("replay", segs[0], "--config", files["config"], "--json-file", js, "-q", code=None)
    s = json.loads(js.read_text())
    assert s["frames"] == counts[0] and s["cycles"] > 50 and not s["truncated"]


def test_daemon_recording_refuses_an_unsupported_suffix_before_the_bus(tmp_path):
    base = load_config(Path(__file__).resolve().parents[2] / "dbc" / "railcal-bench.toml")
    for suffix in (".trc", ".xyz", ""):
        cfg_path = tmp_path / f"bad{suffix or '-none'}.toml"
        text = Path(__file__).resolve().parents[2].joinpath("dbc", "railcal-bench.toml").read_text()
        frames = tmp_path / f"frames{suffix}"
        cfg_path.write_text(text + f'\n[record]\nframes = "{frames}"\n')
        r = invoke("check-config", cfg_path, code=2)
        assert "record.frames: unsupported suffix" in r.stderr and ".mf4" in r.stderr
        r = invoke("run", "--config", cfg_path, "--interface", "no-such-interface", code=2)
        assert "record.frames: unsupported suffix" in r.stderr  # refused before the bus is opened
        assert not frames.exists()
    assert base.record.frames is None
    ok = tmp_path / "ok.toml"
    ok.write_text(Path(__file__).resolve().parents[2].joinpath("dbc", "railcal-bench.toml").read_text()
                  + f'\n[record]\nframes = "{tmp_path / "f.mf4"}"\n')
    invoke("check-config", ok)


def test_without_asammdf_every_mf4_path_is_a_one_line_exit_2(tmp_path, files):
    """A real process in which asammdf cannot be imported (as on an install without railcal[mdf])."""
    import subprocess

    bench = Path(__file__).resolve().parents[2] / "dbc" / "railcal-bench.toml"
    cfg = tmp_path / "mf4.toml"
    cfg.write_text(bench.read_text() + f'\n[record]\nframes = "{tmp_path / "f.mf4"}"\n')
    cases = {
        "simulate": ["simulate", "--cycles", "50", "--csv", str(tmp_path / "s.mf4"), "-q"],
        "record-log": ["record", "--config", str(bench), "--interface", "virtual", "--channel", "x", "--csv",
                       str(tmp_path / "c.csv"), "--log", str(tmp_path / "f.mf4"), "--duration", "0.1"],
        "record-csv": ["record", "--config", str(bench), "--interface", "virtual", "--channel", "x", "--csv",
                       str(tmp_path / "c.mf4"), "--log", str(tmp_path / "f.blf"), "--duration", "0.1"],
        "plot": ["plot", str(files["simulate.mf4"]), "-o", str(tmp_path / "p.png")],
        "identify": ["identify-sensor", str(files["simulate.mf4"])],
        "check-config": ["check-config", str(cfg)],
        "ecu-sim": ["ecu-sim", "--interface", "virtual", "--channel", "x", "--cycles", "5", "--csv",
                    str(tmp_path / "e.mf4")],
    }
    prog = ("import sys; sys.modules['asammdf'] = None; from railcal.cli.app import main; "
            "sys.argv[0] = 'railcal'; main()")
    for name, argv in cases.items():
        r = subprocess.run([sys.executable, "-c", prog, *argv], capture_output=True, text=True, env=subprocess_env(),
                           timeout=300)
        assert r.returncode == 2, (name, r.stderr)
        assert "MF4 needs the optional extra: pip install 'railcal[mdf]'" in r.stderr, (name, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, (name, r.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mf4.toml"]  # nothing written, no bus opened


def test_record_writes_its_cycle_record_as_mf4_too(files, tmp_path):
    """The recorded frames played back onto a bus while `railcal record --csv X.mf4` listens: the same cycles."""
    frames = list(can.LogReader(str(files["record.mf4"])))
    channel = f"railcal-play-{uuid.uuid4().hex[:8]}"

    def play() -> None:
        # the frames keep their recorded timestamps (staleness is judged on the frame clock, so the
        # cycles are those of the recording however the player thread is scheduled), and the first
        # is sent once the record command's bus has joined the channel (an event, not a delay)
        with can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as bus:
            assert wait_until(lambda: len(can.interfaces.virtual.channels.get(channel, ())) >= 2, 60.0)
            for m in frames:
                bus.send(can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id,
                                     is_extended_id=m.is_extended_id, data=m.data))

    player = threading.Thread(target=play, daemon=True)
    player.start()
    out = tmp_path / "again.mf4"
    invoke("record", "--config", files["config"], "--interface", "virtual", "--channel", channel, "--csv", out,
           "--log", tmp_path / "again.blf", "--cycles", "700", "--duration", "300", "--quiet")
    player.join(60.0)
    again, first = read_record(out), read_record(files["record"])
    assert again.producer == "record" and len(again) == 700
    k1 = {int(c): k for k, c in enumerate(first["counter"])}
    pairs = [(k1[int(c)], k) for k, c in enumerate(again["counter"]) if int(c) in k1][20:]
    assert len(pairs) > 600
    a, b = np.array([i for i, _ in pairs]), np.array([j for _, j in pairs])
    for col in ("fuel_desired_mg", "rpm", "intake_pressure_kpa", "fe_measured", "fe_predicted", "theta"):
        np.testing.assert_array_equal(first[col][a], again[col][b], err_msg=col)
