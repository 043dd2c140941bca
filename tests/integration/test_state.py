"""The two-generation state store (railcal.daemon.state.StateStore) on real files."""

from __future__ import annotations

import json
import os

import pytest

from railcal.daemon.state import SLOTS, LearnedState, StateStore, decode_state, encode_state

N = 10


def state(seq: int, scale: float = 1.0) -> LearnedState:
    cells = {0: [scale * (0.001 * i - 0.003) for i in range(N)], 3: [scale * 0.02] * N}
    return LearnedState(N, cells, {0: 7 * seq, 3: seq}, {"exhaust_o2": -0.001 * seq}, seq=seq)


def save_generations(store: StateStore, *seqs: int) -> dict[int, LearnedState]:
    out = {}
    for seq in seqs:
        st = state(seq, scale=seq)
        store.save(st)
        out[seq] = st
    return out


def asides(directory) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if ".corrupt-" in p.name)


def test_round_trip_is_exact(tmp_path):
    store = StateStore(tmp_path / "state")  # created on first save
    original = state(1)
    path = store.save(original)
    assert path.name == SLOTS[1]
    report = StateStore(tmp_path / "state").load()
    assert report.problems == [] and report.used == SLOTS[1]
    got = report.state
    assert got.cells == original.cells  # floats survive JSON exactly
    assert got.iterations == original.iterations and got.offsets == original.offsets
    assert got.cycles_per_iteration == N and got.seq == 1
    assert got.saved_at == original.saved_at > 0
    assert oct(os.stat(path).st_mode & 0o777) == oct(0o600)
    assert not list((tmp_path / "state").glob(".*.tmp"))  # no temp file left behind


def test_generations_alternate_and_the_newest_wins(tmp_path):
    store = StateStore(tmp_path)
    written = []
    for seq in range(1, 6):
        written.append(store.save(state(seq, scale=seq)).name)
        report = store.load()
        assert report.state.seq == seq and report.used == written[-1]
        assert report.state.cells == state(seq, scale=seq).cells
    assert written == [SLOTS[1], SLOTS[0], SLOTS[1], SLOTS[0], SLOTS[1]]
    # both slots hold valid generations: the older one is the previous save
    assert decode_state((tmp_path / SLOTS[0]).read_bytes()).seq == 4
    assert decode_state((tmp_path / SLOTS[1]).read_bytes()).seq == 5


@pytest.mark.parametrize("keep", [0, 1, 50, 200, -1])
def test_truncated_newest_generation_falls_back_to_the_older(tmp_path, keep):
    store = StateStore(tmp_path)
    gens = save_generations(store, 1, 2)  # seq 1 -> state-b, seq 2 -> state-a (newest)
    newest = tmp_path / SLOTS[0]
    raw = newest.read_bytes()
    newest.write_bytes(raw[:keep] if keep >= 0 else raw[:-2])  # -1: only the closing brace lost
    report = store.load()
    assert report.state is not None
    assert report.state.seq == 1 and report.used == SLOTS[1]
    assert report.state.cells == gens[1].cells
    assert len(report.problems) == 1 and SLOTS[0] in report.problems[0]
    assert not newest.exists()
    aside = asides(tmp_path)
    assert len(aside) == 1 and aside[0].startswith(SLOTS[0] + ".corrupt-")
    assert (tmp_path / aside[0]).read_bytes() == (raw[:keep] if keep >= 0 else raw[:-2])  # kept, not deleted
    assert aside[0] in report.problems[0]
    # the next load is clean and still gets the older generation
    again = store.load()
    assert again.problems == [] and again.state.seq == 1


def test_a_bit_flip_anywhere_in_the_newest_generation_is_detected(tmp_path):
    store = StateStore(tmp_path)
    gens = save_generations(store, 1, 2)
    newest = tmp_path / SLOTS[0]
    raw = newest.read_bytes()
    harmless = 0
    for pos in range(len(raw)):
        for bit in (0, 2, 5, 7):
            flipped = bytearray(raw)
            flipped[pos] ^= 1 << bit
            newest.write_bytes(bytes(flipped))
            report = store.load()
            where = f"byte {pos} ({chr(raw[pos])!r}) bit {bit}"
            if report.state is not None and report.state.seq == 2:
                # accepted: only if it means exactly what was saved (e.g. the 17th digit of saved_at, which
                # parses to the same double); then it is not corrupt
                assert report.problems == [], where
                assert report.state == gens[2], where
                flipped_text = bytes(flipped).decode("ascii")
                assert json.loads(flipped_text)["body"] == gens[2].body(), where
                harmless += 1
                continue
            assert report.state is not None and report.state.seq == 1, where
            assert report.state.cells == gens[1].cells, where
            assert len(report.problems) == 1 and SLOTS[0] in report.problems[0], where
            assert not newest.exists(), where
            for name in asides(tmp_path):
                (tmp_path / name).unlink()
    assert harmless <= 4  # at most a last-digit flip of a float or two


def test_flipped_value_in_the_body_is_a_checksum_mismatch(tmp_path):
    store = StateStore(tmp_path)
    save_generations(store, 1, 2)
    newest = tmp_path / SLOTS[0]
    doc = json.loads(newest.read_bytes())
    doc["body"]["cells"]["0"][3] += 1e-9  # well-formed JSON, plausible value, wrong checksum
    newest.write_text(json.dumps(doc))
    report = store.load()
    assert report.state.seq == 1
    assert "checksum" in report.problems[0]


def test_no_valid_generation_gives_no_state_and_reports_both(tmp_path):
    store = StateStore(tmp_path)
    save_generations(store, 1, 2)
    (tmp_path / SLOTS[0]).write_bytes(b"")
    raw = bytearray((tmp_path / SLOTS[1]).read_bytes())
    raw[len(raw) // 2] ^= 0x04
    (tmp_path / SLOTS[1]).write_bytes(bytes(raw))
    report = store.load()
    assert report.state is None and report.used is None
    assert len(report.problems) == 2
    assert any(SLOTS[0] in p for p in report.problems) and any(SLOTS[1] in p for p in report.problems)
    assert len(asides(tmp_path)) == 2
    assert not (tmp_path / SLOTS[0]).exists() and not (tmp_path / SLOTS[1]).exists()
    # nothing at all: no state, no problem
    assert StateStore(tmp_path / "empty").load().state is None
    assert StateStore(tmp_path / "empty").load().problems == []


def test_wrong_pattern_length_or_format_is_invalid(tmp_path):
    store = StateStore(tmp_path)
    save_generations(store, 1)
    bad = state(2)
    bad.cells[0] = bad.cells[0][:-1]  # 9 values, 10 cycles per iteration: checksum is right, content is not
    (tmp_path / SLOTS[0]).write_bytes(encode_state(bad))
    report = store.load()
    assert report.state.seq == 1 and "pattern" in report.problems[0]
    doc = json.loads(encode_state(state(4)))
    doc["format"] = "railcal-state/0"
    (tmp_path / SLOTS[0]).write_text(json.dumps(doc))
    report = store.load()
    assert report.state.seq == 1 and "format" in report.problems[0]


def test_save_into_an_unwritable_place_raises_state_error(tmp_path):
    from railcal.errors import StateError

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(StateError):
        StateStore(blocker / "state").save(state(1))


@pytest.mark.parametrize("content", [b"[]\n", b"null\n"])
def test_newest_generation_that_is_not_a_json_object(tmp_path, content):
    store = StateStore(tmp_path)
    save_generations(store, 1, 2)
    (tmp_path / SLOTS[0]).write_bytes(content)
    report = store.load()
    assert report.state is not None and report.state.seq == 1
    assert len(report.problems) == 1 and len(asides(tmp_path)) == 1
