"""Durable learned state: two generations of a checksummed JSON file in a locked directory.

Directory layout (every name fixed; the directory itself may be a symlink, as systemd's
``DynamicUser=`` makes ``/var/lib/railcal``):

=========================================== =========================================================
``state-a.json``, ``state-b.json``          the two generations (:data:`SLOTS`); ``seq`` goes to ``SLOTS[seq % 2]``
``.state-a.json.tmp``, ``.state-b.json.tmp`` a save in progress (a stale one after kill -9 is removed by the next save)
``railcal.lock``                            ``flock``-ed by the daemon that owns the directory; holds its pid
                                            (first line) and the requests it takes (``takes reset-learning=SIGUSR1``)
``<slot>.corrupt-<UTC>``                    a generation that failed verification, byte for byte
``<slot>.other-<what>-<value>-<UTC>``       a valid generation of another configuration (identity mismatch)
``<slot>.refused-<kind>-<UTC>``             a symlink, directory, FIFO, socket or device found in a slot's place
``<slot>.reset-<UTC>``                      learning set aside by ``railcal reset-learning --state-dir`` (no daemon ran)
=========================================== =========================================================

``<UTC>`` is ``YYYYmmddTHHMMSSZ``; a name that exists already gets ``-2``, ``-3``, ...: nothing set
aside is ever overwritten or deleted by railcal.

Write (:meth:`StateStore.save`): the state is validated (what could not be restored is not
written); the temp file is created with ``O_CREAT|O_EXCL|O_NOFOLLOW`` (a planted symlink is never
followed; a stale temp that is a regular file of this user is unlinked first); every ``os.write``
is checked and short writes continued (``ENOSPC`` is a :class:`~railcal.errors.StateError` naming
the file); ``fsync``; size and SHA-256 of the temp file are read back and compared with what was
meant; only then ``rename`` over the *older* generation and ``fsync`` of the directory. A failed
save unlinks its temp file and leaves both generations as they were.

Read (:meth:`StateStore.load`): each slot is ``lstat``-ed, then opened with
``O_NONBLOCK|O_NOFOLLOW`` and ``fstat``-ed, so a symlink, directory, FIFO or device is refused
without blocking and moved aside. A regular file is verified (format, SHA-256 over the canonical
body) and validated (:func:`decode_state`: finite patterns of the right length, dtheta and offsets
within bounds, cell numbers canonical and inside the grid). The newest generation that is valid and
belongs to the expected :class:`StateIdentity` wins.

Identity: a generation written with an identity records the cell grid, ``cycles_per_iteration``,
the theta output (message, signal, frame ID) and the engine section's values. One that does not
match the configured identity is set aside as ``<slot>.other-...`` and reported; the other slot
may still restore. Generations without an identity (written before identities existed, or by a
caller that gives none) restore when consistent with the configuration: same
``cycles_per_iteration`` and every cell inside the grid. Engine parameters are compared on the keys
both sides know, so an upgrade that adds an engine parameter does not set learning aside.

Getting set-aside learning back: configure the daemon as it was (e.g. ``cycles_per_iteration``
back to 10). When no slot holds a generation of the configured identity, :meth:`StateStore.load`
restores the newest ``*.other-*`` file that matches (reported in :attr:`LoadReport.notes`); the
next save writes it into a slot again. By hand: stop the daemon, move the two slot files away and
copy the wanted ``*.other-*`` (or a ``*.corrupt-*`` you have repaired) to ``state-a.json``.

Lock (:meth:`StateStore.lock`): ``flock(LOCK_EX|LOCK_NB)`` on ``railcal.lock``; a second daemon
gets :class:`StateLockedError` naming the directory and the holder's pid. The kernel releases the
lock when the holder dies (kill -9 included), so a stale pid in the file is harmless. The lock is
the store object's: :meth:`~StateStore.unlock`, leaving the ``with`` block or dropping the store
releases it.

Read only (``railcal status``): :func:`read_generations` (both slots, :func:`newest` picks the one
the daemon restores) and :func:`read_set_aside` (the ``*.other-*`` files, :func:`restorable` picks
the one the daemon would restore when no slot is usable) never move, create, lock or block.

Failures: :attr:`StateStore.failing` (the latest save failed), :attr:`~StateStore.last_error`,
:attr:`~StateStore.consecutive_failures`, :attr:`~StateStore.failures` for the daemon's fault bit.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import math
import os
import re
import stat
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from railcal.errors import StateError

FORMAT = "railcal-state/1"
"""Document format. The ``identity`` key of the body is optional, so releases before it read the
new files (and ignore the identity) and this one reads theirs."""
SLOTS = ("state-a.json", "state-b.json")
LOCK_FILE = "railcal.lock"
TEMP_FILES = tuple(f".{s}.tmp" for s in SLOTS)
MAX_STATE_BYTES = 64 * 1024 * 1024
"""Largest generation written or read (a 3000-cell grid at 1000 cycles per iteration fits)."""
DTHETA_RANGE = (-1.0, 9.0)
"""Stored dtheta must satisfy ``-1 < dtheta <= 9``: theta = 1 + dtheta within the widest clamp a
configuration can have (``0 < theta_min``, ``theta_max <= 10``); the configured clamp is applied
on restore by :meth:`railcal.numerics.eilc.Eilc.load_pattern`."""
OFFSET_KEYS = ("exhaust_o2", "intake_o2")
OFFSET_LIMIT = 0.1
"""Largest plausible stored O2 offset, mass fraction (``learning.overrun_max_offset <= 0.1``)."""

_CELL_KEY = re.compile(r"0|[1-9][0-9]{0,8}")
_ASIDE_OTHER = re.compile(r"(state-[ab]\.json)\.other-.+")
_ASIDE_ANY = re.compile(r"state-[ab]\.json\.(other|corrupt|refused|unreadable|reset)-.+")
_PID_WAIT_S = 0.5


class StateLockedError(StateError):
    """Another process holds the state directory's lock (a second daemon on the same directory).

    :ivar directory: the state directory.
    :ivar pid: the holder's pid as written in the lock file, or None if it could not be read.
    """

    def __init__(self, directory: Path, pid: int | None) -> None:
        self.directory = Path(directory)
        self.pid = pid
        who = f"pid {pid}" if pid is not None else "a process whose pid is not recorded"
        super().__init__(f"state directory {directory} is locked by {who} (another railcal daemon "
                         f"uses it); stop that one or give this one another state.directory")
        self.errno = errno.EWOULDBLOCK


def _error(code: int | None, message: str) -> StateError:
    """A :class:`StateError` whose ``str`` is ``message`` and whose ``errno`` is ``code``."""
    exc = StateError(message)
    exc.errno = code
    return exc


def _utc() -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def _kind(mode: int) -> str:
    if stat.S_ISREG(mode):
        return "file"
    if stat.S_ISLNK(mode):
        return "symlink"
    if stat.S_ISDIR(mode):
        return "directory"
    if stat.S_ISFIFO(mode):
        return "fifo"
    if stat.S_ISSOCK(mode):
        return "socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    return "special file"


def _a(kind: str) -> str:
    """``a FIFO``, ``a directory``, ... for messages."""
    return {"fifo": "a FIFO", "file": "a regular file"}.get(kind, f"a {kind}")


def _tag_value(v: Any) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", str(v))[:48]


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# -- identity ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class StateIdentity:
    """What a learned state belongs to; a generation of another identity is never restored.

    :param cycles_per_iteration: N of the learning law (eq 39): the length of each stored pattern.
    :param speed_edges_rpm: ``cells.speed_edges_rpm``.
    :param fuel_edges_mg: ``cells.fuel_edges_mg``.
    :param output: where theta goes, e.g. ``"RC_Theta.Theta id=0x18FF5001"`` (compared as a string).
    :param engine: the engine section's values (compared on the keys both identities have).
    """

    cycles_per_iteration: int
    speed_edges_rpm: tuple[float, ...] = ()
    fuel_edges_mg: tuple[float, ...] = ()
    output: str = ""
    engine: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "speed_edges_rpm", tuple(float(x) for x in self.speed_edges_rpm))
        object.__setattr__(self, "fuel_edges_mg", tuple(float(x) for x in self.fuel_edges_mg))
        object.__setattr__(self, "engine", dict(sorted(dict(self.engine).items())))

    @classmethod
    def from_config(cls, cfg: Any, theta_frame_id: int | None = None) -> "StateIdentity":
        """The identity of a :class:`railcal.config.DaemonConfig`.

        :param theta_frame_id: the theta message's arbitration ID from the DBC (the daemon:
            ``OutputCodec.theta.message.frame_id``); part of :attr:`output`, so give it wherever
            the identity is compared (daemon and ``railcal status``) or nowhere.
        """
        out = f"{cfg.output.theta_message}.{cfg.output.theta_signal}"
        if cfg.output.route == "xcp":  # the characteristic written (XcpRoute.target)
            out = f"xcp:{cfg.output.xcp.characteristic}"
        elif cfg.output.route != "bench":  # bench identities keep the format of the first version
            out = f"{cfg.output.route}:{out}"
        if theta_frame_id is not None:
            out += f" id=0x{int(theta_frame_id):X}"
        return cls(cfg.learning.cycles_per_iteration, tuple(cfg.cells.speed_edges_rpm),
                   tuple(cfg.cells.fuel_edges_mg), out, cfg.engine.model_dump(mode="json"))

    @property
    def cell_count(self) -> int:
        return (len(self.speed_edges_rpm) + 1) * (len(self.fuel_edges_mg) + 1)

    @property
    def grid(self) -> str:
        """``<speed bands>x<fuel bands>``."""
        return f"{len(self.speed_edges_rpm) + 1}x{len(self.fuel_edges_mg) + 1}"

    def to_dict(self) -> dict:
        return {"cycles_per_iteration": self.cycles_per_iteration, "speed_edges_rpm": list(self.speed_edges_rpm),
                "fuel_edges_mg": list(self.fuel_edges_mg), "output": self.output, "engine": dict(self.engine)}

    @classmethod
    def from_dict(cls, d: Any) -> "StateIdentity":
        """:raises ValueError: naming the field that is malformed."""
        if not isinstance(d, dict):
            raise ValueError("identity: JSON object expected")
        n = d.get("cycles_per_iteration")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError(f"identity.cycles_per_iteration: integer >= 1 expected, got {n!r}")
        edges = {}
        for key in ("speed_edges_rpm", "fuel_edges_mg"):
            v = d.get(key, [])
            if not isinstance(v, list) or not all(_number(x) and math.isfinite(x) for x in v):
                raise ValueError(f"identity.{key}: list of finite numbers expected")
            if any(b <= a for a, b in zip(v, v[1:])):
                raise ValueError(f"identity.{key}: edges must be strictly increasing")
            edges[key] = tuple(v)
        out = d.get("output", "")
        if not isinstance(out, str):
            raise ValueError("identity.output: string expected")
        eng = d.get("engine", {})
        if not isinstance(eng, dict):  # any JSON values: a later release may add a list-valued parameter
            raise ValueError("identity.engine: JSON object expected")
        return cls(n, edges["speed_edges_rpm"], edges["fuel_edges_mg"], out, eng)

    def mismatch(self, st: "LearnedState") -> tuple[str, str] | None:
        """Why ``st`` does not belong to this identity: ``(tag, description)``, or None if it does.

        The tag names the set-aside file (``other-<tag>-<UTC>``); it shows the *stored* value.
        """
        n, want = st.cycles_per_iteration, self.cycles_per_iteration
        if n != want:
            return f"cycles_per_iteration-{n}", f"cycles_per_iteration {n}, configured {want}"
        other = st.identity
        if other is None:  # written before identities: consistent if every cell is in this grid
            beyond = sorted(c for c in st.cells if c >= self.cell_count)
            if beyond:
                return (f"grid-has-cell-{beyond[-1]}", f"cell {beyond[-1]} is outside the configured "
                        f"{self.grid} grid of {self.cell_count} cells")
            return None
        if (other.speed_edges_rpm, other.fuel_edges_mg) != (self.speed_edges_rpm, self.fuel_edges_mg):
            return (f"grid-{other.grid}", f"cell grid {other.grid} (speed edges {list(other.speed_edges_rpm)} rpm, "
                    f"fuel edges {list(other.fuel_edges_mg)} mg), configured {self.grid} (speed edges "
                    f"{list(self.speed_edges_rpm)} rpm, fuel edges {list(self.fuel_edges_mg)} mg)")
        if other.output != self.output:
            return f"output-{_tag_value(other.output)}", f"output {other.output!r}, configured {self.output!r}"
        for k in sorted(set(other.engine) & set(self.engine)):
            if other.engine[k] != self.engine[k]:
                return (f"engine-{_tag_value(k)}-{_tag_value(other.engine[k])}",
                        f"engine.{k} {other.engine[k]!r}, configured {self.engine[k]!r}")
        return None


# -- the state document ----------------------------------------------------------------------------

@dataclass
class LearnedState:
    """What survives a restart.

    :ivar identity: what the state belongs to; None for states written without one.
    """

    cycles_per_iteration: int
    cells: dict[int, list[float]] = field(default_factory=dict)
    """dtheta pattern per cell, oldest first"""
    iterations: dict[int, int] = field(default_factory=dict)
    offsets: dict[str, float] = field(default_factory=dict)
    """learned sensor offsets (overrun adaptation), mass fraction"""
    seq: int = 0
    saved_at: float = 0.0
    identity: StateIdentity | None = None
    resets: int = 0
    """learning resets so far (ResetLearning, ``railcal reset-learning``); written only when > 0"""

    def body(self) -> dict:
        """The checksummed body; without an identity it is byte-identical to the pre-identity format."""
        b = {
            "cycles_per_iteration": self.cycles_per_iteration,
            "cells": {str(k): v for k, v in sorted(self.cells.items())},
            "iterations": {str(k): v for k, v in sorted(self.iterations.items())},
            "offsets": dict(sorted(self.offsets.items())),
            "seq": self.seq,
            "saved_at": self.saved_at,
        }
        if self.identity is not None:
            b["identity"] = self.identity.to_dict()
        if self.resets:  # optional key: earlier releases ignore it, states without it read as 0
            b["resets"] = self.resets
        return b

    @classmethod
    def from_body(cls, b: Any) -> "LearnedState":
        """Parse and validate a body.

        :raises ValueError: naming the first value that cannot be restored.
        """
        if not isinstance(b, dict):
            raise ValueError("body: JSON object expected")
        identity = StateIdentity.from_dict(b["identity"]) if b.get("identity") is not None else None
        n = b.get("cycles_per_iteration")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError(f"cycles_per_iteration: integer >= 1 expected, got {n!r}")
        if identity is not None and identity.cycles_per_iteration != n:
            raise ValueError(f"cycles_per_iteration {n} differs from its identity's {identity.cycles_per_iteration}")
        cells = _cell_map(b.get("cells"), "cells")
        lo, hi = DTHETA_RANGE
        out_cells: dict[int, list[float]] = {}
        for c, pat in cells.items():
            if not isinstance(pat, list) or len(pat) != n:
                got = len(pat) if isinstance(pat, list) else type(pat).__name__
                raise ValueError(f"cell {c}: pattern must have {n} values (cycles_per_iteration), got {got}")
            for i, v in enumerate(pat):
                if not _number(v):
                    raise ValueError(f"cell {c} value {i}: number expected, got {v!r}")
                if not math.isfinite(v):
                    raise ValueError(f"cell {c} value {i}: dtheta {v!r} is not finite")
                if not lo < v <= hi:
                    raise ValueError(f"cell {c} value {i}: dtheta {v!r} outside ({lo:g}, {hi:g}] (theta in (0, 10])")
            if identity is not None and c >= identity.cell_count:
                raise ValueError(f"cell {c}: outside its own {identity.grid} grid of {identity.cell_count} cells")
            out_cells[c] = [float(v) for v in pat]
        iters = _cell_map(b.get("iterations", {}), "iterations")
        for c, k in iters.items():
            if not isinstance(k, int) or isinstance(k, bool) or k < 0:
                raise ValueError(f"iterations of cell {c}: integer >= 0 expected, got {k!r}")
            if c not in out_cells:
                raise ValueError(f"iterations of cell {c}: no pattern for that cell")
        offs = b.get("offsets", {})
        if not isinstance(offs, dict):
            raise ValueError("offsets: JSON object expected")
        for k, v in offs.items():
            if k not in OFFSET_KEYS:
                raise ValueError(f"offset {k!r}: unknown sensor (known: {', '.join(OFFSET_KEYS)})")
            if not _number(v) or not math.isfinite(v):
                raise ValueError(f"offset {k}: {v!r} is not a finite number")
            if abs(v) > OFFSET_LIMIT:
                raise ValueError(f"offset {k}: {v!r} beyond +-{OFFSET_LIMIT:g} (mass fraction)")
        seq = b.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
            raise ValueError(f"seq: integer >= 0 expected, got {seq!r}")
        t = b.get("saved_at")
        if not _number(t) or not math.isfinite(t) or t < 0:
            raise ValueError(f"saved_at: finite time >= 0 expected, got {t!r}")
        resets = b.get("resets", 0)
        if not isinstance(resets, int) or isinstance(resets, bool) or resets < 0:
            raise ValueError(f"resets: integer >= 0 expected, got {resets!r}")
        return cls(n, out_cells, dict(iters), {k: float(v) for k, v in offs.items()}, seq, float(t), identity,
                   resets)


def _cell_map(d: Any, what: str) -> dict[int, Any]:
    if not isinstance(d, dict):
        raise ValueError(f"{what}: JSON object expected")
    out = {}
    for k, v in d.items():
        if not isinstance(k, str) or not _CELL_KEY.fullmatch(k):
            raise ValueError(f"{what}: {k!r} is not a cell number (0, 1, 2, ...)")
        out[int(k)] = v
    return out


def _canonical(body: dict) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def encode_state(state: LearnedState) -> bytes:
    """The document bytes of one generation (no validation: :meth:`StateStore.save` validates)."""
    body = state.body()
    doc = {"format": FORMAT, "sha256": hashlib.sha256(_canonical(body)).hexdigest(), "body": body}
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


def decode_state(raw: bytes) -> LearnedState:
    """Parse, verify and validate one generation.

    :raises ValueError: it is not a valid generation; the message says why (format, checksum, or
        the first value that cannot be restored).
    """
    try:
        doc = json.loads(raw)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("body"), dict):
        raise ValueError("not a railcal state document (JSON object with a body expected)")
    if doc.get("format") != FORMAT:
        raise ValueError(f"unknown format {doc.get('format')!r}")
    body = doc["body"]
    try:
        digest = hashlib.sha256(_canonical(body)).hexdigest()
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None
    if digest != doc.get("sha256"):
        raise ValueError("checksum mismatch")
    return LearnedState.from_body(body)


# -- reading without side effects (also for `railcal status`) -------------------------------------

@dataclass
class SlotInfo:
    """One generation file as found on disk.

    :ivar name: file name inside the state directory.
    :ivar kind: ``missing``, ``file``, ``symlink``, ``directory``, ``fifo``, ``socket``, ``device``.
    :ivar state: the decoded generation (None unless a valid one was read).
    :ivar problem: why it cannot be used (refused, unreadable, corrupt), None if valid or missing.
    :ivar mismatch: valid but of another configuration: the description, else None.
    """

    name: str
    kind: str
    state: LearnedState | None = None
    problem: str | None = None
    mismatch: str | None = None
    tag: str | None = None
    """set-aside tag: ``refused-<kind>``, ``unreadable``, ``corrupt`` or ``other-<what>-<value>``"""

    @property
    def present(self) -> bool:
        return self.kind != "missing"

    @property
    def valid(self) -> bool:
        return self.state is not None

    @property
    def usable(self) -> bool:
        """Valid and of the expected identity: this generation may be restored."""
        return self.state is not None and self.mismatch is None


def _open_dir(directory: Path) -> int:
    return os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC | os.O_NONBLOCK)


def _read_entry(dfd: int, name: str, expected: StateIdentity | None) -> SlotInfo:
    """Look at ``name`` without following a symlink and without blocking on a FIFO or device."""
    try:
        st = os.stat(name, dir_fd=dfd, follow_symlinks=False)
    except FileNotFoundError:
        return SlotInfo(name, "missing")
    except OSError as exc:
        return SlotInfo(name, "unknown", problem=f"{name}: cannot stat: {exc.strerror}", tag="unreadable")
    kind = _kind(st.st_mode)
    if kind != "file":
        return SlotInfo(name, kind, problem=f"{name}: is {_a(kind)}, not a regular file; refused", tag=f"refused-{kind}")
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | os.O_NOCTTY | os.O_CLOEXEC, dir_fd=dfd)
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # replaced by a symlink since the lstat
            return SlotInfo(name, "symlink", problem=f"{name}: is a symlink, not a regular file; refused",
                            tag="refused-symlink")
        hint = " (run as the daemon's user or root)" if exc.errno in (errno.EACCES, errno.EPERM) else ""
        return SlotInfo(name, kind, problem=f"{name}: cannot read: {exc.strerror}{hint}", tag="unreadable")
    try:
        fst = os.fstat(fd)
        if not stat.S_ISREG(fst.st_mode):
            k = _kind(fst.st_mode)
            return SlotInfo(name, k, problem=f"{name}: is {_a(k)}, not a regular file; refused", tag=f"refused-{k}")
        if fst.st_size > MAX_STATE_BYTES:
            return SlotInfo(name, kind, problem=f"{name}: {fst.st_size} bytes, more than a state can be "
                                                f"({MAX_STATE_BYTES})", tag="corrupt")
        chunks, size = [], 0
        while True:
            b = os.read(fd, 1 << 20)
            if not b:
                break
            size += len(b)
            if size > MAX_STATE_BYTES:
                return SlotInfo(name, kind, problem=f"{name}: more than {MAX_STATE_BYTES} bytes", tag="corrupt")
            chunks.append(b)
    except OSError as exc:
        return SlotInfo(name, kind, problem=f"{name}: cannot read: {exc.strerror}", tag="unreadable")
    finally:
        os.close(fd)
    try:
        state = decode_state(b"".join(chunks))
    except (ValueError, KeyError, TypeError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        return SlotInfo(name, kind, problem=f"{name}: {exc}", tag="corrupt")
    info = SlotInfo(name, kind, state)
    if expected is not None:
        why = expected.mismatch(state)
        if why is not None:
            info.tag, info.mismatch = f"other-{why[0]}", why[1]
    return info


def read_generations(directory: Path, expected: StateIdentity | None = None) -> list[SlotInfo]:
    """Both slots of ``directory``, read only: nothing is moved, created or locked, nothing blocks.

    For ``railcal status``: pick the generation the daemon would restore with :func:`newest`.

    :param expected: the configured identity; a valid generation of another one gets
        :attr:`SlotInfo.mismatch`.
    :raises StateError: the directory cannot be opened (missing, not a directory, no permission).
    """
    try:
        dfd = _open_dir(Path(directory))
    except OSError as exc:
        raise _error(exc.errno, f"cannot open state directory {directory}: {exc.strerror}") from exc
    try:
        return [_read_entry(dfd, name, expected) for name in SLOTS]
    finally:
        os.close(dfd)


def newest(infos: list[SlotInfo]) -> SlotInfo | None:
    """The usable generation with the highest ``seq`` (what :meth:`StateStore.load` restores from the slots)."""
    ok = [i for i in infos if i.usable]
    return max(ok, key=lambda i: (i.state.seq, i.state.saved_at)) if ok else None


def _other_files(dfd: int, expected: StateIdentity | None) -> list[SlotInfo]:
    try:
        names = sorted(n for n in os.listdir(dfd) if _ASIDE_OTHER.fullmatch(n))
    except OSError:
        return []
    return [_read_entry(dfd, n, expected) for n in names]


def _newest_aside(infos: list[SlotInfo]) -> SlotInfo | None:
    ok = [i for i in infos if i.usable]
    return max(ok, key=lambda i: (i.state.saved_at, i.state.seq)) if ok else None


def read_set_aside(directory: Path, expected: StateIdentity | None = None) -> list[SlotInfo]:
    """The ``*.other-*`` files (valid generations of other configurations), read only.

    With ``expected``, :attr:`SlotInfo.usable` marks those of the configured identity; when no
    slot is usable, :meth:`StateStore.load` restores the newest of them (by ``saved_at``), which
    is ``restorable(read_set_aside(d, expected))``.

    :raises StateError: the directory cannot be opened.
    """
    try:
        dfd = _open_dir(Path(directory))
    except OSError as exc:
        raise _error(exc.errno, f"cannot open state directory {directory}: {exc.strerror}") from exc
    try:
        return _other_files(dfd, expected)
    finally:
        os.close(dfd)


def restorable(asides: list[SlotInfo]) -> SlotInfo | None:
    """The set-aside generation :meth:`StateStore.load` would restore when no slot is usable."""
    return _newest_aside(asides)


def set_aside_files(directory: Path) -> list[str]:
    """Names of everything railcal has set aside in ``directory`` (``*.corrupt-*``, ``*.other-*``, ...), sorted."""
    try:
        return sorted(n for n in os.listdir(directory) if _ASIDE_ANY.fullmatch(n))
    except OSError:
        return []


# -- the store ----------------------------------------------------------------------------------------

@dataclass
class LoadReport:
    """What :meth:`StateStore.load` found.

    :ivar state: the generation to restore, or None (start from theta = 1).
    :ivar used: the file it came from (a slot, or a ``*.other-*`` file of this identity).
    :ivar problems: one line per generation that could not be used (log them as errors).
    :ivar notes: informational lines (e.g. learning restored from a set-aside file).
    :ivar set_aside: names of the files this load moved aside.
    """

    state: LearnedState | None
    used: str | None
    problems: list[str]
    notes: list[str] = field(default_factory=list)
    set_aside: list[str] = field(default_factory=list)


class StateStore:
    """The two-generation state directory.

    :param directory: created (mode 0700) on the first save or lock if missing.
    :param identity: the configuration's identity: written into every generation and expected on
        load. None: no identity written, none checked (values are still validated).
    """

    def __init__(self, directory: Path, identity: StateIdentity | None = None) -> None:
        self.dir = Path(directory)
        self.identity = identity
        self.saves = 0
        self.last_save: float | None = None
        self.failures = 0
        """failed saves since this store was made"""
        self.consecutive_failures = 0
        self.last_error: str | None = None
        """the error of the latest save, None once a save succeeded"""
        self.stale_temps_removed = 0
        self._lock_fd: int | None = None

    @property
    def failing(self) -> bool:
        """The latest save failed (for the daemon's save-failure fault bit and ``status``)."""
        return self.consecutive_failures > 0

    # -- lock ------------------------------------------------------------------------------------
    @property
    def locked(self) -> bool:
        return self._lock_fd is not None

    def lock(self, takes: tuple[str, ...] = ()) -> "StateStore":
        """Take the directory's exclusive lock (``flock`` on ``railcal.lock``), writing our pid into it.

        Idempotent for this store. Held until :meth:`unlock` or the process ends.

        :param takes: requests this process handles, written after the pid as ``takes NAME=HOW``
            lines (the daemon: ``reset-learning=SIGUSR1``); :func:`lock_holder` reads them, so a
            tool signals only a holder that says it takes the signal.

        :raises StateLockedError: another process (or another store in this one) holds it.
        :raises StateError: the lock file cannot be created, or is not a regular file.
        """
        if self._lock_fd is not None:
            return self
        path = self.dir / LOCK_FILE
        try:
            self.dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            what = "is a symlink; refused" if exc.errno == errno.ELOOP else exc.strerror
            raise _error(exc.errno, f"cannot lock state directory: {path}: {what}") from exc
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise _error(errno.EINVAL, f"cannot lock state directory: {path} is {_a(_kind(st.st_mode))}, "
                                           f"not a regular file; remove it")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise StateLockedError(self.dir, _holder_pid(fd)) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, (f"{os.getpid()}\n" + "".join(f"takes {t}\n" for t in takes)).encode(), 0)
        except OSError as exc:
            os.close(fd)
            if isinstance(exc, StateError):
                raise
            raise _error(exc.errno, f"cannot lock state directory: {path}: {exc.strerror}") from exc
        self._lock_fd = fd
        return self

    def unlock(self) -> None:
        """Release the lock (the pid is cleared first, so the file never names a process that does not hold it)."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        finally:
            os.close(fd)  # closing the last descriptor releases the flock

    def __enter__(self) -> "StateStore":
        return self.lock()

    def __del__(self) -> None:  # a dropped store (e.g. a test's Daemon) does not keep the directory locked
        if getattr(self, "_lock_fd", None) is not None:
            self.unlock()

    def __exit__(self, *exc) -> None:
        self.unlock()

    # -- load ------------------------------------------------------------------------------------
    def load(self, expected: StateIdentity | None = None) -> LoadReport:
        """The newest valid generation of the expected identity.

        Corrupt, refused (non-regular) and unreadable generations are moved aside and reported;
        so is a valid generation of another identity (``*.other-*``). If no slot is usable, the
        newest ``*.other-*`` file of the expected identity is restored (see the module docstring).

        :param expected: default: the store's identity.
        """
        expected = expected if expected is not None else self.identity
        rep = LoadReport(None, None, [])
        try:
            dfd = _open_dir(self.dir)
        except FileNotFoundError:
            return rep
        except OSError as exc:
            rep.problems.append(f"cannot open state directory {self.dir}: {exc.strerror}")
            return rep
        try:
            usable = []
            for name in SLOTS:
                info = _read_entry(dfd, name, expected)
                if not info.present:
                    continue
                if info.usable:
                    usable.append(info)
                    continue
                why = info.problem or f"{name}: belongs to another configuration ({info.mismatch})"
                try:
                    aside = _move_aside(dfd, name, info.tag)
                except OSError as exc:
                    rep.problems.append(f"{why}; could not move aside: {exc.strerror}")
                    continue
                rep.set_aside.append(aside)
                keep = "kept aside" if info.problem else "kept aside (restored when the configuration matches again)"
                rep.problems.append(f"{why}; {keep} as {aside}")
            best = newest(usable)
            if best is not None:
                rep.state, rep.used = best.state, best.name
            elif expected is not None:
                self._restore_from_aside(dfd, expected, rep)
        finally:
            os.close(dfd)
        return rep

    def _restore_from_aside(self, dfd: int, expected: StateIdentity, rep: LoadReport) -> None:
        best = _newest_aside(_other_files(dfd, expected))
        if best is None:
            return
        rep.state, rep.used = best.state, best.name
        rep.notes.append(f"restored learning of this configuration from {best.name} (seq {best.state.seq}), "
                         f"set aside when the configuration had changed; the next save puts it into a slot")

    # -- save ------------------------------------------------------------------------------------
    def save(self, state: LearnedState) -> Path:
        """Write generation ``state.seq`` into slot ``seq % 2``: complete and verified, or not at all.

        The caller increments ``seq`` by one per save (also after a failed one), so the slot written
        never holds the newest valid generation: a torn or failed write can only lose the one being
        written. ``state.saved_at`` is set; ``state.identity`` is set to the store's if None.

        :raises StateError: invalid values (nothing written), directory not writable, disk full
            (names the file), a temp file that is not a stale one of ours, or read-back mismatch.
        """
        try:
            path = self._save(state)
        except StateError as exc:
            self.failures += 1
            self.consecutive_failures += 1
            self.last_error = str(exc)
            raise
        self.saves += 1
        self.consecutive_failures = 0
        self.last_error = None
        self.last_save = state.saved_at
        return path

    def _save(self, state: LearnedState) -> Path:
        if state.identity is None:
            state.identity = self.identity
        elif self.identity is not None and state.identity != self.identity:
            raise _error(errno.EINVAL, f"refusing to save into {self.dir}: the state's identity differs from the store's")
        state.saved_at = time.time()
        try:
            LearnedState.from_body(state.body())
            if self.identity is not None and (why := self.identity.mismatch(state)) is not None:
                raise ValueError(why[1])
        except (ValueError, KeyError, TypeError) as exc:
            raise _error(errno.EINVAL, f"refusing to save an invalid state into {self.dir}: {exc}") from None
        data = encode_state(state)
        if len(data) > MAX_STATE_BYTES:
            raise _error(errno.EFBIG, f"refusing to save into {self.dir}: {len(data)} bytes exceed {MAX_STATE_BYTES}")
        target_name = SLOTS[state.seq % 2]
        tmp_name = f".{target_name}.tmp"
        target, tmp = self.dir / target_name, self.dir / tmp_name
        try:
            self.dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            dfd = _open_dir(self.dir)
        except OSError as exc:
            raise _error(exc.errno, f"cannot save state in {self.dir}: {exc.strerror}") from exc
        try:
            fd = self._create_temp(dfd, tmp)
            try:
                _write_all(fd, data, tmp)
                os.fsync(fd)
                _verify(fd, data, tmp)
            except BaseException:
                os.close(fd)
                _unlink_quietly(dfd, tmp_name)
                raise
            os.close(fd)
            try:
                self._clear_slot(dfd, target_name)
                os.replace(tmp_name, target_name, src_dir_fd=dfd, dst_dir_fd=dfd)
            except OSError:
                _unlink_quietly(dfd, tmp_name)
                raise
            os.fsync(dfd)
        except StateError:
            raise
        except OSError as exc:
            raise _error(exc.errno, f"cannot save state {target}: {exc.strerror}") from exc
        finally:
            os.close(dfd)
        return target

    def _create_temp(self, dfd: int, tmp: Path) -> int:
        flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_NOCTTY | os.O_CLOEXEC
        for attempt in (1, 2):
            try:
                return os.open(tmp.name, flags, 0o600, dir_fd=dfd)
            except FileExistsError:
                if attempt == 2:
                    break
                try:
                    st = os.stat(tmp.name, dir_fd=dfd, follow_symlinks=False)
                except FileNotFoundError:
                    continue
                if not (stat.S_ISREG(st.st_mode) and st.st_uid == os.geteuid()):
                    owner = "" if st.st_uid == os.geteuid() else f" owned by uid {st.st_uid}"
                    raise _error(errno.EEXIST, f"refusing to save state: {tmp} exists and is "
                                               f"{_a(_kind(st.st_mode))}{owner}, not a stale temp file of "
                                               f"this daemon; remove it") from None
                os.unlink(tmp.name, dir_fd=dfd)  # unlink never follows: only the name goes
                self.stale_temps_removed += 1
            except OSError as exc:
                raise _error(exc.errno, f"cannot save state: cannot create {tmp}: {exc.strerror}") from exc
        raise _error(errno.EEXIST, f"cannot save state: {tmp} keeps reappearing (another writer?)")

    def _clear_slot(self, dfd: int, name: str) -> None:
        """A directory in a slot's place would make the rename fail forever; anything not a regular
        file is moved aside (``refused-<kind>``) rather than replaced."""
        try:
            st = os.stat(name, dir_fd=dfd, follow_symlinks=False)
        except FileNotFoundError:
            return
        if not stat.S_ISREG(st.st_mode):
            _move_aside(dfd, name, f"refused-{_kind(st.st_mode)}")


    # -- reset ------------------------------------------------------------------------------------
    def set_aside_learning(self, tag: str = "reset") -> list[str]:
        """Move both generations aside as ``<slot>.<tag>-<UTC>`` (a learning reset with no daemon
        running): the next start begins at theta = 1; the files are kept, never restored
        automatically (only ``*.other-*`` files are). Needs the lock (:meth:`lock`).

        :returns: the new names, oldest generation's slot first; empty if nothing was stored.
        :raises StateError: the store is not locked, or a rename fails.
        """
        if self._lock_fd is None:
            raise _error(errno.ENOLCK, f"{self.dir}: setting learned state aside needs the directory's lock")
        try:
            dfd = _open_dir(self.dir)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise _error(exc.errno, f"cannot open state directory {self.dir}: {exc.strerror}") from exc
        moved = []
        try:
            for name in SLOTS:
                try:
                    os.stat(name, dir_fd=dfd, follow_symlinks=False)
                except FileNotFoundError:
                    continue
                moved.append(_move_aside(dfd, name, tag))
        except OSError as exc:
            raise _error(exc.errno, f"cannot set learned state aside in {self.dir}: {exc.strerror}") from exc
        finally:
            os.close(dfd)
        return moved


@dataclass(frozen=True)
class LockHolder:
    """The process holding a state directory's lock (:func:`lock_holder`).

    :ivar pid: its pid as written in the lock file, None if not recorded.
    :ivar takes: the requests it handles, ``{"reset-learning": "SIGUSR1"}``.
    """

    pid: int | None
    takes: dict[str, str]


def lock_holder(directory: Path) -> LockHolder | None:
    """Who holds ``directory``'s lock, without taking it for more than a moment; None if nobody does.

    Probes with ``flock(LOCK_SH|LOCK_NB)`` on a read-only descriptor: refused means a daemon holds
    the exclusive lock (its pid and requests are then read from the file); granted means no daemon
    runs (the probe is released at once). Never creates the lock file.

    :raises StateError: the lock file cannot be read (permissions: run as root or the daemon's user).
    """
    path = Path(directory) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    except OSError as exc:
        what = "is a symlink; refused" if exc.errno == errno.ELOOP else exc.strerror
        raise _error(exc.errno, f"cannot read the lock of state directory {directory}: {path}: {what}") from exc
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise _error(errno.EINVAL, f"{path} is not a regular file")
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _holder_pid(fd)
            try:
                lines = os.pread(fd, 4096, 0).decode("ascii", "replace").splitlines()[1:]
            except OSError:
                lines = []
            takes = dict(ln.split(None, 1)[1].split("=", 1) for ln in lines
                         if ln.startswith("takes ") and "=" in ln)
            return LockHolder(pid, takes)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _holder_pid(fd: int) -> int | None:
    """The pid in the lock file; the holder writes it right after taking the lock, so wait briefly."""
    deadline = time.monotonic() + _PID_WAIT_S
    while True:
        try:
            text = (os.pread(fd, 32, 0).decode("ascii", "replace").splitlines() or [""])[0].strip()
        except OSError:
            return None
        if text.isdigit():
            return int(text)
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.01)


def _write_all(fd: int, data: bytes, path: Path) -> None:
    """``os.write`` until every byte is written; a short write is continued, an error raised."""
    view, off = memoryview(data), 0
    while off < len(data):
        try:
            n = os.write(fd, view[off:])
        except InterruptedError:
            continue
        except OSError as exc:
            raise _error(exc.errno, f"cannot save state: {path}: {exc.strerror} after {off} of {len(data)} "
                                    f"bytes; the previous generations are untouched") from exc
        if n <= 0:
            raise _error(errno.ENOSPC, f"cannot save state: {path}: write returned {n} after {off} of "
                                       f"{len(data)} bytes; the previous generations are untouched")
        off += n


def _verify(fd: int, data: bytes, path: Path) -> None:
    """Read the temp file back: same size and SHA-256 as ``data``, or no rename."""
    size = os.fstat(fd).st_size
    if size != len(data):
        raise _error(errno.EIO, f"cannot save state: {path} holds {size} bytes after writing {len(data)}")
    h, off = hashlib.sha256(), 0
    while off <= len(data):
        b = os.pread(fd, min(1 << 20, len(data) + 1 - off), off)
        if not b:
            break
        h.update(b)
        off += len(b)
    if off != len(data) or h.digest() != hashlib.sha256(data).digest():
        raise _error(errno.EIO, f"cannot save state: {path} does not read back as written")


def _unlink_quietly(dfd: int, name: str) -> None:
    try:
        os.unlink(name, dir_fd=dfd)
    except OSError:
        pass


def _move_aside(dfd: int, name: str, tag: str) -> str:
    """Rename ``name`` to ``<name>.<tag>-<UTC>[-k]`` without replacing anything; returns the new name.

    A regular file is hard-linked to the new name first (``link`` fails rather than replace), then
    its old name removed; other kinds are renamed after checking the name is free (the state lock
    keeps other railcal writers out of the directory meanwhile).
    """
    base = f"{name}.{tag}-{_utc()}"
    st = os.stat(name, dir_fd=dfd, follow_symlinks=False)
    for k in range(1, 1000):
        new = base if k == 1 else f"{base}-{k}"
        if stat.S_ISREG(st.st_mode):
            try:
                os.link(name, new, src_dir_fd=dfd, dst_dir_fd=dfd, follow_symlinks=False)
            except FileExistsError:
                continue
            except OSError as exc:
                if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
                    raise
            else:
                os.unlink(name, dir_fd=dfd)
                os.fsync(dfd)
                return new
        try:
            os.stat(new, dir_fd=dfd, follow_symlinks=False)
            continue
        except FileNotFoundError:
            pass
        os.rename(name, new, src_dir_fd=dfd, dst_dir_fd=dfd)
        os.fsync(dfd)
        return new
    raise OSError(errno.EEXIST, f"no free name for {base}")
