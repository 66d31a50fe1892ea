"""Smoke test of benchmarks/bench_gaptable.py --quick: it runs and prints its summary.

Speed is never asserted here (timings belong to the benchmark's printed ratios).  The
default suite's three runs start in the background at collection (marker ``background``,
tests/conftest.py: the commands are there) and are checked at the end of the run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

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


@pytest.mark.background("bench_gaptable")  # ``python benchmarks/bench_gaptable.py --quick``
def test_bench_gaptable_quick_runs(background: Any) -> None:
    proc = background.need("bench_gaptable")
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.splitlines()
    for prefix in SUMMARY_PREFIXES:
        assert any(ln.startswith(prefix) for ln in lines), f"missing {prefix!r}\n{proc.stdout}"


BENCH_SERVICE = BENCH.parent / "bench_service.py"

SERVICE_TABLES = (
    "## small jobs (sleep 0 s)",
    "## API under load:",
    "## precompute of a ",
)
SERVICE_SUMMARY_PREFIXES = ("SUMMARY jobs:", "SUMMARY api:", "SUMMARY precompute:")


@pytest.mark.background("bench_service")  # bench_service.py --quick --skip ladder --workers 1,2
def test_bench_service_quick_runs(background: Any) -> None:
    """bench_service.py --quick: real workers, a real API server and a chunked precompute
    run end to end and print their tables (the times themselves are not checked).  The API
    ladder and the 4-worker setup are the slow test's below (``--skip precompute,api``)."""
    proc = background.need("bench_service")
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    for head in SERVICE_TABLES:
        assert head in out, f"missing table {head!r}\n{out}"
    lines = out.splitlines()
    for prefix in SERVICE_SUMMARY_PREFIXES:
        assert any(ln.startswith(prefix) for ln in lines), f"missing {prefix!r}\n{out}"
    # the distributed precompute reproduced the one-shot table
    assert "bit for bit: True" in out, out


@pytest.mark.slow  # starts a server and several workers
def test_bench_service_ladder_and_worker_counts_quick() -> None:
    """The load parts of bench_service.py (issue 8): the API ladder (status read and the
    idempotent re-upload) and job throughput with 1, 2 and 4 workers run and print their
    tables; the knee is reported, the times are not checked."""
    proc = subprocess.run(
        [sys.executable, str(BENCH_SERVICE), "--quick", "--skip", "precompute,api"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=BENCH.parents[1],
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    for head in (
        "## job throughput by worker count:",
        "## API ladder: GET /api/v1/campaigns/{id}",
        "## API ladder: POST /api/v1/campaigns/{id}/tests, idempotent re-upload",
    ):
        assert head in out, f"missing table {head!r}\n{out}"
    assert out.count("**knee**") == 2, out
    lines = out.splitlines()
    for prefix in (
        "SUMMARY workers: 1 worker",
        "SUMMARY ladder read: knee at",
        "SUMMARY ladder write: knee at",
    ):
        assert any(ln.startswith(prefix) for ln in lines), f"missing {prefix!r}\n{out}"
    workers = next(ln for ln in lines if ln.startswith("SUMMARY workers:"))
    assert "4 workers" in workers, workers


SOAK = BENCH.parent / "soak.py"


@pytest.mark.slow  # starts a server and several workers
def test_soak_short_run_passes_its_integrity_check() -> None:
    """soak.py for 18 s: campaigns through the API, small jobs, the last of 3 workers
    SIGKILLed every 6 s and restarted; it must end with the zero-loss check passed."""
    proc = subprocess.run(
        [sys.executable, str(SOAK), "--minutes", "0.3"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=BENCH.parents[1],
    )
    out = proc.stdout
    assert proc.returncode == 0, out[-4000:] + proc.stderr[-3000:]
    for head in ("## memory (RSS, MB)", "## activity"):
        assert head in out, f"missing table {head!r}\n{out}"
    assert "SOAK PASS" in out and "SOAK FAIL" not in out, out
    summary = next(ln for ln in out.splitlines() if ln.startswith("SUMMARY soak:"))
    assert "loss: none" in summary and " 0 kills" not in summary, summary
    assert "| unexpected worker exits | none |" in out, out


@pytest.mark.background("bench_bounds")  # ``python benchmarks/bench_bounds.py --quick``
def test_bench_bounds_quick_prints_both_columns(background: Any) -> None:
    proc = background.need("bench_bounds")
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = [ln for ln in proc.stdout.splitlines() if ln.startswith("SUMMARY noise ")]
    assert len(summary) == 2 and all("(Park)" in ln and "periodic" in ln for ln in summary)


@pytest.mark.slow  # a real ccert serve with 2 workers on PostgreSQL
def test_bench_large_campaign_quick_runs() -> None:
    """bench_large_campaign.py --quick: a 600-controller campaign through ccert serve."""
    bench = BENCH.parent / "bench_large_campaign.py"
    p = subprocess.run(
        [sys.executable, str(bench), "--quick"], capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("SUMMARY large: n=600 "))
    assert "peak RSS" in line and "proposal: rho=" in p.stdout


@pytest.mark.slow  # two spawned worker processes
def test_bench_f100_scale_quick_compares_the_kernels_and_the_tiles() -> None:
    """bench_f100_scale.py --quick: n = 81, the Gram kernel against the dense one, tiles."""
    bench = BENCH.parent / "bench_f100_scale.py"
    p = subprocess.run(
        [sys.executable, str(bench), "--quick"], capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    row = next(ln.split() for ln in p.stdout.splitlines() if ln.strip().startswith("81 "))
    assert row[-1] == "yes" and "FLAGS" not in row, row  # tiles equal; the flags agree
    assert float(row[5]) < 1e-12, row  # the Gram and dense kernels' largest difference
    assert any(ln.startswith("SUMMARY f100 n=81:") for ln in p.stdout.splitlines())


@pytest.mark.slow  # a uvicorn server and load processes
def test_bench_api_status_quick_prints_its_summary() -> None:
    bench = BENCH.parent / "bench_api_status.py"
    p = subprocess.run(
        [sys.executable, str(bench), "--quick"], capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert any(ln.startswith("SUMMARY api status:") for ln in p.stdout.splitlines()), p.stdout
