"""The XCP route on a real SocketCAN bus (vcan0 in the VM): `railcal run` writes theta into the ECU's
A2L characteristic ``InjCorr_Theta`` and reads the engine inputs by DAQ from `railcal ecu-sim --xcp`,
two separate OS processes as on a bench PC; the slave is muted 2 s mid-run.

Expected (issue 13): learning freezes with the ``xcp`` reason, the daemon reconnects and learning
resumes; the ECU runs on its reference value (theta 1, source "fallback timeout") while railcal cannot
reach it; the loop converges like the bench route. Lockstep on the cycle-reference characteristic keeps
the closed loop deterministic on the slow emulated machine (as in test_vcan_integration.py).
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import threading
from importlib import resources
from pathlib import Path

import can
import cantools
import pytest
from test_vcan_integration import Proc, wait_for  # the vcan tests' process wrapper and event wait

from railcal.codec.status import Fault, Freeze

pytestmark = [
    pytest.mark.vcan,
    # Known failure (issue 13): under QEMU software emulation on a loaded host the daemon's XCP
    # CONNECT times out again and again (500 ms timeout: 30 errors, 2 link-ups, nothing learned);
    # the same test between real processes over udp_multicast on the host passes. Run it on
    # purpose with RAILCAL_VM_XCP=1 until the cause is found.
    pytest.mark.skipif(os.environ.get("RAILCAL_VM_XCP") != "1",
                       reason="XCP route in the VM: known failure under emulation (issue 13); "
                              "RAILCAL_VM_XCP=1 runs it"),
]

INTERFACE = os.environ.get("RAILCAL_XCP_TEST_INTERFACE", "socketcan")
"""python-can interface of both processes (the VM: socketcan; a host rehearsal may use udp_multicast)."""
CHANNEL = os.environ.get("RAILCAL_XCP_TEST_CHANNEL", "vcan0")
SPEED = 2.0
CYCLES = 800
MUTE_AT, MUTE_S = 350, 2.0

DAQ_INPUTS = {  # [inputs.X] -> the A2L MEASUREMENT of dbc/railcal-ecu.a2l the ECU samples on its Cycle event
    "cycle_counter": ("ECU_Engine", "CycleCounter", "Eng_CycleCounter"),
    "engine_speed": ("ECU_Engine", "EngineSpeed", "Eng_Speed"),
    "fuel_desired": ("ECU_Engine", "FuelDesired", "Eng_FuelDesired"),
    "exhaust_o2": ("LAMBDA_Status", "Lambda", "Lambda"),
    "lambda_state": ("LAMBDA_Status", "SensorState", "Lambda_State"),
}
ECHO_INPUTS = ("theta_applied", "theta_applied_ref", "theta_source")  # the bench frame's echo: not this ECU's


def write_config(tmp: Path) -> Path:
    """dbc/railcal-bench.toml on the XCP route, the engine inputs by DAQ, the rest DBC frames."""
    text = (resources.files("railcal.dbc") / "railcal-bench.toml").read_text()
    text = text.replace('interface = "socketcan"', f'interface = "{INTERFACE}"')
    text = text.replace('channel = "can0"', f'channel = "{CHANNEL}"')
    text = text.replace("gains = [-1.2, -1.2]", "gains = [-4.5, 0.0]")
    text = text.replace('directory = "/var/lib/railcal"', f'directory = "{tmp / "state"}"')
    for name, (message, sig, measurement) in DAQ_INPUTS.items():
        old = f'[inputs.{name}]\nmessage = "{message}"\nsignal = "{sig}"'
        assert old in text, name
        text = text.replace(old, f'[inputs.{name}]\na2l_measurement = "{measurement}"\nmode = "daq"')
    for name in ECHO_INPUTS:
        text, n = re.subn(rf"\[inputs\.{name}\]\n(?:[^\[\n][^\n]*\n)*", "", text)
        assert n == 1, name
    text = text.replace('route = "bench"', 'route = "xcp"')
    text = text.replace("\n[model]\n", (
        "\n"
        "[output.xcp]\n"
        'a2l = "builtin:railcal-ecu.a2l"\n'
        'characteristic = "InjCorr_Theta"\n'
        'cycle_ref_characteristic = "InjCorr_ThetaCycleRef"\n'
        # under emulation an answer may take a few hundred ms; 3 x 500 ms still sees the 2 s mute
        "timeout_ms = 500\n"
        "reconnect_backoff_s = [0.2, 1.0]\n\n"
        "[model]\n"))
    text += f'\n[record]\ncycles_csv = "{tmp / "cycles.csv"}"\n\n[log]\nformat = "json"\n'
    p = tmp / "railcal.toml"
    p.write_text(text)
    return p


def read_csv(path: Path) -> list[dict]:
    """Rows of a cycle record (railcal.diag.records: a '# railcal cycle record' comment line, then the CSV)."""
    with open(path) as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


class StatusListener:
    """The daemon's RC_Status2 (all 16 freeze and fault bits) as a bench tool sees it: (time, freeze, faults)."""

    def __init__(self) -> None:
        db = cantools.database.load_file(str(resources.files("railcal.dbc") / "railcal.dbc"), strict=True)
        self.message = db.get_message_by_name("RC_Status2")
        self.seen: list[tuple[float, int, int]] = []
        self.bus = can.Bus(interface=INTERFACE, channel=CHANNEL,
                           can_filters=[{"can_id": self.message.frame_id, "can_mask": 0x7FF, "extended": False}])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.2)
            if msg is None or msg.arbitration_id != self.message.frame_id or msg.is_extended_id:
                continue
            v = self.message.decode(bytes(msg.data), decode_choices=False)
            self.seen.append((msg.timestamp, int(v["FreezeReason"]), int(v["FaultBits"])))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def keep_logs(tmp: Path) -> None:
    """Copy the run's logs and records to out/vm/xcp/ (scripts/test's read-write share) when it exists:
    the guest's tmp_path is gone with the VM, and a failure under emulation needs them."""
    share = Path(__file__).resolve().parents[2] / "out" / "vm"
    if not share.is_dir():
        return
    dst = share / "xcp"
    dst.mkdir(exist_ok=True)
    for name in ("daemon.log", "ecu.log", "ecu.csv", "ecu.json", "cycles.csv", "railcal.toml"):
        if (tmp / name).is_file():
            shutil.copyfile(tmp / name, dst / name)


def log_events(proc: Proc) -> list[dict]:
    """The daemon's JSON log lines (railcal.logs), the others skipped."""
    out = []
    for line in proc.text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def test_daemon_over_xcp_slave_muted_two_seconds_freezes_reconnects_and_converges(tmp_path):
    cfg = write_config(tmp_path)
    railcal = shutil.which("railcal") or "railcal"
    # (check-config of this file is a host test's job: each Python start costs a minute under emulation)
    status = StatusListener()
    # the daemon first: it retries CONNECT with backoff until the slave answers; an ECU started first
    # would run its cycles (lockstep times out) while the daemon is still importing
    d = Proc([railcal, "run", "--config", str(cfg)], tmp_path / "daemon.log")
    e: Proc | None = None
    try:
        assert wait_for(lambda: "bus open" in d.text() or d.p.poll() is not None, 600), d.tail()
        assert d.p.poll() is None, d.tail()
        e = Proc([railcal, "ecu-sim", "-s", "paper-case1", "--interface", INTERFACE, "--channel", CHANNEL,
                  "--speed", str(SPEED), "--cycles", str(CYCLES), "--lockstep-ms", "400",
                  "--xcp", "--xcp-cycle-ref", "InjCorr_ThetaCycleRef", "--xcp-fallback-ms", "1000",
                  "--xcp-mute", f"{MUTE_AT}:{MUTE_S:g}",
                  "--json-file", str(tmp_path / "ecu.json"), "--csv", str(tmp_path / "ecu.csv")], tmp_path / "ecu.log")
        assert wait_for(lambda: "xcp link up" in d.text() or d.p.poll() is not None or e.p.poll() is not None,
                        600), d.tail() + "\n--- ecu-sim:\n" + e.tail()
        assert d.p.poll() is None, d.tail()
        assert e.p.wait(1800) == 0, e.tail()
    finally:
        if e is not None:
            e.stop()
        rc = d.stop()
        status.stop()
    keep_logs(tmp_path)
    assert rc == 0, d.tail()
    summary = json.loads((tmp_path / "ecu.json").read_text())
    ecu = read_csv(tmp_path / "ecu.csv")
    daemon_rows = read_csv(tmp_path / "cycles.csv")
    events = log_events(d)
    names = [r.get("event") for r in events]

    # converged like the bench route (paper case 1: 22.3 mg before, 20 mg desired)
    assert summary["cycles"] == CYCLES
    assert summary["fuel_mg_before"] == pytest.approx(22.30, abs=0.05)
    assert abs(summary["fuel_mg_after"] / 20.0 - 1) < 0.005, (summary, d.tail())
    assert summary["xcp_downloads"] >= CYCLES  # theta and the cycle reference, every answered cycle

    # the ECU: on railcal's theta, then its reference value while the master was unreachable, then railcal again
    src = [int(r["theta_source"]) for r in ecu]
    theta = [float(r["theta"]) for r in ecu]
    fallback = [k for k, s in enumerate(src) if s == 2]  # THETA_FALLBACK_TIMEOUT
    assert fallback, (sorted(set(src)), e.tail())
    first, last = fallback[0], fallback[-1]
    assert first >= MUTE_AT and all(src[k] == 1 for k in range(first - 20, first))
    assert all(theta[k] == 1.0 for k in fallback)  # a defined value: the reference page's neutral theta
    assert all(src[k] in (1, 2) for k in range(first, last + 1))  # nothing undefined in between
    assert all(s == 1 for s in src[last + 1:]) and len(src) - last > 300  # railcal's theta again, long enough
    assert theta[-1] > 1.05  # the learned correction (1 / 0.9 in paper case 1), not the reference value
    wall = [float(r["time_s"]) for r in ecu]
    assert wall[last + 1] - wall[first] >= 0.5 * MUTE_S  # the mute showed on the ECU's own clock

    # the daemon: frozen with the xcp reason (and its fault) while the slave was silent, learning before
    # and after. No cycle closes while the slave is muted (the cycle counter comes by DAQ): the freeze
    # shows in the status frames, and the cycle record has learning cycles before and after.
    ecu_epoch = [float(r["epoch_s"]) for r in ecu]
    # from well after the start (the link is "connecting" then: frozen, no fault) until the ECU stopped
    # (its stop is a link loss too)
    seen = [s for s in status.seen if ecu_epoch[MUTE_AT - 100] <= s[0] <= ecu_epoch[-1]]
    # the status frames around the ECU's fallback (a loaded machine may add a late answer elsewhere)
    lo, hi = ecu_epoch[first] - 1.5, ecu_epoch[last] + 1.5
    xcp_frozen = [(t, f, x) for t, f, x in seen if f & Freeze.XCP and lo <= t <= hi]
    assert xcp_frozen, sorted({"|".join(Freeze.describe(f)) for t, f, _ in seen if lo <= t <= hi})
    assert all(x & Fault.XCP_ERROR for _, _, x in xcp_frozen)
    t_frozen, t_thawed = xcp_frozen[0][0], xcp_frozen[-1][0]
    after = [(t, f, x) for t, f, x in seen if t_thawed < t <= t_thawed + 5.0]
    assert len(after) > 10 and not any(f & Freeze.XCP or x & Fault.XCP_ERROR for _, f, x in after)
    epoch = [float(r["epoch_s"]) for r in daemon_rows]
    learning = [r["learning"] == "1" for r in daemon_rows]
    assert sum(le for le, t in zip(learning, epoch) if t < t_frozen) > 50
    assert sum(le for le, t in zip(learning, epoch) if t > t_thawed) > 100  # learning resumed, not one cycle
    assert not any(le for le, t in zip(learning, epoch) if t_frozen <= t <= t_thawed)
    # the link went down, by name, and came back with a reconnect count
    down = [r for r, n in zip(events, names) if n == "xcp link down"]
    up = [r for r, n in zip(events, names) if n == "xcp link up"]
    assert any(r.get("code") == "ERR_TIMEOUT" for r in down), down[:3]  # the mute: no answer
    assert any(int(r.get("reconnects", 0)) >= 1 for r in up), up
    assert not any("Traceback" in line for line in d.text().splitlines())
    assert "stopped" in names
