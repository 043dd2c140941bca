"""``railcal record --config CFG --csv CYCLES.csv --log FRAMES.blf``: record a live bench run (``.mf4`` for either)."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Annotated

import typer

from railcal.cli.common import (
    EXIT_FAIL,
    JsonFile,
    JsonFlag,
    boundary,
    err_console,
    fail,
    json_text,
    load_daemon_config,
    print_json,
)
from railcal.diag import bus_section, open_bus, sigterm_sets
from railcal.diag.mf4 import is_mf4, require_mdf
from railcal.diag.record import record
from railcal.fileio import StagedOutputs, temp_suffix


def check_log_suffix(path: Path) -> None:
    """Refuse a frame-log suffix ``can.Logger`` cannot write (or ``.mf4`` without asammdf), before the bus is opened."""
    from can.io.logger import MESSAGE_WRITERS

    if is_mf4(path):
        require_mdf(f"--log {path}")
        return
    suffix = temp_suffix(path.name).lower()
    inner = suffix[:-3] if suffix.endswith(".gz") else suffix
    if inner not in MESSAGE_WRITERS or (suffix.endswith(".gz") and inner in (".blf", ".db")):
        fail(f"--log {path}: unknown log format '{suffix or '(no suffix)'}' "
             f"(use {', '.join(sorted(s for s in MESSAGE_WRITERS if s != '.db'))}, or a text format + .gz)")


@boundary
def command(
    config: Annotated[Path, typer.Option("--config", "-c", help="daemon configuration (TOML)")],
    csv_out: Annotated[Path, typer.Option("--csv", help="cycle record, one row per engine cycle: inputs, O2 model, "
                                                         "daemon's report (.csv, or .mf4)")],
    log_out: Annotated[Path, typer.Option("--log", help="every raw frame; format by suffix: "
                                                         ".blf .asc .log .csv .trc .mf4")],
    interface: Annotated[str | None, typer.Option(help="override bus.interface")] = None,
    channel: Annotated[str | None, typer.Option(help="override bus.channel")] = None,
    duration: Annotated[float | None, typer.Option(min=0.01, help="stop after this many seconds")] = None,
    cycles: Annotated[int | None, typer.Option(min=1, help="stop after this many engine cycles")] = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress display")] = False,
) -> None:
    """Record a live bench run: every raw frame, and one cycle-record row per engine cycle.

    Runs until --duration, --cycles or Ctrl-C/SIGTERM; the files appear (complete) when it ends.

    Exit 1 if not a single frame was received.
    """
    cfg = load_daemon_config(config)
    check_log_suffix(log_out)
    if is_mf4(csv_out):
        require_mdf(f"--csv {csv_out}")
    bus_cfg = bus_section(cfg, interface, channel)
    with StagedOutputs(log_out, csv_out, json_file) as out:
        stop = threading.Event()
        bus = open_bus(bus_cfg)
        show = not quiet and not json_flag and err_console.is_terminal
        with sigterm_sets(stop):
            stats = _record(bus, cfg, config, out, log_out, csv_out, duration, cycles, stop, show)
        summary = {"log": str(log_out), "csv": str(csv_out), **stats.as_dict()}
        out.write_text(json_file, json_text(summary))
    if json_flag:
        print_json(summary)
    elif not quiet:
        err_console.print(f"recorded {stats.frames} frames ({stats.theta_frames} RC_Theta, {stats.status_frames} "
                          f"RC_Status) and {stats.rows} engine cycles in {stats.duration_s:g} s "
                          f"on {bus_cfg.interface}:{bus_cfg.channel} -> {log_out}, {csv_out}", highlight=False,
                          soft_wrap=True, markup=False)
    if stats.frames == 0:
        typer.echo(f"no frame received on {bus_cfg.interface}:{bus_cfg.channel}", err=True)
        raise typer.Exit(EXIT_FAIL)


def _record(bus, cfg, config, out: StagedOutputs, log_out, csv_out, duration, cycles, stop, show):
    """record() into the staged files, with a rich progress display on stderr when interactive; closes the bus.

    An I/O error that names no file (a full disk) is attributed to both outputs.
    """
    log_tmp, csv_tmp = out.path(log_out), out.path(csv_out)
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

                return record(bus, cfg, log_tmp, csv_tmp, duration, cycles, config.parent, stop, progress)
        return record(bus, cfg, log_tmp, csv_tmp, duration, cycles, config.parent, stop)
    except OSError as exc:
        if exc.filename is None or str(exc.filename) in (str(log_tmp), str(csv_tmp)):
            name = (log_out if str(exc.filename) == str(log_tmp)
                    else csv_out if exc.filename else f"{log_out}, {csv_out}")
            raise OSError(exc.errno, exc.strerror or str(exc), str(name)) from None
        raise
    finally:
        bus.shutdown()
