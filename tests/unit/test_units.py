"""Unit table: fuel as a volume per stroke (mm3/st) becomes a mass through the fuel density."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest

from railcal.codec.inputs import InputCodec
from railcal.codec.units import DIESEL_DENSITY_15C_KG_M3, lookup, mass_conversion, to_si
from railcal.config import load_config
from railcal.errors import ConfigError

OTHER_DBC = Path(__file__).resolve().parents[1] / "data" / "other_ecu.dbc"


def test_default_density_is_diesel_within_en590():
    assert 820.0 <= DIESEL_DENSITY_15C_KG_M3 <= 845.0


@pytest.mark.parametrize("unit", ["mm3/st", "mm3/stroke", "mm3/Hub", "mm^3/st", "mm³/str", "µl/st", "mm3"])
def test_volume_per_stroke_is_a_mass_at_the_diesel_density(unit):
    conv = to_si(unit, "mass")
    # 1 mm3 = 1e-9 m3; at 832 kg/m3 that is 0.832 mg = 0.832e-6 kg
    assert conv(1.0) == pytest.approx(0.832e-6, rel=1e-12)
    assert conv(25.0) * 1e6 == pytest.approx(25.0 * 0.832)


def test_density_is_a_parameter():
    assert to_si("mm3/st", "mass", fuel_density_kg_m3=845.0)(10.0) == pytest.approx(10.0 * 845e-9)
    assert mass_conversion("mm3/st", 820.0)(10.0) == pytest.approx(10.0 * 820e-9)
    assert mass_conversion("mg/st", 820.0)(10.0) == pytest.approx(10e-6)  # a mass ignores the density


@pytest.mark.parametrize("rho", [0.0, 400.0, 1300.0, math.nan])
def test_implausible_density_is_refused(rho):
    with pytest.raises(ConfigError, match="fuel density"):
        to_si("mm3/st", "mass", fuel_density_kg_m3=rho)


def test_mass_per_stroke_units():
    for unit in ("mg", "mg/st", "mg/str", "mg/stroke", "mg/cyl", "mg/hub"):
        assert to_si(unit, "mass")(1.0) == pytest.approx(1e-6)


def test_volume_is_not_a_pressure_and_lookup_keeps_the_dimension():
    assert lookup("mm3/st") == ("volume", (1e-9, 0.0))
    with pytest.raises(ConfigError, match="is a volume, expected a pressure"):
        to_si("mm3/st", "pressure")
    with pytest.raises(ConfigError, match="expected a mass or a volume"):
        mass_conversion("kPa")


CONFIG = """\
dbc = ["builtin:railcal.dbc", "{dbc}"]

[bus]
interface = "virtual"
channel = "units-test"

[cycle]
source = "speed"

[inputs.engine_speed]
value = 1500.0
[inputs.intake_pressure]
value = 150.0
unit = "kPa"
[inputs.intake_temp]
value = 40.0
unit = "degC"
[inputs.exhaust_o2]
value = 2.0
quantity = "lambda"
[inputs.fuel_desired]
message = "EMS_FuelSystem"
signal = "InjQtyMain"
[inputs.exhaust_pressure]
value = 155.0
unit = "kPa"
[inputs.exhaust_temp]
value = 700.0
unit = "K"
[inputs.intake_o2]
value = 0.2
unit = "-"

[state]
directory = "{state}"
"""


def test_dbc_signal_in_mm3_per_stroke_decodes_to_kg(tmp_path):
    """other_ecu.dbc's InjQtyMain carries the commanded fuel in mm3/st (the DBC's unit)."""
    path = tmp_path / "c.toml"
    path.write_text(CONFIG.format(dbc=OTHER_DBC, state=tmp_path / "state"))
    codec = InputCodec(load_config(path))
    msg = cantools.database.load_file(str(OTHER_DBC)).get_message_by_name("EMS_FuelSystem")
    data = msg.encode({"RailPressAct": 1500.0, "RailPressSet": 1510.0, "FuelTemp": 40, "InjQtyMain": 25.0})
    out = dict((ch.name, v) for ch, v in codec.decode(can.Message(arbitration_id=msg.frame_id, data=data,
                                                                   is_extended_id=False, timestamp=1.0)))
    assert out["fuel_desired"] == pytest.approx(25.0 * 1e-9 * DIESEL_DENSITY_15C_KG_M3)
