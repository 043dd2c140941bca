"""``railcal monitor`` trend lines: theta, O2 error, the fuel error it implies, measured O2 and lambda
over the last N engine cycles, from the real recording tests/data/demo-case1.blf (paper case 1
with the daemon) fed offline and played onto a python-can virtual bus."""

from __future__ import annotations

import json
import math
import threading
import uuid
from pathlib import Path

import can
import pytest
from rich.console import Console
from typer.testing import CliRunner

from railcal.config import load_config
from railcal.diag.monitor import SPARK_BLOCKS, MonitorState, monitor, render, sparkline
from railcal.numerics.constants import LAMBDA_S, R_AIR

DATA = Path(__file__).resolve().parents[1] / "data"
LOG, CFG = DATA / "demo-case1.blf", DATA / "demo-case1.toml"


def test_sparkline_heights():
    assert sparkline([0, 7]) == SPARK_BLOCKS[0] + SPARK_BLOCKS[-1]
    assert sparkline([1.0, None, math.nan, 2.0]) == "▁  █"
    assert sparkline([5, 5, 5]) == SPARK_BLOCKS[3] * 3
    assert sparkline(range(100), width=8) == "▁▂▃▄▅▆▇█"
    assert sparkline([0, 10], lo=0, hi=20) == "▁▅"
    assert sparkline([]) == "" and sparkline([None, None]) == "  "


@pytest.fixture(scope="module")
def fed():
    cfg = load_config(CFG)
    st = MonitorState(cfg, trend_cycles=30)
    for m in can.LogReader(str(LOG)):
        st.feed(m)
    return cfg, st, st.snapshot()


def test_trend_keeps_the_last_n_cycles(fed):
    _, st, snap = fed
    tr = snap["trend"]
    assert snap["engine_cycles"] > 300
    assert tr["cycles"] == list(range(snap["engine_cycles"] - 30, snap["engine_cycles"]))
    assert all(len(tr[k]) == 30 for k in ("theta", "o2_error", "fuel_error_mg", "o2_measured", "lambda_measured"))
    assert all(0.8 <= v <= 1.25 for v in tr["theta"])  # the RC_Theta theta, clamped by the daemon
    assert len(set(tr["theta"])) > 3  # the learned 10-cycle pattern, not one value


def test_fuel_error_is_the_o2_error_through_the_inverted_model(fed):
    """delta m_f = -e (m_ic + m_des)/lambda_s, m_ic = eta_v p_i V_ivc / (R T_i) (eqs 21, 24), by hand."""
    cfg, st, snap = fed
    v = st.chain.last_sample.values
    geom = cfg.engine.to_geometry()
    m_ic = cfg.model.volumetric_efficiency * v["intake_pressure"] * geom.v_ivc_m3 / (R_AIR * v["intake_temp"])
    e = snap["trend"]["o2_error"][-1]
    assert e is not None and e != 0.0
    expect_mg = -e * (m_ic + v["fuel_desired"]) / LAMBDA_S * 1e6
    assert snap["trend"]["fuel_error_mg"][-1] == pytest.approx(expect_mg, rel=1e-9)
    assert 0.05 < abs(expect_mg) < 5.0  # a fraction of the 20 mg desired fuel


def test_lambda_trend_is_the_sensor_reading(fed):
    from railcal.numerics.o2model import lambda_to_o2

    _, st, snap = fed
    f_e = st.chain.last_sample.values["exhaust_o2"]  # the last closed cycle's LAMBDA_Status.Lambda, as O2
    assert snap["trend"]["o2_measured"][-1] == f_e
    lam = snap["trend"]["lambda_measured"][-1]
    assert lambda_to_o2(lam) == pytest.approx(f_e, rel=1e-12)
    lam_signal = snap["inputs"]["exhaust_o2"]["value"]  # the last frame's lambda (after that cycle)
    assert abs(lam - lam_signal) < 0.05


def test_live_view_draws_the_trends(fed):
    _, _, snap = fed
    con = Console(width=140, record=True, color_system=None)
    con.print(render(snap))
    text = con.export_text()
    assert "trends: last 30 engine cycles" in text
    line = next(ln for ln in text.splitlines() if "theta" in ln and any(b in ln for b in SPARK_BLOCKS))
    assert sum(line.count(b) for b in SPARK_BLOCKS) == 30
    for label in ("O2 error e", "fuel error", "O2 measured", "lambda"):
        assert label in text


def test_monitor_on_a_virtual_bus_then_json(tmp_path):
    """The library loop on a real virtual bus: the recording is played onto it, the monitor listens."""
    cfg = load_config(CFG)
    channel = f"trend-{uuid.uuid4().hex[:8]}"
    listen = can.Bus(interface="virtual", channel=channel)
    st = MonitorState(cfg, trend_cycles=12)
    stop = threading.Event()
    frames = list(can.LogReader(str(LOG)))
    result = {}
    th = threading.Thread(target=lambda: result.update(snap=monitor(listen, st, stop=stop)))
    th.start()
    with can.Bus(interface="virtual", channel=channel) as player:
        for m in frames:
            player.send(m)
    end_wait = threading.Event()
    while st.frames < len(frames) and not end_wait.wait(0.02):
        pass
    stop.set()
    th.join(60)
    listen.shutdown()
    snap = result["snap"]
    assert snap["frames"] == len(frames)
    assert len(snap["trend"]["cycles"]) == 12
    json.dumps(snap["trend"], allow_nan=False)  # JSON-ready (None for unknown)


def test_cli_trend_option_is_validated():
    from railcal.cli.app import app

    r = CliRunner().invoke(app, ["monitor", "--config", str(CFG), "--trend", "-1"])
    assert r.exit_code == 2
