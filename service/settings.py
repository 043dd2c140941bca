"""Configuration sections shared by scenarios and the daemon (pydantic, strict: unknown keys are errors).

The calibrator is described once: ``[learning]``, ``[guard]``, ``[cells]`` and ``[model]`` are these
models in a daemon configuration (:class:`railcal.config.DaemonConfig`) and in a simulation scenario
(:class:`railcal.scenario.Scenario`) alike, with the same defaults and the same validation.

Keys carry their unit in the name where a reader could doubt it (``_pa``, ``_k``, ``_m3``, ``_mg``);
the numerics get SI values through the ``to_*`` helpers.
"""

from __future__ import annotations

import math
import os
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from railcal.errors import ConfigError
from railcal.numerics.cells import cell_index
from railcal.numerics.eilc import EilcSettings
from railcal.numerics.geometry import EngineGeometry
from railcal.numerics.injector import Injector

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]


def _backoff(v: tuple[float, float]) -> tuple[float, float]:
    lo, hi = v
    if not (0.01 <= lo <= hi <= 600):
        raise ValueError("must be [first, longest] with 0.01 <= first <= longest <= 600 s")
    return v


Backoff = Annotated[tuple[float, float], AfterValidator(_backoff)]
"""[first, longest] wait between reconnect attempts, s (a first wait of 0 would spin)."""
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


def _diagnostic_band(v: float | tuple[float, float]) -> float | tuple[float, float]:
    lo, hi = (1.0 - v, 1.0 + v) if isinstance(v, (int, float)) else v
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < 1 < hi):
        raise ValueError("must be [low, high] with 0 < low < 1 < high, or a number x in (0, 1) for [1 - x, 1 + x]")
    return v


def _plain_types(annotation: Any) -> set[type]:
    """The classes an annotation admits at its top level (``bool | None`` -> {bool, NoneType})."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return {a for a in typing.get_args(annotation) if isinstance(a, type)}
    return {annotation} if isinstance(annotation, type) else set()


class Strict(BaseModel):
    """Base: unknown keys are errors, values are validated on assignment, NaN is refused, and a
    boolean key takes only a boolean (pydantic's lax mode would read ``"yes"``, ``"off"`` or ``1``
    as one), a number key never a boolean."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _strict_bools(cls, v: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is None or v is None:
            return v
        kinds = _plain_types(field.annotation)
        if bool in kinds and not isinstance(v, bool):
            raise ValueError(f"must be true or false (a TOML boolean), got {v!r}")
        if isinstance(v, bool) and bool not in kinds and kinds & {int, float}:
            raise ValueError(f"must be a number, got the boolean {str(v).lower()}")
        return v


class EngineSection(Strict):
    """Engine geometry and valve events (SPEC 9 / appendix A defaults: 6.4 L V8 diesel)."""

    cylinders: int = Field(8, ge=1, le=24)
    bore_m: PosFloat = 0.098
    stroke_m: PosFloat = 0.106
    conrod_m: PosFloat = 0.170
    compression_ratio: float = Field(17.5, gt=1, le=40)
    ivo_deg: float = Field(-6.0, description="intake valve opening, crank deg after gas-exchange TDC")
    evc_deg: float = Field(18.0, description="exhaust valve closing, crank deg after gas-exchange TDC")
    ivc_deg: float = Field(215.0, gt=90, lt=360, description="intake valve closing, crank deg")
    overlap_area_ratio: float = Field(0.010, gt=0, le=0.5)
    exhaust_manifold_volume_m3: PosFloat = 2.5e-3
    intake_manifold_volume_m3: PosFloat = 4.0e-3
    exhaust_events_per_step: int = Field(1, ge=1, le=24)

    @model_validator(mode="after")
    def _overlap(self) -> "EngineSection":
        if not self.ivo_deg < self.evc_deg:
            raise ValueError("ivo_deg must be before evc_deg (the valve overlap)")
        if 2 * self.conrod_m <= self.stroke_m:
            raise ValueError("conrod_m must exceed half the stroke")
        return self

    def to_geometry(self) -> EngineGeometry:
        return EngineGeometry(
            n_cyl=self.cylinders, bore_m=self.bore_m, stroke_m=self.stroke_m, conrod_m=self.conrod_m,
            compression_ratio=self.compression_ratio, ivo_deg=self.ivo_deg, evc_deg=self.evc_deg,
            ivc_deg=self.ivc_deg, overlap_area_ratio=self.overlap_area_ratio,
            exhaust_manifold_volume_m3=self.exhaust_manifold_volume_m3,
            intake_manifold_volume_m3=self.intake_manifold_volume_m3,
            exhaust_events_per_step=self.exhaust_events_per_step,
        )


class InjectorSection(Strict):
    """Orifice injector data of eq (31)."""

    discharge_coefficient: float = Field(gt=0, le=1.5)
    area_m2: float = Field(gt=0, lt=1e-5)
    fuel_density_kg_m3: float = Field(gt=500, lt=1200)

    def to_injector(self) -> Injector:
        return Injector(self.discharge_coefficient, self.area_m2, self.fuel_density_kg_m3)


class LearningSection(Strict):
    """The EILC law (eq 39) and its safety limits."""

    gains: tuple[float, float] | Literal["auto"] = Field(
        (-1.2, -1.2), description="(L, K) of eq 39, or 'auto' to design them from criterion (54)")
    cycles_per_iteration: int = Field(10, ge=1, le=1000)
    lead: int | Literal["auto"] = Field(
        1, description="error lead in cycles (>= 1); 'auto' = 1 + the lambda transport delay (SPEC 6.7), in the "
        "daemon plus the measured latch delay (the ECU's echo with its cycle reference; hysteresis, logged)")
    theta_min: float = Field(0.8, gt=0, le=1)
    theta_max: float = Field(1.25, ge=1, le=10)
    max_step_per_iteration: float = Field(0.05, gt=0, description="largest |theta(k) - theta(k-N)|")
    initial_errors: Literal["recorded", "zeros"] = Field(
        "recorded", description="errors before the first learning: recorded (SPEC 5), or zeros")
    closure: Literal["eq5", "eq30"] = "eq5"
    cyl_pressure_pa: float = Field(6e6, ge=0, lt=5e7, description="estimate of in-cylinder pressure at injection "
                                   "(the dP of the energising time, eq 32, where railcal computes it: the simulations)")
    o2_noise_sigma: float = Field(0.001, ge=0, lt=0.05, description="exhaust O2 sensor noise for gains='auto'")
    fuel_noise_budget_mg: float = Field(0.25, gt=0, description="cycle-mean fuel RMS budget for gains='auto'")
    overrun_adaptation: bool = Field(False, description="learn O2 sensor offsets during fuel cut-off")
    overrun_max_offset: float = Field(0.03, gt=0, le=0.1, description="plausible O2 offset, mass fraction")
    diagnostic: bool = Field(True, description="freeze learning on an implausible correction")
    diagnostic_limit: Annotated[float | tuple[float, float], AfterValidator(_diagnostic_band)] = Field(
        (0.82, 1.23), description="plausible learned mean theta [low, high] (honest injectors settle in "
        "[0.85, 1.20]; paper case 2's sensor bias heads to 0.73), or x for [1 - x, 1 + x]")
    diagnostic_debounce_cycles: int = Field(20, ge=1)
    allow_outside_criterion: bool = Field(
        False, description="accept fixed gains that violate criterion (54') where learning can run (3 x 3 operating "
        "points per cell, railcal.daemon.preflight.check_points): a warning instead of exit 2 in check-config and "
        "at the daemon's start")

    @field_validator("gains")
    @classmethod
    def _gains(cls, v):
        if v != "auto" and not all(math.isfinite(x) for x in v):
            raise ValueError("gains must be finite")
        if v != "auto" and v[0] >= 0:
            raise ValueError("L (the first gain) must be negative: more theta means less fuel, more O2 (SPEC 5)")
        return v

    @model_validator(mode="after")
    def _lead(self) -> "LearningSection":
        if not self.theta_min < self.theta_max:
            raise ValueError(f"theta_min ({self.theta_min:g}) must be below theta_max ({self.theta_max:g}): "
                             "equal bounds leave nothing to learn")
        if self.lead != "auto" and not 1 <= self.lead <= self.cycles_per_iteration:
            raise ValueError("lead must be in 1..cycles_per_iteration, or 'auto'")
        return self

    def resolved_lead(self, sensor_delay_cycles: int) -> int:
        """The lead in cycles: as configured, or 1 + the lambda transport delay for 'auto'."""
        lead = 1 + sensor_delay_cycles if self.lead == "auto" else self.lead
        return min(max(lead, 1), self.cycles_per_iteration)

    def eilc_settings(self, gains: tuple[float, float] | None = None, sensor_delay_cycles: int = 0) -> EilcSettings:
        """EILC settings; ``gains`` overrides the configured (or designed, for 'auto') gains."""
        l, k = gains if gains is not None else (self.gains if self.gains != "auto" else (-1.2, -1.2))
        return EilcSettings(
            learning_gain=l, compensation_gain=k, cycles_per_iteration=self.cycles_per_iteration,
            lead=self.resolved_lead(sensor_delay_cycles), theta_min=self.theta_min, theta_max=self.theta_max,
            max_step_per_iteration=self.max_step_per_iteration,
        )


class ModelSection(Strict):
    """Calibration data of the O2 model that is not a bus signal."""

    volumetric_efficiency: float = Field(0.92, gt=0, le=1)
    sensor_delay_cycles: int = Field(0, ge=0, le=50, description="lambda transport delay put into the prediction")
    sensor_lag_s: float = Field(0.0, ge=0, le=5, description="lambda first-order lag put into the prediction")


class GuardSection(Strict):
    """Conditions under which learning runs (otherwise theta is held).

    Counted in engine cycles seen by the calibrator ("samples"): the steady detector needs
    ``steady_window`` samples within the bands; a cycle is *good* when every condition holds;
    learning starts after more than ``activation_cycles`` consecutive good cycles and, after any
    freeze, resumes after more than ``resume_cycles`` (railcal.daemon.guard.WarmUp).
    """

    activation_cycles: int = Field(110, ge=0, description="valid cycles after start before learning")
    resume_cycles: int = Field(10, ge=0, description="valid cycles after a freeze before learning resumes")
    steady_window: int = Field(10, ge=1, le=1000, description="cycles over which steadiness is judged")
    speed_band_rpm: float = Field(50.0, gt=0)
    fuel_band_mg: float = Field(1.0, gt=0)
    lambda_min: float = Field(1.15, ge=1.0, description="learning needs a lean mixture")
    fuel_min_mg: float = Field(1.0, ge=0, description="below this: fuel cut-off, no learning")


MAX_CELLS = 256
"""Largest cell grid, (speed edges + 1) x (fuel edges + 1): the bench frame's 8-bit ``RC_Theta.Cell``
numbers 0..255, and the learned state stays small: at most 256 x cycles_per_iteration (<= 1000)
pattern values, one state generation (railcal.daemon.state.encode_state) 6.5 MB at the largest,
75 kB at N = 10."""


class CellsSection(Strict):
    """Operating-point cells, each with its own learned theta (one cell by default).

    At most :data:`MAX_CELLS` (256) cells, (speed edges + 1) x (fuel edges + 1), e.g. 15 x 15 edges;
    a state generation then stays below 6.5 MB.
    """

    speed_edges_rpm: list[float] = []
    fuel_edges_mg: list[float] = []

    @field_validator("speed_edges_rpm", "fuel_edges_mg")
    @classmethod
    def _sorted(cls, v: list[float]) -> list[float]:
        if len(v) >= MAX_CELLS:
            raise ValueError(f"{len(v)} edges: at most {MAX_CELLS - 1} (the grid has at most {MAX_CELLS} cells)")
        if any(b <= a for a, b in zip(v, v[1:])):
            raise ValueError("edges must be strictly increasing")
        return v

    @model_validator(mode="after")
    def _size(self) -> "CellsSection":
        if self.count > MAX_CELLS:
            raise ValueError(f"{len(self.speed_edges_rpm) + 1} x {len(self.fuel_edges_mg) + 1} = {self.count} cells: "
                             f"at most {MAX_CELLS} (RC_Theta.Cell is 8 bits; each cell's pattern is saved in the "
                             "state)")
        return self

    @property
    def count(self) -> int:
        return (len(self.speed_edges_rpm) + 1) * (len(self.fuel_edges_mg) + 1)

    def cell_of(self, speed_rpm: float, fuel_mg: float) -> int:
        """The cell of an operating point (:func:`railcal.numerics.cells.cell_index`)."""
        return cell_index(self.speed_edges_rpm, self.fuel_edges_mg, speed_rpm, fuel_mg)


M = TypeVar("M", bound=BaseModel)


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line per problem: ``source: key.path: reason``."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key is missing"
        lines.append(f"{source}: {loc}: {msg}")
    return "\n".join(lines)


def read_toml(path: str | Path, text: str | None = None) -> dict[str, Any]:
    """Parse a TOML file (or ``text``, read from ``path``); every way reading it can fail becomes a
    :class:`ConfigError` ``path: reason`` (missing, a directory, no permission, not UTF-8, nested too
    deeply for the parser, TOML syntax, any other I/O error).
    """
    path = Path(path)
    try:
        if text is None:
            with open(path, "rb") as f:  # TOML is UTF-8 whatever the locale: decode strictly here
                data = f.read()
            text = data.decode("utf-8")
        return tomllib.loads(text)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except PermissionError:
        raise ConfigError(f"{path}: permission denied (reading it as uid {os.getuid()})") from None
    except UnicodeDecodeError as exc:
        byte = exc.object[exc.start:exc.start + 1].hex() if isinstance(exc.object, (bytes, bytearray)) else "?"
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{byte} at offset {exc.start})") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to read (arrays or tables within each other)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None


def load_toml_model(model: type[M], path: str | Path, text: str | None = None) -> M:
    """Read a TOML file into ``model``; any problem becomes a :class:`ConfigError` naming key and reason
    (reading: :func:`read_toml`; content: one ``path: key.path: reason`` line per problem)."""
    raw = read_toml(path, text)
    try:
        return model.model_validate(raw)
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to validate") from None
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path))) from None
