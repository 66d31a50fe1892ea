"""The reliability-table generator (no namespaces needed)."""

from __future__ import annotations

from tests.fault.report import render


def test_report_lists_every_row_finding_and_the_load_pointer() -> None:
    doc = {
        "conditions": {
            "date": "2026-01-01 00:00 UTC",
            "cpus": 2,
            "netem": False,
            "versions": {"python": "3.11"},
            "load_at_start": [1.0],
            "load_at_end": [2.0],
        },
        "results": [
            {
                "scenario": "a|b",
                "fault": "f",
                "outcome": "ok",
                "data_loss": "none",
                "recovery_s": 1.234,
                "detail": "measured so",
                "status": "passed",
                "test": "t1",
            },
            {
                "scenario": "c",
                "fault": "g",
                "outcome": "FAILED",
                "data_loss": "?",
                "recovery_s": None,
                "detail": "boom",
                "status": "failed",
                "test": "t2",
            },
        ],
        "findings": [{"test": "t3", "reason": "why", "outcome": "xfailed"}],
        "notes": ["a limit"],
    }
    md = render(doc)
    assert "| a\\|b | f | ok | none | 1.2 |" in md
    assert "| c | g | **FAILED**: boom | ? | — |" in md
    assert "- a|b: measured so" in md
    assert "`t3` — xfailed. why" in md and "`t2` FAILED in this run: boom" in md
    assert "## Load" in md and "benchmarks/" in md
    assert "not available on this kernel" in md
    assert "- a limit" in md and "PostgreSQL 15 (not run)" in md
