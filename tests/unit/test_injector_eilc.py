"""Unit tests for railcal.numerics.injector (eqs 31, 32, 44) and railcal.numerics.eilc (eq 39, SPEC 5)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railcal.errors import ModelInputError
from railcal.numerics.eilc import Eilc, EilcSettings
from railcal.numerics.injector import Injector, flow_ratio

MODEL = Injector(0.71, 1.9e-8, 870.0)
REAL1 = Injector(0.75, 2.0e-8, 850.0)
REAL2 = Injector(0.80, 1.8e-8, 835.0)
P_CYL = 6e6


# --- injector -------------------------------------------------------------------------------------


def test_fuel_mass_is_orifice_law():
    et, dp = 2.5e-3, 144e6
    want = 0.71 * 1.9e-8 * et * math.sqrt(2 * 870 * dp)  # c_d A ET sqrt(2 rho dP), SPEC (31)
    assert MODEL.fuel_mass(et, dp) == pytest.approx(want, rel=1e-14)
    assert MODEL.fuel_mass(et, dp, theta=1.1) == pytest.approx(1.1 * want, rel=1e-14)
    assert MODEL.flow_constant == pytest.approx(0.71 * 1.9e-8 * math.sqrt(2 * 870), rel=1e-15)
    # rho ET sgn(dP) c_d A sqrt(2|dP|/rho): the printed arrangement of (31) is the same number
    assert MODEL.fuel_mass(et, dp) == pytest.approx(870 * 0.71 * 1.9e-8 * et * math.sqrt(2 * dp / 870), rel=1e-14)
    assert MODEL.fuel_mass(et, -dp) == pytest.approx(-want, rel=1e-14)  # sgn(dP)
    assert MODEL.fuel_mass(0.0, dp) == 0.0


def test_energising_time_for_20mg_at_144mpa():
    et = MODEL.energising_time(20e-6, 150e6 - P_CYL)
    assert 2.9e-3 <= et <= 3.0e-3  # SPEC 3
    assert MODEL.fuel_mass(et, 144e6) == pytest.approx(20e-6, rel=1e-14)
    # theta > 1: the injector delivers more than nominal, so ET is shorter
    assert MODEL.energising_time(20e-6, 144e6, theta=1.1) == pytest.approx(et / 1.1, rel=1e-14)


@settings(max_examples=150, deadline=None, database=None)
@given(
    m_f=st.floats(0.0, 200e-6),
    dp=st.floats(1e5, 3e8),
    theta=st.floats(0.3, 3.0),
    c_d=st.floats(0.5, 1.0),
    area=st.floats(1e-9, 1e-7),
    rho=st.floats(700.0, 1000.0),
)
def test_energising_time_inverts_fuel_mass(m_f, dp, theta, c_d, area, rho):
    inj = Injector(c_d, area, rho)
    et = inj.energising_time(m_f, dp, theta)
    assert et >= 0.0
    assert inj.fuel_mass(et, dp, theta) == pytest.approx(m_f, rel=1e-12, abs=1e-24)
    et2 = 1e-3 * (1 + theta)
    assert inj.energising_time(inj.fuel_mass(et2, dp, theta), dp, theta) == pytest.approx(et2, rel=1e-12)


def test_flow_ratio_case1_and_case2():
    # SPEC 8.1: injector data alone give 1.0991 (21.98 mg for 20 mg)
    r1 = flow_ratio(REAL1, MODEL, 144e6, 144e6)
    assert r1 == pytest.approx(0.75 * 2.0 * math.sqrt(850) / (0.71 * 1.9 * math.sqrt(870)), rel=1e-14)
    assert r1 == pytest.approx(1.0991, abs=0.00005)
    # SPEC 8.2: 1.0458 at equal dP, times sqrt(129/144) for the 15 MPa sensor bias = 0.9898
    assert flow_ratio(REAL2, MODEL, 144e6, 144e6) == pytest.approx(1.0458, abs=0.00005)
    r2 = flow_ratio(REAL2, MODEL, 135e6 - P_CYL, 150e6 - P_CYL)
    assert r2 == pytest.approx(0.9898, abs=0.00005)
    # theta* is the real/model ratio: the model with theta* predicts the real fuel
    et = 2.7e-3
    assert MODEL.fuel_mass(et, 144e6, theta=r1) == pytest.approx(REAL1.fuel_mass(et, 144e6), rel=1e-14)


@pytest.mark.parametrize(
    "call, quantity",
    [
        (lambda: MODEL.energising_time(20e-6, 0.0), "dP"),
        (lambda: MODEL.energising_time(20e-6, -1e6), "dP"),
        (lambda: MODEL.energising_time(20e-6, float("nan")), "dP"),
        (lambda: MODEL.energising_time(20e-6, 144e6, theta=0.0), "theta"),
        (lambda: MODEL.energising_time(20e-6, 144e6, theta=float("nan")), "theta"),
        (lambda: MODEL.energising_time(-1e-6, 144e6), "m_f"),
        (lambda: MODEL.energising_time(float("nan"), 144e6), "m_f"),
        (lambda: MODEL.fuel_mass(-1e-3, 144e6), "ET"),
        (lambda: MODEL.fuel_mass(float("nan"), 144e6), "ET"),
        (lambda: MODEL.fuel_mass(1e-3, float("inf")), "dP"),
        (lambda: Injector(0.0, 1.9e-8, 870.0), "discharge_coefficient"),
        (lambda: Injector(0.71, float("nan"), 870.0), "area_m2"),
        (lambda: Injector(0.71, 1.9e-8, -870.0), "fuel_density_kg_m3"),
    ],
)
def test_injector_bad_inputs_name_quantity(call, quantity):
    with pytest.raises(ModelInputError) as info:
        call()
    assert info.value.quantity == quantity


def test_fuel_mass_rejects_nan_theta():
    with pytest.raises(ModelInputError) as info:
        MODEL.fuel_mass(2.5e-3, 144e6, theta=float("nan"))
    assert info.value.quantity == "theta"


# --- EILC -----------------------------------------------------------------------------------------


def reference_eilc(errors, learn_flags, L, K, N, lead, lo=-math.inf, hi=math.inf, step=math.inf):
    """Independent global-time form of eq (39), SPEC 5:
    dtheta(k) = dtheta(k-N) + L e(k-N+lead) + K [e(k) - e(k-N)], zero history before k = 0;
    rate limit around dtheta(k-N), then the clamp; frozen cycles hold dtheta(k-N)."""
    dth: list[float] = []
    ee: list[float] = []

    def at(seq, j):
        return seq[j] if j >= 0 else 0.0

    for k, (e, learn) in enumerate(zip(errors, learn_flags)):
        ee.append(e)
        old = at(dth, k - N)
        if learn:
            d = old + L * at(ee, k - N + lead) + K * (e - at(ee, k - N))
            d = min(max(d, old - step), old + step)
            d = min(max(d, lo), hi)
        else:
            d = old
        dth.append(d)
    return [1.0 + d for d in dth]


@settings(max_examples=150, deadline=None, database=None)
@given(
    data=st.data(),
    n=st.integers(1, 12),
    gains=st.tuples(st.floats(-50, 0), st.floats(-20, 10)),
    clamp=st.tuples(st.floats(0.3, 1.0), st.floats(1.0, 3.0)),
    step=st.one_of(st.just(math.inf), st.floats(1e-4, 0.5)),
)
def test_eilc_matches_reference_law(data, n, gains, clamp, step):
    lead = data.draw(st.integers(1, n))
    length = data.draw(st.integers(0, 60))
    errors = data.draw(st.lists(st.floats(-0.05, 0.05), min_size=length, max_size=length))
    learn = data.draw(st.lists(st.booleans(), min_size=length, max_size=length))
    L, K = gains
    s = EilcSettings(L, K, n, lead, clamp[0], clamp[1], step)
    eilc = Eilc(s)
    got = [eilc.step(e, learn=f) for e, f in zip(errors, learn)]
    want = reference_eilc(errors, learn, L, K, n, lead, clamp[0] - 1, clamp[1] - 1, step)
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert eilc.cycles == length
    assert eilc.updates == sum(learn)


def test_eilc_zero_error_keeps_theta():
    s = EilcSettings(-1.2, -1.2, 10, 1, 0.3, 3.0)
    pattern = [0.05 + 0.01 * j for j in range(10)]
    eilc = Eilc(s, initial=pattern)
    assert eilc.pattern() == pytest.approx(pattern)
    for k in range(35):
        theta = eilc.step(0.0)
        assert theta == pytest.approx(1.0 + pattern[k % 10], abs=1e-15)
    assert eilc.mean_theta() == pytest.approx(1.0 + sum(pattern) / 10)


def test_eilc_sign_over_fuelled_raises_theta():
    # over-fuelled engine -> less O2 measured than predicted -> e < 0; L < 0 must raise theta (SPEC 5)
    eilc = Eilc(EilcSettings(-1.2, -1.2, 10, 1, 0.3, 3.0))
    thetas = [eilc.step(-0.003) for _ in range(30)]
    assert thetas[-1] > thetas[9] > 1.0
    # first iteration: pure compensation term K (e(k) - e(k-N)) with e(k-N) = 0
    assert thetas[0] == pytest.approx(1.0 + (-1.2) * (-0.003))


def test_eilc_lead_equal_to_n_uses_current_error():
    eilc = Eilc(EilcSettings(-2.0, 0.0, 3, 3, 0.3, 3.0))
    assert eilc.step(0.01) == pytest.approx(1.0 + (-2.0) * 0.01)


def test_eilc_freeze_and_missing_error():
    s = EilcSettings(-1.2, -1.2, 4, 1, 0.3, 3.0)
    eilc = Eilc(s, initial=[0.1, 0.2, 0.3, 0.4])
    # frozen: theta(k) = theta(k-N), the error is still recorded
    assert [eilc.step(0.02, learn=False) for _ in range(4)] == pytest.approx([1.1, 1.2, 1.3, 1.4])
    assert eilc.updates == 0
    # the recorded error now drives the next learning step: e(k-N) = 0.02, e(k-N+1) = 0.02
    assert eilc.step(0.02) == pytest.approx(1.1 + (-1.2) * 0.02 + (-1.2) * 0.0)
    # None: held, and recorded as 0 so it never drives a later update
    eilc2 = Eilc(s, initial=[0.0] * 4)
    assert eilc2.step(None) == 1.0
    assert eilc2.updates == 0
    for _ in range(3):
        eilc2.step(0.0)
    assert eilc2.step(0.0) == 1.0  # e(k-N+1) slot of the None cycle was 0


def test_eilc_clamp_and_rate_limit():
    s = EilcSettings(-1.2, -1.2, 2, 1, 0.9, 1.1, max_step_per_iteration=0.02)
    eilc = Eilc(s)
    thetas = [eilc.step(-1.0) for _ in range(40)]
    assert thetas[0] == pytest.approx(1.02) and thetas[1] == pytest.approx(1.02)
    assert thetas[2] == pytest.approx(1.04)
    assert max(thetas) == pytest.approx(1.1)
    assert all(0.9 <= t <= 1.1 + 1e-15 for t in thetas)
    eilc = Eilc(s)
    assert min(eilc.step(1.0) for _ in range(40)) == pytest.approx(0.9)


def test_eilc_pattern_round_trip_and_clamp_on_load():
    s = EilcSettings(-1.2, -1.2, 3, 1, 0.8, 1.25)
    eilc = Eilc(s)
    for e in (0.01, -0.02, 0.005, 0.0):
        eilc.step(e)
    stored = eilc.pattern()
    other = Eilc(s, initial=stored)
    assert other.pattern() == stored
    assert other.theta == pytest.approx(1.0 + stored[-1])
    other.load_pattern([5.0, -5.0, 0.1])
    assert other.pattern() == pytest.approx([0.25, -0.2, 0.1])


@pytest.mark.parametrize(
    "pattern, quantity",
    [([0.0, 0.0], "dtheta pattern"), ([0.0, float("nan"), 0.0], "dtheta pattern"),
     ([0.0, float("inf"), 0.0], "dtheta pattern")],
)
def test_eilc_load_pattern_rejects_bad_patterns(pattern, quantity):
    eilc = Eilc(EilcSettings(cycles_per_iteration=3))
    with pytest.raises(ModelInputError) as info:
        eilc.load_pattern(pattern)
    assert info.value.quantity == quantity


@pytest.mark.parametrize(
    "kwargs, quantity",
    [
        ({"learning_gain": float("nan")}, "gains"),
        ({"compensation_gain": float("inf")}, "gains"),
        ({"cycles_per_iteration": 0}, "cycles_per_iteration"),
        ({"lead": 0}, "lead"),
        ({"lead": 11}, "lead"),
        ({"theta_min": 1.1}, "theta_min/theta_max"),
        ({"theta_max": 0.9}, "theta_min/theta_max"),
        ({"theta_min": 0.0}, "theta_min/theta_max"),
        ({"max_step_per_iteration": 0.0}, "max_step_per_iteration"),
        ({"max_step_per_iteration": float("nan")}, "max_step_per_iteration"),
    ],
)
def test_eilc_settings_validation(kwargs, quantity):
    with pytest.raises(ModelInputError) as info:
        EilcSettings(**kwargs)
    assert info.value.quantity == quantity


HUGE = 1.7e308  # |L| * HUGE overflows to inf for |L| = 1.2


def test_eilc_huge_finite_errors_never_leave_clamp():
    s = EilcSettings(-1.2, -1.2, 10, 1, 0.8, 1.25, max_step_per_iteration=0.05)
    eilc = Eilc(s)
    errors = [-HUGE] + [0.0] * 8 + [HUGE, 0.0, 0.0]
    # k = 9: e(k-N+1) = e(0) = -HUGE -> L*e_lead = +inf; e(k) - e(k-N) = HUGE -> K*(...) = -inf
    for e in errors:
        theta = eilc.step(e)
        assert 0.8 <= theta <= 1.25
    assert all(math.isfinite(v) for v in eilc.pattern())
