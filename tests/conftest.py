"""Shared fixtures: Park's example systems, loaded from examples/; the test PostgreSQL
server; Park's SISO campaign at α = 0.3 run once offline (the reference of the API, CLI,
demo, report, certificate and fault tests); one ``ccert demo`` run."""

from __future__ import annotations

import os

# One BLAS thread in this process and in every process a test starts (servers, workers, CLI
# commands), as the workers run (workers/runtime/worker.py) and as tests/fault/cluster.py
# starts its processes: the problems are small, and on a shared 2-core machine a second BLAS
# thread costs about a third more CPU for no speed.  Set before numpy is first imported;
# an explicit setting in the environment is kept.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from ccert.schemas.documents import load_system  # noqa: E402
from ccert.workers.lti import StateSpace  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
PARK_ALPHA = 0.3


def example(name: str) -> StateSpace:
    return load_system(EXAMPLES / name)


@pytest.fixture(scope="session")
def examples_dir() -> Path:
    return EXAMPLES


@pytest.fixture(scope="session")
def pg_server() -> Iterator[Any]:
    """Throw-away databases on the PostgreSQL server of CCERT_TEST_DATABASE_URL (default:
    trust auth on 127.0.0.1:5432); all dropped at the end of the session.  The PostgreSQL
    variants are skipped only if the server is unreachable."""
    from tests.helpers import PG_ADMIN_URL, PgServer

    try:
        server = PgServer(PG_ADMIN_URL)
        server._admin().close()
    except Exception as exc:
        pytest.skip(f"PostgreSQL not reachable at {PG_ADMIN_URL}: {exc}")
    yield server
    server.drop_all()


@pytest.fixture(scope="session")
def park_campaign() -> tuple[Any, StateSpace]:
    """Park's SISO campaign at α = 0.3 (strategy ccert, the file's) and its true plant."""
    from ccert.schemas.documents import load_campaign

    c = load_campaign(EXAMPLES / "park_siso_campaign.json")
    assert c.strategy == "ccert"
    return c.model_copy(update={"alpha": PARK_ALPHA}), example("park_siso_plant_true.json")


@pytest.fixture(scope="session")
def park_run(park_campaign: tuple[Any, StateSpace]) -> Any:
    """``run_campaign`` of Park's SISO campaign at α = 0.3 with the simulated truth, once
    per session (read-only: nothing may change it)."""
    from ccert.service.offline import run_campaign

    campaign, truth = park_campaign
    return run_campaign(campaign, truth)


@pytest.fixture(scope="session")
def park_offline(park_run: Any) -> dict[str, Any]:
    """The summary of ``park_run``: what every run of Park's campaign must reproduce."""
    return park_run.summary()  # type: ignore[no-any-return]


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``ccert demo --json --out report`` with its defaults (Park's SISO campaign, 2 local
    Zenoh workers), run once as a subprocess from a clean temporary directory ``cwd``;
    checked by tests/cli/test_demo.py and tests/service/test_campaign_workers.py."""
    import subprocess
    import sys

    cwd = tmp_path_factory.mktemp("demo")
    proc = subprocess.run(
        [sys.executable, "-m", "ccert", "demo", "--json", "--out", str(cwd / "report")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )
    return {"proc": proc, "cwd": cwd, "out": cwd / "report"}


# HYPOTHESIS_PROFILE=thorough runs many more examples (not in the default suite).
settings.register_profile(
    "default", max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "thorough", max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
