"""Reconnecting while the slave still sends the previous session's DAQ lists must not crash the process.

pyxcp 0.29 hands every received frame to the DAQ policy's C++ decoder from the moment its transport
starts, but the decoder only exists after the DAQ setup; a DAQ packet in between was a SIGSEGV
(seen as a daemon dying with -11 after "xcp link down" when a muted slave came back). The master
drops frames until its policy is set up (``_DaqSink``). The loop runs in a subprocess so that a
crash fails this test instead of killing the test run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from conftest import subprocess_env

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import sys, threading
from pathlib import Path
from railcal.xcp.a2l import A2l
from railcal.xcp.master import XcpMaster
from railcal.sim.xcp_slave import XcpSlave

a2l = A2l(Path(sys.argv[1]))
got, dropped = [], 0
with XcpSlave(a2l, "virtual", "reconnect") as slave:
    stop = threading.Event()

    def ecu():  # an ECU sampling its Cycle event as fast as it can
        k = 0
        while not stop.is_set():
            slave.publish({"Eng_Speed": 1000.0 + k % 100, "Eng_CycleCounter": k}, "Cycle")
            k += 1

    m = XcpMaster(a2l, "virtual", "reconnect", timeout_s=0.5, daq={"Cycle": ["Eng_Speed", "Eng_CycleCounter"]},
                  on_daq=lambda ev, v, t: got.append(v))
    m.connect()
    t = threading.Thread(target=ecu, daemon=True)
    t.start()
    for _ in range(int(sys.argv[2])):
        m._teardown()  # the link lost without DISCONNECT: the slave's DAQ lists keep running
        m.connect()
        dropped += m._daq.dropped_before_setup
    stop.set()
    t.join(5)
    m.close()
print("ok", len(got), dropped)
"""


def test_reconnects_under_running_daq_do_not_crash(tmp_path):
    script = tmp_path / "reconnect.py"
    script.write_text(SCRIPT)
    r = subprocess.run([sys.executable, str(script), str(ROOT / "dbc" / "railcal-ecu.a2l"), "30"],
                       capture_output=True, text=True, env=subprocess_env(), timeout=600)
    assert r.returncode == 0, (r.returncode, r.stdout[-2000:], r.stderr[-4000:])
    status, samples, dropped = r.stdout.split()[-3:]
    assert status == "ok" and int(samples) > 0  # DAQ decoded after the reconnects
    assert int(dropped) > 0  # the window the crash came from was hit, and its frames dropped
