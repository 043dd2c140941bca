"""Live view of the bus as railcal sees it: inputs, O2 error, theta, learning state and why it is frozen.

:class:`MonitorState` is fed frame by frame (no terminal needed, so it is testable offline) and
gives a JSON-ready :meth:`~MonitorState.snapshot`; :func:`render` turns a snapshot into rich tables
for ``rich.live.Live``. The inputs go through railcal's own ``InputCodec`` (E2E, range and rate
checks), so a value shown here is a value the daemon would accept, and every refusal is counted by
reason. The daemon's side comes from its ``RC_Theta`` and ``RC_Status`` frames:
predicted O2 = measured O2 - ``RC_Status.LastError``, frozen-because = ``FreezeReason`` bits.

Trend lines: at every engine cycle the input chain closes, :class:`Trends` keeps theta (the last
``RC_Theta``), the O2 error e (the last ``RC_Status.LastError``), the fuel error it stands for and
the measured exhaust O2 and lambda, over the last N cycles; :func:`sparkline` draws them. The fuel
error is the deviation of the delivered from the desired fuel that the error implies, from the
inverted model (SPEC 5; :func:`railcal.diag.replay.estimate_fuel_kg`):
delta m_f = -e (m_ic + m_f,des) / lambda_s, with m_ic of eqs (21)-(24) from the cycle's intake
signals. The error of a cycle shows the fuel of ``1 + model.sensor_delay_cycles`` cycles earlier;
a trend over many cycles is not shifted for it.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC
from pathlib import Path
from typing import TYPE_CHECKING, cast

import can

from railcal.codec.outputs import decode_numbers
from railcal.config import INPUTS, DaemonConfig
from railcal.daemon.assembler import CycleSample
from railcal.daemon.chain import InputChain
from railcal.diag import DaemonFrames
from railcal.errors import ModelInputError
from railcal.numerics.constants import LAMBDA_S
from railcal.numerics.o2model import gas_masses, o2_to_lambda

if TYPE_CHECKING:  # rich is imported where the views are drawn
    from rich.console import JustifyMethod, RenderableType

    from railcal.daemon.state import LearnedState

SI_UNITS = {"speed": "rpm", "mass": "kg", "pressure": "Pa", "temperature": "K", "ratio": "frac (mass)",
            "count": "", "time": "s"}


@dataclass
class InputView:
    """One mapped input as last seen."""

    name: str
    message: str
    signal: str
    unit: str
    si_unit: str
    value: float | None = None
    """decoded physical value, in the DBC's unit (or the configured ``unit``)"""
    value_si: float | None = None
    last_time: float | None = None
    frames: int = 0
    first_time: float | None = None
    times: deque = field(default_factory=lambda: deque(maxlen=4096))

    def rate(self, now: float, window: float) -> float:
        """Accepted values per second over the last ``window`` seconds (frames/s of this signal)."""
        while self.times and self.times[0] < now - window:
            self.times.popleft()
        if not self.times:
            return 0.0
        span = min(window, now - self.first_time) if self.first_time is not None else window
        return len(self.times) / span if span > 1e-3 else 0.0


SPARK_BLOCKS = "▁▂▃▄▅▆▇█"


def sparkline(values, width: int | None = None, lo: float | None = None, hi: float | None = None) -> str:
    """One character per value, its height in 8 steps between ``lo`` and ``hi`` (default: the finite
    minimum and maximum); a missing value (None, NaN) is a blank. A constant series is drawn mid-height.

    :param width: draw only the last ``width`` values.
    """
    vals = [math.nan if v is None else float(v) for v in values]
    if width is not None:
        vals = vals[-width:] if width > 0 else []
    finite = [v for v in vals if math.isfinite(v)]
    if not finite:
        return " " * len(vals)
    lo = min(finite) if lo is None else lo
    hi = max(finite) if hi is None else hi
    top = len(SPARK_BLOCKS) - 1
    out = []
    for v in vals:
        if not math.isfinite(v):
            out.append(" ")
        elif hi <= lo:
            out.append(SPARK_BLOCKS[top // 2])
        else:
            out.append(SPARK_BLOCKS[min(max(round((v - lo) / (hi - lo) * top), 0), top)])
    return "".join(out)


TREND_SERIES = {
    "theta": ("theta", "-", ".4f"),
    "o2_error": ("O2 error e", "frac", "+.5f"),
    "fuel_error_mg": ("fuel error", "mg", "+.3f"),
    "o2_measured": ("O2 measured", "frac", ".4f"),
    "lambda_measured": ("lambda", "-", ".3f"),
}
"""Trend key -> (label, unit, number format); O2 as a mass fraction ("frac"), the fuel error per
cylinder and cycle."""


class Trends:
    """The last ``cycles`` engine cycles of each :data:`TREND_SERIES` (NaN where unknown).

    :param cycles: how many cycles are kept (0: none).
    """

    def __init__(self, cfg: DaemonConfig, cycles: int = 40) -> None:
        self.cycles = cycles
        self.geom = cfg.engine.to_geometry()
        self.eta_v = cfg.model.volumetric_efficiency
        self.series: dict[str, deque] = {k: deque(maxlen=max(cycles, 1)) for k in TREND_SERIES}
        self.index: deque = deque(maxlen=max(cycles, 1))
        """railcal's running cycle number of each kept cycle"""

    def fuel_error_kg(self, v: dict[str, float], error: float) -> float:
        """delta m_f = -e (m_ic + m_f,des) / lambda_s (kg); NaN where the cycle's inputs give no m_ic."""
        try:
            m_ic = gas_masses(self.geom, v["intake_pressure"], v["intake_temp"], v["exhaust_pressure"],
                              v["exhaust_temp"], v["engine_speed"], self.eta_v).m_ic
        except (KeyError, ModelInputError):
            return math.nan
        return -error * (m_ic + v.get("fuel_desired", 0.0)) / LAMBDA_S

    def add(self, sample: CycleSample, theta: float | None, error: float | None) -> None:
        """One closed cycle with the daemon's last theta and O2 error (None: not seen)."""
        if self.cycles <= 0:
            return
        v = sample.values
        err = math.nan if error is None or not math.isfinite(error) else error
        f_e = v.get("exhaust_o2", math.nan) if "exhaust_o2" not in sample.stale else math.nan
        try:
            lam = o2_to_lambda(f_e) if math.isfinite(f_e) else math.nan
        except ModelInputError:  # at or beyond air (fuel cut-off): no finite lambda
            lam = math.nan
        values = {"theta": math.nan if theta is None else theta, "o2_error": err,
                  "fuel_error_mg": self.fuel_error_kg(v, err) * 1e6 if math.isfinite(err) else math.nan,
                  "o2_measured": f_e, "lambda_measured": lam}
        self.index.append(sample.index)
        for k, x in values.items():
            self.series[k].append(x)

    def snapshot(self) -> dict:
        """JSON-ready: the cycle numbers and each series (None for unknown)."""
        return {"cycles": list(self.index),
                **{k: [x if math.isfinite(x) else None for x in s] for k, s in self.series.items()}}


class MonitorState:
    """Everything the monitor shows, updated per frame.

    :param cfg: the daemon configuration (inputs, DBC, output messages).
    :param rate_window_s: window of the per-input rate.
    :param trend_cycles: engine cycles the trend lines cover (0: no trends).
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None, rate_window_s: float = 2.0,
                 trend_cycles: int = 40) -> None:
        self.cfg = cfg
        self.trends = Trends(cfg, trend_cycles)
        self.chain = InputChain(cfg, base_dir, learner=False, on_cycle=self._cycle)
        self.codec = self.chain.codec
        self.daemon = DaemonFrames.from_config(cfg, self.codec.dbcs)
        self.window = rate_window_s
        self.inputs: dict[str, InputView] = {}
        for name in INPUTS:
            ch = self.codec.channels.get(name)
            if ch is None:
                continue
            spec = cfg.inputs[name]
            # an input with a codec channel is a message+signal input: its message is set (input_source)
            msg = self.codec.dbcs.message(spec.message, spec.dbc)  # type: ignore[arg-type]
            sig = msg.get_signal_by_name(ch.signal)
            self.inputs[name] = InputView(name, msg.name, ch.signal, spec.unit or sig.unit or "",
                                          SI_UNITS[INPUTS[name][0]])
        self.frames = 0
        self.error_frames = 0
        self.first_time: float | None = None
        self.last_time: float | None = None

    def feed(self, msg: can.Message, t: float | None = None) -> None:
        """One received frame. ``t``: receive time for ages and rates (default: the frame timestamp;
        pass the wall clock for interfaces whose timestamps are not Unix time)."""
        t = msg.timestamp if t is None else t
        self.frames += 1
        if self.first_time is None:
            self.first_time = t
        self.last_time = t
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if self.daemon.feed(msg, t) is not None:
            return
        accepted = self.chain.feed(msg)
        self.chain.tick(msg.timestamp)  # speed-delimited cycles (no-op with a cycle counter)
        if not accepted:
            return
        dec = self.codec.lookup(msg.arbitration_id, msg.is_extended_id)
        try:
            phys = decode_numbers(dec.message, bytes(msg.data)) if dec is not None else {}
        except Exception:  # cannot happen after an accepted decode; a display must not die of it
            phys = {}
        for ch, v in accepted:
            iv = self.inputs.get(ch.name)
            if iv is None:
                continue
            raw = phys.get(ch.signal)
            iv.value = None if raw is None else float(raw)
            iv.value_si = v
            iv.last_time = t
            iv.frames += 1
            if iv.first_time is None:
                iv.first_time = t
            iv.times.append(t)

    def _cycle(self, _res, sample: CycleSample) -> None:
        th, st = self.daemon.theta, self.daemon.status
        self.trends.add(sample, None if th is None else th.theta, None if st is None else st.last_error)

    def snapshot(self, now: float | None = None) -> dict:
        """The current picture; ``now`` defaults to the time of the last frame."""
        if now is None:
            now = self.last_time if self.last_time is not None else time.time()
        inputs = {}
        for name, iv in self.inputs.items():
            inputs[name] = {
                "message": iv.message, "signal": iv.signal, "value": iv.value, "unit": iv.unit,
                "value_si": iv.value_si, "si_unit": iv.si_unit,
                "age_s": None if iv.last_time is None else round(max(now - iv.last_time, 0.0), 4),
                "rate_hz": round(iv.rate(now, self.window), 2), "frames": iv.frames,
                "stale": iv.last_time is None or now - iv.last_time > self.codec.channels[name].timeout_s,
            }
        th, st = self.daemon.theta, self.daemon.status
        meas = self.inputs["exhaust_o2"].value_si if "exhaust_o2" in self.inputs else self.codec.fixed.get("exhaust_o2")
        err = st.last_error if st is not None and math.isfinite(st.last_error) else None
        o2 = {"measured": meas, "predicted": None if meas is None or err is None else meas - err, "error": err}
        theta = None if th is None else {"theta": th.theta, "cell": th.cell, "valid": th.valid,
                                         "age_s": round(max(now - th.time, 0.0), 4)}
        status = None
        if st is not None:
            status = st.as_dict()
            status["age_s"] = round(max(now - st.time, 0.0), 4)
        rej = self.codec.rejections
        return {
            "time": now,
            "elapsed_s": round(now - self.first_time, 3) if self.first_time is not None else 0.0,
            "frames": self.frames,
            "frames_unknown": self.codec.unknown_frames,
            "error_frames": self.error_frames,
            "inputs": inputs,
            "fixed_inputs": dict(self.codec.fixed),
            "e2e_trusted": self.codec.e2e_trusted(),
            "learning_trusted": self.chain.trusted(),
            "o2": o2,
            "theta": theta,
            "status": status,
            "daemon_frames": {"theta": self.daemon.theta_frames, "status": self.daemon.status_frames,
                              "crc_errors": self.daemon.crc_errors},
            "rejections": {"total": rej.total, "by_reason": dict(sorted(rej.by_reason.items())),
                           "by_input": dict(sorted(rej.by_input.items()))},
            "engine_cycles": self.chain.cycles,
            "trend": self.trends.snapshot(),
        }


def _v(x: float | None, spec: str = ".6g") -> str:
    return "–" if x is None else format(x, spec)


def render(snap: dict, title: str = "railcal monitor"):
    """A rich renderable of a :meth:`MonitorState.snapshot`."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    head = Text(f"{title}   {snap['frames']} frames in {snap['elapsed_s']:.1f} s   "
                f"unknown IDs {snap['frames_unknown']}   error frames {snap['error_frames']}", style="bold")
    t = Table(title="inputs (after railcal's E2E / range / rate checks)", title_justify="left")
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        ("input", "left"), ("message.signal", "left"), ("value", "right"), ("unit", "left"),
        ("SI", "right"), ("SI unit", "left"), ("age", "right"), ("rate", "right"))
    for col, just in columns:
        t.add_column(col, justify=just)
    for name, i in snap["inputs"].items():
        age = "never" if i["age_s"] is None else f"{i['age_s'] * 1000:.0f} ms"
        style = "red" if i["stale"] else None
        t.add_row(name, f"{i['message']}.{i['signal']}", _v(i["value"]), i["unit"], _v(i["value_si"]), i["si_unit"],
                  age, f"{i['rate_hz']:.1f}/s", style=style)
    for name, v in snap["fixed_inputs"].items():
        t.add_row(name, "(fixed)", "", "", _v(v), "", "", "", style="dim")

    c = Table(title="calibrator (from RC_Theta / RC_Status)", title_justify="left", show_header=False)
    c.add_column("what")
    c.add_column("value")
    o2 = snap["o2"]
    c.add_row("exhaust O2 measured", _v(o2["measured"], ".5f"))
    c.add_row("exhaust O2 predicted", _v(o2["predicted"], ".5f"))
    c.add_row("error (measured - model)", _v(o2["error"], "+.5f"))
    th = snap["theta"]
    c.add_row("theta", "no RC_Theta seen" if th is None else
              f"{th['theta']:.4f}  cell {th['cell']}  {'valid' if th['valid'] else 'HOLD/INVALID'}  "
              f"({th['age_s'] * 1000:.0f} ms ago)")
    st = snap["status"]
    if st is None:
        c.add_row("learning", "no RC_Status seen (daemon silent?)", style="red")
    else:
        c.add_row("learning", f"{st['learn_state']}  iteration {st['iteration']}  ({st['age_s'] * 1000:.0f} ms ago)")
        c.add_row("frozen because", ", ".join(st["freeze"]) or "not frozen", style="yellow" if st["freeze"] else None)
        c.add_row("faults", ", ".join(st["faults"]) or "none", style="red" if st["faults"] else None)
    untrusted = [m for m, ok in snap["e2e_trusted"].items() if not ok]
    c.add_row("E2E not trusted", ", ".join(untrusted) or "none", style="red" if untrusted else None)

    parts: list[RenderableType] = [head, t, c]
    tr = snap.get("trend")
    if tr and tr["cycles"]:
        parts.append(trend_table(tr))

    r = Table(title=f"rejected frames: {snap['rejections']['total']}", title_justify="left")
    r.add_column("reason")
    r.add_column("count", justify="right")
    for reason, n in snap["rejections"]["by_reason"].items():
        r.add_row(reason, str(n))
    for who, n in snap["rejections"]["by_input"].items():
        r.add_row(f"  {who}", str(n), style="dim")
    return Group(*parts, r)


def trend_table(trend: dict, width: int | None = None):
    """The trend lines of a snapshot's ``trend`` as a rich table: one sparkline per series with its
    last value and range (the sparkline spans min..max of the window)."""
    from rich.table import Table

    n = len(trend["cycles"])
    first, last = trend["cycles"][0], trend["cycles"][-1]
    t = Table(title=f"trends: last {n} engine cycles ({first}..{last})", title_justify="left")
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        ("series", "left"), ("trend", "left"), ("last", "right"), ("min .. max", "right"), ("unit", "left"))
    for col, just in columns:
        t.add_column(col, justify=just, no_wrap=True)
    for key, (label, unit, fmt) in TREND_SERIES.items():
        vals = trend[key]
        finite = [v for v in vals if v is not None]
        lastv = next((v for v in reversed(vals) if v is not None), None)
        rng = f"{format(min(finite), fmt)} .. {format(max(finite), fmt)}" if finite else "–"
        t.add_row(label, sparkline(vals, width), _v(lastv, fmt), rng, unit)
    return t


def monitor(bus: can.BusABC, state: MonitorState, duration_s: float | None = None, on_refresh=None,
            refresh_s: float = 0.25, stop=None) -> dict:
    """Feed ``state`` from ``bus`` until ``duration_s`` (or ``stop``/Ctrl-C); ``on_refresh(snapshot)``
    is called every ``refresh_s``. Returns the final snapshot."""
    t_end = time.monotonic() + duration_s if duration_s else None
    next_refresh = 0.0
    try:
        while stop is None or not stop.is_set():
            now_m = time.monotonic()
            if t_end is not None and now_m >= t_end:
                break
            msg = bus.recv(timeout=0.05 if t_end is None else max(0.0, min(0.05, t_end - now_m)))
            if msg is not None:
                state.feed(msg, time.time())
            if on_refresh is not None and now_m >= next_refresh:
                next_refresh = now_m + refresh_s
                on_refresh(state.snapshot(time.time()))
    except KeyboardInterrupt:
        pass
    return state.snapshot(time.time())


# -- railcal status: one look at the daemon (bus + state directory) ---------------------------------

def listen_daemon(bus: can.BusABC, frames: DaemonFrames, timeout_s: float) -> float:
    """Listen until both an RC_Status and an RC_Theta frame were seen, or ``timeout_s``.

    Returns the seconds listened. Frame times are the receive wall clock.
    """
    t0 = time.monotonic()
    end = t0 + timeout_s
    while True:
        now = time.monotonic()
        if now >= end or (frames.status is not None and frames.theta is not None):
            break
        msg = bus.recv(timeout=min(0.05, end - now))
        if msg is not None:
            frames.feed(msg, time.time())
    return time.monotonic() - t0


def _iso(t: float) -> str:
    from datetime import datetime

    return datetime.fromtimestamp(t, tz=UTC).astimezone().isoformat(timespec="seconds")


def read_state_dir(directory: Path, expected=None) -> dict:
    """The daemon's learned state, read only (:func:`railcal.daemon.state.read_generations`).

    Both generations are verified as :meth:`railcal.daemon.state.StateStore.load` does, but
    nothing is moved, created, locked or waited for: a status probe must not change the running
    daemon's directory (a FIFO or a directory in a slot is reported, not opened). Learned theta
    per cell = 1 + mean of the stored dtheta pattern (what the daemon restores).

    :param expected: the configuration's :class:`railcal.daemon.state.StateIdentity`; a
        generation of another configuration is reported as set aside at the next start.
    """
    from railcal.daemon.state import newest, read_generations, read_set_aside, restorable, set_aside_files
    from railcal.errors import StateError

    d = Path(directory)
    out: dict = {"directory": str(d), "exists": d.is_dir(), "generations": [], "problems": [], "used": None,
                 "cells": {}, "set_aside": set_aside_files(d) if d.is_dir() else []}
    try:
        infos = read_generations(d, expected)
    except StateError as exc:
        out["problems"].append(f"{exc} (the daemon has not saved yet, or another state.directory)")
        return out
    for i in infos:
        gen: dict = {"file": i.name, "present": i.kind != "missing", "kind": i.kind}
        if i.state is not None:
            gen.update({"valid": i.problem is None, "seq": i.state.seq, "saved_at": _iso(i.state.saved_at)})
        elif i.kind != "missing":
            gen["valid"] = False
        if i.problem:
            out["problems"].append(f"{i.name}: {i.problem}")
        if i.mismatch:
            gen["mismatch"] = i.mismatch
            out["problems"].append(f"{i.name}: of another configuration ({i.mismatch}): set aside at the next start")
        out["generations"].append(gen)
    best = newest(infos)
    source = "slot"
    if best is None:
        try:
            best = restorable(read_set_aside(d, expected))
            source = "set-aside file"
        except StateError:
            best = None
    if best is None:
        out["problems"].append("no usable state generation: the daemon starts from theta = 1")
        return out
    st = cast("LearnedState", best.state)  # newest() and restorable() return usable generations only
    out.update({"used": best.name, "used_from": source, "seq": st.seq, "saved_at": _iso(st.saved_at),
                "saved_at_unix": st.saved_at, "age_s": round(time.time() - st.saved_at, 1),
                "cycles_per_iteration": st.cycles_per_iteration, "offsets": st.offsets})
    out["cells"] = {str(c): {"theta": 1.0 + sum(pat) / len(pat), "iterations": st.iterations.get(c, 0),
                             "pattern_dtheta": pat, "learned_factor": 1.0 + sum(pat) / len(pat)}
                    for c, pat in sorted(st.cells.items())}
    return out


def status_report(frames: DaemonFrames, listened_s: float, state: dict) -> dict:
    """JSON of ``railcal status``: what the bus said, and the state directory."""
    now = time.time()
    th, st = frames.theta, frames.status
    bus: dict = {"listened_s": round(listened_s, 3), "status_seen": st is not None, "theta_seen": th is not None,
                 "crc_errors": frames.crc_errors}
    if st is not None:
        bus.update(st.as_dict())
        bus["status_age_s"] = round(now - st.time, 3)
    if th is not None:
        bus.update({"theta": th.theta, "cell": th.cell, "theta_valid": th.valid,
                    "theta_age_s": round(now - th.time, 3)})
    return {"daemon_running": st is not None, "bus": bus, "state": state}
