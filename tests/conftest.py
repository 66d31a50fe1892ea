"""Shared fixtures: Park's example systems, loaded from examples/."""

from __future__ import annotations

from pathlib import Path

import pytest

from ccert.schemas.io import load_system
from ccert.workers.lti import StateSpace

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def example(name: str) -> StateSpace:
    return load_system(EXAMPLES / name)


@pytest.fixture(scope="session")
def examples_dir() -> Path:
    return EXAMPLES
