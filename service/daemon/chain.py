"""The input chain: sources -> codec -> cycle assembler -> guard -> learner, as one object.

The daemon, ``replay``, ``record`` and ``monitor`` all feed frames (or values) into an
:class:`InputChain`; it owns what must be the same everywhere: which messages are E2E protected
and whether they are trusted, the rejection counts, the cycle assembly, the learner and the
freeze counts. A source is anything that yields inputs:

- frames from a bus or a log: :meth:`InputChain.feed` (decoded, checked and counted by the codec);
- values read some other way (XCP DAQ or polling): :meth:`InputChain.feed_values` with values in
  SI units that the source has already range-checked; they enter the assembler exactly as decoded
  frames do.

Closed cycles go to the learner (when the chain has one) and then to ``on_cycle``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import can

from railcal.codec.dbcload import DbcSet
from railcal.codec.inputs import Channel, InputCodec
from railcal.codec.status import Freeze
from railcal.config import DaemonConfig
from railcal.daemon.applied import AppliedTracker
from railcal.daemon.assembler import CycleAssembler, CycleSample
from railcal.daemon.learner import CycleResult, Learner

OnCycle = Callable[[CycleResult | None, CycleSample], None]


class InputChain:
    """:param cfg: the daemon configuration (``dbc``, ``inputs``, ``cycle`` and the learner's sections).
    :param base_dir: where relative DBC paths are resolved.
    :param learner: a prepared learner (restored state), ``True`` for a fresh one, ``False`` for a
        chain that only assembles cycles (``record``, ``monitor``).
    :param on_cycle: called with (result or None without a learner, sample) for each closed cycle.
    :param codec: an input codec already built for ``cfg`` (the daemon's preflight made one).
    """

    def __init__(self, cfg: DaemonConfig, base_dir: Path | None = None, *, dbcs: DbcSet | None = None,
                 learner: Learner | bool = True, on_cycle: OnCycle | None = None, fast: bool = True,
                 codec: InputCodec | None = None) -> None:
        self.cfg = cfg
        self.codec = codec or InputCodec(cfg, base_dir, dbcs=dbcs, fast=fast)
        cyc = cfg.cycle
        self.assembler = CycleAssembler({n: c.timeout_s for n, c in self.codec.channels.items()},
                                        self.codec.fixed, cyc.source,
                                        wrap=cyc.counter_wrap or self.codec.counter_wrap("cycle_counter") or 65536,
                                        max_jump=cyc.counter_max_jump)
        self.learner: Learner | None = Learner(cfg) if learner is True else (learner or None)
        self.protected: list[str] = self.codec.protected_messages()
        """names of the subscribed messages with E2E protection: learning needs all of them VALID"""
        self.on_cycle = on_cycle
        self.cycles = 0
        self.learning_cycles = 0
        self.freeze_counts: dict[str, int] = {}
        self.last_result: CycleResult | None = None
        self.last_sample: CycleSample | None = None
        """the last closed cycle (what a live view shows beside the learner's result)"""
        self.applied_ref = True
        """the echo's cycle reference is meaningful (False: the route carries none to the ECU)"""
        self.applied: AppliedTracker | None = None
        """the ECU's echo against what was sent (when ``theta_applied`` is mapped)"""
        if "theta_applied" in cfg.inputs and self.learner is not None:
            self.applied = AppliedTracker(delay_cycles=cfg.model.sensor_delay_cycles)
            self._applied_values = set(cfg.inputs["theta_source"].applied_values) \
                if "theta_source" in cfg.inputs else None

    @property
    def dbcs(self) -> DbcSet:
        return self.codec.dbcs

    @property
    def rejections(self):
        """Counters of everything refused, by input/message and reason (the codec's)."""
        return self.codec.rejections

    def kernel_filters(self) -> list[dict]:
        return self.codec.kernel_filters()

    # -- sources -----------------------------------------------------------------------------------
    def feed(self, msg: can.Message) -> list[tuple[Channel, float]]:
        """One frame: decoded and checked by the codec, accepted values into the assembler; a
        cycle it closes runs the learner. Returns the accepted (input, SI value) pairs."""
        accepted = self.codec.decode(msg)
        if accepted:
            t = msg.timestamp
            update = self.assembler.update
            for ch, value in accepted:
                sample = update(ch.name, value, t)
                if sample is not None:
                    self._cycle(sample)
        return accepted

    def feed_values(self, values: Iterable[tuple[str, float]], t: float) -> None:
        """Values from a non-frame source (SI units, already checked by that source)."""
        update = self.assembler.update
        for name, value in values:
            sample = update(name, value, t)
            if sample is not None:
                self._cycle(sample)

    def tick(self, t: float) -> None:
        """Close a speed-delimited cycle whose time is up (call on a timer)."""
        sample = self.assembler.tick(t)
        if sample is not None:
            self._cycle(sample)

    # -- trust and cycles --------------------------------------------------------------------------
    def trusted(self) -> bool:
        """Every protected message's E2E state machine is VALID."""
        if not self.protected:
            return True
        t = self.codec.e2e_trusted()
        return all(t.get(n, False) for n in self.protected)

    def _cycle(self, sample: CycleSample) -> None:
        self.cycles += 1
        self.last_sample = sample
        res = None
        if self.learner is not None:
            if self.applied is not None:
                self._judge_applied(sample, self.applied, self.learner)
            res = self.learner.cycle(sample, self.trusted())
            self.last_result = res
            self.learning_cycles += res.learning
            if res.freeze:
                for name in Freeze.describe(res.freeze):
                    self.freeze_counts[name] = self.freeze_counts.get(name, 0) + 1
        if self.on_cycle is not None:
            self.on_cycle(res, sample)

    def _judge_applied(self, sample: CycleSample, tracker: AppliedTracker, learner: Learner) -> None:
        """Learn only from an injection that used the theta railcal sent for it (``tracker`` and
        ``learner``: this chain's, when it has both)."""
        c = sample.counter if sample.counter is not None else sample.index
        v = sample.values
        stale = sample.stale
        applied = v.get("theta_applied") if "theta_applied" not in stale else None
        ref = v.get("theta_applied_ref") if (self.applied_ref and "theta_applied_ref" in v
                                             and "theta_applied_ref" not in stale) else None
        mine = True
        if self._applied_values is not None:
            src = v.get("theta_source")
            mine = src is not None and "theta_source" not in stale and int(src) in self._applied_values
        tracker.echo(c - 1, applied, None if ref is None else int(ref), mine)
        verdict = tracker.check(c)
        if verdict.differs:
            learner.external_freeze |= Freeze.APPLIED_DIFFERS
        else:
            learner.external_freeze &= ~Freeze.APPLIED_DIFFERS

    def sent(self, cycle_ref: int | None, theta: float) -> None:
        """The daemon sent ``theta`` as the answer for injection ``cycle_ref``."""
        if self.applied is not None and cycle_ref is not None:
            self.applied.sent(cycle_ref, theta)

    def restart_after_gap(self) -> None:
        """After a bus outage: forget every received value, restart the model and the warm-up."""
        self.assembler.forget()
        if self.learner is not None:
            self.learner.restart_after_gap()

    # -- counters ----------------------------------------------------------------------------------
    def counters(self) -> dict:
        """Input-side counters: rejections, E2E losses, frames per message, cycles, freezes."""
        c = self.codec
        e2e = c.e2e_counts()
        return {
            "frames_rejected": c.rejections.total,
            "rejected_by_reason": dict(c.rejections.by_reason),
            "rejected_by_input": dict(c.rejections.by_input),
            "frames_by_message": c.frames_by_message(),
            "frames_unknown": c.unknown_frames,
            "e2e_lost": e2e.lost, "e2e_repeated": e2e.repeated, "e2e_wrong_sequence": e2e.wrong_sequence,
            "e2e_wrong_crc": e2e.wrong_crc,
            "model_rejections": self.learner.model_rejections if self.learner is not None else 0,
            "cycles": self.cycles, "learning_cycles": self.learning_cycles,
            "missed_cycles": self.assembler.missed_cycles,
            "frames_implausible": c.rejections.implausible_frames_total,
            "counter_backwards": self.assembler.counter_backwards, "counter_jumps": self.assembler.counter_jumps,
            "counter_out_of_range": self.assembler.counter_out_of_range, "counter_resyncs": self.assembler.resyncs,
            "freeze_counts": dict(self.freeze_counts),
            **(self.applied.counters() if self.applied is not None else {}),
        }
