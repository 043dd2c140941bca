"""Output files that are complete or absent: write to a temporary name, then rename.

The protocol, for every file railcal writes as a result (summaries, CSVs, figures, logs):

1. the content goes to a temporary file created exclusively (``O_EXCL``, mode ``0666 & ~umask``, or
   the mode of the file it replaces) in the target's own directory, named ``.NAME~RANDOM.SUFFIX``
   (hidden, and with the target's suffix, so writers that pick a format by suffix -- matplotlib,
   ``can.Logger``, including ``.asc.gz`` -- still do);
2. every ``os.write`` is checked for its length, and the file is ``fsync``-ed;
3. it is renamed over the target (``os.replace``: atomic within one filesystem);
4. the directory is ``fsync``-ed, so the rename itself survives a power cut.

A failure at any step removes the temporary file and leaves the target as it was (absent, or the
previous version): nothing half-written ever carries the name of a result.

Targets that are not regular files are not replaced: an existing character device or FIFO
(``/dev/null``, ``/dev/stdout``, a pipe) is written in place; a directory is refused
(:class:`IsADirectoryError`). A symlink is followed: the file it points to is replaced, the link
stays. Every :class:`OSError` raised here names the target as the user gave it (never the
temporary name), with the errno and reason of the step that failed.

Use :func:`atomic_write_bytes` / :func:`atomic_write_text` for content in memory,
:func:`atomic_path` / :func:`atomic_open` for writers that want a path or a file object, and
:class:`StagedOutputs` for several outputs of one command that are committed together (all
renamed at the end, none if anything failed).
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal, overload

__all__ = ["StagedOutputs", "atomic_open", "atomic_path", "atomic_write_bytes", "atomic_write_text",
           "temp_suffix"]


def temp_suffix(name: str) -> str:
    """The suffix a temporary name keeps: the last one, or the last two before ``.gz`` (``.asc.gz``)."""
    suffixes = Path(name).suffixes
    if len(suffixes) >= 2 and suffixes[-1].lower() == ".gz":
        return "".join(suffixes[-2:])
    return suffixes[-1] if suffixes else ""


def _umask() -> int:
    """The process umask, read without changing it (Linux ``/proc``), else by the set-and-restore idiom."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _named(exc: OSError, target: Path | str) -> OSError:
    """The same error (errno, reason, subclass) naming ``target`` instead of whatever it named."""
    new = OSError(exc.errno, exc.strerror or str(exc), str(target)) if exc.errno else OSError(f"{target}: {exc}")
    new.__cause__ = exc
    return new


@dataclass(slots=True)
class _Stage:
    """One output: the target as given, where it really goes (links followed), the temporary file."""

    target: Path
    final: Path
    temp: Path | None
    """None: the target is a device or FIFO, written in place"""
    written: bool = False
    """something was (or may have been) written to it: only such outputs are renamed into place"""

    @property
    def path(self) -> Path:
        """Where the writer writes."""
        return self.temp if self.temp is not None else self.final

    def owns(self, exc: OSError) -> bool:
        """Whether an error without a file name, or naming the temporary file, is this output's."""
        return exc.filename is None or str(exc.filename) == str(self.path)


def _stage(path: str | Path) -> _Stage:
    """Create the temporary file of one output (so a bad output path fails before any work)."""
    target = Path(path)
    final = Path(os.path.realpath(target))
    try:
        st = os.stat(final)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise _named(exc, target) from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(target))
        if not stat.S_ISREG(st.st_mode):
            return _Stage(target, final, None)
    parent = final.parent
    if not parent.exists():
        raise FileNotFoundError(errno.ENOENT, f"directory {parent} does not exist", str(target))
    if not parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{parent} is not a directory", str(target))
    keep = temp_suffix(final.name)
    stem = final.name[: len(final.name) - len(keep)].replace(".", "_")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{stem}~", suffix=keep, dir=parent)
    except OSError as exc:
        raise _named(exc, target) from None
    try:
        os.fchmod(fd, stat.S_IMODE(st.st_mode) if st is not None else 0o666 & ~_umask())
    except OSError:
        pass  # a filesystem without modes (vfat): the temporary file's own mode stays
    finally:
        os.close(fd)
    return _Stage(target, final, Path(tmp))


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)


def _commit(s: _Stage) -> None:
    """fsync the temporary file, rename it over the target, fsync the directory."""
    if s.temp is None:
        return
    try:
        fd = os.open(s.temp, os.O_RDONLY | os.O_NOFOLLOW)
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise OSError(errno.EINVAL, "the temporary file was replaced by something else", str(s.temp))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(s.temp, s.final)
        _fsync_dir(s.final.parent)
    except OSError as exc:
        _discard(s)
        raise _named(exc, s.target) from None


def _discard(s: _Stage) -> None:
    if s.temp is not None:
        try:
            os.unlink(s.temp)
        except FileNotFoundError:
            pass


def _write_all(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (truncating), checking that every byte was written."""
    fd = os.open(path, os.O_WRONLY | os.O_TRUNC | os.O_CLOEXEC)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            if n <= 0:
                raise OSError(errno.EIO, "write returned 0 bytes")
            view = view[n:]
    finally:
        os.close(fd)
    if os.path.isfile(path) and os.path.getsize(path) != len(data):
        raise OSError(errno.EIO, f"wrote {os.path.getsize(path)} of {len(data)} bytes")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on a normal exit it replaces ``path``, on an exception it is removed.

    For writers that open the file themselves (``savefig``, ``np.savetxt``, ``can.Logger``). An
    :class:`OSError` of the writer that names no file, or the temporary one, is re-raised naming
    ``path``.

    :raises OSError: the directory is missing or not writable, ``path`` is a directory, or any write,
        sync or rename failed (the target is then unchanged).
    """
    s = _stage(path)
    try:
        yield s.path
    except OSError as exc:
        _discard(s)
        if s.owns(exc):
            raise _named(exc, s.target) from None
        raise
    except BaseException:
        _discard(s)
        raise
    _commit(s)


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs) -> Iterator[IO]:
    """``open()`` a temporary file next to ``path`` (text or binary ``mode``, ``"w"``/``"wb"``);
    it replaces ``path`` when the block ends normally, and is removed if it raises.

    :raises ValueError: a mode that does not write a whole new file.
    """
    if mode not in ("w", "wt", "wb"):
        raise ValueError(f"atomic_open writes a new file: mode 'w' or 'wb', not {mode!r}")
    if "b" not in mode:
        kwargs.setdefault("encoding", "utf-8")
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Replace ``path`` with ``data`` (complete or not at all); returns ``path``."""
    with atomic_path(path) as tmp:
        _write_all(tmp, bytes(data))
    return Path(path)


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Replace ``path`` with ``text`` (complete or not at all); returns ``path``."""
    return atomic_write_bytes(path, text.encode(encoding))


class StagedOutputs:
    """The output files of one command, committed together.

    Each path (``None`` is skipped) gets its temporary file when the object is made, so a bad
    output path fails before any work. Write with :meth:`write` / :meth:`write_text`, or hand
    :meth:`path` to a writer; leaving the ``with`` block normally renames every output written to
    into place (one nothing was written to is not created), an exception removes every temporary
    file and no target is touched.

    :param paths: the outputs; the same regular file twice is refused (a device such as
        ``/dev/null`` may take several).
    :raises OSError: as :func:`atomic_path`, naming the output.
    """

    def __init__(self, *paths: str | Path | None) -> None:
        self._stages: dict[Path, _Stage] = {}
        try:
            for p in paths:
                if p is None:
                    continue
                key = Path(p)
                stage = _stage(key)
                if stage.temp is not None and any(s.final == stage.final for s in self._stages.values()):
                    _discard(stage)
                    raise OSError(errno.EINVAL, "given as two outputs of one command", str(key))
                self._stages[key] = stage
        except BaseException:
            self.discard()
            raise

    def __enter__(self) -> StagedOutputs:
        return self

    def __exit__(self, exc_type, exc, tb) -> Literal[False]:
        if exc_type is None:
            self.commit()
            return False
        self.discard()
        return False

    @overload
    def path(self, target: str | Path) -> Path: ...
    @overload
    def path(self, target: None) -> None: ...
    def path(self, target: str | Path | None) -> Path | None:
        """The temporary path standing for ``target`` (None for None); the caller writes it."""
        if target is None:
            return None
        s = self._stages[Path(target)]
        s.written = True
        return s.path

    def write(self, target: str | Path | None, writer: Callable[[Path], object]) -> None:
        """``writer(temporary path)``; its OSErrors name ``target``. Nothing for ``target = None``."""
        if target is None:
            return
        s = self._stages[Path(target)]
        s.written = True
        try:
            writer(s.path)
        except OSError as exc:
            if s.owns(exc):
                raise _named(exc, s.target) from None
            raise

    def write_text(self, target: str | Path | None, text: str, encoding: str = "utf-8") -> None:
        """Write ``text`` as the content of ``target`` (nothing for None)."""
        self.write(target, lambda p: _write_all(p, text.encode(encoding)))

    def commit(self) -> None:
        """Rename every output written to into place (fsync-ed); after a failure the rest are removed."""
        stages = list(self._stages.values())
        self._stages = {}
        for i, s in enumerate(stages):
            try:
                if s.written:
                    _commit(s)
                else:
                    _discard(s)
            except BaseException:
                for rest in stages[i + 1:]:
                    _discard(rest)
                raise

    def discard(self) -> None:
        """Remove every temporary file; no target is touched."""
        for s in self._stages.values():
            _discard(s)
        self._stages = {}
