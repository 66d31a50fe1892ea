"""Zenoh transport and worker processes (issue 6, item 3 and the worker side).

Real Zenoh sessions on loopback with explicit endpoints (a free port per test, multicast
off), a real in-process router running the Dispatcher, the real durable JobQueue on a
migrated SQLite file, and real worker processes (``python -m ccert.workers.runtime.worker``, started
with subprocess: a fresh interpreter, never a fork of this one).  Readiness is polled.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from sqlalchemy import select

from ccert.schemas.documents import load_controller_set
from ccert.schemas.lti import from_state_space
from ccert.schemas.messages import (
    PROTOCOL_VERSION,
    ClaimReply,
    ClaimRequest,
    GapChunkJob,
    HeartbeatReply,
    HeartbeatRequest,
    JobAssignment,
    Keys,
    MarginJob,
    NugapJob,
    ResultAck,
    ResultSubmission,
    SleepJob,
    WorkerInfo,
    decode,
    encode,
)
from ccert.service.db import AuditLog
from ccert.service.db.models import Worker as WorkerRow
from ccert.service.zenoh_access import ensure_local_credentials
from ccert.service.zenoh_transport import client_config, router_config
from ccert.workers.runtime.jobs import run_job
from ccert.workers.runtime.worker import Worker
from ccert.workers.runtime.worker import main as worker_main
from tests.conftest import EXAMPLES, example
from tests.helpers import (
    DEPLOYMENT,
    KEYS,
    REPO,
    free_port,
    wait_until,
)
from tests.helpers import ZenohCoordinator as Coordinator


def sys_json(G: Any) -> dict[str, Any]:
    return from_state_space(G).model_dump(mode="json")


@pytest.fixture
def coord(tmp_path: Path) -> Iterator[Coordinator]:
    c = Coordinator(tmp_path, lease_seconds=60.0)
    try:
        yield c
    finally:
        c.close()


class Client:
    """A worker impersonated in the test process (a Zenoh client session with the shared
    ``worker`` transport credential; each worker id with its own worker token)."""

    def __init__(self, coord: Coordinator) -> None:
        self.coord = coord
        self.session = zenoh.open(coord.client_config())

    def raw(self, key: str, payload: bytes) -> bytes:
        replies = list(
            self.session.get(
                key, payload=payload, timeout=5.0, consolidation=zenoh.ConsolidationMode.NONE
            )
        )
        assert len(replies) == 1, f"expected one reply, got {len(replies)}"
        assert replies[0].ok is not None, replies[0].err
        return replies[0].ok.payload.to_bytes()

    def claim(self, wid: str, **kw: Any) -> ClaimReply:
        req = ClaimRequest(worker_id=wid, credential=self.coord.worker_token(wid), **kw)
        return decode(self.raw(KEYS.claim, encode(req)), ClaimReply)

    def sub(self, wid: str, job: JobAssignment | tuple[int, int], **kw: Any) -> ResultSubmission:
        """``wid``'s submission for ``job`` (an assignment, or (job id, token) with a secret
        nobody was given)."""
        jid, token, secret = (
            (job.job_id, job.lease_token, job.lease_secret)
            if isinstance(job, JobAssignment)
            else (*job, "0" * 32)
        )
        return ResultSubmission(
            job_id=jid,
            lease_token=token,
            lease_secret=secret,
            worker_id=wid,
            credential=self.coord.worker_token(wid),
            **kw,
        )

    def submit(self, sub: ResultSubmission) -> ResultAck:
        return decode(self.raw(KEYS.result, encode(sub)), ResultAck)

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def client(coord: Coordinator) -> Iterator[Client]:
    c = Client(coord)
    try:
        yield c
    finally:
        c.close()


def _jobs() -> list[Any]:
    P, C0, C1 = (
        example(n) for n in ("park_mimo_plant.json", "park_mimo_C0.json", "park_mimo_C1.json")
    )
    Pf, Cf = example("f100_plant.json"), example("f100_controller_nominal.json")
    W0, W1 = example("wnc_fail_C0.json"), example("wnc_fail_C1.json")
    _, siso = load_controller_set(EXAMPLES / "park_siso_controllers.json")
    siso = siso[:6]
    return [
        MarginJob(plant=sys_json(P), controller=sys_json(C0)),
        MarginJob(plant=sys_json(P), controller=sys_json(C1), W_i=[2.0, 0.5], W_o=[1.0, 3.0]),
        MarginJob(plant=sys_json(Pf), controller=sys_json(Cf)),
        NugapJob(systems=(sys_json(C0), sys_json(C1))),
        NugapJob(systems=(sys_json(W0), sys_json(W1))),
        GapChunkJob(controllers=[sys_json(c) for c in siso], pairs=[(0, 1), (2, 5), (3, 4)]),
        GapChunkJob(
            controllers=[sys_json(c) for c in siso],
            pairs=[(0, 5), (1, 2)],
            method="grid",
            n_omega=64,
        ),
    ]


# --------------------------------------------------------------------------- (a)


def test_two_worker_processes_complete_every_job_once_with_the_direct_results(
    coord: Coordinator,
) -> None:
    coord.spawn_worker("w1")
    coord.spawn_worker("w2")
    coord.wait_alive("w1", "w2")
    payloads = [SleepJob(seconds=0.3), SleepJob(seconds=0.3), *_jobs()]
    ids = [coord.queue.enqueue(p.kind, p.model_dump(mode="json")) for p in payloads]

    wait_until(lambda: coord.queue.counts() == {"done": len(ids)}, 40, "all jobs done")
    for jid, payload in zip(ids, payloads, strict=True):
        job = coord.job(jid)
        assert job.result == run_job(payload).model_dump(mode="json"), payload.kind
        assert coord.completions(jid) == 1
        assert job.completed_token == job.fencing_token == job.attempts == 1
    with coord.sessions() as s:
        claimers = set(s.scalars(select(AuditLog.actor).where(AuditLog.action == "job.claim")))
    assert claimers == {"w1", "w2"}  # the 0.3 s jobs force both workers to take work
    # workers stop cleanly on SIGTERM (token undeclared, session closed): exit code 0
    for p in coord.procs:
        p.send_signal(signal.SIGTERM)
    assert [p.wait(timeout=60) for p in coord.procs] == [0, 0]  # (slow under load)
    wait_until(lambda: not coord.dispatcher.alive_workers(), 10, "tokens gone")


# --------------------------------------------------------------------------- (b)
# A SIGKILLed worker revoked by its liveliness token: tests/fault/test_loopback_kills.py
# (slow); the revocation when a token goes is checked in (c) below.


# --------------------------------------------------------------------------- (c)


def test_stale_and_duplicate_submissions_are_refused(coord: Coordinator, client: Client) -> None:
    P, C0 = example("park_mimo_plant.json"), example("park_mimo_C0.json")
    payload = MarginJob(plant=sys_json(P), controller=sys_json(C0))
    jid = coord.queue.enqueue("margin", payload.model_dump(mode="json"))
    result = run_job(payload)

    # not yet present: a claim without a liveliness token is refused
    refused = client.claim("t1")
    assert refused.status == "error" and refused.error is not None
    assert refused.error.code == "unknown-worker"

    token = client.session.liveliness().declare_token(KEYS.worker("t1"))
    coord.wait_alive("t1")
    first = client.claim("t1")
    assert first.status == "job" and first.jobs[0].job_id == jid
    old_job = first.jobs[0]
    old = old_job.lease_token

    # the token vanishes (as if t1 died): its lease is revoked, t2 re-claims the job
    token.undeclare()
    wait_until(lambda: coord.job(jid).status == "queued", 10, "lease revoked")
    token2 = client.session.liveliness().declare_token(KEYS.worker("t2"))
    coord.wait_alive("t2")
    second = client.claim("t2")
    assert second.status == "job" and second.jobs[0].job_id == jid
    new = second.jobs[0].lease_token
    assert new > old and second.jobs[0].lease_secret != old_job.lease_secret

    late = client.submit(client.sub("t1", old_job, result=result))
    assert late.status == "stale" and late.detail
    sub = client.sub("t2", second.jobs[0], result=result)
    assert client.submit(sub).status == "accepted"
    again = client.submit(sub)  # a retried submission (the ack was "lost")
    assert again.status == "duplicate"
    assert client.submit(client.sub("t1", old_job, result=result)).status == "stale"
    assert coord.completions(jid) == 1
    assert coord.job(jid).result == result.model_dump(mode="json")
    assert client.claim("t2").status == "no-job"
    token2.undeclare()


def test_a_wrong_result_kind_or_unknown_job_is_an_error_and_changes_nothing(
    coord: Coordinator, client: Client
) -> None:
    jid = coord.queue.enqueue("sleep", SleepJob(seconds=0).model_dump(mode="json"))
    token = client.session.liveliness().declare_token(KEYS.worker("t1"))
    coord.wait_alive("t1")
    lease = client.claim("t1").jobs[0]
    wrong = run_job(NugapJob(systems=(sys_json(example("park_mimo_C0.json")),) * 2))
    ack = client.submit(client.sub("t1", lease, result=wrong))
    assert ack.status == "error" and ack.error is not None and ack.error.code == "invalid"
    assert coord.job(jid).status == "running"
    ack = client.submit(client.sub("t1", (jid + 100, 1), error="boom"))
    assert ack.status == "error" and ack.error is not None and ack.error.code == "not-found"
    # a reported failure is accepted and the job goes back to the queue (with backoff)
    ack = client.submit(client.sub("t1", lease, error="ValueError: boom"))
    assert (ack.status, ack.job_status) == ("accepted", "queued")
    assert "boom" in (coord.job(jid).last_error or "")
    token.undeclare()


# --------------------------------------------------------------------------- (d)


@pytest.mark.parametrize("key", [KEYS.claim, KEYS.result])
def test_bad_messages_get_an_error_reply_and_the_dispatcher_keeps_serving(
    coord: Coordinator, client: Client, key: str
) -> None:
    reply_type = ClaimReply if key == KEYS.claim else ResultAck
    cred = coord.worker_token("t1")
    good: dict[str, Any] = (
        {"protocol": PROTOCOL_VERSION, "type": "claim", "worker_id": "t1", "credential": cred}
        if key == KEYS.claim
        else {
            "protocol": PROTOCOL_VERSION,
            "type": "result",
            "job_id": 1,
            "lease_token": 1,
            "lease_secret": "0" * 32,
            "worker_id": "t1",
            "credential": cred,
            "error": "x",
        }
    )
    cases: list[tuple[bytes, str]] = [
        (b"{not json", "malformed"),
        (b"", "malformed"),
        (b"[1, 2]", "malformed"),
        (b'{"protocol": NaN}', "malformed"),
        (json.dumps({**good, "protocol": 99}).encode(), "protocol"),
        (json.dumps({k: v for k, v in good.items() if k != "protocol"}).encode(), "protocol"),
        (json.dumps({**good, "worker_id": "a/b*"}).encode(), "invalid"),
        (json.dumps({**good, "surprise": 1}).encode(), "invalid"),
    ]
    for payload, code in cases:
        reply = decode(client.raw(key, payload), reply_type)
        assert reply.status == "error" and reply.error is not None, payload
        assert reply.error.code == code, (payload, reply.error)
        if code == "protocol":
            assert "protocol version mismatch" in reply.error.message
    # still serving
    if key == KEYS.claim:
        assert client.claim("t1").error is not None  # unknown-worker, a proper reply
    else:
        ack = client.submit(client.sub("t1", (1, 1), error="x"))
        assert ack.error is not None and ack.error.code == "not-found"


def _router(tmp: Path) -> tuple[zenoh.Session, str, Path]:
    """A bare router of the embedded default's config (no Dispatcher): the session, its
    endpoint and the worker config."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    creds = ensure_local_credentials(tmp / "zenoh", DEPLOYMENT, [endpoint])
    cfg = router_config(
        [endpoint], deployment=DEPLOYMENT, users_file=creds.users_file, scouting_delay_ms=0
    )
    return zenoh.open(cfg), endpoint, creds.worker_file


def test_worker_refused_for_a_protocol_mismatch_exits_with_a_clear_message(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker side of the handshake: a coordinator speaking another version."""
    router, endpoint, worker_cfg = _router(tmp_path)
    monkeypatch.setenv("CCERT_WORKER_TOKEN", "any")
    fake = router.declare_queryable(KEYS.claim, zenoh.handlers.FifoChannel(16), complete=True)

    def serve() -> None:
        handler = fake.handler
        while True:
            try:
                q = handler.recv()
            except zenoh.ZError:
                return
            with q:
                q.reply(
                    KEYS.claim,
                    json.dumps(
                        {
                            "protocol": PROTOCOL_VERSION + 1,
                            "type": "claim_reply",
                            "status": "no-job",
                        }
                    ),
                )

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        rc = worker_main(
            [
                *("--connect", endpoint, "--config", str(worker_cfg)),
                *("--deployment", DEPLOYMENT, "--worker-id", "old", "--once"),
            ]
        )
    finally:
        fake.undeclare()
        t.join(5)
        router.close()
    assert rc == 2
    err = capsys.readouterr().err
    assert "refused by the coordinator" in err and "protocol version mismatch" in err


def test_worker_retries_the_same_submission_until_it_is_acknowledged(tmp_path: Path) -> None:
    """No reply (a lost query or a coordinator restart) → the identical submission again."""
    router, endpoint, worker_cfg = _router(tmp_path)
    seen: list[bytes] = []
    fake = router.declare_queryable(KEYS.result, zenoh.handlers.FifoChannel(16), complete=True)

    def serve() -> None:
        handler = fake.handler
        while True:
            try:
                q = handler.recv()
            except zenoh.ZError:
                return
            with q:
                assert q.payload is not None
                seen.append(q.payload.to_bytes())
                if len(seen) >= 3:  # the first two are dropped unanswered
                    q.reply(
                        KEYS.result,
                        encode(ResultAck(job_id=7, status="accepted", job_status="done")),
                    )

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    session = zenoh.open(client_config([endpoint], config_file=worker_cfg))
    try:
        w = Worker(
            session, KEYS, "w1", credential="c", query_timeout=1.0, idle_min=0.01, idle_max=0.05
        )
        sub = ResultSubmission(
            job_id=7,
            lease_token=3,
            lease_secret="a" * 32,
            worker_id="w1",
            credential="c",
            result=run_job(SleepJob(seconds=0)),
        )
        ack = w.submit(sub)
    finally:
        session.close()
        fake.undeclare()
        t.join(5)
        router.close()
    assert ack is not None and ack.status == "accepted"
    assert seen == [encode(sub)] * 3


def test_keys_and_configs_are_explicit(tmp_path: Path) -> None:
    assert (KEYS.claim, KEYS.result, KEYS.workers) == (
        "ccert/test/claim",
        "ccert/test/result",
        "ccert/test/workers/*",
    )
    assert KEYS.worker_id_of(KEYS.worker("w-1.a")) == "w-1.a"
    assert KEYS.worker_id_of("ccert/other/workers/w1") is None
    with pytest.raises(ValueError):
        Keys("a/b")
    with pytest.raises(ValueError):
        KEYS.worker("*")
    users = tmp_path / "users.txt"
    r = router_config(
        ["tcp/127.0.0.1:7447"], deployment=DEPLOYMENT, users_file=users, scouting_delay_ms=0
    )
    assert json.loads(r.get_json("scouting/multicast/enabled")) is False
    assert json.loads(r.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    # never open: the users file and the default-deny ACL
    assert json.loads(r.get_json("transport/auth/usrpwd/dictionary_file")) == str(users)
    acl = json.loads(r.get_json("access_control"))
    assert (acl["enabled"], acl["default_permission"]) == (True, "deny")
    c = client_config(["tcp/127.0.0.1:7447"], lease_ms=3000)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 3000


# --------------------------------------------------------------------------- heartbeats


def _beat(
    client: Client, wid: str, job: JobAssignment | tuple[int, int], action: str = "extend"
) -> HeartbeatReply:
    jid, token, secret = (
        (job.job_id, job.lease_token, job.lease_secret)
        if isinstance(job, JobAssignment)
        else (*job, "0" * 32)
    )
    req = HeartbeatRequest(
        worker_id=wid,
        credential=client.coord.worker_token(wid),
        job_id=jid,
        lease_token=token,
        lease_secret=secret,
        action="release" if action == "release" else "extend",
    )
    return decode(client.raw(KEYS.heartbeat, encode(req)), HeartbeatReply)


def test_heartbeats_extend_a_fenced_lease_and_tell_a_stale_holder(
    coord: Coordinator, client: Client
) -> None:
    jid = coord.queue.enqueue("sleep", SleepJob(seconds=0).model_dump(mode="json"))
    token = client.session.liveliness().declare_token(KEYS.worker("t1"))
    coord.wait_alive("t1")
    job = client.claim("t1").jobs[0]
    assert job.lease_seconds == 60.0  # the worker heartbeats every third of it
    first = coord.job(jid).lease_expires_at
    time.sleep(0.05)
    hb = _beat(client, "t1", job)
    assert hb.status == "extended" and hb.lease_expires_at is not None
    assert hb.lease_expires_at > first and coord.job(jid).lease_expires_at == hb.lease_expires_at
    # released: back to the queue, the attempt not counted, and the old token is stale
    assert _beat(client, "t1", job, "release").status == "released"
    row = coord.job(jid)
    assert (row.status, row.attempts, row.lease_owner) == ("queued", 0, None)
    stale = _beat(client, "t1", job)
    assert stale.status == "stale" and stale.detail and "fencing token" in stale.detail
    again = client.claim("t1").jobs[0]
    assert again.lease_token == job.lease_token + 1
    assert _beat(client, "t1", job).status == "stale"
    assert _beat(client, "t1", again).status == "extended"
    missing = _beat(client, "t1", (jid + 99, 1))
    assert missing.status == "error" and missing.error is not None
    assert missing.error.code == "not-found"
    for bad, code in (
        (b"{", "malformed"),
        (json.dumps({"protocol": 1, "type": "heartbeat"}).encode(), "protocol"),
    ):
        reply = decode(client.raw(KEYS.heartbeat, bad), HeartbeatReply)
        assert reply.status == "error" and reply.error is not None
        assert reply.error.code == code
    token.undeclare()


@pytest.mark.in_child  # waits on processes: overlaps the main run
def test_a_job_longer_than_its_lease_is_kept_by_heartbeats(tmp_path: Path) -> None:
    """A 5 s job under a 1.5 s lease: the heartbeats (every 0.5 s) keep it with its worker,
    although a second, idle worker would take any expired lease at once."""
    c = Coordinator(tmp_path, lease_seconds=1.5)
    try:
        c.spawn_worker("w1")
        c.spawn_worker("w2")
        c.wait_alive("w1", "w2")
        jid = c.queue.enqueue("sleep", SleepJob(seconds=5.0).model_dump(mode="json"))
        wait_until(lambda: c.job(jid).status == "running", 15, "claimed")
        owner = c.job(jid).lease_owner
        expiries = set()
        while c.job(jid).status == "running":
            expiries.add(c.job(jid).lease_expires_at)
            time.sleep(0.2)
        job = c.job(jid)
        assert job.status == "done" and job.lease_owner == owner
        assert (job.attempts, job.fencing_token, job.completed_token) == (1, 1, 1)
        assert len(expiries) >= 5  # the lease really moved on, heartbeat after heartbeat
        with c.sessions() as s:
            actions = list(
                s.scalars(
                    select(AuditLog.action).where(
                        AuditLog.entity == "job", AuditLog.entity_id == str(jid)
                    )
                )
            )
        assert actions == ["job.enqueue", "job.claim", "job.complete"]
    finally:
        c.close()


def test_worker_registry_rows_follow_liveliness_and_claims(
    coord: Coordinator, client: Client
) -> None:
    def row(wid: str) -> WorkerRow | None:
        with coord.sessions() as s:
            return s.get(WorkerRow, wid)

    token = client.session.liveliness().declare_token(KEYS.worker("r1"))
    coord.wait_alive("r1")
    assert row("r1") is None  # a token alone writes no row: its first authenticated claim does
    info = WorkerInfo(host="lab-7", pid=4242, concurrency=3, version="x")
    reply = client.claim("r1", info=info)
    assert reply.status == "no-job"
    w = row("r1")
    assert w is not None and w.status == "alive" and w.token_id is not None
    assert w is not None and (w.host, w.protocol_version) == ("lab-7", str(PROTOCOL_VERSION))
    assert w.info == info.model_dump(mode="json") and w.last_seen_at >= w.registered_at
    token.undeclare()
    wait_until(lambda: (r := row("r1")) is not None and r.status == "revoked", 10, "revoked")
    # back again: alive; not heard from for a while (the reaper's rule): gone
    token = client.session.liveliness().declare_token(KEYS.worker("r1"))
    coord.wait_alive("r1")
    assert client.claim("r1").status == "no-job"
    assert row("r1").status == "alive"  # type: ignore[union-attr]
    assert coord.queue.mark_gone_workers(3600) == []
    assert coord.queue.mark_gone_workers(0) == ["r1"]
    assert row("r1").status == "gone"  # type: ignore[union-attr]
    with coord.sessions() as s:
        trail = [
            (a.action, (a.after or {}).get("status"))
            for a in s.scalars(
                select(AuditLog)
                .where(AuditLog.entity == "worker", AuditLog.entity_id == "r1")
                .order_by(AuditLog.id)
            )
        ]
    assert trail == [
        ("worker.register", "alive"),
        ("worker.revoke", "revoked"),
        ("worker.alive", "alive"),
        ("worker.gone", "gone"),
    ]
    token.undeclare()


def _environ(pid: int) -> dict[str, str]:
    with open(f"/proc/{pid}/environ", "rb") as fh:
        items = fh.read().split(b"\0")
    return dict(x.decode(errors="replace").split("=", 1) for x in items if b"=" in x)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            pass
    return out


@pytest.mark.in_child  # waits on processes: overlaps the main run
def test_ccert_worker_with_concurrency_runs_jobs_at_once_in_spawned_processes(
    coord: Coordinator,
) -> None:
    """``ccert worker --concurrency 2``: two claim loops under one id, the numerics in two
    spawned pool processes with one BLAS thread each; SIGTERM → exit 0, token gone."""
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["CCERT_WORKER_TOKEN"] = coord.worker_token("cc")
    with open(coord.logs / "cc.log", "wb") as log:
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ccert",
                "worker",
                "--connect",
                coord.endpoint,
                "--deployment",
                DEPLOYMENT,
                "--worker-id",
                "cc",
                "--config",
                str(coord.creds.worker_file),
                "--concurrency",
                "2",
                "--idle-max",
                "0.05",
                "-v",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=REPO,
        )
    coord.procs.append(p)
    coord.wait_alive("cc")
    ids = [
        coord.queue.enqueue("sleep", SleepJob(seconds=2.0).model_dump(mode="json"))
        for _ in range(2)
    ]
    wait_until(lambda: all(coord.job(j).status == "running" for j in ids), 30, "both running")
    assert {coord.job(j).lease_owner for j in ids} == {"cc"}
    pool = wait_until(lambda: len(k := _children(p.pid)) >= 2 and k, 30, "pool processes")
    # exec'd in place (one pid), with one BLAS thread in itself and in its pool processes
    for pid in [p.pid, *pool]:
        assert _environ(pid).get("OPENBLAS_NUM_THREADS") == "1", pid
    wait_until(lambda: all(coord.job(j).status == "done" for j in ids), 30, "both done")
    for j in ids:
        job = coord.job(j)
        assert (job.attempts, job.completed_token) == (1, 1)
        assert job.result == {"kind": "sleep", "seconds": 2.0}
    with coord.sessions() as s:
        w = s.get(WorkerRow, "cc")
        assert w is not None and w.info is not None
        assert (w.info["concurrency"], w.info["pid"]) == (2, p.pid)
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=30) == 0
    wait_until(lambda: "cc" not in coord.dispatcher.alive_workers(), 10, "token gone")
    wait_until(
        lambda: all(
            not Path(f"/proc/{k}").exists()
            or "Z" in Path(f"/proc/{k}/stat").read_text().rsplit(")", 1)[1][:3]
            for k in pool
        ),
        10,
        "pool processes gone",
    )


def test_sigterm_releases_a_job_that_outlasts_the_grace(coord: Coordinator) -> None:
    p = coord.spawn_worker("g1", "--grace", "0.5")
    coord.wait_alive("g1")
    jid = coord.queue.enqueue("sleep", SleepJob(seconds=60).model_dump(mode="json"))
    wait_until(
        lambda: f"job {jid} (sleep) attempt 1: start" in coord.worker_log("g1"), 15, "g1 computing"
    )
    p.send_signal(signal.SIGTERM)
    t = time.monotonic()
    assert p.wait(timeout=20) == 0
    assert time.monotonic() - t < 10  # not the 60 s of the job
    job = coord.job(jid)
    assert (job.status, job.attempts, job.lease_owner, job.completed_token) == (
        "queued",
        0,
        None,
        None,
    )
    with coord.sessions() as s:
        actions = list(
            s.scalars(
                select(AuditLog.action)
                .where(AuditLog.entity == "job", AuditLog.entity_id == str(jid))
                .order_by(AuditLog.id)
            )
        )
    assert actions == ["job.enqueue", "job.claim", "job.release"]
    assert "not finished within the 0.5 s grace; release: released" in coord.worker_log("g1")


def test_sigterm_finishes_a_short_job_first(coord: Coordinator) -> None:
    p = coord.spawn_worker("g2")
    coord.wait_alive("g2")
    jid = coord.queue.enqueue("sleep", SleepJob(seconds=1.5).model_dump(mode="json"))
    wait_until(
        lambda: f"job {jid} (sleep) attempt 1: start" in coord.worker_log("g2"), 15, "g2 computing"
    )
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=20) == 0
    job = coord.job(jid)
    assert (job.status, job.attempts, job.completed_token) == ("done", 1, 1)


def test_a_worker_whose_parent_dies_exits(coord: Coordinator) -> None:
    """The local workers of a coordinator (``--parent-pid``) do not outlive it."""
    launcher = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import os, subprocess, sys, time\n"
            "p = subprocess.Popen([sys.executable, '-m', 'ccert.workers.runtime.worker', '--connect', "
            f"{coord.endpoint!r}, '--config', {str(coord.creds.worker_file)!r}, "
            f"'--deployment', {DEPLOYMENT!r}, '--worker-id', 'orphan', "
            "'--parent-pid', str(os.getpid())])\n"
            "print(p.pid, flush=True)\n"
            "time.sleep(120)\n",
        ],
        stdout=subprocess.PIPE,
        cwd=REPO,
        env={**os.environ, "CCERT_WORKER_TOKEN": coord.worker_token("orphan")},
    )
    assert launcher.stdout is not None
    child = int(launcher.stdout.readline())
    try:
        coord.wait_alive("orphan")
        jid = coord.queue.enqueue("sleep", SleepJob(seconds=60).model_dump(mode="json"))
        wait_until(lambda: coord.job(jid).lease_owner == "orphan", 15, "orphan holds the job")
        launcher.kill()
        launcher.wait(timeout=10)
        # it notices, abandons the job (nobody to release it to) and exits; its token goes
        wait_until(
            lambda: (
                not Path(f"/proc/{child}").exists()
                or "Z" in Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1][:3]
            ),
            10,
            "the orphan exits",
        )
        wait_until(lambda: coord.job(jid).status == "queued", 10, "its lease revoked")
    finally:
        launcher.kill()
        try:
            os.kill(child, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_worker_client_config_from_a_file(tmp_path: Path) -> None:
    """A client config file is the base; --connect overrides its endpoints and the retry
    settings fill what it leaves unset."""
    f = tmp_path / "w.json5"
    f.write_text(
        '{mode: "client", connect: {endpoints: ["tcp/10.0.0.1:7447"]},\n'
        " scouting: {multicast: {enabled: false}}}"
    )
    cfg = client_config([], config_file=f)
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(cfg.get_json("connect/exit_on_failure")) is False
    cfg = client_config(["tcp/127.0.0.1:1"], config_file=f)
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    (tmp_path / "none.json5").write_text('{mode: "client"}')
    with pytest.raises(ValueError, match="no connect/endpoints"):
        client_config([], config_file=tmp_path / "none.json5")


def test_pin_blas_threads_limits_a_blas_loaded_before_it() -> None:
    """A worker started without the BLAS environment (numpy imported with 2 threads) still
    computes with one BLAS thread: ``pin_blas_threads`` at start (threadpoolctl)."""
    code = (
        "import json, numpy, threadpoolctl\n"
        "before = [p['num_threads'] for p in threadpoolctl.threadpool_info()]\n"
        "from ccert.workers.runtime.worker import pin_blas_threads\n"
        "pin_blas_threads()\n"
        "after = [p['num_threads'] for p in threadpoolctl.threadpool_info()]\n"
        "print(json.dumps([before, after]))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = "2"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    before, after = json.loads(out.stdout)
    assert before and max(before) == 2, before  # the limit the environment asked for
    assert after and set(after) == {1}, after
