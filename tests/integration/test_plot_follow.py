"""``railcal plot --follow``: the PNG is rewritten while a cycle record grows.

Real files and a real process: a writer thread appends the rows of a real simulation to a CSV
record through :class:`railcal.diag.records.RecordWriter` (as the daemon's ``cycles_csv`` does),
``railcal plot --follow`` runs as a subprocess, and the test waits for the image to change after
each batch. Waits are for events (a new image, the process ending), never timed assertions; the
only time limit is a hang guard.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from railcal.diag.records import RecordWriter, trace_rows
from railcal.errors import ConfigError
from railcal.scenario import load_scenario
from railcal.sim.offline import simulate
from railcal.sim.plot import follow

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
HANG_GUARD_S = 300.0


@pytest.fixture(scope="module")
def rows():
    return trace_rows(simulate(load_scenario("paper-case1"), cycles=300))


def _wait(predicate, what: str):
    end = time.monotonic() + HANG_GUARD_S
    while not predicate():
        assert time.monotonic() < end, f"hang guard: {what}"
        time.sleep(0.02)


def _png(path: Path) -> bytes | None:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    return data if data[:8] == PNG_MAGIC else None


def _start(csv: Path, png: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "railcal.cli.app", "plot", str(csv), "-o", str(png), "--follow",
                             "--interval", "0.05", "--json", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_follow_redraws_as_the_record_grows_and_ends_when_idle(tmp_path, rows):
    csv, png = tmp_path / "cycles.csv", tmp_path / "live.png"
    writer = RecordWriter(csv, "simulate", flush_s=0)
    proc = _start(csv, png, "--idle", "1.5")
    batches = [rows[:80], rows[80:160], rows[160:240]]
    images = []
    try:
        go = threading.Event()
        done = threading.Event()

        def write_batches():  # the producer: one batch each time the test has seen the previous image
            for batch in batches:
                go.wait()
                go.clear()
                for r in batch:
                    writer.write(r)
                done.set()

        t = threading.Thread(target=write_batches, daemon=True)
        t.start()
        for i in range(len(batches)):
            go.set()
            _wait(done.is_set, f"batch {i} written")
            done.clear()
            _wait(lambda: _png(png) is not None and (not images or _png(png) != images[-1]), f"image {i} drawn")
            images.append(_png(png))
        # a row being written when the process looks is left out: half a line, then nothing more
        writer.close()
        with open(csv, "a", encoding="utf-8") as f:
            f.write("1.5,,999,")
        out, err = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    info = json.loads(out)
    assert info["follow"] is True and info["ended"] == "idle"
    assert info["rows"] == 240  # the half-written row was never read
    assert info["redraws"] >= 3 and info["fuel"] == "actual"
    assert len(set(images)) == 3  # every batch gave a different picture


def test_sigterm_ends_follow_cleanly(tmp_path, rows):
    csv, png = tmp_path / "cycles.csv", tmp_path / "live.png"
    with RecordWriter(csv, "simulate") as w:
        w.write_all(rows[:50])
    proc = _start(csv, png, "--idle", "0")
    try:
        _wait(lambda: _png(png) is not None, "first image")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    info = json.loads(out)
    assert info["ended"] == "stopped" and info["redraws"] == 1 and info["rows"] == 50


def test_follow_waits_for_a_record_that_appears_later(tmp_path, rows):
    csv = tmp_path / "later.csv"
    drawn = []
    stop = threading.Event()

    def redraw(p: Path):
        from railcal.diag.replay import load_run_csv

        a, _ = load_run_csv(p)
        drawn.append(len(a["cycle"]))
        stop.set()
        return len(a["cycle"])

    th = threading.Thread(target=lambda: drawn.append(follow(csv, redraw, interval_s=0.02, idle_s=0, stop=stop)))
    th.start()
    header_only = RecordWriter(csv, "simulate")
    header_only.close()  # a record without rows: not readable yet, follow keeps waiting
    with RecordWriter(csv, "simulate") as w:
        w.write_all(rows[:10])
    th.join(HANG_GUARD_S)
    assert not th.is_alive()
    assert drawn[0] == 10 and drawn[-1].redraws == 1 and drawn[-1].reason == "stopped"


def test_a_file_that_is_no_record_is_an_error_once_idle(tmp_path):
    bad = tmp_path / "notes.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ConfigError, match="not a railcal cycle record"):
        from railcal.diag.replay import load_run_csv

        follow(bad, load_run_csv, interval_s=0.02, idle_s=0.2)
    with pytest.raises(ConfigError, match="file not found"):
        follow(tmp_path / "never.csv", load_run_csv, interval_s=0.02, idle_s=0.2)
