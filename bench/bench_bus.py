#!/usr/bin/env python3
"""Bus benchmark of the railcal daemon: receive path, loss at full bus load, cycle latency, per-cycle
compute, and candump as a peer. Prints a table, writes JSON.

    python bench/bench_bus.py                                   # host: python-can virtual bus
    python bench/bench_bus.py --interface socketcan --channel vcan0   # inside the vcan VM (bench/run-vm)
    python bench/bench_bus.py --repeat 3 --baseline DIR --json out/bench/bench.json
                                   # three runs each of this tree and of a baseline copy (a ``railcal``
                                   # package in DIR), interleaved; medians and spread (bench/median.py)
    options: --json FILE  --quick (short smoke run)  --duration S
             --only verify,compute,capacity,anchor,loss,stall

What is measured (the daemon is the real ``railcal.daemon.service.Daemon``, in a worker process):

1. receive path: a backlog of ECU frames (``EcuSimulator.cycle_unpaced``: 6 subscribed frames per
   engine cycle) waits in the daemon's receive queue (virtual: put into the bus queue before the
   reader starts; socketcan: sent by ``canplayer -t`` while the daemon is SIGSTOPped, with
   SO_RCVBUFFORCE large enough to hold it), then the daemon drains it: relevant frames/s (wall), CPU of
   the daemon threads (``pthread_getcpuclockid``) per 1,000 frames and the frames/s one core would
   sustain at that CPU cost. Conditions: quiet bus; unrelated traffic (``--flood-ratio`` unrelated
   frames per relevant one interleaved, plus ``cangen -g 0`` running on socketcan) with
   ``bus.kernel_filters`` true and false.
2. loss: ``--rate`` frames/s of mixed traffic (ECU frames at ``--cycles-per-s`` engine cycles/s, the
   rest unrelated) for ``--duration`` s, replayed by ``canplayer -I`` (socketcan) or a paced sender
   thread (virtual); relevant frames lost = sent - received, E2E counter gaps (cumulative
   OK_SOME_LOST gaps and WRONG_SEQUENCE results of InputCodec) and SO_RXQ_OVFL kernel drops.
3. latency, same run: ECU_Engine with a new CycleCounter -> RC_Theta with CycleRef = its low byte, from
   candump's kernel timestamps (socketcan) or the virtual bus's send timestamps seen by a spy bus.
4. per-cycle compute: ``Learner.cycle`` + the theta route's ``encode`` on the samples of the stream.
5. peer (socketcan): ``candump`` with the daemon's kernel filters, in the same boot: CPU per relevant
   frame (/proc/<pid>/stat utime+stime, both processes, same window) during the loss run, and
   frames/s when draining the same backlog; ratios railcal / candump.
   anchor (virtual): a naive python-can + cantools loop (``naive_worker``) drains the same backlogs;
   its CPU per relevant frame and per cycle beside the daemon's.
6. verify: the generated decoders of InputCodec against the reference path (cantools
   ``Message.decode``, ``E2EChecker``, ``E2EStateMachine``) on every test frame, faults included.
7. stall: the full-rate stream with the daemon stopped for ``--stall-s`` (socketcan: SIGSTOP/SIGCONT
   of its process; virtual: its bus ``recv`` held): catch-up time (release -> the first RC_Theta for
   the cycle the ECU closed last) and frames lost (sent - received, kernel drops, E2E gaps).

Latency (3) also gives the share of cycles answered within 2 ms and 10 ms: half an engine cycle at
6000 rpm (emulation discounted) and at 1200 rpm, the windows before the ECU latches the quantity.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import json
import os
import pickle
import platform
import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "paper-case1"
RELEVANT_IDS = (0x0C0, 0x0C1, 0x0C2, 0x0C4, 0x0D0, 0x0E0)  # what the bench config subscribes to
ECU_ENGINE, RC_THETA = 0x0C0, 0x3A0
RESERVED_IDS = set(range(0x0C0, 0x0C5)) | {0x0D0, 0x0E0, 0x3A0, 0x3A1}
SO_RCVBUFFORCE = 33
TARGETS = {"host_frames_per_s": 40_000, "host_latency_p99_ms": 1.0, "vm_latency_p99_ms": 5.0,
           "vm_cpu_ratio": 3.0, "lost": 0, "latency_cycles": 5000, "catch_up_s": 1.0}
LATCH_WINDOWS_MS = (2.0, 10.0)  # half an engine cycle at 6000 rpm (emulation discounted) and at 1200 rpm
CLK_TCK = os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------------------------------
# streams
# ------------------------------------------------------------------------------------------------
class _ClosedLoop:
    """Bus-like sink for EcuSimulator: keeps (arbitration_id, data) of every frame sent, and answers
    each engine cycle as the daemon does (its codec, assembler and learner on these frames), so that
    the ECU applies the learned theta and the stream is the closed loop of ``railcal demo``: the
    daemon under test, fed the same frames, learns on every cycle after activation."""

    def __init__(self) -> None:
        from railcal.codec.inputs import InputCodec
        from railcal.daemon.assembler import CycleAssembler
        from railcal.daemon.learner import Learner

        self.frames: list[tuple[int, bytes]] = []
        cfg = bench_config("virtual", "generate", Path(tempfile.gettempdir()) / "railcal-bench-unused")
        self.codec = InputCodec(cfg)
        self.asm = CycleAssembler({n: c.timeout_s for n, c in self.codec.channels.items()}, self.codec.fixed,
                                  cfg.cycle.source)
        self.learner = Learner(cfg, {})
        self.ecu = None
        self.t = 0.0

    def send(self, msg) -> None:  # noqa: ANN001 - can.Message
        self.frames.append((msg.arbitration_id, bytes(msg.data)))
        self.t += 1e-4
        msg.timestamp = self.t
        for ch, v in self.codec.decode(msg):
            sample = self.asm.update(ch.name, v, self.t)
            if sample is not None:
                t = self.codec.e2e_trusted()
                self.learner.cycle(sample, all(t.values()))
                ecu = self.ecu
                ecu.theta_rx, ecu.theta_valid_t = self.learner.theta, self.sim_t
                ecu.record.theta_rx += 1


STREAM_VERSION = 3  # bump when the stream generators below change (cache key)


def _source_key() -> str:
    h = hashlib.sha256(f"{SCENARIO}:{STREAM_VERSION}".encode())
    for rel in ("service/sim/ecu.py", "dbc/railcal.dbc", "service/codec/e2e.py", "service/daemon/learner.py",
                "service/numerics/eilc.py", "service/numerics/o2model.py"):
        p = ROOT / rel
        if p.exists():
            h.update(p.read_bytes())
    return h.hexdigest()[:12]


def ecu_cycles(cycles: int, cache: Path | None) -> list[list[tuple[int, bytes]]]:
    """The ECU simulator's frames, one list per engine cycle (generated once, cached)."""
    key = _source_key()
    path = cache / f"ecu-{SCENARIO}-{key}-{cycles}.pkl" if cache else None
    if cache is not None and cache.is_dir():
        for p in sorted(cache.glob(f"ecu-{SCENARIO}-{key}-*.pkl"), key=lambda p: int(p.stem.rsplit("-", 1)[1])):
            if int(p.stem.rsplit("-", 1)[1]) >= cycles:  # a longer stream starts with the same cycles
                with open(p, "rb") as f:
                    return pickle.load(f)[:cycles]
    from railcal.scenario import load_scenario
    from railcal.sim.ecu import EcuSimulator

    sink = _ClosedLoop()
    ecu = EcuSimulator(load_scenario(SCENARIO), sink)  # type: ignore[arg-type]
    sink.ecu = ecu
    ecu.initialise()
    out, t = [], 0.0
    for k in range(cycles):
        n0 = len(sink.frames)
        sink.sim_t = t
        t += ecu.cycle_unpaced(k, t)
        out.append(sink.frames[n0:])
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        for old in path.parent.glob(f"ecu-{SCENARIO}-*.pkl"):  # streams of other code versions
            if not old.name.startswith(f"ecu-{SCENARIO}-{key}-"):
                old.unlink(missing_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        with open(tmp, "wb") as f:
            pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)
    return out


def unrelated_frames(n: int, seed: int) -> list[tuple[int, bool, bytes]]:
    """Traffic railcal does not subscribe to: half 11-bit IDs (none of the bench DBC's), half 29-bit,
    8 random data bytes (as ``cangen -I r -D r -L 8`` makes them)."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        if rng.random() < 0.5:
            while (aid := rng.randrange(0x800)) in RESERVED_IDS:
                pass
            out.append((aid, False, rng.randbytes(8)))
        else:
            out.append((rng.randrange(0x20000000), True, rng.randbytes(8)))
    return out


Frame = tuple[float, int, bool, bytes]  # (time s, arbitration id, extended, data)


def backlog_stream(cycles: list[list[tuple[int, bytes]]], flood_ratio: int, seed: int) -> list[Frame]:
    """Relevant frames of ``cycles`` (ECU_Injection, not subscribed, left out), each followed by
    ``flood_ratio`` unrelated frames; 100 engine cycles/s of engine time."""
    junk = iter(unrelated_frames(sum(len(c) for c in cycles) * flood_ratio, seed))
    out: list[Frame] = []
    for k, frames in enumerate(cycles):
        rel = [(a, d) for a, d in frames if a in RELEVANT_IDS]
        step = 0.01 / (len(rel) * (1 + flood_ratio))
        t = k * 0.01
        for a, d in rel:
            out.append((t, a, False, d))
            t += step
            for _ in range(flood_ratio):
                ja, je, jd = next(junk)
                out.append((t, ja, je, jd))
                t += step
    return out


def mixed_stream(cycles: list[list[tuple[int, bytes]]], rate: float, cycles_per_s: float,
                 seed: int) -> list[Frame]:
    """``rate`` frames/s in total: every ECU frame of ``cycles`` (7 per cycle, spread over the cycle),
    the remaining slots unrelated traffic, evenly spaced."""
    own: list[Frame] = []
    for k, frames in enumerate(cycles):
        t0 = k / cycles_per_s
        for i, (a, d) in enumerate(frames):
            own.append((t0 + i / (len(frames) * cycles_per_s), a, False, d))
    duration = len(cycles) / cycles_per_s
    n_junk = max(0, int(rate * duration) - len(own))
    junk = unrelated_frames(n_junk, seed)
    other = [((i + 0.5) * duration / max(n_junk, 1), a, e, d) for i, (a, e, d) in enumerate(junk)]
    return sorted(own + other, key=lambda f: f[0])


def write_candump_log(frames: list[Frame], path: Path, channel: str, base: float = 1_000_000_000.0) -> None:
    """candump -L format, the input of ``canplayer -I``."""
    with open(path, "w") as f:
        for t, a, ext, d in frames:
            us = round((base + t) * 1e6)
            f.write(f"({us // 1_000_000}.{us % 1_000_000:06d}) {channel} "
                    f"{a:08X}#{d.hex().upper()}\n" if ext else
                    f"({us // 1_000_000}.{us % 1_000_000:06d}) {channel} {a:03X}#{d.hex().upper()}\n")


class Stream:
    """One frame stream: the frames (virtual bus) or a candump -L log (socketcan), and its counts."""

    def __init__(self, name: str, frames: list[Frame] | None, log: Path | None, counts: dict) -> None:
        self.name, self.frames, self.log = name, frames, log
        self.n, self.engine, self.by_id = counts["n"], counts["engine"], counts["by_id"]
        self.relevant = self.count(RELEVANT_IDS)

    def count(self, ids) -> int:  # noqa: ANN001 - a collection of 11-bit IDs
        """Frames of these 11-bit IDs in the stream."""
        return sum(self.by_id.get(str(a), 0) for a in ids)


def _counts(frames: list[Frame]) -> dict:
    by_id: dict[str, int] = {}
    for f in frames:
        if not f[2] and (f[1] in RESERVED_IDS):
            by_id[str(f[1])] = by_id.get(str(f[1]), 0) + 1
    return {"n": len(frames), "engine": by_id.get(str(ECU_ENGINE), 0), "by_id": by_id}


def make_stream(name: str, build, params: dict, socketcan: bool, channel: str, cache: Path) -> Stream:  # noqa: ANN001
    """Build a stream; on socketcan its candump log is kept in ``cache`` (keyed by the parameters), so
    that the VM, where Python is slow, replays logs generated on the host (``--prepare``)."""
    if not socketcan:
        frames = build()
        return Stream(name, frames, None, _counts(frames))
    key = hashlib.sha256(json.dumps([_source_key(), name, channel, params, "by_id"],
                                    sort_keys=True).encode()).hexdigest()[:12]
    log, meta = cache / f"{name}-{key}.log", cache / f"{name}-{key}.json"
    if log.exists() and meta.exists():
        return Stream(name, None, log, json.loads(meta.read_text()))
    frames = build()
    for old in sorted(cache.glob(f"{name}-*.log"), key=lambda p: p.stat().st_mtime)[:-2]:  # keep the 3 newest
        old.unlink(missing_ok=True)
        old.with_suffix(".json").unlink(missing_ok=True)
    tmp = log.with_suffix(f".tmp{os.getpid()}")
    write_candump_log(frames, tmp, channel)
    tmp.replace(log)
    counts = _counts(frames)
    meta.write_text(json.dumps(counts))
    return Stream(name, frames, log, counts)


# ------------------------------------------------------------------------------------------------
# measurement helpers
# ------------------------------------------------------------------------------------------------
def proc_cpu(pid: int | str = "self") -> float:
    """utime + stime of a process from /proc/<pid>/stat, seconds."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def thread_cpu(ident: int | None) -> float:
    if ident is None:
        return 0.0
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(ident))
    except (OSError, ProcessLookupError):
        return float("nan")


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    i = min(len(s) - 1, max(0, int(round(q / 100.0 * (len(s) - 1)))))
    return s[i]


def bench_config(interface: str, channel: str, state_dir: Path, kernel_filters: bool = True):
    from railcal.scenario import load_scenario
    from railcal.sim.demo import config_for_scenario

    cfg = config_for_scenario(load_scenario(SCENARIO), state_dir, interface, channel)
    cfg.bus = cfg.bus.model_copy(update={"kernel_filters": kernel_filters})
    cfg.log = cfg.log.model_copy(update={"level": "warning", "cycle_every": 0})
    return cfg


def subscribed_ids(cfg) -> frozenset[int]:  # noqa: ANN001 - DaemonConfig
    """The 11-bit IDs the daemon subscribes to (its kernel filters): the live streams' relevant frames."""
    from railcal.codec.inputs import InputCodec

    return frozenset(f["can_id"] for f in InputCodec(cfg).kernel_filters()
                     if not f.get("extended") and f["can_mask"] == 0x7FF)


def candump_filters(cfg) -> list[str]:
    """The daemon's kernel filters as candump arguments (11-bit data frames only)."""
    from railcal.codec.inputs import InputCodec

    out = []
    for f in InputCodec(cfg).kernel_filters():
        if f.get("extended"):
            out.append(f"{f['can_id']:08X}:{f['can_mask'] | 0xC0000000:08X}")
        else:
            out.append(f"{f['can_id']:03X}:C00007FF")
    return out


_WAIT_SYSCALLS = {7, 23, 270, 271, 232, 281, 441, 45, 47, 299}  # poll..epoll, recvfrom, recvmsg, recvmmsg


def wait_blocked(pid: int, timeout: float = 30.0) -> bool:
    """True once ``pid`` sleeps in a poll/select/recv system call (candump has no ready signal)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            fields = Path(f"/proc/{pid}/syscall").read_text().split()
            if fields and fields[0].lstrip("-").isdigit() and int(fields[0]) in _WAIT_SYSCALLS:
                return True
        except OSError:
            return False
        time.sleep(0.01)
    return False


def wait4(proc: subprocess.Popen, timeout: float) -> tuple[int, float]:
    """Wait for a child; (exit status, utime + stime from its rusage)."""
    deadline = time.monotonic() + timeout
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid == proc.pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return proc.returncode, ru.ru_utime + ru.ru_stime
        if time.monotonic() > deadline:
            proc.kill()
            pid, status, ru = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            return proc.returncode, ru.ru_utime + ru.ru_stime
        time.sleep(0.005)


def tool(name: str) -> str:
    exe = shutil.which(name)
    if exe is None:
        raise SystemExit(f"error: {name} (can-utils) is not on PATH")
    return exe


# ------------------------------------------------------------------------------------------------
# worker: one Daemon in its own process
# ------------------------------------------------------------------------------------------------
class Probe:
    """What a worker measures around the daemon: clocks (wall, CPU of the daemon's threads, frame and
    cycle counters) at two marks ("a", "b": the engine cycles ``first`` and ``last``, or the
    orchestrator's commands), and the daemon threads' CPU every 500 engine cycles."""

    def __init__(self, first: int | None, last: int | None) -> None:
        self.first, self.last = first, last
        self.marks: dict[str, dict] = {}
        self.trend: list[tuple[int, float, float]] = []  # (cycle counter, wall, daemon threads' CPU)
        self.done = threading.Event()
        self.daemon = None
        self.loop_ident: int | None = None

    def _threads_cpu(self) -> tuple[float, float]:
        rx = self.daemon.edge._thread  # type: ignore[union-attr]
        return thread_cpu(self.loop_ident), thread_cpu(rx.ident if rx is not None else None)

    def mark(self, name: str) -> None:
        d = self.daemon
        loop, rx = self._threads_cpu()
        self.marks[name] = {"wall": time.perf_counter(), "loop_cpu": loop, "rx_cpu": rx,
                            "process_cpu": time.process_time(), "proc_stat_cpu": proc_cpu(),
                            "rx": d.edge.stats.rx, "unknown": d.codec.unknown_frames, "cycles": d.stats.cycles}

    def on_cycle(self, res, sample) -> None:  # noqa: ANN001 - the Daemon's on_cycle hook
        c = sample.counter
        if c is not None and c % 500 == 0:
            self.trend.append((c, time.perf_counter(), sum(self._threads_cpu())))
        if c == self.first and "a" not in self.marks:
            self.mark("a")
        elif c == self.last and "b" not in self.marks:
            self.mark("b")
            self.done.set()

    def trend_figures(self) -> list[dict]:
        return [{"cycle": c1, "cpu_load_pct": round((u1 - u0) / (w1 - w0) * 100, 1),
                 "cpu_ms_per_cycle": round((u1 - u0) / (c1 - c0) * 1e3, 3)}
                for (c0, w0, u0), (c1, w1, u1) in zip(self.trend, self.trend[1:]) if c1 > c0 and w1 > w0]


def _load_frames(path: str) -> list[Frame]:
    with open(path, "rb") as f:
        return pickle.load(f)


def _virtual_bus_factory(spec: dict) -> tuple:
    """The daemon's bus on the virtual interface, when a mode needs more than ``can.Bus``: the capacity
    backlog put into its receive queue before the reader starts, and for the stall the gate of its
    ``recv`` (cleared: the daemon reads nothing, frames pile up in the queue as in a stopped
    process's socket). Returns (factory or None, gate or None)."""
    import can

    backlog = _load_frames(spec["backlog"]) if spec["mode"] == "capacity" else None
    gate = threading.Event() if spec.get("stall") else None
    if backlog is None and gate is None:
        return None, None
    if gate is not None:
        gate.set()

    def factory(**kwargs):  # noqa: ANN003 - can.Bus arguments
        bus = can.Bus(**kwargs)
        if backlog is not None:
            t0 = time.time()
            for t, a, e, d in backlog:
                bus.queue.put(can.Message(timestamp=t0 + t, arbitration_id=a, is_extended_id=e, data=d,
                                          channel=kwargs["channel"], check=False))
        if gate is not None:
            recv = bus.recv

            def gated_recv(timeout: float | None = None):  # noqa: ANN202
                gate.wait()
                return recv(timeout)
            bus.recv = gated_recv
        return bus
    return factory, gate


def _start_daemon(daemon, probe: Probe, prof_dir: str | None, mode: str) -> threading.Thread:  # noqa: ANN001
    """``daemon.run`` in its own thread (cProfile of both daemon threads with ``--profile DIR``)."""
    if prof_dir:
        import cProfile
        reader = daemon.edge._reader

        def profiled_reader(out) -> None:  # noqa: ANN001
            pr = cProfile.Profile()
            pr.runcall(reader, out)
            pr.dump_stats(f"{prof_dir}/{mode}-reader.prof")
        daemon.edge._reader = profiled_reader

    def run() -> None:
        probe.loop_ident = threading.get_ident()
        if prof_dir:
            import cProfile
            pr = cProfile.Profile()
            pr.runcall(daemon.run)
            pr.dump_stats(f"{prof_dir}/{mode}-loop.prof")
        else:
            daemon.run()

    th = threading.Thread(target=run, name="railcal-daemon", daemon=True)
    th.start()
    return th


def _serve_commands(daemon, probe: Probe, spec: dict) -> None:  # noqa: ANN001
    """Live run on socketcan: the orchestrator plays the frames; "start" / "drain" / "stop" on stdin."""
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "start":
            probe.mark("a")
            print("STARTED", flush=True)
        elif cmd == "drain":  # the player is done: wait until every frame is through
            _drain(daemon, spec.get("expect_relevant"), 60.0)
            probe.mark("b")
            print("DRAINED", flush=True)
        elif cmd == "stop":
            return


def worker(spec_path: str) -> int:
    """One measurement in this process (``--worker SPEC``): the daemon drains a backlog (capacity),
    or a live run (loss, latency, stall) plays against it; the result is pickled to ``spec["result"]``."""
    spec = json.loads(Path(spec_path).read_text())
    if spec.get("pin") is not None:  # every thread started from here on inherits it
        os.sched_setaffinity(0, {int(spec["pin"])})
    if spec["mode"] == "naive":
        return naive_worker(spec)
    from railcal.daemon.service import Daemon

    cfg = bench_config(spec["interface"], spec["channel"], Path(spec["state_dir"]), spec["kernel_filters"])
    if spec.get("receive_buffer_bytes") is not None:
        cfg.bus = cfg.bus.model_copy(update={"receive_buffer_bytes": spec["receive_buffer_bytes"]})
    virtual = spec["interface"] == "virtual"
    factory, gate = _virtual_bus_factory(spec) if virtual else (None, None)
    stream = _live_messages(spec) if virtual and spec["mode"] == "live" else None
    # The benchmark's own frame lists must not make the daemon's garbage collections slow: freeze
    # what exists now (imports, streams); the daemon's objects, created below, stay collectable.
    gc.collect()
    gc.freeze()
    probe = Probe(spec.get("mark_first"), spec.get("mark_last"))
    daemon = Daemon(cfg, bus_factory=factory, on_cycle=probe.on_cycle)
    probe.daemon = daemon
    th = _start_daemon(daemon, probe, spec.get("profile"), spec["mode"])
    if not daemon.edge.up.wait(60):
        print("FAILED bus did not open", flush=True)
        return 1
    sock = daemon.edge._sock
    if sock is not None and spec.get("rcvbuf_force"):
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, int(spec["rcvbuf_force"]))
    result: dict = {"mode": spec["mode"], "pid": os.getpid(),
                    "rcvbuf_bytes": sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) if sock is not None else None}
    print("READY", flush=True)
    if spec["mode"] == "capacity":
        result["timeout"] = not probe.done.wait(spec.get("timeout_s", 600))
        # the last cycle's trailing frames (after its ECU_Engine) are still in the queue: let them
        # through before stopping, so that "relevant frames processed" is complete
        _drain(daemon, spec.get("expect_relevant"), 5.0)
    elif virtual:  # live, everything in this process
        result.update(_live_virtual(spec, stream, probe, gate))
    else:
        _serve_commands(daemon, probe, spec)
    daemon.stop()
    th.join(30)
    c = daemon.codec
    result.update({
        "marks": probe.marks, "counters": daemon.counters(), "trend": probe.trend_figures(),
        **_e2e_figures(c), "compiled": getattr(c, "compiled", []),
        # frames of subscribed messages that reached the codec: decoded + refused as a whole
        "relevant_processed": _processed(daemon),
    })
    with open(spec["result"], "wb") as f:
        pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
    print("DONE", flush=True)
    return 0


def naive_worker(spec: dict) -> int:
    """The anchor: the loop a user would write with python-can and cantools alone, on the same bus and
    the same backlog as the daemon's capacity run. ``can.Bus`` with the daemon's filters, ``recv``,
    ``db.decode_message`` per frame into a dict of the latest values per message, and on each new
    ECU_Engine.CycleCounter ``db.encode_message`` of RC_Theta (a constant theta, its alive counter,
    CRC left 0: no E2E, no model) and ``send``. CPU of this thread between the same two cycle marks."""
    import can
    import cantools

    db = cantools.database.load_file(str(ROOT / "dbc" / "railcal.dbc"))
    filters = [{"can_id": a, "can_mask": 0x7FF, "extended": False} for a in (*RELEVANT_IDS, 0x0C3)]
    backlog = _load_frames(spec["backlog"])
    first, last = spec["mark_first"], spec["mark_last"]
    marks: dict[str, dict] = {}

    def mark(name: str, cycles: int) -> None:
        marks[name] = {"wall": time.perf_counter(), "cpu": time.thread_time(), "cycles": cycles}

    with can.Bus(interface="virtual", channel=spec["channel"], can_filters=filters) as bus:
        t0 = time.time()
        for t, a, e, d in backlog:
            bus.queue.put(can.Message(timestamp=t0 + t, arbitration_id=a, is_extended_id=e, data=d,
                                      channel=spec["channel"], check=False))
        gc.collect()
        gc.freeze()
        print("READY", flush=True)
        latest: dict[int, dict] = {}
        cycle, cycles, tx = None, 0, 0
        while "b" not in marks:
            msg = bus.recv(1.0)
            if msg is None:
                break
            values = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            latest[msg.arbitration_id] = values
            if msg.arbitration_id == ECU_ENGINE and values["CycleCounter"] != cycle:
                cycle = values["CycleCounter"]
                cycles += 1
                data = db.encode_message(RC_THETA, {"CRC": 0, "Counter": tx % 15, "Theta": 1.0, "Cell": 0,
                                                    "ThetaValid": 1, "CycleRef": cycle & 0xFF})
                bus.send(can.Message(arbitration_id=RC_THETA, is_extended_id=False, data=data))
                tx += 1
                if cycle == first:
                    mark("a", cycles)
                elif cycle == last:
                    mark("b", cycles)
    result = {"mode": "naive", "marks": marks, "cycles": cycles, "theta_frames": tx}
    with open(spec["result"], "wb") as f:
        pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
    print("DONE", flush=True)
    return 0


def _decoders(c) -> list:  # noqa: ANN001
    """Each subscribed message's decoder once (the public accessor; a baseline copy may predate it)."""
    return list(c.decoders()) if callable(getattr(c, "decoders", None)) else c._all()


def _e2e_figures(c) -> dict:  # noqa: ANN001
    """E2E totals over every check (railcal.codec.e2e counts; a pre-2026-12-16 baseline: its own sums)."""
    if hasattr(c, "e2e_counts_by_message"):
        per = c.e2e_counts_by_message()
        total = c.e2e_counts()
        return {"e2e_lost_total": total.lost, "e2e_sequence_errors": total.wrong_sequence,
                "per_message": {d.message.name: {"frames": d.frames, "lost": per[d.message.name].lost if d.message.name in per else None,
                                                 "sequence_errors": per[d.message.name].wrong_sequence if d.message.name in per else None}
                                for d in _decoders(c)}}
    return {"e2e_lost_total": sum(d.lost_total for d in c._all()),
            "e2e_sequence_errors": sum(d.sequence_errors for d in c._all()),
            "per_message": {d.message.name: {"frames": d.frames, "lost": d.lost_total, "sequence_errors": d.sequence_errors}
                            for d in c._all()}}


def _processed(daemon) -> int:  # noqa: ANN001
    """Frames of subscribed messages the codec has seen (decoded, or refused as a whole)."""
    c = daemon.codec
    return sum(d.frames + c.rejections.by_input.get(d.message.name, 0) for d in _decoders(c))


def _drain(daemon, want: int | None, limit_s: float) -> None:  # noqa: ANN001
    """Wait until ``want`` relevant frames went through (or nothing moved for 1 s, or ``limit_s``)."""
    end = time.monotonic() + limit_s
    last, still = -1, time.monotonic()
    while time.monotonic() < end:
        n = _processed(daemon)
        if want is not None and n >= want:
            break
        if n != last:
            last, still = n, time.monotonic()
        elif time.monotonic() - still > 1.0:
            break
        time.sleep(0.02)
    time.sleep(0.05)  # the cycle of the last frame


def _live_messages(spec: dict) -> list:
    """The live stream as (time s, can.Message), built before the run (the sender only stamps and puts)."""
    import can

    return [(t, can.Message(arbitration_id=a, is_extended_id=e, data=d, channel=spec["channel"], check=False))
            for t, a, e, d in _load_frames(spec["stream"])]


def _live_virtual(spec: dict, msgs: list, probe: Probe, gate: threading.Event | None) -> dict:
    """Paced sender (1 ms gaps, like canplayer) and a spy bus, in this process with the daemon.

    The sender does what ``VirtualBus.send`` does (stamp the frame with ``time.time()``, put it into
    the other buses' receive queues) without its per-receiver deepcopy, and only into the daemon's
    queue: the spy bus sees the daemon's frames (stamped by ``VirtualBus.send``), the sender keeps the
    stamps of the ECU_Engine frames it puts. Both are the virtual bus's "on the bus" times.
    With ``spec["stall"]`` ({"at_s", "for_s"}) the daemon's receive ``gate`` is closed for ``for_s``
    from ``at_s`` on while the sender goes on; the wall times of both edges are returned."""
    import can
    from can.interfaces import virtual

    seen: list[tuple[float, int, bytes]] = []
    stall = spec.get("stall")
    edges: dict[str, float] = {}
    with can.Bus(interface="virtual", channel=spec["channel"]) as spy:
        queues = [q for q in virtual.channels[spec["channel"]] if q is not spy.queue]
        if len(queues) != 1:
            raise RuntimeError(f"expected the daemon's bus alone on {spec['channel']}, found {len(queues)}")
        put, spy_get = queues[0].put, spy.queue.get_nowait
        wall, empty = time.time, __import__("queue").Empty

        def drain() -> None:
            while True:
                try:
                    m = spy_get()
                except empty:
                    return
                if m.arbitration_id == RC_THETA and not m.is_extended_id:
                    seen.append((m.timestamp, RC_THETA, bytes(m.data)))

        def stall_edges(now: float) -> None:
            if "stop" not in edges and now >= stall["at_s"]:
                gate.clear()  # type: ignore[union-attr]
                edges["stop"] = wall()
            elif "stop" in edges and "release" not in edges and now >= stall["at_s"] + stall["for_s"]:
                gate.set()  # type: ignore[union-attr]
                edges["release"] = wall()

        probe.mark("a")
        t0 = time.perf_counter()
        i, n = 0, len(msgs)
        while i < n:
            now = time.perf_counter() - t0
            if stall:
                stall_edges(now)
            while i < n and msgs[i][0] <= now:
                m = msgs[i][1]
                m.timestamp = ts = wall()
                put(m)
                if m.arbitration_id == ECU_ENGINE and not m.is_extended_id:
                    seen.append((ts, ECU_ENGINE, bytes(m.data)))
                i += 1
            drain()
            time.sleep(0.001)
        played = time.perf_counter() - t0
        if gate is not None:
            gate.set()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            drain()
            time.sleep(0.005)
        probe.mark("b")
    seen.sort(key=lambda x: x[0])
    return {"played_s": played, "spy": seen, "stall_edges": edges}


# ------------------------------------------------------------------------------------------------
# orchestration
# ------------------------------------------------------------------------------------------------
class Env:
    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        self.interface = a.interface
        self.channel = a.channel or ("vcan0" if a.interface == "socketcan" else f"railcal-bench-{uuid.uuid4().hex[:8]}")
        base = None  # a RAM file system: state saves and logs must not measure a disk
        for cand in (os.environ.get("TMPDIR"), "/dev/shm"):
            if cand and Path(cand).is_dir() and os.access(cand, os.W_OK):
                base = Path(cand)
                break
        self.tmp = Path(tempfile.mkdtemp(prefix="railcal-bench-", dir=base))
        self.cache = Path(a.cache) if a.cache else ROOT / "out" / "bench" / "cache"
        try:
            self.cache.mkdir(parents=True, exist_ok=True)
            (self.cache / ".w").write_text("")
        except OSError:
            self.cache = self.tmp / "cache"
        self.socketcan = a.interface == "socketcan"
        self.subscribed = subscribed_ids(bench_config(a.interface, self.channel, self.tmp / "state-ids"))
        self.worker_logs: dict[str, Path] = {}

    def start_worker(self, name: str, spec: dict) -> tuple[subprocess.Popen, Path]:
        spec = dict(spec, interface=self.interface, channel=self.channel, pin=self.a.pin, profile=self.a.profile,
                    state_dir=str(self.tmp / f"state-{name}"), result=str(self.tmp / f"result-{name}.pkl"))
        sp = self.tmp / f"spec-{name}.json"
        sp.write_text(json.dumps(spec))
        err = open(self.tmp / f"worker-{name}.log", "w")  # noqa: SIM115 - kept for the child
        p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", str(sp)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1)
        line = p.stdout.readline().strip()  # type: ignore[union-attr]
        self.worker_logs[name] = Path(err.name)
        if line != "READY":
            p.kill()
            raise RuntimeError(f"worker {name} did not start ({line!r}); see {err.name}: "
                               f"{Path(err.name).read_text()[-2000:]}")
        return p, Path(spec["result"])

    def finish_worker(self, p: subprocess.Popen, result: Path, timeout: float = 600) -> dict:
        deadline = time.monotonic() + timeout
        for line in p.stdout:  # type: ignore[union-attr]
            if line.strip() == "DONE" or time.monotonic() > deadline:
                break
        rc, cpu = wait4(p, 30)
        if not result.exists():
            logs = "\n".join(f"--- {k}: {v.read_text()[-3000:]}" for k, v in self.worker_logs.items()
                             if v.exists() and v.name == f"worker-{result.stem[len('result-'):]}.log")
            raise RuntimeError(f"worker exited with {rc} without a result\n{logs}")
        with open(result, "rb") as f:
            r = pickle.load(f)
        r["rusage_cpu"] = cpu
        return r


def window(r: dict) -> dict:
    a, b = r["marks"]["a"], r["marks"]["b"]
    rx = b["rx"] - a["rx"]
    unknown = b["unknown"] - a["unknown"]
    rel = rx - unknown
    wall = b["wall"] - a["wall"]
    thr = (b["loop_cpu"] - a["loop_cpu"]) + (b["rx_cpu"] - a["rx_cpu"])
    return {"relevant": rel, "received": rx, "wall_s": wall, "threads_cpu_s": thr,
            "loop_cpu_s": b["loop_cpu"] - a["loop_cpu"], "rx_cpu_s": b["rx_cpu"] - a["rx_cpu"],
            "process_cpu_s": b["process_cpu"] - a["process_cpu"],
            "proc_stat_cpu_s": b["proc_stat_cpu"] - a["proc_stat_cpu"], "cycles": b["cycles"] - a["cycles"]}


def run_capacity(env: Env, name: str, stream: Stream, last_counter: int, kernel_filters: bool,
                 flood: bool, ratio: int) -> dict:
    """Drain one backlog; returns the figures of the window between two cycle marks."""
    relevant_in = stream.relevant
    spec = {"mode": "capacity", "kernel_filters": kernel_filters, "mark_first": 20, "mark_last": last_counter,
            "expect_relevant": relevant_in}
    cangen = None
    if env.socketcan:
        spec["rcvbuf_force"] = max(8 << 20, stream.n * 1024 * 2)
        p, res = env.start_worker(name, spec)
        os.kill(p.pid, signal.SIGSTOP)
        t0 = time.perf_counter()
        subprocess.run([tool("canplayer"), "-t", "-I", str(stream.log)], check=True)
        fill_s = time.perf_counter() - t0
        if flood:
            cangen = subprocess.Popen([tool("cangen"), env.channel, "-g", "0", "-e", "-I", "r", "-L", "8", "-D", "r", "-i"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(0.5)
        os.kill(p.pid, signal.SIGCONT)
    else:
        bl = env.tmp / f"backlog-{name}.pkl"
        with open(bl, "wb") as f:
            pickle.dump(stream.frames, f, protocol=pickle.HIGHEST_PROTOCOL)
        spec["backlog"] = str(bl)
        fill_s = None
        p, res = env.start_worker(name, spec)
    try:
        r = env.finish_worker(p, res)
    finally:
        if cangen is not None:
            cangen_cpu = proc_cpu(cangen.pid)
            cangen.send_signal(signal.SIGINT)
            wait4(cangen, 10)
    if r.get("timeout") or "b" not in r["marks"]:
        raise RuntimeError(f"capacity {name}: the daemon did not reach cycle {last_counter} ({r.get('counters')})")
    w = window(r)
    # frames the loop handled between the marks: every cycle of the backlog has 6 relevant frames (and
    # flood_ratio unrelated ones after each, which reach the loop unless filtered before it)
    per_cycle = len(RELEVANT_IDS)
    w["relevant"] = w["cycles"] * per_cycle
    w["received"] = w["relevant"] * (1 + ratio if flood and not kernel_filters else 1)
    c = r["counters"]
    out = {
        "name": name, "kernel_filters": kernel_filters, "flood": flood, "backlog_frames": stream.n,
        "backlog_relevant": relevant_in, "fill_s": fill_s, **w,
        "relevant_per_s": w["relevant"] / w["wall_s"],
        "received_per_s": w["received"] / w["wall_s"],
        "cpu_us_per_relevant": w["threads_cpu_s"] / w["relevant"] * 1e6,
        "cpu_ms_per_1000_relevant": w["threads_cpu_s"] / w["relevant"] * 1e6,  # = us per frame
        "cpu_us_per_received": w["threads_cpu_s"] / w["received"] * 1e6,
        "relevant_per_core_s": w["relevant"] / w["threads_cpu_s"],
        "process_cpu_us_per_relevant": w["proc_stat_cpu_s"] / w["relevant"] * 1e6,
        "kernel_drops": c["kernel_drops"], "frames_rx": c["frames_rx"], "frames_unknown": c["frames_unknown"],
        "relevant_rx_total": r["relevant_processed"], "rejected": c["frames_rejected"],
        "e2e_lost": r["e2e_lost_total"], "e2e_sequence_errors": r["e2e_sequence_errors"],
        "rcvbuf_bytes": r["rcvbuf_bytes"], "compiled": r["compiled"],
    }
    if cangen is not None:
        out["cangen_cpu_s"] = cangen_cpu
    return out


def run_candump_capacity(env: Env, stream: Stream, filters: list[str]) -> dict:
    """candump draining the same backlog (SIGSTOP while canplayer fills its socket, -n N to stop)."""
    log = stream.log
    n = stream.relevant
    out_path = env.tmp / "candump-capacity.log"
    with open(out_path, "wb") as out:
        p = subprocess.Popen([tool("candump"), "-L", "-n", str(n), "-r", str(max(8 << 20, n * 2048)),
                              ",".join([env.channel] + filters)], stdout=out, stderr=subprocess.PIPE)
        if not wait_blocked(p.pid):
            p.kill()
            raise RuntimeError("candump did not start")
        os.kill(p.pid, signal.SIGSTOP)
        subprocess.run([tool("canplayer"), "-t", "-I", str(log)], check=True)
        cpu0 = proc_cpu(p.pid)
        t0 = time.perf_counter()
        os.kill(p.pid, signal.SIGCONT)
        rc, cpu = wait4(p, 120)
        wall = time.perf_counter() - t0
    lines = sum(1 for _ in open(out_path))
    return {"frames": n, "received": lines, "exit": rc, "wall_s": wall, "cpu_s": cpu - cpu0,
            "frames_per_s": lines / wall if wall > 0 else float("nan"),
            "cpu_us_per_frame": (cpu - cpu0) / max(lines, 1) * 1e6,
            "frames_per_core_s": lines / (cpu - cpu0) if cpu > cpu0 else float("inf")}


def latency(seen: list[tuple[float, int, bytes]]) -> dict:
    """ECU_Engine with a new CycleCounter -> first RC_Theta with that CycleRef."""
    pending: dict[int, float] = {}
    lat: list[float] = []
    last_counter = None
    closes = 0
    for t, a, d in seen:
        if a == ECU_ENGINE and len(d) >= 6:
            c = d[4] | d[5] << 8
            if c != last_counter:
                if last_counter is not None:  # the first frame closes nothing
                    pending[c & 0xFF] = t
                    closes += 1
                last_counter = c
        elif a == RC_THETA and len(d) >= 7:
            t_eng = pending.pop(d[6], None)
            if t_eng is not None:
                lat.append(t - t_eng)
    ms = [x * 1e3 for x in lat]
    k = max(1, len(ms) // 10)
    trend = [round(pct(ms[i:i + k], 50), 3) for i in range(0, len(ms), k)]
    return {"p50_ms_by_tenth": trend, "cycles": closes, "answered": len(lat), "unanswered": closes - len(lat),
            "p50_ms": pct(ms, 50), "p90_ms": pct(ms, 90), "p99_ms": pct(ms, 99), "p999_ms": pct(ms, 99.9),
            "max_ms": max(ms) if ms else float("nan"), "mean_ms": statistics.fmean(ms) if ms else float("nan"),
            "over_1ms": sum(x > 1.0 for x in ms), "over_10ms": sum(x > 10.0 for x in ms),
            # share of the closed cycles (unanswered ones count as late) answered inside each latch window
            **{f"within_{w:g}ms": sum(x <= w for x in ms) / closes if closes else float("nan")
               for w in LATCH_WINDOWS_MS}}


def parse_candump(path: Path, ids: tuple[int, ...]) -> list[tuple[float, int, bytes]]:
    out = []
    with open(path) as f:
        for line in f:
            parts = line.split()
            if len(parts) != 3:
                continue
            cid, _, data = parts[2].partition("#")
            if len(cid) != 3:
                continue
            a = int(cid, 16)
            if a in ids:
                out.append((float(parts[0][1:-1]), a, bytes.fromhex(data)))
    return out


class LiveRun:
    """What a live run leaves: the worker's result, the spy's (time, id, data) of ECU_Engine and
    RC_Theta, the play time, the candump peer's figures (socketcan) and the stall's wall-time edges."""

    def __init__(self, r: dict, seen: list, played: float, peer: dict, edges: dict) -> None:
        self.r, self.seen, self.played, self.peer, self.edges = r, seen, played, peer, edges


def _live_spec(env: Env, stream: Stream, stall: dict | None) -> dict:
    return {"mode": "live", "kernel_filters": True, "expect_relevant": stream.count(env.subscribed), "stall": stall}


def _play_virtual(env: Env, name: str, stream: Stream, duration: float, stall: dict | None) -> LiveRun:
    sp = env.tmp / f"{name}.pkl"
    with open(sp, "wb") as f:
        pickle.dump(stream.frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    p, res = env.start_worker(name, dict(_live_spec(env, stream, stall), stream=str(sp)))
    r = env.finish_worker(p, res, timeout=duration * 3 + 120)
    return LiveRun(r, r["spy"], r["played_s"], {}, r.get("stall_edges") or {})


def _command(p: subprocess.Popen, cmd: str, answer: str) -> None:
    p.stdin.write(cmd + "\n")  # type: ignore[union-attr]
    p.stdin.flush()  # type: ignore[union-attr]
    got = p.stdout.readline().strip()  # type: ignore[union-attr]
    if got != answer:
        raise RuntimeError(f"worker answered {got!r} to {cmd!r}")


def _stop_for(pid: int, at_s: float, for_s: float, edges: dict) -> threading.Thread:
    """SIGSTOP ``pid`` ``at_s`` from now, SIGCONT ``for_s`` later; the wall times in ``edges``."""
    def run() -> None:
        time.sleep(at_s)
        os.kill(pid, signal.SIGSTOP)
        edges["stop"] = time.time()
        time.sleep(for_s)
        os.kill(pid, signal.SIGCONT)
        edges["release"] = time.time()
    th = threading.Thread(target=run, name="stall", daemon=True)
    th.start()
    return th


def _play_socketcan(env: Env, name: str, stream: Stream, filters: list[str] | None, stall: dict | None) -> LiveRun:
    """canplayer plays the log; candump spies ECU_Engine and RC_Theta (kernel timestamps) and, with
    ``filters``, runs as the peer with the daemon's filters; the daemon is SIGSTOPped for the stall."""
    p, res = env.start_worker(name, _live_spec(env, stream, stall))
    spy_log, peer_log = env.tmp / f"{name}-spy.log", env.tmp / f"{name}-peer.log"
    spy_out, peer_out = open(spy_log, "wb"), open(peer_log, "wb")  # noqa: SIM115 - closed below
    spy = subprocess.Popen([tool("candump"), "-L", f"{env.channel},{ECU_ENGINE:03X}:C00007FF,{RC_THETA:03X}:C00007FF"],
                           stdout=spy_out, stderr=subprocess.DEVNULL)
    dumps = [spy]
    if filters is not None:
        dumps.append(subprocess.Popen([tool("candump"), "-L", ",".join([env.channel] + filters)],
                                      stdout=peer_out, stderr=subprocess.DEVNULL))
    if not all(wait_blocked(q.pid) for q in dumps):
        raise RuntimeError("candump did not start")
    _command(p, "start", "STARTED")
    cpu0 = [proc_cpu(q.pid) for q in (p, *dumps[1:])]
    edges: dict[str, float] = {}
    staller = _stop_for(p.pid, stall["at_s"], stall["for_s"], edges) if stall else None
    t0 = time.perf_counter()
    pl = subprocess.run([tool("canplayer"), "-I", str(stream.log)])
    played = time.perf_counter() - t0
    if staller is not None:
        staller.join()
    _command(p, "drain", "DRAINED")
    drained = time.perf_counter() - t0 - played
    cpu1 = [proc_cpu(q.pid) for q in (p, *dumps[1:])]
    p.stdin.write("stop\n")  # type: ignore[union-attr]
    p.stdin.flush()  # type: ignore[union-attr]
    r = env.finish_worker(p, res)
    for q in dumps:
        q.send_signal(signal.SIGINT)
        wait4(q, 10)
    spy_out.close()
    peer_out.close()
    peer: dict = {}
    if filters is not None:
        peer_frames = sum(1 for _ in open(peer_log))
        peer = {"frames": peer_frames, "cpu_s": cpu1[1] - cpu0[1],
                "cpu_us_per_frame": (cpu1[1] - cpu0[1]) / max(peer_frames, 1) * 1e6,
                "railcal_proc_cpu_s": cpu1[0] - cpu0[0], "canplayer_exit": pl.returncode, "drain_s": drained}
    return LiveRun(r, parse_candump(spy_log, (ECU_ENGINE, RC_THETA)), played, peer, edges)


def _delivery(env: Env, run: LiveRun, stream: Stream) -> dict:
    """Frames of the subscribed messages sent / received / lost, and the daemon's own loss counters."""
    c = run.r["counters"]
    rx, sent = run.r["relevant_processed"], stream.count(env.subscribed)
    return {"relevant_sent": sent, "relevant_received": rx, "relevant_lost": sent - rx,
            "kernel_drops": c["kernel_drops"], "e2e_lost": run.r["e2e_lost_total"],
            "e2e_sequence_errors": run.r["e2e_sequence_errors"], "missed_cycles": c["missed_cycles"]}


def run_live(env: Env, stream: Stream, duration: float, filters: list[str]) -> dict:
    """The full-rate run: loss, latency and (socketcan) the candump peer's CPU."""
    if env.socketcan:
        run = _play_socketcan(env, "live", stream, filters, None)
    else:
        run = _play_virtual(env, "live", stream, duration, None)
    r, seen, peer = run.r, run.seen, run.peer
    w = window(r)
    c = r["counters"]
    out = {
        "duration_s": duration, "played_s": run.played, "frames_sent": stream.n, "rate_fps": stream.n / duration,
        **_delivery(env, run, stream),
        "engine_frames_sent": stream.engine, "engine_frames_seen_by_spy": sum(1 for x in seen if x[1] == ECU_ENGINE),
        "cycles": c["cycles"], "rejected": c["frames_rejected"],
        "rejected_by_reason": c["rejected_by_reason"], "theta_frames": c["frames_tx"],
        "rcvbuf_bytes": r["rcvbuf_bytes"], "latency": latency(seen),
        "cpu_us_per_relevant": w["threads_cpu_s"] / max(w["relevant"], 1) * 1e6,
        "process_cpu_us_per_relevant": w["proc_stat_cpu_s"] / max(w["relevant"], 1) * 1e6,
        "threads_cpu_s": w["threads_cpu_s"], "loop_cpu_s": w["loop_cpu_s"], "rx_cpu_s": w["rx_cpu_s"],
        "window_relevant": w["relevant"], "window_s": w["wall_s"],
        "cpu_load_pct": w["threads_cpu_s"] / w["wall_s"] * 100, "cpu_trend": r.get("trend"),
    }
    if peer:
        peer["railcal_cpu_us_per_relevant"] = peer["railcal_proc_cpu_s"] / max(w["relevant"], 1) * 1e6
        peer["cpu_ratio"] = peer["railcal_cpu_us_per_relevant"] / peer["cpu_us_per_frame"]
        out["peer"] = peer
    return out


def catch_up(seen: list[tuple[float, int, bytes]], stop: float, release: float) -> dict:
    """After a stall from ``stop`` to ``release`` (wall s): the time until the first RC_Theta whose
    CycleRef is the cycle the ECU closed last (the low byte of the newest CycleCounter on the bus at
    that instant), and the latency of the cycles closed from then on."""
    current, last_counter, caught = None, None, None
    closed_in_stall = answered_late = 0
    after: list[tuple[float, int, bytes]] = []
    for t, a, d in seen:
        if a == ECU_ENGINE and len(d) >= 6:
            cnt = d[4] | d[5] << 8
            if cnt != last_counter:
                if last_counter is not None:
                    current = cnt & 0xFF
                    closed_in_stall += stop <= t < release
                last_counter = cnt
        elif a == RC_THETA and len(d) >= 7 and t > release and caught is None:
            if d[6] == current:
                caught = t
            else:
                answered_late += 1
        if caught is not None and t > caught:
            after.append((t, a, d))
    return {"stall_s": release - stop, "catch_up_s": caught - release if caught is not None else float("nan"),
            "cycles_closed_in_stall": closed_in_stall, "stale_answers_after_release": answered_late,
            "latency_after": latency(after)}


def run_stall(env: Env, stream: Stream, duration: float, stall: dict) -> dict:
    """The full-rate stream with the daemon stopped for ``stall["for_s"]`` from ``stall["at_s"]`` on
    (socketcan: SIGSTOP/SIGCONT of its process, frames wait in its socket; virtual: its bus ``recv``
    held, frames wait in the bus queue): catch-up time and frames lost."""
    if env.socketcan:
        run = _play_socketcan(env, "stall", stream, None, stall)
    else:
        run = _play_virtual(env, "stall", stream, duration, stall)
    if "release" not in run.edges:
        raise RuntimeError(f"stall: the daemon was not released ({run.edges})")
    return {"duration_s": duration, "played_s": run.played, "frames_sent": stream.n,
            "rcvbuf_bytes": run.r["rcvbuf_bytes"], "after_release_s": duration - stall["at_s"] - stall["for_s"],
            "method": "SIGSTOP/SIGCONT of the daemon process" if env.socketcan else "bus recv held (virtual)",
            **_delivery(env, run, stream), **catch_up(run.seen, run.edges["stop"], run.edges["release"])}


def run_anchor(env: Env, name: str, stream: Stream, last_counter: int) -> dict:
    """The naive python-can + cantools loop (``naive_worker``) on one capacity backlog."""
    bl = env.tmp / f"backlog-anchor-{name}.pkl"
    with open(bl, "wb") as f:
        pickle.dump(stream.frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    p, res = env.start_worker(f"anchor-{name}", {"mode": "naive", "backlog": str(bl), "mark_first": 20,
                                                 "mark_last": last_counter})
    r = env.finish_worker(p, res)
    if "b" not in r["marks"] or "a" not in r["marks"]:
        raise RuntimeError(f"anchor {name}: the loop did not reach cycle {last_counter} ({r['cycles']} cycles)")
    a, b = r["marks"]["a"], r["marks"]["b"]
    cycles = b["cycles"] - a["cycles"]
    cpu = b["cpu"] - a["cpu"]
    relevant = cycles * len(RELEVANT_IDS)
    return {"name": name, "cycles": cycles, "cpu_s": cpu, "wall_s": b["wall"] - a["wall"],
            "cpu_us_per_relevant": cpu / relevant * 1e6, "cpu_us_per_cycle": cpu / cycles * 1e6,
            "relevant_per_core_s": relevant / cpu if cpu > 0 else float("inf")}


def run_compute(cycles: list[list[tuple[int, bytes]]], state_dir: Path) -> dict:
    """Learner.cycle + the theta route's encode per engine cycle, on the samples of the stream."""
    import can

    from railcal.codec.inputs import InputCodec
    from railcal.daemon.assembler import CycleAssembler
    from railcal.daemon.learner import Learner

    cfg = bench_config("virtual", "compute", state_dir)
    codec = InputCodec(cfg)
    asm = CycleAssembler({n: c.timeout_s for n, c in codec.channels.items()}, codec.fixed, cfg.cycle.source)
    samples = []
    for k, frames in enumerate(cycles):
        for i, (a, d) in enumerate(frames):
            m = can.Message(timestamp=k * 0.01 + i * 0.001, arbitration_id=a, is_extended_id=False, data=d, check=False)
            for ch, v in codec.decode(m):
                s = asm.update(ch.name, v, m.timestamp)
                if s is not None:
                    samples.append(s)
    lc = cfg.learning
    best: dict | None = None
    pc = time.perf_counter
    for _ in range(3):
        learner = Learner(cfg, {})
        try:
            from railcal.codec.routes import build_route
            encode = build_route(cfg.output, codec.dbcs, (lc.theta_min, lc.theta_max)).encode
        except ImportError:  # a baseline copy from before the output routes
            from railcal.codec.outputs import OutputCodec
            encode = OutputCodec(cfg.output, codec.dbcs, (lc.theta_min, lc.theta_max)).theta_frame
        tl, te = [], []
        learning = 0
        for s in samples:
            t0 = pc()
            res = learner.cycle(s, True)
            t1 = pc()
            encode(learner.theta, learner.cell, True, s.counter)
            t2 = pc()
            tl.append(t1 - t0)
            te.append(t2 - t1)
            learning += res.learning
        tot = [a + b for a, b in zip(tl, te)]
        r = {"cycles": len(samples), "learning_cycles": learning,
             "learner_us_p50": pct(tl, 50) * 1e6, "learner_us_p99": pct(tl, 99) * 1e6,
             "encode_us_p50": pct(te, 50) * 1e6, "encode_us_p99": pct(te, 99) * 1e6,
             "total_us_p50": pct(tot, 50) * 1e6, "total_us_p99": pct(tot, 99) * 1e6,
             "total_us_mean": statistics.fmean(tot) * 1e6}
        if best is None or r["total_us_p50"] < best["total_us_p50"]:
            best = r
    return best  # type: ignore[return-value]


def run_verify(cycles: list[list[tuple[int, bytes]]], state_dir: Path, seed: int) -> dict:
    """Generated decoders vs the reference path on every frame: the ECU stream with faults
    (corrupted bits, short frames, dropped / repeated frames, random payloads on subscribed IDs)."""
    import inspect

    import can

    from railcal.codec.inputs import InputCodec

    if "fast" not in inspect.signature(InputCodec.__init__).parameters:
        return {"skipped": "this InputCodec has no generated decoders"}
    cfg = bench_config("virtual", "verify", state_dir)
    fast, ref = InputCodec(cfg), InputCodec(cfg, fast=False)
    rng = random.Random(seed)
    frames: list[tuple[int, bool, bytes]] = []
    subscribed = list(RELEVANT_IDS) + [0x0C3]
    faults = 0
    for cyc in cycles:
        for a, d in cyc:
            r = rng.random()
            b = bytearray(d)
            if r < 0.02:
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            elif r < 0.03:
                b = b[:rng.randrange(len(b))]
            elif r < 0.04:
                faults += 1
                continue  # lost frame
            elif r < 0.05:
                frames.append((a, False, bytes(b)))  # repeated
            elif r < 0.06:
                frames.append((rng.choice(subscribed), rng.random() < 0.2, rng.randbytes(8)))
            faults += r < 0.06
            frames.append((a, False, bytes(b)))
    msgs = {d.message.frame_id: d for d in _decoders(fast)}

    def state(c) -> list:  # noqa: ANN001
        out = []
        for d in _decoders(c):
            e, s = d.e2e, d.e2e_sm
            out.append((d.frames, getattr(e, "counts", None),
                        e and (e.last_counter, e._allowed_delta, e.lost_frames, e.last_status),
                        s and (s._state, tuple(s._window)),
                        [(ch.last_value, ch.last_time, ch.rate_strikes) for ch in d.channels]))
        return out

    mismatches, signal_checks, signal_mismatches, first = 0, 0, 0, None
    for i, (a, e, d) in enumerate(frames):
        t = 1000.0 + i * 0.0003
        ra = [(ch.name, v, type(v)) for ch, v in fast.decode(can.Message(timestamp=t, arbitration_id=a, is_extended_id=e,
                                                                        data=d, check=False))]
        rb = [(ch.name, v, type(v)) for ch, v in ref.decode(can.Message(timestamp=t, arbitration_id=a, is_extended_id=e,
                                                                       data=d, check=False))]
        if ra != rb or fast.rejections != ref.rejections or fast.unknown_frames != ref.unknown_frames \
                or state(fast) != state(ref):
            mismatches += 1
            first = first or {"frame": i, "id": a, "data": d.hex(), "fast": str(ra), "reference": str(rb)}
        dec = msgs.get(a)
        fn = getattr(dec, "fast", None) if dec is not None and not e else None
        if fn is not None and len(d) == dec.message.length:  # signal extraction vs cantools, every frame
            want = dec.message.decode(d, decode_choices=False)
            got = fn.extract(d)
            names = list(dict.fromkeys(ch.signal for ch in dec.channels))
            signal_checks += len(names)
            signal_mismatches += sum(float(want[n]) != float(g) for n, g in zip(names, got))
    return {"frames": len(frames), "faults": faults, "mismatches": mismatches, "signal_checks": signal_checks,
            "signal_mismatches": signal_mismatches, "compiled": fast.compiled,
            "rejected_by_reason": dict(ref.rejections.by_reason), "first_mismatch": first}


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------
def fmt(x: object, spec: str = ".1f") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and x != x:
        return "nan"
    return format(x, spec) if isinstance(x, (int, float)) else str(x)


def _cycle_cpu_us(cap_row: dict) -> float:
    """Daemon CPU per engine cycle in a capacity run: relevant frames per cycle x CPU per relevant frame."""
    return len(RELEVANT_IDS) * cap_row["cpu_us_per_relevant"]


def _report_anchor(anchor: list | None, cap: list) -> list[str]:
    if not anchor:
        return []
    rows = {r["name"]: r for r in cap}
    L = ["   anchor: a naive python-can + cantools loop on the same bus and backlog (recv, db.decode_message per "
         "frame, dict of the latest values, db.encode_message + send per cycle; no E2E, no model)",
         f"   {'condition':28s} {'railcal us/frame':>16s} {'naive us/frame':>14s} {'ratio':>6s} "
         f"{'railcal us/cycle':>16s} {'naive us/cycle':>14s}"]
    for a in anchor:
        r = rows.get(a["name"])
        if r is None:
            continue
        label = "quiet bus" if not r["flood"] else "flood, kernel_filters=true"
        L.append(f"   {label:28s} {r['cpu_us_per_relevant']:16.1f} {a['cpu_us_per_relevant']:14.1f} "
                 f"{r['cpu_us_per_relevant'] / a['cpu_us_per_relevant']:6.2f} {_cycle_cpu_us(r):16.1f} "
                 f"{a['cpu_us_per_cycle']:14.1f}")
    return L


def _report_cycle_cpu_share(co: dict, cap: list | None) -> list[str]:
    """theta_frame p50 beside the whole per-cycle daemon CPU of the quiet capacity run."""
    if not cap:
        return ["   (theta_frame share of the per-cycle daemon CPU: needs the capacity section)"]
    q = cap[0]
    per_cycle = _cycle_cpu_us(q)
    return [f"   theta_frame p50 {co['encode_us_p50']:.1f} us of the daemon's CPU per cycle {per_cycle:.1f} us "
            f"({len(RELEVANT_IDS)} relevant frames x {q['cpu_us_per_relevant']:.1f} us, {q['name']} capacity run): "
            f"share {co['encode_us_p50'] / per_cycle:.3f}"]


def _report_stall(st: dict | None) -> list[str]:
    if not st:
        return []
    lost = st["relevant_lost"] + st["kernel_drops"] + st["e2e_lost"] + st["e2e_sequence_errors"]
    ok = st["catch_up_s"] <= TARGETS["catch_up_s"] and lost == 0
    la = st["latency_after"]
    caught = (f"{st['catch_up_s'] * 1e3:.1f} ms" if st["catch_up_s"] == st["catch_up_s"]
              else f"not reached in the {st['after_release_s']:g} s after release")
    return ["", f"7. stall: {st['method']} for {st['stall_s']:.3f} s under the full flood "
                f"({st['frames_sent']} frames in {st['duration_s']:g} s, {st['cycles_closed_in_stall']} cycles closed "
                f"meanwhile, SO_RCVBUF {fmt(st['rcvbuf_bytes'], 'd')} B)",
            f"   catch-up (release -> first RC_Theta for the current cycle) {caught}, "
            f"{st['stale_answers_after_release']} answers for older cycles before it; relevant lost "
            f"{st['relevant_lost']}, kernel drops {st['kernel_drops']}, E2E gaps {st['e2e_lost']}, E2E sequence "
            f"errors {st['e2e_sequence_errors']} -> {'PASS' if ok else 'FAIL'} (target catch-up <= "
            f"{TARGETS['catch_up_s']:g} s, 0 lost)",
            f"   afterwards: {la['answered']} of {la['cycles']} cycles answered, p50 {la['p50_ms']:.3f} ms, "
            f"p99 {la['p99_ms']:.3f} ms, max {la['max_ms']:.3f} ms"]


def _railcal_origin() -> str:
    """Where the measured railcal package comes from (this tree, or a baseline copy on PYTHONPATH)."""
    import railcal
    return str(Path(railcal.__file__).resolve().parent)


def report(res: dict) -> str:
    L = []
    m = res["meta"]
    L.append(f"railcal bus benchmark  {m['date']}  {m['interface']}:{m['channel']}  python {m['python']}  "
             f"kernel {m['kernel']}  cpus {m['cpus']}  load {m['loadavg']}{'  (quick)' if m['quick'] else ''}")
    cap = res.get("capacity")
    if cap:
        L.append("")
        L.append(f"1. receive path: backlog drain, 6 relevant frames per engine cycle; flood = "
                 f"{m['flood_ratio']} unrelated frames per relevant one{' + cangen -g 0' if m['interface'] == 'socketcan' else ''}")
        L.append(f"   {'condition':28s} {'relevant/s':>10s} {'per core/s':>10s} {'CPU ms/1000':>11s} "
                 f"{'rx/s':>8s} {'ms/1000 rx':>10s} {'lost':>5s} {'drops':>6s}")
        for r in cap:
            label = "quiet bus" if not r["flood"] else f"flood, kernel_filters={str(r['kernel_filters']).lower()}"
            lost = r["backlog_relevant"] - r["relevant_rx_total"]
            L.append(f"   {label:28s} {r['relevant_per_s']:10.0f} {r['relevant_per_core_s']:10.0f} "
                     f"{r['cpu_ms_per_1000_relevant']:11.1f} "
                     f"{r['received_per_s']:8.0f} {r['cpu_us_per_received']:10.1f} {lost:5d} {r['kernel_drops']:6d}")
        cd = res.get("candump_capacity")
        if cd:
            L.append(f"   {'candump (same quiet backlog)':28s} {cd['frames_per_s']:10.0f} {cd['frames_per_core_s']:10.0f} "
                     f"{cd['cpu_us_per_frame']:11.1f}")
        L.extend(_report_anchor(res.get("anchor"), cap))
    lv = res.get("loss")
    if lv:
        L.append("")
        L.append(f"2. loss: {lv['frames_sent']} frames in {lv['duration_s']:.0f} s = {lv['rate_fps']:.0f} frames/s "
                 f"(relevant {lv['relevant_sent'] / lv['duration_s']:.0f}/s, {m['cycles_per_s']:.0f} cycles/s), "
                 f"played in {lv['played_s']:.1f} s, SO_RCVBUF {fmt(lv['rcvbuf_bytes'], 'd')} B")
        L.append(f"   relevant sent {lv['relevant_sent']}  received {lv['relevant_received']}  "
                 f"lost {lv['relevant_lost']}  E2E gaps {lv['e2e_lost']}  E2E sequence errors {lv['e2e_sequence_errors']}  "
                 f"kernel drops {lv['kernel_drops']}  missed cycles {lv['missed_cycles']}  -> "
                 f"{'PASS' if lv['relevant_lost'] == 0 and lv['e2e_lost'] == 0 and lv['kernel_drops'] == 0 and lv['e2e_sequence_errors'] == 0 else 'FAIL'} (target 0)")
        L.append(f"   daemon CPU {lv['cpu_us_per_relevant']:.1f} us per relevant frame "
                 f"({lv['cpu_load_pct']:.1f} % of one core), rejected {lv['rejected']} {lv['rejected_by_reason'] or ''}")
        tr = lv.get("cpu_trend") or []
        if tr:
            loads = [t["cpu_load_pct"] for t in tr]
            L.append(f"   daemon load per 500 cycles: min {min(loads):.0f} %, max {max(loads):.0f} % "
                     f"(a spread means the host took CPU from the run)")
        la = lv["latency"]
        tgt = TARGETS["vm_latency_p99_ms"] if m["interface"] == "socketcan" else TARGETS["host_latency_p99_ms"]
        L.append("")
        L.append(f"3. latency ECU_Engine (new CycleCounter) -> RC_Theta (CycleRef), "
                 f"{'candump kernel timestamps' if m['interface'] == 'socketcan' else 'spy bus timestamps'}")
        n_min = TARGETS["latency_cycles"]
        L.append(f"   cycles {la['cycles']}  answered {la['answered']}  p50 {la['p50_ms']:.3f} ms  p99 {la['p99_ms']:.3f} ms  "
                 f"max {la['max_ms']:.3f} ms  -> {'PASS' if la['p99_ms'] < tgt and la['cycles'] >= n_min else 'FAIL'} "
                 f"(target p99 < {tgt:g} ms over >= {n_min} cycles)")
        L.append("   answered within the half-cycle latch window: " + ", ".join(
            f"{w:g} ms {fmt(la.get(f'within_{w:g}ms'), '.2%')}" for w in LATCH_WINDOWS_MS)
            + " (6000 rpm with emulation discounted, 1200 rpm)")
    co = res.get("compute")
    if co:
        L.append("")
        L.append(f"4. per-cycle compute over {co['cycles']} cycles ({co['learning_cycles']} learning): "
                 f"Learner.cycle p50 {co['learner_us_p50']:.1f} / p99 {co['learner_us_p99']:.1f} us, "
                 f"theta_frame p50 {co['encode_us_p50']:.1f} / p99 {co['encode_us_p99']:.1f} us, "
                 f"total p50 {co['total_us_p50']:.1f} / p99 {co['total_us_p99']:.1f} us; theta_frame share of the "
                 f"total p50 {co['encode_us_p50'] / co['total_us_p50']:.2f} -> "
                 f"{'PASS' if co['encode_us_p50'] <= 0.1 * co['total_us_p50'] else 'FAIL'} (target <= 0.10)")
        L.extend(_report_cycle_cpu_share(co, cap))
    pe = (lv or {}).get("peer")
    cd = res.get("candump_capacity")
    if pe or cd:
        L.append("")
        L.append("5. peer candump in the same boot (railcal / candump)")
        if pe:
            L.append(f"   live run: railcal {pe['railcal_cpu_us_per_relevant']:.1f} us/frame (/proc utime+stime), "
                     f"candump {pe['cpu_us_per_frame']:.1f} us/frame over {pe['frames']} frames -> CPU ratio "
                     f"{pe['cpu_ratio']:.2f}x  ({'PASS' if pe['cpu_ratio'] <= TARGETS['vm_cpu_ratio'] else 'FAIL'}, target <= {TARGETS['vm_cpu_ratio']:g}x)")
            L.append(f"   frames/s received in that run: railcal {lv['relevant_received'] / lv['played_s']:.0f}, "
                     f"candump {pe['frames'] / lv['played_s']:.0f} -> ratio "
                     f"{lv['relevant_received'] / max(pe['frames'], 1):.3f}")
        if cd and cap:
            q = cap[0]
            L.append(f"   backlog drain: railcal {q['relevant_per_s']:.0f} frames/s, {q['process_cpu_us_per_relevant']:.1f} us/frame; "
                     f"candump {cd['frames_per_s']:.0f} frames/s, {cd['cpu_us_per_frame']:.1f} us/frame -> "
                     f"frames/s ratio {q['relevant_per_s'] / cd['frames_per_s']:.3f}, CPU ratio "
                     f"{q['process_cpu_us_per_relevant'] / cd['cpu_us_per_frame']:.2f}x")
    ve = res.get("verify")
    if ve:
        L.append("")
        if "skipped" in ve:
            L.append(f"6. decoder verification skipped: {ve['skipped']}")
        else:
            L.append(f"6. generated decoders {', '.join(ve['compiled'])} vs reference (cantools decode, E2EChecker, "
                     f"E2EStateMachine): {ve['frames']} frames ({ve['faults']} faults), {ve['mismatches']} mismatches; "
                     f"{ve['signal_checks']} signal values vs Message.decode, {ve['signal_mismatches']} mismatches")
    L.extend(_report_stall(res.get("stall")))
    if cap and m["interface"] == "virtual":
        q = cap[0]
        L.append("")
        L.append(f"target: >= {TARGETS['host_frames_per_s']} relevant frames/s on one core (virtual bus): "
                 f"{q['relevant_per_core_s']:.0f} per core, {q['relevant_per_s']:.0f} wall -> "
                 f"{'PASS' if q['relevant_per_core_s'] >= TARGETS['host_frames_per_s'] else 'FAIL'}")
    L.append(f"total {res['meta']['elapsed_s']:.0f} s")
    return "\n".join(L)


# ------------------------------------------------------------------------------------------------
def _without(argv: list[str], options: tuple[str, ...]) -> list[str]:
    """``argv`` without these options (each takes one value: ``--opt V`` or ``--opt=V``)."""
    out, skip = [], False
    for x in argv:
        if skip:
            skip = False
        elif x in options:
            skip = True
        elif not x.startswith(tuple(o + "=" for o in options)):
            out.append(x)
    return out


def run_repeated(a: argparse.Namespace, argv: list[str]) -> int:
    """``--repeat N`` / ``--baseline DIR``: this script N times on this tree and, with a baseline, N
    times with DIR first on PYTHONPATH, interleaved (run 1, baseline 1, run 2, ...) so that both see
    the same machine state; every run writes its JSON next to ``--json``, which gets the medians."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import median

    if a.repeat < 1:
        raise SystemExit("error: --repeat must be >= 1")
    if a.baseline and not (Path(a.baseline) / "railcal" / "__init__.py").is_file():
        raise SystemExit(f"error: --baseline {a.baseline}: no railcal/__init__.py in it (a copy of the package "
                         f"arranged as `railcal`, e.g. bench/baseline.py REV DIR)")
    out = Path(a.json) if a.json else ROOT / "out" / "bench" / \
        ("bench-vm.json" if a.interface == "socketcan" else "bench.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    child = [sys.executable, str(Path(__file__).resolve()), *_without(argv, ("--repeat", "--baseline", "--json"))]
    kinds = [("run", None)] + ([("base", str(Path(a.baseline).resolve()))] if a.baseline else [])
    files: dict[str, list[str]] = {"run": [], "base": []}
    failed = []
    for i in range(1, a.repeat + 1):
        for kind, pypath in kinds:
            path = out.with_name(f"{out.stem}-{kind}{i}{out.suffix}")
            path.unlink(missing_ok=True)
            env = dict(os.environ)
            if pypath:
                env["PYTHONPATH"] = os.pathsep.join(p for p in (pypath, env.get("PYTHONPATH")) if p)
            label = "baseline " + pypath if pypath else "this tree"
            print(f"=== {kind} {i}/{a.repeat}: {label}", flush=True)
            rc = subprocess.run([*child, "--json", str(path)], env=env).returncode
            if rc != 0 or not path.exists():
                failed.append(f"{kind}{i} (exit {rc})")
            if path.exists():
                files[kind].append(str(path))
    runs, base = median.load(files["run"]), median.load(files["base"])
    summary = median.summarise(runs, base)
    print()
    print(median.table(summary, len(runs), len(base)))
    if failed:
        print(f"failed runs: {', '.join(failed)}")
    out.write_text(json.dumps({"repeat": a.repeat, "baseline_path": a.baseline, "runs": files["run"],
                               "baseline": files["base"], "failed": failed, "summary": summary}, indent=2))
    print(f"figures: {out}")
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--interface", choices=("virtual", "socketcan"), default="virtual")
    ap.add_argument("--channel", default=None, help="default: vcan0 (socketcan), a fresh name (virtual)")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--quick", action="store_true", help="short smoke run (seconds, not minutes)")
    ap.add_argument("--duration", type=float, default=None, help="loss/latency run, s (default 60, quick 4)")
    ap.add_argument("--rate", type=float, default=8000.0, help="mixed frames/s of the loss run (default 8000)")
    ap.add_argument("--cycles-per-s", type=float, default=85.0,
                    help="engine cycles/s of the loss run (default 85: 5100 cycles in 60 s, 510 relevant frames/s "
                         "= the bench DBC's nominal ECU+LAMBDA+BENCH rate; a 6000 rpm engine makes 50)")
    ap.add_argument("--backlog-cycles", type=int, default=None,
                    help="engine cycles in the quiet backlog (default: 12000 virtual, 1500 socketcan)")
    ap.add_argument("--flood-ratio", type=int, default=10, help="unrelated frames per relevant one in the flood backlog")
    ap.add_argument("--only", default="verify,compute,capacity,anchor,loss,stall",
                    help="sections to run (comma separated; anchor: the naive python-can + cantools loop, virtual only)")
    ap.add_argument("--stall-s", type=float, default=1.0, help="how long the daemon is stopped in the stall run, s")
    ap.add_argument("--cache", default=None, help="where generated ECU streams are kept (default out/bench/cache)")
    ap.add_argument("--prepare", action="store_true", help="only generate (and cache) the ECU streams, then exit")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--pin", type=int, default=None, metavar="CPU",
                    help="pin the daemon process (both its threads) to this CPU, as systemd CPUAffinity= would")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="run the whole benchmark N times (separate processes) and print the medians and spread")
    ap.add_argument("--baseline", default=None, metavar="DIR",
                    help="also run it with DIR (holding a baseline copy of the `railcal` package) first on "
                         "PYTHONPATH, interleaved with the runs of this tree; medians side by side, as ratios")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--profile", default=None, help=argparse.SUPPRESS)  # DIR: cProfile the daemon threads
    a = ap.parse_args(argv)
    if a.worker:
        return worker(a.worker)
    if (a.repeat > 1 or a.baseline) and not a.prepare:
        return run_repeated(a, sys.argv[1:] if argv is None else list(argv))

    t_start = time.perf_counter()
    import logging
    logging.getLogger("railcal").setLevel(logging.ERROR)  # the open-loop ECU stream trips the diagnostic
    sc = a.interface == "socketcan"
    quick = a.quick
    duration = a.duration if a.duration is not None else (4.0 if quick else 60.0)
    backlog_cycles = a.backlog_cycles or ((200 if sc else 2000) if quick else (1200 if sc else 12000))
    flood_cycles = max(60, backlog_cycles // (4 if sc else 6))
    live_cycles = int(round(duration * a.cycles_per_s))
    verify_cycles = (100 if sc else 600) if quick else (500 if sc else 4000)
    stall = {"at_s": 1.5 if quick else 3.0, "for_s": a.stall_s}
    stall_duration = stall["at_s"] + a.stall_s + (1.5 if quick else 4.0)
    stall_cycles = int(round(stall_duration * a.cycles_per_s))
    need = max(backlog_cycles, flood_cycles, live_cycles, verify_cycles, stall_cycles) + 2
    env = Env(a)
    sections = {s.strip() for s in a.only.split(",") if s.strip()}
    if sc and not a.prepare:
        for t in ("candump", "canplayer", "cangen"):
            tool(t)
        if not Path(f"/sys/class/net/{env.channel}").exists():
            raise SystemExit(f"error: no interface {env.channel}")
    cycles = ecu_cycles(need, env.cache)
    built: dict[str, Stream] = {}

    def streams() -> dict[str, Stream]:
        if not built:
            for name, build, params in (
                    ("quiet", lambda: backlog_stream(cycles[:backlog_cycles], 0, a.seed), [backlog_cycles, a.seed]),
                    ("flood", lambda: backlog_stream(cycles[:flood_cycles], a.flood_ratio, a.seed + 1),
                     [flood_cycles, a.flood_ratio, a.seed]),
                    ("live", lambda: mixed_stream(cycles[:live_cycles], a.rate, a.cycles_per_s, a.seed + 2),
                     [live_cycles, a.rate, a.cycles_per_s, a.seed]),
                    ("stall", lambda: mixed_stream(cycles[:stall_cycles], a.rate, a.cycles_per_s, a.seed + 3),
                     [stall_cycles, a.rate, a.cycles_per_s, a.seed])):
                built[name] = make_stream(name, build, params, sc, env.channel, env.cache)
        return built

    if a.prepare:
        if sc:
            streams()
        print(f"prepared {need} engine cycles{' and the candump logs' if sc else ''} in {env.cache}")
        return 0

    res: dict = {"meta": {
        "date": time.strftime("%Y-%m-%d %H:%M"), "interface": a.interface, "channel": env.channel,
        "python": platform.python_version(), "kernel": platform.release(), "cpus": os.cpu_count(),
        "loadavg": " ".join(f"{x:.1f}" for x in os.getloadavg()), "quick": quick, "flood_ratio": a.flood_ratio,
        "cycles_per_s": a.cycles_per_s, "rate": a.rate, "duration_s": duration, "backlog_cycles": backlog_cycles,
        "flood_cycles": flood_cycles, "scenario": SCENARIO, "stall": stall, "stall_duration_s": stall_duration,
        "railcal": _railcal_origin(),
        "relevant_per_cycle": len(RELEVANT_IDS)}}
    cfg = bench_config(a.interface, env.channel, env.tmp / "state-cfg")
    try:
        if "verify" in sections:
            print(f"[{time.perf_counter() - t_start:4.0f} s] verify: generated decoders vs reference ...", flush=True)
            res["verify"] = run_verify(cycles[:verify_cycles], env.tmp / "state-verify", a.seed)
        if "compute" in sections:
            print(f"[{time.perf_counter() - t_start:4.0f} s] compute: Learner.cycle + theta_frame ...", flush=True)
            res["compute"] = run_compute(cycles[:min(3000, need)], env.tmp / "state-compute")
        if "capacity" in sections:
            res["capacity"] = []
            quiet, flood = streams()["quiet"], streams()["flood"]
            for name, stream, n, kf, fl in (("quiet", quiet, backlog_cycles, True, False),
                                            ("flood-filters", flood, flood_cycles, True, True),
                                            ("flood-nofilters", flood, flood_cycles, False, True)):
                print(f"[{time.perf_counter() - t_start:4.0f} s] capacity: {name} ({stream.n} frames) ...", flush=True)
                res["capacity"].append(run_capacity(env, name, stream, n - 1, kf, fl, a.flood_ratio))
                if "anchor" in sections and not sc and kf:
                    print(f"[{time.perf_counter() - t_start:4.0f} s] anchor: naive python-can + cantools loop, {name} ...",
                          flush=True)
                    res.setdefault("anchor", []).append(run_anchor(env, name, stream, n - 1))
            if sc:
                print(f"[{time.perf_counter() - t_start:4.0f} s] capacity: candump on the quiet backlog ...", flush=True)
                res["candump_capacity"] = run_candump_capacity(env, quiet, candump_filters(cfg))
        if "loss" in sections:
            live = streams()["live"]
            print(f"[{time.perf_counter() - t_start:4.0f} s] loss/latency: {live.n} frames over {duration:.0f} s ...", flush=True)
            res["loss"] = run_live(env, live, duration, candump_filters(cfg) if sc else [])
        if "stall" in sections:
            st = streams()["stall"]
            print(f"[{time.perf_counter() - t_start:4.0f} s] stall: daemon stopped {a.stall_s:g} s at "
                  f"{stall['at_s']:g} s of {stall_duration:g} s ({st.n} frames) ...", flush=True)
            res["stall"] = run_stall(env, st, stall_duration, stall)
    finally:
        res["meta"]["elapsed_s"] = time.perf_counter() - t_start
        if a.json:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps(res, indent=2, default=str))
        shutil.rmtree(env.tmp, ignore_errors=True)
    print()
    print(report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
