"""What a learned state belongs to (issue 15): a generation of another configuration is set aside
under a readable name, never overwritten, and comes back when the configuration does; state written
before identities existed (tests/data/state-v1, bytes of main 0d762e8's StateStore.save) still
restores when it is consistent with the configuration."""

from __future__ import annotations

import calendar
import json
import re
import shutil
import time
from pathlib import Path

import pytest

from railcal.codec.dbcload import DbcSet
from railcal.codec.routes import build_route
from railcal.config import load_config
from railcal.daemon.state import (
    LOCK_FILE,
    SLOTS,
    LearnedState,
    StateIdentity,
    StateStore,
    decode_state,
    read_set_aside,
    restorable,
    set_aside_files,
)
from railcal.errors import StateError

ROOT = Path(__file__).resolve().parents[2]
LEGACY = ROOT / "tests" / "data" / "state-v1"
BENCH_TOML = ROOT / "dbc" / "railcal-bench.toml"
ENGINE = {"bore_m": 0.098, "stroke_m": 0.106, "cylinders": 8}
UTC = r"\d{8}T\d{6}Z(-\d+)?"


def ident(n: int = 10, speed=(1000.0, 2000.0), fuel=(20.0,), output="RC_Theta.Theta id=0x18FF5001",
          **engine) -> StateIdentity:
    return StateIdentity(n, speed, fuel, output, {**ENGINE, **engine})


def learned(n: int, seq: int, cells=(0, 3, 5)) -> LearnedState:
    return LearnedState(n, {c: [0.001 * (c + 1) + 1e-5 * seq + 1e-4 * i for i in range(n)] for c in cells},
                        {c: seq for c in cells}, {"exhaust_o2": -0.001}, seq=seq)


def files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.name != LOCK_FILE}


def test_identity_of_the_bench_configuration():
    cfg = load_config(BENCH_TOML)
    dbcs = DbcSet.load(cfg.dbc_paths(BENCH_TOML.parent))
    route = build_route(cfg.output, dbcs, (cfg.learning.theta_min, cfg.learning.theta_max))
    a = StateIdentity.from_config(cfg, route.frame_id)
    assert a.cycles_per_iteration == cfg.learning.cycles_per_iteration == 10
    assert a.output == f"RC_Theta.Theta id=0x{route.frame_id:X}"
    assert a.engine["bore_m"] == cfg.engine.bore_m and a.cell_count == cfg.cells.count
    assert StateIdentity.from_dict(json.loads(json.dumps(a.to_dict()))) == a  # survives the file
    assert a.mismatch(LearnedState(10, {0: [0.0] * 10}, identity=a)) is None
    changed = cfg.model_copy(update={"engine": cfg.engine.model_copy(update={"bore_m": 0.1})})
    b = StateIdentity.from_config(changed, route.frame_id)
    assert b.mismatch(LearnedState(10, {0: [0.0] * 10}, identity=a)) == ("engine-bore_m-0.098",
                                                                         "engine.bore_m 0.098, configured 0.1")


def test_save_writes_the_identity_and_refuses_another(tmp_path):
    store = StateStore(tmp_path, ident())
    store.save(learned(10, 1))
    doc = json.loads((tmp_path / SLOTS[1]).read_bytes())
    assert StateIdentity.from_dict(doc["body"]["identity"]) == ident()
    assert decode_state((tmp_path / SLOTS[1]).read_bytes()).identity == ident()
    with pytest.raises(StateError, match="cycles_per_iteration 20 differs from its identity's 10"):
        store.save(learned(20, 2))
    with pytest.raises(StateError, match="identity differs"):
        store.save(LearnedState(10, {0: [0.0] * 10}, seq=3, identity=ident(n=10, output="X.Y")))
    with pytest.raises(StateError, match="cell 7: outside its own 3x2 grid"):
        store.save(learned(10, 4, cells=(0, 7)))
    assert sorted(files(tmp_path)) == [SLOTS[1]]


def test_changing_cycles_per_iteration_and_back_loses_nothing_and_restores_the_old_learning(tmp_path):
    s10 = StateStore(tmp_path, ident(10))
    gens10 = {seq: learned(10, seq) for seq in (1, 2)}
    for st in gens10.values():
        s10.save(st)
    originals = files(tmp_path)

    # N = 20: both generations set aside under readable names, byte for byte, reported
    s20 = StateStore(tmp_path, ident(20))
    rep = s20.load()
    assert rep.state is None and rep.used is None and len(rep.problems) == 2
    assert all("cycles_per_iteration 10, configured 20" in p and "kept aside" in p for p in rep.problems)
    assert all(re.fullmatch(rf"state-[ab]\.json\.other-cycles_per_iteration-10-{UTC}", n) for n in rep.set_aside)
    assert {files(tmp_path)[n] for n in rep.set_aside} == set(originals.values())
    assert not any((tmp_path / s).exists() for s in SLOTS)
    for seq in (1, 2, 3):  # new learning with N = 20 (the daemon starts its sequence anew)
        s20.save(learned(20, seq))
    # what `railcal status` can tell without touching anything: N = 10 learning is kept and would come back
    before = files(tmp_path)
    asides = read_set_aside(tmp_path, ident(10))
    assert files(tmp_path) == before and len(asides) == 2 and all(a.usable for a in asides)
    assert restorable(asides).state.seq == 2 and restorable(read_set_aside(tmp_path, ident(30))) is None

    # back to N = 10: the N = 20 generations go aside, the old N = 10 learning comes back exactly
    rep = StateStore(tmp_path, ident(10)).load()
    assert rep.state is not None and rep.state.seq == 2 and rep.state.cells == gens10[2].cells
    assert rep.state.offsets == gens10[2].offsets and rep.state.iterations == gens10[2].iterations
    assert re.fullmatch(rf"{SLOTS[0]}\.other-cycles_per_iteration-10-{UTC}", rep.used)
    assert len(rep.notes) == 1 and rep.used in rep.notes[0]
    assert len(rep.problems) == 2 and all("cycles_per_iteration 20, configured 10" in p for p in rep.problems)
    s10 = StateStore(tmp_path, ident(10))
    s10.save(learned(10, 3))  # the daemon continues the restored sequence
    again = s10.load()
    assert again.problems == [] and again.notes == [] and again.used == SLOTS[1] and again.state.seq == 3

    # and N = 20 once more: its newest generation (seq 3) comes back
    rep = StateStore(tmp_path, ident(20)).load()
    assert rep.state.seq == 3 and rep.state.cycles_per_iteration == 20 and rep.state.cells == learned(20, 3).cells
    # nothing was ever deleted: 2 (N=10) + 2 (N=20) + 1 (N=10, seq 3) set aside, originals intact
    aside = set_aside_files(tmp_path)
    assert len(aside) == 5
    assert set(originals.values()) <= {(tmp_path / n).read_bytes() for n in aside}


def test_only_the_mismatched_slot_is_set_aside_the_other_restores(tmp_path):
    StateStore(tmp_path, ident(10)).save(learned(10, 3))  # slot b
    StateStore(tmp_path, ident(20)).save(learned(20, 4))  # slot a, newer, other configuration
    rep = StateStore(tmp_path, ident(10)).load()
    assert rep.state.seq == 3 and rep.used == SLOTS[1] and rep.notes == []
    assert len(rep.problems) == 1 and rep.problems[0].startswith(SLOTS[0])
    assert rep.set_aside[0].startswith(f"{SLOTS[0]}.other-cycles_per_iteration-20-")


@pytest.mark.parametrize("changed, tag, words", [
    (ident(speed=(1500.0,)), "grid-3x2", "cell grid 3x2"),
    (ident(fuel=()), "grid-3x2", "configured 3x1"),
    (ident(output="RC_Theta2.Theta id=0x100"), "output-RC_Theta.Theta_id=0x18FF5001",
     "output 'RC_Theta.Theta id=0x18FF5001'"),
    (ident(bore_m=0.1), "engine-bore_m-0.098", "engine.bore_m 0.098, configured 0.1"),
    (ident(cylinders=6), "engine-cylinders-8", "engine.cylinders 8, configured 6"),
])
def test_each_part_of_the_identity_sets_aside(tmp_path, changed, tag, words):
    StateStore(tmp_path, ident()).save(learned(10, 1))
    rep = StateStore(tmp_path, changed).load()
    assert rep.state is None and words in rep.problems[0]
    assert re.fullmatch(rf"{SLOTS[1]}\.other-{re.escape(tag)}-{UTC}", rep.set_aside[0]), rep.set_aside
    assert StateStore(tmp_path, ident()).load().state.seq == 1  # and it comes back


def test_engine_parameters_known_to_one_side_only_do_not_set_aside(tmp_path):
    grid = (10, (1000.0, 2000.0), (20.0,), "o")
    StateStore(tmp_path, StateIdentity(*grid, {"bore_m": 0.098, "retired_param": 3})).save(learned(10, 1))
    rep = StateStore(tmp_path, StateIdentity(*grid, {"bore_m": 0.098, "new_param": 1.5})).load()
    assert rep.problems == [] and rep.state.seq == 1


def test_a_set_aside_name_that_exists_is_never_overwritten(tmp_path):
    StateStore(tmp_path, ident(10)).save(learned(10, 1))
    now = time.time()
    taken = {}
    for t in (now, now + 1, now + 2):  # this second and the next: the move picks one of them
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t))
        for name in (f"{SLOTS[1]}.other-cycles_per_iteration-10-{stamp}",
                     f"{SLOTS[1]}.other-cycles_per_iteration-10-{stamp}-2"):
            (tmp_path / name).write_bytes(name.encode())
            taken[name] = name.encode()
    rep = StateStore(tmp_path, ident(20)).load()
    assert len(rep.set_aside) == 1 and rep.set_aside[0] not in taken
    assert re.fullmatch(rf"{SLOTS[1]}\.other-cycles_per_iteration-10-{UTC}", rep.set_aside[0])
    assert decode_state((tmp_path / rep.set_aside[0]).read_bytes()).seq == 1
    assert all((tmp_path / n).read_bytes() == b for n, b in taken.items())
    stamp = rep.set_aside[0].split("-10-")[1][:16]
    assert abs(calendar.timegm(time.strptime(stamp, "%Y%m%dT%H%M%SZ")) - now) < 3600  # it is UTC


# -- state written before identities (tests/data/state-v1, produced by main 0d762e8) -----------------

def copy_legacy(tmp_path: Path, which: str) -> Path:
    d = tmp_path / which
    shutil.copytree(LEGACY / which, d)
    return d


def test_legacy_files_are_what_the_old_store_wrote():
    for which, seqs in (("grid6", (42, 41)), ("single", (8, 7))):
        for slot, seq in zip(SLOTS, seqs):
            raw = (LEGACY / which / slot).read_bytes()
            doc = json.loads(raw)
            assert "identity" not in doc["body"] and doc["format"] == "railcal-state/1"
            st = decode_state(raw)
            assert st.identity is None and st.seq == seq


def test_upgrade_restores_legacy_state_of_the_same_configuration_exactly(tmp_path):
    d = copy_legacy(tmp_path, "grid6")
    want = json.loads((d / SLOTS[0]).read_bytes())["body"]
    store = StateStore(d, ident(10))  # 3x2 = 6 cells; the legacy cells are 0, 3, 5
    rep = store.load()
    assert rep.problems == [] and rep.notes == [] and rep.used == SLOTS[0] and rep.state.seq == 42
    assert rep.state.cells == {int(k): v for k, v in want["cells"].items()}
    assert rep.state.iterations == {int(k): v for k, v in want["iterations"].items()}
    assert rep.state.offsets == want["offsets"] and rep.state.saved_at == want["saved_at"]
    st = rep.state
    st.seq += 1
    store.save(st)  # seq 43 replaces the legacy seq 41 in slot b, now with an identity
    assert decode_state((d / SLOTS[1]).read_bytes()).identity == ident(10)
    assert store.load().state.seq == 43
    (d / SLOTS[1]).write_bytes(b"torn")
    rep = store.load()  # the legacy generation still serves as the fallback
    assert rep.state.seq == 42 and rep.used == SLOTS[0] and len(rep.problems) == 1


def test_upgrade_of_a_single_cell_bench_with_the_bench_configuration(tmp_path):
    d = copy_legacy(tmp_path, "single")
    cfg = load_config(BENCH_TOML)
    rep = StateStore(d, StateIdentity.from_config(cfg, 0x100)).load()
    assert rep.problems == [] and rep.state.seq == 8 and list(rep.state.cells) == [0]


@pytest.mark.parametrize("expected, tag", [
    (ident(20), "cycles_per_iteration-10"),
    (ident(speed=(1000.0,)), "grid-has-cell-5"),  # 2x2 = 4 cells: cell 5 does not exist
])
def test_legacy_state_inconsistent_with_the_configuration_is_set_aside_and_comes_back(tmp_path, expected, tag):
    d = copy_legacy(tmp_path, "grid6")
    originals = files(d)
    rep = StateStore(d, expected).load()
    assert rep.state is None and len(rep.set_aside) == 2
    assert all(re.fullmatch(rf"state-[ab]\.json\.other-{tag}-{UTC}", n) for n in rep.set_aside)
    assert sorted(files(d)[n] for n in rep.set_aside) == sorted(originals.values())
    assert "cell 5 is outside" in rep.problems[0] if "grid" in tag else "cycles_per_iteration 10" in rep.problems[0]
    back = StateStore(d, ident(10)).load()
    assert back.state.seq == 42 and back.used.startswith(f"{SLOTS[0]}.other-{tag}-")
