"""Bench-engineer tools: dump-dbc, replay, record, monitor, status, plot; and the bus benchmark's
repeat/median tooling (bench/bench_bus.py --repeat --baseline, bench/median.py, bench/baseline.py).

Real data, no mocks: the replay fixture is a real recording, the live tests run the ECU simulator
and the daemon in threads on a python-can ``virtual`` bus and the tools listen to it. The commands
are registered on a local typer app here, so these tests do not depend on cli/app.py.

The fixture ``tests/data/demo-case1.blf`` (+ its config ``demo-case1.toml``) is paper case 1:
400 engine cycles of the ECU simulator at speed 10 with the daemon on one virtual channel, every
frame on the channel (ECU, lambda module, bench and the daemon's RC_Theta/RC_Status) logged with
``can.Logger``. Regenerate it with::

    python tests/integration/test_bench_tools.py --regenerate

which runs :func:`record_fixture` below (about 5 s; it records again if a loaded machine stalled
the threads long enough for a stale input). ``--golden`` rewrites tests/data/golden/dump-dbc.txt
after a deliberate change of dbc/railcal.dbc. The .asc and candump .log variants are
converted from the BLF in the tests (``can.LogReader`` -> ``can.Logger``), so all three formats
carry exactly the same frames.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
import uuid
from datetime import datetime
from pathlib import Path

import can
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from railcal.cli import dump_dbc, monitor, plot, record, replay, simulate, status
from railcal.config import load_config
from railcal.daemon.service import Daemon
from railcal.diag.monitor import MonitorState
from railcal.diag.records import INPUT_COLUMNS, read_record
from railcal.diag.replay import replay_log
from railcal.scenario import load_scenario
from railcal.sim.demo import config_for_scenario
from railcal.sim.ecu import EcuSimulator

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
FIXTURE_LOG = DATA / "demo-case1.blf"
FIXTURE_CFG = DATA / "demo-case1.toml"
GOLDEN_DUMP = DATA / "golden" / "dump-dbc.txt"
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"
FIXTURE_CYCLES = 400

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

app = typer.Typer(pretty_exceptions_enable=False)
for _name, _mod in (("dump-dbc", dump_dbc), ("replay", replay), ("record", record), ("monitor", monitor),
                    ("status", status), ("plot", plot), ("simulate", simulate)):
    app.command(_name)(_mod.command)
runner = CliRunner()


def invoke(*args: str, code: int | None = 0):
    r = runner.invoke(app, [str(a) for a in args])
    if code is not None:
        assert r.exit_code == code, f"exit {r.exit_code}\nstdout:\n{r.stdout}\nstderr:\n{r.stderr}\n{r.exception!r}"
    return r


# -- the fixture recording -------------------------------------------------------------------------------

def _toml(d: dict, prefix: tuple[str, ...] = ()) -> list[str]:
    """Minimal TOML writer for a pydantic JSON dump (scalars, lists, nested tables)."""
    scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
    tables = [(k, v) for k, v in d.items() if isinstance(v, dict)]
    lines = [f"[{'.'.join(prefix)}]"] if prefix and (scalars or not tables) else []
    lines += [f"{k} = {json.dumps(v)}" for k, v in scalars]
    for k, v in tables:
        sub = _toml(v, prefix + (k,))
        lines += ([""] if sub and sub[0].startswith("[") else []) + sub
    return lines


def record_fixture(log_path: Path = FIXTURE_LOG, cfg_path: Path = FIXTURE_CFG, cycles: int = FIXTURE_CYCLES,
                   speed: float = 10.0) -> int:
    """Record paper case 1 (ECU simulator + daemon on a virtual bus) into ``log_path``; returns frames."""
    import tempfile

    from railcal.diag.record import FrameLog

    scn = load_scenario("paper-case1")
    channel = f"railcal-fixture-{uuid.uuid4().hex[:8]}"
    with tempfile.TemporaryDirectory(prefix="railcal-fixture-") as tmp:
        cfg = config_for_scenario(scn, Path(tmp), "virtual", channel)
        listener = can.Bus(interface="virtual", channel=channel)
        flog = FrameLog(log_path)
        notifier = can.Notifier(listener, [flog.write])
        daemon = Daemon(cfg)
        thread = threading.Thread(target=daemon.run, name="railcal-daemon", daemon=True)
        thread.start()
        assert daemon.edge.up.wait(5.0)
        with can.Bus(interface="virtual", channel=channel) as bus:  # wired as railcal demo wires it
            EcuSimulator(scn, bus, speed=speed, min_timeout_wall_s=0.25, lockstep_s=0.25).run(cycles)
        time.sleep(0.05)  # the daemon's reaction to the last cycle
        daemon.stop()
        thread.join(10.0)
        notifier.stop()
        flog.close()
        listener.shutdown()
    dump = cfg.model_dump(mode="json", exclude_none=True)
    dump["bus"].update({"interface": "virtual", "channel": "railcal-demo"})
    dump["state"]["directory"] = "/var/lib/railcal"
    cfg_path.write_text(
        "# The daemon configuration tests/data/demo-case1.blf was recorded with (paper case 1 on a virtual bus).\n"
        "# Generated by: python tests/integration/test_bench_tools.py --regenerate\n\n"
        + "\n".join(_toml(dump)) + "\n")
    return flog.frames


# -- dump-dbc ------------------------------------------------------------------------------------------------

def test_dump_dbc_matches_golden_file():
    r = invoke("dump-dbc")
    assert r.stdout == GOLDEN_DUMP.read_text(encoding="utf-8"), \
        ("dump-dbc output changed; if dbc/railcal.dbc changed on purpose: "
         "python tests/integration/test_bench_tools.py --golden")
    assert "0x0C0 ECU_Engine  8 bytes  10 ms  sender ECU" in r.stdout
    assert "  EngineSpeed   16|16@1+ (0.25,0) [0|16383.75] rpm  — Crankshaft speed." in r.stdout


def test_dump_dbc_json_and_several_files():
    r = invoke("dump-dbc", "--json", ROOT / "dbc" / "railcal.dbc", DATA / "other_ecu.dbc")
    files = json.loads(r.stdout)["files"]
    assert [len(f["messages"]) for f in files] == [10, 6]
    eng = files[0]["messages"][0]
    assert (eng["id_hex"], eng["name"], eng["cycle_time_ms"]) == ("0x0C0", "ECU_Engine", 10)
    speed = next(s for s in eng["signals"] if s["name"] == "EngineSpeed")
    assert speed["notation"] == "16|16@1+ (0.25,0) [0|16383.75]" and speed["unit"] == "rpm"
    text = invoke("dump-dbc", DATA / "other_ecu.dbc").stdout
    assert "@0+" in text and " M " in text  # Motorola signals and a multiplexer are marked
    assert invoke("dump-dbc", DATA / "missing.dbc", code=2).exit_code == 2


# -- replay ---------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fixture_logs(tmp_path_factory) -> dict[str, Path]:
    """The BLF fixture and the same frames converted to ASC and candump .log."""
    d = tmp_path_factory.mktemp("logs")
    out = {"blf": FIXTURE_LOG}
    frames = list(can.LogReader(str(FIXTURE_LOG)))
    for ext in ("asc", "log"):
        p = d / f"demo-case1.{ext}"
        with can.Logger(str(p)) as w:
            for m in frames:
                w.on_message_received(m)
        out[ext] = p
    return out


@pytest.fixture(scope="module")
def replayed(fixture_logs, tmp_path_factory) -> dict[str, tuple[dict, Path]]:
    d = tmp_path_factory.mktemp("replay")
    out = {}
    for fmt, log in fixture_logs.items():
        js, cs = d / f"{fmt}.json", d / f"{fmt}.csv"
        invoke("replay", log, "--config", FIXTURE_CFG, "--json-file", js, "--csv", cs, "--quiet")
        out[fmt] = (json.loads(js.read_text()), cs)
    return out


def test_fixture_is_small_and_complete():
    assert FIXTURE_LOG.stat().st_size < 400_000
    ids = {m.arbitration_id for m in can.LogReader(str(FIXTURE_LOG))}
    assert {0x0C0, 0x0C1, 0x0C2, 0x0C3, 0x0C4, 0x0D0, 0x0E0, 0x3A0, 0x3A1} <= ids
    load_config(FIXTURE_CFG)  # the recorded configuration is a valid daemon configuration


def test_replay_reads_blf_asc_and_candump_log_the_same(replayed):
    ref, _ = replayed["blf"]
    for fmt in ("asc", "log"):
        other, _ = replayed[fmt]
        assert abs(other.pop("duration_s") - ref["duration_s"]) < 1e-5  # text formats keep microseconds
        diff = {k: (ref[k], other[k]) for k in ref if k not in ("log", "duration_s") and ref[k] != other[k]}
        assert not diff, f"{fmt} differs from blf: {diff}"
    csvs = [p.read_text().splitlines()[1:] for _, p in replayed.values()]  # below the header line
    assert len(csvs[0]) == ref["cycles"] + 1
    for other in csvs[1:]:  # identical per cycle; times (time_s, epoch_s) agree to the microsecond
        assert [r.split(",")[2:] for r in other] == [r.split(",")[2:] for r in csvs[0]]


def test_replay_summary_is_the_simulate_summary_with_estimated_fuel(replayed):
    s, csv_path = replayed["blf"]
    for key in ("desired_fuel_mg", "fuel_mg_before", "fuel_mg_after", "fuel_error_pct_after", "theta_final",
                "cycles_to_1pct", "cycles_to_0_5pct", "criterion_max_rho", "criterion_holds", "theta_by_cell",
                "gains", "lead", "cycles"):
        assert key in s, key
    assert s["fuel_is_estimate"] is True
    assert s["desired_fuel_mg"] == pytest.approx(20.0)
    assert s["fuel_mg_before"] == pytest.approx(22.3, abs=0.3)  # paper case 1: the uncorrected mean is 22.3 mg
    assert s["cycles"] == FIXTURE_CYCLES - 1  # the counter change closes a cycle: the last one stays open
    assert 100 < s["activation_cycle"] < 140 and s["learning_cycles"] > 250
    assert s["frames"] > 20000 and s["frames_rejected"] == sum(s["rejected_by_reason"].values())
    assert set(s["rejected_by_reason"]) <= {"e2e_not_trusted"}  # only the E2E start-up, nothing else
    # theta rises towards 22.3/20: mean theta per iteration after activation is increasing
    rec = read_record(csv_path)
    assert rec.producer == "replay" and len(rec) == s["cycles"]
    theta = list(rec["theta"])
    act, n = s["activation_cycle"], 10
    means = [sum(theta[k:k + n]) / n for k in range(act, len(theta) - n + 1, n)]
    assert all(b > a for a, b in zip(means, means[1:15])), means  # rising, iteration by iteration
    assert means[-1] > 1.08 and s["theta_by_cell"]["0"] > 1.08  # on its way to about 22.3/20
    # estimated fuel comes down as theta goes up
    est = [x for x in rec["fuel_estimated_mg"][-50:] if math.isfinite(x)]
    assert len(est) > 40 and sum(est) / len(est) < s["fuel_mg_before"] - 0.8
    # the replay reproduces what the daemon sent live (RC_Theta in the log) to the frame resolution
    assert s["live_theta_max_diff"] is not None and s["live_theta_max_diff"] <= 1e-4, \
        "the learner no longer reproduces the recorded daemon (changed learning law? then --regenerate)"
    assert s["live_theta_final"] == pytest.approx(s["theta_final"], abs=1e-4)


def test_replay_json_to_stdout_and_errors(tmp_path):
    r = invoke("replay", FIXTURE_LOG, "--config", FIXTURE_CFG, "--json")
    assert json.loads(r.stdout)["fuel_is_estimate"] is True
    table = invoke("replay", FIXTURE_LOG, "--config", FIXTURE_CFG).stdout
    assert "ESTIMATED" in table
    bad = tmp_path / "x.unknown"
    bad.write_text("")
    assert "unknown log format" in invoke("replay", bad, "--config", FIXTURE_CFG, code=2).stderr
    assert invoke("replay", tmp_path / "none.blf", "--config", FIXTURE_CFG, code=2).exit_code == 2
    empty = tmp_path / "empty.asc"  # a readable log without a single engine cycle: exit 1
    with can.Logger(str(empty)) as w:
        w.on_message_received(can.Message(arbitration_id=0x123, data=b"\x00" * 8, timestamp=1.0))
    assert "no engine cycle" in invoke("replay", empty, "--config", FIXTURE_CFG, code=1).stderr


def test_monitor_state_offline_from_the_fixture():
    cfg = load_config(FIXTURE_CFG)
    st = MonitorState(cfg)
    for m in can.LogReader(str(FIXTURE_LOG)):
        st.feed(m)
    snap = st.snapshot()
    assert set(snap["inputs"]) == set(st.codec.channels)
    eng = snap["inputs"]["engine_speed"]
    assert (eng["value"], eng["unit"], eng["value_si"]) == (1200.0, "rpm", 1200.0)
    it = snap["inputs"]["intake_temp"]
    assert it["unit"] == "degC" and it["value_si"] == pytest.approx(it["value"] + 273.15)
    assert eng["rate_hz"] > 500  # a 10 ms message at speed 10
    o2 = snap["o2"]
    assert o2["predicted"] == pytest.approx(o2["measured"] - o2["error"])
    assert snap["status"]["learn_state"] == "learning" and snap["status"]["freeze"] == []
    assert snap["theta"]["theta"] > 1.03 and snap["theta"]["valid"] is True
    assert snap["rejections"]["by_reason"] == {"e2e_not_trusted": snap["rejections"]["total"]}


# -- plot -----------------------------------------------------------------------------------------------------

def test_plot_replay_and_simulate_csv(replayed, tmp_path):
    _, replay_csv = replayed["blf"]
    png = tmp_path / "replay.png"
    r = invoke("plot", replay_csv, "-o", png)
    assert "estimated fuel" in r.stderr
    data = png.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    sim_csv = tmp_path / "sim.csv"
    invoke("simulate", "--cycles", "400", "--csv", sim_csv, "--quiet")
    png2 = tmp_path / "sim.png"
    assert "actual fuel" in invoke("plot", sim_csv, "-o", png2).stderr
    assert png2.read_bytes()[:8] == PNG_MAGIC and png2.stat().st_size > 10_000
    assert "not a railcal cycle record" in invoke("plot", FIXTURE_CFG, "-o", tmp_path / "x.png", code=2).stderr


# -- live: record, monitor, status against a running daemon ------------------------------------------------------

class LiveBench:
    """ECU simulator and daemon in threads on one virtual channel, as railcal demo wires them."""

    def __init__(self, state_dir: Path) -> None:
        self.scn = load_scenario("paper-case1")
        self.channel = f"railcal-bench-{uuid.uuid4().hex[:8]}"
        self.state_dir = state_dir
        cfg = config_for_scenario(self.scn, state_dir, "virtual", self.channel)
        self.daemon = Daemon(cfg)
        self.daemon_thread = threading.Thread(target=self.daemon.run, name="railcal-daemon", daemon=True)
        self.daemon_thread.start()
        assert self.daemon.edge.up.wait(5.0)
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.ecu = EcuSimulator(self.scn, self.bus, speed=10, min_timeout_wall_s=0.25, lockstep_s=0.25)
        self.ecu_thread = threading.Thread(target=self.ecu.run, args=(3000,), name="ecu-sim", daemon=True)
        self.ecu_thread.start()

    def args(self) -> list[str]:
        """Bus overrides for the shipped bench configuration."""
        return ["--config", str(BENCH_TOML), "--interface", "virtual", "--channel", self.channel]

    def wait(self, predicate, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, "timed out waiting for the live bench"
            time.sleep(0.02)

    def close(self) -> None:
        self.ecu.stop()
        self.ecu_thread.join(10.0)
        self.bus.shutdown()
        self.daemon.stop()
        self.daemon_thread.join(10.0)
        assert not self.daemon_thread.is_alive() and not self.ecu_thread.is_alive()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    bench = LiveBench(tmp_path_factory.mktemp("state"))
    try:
        yield bench
    finally:
        bench.close()


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".mf4"])
def test_record_writes_a_readable_log_and_one_row_per_cycle(live, tmp_path, suffix):
    log, cyc, js = tmp_path / f"frames{suffix}", tmp_path / "cycles.csv", tmp_path / "rec.json"
    invoke("record", *live.args(), "--log", log, "--csv", cyc, "--cycles", "40", "--json-file", js, "--quiet")
    stats = json.loads(js.read_text())
    frames = list(can.LogReader(str(log)))
    assert len(frames) > 0 and len(frames) == stats["frames"]
    assert {0x0C0, 0x0D0, 0x3A0} <= {m.arbitration_id for m in frames}  # ECU, lambda module and daemon frames
    rec = read_record(cyc)
    assert rec.producer == "record" and len(rec) == 40 == stats["rows"]
    assert list(rec["cycle"]) == list(range(40))
    counters = [int(c) for c in rec["counter"][5:]]
    assert counters == list(range(counters[0], counters[0] + 35))  # one row per engine cycle, none lost
    # time_s counts from the first frame, epoch_s is the frame clock (the virtual bus stamps Unix time)
    assert rec.start_epoch is not None and abs(rec.start_epoch - time.time()) < 120
    np.testing.assert_allclose(rec["epoch_s"] - rec.start_epoch, rec["time_s"], atol=2e-6)
    assert np.all(np.diff(rec["time_s"]) > 0)
    mapped = [n for n, spec in load_config(BENCH_TOML).inputs.items() if spec.message]
    for k in range(40):  # an input not received yet (recording starts mid-stream, E2E sync) is listed as stale
        stale = rec["stale"][k].split("|")
        assert all(math.isfinite(rec[INPUT_COLUMNS[n][0]][k]) or n in stale for n in mapped), k
    late = slice(5, None)
    assert np.all(rec["rpm"][late] == 1200.0) and np.allclose(rec["fuel_desired_mg"][late], 20.0)
    assert np.allclose(rec["intake_pressure_kpa"][late], 135.0) and np.allclose(rec["intake_temp_degc"][late], 46.85)
    assert np.all((rec["exhaust_o2"][late] > 0.1) & (rec["exhaust_o2"][late] < 0.2))
    assert np.all(np.isfinite(rec["theta"][late])) and np.all(rec["cell"][late] == 0)
    # the O2 model run over the recorded inputs: the error is measured - predicted
    model = np.isfinite(rec["fe_predicted"])
    assert model[10:].sum() >= 25  # a stale input on a loaded machine restarts the model for a cycle
    np.testing.assert_allclose(rec["o2_error"][model], rec["fe_measured"][model] - rec["fe_predicted"][model],
                               rtol=1e-5, atol=2e-7)
    assert not rec.has("fuel_actual_mg") and not rec.has("fuel_estimated_mg")  # not on the bus
    # theta matched to its cycle by RC_Theta.CycleRef (tagged with the counter value that closed the cycle)
    refs = [(rec["theta_cycle_ref"][k], int(rec["counter"][k]) & 0xFF) for k in range(5, 40)]
    assert sum(a == b for a, b in refs) >= 30, refs
    late = slice(15, None)  # RC_Status comes every 100 ms (10 cycles at speed 10)
    assert set(rec["learn_state"][late]) <= {"init", "learning", "frozen"}
    assert np.array_equal(rec["learning"][late], (rec["learn_state"][late] == "learning").astype(float))
    assert np.all(rec["status_age_s"][late] < 2.0) and np.all(np.isfinite(rec["iteration"][late]))


def test_monitor_json_snapshot_of_the_live_bus(live):
    handler = signal.getsignal(signal.SIGTERM)
    r = invoke("monitor", *live.args(), "--duration", "0.6", "--json")
    assert signal.getsignal(signal.SIGTERM) is handler  # the command's SIGTERM handler is removed again
    snap = json.loads(r.stdout)
    mapped = {n for n, spec in load_config(BENCH_TOML).inputs.items() if spec.message}
    assert set(snap["inputs"]) == mapped
    for name, i in snap["inputs"].items():
        assert i["age_s"] is not None and i["age_s"] < 1.0, name
        assert i["rate_hz"] > 0 and i["value"] is not None and i["value_si"] is not None, name
    assert snap["theta"] is not None and 0.8 <= snap["theta"]["theta"] <= 1.25
    assert snap["status"] is not None and snap["status"]["learn_state"] in ("init", "learning", "frozen")
    assert snap["o2"]["predicted"] == pytest.approx(snap["o2"]["measured"] - snap["o2"]["error"])
    assert snap["e2e_trusted"] and all(snap["e2e_trusted"].values())


def test_status_shows_learn_state_and_the_saved_cells(live):
    live.wait(lambda: live.daemon.stats.state_saves > 0)  # learning started and an iteration was saved
    r = invoke("status", *live.args(), "--state-dir", live.state_dir, "--timeout", "2", "--json")
    rep = json.loads(r.stdout)
    assert rep["daemon_running"] is True
    b = rep["bus"]
    assert b["status_seen"] and b["theta_seen"] and b["learn_state"] in ("learning", "frozen")
    assert isinstance(b["freeze"], list) and isinstance(b["faults"], list) and b["iteration"] >= 1
    s = rep["state"]
    assert s["used"] in ("state-a.json", "state-b.json") and s["problems"] == []
    cell = s["cells"]["0"]
    assert cell["iterations"] >= 1 and 1.0 < cell["theta"] < 1.25
    assert cell["theta"] == pytest.approx(1 + sum(cell["pattern_dtheta"]) / len(cell["pattern_dtheta"]))
    assert abs(datetime.fromisoformat(s["saved_at"]).timestamp() - time.time()) < 60
    table = invoke("status", *live.args(), "--state-dir", live.state_dir, "--timeout", "2").stdout
    assert "learn state" in table and "cell 0" in table


def test_status_reads_the_state_dir_without_touching_it(tmp_path):
    """A corrupt generation is reported, not moved aside (StateStore.load would): the daemon owns the dir."""
    from railcal.daemon.state import LearnedState, StateIdentity, StateStore
    from railcal.diag.monitor import read_state_dir

    ident = StateIdentity(10, (1000.0,), (10.0,), "RC_Theta.Theta id=0x3A0", {})
    StateStore(tmp_path, ident).save(LearnedState(10, {0: [0.1] * 10, 3: [-0.05] * 10}, {0: 7, 3: 2}, seq=1))
    (tmp_path / "state-a.json").write_bytes(b"null\n")  # the other slot: valid JSON, not a state
    before = sorted(p.name for p in tmp_path.iterdir())
    rep = read_state_dir(tmp_path, ident)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert rep["used"] == "state-b.json" and rep["seq"] == 1
    assert rep["cells"]["0"]["theta"] == pytest.approx(1.1) and rep["cells"]["0"]["iterations"] == 7
    assert rep["cells"]["3"]["theta"] == pytest.approx(0.95)
    assert len(rep["problems"]) == 1 and rep["problems"][0].startswith("state-a.json")
    other = StateIdentity(20, (1000.0,), (10.0,), "RC_Theta.Theta id=0x3A0", {})
    rep20 = read_state_dir(tmp_path, other)
    assert "set aside at the next start" in " ".join(rep20["problems"]) and rep20["used"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_status_of_a_silent_bus_exits_1_and_still_reports_the_state_dir(tmp_path):
    channel = f"railcal-silent-{uuid.uuid4().hex[:8]}"
    r = invoke("status", "--config", BENCH_TOML, "--interface", "virtual", "--channel", channel,
               "--state-dir", tmp_path, "--timeout", "0.2", "--json", code=1)
    rep = json.loads(r.stdout)
    assert rep["daemon_running"] is False and rep["bus"]["status_seen"] is False
    assert rep["state"]["directory"] == str(tmp_path) and rep["state"]["used"] is None
    assert any("no usable state generation" in p for p in rep["state"]["problems"])


BENCH = Path(__file__).resolve().parents[2] / "bench"


def test_bench_medians_of_repeated_runs_beside_a_baseline_copy(tmp_path):
    """Two real runs of the benchmark's compute section on this tree and two on a baseline copy of HEAD
    (bench/baseline.py), interleaved by ``bench_bus.py --repeat 2 --baseline``: the summary holds the
    median, min and max of each figure and the ratio to the baseline's median; bench/median.py on the
    same JSON files gives the same summary."""
    import statistics
    import subprocess
    import sys

    root = BENCH.parent
    if not (root / ".git").exists():
        pytest.skip("bench/baseline.py needs a git checkout")
    base = tmp_path / "base"
    subprocess.run([sys.executable, str(BENCH / "baseline.py"), "HEAD", str(base)], check=True, capture_output=True)
    assert (base / "railcal" / "__init__.py").is_file() and (base / "railcal" / "dbc" / "railcal.dbc").is_file()
    out = tmp_path / "bench.json"
    p = subprocess.run([sys.executable, str(BENCH / "bench_bus.py"), "--quick", "--only", "compute", "--repeat", "2",
                        "--baseline", str(base), "--cache", str(tmp_path / "cache"), "--json", str(out)],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    summary = json.loads(out.read_text())
    assert summary["failed"] == [] and len(summary["runs"]) == 2 and len(summary["baseline"]) == 2
    runs = [json.loads(Path(f).read_text()) for f in summary["runs"]]
    bases = [json.loads(Path(f).read_text()) for f in summary["baseline"]]
    assert {r["meta"]["railcal"] for r in bases} == {str((base / "railcal").resolve())}
    assert all(r["meta"]["railcal"] != str((base / "railcal").resolve()) for r in runs)
    row = summary["summary"]["compute.total_us_p50"]
    vals = [r["compute"]["total_us_p50"] for r in runs]
    bvals = [r["compute"]["total_us_p50"] for r in bases]
    assert row["n"] == 2 and row["median"] == pytest.approx(statistics.median(vals))
    assert (row["min"], row["max"]) == (min(vals), max(vals))
    assert row["base_median"] == pytest.approx(statistics.median(bvals))
    assert row["ratio"] == pytest.approx(row["median"] / row["base_median"])
    assert "latency.p99_ms" not in summary["summary"]  # a section that was not run gives no figure
    assert "compute.total_us_p50" in p.stdout and "ratio" in p.stdout

    again = tmp_path / "median.json"
    m = subprocess.run([sys.executable, str(BENCH / "median.py"), *summary["runs"], "--baseline", *summary["baseline"],
                        "--json", str(again)], capture_output=True, text=True)
    assert m.returncode == 0, m.stderr
    assert json.loads(again.read_text())["summary"] == summary["summary"]
    assert "compute.theta_frame_share_of_total" in m.stdout

    bad = tmp_path / "other.json"
    bad.write_text(json.dumps({"meta": {}, "something": 1}))
    m = subprocess.run([sys.executable, str(BENCH / "median.py"), str(bad)], capture_output=True, text=True)
    assert m.returncode == 1 and "no figures" in m.stderr and "Traceback" not in m.stderr


if __name__ == "__main__":
    import sys

    if not {"--regenerate", "--golden"} & set(sys.argv):
        sys.exit("usage: python tests/integration/test_bench_tools.py [--regenerate] [--golden]")
    if "--golden" in sys.argv:  # after a deliberate change of dbc/railcal.dbc or of the dump format
        GOLDEN_DUMP.write_text(invoke("dump-dbc").stdout, encoding="utf-8")
        print(f"{GOLDEN_DUMP}: regenerated")
    if "--regenerate" not in sys.argv:
        sys.exit(0)
    for attempt in range(1, 6):  # a loaded machine can stall the threads long enough for a stale input
        n = record_fixture()
        s = replay_log(FIXTURE_LOG, load_config(FIXTURE_CFG)).summary()
        print(f"{FIXTURE_LOG}: {n} frames, {FIXTURE_LOG.stat().st_size} bytes, freezes {s['freeze_counts']}")
        if "stale" not in s["freeze_counts"]:
            break
        print(f"attempt {attempt}: a stale input during the recording; recording again")
