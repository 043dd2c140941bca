"""``railcal simulate``: the closed loop offline (no bus) on a scenario."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from railcal.cli.common import (
    MAX_CYCLES,
    JsonFile,
    JsonFlag,
    boundary,
    check_plot_path,
    console,
    json_text,
    load_scenario_arg,
    parse_gains,
    print_json,
    summary_table,
)
from railcal.fileio import StagedOutputs
from railcal.sim.offline import summarise
from railcal.sim.report import apply_overrides, cycles_text, fuel_rows, never_as_none


@boundary
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s",
                                          help="shipped scenario name or TOML file")] = "paper-case1",
    cycles: Annotated[int | None, typer.Option(min=1, max=MAX_CYCLES,
                                               help="engine cycles (default: the scenario's)")] = None,
    gains: Annotated[str | None, typer.Option(help="'L,K' learning and compensation gains, or 'auto'")] = None,
    lead: Annotated[int | None, typer.Option(min=1, help="error lead in cycles (default: the scenario's)")] = None,
    o2_noise: Annotated[float | None, typer.Option(min=0, max=0.05,
                                                   help="lambda-sensor noise sigma (O2 mass fraction)")] = None,
    diagnostic: Annotated[bool | None, typer.Option("--diagnostic/--no-diagnostic",
                                                      help="implausible-correction diagnostic on/off")] = None,
    overrun: Annotated[bool | None, typer.Option("--overrun-adaptation/--no-overrun-adaptation",
                                                   help="O2 sensor offset learning in fuel cut-off on/off")] = None,
    ensemble: Annotated[int | None, typer.Option(min=0, max=10_000, help="noise seeds averaged for the ensemble "
                                                    "figures (0 = off; default 100 with noise, off without)")] = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
    csv_out: Annotated[Path | None, typer.Option("--csv", help="write the per-cycle record (.csv, or .mf4)")] = None,
    plot: Annotated[Path | None, typer.Option(help="write the paper's figures (PNG, or by suffix: .svg, .pdf)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no table")] = False,
) -> None:
    """Run the calibrator against the simulated engine and print the paper's figures."""
    scn = apply_overrides(load_scenario_arg(scenario), gains, lead, o2_noise, diagnostic, overrun)
    g = parse_gains(gains)
    g = None if g == "auto" else g
    check_plot_path(plot)
    with StagedOutputs(csv_out, plot, json_file) as out:
        result, summary = summarise(scn, cycles, g, ensemble)
        summary = never_as_none(summary)
        trace = result.trace
        if csv_out:
            from railcal.diag.records import trace_rows, write_record  # python-can (and asammdf): only for --csv

            out.write(csv_out, lambda p: write_record(p, "simulate", trace_rows(trace)))
        if plot:
            from railcal.sim.plot import plot_trace

            out.write(plot, lambda p: plot_trace(trace, p, title=f"railcal simulate: {scn.name}",
                                                 activation=scn.activation_cycle))
        out.write_text(json_file, json_text(summary))
    if json_flag:
        print_json(summary)
    elif not quiet:
        console.print(summary_table(f"{scn.name}: {summary['cycles']} cycles", rows(summary)))


def rows(summary: dict) -> list[tuple[str, str]]:
    """The table of ``railcal simulate``."""
    out = fuel_rows(summary) + [
        ("gains L, K (lead)", f"{summary['gains'][0]:g}, {summary['gains'][1]:g} ({summary['lead']})"),
        ("criterion (54) max rho", f"{summary['criterion_max_rho']:.4f} "
                                   f"({'holds' if summary['criterion_holds'] else 'VIOLATED'})"),
    ]
    if "noise_free" in summary:
        nf = summary["noise_free"]
        out.append(("noise-free twin: cycles to 1 % / 0.5 %",
                    f"{cycles_text(nf['cycles_to_1pct'])} / {cycles_text(nf['cycles_to_0_5pct'])}"))
        out.append(("fuel RMS after (with noise)", f"{summary['fuel_rms_mg_after']:.3f} mg"))
    if "ensemble" in summary:
        en = summary["ensemble"]
        out.append((f"ensemble of {en['runs']} noise seeds: cycles to 1 % / 0.5 %",
                    f"{cycles_text(en['cycles_to_1pct'])} / {cycles_text(en['cycles_to_0_5pct'])}"))
        out.append(("ensemble fuel RMS after, mean / max", f"{en['fuel_rms_mg_after_mean']:.3f} / "
                                                           f"{en['fuel_rms_mg_after_max']:.3f} mg"))
    if "sensor_offsets" in summary:
        o = summary["sensor_offsets"]
        out.append(("O2 offsets learned in overrun", ", ".join(f"{k} {v:+.4f}" for k, v in o.items()) or "none"))
    if summary.get("diagnostic_cycle") is not None:
        text = f"cycle {summary['diagnostic_cycle']}: {summary['diagnostic_reason']}"
        if summary.get("diagnostic_cleared_cycle") is not None:
            text += f"; cleared at cycle {summary['diagnostic_cleared_cycle']} (O2 offsets re-learned in overrun)"
        out.append(("DIAGNOSTIC (learning frozen)", text))
    if len(summary.get("theta_by_cell", {})) > 1:
        out.append(("theta per cell", ", ".join(f"{c}: {v:.4f}" for c, v in summary["theta_by_cell"].items())))
    return out
