#!/usr/bin/env python3
"""Benchmark of the offline closed loop (issue 2): engine cycles per second, single-threaded.

Run on purpose, not in CI: ``python bench/bench_numerics.py [--cycles 100000] [--json FILE]``.
Prints a table; the target is >= 50,000 cycles/s.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

from railcal.scenario import load_scenario
from railcal.sim.offline import run_summary, simulate


def measure(name: str, cycles: int, repeats: int) -> dict:
    scn = load_scenario(name)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(scn, cycles)
        best = min(best, time.perf_counter() - t0)
    t0 = time.perf_counter()
    tr = simulate(scn, 1500)
    run_summary(scn, tr)
    t1500 = time.perf_counter() - t0
    return {"scenario": name, "cycles": cycles, "seconds_best": best, "cycles_per_s": cycles / best,
            "simulate_1500_with_summary_s": t1500}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = [measure(n, a.cycles, a.repeats) for n in ("paper-case1", "paper-case2")]
    print(f"railcal closed-loop benchmark  {time.strftime('%Y-%m-%d')}  python {platform.python_version()}")
    print(f"{'scenario':14s} {'cycles':>8s} {'best s':>8s} {'cycles/s':>10s} {'1500 cyc + summary':>19s}")
    for r in rows:
        print(f"{r['scenario']:14s} {r['cycles']:8d} {r['seconds_best']:8.3f} {r['cycles_per_s']:10.0f} "
              f"{r['simulate_1500_with_summary_s']:17.3f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
