"""PostgreSQL restarted in the middle of a campaign (a private cluster of this test: initdb
in a temp dir, its own port and unix socket; the machine's shared server is never touched).

``ccert serve`` runs on it with two workers, Park's campaign has tests recorded and sleep
jobs are being computed when the database goes down (``pg_ctl stop -m fast``: every
connection is terminated).  While it is down, an upload is refused with a 5xx (no
traceback) and the workers' submissions fail; once it is back the coordinator serves again
on fresh connections (the engine's ``pool_pre_ping``), the upload is retried, and the
campaign ends with the fault-free run's decisions — no job and no test record lost.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from ccert.schemas.messages import SleepJob
from ccert.service.db import Job

from .cluster import Cluster, PgCluster, wait_until
from .conftest import Reliability
from .integrity import check_integrity
from .lab import Lab

pytestmark = pytest.mark.fault

DOWN_SECONDS = 3.0


@pytest.fixture
def pg(reliability: Reliability) -> Iterator[PgCluster]:
    root = Path(tempfile.mkdtemp(prefix="ccf-pg-"))  # not under pytest's 0700 tmp: the
    try:  # server runs as the postgres user
        cluster = PgCluster(root)
    except (FileNotFoundError, RuntimeError, LookupError) as exc:
        shutil.rmtree(root, ignore_errors=True)
        pytest.skip(f"no private PostgreSQL cluster possible here: {exc}")
    try:
        reliability.conditions["postgresql"] = cluster.version()
        cluster.start()
        yield cluster
    finally:
        cluster.close()


def test_postgres_restart_mid_campaign_the_coordinator_reconnects(
    make_cluster: Callable[[int], Cluster],
    pg: PgCluster,
    reliability: Reliability,
    reference: dict[str, Any],
    request: pytest.FixtureRequest,
) -> None:
    cluster = make_cluster(2)
    db = cluster.db(pg.createdb("ccert"))
    srv = cluster.serve(db.url, lease=4.0)
    srv.spawn()
    cluster.worker(1, "p1")
    cluster.worker(2, "p2")
    srv.wait_ready()
    wait_until(lambda: {"p1", "p2"} <= db.alive(), 60, "2 workers present")
    lab = Lab(srv)
    lab.ready()
    for _ in range(2):
        assert lab.step()
    body = lab.next_body()  # the next test, run on the rig; uploaded during the outage
    assert body is not None
    sleeps = [
        db.queue.enqueue("sleep", SleepJob(seconds=1.0).model_dump(mode="json")) for _ in range(6)
    ]
    wait_until(lambda: db.counts(sleeps).get("running", 0) >= 1, 30, "workers computing")

    pg.stop("fast")
    t_fault = time.monotonic()
    try:
        refused = lab.upload(body)
        # 503 + Retry-After: nothing was changed, retrying is right
        assert refused.status_code == 503, refused.text
        assert refused.headers.get("retry-after") and "Traceback" not in refused.text
        time.sleep(max(0.0, DOWN_SECONDS - (time.monotonic() - t_fault)))
    finally:
        pg.start()
    t_up = time.monotonic()

    def serving() -> bool:
        return lab.srv.get(f"/campaigns/{lab.cid}").status_code == 200

    wait_until(serving, 60, "the coordinator serving from the database again", period=0.1)
    t_serving = time.monotonic()
    r = lab.upload(body)  # the retried upload
    assert r.status_code == 201, r.text
    wait_until(
        lambda: db.counts(sleeps) == {"done": len(sleeps)},
        90,
        "the sleep jobs done after the restart",
        period=0.1,
    )
    t_jobs = time.monotonic()
    db.wait_served(["p1", "p2"])
    lab.ready()
    lab.run_to_end()
    out = lab.outcome()

    def drained() -> bool:
        with db.sf() as s:
            return not s.scalar(
                select(func.count()).select_from(Job).where(Job.status.in_(("queued", "running")))
            )

    wait_until(drained, 60, "no job queued or running")
    got = check_integrity(db, acknowledged=lab.acknowledged())
    assert out["status"] == "done"
    assert out["tested"] == reference["tested"]
    assert out["decisions"] == reference["decisions"]
    assert out["counts"] == reference["counts"]
    # the coordinator's "internal" error ack, logged by the worker that then sends again
    resent = sum(cluster.worker_log(w).count("storing the result failed") for w in ("p1", "p2"))
    assert srv.stop() == 0
    reliability.record(
        scenario="PostgreSQL restart mid-campaign",
        fault=f"private PostgreSQL stopped (-m fast) for {t_up - t_fault:.1f} s mid-campaign "
        f"with {len(sleeps)} 1 s jobs in progress; an upload during the outage",
        outcome=f"upload refused with {refused.status_code} during the outage, accepted on "
        f"retry; coordinator reconnected (pool_pre_ping); {resent} submission(s) during "
        f"the outage got an 'internal' error ack and were sent again by their worker (the "
        f"result kept, nothing recomputed); campaign finished with the reference decisions; "
        f"{got.summary()}",
        data_loss="none",
        recovery_s=t_serving - t_fault,
        detail=f"recovery = stop → API serving again ({t_serving - t_up:.1f} s after the "
        f"start); jobs done {t_jobs - t_fault:.1f} s after the stop",
        test=request.node.nodeid,
    )


def test_a_result_submitted_while_postgres_is_down_is_stored_once_it_is_back(
    make_cluster: Callable[[int], Cluster], pg: PgCluster
) -> None:
    cluster = make_cluster(1)
    db = cluster.db(pg.createdb("ccert"))
    lease = 20.0
    srv = cluster.serve(db.url, lease=lease)
    srv.spawn()
    cluster.worker(1, "q1")
    srv.wait_ready()
    wait_until(lambda: "q1" in db.alive(), 60, "q1 present")
    jid = db.queue.enqueue("sleep", SleepJob(seconds=1.5).model_dump(mode="json"))
    wait_until(
        lambda: f"job {jid} (sleep) attempt 1: start" in cluster.worker_log("q1"),
        30,
        "q1 computing",
    )
    pg.stop("fast")
    try:
        # the job ends during the outage: its submission reaches the coordinator, which
        # cannot store it
        wait_until(
            lambda: f"job {jid}: coordinator error" in cluster.worker_log("q1"),
            30,
            "q1's submission answered with an error",
        )
    finally:
        pg.start()
    t_up = time.monotonic()
    # the database is back well inside the lease: the result q1 holds can be stored now
    try:
        wait_until(
            lambda: db.job(jid).status == "done",
            lease / 2,
            "the job completed from its first computation",
        )
    finally:
        assert srv.stop() == 0
    assert time.monotonic() - t_up < lease / 2
    job = db.job(jid)
    assert (job.attempts, job.completed_token) == (1, 1)
