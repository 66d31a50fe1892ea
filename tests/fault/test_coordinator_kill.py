"""The coordinator SIGKILLed during a burst of result submissions, then restarted on the same
database (SQLite file, same Zenoh endpoint), in the middle of Park's campaign.

Three workers in their own namespaces churn through short sleep jobs (a submission every few
tens of milliseconds) while the campaign has tests recorded; ``ccert serve`` is killed with
SIGKILL mid-burst.  The workers survive (they are remote: ``--workers 0``), keep retrying
their submissions and reconnect to the restarted coordinator.  No job is lost, none is
completed twice, the last upload (whose reply was "lost") is recognized as a duplicate, and
the campaign ends with the fault-free run's decisions.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy import func, select

from ccert.schemas.messages import SleepJob
from ccert.service.db import AuditLog, Job

from .cluster import Cluster, wait_until
from .conftest import Reliability, sqlite_url
from .integrity import check_integrity
from .lab import Lab

pytestmark = pytest.mark.fault

N_BURST = 60
KILL_AFTER = 15  # sleep jobs done before the kill


def test_coordinator_sigkill_during_result_burst_loses_nothing(
    make_cluster: Callable[[int], Cluster],
    reliability: Reliability,
    reference: dict[str, Any],
    request: pytest.FixtureRequest,
) -> None:
    cluster = make_cluster(3)
    db = cluster.db(sqlite_url(cluster.tmp))
    srv = cluster.serve(db.url, lease=6.0)
    srv.spawn()
    for k in (1, 2, 3):
        cluster.worker(k, f"k{k}")
    srv.wait_ready()
    wait_until(lambda: {"k1", "k2", "k3"} <= db.alive(), 60, "3 workers present")
    lab = Lab(srv)
    lab.ready()
    for _ in range(2):
        assert lab.step()
    last_body, last_reply = lab.posted[-1]

    rng = random.Random(5)
    burst = [
        db.queue.enqueue(
            "sleep", SleepJob(seconds=round(rng.uniform(0.02, 0.2), 3)).model_dump(mode="json")
        )
        for _ in range(N_BURST)
    ]
    wait_until(
        lambda: db.counts(burst).get("done", 0) >= KILL_AFTER,
        60,
        f"{KILL_AFTER} burst jobs done",
        period=0.01,
    )
    srv.kill()
    t_kill = time.monotonic()
    at_kill = db.counts(burst)
    inflight = {j.id: j.fencing_token for j in db.jobs(burst) if j.status == "running"}
    with db.sf() as s:
        last_audit = s.scalar(select(func.max(AuditLog.id))) or 0

    srv.start()  # the same database, data dir, HTTP port and Zenoh endpoint
    t_http = time.monotonic() - t_kill

    def completed_after_restart() -> bool:
        with db.sf() as s:
            return bool(
                s.scalar(
                    select(func.count())
                    .select_from(AuditLog)
                    .where(AuditLog.id > last_audit, AuditLog.action == "job.complete")
                )
            )

    wait_until(completed_after_restart, 60, "a job completed after the restart")
    t_zenoh = time.monotonic() - t_kill
    wait_until(
        lambda: db.counts(burst) == {"done": N_BURST}, 120, "every burst job done", period=0.1
    )
    t_drain = time.monotonic() - t_kill
    db.wait_served(["k1", "k2", "k3"])  # all three reconnected and are served

    # the last upload again (its reply "lost" with the coordinator): recognized
    r = lab.upload(last_body)
    assert r.status_code == 200 and r.json()["duplicate"] is True, r.text
    assert r.json()["test_record_id"] == last_reply["test_record_id"]
    lab.posted.pop()  # the same record, acknowledged twice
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
    kept = sum(db.job(jid).completed_token == tok for jid, tok in inflight.items())
    retried = sum(cluster.worker_log(f"k{k}").count("no acknowledgement") for k in (1, 2, 3))
    stale = sum(cluster.worker_log(f"k{k}").count("refused as stale") for k in (1, 2, 3))
    assert retried == 0  # every worker got its answer from the restarted coordinator
    assert srv.stop() == 0
    reliability.record(
        scenario="coordinator SIGKILL mid-burst",
        fault=f"`ccert serve` SIGKILLed after {at_kill.get('done', 0)} of {N_BURST} sleep "
        f"jobs (3 workers submitting every few 10 ms), "
        "mid-campaign; restarted on the same SQLite database",
        outcome=f"workers reconnected; of the {len(inflight)} jobs leased at the kill, "
        f"{kept} completed under the same lease by the restarted coordinator, the "
        f"others re-run; {stale} resubmission(s) refused as stale; last upload "
        f"deduplicated; "
        f"campaign finished with the reference decisions; {got.summary()}",
        data_loss="none",
        recovery_s=t_zenoh,
        detail=f"recovery = kill → first job completed by the restarted coordinator "
        f"(HTTP serving after {t_http:.1f} s; burst drained after {t_drain:.1f} s)",
        test=request.node.nodeid,
    )
