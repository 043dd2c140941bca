"""Output routes (railcal.codec.routes): encode and decode are inverse; bounds and forms hold."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from railcal.codec.dbcload import DbcSet
from railcal.codec.routes import MessageRoute, ThetaForm, build_route
from railcal.config import OutputSection
from railcal.errors import ConfigError
from railcal.sim.ecu import bench_dbc_path, bench_route

ROOT = Path(__file__).resolve().parents[2]
TRIM_DBC = ROOT / "dbc" / "j1939-trim.dbc"
BOUNDS = (0.8, 1.25)


def trim_route(**kw) -> MessageRoute:
    out = OutputSection(route="ecu-message", theta_message="INJ_TRIM", theta_signal="InjQtyTrim",
                        theta_form="percent", source_address=0x2A, **kw)
    return build_route(out, DbcSet.load([bench_dbc_path(), TRIM_DBC]), BOUNDS)  # type: ignore[return-value]


def test_bench_route_round_trip_with_e2e_and_cycle_ref():
    r = build_route(OutputSection(), DbcSet.load([bench_dbc_path()]), BOUNDS)
    (frame,) = r.encode(1.1153, 7, True, 0x1234)
    assert frame.arbitration_id == 0x3A0 and not frame.is_extended_id
    rep = bench_route().decode(frame)  # the ECU's side decodes what the daemon's side encodes
    assert rep is not None and rep.theta == pytest.approx(1.1153, abs=1e-4)
    assert (rep.cell, rep.valid, rep.cycle_ref) == (7, True, 0x34)
    bad = bytearray(frame.data)
    bad[2] ^= 0x01
    frame.data = bad
    assert r.decode(frame) is None  # CRC


@pytest.mark.parametrize("theta", [math.nan, math.inf, 0.5, 1.3])
def test_a_wild_theta_is_never_sent(theta):
    r = build_route(OutputSection(), DbcSet.load([bench_dbc_path()]), BOUNDS)
    (frame,) = r.encode(theta, 0, True, 1)
    rep = r.decode(frame)
    assert rep.theta == 1.0 and rep.valid is False and r.refused == 1


def test_ecu_message_route_sends_only_the_trim_signal_with_our_source_address():
    r = trim_route()
    (frame,) = r.encode(1.0815, 3, True, 99)
    assert frame.is_extended_id and frame.arbitration_id == 0x18FF102A  # PGN 0xFF10, SA 0x2A
    assert int.from_bytes(frame.data[:2], "little", signed=True) == 815  # 8.15 % in 0.01 % steps
    assert frame.data[2:] == bytes(6)
    rep = r.decode(frame)
    assert rep.theta == pytest.approx(1.0815) and rep.cell is None and rep.valid is None and rep.cycle_ref is None
    assert r.e2e is False and r.target == "INJ_TRIM.InjQtyTrim"


def test_ecu_message_route_ignores_the_same_pgn_from_another_source():
    r = trim_route()
    (frame,) = r.encode(1.05, 0)
    frame.arbitration_id = 0x18FF1000  # the ECU's own SA 0x00
    assert r.decode(frame) is None


def test_forms():
    assert ThetaForm.named("factor").to_signal(1.2) == 1.2
    assert ThetaForm.named("percent").to_signal(1.2) == pytest.approx(20.0)
    f = ThetaForm.named("scale_offset", 1000.0, -1000.0)  # per mille trim
    assert f.to_theta(f.to_signal(0.93)) == pytest.approx(0.93)
    with pytest.raises(ConfigError, match="theta_scale"):
        ThetaForm.named("scale_offset", 0.0, 0.0)


def test_config_errors_name_the_key():
    dbcs = DbcSet.load([bench_dbc_path(), TRIM_DBC])
    with pytest.raises(ConfigError, match="output.cell_signal: signal 'Cell' is not in INJ_TRIM"):
        build_route(OutputSection(route="ecu-message", theta_message="INJ_TRIM", theta_signal="InjQtyTrim",
                                  theta_form="percent", cell_signal="Cell"), dbcs, BOUNDS)
    with pytest.raises(ConfigError, match="output.e2e: INJ_TRIM has no"):
        trim_route(e2e=True)
    with pytest.raises(ConfigError, match="outside its range"):  # +/-50 % cannot carry theta 1.6
        build_route(OutputSection(route="ecu-message", theta_message="INJ_TRIM", theta_signal="InjQtyTrim",
                                  theta_form="percent"), dbcs, (0.8, 1.6))
    with pytest.raises(ConfigError, match="source_address"):
        build_route(OutputSection(source_address=5), dbcs, BOUNDS)  # RC_Theta is 11-bit


def test_ecu_message_route_needs_its_message_named():
    with pytest.raises(ValueError, match="needs output.theta_message"):
        OutputSection(route="ecu-message")
    # and carries no bench-frame defaults
    o = OutputSection(route="ecu-message", theta_message="INJ_TRIM", theta_signal="InjQtyTrim")
    assert (o.cell_signal, o.valid_signal, o.cycle_ref_signal) == (None, None, None)


@pytest.mark.parametrize("which", ["bench", "trim"])
def test_the_per_cycle_encoder_sends_what_the_reference_encoder_sends(which):
    """MessageRoute.fast (railcal.codec.outputs.SlotEncoder) against the signal-dict FrameEncoder
    path, frame by frame (the E2E counter runs in both), wild thetas and missing cycle refs included."""
    import random

    def make():
        return (build_route(OutputSection(), DbcSet.load([bench_dbc_path()]), BOUNDS) if which == "bench"
                else trim_route())
    fast, ref = make(), make()
    ref.fast = None
    assert fast.fast is not None
    rng = random.Random(7)
    for i in range(3000):
        theta = math.nan if i % 97 == 0 else rng.uniform(0.7, 1.35)
        args = (theta, rng.randrange(0, 40), rng.random() < 0.9, None if i % 11 == 0 else rng.randrange(0, 70000))
        (a,), (b,) = fast.encode(*args), ref.encode(*args)
        assert ((a.arbitration_id, a.is_extended_id, bytes(a.data))
                == (b.arbitration_id, b.is_extended_id, bytes(b.data)))
    assert fast.refused == ref.refused > 0
