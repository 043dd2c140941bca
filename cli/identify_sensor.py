"""``railcal identify-sensor RECORD``: lambda-sensor delay and lag from a recorded fuel step (SPEC 6.7)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from railcal.cli.common import (
    EXIT_FAIL,
    JsonFile,
    JsonFlag,
    boundary,
    console,
    fail,
    print_json,
    reading,
    save_json,
    summary_table,
)
from railcal.diag.records import CycleRecord, read_record
from railcal.errors import RecordingError
from railcal.numerics.identify import identify_sensor_dynamics

# The actuation latency in cycles, by producer: the simulator applies theta(k) to the fuel of
# cycle k; on the bus the daemon answers cycle k before the ECU injects it (it takes a frame's speed
# and fuel before its counter closes the cycle), so theta(k) fuels cycle k there too. The lead is
# that latency + 1 + the delay found. A record whose header line is gone counts as a bus recording.
_ACTUATION: dict[str, int] = {}
_NEEDED = ("fe_predicted", "fe_measured", "rpm", "fuel_desired_mg")
MIN_R2 = 0.9


def read_cycles(path: Path) -> CycleRecord:
    """The cycle record, with the four columns the fit needs holding values.

    :raises ConfigError: not a readable cycle record, or one without those columns (ecu-sim's has no prediction).
    """
    with reading(path):
        rec = read_record(path)
    missing = [c for c in _NEEDED if not rec.has(c)]
    if missing:
        by = f" (written by {rec.producer})" if rec.producer else ""
        fail(f"{path}: needs values in the columns {', '.join(_NEEDED)}; {', '.join(missing)} "
             f"{'is' if len(missing) == 1 else 'are'} empty in this record{by}. Use the record of simulate, "
             f"replay, record or the daemon's [record] cycles_csv")
    return rec


@boundary
def command(
    recording: Annotated[Path, typer.Argument(help="per-cycle record (.csv or .mf4) of simulate, replay, record or "
                                                   "the daemon's [record] cycles_csv")],
    period: Annotated[int, typer.Option(
        help="cycles per iteration N (per-phase offsets absorb the repeating pattern)", min=1)] = 10,
    max_delay: Annotated[int, typer.Option(help="longest transport delay tried, cycles", min=0, max=50)] = 5,
    max_lag: Annotated[float, typer.Option(help="longest lag tried, s", min=0.0, max=5.0)] = 0.5,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """Identify the lambda sensor's transport delay (cycles) and first-order lag (s) from the
    response to steps in the fuel demand, and print the configuration that puts them into the
    prediction path, with the matching lead (SPEC 6.7). Record with sensor_delay_cycles = 0 and
    sensor_lag_s = 0 (the prediction must be the undelayed model). Exit 0 fit good, 1 fit poor
    (R^2 < 0.9), 2 unusable recording."""
    rec = read_cycles(recording)
    producer = rec.producer or "unknown"
    actuation = _ACTUATION.get(producer, 0)
    try:
        fit = identify_sensor_dynamics(rec["fe_predicted"], rec["fe_measured"], rec["rpm"], rec["fuel_desired_mg"],
                                       max_delay=max_delay, max_lag_s=max_lag, period=period)
    except RecordingError as exc:
        raise RecordingError(f"{recording}: {exc}") from None
    sug = {"model.sensor_delay_cycles": max(fit.delay_cycles, 0), "model.sensor_lag_s": fit.lag_s,
           "learning.lead": max(1, 1 + actuation + fit.delay_cycles)}
    result = {
        "recording": str(recording), "producer": producer, "delay_cycles": fit.delay_cycles, "lag_s": fit.lag_s,
        "gain": fit.gain, "offset": fit.offset, "r2": fit.r2, "steps": fit.steps, "cycles_used": fit.cycles_used,
        "cycle_s": fit.cycle_s, "by_delay": fit.by_delay, "good": fit.r2 >= MIN_R2,
        "suggested": sug,
    }
    save_json(json_file, result)
    if json_flag:
        print_json(result)
    else:
        runner_up = sorted(fit.by_delay, key=lambda b: -b["r2"])[1:2]
        rows = [
            ("recording", f"{recording.name} ({producer})"),
            ("fuel-demand steps used", f"{len(fit.steps)} at cycles {', '.join(map(str, fit.steps[:8]))}"
                                       + (" ..." if len(fit.steps) > 8 else "")),
            ("cycles in the fit", f"{fit.cycles_used} (cycle {fit.cycle_s * 1e3:.1f} ms)"),
            ("transport delay", f"{fit.delay_cycles} cycles" + (" (the measurement leads the prediction)"
                                                                  if fit.delay_cycles < 0 else "")),
            ("first-order lag", f"{fit.lag_s:.3f} s"),
            ("fit R^2", f"{fit.r2:.5f}" + ("" if fit.r2 >= MIN_R2 else "  POOR: more or larger steps?")),
        ]
        if runner_up:
            rows.append(("next best delay", f"{runner_up[0]['delay_cycles']} cycles (R^2 {runner_up[0]['r2']:.5f})"))
        console.print(summary_table("lambda sensor dynamics", rows))
        console.print(f"[model]\nsensor_delay_cycles = {sug['model.sensor_delay_cycles']}\n"
                      f"sensor_lag_s = {fit.lag_s:g}\n\n[learning]\nlead = {sug['learning.lead']}",
                      markup=False, highlight=False)
    if fit.r2 < MIN_R2:
        raise typer.Exit(EXIT_FAIL)
