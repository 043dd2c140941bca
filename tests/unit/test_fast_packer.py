"""FastPacker (the output frames' strict encoder) against cantools ``Message.encode(strict=True)``:
same bytes for every in-range value, the same refusals for out-of-range and non-finite values,
and cantools where it does not apply (multiplexed messages)."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railcal.codec.outputs import EncodeRangeError, FastPacker, FrameEncoder

ROOT = Path(__file__).resolve().parents[2]
BENCH = cantools.database.load_file(str(ROOT / "dbc" / "railcal.dbc"), strict=True)
OTHER = cantools.database.load_file(str(ROOT / "tests" / "data" / "other_ecu.dbc"), strict=True)
PLAIN = [BENCH.get_message_by_name("RC_Theta"), BENCH.get_message_by_name("RC_Status"),
         OTHER.get_message_by_name("EMS_FuelSystem"),  # Motorola signals
         OTHER.get_message_by_name("CAL_FuelCorr"), OTHER.get_message_by_name("EEC1")]


def values_for(message):
    """In-range physical values of every signal of ``message``, on the signal's raw grid."""
    parts = {}
    for s in message.signals:
        raw_lo, raw_hi = ((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed
                          else (0, (1 << s.length) - 1))
        lo = s.minimum if s.minimum is not None else s.offset + s.scale * raw_lo
        hi = s.maximum if s.maximum is not None else s.offset + s.scale * raw_hi
        k_lo, k_hi = math.ceil((lo - s.offset) / s.scale - 1e-9), math.floor((hi - s.offset) / s.scale + 1e-9)
        k_lo, k_hi = max(k_lo, raw_lo), min(k_hi, raw_hi)
        parts[s.name] = st.integers(k_lo, k_hi).map(lambda k, s=s: s.offset + s.scale * k)
    return st.fixed_dictionaries(parts)


@pytest.mark.parametrize("message", PLAIN, ids=lambda m: m.name)
def test_packer_is_built_for_plain_messages(message):
    assert FastPacker.build(message) is not None


def test_multiplexed_message_falls_back_to_cantools():
    m = OTHER.get_message_by_name("SENS_Mux")
    assert m.is_multiplexed() and FastPacker.build(m) is None
    assert FrameEncoder(m).packer is None


@pytest.mark.parametrize("message", PLAIN, ids=lambda m: m.name)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_same_bytes_as_cantools_strict(message, data):
    vals = data.draw(values_for(message))
    try:
        ref = message.encode(vals, scaling=True, strict=True)
    except cantools.database.errors.EncodeError:
        # the grid value rounds outside the physical range: the packer must refuse it too
        with pytest.raises(EncodeRangeError):
            FastPacker.build(message).pack(vals)
        return
    assert FastPacker.build(message).pack(vals) == bytes(ref)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 6.6, -0.0001])
def test_out_of_range_theta_is_refused_like_cantools(bad):
    m = BENCH.get_message_by_name("RC_Theta")
    vals = {s.name: 0 for s in m.signals} | {"Theta": bad}
    with pytest.raises((ValueError, OverflowError, cantools.database.EncodeError)):  # nan, +-inf, range
        m.encode(vals, scaling=True, strict=True)
    with pytest.raises(EncodeRangeError, match="Theta"):
        FastPacker.build(m).pack(vals)


def test_signed_value_fits_its_bits():
    m = BENCH.get_message_by_name("RC_Status")
    p = FastPacker.build(m)
    base = {s.name: 0 for s in m.signals}
    for err in (-0.32768, -0.00001, 0.0, 0.32767):
        assert p.pack(base | {"LastError": err}) == m.encode(base | {"LastError": err}, scaling=True, strict=True)
    with pytest.raises(EncodeRangeError):
        p.pack(base | {"LastError": 0.32768})


def test_frame_encoder_refuses_unknown_signals_like_cantools():
    enc = FrameEncoder(BENCH.get_message_by_name("RC_Status"))
    with pytest.raises(EncodeRangeError, match="no signal Typo"):
        enc.encode({"LearnState": 1, "Typo": 3})


# SlotEncoder: the per-cycle encoder of the theta routes, against FrameEncoder (dict + FastPacker
# or cantools, then E2EProtector) frame by frame, so counters and CRCs must agree over many frames.

from railcal.codec.e2e import layout_from_message  # noqa: E402
from railcal.codec.outputs import SlotEncoder  # noqa: E402


def slot_cases():
    th = BENCH.get_message_by_name("RC_Theta")
    return [(th, ("Theta", "Cell", "ThetaValid", "CycleRef"), layout_from_message(th)),
            (th, ("Theta",), layout_from_message(th)),  # cell/valid/ref left at 0
            (th, ("Theta", "Cell"), None),  # E2E off: counter and CRC sent as zeros
            (OTHER.get_message_by_name("CAL_FuelCorr"), tuple(s.name for s in
             OTHER.get_message_by_name("CAL_FuelCorr").signals if s.byte_order == "little_endian")[:2], None)]


@pytest.mark.parametrize("message,slots,layout", slot_cases(), ids=lambda x: getattr(x, "name", None) or str(x)[:20])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_slot_encoder_equals_the_frame_encoder_frame_by_frame(message, slots, layout, data):
    grid = values_for(message)
    samples = [tuple(data.draw(grid)[s] for s in slots) for _ in range(3)]
    enc = SlotEncoder.build(message, slots, layout, samples)
    assert enc is not None
    ref = FrameEncoder(message, layout=layout, protect=layout is not None)
    for _ in range(20):  # more than one E2E counter period
        vals = data.draw(grid)
        got = enc.pack(*(vals[s] for s in slots))
        assert got == bytes(ref.encode({s: vals[s] for s in slots}).data)


def test_slot_encoder_refuses_what_the_frame_encoder_refuses():
    th = BENCH.get_message_by_name("RC_Theta")
    slots = ("Theta", "Cell", "ThetaValid", "CycleRef")
    enc = SlotEncoder(th, slots, layout_from_message(th))
    ref = FrameEncoder(th)
    for bad in ((math.nan, 0, 1, 0), (7.0, 0, 1, 0), (1.0, 256, 1, 0), (1.0, -1, 1, 0), (1.0, 0, 2, 0),
                (1.0, 0, 1, 300), (math.inf, 0, 1, 0)):
        with pytest.raises(EncodeRangeError):
            ref.encode(dict(zip(slots, bad)))
        with pytest.raises(EncodeRangeError):
            enc.pack(*bad)


def test_slot_encoder_is_not_built_for_a_big_endian_slot():
    m = OTHER.get_message_by_name("EMS_FuelSystem")
    big = next(s.name for s in m.signals if s.byte_order == "big_endian")
    assert SlotEncoder.build(m, (big,), None, [(0,)]) is None
