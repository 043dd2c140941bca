"""Fork server for the kill -9 test in the VM: ``python zygote.py CONFIG``.

Under QEMU emulation a Python process needs 15-20 s to import railcal's dependencies, so 50
fresh ``railcal run`` processes would take a quarter of an hour. This process imports once and
then forks: each child is a separate OS process that builds a real ``Daemon`` from the config
(restoring the persisted state exactly as ``railcal run`` does), opens its own SocketCAN socket and
runs until it is killed. The parent starts no thread before forking.

Protocol (one line each, stdout; children's logs go to stderr):
    stdin  ``spawn``      -> ``spawned <pid>``, then from the child ``restored <pid> <seq> <digest> <problems>``
    stdin  ``reap <pid>`` -> ``reaped <pid> <signal or -exit code>``
    stdin  ``exit``       -> the zygote exits
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sys
from pathlib import Path

from railcal import logs
from railcal.config import load_config
from railcal.daemon.service import Daemon


def cells_digest(cells: dict) -> str:
    """The same digest the test computes from the state file's ``cells``."""
    text = json.dumps({str(k): v for k, v in cells.items()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def child(cfg, base_dir: Path) -> None:
    signal.signal(signal.SIGTERM, lambda *_: d.stop())
    d = Daemon(cfg, base_dir=base_dir)
    st = d.restored.state
    seq, digest = (st.seq, cells_digest(st.cells)) if st is not None else (0, "-")
    os.write(1, f"restored {os.getpid()} {seq} {digest} {len(d.restored.problems)}\n".encode())
    d.run()


def main() -> None:
    path = Path(sys.argv[1])
    cfg = load_config(path)
    logs.setup(cfg.log.level, cfg.log.format)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd:
            continue
        if cmd[0] == "spawn":
            pid = os.fork()
            if pid == 0:
                try:
                    child(cfg, path.parent)
                finally:
                    os._exit(0)
            print(f"spawned {pid}", flush=True)
        elif cmd[0] == "reap":
            _, status = os.waitpid(int(cmd[1]), 0)
            code = os.WTERMSIG(status) if os.WIFSIGNALED(status) else -os.WEXITSTATUS(status)
            print(f"reaped {cmd[1]} {code}", flush=True)
        elif cmd[0] == "exit":
            return


if __name__ == "__main__":
    main()
