"""The two-generation state store (railcal.daemon.state.StateStore) on real files."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import stat
import threading

import pytest

from railcal.daemon.state import (
    DTHETA_RANGE,
    OFFSET_LIMIT,
    SLOTS,
    LearnedState,
    StateIdentity,
    StateStore,
    decode_state,
    encode_state,
    newest,
    read_generations,
    set_aside_files,
)
from railcal.errors import RailcalError, StateError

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


# -- issue 15: what is found in a slot's place, the temp file, validation, the failure counters ------

def forge(body: dict, fmt: str = "railcal-state/1") -> bytes:
    """A generation with a correct checksum over whatever body (the canonical form written out here)."""
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    return json.dumps({"format": fmt, "sha256": hashlib.sha256(canonical).hexdigest(), "body": body}).encode()


def never_blocks(fn, fifo=None):
    """Run ``fn``; if it blocks on ``fifo`` (opened for reading without O_NONBLOCK), a writer is
    attached after 60 s so the test fails with a message instead of hanging the suite."""
    out, rescued = {}, []
    t = threading.Thread(target=lambda: out.update(v=fn()), daemon=True)
    t.start()
    t.join(60)
    if t.is_alive() and fifo is not None:
        rescued.append(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        t.join(10)
    for fd in rescued:
        os.close(fd)
    assert not rescued, "blocked on the FIFO"
    assert not t.is_alive()
    return out["v"]


def make_special(path, kind: str, victim=None):
    if kind == "symlink":
        os.symlink(victim, path)
    elif kind == "directory":
        path.mkdir()
        (path / "inside").write_text("kept")
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "socket":
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        s.close()
    elif kind == "device":
        try:
            os.mknod(path, 0o600 | stat.S_IFCHR, os.makedev(1, 3))  # like /dev/null
        except PermissionError:
            pytest.skip("mknod of a character device needs CAP_MKNOD")


@pytest.mark.parametrize("kind", ["symlink", "directory", "fifo", "socket", "device"])
def test_non_regular_newest_slot_is_refused_without_blocking_and_moved_aside(tmp_path, kind):
    store = StateStore(tmp_path)
    gens = save_generations(store, 1, 2)
    newest_slot = tmp_path / SLOTS[0]
    victim = tmp_path / "victim.json"
    newest_slot.replace(victim)  # a valid generation, reachable only through the symlink
    victim_bytes = victim.read_bytes()
    make_special(newest_slot, kind, victim)
    # the read-only reader first: reports, moves nothing, does not block
    before = sorted(p.name for p in tmp_path.iterdir())
    infos = never_blocks(lambda: read_generations(tmp_path), newest_slot if kind == "fifo" else None)
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert infos[0].name == SLOTS[0] and infos[0].kind == kind and not infos[0].valid
    assert "not a regular file" in infos[0].problem
    assert newest(infos).state.seq == 1
    report = never_blocks(lambda: StateStore(tmp_path).load(), newest_slot if kind == "fifo" else None)
    assert report.state.seq == 1 and report.state.cells == gens[1].cells
    assert len(report.problems) == 1 and SLOTS[0] in report.problems[0] and "not a regular file" in report.problems[0]
    aside = [n for n in set_aside_files(tmp_path) if ".refused-" in n]
    assert aside == report.set_aside and aside[0].startswith(f"{SLOTS[0]}.refused-{kind}-")
    moved = tmp_path / aside[0]
    assert moved.is_symlink() if kind == "symlink" else stat.S_IFMT(moved.lstat().st_mode) != stat.S_IFREG
    if kind == "directory":
        assert (moved / "inside").read_text() == "kept"
    assert victim.read_bytes() == victim_bytes  # never written through
    # the slot is free again: the next generation goes there
    store.save(state(3, scale=3))
    assert StateStore(tmp_path).load().state.seq == 3


@pytest.mark.parametrize("kind", ["directory", "fifo", "symlink"])
def test_save_into_a_slot_occupied_by_a_non_regular_file_moves_it_aside(tmp_path, kind):
    victim = tmp_path / "victim"
    victim.write_text("must not change")
    store = StateStore(tmp_path / "s")
    store.save(state(1))
    make_special(tmp_path / "s" / SLOTS[0], kind, victim)
    store.save(state(2))  # slot 0
    assert victim.read_text() == "must not change"
    assert decode_state((tmp_path / "s" / SLOTS[0]).read_bytes()).seq == 2
    assert any(n.startswith(f"{SLOTS[0]}.refused-{kind}-") for n in set_aside_files(tmp_path / "s"))


def test_planted_symlink_as_temp_file_is_not_followed(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    d = tmp_path / "s"
    store = StateStore(d)
    store.save(state(2))  # slot a
    tmp = d / f".{SLOTS[1]}.tmp"
    os.symlink(victim, tmp)
    with pytest.raises(StateError) as exc:
        store.save(state(3))  # would write slot b through the temp file
    assert str(tmp) in str(exc.value) and "symlink" in str(exc.value)
    assert victim.read_text() == "precious" and tmp.is_symlink()
    assert not (d / SLOTS[1]).exists() and StateStore(d).load().state.seq == 2
    assert store.failing and store.last_error == str(exc.value)
    # a dangling one too (O_CREAT alone would create its target)
    tmp.unlink()
    os.symlink(tmp_path / "would-be-created", tmp)
    with pytest.raises(StateError):
        store.save(state(5))
    assert not (tmp_path / "would-be-created").exists()


def test_stale_temp_of_our_own_is_removed_and_the_save_goes_through(tmp_path):
    store = StateStore(tmp_path)
    tmp = tmp_path / f".{SLOTS[1]}.tmp"
    tmp.write_bytes(b'{"half a generation, left by kill -9')
    store.save(state(1))
    assert not tmp.exists() and store.stale_temps_removed == 1
    assert StateStore(tmp_path).load().state.seq == 1


def test_temp_path_that_is_a_directory_or_foreign_file_is_refused(tmp_path):
    store = StateStore(tmp_path)
    (tmp_path / f".{SLOTS[1]}.tmp").mkdir()
    with pytest.raises(StateError, match="directory"):
        store.save(state(1))
    if os.geteuid() != 0:
        pytest.skip("giving a file to another uid needs root")
    foreign = tmp_path / f".{SLOTS[0]}.tmp"
    foreign.write_text("someone else's")
    os.chown(foreign, 4242, 4242)
    with pytest.raises(StateError, match="uid 4242"):
        store.save(state(2))
    assert foreign.read_text() == "someone else's"


def base_body(**over) -> dict:
    b = state(2).body()
    b["saved_at"] = 1.7e9
    b.update(over)
    return b


def cells_with(cell: str, values) -> dict:
    return {"0": [0.01] * N, cell: values}


BAD_BODIES = {
    "nan pattern": (base_body(cells=cells_with("3", [float("nan")] * N)), "cell 3 value 0: dtheta nan is not finite"),
    "inf pattern": (base_body(cells=cells_with("3", [0.0] * (N - 1) + [float("inf")])), "cell 3 value 9: dtheta inf"),
    "dtheta too big": (base_body(cells=cells_with("3", [1e6] * N)), "cell 3 value 0: dtheta 1000000.0 outside"),
    "theta <= 0": (base_body(cells=cells_with("3", [-1.0] * N)), "cell 3 value 0: dtheta -1.0 outside"),
    "string value": (base_body(cells=cells_with("3", ["0.1"] * N)), "cell 3 value 0: number expected"),
    "bool value": (base_body(cells=cells_with("3", [True] * N)), "cell 3 value 0: number expected"),
    "short pattern": (base_body(cells=cells_with("3", [0.0] * (N - 1))), "cell 3: pattern must have 10 values"),
    "negative cell": (base_body(cells=cells_with("-1", [0.0] * N)), "'-1' is not a cell number"),
    "padded cell": (base_body(cells=cells_with("03", [0.0] * N)), "'03' is not a cell number"),
    "named cell": (base_body(cells=cells_with("idle", [0.0] * N)), "'idle' is not a cell number"),
    "nan offset": (base_body(offsets={"exhaust_o2": float("nan")}), "offset exhaust_o2: nan is not a finite number"),
    "huge offset": (base_body(offsets={"intake_o2": 0.5}), "offset intake_o2: 0.5 beyond"),
    "unknown offset": (base_body(offsets={"rail_pressure": 0.0}), "offset 'rail_pressure': unknown sensor"),
    "negative iterations": (base_body(iterations={"0": -3}), "iterations of cell 0: integer >= 0 expected"),
    "iterations of no cell": (base_body(iterations={"7": 1}), "iterations of cell 7: no pattern"),
    "nan saved_at": (base_body(saved_at=float("nan")), "saved_at"),
    "float seq": (base_body(seq=2.5), "seq: integer"),
    "zero cycles": (base_body(cycles_per_iteration=0, cells={}), "cycles_per_iteration: integer >= 1"),
    "cell outside own grid": (base_body(cells=cells_with("6", [0.0] * N),
                                        identity=StateIdentity(N, (1000.0,), (20.0,)).to_dict()),
                              "cell 6: outside its own 2x2 grid of 4 cells"),
    "identity disagrees": (base_body(identity=StateIdentity(20).to_dict()), "differs from its identity's 20"),
    "malformed identity": (base_body(identity={"cycles_per_iteration": 10, "speed_edges_rpm": [2000, 1000]}),
                           "identity.speed_edges_rpm: edges must be strictly increasing"),
}


@pytest.mark.parametrize("case", sorted(BAD_BODIES))
def test_checksummed_but_unrestorable_values_are_refused_with_a_named_problem(tmp_path, case):
    body, problem = BAD_BODIES[case]
    store = StateStore(tmp_path)
    gens = save_generations(store, 1)
    (tmp_path / SLOTS[0]).write_bytes(forge(body))
    report = store.load()
    assert report.state is not None and report.state.seq == 1 and report.state.cells == gens[1].cells
    assert len(report.problems) == 1 and report.problems[0].startswith(f"{SLOTS[0]}: ")
    assert problem in report.problems[0], report.problems[0]
    with pytest.raises(ValueError, match="cell|offset|iterations|saved_at|seq|cycles|identity"):
        decode_state(forge(body))


def test_forged_format_matches_what_the_store_writes(tmp_path):
    """The test's canonical form is the store's: a forged valid body is accepted."""
    (tmp_path / SLOTS[0]).write_bytes(forge(base_body()))
    assert StateStore(tmp_path).load().state.cells == state(2).cells


def test_deeply_nested_json_is_a_problem_not_a_crash(tmp_path):
    store = StateStore(tmp_path)
    save_generations(store, 1)
    (tmp_path / SLOTS[0]).write_bytes(b"[" * 100000 + b"]" * 100000)
    report = store.load()
    assert report.state.seq == 1 and "nested" in report.problems[0]
    (tmp_path / SLOTS[0]).write_bytes(b'{"body": ' + b"[" * 100000 + b"]" * 100000 + b"}")
    assert "state-a.json" in store.load().problems[0]


def test_invalid_values_are_never_written(tmp_path):
    store = StateStore(tmp_path)
    store.save(state(1))
    bad = state(2)
    bad.cells[0][4] = float("nan")
    with pytest.raises(StateError, match="cell 0 value 4: dtheta nan"):
        store.save(bad)
    bad = state(4)
    bad.offsets["exhaust_o2"] = 0.2
    with pytest.raises(StateError, match="offset exhaust_o2"):
        store.save(bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == [SLOTS[1]]
    assert store.failures == 2 and store.consecutive_failures == 2 and store.failing


def test_failure_counters_follow_the_saves(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    store = StateStore(blocker / "state")
    assert not store.failing and store.last_error is None
    for seq in (1, 2, 3):
        with pytest.raises(StateError) as exc:
            store.save(state(seq))
        assert isinstance(exc.value, RailcalError) and isinstance(exc.value, OSError)
        assert str(blocker / "state") in str(exc.value)
    assert store.failing and store.consecutive_failures == 3 and store.failures == 3 and store.saves == 0
    assert store.last_error.startswith("cannot save state")
    blocker.unlink()
    blocker.mkdir()
    store.save(state(4))
    assert not store.failing and store.last_error is None and store.failures == 3 and store.saves == 1


def test_read_generations_reports_without_touching_and_raises_for_a_missing_directory(tmp_path):
    store = StateStore(tmp_path)
    save_generations(store, 1, 2)
    (tmp_path / SLOTS[0]).write_bytes(b"null\n")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    infos = read_generations(tmp_path, StateIdentity(N, (1000.0,), (20.0,)))  # 4 cells: 0 and 3 inside
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert [i.name for i in infos] == list(SLOTS)
    assert infos[0].problem.startswith(SLOTS[0]) and not infos[0].valid
    assert infos[1].usable and newest(infos) is infos[1]
    assert "cell 3 is outside the configured 1x1 grid" in read_generations(tmp_path, StateIdentity(N))[1].mismatch
    other = read_generations(tmp_path, StateIdentity(20))
    assert other[1].valid and not other[1].usable and "cycles_per_iteration 10, configured 20" in other[1].mismatch
    assert newest(other) is None
    with pytest.raises(StateError, match="no-such"):
        read_generations(tmp_path / "no-such")


def test_limits_are_what_the_configuration_allows():
    from railcal.settings import LearningSection

    lo, hi = DTHETA_RANGE
    f = LearningSection.model_fields
    assert 1 + lo == 0 == [m.gt for m in f["theta_min"].metadata if hasattr(m, "gt")][0]
    assert 1 + hi == 10 == [m.le for m in f["theta_max"].metadata if hasattr(m, "le")][0]
    assert OFFSET_LIMIT == [m.le for m in f["overrun_max_offset"].metadata if hasattr(m, "le")][0]
