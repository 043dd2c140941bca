"""Shared by the XCP integration tests: the daemon's paper case 1 config on the XCP route, as TOML too."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import daemon_config

from railcal.config import DaemonConfig

DAQ = {"cycle_counter": "Eng_CycleCounter", "engine_speed": "Eng_Speed", "fuel_desired": "Eng_FuelDesired",
       "exhaust_o2": "Lambda", "lambda_state": "Lambda_State"}


def xcp_config(scenario, tmp: Path, channel: str, frames: Path | None = None) -> DaemonConfig:
    """Paper case 1 with theta in InjCorr_Theta and the engine inputs by DAQ (as test_xcp_route's daemon test)."""
    d = daemon_config(scenario, tmp / "state", channel).model_dump()
    for name, meas in DAQ.items():
        d["inputs"][name] = {"a2l_measurement": meas, **({"quantity": "lambda"} if name == "exhaust_o2" else {})}
    d["output"].update(route="xcp", xcp={"a2l": "builtin:railcal-ecu.a2l", "characteristic": "InjCorr_Theta",
                                         "timeout_ms": 100, "reconnect_backoff_s": [0.1, 0.5],
                                         "cycle_ref_characteristic": "InjCorr_ThetaCycleRef"})
    d["learning"].update(theta_min=0.5, theta_max=1.5)
    for echo in ("theta_applied", "theta_applied_ref", "theta_source"):
        d["inputs"].pop(echo, None)
    d["record"] = {"cycles_csv": str(tmp / "cycles.csv"), **({"frames": str(frames)} if frames else {})}
    return DaemonConfig.model_validate(d)


def config_toml(cfg: DaemonConfig) -> str:
    """The config as TOML (tests only: plain tables, strings, numbers, lists, booleans)."""
    data = json.loads(cfg.model_dump_json(exclude_none=True))
    out: list[str] = []

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(v)

    def table(prefix: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix:
            out.append(f"[{prefix}]")
        out.extend(f"{json.dumps(k) if not k.isidentifier() else k} = {value(v)}" for k, v in scalars.items()
                   if not (isinstance(v, list) and any(isinstance(x, dict) for x in v)))
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(out) + "\n"
