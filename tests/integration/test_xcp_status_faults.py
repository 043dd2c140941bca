"""`railcal status` on the XCP route (link state and error counts from the bus), master.upload's
length check, and STD_AXIS maps refused by name. Real XCP slave and daemon on python-can's virtual bus.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import can
import pytest
import typer
from conftest import ECU_SPEED, running_daemon, wait_until
from typer.testing import CliRunner
from xcp_helpers import config_toml, xcp_config

from railcal.cli import check_config, status
from railcal.errors import ConfigError
from railcal.sim.ecu import EcuSimulator
from railcal.sim.xcp_slave import XcpSlave
from railcal.xcp.a2l import A2l
from railcal.xcp.errors import A2lUnsupportedError, XcpError
from railcal.xcp.master import XcpMaster
from railcal.xcp.route import XcpRoute
from railcal.xcp.settings import XcpSection

ROOT = Path(__file__).resolve().parents[2]
ECU_A2L = ROOT / "dbc" / "railcal-ecu.a2l"

app = typer.Typer(pretty_exceptions_enable=False)
app.command("status")(status.command)
app.command("check-config")(check_config.command)
runner = CliRunner()


@pytest.fixture(scope="module")
def a2l(tmp_path_factory):
    with A2l(ECU_A2L, cache_dir=tmp_path_factory.mktemp("a2ldb")) as a:
        yield a


def status_json(cfg_file: Path, timeout: float = 1.5) -> tuple[int, dict]:
    r = runner.invoke(app, ["status", "--config", str(cfg_file), "--timeout", str(timeout), "--json"])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r.exit_code, json.loads(r.stdout)


@pytest.mark.xfail(strict=False, reason="issue 13: after the 10 s mute the daemon's reconnect attempts keep failing "
                   "(7 XCP errors in 25 s) on some runs; passes on others. Not yet diagnosed")
def test_status_shows_the_xcp_link_connected_then_reconnecting(scenario, tmp_path, channel, a2l):
    cfg = xcp_config(scenario, tmp_path, channel)
    # status runs in this process (the virtual bus): its start-up holds the GIL, the daemon's XCP
    # commands need room for that (a timeout here would be the test's, not the link's)
    out = cfg.output.model_copy(update={"xcp": cfg.output.xcp.model_copy(update={"timeout_ms": 500.0})})
    cfg = cfg.model_copy(update={"output": out})
    cfg_file = tmp_path / "railcal.toml"
    cfg_file.write_text(config_toml(cfg))
    with XcpSlave(a2l, "virtual", channel, fallback_timeout_s=0.5) as slave, running_daemon(cfg) as daemon, \
            can.Bus(interface="virtual", channel=channel, can_filters=EcuSimulator.receive_filters()) as bus:
        ecu = EcuSimulator(scenario, bus, speed=ECU_SPEED, min_timeout_wall_s=0.25, lockstep_s=0.25, xcp=slave,
                           xcp_cycle_ref="InjCorr_ThetaCycleRef")
        t = threading.Thread(target=ecu.run, args=(100000,), daemon=True)
        t.start()
        try:
            assert wait_until(lambda: daemon.xcp.route.writes >= 20, 30)
            code, rep = status_json(cfg_file)
            assert code == 0 and rep["daemon_running"]
            x = rep["xcp"]
            assert x["link"] == "connected" and x["errors"] == 0 and x["errors_by_code"] == {}, x
            assert x["responses"] > 10 and x["daq_packets"] > 2 and x["daemon_reports_xcp_error"] is False
            assert rep["bus"]["theta_seen"] and 0.5 <= rep["bus"]["theta"] <= 1.5  # theta from the read-back
            slave.mute(10.0)  # long enough for status to start up and listen inside it
            assert wait_until(lambda: daemon.xcp.session.state == "reconnecting", 10)
            code, rep = status_json(cfg_file, 3.0)
            x = rep["xcp"]
            assert x["link"] == "reconnecting", x
            assert x["connects"] >= 1 and x["unanswered"] >= 1 and x["errors"] >= 1 and x["responses"] == 0, x
            assert x["daemon_reports_xcp_error"] is True and "xcp" in rep["bus"]["freeze"]
            assert wait_until(lambda: daemon.xcp.session.state == "connected", 15)
            assert wait_until(lambda: status_json(cfg_file, 1.0)[1]["xcp"]["link"] == "connected", 20, poll=0.1)
            # the table names the link too
            table = runner.invoke(app, ["status", "--config", str(cfg_file), "--timeout", "1"]).stdout
            assert "XCP link" in table and "connected" in table and "XCP read-back" in table
        finally:
            ecu.stop()
            t.join(10)
    # nobody on the bus: silent, exit 1 (no status frame), no traceback
    code, rep = status_json(cfg_file, 0.5)
    assert code == 1 and rep["xcp"]["link"] == "silent" and rep["xcp"]["commands"] == 0


class ShortAnswers(XcpSlave):
    """A slave whose SHORT_UPLOAD answers lose their last byte while ``short`` is set (a broken ECU)."""

    short = False

    def handle(self, frame: bytes) -> bytes | None:
        reply = super().handle(frame)
        if self.short and frame and frame[0] == 0xF4 and reply and reply[0] == 0xFF:  # SHORT_UPLOAD answered
            return reply[:-1]
        return reply


def test_upload_checks_the_returned_length(a2l, channel):
    with ShortAnswers(a2l, "virtual", channel) as slave:
        m = XcpMaster(a2l, "virtual", channel, timeout_s=0.2)
        with m:
            assert m.read_characteristic("InjCorr_Theta") == 1.0
            slave.short = True
            with pytest.raises(XcpError) as e:
                m.read_characteristic("InjCorr_Theta")
            assert e.value.code == "SHORT_RESPONSE" and "1 of 2 bytes" in str(e.value.detail)
            assert not m.connected and m.stats.errors["SHORT_RESPONSE"] == 1
            with pytest.raises(XcpError) as e:  # a write's read-back: the same check, not a mismatch
                m.reconnect()
                m.write_characteristic("InjCorr_Theta", 1.1)
            assert e.value.code == "SHORT_RESPONSE" and m.stats.readback_mismatches == 0
            slave.short = False
            m.reconnect()
            assert m.write_characteristic("InjCorr_Theta", 1.1) == a2l.characteristic("InjCorr_Theta").quantize(1.1)


STD_AXIS_MAP = """
    /begin RECORD_LAYOUT RL_MAP_STD_UWORD
      AXIS_PTS_X 1 UWORD INDEX_INCR DIRECT
      AXIS_PTS_Y 2 UWORD INDEX_INCR DIRECT
      FNC_VALUES 3 UWORD COLUMN_DIR DIRECT
    /end RECORD_LAYOUT
    /begin CHARACTERISTIC Test_ThetaStdMap "theta per cell, breakpoints inside the map (STD_AXIS)"
      MAP 0x00010008 RL_MAP_STD_UWORD 0 CM_Theta 0.5 1.5
      /begin AXIS_DESCR STD_AXIS Eng_Speed CM_RpmAxis 2 0 6000
      /end AXIS_DESCR
      /begin AXIS_DESCR STD_AXIS Eng_FuelDesired CM_Mg 2 0 200
      /end AXIS_DESCR
    /end CHARACTERISTIC
"""


def test_std_axis_map_refused_naming_the_characteristic(tmp_path):
    group = "    /begin GROUP InjectorCorrection"
    text = ECU_A2L.read_text().replace(group, STD_AXIS_MAP + group)
    path = tmp_path / "std-axis.a2l"
    path.write_text(text)
    with A2l(path, cache_dir=tmp_path / "cache") as a:
        with pytest.raises(A2lUnsupportedError) as e:
            a.characteristic("Test_ThetaStdMap")
        msg = str(e.value)
        assert "Test_ThetaStdMap" in msg and "STD_AXIS" in msg and "COM_AXIS" in msg
        with pytest.raises(ConfigError) as ce:  # the route (daemon, status, monitor): a ConfigError, by name
            XcpRoute(a, XcpSection(a2l=str(path), characteristic="Test_ThetaStdMap"), (0.8, 1.25))
        assert "Test_ThetaStdMap" in str(ce.value) and "STD_AXIS" in str(ce.value)
