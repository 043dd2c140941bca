"""Configuration of the XCP route: the ``[output.xcp]`` section, the XCP keys of ``[inputs.X]``, and
what ``check-config`` verifies of them against the ECU's A2L (:func:`check_xcp_config`).

Example (the ECU simulator's A2L, theta per speed x fuel cell)::

    [output]
    route = "xcp"

    [output.xcp]
    a2l = "builtin:railcal-ecu.a2l"       # or a path, relative to the config file
    characteristic = "InjCorr_ThetaMap"    # a VALUE (one theta), CURVE or MAP (theta per cell)
    timeout_ms = 100                       # per XCP command (pyxcp repeats about 3x)
    reconnect_backoff_s = [0.2, 5.0]
    on_stop = "neutral"                    # or "reference_page"
    neutral = "InjCorr_Theta_Neutral"      # a number, or a VALUE read from the ECU at connect

    [output.xcp.seed_key]                  # only where the ECU locks CAL/PAG or DAQ
    library = "/opt/bench/seedkey.so"      # exports XCP_ComputeKeyFromSeed (ASAM seed & key API)

    [cells]                                # the midpoints of the map's breakpoints (see below)
    speed_edges_rpm = [1500, 2500, 3500]
    fuel_edges_mg = [15, 25, 35]

    [inputs.engine_speed]
    a2l_measurement = "Eng_Speed"          # instead of message + signal
    mode = "daq"                           # on its A2L default event, or event = "Cycle"

    [inputs.rail_pressure]
    a2l_measurement = "Rail_Pressure"
    mode = "poll"
    poll_ms = 50

**What a cell is on a CURVE or MAP.** railcal's cells are bands of speed (X) and fuel demand (Y)
split by the ``[cells]`` edges (:func:`railcal.numerics.cells.cell_index`, row-major ``i * n_fuel +
j``); the ECU's map has one value per pair of axis breakpoints. Cell ``(i, j)`` is the map value at
speed breakpoint ``i`` and fuel breakpoint ``j``, and its band reaches half-way to the neighbouring
breakpoints: the edges are the midpoints ``(b[k] + b[k+1]) / 2``
(:func:`railcal.xcp.a2l.edges_from_breakpoints`), so an operating point belongs to the cell of its
nearest breakpoint on each axis. ``[cells]`` must *match* these edges; railcal does not derive them
at run time, because the learner's cells and the state identity are fixed before the XCP link is up.
Where the A2L holds the breakpoints (``FIX_AXIS``) check-config compares them and prints the edges
to use; where ECU memory holds them (``COM_AXIS``) check-config checks the counts and the route
compares the breakpoints it reads at each connect (a difference stops the writes, link state
``axis_mismatch``). The X axis must be a speed and the Y axis a fuel mass (by their units); a CURVE
is either. An ECU that interpolates between breakpoints applies a mix of neighbouring cells between
them; the learner then sees a smaller effect of the current cell (at least 1/4 on a map, 1/2 on a
curve, within its band), which slows learning but does not change its sign.

**Seed & key** uses pyxcp's own mechanisms: a Python function ``(resource, seed) -> key`` (pyxcp's
``seed_n_key_function``), or a seed & key library with the ASAM entry point
``XCP_ComputeKeyFromSeed`` (pyxcp's ``seed_n_key_dll``), loaded by :func:`pyxcp.dllif.getKey`
in-process with ctypes (``same_bit_width = true``) or through pyxcp's ``asamkeydll`` loader
executable (a library of another bit width), or a loader of the bench's own (``loader``).
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field, field_validator, model_validator

from railcal.errors import ConfigError
from railcal.settings import Backoff, Strict
from railcal.shipped import resolve

if TYPE_CHECKING:
    from railcal.xcp.a2l import A2l, Axis, Characteristic


COUNT_INPUTS = ("cycle_counter", "lambda_state", "learn_enable", "theta_applied_ref", "theta_source")
"""Inputs that are integer codes: an A2L MEASUREMENT feeding one must have an integer data type."""


class SeedKeySection(Strict):
    """``[output.xcp.seed_key]``: how to answer the ECU's seed (exactly one of ``python``, ``library``)."""

    python: str | None = Field(None, description="'module:function' or 'file.py:function', (resource, seed) -> key")
    library: str | None = Field(None, description="seed & key library exporting XCP_ComputeKeyFromSeed")
    same_bit_width: bool = Field(True, description="library: load in-process (ctypes); false: through pyxcp's loader")
    loader: str | None = Field(None, description="library: a loader executable of the bench (pyxcp custom_dll_loader)")

    @model_validator(mode="after")
    def _one(self) -> "SeedKeySection":
        if (self.python is None) == (self.library is None):
            raise ValueError("give exactly one of 'python' and 'library'")
        if self.python is not None and ":" not in self.python:
            raise ValueError("python must be 'module:function' or 'file.py:function'")
        return self


class XcpSection(Strict):
    """``[output.xcp]``: the ECU's A2L, the characteristic railcal writes and the XCP link."""

    a2l: str = Field(description="the ECU's A2L: a path (relative to the config file) or 'builtin:NAME'")
    characteristic: str = Field(description="the CHARACTERISTIC receiving theta: VALUE, CURVE or MAP")
    interface: str | None = Field(None, description="python-can interface of the XCP link; default: [bus]")
    channel: str | None = Field(None, description="CAN channel of the XCP link; default: [bus]")
    timeout_ms: float = Field(100.0, gt=0, le=10000, description="response timeout per XCP command")
    connect_retries: int = Field(1, ge=0, le=100, description="CONNECT repetitions after a timeout")
    reconnect_backoff_s: Backoff = Field(
        (0.2, 5.0), description="[first, longest] wait between reconnect attempts, doubling, s")
    on_stop: Literal["neutral", "reference_page"] = Field(
        "neutral", description="at stop: write the neutral value, or switch the ECU to its reference page")
    neutral: float | str = Field(
        1.0, description="the neutral theta: a number, or the name of a VALUE read from the ECU at connect")
    cycle_ref_characteristic: str | None = Field(
        None, description="test benches: an integer VALUE receiving the low byte of the cycle counter each theta "
                          "answers, written after theta (as RC_Theta.CycleRef); production ECUs have none")
    readback: Literal["short_upload", "upload"] = Field(
        "short_upload", description="read-back command: SHORT_UPLOAD, or SET_MTA + UPLOAD")
    readback_clear_writes: int = Field(
        10, ge=1, le=100000, description="matching read-backs in a row that clear a read-back mismatch")
    close_timeout_ms: float = Field(2000.0, gt=0, le=60000, description="bound of the stop action and disconnect")
    seed_key: SeedKeySection | None = None

    @field_validator("neutral")
    @classmethod
    def _neutral(cls, v: float | str) -> float | str:
        if isinstance(v, str):
            if not v.strip():
                raise ValueError("a VALUE characteristic name, or a number")
        elif not (math.isfinite(v) and v > 0):
            raise ValueError("must be a positive number (1.0: the nominal injector)")
        return v


class XcpInputSpec(Strict):
    """The ``[inputs.X]`` keys of an input read over XCP (a mixin of :class:`railcal.config.InputSpec`).

    The value is converted from ``unit`` (default: the MEASUREMENT's unit in the A2L) to SI and
    checked against the same plausibility bounds as a DBC signal (``min``/``max``/``max_rate_per_s``,
    default :data:`railcal.config.INPUTS`).
    """

    a2l_measurement: str | None = Field(None, description="A2L MEASUREMENT read over XCP (instead of message+signal)")
    mode: Literal["daq", "poll"] = Field("daq", description="DAQ on an ECU event, or polling by SHORT_UPLOAD")
    event: int | str | None = Field(None, description="daq: event number, name or short name; default: the A2L's default event")
    poll_ms: float = Field(20.0, gt=0, le=60000, description="poll: period")

    @model_validator(mode="after")
    def _xcp_keys(self) -> "XcpInputSpec":
        # judged by value, not by presence: a model_dump() of a valid spec validates again
        default_poll = type(self).model_fields["poll_ms"].default
        if self.a2l_measurement is None:
            extra = [k for k, off in (("mode", self.mode != "daq"), ("event", self.event is not None),
                                      ("poll_ms", self.poll_ms != default_poll)) if off]
            if extra:
                raise ValueError(f"{', '.join(extra)}: only for an input with a2l_measurement")
        elif self.mode == "poll" and self.event is not None:
            raise ValueError("event only applies to mode = 'daq'")
        elif self.mode == "daq" and self.poll_ms != default_poll:
            raise ValueError("poll_ms only applies to mode = 'poll'")
        return self


def input_source(spec: Any) -> str:
    """Which source an input spec names: ``"dbc"`` (message + signal), ``"value"`` or ``"xcp"``.

    This is the rule :class:`railcal.config.InputSpec` validates with.

    :raises ValueError: none or several sources, a message without signal, a non-finite value.
    """
    mapped = spec.message is not None or spec.signal is not None
    if mapped and (spec.message is None or spec.signal is None):
        raise ValueError("give both message and signal")
    xcp = getattr(spec, "a2l_measurement", None) is not None
    kinds = [k for k, on in (("dbc", mapped), ("value", spec.value is not None), ("xcp", xcp)) if on]
    if len(kinds) > 1:
        raise ValueError(f"give one of message+signal, a fixed value or a2l_measurement, not both "
                         f"(got {' and '.join(kinds)})")
    if not kinds:
        raise ValueError("give message+signal, a fixed value or a2l_measurement (none given)")
    if spec.value is not None and not math.isfinite(spec.value):
        raise ValueError("value must be finite")
    return kinds[0]


# --------------------------------------------------------------------------- files and plug-ins

def a2l_path(section: XcpSection, base_dir: Path | None = None) -> Path:
    """The A2L file: ``builtin:NAME`` from the shipped ``dbc/``, else relative to ``base_dir``."""
    return resolve(section.a2l, base_dir)


def load_a2l(section: XcpSection, base_dir: Path | None = None) -> "A2l":
    """Parse the section's A2L.

    :raises ConfigError: ``output.xcp.a2l: <file>: <reason>``.
    """
    from railcal.xcp.a2l import A2l
    from railcal.xcp.errors import A2lError

    try:
        return A2l(a2l_path(section, base_dir))
    except A2lError as e:
        raise ConfigError(f"output.xcp.a2l: {e}") from None


def load_seed_key(section: SeedKeySection, base_dir: Path | None = None) -> Callable[[int, bytes], bytes]:
    """The ``(resource, seed) -> key`` function pyxcp calls to unlock a resource.

    :raises ConfigError: the function cannot be imported, or the library file does not exist.
    """
    if section.python is not None:
        return _import_callable(section.python, base_dir)
    lib = Path(section.library)  # type: ignore[arg-type]
    if not lib.is_absolute() and base_dir is not None:
        lib = base_dir / lib
    if not lib.is_file():
        raise ConfigError(f"output.xcp.seed_key.library: {lib}: no such file")
    return LibrarySeedKey(lib, section.same_bit_width, section.loader)


def _import_callable(ref: str, base_dir: Path | None) -> Callable[[int, bytes], bytes]:
    where, _, name = ref.rpartition(":")
    key = "output.xcp.seed_key.python"
    try:
        if where.endswith(".py"):
            path = Path(where)
            if not path.is_absolute() and base_dir is not None:
                path = base_dir / path
            spec = importlib.util.spec_from_file_location(f"railcal_seed_key_{path.stem}", path)
            if spec is None or spec.loader is None or not path.is_file():
                raise ConfigError(f"{key}: {path}: no such file")
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        else:
            module = importlib.import_module(where)
    except ConfigError:
        raise
    except Exception as e:  # the plug-in's own import error, of any kind: reported, never a traceback
        raise ConfigError(f"{key}: cannot import {where!r}: {type(e).__name__}: {e}") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ConfigError(f"{key}: {where!r} has no function {name!r}")
    return fn


class LibrarySeedKey:
    """A seed & key library (ASAM ``XCP_ComputeKeyFromSeed``) called through pyxcp's ``dllif.getKey``.

    :param path: the library.
    :param same_bit_width: load it in this process with ctypes; False: run pyxcp's loader executable.
    :param loader: a loader executable of the bench's own instead of pyxcp's ``asamkeydll``.
    """

    def __init__(self, path: Path, same_bit_width: bool = True, loader: str | None = None) -> None:
        self.path, self.same_bit_width, self.loader = path, same_bit_width, loader
        self.__name__ = f"seed_key[{path.name}]"  # pyxcp logs the function's name

    def __call__(self, resource: int, seed: bytes) -> bytes:
        from railcal.xcp import master as _master  # noqa: F401 - imports pyxcp with railcal's guards
        from pyxcp.dllif import SeedNKeyResult, getKey

        from railcal.xcp.errors import XcpLockedError

        code, key = getKey(logging.getLogger("pyxcp.dllif"), self.loader, str(self.path), int(resource), bytes(seed),
                           self.same_bit_width)
        if code != SeedNKeyResult.ACK or key is None:
            try:
                name = SeedNKeyResult(code).name
            except ValueError:
                name = str(code)
            raise XcpLockedError("ERR_ACCESS_LOCKED", "UNLOCK", f"seed & key library {self.path.name}: {name}")
        return bytes(key)


# --------------------------------------------------------------------------- cells of a map

def axis_role(axis: "Axis") -> tuple[str, Callable[[float], float]] | None:
    """``("speed", to_rpm)`` or ``("fuel", to_mg)`` by the axis's unit; None if it is neither."""
    from railcal.codec.units import lookup

    try:
        dim, conv = lookup(axis.conversion.unit or "")
    except ConfigError:
        return None
    if dim == "speed":
        return "speed", conv
    if dim == "mass":
        return "fuel", lambda v: conv(v) * 1e6
    return None


def expected_edges(c: "Characteristic", breakpoints) -> tuple[list[float], list[float]]:
    """``(speed_edges_rpm, fuel_edges_mg)`` of ``[cells]`` for a CURVE/MAP with these breakpoints
    (the midpoints, see the module docstring); ``([], [])`` for a VALUE.

    :param breakpoints: one array per axis, physical, as :meth:`railcal.xcp.master.XcpMaster.read_axes` gives.
    :raises ConfigError: an axis is neither a speed nor a fuel mass, or a MAP's X axis is not the speed.
    """
    from railcal.xcp.a2l import edges_from_breakpoints

    speed: list[float] = []
    fuel: list[float] = []
    roles = [axis_role(ax) for ax in c.axes]
    for k, (ax, role) in enumerate(zip(c.axes, roles)):
        if role is None:
            raise ConfigError(f"output.xcp.characteristic: {c.name} axis {'XY'[k]} ({ax.input_quantity}) has unit "
                              f"{ax.conversion.unit!r}: neither an engine speed nor a fuel mass")
    if len(roles) == 2 and [r[0] for r in roles] != ["speed", "fuel"]:  # type: ignore[index]
        raise ConfigError(f"output.xcp.characteristic: {c.name}: railcal's cells need X = engine speed and "
                          f"Y = fuel demand (the A2L has X = {roles[0][0]}, Y = {roles[1][0]})")  # type: ignore[index]
    for (role, conv), bp in zip(roles, breakpoints):  # type: ignore[misc]
        try:
            edges = edges_from_breakpoints([conv(float(b)) for b in bp])
        except ValueError as e:
            raise ConfigError(f"output.xcp.characteristic: {c.name}: {e}") from None
        if role == "speed":
            speed = edges
        else:
            fuel = edges
    return speed, fuel


def edges_problems(c: "Characteristic", cells, breakpoints=None) -> list[str]:
    """What is wrong with ``[cells]`` for the characteristic (empty: they fit).

    :param cells: ``speed_edges_rpm`` and ``fuel_edges_mg`` (a :class:`railcal.config.CellsSection`).
    :param breakpoints: the axes' breakpoints if known (FIX_AXIS: from the A2L when None).
    """
    have = (list(cells.speed_edges_rpm), list(cells.fuel_edges_mg))
    if c.kind == "VALUE":
        return []  # one value: it carries the current cell's theta
    try:
        roles = [axis_role(ax) for ax in c.axes]
        if breakpoints is None and all(ax.kind == "FIX_AXIS" for ax in c.axes):
            breakpoints = [ax.breakpoints() for ax in c.axes]
        if breakpoints is not None:
            want = expected_edges(c, breakpoints)
        else:
            expected_edges(c, [[float(k) for k in range(ax.count)] for ax in c.axes])  # roles and order only
            want = None
    except ConfigError as e:
        return [str(e)]
    if want is not None:
        ok = all(len(h) == len(w) and all(abs(a - b) <= 1e-6 * max(1.0, abs(b)) for a, b in zip(h, w))
                 for h, w in zip(have, want))
        if ok:
            return []
        return [f"cells: {c.name} has breakpoints {_fmt_bp(breakpoints)}; its cells need speed_edges_rpm = "
                f"{_fmt(want[0])} and fuel_edges_mg = {_fmt(want[1])} (the midpoints), [cells] has "
                f"{_fmt(have[0])} and {_fmt(have[1])}"]
    counts = {"speed": 0, "fuel": 0}
    for ax, role in zip(c.axes, roles):
        counts[role[0]] = ax.count - 1  # type: ignore[index]
    if (len(have[0]), len(have[1])) == (counts["speed"], counts["fuel"]):
        return []
    names = ", ".join(f"{ax.name or ax.input_quantity}" for ax in c.axes)
    return [f"cells: {c.name} has {' x '.join(str(ax.count) for ax in c.axes)} breakpoints ({names}, in ECU "
            f"memory: compared with [cells] at each connect); [cells] needs {counts['speed']} speed_edges_rpm and "
            f"{counts['fuel']} fuel_edges_mg (the midpoints between breakpoints), it has {len(have[0])} and "
            f"{len(have[1])}"]


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:g}" for x in v) + "]"


def _fmt_bp(bps) -> str:
    return " x ".join(_fmt(b) for b in bps)


# --------------------------------------------------------------------------- check-config

def check_xcp_config(section: XcpSection | None, a2l: "A2l", cells, inputs: Mapping[str, Any] | None = None, *,
                     theta_bounds: tuple[float, float] | None = None, route: str = "xcp",
                     base_dir: Path | None = None) -> list[str]:
    """Everything ``check-config`` verifies on the A2L side; one ``key: reason`` line per problem.

    :param section: ``[output.xcp]`` (its characteristic is checked when ``route == "xcp"``).
    :param a2l: the parsed A2L (:func:`load_a2l`).
    :param cells: ``[cells]`` (:class:`railcal.config.CellsSection`).
    :param inputs: ``[inputs]``; those with ``a2l_measurement`` are checked.
    :param theta_bounds: ``(learning.theta_min, learning.theta_max)``: must lie within the limits.
    :param route: ``output.route``; the characteristic is only checked on the XCP route.
    :returns: an empty list when the configuration fits the A2L.
    """
    from railcal.xcp.errors import A2lError

    problems: list[str] = []
    try:
        ids = a2l.can
        if not ids.master_id or not ids.slave_id:
            problems.append("output.xcp.a2l: XCP_ON_CAN has a zero CAN_ID_MASTER or CAN_ID_SLAVE")
    except A2lError as e:
        problems.append(f"output.xcp.a2l: {e} (railcal takes the XCP CAN identifiers from it)")
    if section is not None and route == "xcp":
        problems += _characteristic_problems(section, a2l, cells, theta_bounds)
    if section is not None and section.seed_key is not None:
        try:
            load_seed_key(section.seed_key, base_dir)
        except ConfigError as e:
            problems.append(str(e))
    for name, spec in (inputs or {}).items():
        if getattr(spec, "a2l_measurement", None) is not None:
            problems += _input_problems(name, spec, a2l)
    return problems


def _characteristic_problems(section: XcpSection, a2l: "A2l", cells, bounds) -> list[str]:
    from railcal.xcp.errors import A2lError

    key = "output.xcp.characteristic"
    try:
        c = a2l.characteristic(section.characteristic)
    except A2lError as e:
        known = ", ".join(a2l.names("CHARACTERISTIC"))
        return [f"{key}: {e} (CHARACTERISTICs: {known})"]
    out = []
    if c.read_only:
        out.append(f"{key}: {c.name} is READ_ONLY")
    seg = segment_of(a2l, c.address, c.size)
    if seg is None:
        out.append(f"{key}: {c.name} at 0x{c.address:X} ({c.size} bytes) is not inside one MEMORY_SEGMENT")
    else:
        if not seg.writable:
            out.append(f"{key}: {c.name} lies in MEMORY_SEGMENT {seg.name} ({seg.memory}), which XCP cannot write")
        if section.on_stop == "reference_page" and reference_page(seg) is None:
            out.append(f"output.xcp.on_stop: 'reference_page' needs pages on MEMORY_SEGMENT {seg.name} "
                       f"(an IF_DATA XCP SEGMENT with a page XCP does not write); use 'neutral'")
    if bounds is not None:
        lo, hi = bounds
        if lo < c.lower - 1e-12 or hi > c.upper + 1e-12:
            out.append(f"learning.theta_min/theta_max [{lo:g}, {hi:g}] are outside {c.name}'s limits "
                       f"[{c.lower:g}, {c.upper:g}]")
    if isinstance(section.neutral, str):
        try:
            n = a2l.characteristic(section.neutral)
            if n.kind != "VALUE":
                out.append(f"output.xcp.neutral: {n.name} is a {n.kind}, need a VALUE")
        except A2lError as e:
            out.append(f"output.xcp.neutral: {e}")
    else:
        try:
            c.encode(section.neutral)
        except A2lError as e:
            out.append(f"output.xcp.neutral: {e}")
    if section.cycle_ref_characteristic is not None:
        k = "output.xcp.cycle_ref_characteristic"
        try:
            r = a2l.characteristic(section.cycle_ref_characteristic)
        except A2lError as e:
            out.append(f"{k}: {e}")
        else:
            if r.kind != "VALUE" or r.encoding.is_float or r.read_only:
                out.append(f"{k}: {r.name} must be a writable integer VALUE (is {r.kind} {r.encoding.datatype}"
                           f"{', READ_ONLY' if r.read_only else ''})")
            elif r.upper < 1:
                out.append(f"{k}: {r.name} holds at most {r.upper:g}")
    out += edges_problems(c, cells)
    return out


def _input_problems(name: str, spec: Any, a2l: "A2l") -> list[str]:
    from railcal.codec.units import to_si
    from railcal.config import INPUTS
    from railcal.xcp.errors import A2lError

    key = f"inputs.{name}.a2l_measurement"
    try:
        m = a2l.measurement(spec.a2l_measurement)
    except A2lError as e:
        return [f"{key}: {e}"]
    out = []
    dim = INPUTS[name][0] if name in INPUTS else None
    if dim is not None:
        try:
            to_si(input_unit(name, spec, m), dim, spec.relative, spec.ambient_pa)
        except ConfigError as e:
            out.append(f"inputs.{name}.unit: A2L MEASUREMENT {m.name}: {e}")
    if name in COUNT_INPUTS and m.encoding.is_float:
        out.append(f"{key}: {m.name} is {m.encoding.datatype}; {name} needs an integer data type")
    if spec.mode == "daq":
        try:
            ev = daq_event(spec, m, a2l)
        except A2lError as e:
            out.append(f"inputs.{name}.event: {e}")
        except ConfigError as e:
            out.append(str(e))
        else:
            if m.events and ev.number not in m.events:
                out.append(f"inputs.{name}.event: {m.name} allows DAQ on events {list(m.events)}, not "
                           f"{ev.short_name} ({ev.number})")
    return out


# --------------------------------------------------------------------------- shared with the route and source

def input_unit(name: str, spec: Any, m) -> str:
    """The unit an XCP input's physical value is in: the spec's ``unit``, else the MEASUREMENT's.

    The A2L's dimensionless ``"-"`` counts as a count for counter inputs and as a ratio otherwise;
    a lambda input (``quantity = "lambda"``) without unit is dimensionless.
    """
    from railcal.config import INPUTS

    unit = spec.unit if spec.unit is not None else (m.unit or "")
    dim = INPUTS[name][0] if name in INPUTS else None
    if dim == "count" and unit.strip() == "-":
        unit = ""
    if name == "exhaust_o2" and getattr(spec, "quantity", None) == "lambda" and unit in ("", "-"):
        unit = "-"
    return unit


def daq_event(spec: Any, m, a2l: "A2l"):
    """The DAQ event of an input: ``spec.event``, else the MEASUREMENT's (first) default event.

    :raises A2lNotFoundError: no such event.
    :raises ConfigError: no event given and the A2L names no default.
    """
    if spec.event is not None:
        return a2l.event(spec.event)
    if m.default_events:
        return a2l.event(m.default_events[0])
    raise ConfigError(f"inputs: {m.name} has no DEFAULT_EVENT_LIST in the A2L; give its event")


def segment_of(a2l: "A2l", address: int, size: int):
    """The MEMORY_SEGMENT holding ``[address, address + size)``, or None."""
    for seg in a2l.segments:
        if seg.contains(address, size):
            return seg
    return None


def working_page(seg) -> int | None:
    """The page railcal writes: the segment's first XCP-writable page (None: no pages)."""
    return next((p.number for p in seg.pages if p.xcp_writable), None) if seg.pages else None


def reference_page(seg) -> int | None:
    """The page ``on_stop = "reference_page"`` switches the ECU to: the first page XCP cannot write,
    else the first page other than the working page (None: the segment has no second page)."""
    if len(seg.pages) < 2:
        return None
    ro = next((p.number for p in seg.pages if not p.xcp_writable), None)
    if ro is not None:
        return ro
    wp = working_page(seg)
    return next(p.number for p in seg.pages if p.number != wp)
