"""Integration on a real SocketCAN bus (vcan0 in the VM): `railcal ecu-sim` and `railcal run` as
separate OS processes, exactly as on a bench PC with can0.

Speed factor 2 and lockstep in the ECU simulator keep the closed loop deterministic on a slow,
emulated machine; gains (-4.5, 0) shorten the run (criterion holds, SPEC 9 "balanced" gains).
"""

from __future__ import annotations

import csv
import json
import shutil
import signal
import subprocess
import time
from importlib import resources
from pathlib import Path

import cantools
import pytest

from railcal.codec.e2e import E2EChecker, E2EStatus, layout_from_message
from railcal.daemon.state import StateStore

pytestmark = pytest.mark.vcan

SPEED = 2.0
DB = cantools.database.load_file(str(resources.files("railcal.dbc") / "railcal.dbc"), strict=True)
THETA = DB.get_message_by_name("RC_Theta")


def write_config(tmp: Path, channel: str = "vcan0", extra: str = "") -> Path:
    text = (resources.files("railcal.dbc") / "railcal-bench.toml").read_text()
    text = text.replace('channel = "can0"', f'channel = "{channel}"')
    text = text.replace("gains = [-1.2, -1.2]", "gains = [-4.5, 0.0]")
    text = text.replace('directory = "/var/lib/railcal"', f'directory = "{tmp / "state"}"')
    text += "\n[record]\ncycles_csv = \"%s\"\n" % (tmp / "cycles.csv")
    text = text.replace("[log]", "[log]") + extra
    p = tmp / "railcal.toml"
    p.write_text(text)
    return p


class Proc:
    def __init__(self, args: list[str], log: Path):
        self.log = log
        self._f = open(log, "wb")  # noqa: SIM115
        self.p = subprocess.Popen(args, stdout=self._f, stderr=subprocess.STDOUT)

    def text(self) -> str:
        if not self._f.closed:
            self._f.flush()
        return self.log.read_text(errors="replace")

    def stop(self, sig=signal.SIGTERM, timeout=90.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._f.close()
        return self.p.returncode


def ecu_sim(tmp: Path, cycles: int, name: str = "ecu", lockstep: bool = True, speed: float = SPEED) -> Proc:
    args = ["railcal", "ecu-sim", "-s", "paper-case1", "--interface", "socketcan", "--channel", "vcan0",
            "--speed", str(speed), "--cycles", str(cycles), "--json-file", str(tmp / f"{name}.json"),
            "--csv", str(tmp / f"{name}.csv")]
    if lockstep:
        args += ["--lockstep-ms", "3000"]
    return Proc(args, tmp / f"{name}.log")


UNPRIV = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", "--inh-caps=-all", "--bounding-set=-all"]


def daemon(cfg: Path, tmp: Path, name: str = "daemon", wait: bool = True, unprivileged: bool = False) -> Proc:
    """Start `railcal run`; with ``wait``, until its bus is open (Python starts slowly under emulation).

    ``unprivileged``: as user nobody without any capability (AF_CAN raw sockets need none)."""
    d = Proc((UNPRIV if unprivileged else []) + [shutil.which("railcal") or "railcal", "run", "--config", str(cfg)],
             tmp / f"{name}.log")
    if wait:
        wait_open(d)
    return d


def wait_open(d: Proc) -> None:
    assert wait_for(lambda: "bus open" in d.text() or d.p.poll() is not None, 120), d.text()
    assert d.p.poll() is None, d.text()


def tail(p: Proc, n: int = 25) -> str:
    return "\n".join(p.text().splitlines()[-n:])


def wait_for(pred, timeout: float, step: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


def read_csv(path: Path) -> list[dict]:
    """Rows of a cycle record (railcal.diag.records: a '# railcal cycle record' comment line, then the CSV)."""
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def theta_frames(lines: list[str]) -> list[tuple[float, dict, bytes]]:
    out = []
    for line in lines:
        stamp, _iface, frame = line.split()
        cid, _, payload = frame.partition("#")
        if int(cid, 16) == THETA.frame_id:
            data = bytes.fromhex(payload)
            out.append((float(stamp.strip("()")), THETA.decode(data, decode_choices=False), data))
    return out


def test_closed_loop_converges_candump_status_monitor(tmp_path, candump):
    """The closed loop over vcan0 converges like the demo; candump sees valid theta frames; the
    CLI diagnostics (status, monitor) work against the live bus while it runs."""
    cfg = write_config(tmp_path)
    cap = candump("vcan0")
    d = daemon(cfg, tmp_path)
    e = ecu_sim(tmp_path, 600)
    # diagnostics while the loop runs (after the first state save, so status shows a cell)
    assert wait_for(lambda: any((tmp_path / "state").glob("state-*.json")) or e.p.poll() is not None, 240), tail(d)
    mon = subprocess.Popen(["railcal", "monitor", "--config", str(cfg), "--json", "--duration", "3"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    st = subprocess.run(["railcal", "status", "--config", str(cfg), "--json", "--timeout", "5"],
                        capture_output=True, text=True, timeout=180)
    mon_out, mon_err = mon.communicate(timeout=180)
    assert mon.returncode == 0, mon_err
    assert e.p.wait(300) == 0, e.text()
    lines = cap.stop()
    assert d.stop() == 0, d.text()

    summary = json.loads((tmp_path / "ecu.json").read_text())
    assert summary["fuel_mg_before"] == pytest.approx(22.30, abs=0.05)
    assert abs(summary["fuel_mg_after"] / 20.0 - 1) < 0.005, (summary, tail(d))
    assert summary["fallbacks"] == 0 and summary["theta_rejected"] == 0
    # every theta frame candump saw decodes with the DBC, passes E2E and is in bounds
    frames = theta_frames(lines)
    assert len(frames) >= 600
    chk = E2EChecker(layout_from_message(THETA), max_delta_counter=1)
    statuses = [chk.check(data) for _, _, data in frames]
    assert all(s is E2EStatus.OK for s in statuses), set(statuses)
    assert all(0.8 <= v["Theta"] <= 1.25 and v["ThetaValid"] == 1 for _, v, _ in frames)
    assert frames[-1][1]["Theta"] > 1.05
    # the daemon sent nothing but its three IDs (RC_Theta, RC_Status, RC_Status2)
    ecu_ids = {m.frame_id for m in DB.messages if m.senders and m.senders[0] != "RAILCAL"}
    sent_by_others = {int(ln.split()[2].split("#")[0], 16) for ln in lines} - ecu_ids
    assert sent_by_others <= {0x3A0, 0x3A1, 0x3A2}
    log = d.text()
    assert "bus open" in log and "interface=socketcan" in log and "stopped" in log
    # railcal status: the daemon's frames on the bus and its state directory
    assert st.returncode == 0, st.stderr
    rep = json.loads(st.stdout)
    assert rep["daemon_running"] and rep["bus"]["status_seen"] and rep["bus"]["theta_seen"]
    assert 0.8 <= rep["bus"]["theta"] <= 1.25
    assert "0" in rep["state"]["cells"] and rep["state"]["problems"] == []
    # railcal monitor: every mapped input fresh, O2 measured and predicted, theta seen
    snap = json.loads(mon_out)
    assert snap["theta"] is not None and snap["status"] is not None
    assert all(not v["stale"] for v in snap["inputs"].values()), snap["inputs"]
    assert snap["o2"]["measured"] is not None and snap["o2"]["predicted"] is not None


def test_daemon_killed_ecu_falls_back_then_restart_resumes(tmp_path):
    cfg = write_config(tmp_path)
    d = daemon(cfg, tmp_path)
    e = ecu_sim(tmp_path, 100000, lockstep=False)
    store = StateStore(tmp_path / "state")
    # learn until a few iterations are persisted
    assert wait_for(lambda: (st := store.load().state) is not None and st.iterations.get(0, 0) >= 8, 180), d.text()
    t_kill = time.time()
    d.stop(signal.SIGKILL)
    persisted = store.load().state
    expected_theta = 1.0 + persisted.cells[0][-1]
    time.sleep(3.0)  # the ECU runs on without railcal
    d2 = daemon(cfg, tmp_path, "daemon2")
    assert wait_for(lambda: "state restored" in d2.text(), 60), d2.text()
    time.sleep(3.0)
    e.stop(signal.SIGINT)
    assert d2.stop() == 0
    rows = read_csv(tmp_path / "ecu.csv")
    src = [int(r["theta_source"]) for r in rows]
    theta = [float(r["theta"]) for r in rows]
    wall = [float(r["epoch_s"]) for r in rows]
    # railcal in charge, then the timeout fallback (source 2, theta 1.0), then railcal again
    assert 2 in src, (sorted(set(src)), tail(e), tail(d2))
    first_fb = src.index(2)
    assert all(s == 1 for s in src[first_fb - 20:first_fb])
    assert theta[first_fb] == 1.0
    back = next(i for i in range(first_fb, len(src)) if src[i] == 1)
    assert back - first_fb > 10  # it stayed on theta = 1 while the daemon was away
    # the restarted daemon holds the persisted pattern exactly (to the signal's 1e-4 resolution):
    # during its warm-up it applies theta(k) = theta(k-N) from the restored ring
    restored = [1.0 + v for v in persisted.cells[0]]
    for th in theta[back:back + 10]:
        assert min(abs(th - r) for r in restored) < 1.5e-4, (th, restored)
    assert min(abs(th - expected_theta) for th in theta[back:back + 10]) < 1.5e-4
    # the fallback came within the timeout (500 ms engine time) after the kill,
    # plus one cycle and the emulated machine's scheduling slack
    assert wall[first_fb] - t_kill < (0.5 + 0.1) / SPEED + 1.0, wall[first_fb] - t_kill
    assert "theta frames timed out" in e.text()


def test_interface_down_up_daemon_recovers_without_restart(tmp_path):
    cfg = write_config(tmp_path)
    d = daemon(cfg, tmp_path)
    e = ecu_sim(tmp_path, 100000, lockstep=False)
    assert wait_for(lambda: "learning=True" in d.text() or _learning_rows(tmp_path) > 20, 120), d.text()
    n_before = len(read_csv(tmp_path / "cycles.csv"))
    subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
    try:
        time.sleep(2.0)
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    # the ECU simulator may have died on the down interface; restart it if so
    if e.p.poll() is not None:
        e = ecu_sim(tmp_path, 100000, name="ecu2", lockstep=False)
    assert wait_for(lambda: "bus reopened" in d.text(), 30), d.text()
    assert wait_for(lambda: _learning_rows(tmp_path, after=n_before + 5) > 5, 120), d.text()
    e.stop(signal.SIGINT)
    assert d.p.poll() is None  # never restarted
    assert d.stop() == 0, tail(d)  # clean stop, not the 20 s watchdog
    log = d.text()
    assert "bus lost" in log and "bus reopened" in log
    rows = read_csv(tmp_path / "cycles.csv")
    # cycles assembled right after the outage are frozen (model restart, warm-up), learning resumes later
    after = rows[n_before:]
    # frozen (stale or not steady) after the gap
    assert any(r["learning"] == "0" and r["freeze"] not in ("", "0") for r in after)
    assert any(r["learning"] == "1" for r in after)


def _learning_rows(tmp: Path, after: int = 0) -> int:
    p = tmp / "cycles.csv"
    if not p.exists():
        return 0
    return sum(1 for r in read_csv(p)[after:] if r["learning"] == "1")
