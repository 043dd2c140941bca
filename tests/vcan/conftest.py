"""Support for tests that need a real SocketCAN: AF_CAN in the kernel and vcan interfaces.

The development host has no AF_CAN, so every test marked ``vcan`` is skipped there; ``scripts/test``
boots a Linux kernel under QEMU (virtme-ng), creates ``vcan0`` and ``vcan1`` and runs
``pytest -m vcan tests/vcan`` inside it. There ``RAILCAL_REQUIRE_VCAN=1`` is set, and a missing
AF_CAN/vcan0 is a usage error instead of a silent skip.

Fixtures:
    vcan_channel   -> "vcan0"
    vcan_channel2  -> "vcan1" (skips the test if vcan1 does not exist)
    candump        -> factory: ``cap = candump("vcan0")`` starts ``candump -L vcan0``;
                      ``cap.stop()`` returns the captured lines, e.g. ``"(1700000000.000001) vcan0 123#DEADBEEF"``;
                      ``cap.frames()`` returns them parsed as ``(iface, can_id, data)``.
"""

from __future__ import annotations

import functools
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

SKIP_REASON = "needs AF_CAN + vcan0: run scripts/test (boots a Linux VM)"
REQUIRE_ENV = "RAILCAL_REQUIRE_VCAN"


@functools.cache
def vcan_problem(iface: str = "vcan0") -> str | None:
    """Why SocketCAN on ``iface`` is unusable here, or None when it is usable."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "this Python has no socket.AF_CAN"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"cannot open an AF_CAN raw socket: {exc}"
    sock.close()
    if not Path("/sys/class/net", iface).exists():
        return f"no interface {iface} (/sys/class/net/{iface} missing)"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    vcan_items = [item for item in items if item.get_closest_marker("vcan") is not None]
    if not vcan_items:
        return
    problem = vcan_problem("vcan0")
    if problem is None:
        return
    if os.environ.get(REQUIRE_ENV) == "1":
        raise pytest.UsageError(f"{REQUIRE_ENV}=1 but SocketCAN is not usable: {problem}")
    skip = pytest.mark.skip(reason=f"{SKIP_REASON} [{problem}]")
    for item in vcan_items:
        item.add_marker(skip)


@pytest.fixture
def vcan_channel() -> str:
    return "vcan0"


@pytest.fixture
def vcan_channel2() -> str:
    problem = vcan_problem("vcan1")
    if problem is not None:
        if os.environ.get(REQUIRE_ENV) == "1":
            pytest.fail(f"{REQUIRE_ENV}=1 but {problem}")
        pytest.skip(f"needs AF_CAN + vcan1: run scripts/test (boots a Linux VM) [{problem}]")
    return "vcan1"


# ---------------------------------------------------------------------------------------------
# candump as an independent peer
# ---------------------------------------------------------------------------------------------

# Syscalls candump waits in once its socket is open, bound and filtered (x86_64 numbers):
# poll, select, pselect6, ppoll, epoll_wait, epoll_pwait, epoll_pwait2.
_WAIT_SYSCALLS = {7, 23, 270, 271, 232, 281, 441}


def _waiting_in_main_loop(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/syscall").read_text().split()
    except OSError:
        fields = []
    if fields and fields[0].lstrip("-").isdigit():
        return int(fields[0]) in _WAIT_SYSCALLS
    try:  # no /proc/<pid>/syscall: fall back to the wait channel
        wchan = Path(f"/proc/{pid}/wchan").read_text()
    except OSError:
        return False
    return any(word in wchan for word in ("select", "poll", "epoll"))


def parse_candump_line(line: str) -> tuple[str, int, bytes]:
    """``"(1700000000.000001) vcan0 123#DEADBEEF"`` -> ``("vcan0", 0x123, b"\\xde\\xad\\xbe\\xef")``."""
    _stamp, iface, frame = line.split()
    can_id, _, payload = frame.partition("#")
    if payload.startswith("R"):  # remote frame
        payload = ""
    return iface, int(can_id, 16), bytes.fromhex(payload)


class CandumpCapture:
    """A running ``candump -L <iface>`` whose output goes to a file."""

    def __init__(self, iface: str, logfile: Path, extra_args: tuple[str, ...] = (), ready_timeout: float = 10.0):
        exe = shutil.which("candump")
        if exe is None:
            pytest.fail("candump (can-utils) is not on PATH")
        self.iface = iface
        self.logfile = logfile
        self._lines: list[str] | None = None
        self._out = open(logfile, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [exe, "-L", *extra_args, iface], stdout=self._out, stderr=subprocess.PIPE
        )
        # candump gives no "ready" signal; frames sent before its socket is bound are not seen.
        # It is ready once it sleeps in its select/poll loop.
        deadline = time.monotonic() + ready_timeout
        while not _waiting_in_main_loop(self.proc.pid):
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                self._out.close()
                pytest.fail(f"candump -L {iface} exited with {self.proc.returncode}: {err.strip()}")
            if time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"candump -L {iface} did not become ready in {ready_timeout}s")
            time.sleep(0.01)

    def stop(self, timeout: float = 10.0) -> list[str]:
        """Stop candump (SIGINT, it flushes its output) and return the captured log lines."""
        if self._lines is None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
                try:
                    self.proc.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
            if self.proc.stderr:
                self.proc.stderr.close()
            self._out.close()
            text = self.logfile.read_text(errors="replace")
            self._lines = [line for line in text.splitlines() if line.strip()]
        return list(self._lines)

    def frames(self) -> list[tuple[str, int, bytes]]:
        return [parse_candump_line(line) for line in self.stop()]


@pytest.fixture
def candump(tmp_path: Path):
    """Factory: ``cap = candump("vcan0")`` (default vcan0); ``cap.stop()`` -> list of log lines."""
    started: list[CandumpCapture] = []

    def start(iface: str = "vcan0", *extra_args: str) -> CandumpCapture:
        cap = CandumpCapture(iface, tmp_path / f"candump-{iface}-{len(started)}.log", extra_args)
        started.append(cap)
        return cap

    yield start
    for cap in started:
        cap.stop()
