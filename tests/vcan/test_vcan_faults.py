"""Fault tests on a real SocketCAN bus (issue 5), daemon and ECU simulator as processes on vcan0:
the lambda message stopping and resuming, and a flood of unrelated traffic at full rate (cangen).
(CLI diagnostics against the live bus: tests/vcan/test_vcan_integration.py.)"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from test_vcan_integration import SPEED, Proc, daemon, ecu_sim, read_csv, tail, write_config

pytestmark = pytest.mark.vcan


def stopped_fields(text: str) -> dict[str, str]:
    line = [ln for ln in text.splitlines() if "event=stopped" in ln][-1]
    return dict(re.findall(r"(\w+)=(\S+)", line))


def test_lambda_message_stops_then_resumes(tmp_path):
    cfg = write_config(tmp_path)
    d = daemon(cfg, tmp_path)
    e = Proc(["railcal", "ecu-sim", "-s", "paper-case1", "--interface", "socketcan", "--channel", "vcan0",
              "--speed", str(SPEED), "--cycles", "460", "--lockstep-ms", "3000", "--mute", "LAMBDA_Status@250-299",
              "--json-file", str(tmp_path / "ecu.json"), "--csv", str(tmp_path / "ecu.csv")],
             tmp_path / "ecu-muted.log")
    assert e.p.wait(400) == 0, tail(e)
    rc = d.stop()
    assert rc == 0, (rc, tail(d))  # a clean stop (tests/integration/test_stop_signal.py has the why)
    assert "bus open" in d.text()
    rows = read_csv(tmp_path / "cycles.csv")
    by_counter = {int(r["counter"]): r for r in rows if r["counter"]}
    # learning ran before the outage
    assert any(by_counter[c]["learning"] == "1" for c in range(200, 250) if c in by_counter)
    # within one cycle of the lambda frames stopping (their 50 ms timeout = 2 cycles at 4x): frozen
    frozen = [c for c in range(252, 300) if c in by_counter]
    assert frozen
    assert all(by_counter[c]["learning"] == "0" and "stale" in by_counter[c]["freeze_reasons"] for c in frozen)
    held = [float(by_counter[c]["theta"]) for c in frozen]
    before = [float(by_counter[c]["theta"]) for c in range(240, 250) if c in by_counter]
    # theta held: the learned 10-cycle pattern goes on unchanged (theta(k) = theta(k-10))
    assert max(abs(a - b) for a, b in zip(held[10:], held[:-10])) < 1e-9 if len(held) > 10 else True
    assert min(before) - 1e-3 <= sum(held) / len(held) <= max(before) + 1e-3
    # learning resumes after the lambda frames return (resume_cycles = 10 good cycles)
    resumed = [c for c in range(300, 460) if c in by_counter and by_counter[c]["learning"] == "1"]
    assert resumed and resumed[0] - 300 <= 15, resumed[:3]
    (tmp_path / "figures.json").write_text(json.dumps({"recover_cycles": resumed[0] - 300}))


@pytest.mark.skipif(shutil.which("cangen") is None, reason="cangen (can-utils) not installed")
def test_unrelated_flood_at_full_rate_loses_no_relevant_frame(tmp_path):
    """Also: the daemon runs as nobody with no capabilities (AF_CAN raw sockets need none)."""
    shared = Path(tempfile.mkdtemp(prefix="railcal-unpriv-"))
    shared.chmod(0o777)
    cfg = write_config(shared)
    d = daemon(cfg, shared, unprivileged=True)
    status = Path(f"/proc/{d.p.pid}/status").read_text()
    uid_line = next(ln for ln in status.splitlines() if ln.startswith("Uid:"))
    assert uid_line.split()[1] != "0", uid_line
    assert next(ln for ln in status.splitlines() if ln.startswith("CapEff:")).split()[1] == "0000000000000000"
    # Unrelated traffic at the full rate of a 1 Mbit/s bus with random 29-bit IDs: bursts of 24
    # frames every 2 ms, 8,100 frames/s measured here (under emulation a 2 ms sleep lasts ~2.9 ms;
    # one sleep per frame, -g 0.125, caps cangen near 1,500 frames/s). The rate really reached is
    # measured from vcan0's counters and printed.
    stats = Path("/sys/class/net/vcan0/statistics/tx_packets")
    n0, t0 = int(stats.read_text()), time.monotonic()
    flood = subprocess.Popen(["cangen", "vcan0", "-g", "2", "-c", "24", "-e", "-I", "r", "-L", "8", "-D", "r", "-i"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        e = ecu_sim(tmp_path, 260)
        assert e.p.wait(400) == 0, tail(e)
    finally:
        flood.send_signal(signal.SIGINT)
        flood.wait(10)
    n1, t1 = int(stats.read_text()), time.monotonic()
    summary = json.loads((tmp_path / "ecu.json").read_text())
    own = summary.get("frames_tx", 0)
    rate = (n1 - n0 - own) / (t1 - t0)
    print(f"flood: {n1 - n0} frames on vcan0 in {t1 - t0:.1f} s, unrelated {rate:.0f} frames/s", flush=True)
    assert rate > 2000, rate  # the flood was real (8,100 frames/s on an idle host)
    assert d.stop() == 0, tail(d)
    assert list((shared / "state").glob("state-*.json"))  # nobody could write its state
    f = stopped_fields(d.text())
    assert int(f["kernel_drops"]) == 0, f
    assert int(f["e2e_lost"]) == 0, f
    assert int(f["missed_cycles"]) == 0, f
    assert summary["fallbacks"] == 0 and summary["theta_rejected"] == 0
    assert int(f["learning_cycles"]) > 50, f  # it learned through the flood
    assert summary["theta_final"] > 1.02, summary
    shutil.rmtree(shared, ignore_errors=True)
