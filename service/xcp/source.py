"""Inputs read over XCP: A2L MEASUREMENTs by DAQ on an ECU event, or by polling, into the input chain.

An input with ``a2l_measurement`` (:class:`railcal.xcp.settings.XcpInputSpec`) is read over the
route's :class:`railcal.xcp.route.XcpSession` (one session per ECU): ``mode = "daq"`` puts it into
the DAQ list of its event (the A2L's default event unless ``event`` is given), ``mode = "poll"``
reads it by SHORT_UPLOAD every ``poll_ms`` on the session's worker thread. The physical value (A2L
COMPU_METHOD) is converted from ``unit`` (default: the MEASUREMENT's unit) to SI with
:func:`railcal.codec.units.to_si` (exhaust O2 from lambda or mole fraction as for a DBC signal) and
checked exactly as the codec checks a DBC signal: finite, within ``min``..``max`` (default
:data:`railcal.config.INPUTS`), and no faster than ``max_rate_per_s`` (a persisting step is
accepted on its ``RATE_RESYNC``-th value). Refused values are counted by input and reason
(``decode``, ``non_finite``, ``range``, ``rate``) and never reach the model.

**Threads.** :class:`railcal.daemon.chain.InputChain` is not thread-safe, so nothing here touches
it outside :meth:`XcpSource.drain`. DAQ samples arrive on pyxcp's receive thread and polls on the
session's worker; both only put ``(time, {measurement: physical})`` into :attr:`XcpSource.queue`
(a :class:`queue.SimpleQueue`) and then call :attr:`XcpSource.wake` if set. The daemon calls
:meth:`XcpSource.drain` on its own thread in its periodic work (``Daemon._periodic``, which runs
after every received frame and at least every 10 ms inline on socketcan, 50 ms queued); with the
queued receive loop it sets ``wake = lambda: daemon.q.put(None)`` so a sample wakes its
``q.get`` at once (``None`` is the loop's "nothing received" tick). :meth:`drain` converts, checks
and feeds the values with :meth:`InputChain.feed_values`, the ``cycle_counter`` of a sample last:
the values that arrive with a counter change belong to the cycle it closes, as the ECU's DBC
frames do (its ``LAMBDA_Status`` before the ``ECU_Engine`` frame with the counter).

Time stamps are the receive time (``time.time()``, the base of python-can's frame stamps on
socketcan and the virtual bus), so XCP and DBC inputs age on one clock.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from railcal.codec.inputs import Channel, Rejections, accept_value, judge_value
from railcal.codec.units import to_si
from railcal.config import INPUTS
from railcal.errors import ConfigError
from railcal.xcp.a2l import A2l, Event, Measurement
from railcal.xcp.errors import A2lError, XcpNegativeResponse
from railcal.xcp.settings import daq_event, input_unit

log = logging.getLogger("railcal.xcp.source")

DEFAULT_TIMEOUT_S = 0.5
"""Stale after this without a value when the event has no cycle time (per engine cycle) and no
``timeout_ms`` is given: 5 x 100 ms, the DBC inputs' default for a message without a cycle time."""


@dataclass
class XcpInput:
    """One input read over XCP.

    :ivar name: the logical input (``engine_speed``).
    :ivar measurement: its A2L MEASUREMENT.
    :ivar mode: ``"daq"`` or ``"poll"``.
    :ivar event: the DAQ event (``mode == "daq"``).
    :ivar poll_s: the poll period (``mode == "poll"``).
    :ivar channel: conversion to SI, plausibility bounds, rate limit and timeout (the codec's type).
    """

    name: str
    measurement: Measurement
    mode: str
    event: Event | None
    poll_s: float | None
    channel: Channel


def xcp_inputs(inputs: Mapping[str, Any], a2l: A2l) -> dict[str, XcpInput]:
    """The inputs of ``[inputs]`` that name an ``a2l_measurement``, resolved against the A2L.

    :raises ConfigError: ``inputs.X...: reason`` (unknown measurement or event, unit of another dimension).
    """
    out: dict[str, XcpInput] = {}
    for name, spec in inputs.items():
        if getattr(spec, "a2l_measurement", None) is None:
            continue
        if name not in INPUTS:
            raise ConfigError(f"inputs.{name}: unknown input")
        dim, _, (lo, hi), rate = INPUTS[name]
        try:
            m = a2l.measurement(spec.a2l_measurement)
        except A2lError as e:
            raise ConfigError(f"inputs.{name}.a2l_measurement: {e}") from None
        try:
            conv = to_si(input_unit(name, spec, m), dim, spec.relative, spec.ambient_pa)
        except ConfigError as e:
            raise ConfigError(f"inputs.{name}.unit: A2L MEASUREMENT {m.name}: {e}") from None
        event, poll_s = None, None
        if spec.mode == "daq":
            try:
                event = daq_event(spec, m, a2l)
            except A2lError as e:
                raise ConfigError(f"inputs.{name}.event: {e}") from None
            if m.events and event.number not in m.events:
                raise ConfigError(f"inputs.{name}.event: {m.name} allows DAQ on events {list(m.events)}, "
                                  f"not {event.short_name} ({event.number})")
            period = event.cycle_s
        else:
            poll_s = spec.poll_ms / 1000.0
            period = poll_s
        timeout = spec.timeout_ms / 1000.0 if spec.timeout_ms else (5.0 * period if period else DEFAULT_TIMEOUT_S)
        ch = Channel(name, m.name, conv, spec.min if spec.min is not None else lo,
                     spec.max if spec.max is not None else hi,
                     spec.max_rate_per_s if spec.max_rate_per_s is not None else rate, timeout,
                     spec.quantity if name == "exhaust_o2" else None)
        out[name] = XcpInput(name, m, spec.mode, event, poll_s, ch)
    return out


@dataclass
class _Poll:
    period_s: float
    names: list[str]
    next_due: float = 0.0


@dataclass
class SourceStats:
    """What the source received and fed."""

    samples: Counter = field(default_factory=Counter)
    """samples received by mode (``daq``, ``poll``)"""
    values_fed: int = 0
    poll_errors: Counter = field(default_factory=Counter)
    """negative responses to polls by ERR_* name (the link stays up)"""


class XcpSource:
    """XCP-mapped inputs into an :class:`railcal.daemon.chain.InputChain` (see the module docstring).

    :param session: the XCP session (not yet started: DAQ lists are registered here); None for a
        source fed with :meth:`push` (``railcal replay``: samples decoded from a log).
    :param inputs: from :func:`xcp_inputs`.
    """

    def __init__(self, session, inputs: Mapping[str, XcpInput]) -> None:
        self.session = session
        self.inputs = dict(inputs)
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.wake: Callable[[], None] | None = None
        """called (from the DAQ or worker thread) after each sample is queued"""
        self.rejections = Rejections()
        """refused values by input and reason; :meth:`attach` shares the chain's"""
        self.stats = SourceStats()
        self._by_measurement: dict[str, list[XcpInput]] = {}
        daq: dict[int, list[str]] = {}
        polls: dict[float, list[str]] = {}
        for inp in self.inputs.values():
            self._by_measurement.setdefault(inp.measurement.name, []).append(inp)
            if inp.mode == "daq":
                names = daq.setdefault(inp.event.number, [])  # type: ignore[union-attr]
            else:
                names = polls.setdefault(inp.poll_s, [])  # type: ignore[arg-type]
            if inp.measurement.name not in names:
                names.append(inp.measurement.name)
        if session is not None:
            for event, names in daq.items():
                session.add_daq(event, names, self._daq_sample)
        self._polls = [_Poll(p, names) for p, names in sorted(polls.items())] if session is not None else []
        self._closed = False
        if session is not None:
            session.attach(self)

    # -- for the daemon (its thread)

    def timeouts(self) -> dict[str, float]:
        """Per input, the age beyond which it is stale (for the cycle assembler)."""
        return {n: i.channel.timeout_s for n, i in self.inputs.items()}

    def attach(self, chain) -> None:
        """Make ``chain`` judge these inputs' staleness and count their refusals with its own."""
        chain.assembler.timeouts.update(self.timeouts())
        self.rejections = chain.rejections

    def drain(self, chain) -> int:
        """Feed every queued sample into ``chain`` (call on the chain's thread); returns values fed."""
        fed = 0
        while True:
            try:
                t, values = self.queue.get_nowait()
            except queue.Empty:
                return fed
            accepted: list[tuple[str, float]] = []
            counter: tuple[str, float] | None = None
            for meas, raw in values.items():
                for inp in self._by_measurement.get(meas, ()):
                    v = self._check(inp.channel, raw, t)
                    if v is None:
                        continue
                    if inp.name == "cycle_counter":
                        counter = (inp.name, v)
                    else:
                        accepted.append((inp.name, v))
            if counter is not None:
                accepted.append(counter)
            if accepted:
                chain.feed_values(accepted, t)
                fed += len(accepted)
                self.stats.values_fed += len(accepted)

    def _check(self, ch: Channel, raw: float, t: float) -> float | None:
        """The codec's checks of one value (:func:`railcal.codec.inputs.judge_value`), committed at once."""
        v = judge_value(ch, raw, t, self.rejections)
        if v is not None:
            accept_value(ch, v, t)
        return v

    def close(self) -> None:
        """Stop feeding; the session disconnects when its last user is done."""
        if self._closed:
            return
        self._closed = True
        if self.session is not None:
            self.session.release()

    def counters(self) -> dict:
        return {"xcp_samples_daq": self.stats.samples["daq"], "xcp_samples_poll": self.stats.samples["poll"],
                "xcp_values_fed": self.stats.values_fed, "xcp_poll_errors": dict(self.stats.poll_errors)}

    # -- producers (other threads): only the queue

    def push(self, mode: str, values: dict[str, float], t: float) -> None:
        """Queue a sample received at ``t`` (s, the frame clock) from elsewhere (a log); :meth:`drain` feeds it."""
        self._put(mode, values, t)

    def _put(self, mode: str, values: dict[str, float], t: float | None = None) -> None:
        self.stats.samples[mode] += 1
        self.queue.put((time.time() if t is None else t, values))
        wake = self.wake
        if wake is not None:
            wake()

    def _daq_sample(self, event: str, values: dict[str, float], t: float) -> None:
        if not self._closed:
            self._put("daq", values)

    # -- SessionClient (the session's worker thread)

    def due(self, now: float) -> float | None:
        if self._closed or not self._polls:
            return None
        return min(p.next_due for p in self._polls) - now

    def on_connect(self, master) -> None:
        now = time.monotonic()
        for p in self._polls:
            p.next_due = now

    def work(self, master, now: float) -> None:
        for p in self._polls:
            if p.next_due > now:
                continue
            values: dict[str, float] = {}
            for name in p.names:
                try:
                    values[name] = master.read_measurement(name)
                except XcpNegativeResponse as e:  # the measurement is refused, the link is fine
                    self.stats.poll_errors[e.code] += 1
            p.next_due += p.period_s
            if p.next_due <= now:  # behind: no burst of catch-up polls
                p.next_due = now + p.period_s
            if values:
                self._put("poll", values)
