"""A hung worker (SIGSTOP) in its own namespace, holding a job.

A stopped process keeps its TCP connection (and so its liveliness token, until the 10 s
Zenoh link lease) but sends no heartbeats: its 2 s job lease runs out and the worker in the
other namespace takes the job and completes it.  Resumed (SIGCONT), the hung worker submits
its result under the old fencing token: refused as stale, nothing more stored.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable

import pytest

from ccert.schemas.messages import SleepJob

from .cluster import Cluster, wait_until
from .conftest import Reliability, sqlite_url
from .integrity import check_integrity

pytestmark = pytest.mark.fault

LEASE = 2.0
JOB_SECONDS = 3.0


def test_sigstopped_worker_job_moves_on_after_lease_expiry(
    make_cluster: Callable[[int], Cluster], reliability: Reliability, request: pytest.FixtureRequest
) -> None:
    cluster = make_cluster(2)
    db = cluster.db(sqlite_url(cluster.tmp))
    srv = cluster.serve(db.url, lease=LEASE)
    srv.spawn()
    cluster.worker(1, "ha")
    cluster.worker(2, "hb")
    srv.wait_ready()
    wait_until(lambda: {"ha", "hb"} <= db.alive(), 60, "ha and hb present")
    cluster.net.partition(2)  # so that the job is certainly ha's
    try:
        jid = db.queue.enqueue("sleep", SleepJob(seconds=JOB_SECONDS).model_dump(mode="json"))
        wait_until(
            lambda: f"job {jid} (sleep) attempt 1: start" in cluster.worker_log("ha"),
            30,
            "ha computing the job",
        )
    finally:
        cluster.net.heal(2)

    cluster.signal("ha", signal.SIGSTOP)
    t_fault = time.monotonic()
    try:
        wait_until(lambda: db.job(jid).lease_owner == "hb", 30, "hb re-claims the job")
        t_moved = time.monotonic() - t_fault
        wait_until(lambda: db.job(jid).status == "done", 30, "hb completes the job")
        t_done = time.monotonic() - t_fault
        # well inside the 10 s Zenoh lease: only the job lease ran out, the token stayed
        assert t_done < 9.0, t_done
        assert "ha" in db.alive()
        done = db.job(jid)
        trail = [(r.action, r.actor) for r in db.audit(jid)]
    finally:
        cluster.signal("ha", signal.SIGCONT)
    assert LEASE * 0.5 < t_moved < LEASE + 5.0, t_moved

    wait_until(
        lambda: f"job {jid}: result refused as stale" in cluster.worker_log("ha"),
        60,
        "ha's late result refused",
    )
    after = db.job(jid)
    assert (after.status, after.completed_token, after.result, after.finished_at) == (
        "done",
        2,
        {"kind": "sleep", "seconds": JOB_SECONDS},
        done.finished_at,
    )
    assert [(r.action, r.actor) for r in db.audit(jid)] == trail
    assert not any(a == "job.lease_revoked" for a, _ in trail), trail
    # resumed, ha is served again
    db.wait_served(["ha"])
    j2 = db.queue.enqueue("sleep", SleepJob(seconds=0).model_dump(mode="json"))
    wait_until(lambda: db.job(j2).status == "done", 60, "the next job done")
    got = check_integrity(db)
    assert got.done == 2
    assert srv.stop() == 0
    reliability.record(
        scenario="worker hang (SIGSTOP)",
        fault=f"worker SIGSTOPped {t_done:.1f} s while holding a {JOB_SECONDS:.0f} s job "
        f"(job lease {LEASE:.0f} s; Zenoh lease 10 s: its token stays)",
        outcome=f"lease expired, job moved to the other namespace's worker after "
        f"{t_moved:.1f} s; late result after SIGCONT refused as stale; "
        f"{got.summary()}",
        data_loss="none",
        recovery_s=t_done,
        detail="recovery = SIGSTOP → job completed by the other worker",
        test=request.node.nodeid,
    )
