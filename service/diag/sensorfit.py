"""The lambda sensor's delay and lag from a recorded fuel step (SPEC 6.7), and the settings they imply.

``railcal identify-sensor`` prints what :func:`identify_record` returns. The fit itself is pure
numerics (:func:`railcal.numerics.identify.identify_sensor_dynamics`); this module reads the cycle
record, checks it holds what the fit needs, and turns the fit into configuration.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from railcal.diag.records import CycleRecord, read_record
from railcal.errors import ConfigError, RecordingError
from railcal.numerics.identify import identify_sensor_dynamics

NEEDED = ("fe_predicted", "fe_measured", "rpm", "fuel_desired_mg")
"""cycle-record columns the fit needs values in"""
MIN_R2 = 0.9
"""a fit below this R^2 is reported as poor (the command exits 1)"""


def suggested_lead(delay_cycles: int, actuation: int = 0) -> int:
    """The EILC error lead (SPEC 6.7): actuation latency + 1 + the sensor's transport delay, >= 1.

    :param actuation: cycles between the cycle theta answers and the cycle it fuels. 0 for every
        record railcal writes: the offline simulator applies theta(k) to the fuel of cycle k, and on
        the bus the daemon answers cycle k before the ECU injects it (it takes a frame's speed and
        fuel before its counter closes the cycle). An ECU that latches later shows it in the echo
        (``theta_applied_ref``), not in this record.
    """
    return max(1, 1 + actuation + delay_cycles)


def read_cycles(path: Path) -> CycleRecord:
    """The cycle record, with the four columns the fit needs holding values.

    :raises ConfigError: not a readable cycle record, or one without those columns (ecu-sim's has no prediction).
    """
    rec = read_record(path)
    missing = [c for c in NEEDED if not rec.has(c)]
    if missing:
        by = f" (written by {rec.producer})" if rec.producer else ""
        raise ConfigError(f"{path}: needs values in the columns {', '.join(NEEDED)}; {', '.join(missing)} "
                          f"{'is' if len(missing) == 1 else 'are'} empty in this record{by}. Use the record of "
                          f"simulate, replay, record or the daemon's [record] cycles_csv")
    return rec


def identify_record(path: Path, period: int = 10, max_delay: int = 5, max_lag_s: float = 0.5) -> dict[str, Any]:
    """Fit the sensor dynamics to a cycle record; the result with the suggested settings.

    :param period: cycles per iteration N (per-phase offsets absorb the repeating pattern).
    :param max_delay: longest transport delay tried, cycles.
    :param max_lag_s: longest first-order lag tried, s.
    :raises ConfigError: unreadable or unusable record.
    :raises RecordingError: the record holds no usable fuel step (message names the file).
    """
    rec = read_cycles(path)
    producer = rec.producer or "unknown"
    try:
        fit = identify_sensor_dynamics(rec["fe_predicted"], rec["fe_measured"], rec["rpm"], rec["fuel_desired_mg"],
                                       max_delay=max_delay, max_lag_s=max_lag_s, period=period)
    except RecordingError as exc:
        raise RecordingError(f"{path}: {exc}") from None
    return {
        "recording": str(path), "producer": producer, "delay_cycles": fit.delay_cycles, "lag_s": fit.lag_s,
        "gain": fit.gain, "offset": fit.offset, "r2": fit.r2, "steps": fit.steps, "cycles_used": fit.cycles_used,
        "cycle_s": fit.cycle_s, "by_delay": fit.by_delay, "good": fit.r2 >= MIN_R2,
        "suggested": {"model.sensor_delay_cycles": max(fit.delay_cycles, 0), "model.sensor_lag_s": fit.lag_s,
                      "learning.lead": suggested_lead(fit.delay_cycles)},
    }
