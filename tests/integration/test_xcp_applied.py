"""The applied-theta check over XCP: the read-back is theta_applied, its tolerance the characteristic's resolution.

A theta written over XCP is held as the raw value nearest to it: within half a step of the
characteristic's COMPU_METHOD and data type. The fixed tolerance of the bench echo (2e-4, the
RC_Theta resolution) would call every write of a coarse characteristic "not applied" and would
hide nothing on a fine one; :attr:`XcpRoute.applied_tolerance` follows the characteristic.
Against the real XCP slave on python-can's virtual bus.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from conftest import wait_until

from railcal.daemon.applied import AppliedTracker
from railcal.sim.xcp_slave import XcpSlave
from railcal.xcp.a2l import A2l
from railcal.xcp.route import XcpRoute, XcpSession
from railcal.xcp.settings import XcpSection

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"

EXTRA = """
    /begin COMPU_METHOD CM_Coarse "theta in steps of 0.01" LINEAR "%4.2" "-"
      COEFFS_LINEAR 0.01 0
    /end COMPU_METHOD
    /begin CHARACTERISTIC Test_ThetaCoarse "theta in one byte, 0.01 per bit"
      VALUE 0x00010008 RL_UBYTE 0 CM_Coarse 0.5 1.5
    /end CHARACTERISTIC
    /begin CHARACTERISTIC Test_ThetaRam "theta at an address the ECU overwrites (InjCorr_ThetaApplied)"
      VALUE 0x00020018 RL_UWORD 0 CM_Theta 0.5 1.5
    /end CHARACTERISTIC
"""


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    d = tmp_path_factory.mktemp("applied")
    group = "    /begin GROUP InjectorCorrection"
    text = ECU_A2L.read_text().replace(group, EXTRA + group)
    assert EXTRA in text
    (d / "ecu.a2l").write_text(text)
    with A2l(d / "ecu.a2l", cache_dir=d / "cache") as a:
        yield a


def section(characteristic: str) -> XcpSection:
    return XcpSection(a2l="builtin:railcal-ecu.a2l", characteristic=characteristic, timeout_ms=200,
                      reconnect_backoff_s=(0.1, 0.5))


def test_resolution_follows_compu_method_and_data_type(a2l):
    assert a2l.characteristic("InjCorr_Theta").resolution(1.0) == 2.0 ** -15  # RAT_FUNC 32768 per unit, UWORD
    assert a2l.characteristic("InjCorr_ThetaBE").resolution(1.0) == pytest.approx(2.0 ** -23)  # float32 at 1.0
    assert a2l.characteristic("InjCorr_ThetaBE").resolution(0.5) == 2.0 ** -24  # the larger side (up)
    assert a2l.characteristic("Test_ThetaCoarse").resolution(1.234) == pytest.approx(0.01)
    assert a2l.characteristic("InjCorr_ThetaCycleRef").resolution(255) == 1.0  # at the top: the step below
    bounds = (0.8, 1.25)
    assert XcpRoute(a2l, section("InjCorr_Theta"), bounds).applied_tolerance == pytest.approx(2.0 ** -15)
    assert XcpRoute(a2l, section("InjCorr_ThetaMap"), bounds).applied_tolerance == pytest.approx(2.0 ** -15)
    assert XcpRoute(a2l, section("Test_ThetaCoarse"), bounds).applied_tolerance == pytest.approx(0.01)
    assert XcpRoute(a2l, section("InjCorr_ThetaBE"), bounds).applied_tolerance == pytest.approx(2.0 ** -23)


def _run(a2l, channel, characteristic: str, thetas: list[float], ecu=None) -> tuple[XcpRoute, list[tuple[int, float]]]:
    """Deliver one theta per cycle reference, each after the previous one was read back; the echoes."""
    with XcpSlave(a2l, "virtual", channel) as slave:
        sec = section(characteristic)
        session = XcpSession(a2l, sec, "virtual", channel)
        route = XcpRoute(a2l, sec, (0.8, 1.25), None, session)
        session.start()
        stop = threading.Event()
        t = None
        if ecu is not None:
            t = threading.Thread(target=ecu, args=(slave, stop), daemon=True)
            t.start()
        echoes: list[tuple[int, float]] = []
        try:
            assert wait_until(lambda: route.link == "connected", 10)
            for ref, theta in enumerate(thetas):
                route.deliver(theta, 0, True, ref, lambda f: False)
                assert wait_until(lambda ref=ref: (echoes.extend(route.applied_echoes()) or True)
                                  and any(r == ref for r, _ in echoes), 5), (ref, echoes[-3:])
        finally:
            stop.set()
            if t is not None:
                t.join(5)
            route.close()
    return route, echoes


def _judge(tracker: AppliedTracker, thetas: list[float], echoes: list[tuple[int, float]]) -> list[bool]:
    """The daemon's use of the tracker: sent(ref, theta), echo(ref, read-back, no reference), check."""
    for ref, theta in enumerate(thetas):
        tracker.sent(ref, theta)
    for ref, value in echoes:
        tracker.echo(ref, value, None)
    return [tracker.check(ref + 1).differs for ref in range(len(thetas))]  # check(c) judges injection c - 1


def test_coarse_characteristic_applied_within_its_step_not_the_fixed_tolerance(a2l, channel):
    thetas = [0.95 + 0.0037 * k for k in range(25)]  # between the 0.01 steps: up to 0.005 from what is held
    route, echoes = _run(a2l, channel, "Test_ThetaCoarse", thetas)
    c = a2l.characteristic("Test_ThetaCoarse")
    assert [v for _, v in echoes] == [c.quantize(t) for t in thetas]  # the read-back: what the ECU holds
    assert max(abs(v - t) for (_, v), t in zip(echoes, thetas)) > 2e-4
    assert _judge(AppliedTracker(tolerance=route.applied_tolerance), thetas, echoes) == [False] * len(thetas)
    fixed = _judge(AppliedTracker(), thetas, echoes)  # the bench echo's fixed 2e-4
    assert sum(fixed) > len(thetas) // 2


def test_fine_characteristic_catches_what_a_fixed_tolerance_lets_pass(a2l, channel):
    """InjCorr_Theta holds 2^-15 steps: a theta the ECU holds 1.5e-4 off is not applied (2e-4 would pass it)."""
    thetas = [1.0 + 0.01 * k for k in range(10)]
    route, echoes = _run(a2l, channel, "InjCorr_Theta", thetas)
    ok = _judge(AppliedTracker(tolerance=route.applied_tolerance), thetas, echoes)
    assert ok == [False] * len(thetas)
    off = [(r, v + 5 * 2.0 ** -15) for r, v in echoes]  # five steps (1.5e-4) off: another value than railcal's
    assert _judge(AppliedTracker(tolerance=route.applied_tolerance), thetas, off) == [True] * len(thetas)
    assert _judge(AppliedTracker(), thetas, off) == [False] * len(thetas)


def test_value_the_ecu_overwrote_is_not_applied(a2l, channel):
    def ecu(slave, stop):  # the ECU writes its own value into the characteristic's RAM
        while not stop.is_set():
            slave.publish({"InjCorr_ThetaApplied": 0.9}, "10ms")
            time.sleep(0)

    thetas = [1.1] * 30
    route, echoes = _run(a2l, channel, "Test_ThetaRam", thetas, ecu=ecu)
    assert route.readback_mismatches >= 1
    verdict = _judge(AppliedTracker(tolerance=route.applied_tolerance), thetas, echoes)
    mismatched = {r for r, v in echoes if v == pytest.approx(0.9, abs=1e-4)}
    assert mismatched and all(verdict[r] for r in mismatched)
