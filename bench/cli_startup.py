"""Benchmark: wall time of short ``capstan`` commands, each run as a fresh subprocess.

What a script or a shell user waits for: ``capstan --help``, a command refused on a missing
file (``capstan plan missing.json``), and ``capstan evaluate`` of one path (warm: after the
first run has compiled and cached the kernels). Prints each command line and the median,
minimum and maximum over ``--repeats`` runs (targets: 0.3 s, 0.5 s and 1 s).

    .venv/bin/python bench/cli_startup.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CAPSTAN = [sys.executable, "-m", "services.cli.main"]


def _time_once(argv: list[str], expect_rc: int) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True)
    elapsed_s = time.perf_counter() - t0
    if proc.returncode != expect_rc:
        raise SystemExit(
            f"{shlex.join(argv)} exited {proc.returncode}, expected {expect_rc}: {proc.stderr}"
        )
    return elapsed_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        missing = os.path.join(tmp, "missing.json")
        path_file = str(REPO / "examples" / "paths" / "fig4c_curve_near_tip.json")
        cases = [
            ("help", [*CAPSTAN, "--help"], 0, 0.3),
            ("bad input", [*CAPSTAN, "plan", missing], 2, 0.5),
            ("evaluate (warm)", [*CAPSTAN, "evaluate", path_file], 0, 1.0),
        ]
        print(f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, load {os.getloadavg()}")
        for label, argv, rc, target_s in cases:
            _time_once(argv, rc)  # warm-up: page cache, compiled-kernel cache
            times = [_time_once(argv, rc) for _ in range(args.repeats)]
            print(
                f"{label:16s} median {statistics.median(times):.3f} s  min {min(times):.3f}  "
                f"max {max(times):.3f}  (target {target_s:g} s, n={args.repeats})  "
                f"$ {shlex.join(argv)}"
            )


if __name__ == "__main__":
    main()
