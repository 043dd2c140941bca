"""The status layout: one table for code, decoders and docs; RC_Status / RC_Status2 round trips."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from railcal.codec.dbcload import DbcSet
from railcal.codec.status import (
    DOC_BEGIN,
    DOC_END,
    FAULT_TABLE,
    FREEZE_TABLE,
    Fault,
    Freeze,
    StatusCodec,
    StatusValues,
    describe_faults,
    describe_freeze,
    markdown_bit_table,
)
from railcal.sim.ecu import bench_dbc_path

DOC = Path(__file__).resolve().parents[2] / "docs" / "bench-interface.md"


def test_the_doc_table_is_the_code_table():
    text = DOC.read_text(encoding="utf-8")
    a, b = text.index(DOC_BEGIN), text.index(DOC_END) + len(DOC_END)
    assert text[a:b] == markdown_bit_table(), "docs/bench-interface.md: regenerate the status bit table"


def test_every_enum_member_has_a_table_row_and_names_are_unique():
    assert {int(f) for f in Freeze} == set(FREEZE_TABLE)
    assert {int(f) for f in Fault} == set(FAULT_TABLE)
    for table in (FREEZE_TABLE, FAULT_TABLE):
        names = [n for n, _ in table.values()]
        assert len(names) == len(set(names))
    # the reserved names of the wave-2 issues exist
    for name in ("state_save_failed", "foreign_sender", "model_rejects", "xcp_error", "xcp_readback_mismatch",
                 "applied_differs"):
        assert name in describe_faults(0xFFFF)
    assert describe_freeze(1 << 15) == ["bit15"]


@pytest.fixture()
def codec():
    return StatusCodec(DbcSet.load([bench_dbc_path()]), "RC_Status", "RC_Status2")


def test_both_frames_round_trip_and_merge_to_16_bits(codec):
    freeze = int(Freeze.NOT_STEADY | Freeze.FOREIGN_SENDER | Freeze.XCP)
    faults = int(Fault.INPUT_E2E | Fault.STATE_SAVE_FAILED)
    frames = codec.encode(StatusValues("frozen", freeze, faults, 70000, -0.0012, 0.97))
    assert [f.arbitration_id for f in frames] == [0x3A1, 0x3A2]
    assert frames[0].data[2] == freeze & 0xFF and frames[0].data[3] == faults & 0xFF  # the low bytes
    listener = StatusCodec(DbcSet.load([bench_dbc_path()]), "RC_Status", "RC_Status2")
    for t, f in enumerate(frames):
        f.timestamp = 100.0 + t * 0.01
        rep = listener.decode(f)
    assert rep is not None and rep.wide
    assert rep.freeze_reason == freeze and rep.fault_bits == faults
    assert rep.freeze == ["not_steady", "foreign_sender", "xcp"]
    assert rep.iteration == 70000 % 65536 and rep.last_error == pytest.approx(-0.0012)
    assert rep.on_time_share == pytest.approx(0.97)
    # the next RC_Status keeps the high byte learned from RC_Status2
    nxt = codec.encode(StatusValues("frozen", freeze, faults, 1, 0.0))[0]
    nxt.timestamp = 100.1
    assert listener.decode(nxt).freeze_reason == freeze


def test_a_corrupted_status_frame_is_refused_and_counted(codec):
    f = codec.encode(StatusValues("learning", 0, 0, 1, 0.0))[1]
    bad = can.Message(arbitration_id=f.arbitration_id, data=bytes([f.data[0] ^ 1]) + bytes(f.data[1:]),
                      is_extended_id=False)
    assert codec.decode(bad) is None and codec.bad_frames == 1


def test_unmeasured_on_time_share_is_255_and_decodes_as_none(codec):
    f = codec.encode(StatusValues("init", 0, 0, 0, None))[1]
    assert f.data[6] == 255
    assert codec.decode(f).on_time_share is None
