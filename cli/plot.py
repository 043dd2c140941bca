"""``railcal plot RECORD -o FILE.png``: the paper's figures from a per-cycle record (CSV or MF4).

``--follow`` redraws the image while the record grows (a running daemon's ``cycles_csv``, ``railcal
record --csv``) until Ctrl-C, SIGTERM or ``--idle`` seconds without growth."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from railcal.cli.common import (
    JsonFile,
    JsonFlag,
    boundary,
    check_plot_path,
    err_console,
    json_text,
    print_json,
    reading,
    save_json,
)
from railcal.diag.replay import load_run_csv
from railcal.fileio import StagedOutputs
from railcal.sim.plot import follow as follow_record
from railcal.sim.plot import image_format, plot_arrays


def read_run_csv(path: Path) -> tuple[dict[str, np.ndarray], str | None]:
    """:func:`railcal.diag.replay.load_run_csv`, every reading failure a :class:`ConfigError` naming ``path``.

    :raises ConfigError: unreadable file, not a cycle record, no rows, a cell that is not a number.
    """
    with reading(path):
        return load_run_csv(path)


@boundary
def command(
    run_csv: Annotated[Path, typer.Argument(help="per-cycle record (.csv or .mf4) of simulate, replay, record, "
                                                 "ecu-sim or the daemon's [record] cycles_csv")],
    output: Annotated[Path, typer.Option("--output", "-o", help="image to write: PNG, or by suffix .svg, .pdf, ... "
                                                                "(no suffix: PNG under exactly that name)")],
    title: Annotated[str | None, typer.Option(help="figure title (default: the CSV's name)")] = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
    follow: Annotated[bool, typer.Option("--follow", "-f", help="redraw while the record grows, until Ctrl-C "
                                                                "or --idle seconds without growth")] = False,
    interval: Annotated[float, typer.Option(min=0.05, help="--follow: look at the record this often, s")] = 2.0,
    idle: Annotated[float, typer.Option(min=0.0, help="--follow: stop after the record has not grown for this "
                                                      "long, s (0: only Ctrl-C)")] = 300.0,
) -> None:
    """The paper's figures from a per-cycle record (CSV or MF4) of any railcal producer.

    Fuel (actual, estimated for a replay, only the desired one for a bus recording) vs desired,
    theta, predicted vs measured exhaust O2; the first learning cycle is marked. The image goes
    to exactly the --output path, atomically. With --follow the image is rewritten each time the
    record has grown (a CSV from its complete rows), so an image viewer that reloads shows it live.
    """
    check_plot_path(output, "--output")
    fmt = image_format(output)
    if follow:
        _follow(run_csv, output, fmt, title, interval, idle, json_flag, json_file)
        return
    info = _draw(run_csv, output, fmt, title, json_file)
    if json_flag:
        print_json(info)
        return
    err_console.print(_line(info), highlight=False, soft_wrap=True, markup=False)


def _line(info: dict) -> str:
    act = "never" if info["activation"] is None else f"cycle {info['activation']}"
    fuel = f"{info['fuel']} fuel" if info["fuel"] else "no delivered fuel in the record"
    return f"wrote {info['image']} ({info['format'].upper()}): {info['rows']} cycles, {fuel}, learning from {act}"


def _follow(run_csv: Path, output: Path, fmt: str, title: str | None, interval: float, idle: float,
            json_flag: bool, json_file: Path | None) -> None:
    """``--follow``: redraw until Ctrl-C, SIGTERM or ``idle`` seconds without growth."""
    from railcal.diag import sigterm_sets

    stop = threading.Event()
    if not json_flag:
        err_console.print(f"following {run_csv}: redrawing {output} every {interval:g} s while it grows "
                          f"({'Ctrl-C to stop' if not idle else f'stops after {idle:g} s without growth or Ctrl-C'})",
                          highlight=False, soft_wrap=True, markup=False)

    def redraw(p: Path) -> dict:
        info = _draw(p, output, fmt, title, None)
        info["csv"] = str(run_csv)
        return info

    def shown(info: dict) -> None:
        if not json_flag:
            err_console.print(_line(info), highlight=False, soft_wrap=True, markup=False)

    with sigterm_sets(stop):
        try:
            res = follow_record(run_csv, redraw, interval_s=interval, idle_s=idle, stop=stop, on_redraw=shown)
        except KeyboardInterrupt:
            stop.set()
            res = None
    info = {"csv": str(run_csv), "image": str(output), "format": fmt, "follow": True,
            "redraws": res.redraws if res else None, "ended": res.reason if res else "interrupted",
            **({k: res.last[k] for k in ("rows", "fuel", "activation")} if res and res.last else {})}
    save_json(json_file, info)
    if json_flag:
        print_json(info)
    elif res is not None:
        err_console.print(f"stopped ({'record idle' if res.reason == 'idle' else 'interrupted'}): "
                          f"{res.redraws} redraws", highlight=False, soft_wrap=True, markup=False)


def _draw(run_csv: Path, output: Path, fmt: str, title: str | None, json_file: Path | None) -> dict:
    """Read the record and write the image (and ``json_file``); the summary."""
    a, label = read_run_csv(run_csv)
    learning = np.nonzero(a["learning"] > 0.5)[0]
    activation = int(a["cycle"][learning[0]]) if learning.size else None
    if title is None:
        title = run_csv.name + (" (fuel estimated from the O2 error)" if label == "estimated" else "")
    info = {"csv": str(run_csv), "image": str(output), "format": fmt, "rows": int(len(a["cycle"])), "fuel": label,
            "activation": activation}
    with StagedOutputs(output, json_file) as out:
        out.write(output, lambda p: plot_arrays(a["cycle"], a["desired_mg"], a["fuel_mg"], a["theta"],
                                                a["fe_predicted"], a["fe_measured"], p, title, activation,
                                                actual_label=label, fe_true=a["fe_true"]))
        out.write_text(json_file, json_text(info))
    return info
