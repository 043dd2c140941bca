"""Offline closed loop: the calibrator (O2 model + EILC + model injector) against the simulated
engine, no bus. The calibrator is the daemon's (railcal.daemon.learner.Learner) in the order and
with the learning-enable conditions of the daemon, computed on arrays where it can be; one cycle
k >= 1 (SPEC appendix A):

1. e(k) = sensor(plant F_e) - sensor(model F^_e) (O2 offsets learned in overrun removed)
2. guard (railcal.daemon.guard): steady window, fuel cut-off, lean, diagnostic, cell change;
   learning after more than ``activation_cycles`` good cycles, after a freeze more than
   ``resume_cycles``; EILC step -> theta(k), held when frozen (errors recorded as in the daemon)
3. ET from the model injector, fuel from the real injector at the true rail pressure
4. plant O2 update with the delivered fuel; model O2 update with the desired fuel and the
   measured signals (with their faults)
5. EGR loop; 6. sensor model on both F_e

Cycle 0 is not a calibrator sample (on the bus its counter value only starts the count): theta = 1.
Cycle 1 starts the model at the steady state of its measured signals, so its error does not exist.

:func:`simulate_full` is the reference, one seed with Python floats. The noise ensemble runs the
same law on arrays of seeds (:func:`simulate_seeds`, one numpy operation per step for all seeds),
equal to the reference run seed by seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from railcal.daemon.guard import WarmUp
from railcal.errors import ModelInputError
from railcal.numerics.adaptation import CorrectionDiagnostic, DiagnosticArrays, OverrunAdapter
from railcal.numerics.constants import LAMBDA_S, R_AIR, Y_O2_AIR
from railcal.numerics.criterion import CriterionResult, SensorDynamics, admissible_ranges, evaluate
from railcal.numerics.eilc import Eilc
from railcal.numerics.o2model import (
    FloatOrArray,
    O2Model,
    coefficients,
    coefficients_array,
    fixed_point_array,
    gas_masses,
    gas_masses_array,
    lambda_to_o2,
)
from railcal.numerics.plant import EnginePlant, SensorModel
from railcal.numerics.tuning import GainDesign, design_for_fuel
from railcal.scenario import Scenario
from railcal.settings import CellsSection, GuardSection
from railcal.sim.metrics import ensemble_figures, fuel_summary
from railcal.sim.report import theta_figures

MG = 1e-6  # kg per mg
ENSEMBLE_CHUNK = 250  # most seeds per array run of the ensemble
ENSEMBLE_MEMORY = 256 * 2**20  # bytes of per-cycle arrays per array run; fewer than 8 seeds fit: seed by seed
# noise seeds of the ensemble figures (summarise's default with noise); 20 leave 0.05 mg RMS of noise in the mean
ENSEMBLE_RUNS = 100


@dataclass
class Schedule:
    """Per-cycle arrays of the operating-point schedule (true values, SI)."""

    speed_rpm: np.ndarray
    p_i: np.ndarray
    t_i: np.ndarray
    p_e: np.ndarray
    t_e: np.ndarray
    eta_v: np.ndarray
    egr: np.ndarray
    m_f_des: np.ndarray
    rail_mean: np.ndarray
    point_index: np.ndarray
    t0_s: np.ndarray
    cycle_s: np.ndarray


def expand_schedule(scn: Scenario, cycles: int) -> Schedule:
    """Lay the scenario's operating points out over ``cycles`` engine cycles (the last one repeats)."""
    idx = np.empty(cycles, dtype=int)
    k = 0
    for i, p in enumerate(scn.points):
        n = p.cycles if p.cycles else cycles - k
        n = min(n, cycles - k)
        idx[k:k + n] = i
        k += n
        if k >= cycles:
            break
    idx[k:] = len(scn.points) - 1

    def col(attr: str, scale: float = 1.0) -> np.ndarray:
        return np.array([getattr(p, attr) * scale for p in scn.points])[idx]

    speed = col("speed_rpm")
    cycle_s = 120.0 / speed
    t0 = np.concatenate(([0.0], np.cumsum(cycle_s)[:-1]))
    return Schedule(speed, col("intake_pressure_pa"), col("intake_temp_k"), col("exhaust_pressure_pa"),
                    col("exhaust_temp_k"), col("volumetric_efficiency"), col("egr_fraction"),
                    col("desired_fuel_mg", MG), col("rail_pressure_pa"), idx, t0, cycle_s)


@dataclass
class Trace:
    """Per-cycle arrays of a run (written as the cycle record by :mod:`railcal.diag.records`)."""

    cycle: np.ndarray
    rpm: np.ndarray
    desired_mg: np.ndarray
    actual_mg: np.ndarray
    theta: np.ndarray
    fe_predicted: np.ndarray
    fe_measured: np.ndarray
    error: np.ndarray
    learning: np.ndarray
    cell: np.ndarray


def _lag_pole(lag_s: float, cycle_s: float) -> float:
    return math.exp(-cycle_s / lag_s) if lag_s > 0 else 0.0


def cells_of(cells: CellsSection, speed_rpm: np.ndarray, fuel_kg: np.ndarray) -> np.ndarray:
    """:meth:`railcal.settings.CellsSection.cell_of` per cycle (as the learner computes it)."""
    i = np.searchsorted(np.asarray(cells.speed_edges_rpm, dtype=float), speed_rpm, side="right")
    j = np.searchsorted(np.asarray(cells.fuel_edges_mg, dtype=float), fuel_kg * 1e6, side="right")
    return i * (len(cells.fuel_edges_mg) + 1) + j


def steady_samples(guard: GuardSection, speed_rpm: np.ndarray, fuel_kg: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Per cycle, the verdict of the daemon's steady detector (railcal.daemon.guard.SteadyDetector).

    Samples start at cycle 1 (cycle 0 is not a sample). Cycle k is steady when the ``steady_window``
    samples up to k are all after the last cell change (the learner empties the detector on a
    change, after that sample's update) and their speed and fuel spreads are within the bands.
    The learner's cell before the first sample is 0.
    """
    n, w = len(speed_rpm), guard.steady_window
    out = np.zeros(n, dtype=bool)
    if n <= w:
        return out
    prev = np.concatenate(([0], cells[1:-1]))
    change = np.zeros(n, dtype=bool)
    change[1:] = cells[1:] != prev
    idx = np.arange(n)
    last_reset = np.maximum.accumulate(np.where(change, idx, 0))
    start = idx - w + 1  # first sample of the window ending at k
    in_bands = np.zeros(n, dtype=bool)
    spd, fuel = sliding_window_view(speed_rpm[1:], w), sliding_window_view(fuel_kg[1:], w)
    in_bands[w:] = ((spd.max(axis=1) - spd.min(axis=1) <= guard.speed_band_rpm)
                    & ((fuel.max(axis=1) - fuel.min(axis=1)) * 1e6 <= guard.fuel_band_mg))
    out[:] = (start >= 1) & (start > last_reset) & in_bands
    return out


def point_coefficients(scn: Scenario, point: int):
    """The calibrator model's C1..C7 at a point's nominal signals and desired fuel (SPEC 6.4, step 1)."""
    p = scn.points[point]
    geom = scn.engine.to_geometry()
    return coefficients(gas_masses(geom, p.intake_pressure_pa, p.intake_temp_k, p.exhaust_pressure_pa,
                                   p.exhaust_temp_k, p.speed_rpm, scn.calibrator_model.volumetric_efficiency),
                        p.desired_fuel_mg * MG, scn.learning.closure, geom.exhaust_events_per_step)


def assumed_sensor(scn: Scenario, point: int = 0) -> SensorDynamics | None:
    """The lambda-sensor dynamics the calibrator puts into its prediction path (``[model]``)."""
    m = scn.calibrator_model
    delay, pole = m.sensor_delay_cycles, _lag_pole(m.sensor_lag_s, 120.0 / scn.points[point].speed_rpm)
    return SensorDynamics(delay, pole) if (delay or pole) else None


def design_for_point(scn: Scenario, point: int = 0) -> GainDesign:
    """Auto gains (issue 7) at a point from its C and the noise budget, with the one gamma rule
    of :mod:`railcal.numerics.tuning` (gamma = m_f,des, theta = 1): what ``railcal tune`` prints."""
    cal = scn.learning
    sensor = assumed_sensor(scn, point)
    lead = cal.resolved_lead(sensor.delay_cycles if sensor else 0)
    return design_for_fuel(point_coefficients(scn, point), scn.points[point].desired_fuel_mg * MG,
                           cal.cycles_per_iteration, lead, cal.o2_noise_sigma, cal.fuel_noise_budget_mg * MG, sensor)


@dataclass
class SimResult:
    """A run's per-cycle trace plus what the calibrator ended with."""

    trace: Trace
    theta_by_cell: dict[int, float]
    gains_by_cell: dict[int, tuple[float, float]]
    designs: dict[int, GainDesign]
    offsets: dict[str, float]
    overrun_adaptations: int
    diagnostic_cycle: int
    diagnostic_reason: str
    """why the diagnostic latched (first latch); non-empty whenever ``diagnostic_cycle`` >= 0"""
    diagnostic_cleared_cycle: int = -1
    """cycle at which that latch was cleared (O2 sensors re-referenced in overrun), -1 if never"""


def simulate(scn: Scenario, cycles: int | None = None, gains: tuple[float, float] | None = None,
             lead: int | None = None) -> Trace:
    """Run the closed loop and return the per-cycle trace (see :func:`simulate_full`)."""
    return simulate_full(scn, cycles, gains, lead).trace


def simulate_full(scn: Scenario, cycles: int | None = None, gains: tuple[float, float] | None = None,
                  lead: int | None = None, designs: dict[int, GainDesign] | None = None) -> SimResult:
    """Run the closed loop for ``cycles`` engine cycles (default: the scenario's).

    :param gains: (L, K) overriding the scenario's; the scenario's ``gains = "auto"`` designs them
        per cell from criterion (54) and the noise budget.
    :param lead: overrides the scenario's lead.
    :param designs: auto-gain designs per cell to reuse instead of designing them again (from a run
        of the same scenario and lead; the design does not depend on the noise seed).
    """
    n = cycles or scn.cycles
    sch = expand_schedule(scn, n)
    geom = scn.engine.to_geometry()
    if lead is not None:
        scn = scn.updated(learning={"lead": lead})
    cal, guard, cm = scn.learning, scn.calibrator_guard, scn.calibrator_model
    rng = np.random.default_rng(scn.seed)
    real = scn.real_injector.to_injector()
    model_inj = scn.model_injector.to_injector()
    rail = scn.rail.to_rail(0.0)
    plant = EnginePlant(geom, real, rail, scn.rail.cyl_pressure_pa, "eq5")
    model = O2Model(geom, cal.closure)

    # rail pressure seen by the real injector: independent of control, so computed for all cycles at once
    sqrt_dp = rail.mean_sqrt_dp(sch.t0_s, sch.cycle_s, geom.n_cyl, scn.rail.cyl_pressure_pa, sch.rail_mean)
    real_flow = real.flow_constant * sqrt_dp  # kg per s of ET, per cycle
    dp_sensor = sch.rail_mean + scn.rail.sensor_offset_pa - cal.cyl_pressure_pa

    # measured signals (what the calibrator receives): truth + bias + seeded white noise
    def measured(signal: str, truth: np.ndarray) -> np.ndarray:
        f = scn.fault(signal)
        out = truth + f.bias
        if f.noise_sigma:
            out = out + rng.normal(0.0, f.noise_sigma, size=len(truth))
        return out

    m_p_i = measured("intake_pressure", sch.p_i)
    m_t_i = measured("intake_temp", sch.t_i)
    m_p_e = measured("exhaust_pressure", sch.p_e)
    m_t_e = measured("exhaust_temp", sch.t_e)
    m_speed = measured("speed", sch.speed_rpm)
    fi_fault = scn.fault("intake_o2")
    fi_noise = rng.normal(0.0, fi_fault.noise_sigma, size=n) if fi_fault.noise_sigma else np.zeros(n)
    fi_offset = fi_fault.bias + fi_noise

    # the guard's array part (railcal.daemon.learner.Learner.cycle): cells, steadiness, fuel cut-off
    cells_k = cells_of(scn.cells, m_speed, sch.m_f_des)
    cut = sch.m_f_des * 1e6 < guard.fuel_min_mg
    blocked = (~steady_samples(guard, m_speed, sch.m_f_des, cells_k) | cut).tolist()
    cut_l = cut.tolist()
    fe_min = lambda_to_o2(guard.lambda_min)

    # initial state: the plant at the steady state of the first point's desired fuel
    args0 = (float(a[0]) for a in (sch.p_i, sch.t_i, sch.p_e, sch.t_e, sch.speed_rpm, sch.eta_v, sch.egr, sch.m_f_des))
    plant.initialise(*args0)
    ls = scn.lambda_sensor
    meas_sensor = SensorModel(plant.o2.f_e, ls.delay_cycles, _lag_pole(ls.lag_s, float(sch.cycle_s[0])), ls.bias,
                              ls.noise_sigma, rng)
    a_delay, eta_m = cm.sensor_delay_cycles, cm.volumetric_efficiency

    eilcs: dict[int, Eilc] = {}
    gains_by_cell: dict[int, tuple[float, float]] = {}
    reuse = designs or {}
    designs = {}

    def cell_eilc(cell: int, point: int) -> Eilc:
        e = eilcs.get(cell)
        if e is None:
            g = gains
            if g is None and cal.gains == "auto":
                d = reuse.get(cell) or design_for_point(scn, point)
                designs[cell] = d
                g = (d.learning_gain, d.compensation_gain)
            e = eilcs[cell] = Eilc(cal.eilc_settings(g, a_delay))
            gains_by_cell[cell] = (e.s.learning_gain, e.s.compensation_gain)
        return e

    adapter = OverrunAdapter(max_offset=cal.overrun_max_offset) if cal.overrun_adaptation else None
    diag = (CorrectionDiagnostic(cal.diagnostic_limit, cal.diagnostic_debounce_cycles, (cal.theta_min, cal.theta_max))
            if cal.diagnostic else None)
    diag_cycle, diag_reason, diag_cleared = -1, "", -1
    warmup = WarmUp(guard)
    record_initial = cal.initial_errors == "recorded"

    theta_arr, actual_arr, pred_arr, meas_arr, err_arr, learn_arr = (np.empty(n) for _ in range(6))
    m_f_des = sch.m_f_des.tolist()
    pidx = sch.point_index.tolist()
    cells_l = cells_k.tolist()
    p_i, t_i, p_e, t_e, spd, eta, egr = (a.tolist() for a in (sch.p_i, sch.t_i, sch.p_e, sch.t_e,
                                                              sch.speed_rpm, sch.eta_v, sch.egr))
    mp_i, mt_i, mp_e, mt_e, mspd = (a.tolist() for a in (m_p_i, m_t_i, m_p_e, m_t_e, m_speed))
    fi_off = fi_offset.tolist()
    flow, dps = real_flow.tolist(), dp_sensor.tolist()
    model_k = model_inj.flow_constant
    meas_out = meas_sensor.output
    nan = math.nan
    pred_out = nan
    model_sensor: SensorModel | None = None
    cell = 0  # the learner's cell before its first sample, whose EILC it then uses (or switches from)
    first = min(1, n - 1)
    eilc = cell_eilc(cells_l[first], pidx[first])
    update_warmup = warmup.update
    for k in range(n):
        mf = m_f_des[k]
        f_i_meas = plant.f_i + fi_off[k]
        fe_meas = meas_out
        learn = False
        if k == 0:  # not a calibrator sample
            theta, e = 1.0, nan
        else:
            frozen = blocked[k]
            if adapter is not None:
                if adapter.update(cut_l[k], meas_out, f_i_meas):
                    if diag is not None:
                        if diag.active and diag_cycle >= 0 and diag_cleared < 0:
                            diag_cleared = k
                        diag.clear()  # the sensors were re-referenced: judge the correction afresh
                elif adapter.implausible:
                    frozen = True
                fe_meas = meas_out - adapter.exhaust_offset
                f_i_meas = f_i_meas - adapter.intake_offset
            if (diag is not None and diag.active) or fe_meas < fe_min:
                frozen = True
            if k == 1:  # the model starts here: no prediction to compare yet
                e, frozen = nan, True
            else:
                e = fe_meas - pred_out  # (1)
            c = cells_l[k]
            if c != cell:
                cell = c
                eilc = cell_eilc(c, pidx[k])
                eilc.clear_errors()  # its stored errors are stale
                frozen = True
            learn = update_warmup(not frozen)  # (2)
            record = k > 1 and (learn or record_initial or warmup.has_learned)
            theta = eilc.step(e if record else None, learn=learn)
            if learn and diag is not None and diag.update(theta, eilc.mean_theta(), cell) and diag_cycle < 0:
                diag_cycle, diag_reason = k, diagnostic_reason(diag)
        et = mf / (theta * model_k * math.sqrt(dps[k])) if mf > 0.0 else 0.0  # (3) eq 32 inverted
        delivered = flow[k] * et
        f_e_plant = plant.step(p_i[k], t_i[k], p_e[k], t_e[k], spd[k], eta[k], egr[k], delivered)  # (4), (5)
        if k >= 1:
            if model_sensor is None:  # the daemon's model start: the steady state of the measured signals
                model.reset_to_fixed_point(mp_i[k], mt_i[k], mp_e[k], mt_e[k], mspd[k], eta_m, f_i_meas, mf)
                model.f_c, model.f_e = float(model.f_c), float(model.f_e)
                model_sensor = SensorModel(model.f_e, a_delay, _lag_pole(cm.sensor_lag_s, 120.0 / mspd[k]))
            f_e_model = model.step(mp_i[k], mt_i[k], mp_e[k], mt_e[k], mspd[k], eta_m, f_i_meas, mf)
        theta_arr[k] = theta
        actual_arr[k] = delivered / MG
        pred_arr[k] = pred_out
        meas_arr[k] = fe_meas
        err_arr[k] = e
        learn_arr[k] = learn
        meas_out = meas_sensor.update(f_e_plant)  # (6)
        if model_sensor is not None:
            pred_out = model_sensor.update(f_e_model)
    trace = Trace(np.arange(n), sch.speed_rpm, sch.m_f_des / MG, actual_arr, theta_arr, pred_arr, meas_arr,
                  err_arr, learn_arr, cells_k.astype(float))
    return SimResult(trace, {c: e.mean_theta() for c, e in eilcs.items()}, gains_by_cell, designs,
                     {"exhaust_o2": float(adapter.exhaust_offset), "intake_o2": float(adapter.intake_offset)}
                     if adapter else {},
                     adapter.adaptations if adapter else 0, diag_cycle, diag_reason, diag_cleared)



@dataclass
class SeedRuns:
    """Per-cycle arrays of several runs that differ only in the noise seed (one row per seed)."""

    seeds: list[int]
    theta: np.ndarray
    actual_mg: np.ndarray
    fe_predicted: np.ndarray
    fe_measured: np.ndarray
    error: np.ndarray
    learning: np.ndarray


def _seed_draws(scn: Scenario, seed: int, n: int) -> dict[str, np.ndarray]:
    """The noise of one seed, drawn in the order :func:`simulate_full` draws it from its one
    generator: the measured signals (each ``n`` values), the intake O2 (``n``), then the lambda
    sensor (``n + 1``: one reading at the start and one after each cycle)."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    for signal in ("intake_pressure", "intake_temp", "exhaust_pressure", "exhaust_temp", "speed"):
        f = scn.fault(signal)
        if f.noise_sigma:
            out[signal] = rng.normal(0.0, f.noise_sigma, size=n)
    f = scn.fault("intake_o2")
    if f.noise_sigma:
        out["intake_o2"] = rng.normal(0.0, f.noise_sigma, size=n)
    if scn.lambda_sensor.noise_sigma:
        out["lambda"] = rng.normal(0.0, scn.lambda_sensor.noise_sigma, size=n + 1)
    return out


def vectorisable(scn: Scenario) -> bool:
    """Whether :func:`simulate_seeds` runs the scenario on arrays of seeds: everything but a noisy
    speed signal (it makes the cells, the steady detector and the model's sensor lag depend on the
    seed; such a scenario runs seed by seed)."""
    return not scn.fault("speed").noise_sigma


def simulate_seeds(scn: Scenario, seeds: list[int], cycles: int | None = None,
                   gains: tuple[float, float] | None = None, designs: dict[int, GainDesign] | None = None) -> SeedRuns:
    """:func:`simulate_full` for several noise seeds at once, the per-cycle law on arrays of seeds.

    Run ``i`` equals ``simulate_full(scn with seed = seeds[i], cycles, gains, designs=designs)`` to
    floating-point rounding (tests/unit/test_ensemble_vector.py): the same noise draws, the same
    order of one cycle (module docstring, SPEC appendix A), the same guard, warm-up, overrun
    adaptation, diagnostic and EILC (eq 39) per seed, held in arrays; what does not depend on the
    seed (schedule, cells, steadiness, rail pressure, auto-gain designs) is computed once.

    :raises ValueError: the scenario is not :func:`vectorisable`.
    """
    if not vectorisable(scn):
        raise ValueError("a noisy speed signal makes the cells depend on the seed: run seed by seed")
    n = cycles or scn.cycles
    r = len(seeds)
    sch = expand_schedule(scn, n)
    geom = scn.engine.to_geometry()
    cal, guard, cm = scn.learning, scn.calibrator_guard, scn.calibrator_model
    real = scn.real_injector.to_injector()
    model_k = scn.model_injector.to_injector().flow_constant
    rail = scn.rail.to_rail(0.0)
    sqrt_dp = rail.mean_sqrt_dp(sch.t0_s, sch.cycle_s, geom.n_cyl, scn.rail.cyl_pressure_pa, sch.rail_mean)
    flow = (real.flow_constant * sqrt_dp).tolist()
    dps = (sch.rail_mean + scn.rail.sensor_offset_pa - cal.cyl_pressure_pa).tolist()

    draws = [_seed_draws(scn, s, n) for s in seeds]

    def measured(signal: str, truth: np.ndarray) -> np.ndarray:
        """(r, n) if the signal is noisy, else (n,) shared by every seed."""
        f = scn.fault(signal)
        if f.noise_sigma:
            return truth[None, :] + f.bias + np.vstack([d[signal] for d in draws])
        return truth + f.bias

    m_sig = [measured(s, t) for s, t in (("intake_pressure", sch.p_i), ("intake_temp", sch.t_i),
                                         ("exhaust_pressure", sch.p_e), ("exhaust_temp", sch.t_e))]
    m_speed = sch.speed_rpm + scn.fault("speed").bias
    noisy_model = any(a.ndim == 2 for a in m_sig)
    fi_fault = scn.fault("intake_o2")
    fi_off = (fi_fault.bias + np.vstack([d["intake_o2"] for d in draws]).T if fi_fault.noise_sigma
              else np.full((n, 1), fi_fault.bias))  # (n, r or 1)
    ls = scn.lambda_sensor
    lam_noise = (np.vstack([d["lambda"] for d in draws]).T if ls.noise_sigma else np.zeros((n + 1, 1)))

    cells_k = cells_of(scn.cells, m_speed, sch.m_f_des)
    cut = sch.m_f_des * 1e6 < guard.fuel_min_mg
    blocked = (~steady_samples(guard, m_speed, sch.m_f_des, cells_k) | cut).tolist()
    cut_l = cut.tolist()
    fe_min = lambda_to_o2(guard.lambda_min)

    # the plant starts at the steady state of the first point's desired fuel (as EnginePlant.initialise)
    plant = EnginePlant(geom, real, rail, scn.rail.cyl_pressure_pa, "eq5")
    plant.initialise(*(float(a[0]) for a in (sch.p_i, sch.t_i, sch.p_e, sch.t_e, sch.speed_rpm, sch.eta_v,
                                              sch.egr, sch.m_f_des)))
    pf_c, pf_e, pf_i = (np.full(r, v) for v in (plant.o2.f_c, plant.o2.f_e, plant.f_i))
    # lambda sensor on the plant: delay line, first-order lag, bias + noise (SensorModel)
    m_delay, m_pole = ls.delay_cycles, _lag_pole(ls.lag_s, float(sch.cycle_s[0]))
    m_buf = [np.full(r, plant.o2.f_e) for _ in range(m_delay)]
    m_y = np.full(r, plant.o2.f_e)
    meas_out = m_y + ls.bias + lam_noise[0]
    a_delay, eta_m = cm.sensor_delay_cycles, cm.volumetric_efficiency
    y_model = None  # the model's sensor output state, from cycle 1 on
    a_buf: list[FloatOrArray] = []
    a_pole = 0.0
    mf_c = mf_e = None
    pred_out: FloatOrArray = np.full(r, math.nan)

    # EILC per cell: (r, N) buffers, one slot position for all seeds (each seed steps every cycle)
    big_n = cal.cycles_per_iteration
    reuse = dict(designs or {})
    cells_state: dict[int, dict] = {}

    def cell_state(cell: int, point: int) -> dict:
        st = cells_state.get(cell)
        if st is None:
            g = gains
            if g is None and cal.gains == "auto":
                d = reuse.get(cell) or design_for_point(scn, point)
                reuse[cell] = d
                g = (d.learning_gain, d.compensation_gain)
            s = cal.eilc_settings(g, a_delay)
            st = cells_state[cell] = {"s": s, "dth": np.zeros((r, big_n)), "err": np.zeros((r, big_n)), "pos": 0,
                                      "last": np.zeros(r)}
        return st

    def clear_errors(st: dict) -> None:  # Eilc.clear_errors: the pattern oldest first, errors zero
        p = st["pos"]
        st["dth"] = np.concatenate([st["dth"][:, p:], st["dth"][:, :p]], axis=1)
        st["err"] = np.zeros((r, big_n))
        st["pos"] = 0
        st["last"] = st["dth"][:, -1].copy()

    # WarmUp, OverrunAdapter and CorrectionDiagnostic per seed (their parameters from the real classes)
    wu_good, wu_learned = np.zeros(r, dtype=np.int64), np.zeros(r, dtype=bool)
    wu_need = np.full(r, guard.activation_cycles, dtype=np.int64)
    adapter = OverrunAdapter(max_offset=cal.overrun_max_offset) if cal.overrun_adaptation else None
    if adapter is not None:
        ad_run, ad_n = 0, 0
        ad_sum_e, ad_sum_i = np.zeros(r), np.zeros(r)
        ad_exh, ad_int, ad_impl = np.zeros(r), np.zeros(r), np.zeros(r, dtype=bool)
    diag = (CorrectionDiagnostic(cal.diagnostic_limit, cal.diagnostic_debounce_cycles, (cal.theta_min, cal.theta_max))
            if cal.diagnostic else None)
    dg = DiagnosticArrays(diag, r) if diag is not None else None
    record_initial = cal.initial_errors == "recorded"

    out_theta, out_actual, out_pred, out_meas, out_err, out_learn = (np.empty((r, n)) for _ in range(6))
    m_f_des = sch.m_f_des.tolist()
    pidx = sch.point_index.tolist()
    cells_l = cells_k.tolist()
    true_sig = [a.tolist() for a in (sch.p_i, sch.t_i, sch.p_e, sch.t_e, sch.speed_rpm, sch.eta_v, sch.egr)]
    mspd = m_speed.tolist()
    plant_model = O2Model(geom, "eq5")  # gas masses of the true signals, cached on their inputs
    cal_model = O2Model(geom, cal.closure)  # the calibrator's C when its measured signals are shared
    n_ev = geom.exhaust_events_per_step
    nan_r = np.full(r, math.nan)
    cell = 0
    first = min(1, n - 1)
    st = cell_state(cells_l[first], pidx[first])
    for k in range(n):
        mf = m_f_des[k]
        f_i_meas = pf_i + fi_off[k]
        fe_meas = meas_out
        learn = np.zeros(r, dtype=bool)
        if k == 0:
            theta, e = np.ones(r), nan_r
        else:
            frozen = np.full(r, blocked[k])
            if adapter is not None:  # OverrunAdapter.update on arrays (the run length is the same for all seeds)
                took = np.zeros(r, dtype=bool)
                if cut_l[k]:
                    ad_run += 1
                    if ad_run > adapter.settle_cycles:
                        ad_sum_e += meas_out
                        ad_sum_i += f_i_meas
                        ad_n += 1
                else:
                    if ad_n >= adapter.min_cycles:
                        off_e = ad_sum_e / ad_n - adapter.reference
                        off_i = ad_sum_i / ad_n - adapter.reference
                        ok = (np.abs(off_e) <= adapter.max_offset) & (np.abs(off_i) <= adapter.max_offset)
                        ad_exh = np.where(ok, off_e, ad_exh)
                        ad_int = np.where(ok, off_i, ad_int)
                        ad_impl = ~ok
                        took = ok
                    ad_run, ad_n = 0, 0
                    ad_sum_e, ad_sum_i = np.zeros(r), np.zeros(r)
                if dg is not None:
                    dg.clear(took)
                frozen |= ~took & ad_impl
                fe_meas = meas_out - ad_exh
                f_i_meas = f_i_meas - ad_int
            frozen |= (dg.active if dg is not None else False) | (fe_meas < fe_min)
            if k == 1:
                e = nan_r
                frozen[:] = True
            else:
                e = fe_meas - pred_out  # (1)
            c = cells_l[k]
            if c != cell:
                cell = c
                st = cell_state(c, pidx[k])
                clear_errors(st)
                frozen[:] = True
            # WarmUp.update(not frozen) per seed  (2)
            ok = ~frozen
            restart = frozen
            wu_good = np.where(ok, wu_good + 1, 0)
            wu_need = np.where(restart & wu_learned, guard.resume_cycles, wu_need)
            learn = ok & (wu_good > wu_need)
            wu_learned |= learn
            record = (k > 1) & (learn | record_initial | wu_learned)
            # Eilc.step on arrays (eq 39, causal form)
            s = st["s"]
            p = st["pos"]
            ev = np.where(record & np.isfinite(e), e, 0.0)
            ev = np.clip(ev, -1.0, 1.0)
            dth, err = st["dth"], st["err"]
            d_old = dth[:, p]
            e_lead = err[:, (p + s.lead) % big_n] if s.lead < big_n else ev
            d = d_old + s.learning_gain * e_lead + s.compensation_gain * (ev - err[:, p])
            d = np.where(np.isnan(d), d_old, d)
            if math.isfinite(s.max_step_per_iteration):
                d = np.clip(d, d_old - s.max_step_per_iteration, d_old + s.max_step_per_iteration)
            d = np.clip(d, s.theta_min - 1.0, s.theta_max - 1.0)
            d = np.where(learn, d, d_old)
            dth[:, p] = d
            err[:, p] = ev
            st["pos"] = p + 1 if p + 1 < big_n else 0
            st["last"] = d
            theta = 1.0 + d
            if dg is not None:  # CorrectionDiagnostic.update where the seed learned
                dg.update(theta, 1.0 + dth.mean(axis=1), learn, int(cells_l[k]))
        # (3) ET from the model injector (eq 32 inverted), fuel from the real one
        et = mf / (theta * model_k * math.sqrt(dps[k])) if mf > 0.0 else np.zeros(r)
        delivered = flow[k] * et
        # (4), (5): plant O2 update with the delivered fuel, then the EGR loop (EnginePlant.step)
        p_i, t_i, p_e, t_e, spd, eta, egr = (a[k] for a in true_sig)
        plant_model.coefficients_for(p_i, t_i, p_e, t_e, spd, eta, 0.0)
        g = plant_model.masses
        assert g is not None  # coefficients_for has just set them
        c1, c2, c3, c4, c5, c6, c7 = coefficients_array(g, delivered, "eq5", n_ev)
        if np.any(g.m_c * pf_c < LAMBDA_S * delivered):
            raise ModelInputError("m_f", float(np.max(delivered)),
                                  "rich mixture: m_c F_c < lambda_s m_f (combustion model needs O2 excess)")
        f_e_old = pf_e
        pf_c, pf_e = c1 * pf_c + c2 * pf_e + c3 * pf_i + c4 * delivered, c5 * pf_c + c6 * pf_e + c7 * delivered
        if egr:
            f_in = (1.0 - egr) * Y_O2_AIR + egr * f_e_old
            m_im = p_i * geom.intake_manifold_volume_m3 / (R_AIR * t_i)
            pf_i = f_in + math.exp(-geom.n_cyl * g.m_ic / m_im) * (pf_i - f_in)
        else:
            pf_i = np.full(r, Y_O2_AIR)
        if k >= 1:
            s_pi, s_ti, s_pe, s_te = (a[:, k] if a.ndim == 2 else float(a[k]) for a in m_sig)
            if noisy_model:
                gm = gas_masses_array(geom, s_pi, s_ti, s_pe, s_te, mspd[k], eta_m)
                cc = coefficients_array(gm, mf, cal.closure, n_ev)
                m_c_model = gm.m_c
            else:  # no signal is noisy: all four are floats (float() is their identity)
                cc = cal_model.coefficients_for(float(s_pi), float(s_ti), float(s_pe), float(s_te), mspd[k], eta_m, mf)
                cal_masses = cal_model.masses
                assert cal_masses is not None  # coefficients_for has just set them
                m_c_model = cal_masses.m_c
            if not np.all((0.0 <= f_i_meas) & (f_i_meas <= 1.0)):
                raise ModelInputError("F_i", float(np.min(f_i_meas)), "intake O2 mass fraction must be in [0, 1]")
            if y_model is None:  # the daemon's model start: the steady state of the measured signals
                mf_c, mf_e = fixed_point_array(cc, f_i_meas, mf)
                a_pole = _lag_pole(cm.sensor_lag_s, 120.0 / mspd[k])
                y_model = mf_e + 0.0 * f_i_meas
                a_buf = [y_model.copy() for _ in range(a_delay)]
            assert mf_c is not None and mf_e is not None  # set with y_model (above)
            if np.any(m_c_model * mf_c < LAMBDA_S * mf):
                raise ModelInputError("m_f", mf,
                                      "rich mixture: m_c F_c < lambda_s m_f (combustion model needs O2 excess)")
            d1, d2, d3, d4, d5, d6, d7 = cc
            mf_c, mf_e = d1 * mf_c + d2 * mf_e + d3 * f_i_meas + d4 * mf, d5 * mf_c + d6 * mf_e + d7 * mf
        out_theta[:, k] = theta
        out_actual[:, k] = delivered / MG
        out_pred[:, k] = pred_out
        out_meas[:, k] = fe_meas
        out_err[:, k] = e
        out_learn[:, k] = learn
        # (6) sensor models on both F_e (SensorModel.update)
        x = pf_e
        if m_delay:
            m_buf.append(x)
            x = m_buf.pop(0)
        m_y = m_pole * m_y + (1.0 - m_pole) * x if m_pole else x
        meas_out = m_y + ls.bias + lam_noise[k + 1]
        if y_model is not None:
            assert mf_e is not None  # set with y_model
            x = mf_e
            if a_delay:
                a_buf.append(x)
                x = a_buf.pop(0)
            y_model = a_pole * y_model + (1.0 - a_pole) * x if a_pole else x
            pred_out = y_model
    return SeedRuns(list(seeds), out_theta, out_actual, out_pred, out_meas, out_err, out_learn)


def diagnostic_reason(diag: CorrectionDiagnostic) -> str:
    """Why a latched diagnostic froze learning, taken when it latches (a later clear empties
    ``diag.reason``); never empty."""
    return diag.reason or diag.describe()


def expected_theta(scn: Scenario, point: int = 0, cycles: int = 1000) -> float:
    """Mean real/model injector flow ratio over the rail oscillation at a point: the converged theta*."""
    p = scn.points[point]
    geom = scn.engine.to_geometry()
    sub = scn.model_copy(update={"points": [p.model_copy(update={"cycles": 0})]})
    sch = expand_schedule(sub, cycles)
    rail = scn.rail.to_rail(0.0)
    sq = rail.mean_sqrt_dp(sch.t0_s, sch.cycle_s, geom.n_cyl, scn.rail.cyl_pressure_pa, sch.rail_mean)
    real = scn.real_injector.to_injector().flow_constant
    model = scn.model_injector.to_injector().flow_constant
    dps = p.rail_pressure_pa + scn.rail.sensor_offset_pa - scn.learning.cyl_pressure_pa
    return float(np.mean(real * sq / (model * math.sqrt(dps))))


def point_criterion(scn: Scenario, point: int = 0, gains: tuple[float, float] | None = None,
                    with_region: bool = False) -> tuple[CriterionResult, dict]:
    """Criterion (54') at an operating point, with the model's C at the desired fuel (SPEC 6.4)."""
    p = scn.points[point]
    cal = scn.learning
    if gains is None:
        gains = cal.gains if cal.gains != "auto" else _auto_gains(scn, point)
    gain_l, k = gains
    c = point_coefficients(scn, point)
    theta_star = expected_theta(scn, point)
    gamma = p.desired_fuel_mg * MG / theta_star
    sensor = assumed_sensor(scn, point)
    lead = cal.resolved_lead(sensor.delay_cycles if sensor else 0)
    res = evaluate(c, gamma, gain_l, k, lead, sensor)
    info = {"point": point, "speed_rpm": p.speed_rpm, "gains": [gain_l, k], "lead": lead,
            "theta_expected": theta_star, "gamma_mg": gamma / MG}
    if with_region:
        info["region"] = admissible_ranges(c, gamma, lead, sensor)
    return res, info


def _auto_gains(scn: Scenario, point: int) -> tuple[float, float]:
    d = design_for_point(scn, point)
    return d.learning_gain, d.compensation_gain


def has_noise(scn: Scenario) -> bool:
    """Whether any white-noise source (lambda sensor, measured signals) is on."""
    return scn.lambda_sensor.noise_sigma > 0 or any(f.noise_sigma > 0 for f in scn.measurement.values())


def without_noise(scn: Scenario) -> Scenario | None:
    """The scenario with every white-noise source removed (biases kept), or None if it has none."""
    if not has_noise(scn):
        return None
    return scn.model_copy(update={
        "lambda_sensor": scn.lambda_sensor.model_copy(update={"noise_sigma": 0.0}),
        "measurement": {k: f.model_copy(update={"noise_sigma": 0.0}) for k, f in scn.measurement.items()},
    })


def ensemble_summary(scn: Scenario, cycles: int | None = None, gains: tuple[float, float] | None = None,
                     runs: int = ENSEMBLE_RUNS, first: SimResult | None = None) -> dict:
    """The ensemble figures (:func:`railcal.sim.metrics.ensemble_figures`) over ``runs`` noise seeds.

    Run ``i`` is the scenario with ``seed = scn.seed + i`` -- the seed of the one generator every
    noise source of :func:`simulate_full` draws from (lambda sensor, measured signals) -- and the
    same gains (``gains`` or the scenario's, auto gains designed per cell as in the single run).
    ``first``, if given, is the run with the scenario's own seed (``i = 0``) and is not repeated;
    its auto-gain designs are reused by the other runs.
    """
    if runs < 1:
        raise ValueError("ensemble runs must be >= 1")
    if first is None:
        first = simulate_full(scn, cycles, gains)
    actual = [first.trace.actual_mg[None, :]]
    seeds = [scn.seed + i for i in range(1, runs)]
    n = len(first.trace.actual_mg)
    chunk = min(ENSEMBLE_CHUNK, ENSEMBLE_MEMORY // (n * 6 * 8))  # simulate_seeds keeps six (seeds, n) arrays
    if vectorisable(scn) and chunk >= 8:  # the same per-cycle law on arrays of seeds (equal to the loop below)
        for lo in range(0, len(seeds), chunk):
            actual.append(simulate_seeds(scn, seeds[lo:lo + chunk], cycles, gains, first.designs).actual_mg)
    else:
        for seed in seeds:
            run = simulate_full(scn.model_copy(update={"seed": seed}), cycles, gains, designs=first.designs)
            actual.append(run.trace.actual_mg[None, :])
    return ensemble_figures(first.trace.desired_mg, np.vstack(actual), scn.activation_cycle)


def summarise(scn: Scenario, cycles: int | None = None, gains: tuple[float, float] | None = None,
              ensemble: int | None = None) -> tuple[SimResult, dict]:
    """Simulate and summarise; with noise, also the noise-free twin and the noise ensemble.

    With sensor noise of the size of the 1 % band, "stays within 1 %" is a statement about the
    noise, not the learning. Two figures separate the two: the noise-free twin (same gains, noise
    off) and the ``ensemble``: ``ensemble`` runs with different noise seeds, the bands judged on
    their per-cycle mean fuel (the expected response, noise present), the spread per run.

    :param ensemble: noise seeds of the ensemble; None = :data:`ENSEMBLE_RUNS` if the scenario has
        noise, else none; 0 = off. Asked for explicitly, it is computed without noise as well
        (then every run is the same).
    """
    result = simulate_full(scn, cycles, gains)
    s = run_summary(scn, result, gains)
    twin = without_noise(scn)
    if twin is not None:
        g = gains or result.gains_by_cell.get(int(result.trace.cell[-1]))
        t = run_summary(twin, simulate_full(twin, cycles, g), g)
        s["noise_free"] = {k: t[k] for k in ("fuel_mg_after", "fuel_error_pct_after", "cycles_to_1pct",
                                             "cycles_to_0_5pct")}
    runs = (ENSEMBLE_RUNS if has_noise(scn) else 0) if ensemble is None else ensemble
    if runs > 0:
        s["ensemble"] = ensemble_summary(scn, cycles, gains, runs, first=result)
    return result, s


def run_summary(scn: Scenario, run: SimResult | Trace, gains: tuple[float, float] | None = None) -> dict:
    """The JSON summary of ``railcal simulate`` (fields named in issues 2 and 7)."""
    trace = run.trace if isinstance(run, SimResult) else run
    s = fuel_summary(trace.desired_mg, trace.actual_mg, scn.activation_cycle, window=scn.learning.cycles_per_iteration)
    if gains is None and isinstance(run, SimResult) and run.gains_by_cell:
        cell_on = int(trace.cell[scn.activation_cycle % len(trace.cell)])
        gains = run.gains_by_cell.get(cell_on, next(iter(run.gains_by_cell.values())))
    crit, info = point_criterion(scn, 0, gains)
    s.update({
        "scenario": scn.name,
        "cycles": int(len(trace.cycle)),
        "gains": info["gains"],
        "lead": info["lead"],
        **theta_figures(trace.theta, scn.learning.cycles_per_iteration),
        "theta_expected": info["theta_expected"],
        "criterion_max_rho": crit.max_rho,
        "criterion_w_at_max": crit.w_at_max,
        "criterion_margin": crit.margin,
        "criterion_inner_loop_stable": crit.inner_loop_stable,
        "criterion_holds": crit.holds,
    })
    if isinstance(run, SimResult):
        s["theta_by_cell"] = {str(c): v for c, v in sorted(run.theta_by_cell.items())}
        s["gains_by_cell"] = {str(c): list(v) for c, v in sorted(run.gains_by_cell.items())}
        if run.designs:
            s["auto_gains"] = {str(c): {"L": d.learning_gain, "K": d.compensation_gain, "max_rho": d.max_rho,
                                        "margin": d.margin, "expected_cycles_to_1pct": d.cycles_to_1pct,
                                        "expected_fuel_rms_mg": d.fuel_rms_mg}
                               for c, d in sorted(run.designs.items())}
        if run.offsets or scn.learning.overrun_adaptation:
            s["sensor_offsets"] = run.offsets
            s["overrun_adaptations"] = run.overrun_adaptations
        s["diagnostic_cycle"] = run.diagnostic_cycle
        s["diagnostic_reason"] = run.diagnostic_reason
        s["diagnostic_cleared_cycle"] = run.diagnostic_cleared_cycle
    return s
