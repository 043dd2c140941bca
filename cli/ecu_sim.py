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
from railcal.diag.records import check_format, ecu_rows, ecu_start, write_record
from railcal.fileio import StagedOutputs
from railcal.sim.ecu import EcuRecord, EcuSimulator
from railcal.sim.metrics import fuel_summary
from railcal.sim.report import fuel_rows, never_as_none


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
    slave = None
    mute_at = None
    if xcp_mute:
        if not xcp:
            fail("--xcp-mute needs --xcp")
        try:
            c, sec = xcp_mute.split(":")
            mute_at = (int(c), float(sec))
        except ValueError:
            fail(f"--xcp-mute: expected CYCLE:SECONDS, got {xcp_mute!r}")
    if xcp:
        from railcal.sim.xcp_slave import XcpSlave
        from railcal.xcp.settings import XcpSection, load_a2l

        a2l = load_a2l(XcpSection(a2l="builtin:railcal-ecu.a2l", characteristic="InjCorr_Theta"))
        try:
            slave = XcpSlave(a2l, interface, channel, fallback_timeout_s=xcp_fallback_ms / 1000.0).start()
        except (can.CanError, OSError, ValueError) as exc:
            fail(f"cannot open {interface}:{channel} for XCP: {exc}")
    mutes = {}
    for item in mute or []:
        try:
            name, rng = item.split("@")
            first, last = (int(x) for x in rng.split("-"))
        except ValueError:
            fail(f"--mute: expected MESSAGE@FIRST-LAST, got {item!r}")
        mutes[name] = (first, last)
    check_format(csv_out)
    with StagedOutputs(csv_out, json_file) as out:
        try:
            # like a real ECU, listen only to RC_Theta (kernel filter on socketcan)
            bus = can.Bus(interface=interface, channel=channel, can_filters=EcuSimulator.receive_filters())
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            if slave is not None:
                slave.stop()
            fail(f"cannot open {interface}:{channel}: {exc}")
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
        summary = _summary(scn, rec) if rec.actual_mg else {"cycles": 0, "frames_tx": rec.frames_tx}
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


def _summary(scn, rec: EcuRecord) -> dict:
    import numpy as np

    act = max(1, min(scn.activation_cycle, len(rec.actual_mg) - 1))
    s = fuel_summary(np.array(rec.desired_mg), np.array(rec.actual_mg), act)
    s.update({"scenario": scn.name, "cycles": len(rec.actual_mg), "theta_final": rec.theta[-1],
              "frames_tx": rec.frames_tx, "theta_rx": rec.theta_rx, "theta_rejected": rec.theta_rejected,
              "fallbacks": rec.fallbacks, "theta_source_final": rec.source[-1]})
    return never_as_none(s)
