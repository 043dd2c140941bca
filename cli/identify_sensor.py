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
    print_json,
    reading,
    save_json,
    summary_table,
)
from railcal.diag.sensorfit import MIN_R2, identify_record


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
    with reading(recording):
        result = identify_record(recording, period, max_delay, max_lag)
    producer = result['producer']
    sug = result['suggested']
    save_json(json_file, result)
    if json_flag:
        print_json(result)
    else:
        runner_up = sorted(result['by_delay'], key=lambda b: -b["r2"])[1:2]
        rows = [
            ("recording", f"{recording.name} ({producer})"),
            ("fuel-demand steps used", f"{len(result['steps'])} at cycles {', '.join(map(str, result['steps'][:8]))}"
                                       + (" ..." if len(result['steps']) > 8 else "")),
            ("cycles in the fit", f"{result['cycles_used']} (cycle {result['cycle_s'] * 1e3:.1f} ms)"),
            ("transport delay", f"{result['delay_cycles']} cycles" + (" (the measurement leads the prediction)"
                                                                  if result['delay_cycles'] < 0 else "")),
            ("first-order lag", f"{result['lag_s']:.3f} s"),
            ("fit R^2", f"{result['r2']:.5f}" + ("" if result['r2'] >= MIN_R2 else "  POOR: more or larger steps?")),
        ]
        if runner_up:
            rows.append(("next best delay", f"{runner_up[0]['delay_cycles']} cycles (R^2 {runner_up[0]['r2']:.5f})"))
        console.print(summary_table("lambda sensor dynamics", rows))
        console.print(f"[model]\nsensor_delay_cycles = {sug['model.sensor_delay_cycles']}\n"
                      f"sensor_lag_s = {result['lag_s']:g}\n\n[learning]\nlead = {sug['learning.lead']}",
                      markup=False, highlight=False)
    if result['r2'] < MIN_R2:
        raise typer.Exit(EXIT_FAIL)
