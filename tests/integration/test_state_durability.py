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
    for i in range(50):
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
