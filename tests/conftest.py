"""Shared fixtures: Park's example systems, loaded from examples/."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from ccert.schemas.documents import load_system
from ccert.workers.lti import StateSpace

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def example(name: str) -> StateSpace:
    return load_system(EXAMPLES / name)


@pytest.fixture(scope="session")
def examples_dir() -> Path:
    return EXAMPLES


# HYPOTHESIS_PROFILE=thorough runs many more examples (not in the default suite).
settings.register_profile(
    "default", max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "thorough", max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
