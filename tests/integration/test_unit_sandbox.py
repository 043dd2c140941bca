"""The daemon inside the sandbox of railcal@.service (rebuilt by unit_sandbox.py, no systemd here).

The ECU simulator and the daemon run as ``railcal demo`` on an in-process virtual bus (the host
has no AF_CAN; tests/vcan/test_vcan_sandbox.py runs ``railcal run`` on vcan in the VM): the whole
Python stack (numpy, cantools, pydantic, the notify protocol, state saving) under the unit's
syscall filter with EPERM, MemoryDenyWriteExecute, the address families, a read-only OS, a private
/proc with only its own pid, as nobody in a user namespace.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import unit_sandbox  # noqa: E402

SANDBOX = HERE / "unit_sandbox.py"
RAILCAL = Path(sys.executable).parent / "railcal"

_problem = unit_sandbox.problem()
pytestmark = pytest.mark.skipif(_problem is not None, reason=f"unit sandbox unavailable: {_problem}")


def sandboxed(tmp_path: Path, *command: str, notify: Path | None = None, env: dict | None = None,
              name: str = "sandbox") -> subprocess.CompletedProcess:
    state = tmp_path / "state"
    state.mkdir(exist_ok=True)
    args = [sys.executable, str(SANDBOX), "--state", str(state), "--name", name]
    if notify is not None:
        args += ["--notify", str(notify)]
    full_env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", **(env or {}))
    # a hang guard, not a performance bound
    return subprocess.run([*args, "--", *command], capture_output=True, text=True, env=full_env, timeout=900)


PROBE = r"""
import errno, json, mmap, os, socket
r = {}
def t(name, f):
    try:
        f(); r[name] = "ok"
    except OSError as e:
        r[name] = errno.errorcode.get(e.errno, str(e.errno))
t("inet", lambda: socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
t("netlink", lambda: socket.socket(socket.AF_NETLINK, socket.SOCK_RAW))
t("unix", lambda: socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM).close())
t("mmap_wx", lambda: mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC))
t("affinity", lambda: os.sched_setaffinity(0, {0}))
t("setuid", lambda: os.setuid(0))
t("write_usr", lambda: open("/usr/railcal-probe", "w"))
t("write_state", lambda: open("/var/lib/railcal/sandbox/probe", "w").close())
t("write_tmp", lambda: open("/tmp/probe", "w").close())
t("cpuinfo", lambda: open("/proc/cpuinfo").read())
t("home", lambda: os.listdir("/home"))
r["state_mode"] = oct(os.stat("/var/lib/railcal/sandbox/probe").st_mode & 0o777)
r["pids"] = sorted(p for p in os.listdir("/proc") if p.isdigit())
r["uid"] = os.getuid()
print(json.dumps(r))
"""


def test_the_rebuilt_sandbox_really_restricts(tmp_path):
    """Negative control: what the unit forbids is forbidden here, what it allows works."""
    r = sandboxed(tmp_path, sys.executable, "-c", PROBE)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["inet"] == got["netlink"] == "EAFNOSUPPORT"  # RestrictAddressFamilies=AF_CAN AF_UNIX
    assert got["unix"] == "ok"
    assert got["mmap_wx"] == "EPERM"  # MemoryDenyWriteExecute=yes
    assert got["affinity"] == "EPERM"  # SystemCallFilter=~@resources, SystemCallErrorNumber=EPERM
    assert got["setuid"] == "EPERM"  # ~@privileged
    assert got["write_usr"] == "EROFS"  # ProtectSystem=strict
    assert got["write_state"] == got["write_tmp"] == "ok"  # StateDirectory=, PrivateTmp=
    assert got["state_mode"] == "0o600"  # UMask=0077
    assert got["cpuinfo"] == "ENOENT"  # ProcSubset=pid
    assert got["pids"] == ["1"]  # ProtectProc=invisible in its own pid namespace
    assert got["uid"] == 65534
    assert (tmp_path / "state/probe").stat().st_uid == 65534  # the dynamic user owns its state


class NotifySocket:
    """$NOTIFY_SOCKET as systemd has it: a datagram socket collecting the daemon's messages."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        os.chmod(path, 0o666)
        self.sock.settimeout(0.1)
        self.messages: list[str] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.messages.extend(self.sock.recv(4096).decode().splitlines())
            except TimeoutError:
                continue

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.sock.close()

    def count(self, prefix: str) -> int:
        return sum(m.startswith(prefix) for m in self.messages)


def test_daemon_learns_and_saves_inside_the_unit_sandbox(tmp_path):
    notify = tmp_path / "notify"
    notify.mkdir()
    notify.chmod(0o755)
    ns = NotifySocket(notify / "notify.sock")
    try:
        r = sandboxed(tmp_path, str(RAILCAL), "demo", "--cycles", "800", "--speed", "20", "--state-dir",
                      "/var/lib/railcal/sandbox", "--json", "-q", notify=notify,
                      env={"NOTIFY_SOCKET": "/run/notify/notify.sock", "WATCHDOG_USEC": "2000000"})
    finally:
        ns.close()
    assert r.returncode == 0, r.stderr[-3000:]
    for loud in ("Operation not permitted", "PermissionError", "Read-only file system", "Traceback"):
        assert loud not in r.stderr, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["ecu_theta_rx"] > 0 and s["frames_rx"] > 0 and s["frames_tx"] > 0
    desired = s["desired_fuel_mg"]
    # it learned: the fuel error after learning is well below the error before
    assert abs(s["fuel_mg_after"] - desired) < 0.5 * abs(s["fuel_mg_before"] - desired), s
    saved = sorted(p.name for p in (tmp_path / "state").iterdir())
    assert any(n.startswith("state-") for n in saved), saved
    assert all((tmp_path / "state" / n).stat().st_uid == 65534 for n in saved)
    assert ns.count("READY=1") == 1  # Type=notify
    assert ns.count("WATCHDOG=1") >= 3  # WatchdogSec=
    assert ns.count("STATUS=") >= 1
