"""``railcal demo``: ECU simulator + daemon on an in-process virtual bus (no hardware, no root)."""

from __future__ import annotations

import tempfile
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from railcal import logs
from railcal.cli.common import (
    EXIT_FAIL,
    MAX_CYCLES,
    Fallback,
    JsonFile,
    JsonFlag,
    LateShare,
    boundary,
    check_plot_path,
    console,
    err_console,
    fail,
    json_text,
    load_scenario_arg,
    parse_cycle_window,
    print_json,
    summary_table,
)
from railcal.fileio import StagedOutputs
from railcal.sim.report import fuel_rows, never_as_none


class Route(StrEnum):
    """Where the daemon's theta goes: the bench frame, an ECU's own DBC message, an XCP characteristic."""

    bench = "bench"
    ecu_message = "ecu-message"
    xcp = "xcp"


AVAILABLE_ROUTES = (Route.bench, Route.ecu_message, Route.xcp)
"""The output routes this version can run."""


@boundary
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s",
                                          help="shipped scenario name or TOML file")] = "paper-case1",
    cycles: Annotated[int | None, typer.Option(min=50, max=MAX_CYCLES,
                                               help="engine cycles (default: the scenario's)")] = None,
    speed: Annotated[float, typer.Option(min=0.1, max=50, help="engine time / wall time")] = 10.0,
    route: Annotated[Route, typer.Option(help="output route of theta: the bench frame RC_Theta, an ECU's own "
                                              "message, an XCP characteristic")] = Route.bench,
    late_share: LateShare = 0.0,
    fallback: Fallback = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
    state_dir: Annotated[Path | None, typer.Option(help="daemon state directory (default: a temporary one)")] = None,
    plot: Annotated[Path | None, typer.Option(help="write the paper's figures (PNG, or by suffix: .svg, .pdf)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q")] = False,
) -> None:
    """Run paper case 1 (or another scenario) through real CAN frames on a virtual bus.

    Exit 1 if the ECU simulator accepted no theta frame.
    """
    if route not in AVAILABLE_ROUTES:
        fail(f"--route: route '{route.value}' is not available in this version")
    window = parse_cycle_window("--fallback", fallback)
    from railcal.sim.demo import run_demo  # python-can and the daemon: only this command needs them

    logs.setup("warning")
    scn = load_scenario_arg(scenario)
    cycles = cycles or scn.cycles
    check_plot_path(plot)
    with StagedOutputs(plot, json_file) as out, tempfile.TemporaryDirectory(prefix="railcal-demo-") as tmp:
        show = not quiet and not json_flag
        with Progress(TextColumn("[bold]engine cycles"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=err_console, disable=not show, transient=True) as prog:
            task = prog.add_task("cycles", total=cycles)
            summary = run_demo(scn, cycles, speed, state_dir or Path(tmp),
                               progress=lambda k: prog.update(task, completed=k + 1), route=route.value,
                               late_share=late_share, fallback=window)
        tr = summary.pop("_trace")
        summary = never_as_none(summary)
        if plot:
            import numpy as np

            from railcal.sim.plot import plot_arrays

            out.write(plot, lambda p: plot_arrays(
                np.arange(len(tr["actual_mg"])), tr["desired_mg"], tr["actual_mg"], tr["theta"], tr["fe_predicted"],
                tr["fe_measured"], p, f"railcal demo: {scn.name} over a virtual CAN bus", summary["activation_cycle"]))
        out.write_text(json_file, json_text(summary))
    if json_flag:
        print_json(summary)
    elif not quiet:
        rows = fuel_rows(summary) + [
            ("frames received / sent", f"{summary['frames_rx']} / {summary['frames_tx']}"),
            ("frames rejected", str(summary["frames_rejected"])),
            ("ECU theta frames accepted / rejected", f"{summary['ecu_theta_rx']} / {summary['ecu_theta_rejected']}"),
            ("route", f"{summary['route']} ({summary['theta_target']})"),
            *([("XCP writes / read-back mismatches / errors",
                f"{summary['xcp_writes']} / {summary['xcp_readback_mismatches']} / {summary['xcp_errors']}")]
              if "xcp_writes" in summary else []),
            ("answers on time (last 100 cycles)", "not measured" if summary["on_time_share"] is None
             else f"{summary['on_time_share'] * 100:.0f} %"),
        ]
        console.print(summary_table(f"demo {scn.name}: {summary['cycles']} cycles at {speed:g}x", rows))
    if summary["ecu_theta_rx"] == 0:
        raise typer.Exit(EXIT_FAIL)
