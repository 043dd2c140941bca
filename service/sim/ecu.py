"""The ECU simulator: plays the ECU, the engine and the lambda module on any python-can bus.

It runs the plant of a scenario cycle by cycle in (scaled) real time, broadcasts the bench DBC's
frames at their rates with E2E counter and CRC, receives ``RC_Theta``, checks its CRC and counter
and applies theta in its injector model. When valid theta frames stop for longer than the timeout,
or fail their checks, it falls back to theta = 1 (the nominal injector), as a production ECU would.

``speed`` > 1 runs the engine faster than real time; every period (frames, cycles, timeout) is
divided by it, so the daemon sees a consistent, faster engine.
"""

from __future__ import annotations

import heapq
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
from can.typechecking import CanFilter

from railcal.codec.dbcload import DbcSet
from railcal.codec.e2e import E2EChecker, E2EProtector, E2EStatus, layout_from_message
from railcal.codec.routes import MessageRoute, OutputRoute
from railcal.errors import ConfigError
from railcal.numerics.o2model import o2_to_lambda
from railcal.numerics.plant import EnginePlant, SensorModel
from railcal.numerics.timebase import cycle_time_s, lag_pole
from railcal.scenario import OperatingPoint, Scenario
from railcal.shipped import shipped_file

log = logging.getLogger("railcal.ecu_sim")

THETA_DEFAULT, THETA_RAILCAL, THETA_FALLBACK_TIMEOUT, THETA_FALLBACK_E2E = 0, 1, 2, 3
SENDS = ("ECU_Engine", "ECU_Rail", "ECU_Intake", "ECU_Injection", "ECU_Exhaust", "LAMBDA_Status", "BENCH_Control")


def bench_dbc_path() -> Path:
    """The shipped bench DBC (``dbc/railcal.dbc``)."""
    return shipped_file("railcal.dbc")


ACCEPT_BOUNDS = (0.5, 2.0)
"""Thetas the simulated ECU accepts; anything else is rejected as implausible."""


def bench_route(dbc_path: Path | None = None) -> MessageRoute:
    """The bench theta route (``RC_Theta``) as the ECU decodes it."""
    msg = DbcSet.load([dbc_path or bench_dbc_path()]).message("RC_Theta")
    return MessageRoute(msg, "Theta", ACCEPT_BOUNDS, cell_signal="Cell", valid_signal="ThetaValid",
                        cycle_ref_signal="CycleRef")


@dataclass
class EcuRecord:
    """Ground truth per engine cycle, for summaries and tests."""

    desired_mg: list[float] = field(default_factory=list)
    actual_mg: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    source: list[int] = field(default_factory=list)
    rpm: list[float] = field(default_factory=list)
    fe_true: list[float] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)
    """wall-clock time (epoch s) of each cycle's injection"""
    frames_tx: int = 0
    theta_rx: int = 0
    theta_rejected: int = 0
    fallbacks: int = 0
    rx_errors: int = 0


    def summary(self, scn: Scenario) -> dict:
        """Fuel figures of the cycles played (:func:`railcal.sim.metrics.fuel_summary`, activation
        from the scenario) and the frame counts; ``{"cycles": 0, ...}`` when none was played."""
        from railcal.sim.metrics import fuel_summary
        from railcal.sim.report import never_as_none

        if not self.actual_mg:
            return {"cycles": 0, "frames_tx": self.frames_tx}
        act = max(1, min(scn.activation_cycle, len(self.actual_mg) - 1))
        s = fuel_summary(np.array(self.desired_mg), np.array(self.actual_mg), act)
        s.update({"scenario": scn.name, "cycles": len(self.actual_mg), "theta_final": self.theta[-1],
                  "frames_tx": self.frames_tx, "theta_rx": self.theta_rx, "theta_rejected": self.theta_rejected,
                  "fallbacks": self.fallbacks, "theta_source_final": self.source[-1]})
        return never_as_none(s)


def parse_mutes(specs: list[str] | None) -> dict[str, tuple[int, int]]:
    """``--mute MESSAGE@FIRST-LAST`` fault injections -> {message: (first, last)} engine cycles.

    :raises ConfigError: a spec not of that form, or FIRST > LAST.
    """
    out: dict[str, tuple[int, int]] = {}
    for item in specs or []:
        try:
            name, rng = item.split("@")
            first, last = (int(x) for x in rng.split("-"))
        except ValueError:
            raise ConfigError(f"--mute: expected MESSAGE@FIRST-LAST, got {item!r}") from None
        if not (name and 0 <= first <= last):
            raise ConfigError(f"--mute: need a message name and 0 <= FIRST <= LAST, got {item!r}")
        out[name] = (first, last)
    return out


def parse_xcp_mute(spec: str | None) -> tuple[int, float] | None:
    """``--xcp-mute CYCLE:SECONDS``: the XCP slave falls silent at that engine cycle for that long.

    :raises ConfigError: not of that form, or a negative cycle or duration.
    """
    if spec is None:
        return None
    try:
        c, sec = spec.split(":")
        at = (int(c), float(sec))
    except ValueError:
        raise ConfigError(f"--xcp-mute: expected CYCLE:SECONDS, got {spec!r}") from None
    if at[0] < 0 or not (0 <= at[1] < math.inf):
        raise ConfigError(f"--xcp-mute: need CYCLE >= 0 and 0 <= SECONDS, got {spec!r}")
    return at


class EcuSimulator:
    """:param scn: scenario (engine, points, injectors, rail, faults).
    :param bus: an open python-can bus.
    :param speed: time scale factor (10 = ten times faster than real time).
    :param theta_timeout_s: engine-time without a valid theta frame before falling back to 1.
    :param injection_fraction: when in the cycle the fuel is computed (0..1 of the cycle after IVC).
    :param lockstep_s: if > 0, wait up to this long (wall time) before each injection for the theta
        frame that answers the cycle (RC_Theta.CycleRef): deterministic closed loops on slow or
        loaded machines, at the price of real-time fidelity.
    :param mute: fault injection: message name -> (first, last) engine cycle during which that
        message is not sent (e.g. the lambda module going silent).
    :param min_timeout_wall_s: lower bound of the timeout in wall-clock seconds (the demo uses 0.25 s
        so that scheduling hiccups of a loaded PC at high ``speed`` do not trigger the fallback).
    :param route: how theta arrives (default: the bench frame ``RC_Theta``); an ECU's own trim
        message without a cycle reference works too (lockstep then waits for the next answer).
    :param engine_timestamps: stamp every frame with the engine clock (``epoch0 + t / speed``)
        instead of the send time; with a ``preserve_timestamps`` virtual bus the daemon then judges
        ages and rates in engine time, so a loaded machine cannot change the result.
    :param late_share: fault injection: this share of the answers (seeded) misses the latch: the
        injection uses the answer before it, as a real ECU does when the frame comes after its
        fixed crank angle.
    :param fallback: fault injection: (first, last) engine cycle during which the ECU ignores
        railcal and applies theta = 1 (``ThetaSource`` = ``FallbackTimeout``).
    :param xcp: XCP mode: the ECU's XCP slave (:class:`railcal.sim.xcp_slave.XcpSlave`, started by the
        caller). At each injection theta is read from its characteristic on the page the ECU runs
        (the slave falls back to its reference page when the master goes silent: the ECU's own
        timeout); each cycle's values are published as A2L measurements on the ``Cycle`` event
        (DAQ) right after the DBC frames that carry them. ``route`` and ``theta_timeout_s`` then
        do not apply.
    :param xcp_map: XCP mode: theta per operating point from ``InjCorr_ThetaMap`` (nearest breakpoints)
        instead of the one ``InjCorr_Theta``.
    :param xcp_cycle_ref: XCP mode: the characteristic the daemon writes each answer's cycle reference
        into (``InjCorr_ThetaCycleRef``, ``output.xcp.cycle_ref_characteristic``); lockstep then waits
        for the answer to this very cycle, as with ``RC_Theta.CycleRef``. Without it lockstep waits for
        any write after the cycle closed, and one extra write (a periodic repeat) shifts the ECU a
        cycle ahead of the daemon for good.
    """

    def __init__(self, scn: Scenario, bus: can.BusABC, speed: float = 1.0, theta_timeout_s: float = 0.5,
                 injection_fraction: float = 0.5, dbc_path: Path | None = None, learn_enable: bool = True,
                 min_timeout_wall_s: float = 0.0, lockstep_s: float = 0.0,
                 mute: dict[str, tuple[int, int]] | None = None, route: OutputRoute | None = None,
                 engine_timestamps: bool = False, late_share: float = 0.0,
                 fallback: tuple[int, int] | None = None, xcp=None, xcp_map: bool = False,
                 xcp_cycle_ref: str | None = None) -> None:
        if not 0.0 <= late_share <= 1.0:
            raise ValueError(f"late_share must be in [0, 1], got {late_share}")
        self.scn = scn
        self.bus = bus
        self.speed = speed
        # engine-time timeout; a floor in wall time keeps a loaded machine from faking a lost daemon
        self.timeout = max(theta_timeout_s, min_timeout_wall_s * speed)
        self.lockstep = lockstep_s
        self.theta_ref: int | None = None
        self.lockstep_waits = 0
        self.lockstep_misses = 0
        self.inj_frac = injection_fraction
        db = cantools.database.load_file(str(dbc_path or bench_dbc_path()), strict=True)
        assert isinstance(db, cantools.database.can.Database)  # a .dbc file loads as a CAN database
        self.db = db
        self.msgs = {n: self.db.get_message_by_name(n) for n in SENDS}
        self.mute = dict(mute or {})
        for name in self.mute:
            if name not in self.msgs:
                raise ValueError(f"mute: unknown message {name!r} (known: {', '.join(SENDS)})")
        self.protect = {n: E2EProtector(layout) for n, m in self.msgs.items()
                        if (layout := layout_from_message(m)) is not None}
        self.route = route or bench_route(dbc_path)
        tl = getattr(self.route, "_layout", None)
        self.theta_check = E2EChecker(tl, max_delta_counter=3) if tl else None
        self.theta_applied_ref = 0
        self.engine_timestamps = engine_timestamps
        self.epoch0 = time.time()
        self._t_engine = 0.0
        self.late_share = late_share
        self.late_rng = np.random.default_rng([scn.seed, 0x1A7E])
        self.fallback = fallback
        self.xcp = xcp
        self.xcp_map = xcp_map
        self.xcp_cycle_ref = xcp_cycle_ref
        self._xcp_downloads = 0
        """the slave's DOWNLOAD count when the current cycle was closed (lockstep in XCP mode)"""
        self._sent: dict[str, dict] = {}
        """physical values of the last frame sent per message (what XCP mode publishes)"""
        self.answers_rx = 0
        """valid theta answers received (lockstep for routes without a cycle reference)"""
        self._answers: list[tuple[float, int | None]] = [(1.0, None), (1.0, None)]
        """(theta, cycle ref) of the previous and the latest distinct answer"""
        self.late_injections = 0
        self.geom = scn.engine.to_geometry()
        self.rng = np.random.default_rng(scn.seed)
        self.plant = EnginePlant(self.geom, scn.real_injector.to_injector(), scn.rail.to_rail(0.0),
                                 scn.rail.cyl_pressure_pa, "eq5")
        self.model_inj = scn.model_injector.to_injector()
        self.learn_enable = learn_enable
        self.record = EcuRecord()
        self.stop_event = threading.Event()
        self.theta_rx = 1.0
        self.theta_valid_t = -math.inf
        self.theta_applied = 1.0
        self.theta_source = THETA_DEFAULT
        self.cycle = 0
        self.et_s = 0.0
        self._bounds = np.cumsum([p.cycles for p in scn.points])

    @staticmethod
    def receive_filters(route: OutputRoute | None = None, dbc_path: Path | None = None) -> list[CanFilter]:
        """python-can filters for what the ECU listens to: its theta route only (default: RC_Theta)."""
        return (route or bench_route(dbc_path)).receive_filters()

    # -- operating point ---------------------------------------------------------------------------
    def point(self, k: int) -> OperatingPoint:
        i = int(np.searchsorted(self._bounds, k, side="right"))
        pts = self.scn.points
        return pts[min(i, len(pts) - 1)]  # past the schedule: the last point holds

    def _measured(self, signal: str, truth: float) -> float:
        f = self.scn.fault(signal)
        v = truth + f.bias
        if f.noise_sigma:
            v += self.rng.normal(0.0, f.noise_sigma)
        return v

    # -- frames ------------------------------------------------------------------------------------
    def _values(self, name: str) -> dict:
        p = self.point(self.cycle)
        if name == "ECU_Engine":
            return {"EngineSpeed": self._measured("speed", p.speed_rpm), "CycleCounter": self.cycle % 65536,
                    "FuelDesired": p.desired_fuel_mg}
        if name == "ECU_Rail":
            sensor = (p.rail_pressure_pa + self.scn.rail.sensor_offset_pa) / 1e6
            return {"RailPressure": sensor, "RailPressureSetpoint": p.rail_pressure_pa / 1e6,
                    "CylPressureEst": self.scn.learning.cyl_pressure_pa / 1e6}
        if name == "ECU_Intake":
            return {"IntakePressure": self._measured("intake_pressure", p.intake_pressure_pa) / 1e3,
                    "IntakeTemp": self._measured("intake_temp", p.intake_temp_k) - 273.15,
                    "IntakeO2": min(max(self._measured("intake_o2", self.plant.f_i), 0.0), 0.65)}
        if name == "ECU_Injection":
            return {"InjDuration": min(self.et_s * 1e6, 6553.5), "ThetaApplied": self.theta_applied,
                    "ThetaSource": self.theta_source, "ThetaCycleRef": self.theta_applied_ref}
        if name == "ECU_Exhaust":
            return {"ExhPressure": self._measured("exhaust_pressure", p.exhaust_pressure_pa) / 1e3,
                    "ExhTemp": self._measured("exhaust_temp", p.exhaust_temp_k) - 273.15,
                    "EgrValvePos": min(100.0, p.egr_fraction * 200.0)}
        if name == "LAMBDA_Status":
            reading = max(self.sensor.output, 0.0)
            fe = min(reading, 0.2319)  # lambda is infinite at fresh air (0.232): clamp for Lambda only
            lam = min(o2_to_lambda(fe), 65.0)
            x_o2 = reading * 28.8 / 32.0 * 100.0
            return {"Lambda": lam, "O2": min(x_o2, 25.0), "SensorState": 2}
        if name == "BENCH_Control":
            return {"LearnEnable": 1 if self.learn_enable else 0, "BenchState": 2, "ResetLearning": 0}
        raise KeyError(name)

    def send(self, name: str) -> None:
        window = self.mute.get(name)
        if window is not None and window[0] <= self.cycle <= window[1]:
            return
        m = self.msgs[name]
        values = {s.name: 0 for s in m.signals}
        values.update(self._values(name))
        self._sent[name] = values
        payload = bytearray(m.encode(values, scaling=True, strict=False))
        prot = self.protect.get(name)
        if prot is not None:
            payload = bytearray(prot.protect(payload))
        ts = self.epoch0 + self._t_engine / self.speed if self.engine_timestamps else 0.0
        try:
            self.bus.send(can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=bytes(payload),
                                      timestamp=ts))
            self.record.frames_tx += 1
        except (can.CanError, OSError) as exc:
            log.warning("ecu-sim send failed", extra={"error": str(exc), "message": name})

    def _receive(self, msg: can.Message, sim_t: float) -> None:
        if not self.route.matches(msg):
            return
        rep = self.route.decode(msg, sim_t)
        status = self.theta_check.check(msg.data) if (self.theta_check and rep is not None) else E2EStatus.OK
        if rep is None or not status.is_ok:
            self.record.theta_rejected += 1
            return
        if rep.valid is False or not (ACCEPT_BOUNDS[0] <= rep.theta <= ACCEPT_BOUNDS[1]):
            self.record.theta_rejected += 1
            return
        if rep.cycle_ref is None or rep.cycle_ref != self._answers[-1][1]:
            self._answers = [self._answers[-1], (rep.theta, rep.cycle_ref)]
            self.answers_rx += 1
        else:
            self._answers[-1] = (rep.theta, rep.cycle_ref)
        self.theta_rx = rep.theta
        self.theta_valid_t = sim_t
        self.theta_ref = rep.cycle_ref
        self.record.theta_rx += 1

    # -- engine ------------------------------------------------------------------------------------
    def _inject_and_burn(self, k: int, t0: float, cycle_s: float) -> None:
        p = self.point(k)
        sim_now = t0 + self.inj_frac * cycle_s
        forced = self.fallback is not None and self.fallback[0] <= k <= self.fallback[1]
        if forced:
            theta, src = 1.0, THETA_FALLBACK_TIMEOUT
            if self.theta_source == THETA_RAILCAL:
                self.record.fallbacks += 1
        elif self.xcp is not None:
            theta, src = self._xcp_theta(p)
        elif sim_now - self.theta_valid_t <= self.timeout:
            theta, src = self.theta_rx, THETA_RAILCAL
            ref = self.theta_ref
            if self.late_share and self.late_rng.random() < self.late_share:
                theta, ref = self._answers[0]  # this cycle's answer came after the latch
                self.late_injections += 1
            self.theta_applied_ref = (ref or 0) & 0xFF
        else:
            theta = 1.0
            src = THETA_FALLBACK_TIMEOUT if self.record.theta_rx else THETA_DEFAULT
            if self.theta_source == THETA_RAILCAL:
                self.record.fallbacks += 1
                log.warning("theta frames timed out: nominal injector (theta = 1)", extra={"cycle": k})
        self.theta_applied, self.theta_source = theta, src
        m_des = p.desired_fuel_mg * 1e-6
        dp_sensor = p.rail_pressure_pa + self.scn.rail.sensor_offset_pa - self.scn.learning.cyl_pressure_pa
        self.et_s = self.model_inj.energising_time(m_des, dp_sensor, theta) if m_des > 0 else 0.0
        sq = float(self.plant.rail.mean_sqrt_dp(np.array([t0]), np.array([cycle_s]), self.geom.n_cyl,
                                                self.scn.rail.cyl_pressure_pa, np.array([p.rail_pressure_pa]))[0])
        delivered = self.plant.injector.flow_constant * self.et_s * sq
        f_e = self.plant.step(p.intake_pressure_pa, p.intake_temp_k, p.exhaust_pressure_pa, p.exhaust_temp_k,
                              p.speed_rpm, p.volumetric_efficiency, p.egr_fraction, delivered)
        self.sensor.update(f_e)
        r = self.record
        r.desired_mg.append(p.desired_fuel_mg)
        r.actual_mg.append(delivered * 1e6)
        r.theta.append(theta)
        r.source.append(src)
        r.rpm.append(p.speed_rpm)
        r.fe_true.append(f_e)
        r.wall.append(time.time())

    def _xcp_theta(self, p: OperatingPoint) -> tuple[float, int]:
        """theta as the ECU reads its characteristic at this injection, and where it came from."""
        s = self.xcp
        theta = s.read_theta(s.theta_map_cell(p.speed_rpm, p.desired_fuel_mg) if self.xcp_map else None)
        if s.fallback:
            if self.theta_source == THETA_RAILCAL:
                self.record.fallbacks += 1
            return theta, THETA_FALLBACK_TIMEOUT
        if s.stats.commands["DOWNLOAD"]:
            self.record.theta_rx = s.stats.commands["DOWNLOAD"]
            return theta, THETA_RAILCAL
        return theta, THETA_DEFAULT

    def _publish_xcp(self) -> None:
        """The values of the frames just sent, as A2L measurements, and the DAQ lists on ``Cycle``."""
        sent = self._sent
        eng, intake, exh, lam, inj, rail = (sent.get(n, {}) for n in (
            "ECU_Engine", "ECU_Intake", "ECU_Exhaust", "LAMBDA_Status", "ECU_Injection", "ECU_Rail"))
        values = {"Eng_CycleCounter": self.cycle, "Eng_Speed": eng.get("EngineSpeed"),
                  "Eng_FuelDesired": eng.get("FuelDesired"), "Intake_Pressure": intake.get("IntakePressure"),
                  "Intake_Temp": intake.get("IntakeTemp"), "Intake_O2": intake.get("IntakeO2"),
                  "Exh_Pressure": exh.get("ExhPressure"), "Exh_Temp": exh.get("ExhTemp"),
                  "Lambda": lam.get("Lambda"), "Lambda_State": lam.get("SensorState"),
                  "InjCorr_ThetaApplied": inj.get("ThetaApplied"), "InjCorr_ThetaCycle": max(self.cycle - 1, 0),
                  "Rail_Pressure": rail.get("RailPressure")}
        self.xcp.publish({k: v for k, v in values.items() if v is not None}, "Cycle")

    def initialise(self) -> None:
        """Engine at the steady state of the first point; lambda sensor settled."""
        p0 = self.point(0)
        self.plant.initialise(p0.intake_pressure_pa, p0.intake_temp_k, p0.exhaust_pressure_pa, p0.exhaust_temp_k,
                              p0.speed_rpm, p0.volumetric_efficiency, p0.egr_fraction, p0.desired_fuel_mg * 1e-6)
        ls = self.scn.lambda_sensor
        pole = lag_pole(ls.lag_s, cycle_time_s(p0.speed_rpm))
        self.sensor = SensorModel(self.plant.o2.f_e, ls.delay_cycles, pole, ls.bias, ls.noise_sigma, self.rng)

    def cycle_unpaced(self, k: int, t0: float) -> float:
        """One engine cycle as fast as possible (no real-time pacing, no theta reception): every
        message once, then the injection. Returns the cycle length (s). For fuzzing and benchmarks."""
        self.cycle = k
        cycle_s = cycle_time_s(self.point(k).speed_rpm)
        first = ("LAMBDA_Status", "ECU_Engine")
        for name in first + tuple(n for n in SENDS if n not in first):
            self.send(name)
        self._inject_and_burn(k, t0, cycle_s)
        return cycle_s

    def run(self, cycles: int | None = None, progress=None) -> EcuRecord:
        """Run ``cycles`` engine cycles (None: until :meth:`stop`). ``progress(k)`` is called per cycle."""
        self.initialise()
        wall0 = time.monotonic()
        # event queue in engine time: (t, order, kind, arg); arg by kind: "frame" (name, period),
        # "cycle" k, "inject" (k, t0, cycle_s, answers_before)
        events: list[tuple[float, int, str, Any]] = []
        for i, name in enumerate(SENDS):
            period = (self.msgs[name].cycle_time or 100) / 1000.0
            heapq.heappush(events, (0.001 * i, 10 + i, "frame", (name, period)))
        heapq.heappush(events, (0.0, 0, "cycle", 0))
        t_cycle0 = 0.0
        while not self.stop_event.is_set():
            t, order, kind, arg = heapq.heappop(events)
            self._t_engine = t
            # wait (and listen for theta) until this event is due
            while True:
                remaining = (wall0 + t / self.speed) - time.monotonic()
                if remaining <= 0:
                    break
                msg = self._recv(timeout=remaining)
                if msg is not None:
                    self._receive(msg, min((time.monotonic() - wall0) * self.speed, t))
            if kind == "frame":
                name, period = arg
                self.send(name)
                heapq.heappush(events, (t + period, order, kind, arg))
            elif kind == "cycle":
                k = int(arg)
                if cycles is not None and k >= cycles:
                    break
                self.cycle = k
                t_cycle0 = t
                cycle_s = cycle_time_s(self.point(k).speed_rpm)
                self._drain(t)  # a repeat the daemon sent before this close is not this cycle's answer
                self.send("LAMBDA_Status")  # the exhaust O2 of cycle k, then the counter that closes it
                self.send("ECU_Engine")
                if self.xcp is not None:
                    self._publish_xcp()
                    self._xcp_downloads = self.xcp.stats.commands["DOWNLOAD"]
                heapq.heappush(events, (t + self.inj_frac * cycle_s, 1, "inject",
                                        (k, t_cycle0, cycle_s, self.answers_rx)))
                heapq.heappush(events, (t + cycle_s, 0, "cycle", k + 1))
                if progress is not None:
                    progress(k)
            elif kind == "inject":
                k, t0, cycle_s, answers_before = arg
                self._drain(t)  # behind schedule we did not wait: take what already arrived
                if self.lockstep > 0 and self.record.theta_rx:
                    self._await_theta(k, t, answers_before)
                self._inject_and_burn(k, t0, cycle_s)
        return self.record

    def _await_theta(self, k: int, t: float, answers_before: int) -> None:
        """Lockstep: wait for the theta computed for cycle k (CycleRef == k mod 256; a route
        without a cycle reference: the first new answer since cycle k was closed).

        Reception is stamped with the engine time ``t`` of the event being processed: when the
        simulator runs behind its schedule, wall-clock stamps would lie in its future and hide a
        daemon that stopped."""
        def answered() -> bool:
            if self.xcp is not None and self.xcp_cycle_ref is not None:
                return int(self.xcp.read_characteristic(self.xcp_cycle_ref)) == k & 0xFF
            if self.xcp is not None:  # a write of the characteristic since the cycle closed
                return self.xcp.stats.commands["DOWNLOAD"] > self._xcp_downloads
            if getattr(self.route, "cycle_ref_signal", None) is None:
                return self.answers_rx > answers_before
            return self.theta_ref == k & 0xFF

        if answered():
            return
        self.lockstep_waits += 1
        deadline = time.monotonic() + self.lockstep
        while not answered():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.lockstep_misses += 1
                return
            # XCP mode: the answer is a write into the slave's memory, not a frame that wakes recv
            msg = self._recv(timeout=min(remaining, 0.001) if self.xcp is not None else remaining)
            if msg is not None:
                self._receive(msg, t)

    def _recv(self, timeout: float) -> can.Message | None:
        """Receive, surviving a bus that is down for a while (as an ECU keeps running)."""
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:
            self.record.rx_errors += 1
            if self.record.rx_errors == 1 or self.record.rx_errors % 100 == 0:
                log.warning("ecu-sim receive failed", extra={"error": str(exc), "count": self.record.rx_errors})
            time.sleep(min(timeout, 0.05))
            return None

    def _drain(self, t: float) -> None:
        while True:
            msg = self._recv(timeout=0.0)
            if msg is None:
                return
            self._receive(msg, t)

    def stop(self) -> None:
        self.stop_event.set()
