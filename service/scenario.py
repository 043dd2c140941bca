"""Simulation scenarios as data: an engine, a schedule of operating points, the real and model
injectors, rail-pressure waves, measurement faults and the calibrator settings (TOML).

Shipped scenarios live in ``railcal/scenarios/*.toml`` and are addressed by name
(``paper-case1``); any other value is read as a file path.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from railcal.errors import ConfigError
from railcal.numerics.cells import cell_index
from railcal.numerics.plant import RailPressure, RailWave
from railcal.settings import (
    EngineSection,
    Fraction,
    InjectorSection,
    LearningSection,
    PosFloat,
    Strict,
    load_toml_model,
)

MEASURED_SIGNALS = ("intake_pressure", "intake_temp", "exhaust_pressure", "exhaust_temp", "intake_o2", "speed")


class OperatingPoint(Strict):
    """One steady operating point held for ``cycles`` engine cycles (0 = until the end)."""

    cycles: int = Field(0, ge=0)
    speed_rpm: float = Field(gt=100, lt=10000)
    intake_pressure_pa: float = Field(gt=2e4, lt=1e6, description="MAP, absolute")
    intake_temp_k: float = Field(gt=200, lt=500)
    exhaust_pressure_pa: float = Field(gt=2e4, lt=1e6, description="absolute")
    exhaust_temp_k: float = Field(gt=250, lt=1400)
    volumetric_efficiency: float = Field(gt=0, le=1)
    egr_fraction: Fraction = 0.0
    desired_fuel_mg: float = Field(ge=0, lt=500, description="per cylinder per cycle; 0 = fuel cut-off (overrun)")
    rail_pressure_pa: float = Field(gt=1e6, lt=4e8, description="true mean rail pressure")


class WaveSection(Strict):
    amplitude_pa: float = Field(ge=0, lt=2e8)
    frequency_hz: float = Field(ge=0, lt=10000)
    phase_rad: float = 0.0


class RailSection(Strict):
    """True rail-pressure disturbances and the rail sensor's error."""

    sensor_offset_pa: float = Field(0.0, description="rail sensor reading minus true mean")
    cyl_pressure_pa: float = Field(6e6, ge=0, description="true in-cylinder pressure at injection")
    waves: list[WaveSection] = []

    def to_rail(self, mean_pa: float) -> RailPressure:
        return RailPressure(mean_pa, tuple(RailWave(w.amplitude_pa, w.frequency_hz, w.phase_rad) for w in self.waves))


class SignalFault(Strict):
    """Bias (in the signal's SI unit) and white-noise sigma added to what the calibrator receives."""

    bias: float = 0.0
    noise_sigma: float = Field(0.0, ge=0)


class LambdaSensorSection(Strict):
    """Dynamics and errors of the exhaust O2 (lambda) sensor, in O2 mass fraction."""

    delay_cycles: int = Field(0, ge=0, le=50)
    lag_s: float = Field(0.0, ge=0, le=5)
    bias: float = 0.0
    noise_sigma: float = Field(0.0, ge=0, lt=0.05)


class CalibratorSection(LearningSection):
    """Calibrator settings of a simulation: the learning law plus what the calibrator assumes."""

    sensor_delay_cycles: int | None = Field(None, ge=0, description="assumed lambda delay; None = the true one")
    sensor_lag_s: float | None = Field(None, ge=0, description="assumed lambda lag; None = the true one")
    theta_min: float = Field(0.3, gt=0, le=1)
    theta_max: float = Field(3.0, ge=1, le=10)
    resume_cycles: int = Field(10, ge=0, description="cycles after a fuel cut or point change before learning resumes")
    speed_edges_rpm: list[float] = Field([], description="operating-point cells: speed edges")
    fuel_edges_mg: list[float] = Field([], description="operating-point cells: fuel-demand edges")

    def cell_of(self, speed_rpm: float, fuel_mg: float) -> int:
        return cell_index(self.speed_edges_rpm, self.fuel_edges_mg, speed_rpm, fuel_mg)


class Scenario(Strict):
    """A closed-loop simulation case (SPEC sections 8, 9)."""

    name: str
    description: str = ""
    cycles: int = Field(1500, ge=1, le=10_000_000)
    seed: int = 1
    engine: EngineSection = EngineSection()
    points: list[OperatingPoint] = Field(min_length=1)
    real_injector: InjectorSection
    model_injector: InjectorSection
    rail: RailSection = RailSection()
    measurement: dict[Literal[MEASURED_SIGNALS], SignalFault] = {}  # type: ignore[valid-type]
    lambda_sensor: LambdaSensorSection = LambdaSensorSection()
    calibrator: CalibratorSection = CalibratorSection()

    @model_validator(mode="after")
    def _schedule(self) -> "Scenario":
        if any(p.cycles == 0 for p in self.points[:-1]):
            raise ValueError("points: only the last operating point may have cycles = 0 (until the end)")
        for i, p in enumerate(self.points):
            if p.rail_pressure_pa + self.rail.sensor_offset_pa <= self.calibrator.cyl_pressure_pa:
                raise ValueError(f"points.{i}.rail_pressure_pa: the sensed rail pressure must exceed "
                                 "calibrator.cyl_pressure_pa (injection needs dP > 0)")
            if p.rail_pressure_pa <= self.rail.cyl_pressure_pa:
                raise ValueError(f"points.{i}.rail_pressure_pa: must exceed rail.cyl_pressure_pa (dP > 0)")
        return self

    def fault(self, signal: str) -> SignalFault:
        return self.measurement.get(signal, SignalFault())


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped with railcal."""
    files = resources.files("railcal.scenarios")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name, or a scenario TOML file by path.

    :raises ConfigError: unknown name, unreadable file, or invalid content (key and reason named).
    """
    text = str(name_or_path)
    if text in shipped_scenarios():
        res = resources.files("railcal.scenarios") / f"{text}.toml"
        return load_toml_model(Scenario, f"{text}.toml", res.read_text())
    path = Path(text)
    if not path.exists():
        raise ConfigError(f"{text}: no such scenario file, and not a shipped scenario ({', '.join(shipped_scenarios())})")
    return load_toml_model(Scenario, path)
