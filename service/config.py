"""The daemon's configuration: one validated pydantic model loaded from TOML.

Unknown keys are errors; every error names the dotted key and the reason. Each layer receives only
its own section (``bus`` for the bus edge, ``inputs``/``output`` for the codec, ...). The calibrator
sections (``learning``, ``guard``, ``cells``, ``model``) are defined in :mod:`railcal.settings` and are
the same models a simulation scenario carries.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field, StrictBool, StrictFloat, StrictInt, StrictStr, field_validator, model_validator

from railcal.codec.units import to_si
from railcal.errors import ConfigError
from railcal.shipped import BUILTIN_PREFIX, resolve
from railcal.settings import (Backoff, CellsSection, EngineSection, GuardSection, InjectorSection, LearningSection, ModelSection,
                              Strict, load_toml_model)
from railcal.xcp.settings import XcpInputSpec, XcpSection, input_source

# logical input -> (dimension, required, plausible SI range, max plausible rate of change per s)
INPUTS: dict[str, tuple[str, bool, tuple[float, float], float | None]] = {
    "engine_speed": ("speed", True, (300.0, 6000.0), 6000.0),
    "fuel_desired": ("mass", True, (0.0, 300e-6), None),
    "exhaust_o2": ("ratio", True, (0.0, 0.2330), None),
    "intake_pressure": ("pressure", True, (3e4, 6e5), 2e6),
    "intake_temp": ("temperature", True, (230.0, 430.0), 200.0),
    "exhaust_pressure": ("pressure", True, (3e4, 8e5), 4e6),
    "exhaust_temp": ("temperature", True, (270.0, 1400.0), 2000.0),
    "intake_o2": ("ratio", True, (0.05, 0.2330), None),
    "rail_pressure": ("pressure", False, (1e6, 3.5e8), None),
    "cycle_counter": ("count", False, (0.0, math.inf), None),
    "lambda_state": ("count", False, (0.0, math.inf), None),
    "learn_enable": ("count", False, (0.0, math.inf), None),
    "reset_learning": ("count", False, (0.0, math.inf), None),
    "theta_applied": ("ratio", False, (0.0, 10.0), None),
    "theta_applied_ref": ("count", False, (0.0, math.inf), None),
    "theta_source": ("count", False, (0.0, math.inf), None),
}
"""Logical inputs of the calibrator. ``exhaust_o2`` is checked after conversion to a mass fraction.
``theta_applied`` (a factor), ``theta_applied_ref`` (the cycle reference of the answer used) and
``theta_source`` are the ECU's echo of what it applied (``ECU_Injection``): with them learning uses
only cycles whose applied theta is the one railcal sent (:mod:`railcal.daemon.applied`).
``reset_learning`` (``BENCH_Control.ResetLearning``): its rising edge 0 -> 1 resets the learned state.
Required inputs may be a bus signal or a fixed value (exhaust p/T and intake O2 often are)."""



class InputSpec(XcpInputSpec):
    """Where a logical input comes from: a DBC signal, a fixed value (``value``), or an A2L
    MEASUREMENT read over XCP (``a2l_measurement``, ``mode``, ``event``, ``poll_ms``:
    :class:`railcal.xcp.settings.XcpInputSpec`)."""

    message: str | None = Field(None, description="DBC message name")
    signal: str | None = Field(None, description="DBC signal name")
    dbc: str | None = Field(None, description="which DBC file, if several define the message")
    unit: str | None = Field(None, description="unit of the decoded value; default: the DBC's unit")
    quantity: Literal["lambda", "o2_mass_fraction", "o2_mole_fraction"] | None = Field(
        None, description="exhaust_o2 only: what the signal measures")
    relative: bool = Field(False, description="gauge pressure: ambient_pa is added")
    ambient_pa: float = Field(101325.0, gt=5e4, lt=1.2e5)
    value: float | None = Field(None, description="fixed value (in `unit`, default SI) when there is no signal")
    timeout_ms: float | None = Field(None, gt=0, le=60000, description="stale after this; default 5 x the DBC cycle time")
    min: float | None = Field(None, description="plausibility lower bound, in SI")
    max: float | None = Field(None, description="plausibility upper bound, in SI")
    max_rate_per_s: float | None = Field(None, gt=0, description="largest plausible change per second, in SI")
    ready_values: list[int] = Field([2], description="lambda_state only: values meaning 'sensor ready'")
    enable_values: list[int] = Field([1], description="learn_enable only: values meaning 'learning allowed'")
    applied_values: list[int] = Field([1], description="theta_source only: values meaning 'the ECU applied railcal's theta'")
    j1939: bool = Field(False, description="match the message by J1939 PGN, any source address")

    @model_validator(mode="after")
    def _source(self) -> "InputSpec":
        input_source(self)  # exactly one of message+signal, value, a2l_measurement
        if self.min is not None and self.max is not None and not self.min < self.max:
            raise ValueError(f"plausibility min ({self.min:g}) must be below max ({self.max:g}): "
                             "no value could pass")
        return self


BUS_RESERVED = {"interface", "bustype", "channel", "bitrate", "fd", "can_filters", "config_context", "context"}
"""can.Bus arguments ``[bus.options]`` may not set (railcal sets them from their own keys)."""


class BusSection(Strict):
    """python-can bus (``can.Bus(interface=..., channel=...)``)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = Field(500000, gt=0, le=8_000_000)
    fd: bool = False
    receive_buffer_bytes: int = Field(4 * 1024 * 1024, ge=0, description="SO_RCVBUF request (socketcan)")
    kernel_filters: bool = True
    send_retries: int = Field(5, ge=0, le=100)
    reopen_backoff_s: Backoff = Field((0.2, 5.0), description="[first, longest] wait between reopen attempts, s")
    options: dict[str, StrictBool | StrictInt | StrictFloat | StrictStr] = Field(
        {}, description="interface-specific keyword arguments passed to can.Bus as they are (see python-can's page "
        "of the interface), e.g. [bus.options] port = 43113 for udp_multicast, or serial = 12345 for pcan; "
        "simple values only (string, integer, float, boolean); interface, channel, bitrate, fd and can_filters "
        "have their own keys")

    @field_validator("options", mode="before")
    @classmethod
    def _scalars(cls, v):
        if isinstance(v, dict):
            for k, x in v.items():
                if not isinstance(x, (bool, int, float, str)):
                    raise ValueError(f"{k}: a simple value (string, integer, float, boolean) expected, "
                                     f"got {type(x).__name__}")
        return v

    @field_validator("options")
    @classmethod
    def _options(cls, v: dict) -> dict:
        reserved = sorted(set(v) & BUS_RESERVED)
        if reserved:
            raise ValueError(f"{reserved}: set by railcal (bus.interface, bus.channel, bus.bitrate, bus.fd, "
                             "the input filters), not an interface option")
        bad = sorted(k for k in v if not k.isidentifier())
        if bad:
            raise ValueError(f"{bad}: an option name is a python-can keyword argument (letters, digits, _)")
        return v


class OutputSection(Strict):
    """What railcal writes: theta through a route, and the status frames.

    ``route = "bench"`` writes the bench frame ``RC_Theta``; ``"ecu-message"`` an ECU's own trim
    message (any DBC message and signal; cell, valid and cycle-reference signals only where named
    here); ``"xcp"`` a calibration characteristic over XCP.
    """

    route: Literal["bench", "ecu-message", "xcp"] = "bench"
    dbc: str | None = Field(None, description="which DBC file defines theta_message, if several do")
    theta_message: str = "RC_Theta"
    theta_signal: str = "Theta"
    theta_form: Literal["factor", "percent", "scale_offset"] = Field(
        "factor", description="signal = theta, (theta - 1) * 100, or theta_scale * theta + theta_offset")
    theta_scale: float = Field(1.0, description="theta_form = 'scale_offset' only")
    theta_offset: float = Field(0.0, description="theta_form = 'scale_offset' only")
    cell_signal: str | None = "Cell"
    valid_signal: str | None = "ThetaValid"
    cycle_ref_signal: str | None = Field("CycleRef", description="low bits of the ECU cycle counter answered")
    e2e: bool | None = Field(None, description="E2E profile 1 on the theta message; default: if it has the CRC and counter signals")
    crc_signal: str = "CRC"
    counter_signal: str = "Counter"
    source_address: int | None = Field(None, ge=0, le=253, description="J1939 source address railcal sends with")
    status_message: str | None = "RC_Status"
    status2_message: str | None = Field("RC_Status2", description="16-bit freeze/fault layout (docs/bench-interface.md)")
    theta_period_ms: float = Field(100.0, gt=0, le=1000, description="theta is sent every cycle and at least this often")
    status_period_ms: float = Field(100.0, gt=0, le=10000)
    data_ids: dict[str, int] = Field({}, description="E2E data ID per message name; default: the frame ID")
    on_foreign_sender: Literal["freeze", "stop_sending"] = Field(
        "freeze", description="another node sends our output IDs: freeze learning (theta held), or also stop sending")
    xcp: XcpSection | None = Field(None, description="route 'xcp' and inputs read over XCP: the A2L and the link")

    @model_validator(mode="after")
    def _route_defaults(self) -> "OutputSection":
        if self.route == "ecu-message":
            # an ECU's own message carries only what the config names: no bench-frame defaults
            given = self.model_fields_set
            for key in ("cell_signal", "valid_signal", "cycle_ref_signal"):
                if key not in given:
                    object.__setattr__(self, key, None)
            if "theta_message" not in given:
                raise ValueError("route 'ecu-message' needs output.theta_message (and theta_signal)")
        if self.route == "xcp" and self.xcp is None:
            raise ValueError("route 'xcp' needs an [output.xcp] section (a2l, characteristic)")
        for name, did in self.data_ids.items():
            if not 0 <= did <= 0xFFFF:
                raise ValueError(f"data_ids.{name}: an E2E data ID is 16-bit (0..65535), got {did}")
        return self


class CycleSection(Strict):
    """How engine cycles are delimited."""

    source: Literal["counter", "speed"] = "counter"
    counter_wrap: int | None = Field(None, ge=4, le=2**32, description="the ECU cycle counter wraps here "
                                     "(256 for an 8-bit counter); default: 2**bits of its DBC signal")
    counter_max_jump: int | None = Field(None, ge=1, description="largest plausible forward step of the counter; "
                                         "default: min(64, wrap/2 - 1)")


class StateSection(Strict):
    directory: Path = Path("/var/lib/railcal")
    save_every_iterations: int = Field(1, ge=1)


class RecordSection(Strict):
    """The daemon's own recording (:mod:`railcal.daemon.recorder`, docs/records.md): the cycle record
    (CSV) and the raw frames, each optional. Files past ``max_bytes`` are moved on (CSV, python-can
    logs) or closed (MF4 segments)."""

    cycles_csv: Path | None = Field(None, description="the cycle record, one row per engine cycle (always CSV, "
                                    "continued across restarts, moved to NAME.N.csv past max_bytes)")
    frames: Path | None = Field(None, description="raw frames, format by suffix: .blf .asc .log .csv (python-can's "
                                "size-rotating logger) or .mf4 (needs the 'mdf' extra; written as closed segments "
                                "<stem>_<UTC start>_<n>.mf4 of segment_s each)")
    max_bytes: int = Field(50 * 1024 * 1024, ge=4096, description="rotate a file (or close an MF4 segment) past this size")
    segment_s: float | None = Field(None, ge=0.5, le=3600, description=".mf4 frames only: close a segment after this "
                                    "many seconds of frames (or as long without a frame), default 10 s "
                                    "(railcal.daemon.recorder.MF4_SEGMENT_S); a kill -9 loses at most the open one")


class LogSection(Strict):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["logfmt", "json"] = "logfmt"
    cycle_every: int = Field(100, ge=0, description="log a cycle summary every N cycles (0 = never)")


class DaemonConfig(Strict):
    """``railcal run --config FILE``."""

    bus: BusSection = BusSection()
    dbc: list[str] = Field([BUILTIN_PREFIX + "railcal.dbc"], min_length=1)
    inputs: dict[str, InputSpec]
    output: OutputSection = OutputSection()
    cycle: CycleSection = CycleSection()
    engine: EngineSection = EngineSection()
    injector: InjectorSection | None = None
    model: ModelSection = ModelSection()
    learning: LearningSection = LearningSection()
    guard: GuardSection = GuardSection()
    cells: CellsSection = CellsSection()
    state: StateSection = StateSection()
    record: RecordSection = RecordSection()
    log: LogSection = LogSection()

    @field_validator("inputs")
    @classmethod
    def _inputs(cls, v: dict[str, InputSpec]) -> dict[str, InputSpec]:
        unknown = sorted(set(v) - set(INPUTS))
        if unknown:
            raise ValueError(f"unknown input(s) {unknown}; known: {sorted(INPUTS)}")
        missing = sorted(k for k, (_, req, _, _) in INPUTS.items() if req and k not in v)
        if missing:
            raise ValueError(f"required input(s) missing: {missing}")
        for name, spec in v.items():
            dim, _, (lo, hi), _ = INPUTS[name]
            if (spec.min is None) != (spec.max is None):  # one bound given: it must leave room below/above the other
                lo, hi = spec.min if spec.min is not None else lo, spec.max if spec.max is not None else hi
                if not lo < hi:
                    given, other = ("min", "max") if spec.min is not None else ("max", "min")
                    raise ValueError(f"{name}.{given}: {getattr(spec, given):g} (SI) leaves no plausible value "
                                     f"against the default {other} {hi if other == 'max' else lo:g}; give {other} too")
            if spec.quantity is not None and name != "exhaust_o2":
                raise ValueError(f"{name}: 'quantity' only applies to exhaust_o2")
            if spec.unit is not None:
                try:
                    to_si(spec.unit, dim, spec.relative, spec.ambient_pa)
                except ConfigError as exc:
                    raise ValueError(f"{name}.unit: {exc}") from None
        if v["exhaust_o2"].quantity is None:
            raise ValueError("exhaust_o2.quantity is required: 'lambda', 'o2_mass_fraction' or 'o2_mole_fraction'")
        return v

    @model_validator(mode="after")
    def _cycle(self) -> "DaemonConfig":
        if self.cycle.source == "counter" and "cycle_counter" not in self.inputs:
            raise ValueError("cycle.source = 'counter' needs an inputs.cycle_counter mapping (or use 'speed')")
        xcp_inputs = sorted(n for n, s in self.inputs.items() if s.a2l_measurement is not None)
        if xcp_inputs and self.output.xcp is None:
            raise ValueError(f"inputs {xcp_inputs} name an a2l_measurement: they need an [output.xcp] section (a2l)")
        if self.learning.overrun_adaptation and self.inputs["exhaust_o2"].quantity == "lambda":
            raise ValueError("learning.overrun_adaptation needs an O2 concentration signal for inputs.exhaust_o2 "
                             "(quantity 'o2_mole_fraction' or 'o2_mass_fraction'): lambda saturates in fuel cut-off")
        return self

    def dbc_paths(self, base: Path | None = None) -> list[Path]:
        """Resolve ``builtin:NAME`` to the shipped DBC and relative paths against ``base``."""
        return [resolve(item, base) for item in self.dbc]


def load_config(path: str | Path) -> DaemonConfig:
    """Load and validate a daemon configuration file.

    :raises ConfigError: with one ``file: key: reason`` line per problem.
    """
    return load_toml_model(DaemonConfig, path)
