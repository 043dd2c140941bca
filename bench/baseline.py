#!/usr/bin/env python3
"""A baseline copy of railcal at a git revision, arranged as an importable ``railcal`` package, for
``bench/bench_bus.py --baseline DIR`` (and ``RAILCAL_BENCH_PYTHONPATH=DIR bash bench/run-vm``).

    python bench/baseline.py REV DIR        # e.g. python bench/baseline.py HEAD~1 /tmp/railcal-base

The tree's layout is mapped as pyproject.toml's ``package-dir`` does: ``service/`` -> ``railcal/``,
``cli/`` -> ``railcal/cli/``, ``dbc/`` -> ``railcal/dbc/``. DIR must not exist or be empty.
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = {"service/": "railcal/", "cli/": "railcal/cli/", "dbc/": "railcal/dbc/"}


def make_baseline(rev: str, dest: Path, repo: Path = ROOT) -> Path:
    """Write ``railcal/`` of ``rev`` into ``dest``; returns ``dest``.

    :param rev: any git revision of ``repo``
    :param dest: a new or empty directory
    :raises SystemExit: the revision is unknown or ``dest`` is not empty
    """
    if dest.exists() and any(dest.iterdir()):
        raise SystemExit(f"error: {dest} is not empty")
    proc = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", rev, *LAYOUT],
                          capture_output=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: git archive {rev}: {proc.stderr.decode(errors='replace').strip()}")
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(proc.stdout)) as tar:
        for m in tar.getmembers():
            if not m.isfile():
                continue
            prefix = max((p for p in LAYOUT if m.name.startswith(p)), key=len)
            target = dest / (LAYOUT[prefix] + m.name[len(prefix):])
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(tar.extractfile(m).read())  # type: ignore[union-attr]
    if not (dest / "railcal" / "__init__.py").is_file():
        raise SystemExit(f"error: {rev} has no service/__init__.py")
    return dest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rev", help="git revision (commit, branch, HEAD~1)")
    ap.add_argument("dest", type=Path, help="new directory; it receives railcal/")
    a = ap.parse_args(argv)
    make_baseline(a.rev, a.dest)
    print(f"baseline {a.rev} in {a.dest}: use --baseline {a.dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
