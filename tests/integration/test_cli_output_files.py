"""railcal.fileio on real files: an output is complete or absent, never half-written under its name.

A real small tmpfs filling up (mounted and removed here; skipped with the reason where mount is not
allowed), /dev/full and /dev/null, symlinks, directories, python-can's suffix-picked writers.
"""

from __future__ import annotations

import errno
import os
import stat
import subprocess
import sys
from pathlib import Path

import can
import pytest
from conftest import subprocess_env

from railcal.fileio import StagedOutputs, atomic_open, atomic_path, atomic_write_bytes, atomic_write_text, temp_suffix

RAILCAL = Path(sys.executable).with_name("railcal")


def entries(d: Path) -> list[str]:
    return sorted(os.listdir(d))


def test_write_replace_and_modes(tmp_path):
    target = tmp_path / "summary.json"
    old = os.umask(0o027)
    try:
        atomic_write_text(target, "one\n")
    finally:
        os.umask(old)
    assert target.read_text() == "one\n" and stat.S_IMODE(target.stat().st_mode) == 0o640  # 0666 & ~umask
    target.chmod(0o604)
    atomic_write_bytes(target, b"two\n")
    assert target.read_bytes() == b"two\n" and stat.S_IMODE(target.stat().st_mode) == 0o604  # the replaced file's mode
    assert entries(tmp_path) == ["summary.json"]  # no temporary file left


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "run.csv"
    target.write_text("previous result\n")
    with pytest.raises(ZeroDivisionError):
        with atomic_open(target) as f:
            f.write("half of a new result\n")
            raise ZeroDivisionError("the writer fails half-way")
    assert target.read_text() == "previous result\n" and entries(tmp_path) == ["run.csv"]
    with pytest.raises(OSError) as exc:
        with atomic_path(target) as tmp:
            raise OSError(errno.EIO, "Input/output error", str(tmp))  # a writer's error naming the temporary name
    assert exc.value.filename == str(target) and exc.value.errno == errno.EIO
    assert entries(tmp_path) == ["run.csv"]


def test_bad_targets_name_the_target(tmp_path):
    with pytest.raises(FileNotFoundError) as exc:
        atomic_write_text(tmp_path / "no" / "x.json", "{}")
    assert exc.value.filename == str(tmp_path / "no" / "x.json") and "does not exist" in exc.value.strerror
    with pytest.raises(IsADirectoryError) as exc:
        atomic_write_text(tmp_path, "{}")
    assert exc.value.filename == str(tmp_path)
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError):
        atomic_write_text(tmp_path / "file" / "x.json", "{}")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: a read-only directory is still writable")
        with pytest.raises(PermissionError) as exc:
            atomic_write_text(ro / "x.json", "{}")
        assert exc.value.filename == str(ro / "x.json")
    finally:
        ro.chmod(0o700)


def test_symlink_is_followed_and_kept(tmp_path):
    real = tmp_path / "real.json"
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    atomic_write_text(link, "new")
    assert link.is_symlink() and real.read_text() == "new"
    assert entries(tmp_path) == ["link.json", "real.json"]


def test_devices_are_written_in_place(tmp_path):
    atomic_write_text("/dev/null", "discarded")  # not replaced by a regular file
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(OSError) as exc:
        atomic_write_text("/dev/full", "x" * 10000)
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == "/dev/full"
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)
    with StagedOutputs("/dev/null", "/dev/null") as out:  # a device may take several outputs
        out.write_text("/dev/null", "x")


def test_staged_outputs_are_all_or_nothing(tmp_path):
    a, b, c = tmp_path / "a.csv", tmp_path / "b.png", tmp_path / "c.json"
    with pytest.raises(RuntimeError):
        with StagedOutputs(a, b, None, c) as out:
            out.write_text(a, "rows")
            out.write(b, lambda p: Path(p).write_bytes(b"png"))
            raise RuntimeError("the command failed after two of its three outputs")
    assert entries(tmp_path) == []
    with StagedOutputs(a, b, c) as out:
        for p in (a, b, c):
            out.write_text(p, p.name)
        assert not any(p.exists() for p in (a, b, c))  # nothing under the real names before the end
        assert len(entries(tmp_path)) == 3 and all(n.startswith(".") for n in entries(tmp_path))
    assert [p.read_text() for p in (a, b, c)] == ["a.csv", "b.png", "c.json"]
    d = tmp_path / "d.png"
    with StagedOutputs(d, tmp_path / "e.csv") as out:
        out.write_text(tmp_path / "e.csv", "written")
    assert not d.exists() and (tmp_path / "e.csv").read_text() == "written"  # nothing written, nothing created
    with pytest.raises(OSError) as exc:
        StagedOutputs(a, tmp_path / "." / "a.csv")
    assert "two outputs" in exc.value.strerror and entries(tmp_path) == ["a.csv", "b.png", "c.json", "e.csv"]


@pytest.mark.parametrize("name", ["frames.blf", "frames.asc", "frames.log", "frames.asc.gz", "run.2024.csv"])
def test_temporary_names_keep_the_suffix_writers_choose_by(tmp_path, name):
    target = tmp_path / name
    msgs = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), timestamp=1.0 + i, is_extended_id=False)
            for i in range(5)]
    with atomic_path(target) as tmp:
        assert tmp.name.startswith(".") and tmp.name.endswith(temp_suffix(name)) and tmp.parent == tmp_path
        with can.Logger(str(tmp)) as w:
            for m in msgs:
                w.on_message_received(m)
    assert entries(tmp_path) == [name]
    assert [m.arbitration_id for m in can.LogReader(str(target))] == [m.arbitration_id for m in msgs]


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 64 KiB tmpfs, mounted for the test and removed after it."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,mode=0755", "railcal-fileio", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip() or r.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_a_full_filesystem_keeps_the_previous_result(small_tmpfs):
    target = small_tmpfs / "summary.json"
    atomic_write_text(target, "previous result\n")
    with pytest.raises(OSError) as exc:
        atomic_write_bytes(target, b"x" * 200_000)  # three times the filesystem
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(target)
    assert target.read_text() == "previous result\n" and entries(small_tmpfs) == ["summary.json"]
    with pytest.raises(OSError) as exc:  # a writer that opens the path itself (np.savetxt, savefig, csv)
        with atomic_open(small_tmpfs / "run.csv") as f:
            for _ in range(20_000):
                f.write("1,2,3,4,5,6,7,8,9,10\n")
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(small_tmpfs / "run.csv")
    assert entries(small_tmpfs) == ["summary.json"]


def test_simulate_on_a_full_filesystem_leaves_nothing(small_tmpfs):
    """The command's error is one line naming the file; neither its CSV nor its JSON is left behind."""
    r = subprocess.run([str(RAILCAL), "simulate", "--cycles", "5000", "--csv", str(small_tmpfs / "run.csv"),
                        "--json-file", str(small_tmpfs / "run.json"), "-q"], capture_output=True, text=True,
                       env=subprocess_env(), timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"error: {small_tmpfs / 'run.csv'}: No space left on device", r.stderr
    assert entries(small_tmpfs) == []
