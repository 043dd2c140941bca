"""``railcal monitor --config CFG``: live view of the bus as railcal sees it."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Annotated

import typer

from railcal.cli.common import EXIT_FAIL, JsonFile, boundary, console, fail, load_daemon_config, print_json, save_json
from railcal.diag import bus_section, open_bus, sigterm_sets
from railcal.diag.monitor import MonitorState, monitor, render


@boundary
def command(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="daemon configuration (TOML)")] = None,
    instance: Annotated[str | None, typer.Option(help="railcal@INSTANCE: reads /etc/railcal/INSTANCE.toml")] = None,
    interface: Annotated[str | None, typer.Option(help="override bus.interface")] = None,
    channel: Annotated[str | None, typer.Option(help="override bus.channel")] = None,
    duration: Annotated[float | None, typer.Option(min=0.01,
                                                   help="stop after this many seconds (default: Ctrl-C)")] = None,
    json_flag: Annotated[bool, typer.Option("--json",
                                            help="no live view: print the final snapshot as JSON on stdout")] = False,
    json_file: JsonFile = None,
    refresh: Annotated[float, typer.Option(min=0.05, help="refresh period of the live view, s")] = 0.25,
    trend: Annotated[int, typer.Option(min=0, max=10000, help="trend lines over the last N engine cycles "
                                                              "(0: none); --json lists them")] = 40,
) -> None:
    """Live view of the bus as railcal sees it.

    Inputs (DBC unit and SI, age, rate), measured vs predicted exhaust O2, theta, learning state, why
    learning is frozen, rejected frames by reason, and trend lines of theta, the O2 error, the fuel
    error it implies and the measured O2 and lambda over the last --trend engine cycles. Exit 1 if no
    frame was received at all.
    """
    if instance:
        from railcal.systemd.install import instance_config

        config = instance_config(instance)
    if config is None:
        fail("give --config FILE or --instance NAME (railcal@NAME)")
    cfg = load_daemon_config(config)
    bus_cfg = bus_section(cfg, interface, channel)
    state = MonitorState(cfg, config.parent, trend_cycles=trend)
    stop = threading.Event()
    title = f"railcal monitor {bus_cfg.interface}:{bus_cfg.channel}"
    bus = open_bus(bus_cfg)
    with sigterm_sets(stop):
        snap = _run(bus, state, duration, json_flag, refresh, title, stop)
    save_json(json_file, snap)
    if json_flag:
        print_json(snap)
    if snap["frames"] == 0:
        typer.echo(f"no frame received on {bus_cfg.interface}:{bus_cfg.channel}", err=True)
        raise typer.Exit(EXIT_FAIL)


def _run(bus, state, duration, json_flag, refresh, title, stop) -> dict:
    """The monitor loop, with a rich live view unless --json; closes the bus."""
    try:
        if json_flag:
            snap = monitor(bus, state, duration, stop=stop)
        else:
            from rich.live import Live

            with Live(render(state.snapshot(), title), console=console, refresh_per_second=max(1.0, 1.0 / refresh),
                      transient=False) as live:
                snap = monitor(bus, state, duration, on_refresh=lambda s: live.update(render(s, title)),
                               refresh_s=refresh, stop=stop)
                live.update(render(snap, title))
    finally:
        bus.shutdown()
    return snap
