"""Offline replay: run the calibrator over a recorded raw-frame log, as the daemon would have.

Frames come from any log python-can reads (``can.LogReader``: BLF, ASC, candump ``-l`` .log, CSV,
TRC, ...). Each frame goes through the daemon's own :class:`railcal.daemon.chain.InputChain` (codec,
assembler, E2E trust, learner), with the frame timestamps as time. Nothing is
sent and no state directory is read or written: the learner starts from theta = 1.

The fuel actually delivered is not on the bus, so it is **estimated** from the O2 error with the
static sensitivity of the model (SPEC 7, dF_e/dm_f = -lambda_s/(m_ic + m_f))::

    m_est(k) = m_des(k) - e(k) (m_ic + m_f) / lambda_s        e(k) = F_e,meas(k) - F^_e(k)

(more fuel than desired leaves less O2 than predicted: e < 0 and m_est > m_des). m_ic is the
intake-to-cylinder mass of the model at the cycle's signals. The fuel injected in cycle k shows in
the error 1 + ``model.sensor_delay_cycles`` cycles later, so cycle k's ``fuel_estimated_mg`` is computed
from that later error (the last 1 + delay cycles of a log have none). The estimate carries the
lambda sensor's noise and any model error (on paper case 1 it reads about 0.1 mg, 0.5 %, high
against the simulator's truth); the summary says it is one (``fuel_is_estimate: true``).

Inputs read over XCP (``a2l_measurement``) come from the log's XCP frames, which the daemon records
with the others (:meth:`railcal.daemon.recorder.Recorder.attach_xcp`): the master's DAQ setup and
the slave's DAQ packets (or its answers to polls) are decoded with the A2L
(:class:`railcal.xcp.daqlog.XcpLogDecoder`) and fed through the daemon's own checks
(:class:`railcal.xcp.source.XcpSource`) at the frames' timestamps. A log without them (or whose
DAQ setup came before the recording began) cannot give those inputs; ``Replayer.xcp_problem`` and
the summary's ``xcp_problem`` say so.

If the log also holds the running daemon's own ``RC_Theta`` frames, the theta it sent for each
cycle is compared with the replayed one (``live_theta_max_diff``): a replay of the daemon's own
input must reproduce it to the frame resolution.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import can
import numpy as np

from railcal.codec.status import Freeze
from railcal.config import DaemonConfig
from railcal.daemon.assembler import CycleSample
from railcal.daemon.chain import InputChain
from railcal.daemon.learner import CycleResult, Learner
from railcal.diag import DaemonFrames
from railcal.diag.mf4 import is_mf4, require_mdf
from railcal.diag.records import epoch_or_none, read_record, write_record
from railcal.errors import ConfigError
from railcal.numerics.constants import LAMBDA_S
from railcal.numerics.criterion import SensorDynamics, evaluate
from railcal.numerics.o2model import coefficients
from railcal.sim.metrics import fuel_summary

@dataclass(slots=True)
class ReplayRow:
    """One replayed engine cycle."""

    cycle: int
    time: float
    rpm: float
    desired_mg: float
    estimated_mg: float
    theta: float
    fe_predicted: float
    fe_measured: float
    error: float
    learning: bool
    freeze: int
    cell: int
    counter: int | None = None
    """the ECU's cycle counter of this cycle (counter-delimited cycles)"""
    live_theta: float = math.nan
    """theta the daemon sent for this cycle (from the log's RC_Theta frames), if present"""


def _f(x: float | None) -> float:
    return math.nan if x is None else float(x)


def estimate_fuel_kg(m_des: float, error: float | None, m_ic: float | None) -> float:
    """Delivered fuel estimated from the O2 error: m_des - e (m_ic + m_des)/lambda_s (kg); NaN without an error."""
    if error is None or m_ic is None or not math.isfinite(error):
        return math.nan
    return m_des - error * (m_ic + m_des) / LAMBDA_S


class Replayer:
    """The daemon's input chain and learner, fed frame by frame from a log.

    :param cfg: the daemon configuration the log was recorded with (inputs, model, learning, guard).
    :param base_dir: where relative DBC paths of ``cfg`` are resolved.
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.chain = InputChain(cfg, base_dir, on_cycle=self._cycle)
        self.codec = self.chain.codec
        self.assembler = self.chain.assembler
        self.learner: Learner = self.chain.learner  # type: ignore[assignment]
        self.lag = 1 + cfg.model.sensor_delay_cycles
        """cycles from an injection to the O2 error it causes (eq 39's 'n+1' plus the sensor delay)"""
        self.live = DaemonFrames.from_config(cfg, self.codec.dbcs, base_dir=base_dir)
        self.xcp_source = None
        self.xcp_log = None
        self._xcp_ids: set[tuple[int, bool]] = set()
        if any(getattr(spec, "a2l_measurement", None) for spec in cfg.inputs.values()):
            self._xcp_inputs(cfg, base_dir)
        self.rows: list[ReplayRow] = []
        self.frames = 0
        self.error_frames = 0
        self.t0: float | None = None
        self.t_last: float | None = None
        self.last_masses_m_ic: float | None = None
        self.truncated: str | None = None
        """why reading stopped early (a damaged log), if it did"""

    def _xcp_inputs(self, cfg: DaemonConfig, base_dir: Path | None) -> None:
        from railcal.xcp.daqlog import XcpLogDecoder
        from railcal.xcp.settings import load_a2l
        from railcal.xcp.source import XcpSource, xcp_inputs

        if cfg.output.xcp is None:
            raise ConfigError("inputs read over XCP (a2l_measurement) need [output.xcp] (the ECU's A2L)")
        a2l = load_a2l(cfg.output.xcp, base_dir)
        inputs = xcp_inputs(cfg.inputs, a2l)
        self.xcp_source = XcpSource(None, inputs)
        self.xcp_source.attach(self.chain)
        self.xcp_log = XcpLogDecoder(a2l, [i.measurement for i in inputs.values()])
        self._xcp_ids = self.xcp_log.ids()

    @property
    def xcp_problem(self) -> str | None:
        """Why the inputs read over XCP could not (all) be reproduced from the log, or None."""
        if self.xcp_log is None:
            return None
        names = ", ".join(sorted(self.xcp_source.inputs))  # type: ignore[union-attr]
        st = self.xcp_log.stats
        if not st.samples:
            ids = " / ".join(f"0x{i:X}" for i, _ in sorted(self._xcp_ids))
            if not st.daq_packets:
                return (f"the log holds no XCP samples (CAN IDs {ids}): it was recorded without the XCP frames, "
                        f"so the inputs read over XCP ({names}) cannot be replayed")
        return self.xcp_log.problem()

    # -- per frame ---------------------------------------------------------------------------------
    def feed(self, msg: can.Message) -> None:
        """Process one logged frame (any ID; railcal's own frames are only compared, never learned from)."""
        self.frames += 1
        t = msg.timestamp
        if self.t0 is None:
            self.t0 = t
        self.t_last = t
        if msg.is_error_frame:
            self.error_frames += 1
            return
        if (msg.arbitration_id, msg.is_extended_id) in self._xcp_ids:
            sample = self.xcp_log.feed(msg)  # type: ignore[union-attr]
            if sample is not None:
                self.xcp_source.push(sample[0], sample[1], t)  # type: ignore[union-attr]
                self.xcp_source.drain(self.chain)  # type: ignore[union-attr]
                self.chain.tick(t)
            if self.live.kind(msg) is None:  # not also the theta route's read-back
                return
        if self.live.kind(msg) is not None:  # the daemon's own output: compared, never learned from
            if self.live.feed(msg) == "theta" and self.rows:
                self._live_theta(self.live.theta)  # type: ignore[arg-type]
            return
        self.chain.feed(msg)
        self.chain.tick(t)  # speed-delimited cycles (no-op with a cycle counter)

    def _live_theta(self, th) -> None:
        """Attribute a logged RC_Theta to its cycle: by CycleRef (the cycle counter's low byte it
        answers) when the DBC has it, else to the last closed cycle."""
        if th.cycle_ref is None:
            self.rows[-1].live_theta = th.theta
            return
        for row in reversed(self.rows[-8:]):  # the daemon's CycleRef: the closing counter, else its cycle index
            if (row.counter if row.counter is not None else row.cycle) & 0xFF == th.cycle_ref:
                row.live_theta = th.theta
                return

    def _cycle(self, res: CycleResult | None, sample: CycleSample) -> None:
        assert res is not None
        v = sample.values
        m_des = v.get("fuel_desired", math.nan)
        masses = self.learner.model.masses if self.learner.model_valid else None
        m_ic = masses.m_ic if masses is not None else None
        if m_ic is not None:
            self.last_masses_m_ic = m_ic
        self.rows.append(ReplayRow(
            res.index, sample.time - (self.t0 or 0.0), _f(v.get("engine_speed")), m_des * 1e6, math.nan, res.theta,
            _f(res.fe_predicted), _f(res.fe_measured), _f(res.error), res.learning, res.freeze, res.cell,
            sample.counter))
        k = len(self.rows) - 1 - self.lag  # this error shows the fuel burnt ``lag`` cycles ago
        if k >= 0:
            m_des_k = self.rows[k].desired_mg * 1e-6
            self.rows[k].estimated_mg = estimate_fuel_kg(m_des_k, res.error, m_ic) * 1e6

    # -- result ------------------------------------------------------------------------------------
    def summary(self, log: str | Path | None = None) -> dict:
        """The ``railcal simulate`` summary keys (fuel from the estimate), plus replay counters."""
        rows = self.rows
        n = len(rows)
        cpi = self.cfg.learning.cycles_per_iteration
        learning = np.array([r.learning for r in rows], dtype=bool)
        first = int(np.argmax(learning)) if learning.any() else n
        desired = np.array([r.desired_mg for r in rows], dtype=float)
        est = np.array([r.estimated_mg for r in rows], dtype=float)
        theta = np.array([r.theta for r in rows], dtype=float)
        s: dict = {"log": str(log) if log is not None else None, "fuel_is_estimate": True}
        if n:
            s.update(_fuel_summary(desired, est, first, cpi))
        else:
            s.update({k: math.nan for k in ("desired_fuel_mg", "fuel_mg_before", "fuel_mg_after",
                                            "fuel_error_pct_after")})
            s.update({"cycles_to_1pct": None, "cycles_to_0_5pct": None})
        st = self.learner.settings
        s.update({
            "cycles": n,
            "activation_cycle": first,
            "learning_cycles": int(learning.sum()),
            "gains": [st.learning_gain, st.compensation_gain],
            "lead": st.lead,
            "theta_final": float(theta[-1]) if n else math.nan,
            "theta_mean_last_iteration": float(np.mean(theta[-cpi:])) if n else math.nan,
            "theta_by_cell": {str(c): e.mean_theta() for c, e in sorted(self.learner.cells.items())},
        })
        s.update(self._criterion())
        live = np.array([r.live_theta for r in rows], dtype=float)
        seen = np.isfinite(live)
        c = self.codec
        s.update({
            "frames": self.frames,
            "frames_decoded": sum(c.frames_by_message().values()),
            "frames_rejected": c.rejections.total,
            "rejected_by_reason": dict(sorted(c.rejections.by_reason.items())),
            "rejected_by_input": dict(sorted(c.rejections.by_input.items())),
            "frames_unknown": c.unknown_frames,
            "error_frames": self.error_frames,
            "missed_cycles": self.assembler.missed_cycles,
            "model_rejections": self.learner.model_rejections,
            "freeze_counts": dict(sorted(self.chain.freeze_counts.items())),
            "duration_s": round((self.t_last or 0.0) - (self.t0 or 0.0), 6),
            "live_theta_frames": self.live.theta_frames,
            "live_status_frames": self.live.status_frames,
            "live_theta_final": self.live.theta.theta if self.live.theta else None,
            "live_theta_max_diff": float(np.max(np.abs(live[seen] - theta[seen]))) if seen.any() else None,
        })
        if self.xcp_log is not None:
            st = self.xcp_log.stats
            s.update({"xcp_setups": st.setups, "xcp_daq_packets": st.daq_packets,
                      "xcp_samples": dict(sorted(st.samples.items())), "xcp_undecodable": st.undecodable,
                      "xcp_values_fed": self.xcp_source.stats.values_fed,  # type: ignore[union-attr]
                      "xcp_problem": self.xcp_problem})
        s["truncated"] = self.truncated is not None
        if self.truncated:
            s["log_truncated"] = self.truncated
        return s

    def _criterion(self) -> dict:
        """Criterion (54') at the last modelled operating point, gamma = m_des / theta learned."""
        rows = [r for r in self.rows if math.isfinite(r.fe_predicted)]
        m = self.learner.model.masses
        if not rows or m is None or self.last_masses_m_ic is None:
            return {}
        r = rows[-1]
        m_f = r.desired_mg * 1e-6
        if not m_f > 0:
            return {}
        try:
            c = coefficients(m, m_f, self.cfg.learning.closure, self.learner.geom.exhaust_events_per_step)
        except ValueError:
            return {}
        mc = self.cfg.model
        sensor = None
        if mc.sensor_delay_cycles or mc.sensor_lag_s:
            sensor = SensorDynamics.from_time_constant(mc.sensor_delay_cycles, mc.sensor_lag_s, 120.0 / r.rpm)
        theta = self.learner.eilc(r.cell).mean_theta()
        st = self.learner.settings
        res = evaluate(c, m_f / theta, st.learning_gain, st.compensation_gain, st.lead, sensor)
        return {"criterion_max_rho": res.max_rho, "criterion_w_at_max": res.w_at_max,
                "criterion_margin": res.margin, "criterion_inner_loop_stable": res.inner_loop_stable,
                "criterion_holds": res.holds}


def _fuel_summary(desired: np.ndarray, est: np.ndarray, activation: int, window: int) -> dict:
    """fuel_summary on the estimate; windows holding cycles without an estimate use the others."""
    s = fuel_summary(desired, est, activation, window=window)
    n = len(est)
    lo = min(20, max(activation - 1, 0))
    if not math.isfinite(s["fuel_mg_before"]) and activation > lo and np.isfinite(est[lo:activation]).any():
        s["fuel_mg_before"] = float(np.nanmean(est[lo:activation]))
    fuelled = np.nonzero(desired > 0)[0]
    last = fuelled[-300:] if fuelled.size else np.arange(max(n - 300, 0), n)
    if not math.isfinite(s["fuel_mg_after"]) and np.isfinite(est[last]).any():
        after = float(np.nanmean(est[last]))
        s["fuel_mg_after"] = after
        d = s["desired_fuel_mg"]
        s["fuel_error_pct_after"] = 100.0 * (after / d - 1.0) if d > 0 else math.nan
    return s


READ_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, EOFError, IndexError, struct.error,
                                                zlib.error, can.io.blf.BLFParseError)
"""What python-can's log readers raise on a damaged file (UnicodeDecodeError is a ValueError)."""


def _unreadable(log: Path, exc: BaseException) -> ConfigError:
    kind = type(exc).__name__
    if kind == "error":  # struct.error, zlib.error
        kind = f"{type(exc).__module__}.error"
    return ConfigError(f"{log}: cannot read log: {kind}: {exc}")


def read_log(path: str | Path) -> Iterable[can.Message]:
    """A python-can reader for the log (format by suffix).

    :raises ConfigError: missing, empty or not a file, unknown suffix, a header no reader understands,
        or an ``.mf4`` without the ``railcal[mdf]`` extra.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, not a log file")
    if not p.is_file():
        raise ConfigError(f"{p}: log file not found")
    if is_mf4(p):
        require_mdf(p)  # python-can reads MF4 through asammdf, the mdf extra: say so, not "unknown format"
    empty = p.stat().st_size == 0
    try:
        reader = can.LogReader(str(p))
    except READ_ERRORS as exc:  # unknown suffix (ValueError), damaged header
        if isinstance(exc, ValueError) and "format" in str(exc).lower() and not isinstance(exc, UnicodeDecodeError):
            raise ConfigError(f"{p}: {exc}") from None
        raise (ConfigError(f"{p}: empty file, not a log") if empty else _unreadable(p, exc)) from None
    if empty:
        getattr(reader, "stop", lambda: None)()
        raise ConfigError(f"{p}: empty file, not a log")
    return reader


def _blf_short(reader: object, log: Path) -> str | None:
    """Why a BLF log holds less than its header announces (a cut file, a writer that never closed)."""
    if not isinstance(reader, can.BLFReader):
        return None
    size = os.path.getsize(log)
    header_size = 144  # python-can's FILE_HEADER_SIZE: a header never finalised by the writer keeps it
    if reader.file_size == header_size and size > header_size:
        return f"the writer never finished the file (its header says {header_size} bytes, the file has {size})"
    if size < reader.file_size:
        return f"the file has {size} bytes, its header says {reader.file_size}"
    return None


def replay_log(path: str | Path, cfg: DaemonConfig, base_dir: Path | None = None,
               progress: Callable[[int], None] | None = None) -> Replayer:
    """Feed every readable frame of ``path`` to a :class:`Replayer`.

    Only reading the log is guarded: a log that cannot be read at all is a :class:`ConfigError`
    (exit 2); one that breaks off after some frames (a read error, or a BLF shorter than its
    header says) is replayed up to there and marked ``Replayer.truncated`` (the reason). An error
    while *processing* a frame is not the log's fault and is not hidden.
    """
    log = Path(path)
    rp = Replayer(cfg, base_dir)
    reader = read_log(log)
    frames = iter(reader)
    try:
        while True:
            try:
                msg = next(frames)
            except StopIteration:
                break
            except READ_ERRORS as exc:
                if rp.frames == 0:
                    raise _unreadable(log, exc) from None
                rp.truncated = f"{type(exc).__name__}: {exc}"
                break
            rp.feed(msg)
            if progress is not None and rp.frames % 5000 == 0:
                progress(rp.frames)
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    if rp.truncated is None:
        rp.truncated = _blf_short(reader, log)
    return rp


def record_rows(rows: list[ReplayRow], start_epoch: float | None = None) -> list[dict]:
    """The replayed cycles as rows of the cycle record (:mod:`railcal.diag.records`).

    :param start_epoch: the log's first frame timestamp (``Replayer.t0``): with it ``epoch_s`` is
        filled when that is a Unix time.
    """
    epoch0 = epoch_or_none(start_epoch)
    return [{"time_s": r.time, "epoch_s": None if epoch0 is None else epoch0 + r.time, "cycle": r.cycle,
             "counter": r.counter, "rpm": r.rpm, "fuel_desired_mg": r.desired_mg, "fuel_estimated_mg": r.estimated_mg,
             "theta": r.theta, "cell": r.cell, "learning": int(r.learning), "freeze": r.freeze,
             "freeze_reasons": "|".join(Freeze.describe(r.freeze)), "fe_predicted": r.fe_predicted,
             "fe_measured": r.fe_measured, "o2_error": r.error} for r in rows]


def write_csv(rows: list[ReplayRow], path: str | Path, start_epoch: float | None = None) -> None:
    """The replay's cycle record (``replay --csv``): CSV, or MF4 for a ``.mf4`` path.

    :raises ConfigError: MF4 without the ``railcal[mdf]`` extra.
    """
    write_record(path, "replay", record_rows(rows, start_epoch), epoch_or_none(start_epoch))


def trace_arrays(rows: list[ReplayRow]) -> dict[str, np.ndarray]:
    """Column arrays of the replay (for plots)."""
    cols = ("cycle", "desired_mg", "estimated_mg", "theta", "fe_predicted", "fe_measured", "learning")
    return {c: np.array([getattr(r, c) for r in rows], dtype=float) for c in cols}


def load_run_csv(path: str | Path) -> tuple[dict[str, np.ndarray], str | None]:
    """The plotted columns of a cycle record (CSV or MF4, any producer): ``cycle``, ``desired_mg``,
    ``fuel_mg`` (delivered), ``theta``, ``fe_predicted``, ``fe_measured``, ``fe_true``, ``learning``.

    Returns (arrays, fuel label): ``"actual"`` (simulate, ecu-sim), ``"estimated"`` (replay) or
    None (a bus recording: the delivered fuel is not on the bus).

    :raises ConfigError: as :func:`railcal.diag.records.read_record`.
    """
    rec = read_record(path)
    fuel, label = rec.delivered_fuel()
    return {"cycle": rec["cycle"], "desired_mg": rec["fuel_desired_mg"], "fuel_mg": fuel, "theta": rec["theta"],
            "fe_predicted": rec["fe_predicted"], "fe_measured": rec["fe_measured"], "fe_true": rec["fe_true"],
            "learning": rec["learning"]}, label


def plot_run_csv(path: str | Path, out: str | Path, title: str | None = None) -> dict:
    """The paper's three panels from a cycle record; the activation (first learning cycle) is marked."""
    from railcal.sim.plot import plot_arrays

    a, label = load_run_csv(path)
    learning = np.nonzero(a["learning"] > 0.5)[0]
    activation = int(a["cycle"][learning[0]]) if learning.size else None
    if title is None:
        title = f"{Path(path).name}" + (" (fuel estimated from the O2 error)" if label == "estimated" else "")
    plot_arrays(a["cycle"], a["desired_mg"], a["fuel_mg"], a["theta"], a["fe_predicted"], a["fe_measured"], out,
                title, activation, actual_label=label, fe_true=a["fe_true"])
    return {"csv": str(path), "png": str(out), "rows": int(len(a["cycle"])), "fuel": label, "activation": activation}


__all__ = ["load_run_csv", "plot_run_csv", "record_rows", "ReplayRow", "Replayer", "estimate_fuel_kg", "read_log",
           "replay_log", "write_csv", "trace_arrays"]
