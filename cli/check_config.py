"""``railcal check-config FILE``: validate a configuration and its DBC mapping without a bus."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from railcal.cli.common import (
    JsonFile,
    JsonFlag,
    boundary,
    console,
    load_daemon_config,
    print_json,
    railcal_version,
    save_json,
)
from railcal.daemon.preflight import preflight
from railcal.tomltext import dumps as toml_text


@boundary
def command(
    config: Annotated[Path, typer.Argument(help="daemon configuration (TOML)")],
    show: Annotated[bool, typer.Option("--show", help="print the effective configuration, every default filled in "
                                       "(TOML; with --json as the 'effective' object of the JSON document)")] = False,
    json_flag: JsonFlag = False,
    json_file: JsonFile = None,
) -> None:
    """Exit 0 if the file, the DBC files, every signal mapping and the gains (criterion 54') are valid;
    2 with the reasons if not. Warnings (exit 0) on stderr."""
    cfg = load_daemon_config(config)
    pre = preflight(cfg, base_dir=config.parent, source=str(config))
    for w in pre.warnings:
        typer.echo(f"warning: {config}: {w}", err=True)
    codec, route = pre.codec, pre.route
    inputs = {}
    for name, ch in codec.channels.items():
        spec = cfg.inputs[name]
        msg = codec.dbcs.message(spec.message, spec.dbc)  # type: ignore[arg-type]
        inputs[name] = {"message": msg.name, "id": f"0x{msg.frame_id:X}", "extended": msg.is_extended_frame,
                        "signal": ch.signal, "to_si": [ch.conv.scale, ch.conv.offset], "range_si": [ch.lo, ch.hi],
                        "timeout_ms": round(ch.timeout_s * 1000, 1), "j1939": spec.j1939}
    for name, v in codec.fixed.items():
        inputs[name] = {"fixed_si": v}
    for name, x in pre.xcp_inputs.items():
        ch = x.channel
        inputs[name] = {"a2l_measurement": x.measurement.name, "mode": x.mode,
                        **({"event": x.event.short_name} if x.event is not None else {"poll_ms": x.poll_s * 1000}),
                        "to_si": [ch.conv.scale, ch.conv.offset], "range_si": [ch.lo, ch.hi],
                        "timeout_ms": round(ch.timeout_s * 1000, 1)}
    result = {"config": str(config), "valid": True, "dbc": [str(p) for p, _ in codec.dbcs.files],
              "inputs": inputs, "kernel_filters": codec.kernel_filters(),
              "route": route.kind, "theta_target": route.target,
              "sends": sorted(f"0x{i:X}" for i, _ in pre.sent_ids()), "criterion": pre.criterion,
              "warnings": pre.warnings}
    if show:
        result["effective"] = cfg.model_dump(mode="json")
    if pre.a2l is not None:
        ids = pre.a2l.can
        result["xcp"] = {"a2l": pre.a2l.path, "can_id_master": f"0x{ids.master_id:X}",
                         "can_id_slave": f"0x{ids.slave_id:X}", "extended": ids.master_extended}
    save_json(json_file, result)
    if json_flag:
        print_json(result)
        return
    if show:
        typer.echo(f"# effective configuration of {config} (every default filled in; railcal {railcal_version()})\n"
                   f"# a key shown as 'not set' is left out: its description says what is used instead\n")
        typer.echo(toml_text(result["effective"]), nl=False)
        return
    console.print(f"[green]OK[/] {config}: {len(codec.channels)} mapped inputs, {len(codec.fixed)} fixed, "
                  f"{len(result['kernel_filters'])} kernel filters, sends {', '.join(result['sends'])}")
    for name, info in inputs.items():
        if "fixed_si" in info:
            console.print(f"  {name:18s} fixed {info['fixed_si']:g} (SI)")
        elif "a2l_measurement" in info:
            how = f"DAQ on {info['event']}" if "event" in info else f"polled every {info['poll_ms']:g} ms"
            console.print(f"  {name:18s} XCP {info['a2l_measurement']} ({how}) "
                          f"x{info['to_si'][0]:g}{info['to_si'][1]:+g} timeout {info['timeout_ms']:g} ms")
        else:
            console.print(f"  {name:18s} {info['message']}.{info['signal']} ({info['id']}) "
                          f"x{info['to_si'][0]:g}{info['to_si'][1]:+g} timeout {info['timeout_ms']:g} ms")
    crit = pre.criterion
    if crit is None:
        console.print("  criterion (54')    gains 'auto': designed per cell at run time")
    elif crit["points_checked"]:
        console.print(f"  criterion (54')    {'holds' if crit['holds'] else 'VIOLATED (allowed)'} at "
                      f"{crit['points_checked']} operating points, worst max rho "
                      f"{crit['worst_max_rho'] or float('inf'):.4f} "
                      f"(margin {crit['worst_margin']:+.4f}) at {crit['worst_point']['speed_rpm']:g} rpm, "
                      f"{crit['worst_point']['fuel_mg']:.3g} mg")
