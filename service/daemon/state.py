"""Durable learned state: two generations of a checksummed JSON file, written atomically.

Write: temp file in the same directory, fsync, rename over the older generation, fsync the
directory. Read: both generations are verified (SHA-256 over the canonical body); the newest valid
one wins; a corrupt one is reported and moved aside (``*.corrupt-<time>``), never silently
replaced by defaults unless no generation is valid.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from railcal.errors import StateError

FORMAT = "railcal-state/1"
SLOTS = ("state-a.json", "state-b.json")


@dataclass
class LearnedState:
    """What survives a restart."""

    cycles_per_iteration: int
    cells: dict[int, list[float]] = field(default_factory=dict)
    """dtheta pattern per cell, oldest first"""
    iterations: dict[int, int] = field(default_factory=dict)
    offsets: dict[str, float] = field(default_factory=dict)
    """learned sensor offsets (overrun adaptation), mass fraction"""
    seq: int = 0
    saved_at: float = 0.0

    def body(self) -> dict:
        return {
            "cycles_per_iteration": self.cycles_per_iteration,
            "cells": {str(k): v for k, v in sorted(self.cells.items())},
            "iterations": {str(k): v for k, v in sorted(self.iterations.items())},
            "offsets": dict(sorted(self.offsets.items())),
            "seq": self.seq,
            "saved_at": self.saved_at,
        }

    @classmethod
    def from_body(cls, b: dict) -> "LearnedState":
        cells = {int(k): [float(x) for x in v] for k, v in b["cells"].items()}
        n = int(b["cycles_per_iteration"])
        for k, v in cells.items():
            if len(v) != n or not all(math.isfinite(x) for x in v):
                raise ValueError(f"cell {k}: pattern must have {n} finite values")
        return cls(n, cells, {int(k): int(v) for k, v in b.get("iterations", {}).items()},
                   {str(k): float(v) for k, v in b.get("offsets", {}).items()}, int(b["seq"]), float(b["saved_at"]))


def _canonical(body: dict) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def encode_state(state: LearnedState) -> bytes:
    body = state.body()
    doc = {"format": FORMAT, "sha256": hashlib.sha256(_canonical(body)).hexdigest(), "body": body}
    return (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode()


def decode_state(raw: bytes) -> LearnedState:
    """Parse and verify one generation; raises ValueError when it is not valid."""
    doc = json.loads(raw)
    if not isinstance(doc, dict) or not isinstance(doc.get("body"), dict):
        raise ValueError("not a railcal state document (JSON object with a body expected)")
    if doc.get("format") != FORMAT:
        raise ValueError(f"unknown format {doc.get('format')!r}")
    body = doc["body"]
    if hashlib.sha256(_canonical(body)).hexdigest() != doc.get("sha256"):
        raise ValueError("checksum mismatch")
    return LearnedState.from_body(body)


@dataclass
class LoadReport:
    state: LearnedState | None
    used: str | None
    problems: list[str]


class StateStore:
    """The two-generation state directory.

    :param directory: created if missing (mode 0700 is left to systemd's StateDirectory=).
    """

    def __init__(self, directory: Path) -> None:
        self.dir = Path(directory)
        self.saves = 0
        self.last_save: float | None = None

    def load(self) -> LoadReport:
        """Newest valid generation; corrupt generations are moved aside and reported."""
        problems, valid = [], []
        for name in SLOTS:
            p = self.dir / name
            if not p.exists():
                continue
            try:
                st = decode_state(p.read_bytes())
                valid.append((st.seq, name, st))
            except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as exc:
                aside = p.with_name(f"{name}.corrupt-{time.strftime('%Y%m%dT%H%M%S')}-{time.time_ns() % 10**9:09d}")
                try:
                    os.replace(p, aside)
                    problems.append(f"{name}: {exc}; kept aside as {aside.name}")
                except OSError as exc2:
                    problems.append(f"{name}: {exc}; could not move aside: {exc2}")
        if not valid:
            return LoadReport(None, None, problems)
        valid.sort()
        seq, name, st = valid[-1]
        return LoadReport(st, name, problems)

    def save(self, state: LearnedState) -> Path:
        """Write generation ``state.seq`` atomically into slot ``seq % 2``.

        The caller increments ``seq`` by one per save, so the slot written never holds the newest
        valid generation: a torn write can only lose the one being written.

        :raises StateError: the directory is not writable or the disk is full.
        """
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            target_name = SLOTS[state.seq % 2]
            state.saved_at = time.time()
            data = encode_state(state)
            target = self.dir / target_name
            tmp = self.dir / f".{target_name}.tmp"
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, target)
            dfd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError as exc:
            raise StateError(f"cannot save state in {self.dir}: {exc}") from exc
        self.saves += 1
        self.last_save = state.saved_at
        return target
