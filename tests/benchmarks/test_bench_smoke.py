"""Smoke test of benchmarks/bench_gaptable.py --quick: it runs and prints its summary.

Speed is never asserted here (timings belong to the benchmark's printed ratios).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_gaptable.py"

SUMMARY_PREFIXES = (
    "SUMMARY siso ",
    "SUMMARY f100 ",
    "SUMMARY target siso1000:",
    "SUMMARY target f100:",
    "SUMMARY scaling:",
    "SUMMARY machine:",
    "SUMMARY sanity:",
)


def test_bench_gaptable_quick_runs() -> None:
    proc = subprocess.run([sys.executable, str(BENCH), "--quick"], capture_output=True,
                          text=True, timeout=120, cwd=BENCH.parents[1])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    for prefix in SUMMARY_PREFIXES:
        assert any(ln.startswith(prefix) for ln in lines), f"missing {prefix!r}\n{proc.stdout}"
