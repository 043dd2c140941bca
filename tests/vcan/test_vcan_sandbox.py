"""railcal@.service's sandbox on a real SocketCAN bus (in the VM), rebuilt by
tests/integration/unit_sandbox.py: PrivateUsers=, the seccomp filter, RestrictAddressFamilies= etc.

* AF_CAN raw and BCM sockets work as nobody inside a user namespace with no capability and the
  unit's syscall filter (the reasoning in the unit's PrivateUsers= comment, checked).
* Two instances as on a bench PC with can0 and can1: ``railcal run`` for vcan0 and vcan1, each with
  the config install-service writes (/etc/railcal/CHANNEL.toml, state /var/lib/railcal/CHANNEL),
  each with its own ECU simulator (different injectors), both converge, no cross-talk.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_vcan_integration import THETA, Proc, tail, theta_frames, wait_for

from railcal.codec.e2e import E2EChecker, E2EStatus, layout_from_message
from railcal.systemd import install as inst

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests/integration"))
import unit_sandbox  # noqa: E402

pytestmark = pytest.mark.vcan
SANDBOX = REPO / "tests/integration/unit_sandbox.py"
RAILCAL = Path(sys.executable).parent / "railcal"


@pytest.fixture(autouse=True)
def _sandbox_available():
    problem = unit_sandbox.problem()
    if problem is not None:
        pytest.skip(f"unit sandbox unavailable: {problem}")


def sandbox_args(state: Path, name: str, *command: str, expose: list[Path] = ()) -> list[str]:
    state.mkdir(parents=True, exist_ok=True)
    args = [sys.executable, str(SANDBOX), "--state", str(state), "--name", name]
    for p in expose:
        args += ["--expose", str(p)]
    return [*args, "--", *command]


def service_pid(outer: subprocess.Popen) -> int:
    """The sandboxed service (pid 1 of its pid namespace): the child of ``unshare --fork``."""
    path = Path(f"/proc/{outer.pid}/task/{outer.pid}/children")
    assert wait_for(lambda: path.exists() and path.read_text().split(), 60)
    return int(path.read_text().split()[0])


CAN_PROBE = r"""
import errno, json, os, socket, time
import can
r = {"uid_map": open("/proc/self/uid_map").read().split(),
     "caps": open("/proc/self/status").read().split("CapEff:")[1].split()[0]}
try:
    socket.socket(socket.AF_NETLINK, socket.SOCK_RAW)
    r["netlink"] = "ok"
except OSError as e:
    r["netlink"] = errno.errorcode[e.errno]
with can.Bus(interface="socketcan", channel="vcan0", can_filters=[{"can_id": 0x5B0, "can_mask": 0x7FF}]) as bus:
    bus.send(can.Message(arbitration_id=0x5A1, data=b"\x01\x02", is_extended_id=False))
    task = bus.send_periodic(can.Message(arbitration_id=0x5A2, data=b"\x03", is_extended_id=False), 0.02)  # BCM
    time.sleep(0.3)
    task.stop()
    msg = bus.recv(20.0)
    r["rx"] = None if msg is None else [msg.arbitration_id, msg.data.hex()]
print(json.dumps(r), flush=True)
"""


def test_can_raw_and_bcm_sockets_work_inside_the_unit_sandbox(tmp_path, candump):
    cap = candump("vcan0")
    p = subprocess.Popen(sandbox_args(tmp_path / "state", "probe", sys.executable, "-c", CAN_PROBE),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # answer from outside until the sandboxed side has received a frame (frames sent before its
    # socket is bound are not seen; Python starts slowly under emulation)
    out = err = ""
    for _ in range(600):
        subprocess.run(["cansend", "vcan0", "5B0#CAFE"], check=True)
        try:
            out, err = p.communicate(timeout=0.5)
            break
        except subprocess.TimeoutExpired:
            continue
    else:
        p.kill()
        out, err = p.communicate()
    assert p.returncode == 0, err
    lines = cap.stop()
    got = json.loads(out)
    assert got["uid_map"] == ["65534", "65534", "1"]  # PrivateUsers=: only the service's own uid
    assert int(got["caps"], 16) == 0  # CapabilityBoundingSet= (empty)
    assert got["netlink"] == "EAFNOSUPPORT"  # RestrictAddressFamilies=AF_CAN AF_UNIX
    assert got["rx"] == [0x5B0, "cafe"]  # received a frame from outside the sandbox
    assert any("5A1#0102" in ln for ln in lines)  # raw send
    assert sum("5A2#03" in ln for ln in lines) >= 3  # BCM cyclic send


def lean_scenario(tmp: Path) -> Path:
    """paper-case1 with a real injector 8 % smaller: the fuel error (and theta) on the other side."""
    from importlib import resources

    text = (resources.files("railcal.scenarios") / "paper-case1.toml").read_text()
    text = text.replace('name = "paper-case1"', 'name = "lean-injector"')
    head, sep, tail_ = text.partition("[real_injector]")
    assert sep and "area_m2 = 2.0e-8" in tail_
    p = tmp / "lean-injector.toml"
    p.write_text(head + sep + tail_.replace("area_m2 = 2.0e-8", "area_m2 = 1.75e-8", 1))
    return p


def ecu(tmp: Path, channel: str, scenario: str, cycles: int) -> Proc:
    """Real time (speed 1), and lockstep: each engine cycle waits (up to 3 s of wall time) for the
    daemon's theta, so the loop's result does not depend on how loaded the VM is."""
    return Proc(["railcal", "ecu-sim", "-s", scenario, "--interface", "socketcan", "--channel", channel,
                 "--speed", "1", "--cycles", str(cycles), "--lockstep-ms", "3000",
                 "--json-file", str(tmp / f"ecu-{channel}.json")], tmp / f"ecu-{channel}.log")


def test_two_instances_on_vcan0_and_vcan1_converge_without_cross_talk(tmp_path, candump, vcan_channel2):
    etc = tmp_path / "etc-railcal"  # stands for /etc/railcal (read-only inside, like ProtectSystem=strict)
    etc.mkdir()
    for ch in ("vcan0", "vcan1"):
        text = inst.render_config(ch, 500000)  # exactly what install-service writes
        assert f'directory = "/var/lib/railcal/{ch}"' in text
        text = text.replace("gains = [-1.2, -1.2]", "gains = [-4.5, 0.0]")  # the vcan tests' short run
        # two closed loops on two emulated CPUs shared with other jobs: staleness (wall-clock frame
        # gaps) is not what this test is about, so every input tolerates the ECU's lockstep waits
        text, n = re.subn(r"^(\[inputs\.\w+\]\n)", r"\1timeout_ms = 5000\n", text, flags=re.M)
        assert n >= 10
        (etc / f"{ch}.toml").write_text(text)
        os.chmod(etc / f"{ch}.toml", 0o644)
    os.chmod(etc, 0o755)
    caps = {ch: candump(ch) for ch in ("vcan0", "vcan1")}
    daemons = {}
    for ch in ("vcan0", "vcan1"):
        args = sandbox_args(tmp_path / f"state-{ch}", ch, str(RAILCAL), "run", "--config", str(etc / f"{ch}.toml"),
                            expose=[etc])
        daemons[ch] = Proc(args, tmp_path / f"daemon-{ch}.log")
    for d in daemons.values():
        assert wait_for(lambda d=d: "bus open" in d.text() or d.p.poll() is not None, 180), d.text()
        assert d.p.poll() is None, d.text()
    ecus = {"vcan0": ecu(tmp_path, "vcan0", "paper-case1", 600),
            "vcan1": ecu(tmp_path, "vcan1", str(lean_scenario(tmp_path)), 600)}
    for e in ecus.values():
        assert e.p.wait(900) == 0, e.text()
    codes = {}
    for ch, d in daemons.items():
        os.kill(service_pid(d.p), signal.SIGTERM)
        codes[ch] = d.stop()
    lines = {ch: c.stop() for ch, c in caps.items()}
    for ch, d in daemons.items():
        log = d.text()
        assert codes[ch] == 0, tail(d, 40)
        assert f"channel={ch}" in log and "stopped" in log, tail(d, 40)
        for loud in ("Operation not permitted", "PermissionError", "Read-only file system", "Traceback"):
            assert loud not in log, tail(d, 40)
        saved = list((tmp_path / f"state-{ch}").glob("state-*.json"))
        assert saved and all(p.stat().st_uid == 65534 for p in saved), ch
    s0 = json.loads((tmp_path / "ecu-vcan0.json").read_text())
    s1 = json.loads((tmp_path / "ecu-vcan1.json").read_text())
    assert s0["fuel_mg_before"] > 21.5 and s1["fuel_mg_before"] < 19.8  # errors of opposite sign
    for ch, s in (("vcan0", s0), ("vcan1", s1)):
        assert abs(s["fuel_mg_after"] / 20.0 - 1) < 0.01, (s, tail(daemons[ch], 30))
        # a second sender of RC_Theta on the bus (cross-talk) would have its frames rejected by the
        # hundred (E2E counter out of sequence); under a loaded VM a single one may be late
        assert s["fallbacks"] == 0 and s["theta_rx"] > 0 and s["theta_rejected"] <= 0.01 * s["theta_rx"], s
    # each bus carries one sender's theta: one E2E counter sequence (a second sender's frames would
    # break it at every other frame), and the learned factor on the side of its own injector's error
    th = {ch: theta_frames(lines[ch]) for ch in lines}
    for ch in th:
        assert len(th[ch]) >= 600, (ch, len(th[ch]))
        chk = E2EChecker(layout_from_message(THETA), max_delta_counter=1)
        bad = [st for st in (chk.check(data) for _, _, data in th[ch]) if st is not E2EStatus.OK]
        assert len(bad) <= 0.01 * len(th[ch]), (ch, len(bad), set(bad))
    assert th["vcan0"][-1][1]["Theta"] > 1.03 and th["vcan1"][-1][1]["Theta"] < 1.0, (th["vcan0"][-1], th["vcan1"][-1])
