"""``railcal status --config CFG``: the running daemon's state, from the bus and its state directory."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from railcal.cli.common import (fail, EXIT_FAIL, EXIT_OK, EXIT_USAGE, JsonFile, JsonFlag, boundary, console,
                                load_daemon_config, print_json, save_json, summary_table)
from railcal.codec.dbcload import DbcSet
from railcal.daemon.state import StateIdentity
from railcal.diag import DaemonFrames, bus_section, open_bus
from railcal.diag.monitor import listen_daemon, read_state_dir, status_report
from railcal.errors import BusError


@boundary
def command(
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="daemon configuration (TOML)")] = None,
    instance: Annotated[Optional[str], typer.Option(help="railcal@INSTANCE: reads /etc/railcal/INSTANCE.toml")] = None,
    interface: Annotated[Optional[str], typer.Option(help="override bus.interface")] = None,
    channel: Annotated[Optional[str], typer.Option(help="override bus.channel")] = None,
    state_dir: Annotated[Optional[Path], typer.Option(help="override state.directory")] = None,
    timeout: Annotated[float, typer.Option(min=0.05, help="listen this long for RC_Status and RC_Theta, s")] = 2.0,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """The running daemon's state, from its frames on the bus and its state directory.

    Learning state, freeze reasons, faults, theta (RC_Status/RC_Theta) and the learned theta per cell
    in the state directory (read only). On the XCP route theta is the read-back among the XCP frames,
    and the XCP link (connected, reconnecting, no_response, silent; errors by name) is judged over
    the whole --timeout window. Exit 0 if a status frame was seen, 1 if the daemon is silent,
    2 if the bus cannot be opened (the state directory is printed in every case).
    """
    if instance:
        from railcal.systemd.install import instance_config

        config = instance_config(instance)
    if config is None:
        fail("give --config FILE or --instance NAME (railcal@NAME)")
    cfg = load_daemon_config(config)
    bus_cfg = bus_section(cfg, interface, channel)
    frames = DaemonFrames.from_config(cfg, DbcSet.load(cfg.dbc_paths(config.parent)), base_dir=config.parent)
    identity = StateIdentity.from_config(cfg, getattr(frames.route, "frame_id", None))
    link = _link_monitor(frames) if cfg.output.route == "xcp" else None
    bus_error = None
    listened = 0.0
    try:
        bus = open_bus(bus_cfg)
    except BusError as exc:
        bus_error = str(exc)
    else:
        try:
            listened = listen_daemon(bus, frames, timeout) if link is None else _listen_xcp(bus, frames, link, timeout)
        finally:
            bus.shutdown()
    sdir = state_dir or cfg.state.directory
    if not sdir.is_absolute():
        sdir = config.parent / sdir
    report = status_report(frames, listened, read_state_dir(sdir, identity))
    report["bus"]["interface"], report["bus"]["channel"] = bus_cfg.interface, bus_cfg.channel
    if link is not None:
        st = frames.status
        report["xcp"] = link.report(st.freeze_reason if st else None, st.fault_bits if st else None)
    if bus_error:
        report["bus"]["error"] = bus_error
    save_json(json_file, report)
    if json_flag:
        print_json(report)
    else:
        b, s = report["bus"], report["state"]
        where = f"{bus_cfg.interface}:{bus_cfg.channel}"
        if b["status_seen"]:
            rows = [("learn state", b["learn_state"]), ("frozen because", ", ".join(b["freeze"]) or "not frozen"),
                    ("faults", ", ".join(b["faults"]) or "none"), ("iteration", str(b["iteration"])),
                    ("last O2 error", f"{b['last_error']:+.5f}")]
        else:
            rows = [("daemon", bus_error or f"SILENT: no RC_Status within {timeout:g} s")]
        if b["theta_seen"]:
            where_theta = "XCP read-back" if link is not None else "RC_Theta"
            rows.append((f"theta ({where_theta})", f"{b['theta']:.4f} cell {b['cell']} "
                                                   f"{'valid' if b['theta_valid'] else 'HOLD/INVALID'}"))
        if link is not None:
            x = report["xcp"]
            detail = [f"{k} {v}" for k, v in x["errors_by_code"].items()] + \
                ([f"{x['unanswered']} unanswered"] if x["unanswered"] else [])
            rows.append(("XCP link", f"{x['link']} ({x['commands']} commands, {x['responses']} answers, "
                                     f"{x['connects']} CONNECT, {x['daq_packets']} DAQ in {listened:.1f} s)"))
            rows.append(("XCP errors", f"{x['errors']}" + (f" ({', '.join(detail)})" if detail else "")))
        console.print(summary_table(f"railcal on {where}", rows))
        srows = [("directory", s["directory"])]
        if s["used"]:
            srows += [("generation", f"{s['used']} seq {s['seq']}"), ("saved at", f"{s['saved_at']} ({s['age_s']:g} s ago)")]
            srows += [(f"cell {c}", f"theta {v['theta']:.4f}, {v['iterations']} iterations") for c, v in s["cells"].items()]
        srows += [("problem", p) for p in s["problems"]]
        console.print(summary_table("learned state", srows))
    if bus_error:
        typer.echo(f"error: {bus_error}", err=True)
        raise typer.Exit(EXIT_USAGE)
    raise typer.Exit(EXIT_OK if report["daemon_running"] else EXIT_FAIL)


def _link_monitor(frames: DaemonFrames):
    from railcal.xcp.linkmon import XcpLinkMonitor

    ids = frames.route.a2l.can
    return XcpLinkMonitor((ids.master_id, ids.master_extended), (ids.slave_id, ids.slave_extended))


def _listen_xcp(bus, frames: DaemonFrames, link, timeout_s: float) -> float:
    """The XCP route: listen the whole ``timeout_s`` (the link is judged over a window), every frame
    to the daemon's decoders and to the link monitor."""
    t0 = time.monotonic()
    end = t0 + timeout_s
    while (now := time.monotonic()) < end:
        msg = bus.recv(timeout=min(0.05, end - now))
        if msg is not None:
            t = time.time()
            link.feed(msg, t)
            frames.feed(msg, t)
    return time.monotonic() - t0
