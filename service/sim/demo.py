"""The embedded default: ECU simulator and daemon on python-can's in-process ``virtual`` bus.

Both run in this process (the daemon in a thread), exchanging real frames encoded with the bench
DBC; no hardware, no root. The daemon runs the scenario's calibrator (:func:`config_for_scenario`),
so its figures are those of ``railcal simulate`` on the same scenario, up to the resolution of the
bus signals and the noise realisation. The summary has the fuel fields of ``railcal simulate`` plus
frame counts.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from railcal.codec.inputs import InputCodec
from railcal.config import DaemonConfig, load_config
from railcal.daemon.service import Daemon
from railcal.errors import ConfigError
from railcal.scenario import Scenario
from railcal.shipped import shipped_file
from railcal.sim.ecu import EcuSimulator
from railcal.sim.metrics import fuel_summary
from railcal.sim.report import theta_figures


def bench_config_path() -> Path:
    return shipped_file("railcal-bench.toml")


EXHAUST_O2_CONCENTRATION = {"message": "LAMBDA_Status", "signal": "O2", "quantity": "o2_mole_fraction"}
"""The bench lambda module's O2 concentration: the exhaust O2 input when overrun adaptation is on
(the daemon refuses lambda for it, which saturates in fuel cut-off)."""


def config_for_scenario(scn: Scenario, state_dir: Path, interface: str = "virtual",
                        channel: str = "railcal-demo") -> DaemonConfig:
    """The bench configuration (``dbc/railcal-bench.toml``) running the scenario's calibrator.

    The scenario's calibrator sections replace the bench's wholesale: ``learning`` and ``cells``
    as they are, ``model`` as the calibrator uses it (:attr:`Scenario.calibrator_model`) and
    ``guard`` with ``activation_cycles`` from ``activation_cycle``
    (:attr:`Scenario.calibrator_guard`). The engine and the injector are the scenario's engine and
    model injector; bus and state directory are the arguments. With overrun adaptation the exhaust
    O2 input is :data:`EXHAUST_O2_CONCENTRATION`.
    """
    raw = load_config(bench_config_path()).model_dump()
    raw.update(engine=scn.engine.model_dump(), injector=scn.model_injector.model_dump(),
               learning=scn.learning.model_dump(), guard=scn.calibrator_guard.model_dump(),
               cells=scn.cells.model_dump(), model=scn.calibrator_model.model_dump())
    raw["bus"].update(interface=interface, channel=channel)
    raw["state"]["directory"] = state_dir
    if scn.learning.overrun_adaptation:
        raw["inputs"]["exhaust_o2"] = dict(EXHAUST_O2_CONCENTRATION)
    return DaemonConfig.model_validate(raw)


RATE_UNCHECKED_PER_S = 1e12
"""``max_rate_per_s`` of the demo's inputs: above any change of these signals within a millisecond
(the codec's shortest rate interval), i.e. no rate-of-change rejection."""


ECU_MESSAGE_OUTPUT: dict[str, Any] = {"route": "ecu-message", "dbc": "j1939-trim.dbc", "theta_message": "INJ_TRIM",
                      "theta_signal": "InjQtyTrim", "theta_form": "percent", "source_address": 0x2A}
"""``railcal demo --route ecu-message``: theta as an ECU's own J1939 trim message (dbc/j1939-trim.dbc:
one 16-bit signed percent trim, no CRC, no counter, no cell), sent with source address 0x2A."""


TRIM_THETA_RANGE = (0.5, 1.5)
"""theta range of the example trim message's InjQtyTrim (-50..+50 %)."""


def demo_config(scn: Scenario, state_dir: Path, channel: str, min_timeout_wall_s: float = 0.0,
                route: str = "bench") -> DaemonConfig:
    """:func:`config_for_scenario` on a virtual channel, with the wall-clock checks of the inputs
    fitted to the ECU simulator, which runs ``speed`` times faster than real time:

    - the ECU simulator stamps its frames with the engine clock, so the daemon judges ages in
      engine time and a loaded machine cannot make an input stale; ``min_timeout_wall_s`` > 0
      still floors the timeouts (for a run without engine stamps);
    - no rate-of-change check: it judges changes per wall second, which the time scale multiplies
      (the noisy exhaust pressure of paper case 2 at 20x exceeds 4 MPa/s), and the scenario's engine
      steps between operating points within one cycle, which a real engine cannot do and the
      bench's limits refuse for two frames (engine speed 6000 rpm/s), so the daemon would see each
      step a cycle late. ``railcal simulate`` has neither check.
    """
    cfg = config_for_scenario(scn, state_dir, "virtual", channel)
    raw = cfg.model_dump()
    if route == "ecu-message":
        raw["dbc"] = list(raw["dbc"]) + ["builtin:" + ECU_MESSAGE_OUTPUT["dbc"]]
        raw["output"] = {**{k: v for k, v in raw["output"].items()
                            if k not in ("cell_signal", "valid_signal", "cycle_ref_signal")}, **ECU_MESSAGE_OUTPUT}
        # no cycle reference in this message: the lockstepped ECU takes the first frame after a
        # cycle's close as its answer, so the periodic repeat must not come between (at most 1 s)
        raw["output"]["theta_period_ms"] = 1000.0
        lo, hi = TRIM_THETA_RANGE  # what a +/-50 % trim signal can carry
        raw["learning"]["theta_min"] = max(raw["learning"]["theta_min"], lo)
        raw["learning"]["theta_max"] = min(raw["learning"]["theta_max"], hi)
    elif route not in ("bench", "xcp"):  # xcp: run_demo puts the output on the XCP route (xcp_config)
        raise ConfigError(f"--route: {route!r} is not available in the demo (bench, ecu-message, xcp)")
    codec = InputCodec(DaemonConfig.model_validate(raw))
    for name, ch in codec.channels.items():
        spec = raw["inputs"][name]
        if min_timeout_wall_s:
            spec["timeout_ms"] = 1000.0 * max(ch.timeout_s, min_timeout_wall_s)
        if ch.max_rate is not None:
            spec["max_rate_per_s"] = RATE_UNCHECKED_PER_S
    return DaemonConfig.model_validate(raw)


XCP_DEMO = {"a2l": "builtin:railcal-ecu.a2l", "characteristic": "InjCorr_Theta",
            "cycle_ref_characteristic": "InjCorr_ThetaCycleRef"}
"""``[output.xcp]`` of ``railcal demo --route xcp``: the simulated ECU's A2L, its one theta VALUE."""


XCP_THETA_LIMITS = (0.5, 1.5)
"""Lower/upper limits of ``InjCorr_Theta`` in dbc/railcal-ecu.a2l."""


def xcp_config(cfg: DaemonConfig, xcp: dict | None = None) -> DaemonConfig:
    """``cfg`` on the XCP route (theta into the A2L characteristic; the inputs stay DBC frames)."""
    out = {**cfg.output.model_dump(), "route": "xcp", "xcp": dict(xcp or XCP_DEMO)}
    lo, hi = XCP_THETA_LIMITS  # the characteristic's A2L limits: theta must fit them
    learning = {**cfg.learning.model_dump(), "theta_min": max(cfg.learning.theta_min, lo),
                "theta_max": min(cfg.learning.theta_max, hi)}
    return DaemonConfig.model_validate({**cfg.model_dump(), "output": out, "learning": learning})


def run_demo(scn: Scenario, cycles: int, speed: float, state_dir: Path,
             progress: Callable[[int], None] | None = None, lockstep_s: float = 30.0,
             min_timeout_wall_s: float = 0.0, route: str = "bench", late_share: float = 0.0,
             fallback: tuple[int, int] | None = None) -> dict:
    """Run the closed loop over the virtual bus and return the summary.

    :param cycles: engine cycles the ECU simulator runs.
    :param speed: engine time / wall time of the ECU simulator.
    :param state_dir: the daemon's state directory.
    :param progress: called with each engine cycle number.
    :param lockstep_s: how long (wall s) the ECU waits before an injection for the theta that answers
        its cycle (:class:`EcuSimulator`); a miss injects with the last theta received. The wait
        ends as soon as the theta arrives, so only a starved or stopped daemon costs time.
    :param min_timeout_wall_s: floor (wall s) of the ECU's theta timeout, after which it falls back
        to theta = 1, and of the daemon's input timeouts (:func:`demo_config`). 0: engine time only.
    :param route: ``"bench"`` (RC_Theta) or ``"ecu-message"`` (an ECU's own J1939 trim message).
    :param late_share: seeded share of the answers that miss the ECU's latch (the ECU injects
        with the answer before).
    :param fallback: (first, last) engine cycle during which the ECU ignores railcal (theta = 1).

    The result does not depend on the machine's load: the ECU stamps its frames with the engine
    clock, waits (lockstep) for the answer to each cycle before injecting, and judges its own
    theta timeout in engine time.
    """
    channel = f"railcal-demo-{uuid.uuid4().hex[:8]}"
    cfg = demo_config(scn, state_dir, channel, min_timeout_wall_s, route)
    slave = None
    xcp_cycle_ref = None
    if route == "xcp":
        from railcal.sim.xcp_slave import XcpSlave
        from railcal.xcp.settings import load_a2l

        cfg = xcp_config(cfg)
        xcp = cfg.output.xcp
        assert xcp is not None  # xcp_config puts the route's [output.xcp] section in
        slave = XcpSlave(load_a2l(xcp), "virtual", channel, fallback_timeout_s=0.5).start()
        xcp_cycle_ref = xcp.cycle_ref_characteristic
    first_learning: list[int] = []
    fe_pred = np.full(cycles, np.nan)
    fe_meas = np.full(cycles, np.nan)
    learning = np.zeros(cycles, dtype=bool)
    freeze = np.zeros(cycles, dtype=int)
    theta_sent = np.full(cycles, np.nan)

    def on_cycle(res, sample):
        k = sample.counter if sample.counter is not None else res.index
        if res.learning and not first_learning:
            first_learning.append(k)
        if 0 <= k < cycles:
            fe_pred[k] = np.nan if res.fe_predicted is None else res.fe_predicted
            fe_meas[k] = np.nan if res.fe_measured is None else res.fe_measured
            learning[k] = res.learning
            freeze[k] = res.freeze
            theta_sent[k] = res.theta

    daemon = Daemon(cfg, on_cycle=on_cycle)
    thread = threading.Thread(target=daemon.run, name="railcal-daemon", daemon=True)
    thread.start()
    daemon.edge.up.wait(5.0)
    ecu_route = daemon.route  # the ECU decodes exactly what the daemon's route encodes
    try:
        with can.Bus(interface="virtual", channel=channel, can_filters=ecu_route.receive_filters() or None,
                     preserve_timestamps=True) as bus:
            ecu = EcuSimulator(scn, bus, speed=speed, min_timeout_wall_s=min_timeout_wall_s, lockstep_s=lockstep_s,
                               route=ecu_route if slave is None else None, engine_timestamps=True,
                               late_share=late_share, fallback=fallback, xcp=slave,
                               xcp_cycle_ref=xcp_cycle_ref)
            rec = ecu.run(cycles, progress)
        daemon.stop()
        thread.join(timeout=10.0)
    finally:
        if slave is not None:
            slave.stop()
    activation = first_learning[0] if first_learning else cycles
    desired = np.array(rec.desired_mg)
    actual = np.array(rec.actual_mg)
    s = fuel_summary(desired, actual, activation, window=cfg.learning.cycles_per_iteration)
    counters = daemon.counters()
    learner = daemon.learner
    s.update({
        "scenario": scn.name,
        "cycles": len(actual),
        "speed": speed,
        "activation_cycle": activation,
        **theta_figures(rec.theta, cfg.learning.cycles_per_iteration),
        "theta_by_cell": {str(c): e.mean_theta() for c, e in sorted(learner.cells.items())},
        "frames_rx": counters["frames_rx"],
        "frames_tx": counters["frames_tx"],
        "frames_rejected": counters["frames_rejected"],
        "ecu_frames_tx": rec.frames_tx,
        "ecu_theta_rx": rec.theta_rx,
        "ecu_theta_rejected": rec.theta_rejected,
        "ecu_fallbacks": rec.fallbacks,
        "ecu_lockstep_waits": ecu.lockstep_waits,
        "ecu_lockstep_misses": ecu.lockstep_misses,
        "ecu_late_injections": ecu.late_injections,
        "route": route,
        "theta_target": daemon.route.target,
        "on_time_share": counters.get("on_time_share"),
        **({k: counters[k] for k in ("xcp_writes", "xcp_readback_mismatches", "xcp_errors")} if route == "xcp" else {}),
        "daemon": counters,
        "_trace": {"desired_mg": desired, "actual_mg": actual, "theta": np.array(rec.theta),
                   "fe_predicted": fe_pred[:len(actual)], "fe_measured": fe_meas[:len(actual)],
                   "learning": learning[:len(actual)], "freeze": freeze[:len(actual)],
                   "theta_sent": theta_sent[:len(actual)]},
    })
    if learner.adapter is not None:
        s["sensor_offsets"] = learner.offsets()
        s["overrun_adaptations"] = learner.adapter.adaptations
    return s
