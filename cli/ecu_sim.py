"""``railcal ecu-sim``: play the ECU and engine of a scenario on a CAN bus."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated

import can
import typer

from railcal import logs
from railcal.cli.common import (
    Fallback,
    JsonFile,
    JsonFlag,
    LateShare,
    boundary,
    console,
    fail,
    json_text,
    load_scenario_arg,
    parse_cycle_window,
    print_json,
    summary_table,
)
from railcal.config import BusSection
from railcal.diag import open_bus
from railcal.diag.records import check_format, ecu_rows, ecu_start, write_record
from railcal.errors import BusError
from railcal.fileio import StagedOutputs
from railcal.sim.ecu import EcuSimulator, parse_mutes, parse_xcp_mute
from railcal.sim.report import fuel_rows


@boundary
def command(
    scenario: Annotated[str, typer.Option("--scenario", "-s")] = "paper-case1",
    interface: Annotated[str, typer.Option(help="python-can interface")] = "socketcan",
    channel: Annotated[str, typer.Option(help="python-can channel")] = "vcan0",
    speed: Annotated[float, typer.Option(min=0.1, max=50, help="engine time / wall time")] = 1.0,
    cycles: Annotated[int | None, typer.Option(min=1, help="stop after this many cycles")] = None,
    theta_timeout_ms: Annotated[float, typer.Option(
        min=1, max=60000, help="fall back to theta = 1 after this (engine time)")] = 500.0,
    lockstep_ms: Annotated[float, typer.Option(
        min=0, max=60000, help="wait up to this (wall ms) for the theta answering each cycle; 0 = real time")] = 0.0,
    mute: Annotated[list[str] | None, typer.Option(
        help="fault injection: MESSAGE@FIRST-LAST (engine cycles) not sent")] = None,
    late_share: LateShare = 0.0,
    fallback: Fallback = None,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
    csv_out: Annotated[Path | None, typer.Option("--csv", help="write the per-cycle ground truth "
                                                                  "(cycle record: .csv, or .mf4)")] = None,
    xcp: Annotated[bool, typer.Option(
        "--xcp", help="serve XCP on CAN (dbc/railcal-ecu.a2l): theta from the ECU's characteristic")] = False,
    xcp_map: Annotated[bool, typer.Option(
        "--xcp-map", help="with --xcp: theta per cell from InjCorr_ThetaMap")] = False,
    xcp_fallback_ms: Annotated[float, typer.Option(
        help="with --xcp: master silence before the reference page (wall ms)")] = 1000.0,
    xcp_mute: Annotated[str | None, typer.Option(
        help="with --xcp: fault injection CYCLE:SECONDS, the slave silent from that cycle")] = None,
    xcp_cycle_ref: Annotated[str | None, typer.Option(
        help="with --xcp and --lockstep-ms: the characteristic the daemon writes cycle references into "
             "(InjCorr_ThetaCycleRef)")] = None,
) -> None:
    """Broadcast the bench DBC's frames, apply received theta, fall back to 1 when theta stops.

    Runs until --cycles or SIGTERM/SIGINT, then prints the fuel summary of the cycles it played.
    """
    logs.setup("info")
    scn = load_scenario_arg(scenario)
    mute_at = parse_xcp_mute(xcp_mute)
    if mute_at is not None and not xcp:
        fail("--xcp-mute needs --xcp")
    mutes = parse_mutes(mute)
    slave = None
    if xcp:
        from railcal.sim.xcp_slave import XcpSlave
        from railcal.xcp.settings import XcpSection, load_a2l

        a2l = load_a2l(XcpSection(a2l="builtin:railcal-ecu.a2l", characteristic="InjCorr_Theta"))
        try:
            slave = XcpSlave(a2l, interface, channel, fallback_timeout_s=xcp_fallback_ms / 1000.0).start()
        except (can.CanError, OSError, ValueError) as exc:
            fail(f"cannot open {interface}:{channel} for XCP: {exc}")
    check_format(csv_out)
    with StagedOutputs(csv_out, json_file) as out:
        try:
            # like a real ECU, listen only to RC_Theta (kernel filter on socketcan)
            bus = open_bus(BusSection(interface=interface, channel=channel), EcuSimulator.receive_filters())
        except BusError:
            if slave is not None:
                slave.stop()
            raise
        try:
            sim = EcuSimulator(scn, bus, speed=speed, theta_timeout_s=theta_timeout_ms / 1000.0,
                               lockstep_s=lockstep_ms / 1000.0, mute=mutes, late_share=late_share,
                               fallback=parse_cycle_window("--fallback", fallback), xcp=slave, xcp_map=xcp_map,
                               xcp_cycle_ref=xcp_cycle_ref)
        except ValueError as exc:
            bus.shutdown()
            fail(str(exc))
        signal.signal(signal.SIGTERM, lambda *_: sim.stop())
        signal.signal(signal.SIGINT, lambda *_: sim.stop())
        def progress(k: int) -> None:
            if mute_at is not None and slave is not None and k == mute_at[0]:  # --xcp-mute needs --xcp
                slave.mute(mute_at[1])

        try:
            rec = sim.run(cycles, progress)
        finally:
            bus.shutdown()
            if slave is not None:
                slave.stop()
        out.write(csv_out, lambda p: write_record(p, "ecu-sim", ecu_rows(rec), ecu_start(rec)))
        summary = rec.summary(scn)
        if slave is not None:
            summary.update({"xcp_downloads": slave.stats.commands["DOWNLOAD"], "xcp_fallbacks": slave.stats.fallbacks,
                            "xcp_connects": slave.stats.connects, "xcp_dropped_muted": slave.stats.dropped_muted})
        out.write_text(json_file, json_text(summary))
    if json_flag:
        print_json(summary)
    elif summary["cycles"]:
        rows = fuel_rows(summary) + [
            ("frames sent", str(summary["frames_tx"])),
            ("theta frames accepted / rejected", f"{summary['theta_rx']} / {summary['theta_rejected']}"),
            ("fallbacks to theta = 1", str(summary["fallbacks"])),
        ]
        console.print(summary_table(f"ecu-sim {scn.name} on {interface}:{channel}: {summary['cycles']} cycles", rows))

