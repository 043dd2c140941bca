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
