"""Property tests (hypothesis) over wide random lean operating points: O2 model invariants, the
closed loop's fixed point at the true injector ratio, and the EILC's safety limits."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from railcal.errors import ModelInputError
from railcal.numerics import criterion as cr
from railcal.numerics import o2model as om
from railcal.numerics.eilc import Eilc, EilcSettings
from railcal.numerics.geometry import EngineGeometry
from railcal.numerics.injector import Injector, flow_ratio

LAMBDA_S = 0.232 * 14.5
GEOM = EngineGeometry()
PROPS = settings(max_examples=150, deadline=None, database=None,
                 suppress_health_check=[HealthCheck.filter_too_much])


@dataclass(frozen=True)
class Point:
    p_i: float
    t_i: float
    p_e: float
    t_e: float
    speed_rpm: float
    eta_v: float
    f_i: float
    fuel_share: float  # fraction of the largest lean fuel mass

    @property
    def signals(self) -> dict:
        return dict(p_i=self.p_i, t_i=self.t_i, p_e=self.p_e, t_e=self.t_e, speed_rpm=self.speed_rpm,
                    eta_v=self.eta_v)


@st.composite
def points(draw) -> Point:
    p_i = draw(st.floats(0.8e5, 3.0e5))
    dp = draw(st.floats(-0.2e5, 1.0e5))
    p_e = p_i + dp
    assume(p_e > 0.5e5)
    return Point(p_i, draw(st.floats(280.0, 380.0)), p_e, draw(st.floats(500.0, 900.0)),
                 draw(st.floats(800.0, 4000.0)), draw(st.floats(0.70, 0.95)), draw(st.floats(0.15, 0.232)),
                 draw(st.floats(0.0, 1.0)))


def masses_or_reject(pt: Point) -> om.GasMasses:
    """Gas masses, or reject the example when the point is outside the model's validity.

    The only rejections allowed are the documented ones, and they must come as ModelInputError
    naming the quantity: eta_v above 1 - m_ec/m_c, or m_ce/m_e > 1 (small, hot exhaust manifold).
    """
    try:
        m = om.gas_masses(GEOM, **pt.signals)
        om.coefficients(m, max_lean_fuel(m, pt.f_i))
    except ModelInputError as exc:
        assert exc.quantity in {"eta_v", "m_ce/m_e"}, exc
        assume(False)
    return m


def max_lean_fuel(m: om.GasMasses, f_i: float) -> float:
    # globally lean with a 5 % O2 margin, and at most 60 mg
    return min(60e-6, 0.95 * m.m_ic * f_i / LAMBDA_S)


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


# --- O2 model -------------------------------------------------------------------------------------


@PROPS
@given(pt=points(), fuel=st.lists(st.floats(0.0, 1.0), min_size=200, max_size=200))
def test_fractions_stay_in_unit_interval(pt, fuel):
    m = masses_or_reject(pt)
    m_max = max_lean_fuel(m, pt.f_i)
    model = om.O2Model(GEOM)
    model.f_c = model.f_e = pt.f_i  # fresh charge
    for share in fuel:
        f_e = model.step(**pt.signals, f_i=pt.f_i, m_f=share * m_max)
        assert math.isfinite(model.f_c) and math.isfinite(f_e)
        assert 0.0 <= model.f_c <= 1.0
        assert 0.0 <= f_e <= 1.0
        assert f_e <= pt.f_i + 1e-12 and model.f_c <= pt.f_i + 1e-12  # combustion never adds O2


@PROPS
@given(pt=points(), f0=st.tuples(st.floats(0.0, 0.232), st.floats(0.0, 0.232)))
def test_zero_fuel_converges_to_intake_fraction(pt, f0):
    masses_or_reject(pt)
    model = om.O2Model(GEOM)
    model.f_c, model.f_e = f0
    for _ in range(400):
        model.step(**pt.signals, f_i=pt.f_i, m_f=0.0)
    assert model.f_c == pytest.approx(pt.f_i, abs=1e-9)
    assert model.f_e == pytest.approx(pt.f_i, abs=1e-9)


@PROPS
@given(pt=points())
def test_fixed_point_global_balance_and_printed_coefficients(pt):
    m = masses_or_reject(pt)
    m_f = pt.fuel_share * max_lean_fuel(m, pt.f_i)
    c = om.coefficients(m, m_f)
    # fixed point of (8)-(9) = global O2 balance (2.4a)
    f_c, f_e = om.fixed_point(c, pt.f_i, m_f)
    want = (m.m_ic * pt.f_i - LAMBDA_S * m_f) / (m.m_ic + m_f)
    assert abs(f_e - want) <= 1e-9 * max(abs(want), 1e-3)
    assert -1e-15 <= f_e <= f_c + 1e-12 and f_c <= pt.f_i + 1e-12
    # the compact beta form equals the paper's printed (10)-(16)
    m_ce = m.m_ic + m.m_ec + m_f
    mc, me, mec, mic = m.m_c, m.m_e, m.m_ec, m.m_ic
    printed = (
        1 - m_ce / (mc + m_f) + (mec / me) * m_ce / (mc + m_f),
        (mec / mc) * (1 - m_ce / me),
        mic / mc,
        LAMBDA_S * m_ce / (mc * (mc + m_f)) - LAMBDA_S / mc - (LAMBDA_S * mec / mc) * m_ce / (me * (mc + m_f)),
        (m_ce / me) * mc / (mc + m_f),
        1 - m_ce / me,
        -(m_ce / me) * LAMBDA_S / (mc + m_f),
    )
    for got, w in zip(c, printed):
        # C2 and C1 can be differences of nearby numbers; compare on the scale of the terms
        assert abs(got - w) <= 1e-12 * max(abs(w), 1e-3 if abs(w) < 1 else abs(w)) + 1e-15
    # static gain G(1) = -lambda_s/(m_ic + m_f)
    assert rel(cr.static_gain(c), -LAMBDA_S / (m.m_ic + m_f)) < 1e-9
    # the model's dynamics are stable (both poles inside the unit circle)
    _, den = cr.transfer_polynomials(c)
    assert np.max(np.abs(np.roots(den))) < 1.0


# --- closed loop at the true injector ratio --------------------------------------------------------
#
# Formulation: run the calibrator (open-loop O2 model fed the desired fuel + model injector inverted
# with theta) against a plant (same O2 equations fed the fuel the *real* injector delivers at the
# *true* rail pressure), both starting at the steady state for the desired fuel. If the EILC pattern
# holds theta* = real/model flow ratio (SPEC 3), the commanded ET makes the real injector deliver
# exactly the desired fuel, plant and model see identical inputs, the error is zero, and the EILC
# (e = 0) keeps theta at theta*. So theta* must be a fixed point of the whole loop with zero
# steady-state fuel error, at any operating point and for any injector mismatch. The control test
# with theta = 1 shows the same setup does produce a fuel and O2 error when theta is wrong.

MODEL_INJ = Injector(0.71, 1.9e-8, 870.0)


@PROPS
@given(
    pt=points(),
    real=st.tuples(st.floats(0.6, 0.9), st.floats(1.5e-8, 2.3e-8), st.floats(800.0, 880.0)),
    rail=st.floats(60e6, 200e6),
    offset=st.floats(-20e6, 20e6),
    gains=st.tuples(st.floats(-30.0, -0.1), st.floats(-16.0, 1.0)),
)
def test_true_ratio_theta_is_zero_error_fixed_point(pt, real, rail, offset, gains):
    m = masses_or_reject(pt)
    # at most half the lean limit, so that even the control run (up to 2x over-fuelled) stays lean
    m_des = max(pt.fuel_share, 0.05) * max_lean_fuel(m, pt.f_i) / 2
    real_inj = Injector(*real)
    p_cyl = 6e6
    dp_true, dp_sensor = rail - p_cyl, rail + offset - p_cyl
    theta_star = flow_ratio(real_inj, MODEL_INJ, dp_true, dp_sensor)
    assume(0.5 < theta_star < 2.0)

    def run(theta0: float, cycles: int = 60):
        eilc = Eilc(EilcSettings(gains[0], gains[1], 10, 1, 0.3, 3.0), initial=[theta0 - 1.0] * 10)
        plant, model = om.O2Model(GEOM), om.O2Model(GEOM)
        plant.reset_to_fixed_point(**pt.signals, f_i=pt.f_i, m_f=m_des)
        model.f_c, model.f_e = plant.f_c, plant.f_e
        worst_e = worst_fuel = 0.0
        theta = theta0
        for _ in range(cycles):
            e = plant.f_e - model.f_e
            theta = eilc.step(e)
            et = MODEL_INJ.energising_time(m_des, dp_sensor, theta)
            delivered = real_inj.fuel_mass(et, dp_true)
            plant.step(**pt.signals, f_i=pt.f_i, m_f=delivered)
            model.step(**pt.signals, f_i=pt.f_i, m_f=m_des)
            worst_e = max(worst_e, abs(e))
            worst_fuel = max(worst_fuel, abs(delivered / m_des - 1.0))
        return worst_e, worst_fuel, theta

    worst_e, worst_fuel, theta = run(theta_star)
    # "zero" up to float rounding (1 % of fuel is about 6e-4 of O2 mass fraction, SPEC 7)
    assert worst_fuel < 1e-9
    assert worst_e < 1e-11
    assert theta == pytest.approx(theta_star, rel=1e-9)

    if abs(theta_star - 1.0) > 0.02:  # control: the nominal model (theta = 1) leaves an error
        worst_e1, worst_fuel1, _ = run(1.0, cycles=3)
        assert worst_fuel1 > 0.01
        assert worst_e1 > 1e-6


# --- EILC safety limits ---------------------------------------------------------------------------

errors = st.one_of(
    st.none(),
    st.floats(min_value=-1e300, max_value=1e300),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 5e-324]),
)


@settings(max_examples=200, deadline=None, database=None)
@given(
    data=st.data(),
    n=st.integers(1, 12),
    gains=st.tuples(st.floats(-100.0, 100.0), st.floats(-100.0, 100.0)),
    clamp=st.tuples(st.floats(0.3, 1.0), st.floats(1.0, 3.0)),
    step=st.one_of(st.just(math.inf), st.floats(1e-4, 0.5)),
    initial=st.booleans(),
)
def test_eilc_never_leaves_clamp_or_rate_limit(data, n, gains, clamp, step, initial):
    """Arbitrary error sequences (huge up to 1e300, NaN, inf, None) and learn flags.

    Errors near the float maximum are excluded here because they hit a separate library bug
    (overflow to NaN, see test_injector_eilc.test_eilc_huge_finite_errors_never_leave_clamp).
    """
    lead = data.draw(st.integers(1, n))
    seq = data.draw(st.lists(st.tuples(errors, st.booleans()), min_size=1, max_size=80))
    lo, hi = clamp
    s = EilcSettings(gains[0], gains[1], n, lead, lo, hi, step)
    pattern = data.draw(st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n)) if initial else None
    eilc = Eilc(s, initial=pattern)
    applied = [1.0 + d for d in eilc.pattern()]  # theta(k - N) for the first N cycles
    for k, (e, learn) in enumerate(seq):
        theta = eilc.step(e, learn=learn)
        assert math.isfinite(theta)
        assert lo - 1e-12 <= theta <= hi + 1e-12
        assert abs(theta - applied[k]) <= step + 1e-12
        if e is None or not learn:
            assert theta == applied[k]  # held
        applied.append(theta)
        assert eilc.theta == theta
    assert all(math.isfinite(v) and lo - 1 - 1e-12 <= v <= hi - 1 + 1e-12 for v in eilc.pattern())
    assert lo - 1e-12 <= eilc.mean_theta() <= hi + 1e-12
