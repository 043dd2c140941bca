"""systemd notify protocol without libsystemd: datagrams to ``$NOTIFY_SOCKET`` (sd_notify(3))."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping


class Notifier:
    """READY/STATUS/WATCHDOG/STOPPING messages; a no-op when not started by systemd."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET")
        self._sock: socket.socket | None = None
        self._addr = ""
        if addr:
            if addr.startswith("@"):
                addr = "\0" + addr[1:]  # abstract namespace
            self._addr = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        self.watchdog_interval = (int(usec) / 1e6 / 2.0) if usec and (not pid or int(pid) == os.getpid()) else None
        self._last_ping = 0.0
        self.ready_sent = False
        self.sent: list[str] = []

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, text: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(text.encode(), self._addr)
        except OSError:
            return  # systemd gone or socket full: the service keeps running
        self.sent.append(text)

    def ready(self, status: str) -> None:
        if not self.ready_sent:
            self.notify(f"READY=1\nSTATUS={status}")
            self.ready_sent = True

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def watchdog(self, now: float | None = None) -> None:
        """Ping at half the watchdog interval; call only from the live cycle loop."""
        if self.watchdog_interval is None:
            return
        now = time.monotonic() if now is None else now
        if now - self._last_ping >= self.watchdog_interval:
            self.notify("WATCHDOG=1")
            self._last_ping = now

    def stopping(self) -> None:
        self.notify("STOPPING=1")
