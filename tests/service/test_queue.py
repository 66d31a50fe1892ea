"""The durable job queue, on a temporary SQLite file and on a real PostgreSQL.

Fixtures (the backends, fresh databases) come from tests/service/conftest.py.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, sessionmaker

from ccert.service.db import AuditLog, GapTableChunk, Job, Worker
from ccert.service.db.models import floor_float32
from ccert.service.queue import (
    ClaimedJob,
    DedupConflictError,
    DuplicateCompletionError,
    JobNotFoundError,
    JobQueue,
    StaleLeaseError,
)
from tests.service.test_db import make_campaign

# the backends and fresh databases (fixtures backend, engine, sessions): tests/service/conftest.py

REPO = Path(__file__).resolve().parents[2]


class FakeClock:
    def __init__(self) -> None:
        self.t = datetime(2025, 1, 1, tzinfo=UTC)
        self._lock = threading.Lock()

    def __call__(self) -> datetime:
        with self._lock:
            return self.t

    def advance(self, seconds: float) -> None:
        with self._lock:
            self.t += timedelta(seconds=seconds)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def queue(sessions: sessionmaker[Session], clock: FakeClock) -> JobQueue:
    return JobQueue(sessions, clock=clock, backoff_base=2.0, backoff_max=60.0)


@pytest.fixture
def campaign(sessions: sessionmaker[Session]) -> int:
    return make_campaign(sessions)[0]


def chunk_writer(campaign_id: int, row: int, value: float = 0.5):  # type: ignore[no-untyped-def]
    """A result writer storing one gap-table chunk (unique per block and per job)."""

    def write(s: Session, job: Job) -> dict[str, float]:
        s.add(
            GapTableChunk.pack(
                campaign_id=campaign_id,
                row_start=row,
                col_start=0,
                values=np.array([[value]]),
                exact=np.array([[True]]),
                job_id=job.id,
            )
        )
        return {"value": value}

    return write


def n_chunks(sf: sessionmaker[Session]) -> int:
    with sf() as s:
        return int(s.scalar(select(func.count()).select_from(GapTableChunk)) or 0)


def status(q: JobQueue, job_id: int) -> str:
    return q.get(job_id).status


# --------------------------------------------------------------------------- basics


def test_enqueue_claim_complete_happy_path(queue: JobQueue, sessions, campaign: int) -> None:  # type: ignore[no-untyped-def]
    jid = queue.enqueue("gap_chunk", {"rows": [0, 1]}, campaign_id=campaign)
    assert status(queue, jid) == "queued"
    job = queue.claim("w1", kinds=["gap_chunk"], lease_seconds=30)
    assert isinstance(job, ClaimedJob)
    assert (job.id, job.kind, job.payload, job.fencing_token, job.attempt) == (
        jid,
        "gap_chunk",
        {"rows": [0, 1]},
        1,
        1,
    )
    assert queue.claim("w2") is None  # nothing else to claim
    queue.complete(jid, job.fencing_token, chunk_writer(campaign, 0))
    row = queue.get(jid)
    assert (row.status, row.result, row.completed_token, row.lease_owner) == (
        "done",
        {"value": 0.5},
        1,
        "w1",
    )
    assert n_chunks(sessions) == 1
    with sessions() as s:
        assert s.scalars(select(GapTableChunk)).one().job_id == jid
    with pytest.raises(JobNotFoundError):
        queue.complete(9999, 1)


def test_dedup_key_makes_enqueue_idempotent(queue: JobQueue) -> None:
    a = queue.enqueue("margin", {"c": 1}, dedup_key="margin:1")
    assert queue.enqueue("margin", {"c": 1}, dedup_key="margin:1") == a
    assert queue.enqueue("margin", {"c": 1}) != a  # no key: a new job
    with pytest.raises(DedupConflictError):
        queue.enqueue("margin", {"c": 2}, dedup_key="margin:1")
    assert queue.counts() == {"queued": 2}


def test_priorities_higher_first_then_fifo_and_kind_filter(queue: JobQueue) -> None:
    a = queue.enqueue("gap_chunk", {"n": "a"})
    b = queue.enqueue("gap_chunk", {"n": "b"})
    c = queue.enqueue("estimate", {"n": "c"}, priority=10)
    d = queue.enqueue("margin", {"n": "d"}, priority=5)
    e = queue.enqueue("gap_chunk", {"n": "e"}, priority=5)
    got = queue.claim("w", kinds=["gap_chunk"])
    assert got is not None and got.id == e  # only gap_chunk jobs: priority 5 first
    order = []
    while (j := queue.claim("w")) is not None:
        order.append(j.id)
    assert order == [c, d, a, b]


# --------------------------------------------------------------------------- fencing


def test_stale_token_after_lease_expiry_and_reclaim_is_refused(
    queue: JobQueue, clock: FakeClock, sessions, campaign: int
) -> None:  # type: ignore[no-untyped-def]
    jid = queue.enqueue("gap_chunk", {})
    old = queue.claim("w1", lease_seconds=10)
    assert old is not None
    clock.advance(5)
    queue.heartbeat(jid, old.fencing_token, lease_seconds=10)  # now expires at t+15
    clock.advance(9)
    assert queue.claim("w2") is None  # the extended lease still holds
    clock.advance(2)
    new = queue.claim("w2", lease_seconds=10)
    assert new is not None and new.id == jid and new.fencing_token == old.fencing_token + 1
    with pytest.raises(StaleLeaseError, match="not leased under token 1"):
        queue.complete(jid, old.fencing_token, chunk_writer(campaign, 0, value=0.1))
    with pytest.raises(StaleLeaseError):
        queue.heartbeat(jid, old.fencing_token)
    with pytest.raises(StaleLeaseError):
        queue.fail(jid, old.fencing_token, "late error")
    assert n_chunks(sessions) == 0  # the late result was not stored
    queue.complete(jid, new.fencing_token, chunk_writer(campaign, 0, value=0.2))
    with pytest.raises(StaleLeaseError):  # still refused after completion
        queue.complete(jid, old.fencing_token, chunk_writer(campaign, 0, value=0.1))
    with sessions() as s:
        v, _ = s.scalars(select(GapTableChunk)).one().unpack()
    assert v[0, 0] == floor_float32(np.array([0.2]))[0]  # the new result, stored as float32
    row = queue.get(jid)
    # the expired lease was lost, not an attempt of the job's own
    assert (row.status, row.attempts, row.lease_losses, row.lease_owner) == ("done", 1, 1, "w2")


def test_expire_leases_returns_jobs_to_the_queue_and_fences_the_old_holder(
    queue: JobQueue, clock: FakeClock, sessions, campaign: int
) -> None:  # type: ignore[no-untyped-def]
    a = queue.enqueue("gap_chunk", {}, max_attempts=1)  # a lost lease is not an attempt
    b = queue.enqueue("gap_chunk", {}, max_lease_losses=1)
    ja, jb = queue.claim("w1", lease_seconds=10), queue.claim("w1", lease_seconds=10)
    assert ja is not None and jb is not None
    assert queue.expire_leases() == []
    clock.advance(11)
    assert sorted(queue.expire_leases()) == [a, b]
    assert status(queue, a) == "queued"
    rb = queue.get(b)  # out of lease losses: failed, with the reason visible
    assert rb.status == "failed" and "expired" in (rb.last_error or "")
    assert "(lease 1 of 1 lost)" in (rb.last_error or "")
    ra = queue.get(a)
    assert (ra.attempts, ra.lease_losses, ra.max_attempts) == (0, 1, 1)
    with pytest.raises(StaleLeaseError):  # same token, but the lease is gone
        queue.complete(a, ja.fencing_token, chunk_writer(campaign, 0))
    assert n_chunks(sessions) == 0
    again = queue.claim("w2")
    assert again is not None and again.id == a and again.fencing_token == 2
    assert queue.claim("w2") is None


def test_duplicate_completion_is_refused_and_stores_nothing_more(
    queue: JobQueue, sessions, campaign: int
) -> None:  # type: ignore[no-untyped-def]
    jid = queue.enqueue("gap_chunk", {})
    job = queue.claim("w1")
    assert job is not None
    queue.complete(jid, job.fencing_token, chunk_writer(campaign, 0))
    with pytest.raises(DuplicateCompletionError, match="already completed"):
        queue.complete(jid, job.fencing_token, chunk_writer(campaign, 0))
    assert n_chunks(sessions) == 1


def test_failing_result_writer_commits_nothing(queue: JobQueue, sessions, campaign: int) -> None:  # type: ignore[no-untyped-def]
    jid = queue.enqueue("gap_chunk", {})
    job = queue.claim("w1")
    assert job is not None

    def broken(s: Session, j: Job) -> None:
        chunk_writer(campaign, 0)(s, j)
        s.flush()
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        queue.complete(jid, job.fencing_token, broken)
    assert status(queue, jid) == "running" and n_chunks(sessions) == 0
    queue.complete(jid, job.fencing_token, chunk_writer(campaign, 0))
    assert status(queue, jid) == "done" and n_chunks(sessions) == 1


def test_release_returns_the_job_without_counting_the_attempt(queue: JobQueue) -> None:
    jid = queue.enqueue("margin", {}, max_attempts=1)
    job = queue.claim("w1")
    assert job is not None
    queue.release(jid, job.fencing_token)
    row = queue.get(jid)
    assert (row.status, row.attempts, row.lease_owner) == ("queued", 0, None)
    again = queue.claim("w2")
    assert again is not None and again.fencing_token == 2


# --------------------------------------------------------------------------- retries


def test_retries_with_exponential_backoff_then_failed_with_the_error(
    queue: JobQueue, clock: FakeClock
) -> None:
    jid = queue.enqueue("scaling", {}, max_attempts=3)
    j = queue.claim("w1")
    assert j is not None
    assert queue.fail(jid, j.fencing_token, "solver diverged (1)") == "queued"
    assert queue.claim("w1") is None  # backing off 2 s
    clock.advance(1.9)
    assert queue.claim("w1") is None
    clock.advance(0.1)
    j = queue.claim("w1")
    assert j is not None and j.attempt == 2
    assert queue.fail(jid, j.fencing_token, "solver diverged (2)") == "queued"
    clock.advance(3.9)  # the second backoff is 4 s
    assert queue.claim("w1") is None
    clock.advance(0.1)
    j = queue.claim("w1")
    assert j is not None and j.attempt == 3
    assert queue.fail(jid, j.fencing_token, "solver diverged (3)") == "failed"
    failed_at = clock()
    clock.advance(3600)
    assert queue.claim("w1") is None
    row = queue.get(jid)
    assert (row.status, row.attempts, row.last_error) == ("failed", 3, "solver diverged (3)")
    assert row.finished_at == failed_at
    assert queue.counts() == {"failed": 1}


# --------------------------------------------------------------------------- workers


def test_revoke_worker_requeues_its_leases_and_fences_it(
    queue: JobQueue, sessions, campaign: int
) -> None:  # type: ignore[no-untyped-def]
    with sessions() as s, s.begin():
        s.add(Worker(id="w1", host="lab-1"))
    a, b, c = (queue.enqueue("margin", {"i": i}) for i in range(3))
    ja, jb, jc = queue.claim("w1"), queue.claim("w1"), queue.claim("w2")
    assert ja and jb and jc
    assert sorted(queue.revoke_worker("w1", reason="liveliness lost")) == [a, b]
    assert status(queue, a) == status(queue, b) == "queued"
    assert status(queue, c) == "running"
    assert "liveliness lost" in (queue.get(a).last_error or "")
    with pytest.raises(StaleLeaseError):
        queue.complete(a, ja.fencing_token, chunk_writer(campaign, 0))
    queue.complete(c, jc.fencing_token, chunk_writer(campaign, 2))
    with sessions() as s:
        w = s.get(Worker, "w1")
        assert w is not None and w.status == "revoked"
    assert queue.revoke_worker("w1") == []
    assert n_chunks(sessions) == 1


# --------------------------------------------------------------------------- audit


def test_every_state_change_writes_an_audit_row(
    queue: JobQueue, clock: FakeClock, sessions, campaign: int
) -> None:  # type: ignore[no-untyped-def]
    jid = queue.enqueue("estimate", {}, max_attempts=5, actor="team:alice")
    j = queue.claim("w1", lease_seconds=5)
    assert j is not None
    queue.fail(jid, j.fencing_token, "boom")
    clock.advance(2)
    j = queue.claim("w1", lease_seconds=5)
    assert j is not None
    clock.advance(6)
    queue.expire_leases()
    j = queue.claim("w2")
    assert j is not None
    queue.release(jid, j.fencing_token)
    j = queue.claim("w2")
    assert j is not None
    queue.revoke_worker("w2")
    j = queue.claim("w3")
    assert j is not None
    with pytest.raises(StaleLeaseError):  # a refused change leaves no audit row
        queue.complete(jid, j.fencing_token - 1)
    queue.complete(jid, j.fencing_token, chunk_writer(campaign, 0))
    with sessions() as s:
        rows = s.scalars(
            select(AuditLog)
            .where(AuditLog.entity == "job", AuditLog.entity_id == str(jid))
            .order_by(AuditLog.id)
        ).all()
    assert [r.action for r in rows] == [
        "job.enqueue",
        "job.claim",
        "job.fail",
        "job.claim",
        "job.lease_expired",
        "job.claim",
        "job.release",
        "job.claim",
        "job.lease_revoked",
        "job.claim",
        "job.complete",
    ]
    assert rows[0].actor == "team:alice" and rows[1].actor == "w1"
    for prev, row in itertools.pairwise(rows):  # a consistent chain of states
        assert row.before == {k: prev.after[k] for k in row.before}  # type: ignore[index,union-attr]
    assert rows[-1].after["status"] == "done"  # type: ignore[index]
    assert rows[2].after["error"] == "boom"  # type: ignore[index]


# --------------------------------------------------------------------------- concurrency


def _drain(
    q: JobQueue,
    campaign: int,
    rows: dict[int, int],
    worker: str,
    claims: list[tuple[int, int]],
    abandon_every: int,
    lease: float,
) -> None:
    """Claim and complete until the queue is empty; abandon some claims (a dead worker),
    then submit those results late (they must be refused or be the only one)."""
    abandoned: list[ClaimedJob] = []
    idle_since = time.monotonic()
    n = 0
    while time.monotonic() - idle_since < 3 * lease + 1.0:
        job = q.claim(worker, lease_seconds=lease)
        if job is None:
            c = q.counts()
            if c.get("queued", 0) + c.get("running", 0) == 0:
                break
            time.sleep(0.01)
            continue
        idle_since = time.monotonic()
        claims.append((job.id, job.fencing_token))
        n += 1
        if abandon_every and n % abandon_every == 0:
            abandoned.append(job)
            continue
        try:
            q.complete(job.id, job.fencing_token, chunk_writer(campaign, rows[job.id]))
        except (StaleLeaseError, DuplicateCompletionError):
            pass
    for job in abandoned:  # late submissions from the "dead" worker
        try:
            q.complete(job.id, job.fencing_token, chunk_writer(campaign, rows[job.id], 9.0))
        except (StaleLeaseError, DuplicateCompletionError):
            pass


@pytest.mark.parametrize("abandon_every", [0, 5])
def test_concurrent_claimers_effect_each_result_exactly_once(
    sessions, campaign: int, abandon_every: int
) -> None:  # type: ignore[no-untyped-def]
    q = JobQueue(sessions)  # the real clock: leases really expire
    n_jobs = 40
    rows = {q.enqueue("gap_chunk", {"row": i}, priority=i % 3): i for i in range(n_jobs)}
    claims: list[list[tuple[int, int]]] = [[] for _ in range(4)]
    threads = [
        threading.Thread(
            target=_drain, args=(q, campaign, rows, f"w{k}", claims[k], abandon_every, 0.3)
        )
        for k in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    all_claims = [c for cs in claims for c in cs]
    assert len(all_claims) == len(set(all_claims))  # no (job, token) handed out twice
    if not abandon_every:
        assert sorted(j for j, _ in all_claims) == sorted(rows)  # each job claimed once
    else:
        assert len(all_claims) > n_jobs  # abandoned jobs were delivered again
    assert q.counts() == {"done": n_jobs}
    with sessions() as s:
        chunks = s.scalars(select(GapTableChunk)).all()
    assert sorted(c.row_start for c in chunks) == list(range(n_jobs))  # exactly once each
    assert sorted(c.job_id for c in chunks) == sorted(rows)  # type: ignore[type-var]


_WORKER_SCRIPT = r"""
import json, sys, time
import numpy as np
from ccert.service.db import GapTableChunk, make_engine, make_session_factory
from ccert.service.queue import JobQueue, StaleLeaseError, DuplicateCompletionError

url, name, campaign = sys.argv[1], sys.argv[2], int(sys.argv[3])
engine = make_engine(url)
q = JobQueue(make_session_factory(engine))
def writer(row):
    def w(s, job):
        s.add(GapTableChunk.pack(campaign_id=campaign, row_start=row, col_start=0,
                                 values=np.array([[1.0]]), exact=np.array([[False]]),
                                 job_id=job.id))
    return w
print("ready", flush=True)
sys.stdin.readline()  # start together
idle = 0
while idle < 20:
    job = q.claim(name, lease_seconds=30)
    if job is None:
        idle += 1
        time.sleep(0.01)
        continue
    idle = 0
    print(json.dumps([job.id, job.fencing_token]), flush=True)
    q.complete(job.id, job.fencing_token, writer(job.payload["row"]))
    time.sleep(0.005)  # "compute" outside any transaction
engine.dispose()
"""


def test_claimers_in_separate_processes_never_share_a_job(
    engine: Engine, sessions, campaign: int
) -> None:  # type: ignore[no-untyped-def]
    q = JobQueue(sessions)
    n_jobs = 60
    ids = [q.enqueue("gap_chunk", {"row": i}) for i in range(n_jobs)]
    url = engine.url.render_as_string(hide_password=False)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _WORKER_SCRIPT, url, f"p{k}", str(campaign)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        for k in range(2)
    ]
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    for p in procs:
        assert p.stdin is not None
        p.stdin.write("go\n")
        p.stdin.flush()
    outs = [p.communicate(timeout=60) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
    got = [tuple(json.loads(line)) for out, _ in outs for line in out.splitlines() if line]
    assert sorted(j for j, _ in got) == sorted(ids)  # every job exactly once, no sharing
    assert all(len(out.splitlines()) > 0 for out, _ in outs)  # both processes took part
    assert q.counts() == {"done": n_jobs} and n_chunks(sessions) == n_jobs


def test_lost_leases_and_failures_have_separate_budgets(queue: JobQueue, clock: FakeClock) -> None:
    """A healthy job on a flapping link loses leases without using up its attempts; a job
    that keeps losing its lease (it kills its workers) still ends failed; a job's own
    failures use up its attempts."""
    flapping = queue.enqueue("margin", {}, max_attempts=2, max_lease_losses=4)
    for k in range(3):  # three leases lost: twice by expiry, once by revocation
        job = queue.claim(f"w{k}", lease_seconds=5)
        assert job is not None and job.id == flapping
        if k == 1:
            queue.revoke_worker(f"w{k}", "liveliness lost")
        else:
            clock.advance(6)
            assert queue.expire_leases() == [flapping]
    row = queue.get(flapping)
    assert (row.status, row.attempts, row.lease_losses) == ("queued", 0, 3)
    job = queue.claim("w9")
    assert job is not None
    queue.complete(flapping, job.fencing_token, lambda s, j: {"ok": True})
    row = queue.get(flapping)
    assert (row.status, row.attempts, row.lease_losses, row.fencing_token) == ("done", 1, 3, 4)

    killer = queue.enqueue("margin", {}, max_attempts=5, max_lease_losses=2)
    for _ in range(2):
        assert queue.claim("w1", lease_seconds=5) is not None
        clock.advance(6)
        queue.expire_leases()
    row = queue.get(killer)
    assert (row.status, row.attempts, row.lease_losses) == ("failed", 0, 2)
    assert "lease 2 of 2 lost" in (row.last_error or "")

    # an expired lease taken over by a claim counts as lost too, not as an attempt
    taken = queue.enqueue("margin", {}, max_attempts=1, max_lease_losses=3)
    assert queue.claim("w1", lease_seconds=5) is not None
    clock.advance(6)
    again = queue.claim("w2", lease_seconds=5)
    assert again is not None and again.id == taken
    row = queue.get(taken)
    assert (row.status, row.attempts, row.lease_losses, row.lease_owner) == (
        "running",
        1,
        1,
        "w2",
    )
    queue.complete(taken, again.fencing_token, lambda s, j: {"ok": True})

    broken = queue.enqueue("margin", {}, max_attempts=2, max_lease_losses=10)
    for k in range(2):
        job = queue.claim("w1")
        assert job is not None
        queue.fail(broken, job.fencing_token, f"solver diverged ({k + 1})")
        clock.advance(60)  # past the retry's backoff
    row = queue.get(broken)
    assert (row.status, row.attempts, row.lease_losses) == ("failed", 2, 0)
    with pytest.raises(ValueError, match="max_lease_losses must be at least 1"):
        queue.enqueue("margin", {}, max_lease_losses=0)
