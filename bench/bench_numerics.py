#!/usr/bin/env python3
"""Benchmark of the offline numerics (issues 2 and 18), run on purpose, not in CI.

    python bench/bench_numerics.py [--cycles 100000] [--rounds 3] [--json FILE]

Figures, each the median of ``--rounds`` rounds (wall clock and the process's CPU time; on a
loaded machine the CPU time is the figure that stands for an idle one):

* ``cycles_per_s``: engine cycles per second of the closed loop for one seed
  (``railcal.sim.offline.simulate``, paper-case1 and paper-case2; target >= 100,000);
* ``ensemble_command_s``: ``railcal simulate -s paper-case1 --gains auto --o2-noise 0.001``
  (100 noise seeds) as a new process, start-up included (target < 2 s);
* ``startup_s``: that process with ``--help`` only (imports and the command line);
* ``1500_cycles_and_summary_s``: one 1500-cycle run and its summary (no ensemble);
* ``auto_design_s``: one auto-gain design (``design_for_point``, paper-case1).

With ``RAILCAL_BENCH_PYTHONPATH`` set (a baseline copy of the package, e.g. the previous commit),
every round runs the baseline and then this tree, each in its own process, so both are measured
in the same sitting; the table shows both and the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

ENSEMBLE_ARGS = ["simulate", "-s", "paper-case1", "--gains", "auto", "--o2-noise", "0.001", "--quiet"]


def _child_run(args: list[str], env: dict) -> tuple[float, float]:
    """Wall and CPU seconds (user + system) of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(args, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def one_round(cycles: int) -> dict:
    """One round of every figure in this process (``--inner``), for the package on sys.path."""
    from railcal.scenario import load_scenario
    from railcal.sim.offline import design_for_point, run_summary, simulate, simulate_full

    out: dict = {}
    for name in ("paper-case1", "paper-case2"):
        scn = load_scenario(name)
        simulate(scn, 1000)  # warm caches and imports
        c0, t0 = time.process_time(), time.perf_counter()
        simulate(scn, cycles)
        out[f"{name}_cycles_per_s_wall"] = cycles / (time.perf_counter() - t0)
        out[f"{name}_cycles_per_s_cpu"] = cycles / (time.process_time() - c0)
        c0, t0 = time.process_time(), time.perf_counter()
        run_summary(scn, simulate_full(scn, 1500))
        out[f"{name}_1500_cycles_and_summary_s_wall"] = time.perf_counter() - t0
        out[f"{name}_1500_cycles_and_summary_s_cpu"] = time.process_time() - c0
    scn = load_scenario("paper-case1").updated(learning={"gains": "auto", "o2_noise_sigma": 0.001})
    c0, t0 = time.process_time(), time.perf_counter()
    design_for_point(scn, 0)
    out["auto_design_s_wall"], out["auto_design_s_cpu"] = time.perf_counter() - t0, time.process_time() - c0
    return out


def measure(pythonpath: str | None, cycles: int) -> dict:
    """One round for a package location (None = as installed), each part in a fresh process."""
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    res = subprocess.run([sys.executable, __file__, "--inner", "--cycles", str(cycles)], env=env, check=True,
                         capture_output=True, text=True)
    out = json.loads(res.stdout)
    cli = [sys.executable, "-c", "from railcal.cli.app import main; main()"]
    out["ensemble_command_s_wall"], out["ensemble_command_s_cpu"] = _child_run(cli + ENSEMBLE_ARGS, env)
    out["startup_s_wall"], out["startup_s_cpu"] = _child_run(cli + ["simulate", "--help"], env)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=100_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.inner:
        print(json.dumps(one_round(a.cycles)))
        return
    base = os.environ.get("RAILCAL_BENCH_PYTHONPATH")
    runs: dict[str, list[dict]] = {"baseline": [], "this": []} if base else {"this": []}
    for _ in range(a.rounds):
        if base:
            runs["baseline"].append(measure(base, a.cycles))
        runs["this"].append(measure(None, a.cycles))
    med = {k: {f: statistics.median(r[f] for r in rs) for f in rs[0]} for k, rs in runs.items()}
    load = os.getloadavg()[0]
    print(f"railcal offline benchmark  {time.strftime('%Y-%m-%d %H:%M')}  python {platform.python_version()}  "
          f"median of {a.rounds} rounds  load {load:.1f} on {os.cpu_count()} cores")
    cols = list(med)
    print(f"{'figure':40s}" + "".join(f"{c:>14s}" for c in cols) + ("   this/baseline" if base else ""))
    for f in med["this"]:
        vals = [med[c][f] for c in cols]
        line = f"{f:40s}" + "".join(f"{v:14.4g}" for v in vals)
        if base:
            line += f"   {med['this'][f] / med['baseline'][f]:.3f}"
        print(line)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"median": med, "rounds": runs, "load": load, "cycles": a.cycles}, fh, indent=2)


if __name__ == "__main__":
    main()
