"""The calibration daemon: bus edge -> codec -> cycle assembler -> learner -> theta frames.

On socketcan one thread receives (one blocking ``recvmsg`` per frame), decodes, assembles cycles,
runs the learner and sends; on other interfaces a reader thread drains python-can's ``recv``
into a queue for that loop. Theta goes out once per engine cycle and at least every
``output.theta_period_ms``; status every ``output.status_period_ms``. State is saved on iteration
boundaries and on shutdown.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import can

from railcal.bus.edge import BUS_BACK, BUS_LOST, INLINE_WAIT_S, BusEdge
from railcal.codec.dbcload import DbcSet
from railcal.codec.inputs import InputCodec
from railcal.codec.routes import OutputRoute
from railcal.codec.status import Fault, Freeze, StatusValues
from railcal.config import DaemonConfig
from railcal.daemon.assembler import CycleSample
from railcal.daemon.chain import InputChain
from railcal.daemon.learner import CycleResult, Learner
from railcal.daemon.preflight import preflight
from railcal.daemon.notify import Notifier
from railcal.daemon.recorder import Recorder
from railcal.daemon.state import LearnedState, StateIdentity, StateStore
from railcal.errors import BusError, StateError

if TYPE_CHECKING:  # pyxcp is imported only when a configuration uses XCP (it costs seconds at start)
    from railcal.xcp.route import XcpStack

log = logging.getLogger("railcal.daemon")

RESET_SIGNAL = signal.SIGUSR1
"""``railcal reset-learning --config C`` sends this to the pid in the state directory's lock file.

Why a signal and not the bench frame: the lock file names the one process that owns the learned
state (flock-verified, so never a stale pid), it works on every route and bus (virtual, a bus
railcal only listens on, XCP), and it does not impersonate the bench automation: a second sender of
``BENCH_Control`` would break its E2E counter sequence (learning frozen as implausible) and
override ``LearnEnable``. The kernel's permission check (root or the daemon's user) is the access
control. The daemon writes ``takes reset-learning=SIGUSR1`` into the lock file only once its
handler is installed, so a daemon that cannot take the signal is never sent one (SIGUSR1's default
action would end it)."""
_RESET_TARGETS: weakref.WeakSet[Daemon] = weakref.WeakSet()
_reset_handler_installed = False


def _on_reset_signal(signum, _frame) -> None:
    for d in list(_RESET_TARGETS):
        d.request_reset("SIGUSR1")


def _install_reset_handler() -> bool:
    """Install the process-wide SIGUSR1 handler (main thread only); True when it is in place."""
    global _reset_handler_installed
    if not _reset_handler_installed and threading.current_thread() is threading.main_thread():
        signal.signal(RESET_SIGNAL, _on_reset_signal)
        _reset_handler_installed = True
    return _reset_handler_installed



@dataclass
class DaemonStats:
    cycles: int = 0
    learning_cycles: int = 0
    theta_frames: int = 0
    status_frames: int = 0
    state_saves: int = 0
    state_save_failures: int = 0
    foreign_frames: int = 0
    """frames with railcal's output IDs that railcal did not send (another node on the bus)"""
    learning_resets: int = 0
    """learning resets in this process (ResetLearning rising edge, SIGUSR1 from railcal reset-learning)"""


class Daemon:
    """``railcal run``.

    :param cfg: validated configuration.
    :param base_dir: where relative DBC paths are resolved (the config file's directory).
    :param bus_factory: builds the python-can bus (tests and the demo pass a virtual bus).
    :param on_cycle: called with each :class:`CycleResult` and its sample (recording, display).
    :param source: the configuration file's name, for the start-up refusals (``FILE: key: reason``).
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None,
                 bus_factory: Callable[..., can.BusABC] | None = None,
                 on_cycle: Callable[[CycleResult, CycleSample], None] | None = None,
                 notifier: Notifier | None = None, route: OutputRoute | None = None,
                 source: str | None = None) -> None:
        self.cfg = cfg
        lc = cfg.learning
        pre = preflight(cfg, base_dir, source)  # exactly what check-config runs: refuse what cannot work
        for w in pre.warnings:
            log.warning("configuration", extra={"warning": w})
        self._pre = pre
        dbcs = pre.codec.dbcs
        self.route = route or pre.route
        self.xcp: XcpStack | None = None
        """the XCP session, route and source (``output.route = "xcp"`` or inputs with ``a2l_measurement``)"""
        if cfg.output.xcp is not None and ((route is None and cfg.output.route == "xcp") or
                                           any(s.a2l_measurement for s in cfg.inputs.values())):
            from railcal.xcp.route import open_xcp

            self.xcp = open_xcp(cfg, cfg.output.xcp, pre.a2l, base_dir=base_dir,
                                start=False,  # started by run(), once the bus is up
                                with_route=route is None and cfg.output.route == "xcp")
            self.route = route or self.xcp.route
        self.store = StateStore(cfg.state.directory,
                                StateIdentity.from_config(cfg, getattr(self.route, "frame_id", None)))
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self._reset_pending: str | None = None
        self._reset_prev: bool | None = None
        takes = ()
        if _install_reset_handler():
            _RESET_TARGETS.add(self)
            takes = (f"reset-learning={RESET_SIGNAL.name}",)
        # a second daemon on this directory: StateLockedError (exit 2) naming the holder
        try:
            self.store.lock(takes=takes)
        except BaseException:
            _RESET_TARGETS.discard(self)
            raise
        try:
            self._init(cfg, base_dir, dbcs, bus_factory, on_cycle, notifier)
        except BaseException:
            self._release()
            raise

    def _init(self, cfg: DaemonConfig, base_dir: Path | None, dbcs: DbcSet,
              bus_factory: Callable[..., can.BusABC] | None,
              on_cycle: Callable[[CycleResult, CycleSample], None] | None, notifier: Notifier | None) -> None:
        lc = cfg.learning
        report = self.store.load()
        for p in report.problems:
            log.error("state file invalid", extra={"problem": p})
        for n in report.notes:
            log.warning("state", extra={"note": n})
        patterns: dict[int, list[float]] = {}
        offsets: dict[str, float] = {}
        self.seq = 0
        if report.state is not None:
            patterns = report.state.cells
            offsets = report.state.offsets
            log.info("state restored", extra={"file": report.used, "seq": report.state.seq, "cells": len(patterns)})
            self.seq = report.state.seq
        elif not report.problems:
            log.info("no learned state yet", extra={"dir": str(cfg.state.directory)})
        self.restored = report
        self.chain = InputChain(cfg, base_dir, dbcs=dbcs, learner=Learner(cfg, patterns, offsets=offsets),
                                on_cycle=self._cycle, codec=self._pre.codec)
        self.xcp_source = self.xcp.source if self.xcp is not None else None
        if self.xcp_source is not None:
            self.xcp_source.attach(self.chain)  # its inputs' timeouts and rejection counts in the chain
        self.status_codec = self._pre.status
        # without a cycle reference in the route, the ECU's echo cannot say which answer it used
        self.chain.applied_ref = getattr(self.route, "cycle_ref_signal", None) is not None
        self._own_ids = self.route.sent_ids() | self.status_codec.ids
        self._own_std = {fid for fid, ext in self._own_ids if not ext}
        self._own_ext = {fid for fid, ext in self._own_ids if ext}
        filters = self.chain.kernel_filters()
        if filters:  # listen to our own IDs too: a frame with them that we did not send is a foreign sender
            filters = filters + [{"can_id": fid, "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext}
                                 for fid, ext in sorted(self._own_ids)]
        self.edge = BusEdge(cfg.bus, filters, bus_factory)
        self.on_cycle = on_cycle
        self.recorder = Recorder(cfg.record)
        if self.xcp is not None:  # the XCP master's own frames go into the frame log too (replayable DAQ)
            self.recorder.attach_xcp(self.xcp.session)
        self.notifier = notifier or Notifier()
        self.stats = DaemonStats()
        self.resets = report.state.resets if report.state is not None else 0
        """learning resets of this state directory (persisted with the state)"""
        self._reset_input = "reset_learning" in cfg.inputs
        self._lead_auto = cfg.learning.lead == "auto"
        self._latch_cycles = 0
        self.stop_event = threading.Event()
        self.bus_down = False
        self.last_result: CycleResult | None = None
        self._cycle_ref: int | None = None
        self._last_saved_iteration = -1
        self._model_rejections_seen = 0
        self._model_rejected_last = False

    @property
    def codec(self) -> InputCodec:
        """The input chain's codec (rejection and E2E counters)."""
        return self.chain.codec

    @property
    def learner(self) -> Learner:
        return self.chain.learner  # type: ignore[return-value]

    @property
    def assembler(self):
        return self.chain.assembler

    # -- main loop ---------------------------------------------------------------------------------
    def stop(self) -> None:
        """Ask the main loop to finish; safe to call from a signal handler.

        Besides the event, a ``None`` goes into the receive queue: on CPython 3.11,
        ``SimpleQueue.get(timeout=...)`` waits *forever* when a signal handler runs past the
        deadline of the wait it interrupted (after EINTR the remaining time is negative and is
        taken as "block"), so a SIGTERM arriving while the bus is quiet or in reopen backoff left
        the daemon hanging. The handler runs before ``get`` re-checks the queue, so the item
        wakes it at once. ``SimpleQueue.put`` is reentrant (documented), so this is signal-safe."""
        self.stop_event.set()
        self.q.put(None)

    def run(self, max_cycles: int | None = None, max_seconds: float | None = None) -> int:
        """Run until :meth:`stop` (SIGTERM), ``max_cycles`` cycles or ``max_seconds``; returns 0.

        On socketcan the frames are read in this thread (:meth:`_run_inline`); other interfaces
        (python-can's recv) get a reader thread and a queue (:meth:`_run_queued`)."""
        if self.cfg.bus.interface == "socketcan":
            self.edge.rx_wait_s = INLINE_WAIT_S
        if not self.edge.open_with_backoff(self.stop_event, self._feed_watchdog):
            self._release()
            return 0
        self._status_period = self.cfg.output.status_period_ms / 1000.0
        self._next_theta = self._next_status = time.monotonic()
        if self.xcp is not None:
            self.xcp.session.start()  # connects in the background; Freeze.XCP until it is up
        t_end = time.monotonic() + max_seconds if max_seconds else None
        try:
            if self.edge.inline:
                self._run_inline(max_cycles, t_end)
            else:
                self._run_queued(max_cycles, t_end)
        finally:
            self.shutdown()
        return 0

    def _run_inline(self, max_cycles: int | None, t_end: float | None) -> None:
        edge, stop = self.edge, self.stop_event
        while not stop.is_set():
            try:
                item = edge.recv_inline()
            except BusError as exc:
                self._bus_lost()
                edge.lose(exc)
                self.notifier.status(f"bus lost ({exc}); reopening")
                if not edge.reopen(stop, self._feed_watchdog, deadline=t_end):
                    return
                self._bus_back()
                if not edge.inline:  # the reopened socket has no bounded receive: a reader thread then
                    self._run_queued(max_cycles, t_end)
                    return
                continue
            if (item is not None and self._received(item, max_cycles)) or self._periodic(t_end):
                return

    def _run_queued(self, max_cycles: int | None, t_end: float | None) -> None:
        self.edge.start_reader(self.q)
        if self.xcp_source is not None:  # an XCP sample wakes q.get at once (None: the "nothing received" tick)
            self.xcp_source.wake = lambda: self.q.put(None)
        while not self.stop_event.is_set():
            wait = max(0.0, min(self._next_theta, self._next_status) - time.monotonic())
            try:
                item = self.q.get(timeout=min(wait, 0.05))
            except queue.Empty:
                item = None
            if item is BUS_LOST:
                self._bus_lost()
            elif item is BUS_BACK:
                self._bus_back()
            elif item is not None and self._received(item, max_cycles):
                return
            if self._periodic(t_end):
                return

    def _feed_watchdog(self) -> None:
        self.notifier.watchdog(time.monotonic())

    def _received(self, item: can.Message, max_cycles: int | None) -> bool:
        """One received frame through the codec and the cycle path; True once ``max_cycles`` is reached."""
        self._frame(item)
        return max_cycles is not None and self.stats.cycles >= max_cycles

    def _periodic(self, t_end: float | None) -> bool:
        """Work due by the clock (cycle close by time, theta and status periods, watchdog);
        True when ``max_seconds`` is over."""
        if self._reset_pending is not None:
            source, self._reset_pending = self._reset_pending, None
            self.reset_learning(source)
        if self.xcp is not None:
            if self.xcp_source is not None:
                self.xcp_source.drain(self.chain)  # XCP inputs, on this thread (InputChain is not thread-safe)
            mask = Freeze.XCP | Freeze.READBACK
            self.learner.external_freeze = (self.learner.external_freeze & ~mask) | self.xcp.freeze_bits()
        self.chain.tick(time.time())
        now_m = time.monotonic()
        if now_m >= self._next_theta:
            self._send_theta()
        if now_m >= self._next_status:
            self._send_status()
            self._next_status = now_m + self._status_period
            self.notifier.status(self.status_text())
        self.notifier.watchdog(now_m)
        return t_end is not None and now_m >= t_end

    def _frame(self, msg: can.Message) -> None:
        self.recorder.frame(msg)
        aid = msg.arbitration_id
        if aid in (self._own_ext if msg.is_extended_id else self._own_std):
            self._foreign(msg)
            return
        accepted = self.chain.feed(msg)
        if self._reset_input and accepted:
            for ch, value in accepted:
                if ch.name == "reset_learning":
                    self._reset_edge(value)

    def _reset_edge(self, value: float) -> None:
        """``BENCH_Control.ResetLearning``: the rising edge 0 -> 1 resets (DBC: "rising edge 0 to 1
        acts"). The first value after start or a bus loss only arms it, so a bit held at 1 does not
        reset again at every restart."""
        on = value >= 0.5
        if on and self._reset_prev is False:
            self.reset_learning("ResetLearning")
        self._reset_prev = on

    def request_reset(self, source: str) -> None:
        """Ask the main loop to reset the learned state (signal-safe: a flag and a queue wake-up)."""
        self._reset_pending = source
        self.q.put(None)

    def reset_learning(self, source: str) -> None:
        """Learned state back to the default (theta = 1 in every cell, O2 offsets 0, diagnostic
        cleared, a fresh warm-up), counted, logged, saved at once and theta 1 sent."""
        before = self.learner.reset_learning()
        self.stats.learning_resets += 1
        self.resets += 1
        self._last_saved_iteration = -1
        log.warning("learning reset: learned state back to the default (theta = 1)",
                    extra={"source": source, "resets": self.resets, "cells": len(before),
                           "theta_before": {str(c): round(t, 5) for c, t in sorted(before.items())}})
        self.save_state()
        self._send_theta()
        self.notifier.status(self.status_text())

    def _foreign(self, msg: can.Message) -> None:
        """A frame with one of our output IDs that we did not send (our socket does not receive
        its own frames): another node writes the ECU's correction. Learning stops (and, with
        ``output.on_foreign_sender = "stop_sending"``, so does theta)."""
        st = self.stats
        st.foreign_frames += 1
        self.learner.external_freeze |= Freeze.FOREIGN_SENDER
        if st.foreign_frames == 1 or st.foreign_frames % 1000 == 0:
            log.error("foreign sender: a frame with railcal's output ID was not sent by railcal; learning frozen",
                      extra={"id": f"0x{msg.arbitration_id:X}", "extended": msg.is_extended_id,
                             "data": bytes(msg.data).hex(), "count": st.foreign_frames})

    def _cycle(self, res: CycleResult | None, sample: CycleSample) -> None:
        assert res is not None
        self.last_result = res
        self._cycle_ref = sample.counter if sample.counter is not None else res.index
        st = self.stats
        st.cycles += 1
        st.learning_cycles += res.learning
        if self._lead_auto:
            self._follow_latch()
        rej = self.learner.model_rejections
        self._model_rejected_last = rej != self._model_rejections_seen
        if self._model_rejected_last:
            self._model_rejections_seen = rej
        self._send_theta()
        if not self.notifier.ready_sent and res.model_valid:
            self.notifier.ready(self.status_text())
        every = self.cfg.state.save_every_iterations
        if res.iteration != self._last_saved_iteration and res.iteration % every == 0 and res.learning:
            self.save_state()
            self._last_saved_iteration = res.iteration
        n = self.cfg.log.cycle_every
        if n and st.cycles % n == 0:
            log.info("cycle", extra={"cycle": res.index, "theta": round(res.theta, 5), "cell": res.cell,
                                     "learning": res.learning, "freeze": ",".join(Freeze.describe(res.freeze)) or "-",
                                     "error": None if res.error is None else round(res.error, 6),
                                     "iteration": res.iteration, "rejected": self.codec.rejections.total})
        self.recorder.cycle(res, sample)
        if self.on_cycle is not None:
            self.on_cycle(res, sample)

    def _follow_latch(self) -> None:
        """``lead = "auto"``: 1 + the lambda transport delay + the measured latch delay (cycles an
        answer reaches the injection after the one it was meant for; from the echo's cycle
        reference, :attr:`railcal.daemon.applied.AppliedTracker.latch_cycles`, with hysteresis)."""
        applied = self.chain.applied
        if applied is None or not self.chain.applied_ref:
            return
        latch = applied.latch_cycles
        if latch == self._latch_cycles:
            return
        base = self.cfg.learning.resolved_lead(self.cfg.model.sensor_delay_cycles)
        old = self.learner.settings.lead
        lead = self.learner.set_lead(base + latch)
        self._latch_cycles = latch
        log.info("lead follows the measured latch delay",
                 extra={"lead": lead, "lead_before": old, "latch_delay_cycles": latch,
                        "mean_delay": round(applied.mean_delay or 0.0, 3), "on_time_share": applied.on_time_share})

    def _bus_lost(self) -> None:
        self.bus_down = True
        self._reset_prev = None  # the ResetLearning edge is armed again by the first value after the gap
        self.learner.external_freeze |= Freeze.BUS
        self.chain.restart_after_gap()
        log.warning("learning frozen: bus lost")

    def _bus_back(self) -> None:
        self.bus_down = False
        self.learner.external_freeze &= ~Freeze.BUS
        log.info("bus back; learning resumes after the warm-up")

    # -- output ------------------------------------------------------------------------------------
    def _send_theta(self) -> None:
        """Send theta now; the next periodic send is one theta period later."""
        self._next_theta = time.monotonic() + self.cfg.output.theta_period_ms / 1000.0
        if self.bus_down:
            return
        if self.stats.foreign_frames and self.cfg.output.on_foreign_sender == "stop_sending":
            return
        theta = self.learner.theta
        if self.route.deliver(theta, self.learner.cell, True, self._cycle_ref, self.edge.send):
            self.stats.theta_frames += 1
            self.chain.sent(self._cycle_ref, theta)

    def learn_state(self) -> str:
        r = self.last_result
        if r is None:
            return "init"
        if r.learning:
            return "learning"
        if r.freeze & Freeze.DISABLED:
            return "disabled"
        if not self.learner.warmup.has_learned and r.freeze == 0:
            return "init"
        return "frozen"

    def fault_bits(self) -> int:
        """The ``FaultBits`` mask (:class:`railcal.codec.status.Fault`)."""
        bits = 0
        if self.chain.protected and not self.chain.trusted():
            bits |= Fault.INPUT_E2E
        r = self.last_result
        if r is not None and r.freeze & Freeze.STALE:
            bits |= Fault.INPUT_TIMEOUT
        lc = self.cfg.learning
        th = self.learner.theta
        if th <= lc.theta_min + 1e-9 or th >= lc.theta_max - 1e-9:
            bits |= Fault.THETA_AT_LIMIT
        if self.route.refused:
            bits |= Fault.NUMERICAL
        if self.edge.stats.tx_failed:
            bits |= Fault.THETA_TX
        if self.learner.diag is not None and self.learner.diag.active:
            bits |= Fault.DIAGNOSTIC
        if self.store.failing:
            bits |= Fault.STATE_SAVE_FAILED
        if self.stats.foreign_frames:
            bits |= Fault.FOREIGN_SENDER
        if self._model_rejected_last:
            bits |= Fault.MODEL_REJECTS
        if self.learner.external_freeze & Freeze.APPLIED_DIFFERS:
            bits |= Fault.APPLIED_DIFFERS
        bits |= self.xcp.fault_bits() if self.xcp is not None else self.route.fault_bits()
        return int(bits)

    def status_values(self) -> StatusValues:
        r = self.last_result
        applied = self.chain.applied
        return StatusValues(self.learn_state(), (r.freeze if r else 0) | self.learner.external_freeze,
                            self.fault_bits(), r.iteration if r else 0, r.error if r else None,
                            applied.on_time_share if applied is not None else None)

    def _send_status(self) -> None:
        if self.bus_down:
            return
        for frame in self.status_codec.encode(self.status_values()):
            if self.edge.send(frame):
                self.stats.status_frames += 1

    def status_text(self) -> str:
        r = self.last_result
        why = ",".join(Freeze.describe(r.freeze)) if r else "no cycle yet"
        return f"{self.learn_state()} theta={self.learner.theta:.4f} cell={self.learner.cell} " \
               f"iteration={r.iteration if r else 0} freeze={why or '-'}" + \
               (f" xcp={self.xcp.session.state}" if self.xcp is not None else "") + \
               (f" state_save_failing={self.store.last_error}" if self.store.failing else "")

    # -- persistence / shutdown ----------------------------------------------------------------------
    def learned_state(self) -> LearnedState:
        return LearnedState(self.cfg.learning.cycles_per_iteration, self.learner.patterns(),
                            {c: e.updates // self.cfg.learning.cycles_per_iteration
                             for c, e in self.learner.cells.items()}, self.learner.offsets(), resets=self.resets)

    def save_state(self) -> None:
        st = self.learned_state()
        self.seq += 1
        st.seq = self.seq
        try:
            self.store.save(st)
            self.stats.state_saves += 1
        except StateError as exc:
            self.stats.state_save_failures += 1
            log.error("state save failed", extra={"error": str(exc)})

    def shutdown(self) -> None:
        self.notifier.stopping()
        if self.learner.cells:
            self.save_state()
        self.route.close()  # XCP: the neutral value or the reference page, then disconnect (bounded)
        if self.xcp is not None:
            self.xcp.close()
        self.edge.close()
        self.recorder.close()
        self._release()
        log.info("stopped", extra={"cycles": self.stats.cycles, "theta": round(self.learner.theta, 5),
                                   "frames_rx": self.edge.stats.rx, "frames_tx": self.edge.stats.tx,
                                   "rejected": self.codec.rejections.total, "kernel_drops": self.edge.stats.kernel_drops,
                                   "e2e_lost": self.e2e_lost_frames(), "missed_cycles": self.assembler.missed_cycles,
                                   "learning_cycles": self.stats.learning_cycles})

    def _release(self) -> None:
        """Unlock the state directory; no more reset requests for this daemon."""
        _RESET_TARGETS.discard(self)
        self.store.unlock()

    def e2e_lost_frames(self) -> int:
        """Relevant frames lost on the way, from the gaps in the senders' E2E counters (every check)."""
        return self.codec.e2e_counts().lost

    def counters(self) -> dict:
        """Frame and rejection counters (for summaries, status and tests)."""
        e = self.edge.stats
        out = self.chain.counters()
        out.update({
            "frames_rx": e.rx, "frames_tx": e.tx, "kernel_drops": e.kernel_drops, "tx_failed": e.tx_failed,
            "tx_retries": e.tx_retries, "bus_lost": e.lost, "bus_reopens": e.reopens,
            "error_frames": e.error_frames, "cycles": self.stats.cycles,
            "learning_cycles": self.stats.learning_cycles, "state_saves": self.stats.state_saves,
            "state_save_failures": self.stats.state_save_failures, "state_save_failing": self.store.failing,
            "state_last_error": self.store.last_error, "foreign_frames": self.stats.foreign_frames,
            "theta_refused": self.route.refused, "learning_resets": self.stats.learning_resets,
            "lead": self.learner.settings.lead,
            "resets_total": self.resets,
        })
        if self.xcp is not None:
            out.update(self.xcp.counters())
        return out
