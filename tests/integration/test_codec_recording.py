"""InputCodec (and CycleAssembler) on a real recording of the ECU simulator, tests/data/demo-case1.blf:
E2E totals count exactly the frames dropped, repeated or corrupted (issue 12 item 5), and forged
frames with a valid E2E protection deliver nothing of an implausible frame and close no cycle
(issue 15, integrity on the bus). Every test runs on the generated decoders and on the reference
path.
"""

from __future__ import annotations

import random
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest
from conftest import daemon_config, running_daemon, wait_until

from railcal.codec.e2e import COUNTER_MAX, E2ECounts, compute_crc, layout_from_message
from railcal.codec.inputs import InputCodec
from railcal.config import load_config
from railcal.daemon.assembler import CycleAssembler

ROOT = Path(__file__).resolve().parents[2]
BLF = ROOT / "tests" / "data" / "demo-case1.blf"
CONFIG = ROOT / "tests" / "data" / "demo-case1.toml"
MAX_DELTA = 2  # InputCodec's E2EChecker default: one lost frame is OK_SOME_LOST, two are WRONG_SEQUENCE


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


@pytest.fixture(scope="module")
def frames() -> list[can.Message]:
    with can.LogReader(str(BLF)) as reader:
        return list(reader)


@pytest.fixture(params=[True, False], ids=["fast", "reference"])
def fast(request) -> bool:
    return request.param


def decode_all(cfg, frames, fast: bool) -> InputCodec:
    codec = InputCodec(cfg, fast=fast)
    assert bool(codec.compiled) == fast
    for m in frames:
        codec.decode(m)
    return codec


def positions(cfg, frames) -> dict[int, list[int]]:
    """Per protected frame ID, the indexes of its frames in the recording."""
    codec = InputCodec(cfg)
    ids = {d.message.frame_id for d in codec.decoders() if d.e2e is not None}
    assert len(ids) == len(codec.protected_messages()) == 6
    out: dict[int, list[int]] = {i: [] for i in ids}
    for k, m in enumerate(frames):
        if m.arbitration_id in out and not m.is_extended_id:
            out[m.arbitration_id].append(k)
    return out


def plan(cfg, frames, seed: int, runs: int, max_run: int, repeats: int, corrupt: int = 0):
    """Drop ``runs`` runs of 1..max_run consecutive frames of one message, repeat ``repeats`` frames
    and corrupt ``corrupt`` frames, all at least 3 frames of their message apart from each other and
    from the message's first and last frame. Returns (drop, repeat, corrupt) index sets, the dropped
    frames per message ID and the number of runs longer than the checker's allowed delta."""
    rng = random.Random(seed)
    pos = positions(cfg, frames)
    used: dict[int, set[int]] = {fid: set() for fid in pos}
    drop: set[int] = set()
    rep: set[int] = set()
    bad: set[int] = set()
    lost_by_id: Counter = Counter()
    long_runs = 0

    def take(length: int) -> tuple[int, list[int]]:
        while True:
            fid = rng.choice(sorted(pos))
            idx = pos[fid]
            start = rng.randrange(3, len(idx) - length - 3)
            span = set(range(start - 3, start + length + 3))
            if not span & used[fid]:
                used[fid] |= span
                return fid, idx[start:start + length]

    for _ in range(runs):
        length = rng.randint(1, max_run)
        fid, ks = take(length)
        drop.update(ks)
        lost_by_id[fid] += length
        long_runs += length > MAX_DELTA - 1
    for _ in range(repeats):
        rep.update(take(1)[1])
    for _ in range(corrupt):
        fid, ks = take(1)
        bad.update(ks)
        lost_by_id[fid] += 1  # a corrupted frame's counter slot is lost too
    return drop, rep, bad, lost_by_id, long_runs


def apply(frames, drop, rep, bad) -> list[can.Message]:
    out = []
    for k, m in enumerate(frames):
        if k in drop:
            continue
        if k in bad:
            data = bytearray(m.data)
            data[5] ^= 0x04
            m = can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, data=bytes(data),
                            timestamp=m.timestamp, check=False)
        out.append(m)
        if k in rep:
            out.append(can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                                   data=bytes(m.data), timestamp=m.timestamp + 1e-4, check=False))
    return out


# -- counters that count ---------------------------------------------------------------------------

def test_the_recording_itself_has_no_e2e_fault(cfg, frames, fast):
    codec = decode_all(cfg, frames, fast)
    assert codec.e2e_counts() == E2ECounts()
    assert set(codec.e2e_counts_by_message()) == set(codec.protected_messages())
    assert codec.frames_decoded() > 15000
    assert codec.rejections.by_reason == Counter({"e2e_not_trusted": 2 * 6})  # start-up of 6 messages


@pytest.mark.parametrize("seed,runs,max_run,repeats", [
    (1, 1, 1, 0),       # one frame
    (2, 1, 13, 0),      # one run of 13: far beyond the allowed delta, still exactly 13
    (3, 88, 1, 0),      # the 88 single frames
    (4, 40, 13, 25),    # runs of 1..13 and repeated frames
    (5, 150, 6, 60),
])
def test_dropped_and_repeated_frames_are_counted_exactly(cfg, frames, fast, seed, runs, max_run, repeats):
    drop, rep, _, lost_by_id, long_runs = plan(cfg, frames, seed, runs, max_run, repeats)
    codec = decode_all(cfg, apply(frames, drop, rep, set()), fast)
    n = len(drop)
    assert codec.e2e_counts() == E2ECounts(lost=n, repeated=repeats, wrong_sequence=long_runs, wrong_crc=0)
    assert codec.e2e_lost() == n and codec.e2e_sequence_errors() == long_runs
    names = {d.message.frame_id: d.message.name for d in codec.decoders()}
    assert {name: c.lost for name, c in codec.e2e_counts_by_message().items() if c.lost} == \
           {names[fid]: k for fid, k in lost_by_id.items()}
    assert codec.rejections.by_reason["e2e_repeated"] == repeats
    assert codec.rejections.by_reason["e2e_sequence"] == long_runs


def test_corrupted_frames_are_crc_errors_and_lost_slots(cfg, frames, fast):
    drop, rep, bad, lost_by_id, long_runs = plan(cfg, frames, 6, 30, 4, 10, corrupt=20)
    codec = decode_all(cfg, apply(frames, drop, rep, bad), fast)
    assert codec.e2e_counts() == E2ECounts(lost=len(drop) + 20, repeated=10, wrong_sequence=long_runs,
                                          wrong_crc=20)
    assert codec.rejections.by_reason["e2e_crc"] == 20


def test_why_88_dropped_frames_showed_87(cfg, frames, fast):
    """Every 246th protected frame from the first one: the very first frame of a message is among
    them, and a gap before the first frame (or after the last) has no neighbour to show it."""
    prot = sorted(k for ks in positions(cfg, frames).values() for k in ks)
    step = len(prot) // 88
    drop = set(prot[::step][:88])
    assert len(drop) == 88 and prot[0] in drop
    codec = decode_all(cfg, [m for k, m in enumerate(frames) if k not in drop], fast)
    assert codec.e2e_counts() == E2ECounts(lost=87)
    drop_last = set(prot[step::step][:87]) | {prot[-1]}  # the last frame of its message instead
    codec = decode_all(cfg, [m for k, m in enumerate(frames) if k not in drop_last], fast)
    assert codec.e2e_counts() == E2ECounts(lost=87)
    drop_inner = set(prot[step::step][:88])
    codec = decode_all(cfg, [m for k, m in enumerate(frames) if k not in drop_inner], fast)
    assert codec.e2e_counts() == E2ECounts(lost=88)


def test_fourteen_and_fifteen_lost_are_beyond_a_4_bit_counter(cfg, frames, fast):
    idx = positions(cfg, frames)[0x0C1]
    for run, expect in ((13, E2ECounts(lost=13, wrong_sequence=1)), (14, E2ECounts(repeated=1)), (15, E2ECounts())):
        drop = set(idx[100:100 + run])
        codec = decode_all(cfg, [m for k, m in enumerate(frames) if k not in drop], fast)
        assert codec.e2e_counts() == expect, run


def test_the_daemon_reports_every_dropped_frame(cfg, frames, scenario, channel, tmp_path):
    """The issue's measurement, on a live daemon: the recording minus N frames (runs of 1..13)
    played onto its bus; its ``e2e_lost`` counter (0 before, the gap of the last check only) is N."""
    drop, _, _, _, long_runs = plan(cfg, frames, 7, 40, 13, 0)
    pos = positions(cfg, frames)
    subscribed = set(pos)
    stream = [m for m in apply(frames, drop, set(), set()) if m.arbitration_id in subscribed]
    with running_daemon(daemon_config(scenario, tmp_path / "state", channel)) as daemon, \
            can.Bus(interface="virtual", channel=channel) as tx:
        codec = daemon.codec
        assert sorted(codec.protected_messages()) == sorted(d.message.name for d in codec.decoders())

        def processed() -> int:  # every subscribed frame is decoded or refused under its message's name
            by = codec.rejections.by_input
            return sum(n + by.get(name, 0) for name, n in codec.frames_by_message().items())

        for m in stream:
            tx.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=bytes(m.data)))
        assert wait_until(lambda: processed() == len(stream), timeout=120), (processed(), len(stream))
        counters = daemon.counters()
    assert counters["e2e_lost"] == len(drop) > 200
    assert counters["e2e_wrong_sequence"] == long_runs
    assert counters["e2e_repeated"] == 0 and counters["e2e_wrong_crc"] == 0


# -- integrity: forged frames with a valid E2E protection --------------------------------------------

def cycles(cfg, stream, fast: bool, wrap: int = 65536):
    """The stream through InputCodec and CycleAssembler, as the daemon chains them."""
    codec = InputCodec(cfg, fast=fast)
    asm = CycleAssembler({n: c.timeout_s for n, c in codec.channels.items()}, codec.fixed, cfg.cycle.source, wrap=wrap)
    samples, delivered = [], Counter()
    for m in stream:
        for ch, v in codec.decode(m):
            delivered[ch.name] += 1
            if ch.name == "engine_speed":
                assert v <= 6000.0
            s = asm.update(ch.name, v, m.timestamp)
            if s is not None:
                samples.append(s)
    return codec, asm, samples, delivered


def forge(frames, every: int, values) -> tuple[list[can.Message], int]:
    """After every ``every``-th ECU_Engine frame, a forged one with a valid CRC and the next E2E
    counter (the sender's next real frame then arrives as a repeat), carrying ``values(real)``
    (the real frame's signals; None: no forgery after this one)."""
    db = cantools.database.load_file(str(ROOT / "dbc" / "railcal.dbc"))
    msg = db.get_message_by_name("ECU_Engine")
    layout = layout_from_message(msg)
    out, n, k = [], 0, 0
    for m in frames:
        out.append(m)
        if m.arbitration_id != msg.frame_id:
            continue
        k += 1
        if k % every:
            continue
        real = msg.decode(m.data, decode_choices=False)
        changes = values(real)
        if changes is None:
            continue
        sig = {**real, **changes, "Counter": (real["Counter"] + 1) % (COUNTER_MAX + 1), "CRC": 0}
        data = bytearray(msg.encode(sig, strict=False))
        data[layout.crc_byte] = compute_crc(layout, data)
        out.append(can.Message(arbitration_id=msg.frame_id, is_extended_id=False, data=bytes(data),
                               timestamp=m.timestamp + 1e-4, check=False))
        n += 1
    return out, n


def test_forged_implausible_frames_deliver_nothing_and_close_no_cycle(cfg, frames, fast):
    """The issue's attack: ECU_Engine at 16000 rpm with a valid E2E, its CycleCounter two ahead.
    Before, the frame's CycleCounter was delivered (its rpm alone refused) and every forged frame
    closed two extra cycles (forward, then back)."""
    _, _, clean, clean_delivered = cycles(cfg, frames, fast)
    stream, n = forge(frames, 4, lambda r: {"EngineSpeed": 16000.0, "CycleCounter": r["CycleCounter"] + 2})
    assert n > 500
    codec, asm, samples, delivered = cycles(cfg, stream, fast)
    assert codec.rejections.implausible_frames == Counter({"ECU_Engine": n})
    assert codec.rejections.by_input["engine_speed"] == n and codec.rejections.by_reason["range"] == n
    assert codec.rejections.by_input["cycle_counter"] == 0  # counted under the implausible signal only
    # the real frame whose E2E slot the forger took is a repeat (none after the recording's last
    # frame), the rest of the stream is untouched
    engine_frames = sum(1 for m in frames if m.arbitration_id == 0x0C0)
    taken = n - (engine_frames % 4 == 0)
    assert codec.e2e_counts() == E2ECounts(repeated=taken)
    assert [s.counter for s in samples] == [s.counter for s in clean]
    assert asm.missed_cycles == 0 and asm.resyncs == 0 and asm.counter_jumps == asm.counter_backwards == 0
    for name in ("engine_speed", "cycle_counter", "fuel_desired"):
        assert delivered[name] == clean_delivered[name] - taken
    assert delivered["rail_pressure"] == clean_delivered["rail_pressure"]


@pytest.mark.parametrize("shift,kind", [(30000, "counter_jumps"), (-5, "counter_backwards")])
def test_forged_plausible_frames_with_a_wrong_cycle_counter_close_no_cycle(cfg, frames, fast, shift, kind):
    """Plausible rpm, so the codec delivers the frame; the assembler refuses its cycle counter."""
    stream, n = forge(frames, 7, lambda r: {"CycleCounter": r["CycleCounter"] + shift}
                      if 0 <= r["CycleCounter"] + shift < 65536 else None)
    assert n > 500
    _, _, clean, _ = cycles(cfg, frames, fast)
    codec, asm, samples, _ = cycles(cfg, stream, fast)
    assert codec.rejections.implausible_frames_total == 0
    assert getattr(asm, kind) == n
    assert asm.counter_jumps + asm.counter_backwards == n
    assert [s.counter for s in samples] == [s.counter for s in clean]
    assert asm.resyncs == 0 and asm.missed_cycles == 0
