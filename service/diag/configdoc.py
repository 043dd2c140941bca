"""The configuration reference, ``docs/configuration.md``, generated from the pydantic models.

Every key of a daemon configuration (:class:`railcal.config.DaemonConfig`, with the calibrator
sections of :mod:`railcal.settings` and the XCP sections of :mod:`railcal.xcp.settings`) and of a
simulation scenario (:class:`railcal.scenario.Scenario`) is listed with its TOML type, default,
bounds or allowed values, unit and meaning, grouped by TOML section, each section with a worked
example. The sections are found by walking the models, so a new key or section appears on the next
run; what the models cannot say (the unit of a key without a unit suffix, a key that has no
``Field(description=...)`` yet, the worked examples) is in the tables of this module.

Regenerate (one command, from the repository root)::

    python -m railcal.diag.configdoc            # rewrites docs/configuration.md
    python -m railcal.diag.configdoc --check    # exit 1 when docs/configuration.md is stale

Every example is validated against its model when the document is rendered (merged into a complete
configuration, so the checks across keys run too): the reference cannot show an example that
railcal would refuse.
"""

from __future__ import annotations

import argparse
import copy
import math
import re
import sys
import tomllib
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types as at
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from railcal.codec import units as units_mod
from railcal.config import INPUTS, DaemonConfig
from railcal.errors import ConfigError
from railcal.scenario import Scenario
from railcal.settings import format_validation_error
from railcal.shipped import shipped_file

REGENERATE = "python -m railcal.diag.configdoc"

# --------------------------------------------------------------------------- what the models do not say

UNIT_SUFFIXES: tuple[tuple[str, str], ...] = (("_per_s", "SI unit of the input per s"),
    ("_kg_m3", "kg/m³"), ("_m3", "m³"), ("_m2", "m²"), ("_m", "m"), ("_pa", "Pa"), ("_k", "K"),
    ("_mg", "mg per cylinder and cycle"), ("_ms", "ms"), ("_s", "s"), ("_rpm", "rpm"), ("_deg", "crank angle deg"),
    ("_hz", "Hz"), ("_rad", "rad"), ("_bytes", "bytes"), ("_cycles", "engine cycles"),
    ("_iterations", "learning iterations"),
)
"""Unit of a key by the suffix of its name (longest match first)."""

UNITS: dict[str, str] = {
    "LearningSection.gains": "L: mass fraction of O2 per (1/kg of fuel); K: -",
    "LearningSection.lead": "engine cycles",
    "LearningSection.cycles_per_iteration": "engine cycles",
    "LearningSection.theta_min": "factor",
    "LearningSection.theta_max": "factor",
    "LearningSection.max_step_per_iteration": "factor",
    "LearningSection.o2_noise_sigma": "O2 mass fraction",
    "LearningSection.overrun_max_offset": "O2 mass fraction",
    "LearningSection.diagnostic_limit": "factor",
    "GuardSection.steady_window": "engine cycles",
    "ModelSection.volumetric_efficiency": "-",
    "EngineSection.compression_ratio": "-",
    "EngineSection.overlap_area_ratio": "-",
    "EngineSection.exhaust_events_per_step": "exhaust events",
    "InjectorSection.discharge_coefficient": "-",
    "InputSpec.value": "`unit`, default SI",
    "InputSpec.min": "SI unit of the input",
    "InputSpec.max": "SI unit of the input",
    "XcpSection.neutral": "physical value of the characteristic",
    "LogSection.cycle_every": "engine cycles",
    "OperatingPoint.cycles": "engine cycles",
    "OperatingPoint.volumetric_efficiency": "-",
    "OperatingPoint.egr_fraction": "mass fraction",
    "Scenario.cycles": "engine cycles",
    "Scenario.activation_cycle": "engine cycle",
    "SignalFault.bias": "SI unit of the signal",
    "SignalFault.noise_sigma": "SI unit of the signal",
    "LambdaSensorSection.bias": "O2 mass fraction",
    "LambdaSensorSection.noise_sigma": "O2 mass fraction",
}
"""Units the name does not carry (``Model.key``)."""

DESCRIPTIONS: dict[str, str] = {
    "BusSection.interface": "python-can interface: socketcan, virtual, pcan, kvaser, vector, ...",
    "BusSection.channel": "CAN channel of that interface (can0, PCAN_USBBUS1, ...)",
    "BusSection.bitrate": "bit rate; on socketcan informational (set by systemd-networkd), used by other interfaces",
    "BusSection.fd": "open the bus as CAN FD",
    "BusSection.kernel_filters": "install receive filters for the mapped messages (socketcan: in the kernel)",
    "BusSection.send_retries": "retries of a send on a full transmit queue (ENOBUFS), with back-off",
    "DaemonConfig.dbc": "DBC files: paths relative to the config file, or 'builtin:railcal.dbc' (the bench interface)",
    "InputSpec.ambient_pa": "ambient pressure added to a gauge pressure (relative = true)",
    "OutputSection.route": "how theta reaches the ECU: the bench frame, an ECU's own trim message, or XCP",
    "OutputSection.theta_message": "DBC message carrying theta",
    "OutputSection.theta_signal": "signal of theta_message carrying theta",
    "OutputSection.cell_signal": "signal carrying the cell index (unset: none)",
    "OutputSection.valid_signal": "signal carrying 'theta valid' (unset: none)",
    "OutputSection.crc_signal": "E2E CRC signal of the theta message",
    "OutputSection.counter_signal": "E2E alive-counter signal of the theta message",
    "OutputSection.status_message": "status frame (docs/bench-interface.md); unset: not sent",
    "OutputSection.status_period_ms": "status frames are sent this often",
    "CycleSection.source": "an engine cycle ends with a new cycle_counter value, or is timed from engine_speed",
    "EngineSection.cylinders": "number of cylinders",
    "EngineSection.bore_m": "cylinder bore",
    "EngineSection.stroke_m": "piston stroke",
    "EngineSection.conrod_m": "connecting-rod length",
    "EngineSection.compression_ratio": "geometric compression ratio",
    "EngineSection.overlap_area_ratio":
        "peak effective valve flow area in the overlap over the piston area (eqs 25-29)",
    "EngineSection.exhaust_manifold_volume_m3": "exhaust manifold volume up to the O2 sensor",
    "EngineSection.intake_manifold_volume_m3": "intake manifold volume",
    "EngineSection.exhaust_events_per_step": "n_ev: exhaust events per model step (1 = the paper's form)",
    "InjectorSection.discharge_coefficient": "Cd of the injector orifice, eq (31)",
    "InjectorSection.area_m2": "effective orifice area of all nozzle holes, eq (31)",
    "InjectorSection.fuel_density_kg_m3": "fuel density rho_f of eq (31)",
    "ModelSection.volumetric_efficiency": "volumetric efficiency of the O2 model's gas masses, eqs (21)-(24)",
    "LearningSection.cycles_per_iteration": "N: engine cycles per learning iteration (the period of theta's pattern)",
    "LearningSection.theta_min": "lower clamp of theta",
    "LearningSection.theta_max": "upper clamp of theta",
    "LearningSection.closure":
        "mass balance of the O2 model: eq (5) (correct), or eq (30) (the paper's, for comparison)",
    "LearningSection.diagnostic_debounce_cycles": "cycles the implausible correction must persist before the freeze",
    "GuardSection.speed_band_rpm": "steady: engine speed within +- this over the window",
    "GuardSection.fuel_band_mg": "steady: desired fuel within +- this over the window",
    "CellsSection.speed_edges_rpm": "speed boundaries between cells (strictly increasing); empty: one speed band",
    "CellsSection.fuel_edges_mg": "fuel boundaries between cells (strictly increasing); empty: one fuel band",
    "StateSection.directory": "where the learned theta is kept across restarts (one directory per daemon)",
    "StateSection.save_every_iterations": "write the state every N learning iterations",
    "LogSection.level": "log level",
    "LogSection.format": "log line format",
    "Scenario.name": "name shown in reports and plots",
    "Scenario.description": "free text",
    "Scenario.cycles": "engine cycles simulated",
    "Scenario.seed": "seed of the noise generators (same seed, same run)",
    "OperatingPoint.cycles": "cycles this point is held (0 = until the end; only the last point)",
    "OperatingPoint.speed_rpm": "engine speed",
    "OperatingPoint.intake_temp_k": "intake manifold temperature",
    "OperatingPoint.exhaust_temp_k": "exhaust manifold temperature",
    "OperatingPoint.volumetric_efficiency": "true volumetric efficiency",
    "OperatingPoint.egr_fraction": "EGR mass fraction of the charge",
    "RailSection.waves": "sinusoidal rail-pressure waves added to the true mean ([[rail.waves]])",
    "WaveSection.amplitude_pa": "amplitude",
    "WaveSection.frequency_hz": "frequency",
    "WaveSection.phase_rad": "phase at t = 0",
    "SignalFault.bias": "constant error added",
    "SignalFault.noise_sigma": "standard deviation of white noise added",
    "LambdaSensorSection.delay_cycles": "transport delay of the O2 reading",
    "LambdaSensorSection.lag_s": "first-order lag time constant",
    "LambdaSensorSection.bias": "constant offset of the reading",
    "LambdaSensorSection.noise_sigma": "standard deviation of white noise on the reading",
}
"""Meanings of keys whose model has no ``Field(description=...)`` (``Model.key``); the model's own
description wins where both exist."""

SECTION_TEXT: dict[str, str] = {
    "StateSection": "Where the learned theta survives a restart (railcal.daemon.state: written atomically).",
    "LogSection": "The daemon's log lines (journal on a bench PC).",
    "WaveSection": "One sinusoidal wave of the true rail pressure.",
}
"""Section descriptions of models without a docstring."""

RULES: dict[str, str] = {
    "LearningSection.gains": "L < 0, both finite",
    "LearningSection.lead": "1 ≤ x ≤ cycles_per_iteration",
    "CellsSection.speed_edges_rpm": "strictly increasing",
    "CellsSection.fuel_edges_mg": "strictly increasing",
    "EngineSection.ivo_deg": "< evc_deg",
    "EngineSection.conrod_m": "> stroke_m / 2",
    "OutputSection.data_ids": "each 0 ≤ x ≤ 65535",
}
"""Checks of a field validator or across keys (``Model.key``) that the field's metadata cannot show."""

VALIDATOR_BOUNDS = {"_backoff": "0.01 ≤ first ≤ longest ≤ 600"}
"""Bounds checked by a named AfterValidator (pydantic cannot show them)."""


@dataclass(frozen=True)
class Example:
    """A worked example: TOML text, and what it does."""

    toml: str
    text: str


DAEMON_EXAMPLES: dict[str, Example] = {
    "": Example('dbc = ["builtin:railcal.dbc", "ecu/engine.dbc"]\n',
                "The bench interface plus the ECU's own DBC (relative to the config file)."),
    "bus": Example('[bus]\ninterface = "pcan"\nchannel = "PCAN_USBBUS1"\nbitrate = 250000\n',
                   "A PEAK USB adapter on a 250 kbit/s J1939 bus "
                   "(on socketcan the bit rate is set by systemd-networkd)."),
    "inputs.<name>": Example(
        '[inputs.fuel_desired]\nmessage = "EMS_FuelSystem"\nsignal = "InjQtyMain"\nunit = "mm3/st"\n\n'
        '[inputs.intake_pressure]\nmessage = "IC1"\nsignal = "EngIntakeManifold1Press"\nunit = "kPa"\n'
        'relative = true\nj1939 = true\n\n[inputs.exhaust_temp]\nvalue = 450.0\nunit = "degC"\n',
        "Commanded fuel as a volume per stroke (converted with the diesel density, see Units), a gauge boost "
        "pressure from a J1939 PGN of any source address (ambient added), and an exhaust temperature the "
        "bench does not measure, fixed at 450 degC."),
    "output": Example('[output]\nroute = "ecu-message"\ndbc = "ecu/engine.dbc"\ntheta_message = "INJ_TRIM"\n'
                      'theta_signal = "InjQtyTrim"\ntheta_form = "percent"\n',
                      "Write theta into the ECU's own trim message as a percentage, (theta - 1) * 100."),
    "output.xcp": Example('[output]\nroute = "xcp"\n\n[output.xcp]\na2l = "ecu/engine.a2l"\n'
                          'characteristic = "InjCorrFactor"\ntimeout_ms = 50\non_stop = "reference_page"\n',
                          "Calibrate the characteristic InjCorrFactor over XCP; when railcal stops, the ECU "
                          "goes back to its reference page."),
    "output.xcp.seed_key": Example('[output.xcp.seed_key]\nlibrary = "ecu/SeedNKey.so"\n',
                                   "Unlock CAL/PAG with the ECU supplier's seed & key library."),
    "cycle": Example('[cycle]\nsource = "counter"\ncounter_wrap = 256\n',
                     "Cycles are closed by an 8-bit ECU cycle counter (needs inputs.cycle_counter)."),
    "engine": Example('[engine]\ncylinders = 6\nbore_m = 0.107\nstroke_m = 0.124\nconrod_m = 0.192\n'
                      'compression_ratio = 17.3\n',
                      "A 6.7 L inline six; the keys not given keep the paper's V8 values (valve events, volumes): "
                      "set them from the engine's data."),
    "injector": Example('[injector]\ndischarge_coefficient = 0.7\narea_m2 = 1.6e-7\nfuel_density_kg_m3 = 832.0\n',
                        "Orifice data of eq (31) for a nozzle with 8 holes of 0.16 mm."),
    "model": Example('[model]\nvolumetric_efficiency = 0.90\nsensor_delay_cycles = 3\nsensor_lag_s = 0.08\n',
                     "The O2 model's efficiency and the lambda sensor's measured transport delay and lag "
                     "(railcal identify-sensor)."),
    "learning": Example('[learning]\ngains = "auto"\nlead = "auto"\no2_noise_sigma = 0.002\n',
                        "Gains designed from criterion (54) for a sensor noise of 0.002 (railcal tune prints the "
                        "same), lead from the sensor delay."),
    "guard": Example('[guard]\nactivation_cycles = 300\nspeed_band_rpm = 30.0\nlambda_min = 1.3\n',
                     "Wait 300 good cycles after start; steady means within 30 rpm; learn only at lambda >= 1.3."),
    "cells": Example('[cells]\nspeed_edges_rpm = [1200.0, 1800.0]\nfuel_edges_mg = [20.0]\n',
                     "Six cells: three speed bands times two load bands, each with its own theta."),
    "state": Example('[state]\ndirectory = "/var/lib/railcal/can1"\n',
                     "A second daemon on can1 keeps its own state."),
    "record": Example('[record]\ncycles_csv = "/var/log/railcal/cycles.csv"\nframes = "/var/log/railcal/frames.blf"\n'
                      'max_bytes = 104857600\n',
                      "Per-cycle records and the raw frames, rotated at 100 MiB."),
    "log": Example('[log]\nlevel = "debug"\nformat = "json"\ncycle_every = 10\n',
                   "JSON log lines, a cycle summary every 10 cycles."),
}
"""Worked examples of the daemon configuration by section path ('' = top level)."""

SCENARIO_EXAMPLES: dict[str, Example] = {
    "": Example('name = "my-case"\ncycles = 3000\nseed = 7\nactivation_cycle = 200\n',
                "3000 cycles, learning from cycle 200, noise seed 7."),
    "points": Example('[[points]]\ncycles = 1000\nspeed_rpm = 1400\nintake_pressure_pa = 1.6e5\nintake_temp_k = 320\n'
                      'exhaust_pressure_pa = 1.7e5\nexhaust_temp_k = 800\nvolumetric_efficiency = 0.92\n'
                      'desired_fuel_mg = 40\nrail_pressure_pa = 1.2e8\n\n[[points]]\ncycles = 0\nspeed_rpm = 1800\n'
                      'intake_pressure_pa = 2.0e5\nintake_temp_k = 325\nexhaust_pressure_pa = 2.2e5\n'
                      'exhaust_temp_k = 850\nvolumetric_efficiency = 0.92\ndesired_fuel_mg = 55\n'
                      'rail_pressure_pa = 1.4e8\n',
                      "1000 cycles at 1400 rpm, then 1800 rpm until the end."),
    "real_injector": Example('[real_injector]\ndischarge_coefficient = 0.66\narea_m2 = 1.6e-7\n'
                             'fuel_density_kg_m3 = 832.0\n',
                             "The simulated engine's injector flows 6 % less than the model's: "
                             "theta should learn ~1.06."),
    "model_injector": Example('[model_injector]\ndischarge_coefficient = 0.7\narea_m2 = 1.6e-7\n'
                              'fuel_density_kg_m3 = 832.0\n', "What the calibrator believes."),
    "rail": Example('[rail]\nsensor_offset_pa = 2e6\n\n[[rail.waves]]\namplitude_pa = 5e6\nfrequency_hz = 40\n',
                    "A rail sensor reading 20 bar high and a 40 Hz pressure wave of 50 bar."),
    "rail.waves": Example('[[rail.waves]]\namplitude_pa = 3e6\nfrequency_hz = 120\nphase_rad = 1.57\n',
                          "A second wave, 120 Hz, a quarter period late."),
    "measurement.<signal>": Example('[measurement.intake_temp]\nbias = 5.0\nnoise_sigma = 0.5\n',
                                    "The intake temperature the calibrator receives reads 5 K high, with 0.5 K noise."),
    "lambda_sensor": Example('[lambda_sensor]\ndelay_cycles = 3\nlag_s = 0.1\nnoise_sigma = 0.001\n',
                             "A sensor three cycles late with a 0.1 s lag and noise of 0.001."),
    "model": Example('[model]\nvolumetric_efficiency = 0.92\nsensor_delay_cycles = 2\n',
                     "The calibrator assumes a delay of 2 cycles (whatever [lambda_sensor] says)."),
}
"""Worked examples of a scenario by section path; the shared sections ([learning], ...) have the
daemon's examples."""


SCENARIO_NOTES: dict[str, list[str]] = {
    "guard": ["A scenario may not set `activation_cycles`: it gives the engine cycle, `activation_cycle` at the "
              "top level, and the count of valid cycles follows from it.", ""],
    "model": ["Omitted, the calibrator assumes the true engine ([lambda_sensor]'s delay and lag, the points' "
              "volumetric efficiency).", ""],
}
"""Where a scenario's shared section differs from the daemon's."""


# --------------------------------------------------------------------------- walking the models

@dataclass
class Key:
    name: str
    type: str
    default: str
    allowed: str
    unit: str
    description: str


@dataclass
class Section:
    """One TOML table (or array of tables) of a configuration."""

    path: str
    """Dotted path, '' for the top level; ``<name>`` where the key is chosen by the user."""
    model: type[BaseModel]
    array: bool = False
    optional: bool = False
    names: list[str] = field(default_factory=list)
    """Allowed names of a ``<name>`` table, if restricted."""
    keys: list[Key] = field(default_factory=list)

    @property
    def header(self) -> str:
        if not self.path:
            return "top level"
        return f"[[{self.path}]]" if self.array else f"[{self.path}]"


def _strip_optional(ann: Any) -> tuple[Any, bool]:
    if get_origin(ann) in (Union, types.UnionType):
        args = [a for a in get_args(ann) if a is not type(None)]
        if len(args) < len(get_args(ann)):
            # a Union built at run time from a list of types: there is no `X | Y` spelling for that
            return (args[0] if len(args) == 1 else Union[tuple(args)]), True  # noqa: UP007
    return ann, False


def _model_of(ann: Any) -> type[BaseModel] | None:
    return ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


def _type_name(ann: Any) -> str:
    origin, args = get_origin(ann), get_args(ann)
    if ann is type(None):
        return "unset"
    if origin is Annotated:
        return _type_name(args[0])
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args if a is not type(None))
    if origin is Literal:
        return " or ".join(_toml(a) for a in args) if len(args) == 1 else "string"
    if origin is list:
        return f"array of {_type_name(args[0])}"
    if origin is tuple:
        return "[" + ", ".join(_type_name(a) for a in args) + "]"
    if origin is dict:
        return f"table of {_type_name(args[1])}"
    return {int: "integer", float: "float", bool: "boolean", str: "string", Path: "path"}.get(
        ann, getattr(ann, "__name__", str(ann)))


def _literals(ann: Any) -> list[Any]:
    origin, args = get_origin(ann), get_args(ann)
    if origin is Literal:
        return list(args)
    if origin in (Union, types.UnionType, Annotated):
        return [v for a in (args if origin is not Annotated else args[:1]) for v in _literals(a)]
    return []


def _num(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:g}" if abs(v) < 1e6 or v != int(v) else f"{v:.6g}"
    if isinstance(v, int) and abs(v) >= 10**6:
        return f"{v:_}".replace("_", " ")
    return str(v)


def _toml(v: Any) -> str:
    if isinstance(v, float) and math.isfinite(v):
        return repr(v)
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, Path):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    return _num(v)


def _default(info: FieldInfo) -> str:
    if info.is_required():
        return "**required**"
    v = info.get_default(call_default_factory=True)
    if v is None:
        return "unset"
    if isinstance(v, BaseModel):
        return "section"
    return f"`{_toml(v)}`"


def _bounds(model: type[BaseModel], name: str, info: FieldInfo) -> str:
    lo = hi = ""
    parts: list[str] = []
    for m in info.metadata:
        if isinstance(m, at.Gt):
            lo = f"{_num(m.gt)} <"
        elif isinstance(m, at.Ge):
            lo = f"{_num(m.ge)} ≤"
        elif isinstance(m, at.Lt):
            hi = f"< {_num(m.lt)}"
        elif isinstance(m, at.Le):
            hi = f"≤ {_num(m.le)}"
        elif isinstance(m, at.MinLen):
            parts.append(f"at least {m.min_length} item{'s' if m.min_length != 1 else ''}")
        elif isinstance(m, at.MaxLen):
            parts.append(f"at most {m.max_length} items")
        else:
            func = getattr(m, "func", None)
            if func is not None and func.__name__ in VALIDATOR_BOUNDS:
                parts.append(VALIDATOR_BOUNDS[func.__name__])
    if lo or hi:
        parts.insert(0, " ".join(p for p in (lo, "x", hi) if p))
    values = _literals(info.annotation)
    if values:
        parts.append(("or " if len(values) == 1 else "one of ") + ", ".join(f"`{_toml(v)}`" for v in values))
    rule = RULES.get(f"{model.__name__}.{name}")
    if rule:
        parts.insert(0, rule)
    return "; ".join(parts)


def _unit(model: type[BaseModel], name: str) -> str:
    qual = f"{model.__name__}.{name}"
    if qual in UNITS:
        return UNITS[qual]
    for suffix, unit in UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return ""


def _description(model: type[BaseModel], name: str, info: FieldInfo) -> str:
    return info.description or DESCRIPTIONS.get(f"{model.__name__}.{name}", "")


def _rst_to_md(text: str) -> str:
    text = re.sub(r":(?:class|func|meth|attr|mod|data):`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def _doc(model: type[BaseModel]) -> str:
    doc = model.__doc__ or SECTION_TEXT.get(model.__name__, "")
    lines = [ln.strip() for ln in doc.strip().splitlines()]
    paras: list[str] = []
    cur: list[str] = []
    for ln in lines:
        if ln.startswith("- ") and cur:  # a list item starts its own paragraph
            paras.append(" ".join(cur))
            cur = [ln]
        elif ln:
            cur.append(ln)
        elif cur:
            paras.append(" ".join(cur))
            cur = []
    if cur:
        paras.append(" ".join(cur))
    return "\n\n".join(_rst_to_md(p) for p in paras)


def sections(root: type[BaseModel], named: dict[str, list[str]] | None = None) -> list[Section]:
    """The TOML tables of ``root`` in document order: keys first, then each sub-table.

    :param named: allowed names of a table keyed by the user (``inputs`` -> the logical inputs).
    """
    named = named or {}
    out: list[Section] = []

    def walk(model: type[BaseModel], path: str, array: bool = False, optional: bool = False,
             names: list[str] | None = None) -> None:
        sec = Section(path, model, array, optional, names or [])
        out.append(sec)
        subs: list[tuple[type[BaseModel], str, bool, bool, list[str]]] = []
        for name, info in model.model_fields.items():
            ann, opt = _strip_optional(info.annotation)
            sub = path + "." + name if path else name
            origin, args = get_origin(ann), get_args(ann)
            if _model_of(ann):
                subs.append((ann, sub, False, opt or not info.is_required(), []))
            elif origin is list and _model_of(args[0]):
                subs.append((args[0], sub, True, not info.is_required(), []))
            elif origin is dict and _model_of(args[1]):
                allowed = [str(a) for a in get_args(args[0])] if get_origin(args[0]) is Literal else named.get(sub, [])
                subs.append((args[1], sub + ".<" + ("signal" if sub == "measurement" else "name") + ">",
                             False, not info.is_required(), allowed))
            else:
                sec.keys.append(Key(name, _type_name(ann) + (" or unset" if opt else ""),
                                    _default(info), _bounds(model, name, info), _unit(model, name),
                                    _description(model, name, info)))
        for args in subs:
            walk(*args)

    walk(root, "")
    return out


def undocumented() -> list[str]:
    """``Model.key`` of every key that has no description anywhere (a meta-check for the tests)."""
    missing = []
    for root in (DaemonConfig, Scenario):
        for sec in sections(root, {"inputs": list(INPUTS)}):
            missing += [f"{sec.model.__name__}.{k.name}" for k in sec.keys if not k.description]
    return sorted(set(missing))


# --------------------------------------------------------------------------- examples are validated

def _merge(base: dict, extra: dict, replace: frozenset[str] = frozenset({"inputs", "measurement"})) -> dict:
    """``base`` updated by ``extra``, table by table; an entry of a user-named table (``[inputs.X]``)
    is replaced whole (its source keys exclude each other)."""
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = {**out[k], **v} if k in replace else _merge(out[k], v)
        else:
            out[k] = v
    return out


def _bench_config() -> dict:
    return tomllib.loads(shipped_file("railcal-bench.toml").read_text())


def _paper_scenario() -> dict:
    return tomllib.loads(shipped_file("paper-case1.toml", "railcal.scenarios").read_text())


def check_example(model: type[BaseModel], base: dict, path: str, ex: Example) -> None:
    """Validate one worked example merged into ``base`` (a complete configuration).

    :raises ConfigError: the example is not valid TOML or the model refuses it.
    """
    where = f"configdoc example {path or 'top level'}"
    try:
        data = tomllib.loads(ex.toml)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: TOML syntax error: {exc}") from None
    merged = _merge(base, data)
    if path.startswith("output.xcp"):
        return _check_xcp_example(where, data)
    try:
        model.model_validate(merged)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, where)) from None


def _check_xcp_example(where: str, data: dict) -> None:
    """The XCP sections name an A2L file the reader has, not this machine: validate the sections alone."""
    from railcal.xcp.settings import SeedKeySection, XcpSection

    xcp = data.get("output", {}).get("xcp", {})
    try:
        if set(xcp) == {"seed_key"}:
            SeedKeySection.model_validate(xcp["seed_key"])
        else:
            XcpSection.model_validate(xcp)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, where)) from None


# --------------------------------------------------------------------------- rendering

def _table(keys: list[Key]) -> list[str]:
    rows = ["| key | type | default | allowed | unit | meaning |", "|---|---|---|---|---|---|"]
    for k in keys:
        cells = [f"`{k.name}`", k.type, k.default, k.allowed or "", k.unit or "", k.description or "(undocumented)"]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return rows


def _anchor(prefix: str, path: str) -> str:
    return prefix + "-" + (re.sub(r"[^a-z0-9]+", "-", path.lower()).strip("-") or "top")


def _inputs_table() -> list[str]:
    rows = ["| input | dimension | required | plausible range (SI) | largest rate per s (SI) |",
            "|---|---|---|---|---|"]
    si = {"speed": "rpm", "mass": "kg", "ratio": "-", "pressure": "Pa", "temperature": "K", "count": ""}
    for name, (dim, req, (lo, hi), rate) in INPUTS.items():
        rng = f"{_num(lo)} .. {_num(hi)} {si.get(dim, '')}".rstrip()
        rows.append(f"| `{name}` | {dim} | {'yes' if req else 'no'} | {rng} | {_num(rate) if rate else ''} |")
    return rows


def _units_table() -> list[str]:
    by_dim: dict[str, list[str]] = {}
    for dim, names in units_mod.unit_names().items():
        plain = [n for n in names if not n.lower().endswith(units_mod.PER_STROKE)]
        cells = [f"`{n}`" if n else '`""` (no unit)' for n in plain]
        bases = [n for n in plain if any(f"{n}{s}".lower() in (m.lower() for m in names) for s in units_mod.PER_STROKE)]
        if bases:
            cells.append("and per stroke " + ", ".join(f"`{b}`" for b in bases) + " with "
                         + ", ".join(f"`{s}`" for s in units_mod.PER_STROKE)
                         + f" (`{bases[0]}{units_mod.PER_STROKE[0]}`)")
        by_dim[dim] = cells
    rows = ["| dimension | SI | unit names (case-insensitive) |", "|---|---|---|"]
    si = {"pressure": "Pa", "temperature": "K", "mass": "kg", "volume": "m³ (fuel: converted to kg)", "speed": "rpm",
          "ratio": "- (fraction)", "time": "s", "count": "-"}
    for dim in sorted(by_dim):
        rows.append(f"| {dim} | {si.get(dim, '')} | {', '.join(by_dim[dim])} |")
    return rows


def _section_md(sec: Section, prefix: str, examples: dict[str, Example], done: dict[type, str],
                extra: dict[str, list[str]]) -> list[str]:
    out = [f'<a id="{_anchor(prefix, sec.path)}"></a>', f"### `{sec.header}`", ""]
    if sec.model in done and sec.path not in examples:
        out += [f"The same keys, defaults and checks as the daemon's [`[{done[sec.model]}]`]"
                f"(#{_anchor('daemon', done[sec.model])}).", ""]
        return out + extra.get(sec.path, [])
    doc = _doc(sec.model)
    if doc:
        out += [doc, ""]
    if sec.optional and sec.path:
        out += ["Optional section." if not sec.array else "Optional: any number of these tables.", ""]
    if sec.names:
        out += ["Allowed names: " + ", ".join(f"`{n}`" for n in sec.names) + ".", ""]
    out += extra.get(sec.path, [])
    if sec.keys:
        out += _table(sec.keys) + [""]
    ex = examples.get(sec.path)
    if ex is not None:
        out += ["Example:", "", "```toml", ex.toml.rstrip("\n"), "```", "", ex.text, ""]
    return out


HEAD = f"""\
# Configuration reference

<!-- Generated by `{REGENERATE}` from the pydantic models; do not edit by hand.
     A change of a key belongs in the model (Field(description=...), bounds, default); then regenerate. -->

Generated from the models that validate the files: `railcal.config.DaemonConfig` (with the calibrator
sections of `railcal.settings` and the XCP sections of `railcal.xcp.settings`) and
`railcal.scenario.Scenario`. Regenerate with `{REGENERATE}` (from the repository root); the test
`tests/unit/test_configdoc.py` fails while this file is stale.

Reading the tables: **type** is the TOML type (`[float, float]` is a two-element array); **default**
is used when the key is left out (**required** keys have none; *unset* means "not set", which TOML
writes by leaving the key out); **allowed** gives the bounds (`x` is the value) or the allowed
values; **unit** is the unit the key is given in, usually also in its name (`_pa`, `_k`, `_mg`,
`_ms`). Unknown keys are errors, and every error names the dotted key: `railcal check-config FILE`
checks a daemon configuration, also against its DBC and A2L files. Fuel quantities (`_mg` keys) are
per cylinder and engine cycle.

- [Daemon configuration](#daemon-configuration) (`railcal run --config FILE`)
- [Units of signals](#units-of-signals) (`inputs.<name>.unit`)
- [Simulation scenarios](#simulation-scenarios) (`railcal simulate --scenario FILE`)
"""


def render() -> str:
    """The whole of ``docs/configuration.md``.

    :raises ConfigError: a worked example is refused by its model.
    """
    out = [HEAD]
    done: dict[type, str] = {}
    bench, paper = _bench_config(), _paper_scenario()

    out += ['<a id="daemon-configuration"></a>', "## Daemon configuration", "",
            "`railcal run --config FILE`, `railcal check-config FILE`. A complete example for the bench "
            "interface is `dbc/railcal-bench.toml`. Sections:", ""]
    dsecs = sections(DaemonConfig, {"inputs": list(INPUTS)})
    out += [f"[`{s.header}`](#{_anchor('daemon', s.path)})" + (", " if i < len(dsecs) - 1 else "")
            for i, s in enumerate(dsecs)]
    out += ["", ""]
    units_note = ["The logical inputs: each has a dimension, and a value outside its plausible range or "
                  "changing faster than its rate is refused (`min`, `max`, `max_rate_per_s` override them). "
                  "Required inputs may be a bus signal, an XCP measurement or a fixed `value`; `unit` names "
                  "the signal's unit (default: the DBC's), see [Units of signals](#units-of-signals).", "",
                  *_inputs_table(), ""]
    for sec in dsecs:
        ex = DAEMON_EXAMPLES.get(sec.path)
        if ex is not None:
            check_example(DaemonConfig, bench, sec.path, ex)
        out += _section_md(sec, "daemon", DAEMON_EXAMPLES, {}, {"inputs.<name>": units_note})
        done.setdefault(sec.model, sec.path)

    rho = units_mod.DIESEL_DENSITY_15C_KG_M3
    out += ['<a id="units-of-signals"></a>', "## Units of signals", "",
            "What `inputs.<name>.unit` (or the DBC signal's or A2L measurement's unit) may name; it must have "
            "the input's dimension. Conversion to SI is linear; `relative = true` adds `ambient_pa` to a "
            "gauge pressure.", "",
            *_units_table(), "",
            "Fuel given as a volume per stroke (`mm3/st`, Bosch's `mm3/Hub`), common in ECUs, is "
            f"converted to a mass with the fuel density, m = rho_f V: the default {rho:g} kg/m³ is diesel "
            "at 15 degC, mid-range of EN 590's 820.0-845.0 kg/m³ (`railcal.codec.units."
            "DIESEL_DENSITY_15C_KG_M3`). Density falls by about 0.7 kg/m³ per K: where the ECU's volume "
            "is metered warm, use the bench fuel's density at that temperature.", ""]

    out += ['<a id="simulation-scenarios"></a>', "## Simulation scenarios", "",
            "`railcal simulate --scenario NAME|FILE`, `railcal demo`, `railcal tune`. The shipped scenarios "
            "(`railcal/scenarios/*.toml`, e.g. `paper-case1`) are complete examples. The calibrator is "
            "described by the daemon's own sections ([learning], [guard], [cells], [model], [engine]).", ""]
    for sec in sections(Scenario):
        ex = SCENARIO_EXAMPLES.get(sec.path)
        if ex is not None:
            check_example(Scenario, paper, sec.path, ex)
        out += _section_md(sec, "scenario", SCENARIO_EXAMPLES, done, SCENARIO_NOTES)
    return "\n".join(out).rstrip("\n") + "\n"


def missing_examples() -> list[str]:
    """Sections with keys of their own and no worked example (a meta-check for the tests)."""
    out = []
    daemon_models = {s.model for s in sections(DaemonConfig, {"inputs": list(INPUTS)})}
    roots = ((DaemonConfig, DAEMON_EXAMPLES, "daemon"), (Scenario, SCENARIO_EXAMPLES, "scenario"))
    for root, examples, prefix in roots:
        for sec in sections(root):
            if sec.path in examples or (root is Scenario and sec.model in daemon_models):
                continue
            out.append(f"{prefix} {sec.header}")
    return out


def default_output() -> Path | None:
    """``docs/configuration.md`` of the source checkout this module runs from, if it is one."""
    root = Path(__file__).resolve().parents[2]
    return root / "docs" / "configuration.md" if (root / "pyproject.toml").is_file() else None


def main(argv: list[str] | None = None) -> int:
    """``python -m railcal.diag.configdoc [--check] [--output FILE]``; exit 0, 1 (stale), 2 (error)."""
    ap = argparse.ArgumentParser(prog="python -m railcal.diag.configdoc", description=__doc__.splitlines()[0])
    ap.add_argument("--output", "-o", type=Path, default=None, help="default: docs/configuration.md of this checkout")
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 if the file differs")
    args = ap.parse_args(argv)
    target = args.output or default_output()
    if target is None:
        print("error: not a source checkout; give --output FILE", file=sys.stderr)
        return 2
    try:
        text = render()
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    current = target.read_text() if target.is_file() else None
    if args.check:
        if current != text:
            print(f"{target} is stale: run {REGENERATE}", file=sys.stderr)
            return 1
        return 0
    if current != text:
        target.write_text(text)
        print(f"wrote {target}")
    else:
        print(f"{target} is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
