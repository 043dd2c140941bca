"""Unit tests for railcal.numerics.criterion (eqs 47-54, SPEC 6) and the ``railcal criterion`` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from railcal.cli.app import app
from railcal.numerics import criterion as cr
from railcal.numerics import o2model as om
from railcal.numerics.geometry import EngineGeometry
from railcal.scenario import LambdaSensorSection, load_scenario
from railcal.sim.offline import expected_theta, point_criterion

LAMBDA_S = 0.232 * 14.5
MF = 20e-6
CASE1 = dict(p_i=1.35e5, t_i=320.0, p_e=1.55e5, t_e=700.0, speed_rpm=1200.0, eta_v=0.92)
CASE2 = dict(p_i=1.60e5, t_i=325.0, p_e=1.85e5, t_e=740.0, speed_rpm=1800.0, eta_v=0.92)
GAMMA1 = MF / 1.1150  # SPEC appendix A: gamma = m_f,des / theta*, theta* = 1.1150 in case 1
T_CYCLE1 = 120.0 / 1200.0  # 0.1 s


@pytest.fixture(scope="module")
def geom():
    return EngineGeometry()


@pytest.fixture(scope="module")
def masses1(geom):
    return om.gas_masses(geom, **CASE1)


@pytest.fixture(scope="module")
def c1(masses1):
    return om.coefficients(masses1, MF)


@pytest.fixture(scope="module")
def c2(geom):
    return om.coefficients(om.gas_masses(geom, **CASE2), MF)


def test_static_gain_is_minus_lambda_s_over_intake_plus_fuel(geom):
    for point in (CASE1, CASE2):
        m = om.gas_masses(geom, **point)
        for m_f in (0.0, 5e-6, MF, 45e-6):
            g1 = cr.static_gain(om.coefficients(m, m_f))
            want = -LAMBDA_S / (m.m_ic + m_f)
            assert abs(g1 - want) <= 1e-12 * abs(want)
    # SPEC 7 accuracy budget: about -3.1e-3 per mg at 1200 rpm, -2.6e-3 per mg at 1800 rpm
    gain1 = cr.static_gain(om.coefficients(om.gas_masses(geom, **CASE1), MF))
    gain2 = cr.static_gain(om.coefficients(om.gas_masses(geom, **CASE2), MF))
    assert gain1 * 1e-6 == pytest.approx(-3.1e-3, abs=0.05e-3)
    assert gain2 * 1e-6 == pytest.approx(-2.6e-3, abs=0.05e-3)


def test_transfer_function_equals_state_space(c1):
    phi = np.array([[c1.c1, c1.c2], [c1.c5, c1.c6]])
    t = np.array([c1.c4, c1.c7])
    h = np.array([0.0, 1.0])
    for z in (1.0, -1.0, 0.3 + 0.8j, np.exp(1j * 2.0), 2.5):
        want = h @ np.linalg.solve(z * np.eye(2) - phi, t)  # (47), (48)
        assert complex(cr.transfer_function(c1, z)) == pytest.approx(complex(want), rel=1e-12)


def test_sensor_dynamics_in_transfer_function(c1):
    a = math.exp(-1.0)
    s = cr.SensorDynamics(delay_cycles=2, lag_pole=a)
    for z in (0.4 + 0.7j, np.exp(1j * 1.3)):
        want = cr.transfer_function(c1, z) * (1 - a) * z / (z - a) * z**-2
        assert complex(cr.transfer_function(c1, z, s)) == pytest.approx(complex(want), rel=1e-12)
    assert cr.SensorDynamics.from_time_constant(1, 0.1, T_CYCLE1) == cr.SensorDynamics(1, a)
    assert cr.SensorDynamics.from_time_constant(0, 0.0, T_CYCLE1).lag_pole == 0.0


def test_case1_criterion_spec9(c1):
    res = cr.evaluate(c1, GAMMA1, -1.2, -1.2)
    assert res.max_rho == pytest.approx(0.9764, abs=0.0001)
    assert res.w_at_max == pytest.approx(math.pi)
    assert res.rho_dc == pytest.approx(0.938, abs=0.0005)
    assert res.inner_loop_stable and res.holds
    assert res.margin == pytest.approx(1 - res.max_rho)


def test_case1_criterion_with_theta_one(c1):
    res = cr.evaluate(c1, MF, -1.2, -1.2)  # gamma = m_f,des
    assert res.max_rho == pytest.approx(0.9737, abs=0.0001)


def test_case2_criterion(c2):
    gamma = MF / flow_ratio_case2()
    assert cr.evaluate(c2, gamma, -1.2, -1.2).max_rho == pytest.approx(0.976, abs=0.0005)


def flow_ratio_case2():
    return expected_theta(load_scenario("paper-case2"))


def test_expected_theta_case1_is_1115():
    scn = load_scenario("paper-case1")
    assert expected_theta(scn) == pytest.approx(1.1150, abs=0.00005)
    # without rail waves the ratio is the injector data alone (SPEC 8.1)
    calm = scn.model_copy(update={"rail": scn.rail.model_copy(update={"waves": []})})
    assert expected_theta(calm) == pytest.approx(1.0991, abs=0.00005)
    # the 1 Hz wave alone lowers the mean of sqrt(dP) slightly (concave root), the 80 Hz wave raises it
    only_1hz = scn.model_copy(update={"rail": scn.rail.model_copy(update={"waves": scn.rail.waves[1:]})})
    assert expected_theta(only_1hz) < expected_theta(calm) < expected_theta(scn)


def test_dc_value_formula(masses1, c1):
    # SPEC 6.4: g = gamma lambda_s/(m_ic + m_f); for L = K <= 0, rho(0) = 1/(1 + g|K|)
    g = GAMMA1 * LAMBDA_S / (masses1.m_ic + MF)
    assert g == pytest.approx(0.055, abs=0.003)
    for gain in (-0.5, -1.2, -4.0):
        assert cr.evaluate(c1, GAMMA1, gain, gain).rho_dc == pytest.approx(1 / (1 + g * abs(gain)), rel=1e-9)
    res = cr.evaluate(c1, GAMMA1, -4.5, 0.0)
    assert res.rho_dc == pytest.approx(abs(1 - g * 4.5), rel=1e-9)


def test_rho_is_formula_54_prime(c1):
    w = np.linspace(0, math.pi, 4001)
    z = np.exp(1j * w)
    g = (c1.c7 * z + c1.c5 * c1.c4 - c1.c1 * c1.c7) / (z**2 - (c1.c1 + c1.c6) * z + c1.c1 * c1.c6 - c1.c2 * c1.c5)
    for L, K in ((-1.2, -1.2), (-7.5, 1.0), (-30.0, -16.0)):
        rho = np.abs(1 - GAMMA1 * L * z * g / (1 + GAMMA1 * K * g))
        assert cr.evaluate(c1, GAMMA1, L, K).max_rho == pytest.approx(float(rho.max()), rel=1e-12)


def test_o2_in_percent_makes_inner_loop_unstable(c1):
    # SPEC 6.6: dF_e in percent turns L = K = -1.2 into -120: 1 + gamma K G has a root at about -3
    res = cr.evaluate(c1, GAMMA1, -120.0, -120.0)
    assert not res.inner_loop_stable
    assert res.inner_loop_radius == pytest.approx(3.0, abs=0.1)
    assert not res.holds
    # the same gains with fractions are stable but slow
    ok = cr.evaluate(c1, GAMMA1, -1.2, -1.2)
    assert ok.inner_loop_stable and ok.inner_loop_radius < 1


def test_unstable_inner_loop_fails_even_if_rho_small(c1):
    # large |K| can make max rho look fine while the inner loop diverges: holds must still be False
    res = cr.evaluate(c1, GAMMA1, -30.0, -60.0)
    assert not res.inner_loop_stable
    assert not res.holds


def test_admissible_L_range_at_K0(c1):
    ls = np.linspace(-45.0, 5.0, 501)  # step 0.1
    rho = cr.gain_region(c1, GAMMA1, ls, np.array([0.0]), points=2001)[0]
    ok = ls[rho < 1.0]
    assert ok.size
    assert np.all(np.diff(np.nonzero(rho < 1.0)[0]) == 1)  # one interval
    assert np.all(rho[ls > 0] > 1.0)  # positive L violates (wrong sign)

    def holds(L):
        return cr.evaluate(c1, GAMMA1, L, 0.0).holds

    # refine the lower edge by bisection on the full 4001-point criterion
    a, b = float(ok.min()) - 0.1, float(ok.min())
    assert not holds(a) and holds(b)
    for _ in range(30):
        m = (a + b) / 2
        a, b = (a, m) if holds(m) else (m, b)
    assert -38.0 < b < -35.0  # SPEC 9: K = 0: L in (-37, 0)
    assert holds(-1e-3) and not holds(1e-3) and not holds(0.0)  # upper edge at 0


def test_positive_L_violates(c1):
    for L, K in ((5.0, 0.0), (1.2, -1.2), (0.1, 0.0)):
        assert not cr.evaluate(c1, GAMMA1, L, K).holds


def test_admissible_ranges_summary(c1):
    r = cr.admissible_ranges(c1, GAMMA1)
    lo, hi = r["L_range_at_K0"]
    assert -37.5 <= lo <= -35.0 and -1.0 <= hi < 0.0
    lo, hi = r["L_eq_K_range"]
    assert -36.0 <= lo <= -33.5 and -1.0 <= hi < 0.0  # SPEC 9: L = K in [-34.7, -0.1]
    lo_any, _ = r["L_range_any_K"]
    assert -68.0 <= lo_any <= -64.0  # SPEC 9: K = -16: L in (-66, 0)


def test_gain_region_agrees_with_evaluate(c1):
    ls = np.array([-30.0, -4.5, -1.2, 2.0])
    ks = np.array([-16.0, -1.2, 0.0, 1.0, -120.0])
    grid = cr.gain_region(c1, GAMMA1, ls, ks, points=4001)
    for a, k in enumerate(ks):
        for b, L in enumerate(ls):
            res = cr.evaluate(c1, GAMMA1, L, k)
            if res.inner_loop_stable:
                assert grid[a, b] == pytest.approx(res.max_rho, rel=1e-12)
            else:
                assert grid[a, b] == math.inf


def test_sensor_lag_alone_keeps_criterion(c1):
    lag = cr.SensorDynamics.from_time_constant(0, 0.1, T_CYCLE1)
    assert lag.lag_pole == pytest.approx(math.exp(-1.0))
    res = cr.evaluate(c1, GAMMA1, -1.2, -1.2, lead=1, sensor=lag)
    assert res.max_rho == pytest.approx(0.989, abs=0.001)
    assert res.holds


def test_sensor_delay_needs_matching_lead(c1):
    # SPEC 6.7: lag tau = 0.1 s, a = exp(-T_cycle/tau) = exp(-1) at 1200 rpm, plus 1 cycle transport delay
    s = cr.SensorDynamics.from_time_constant(1, 0.1, T_CYCLE1)
    lead1 = cr.evaluate(c1, GAMMA1, -1.2, -1.2, lead=1, sensor=s)
    assert lead1.max_rho == pytest.approx(1.015, abs=0.002)
    assert 1.2 <= lead1.w_at_max <= 1.5
    assert not lead1.holds
    lead2 = cr.evaluate(c1, GAMMA1, -1.2, -1.2, lead=2, sensor=s)
    assert lead2.max_rho == pytest.approx(0.990, abs=0.002)
    assert lead2.holds


def test_sensor_delay_case2(c2):
    s = cr.SensorDynamics.from_time_constant(1, 0.1, 120.0 / 1800.0)
    gamma = MF / flow_ratio_case2()
    assert cr.evaluate(c2, gamma, -1.2, -1.2, lead=1, sensor=s).max_rho == pytest.approx(1.012, abs=0.002)


def test_varying_criterion_reduces_to_fixed_point_form(geom, c1):
    for L, K in ((-1.2, -1.2), (-4.5, 0.0), (-7.5, 1.0)):
        assert cr.evaluate_varying(c1, c1, GAMMA1, L, K) == pytest.approx(cr.evaluate(c1, GAMMA1, L, K).max_rho,
                                                                          rel=1e-12)
    # SPEC 6.5: p_e +/- 10 kPa between iterations gives max rho = 1.16 under (54) as printed
    lo = om.coefficients(om.gas_masses(geom, **{**CASE1, "p_e": 1.45e5}), MF)
    hi = om.coefficients(om.gas_masses(geom, **{**CASE1, "p_e": 1.65e5}), MF)
    worst = max(cr.evaluate_varying(lo, hi, GAMMA1, -1.2, -1.2), cr.evaluate_varying(hi, lo, GAMMA1, -1.2, -1.2))
    assert worst == pytest.approx(1.16, abs=0.01)


def test_point_criterion_uses_scenario(c1):
    scn = load_scenario("paper-case1")
    res, info = point_criterion(scn)
    assert res.max_rho == pytest.approx(cr.evaluate(c1, GAMMA1, -1.2, -1.2).max_rho, abs=1e-6)
    assert info["gains"] == [-1.2, -1.2]
    assert info["lead"] == 1
    assert info["gamma_mg"] == pytest.approx(20 / 1.1150, rel=1e-4)
    # sensor dynamics from the scenario flow into the criterion
    delayed = scn.model_copy(update={"lambda_sensor": LambdaSensorSection(delay_cycles=1, lag_s=0.1)})
    r1, _ = point_criterion(delayed)
    assert r1.max_rho == pytest.approx(1.015, abs=0.002) and not r1.holds
    lead2 = delayed.updated(learning={"lead": 2})
    r2, _ = point_criterion(lead2)
    assert r2.max_rho == pytest.approx(0.990, abs=0.002) and r2.holds


# --- CLI ------------------------------------------------------------------------------------------

runner = CliRunner()


def test_cli_criterion_holds_exit_0():
    r = runner.invoke(app, ["criterion", "--scenario", "paper-case1", "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["holds"] is True
    (p,) = data["points"]
    assert p["max_rho"] == pytest.approx(0.9764, abs=0.0001)
    assert p["rho_dc"] == pytest.approx(0.938, abs=0.0005)
    assert p["inner_loop_stable"] is True
    lo, hi = p["region"]["L_range_at_K0"]
    assert -37.5 <= lo <= -35.0 and hi < 0


def test_cli_criterion_table_exit_0():
    r = runner.invoke(app, ["criterion"])
    assert r.exit_code == 0, r.output
    assert "holds" in r.output and "0.9764" in r.output


@pytest.mark.parametrize("gains", ["5,0", "1.2,-1.2", "-120,-120", "-1.2,-120"])
def test_cli_criterion_violated_exit_1(gains):
    # the command docstring: exit 0 if (54') holds everywhere, 1 if not; positive L violates it
    r = runner.invoke(app, ["criterion", "--gains", gains, "--json"])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    data = json.loads(r.stdout)
    assert data["holds"] is False
    assert data["points"][0]["gains"] == [float(x) for x in gains.split(",")]


def test_cli_criterion_case2():
    r = runner.invoke(app, ["criterion", "-s", "paper-case2", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["points"][0]["max_rho"] == pytest.approx(0.976, abs=0.0005)


@pytest.mark.parametrize("gains", ["abc", "1,2,3", "-1.2", "nan,-1", "-1,inf"])
def test_cli_criterion_bad_gains_exit_2(gains):
    r = runner.invoke(app, ["criterion", "--gains", gains])
    assert r.exit_code == 2
    assert "--gains" in r.output
    assert "Traceback" not in r.output
    assert isinstance(r.exception, SystemExit)


def test_cli_criterion_unknown_scenario_exit_2():
    r = runner.invoke(app, ["criterion", "--scenario", "no-such-case"])
    assert r.exit_code == 2
    out = " ".join(r.output.split())
    assert "no-such-case" in out and "paper-case1" in out
    assert "Traceback" not in r.output
