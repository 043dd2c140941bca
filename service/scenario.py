"""Simulation scenarios as data: an engine, a schedule of operating points, the real and model
injectors, rail-pressure waves, measurement faults, and the calibrator in the daemon's own sections
(TOML).

Shipped scenarios live in ``railcal/scenarios/*.toml`` and are addressed by name
(``paper-case1``); any other value is read as a file path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from railcal.errors import ConfigError
from railcal.numerics.plant import RailPressure, RailWave
from railcal.settings import (
    CellsSection,
    EngineSection,
    Fraction,
    GuardSection,
    InjectorSection,
    LearningSection,
    ModelSection,
    Strict,
    format_validation_error,
    load_toml_model,
)
from railcal.shipped import shipped_file, shipped_names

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


MIN_FIRST_GOOD_CYCLE = 2
"""The calibrator's first cycle with an error: cycle 1 starts its O2 model at that cycle's steady
state, so the first prediction is compared at cycle 2 (cycle 0 has no sample: its counter value
only starts the count)."""

CALIBRATOR_SECTION_MOVED = (
    "[calibrator] is replaced by the daemon's own sections: the learning law in [learning], "
    "resume_cycles in [guard], speed_edges_rpm/fuel_edges_mg in [cells], sensor_delay_cycles/sensor_lag_s "
    "in [model], and activation_cycle at the top level of the scenario"
)


class Scenario(Strict):
    """A closed-loop simulation case (SPEC sections 8, 9).

    The calibrator is described by the daemon's own sections, the same models as in
    :class:`railcal.config.DaemonConfig` (:mod:`railcal.settings`): ``learning``, ``guard``, ``cells``
    and ``model``. The rest (engine schedule, injectors, rail, measurement faults, lambda sensor) is
    the simulated world. Two calibrator settings are the scenario's own:

    - ``activation_cycle``: the engine cycle at which learning starts. The daemon counts valid
      cycles instead (``guard.activation_cycles``); :attr:`calibrator_guard` converts one into the
      other, so a scenario may not set ``guard.activation_cycles``.
    - ``model`` may be omitted: the calibrator then assumes the true engine, i.e. the lambda
      sensor's delay and lag of ``[lambda_sensor]`` and the volumetric efficiency of the points
      (which must then all have the same one: the daemon's model has a single value). Given, it is
      the daemon's ``[model]`` with the daemon's defaults (sensor terms 0).
    """

    name: str
    description: str = ""
    cycles: int = Field(1500, ge=1, le=10_000_000)
    seed: int = Field(1, ge=0)
    activation_cycle: int = Field(110, ge=0, description="first engine cycle with learning")
    engine: EngineSection = EngineSection()
    points: list[OperatingPoint] = Field(min_length=1)
    real_injector: InjectorSection
    model_injector: InjectorSection
    rail: RailSection = RailSection()
    measurement: dict[Literal[MEASURED_SIGNALS], SignalFault] = {}  # type: ignore[valid-type]
    lambda_sensor: LambdaSensorSection = LambdaSensorSection()
    learning: LearningSection = LearningSection()
    guard: GuardSection = GuardSection()
    cells: CellsSection = CellsSection()
    model: ModelSection | None = Field(None, description="the calibrator's O2 model data; omitted = the true engine's")

    @model_validator(mode="before")
    @classmethod
    def _no_calibrator_section(cls, data: Any) -> Any:
        if isinstance(data, dict) and "calibrator" in data:
            raise ValueError(CALIBRATOR_SECTION_MOVED)
        return data

    @field_validator("guard")
    @classmethod
    def _guard(cls, v: GuardSection) -> GuardSection:
        if "activation_cycles" in v.model_fields_set:
            raise ValueError("activation_cycles: a scenario gives the engine cycle instead (activation_cycle at the "
                             "top level); the daemon's count of valid cycles follows from it")
        return v

    @model_validator(mode="after")
    def _schedule(self) -> "Scenario":
        if any(p.cycles == 0 for p in self.points[:-1]):
            raise ValueError("points: only the last operating point may have cycles = 0 (until the end)")
        for i, p in enumerate(self.points):
            if p.rail_pressure_pa + self.rail.sensor_offset_pa <= self.learning.cyl_pressure_pa:
                raise ValueError(f"points.{i}.rail_pressure_pa: the sensed rail pressure must exceed "
                                 "learning.cyl_pressure_pa (injection needs dP > 0)")
            if p.rail_pressure_pa <= self.rail.cyl_pressure_pa:
                raise ValueError(f"points.{i}.rail_pressure_pa: must exceed rail.cyl_pressure_pa (dP > 0)")
        if self.model is None and len({p.volumetric_efficiency for p in self.points}) > 1:
            raise ValueError("model: the points differ in volumetric_efficiency; the calibrator's O2 model has one "
                             "value, so give [model] volumetric_efficiency")
        return self

    def fault(self, signal: str) -> SignalFault:
        return self.measurement.get(signal, SignalFault())

    @property
    def calibrator_model(self) -> ModelSection:
        """The ``[model]`` the calibrator uses: as given, or the true engine's when omitted."""
        if self.model is not None:
            return self.model
        ls = self.lambda_sensor
        return ModelSection(volumetric_efficiency=self.points[0].volumetric_efficiency,
                            sensor_delay_cycles=ls.delay_cycles, sensor_lag_s=ls.lag_s)

    @property
    def calibrator_guard(self) -> GuardSection:
        """The ``[guard]`` with ``activation_cycles`` such that learning starts at ``activation_cycle``.

        The calibrator's first good cycle is the one whose sample fills the steady window (cycle
        ``steady_window``; cycle 0 is not a sample), and no earlier than :data:`MIN_FIRST_GOOD_CYCLE`;
        learning starts after more than ``activation_cycles`` good cycles, i.e. at cycle
        ``first_good + activation_cycles`` on an engine that is steady from the start. An
        ``activation_cycle`` before the first good cycle cannot be honoured: learning then starts
        at the first good cycle.
        """
        first_good = max(self.guard.steady_window, MIN_FIRST_GOOD_CYCLE)
        return self.guard.model_copy(update={"activation_cycles": max(self.activation_cycle - first_good, 0)})

    def cell_of(self, speed_rpm: float, fuel_mg: float) -> int:
        return self.cells.cell_of(speed_rpm, fuel_mg)

    def updated(self, **changes: Any) -> "Scenario":
        """A validated copy with ``changes``: a dict is merged into that section
        (``learning={"lead": 2}``), any other value replaces the key (``activation_cycle=0``).

        Unlike ``model_copy(update=...)`` this validates, and the omitted ``[model]`` keeps following
        the true engine.

        :raises ConfigError: the changed scenario is invalid (key and reason named).
        """
        data = self.model_dump(exclude_unset=True)
        for key, value in changes.items():
            if isinstance(value, dict) and isinstance(data.get(key, {}), dict):
                data[key] = {**data.get(key, {}), **value}
            else:
                data[key] = value.model_dump(exclude_unset=True) if isinstance(value, BaseModel) else value
        try:
            return Scenario.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(format_validation_error(exc, f"scenario {self.name}")) from None


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped with railcal."""
    return shipped_names("railcal.scenarios", ".toml")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name, or a scenario TOML file by path.

    :raises ConfigError: unknown name, unreadable file, or invalid content (key and reason named).
    """
    text = str(name_or_path)
    if text in shipped_scenarios():
        res = shipped_file(f"{text}.toml", "railcal.scenarios")
        return load_toml_model(Scenario, f"{text}.toml", res.read_text())
    path = Path(text)
    if not path.exists():
        raise ConfigError(f"{text}: no such scenario file, and not a shipped scenario ({', '.join(shipped_scenarios())})")
    return load_toml_model(Scenario, path)
