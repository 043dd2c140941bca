"""``railcal simulate``: the closed loop offline (no bus) on a scenario."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import console, guarded, parse_gains, summary_table, write_json
from railcal.scenario import load_scenario
from railcal.scenario import Scenario
from railcal.sim.offline import summarise


def fuel_rows(s: dict) -> list[tuple[str, str]]:
    """Table rows of the fuel summary shared by simulate, demo and replay."""
    def cyc(v):
        return "never" if v is None or v < 0 else str(v)

    return [
        ("desired fuel", f"{s['desired_fuel_mg']:.3f} mg"),
        ("fuel before (cycles 20..activation)", f"{s['fuel_mg_before']:.3f} mg"),
        ("fuel after (last 300 cycles)", f"{s['fuel_mg_after']:.3f} mg"),
        ("steady-state error", f"{s['fuel_error_pct_after']:+.3f} %"),
        ("cycles to 1 % / 0.5 %", f"{cyc(s['cycles_to_1pct'])} / {cyc(s['cycles_to_0_5pct'])}"),
        ("theta final", f"{s['theta_final']:.5f}"),
    ]


def apply_overrides(scn: Scenario, gains: str | None, lead: int | None, o2_noise: float | None,
                    diagnostic: bool | None = None, overrun: bool | None = None) -> Scenario:
    """Scenario with the command line's --gains auto / --lead / --o2-noise / --diagnostic applied."""
    cal = scn.calibrator
    upd: dict = {}
    if diagnostic is not None:
        upd["diagnostic"] = diagnostic
    if overrun is not None:
        upd["overrun_adaptation"] = overrun
    if gains is not None and gains.strip() == "auto":
        upd["gains"] = "auto"
    if lead is not None:
        upd["lead"] = lead
    if o2_noise is not None:
        upd["o2_noise_sigma"] = o2_noise
        scn = scn.model_copy(update={"lambda_sensor": scn.lambda_sensor.model_copy(update={"noise_sigma": o2_noise})})
    if upd:
        scn = scn.model_copy(update={"calibrator": cal.model_copy(update=upd)})
    return scn


@guarded
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s", help="shipped scenario name or TOML file")] = "paper-case1",
    cycles: Annotated[Optional[int], typer.Option(min=1, help="engine cycles (default: the scenario's)")] = None,
    gains: Annotated[Optional[str], typer.Option(help="'L,K' learning and compensation gains, or 'auto'")] = None,
    lead: Annotated[Optional[int], typer.Option(min=1, help="error lead in cycles (default: the scenario's)")] = None,
    o2_noise: Annotated[Optional[float], typer.Option(min=0, help="lambda-sensor noise sigma (O2 mass fraction)")] = None,
    diagnostic: Annotated[Optional[bool], typer.Option("--diagnostic/--no-diagnostic",
                                                      help="implausible-correction diagnostic on/off")] = None,
    overrun: Annotated[Optional[bool], typer.Option("--overrun-adaptation/--no-overrun-adaptation",
                                                   help="O2 sensor offset learning in fuel cut-off on/off")] = None,
    ensemble: Annotated[Optional[int], typer.Option(min=0, help="noise seeds averaged for the ensemble figures "
                                                              "(0 = off; default 100 with noise, off without)")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the summary as JSON ('-' = stdout)")] = None,
    csv_out: Annotated[Optional[Path], typer.Option("--csv", help="write one row per engine cycle")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="write the paper's figures as PNG")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no table")] = False,
) -> None:
    """Run the calibrator against the simulated engine and print the paper's figures."""
    scn = apply_overrides(load_scenario(scenario), gains, lead, o2_noise, diagnostic, overrun)
    g = parse_gains(gains)
    g = None if g == "auto" else g
    result, summary = summarise(scn, cycles, g, ensemble)
    trace = result.trace
    if csv_out:
        trace.write_csv(csv_out)
    if plot:
        from railcal.sim.plot import plot_trace

        plot_trace(trace, plot, title=f"railcal simulate: {scn.name}", activation=scn.calibrator.activation_cycle)
    def cyc(v):
        return "never" if v is None or v < 0 else str(v)

    if not quiet and str(json_out) != "-":
        rows = fuel_rows(summary) + [
            ("gains L, K (lead)", f"{summary['gains'][0]:g}, {summary['gains'][1]:g} ({summary['lead']})"),
            ("criterion (54) max rho", f"{summary['criterion_max_rho']:.4f} "
                                       f"({'holds' if summary['criterion_holds'] else 'VIOLATED'})"),
        ]
        if "noise_free" in summary:
            nf = summary["noise_free"]
            rows.append(("noise-free twin: cycles to 1 % / 0.5 %", f"{nf['cycles_to_1pct']} / {nf['cycles_to_0_5pct']}"))
            rows.append(("fuel RMS after (with noise)", f"{summary['fuel_rms_mg_after']:.3f} mg"))
        if "ensemble" in summary:
            en = summary["ensemble"]
            rows.append((f"ensemble of {en['runs']} noise seeds: cycles to 1 % / 0.5 %",
                         f"{cyc(en['cycles_to_1pct'])} / {cyc(en['cycles_to_0_5pct'])}"))
            rows.append(("ensemble fuel RMS after, mean / max", f"{en['fuel_rms_mg_after_mean']:.3f} / "
                                                                f"{en['fuel_rms_mg_after_max']:.3f} mg"))
        if "sensor_offsets" in summary:
            o = summary["sensor_offsets"]
            rows.append(("O2 offsets learned in overrun", ", ".join(f"{k} {v:+.4f}" for k, v in o.items()) or "none"))
        if summary.get("diagnostic_cycle", -1) >= 0:
            rows.append(("DIAGNOSTIC (learning frozen)", f"cycle {summary['diagnostic_cycle']}: {summary['diagnostic_reason']}"))
        if len(summary.get("theta_by_cell", {})) > 1:
            rows.append(("theta per cell", ", ".join(f"{c}: {v:.4f}" for c, v in summary["theta_by_cell"].items())))
        console.print(summary_table(f"{scn.name}: {summary['cycles']} cycles", rows))
    write_json(summary, json_out)
