"""Identify the lambda sensor's transport delay and lag from recorded cycles (SPEC 6.7).

The sensor model is the one the calibrator puts into its prediction path (SensorModel,
SensorDynamics): a transport delay of ``d`` engine cycles, then a first-order lag with pole
``a_k = exp(-T_k / tau)`` (``T_k`` = cycle time 120/rpm s of a four-stroke engine), so

    y(k) = a_k * y(k-1) + (1 - a_k) * x(k - d),    measured(k) ~ g * y(k) + b.

``x`` is the model's undelayed O2 prediction, ``measured`` the sensor's O2 mass fraction. The gain
``g`` and offset ``b`` absorb what the fit is not about (the fuel error theta corrects, sensor
bias); with ``period = N`` an offset per cycle phase ``k mod N`` also absorbs the disturbance
pattern that repeats every iteration (rail pressure waves locked to the engine: the very pattern
the EILC learns), which would otherwise bias the lag. Steps in the fuel demand excite the
dynamics: the fit uses windows around them, on a grid of delays and lags, and keeps the
least-squares best. Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from railcal.errors import ModelInputError, RecordingError
from railcal.numerics.timebase import cycle_time_s


@dataclass
class SensorFit:
    """Result of :func:`identify_sensor_dynamics`."""

    delay_cycles: int
    """cycles from the recorded prediction to the measurement (negative: the measurement leads)"""
    lag_s: float
    gain: float
    offset: float
    r2: float
    """coefficient of determination over the step windows, after the per-phase offsets"""
    steps: list[int]
    """cycle indices of the fuel-demand steps used"""
    cycles_used: int
    cycle_s: float
    """median cycle time, s"""
    by_delay: list[dict[str, float]] = field(default_factory=list)
    """best lag and R^2 for every delay tried (how clearly the delay stands out)"""


def find_steps(demand: np.ndarray, rel: float = 0.05, min_gap: int = 20) -> list[int]:
    """Cycles where the fuel demand jumps by more than ``rel`` of its median (at least
    ``min_gap`` cycles apart; fuel cut-off edges included)."""
    d = np.asarray(demand, dtype=float)
    scale = float(np.nanmedian(np.abs(d)))
    if not np.isfinite(scale) or scale <= 0:
        return []
    jumps = np.nonzero(np.abs(np.diff(d)) > rel * scale)[0] + 1
    out: list[int] = []
    for k in jumps.tolist():
        if not out or k - out[-1] >= min_gap:
            out.append(k)
    return out


def _lagged(x: np.ndarray, cycle_s: np.ndarray, taus: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """First-order lag of ``x`` for every time constant in ``taus`` (0 = no lag), pole
    exp(-T_k / tau) per cycle, run over all cycles but kept only where ``keep`` is true:
    returns (keep.sum(), len(taus))."""
    with np.errstate(divide="ignore"):
        inv_tau = np.where(taus > 0, 1.0 / np.where(taus > 0, taus, 1.0), np.inf)
    y = np.empty((int(keep.sum()), len(taus)))
    cur = np.full(len(taus), x[0])
    j = 0
    for k in range(len(x)):
        a = np.exp(-cycle_s[k] * inv_tau)
        cur = a * cur + (1.0 - a) * x[k]
        if keep[k]:
            y[j] = cur
            j += 1
    return y


def identify_sensor_dynamics(predicted: np.ndarray, measured: np.ndarray, speed_rpm: np.ndarray,
                             demand: np.ndarray, max_delay: int = 5, max_lag_s: float = 0.5, min_delay: int = -1,
                             lag_step_s: float = 0.005, pre: int = 10, post: int | None = None,
                             period: int = 10) -> SensorFit:
    """Least-squares delay (cycles) and lag (s) of the lambda sensor from recorded cycles.

    :param predicted: the model's O2 mass fraction per cycle, *without* sensor dynamics (record
        with ``sensor_delay_cycles = 0`` and ``sensor_lag_s = 0``).
    :param measured: the sensor's O2 mass fraction per cycle.
    :param speed_rpm: engine speed per cycle (for the cycle time).
    :param demand: fuel demand per cycle (any unit): its steps select the windows.
    :param period: cycles per iteration N (``learning.cycles_per_iteration``); 1 = one offset only.
    :param min_delay: a negative delay means the measurement *leads* the recorded prediction (a
        recording whose lambda frame already reflects the cycle's own combustion, while the
        prediction was made the cycle before).
    :raises RecordingError: lengths differ, too few finite cycles, or no step in the demand.
    """
    x, m, rpm, dem = (np.asarray(a, dtype=float) for a in (predicted, measured, speed_rpm, demand))
    n = len(x)
    if not (len(m) == len(rpm) == len(dem) == n):
        raise RecordingError("predicted, measured, speed and demand must have the same length")
    if n < 30:
        raise RecordingError(f"{n} cycles: too few to identify anything")
    ok_rpm = np.isfinite(rpm) & (rpm > 0)
    if not ok_rpm.any():
        raise RecordingError("no finite, positive engine speed in the recording")
    rpm = np.where(ok_rpm, rpm, np.nanmedian(rpm[ok_rpm]))
    cycle_s = cycle_time_s(rpm)
    # hold the last finite prediction over gaps: the filter needs a continuous input
    good_x = np.isfinite(x)
    if good_x.sum() < 30:
        raise RecordingError("too few finite O2 predictions")
    idx = np.where(good_x, np.arange(n), 0)
    np.maximum.accumulate(idx, out=idx)
    x = x[idx]
    if not good_x[0]:
        x[: int(np.argmax(good_x))] = x[int(np.argmax(good_x))]
    steps = find_steps(dem)
    if not steps:
        raise RecordingError("no step in the fuel demand: record one (for example 20 -> 25 mg at "
                              "constant speed) so that the sensor's response can be seen")
    t_med = float(np.median(cycle_s))
    if post is None:
        post = max(40, int(np.ceil(5 * max_lag_s / t_med)) + max_delay + 10)
    window = np.zeros(n, dtype=bool)
    for k in steps:
        window[max(k - pre, 0): min(k + post, n)] = True
    fit = window & np.isfinite(m) & good_x
    if fit.sum() < 20:
        raise RecordingError("too few usable cycles around the fuel-demand steps")

    taus = np.arange(0.0, max_lag_s + 1e-12, lag_step_s)
    phase = (np.arange(n) % max(period, 1))[fit]

    def demean(v: np.ndarray) -> np.ndarray:
        """Remove the mean of every cycle phase (the projection on the per-phase offsets)."""
        out: np.ndarray
        if v.ndim == 1:
            out = v - (np.bincount(phase, v) / np.bincount(phase))[phase]
            return out
        sums = np.zeros((int(phase.max()) + 1, v.shape[1]))
        np.add.at(sums, phase, v)
        out = v - (sums / np.bincount(phase)[:, None])[phase]
        return out

    mf = demean(m[fit])
    sst = float(np.sum(mf ** 2))
    if sst <= 0:
        raise RecordingError("the measured O2 does not change around the steps")
    best: tuple[float, int, float, float, float, float] | None = None
    by_delay: list[dict[str, float]] = []
    for d in range(min(min_delay, 0), max_delay + 1):
        if d > 0:
            xd = np.concatenate([np.full(d, x[0]), x[: n - d]])
        elif d < 0:
            xd = np.concatenate([x[-d:], np.full(-d, x[-1])])
        else:
            xd = x
        y = _lagged(xd, cycle_s, taus, fit)
        yc = demean(y)
        var = np.sum(yc ** 2, axis=0)
        cov = yc.T @ mf
        with np.errstate(invalid="ignore", divide="ignore"):
            sse = np.where(var > 0, sst - cov ** 2 / var, sst)
        j = int(np.argmin(sse))
        r2 = 1.0 - float(sse[j]) / sst
        by_delay.append({"delay_cycles": d, "lag_s": round(float(taus[j]), 6), "r2": r2})
        if best is None or sse[j] < best[0]:
            g = float(cov[j] / var[j]) if var[j] > 0 else 0.0
            b = float(np.mean(m[fit] - g * y[:, j]))
            best = (float(sse[j]), d, float(taus[j]), g, b, r2)
    if best is None:  # the range above was empty
        raise ModelInputError("max_delay", max_delay, "must be >= min(min_delay, 0)")
    _, d, tau, g, b, r2 = best
    return SensorFit(delay_cycles=d, lag_s=tau, gain=g, offset=b, r2=r2, steps=steps,
                     cycles_used=int(fit.sum()), cycle_s=t_med, by_delay=by_delay)
