"""Zenoh transport of the coordinator: config builders and the job :class:`Dispatcher`.

Facts this relies on (docs/zenoh-queue.md, measured on eclipse-zenoh 1.10.2):
config values are JSON5 text; multicast scouting is off and endpoints are explicit; no
Zenoh calls or blocking work run in Zenoh callbacks — every entity is declared with a
``FifoChannel`` that one of our own threads drains; replies go on concrete keys; sessions are
closed explicitly; nothing here may be used across ``fork``.

Key expressions (one deployment, :class:`ccert.schemas.messages.Keys`):

- ``ccert/<deployment>/claim``   queryable: :class:`ClaimRequest` → :class:`ClaimReply`
- ``ccert/<deployment>/result``  queryable: :class:`ResultSubmission` → :class:`ResultAck`
- ``ccert/<deployment>/heartbeat``  queryable: :class:`HeartbeatRequest` → :class:`HeartbeatReply`
- ``ccert/<deployment>/workers/<id>``  liveliness tokens of the workers

A worker is served only while its liveliness token is present.  When a token disappears
(DELETE) the worker's leases are revoked at once (``queue.revoke_worker``); a reaper thread
calls ``queue.expire_leases`` periodically as the backstop for hung workers (a stopped or
stuck process keeps its token but sends no heartbeats, so its lease runs out).

Identity (:mod:`ccert.service.worker_auth`): every claim, heartbeat, result and release
carries the worker's own API token and is refused (``unauthorized``, audited) unless it
authenticates the worker id it names; heartbeats, results and releases must also come from
the lease holder with the claim's lease secret (:class:`ccert.service.queue.LeaseProofError`).

Worker registry (the ``workers`` table, read by ``GET /workers``): the first authenticated
claim after a token appears registers the worker alive (a token alone writes no row: anyone
holding the shared transport credential may declare one), a claim refreshes ``last_seen_at``
and its host / pid / concurrency (at most every ``touch_interval`` seconds per worker), a
heartbeat refreshes
``last_seen_at`` in the lease transaction, a vanished token marks it ``revoked``, and the
reaper marks ``gone`` the rows still alive that nobody heard from for ``gone_after`` seconds.

One concept, one module (about 680 lines): the coordinator's side of the Zenoh
protocol (config, the queryables and the dispatcher's job lifecycle).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, Protocol

import zenoh
from pydantic import TypeAdapter, ValidationError
from sqlalchemy.orm import Session, sessionmaker

from ccert.schemas.messages import (
    JOB_KINDS,
    ClaimReply,
    ClaimRequest,
    ErrorInfo,
    HeartbeatReply,
    HeartbeatRequest,
    JobAssignment,
    JobPayload,
    JobResult,
    Keys,
    MessageError,
    ResultAck,
    ResultSubmission,
    decode,
    encode,
)
from ccert.service.db.models import Job
from ccert.service.memory import LARGE_RESULT_BYTES, release_free_heap
from ccert.service.queue import (
    ClaimedJob,
    DuplicateCompletionError,
    JobNotFoundError,
    LeaseProofError,
    StaleLeaseError,
)
from ccert.service.worker_auth import WorkerAuth, WorkerIdentity, WorkerRefused
from ccert.service.zenoh_access import ensure_local_credentials, loopback_of, router_config_text
from ccert.workers.runtime.worker import client_config, worker_env

__all__ = [
    "Dispatcher",
    "JobQueueLike",
    "LocalWorkers",
    "ResultKindError",
    "client_config",
    "coordinator_config",
    "default_store_result",
    "router_config",
]

log = logging.getLogger("ccert.dispatcher")

_payload_adapter: TypeAdapter[Any] = TypeAdapter(JobPayload)


# --------------------------------------------------------------------------- config


def router_config(
    listen: Sequence[str],
    *,
    deployment: str,
    users_file: str | os.PathLike[str],
    connect: Sequence[str] = (),
    scouting_delay_ms: int | None = None,
) -> zenoh.Config:
    """An in-process Zenoh *router* on explicit endpoints, multicast scouting off, requiring
    the users of ``users_file`` and applying the deployment's access-control list (the same
    config as site mode: :func:`ccert.service.zenoh_access.router_config_text`).

    ``scouting_delay_ms=0`` opens the router in milliseconds instead of about 0.5 s (tests).
    ``connect`` links it to other routers.
    """
    if not listen:
        raise ValueError("at least one listen endpoint is required")
    cfg = zenoh.Config.from_json5(
        router_config_text(deployment=deployment, listen=listen, users_file=users_file)
    )
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if scouting_delay_ms is not None:
        cfg.insert_json5("scouting/delay", str(int(scouting_delay_ms)))
    return without_shared_memory(cfg)


def coordinator_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | os.PathLike[str] | None = None,
) -> zenoh.Config:
    """The coordinator's session: an in-process router on ``listen`` (linked to the
    routers on ``connect``, if any), or with no ``listen`` a client of the external router on
    ``connect``.  ``config_file`` (JSON5, e.g. deploy/zenoh/router-site.json5 with auth and
    access control, or the embedded default's, :class:`LocalWorkers`) is the base; explicit
    endpoints override its own.  Without one, only a client config can be made (an
    in-process router always has its credentials and access-control list)."""
    if config_file is None:
        if listen:
            raise ValueError("an in-process router needs its config (credentials, ACL)")
        return client_config(connect)
    cfg = zenoh.Config.from_file(str(config_file))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if json.loads(cfg.get_json("scouting/multicast/enabled")) is None:
        cfg.insert_json5("scouting/multicast/enabled", "false")  # containers, CI
    return without_shared_memory(cfg)


def without_shared_memory(cfg: zenoh.Config) -> zenoh.Config:
    """``cfg`` with Zenoh's shared-memory transport off (it is on by default in 1.x, with a
    16 MB pool per local peer for messages over 3 KB).  The coordinator maps the pool of
    every local peer it talks to and keeps the pool of one that was killed: a one-hour soak
    with a worker SIGKILLed every minute grew the coordinator by 1 GB of /dev/shm mappings.
    ccert's messages are sent once each, so copying them costs little."""
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return cfg


# --------------------------------------------------------------------------- queue


class JobQueueLike(Protocol):
    """What the dispatcher needs of :class:`ccert.service.queue.JobQueue`."""

    @property
    def session_factory(self) -> sessionmaker[Session]: ...

    def claim(
        self, worker_id: str, kinds: Sequence[str] | None = None, lease_seconds: float = 30.0
    ) -> ClaimedJob | None: ...

    def complete(
        self,
        job_id: int,
        fencing_token: int,
        result_writer: Callable[[Session, Job], dict[str, Any] | None] | None = None,
        *,
        owner: str | None = None,
        lease_secret: str | None = None,
    ) -> None: ...

    def fail(
        self,
        job_id: int,
        fencing_token: int,
        error: str,
        *,
        owner: str | None = None,
        lease_secret: str | None = None,
    ) -> str: ...

    def revoke_worker(self, worker_id: str, reason: str = "worker revoked") -> list[int]: ...

    def expire_leases(self, now: datetime | None = None) -> list[int]: ...

    def heartbeat(
        self,
        job_id: int,
        fencing_token: int,
        lease_seconds: float = 30.0,
        *,
        owner: str | None = None,
        lease_secret: str | None = None,
    ) -> datetime: ...

    def release(
        self,
        job_id: int,
        fencing_token: int,
        *,
        owner: str | None = None,
        lease_secret: str | None = None,
    ) -> None: ...

    def register_worker(
        self,
        worker_id: str,
        *,
        host: str | None = None,
        protocol_version: str | None = None,
        info: dict[str, Any] | None = None,
    ) -> str: ...

    def touch_worker(
        self,
        worker_id: str,
        *,
        host: str | None = None,
        protocol_version: str | None = None,
        info: dict[str, Any] | None = None,
    ) -> None: ...

    def mark_gone_workers(self, stale_seconds: float) -> list[str]: ...


StoreResult = Callable[[Session, Job, JobResult], "dict[str, Any] | None"]


class ResultKindError(ValueError):
    """A submitted result does not fit its job."""


def default_store_result(session: Session, job: Job, result: JobResult) -> dict[str, Any]:
    """Keep the result as the job's JSON summary (``jobs.result``), in the completing
    transaction.  Campaign-specific writers (margins, gap-table chunks) replace this."""
    if result.kind != job.kind:
        raise ResultKindError(
            f"job {job.id} is a {job.kind!r} job, the result is a {result.kind!r} result"
        )
    return result.model_dump(mode="json")


def _unauthorized(exc: WorkerRefused) -> ErrorInfo:
    return ErrorInfo(code="unauthorized", message=str(exc))


# --------------------------------------------------------------------------- dispatcher


class Dispatcher:
    """Serves claims and results for one deployment over an open session, delegating to the
    durable queue.  ``start()`` declares the entities and starts the drain threads;
    ``stop()`` undeclares them and joins the threads (the session stays open: the caller
    owns and closes it)."""

    def __init__(
        self,
        session: zenoh.Session,
        queue: JobQueueLike,
        keys: Keys,
        *,
        lease_seconds: float = 30.0,
        store_result: StoreResult = default_store_result,
        reap_interval: float | None = 5.0,
        channel_size: int = 256,
        touch_interval: float = 5.0,
        gone_after: float | None = None,
        auth: WorkerAuth | None = None,
    ) -> None:
        self.session = session
        self.queue = queue
        # every request is authenticated: there is no open mode
        self.auth = auth if auth is not None else WorkerAuth(queue.session_factory)
        self.keys = keys
        self.lease_seconds = lease_seconds
        self.store_result = store_result
        self.reap_interval = reap_interval
        self.channel_size = channel_size
        self.touch_interval = touch_interval
        # long enough that an idle live worker (claims every ≤ 1 s) is never marked gone
        self.gone_after = gone_after if gone_after is not None else max(60.0, 3 * lease_seconds)
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._touched: dict[str, tuple[float, Any]] = {}  # worker → (monotonic, info) written
        self._stop = threading.Event()
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._started = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> Dispatcher:
        if self._started:
            raise RuntimeError("dispatcher already started")
        self._started = True
        fifo = zenoh.handlers.FifoChannel
        # presence first, so claims from already-connected workers are recognized
        live = self.session.liveliness().declare_subscriber(
            self.keys.workers, fifo(self.channel_size), history=True
        )
        claim = self.session.declare_queryable(
            self.keys.claim, fifo(self.channel_size), complete=True
        )
        result = self.session.declare_queryable(
            self.keys.result, fifo(self.channel_size), complete=True
        )
        # heartbeats have their own queue and thread: never stuck behind a slow claim
        beat = self.session.declare_queryable(
            self.keys.heartbeat, fifo(self.channel_size), complete=True
        )
        self._entities = [claim, result, beat, live]
        self._spawn("liveliness", self._drain, live.handler, self._on_liveliness)
        self._spawn("claim", self._drain, claim.handler, self._on_claim)
        self._spawn("result", self._drain, result.handler, self._on_result)
        self._spawn("heartbeat", self._drain, beat.handler, self._on_heartbeat)
        if self.reap_interval is not None:
            self._spawn("reaper", self._reap)
        return self

    def stop(self) -> None:
        """Undeclare the entities (their channels close, the drain threads end) and join."""
        self._stop.set()
        for ent in self._entities:
            try:
                ent.undeclare()
            except zenoh.ZError:  # the session was closed first
                pass
        self._entities = []
        for t in self._threads:
            t.join(timeout=10)
        self._threads = []

    def __enter__(self) -> Dispatcher:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def alive_workers(self) -> set[str]:
        """Workers whose liveliness token is present now."""
        with self._alive_lock:
            return set(self._alive)

    def _spawn(self, name: str, target: Callable[..., None], *args: Any) -> None:
        t = threading.Thread(target=target, args=args, name=f"ccert-dispatch-{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def _drain(self, handler: Any, handle: Callable[[Any], None]) -> None:
        while True:
            try:
                item = handler.recv()
            except zenoh.ZError:  # channel closed: undeclared or session closed
                return
            try:
                handle(item)
            except Exception:
                log.exception("dispatcher: unhandled error")

    def _reap(self) -> None:
        assert self.reap_interval is not None
        while not self._stop.wait(self.reap_interval):
            try:
                expired = self.queue.expire_leases()
                if expired:
                    log.info("leases expired: jobs %s", expired)
                gone = self.queue.mark_gone_workers(self.gone_after)
                if gone:
                    log.info("workers not heard from for %.0f s: %s", self.gone_after, gone)
            except Exception:
                log.exception("dispatcher: expire_leases failed")

    # ------------------------------------------------------------------ liveliness

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        wid = self.keys.worker_id_of(str(sample.key_expr))
        if wid is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._alive_lock:
                self._alive.add(wid)
            log.info("worker %s present", wid)
            # anyone with the transport credential can declare a token: the row is written
            # at the worker's first authenticated claim (``_touch``), not here
            self._touched.pop(wid, None)
            return
        with self._alive_lock:
            self._alive.discard(wid)
        self._touched.pop(wid, None)
        revoked = self.queue.revoke_worker(wid, "liveliness token vanished")
        log.info("worker %s gone; revoked leases of jobs %s", wid, revoked)

    def _is_alive(self, wid: str) -> bool:
        with self._alive_lock:
            return wid in self._alive

    def _touch(self, req: ClaimRequest) -> None:
        """Refresh the worker's row: at most every ``touch_interval`` s unless its info
        changed (a claim arrives every idle pause; the row need not)."""
        info = None if req.info is None else req.info.model_dump(mode="json")
        last = self._touched.get(req.worker_id)
        now = time.monotonic()
        if last is not None and last[1] == info and now - last[0] < self.touch_interval:
            return
        try:
            # the first claim since its token appeared marks the worker alive
            update = self.queue.touch_worker if last is not None else self.queue.register_worker
            update(
                req.worker_id,
                host=None if req.info is None else req.info.host,
                protocol_version=str(req.protocol),
                info=info,
            )
            self._touched[req.worker_id] = (now, info)
        except Exception:  # the registry is informational: never refuse a claim for it
            log.exception("worker registry update for %s failed", req.worker_id)

    # ------------------------------------------------------------------ identity

    def _authenticate(
        self, message: str, worker_id: str, credential: str, job_id: int | None = None
    ) -> WorkerIdentity | ErrorInfo:
        """The request's identity, or the error to answer: ``unauthorized`` (audited,
        coalesced) or ``internal`` (e.g. the database is restarting: the worker retries)."""
        try:
            return self.auth.authenticate(worker_id, credential)
        except WorkerRefused as exc:
            log.warning("%s from %r refused: %s", message, worker_id, exc.reason)
            self.auth.refuse(worker_id=worker_id, message=message, reason=exc.reason, job_id=job_id)
            return _unauthorized(exc)
        except Exception as exc:
            log.exception("authenticating %s from %r failed", message, worker_id)
            return ErrorInfo(
                code="internal", message=f"authentication failed: {type(exc).__name__}"
            )

    def _refused(
        self, message: str, who: WorkerIdentity, exc: LeaseProofError, job_id: int
    ) -> None:
        log.warning("%s of job %d from %s refused: %s", message, job_id, who.worker_id, exc.reason)
        self.auth.refuse(
            worker_id=who.worker_id,
            message=message,
            reason=exc.reason,
            actor=who.worker_id,
            job_id=job_id,
        )

    # ------------------------------------------------------------------ claims

    def _on_claim(self, query: zenoh.Query) -> None:
        with query:
            reply = self._claim(query.payload.to_bytes() if query.payload is not None else None)
            query.reply(self.keys.claim, encode(reply))

    def _claim(self, data: bytes | None) -> ClaimReply:
        try:
            req = decode(data, ClaimRequest)
        except MessageError as exc:
            log.warning("bad claim request: %s", exc)
            return ClaimReply(status="error", error=exc.info())
        who = self._authenticate("claim", req.worker_id, req.credential)
        if isinstance(who, ErrorInfo):
            return ClaimReply(status="error", error=who)
        if not self._is_alive(req.worker_id):
            return ClaimReply(
                status="error",
                error=ErrorInfo(
                    code="unknown-worker",
                    message=f"no liveliness token {self.keys.worker(req.worker_id)}: declare it "
                    "before claiming",
                ),
            )
        self._touch(req)
        kinds = list(req.kinds) if req.kinds is not None else list(JOB_KINDS)
        jobs: list[JobAssignment] = []
        try:
            while len(jobs) < req.capacity:
                c = self.queue.claim(req.worker_id, kinds, self.lease_seconds)
                if c is None:
                    break
                # campaign job rows keep the kind in the row, not in the payload
                raw = c.payload if "kind" in c.payload else {**c.payload, "kind": c.kind}
                try:
                    payload = _payload_adapter.validate_python(raw)
                except ValidationError as err:
                    self.queue.fail(
                        c.id,
                        c.fencing_token,
                        f"invalid job payload: {err.errors(include_url=False)[:3]}",
                    )
                    continue
                jobs.append(
                    JobAssignment(
                        job_id=c.id,
                        lease_token=c.fencing_token,
                        lease_secret=c.lease_secret,
                        attempt=c.attempt,
                        lease_expires_at=c.lease_expires_at,
                        lease_seconds=self.lease_seconds,
                        payload=payload,
                    )
                )
        except Exception as exc:
            log.exception("claim for %s failed", req.worker_id)
            if not jobs:
                return ClaimReply(
                    status="error",
                    error=ErrorInfo(code="internal", message=f"claim failed: {type(exc).__name__}"),
                )
        if jobs and not self._is_alive(req.worker_id):
            # the token vanished while we claimed: do not leave a lease with a dead worker
            self.queue.revoke_worker(req.worker_id, "liveliness token vanished during claim")
            return ClaimReply(
                status="error",
                error=ErrorInfo(
                    code="unknown-worker", message="liveliness token vanished during the claim"
                ),
            )
        return ClaimReply(status="job", jobs=jobs) if jobs else ClaimReply(status="no-job")

    # ------------------------------------------------------------------ results

    def _on_result(self, query: zenoh.Query) -> None:
        with query:
            data = query.payload.to_bytes() if query.payload is not None else None
            size = len(data) if data is not None else 0
            ack = self._result(data)
            del data
            query.reply(self.keys.result, encode(ack))
        if size >= LARGE_RESULT_BYTES:  # a tile's tens of MB, freed: give them back
            release_free_heap()

    def _result(self, data: bytes | None) -> ResultAck:
        try:
            sub = decode(data, ResultSubmission)
        except MessageError as exc:
            log.warning("bad result submission: %s", exc)
            return ResultAck(status="error", error=exc.info())
        jid, token = sub.job_id, sub.lease_token
        who = self._authenticate("result", sub.worker_id, sub.credential, jid)
        if isinstance(who, ErrorInfo):
            return ResultAck(job_id=jid, status="error", error=who)
        proof: dict[str, Any] = {"owner": who.worker_id, "lease_secret": sub.lease_secret}
        try:
            if sub.result is None:
                status = self.queue.fail(jid, token, f"{sub.worker_id}: {sub.error}", **proof)
                return ResultAck(job_id=jid, status="accepted", job_status=status)
            result = sub.result

            def writer(session: Session, job: Job) -> dict[str, Any] | None:
                return self.store_result(session, job, result)

            self.queue.complete(jid, token, writer, **proof)
            return ResultAck(job_id=jid, status="accepted", job_status="done")
        except LeaseProofError as exc:
            self._refused("result", who, exc, jid)
            return ResultAck(
                job_id=jid,
                status="error",
                error=ErrorInfo(code="unauthorized", message=str(exc)),
            )
        except StaleLeaseError as exc:
            return ResultAck(job_id=jid, status="stale", detail=str(exc))
        except DuplicateCompletionError as exc:
            return ResultAck(job_id=jid, status="duplicate", job_status="done", detail=str(exc))
        except JobNotFoundError as exc:
            return ResultAck(
                job_id=jid, status="error", error=ErrorInfo(code="not-found", message=str(exc))
            )
        except ResultKindError as exc:
            return ResultAck(
                job_id=jid, status="error", error=ErrorInfo(code="invalid", message=str(exc))
            )
        except Exception as exc:
            log.exception("result for job %d failed", jid)
            return ResultAck(
                job_id=jid,
                status="error",
                error=ErrorInfo(
                    code="internal", message=f"storing the result failed: {type(exc).__name__}"
                ),
            )

    # ------------------------------------------------------------------ heartbeats

    def _on_heartbeat(self, query: zenoh.Query) -> None:
        with query:
            reply = self._heartbeat(query.payload.to_bytes() if query.payload is not None else None)
            query.reply(self.keys.heartbeat, encode(reply))

    def _heartbeat(self, data: bytes | None) -> HeartbeatReply:
        try:
            req = decode(data, HeartbeatRequest)
        except MessageError as exc:
            log.warning("bad heartbeat: %s", exc)
            return HeartbeatReply(status="error", error=exc.info())
        jid = req.job_id
        what = "release" if req.action == "release" else "heartbeat"
        who = self._authenticate(what, req.worker_id, req.credential, jid)
        if isinstance(who, ErrorInfo):
            return HeartbeatReply(job_id=jid, status="error", error=who)
        proof: dict[str, Any] = {"owner": who.worker_id, "lease_secret": req.lease_secret}
        try:
            if req.action == "release":
                self.queue.release(jid, req.lease_token, **proof)
                log.info("job %d released by %s", jid, req.worker_id)
                return HeartbeatReply(job_id=jid, status="released")
            expires = self.queue.heartbeat(jid, req.lease_token, self.lease_seconds, **proof)
            return HeartbeatReply(job_id=jid, status="extended", lease_expires_at=expires)
        except LeaseProofError as exc:
            self._refused(what, who, exc, jid)
            return HeartbeatReply(
                job_id=jid, status="error", error=ErrorInfo(code="unauthorized", message=str(exc))
            )
        except (StaleLeaseError, DuplicateCompletionError) as exc:
            # the lease is not this worker's any more: it must abandon the job
            return HeartbeatReply(job_id=jid, status="stale", detail=str(exc))
        except JobNotFoundError as exc:
            return HeartbeatReply(
                job_id=jid, status="error", error=ErrorInfo(code="not-found", message=str(exc))
            )
        except Exception as exc:
            log.exception("heartbeat for job %d failed", jid)
            return HeartbeatReply(
                job_id=jid,
                status="error",
                error=ErrorInfo(code="internal", message=f"heartbeat failed: {type(exc).__name__}"),
            )


# --------------------------------------------------------------------------- local workers


class LocalWorkers:
    """The coordinator's Zenoh session + :class:`Dispatcher`, and ``n_workers`` local worker
    processes (``python -m ccert.workers.runtime.worker``: fresh interpreters started by subprocess,
    never a fork of this process) connected to it.

    The session is an in-process router on ``listen`` or, with ``connect``, a client of an
    external router (``zenoh_config``: a JSON5 base config, e.g. with credentials / TLS;
    ``worker_config`` is the local workers' own client config file).  An in-process router
    with no ``zenoh_config`` gets the embedded default's credentials and access-control list
    in ``credentials_dir`` (:func:`ccert.service.zenoh_access.ensure_local_credentials`; a
    private temporary directory if none is given), and the workers the ``worker`` config.

    Each local worker gets a fresh worker API token (label = its worker id; the tokens of
    earlier local workers of that id are revoked) in its environment
    (``CCERT_WORKER_TOKEN``: not on its command line, which any local user can read).

    ``start()`` spawns the workers first and opens the Zenoh session after that (nothing
    Zenoh exists at spawn time; the workers retry until the router listens).  The workers are
    told this process's pid and exit when it dies (no orphan survives a SIGKILLed
    coordinator, and none reconnects to its successor under the same worker id).  ``stop()``
    sends SIGTERM to the workers (each finishes or releases its current job), kills those
    still running after ``grace`` seconds, stops the dispatcher and closes the session.
    """

    def __init__(
        self,
        listen: Sequence[str],
        queue: JobQueueLike,
        keys: Keys,
        *,
        n_workers: int = 0,
        store_result: StoreResult = default_store_result,
        lease_seconds: float = 30.0,
        worker_prefix: str = "local",
        idle_max: float = 0.2,
        log_dir: str | None = None,
        grace: float = 20.0,
        connect: Sequence[str] = (),
        zenoh_config: str | None = None,
        worker_config: str | None = None,
        reap_interval: float = 5.0,
        credentials_dir: str | None = None,
        endpoints: Sequence[Callable[[zenoh.Session], Any]] = (),
    ) -> None:
        if not listen and not connect:
            raise ValueError(
                "a listen endpoint (in-process router) or a connect endpoint "
                "(external router) is required"
            )
        self.listen = list(listen)
        self.connect = list(connect)
        self.zenoh_config = zenoh_config
        self.worker_config = worker_config
        self.queue, self.keys = queue, keys
        self.n_workers = n_workers
        self.store_result = store_result
        self.lease_seconds = lease_seconds
        self.reap_interval = reap_interval
        self.worker_ids = [f"{worker_prefix}-{k}" for k in range(1, n_workers + 1)]
        self.idle_max = idle_max
        self.log_dir = log_dir
        # the workers' own grace (finish or release the current job) fits inside ours
        self.grace = grace
        self.credentials_dir = credentials_dir
        self._tmp_dir: tempfile.TemporaryDirectory[str] | None = None
        self.auth = WorkerAuth(queue.session_factory)
        self.procs: list[subprocess.Popen[bytes]] = []
        self.session: zenoh.Session | None = None
        self.dispatcher: Dispatcher | None = None
        # more queryables on the same session (e.g. the labs' LabEndpoint): each factory
        # returns a started object with stop(), stopped before the dispatcher
        self.endpoint_factories = list(endpoints)
        self.endpoints: list[Any] = []

    def _connect_endpoint(self) -> str:
        if not self.listen:
            return self.connect[0]
        # a router listening on all interfaces is reached over loopback
        return loopback_of(self.listen[0])

    def _credentials(self) -> None:
        if not self.listen or self.zenoh_config is not None:
            return
        where = self.credentials_dir
        if where is None:
            self._tmp_dir = tempfile.TemporaryDirectory(prefix="ccert-zenoh-")
            where = self._tmp_dir.name
        made = ensure_local_credentials(Path(where), self.keys.deployment, self.listen)
        self.zenoh_config = str(made.router_file)
        if self.worker_config is None:
            self.worker_config = str(made.worker_file)

    def start(self) -> LocalWorkers:
        try:
            self._credentials()
            for wid in self.worker_ids:
                self.procs.append(self._spawn(wid, self.auth.issue_local_token(wid)))
            self.session = zenoh.open(
                coordinator_config(
                    listen=self.listen, connect=self.connect, config_file=self.zenoh_config
                )
            )
            self.dispatcher = Dispatcher(
                self.session,
                self.queue,
                self.keys,
                lease_seconds=self.lease_seconds,
                store_result=self.store_result,
                reap_interval=self.reap_interval,
                auth=self.auth,
            ).start()
            for make in self.endpoint_factories:
                self.endpoints.append(make(self.session))
        except BaseException:
            self.stop()
            raise
        where = (
            f"router on {', '.join(self.listen)}"
            if self.listen
            else f"client of the router at {', '.join(self.connect)}"
        )
        log.info("zenoh %s, %d local workers %s", where, len(self.procs), self.worker_ids)
        return self

    def _spawn(self, wid: str, token: str) -> subprocess.Popen[bytes]:
        cmd = [
            sys.executable,
            "-m",
            "ccert.workers.runtime.worker",
            "--connect",
            self._connect_endpoint(),
            "--deployment",
            self.keys.deployment,
            "--worker-id",
            wid,
            "--idle-max",
            str(self.idle_max),
            "--parent-pid",
            str(os.getpid()),
            "--grace",
            str(max(1.0, self.grace / 2)),
        ]
        if self.worker_config is not None:
            cmd += ["--config", self.worker_config]
        env = {**worker_env(), "CCERT_WORKER_TOKEN": token}
        if self.log_dir is None:
            return subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env
            )
        path = os.path.join(self.log_dir, f"{wid}.log")
        with open(path, "ab") as fh:  # the child keeps its own descriptor
            return subprocess.Popen(
                [*cmd, "-v"], stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env
            )

    def wait_alive(self, timeout: float = 30.0) -> bool:
        """True once every local worker's liveliness token is present."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (
                self.dispatcher is not None
                and set(self.worker_ids) <= self.dispatcher.alive_workers()
            ):
                return True
            time.sleep(0.05)
        return False

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + self.grace
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        self.procs = []
        for ep in self.endpoints:
            ep.stop()
        self.endpoints = []
        if self.dispatcher is not None:
            self.dispatcher.stop()
            self.dispatcher = None
        if self.session is not None:
            try:
                self.session.close()  # type: ignore[no-untyped-call]
            finally:
                self.session = None
        if self._tmp_dir is not None:
            self._tmp_dir.cleanup()
            self._tmp_dir = None
