"""Durable state on a real SocketCAN bus (issue 5): kill -9 of the learning daemon at random moments
around its state writes, 50 times, each restart restoring the newest valid generation; then a
truncated, a bit-flipped and two corrupt state files.

The ECU simulator is a `railcal ecu-sim` process on vcan0. The daemons are real, separate
processes forked from tests/vcan/zygote.py (one Python start instead of fifty: each start costs
15-20 s under emulation); each builds the Daemon from the config and restores the state itself.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_vcan_integration import ecu_sim, tail, wait_for, write_config

from railcal.daemon.state import SLOTS, decode_state

pytestmark = pytest.mark.vcan

KILLS = 50


def digest(cells: dict) -> str:
    text = json.dumps({str(k): v for k, v in cells.items()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def generations(state: Path) -> dict[str, object]:
    """Each slot file decoded (without moving anything aside, unlike StateStore.load)."""
    out = {}
    for name in SLOTS:
        p = state / name
        if p.exists():
            try:
                out[name] = decode_state(p.read_bytes())
            except Exception as exc:  # noqa: BLE001 - reported by the assertion
                out[name] = exc
    return out


def newest(state: Path):
    valid = [g for g in generations(state).values() if not isinstance(g, Exception)]
    return max(valid, key=lambda g: g.seq) if valid else None


class Zygote:
    def __init__(self, cfg: Path, log: Path):
        self._log = open(log, "wb")  # noqa: SIM115
        self.log = log
        self.p = subprocess.Popen([sys.executable, str(Path(__file__).with_name("zygote.py")), str(cfg)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True,
                                  bufsize=1)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.put(line.strip())

    def expect(self, word: str, timeout: float = 120.0) -> list[str]:
        deadline = time.monotonic() + timeout
        while True:
            try:
                f = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"zygote: no '{word}' line in {timeout} s\n{self.text()[-3000:]}") from None
            if f.split()[0] == word:
                return f.split()
            raise AssertionError(f"zygote: expected '{word}', got {f!r}")

    def send(self, cmd: str) -> None:
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()

    def spawn(self) -> tuple[int, int, str, int]:
        """Fork a daemon; returns (pid, restored seq, restored cells digest, problems reported)."""
        self.send("spawn")
        pid = int(self.expect("spawned")[1])
        w = self.expect("restored")
        assert int(w[1]) == pid, w
        return pid, int(w[2]), w[3], int(w[4])

    def kill9(self, pid: int) -> None:
        os.kill(pid, signal.SIGKILL)
        self.send(f"reap {pid}")
        w = self.expect("reaped", 30)
        assert w[1:] == [str(pid), str(int(signal.SIGKILL))], w

    def close(self) -> None:
        if self.p.poll() is None:
            self.send("exit")
            try:
                self.p.wait(30)
            except subprocess.TimeoutExpired:
                self.p.kill()
        self._log.close()

    def text(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log.read_text(errors="replace")


def wait_saved_after(state: Path, seq: int, timeout: float = 60.0) -> bool:
    return wait_for(lambda: (n := newest(state)) is not None and n.seq > seq, timeout, step=0.02)


def test_kill9_50_times_then_torn_and_corrupt_state_files(tmp_path):
    cfg = write_config(tmp_path)
    # learning (hence state writes, one per 10-cycle iteration) 5 cycles after each start
    cfg.write_text(cfg.read_text().replace("activation_cycles = 110", "activation_cycles = 5"))
    state = tmp_path / "state"
    e = ecu_sim(tmp_path, 1_000_000, lockstep=False)
    z = Zygote(cfg, tmp_path / "daemons.log")
    rng = random.Random(7)
    figures = {"kills": 0, "restored": 0, "slot_decode_failures": 0}
    try:
        last_seq, last_digest = 0, "-"
        t0 = time.monotonic()
        t_start, t_save = [], []
        for i in range(KILLS):
            ts = time.monotonic()
            pid, seq, dig, problems = z.spawn()
            t_start.append(time.monotonic() - ts)
            # every restart restored exactly the newest generation the previous daemon left
            assert (seq, dig, problems) == (last_seq, last_digest, 0), (i, seq, last_seq, dig, last_digest)
            figures["restored"] += i > 0
            ts = time.monotonic()
            assert wait_saved_after(state, last_seq), (i, tail(e), z.text()[-3000:])
            t_save.append(time.monotonic() - ts)
            time.sleep(rng.uniform(0.0, 0.4))  # kill at a random moment: during or between writes
            z.kill9(pid)
            figures["kills"] += 1
            gens = generations(state)
            bad = {k: v for k, v in gens.items() if isinstance(v, Exception)}
            figures["slot_decode_failures"] += len(bad)
            assert not bad, (i, bad)
            n = newest(state)
            assert n.seq > last_seq
            assert all(-0.2 <= v <= 0.25 for cell in n.cells.values() for v in cell)  # theta in 0.8..1.25
            last_seq, last_digest = n.seq, digest(n.cells)
        figures["kill_loop_s"] = round(time.monotonic() - t0, 1)
        figures["fork_to_restored_s_mean"] = round(sum(t_start) / KILLS, 2)
        figures["restored_to_first_save_s_mean"] = round(sum(t_save) / KILLS, 2)
        print("kill -9 figures:", figures, flush=True)
        assert figures["restored"] == KILLS - 1

        # a truncated newest generation (torn by something other than our atomic rename)
        for damage in ("truncate", "bitflip"):
            gens = generations(state)
            names = sorted(gens, key=lambda k: gens[k].seq)
            older, newer = gens[names[0]], gens[names[-1]]
            assert len(gens) == 2 and older.seq == newer.seq - 1
            p = state / names[-1]
            raw = bytearray(p.read_bytes())
            if damage == "truncate":
                raw = raw[: len(raw) // 2]
            else:
                raw[len(raw) // 2] ^= 0x04
            p.write_bytes(bytes(raw))
            pid, seq, dig, problems = z.spawn()
            assert (seq, dig, problems) == (older.seq, digest(older.cells), 1), (damage, seq, older.seq, problems)
            aside = sorted(state.glob(f"{names[-1]}.corrupt-*"))
            assert aside and aside[-1].read_bytes() == bytes(raw), damage  # kept aside, not deleted
            assert wait_saved_after(state, older.seq)
            z.kill9(pid)
            assert not any(isinstance(g, Exception) for g in generations(state).values())

        # both generations corrupt: reported, kept aside, and only then the defaults (theta = 1)
        for name in SLOTS:
            (state / name).write_bytes(b'{"not": "a state"}')
        pid, seq, dig, problems = z.spawn()
        assert (seq, dig, problems) == (0, "-", 2)
        assert len(list(state.glob("*.corrupt-*"))) == 4
        z.kill9(pid)
    finally:
        z.close()
        e.stop(signal.SIGINT)
    print("kill -9 figures:", figures, flush=True)
    log = z.text()
    assert log.count("state restored") == (KILLS - 1) + 2, log[-2000:]
    assert log.count("state file invalid") == 1 + 1 + 2
    (tmp_path / "figures.json").write_text(json.dumps(figures))
