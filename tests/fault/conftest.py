"""Fixtures of the network-namespace fault tests (issue 8).

- ``netns``: checked once per session — root, ``ip``, ``ip netns add``, veth and bridge in a
  namespace, ``setns``; every fault test is skipped with the reason otherwise.
- ``make_cluster(n_workers)``: a fresh :class:`~tests.fault.netns.Net` (coordinator
  namespace + n worker namespaces) wrapped in a :class:`~tests.fault.cluster.Cluster`;
  every process killed and every namespace deleted at teardown, even on failure.
- ``reliability``: the session's reliability table.  Each scenario records (scenario, fault
  injected, outcome, data loss, recovery time); a scenario that fails before recording is
  entered as FAILED.  Written at the end of the session to ``$CCERT_RELIABILITY_OUT`` or
  ``<pytest basetemp>/reliability.json``; ``tests/fault/report.py`` turns it into
  docs/reliability.md.
- ``reference``: Park's SISO campaign run once, fault-free, on the same topology (SQLite,
  2 workers in their own namespaces): the decisions every campaign scenario must reproduce.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Generator, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from .cluster import Cluster, wait_until
from .integrity import check_integrity
from .lab import Lab
from .netns import Net, probe

DEPLOYMENT = "fault"
RELIABILITY_ENV = "CCERT_RELIABILITY_OUT"


# --------------------------------------------------------------------------- availability


@pytest.fixture(scope="session")
def netns() -> str:
    why = probe()
    if why is not None:
        pytest.skip(why)
    return "ok"


def _netem_available() -> bool:
    name = f"ccf-{os.getpid()}-netem"
    if subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode != 0:
        return False
    try:
        p = subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                name,
                "tc",
                "qdisc",
                "add",
                "dev",
                "lo",
                "root",
                "netem",
                "loss",
                "100%",
            ],
            capture_output=True,
        )
        return p.returncode == 0
    except FileNotFoundError:
        return False
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


# --------------------------------------------------------------------------- reliability


class Reliability:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.results: list[dict[str, Any]] = []
        self.conditions: dict[str, Any] = {}
        self.findings: list[dict[str, str]] = []
        self.notes: list[str] = []
        self.started = time.monotonic()

    def record(
        self,
        *,
        scenario: str,
        fault: str,
        outcome: str,
        data_loss: str,
        recovery_s: float | None,
        detail: str = "",
        test: str = "",
    ) -> None:
        self.results.append(
            {
                "scenario": scenario,
                "fault": fault,
                "outcome": outcome,
                "data_loss": data_loss,
                "recovery_s": None if recovery_s is None else round(recovery_s, 2),
                "detail": detail,
                "test": test,
                "status": "passed",
            }
        )
        self.write()

    def note(self, text: str) -> None:
        """An observation worth knowing that is not a failed check (a design limit)."""
        if text not in self.notes:
            self.notes.append(text)
        self.write()

    def write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "conditions": self.conditions,
            "results": self.results,
            "findings": self.findings,
            "notes": self.notes,
        }
        self.path.write_text(json.dumps(doc, indent=2) + "\n")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "sqlite": sqlite3.sqlite_version}
    for dist in ("eclipse-zenoh", "SQLAlchemy", "psycopg", "fastapi", "uvicorn"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


@pytest.fixture(scope="session")
def reliability(netns: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Reliability]:
    out = os.environ.get(RELIABILITY_ENV)
    path = Path(out) if out else tmp_path_factory.getbasetemp() / "reliability.json"
    rel = Reliability(path)
    rel.conditions = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "host": socket.gethostname(),
        "kernel": f"{platform.system()} {platform.release()}",
        "cpus": os.cpu_count(),
        "load_at_start": [round(x, 2) for x in os.getloadavg()],
        "versions": _versions(),
        "netem": _netem_available(),
        "partition": "ip link set <coordinator-side veth> down / up (a bridge port in the "
        "coordinator namespace); packets dropped both ways, sockets kept",
        "command": " ".join([Path(sys.executable).name, "-m", "pytest", *sys.argv[1:]]),
    }
    yield rel
    rel.conditions["load_at_end"] = [round(x, 2) for x in os.getloadavg()]
    rel.conditions["suite_seconds"] = round(time.monotonic() - rel.started, 1)
    rel.write()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    rep = yield
    setattr(item, f"rep_{rep.when}", rep)  # read by _record_failures
    return rep


@pytest.fixture(autouse=True)
def _record_failures(request: pytest.FixtureRequest) -> Iterator[None]:
    """A fault scenario that fails before recording its row is entered as FAILED; an
    expected failure (a known bug, strict xfail) as a finding with its reason."""
    if "netns" not in request.fixturenames:
        yield
        return
    rel: Reliability = request.getfixturevalue("reliability")
    before = len(rel.results)
    yield
    rep = getattr(request.node, "rep_call", None)
    xfail = request.node.get_closest_marker("xfail")
    if rep is not None and xfail is not None:
        rel.findings.append(
            {
                "test": request.node.nodeid,
                "reason": str(xfail.kwargs.get("reason", "")),
                "outcome": "xfailed: the bug is present"
                if rep.skipped
                else "XPASS: the test passes now (fixed? remove the xfail)",
            }
        )
        rel.write()
        return
    if rep is not None and rep.failed and len(rel.results) == before:
        crash = getattr(rep.longrepr, "reprcrash", None)
        text = crash.message if crash is not None else str(rep.longrepr)
        first = (text.strip().splitlines() or [""])[0]
        rel.results.append(
            {
                "scenario": request.node.name,
                "fault": "",
                "outcome": "FAILED",
                "data_loss": "see the test failure",
                "recovery_s": None,
                "detail": first[:300],
                "test": request.node.nodeid,
                "status": "failed",
            }
        )
        rel.write()


# --------------------------------------------------------------------------- clusters


@pytest.fixture
def make_cluster(netns: str, tmp_path: Path) -> Iterator[Callable[[int], Cluster]]:
    made: list[Cluster] = []

    def make(n_workers: int) -> Cluster:
        net = Net(n_workers, tmp_path)
        c = Cluster(net, tmp_path, DEPLOYMENT)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def sqlite_url(tmp: Path) -> str:
    return f"sqlite:///{(tmp / 'ccert.db').resolve()}"


@pytest.fixture(scope="session")
def reference(
    netns: str, reliability: Reliability, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """Park's SISO campaign run fault-free on the namespaces (cached for the session)."""
    tmp = tmp_path_factory.mktemp("reference")
    cluster = Cluster(Net(2, tmp), tmp, DEPLOYMENT)
    try:
        db = cluster.db(sqlite_url(tmp))
        srv = cluster.serve(db.url, lease=10.0)
        srv.spawn()
        cluster.worker(1, "ref-1")
        cluster.worker(2, "ref-2")
        srv.wait_ready()
        wait_until(lambda: {"ref-1", "ref-2"} <= db.alive(), 60, "reference workers")
        t0 = time.monotonic()
        lab = Lab(srv)
        lab.ready()
        lab.run_to_end()
        out = lab.outcome()
        took = time.monotonic() - t0
        wait_until(
            lambda: not db.counts([j.id for j in db.jobs()]).keys() - {"done", "failed"},
            60,
            "reference jobs drained",
        )
        got = check_integrity(db, campaign_id=lab.cid, acknowledged=lab.acknowledged())
        assert out["status"] == "done", out
        assert srv.stop() == 0
        cluster.stop_workers()
    finally:
        cluster.close()
    rel = reliability
    rel.record(
        scenario="reference",
        fault="none (fault-free run, the baseline)",
        outcome=f"campaign done: {len(out['tested'])} tests, "
        f"{out['counts']['certified']} certified, "
        f"{out['counts']['rejected']} rejected; {got.summary()}",
        data_loss="none",
        recovery_s=None,
        detail=f"campaign ran in {took:.1f} s",
        test="reference fixture",
    )
    return out
