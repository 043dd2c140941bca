"""Unit tests for railcal.numerics.geometry and railcal.numerics.o2model (SPEC sections 2, 7, 9, appendix A).

Reference values are written out independently from SPEC.md (printed forms (10)-(16), eqs (1)-(5),
(21)-(28), appendix A), not copied from the library's compact implementation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from railcal.errors import ModelInputError
from railcal.numerics import o2model as om
from railcal.numerics.geometry import EngineGeometry, overlap_integrals
from railcal.numerics.plant import egr_steady_intake_o2

R = 287.0
Y = 0.232
AFR = 14.5
LAMBDA_S = Y * AFR  # 3.364

CASE1 = dict(p_i=1.35e5, t_i=320.0, p_e=1.55e5, t_e=700.0, speed_rpm=1200.0, eta_v=0.92)
CASE2 = dict(p_i=1.60e5, t_i=325.0, p_e=1.85e5, t_e=740.0, speed_rpm=1800.0, eta_v=0.92)
MF = 20e-6  # 20 mg


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


@pytest.fixture(scope="module")
def geom() -> EngineGeometry:
    return EngineGeometry()


def printed_coefficients(m_c, m_e, m_ic, m_ec, m_f, lam=LAMBDA_S):
    """C1..C7 exactly as printed in the paper, eqs (10)-(16) of SPEC 2.5, with m_ce from eq (5)."""
    m_ce = m_ic + m_ec + m_f
    c1 = 1 - m_ce / (m_c + m_f) + (m_ec / m_e) * m_ce / (m_c + m_f)
    c2 = (m_ec / m_c) * (1 - m_ce / m_e)
    c3 = m_ic / m_c
    c4 = lam * m_ce / (m_c * (m_c + m_f)) - lam / m_c - (lam * m_ec / m_c) * m_ce / (m_e * (m_c + m_f))
    c5 = (m_ce / m_e) * m_c / (m_c + m_f)
    c6 = 1 - m_ce / m_e
    c7 = -(m_ce / m_e) * lam / (m_c + m_f)
    return (c1, c2, c3, c4, c5, c6, c7)


def balance_step(m, f_c, f_e, f_i, m_f):
    """One cycle straight from the balances (1)-(5), not from the LPV form (8)-(9)."""
    m_c, m_e, m_ic, m_ec = m
    m_ce = m_ic + m_ec + m_f  # (5)
    f_eo = (m_c * f_c - LAMBDA_S * m_f) / (m_c + m_f)  # (4)
    f_e1 = (m_ce * (f_eo - f_e) + m_e * f_e) / m_e  # (2), m_e(k+1) = m_e(k) (7)
    f_c1 = ((m_c + m_f) * f_eo + m_ic * f_i + m_ec * f_e1 - m_ce * f_eo) / m_c  # (1), m_c(k+1) = m_c(k) (6)
    return f_c1, f_e1


# --- geometry -----------------------------------------------------------------------------------


def test_geometry_overlap_integrals_match_appendix_a(geom):
    assert geom.k1_m3 == pytest.approx(1.6105e-6, abs=0.00005e-6)
    assert geom.k2_rad == pytest.approx(9.1072e-4, abs=0.00005e-4)
    assert geom.v_ivc_m3 * 1e3 == pytest.approx(0.796, abs=0.0005)  # litres


def test_geometry_against_independent_slider_crank(geom):
    # appendix A written out without the library
    bore, stroke, conrod, cr = 0.098, 0.106, 0.170, 17.5
    a = stroke / 2
    r = conrod / a
    a_k = math.pi * bore**2 / 4
    v_d = a_k * stroke
    v_c = v_d / (cr - 1)
    phi_ivc = math.radians(215.0)
    v_ivc = v_c + a_k * a * (r + 1 - math.cos(phi_ivc) - math.sqrt(r**2 - math.sin(phi_ivc) ** 2))
    assert rel(geom.v_ivc_m3, v_ivc) < 1e-12
    assert rel(geom.piston_area_m2, a_k) < 1e-12
    assert rel(geom.displacement_m3, v_d) < 1e-12
    assert v_d * 1e3 == pytest.approx(0.80, abs=0.005)

    phi_deg = np.linspace(-6.0, 18.0, 2001)
    s = (phi_deg + 6.0) / 24.0
    ex, inn = 0.010 * (1 - s), 0.010 * s
    phi = np.radians(phi_deg)
    dv = a_k * a * np.sin(phi) * (1 + np.cos(phi) / np.sqrt(r**2 - np.sin(phi) ** 2))
    y1 = dv * ex**2 / (ex**2 + inn**2)
    y2 = ex * inn / np.sqrt(ex**2 + inn**2)
    k1 = float(np.sum((y1[1:] + y1[:-1]) / 2 * np.diff(phi)))
    k2 = float(np.sum((y2[1:] + y2[:-1]) / 2 * np.diff(phi)))
    assert rel(geom.k1_m3, k1) < 1e-10
    assert rel(geom.k2_rad, k2) < 1e-10
    assert overlap_integrals(geom) == (geom.k1_m3, geom.k2_rad)


def test_dvolume_is_derivative_of_volume(geom):
    phi = np.linspace(-170.0, 350.0, 53)
    h = 1e-4  # deg
    numeric = (geom.volume_m3(phi + h) - geom.volume_m3(phi - h)) / (2 * math.radians(h))
    np.testing.assert_allclose(geom.dvolume_dphi(phi), numeric, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, quantity",
    [
        ({"bore_m": -0.1}, "bore_m"),
        ({"stroke_m": float("nan")}, "stroke_m"),
        ({"exhaust_manifold_volume_m3": 0.0}, "exhaust_manifold_volume_m3"),
        ({"compression_ratio": 1.0}, "compression_ratio"),
        ({"ivo_deg": 20.0, "evc_deg": 18.0}, "ivo_deg"),
        ({"conrod_m": 0.05}, "conrod_m"),
    ],
)
def test_geometry_rejects_bad_inputs(kwargs, quantity):
    with pytest.raises(ModelInputError) as info:
        EngineGeometry(**kwargs)
    assert info.value.quantity == quantity


# --- gas masses (eqs 21-27), SPEC 9 ------------------------------------------------------------


def test_gas_masses_case1_match_spec9(geom):
    m = om.gas_masses(geom, **CASE1)
    assert m.m_c * 1e3 == pytest.approx(1.171, abs=0.0005)
    assert m.m_ic * 1e3 == pytest.approx(1.077, abs=0.0005)
    assert m.m_e * 1e3 == pytest.approx(1.93, abs=0.005)
    assert m.m_ec * 1e3 == pytest.approx(0.0156, abs=0.00005)
    assert m.m_ec / m.m_c == pytest.approx(0.013, abs=0.0005)  # "1.3 % of m_c"
    f_i = egr_steady_intake_o2(0.20, m.m_ic, MF)
    assert f_i == pytest.approx(0.216, abs=0.0005)
    _, f_e = om.fixed_point(om.coefficients(m, MF), f_i, MF)
    assert f_e == pytest.approx(0.150, abs=0.0005)
    assert om.o2_to_lambda(f_e) == pytest.approx(2.97, abs=0.02)


def test_gas_masses_case2_match_spec9(geom):
    m = om.gas_masses(geom, **CASE2)
    assert m.m_c * 1e3 == pytest.approx(1.366, abs=0.0005)
    assert m.m_ic * 1e3 == pytest.approx(1.257, abs=0.0005)
    assert m.m_e * 1e3 == pytest.approx(2.18, abs=0.005)
    assert m.m_ec * 1e3 == pytest.approx(0.0134, abs=0.00005)
    f_i = egr_steady_intake_o2(0.12, m.m_ic, MF)
    assert f_i == pytest.approx(0.224, abs=0.0005)
    _, f_e = om.fixed_point(om.coefficients(m, MF), f_i, MF)
    assert f_e == pytest.approx(0.168, abs=0.0005)


def test_gas_masses_formulas_written_out(geom):
    p = CASE1
    d_i = p["p_i"] / (R * p["t_i"])
    m_c = d_i * geom.v_ivc_m3
    m_e = p["p_e"] * 2.5e-3 / (R * p["t_e"])
    m_ic = p["eta_v"] * m_c
    omega = 2 * math.pi * p["speed_rpm"] / 60
    dp = p["p_e"] - p["p_i"]
    m_ec = d_i * geom.k1_m3 + geom.piston_area_m2 * math.sqrt(2 * d_i * dp) * geom.k2_rad / omega
    m = om.gas_masses(geom, **p)
    for got, want in zip(m, (m_c, m_e, m_ic, m_ec)):
        assert rel(got, want) < 1e-12
    assert m.m_ic / m.m_c == pytest.approx(p["eta_v"], rel=1e-14)


def test_backflow_clipped_at_zero_when_intake_pressure_dominates(geom):
    # p_e well below p_i: the reverse orifice flow would make m_ec negative; it is clipped at 0
    m = om.gas_masses(geom, 2.5e5, 300.0, 1.0e5, 700.0, 800.0, 0.9)
    assert m.m_ec == 0.0


# --- LPV coefficients (10)-(16) -----------------------------------------------------------------


@pytest.mark.parametrize("point", [CASE1, CASE2], ids=["case1", "case2"])
def test_compact_coefficients_equal_printed_forms(geom, point):
    m = om.gas_masses(geom, **point)
    got = om.coefficients(m, MF)
    want = printed_coefficients(*m, MF)
    for i, (g, w) in enumerate(zip(got, want), start=1):
        assert rel(g, w) < 1e-12, f"C{i}: {g!r} vs printed {w!r}"


def test_lpv_step_equals_balance_equations(geom):
    m = om.gas_masses(geom, **CASE1)
    model = om.O2Model(geom)
    model.f_c, model.f_e = 0.21, 0.17
    f_c, f_e = 0.21, 0.17
    for k in range(30):
        m_f = (15 + 10 * math.sin(k)) * 1e-6
        f_i = 0.21 + 0.005 * math.cos(k)
        out = model.step(**CASE1, f_i=f_i, m_f=m_f)
        f_c, f_e = balance_step(m, f_c, f_e, f_i, m_f)
        assert out == model.f_e
        assert rel(model.f_c, f_c) < 1e-12
        assert rel(model.f_e, f_e) < 1e-12


def test_n_exhaust_events_aggregation(geom):
    m = om.gas_masses(geom, **CASE1)
    m_ce = m.m_ic + m.m_ec + MF
    beta_eff = 1 - (1 - m_ce / m.m_e) ** 8
    c = om.coefficients(m, MF, n_ev=8)
    assert rel(c.c6, 1 - beta_eff) < 1e-12
    assert rel(c.c5, beta_eff * m.m_c / (m.m_c + MF)) < 1e-12
    assert rel(c.c7, -beta_eff * LAMBDA_S / (m.m_c + MF)) < 1e-12
    # the steady state is still the global balance: only the manifold speed changes (SPEC 2.8)
    f_i = 0.216
    assert rel(om.fixed_point(c, f_i, MF)[1], om.global_balance(m.m_ic, f_i, MF)) < 1e-9


# --- fixed point ----------------------------------------------------------------------------------


@pytest.mark.parametrize("point, egr", [(CASE1, 0.20), (CASE2, 0.12)], ids=["case1", "case2"])
def test_fixed_point_is_global_balance(geom, point, egr):
    m = om.gas_masses(geom, **point)
    f_i = egr_steady_intake_o2(egr, m.m_ic, MF)
    f_c, f_e = om.fixed_point(om.coefficients(m, MF), f_i, MF)
    gb = om.global_balance(m.m_ic, f_i, MF)
    assert rel(gb, (m.m_ic * f_i - LAMBDA_S * MF) / (m.m_ic + MF)) < 1e-15  # SPEC (2.4a) written out
    assert rel(f_e, gb) < 1e-9
    # and it is a fixed point of the dynamics
    model = om.O2Model(geom)
    model.reset_to_fixed_point(**point, f_i=f_i, m_f=MF)
    assert (model.f_c, model.f_e) == pytest.approx((f_c, f_e), rel=1e-15)
    for _ in range(5):
        model.step(**point, f_i=f_i, m_f=MF)
    assert rel(model.f_c, f_c) < 1e-12 and rel(model.f_e, f_e) < 1e-12


def test_eq30_closure_fixed_point_ignores_fuel_mass(geom):
    m = om.gas_masses(geom, **CASE1)
    f_i = egr_steady_intake_o2(0.20, m.m_ic, MF)
    _, f_e30 = om.fixed_point(om.coefficients(m, MF, closure="eq30"), f_i, MF)
    assert rel(f_e30, f_i - LAMBDA_S * MF / m.m_ic) < 1e-9
    # "for case 1 the two differ by 0.0028 in O2 mass fraction" (SPEC 2.4)
    assert f_e30 - om.global_balance(m.m_ic, f_i, MF) == pytest.approx(0.0028, abs=0.00005)


def test_zero_fuel_fixed_point_is_intake_fraction(geom):
    m = om.gas_masses(geom, **CASE1)
    f_c, f_e = om.fixed_point(om.coefficients(m, 0.0), 0.2, 0.0)
    assert f_c == pytest.approx(0.2, rel=1e-12) and f_e == pytest.approx(0.2, rel=1e-12)


def test_model_caches_but_follows_changed_inputs(geom):
    model = om.O2Model(geom)
    c_a = model.coefficients_for(**CASE1, m_f=MF)
    c_b = model.coefficients_for(**CASE1, m_f=10e-6)
    assert c_a != c_b
    assert c_b == om.coefficients(om.gas_masses(geom, **CASE1), 10e-6)
    c_c = model.coefficients_for(**CASE2, m_f=10e-6)
    assert c_c == om.coefficients(om.gas_masses(geom, **CASE2), 10e-6)
    assert model.masses == om.gas_masses(geom, **CASE2)


# --- lambda <-> O2 (SPEC 7) -----------------------------------------------------------------------


@pytest.mark.parametrize("lam, f_e", [(1.5, 0.0739), (2.0, 0.1121), (3.0, 0.1512), (5.0, 0.1831)])
def test_lambda_to_o2_spec7_values(lam, f_e):
    got = om.lambda_to_o2(lam)
    assert got == pytest.approx(f_e, abs=0.00005)
    assert got == pytest.approx(LAMBDA_S * (lam - 1) / (lam * AFR + 1), rel=1e-14)
    assert om.o2_to_lambda(got) == pytest.approx(lam, rel=1e-12)


def test_lambda_o2_limits_and_round_trip():
    assert om.lambda_to_o2(1.0) == 0.0
    assert om.o2_to_lambda(0.0) == pytest.approx(1.0, rel=1e-15)
    for f in np.linspace(0.0, 0.2315, 47):
        assert om.lambda_to_o2(om.o2_to_lambda(float(f))) == pytest.approx(float(f), rel=1e-12, abs=1e-15)
    # F_e -> Y (lambda -> inf)
    assert om.lambda_to_o2(1e9) == pytest.approx(Y, rel=1e-6)


def test_o2_mole_to_mass():
    assert om.o2_mole_to_mass(0.09) == pytest.approx(0.09 * 32 / 28.8, rel=1e-15)
    assert om.o2_mole_to_mass(0.09) == pytest.approx(0.1, rel=1e-12)
    assert om.o2_mole_to_mass(0.1, molar_mass_exhaust=32.0) == pytest.approx(0.1, rel=1e-15)
    assert om.o2_mole_to_mass(0.0) == 0.0


@pytest.mark.parametrize(
    "func, arg, quantity",
    [
        (om.lambda_to_o2, 0.9, "lambda"),
        (om.lambda_to_o2, float("nan"), "lambda"),
        (om.lambda_to_o2, float("inf"), "lambda"),
        (om.o2_to_lambda, 0.232, "F_e"),
        (om.o2_to_lambda, -0.01, "F_e"),
        (om.o2_to_lambda, float("nan"), "F_e"),
        (om.o2_mole_to_mass, 1.5, "x_O2"),
        (om.o2_mole_to_mass, float("nan"), "x_O2"),
    ],
)
def test_lambda_conversions_reject_bad_values(func, arg, quantity):
    with pytest.raises(ModelInputError) as info:
        func(arg)
    assert info.value.quantity == quantity


# --- bad inputs: a clear error naming the quantity, never a silent NaN ---------------------------

NAN = float("nan")


@pytest.mark.parametrize(
    "override, quantity",
    [
        ({"p_i": -1.0e5}, "p_i"),
        ({"p_i": NAN}, "p_i"),
        ({"p_i": 0.0}, "p_i"),
        ({"t_i": -300.0}, "T_i"),
        ({"t_i": NAN}, "T_i"),
        ({"p_e": -1.55e5}, "p_e"),
        ({"p_e": float("inf")}, "p_e"),
        ({"t_e": -700.0}, "T_e"),
        ({"t_e": NAN}, "T_e"),
        ({"speed_rpm": NAN}, "speed_rpm"),
        ({"speed_rpm": -1200.0}, "speed_rpm"),
        ({"eta_v": 1.5}, "eta_v"),
        ({"eta_v": NAN}, "eta_v"),
        ({"eta_v": 0.0}, "eta_v"),
        ({"eta_v": 0.995}, "eta_v"),  # <= 1 but leaves a negative residual (1 - m_ec/m_c = 0.9867)
    ],
)
def test_gas_masses_bad_input_names_quantity(geom, override, quantity):
    with pytest.raises(ModelInputError) as info:
        om.gas_masses(geom, **{**CASE1, **override})
    assert info.value.quantity == quantity
    assert quantity in str(info.value)
    assert isinstance(info.value, ValueError)


def test_eta_v_too_large_message_gives_the_limit(geom):
    with pytest.raises(ModelInputError, match=r"eta_v must be <= 1 - m_ec/m_c = 0\.98"):
        om.gas_masses(geom, **{**CASE1, "eta_v": 0.99})


def test_step_through_model_also_validates(geom):
    model = om.O2Model(geom)
    with pytest.raises(ModelInputError) as info:
        model.step(**{**CASE1, "t_i": NAN}, f_i=0.21, m_f=MF)
    assert info.value.quantity == "T_i"


def test_rich_mixture_is_rejected(geom):
    model = om.O2Model(geom)
    m = om.gas_masses(geom, **CASE1)
    f_i = 0.216
    model.f_c = model.f_e = f_i
    rich = 1.01 * m.m_c * f_i / LAMBDA_S  # m_c F_c < lambda_s m_f
    with pytest.raises(ModelInputError) as info:
        model.step(**CASE1, f_i=f_i, m_f=rich)
    assert info.value.quantity == "m_f"
    assert "rich" in str(info.value)
    # just lean is accepted and gives F_e >= 0 for the burnt gas
    lean = 0.99 * m.m_c * f_i / LAMBDA_S
    model.f_c = model.f_e = f_i
    assert model.step(**CASE1, f_i=f_i, m_f=lean) >= 0.0


def test_tiny_exhaust_manifold_gives_beta_error():
    small = EngineGeometry(exhaust_manifold_volume_m3=1e-4)  # m_e << m_ce
    m = om.gas_masses(small, **CASE1)
    with pytest.raises(ModelInputError) as info:
        om.coefficients(m, MF)
    assert info.value.quantity == "m_ce/m_e"
    assert info.value.value > 1.0
    model = om.O2Model(small)
    with pytest.raises(ModelInputError) as info:
        model.step(**CASE1, f_i=0.21, m_f=MF)
    assert info.value.quantity == "m_ce/m_e"


@pytest.mark.parametrize("m_f", [-1e-6, NAN, float("inf")])
def test_coefficients_reject_bad_fuel(geom, m_f):
    with pytest.raises(ModelInputError) as info:
        om.coefficients(om.gas_masses(geom, **CASE1), m_f)
    assert info.value.quantity == "m_f"


@pytest.mark.parametrize("f_i", [NAN, -0.1, 1.2])
def test_step_rejects_bad_intake_o2(geom, f_i):
    model = om.O2Model(geom)
    with pytest.raises(ModelInputError) as info:
        model.step(**CASE1, f_i=f_i, m_f=MF)
    assert info.value.quantity == "F_i"


def test_reset_to_fixed_point_rejects_nan_intake_o2(geom):
    model = om.O2Model(geom)
    with pytest.raises(ModelInputError) as info:
        model.reset_to_fixed_point(**CASE1, f_i=NAN, m_f=MF)
        # if the reset is accepted, the next step must at least not hand out a NaN silently
        model.step(**CASE1, f_i=0.21, m_f=MF)
    assert info.value.quantity == "F_i"
