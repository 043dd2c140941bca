"""Cycle assembly (railcal.daemon.assembler.CycleAssembler): from the ECU's cycle counter and from rpm."""

from __future__ import annotations

import pytest

from railcal.daemon.assembler import RESYNC_FRAMES, CycleAssembler
from railcal.errors import ConfigError

TIMEOUTS = {"cycle_counter": 0.05, "engine_speed": 0.05, "exhaust_o2": 0.05}
FIXED = {"exhaust_temp": 700.0}


def counter_assembler() -> CycleAssembler:
    return CycleAssembler(dict(TIMEOUTS), dict(FIXED), source="counter")


# -- source = "counter" ----------------------------------------------------------------------------

def test_counter_increments_close_cycles_and_repeats_do_not():
    a = counter_assembler()
    t = 0.0
    samples = []
    for k in range(5):
        for _rep in range(10):  # ECU_Engine every 10 ms, the counter changes every 100 ms
            s = a.update("cycle_counter", float(k), t)  # decoded before the frame's other signals
            a.update("engine_speed", 1200.0 + k, t)
            if s is not None:
                samples.append(s)
            t += 0.01
    # the first counter value only synchronises; each of the 4 changes closes exactly one cycle
    assert [s.counter for s in samples] == [1, 2, 3, 4]
    assert [s.index for s in samples] == [0, 1, 2, 3]
    assert all(s.missed_cycles == 0 for s in samples)
    assert a.missed_cycles == 0
    # the closing frame's time is the boundary; values are the latest before it
    assert samples[0].time == pytest.approx(0.10)
    assert samples[0].values["engine_speed"] == 1200.0  # cycle 0's speed, not the closing frame's
    assert samples[-1].values["engine_speed"] == 1203.0
    assert samples[0].values["exhaust_temp"] == 700.0  # fixed values ride along
    assert all(s.stale == {"exhaust_o2"} for s in samples)  # never received -> stale


def test_skipped_counter_values_count_missed_cycles():
    a = counter_assembler()
    assert a.update("cycle_counter", 10, 0.0) is None
    s = a.update("cycle_counter", 11, 0.1)
    assert s is not None and s.missed_cycles == 0
    s = a.update("cycle_counter", 14, 0.4)  # 12 and 13 never seen
    assert s is not None and s.missed_cycles == 2 and s.counter == 14
    s = a.update("cycle_counter", 15, 0.5)
    assert s.missed_cycles == 0
    assert a.missed_cycles == 2
    assert s.index == 2  # a gap is one sample, not three


def test_counter_wraps_at_16_bit():
    a = counter_assembler()
    a.update("cycle_counter", 65534, 0.0)
    s1 = a.update("cycle_counter", 65535, 0.1)
    s2 = a.update("cycle_counter", 0, 0.2)
    s3 = a.update("cycle_counter", 1, 0.3)
    s4 = a.update("cycle_counter", 3, 0.4)  # skips 2
    assert [s.missed_cycles for s in (s1, s2, s3)] == [0, 0, 0]
    assert [s.counter for s in (s1, s2, s3, s4)] == [65535, 0, 1, 3]
    assert s4.missed_cycles == 1

    b = counter_assembler()
    b.update("cycle_counter", 65535, 0.0)
    s = b.update("cycle_counter", 1, 0.2)  # 0 skipped across the wrap
    assert s is not None and s.missed_cycles == 1
    assert b.missed_cycles == 1


def test_counter_samples_mark_stale_inputs():
    a = counter_assembler()
    a.update("cycle_counter", 0, 0.0)
    a.update("exhaust_o2", 0.13, 0.0)
    a.update("cycle_counter", 0, 0.09)  # periodic repeat: refreshes the counter's age, no cycle
    a.update("engine_speed", 1200.0, 0.09)
    s = a.update("cycle_counter", 1, 0.1)
    assert "exhaust_o2" in s.stale  # 100 ms old, timeout 50 ms
    assert "engine_speed" not in s.stale and "cycle_counter" not in s.stale
    assert s.ages["exhaust_o2"] == pytest.approx(0.1)
    a.forget()
    a.update("cycle_counter", 5, 0.2)  # re-synchronises after forget: no cycle, no missed count
    s = a.update("cycle_counter", 6, 0.3)
    assert s.missed_cycles == 0 and {"engine_speed", "exhaust_o2"} <= s.stale


def feed_counter(a: CycleAssembler, values, t0: float = 0.0, dt: float = 0.01) -> list:
    """One counter frame per value, ``dt`` apart; the samples closed (None where none)."""
    return [a.update("cycle_counter", float(v), t0 + i * dt) for i, v in enumerate(values)]


def test_backward_step_closes_no_cycle_and_is_counted():
    a = counter_assembler()
    got = feed_counter(a, [100, 101, 99, 101, 102])  # 99: one stale or forged frame
    assert got[0] is None and got[1].counter == 101
    assert got[2] is None and got[3] is None  # 99 ignored; 101 again is a repeat of the last good value
    assert got[4].counter == 102 and got[4].missed_cycles == 0 and got[4].index == 1
    assert a.counter_backwards == 1 and a.resyncs == 0 and a.missed_cycles == 0


def test_forward_jump_beyond_the_bound_is_ignored_unless_it_persists():
    a = counter_assembler()
    assert a.max_jump == 64
    got = feed_counter(a, [10, 11, 11 + 65, 12, 12 + 64])
    assert got[2] is None and a.counter_jumps == 1  # +65 > max_jump: not 64 missed cycles
    assert got[3].counter == 12 and got[3].missed_cycles == 0
    assert got[4].counter == 76 and got[4].missed_cycles == 63  # exactly max_jump: missed cycles
    assert a.missed_cycles == 63 and a.resyncs == 0


def test_restarted_ecu_resynchronises_once_the_new_sequence_persists():
    a = counter_assembler()
    feed_counter(a, [40000, 40001, 40002])
    # the ECU restarts: its counter begins at 0 again, repeated by every frame of the cycle
    got = feed_counter(a, [0, 0, 0, 0, 1, 1, 2], t0=1.0)
    assert got[:RESYNC_FRAMES - 1] == [None] * (RESYNC_FRAMES - 1)
    s = got[RESYNC_FRAMES - 1]
    assert s is not None and s.resync and s.counter == 0 and s.missed_cycles == 1
    assert got[3] is None  # a repeat of the new sequence
    assert got[4].counter == 1 and not got[4].resync and got[4].missed_cycles == 0
    assert got[6].counter == 2
    assert a.counter_backwards == RESYNC_FRAMES and a.resyncs == 1
    assert a.missed_cycles == 1  # one, not the 25535 a wrapped difference would give


def test_a_long_gap_resynchronises_instead_of_counting_thousands_of_missed_cycles():
    a = counter_assembler()
    feed_counter(a, [5, 6])
    got = feed_counter(a, [5006, 5006, 5007], t0=60.0)  # 5000 cycles later
    assert got[0] is None and got[1] is None
    assert got[2].resync and got[2].counter == 5007 and got[2].missed_cycles == 1
    assert a.missed_cycles == 1 and a.counter_jumps == 3 and a.resyncs == 1


def test_scattered_forged_counter_values_never_close_a_cycle():
    """Random implausible values interleaved with the real counter: each one is ignored, and they
    never add up to a resync because the real sequence keeps interrupting them."""
    a = counter_assembler()
    real = [k // 10 for k in range(1000)]  # 100 cycles, 10 frames each
    forged = [30000 + 977 * k % 20000 for k in range(1000)]
    samples = [s for r, f in zip(real, forged) for s in feed_counter(a, [r, f]) if s is not None]
    assert [s.counter for s in samples] == list(range(1, 100))
    assert a.resyncs == 0 and a.missed_cycles == 0
    assert a.counter_backwards + a.counter_jumps == 1000


def test_eight_bit_counter_wraps_at_256():
    a = CycleAssembler(dict(TIMEOUTS), dict(FIXED), wrap=256)
    assert a.max_jump == 64
    got = feed_counter(a, [254, 255, 0, 3])
    assert [s.counter for s in got[1:]] == [255, 0, 3]
    assert [s.missed_cycles for s in got[1:]] == [0, 0, 2]
    assert feed_counter(a, [256.0, 1000.0]) == [None, None]  # not an 8-bit value
    assert a.counter_out_of_range == 2
    assert feed_counter(a, [4])[0].missed_cycles == 0
    # with a 16-bit wrap the same step 255 -> 0 is a backward step
    b = counter_assembler()
    assert feed_counter(b, [254, 255, 0])[2] is None and b.counter_backwards == 1


def test_small_wrap_caps_the_default_jump_and_bad_bounds_are_config_errors():
    assert CycleAssembler({}, {}, wrap=16).max_jump == 7
    assert CycleAssembler({}, {}, wrap=256, max_jump=100).max_jump == 100
    for kwargs in ({"wrap": 3}, {"wrap": 256, "max_jump": 128}, {"wrap": 256, "max_jump": 0},
                   {"resync_frames": 0}, {"wrap": 65536.0}):
        with pytest.raises(ConfigError):
            CycleAssembler({}, {}, **kwargs)


def test_forget_drops_a_pending_resync():
    a = counter_assembler()
    feed_counter(a, [10, 11, 500, 500])  # two frames of an implausible sequence
    a.forget()
    assert feed_counter(a, [500], t0=1.0) == [None]  # synchronises: no cycle, no resync
    s = feed_counter(a, [501], t0=1.1)[0]
    assert s.counter == 501 and not s.resync and s.missed_cycles == 0 and a.resyncs == 0


def test_counter_source_ignores_ticks():
    a = counter_assembler()
    a.update("engine_speed", 1200.0, 0.0)
    assert a.tick(10.0) is None


# -- source = "speed" ------------------------------------------------------------------------------

def speed_assembler() -> CycleAssembler:
    return CycleAssembler({"engine_speed": 0.05}, {}, source="speed")


def test_speed_one_cycle_per_120_over_n_seconds():
    a = speed_assembler()
    samples = []
    for i in range(100):  # frames every 10 ms from t = 0.005 to 0.995, 1200 rpm -> 100 ms cycles
        t = 0.005 + 0.01 * i
        s = a.update("engine_speed", 1200.0, t)
        if s is not None:
            samples.append(s)
    assert len(samples) == 9  # boundaries at 0.105, 0.205, ..., 0.905
    times = [s.time for s in samples]
    assert times[0] == pytest.approx(0.105)
    for t0, t1 in zip(times, times[1:]):
        assert t1 - t0 == pytest.approx(0.1)
    assert [s.index for s in samples] == list(range(9))
    assert all(s.missed_cycles == 0 for s in samples)

    # half the speed -> cycles twice as long
    b = speed_assembler()
    got = [s for i in range(100) if (s := b.update("engine_speed", 600.0, 0.005 + 0.01 * i)) is not None]
    assert len(got) == 4  # boundaries at 0.205, 0.405, 0.605, 0.805
    assert got[1].time - got[0].time == pytest.approx(0.2)


def test_speed_gap_counts_missed_cycles():
    a = speed_assembler()
    samples = []
    for i in range(100):
        s = a.update("engine_speed", 1200.0, 0.005 + 0.01 * i)
        if s is not None:
            samples.append(s)
    # 360 ms without any frame: boundaries 1.005, 1.105, 1.205 pass unseen, 1.305 closes
    s = a.update("engine_speed", 1200.0, 1.355)
    assert s is not None
    assert s.missed_cycles == 3
    assert s.time == pytest.approx(1.305)
    assert s.index == len(samples)  # one sample for the gap
    assert a.missed_cycles == 3
    # the schedule continues on the same grid
    assert a.update("engine_speed", 1200.0, 1.395) is None
    s2 = a.update("engine_speed", 1200.0, 1.406)
    assert s2 is not None and s2.missed_cycles == 0 and s2.time == pytest.approx(1.405)


def test_speed_ticks_without_frames_close_cycles():
    a = speed_assembler()
    a.update("engine_speed", 3000.0, 0.0)  # 40 ms cycles, first boundary at 0.04
    assert a.tick(0.039) is None
    s = a.tick(0.041)
    assert s is not None and s.time == pytest.approx(0.04) and s.missed_cycles == 0
    s = a.tick(0.2)  # boundaries 0.08, 0.12, 0.16, 0.20 -> one sample, 3 missed
    assert s is not None and s.missed_cycles == 3
    assert "engine_speed" in s.stale  # the last frame was 160 ms before that boundary


def test_speed_needs_a_speed():
    a = speed_assembler()
    assert a.update("exhaust_o2", 0.1, 0.0) is None
    assert a.tick(5.0) is None
    a.update("engine_speed", 0.0, 5.1)
    assert a.tick(10.0) is None  # 0 rpm: no cycles (engine stopped)
