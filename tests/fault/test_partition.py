"""A worker partitioned from the coordinator in the middle of a job.

Two ways the coordinator takes the job back, each its own case:

- ``liveliness``: a 30 s job lease (the DB lease cannot explain a fast re-claim), worker A
  with a 2 s Zenoh link lease: the router drops A's session, the liveliness DELETE revokes
  the lease at once;
- ``lease-expiry``: a 2 s job lease and the default 10 s Zenoh lease: A's heartbeats stop
  arriving and its lease runs out (the reaper, or B's claim, takes it back).

Either way worker B takes the job and completes it; the link is healed only after that, so
A — which finished computing while cut off — submits its result late, under the old fencing
token: it is refused as stale, and nothing more is stored.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from ccert.schemas.messages import SleepJob

from .cluster import Cluster, wait_until
from .conftest import Reliability, sqlite_url
from .integrity import check_integrity

pytestmark = pytest.mark.fault

JOB_SECONDS = 3.0


@pytest.mark.parametrize("how", ["liveliness", "lease-expiry"])
def test_partitioned_worker_loses_the_job_and_its_late_result_is_refused(
    how: str,
    make_cluster: Callable[[int], Cluster],
    reliability: Reliability,
    request: pytest.FixtureRequest,
) -> None:
    cluster = make_cluster(2)
    db = cluster.db(sqlite_url(cluster.tmp))
    lease = 30.0 if how == "liveliness" else 2.0
    srv = cluster.serve(db.url, lease=lease)
    srv.spawn()
    a_extra = ("--lease-ms", "2000") if how == "liveliness" else ()
    cluster.worker(1, "wa", *a_extra)
    cluster.worker(2, "wb")
    srv.wait_ready()
    wait_until(lambda: {"wa", "wb"} <= db.alive(), 60, "wa and wb present")
    # B cut off for a moment, so that the job is certainly A's (a claim B sends meanwhile
    # arrives after the heal and finds no job).  A claim B sent just before the cut may
    # still be queued at the coordinator: on a loaded machine it was served after the
    # enqueue and took the job under token 1, its reply lost.  So the job is enqueued only
    # once the coordinator has served A's claims for a while after the cut (wait_served
    # waits for a claim served after now; last_seen is refreshed every 5 s).
    cluster.net.partition(2)
    try:
        db.wait_served(["wa"])
        jid = db.queue.enqueue("sleep", SleepJob(seconds=JOB_SECONDS).model_dump(mode="json"))
        wait_until(
            lambda: f"job {jid} (sleep) attempt 1: start" in cluster.worker_log("wa"),
            30,
            "wa computing the job",
        )
    finally:
        cluster.net.heal(2)
    held = db.job(jid)
    assert (held.lease_owner, held.fencing_token, held.lease_losses) == ("wa", 1, 0)

    cluster.net.partition(1)
    t_fault = time.monotonic()
    try:
        wait_until(lambda: db.job(jid).lease_owner == "wb", 40, "wb re-claims the job")
        t_reclaim = time.monotonic() - t_fault
        wait_until(lambda: db.job(jid).status == "done", 40, "wb completes the job")
        t_done = time.monotonic() - t_fault
        done = db.job(jid)
        trail_at_done = [(r.action, r.actor) for r in db.audit(jid)]
    finally:
        cluster.net.heal(1)
    t_heal = time.monotonic() - t_fault

    # A finished its computation while cut off; its submission under token 1 is refused
    wait_until(
        lambda: f"job {jid}: result refused as stale" in cluster.worker_log("wa"),
        60,
        "wa's late submission refused",
    )
    after = db.job(jid)
    assert (after.status, after.completed_token, after.result, after.finished_at) == (
        "done",
        done.completed_token,
        done.result,
        done.finished_at,
    )
    assert after.result == {"kind": "sleep", "seconds": JOB_SECONDS}
    # wa's lease was lost to the partition, not an attempt
    assert (after.attempts, after.lease_losses, after.fencing_token, after.completed_token) == (
        1,
        1,
        2,
        2,
    )
    assert [(r.action, r.actor) for r in db.audit(jid)] == trail_at_done  # nothing more
    rows = db.audit(jid)
    revoked = [r for r in rows if r.action == "job.lease_revoked"]
    expired = [r for r in rows if r.action == "job.lease_expired"]
    if how == "liveliness":
        # only the liveliness DELETE explains a re-claim well inside the 30 s lease
        assert len(revoked) == 1 and revoked[0].before is not None
        assert revoked[0].before["lease_owner"] == "wa"
        assert t_reclaim < lease / 2, t_reclaim
    else:
        assert not revoked, [r.after for r in revoked]
        assert len(expired) <= 1  # by the reaper, or B's claim took the expired lease
    # and A is a worker like any other again: it reconnects and is served
    db.wait_served(["wa"])
    j2 = db.queue.enqueue("sleep", SleepJob(seconds=0).model_dump(mode="json"))
    wait_until(lambda: db.job(j2).status == "done", 60, "a new job done after the heal")

    got = check_integrity(db)
    assert got.done == 2 and got.completions_by["wb"] >= 1
    assert srv.stop() == 0
    reliability.record(
        scenario=f"partition mid-job ({how})",
        fault=f"worker link down {t_heal:.1f} s while it holds a {JOB_SECONDS:.0f} s job "
        f"(job lease {lease:.0f} s"
        + (", worker Zenoh lease 2 s)" if how == "liveliness" else ", Zenoh lease 10 s)"),
        outcome=f"lease {'revoked by liveliness' if how == 'liveliness' else 'expired'}, "
        f"re-claimed after {t_reclaim:.1f} s; other worker completed it; late result "
        f"refused as stale; {got.summary()}",
        data_loss="none",
        recovery_s=t_done,
        detail="recovery = partition → job completed by the other worker",
        test=request.node.nodeid,
    )
