"""Per-cycle calibration: O2-model prediction, error against the lambda sensor, EILC per cell.

One call per engine cycle (:meth:`Learner.cycle`), in the order of SPEC section 5:
e(k) = F_e,meas(k) - F^_e(k); theta(k) from the cell's EILC (or held); then the model advances
with the desired fuel and the measured signals to give F^_e(k+1).

Errors are recorded whenever they exist, frozen or not (the EILC needs e(k-N) when learning
resumes), except before the first learning with ``learning.initial_errors = "zeros"``.
``railcal.sim.offline.simulate_full`` is this calibrator on arrays, cycle for cycle.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, replace
from typing import Any

from railcal.codec.status import Freeze
from railcal.config import DaemonConfig
from railcal.daemon.assembler import CycleSample
from railcal.daemon.guard import SteadyDetector, WarmUp
from railcal.errors import ModelInputError
from railcal.numerics.adaptation import CorrectionDiagnostic, OverrunAdapter
from railcal.numerics.cells import cell_index
from railcal.numerics.criterion import SensorDynamics
from railcal.numerics.eilc import Eilc
from railcal.numerics.o2model import O2Model, coefficients, gas_masses, lambda_to_o2
from railcal.numerics.plant import SensorModel
from railcal.numerics.timebase import cycle_time_s, lag_pole
from railcal.numerics.tuning import design_for_fuel

log = logging.getLogger("railcal.learner")

SKIP_ONLY = Freeze.APPLIED_DIFFERS
"""Freeze reasons that skip one cycle's update without counting as a change of conditions."""

MODEL_INPUTS = ("intake_pressure", "intake_temp", "exhaust_pressure", "exhaust_temp", "engine_speed",
                "intake_o2", "fuel_desired")
_PREDICTION_INPUTS = frozenset(MODEL_INPUTS + ("exhaust_o2",))
"""what a cycle's prediction and error use: one of them stale freezes learning"""
_MODEL_INPUT_SET = frozenset(MODEL_INPUTS)
DEFAULTS = {"exhaust_pressure": None, "exhaust_temp": None, "intake_o2": None}


@dataclass(slots=True)
class CycleResult:
    """What one cycle produced (for the status frame, logs, records)."""

    index: int
    theta: float
    cell: int
    learning: bool
    freeze: int
    error: float | None
    fe_predicted: float | None
    fe_measured: float | None
    iteration: int
    model_valid: bool


class Learner:
    """The calibrator's state: O2 model, prediction sensor model, one EILC per cell, guards.

    :param cfg: the daemon configuration.
    :param patterns: restored dtheta patterns per cell (oldest first), from the state store.
    """

    def __init__(self, cfg: DaemonConfig, patterns: dict[int, list[float]] | None = None,
                 gains: tuple[float, float] | None = None, offsets: dict[str, float] | None = None) -> None:
        self.cfg = cfg
        lc = cfg.learning
        self.geom = cfg.engine.to_geometry()
        self.model = O2Model(self.geom, cfg.learning.closure)
        self.eta_v = cfg.model.volumetric_efficiency
        self.settings = lc.eilc_settings(gains, cfg.model.sensor_delay_cycles)
        self.auto = gains is None and lc.gains == "auto"
        self.designs: dict[int, tuple[float, float]] = {}
        self._pending: dict[int, threading.Thread] = {}
        self._designed: dict[int, tuple[float, float] | None] = {}
        self.adapter = OverrunAdapter(max_offset=lc.overrun_max_offset) if lc.overrun_adaptation else None
        if self.adapter is not None and offsets:
            self.adapter.exhaust_offset = float(offsets.get("exhaust_o2", 0.0))
            self.adapter.intake_offset = float(offsets.get("intake_o2", 0.0))
        self.diag = (CorrectionDiagnostic(lc.diagnostic_limit, lc.diagnostic_debounce_cycles,
                                          (lc.theta_min, lc.theta_max)) if lc.diagnostic else None)
        self._intake_mapped = "intake_o2" in cfg.inputs and cfg.inputs["intake_o2"].value is None
        self.cells: dict[int, Eilc] = {}
        for cell, pat in (patterns or {}).items():
            e = Eilc(self.settings)
            e.load_pattern(pat)
            self.cells[cell] = e
        self.cell = 0
        self.steady = SteadyDetector(cfg.guard)
        self.warmup = WarmUp(cfg.guard)
        self.record_initial = lc.initial_errors == "recorded"
        self.fe_min = lambda_to_o2(cfg.guard.lambda_min)
        self.model_valid = False
        self.pred: SensorModel | None = None
        self.model_rejections = 0
        self.last_model_error: str | None = None
        self.model_rejected = False
        """the O2 model refused the inputs of the latest cycle (``Freeze.MODEL_REJECTS`` on the next)"""
        self._rejected_quantity: str | None = None
        self.external_freeze = 0
        self.resets = 0
        """learning resets (:meth:`reset_learning`) in this process"""
        self.cycles = 0
        self.last: CycleResult | None = None

    # -- cells -------------------------------------------------------------------------------------
    def cell_of(self, speed_rpm: float, fuel_kg: float) -> int:
        c = self.cfg.cells
        return cell_index(c.speed_edges_rpm, c.fuel_edges_mg, speed_rpm, fuel_kg * 1e6)

    def eilc(self, cell: int) -> Eilc:
        e = self.cells.get(cell)
        if e is None:
            e = self.cells[cell] = Eilc(self.settings)
        return e

    def patterns(self) -> dict[int, list[float]]:
        return {c: e.pattern() for c, e in self.cells.items()}

    def offsets(self) -> dict[str, float]:
        """O2 sensor offsets learned in overrun (persisted with the patterns)."""
        if self.adapter is None:
            return {}
        return {"exhaust_o2": self.adapter.exhaust_offset, "intake_o2": self.adapter.intake_offset}

    # -- auto gains (issue 7): designed per cell off the cycle path ---------------------------------
    def _request_design(self, cell: int, v: dict[str, float]) -> None:
        if not self.auto or cell in self._pending or cell in self.designs:
            return
        needed = ("intake_pressure", "intake_temp", "exhaust_pressure", "exhaust_temp", "engine_speed", "fuel_desired")
        if any(k not in v for k in needed) or v["fuel_desired"] <= 0:
            return
        lc, m = self.cfg.learning, self.cfg.model

        def work() -> None:
            try:
                c = coefficients(gas_masses(self.geom, v["intake_pressure"], v["intake_temp"], v["exhaust_pressure"],
                                            v["exhaust_temp"], v["engine_speed"], self.eta_v),
                                 v["fuel_desired"], lc.closure, self.geom.exhaust_events_per_step)
                pole = lag_pole(m.sensor_lag_s, cycle_time_s(v["engine_speed"]))
                sensor = SensorDynamics(m.sensor_delay_cycles, pole) if (m.sensor_delay_cycles or pole) else None
                # the one gain rule (railcal.numerics.tuning.design_gamma): the same gains as tune and
                # the offline gains = "auto" for the same operating point
                d = design_for_fuel(c, v["fuel_desired"], lc.cycles_per_iteration, self.settings.lead,
                                    lc.o2_noise_sigma, lc.fuel_noise_budget_mg * 1e-6, sensor)
                self._designed[cell] = (d.learning_gain, d.compensation_gain)
                log.info("auto gains", extra={"cell": cell, "L": d.learning_gain, "K": d.compensation_gain,
                                              "max_rho": round(d.max_rho, 4), "cycles_to_1pct": d.cycles_to_1pct,
                                              "fuel_rms_mg": round(d.fuel_rms_mg, 3)})
            except (ValueError, ModelInputError) as exc:
                self._designed[cell] = None
                log.error("auto gains: no admissible design, keeping the configured fallback",
                          extra={"cell": cell, "error": str(exc)})

        t = threading.Thread(target=work, name=f"railcal-tune-{cell}", daemon=True)
        self._pending[cell] = t
        t.start()

    def _apply_designs(self) -> None:
        for cell, g in list(self._designed.items()):
            del self._designed[cell]
            self._pending.pop(cell, None)
            if g is None:
                self.designs[cell] = (self.settings.learning_gain, self.settings.compensation_gain)
                continue
            self.designs[cell] = g
            e = self.eilc(cell)
            e.s = replace(e.s, learning_gain=g[0], compensation_gain=g[1])

    @property
    def theta(self) -> float:
        """theta currently in force (held value when frozen; 1.0 before anything was learned)."""
        return self.last.theta if self.last else self.eilc(self.cell).theta

    def set_lead(self, lead: int) -> int:
        """Change the error lead of eq (39) in every cell (``lead = "auto"`` following the measured
        actuation delay); clamped to 1..N. The stored errors stay: the lead only chooses which of
        them drives the update. Returns the lead now in force."""
        lead = min(max(int(lead), 1), self.settings.cycles_per_iteration)
        self.settings = replace(self.settings, lead=lead)
        for e in self.cells.values():
            e.s = replace(e.s, lead=lead)
        return lead

    def reset_learning(self) -> dict[int, float]:
        """Back to the default: every cell's pattern to theta = 1, the O2 offsets to 0, the
        diagnostic cleared, and the warm-up of a fresh start (``guard.activation_cycles``). The
        model, the cell and the auto-gain designs are kept (they are not learned corrections).

        :returns: the learned mean theta per cell before the reset.
        """
        before = {c: e.mean_theta() for c, e in self.cells.items()}
        self.cells.clear()
        if self.adapter is not None:
            self.adapter.exhaust_offset = self.adapter.intake_offset = 0.0
            self.adapter.implausible = False
        if self.diag is not None:
            self.diag.clear()
        self.warmup = WarmUp(self.cfg.guard)
        self.steady.reset()
        self.last = None
        self.resets += 1
        return before

    def restart_after_gap(self) -> None:
        """After a bus outage: the model restarts from its steady state, steadiness and warm-up
        start again, and no error from before the gap is used (the iteration alignment is lost)."""
        self.model_valid = False
        self.steady.reset()
        self.warmup.restart()
        for e in self.cells.values():
            e.clear_errors()

    # -- per cycle ---------------------------------------------------------------------------------
    def cycle(self, s: CycleSample, trusted: bool = True) -> CycleResult:
        """Process one engine cycle sample; never raises for bad data (it freezes instead)."""
        v = s.values
        freeze = self.external_freeze
        used_stale = s.stale & _PREDICTION_INPUTS
        if used_stale:
            freeze |= Freeze.STALE
        if not trusted:
            freeze |= Freeze.IMPLAUSIBLE
        if "lambda_state" in v and int(v["lambda_state"]) not in self.cfg.inputs["lambda_state"].ready_values:
            freeze |= Freeze.LAMBDA_NOT_READY
        if "lambda_state" in s.stale:
            freeze |= Freeze.LAMBDA_NOT_READY
        if "learn_enable" in self.cfg.inputs and (
            "learn_enable" in s.stale or "learn_enable" not in v
            or int(v["learn_enable"]) not in self.cfg.inputs["learn_enable"].enable_values
        ):
            freeze |= Freeze.DISABLED
        speed = v.get("engine_speed")
        fuel = v.get("fuel_desired")
        fe_meas = v.get("exhaust_o2") if "exhaust_o2" not in s.stale else None
        if self.adapter is not None:
            overrun = fuel is not None and fuel * 1e6 < self.cfg.guard.fuel_min_mg and not used_stale
            fi_raw = v.get("intake_o2") if self._intake_mapped else self.adapter.reference
            if self.adapter.update(overrun, fe_meas, fi_raw):
                log.info("O2 offsets learned in overrun", extra=self.offsets())
                if self.diag is not None:
                    self.diag.clear()  # sensors re-referenced: judge the correction afresh
            elif self.adapter.implausible:
                freeze |= Freeze.DIAGNOSTIC
            if fe_meas is not None:
                fe_meas = self.adapter.correct_exhaust(fe_meas)
        if self.diag is not None and self.diag.active:
            freeze |= Freeze.DIAGNOSTIC
        if speed is None or fuel is None:
            freeze |= Freeze.STALE
        else:
            if not self.steady.update(speed, fuel):
                freeze |= Freeze.NOT_STEADY
            if fuel * 1e6 < self.cfg.guard.fuel_min_mg:
                freeze |= Freeze.RICH_OR_CUT
        if fe_meas is not None and fe_meas < self.fe_min:
            freeze |= Freeze.RICH_OR_CUT
        if s.missed_cycles:
            freeze |= Freeze.STALE  # a gap in the cycle sequence breaks the iteration alignment

        # error against the prediction made last cycle
        error = None
        pred = self.pred.clean_output if (self.pred is not None and self.model_valid) else None
        if pred is not None and fe_meas is not None and not (freeze & Freeze.STALE):
            error = fe_meas - pred
        if self.model_rejected:
            freeze |= Freeze.MODEL_REJECTS  # every signal may be fresh: the model refused their values
        if error is None:
            freeze |= Freeze.STALE if not freeze else 0

        # cell
        if speed is not None and fuel is not None:
            cell = self.cell_of(speed, fuel)
            if cell != self.cell:
                self.eilc(cell).clear_errors()  # its stored errors are stale
                self.cell = cell
                self.steady.reset()
                freeze |= Freeze.NOT_STEADY
        if self.auto:
            self._apply_designs()
            if self.cell not in self.designs:
                self._request_design(self.cell, v)
                if not freeze:
                    freeze |= Freeze.NOT_STEADY  # no learning until the cell's gains are designed
        eilc = self.eilc(self.cell)
        # a cycle whose injection did not use the theta railcal sent (late latch, ECU fallback) is
        # skipped: no update and no error recorded from it, but the operating conditions did not
        # change, so it neither restarts the warm-up nor waits for resume_cycles
        skip = freeze & SKIP_ONLY
        learn = self.warmup.update((freeze & ~SKIP_ONLY) == 0) and not skip
        recorded = error if (learn or self.warmup.has_learned or self.record_initial) else None  # "zeros"
        if skip:
            recorded = None
        theta = eilc.step(recorded, learn=learn)
        if learn and self.diag is not None and not self.diag.active and self.diag.update(theta, eilc.mean_theta(),
                                                                                         self.cell):
            log.error("diagnostic: implausible correction, learning frozen",
                      extra={"reason": self.diag.reason, "cell": self.cell})

        # advance the model for the next cycle
        self._advance(s, used_stale)
        self.cycles += 1
        res = CycleResult(s.index, theta, self.cell, learn, int(freeze), error, pred, fe_meas,
                          eilc.updates // self.settings.cycles_per_iteration, self.model_valid)
        self.last = res
        return res

    def _advance(self, s: CycleSample, stale: set[str] | frozenset[str]) -> None:
        v = s.values
        if stale or not _MODEL_INPUT_SET <= v.keys():
            self.model_valid = False
            return
        args = (v["intake_pressure"], v["intake_temp"], v["exhaust_pressure"], v["exhaust_temp"],
                v["engine_speed"], self.eta_v)
        f_i, m_f = v["intake_o2"], v["fuel_desired"]
        if self.adapter is not None and self._intake_mapped:
            f_i = self.adapter.correct_intake(f_i)
        try:
            if not self.model_valid:
                # (re)start at the steady state of these inputs: the engine is assumed steady
                self.model.reset_to_fixed_point(*args, f_i, m_f)
                if not (0.0 <= self.model.f_e <= 1.0 and math.isfinite(self.model.f_c)):
                    raise ModelInputError("F_e", self.model.f_e, "fixed point outside [0, 1]")
                m = self.cfg.model
                pole = lag_pole(m.sensor_lag_s, cycle_time_s(args[4]))
                self.pred = SensorModel(self.model.f_e, m.sensor_delay_cycles, pole)
            f_e = self.model.step(*args, f_i, m_f)
            self.pred.update(f_e)  # type: ignore[union-attr]
            self.model_valid = True
            self.model_rejected = False
        except ModelInputError as exc:
            self.model_valid = False
            self.model_rejected = True
            self.model_rejections += 1
            self.last_model_error = str(exc)
            if exc.quantity != self._rejected_quantity or self.model_rejections % 1000 == 1:
                # a mapping mistake (gauge boost pressure without relative = true, a wrong unit) shows here
                log.warning("O2 model rejects the cycle's inputs; learning frozen (model_rejects)",
                            extra={"quantity": exc.quantity, "value": _loggable(exc.value), "reason": exc.reason,
                                   "rejections": self.model_rejections, "inputs": {
                                       k: _loggable(v[k]) for k in MODEL_INPUTS if k in v}})
            self._rejected_quantity = exc.quantity


def _loggable(v: Any) -> Any:
    """A rejected value for the log: floats to 6 significant digits, anything else as is."""
    if isinstance(v, float):
        return float(f"{v:.6g}")
    try:
        return float(f"{float(v):.6g}")  # numpy scalars
    except (TypeError, ValueError):
        return str(v)
