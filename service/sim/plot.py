"""The paper's figures for a run (Figs. 5-10 style): fuel, theta and exhaust O2 over engine cycles.

The image is written to exactly the path given, atomically (:mod:`railcal.fileio`), in the format
of its suffix (``.png``, ``.pdf``, ``.svg``, any format matplotlib writes); a path without a suffix
gets PNG under its own name (matplotlib would append ``.png`` and write a different file).

:func:`follow` redraws from a growing record (``railcal plot --follow``): the headless Agg backend
rewrites the image, atomically, each time the record has grown, until stopped or until the record
has not grown for a given time.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

from railcal.errors import ConfigError
from railcal.fileio import atomic_path


def image_format(out: str | Path) -> str:
    """The image format written to ``out``: its suffix's, PNG without a suffix.

    :raises ValueError: a suffix matplotlib cannot write (the message names the path and the formats).
    """
    suffix = Path(out).suffix.lower().lstrip(".")
    if not suffix:
        return "png"
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    if suffix not in formats:
        raise ValueError(f"{out}: cannot write a '.{suffix}' image (use one of "
                         f"{', '.join('.' + f for f in sorted(formats))}, or no suffix for PNG)")
    return suffix


def _finite_max(*arrays) -> float | None:
    vals = [float(np.nanmax(a)) for a in arrays if a is not None and np.isfinite(np.asarray(a, dtype=float)).any()]
    return max(vals) if vals else None


def plot_arrays(cycle, desired_mg, actual_mg, theta, fe_pred, fe_meas, out: str | Path, title: str = "",
                activation: int | None = None, actual_label: str | None = "actual", fe_true=None) -> None:
    """Write the three panels (desired vs delivered fuel, theta, predicted vs measured F_e) to ``out``.

    :param actual_label: what the delivered fuel is (``"actual"``, ``"estimated"``); None: the
        record has none (a bus recording), only the desired fuel is drawn.
    :param fe_true: the simulated engine's true F_e (ecu-sim), drawn when it has values.
    :raises ValueError: an image suffix matplotlib cannot write (checked before plotting).
    :raises OSError: ``out`` cannot be written (naming ``out``; nothing is left under that name).
    """
    fmt = image_format(out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def has(a) -> bool:
        return a is not None and bool(np.isfinite(np.asarray(a, dtype=float)).any())

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    ax = axes[0]
    if actual_label is not None and has(actual_mg):
        ax.plot(cycle, actual_mg, lw=0.8, label=f"{actual_label} fuel (cycle mean)")
    ax.plot(cycle, desired_mg, "k--", lw=1.0,
            label="desired fuel" + ("" if actual_label is not None else " (delivered fuel not recorded)"))
    ax.set_ylabel("fuel per cylinder [mg]")
    ax.legend(loc="upper right")
    axes[1].plot(cycle, theta, color="tab:green", lw=0.8)
    axes[1].set_ylabel("theta [-]")
    ax = axes[2]
    if has(fe_meas):
        ax.plot(cycle, fe_meas, lw=0.8, label="measured F_e (lambda sensor)")
    if has(fe_pred):
        ax.plot(cycle, fe_pred, lw=0.8, label="predicted F^_e (O2 model)")
    if has(fe_true):
        ax.plot(cycle, fe_true, lw=0.8, label="true F_e (simulated engine)")
    ax.set_ylabel("exhaust O2 mass fraction [-]")
    ax.set_xlabel("engine cycle")
    if ax.lines:
        ax.legend(loc="upper right")
    for a in axes:
        a.grid(alpha=0.3)
        if activation is not None:
            a.axvline(activation, color="tab:red", ls=":", lw=1.0)
    top = _finite_max(actual_mg if actual_label is not None else None, desired_mg)
    if activation is not None and top is not None:
        axes[0].annotate("EILC on", (activation, top), color="tab:red",
                         xytext=(4, -10), textcoords="offset points")
    fig.suptitle(title)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=110, format=fmt)
    finally:
        plt.close(fig)


def plot_trace(trace, out: str | Path, title: str = "", activation: int | None = None) -> None:
    """Plot a :class:`railcal.sim.offline.Trace`."""
    plot_arrays(trace.cycle, trace.desired_mg, trace.actual_mg, trace.theta, trace.fe_predicted,
                trace.fe_measured, out, title, activation)


T = TypeVar("T")
"""What a :func:`follow` redraw returns."""


@dataclass
class FollowResult(Generic[T]):
    """What :func:`follow` did."""

    redraws: int
    """images written"""
    reason: str
    """why it ended: ``"stopped"`` (the stop event, Ctrl-C) or ``"idle"`` (the record stopped growing)"""
    last: T | None = None
    """what the last successful ``redraw`` returned"""
    error: ConfigError | None = None
    """the last read failure (a record that was not readable yet), if the last attempt failed"""


def _complete_part(path: Path, snapshot: Path) -> int | None:
    """Copy the complete lines of a growing CSV ``path`` to ``snapshot``; their length in bytes
    (None: no such file). A row still being written is left out, so it cannot be read torn."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        return None
    end = data.rfind(b"\n") + 1
    snapshot.write_bytes(data[:end])
    return end


def follow(path: str | Path, redraw: Callable[[Path], T], *, interval_s: float = 2.0, idle_s: float = 300.0,
           stop: threading.Event | None = None, on_redraw: Callable[[T], None] | None = None) -> FollowResult[T]:
    """Call ``redraw(file)`` each time the record ``path`` has grown, until ``stop`` is set or it has
    not grown for ``idle_s`` seconds.

    A CSV is redrawn from its complete lines only (copied to a private snapshot, so the writer is
    never blocked and a half-written row is never read); an MF4 (written whole by its writer) is
    read in place whenever its size or modification time changes. A read that fails with
    :class:`ConfigError` (the record has no rows yet, or a file being replaced) keeps the previous
    image and is tried again at the next change.

    :param redraw: reads the record at the given path and writes the image; returns anything
        (passed to ``on_redraw`` and kept in :attr:`FollowResult.last`).
    :param interval_s: how often the record is looked at, s.
    :param idle_s: end when the record has not grown for this long, s (0: only ``stop`` ends it).
        A record that does not exist yet counts as not growing.
    :raises ConfigError: the record never became readable (the last read failure).
    """
    path = Path(path)
    stop = stop or threading.Event()
    csv_like = path.suffix.lower() != ".mf4"
    redraws = 0
    last: T | None = None
    error: ConfigError | None = None
    seen: int | tuple[int, int] | None = None
    sig: int | tuple[int, int] | None
    changed_at = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="railcal-follow-") as tmp:
        snapshot = Path(tmp) / path.name
        while True:
            if csv_like:
                size = _complete_part(path, snapshot)
                sig, source = size, snapshot
            else:
                try:
                    st = path.stat()
                    sig, source = (st.st_size, st.st_mtime_ns), path
                except FileNotFoundError:
                    sig, source = None, path
            now = time.monotonic()
            if sig is not None and sig != seen:
                seen, changed_at = sig, now
                try:
                    last = redraw(source)
                    redraws += 1
                    error = None
                    if on_redraw is not None:
                        on_redraw(last)
                except ConfigError as exc:
                    error = exc
            if idle_s > 0 and now - changed_at >= idle_s:
                reason = "idle"
                break
            if stop.wait(interval_s):
                reason = "stopped"
                break
    if redraws == 0 and error is not None:
        raise ConfigError(str(error).replace(str(snapshot), str(path))) from None
    if redraws == 0 and seen is None and reason == "idle":
        raise ConfigError(f"{path}: file not found (waited {idle_s:g} s for it)")
    return FollowResult(redraws, reason, last, error)
