"""InputCodec on crafted frames: implausible values, wrong DLC, bad CRC, E2E sequence faults and rate
jumps are rejected, counted by input and reason, and never returned; a frame with one implausible
signal is refused whole.

Frames are encoded with cantools and protected with railcal.codec.e2e.E2EProtector (so the CRC is
right unless a test breaks it on purpose). Every test runs on the generated decoders and on the
reference path (``InputCodec(fast=False)``).
"""

from __future__ import annotations

from collections import Counter

import can
import pytest
from conftest import BENCH_TOML, FrameFactory

from railcal.codec.e2e import COUNTER_INVALID, compute_crc, layout_from_message
from railcal.codec.inputs import RATE_RESYNC, InputCodec
from railcal.config import load_config

GOOD = {
    "ECU_Engine": {"EngineSpeed": 1200.0, "CycleCounter": 7, "FuelDesired": 20.0},
    "ECU_Rail": {"RailPressure": 150.0, "RailPressureSetpoint": 150.0},
    "ECU_Intake": {"IntakePressure": 135.0, "IntakeTemp": 46.85, "IntakeO2": 0.20},
    "ECU_Exhaust": {"ExhPressure": 155.0, "ExhTemp": 426.85},
    "LAMBDA_Status": {"Lambda": 2.4, "SensorState": 2},
    "BENCH_Control": {"LearnEnable": 1, "BenchState": 2},
    "ECU_Injection": {"ThetaApplied": 1.05, "ThetaSource": 1, "ThetaCycleRef": 6},
}
INPUTS_OF = {
    "ECU_Engine": {"cycle_counter", "engine_speed", "fuel_desired"},
    "ECU_Rail": {"rail_pressure"},
    "ECU_Intake": {"intake_pressure", "intake_temp", "intake_o2"},
    "ECU_Exhaust": {"exhaust_pressure", "exhaust_temp"},
    "LAMBDA_Status": {"exhaust_o2", "lambda_state"},
    "BENCH_Control": {"learn_enable", "reset_learning"},
    "ECU_Injection": {"theta_applied", "theta_source", "theta_applied_ref"},
}
STARTUP = 2  # E2E state machine: the first two frames of a message arrive before it is VALID


class Rig:
    """An InputCodec of the bench configuration and a clock; frames every 10 ms."""

    def __init__(self, bench_db, fast: bool = True) -> None:
        self.codec = InputCodec(load_config(BENCH_TOML), fast=fast)
        assert bool(self.codec.compiled) == fast
        self.ff = FrameFactory(bench_db)
        self.t = 100.0

    def send(self, msg: can.Message) -> dict[str, float]:
        self.t += 0.01
        msg.timestamp = self.t
        out = self.codec.decode(msg)
        names = [ch.name for ch, _ in out]
        assert len(names) == len(set(names))
        return {ch.name: v for ch, v in out}

    def good(self, name: str, **changes) -> dict[str, float]:
        return self.send(self.ff.frame(name, {**GOOD[name], **changes}))

    def prime(self, *names: str) -> None:
        for name in names:
            got = [self.good(name) for _ in range(5)]
            assert [bool(g) for g in got] == [False] * STARTUP + [True] * (5 - STARTUP)
            assert set(got[-1]) == INPUTS_OF[name]

    def next_counter(self, name: str) -> int:
        return self.ff.counters.get(name, 0)

    @property
    def rej(self):
        return self.codec.rejections


@pytest.fixture(params=[True, False], ids=["fast", "reference"])
def rig(request, bench_db) -> Rig:
    return Rig(bench_db, fast=request.param)


def test_good_frames_decode_to_si(rig):
    rig.prime(*GOOD)
    v = rig.good("ECU_Intake")
    assert v["intake_pressure"] == pytest.approx(135e3)
    assert v["intake_temp"] == pytest.approx(320.0)
    assert v["intake_o2"] == pytest.approx(0.20)
    v = rig.good("ECU_Engine")
    assert v["engine_speed"] == pytest.approx(1200.0) and v["fuel_desired"] == pytest.approx(20e-6)
    assert rig.good("ECU_Rail")["rail_pressure"] == pytest.approx(150e6)
    v = rig.good("ECU_Exhaust")
    assert v["exhaust_pressure"] == pytest.approx(155e3)
    assert v["exhaust_temp"] == pytest.approx(700.0, abs=0.02)  # 0.02 degC/bit
    lam = 2.4
    expected_fe = 0.232 * 14.5 * (lam - 1.0) / (lam * 14.5 + 1.0)
    assert rig.good("LAMBDA_Status")["exhaust_o2"] == pytest.approx(expected_fe, rel=1e-3)
    assert rig.rej.by_reason == Counter({"e2e_not_trusted": STARTUP * len(GOOD)})
    assert all(t for t in rig.codec.e2e_trusted().values())


# (message, signal changes, the input that must be refused, its SI value for the message)
IMPLAUSIBLE = [
    ("ECU_Intake", {"IntakePressure": 650.0}, "intake_pressure"),      # 650 kPa > 600 kPa
    ("ECU_Intake", {"IntakePressure": 20.0}, "intake_pressure"),       # 20 kPa < 30 kPa
    ("ECU_Intake", {"IntakeTemp": -45.0}, "intake_temp"),              # 228.15 K < 230 K
    ("ECU_Intake", {"IntakeO2": 0.30}, "intake_o2"),                   # > 0.233 (more than air)
    ("ECU_Intake", {"IntakeO2": 0.01}, "intake_o2"),                   # < 0.05
    ("ECU_Exhaust", {"ExhTemp": 1150.0}, "exhaust_temp"),              # 1423 K > 1400 K
    ("ECU_Exhaust", {"ExhPressure": 20.0}, "exhaust_pressure"),        # 20 kPa < 30 kPa
    ("ECU_Engine", {"EngineSpeed": 7000.0}, "engine_speed"),           # > 6000 rpm
    ("ECU_Engine", {"EngineSpeed": 200.0}, "engine_speed"),            # < 300 rpm
    ("ECU_Rail", {"RailPressure": 0.5}, "rail_pressure"),              # 0.5 MPa < 1 MPa
    ("ECU_Rail", {"RailPressure": 400.0}, "rail_pressure"),            # 400 MPa > 350 MPa
]


def test_implausible_values_are_rejected_counted_and_never_returned(rig):
    rig.prime(*GOOD)
    base = rig.rej.total
    expected = Counter()
    frames = Counter()
    for name, changes, bad_input in IMPLAUSIBLE:
        got = rig.good(name, **changes)
        assert got == {}, f"{name} {changes}: a signal of a refused frame was returned"
        expected[bad_input] += 1
        frames[name] += 1
        # a good frame in between: the rate check must not reject the return to normal
        back = rig.good(name)
        assert set(back) == INPUTS_OF[name], f"{name}: good frame after {changes} not accepted: {back}"
    assert rig.rej.total - base == len(IMPLAUSIBLE)  # one count per refused signal, as before
    assert rig.rej.by_reason["range"] == len(IMPLAUSIBLE)
    for name, n in expected.items():
        assert rig.rej.by_input[name] == n
    assert rig.rej.implausible_frames == frames  # and one per refused frame, by message
    assert rig.rej.implausible_frames_total == len(IMPLAUSIBLE)
    assert rig.codec.unknown_frames == 0


def test_two_implausible_signals_count_each_signal_and_the_frame_once(rig):
    rig.prime("ECU_Intake")
    got = rig.good("ECU_Intake", IntakePressure=650.0, IntakeO2=0.30)
    assert got == {}
    assert rig.rej.by_input["intake_pressure"] == 1 and rig.rej.by_input["intake_o2"] == 1
    assert rig.rej.by_reason["range"] == 2
    assert rig.rej.implausible_frames == Counter({"ECU_Intake": 1})
    # the refused frame moved no baseline: the next good frame is compared with the last delivered one
    assert rig.good("ECU_Intake")["intake_pressure"] == pytest.approx(135e3)


def test_wrong_dlc_is_rejected_before_e2e(rig):
    rig.prime("ECU_Intake", "ECU_Engine")
    for name, length in (("ECU_Intake", 7), ("ECU_Intake", 0), ("ECU_Engine", 6)):
        full = rig.ff.payload(name, GOOD[name], counter=rig.next_counter(name))  # counter not consumed
        msg = rig.ff.frame(name, {}, data=full[:length])
        assert rig.send(msg) == {}
    # the E2E checker never saw them: the next counters are in sequence and accepted
    assert set(rig.good("ECU_Intake")) == INPUTS_OF["ECU_Intake"]
    assert set(rig.good("ECU_Engine")) == INPUTS_OF["ECU_Engine"]
    assert rig.rej.by_reason["dlc"] == 3
    assert rig.rej.by_input["ECU_Intake"] == STARTUP + 2
    assert rig.rej.by_input["ECU_Engine"] == STARTUP + 1
    assert rig.rej.total == 2 * STARTUP + 3


def _with_spacing(rig, name, n=5):
    for _ in range(n):
        assert set(rig.good(name)) == INPUTS_OF[name]


def test_bad_crc_wrong_data_id_repeated_and_wrong_sequence(rig):
    rig.prime("ECU_Intake", "ECU_Rail")
    ff = rig.ff
    name = "ECU_Intake"
    layout = layout_from_message(ff.message(name))

    # 1. CRC byte flipped
    data = bytearray(ff.payload(name, GOOD[name], counter=rig.next_counter(name)))
    data[0] ^= 0x01
    assert rig.send(ff.frame(name, {}, data=bytes(data))) == {}
    _with_spacing(rig, name)
    # 2. a data bit flipped after protection (MAP raw value changes: must not get through)
    data = bytearray(ff.payload(name, GOOD[name], counter=rig.next_counter(name)))
    data[3] ^= 0x40
    assert rig.send(ff.frame(name, {}, data=bytes(data))) == {}
    _with_spacing(rig, name)
    # 3. a frame protected for another data ID (ECU_Rail's payload on ECU_Intake's ID)
    foreign = ff.payload("ECU_Rail", GOOD["ECU_Rail"], counter=rig.next_counter(name))
    assert compute_crc(layout, foreign) != foreign[0]
    assert rig.send(ff.frame(name, {}, data=foreign)) == {}
    _with_spacing(rig, name)
    assert rig.rej.by_reason["e2e_crc"] == 3

    # 4. the same counter twice (a replayed or stuck frame)
    last = ff.frame(name, GOOD[name])
    assert set(rig.send(last)) == INPUTS_OF[name]
    replay = ff.frame(name, {}, data=bytes(last.data))
    assert rig.send(replay) == {}
    _with_spacing(rig, name)
    assert rig.rej.by_reason["e2e_repeated"] == 1

    # 5. counter jumps by 6 (beyond the allowed loss), then the checker resynchronises
    c = rig.next_counter(name)
    jump = (c + 6) % 15
    assert rig.send(ff.frame(name, GOOD[name], counter=jump)) == {}
    ff.counters[name] = (jump + 1) % 15
    _with_spacing(rig, name)
    # 6. counter value 15 (never valid in profile 1)
    raw = bytearray(ff.payload(name, GOOD[name], counter=rig.next_counter(name)))
    raw[layout.counter_byte] = (raw[layout.counter_byte] & 0xF0) | COUNTER_INVALID
    raw[layout.crc_byte] = compute_crc(layout, raw)
    assert rig.send(ff.frame(name, {}, data=bytes(raw))) == {}
    _with_spacing(rig, name)
    assert rig.rej.by_reason["e2e_sequence"] == 2

    # 7. one lost frame is tolerated (OK_SOME_LOST): accepted
    ff.counters[name] = (rig.next_counter(name) + 1) % 15
    assert set(rig.good(name)) == INPUTS_OF[name]

    assert rig.rej.by_input[name] == STARTUP + 6
    assert rig.rej.by_input["ECU_Rail"] == STARTUP  # untouched message
    assert rig.rej.total == 2 * STARTUP + 6
    assert rig.codec.e2e_trusted()[name]


def test_e2e_state_machine_distrusts_a_message_after_repeated_crc_errors(rig):
    rig.prime("ECU_Intake")
    ff, name = rig.ff, "ECU_Intake"
    for _ in range(3):
        data = bytearray(ff.payload(name, GOOD[name]))  # counters advance: frames "sent" but corrupted
        data[5] ^= 0x10
        assert rig.send(ff.frame(name, {}, data=bytes(data))) == {}
    assert not rig.codec.e2e_trusted()[name]
    # window of 5 with 3 errors: the next 4 good frames are still refused, the 5th is trusted again
    got = [rig.good(name) for _ in range(5)]
    assert [bool(g) for g in got] == [False, False, False, False, True]
    assert rig.codec.e2e_trusted()[name]
    assert rig.rej.by_reason == Counter({"e2e_crc": 3, "e2e_not_trusted": STARTUP + 4})
    assert rig.rej.by_input[name] == STARTUP + 7


def test_rate_jumps_are_rejected_and_a_real_step_is_accepted(rig):
    rig.prime("ECU_Intake")
    name = "ECU_Intake"
    # isolated spikes: 135 -> 200 kPa in 10 ms is 6.5 MPa/s > 2 MPa/s
    for _ in range(3):
        got = rig.good(name, IntakePressure=200.0)
        assert got == {}  # the spike refuses the whole frame
        back = rig.good(name)
        assert back["intake_pressure"] == pytest.approx(135e3)
    assert rig.rej.by_reason["rate"] == 3
    # a slow ramp within the rate limit (1.5 MPa/s) is fine
    for i in range(1, 6):
        got = rig.good(name, IntakePressure=135.0 + 15.0 * i)
        assert got["intake_pressure"] == pytest.approx((135.0 + 15.0 * i) * 1e3)
    assert rig.rej.by_reason["rate"] == 3
    # a real step (the new level persists): refused RATE_RESYNC - 1 times, then accepted
    seen = [rig.good(name, IntakePressure=300.0).get("intake_pressure") for _ in range(RATE_RESYNC + 2)]
    assert seen[:RATE_RESYNC - 1] == [None] * (RATE_RESYNC - 1)
    assert all(v == pytest.approx(300e3) for v in seen[RATE_RESYNC - 1:])
    assert rig.rej.by_reason["rate"] == 3 + RATE_RESYNC - 1
    assert rig.rej.by_input["intake_pressure"] == 3 + RATE_RESYNC - 1
    # temperature has its own rate limit (200 K/s): +10 K in 10 ms is refused, and the frame with it
    got = rig.good(name, IntakePressure=300.0, IntakeTemp=56.85)
    assert got == {}
    assert rig.rej.by_input["intake_temp"] == 1
    assert rig.rej.total == STARTUP + 3 + RATE_RESYNC - 1 + 1
    assert rig.rej.implausible_frames["ECU_Intake"] == 3 + RATE_RESYNC - 1 + 1


def test_rate_resync_with_a_refused_frame_on_the_resync_frame(rig):
    """A persisting step of one signal whose RATE_RESYNC-th frame is refused for another signal:
    nothing of that frame is delivered, and the step is accepted on the next frame (its run of
    jumps continues, the baseline did not move)."""
    rig.prime("ECU_Intake")
    name = "ECU_Intake"
    for _ in range(RATE_RESYNC - 1):
        assert rig.good(name, IntakePressure=300.0) == {}
    assert rig.good(name, IntakePressure=300.0, IntakeO2=0.30) == {}  # O2 out of range
    got = rig.good(name, IntakePressure=300.0)
    assert got["intake_pressure"] == pytest.approx(300e3) and set(got) == INPUTS_OF[name]
    assert rig.good(name, IntakePressure=300.0)["intake_pressure"] == pytest.approx(300e3)
    assert rig.rej.by_reason["rate"] == RATE_RESYNC - 1 and rig.rej.by_reason["range"] == 1


def test_a_normal_value_in_a_refused_frame_ends_a_run_of_jumps(rig):
    """Spike, back to normal (frame refused for another signal), spike, spike: the spikes are not a
    persisting level, so none of them is accepted (RATE_RESYNC = 3 would be reached if the refused
    frame's normal value did not end the run)."""
    assert RATE_RESYNC == 3
    rig.prime("ECU_Intake")
    name = "ECU_Intake"
    # +165 kPa: beyond 2 MPa/s even against the baseline 40 ms back (refused frames do not move it)
    assert rig.good(name, IntakePressure=300.0) == {}
    assert rig.good(name, IntakeO2=0.30) == {}  # pressure normal, O2 out of range
    assert rig.good(name, IntakePressure=300.0) == {}
    assert rig.good(name, IntakePressure=300.0) == {}
    assert rig.rej.by_reason["rate"] == 3
    assert rig.good(name)["intake_pressure"] == pytest.approx(135e3)


def test_unknown_error_and_remote_frames_are_not_rejections(rig):
    rig.prime("ECU_Intake")
    base = rig.rej.total
    ff = rig.ff
    assert rig.send(ff.frame("RC_Status", {"LearnState": 1})) == {}  # in the DBC, not subscribed
    assert rig.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8))) == {}
    assert rig.send(can.Message(arbitration_id=0xC2, is_extended_id=True, data=bytes(8))) == {}  # 29-bit 0xC2
    assert rig.codec.unknown_frames == 3
    assert rig.send(can.Message(arbitration_id=0xC2, is_error_frame=True, data=bytes(8))) == {}
    assert rig.send(can.Message(arbitration_id=0xC2, is_remote_frame=True, dlc=8)) == {}
    assert rig.rej.total == base
    assert set(rig.good("ECU_Intake")) == INPUTS_OF["ECU_Intake"]  # the E2E sequence is undisturbed


def test_counter_wrap_comes_from_the_dbc_signal(rig):
    assert rig.codec.counter_wrap() == 65536  # ECU_Engine.CycleCounter: 16 bit, raw
    assert rig.codec.counter_wrap("lambda_state") == 16  # LAMBDA_Status.SensorState: 4 bit, raw
    assert rig.codec.counter_wrap("engine_speed") is None  # scaled (0.25 rpm/bit)
    assert rig.codec.counter_wrap("no_such_input") is None
