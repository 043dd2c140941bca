"""``railcal replay LOG --config CFG``: the calibrator offline over a recorded raw-frame log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import (EXIT_FAIL, JsonFile, JsonFlag, boundary, check_plot_path, console, json_text,
                                load_daemon_config, print_json, summary_table, warn)
from railcal.diag.replay import replay_log, trace_arrays, write_csv
from railcal.fileio import StagedOutputs
from railcal.sim.report import fuel_rows, never_as_none

@boundary
def command(
    log: Annotated[Path, typer.Argument(help="raw-frame log: .blf, .asc, candump -l .log (any can.LogReader format)")],
    config: Annotated[Path, typer.Option("--config", "-c", help="the daemon configuration the log was recorded with")],
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
    csv_out: Annotated[Optional[Path], typer.Option("--csv", help="write one row per engine cycle")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="write the paper's figures (PNG, or by suffix: .svg, .pdf)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no table")] = False,
) -> None:
    """Run the calibrator offline over a recorded raw-frame log.

    codec -> cycle assembler -> learner over the log's frames, with the frame timestamps; nothing is sent.

    The delivered fuel is not on the bus: it is ESTIMATED from the O2 error,
    m_est = m_des - e (m_ic + m_f)/lambda_s (SPEC 7), and the summary says so (fuel_is_estimate).
    Inputs read over XCP come from the log's XCP frames (the daemon records them): the DAQ setup and
    packets are decoded with the A2L; a log without them says so (``xcp_problem``).
    Exit 2 if the log cannot be read; 1 if it holds no engine cycle for this configuration, or if
    it breaks off early (what it holds is replayed, a warning says why, the JSON has
    ``truncated: true``).
    """
    cfg = load_daemon_config(config)
    check_plot_path(plot)
    with StagedOutputs(csv_out, plot, json_file) as out:
        rp = replay_log(log, cfg, config.parent)
        summary = never_as_none(rp.summary(log))
        summary["truncated"] = rp.truncated is not None
        if not summary["learning_cycles"]:
            summary["activation_cycle"] = None  # never
        out.write(csv_out, lambda p: write_csv(rp.rows, p, rp.t0))  # the one cycle-record writer (railcal.diag.records)
        if plot and rp.rows:
            from railcal.sim.plot import plot_arrays

            tr = trace_arrays(rp.rows)
            out.write(plot, lambda p: plot_arrays(
                tr["cycle"], tr["desired_mg"], tr["estimated_mg"], tr["theta"], tr["fe_predicted"], tr["fe_measured"], p,
                f"railcal replay: {log.name} (fuel estimated from the O2 error)", summary["activation_cycle"],
                actual_label="estimated"))
        out.write_text(json_file, json_text(summary))
    if json_flag:
        print_json(summary)
    elif not quiet and summary["cycles"]:
        console.print(summary_table(f"replay {log.name}: {summary['cycles']} cycles", _rows(summary)))
    if summary.get("xcp_problem"):
        warn(f"{log}: {summary['xcp_problem']}")
    if rp.truncated:
        warn(f"{log}: the log ends early ({rp.truncated}); replayed the {summary['frames']} frames before that")
    if not summary["cycles"]:
        typer.echo(f"no engine cycle in {log} with this configuration "
                   f"({summary['frames']} frames, {summary['frames_unknown']} with unknown IDs)", err=True)
    if rp.truncated or not summary["cycles"]:
        raise typer.Exit(EXIT_FAIL)


def _rows(summary: dict) -> list[tuple[str, str]]:
    rows = [("fuel", "ESTIMATED from the O2 error")] + fuel_rows(summary) + [
        ("frames / cycles / learning cycles", f"{summary['frames']} / {summary['cycles']} / {summary['learning_cycles']}"),
        ("first learning cycle", "never" if summary["activation_cycle"] is None else str(summary["activation_cycle"])),
        ("frames rejected", f"{summary['frames_rejected']}" + (
            " (" + ", ".join(f"{k} {v}" for k, v in summary["rejected_by_reason"].items()) + ")"
            if summary["rejected_by_reason"] else "")),
        ("theta per cell", ", ".join(f"{c}: {v:.4f}" for c, v in summary["theta_by_cell"].items()) or "none"),
    ]
    if "criterion_max_rho" in summary:
        rows.append(("criterion (54) max rho", f"{summary['criterion_max_rho']:.4f} "
                                               f"({'holds' if summary['criterion_holds'] else 'VIOLATED'})"))
    if summary["live_theta_max_diff"] is not None:
        rows.append(("daemon's theta in the log (max |diff|)",
                     f"{summary['live_theta_final']:.4f} ({summary['live_theta_max_diff']:.1e})"))
    if summary["truncated"]:
        rows.append(("LOG TRUNCATED", summary.get("log_truncated", "yes")))
    return rows
