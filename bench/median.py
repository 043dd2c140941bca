#!/usr/bin/env python3
"""Medians of repeated bus-benchmark runs (the JSON files of ``bench/bench_bus.py``), their spread, and
the ratio to a baseline's medians (the previous code measured in the same boot).

    python bench/median.py run1.json run2.json run3.json [--baseline b1.json b2.json b3.json] [--json OUT]

``bench_bus.py --repeat N [--baseline DIR]`` runs the benchmark N times (interleaved with the baseline
copy) and prints this table itself. A figure missing from a run (a section not run, a baseline that
lacks it) is left out of that run's values; the count column says how many runs gave it.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Callable
from pathlib import Path

# (name, unit, how it is read from one run's JSON)
Getter = Callable[[dict], object]


def _row(res: dict, section: str, name: str) -> dict:
    return next((r for r in res.get(section) or [] if r.get("name") == name), {})


def _share(a: object, b: object) -> float | None:
    return a / b if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b else None  # type: ignore[operator]


def _cycle_cpu_us(res: dict) -> float | None:
    """Daemon CPU per engine cycle of the quiet capacity run: relevant frames per cycle x CPU per frame."""
    q = _row(res, "capacity", "quiet")
    return res["meta"].get("relevant_per_cycle", 6) * q["cpu_us_per_relevant"] if q else None


def _cycle_cpu_share(res: dict) -> float | None:
    return _share((res.get("compute") or {}).get("encode_us_p50"), _cycle_cpu_us(res))


def _stall_lost(res: dict) -> int | None:
    st = res.get("stall")
    if not st:
        return None
    return st["relevant_lost"] + st["kernel_drops"] + st["e2e_lost"] + st["e2e_sequence_errors"]


def _loss_lost(res: dict) -> int | None:
    lv = res.get("loss")
    if not lv:
        return None
    return lv["relevant_lost"] + lv["kernel_drops"] + lv["e2e_lost"] + lv["e2e_sequence_errors"]


FIGURES: list[tuple[str, str, Getter]] = [
    ("capacity.quiet.per_core_s", "frames/s", lambda r: _row(r, "capacity", "quiet").get("relevant_per_core_s")),
    ("capacity.quiet.cpu_us_per_frame", "us", lambda r: _row(r, "capacity", "quiet").get("cpu_us_per_relevant")),
    ("capacity.flood_filters.cpu_us_per_frame", "us",
     lambda r: _row(r, "capacity", "flood-filters").get("cpu_us_per_relevant")),
    ("capacity.flood_nofilters.cpu_us_per_frame", "us",
     lambda r: _row(r, "capacity", "flood-nofilters").get("cpu_us_per_relevant")),
    ("capacity.quiet.cpu_us_per_cycle", "us", _cycle_cpu_us),
    ("anchor.quiet.cpu_us_per_frame", "us", lambda r: _row(r, "anchor", "quiet").get("cpu_us_per_relevant")),
    ("anchor.quiet.cpu_us_per_cycle", "us", lambda r: _row(r, "anchor", "quiet").get("cpu_us_per_cycle")),
    ("anchor.flood_filters.cpu_us_per_frame", "us",
     lambda r: _row(r, "anchor", "flood-filters").get("cpu_us_per_relevant")),
    ("anchor.quiet.railcal_over_naive", "x", lambda r: _share(_row(r, "capacity", "quiet").get("cpu_us_per_relevant"),
                                                              _row(r, "anchor", "quiet").get("cpu_us_per_relevant"))),
    ("candump.backlog.cpu_us_per_frame", "us", lambda r: (r.get("candump_capacity") or {}).get("cpu_us_per_frame")),
    ("peer.live.cpu_ratio", "x", lambda r: ((r.get("loss") or {}).get("peer") or {}).get("cpu_ratio")),
    ("peer.live.candump_cpu_us_per_frame", "us",
     lambda r: ((r.get("loss") or {}).get("peer") or {}).get("cpu_us_per_frame")),
    ("loss.lost", "frames", _loss_lost),
    ("loss.cpu_us_per_frame", "us", lambda r: (r.get("loss") or {}).get("cpu_us_per_relevant")),
    ("latency.cycles", "cycles", lambda r: ((r.get("loss") or {}).get("latency") or {}).get("cycles")),
    ("latency.p50_ms", "ms", lambda r: ((r.get("loss") or {}).get("latency") or {}).get("p50_ms")),
    ("latency.p99_ms", "ms", lambda r: ((r.get("loss") or {}).get("latency") or {}).get("p99_ms")),
    ("latency.max_ms", "ms", lambda r: ((r.get("loss") or {}).get("latency") or {}).get("max_ms")),
    ("latency.within_2ms", "share", lambda r: ((r.get("loss") or {}).get("latency") or {}).get("within_2ms")),
    ("latency.within_10ms", "share", lambda r: ((r.get("loss") or {}).get("latency") or {}).get("within_10ms")),
    ("compute.learner_us_p50", "us", lambda r: (r.get("compute") or {}).get("learner_us_p50")),
    ("compute.theta_frame_us_p50", "us", lambda r: (r.get("compute") or {}).get("encode_us_p50")),
    ("compute.total_us_p50", "us", lambda r: (r.get("compute") or {}).get("total_us_p50")),
    ("compute.theta_frame_share_of_total", "share",
     lambda r: _share((r.get("compute") or {}).get("encode_us_p50"), (r.get("compute") or {}).get("total_us_p50"))),
    ("compute.theta_frame_share_of_cycle_cpu", "share", _cycle_cpu_share),
    ("stall.catch_up_ms", "ms", lambda r: (r["stall"]["catch_up_s"] * 1e3) if r.get("stall") else None),
    ("stall.lost", "frames", _stall_lost),
]


def figures(res: dict) -> dict[str, float]:
    """The figures of one run (only those it has, finite numbers)."""
    out = {}
    for name, _unit, get in FIGURES:
        try:
            v = get(res)
        except (KeyError, TypeError, ZeroDivisionError):
            v = None
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[name] = float(v)
    return out


def summarise(runs: list[dict], baseline: list[dict] | None = None) -> dict[str, dict]:
    """Per figure: median, min, max, count over ``runs``; the baseline's median and current / baseline."""
    per = [figures(r) for r in runs]
    base = [figures(r) for r in baseline or []]
    out: dict[str, dict] = {}
    for name, unit, _get in FIGURES:
        vals = [f[name] for f in per if name in f]
        if not vals:
            continue
        med = statistics.median(vals)
        row = {"unit": unit, "median": med, "min": min(vals), "max": max(vals), "n": len(vals), "values": vals}
        bvals = [f[name] for f in base if name in f]
        if bvals:
            bmed = statistics.median(bvals)
            row.update(base_median=bmed, base_n=len(bvals), base_values=bvals,
                       ratio=med / bmed if bmed else None)
        out[name] = row
    return out


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    a = abs(x)
    return f"{x:.0f}" if a >= 1000 else f"{x:.1f}" if a >= 10 else f"{x:.3f}" if a >= 0.01 or a == 0 else f"{x:.2e}"


def table(summary: dict[str, dict], runs: int, baseline_runs: int = 0) -> str:
    head = f"medians of {runs} run{'s' if runs != 1 else ''}"
    if baseline_runs:
        head += f", baseline {baseline_runs} run{'s' if baseline_runs != 1 else ''} in the same boot (ratio = this / baseline)"
    lines = [head, f"  {'figure':42s} {'unit':>8s} {'median':>9s} {'min':>9s} {'max':>9s} {'spread':>7s} {'n':>2s}"
             + (f" {'baseline':>9s} {'ratio':>6s}" if baseline_runs else "")]
    for name, r in summary.items():
        spread = (r["max"] - r["min"]) / abs(r["median"]) if r["median"] else None
        line = (f"  {name:42s} {r['unit']:>8s} {_num(r['median']):>9s} {_num(r['min']):>9s} {_num(r['max']):>9s} "
                f"{(f'{spread:.0%}' if spread is not None else '-'):>7s} {r['n']:2d}")
        if baseline_runs:
            ratio = r.get("ratio")
            line += f" {_num(r.get('base_median')):>9s} {(f'{ratio:.2f}' if ratio is not None else '-'):>6s}"
        lines.append(line)
    return "\n".join(lines)


def load(paths: list[str]) -> list[dict]:
    out = []
    for p in paths:
        try:
            out.append(json.loads(Path(p).read_text()))
        except (OSError, ValueError) as exc:
            raise SystemExit(f"error: {p}: {exc}") from None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="JSON files of bench_bus.py runs of the code under test")
    ap.add_argument("--baseline", nargs="*", default=[], help="JSON files of the baseline's runs (same boot)")
    ap.add_argument("--json", default=None, help="write the summary here")
    a = ap.parse_args(argv)
    runs, base = load(a.runs), load(a.baseline)
    summary = summarise(runs, base)
    if not summary:
        print("error: no figures in these files (not bench_bus.py JSON?)", file=sys.stderr)
        return 1
    print(table(summary, len(runs), len(base)))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"runs": a.runs, "baseline": a.baseline, "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
