"""Learned state survives kill -9 at any moment (issue 5): a real writer process is killed at
random points of its save loop, 50 times; every time, the store still yields a valid state that
is never older than the last one seen."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np

from railcal.daemon.state import SLOTS, StateStore

WRITER = r"""
import sys
from pathlib import Path
from railcal.daemon.state import LearnedState, StateStore
store = StateStore(Path(sys.argv[1]))
rep = store.load()
seq = rep.state.seq if rep.state else 0
print("ready", flush=True)
while True:
    seq += 1
    pattern = [seq * 1e-6 + i * 1e-3 for i in range(10)]
    store.save(LearnedState(10, {0: pattern, 3: pattern[::-1]}, {0: seq}, seq=seq))
"""


def test_kill9_during_state_writes_50_times(tmp_path):
    rng = np.random.default_rng(7)
    store = StateStore(tmp_path)
    last_seq = 0
    for _ in range(50):
        p = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "ready"
        time.sleep(float(rng.uniform(0.0, 0.05)))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        rep = store.load()
        assert rep.problems == [], rep.problems
        assert rep.state is not None
        st = rep.state
        assert st.seq >= last_seq
        assert st.cells[0] == [st.seq * 1e-6 + j * 1e-3 for j in range(10)]
        assert st.cells[3] == st.cells[0][::-1]
        last_seq = st.seq
    assert last_seq > 50  # the writer really was writing
    assert {p.name for p in tmp_path.iterdir()} <= set(SLOTS) | {f".{s}.tmp" for s in SLOTS}


LOCKED_WRITER = r"""
import sys
from pathlib import Path
from railcal.daemon.state import LearnedState, StateIdentity, StateStore
ident = StateIdentity(10, (1500.0,), (), "RC_Theta.Theta id=0x100", {"bore_m": 0.098})
store = StateStore(Path(sys.argv[1]), ident).lock()
rep = store.load()
assert not rep.problems and not rep.set_aside, rep.problems
seq = rep.state.seq if rep.state else 0
print("ready", flush=True)
while True:
    seq += 1
    pattern = [seq * 1e-6 + i * 1e-3 for i in range(10)]
    store.save(LearnedState(10, {0: pattern, 1: pattern[::-1]}, {0: seq, 1: seq}, seq=seq))
"""


def test_kill9_of_a_locked_writer_with_an_identity_25_times(tmp_path):
    """Each writer takes the lock (the kernel released the killed one's), loads with its identity
    (nothing is ever set aside: the identity it wrote is the one it expects) and keeps saving."""
    from railcal.daemon.state import LOCK_FILE, TEMP_FILES, StateIdentity

    ident = StateIdentity(10, (1500.0,), (), "RC_Theta.Theta id=0x100", {"bore_m": 0.098})
    rng = np.random.default_rng(15)
    last_seq = 0
    for i in range(25):
        p = subprocess.Popen([sys.executable, "-c", LOCKED_WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "ready", f"writer {i} did not start (lock not released?)"
        time.sleep(float(rng.uniform(0.0, 0.05)))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        rep = StateStore(tmp_path, ident).load()
        assert rep.problems == [] and rep.set_aside == [], rep.problems
        assert rep.state.identity == ident and rep.state.seq >= last_seq
        expected = [rep.state.seq * 1e-6 + j * 1e-3 for j in range(10)]
        assert rep.state.cells[1] == rep.state.cells[0][::-1] == expected[::-1]
        last_seq = rep.state.seq
    assert last_seq > 25
    assert {p.name for p in tmp_path.iterdir()} <= set(SLOTS) | set(TEMP_FILES) | {LOCK_FILE}
