"""``railcal record --config CFG --csv CYCLES.csv --log FRAMES.blf``: record a live bench run."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import EXIT_FAIL, err_console, guarded, write_json
from railcal.config import load_config
from railcal.diag import bus_section, open_bus, sigterm_sets
from railcal.diag.record import record


@guarded
def command(
    config: Annotated[Path, typer.Option("--config", "-c", help="daemon configuration (TOML)")],
    csv_out: Annotated[Path, typer.Option("--csv", help="one row per engine cycle: inputs (SI) + daemon's report")],
    log_out: Annotated[Path, typer.Option("--log", help="every raw frame; format by suffix: .blf .asc .log .csv .trc")],
    interface: Annotated[Optional[str], typer.Option(help="override bus.interface")] = None,
    channel: Annotated[Optional[str], typer.Option(help="override bus.channel")] = None,
    duration: Annotated[Optional[float], typer.Option(min=0.01, help="stop after this many seconds")] = None,
    cycles: Annotated[Optional[int], typer.Option(min=1, help="stop after this many engine cycles")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the counters as JSON ('-' = stdout)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress display")] = False,
) -> None:
    """Record a live bench run: every raw frame, and one CSV row per engine cycle.

    Runs until --duration, --cycles or Ctrl-C/SIGTERM.

    Exit 1 if not a single frame was received.
    """
    cfg = load_config(config)
    bus_cfg = bus_section(cfg, interface, channel)
    stop = threading.Event()
    bus = open_bus(bus_cfg)
    show = not quiet and err_console.is_terminal
    with sigterm_sets(stop):
        stats = _record(bus, cfg, config, log_out, csv_out, duration, cycles, stop, show)
    if not quiet and str(json_out) != "-":
        err_console.print(f"recorded {stats.frames} frames ({stats.theta_frames} RC_Theta, {stats.status_frames} "
                          f"RC_Status) and {stats.rows} engine cycles in {stats.duration_s:g} s "
                          f"on {bus_cfg.interface}:{bus_cfg.channel} -> {log_out}, {csv_out}", highlight=False,
                          soft_wrap=True)
    write_json({"log": str(log_out), "csv": str(csv_out), **stats.as_dict()}, json_out)
    if stats.frames == 0:
        typer.echo(f"no frame received on {bus_cfg.interface}:{bus_cfg.channel}", err=True)
        raise typer.Exit(EXIT_FAIL)


def _record(bus, cfg, config, log_out, csv_out, duration, cycles, stop, show):
    """record() with a rich progress display on stderr when interactive; closes the bus."""
    try:
        if show:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            with Progress(TextColumn("[bold]recording[/] {task.fields[info]}"), BarColumn(), MofNCompleteColumn(),
                          TimeElapsedColumn(), console=err_console, transient=True) as prog:
                total = cycles if cycles else (duration if duration else None)
                task = prog.add_task("rec", total=total, info="")

                def progress(st):
                    done = st.rows if cycles else (st.duration_s if duration else None)
                    prog.update(task, completed=done, info=f"{st.frames} frames, {st.rows} cycles, "
                                                           f"{st.theta_frames} theta / {st.status_frames} status")

                stats = record(bus, cfg, log_out, csv_out, duration, cycles, config.parent, stop, progress)
        else:
            stats = record(bus, cfg, log_out, csv_out, duration, cycles, config.parent, stop)
    finally:
        bus.shutdown()
    return stats
