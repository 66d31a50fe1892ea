"""The worker process: pull jobs over Zenoh, compute, return results (docs/design.md §4).

    python -m ccert.workers.runtime.worker --connect tcp/127.0.0.1:7447 [--deployment NAME] \\
        [--worker-id ID] [--concurrency N] [--config worker.json5] [--kinds margin,nugap] \\
        [--token-file FILE]

(``ccert worker`` wraps this.)  A Zenoh *client* with explicit endpoints (multicast scouting
off; ``--config`` is a JSON5 client config, e.g. deploy/zenoh/worker.json5 with credentials
and TLS).  It declares its liveliness token ``ccert/<deployment>/workers/<id>``, then runs
``--concurrency`` claim loops: claim by query → compute (:func:`run_job`, pure numerics) →
submit the result by query, retrying the same submission (same lease token) until a reply
arrives; the reply is the acknowledgement.

Every request carries this worker's own API token (``--token-file`` or
``$CCERT_WORKER_TOKEN``; its label must be the worker id), and heartbeats, results and
releases the claim's lease secret.  A claim refused for the credential (unknown, revoked,
expired, another worker's) ends the process with exit code 2.

While a job computes, the loop sends a heartbeat every ``lease_seconds / 3``; the coordinator
extends the lease under the job's fencing token.  A ``stale`` reply means the lease is lost
(expired while this process was stopped, revoked, re-claimed): the job is abandoned and
nothing is submitted.

Compute runs in a thread of this process (concurrency 1) or in a pool of ``spawn``ed
processes (concurrency > 1; never ``fork``: tokio inside zenoh does not survive it).  BLAS
threads are limited to one per process (:data:`BLAS_ENV`, set in the environment of every
process started from here, before its numpy import; and :func:`pin_blas_threads` at start,
for a process started otherwise).

Safe to kill at any moment: the lease lives in the coordinator's database; a vanished token
revokes it at once and lease expiry is the backstop.  SIGTERM/SIGINT stop claiming; the
current jobs are finished and submitted if that takes at most ``--grace`` seconds, otherwise
released (given back without counting the attempt); then the token is undeclared, the session
closed and the process exits 0.  With ``--parent-pid`` the worker also stops when that process
dies (the local workers of ``ccert serve``): it abandons its jobs at once, since there is no
coordinator left to release them to.

Exit codes: 0 stopped, 2 refused by the coordinator (protocol version mismatch or the
credential), 1 other fatal error (e.g. no credential).

One concept, one module (about 780 lines): the worker process, from its command line to
its claim loops, compute pools, heartbeats and signal handling, which share one lifecycle.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import wait as wait_futures
from datetime import UTC, datetime
from types import FrameType
from typing import Any, Protocol

import zenoh
from pydantic import TypeAdapter

from ccert import __version__
from ccert.schemas.messages import (
    JOB_KINDS,
    ClaimReply,
    ClaimRequest,
    HeartbeatReply,
    HeartbeatRequest,
    JobAssignment,
    JobKind,
    JobPayload,
    JobResult,
    Keys,
    MessageError,
    ResultAck,
    ResultSubmission,
    WorkerInfo,
    check_key_chunk,
    decode,
    encode,
)

from .jobs import run_job

log = logging.getLogger("ccert.worker")

# One BLAS thread per worker process: the parallelism is processes; under CPU contention two
# BLAS threads make small LAPACK calls 5–10× slower.  Effective only in the environment of a
# process *before* it imports numpy (LocalWorkers, `ccert worker` and the pool set it there).
BLAS_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "BLIS_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

_payload_adapter: TypeAdapter[Any] = TypeAdapter(JobPayload)
_result_adapter: TypeAdapter[Any] = TypeAdapter(JobResult)


def pin_blas_threads() -> None:
    """One BLAS / OpenMP thread in this process, even where numpy was imported before the
    environment said so (threadpoolctl changes the running libraries' limit)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def worker_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default ``os.environ``) with the BLAS limits where it sets none."""
    env = dict(os.environ if base is None else base)
    for k, v in BLAS_ENV.items():
        env.setdefault(k, v)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def blas_limited(env: dict[str, str] | None = None) -> bool:
    """Whether ``env`` (default ``os.environ``) limits every BLAS to one thread."""
    env = dict(os.environ if env is None else env)
    return all(k in env for k in BLAS_ENV)


class ProtocolRefused(RuntimeError):
    """The coordinator refused this worker (protocol version mismatch, or its credential:
    unknown, revoked, expired, or not for this worker id)."""


# --------------------------------------------------------------------------- config


def client_config(
    connect: Sequence[str],
    *,
    open_timeout_ms: int = 1000,
    lease_ms: int | None = None,
    config_file: str | os.PathLike[str] | None = None,
) -> zenoh.Config:
    """A Zenoh client config with explicit ``connect`` endpoints and multicast scouting off.

    ``config_file`` (JSON5: credentials, TLS, …) is the base; ``connect`` overrides its
    endpoints, and the retry settings below fill in what it leaves unset.
    ``open_timeout_ms`` bounds one connection attempt (the caller retries, see
    :func:`open_session`); ``lease_ms`` (``transport/link/tx/lease``) is how soon the router
    notices a hung (SIGSTOPped) worker and drops its liveliness token.
    """
    if config_file is None:
        if not connect:
            raise ValueError("at least one connect endpoint is required")
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
    else:
        cfg = zenoh.Config.from_file(str(config_file))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    elif not json.loads(cfg.get_json("connect/endpoints")):
        raise ValueError(f"{config_file}: no connect/endpoints (give --connect)")
    defaults = {
        "scouting/multicast/enabled": "false",
        "connect/timeout_ms": str(int(open_timeout_ms)),
        "connect/exit_on_failure": "false",
        "connect/retry": '{"period_init_ms": 100, "period_max_ms": 2000, '
        '"period_increase_factor": 2}',
    }
    for key, value in defaults.items():
        if config_file is None or json.loads(cfg.get_json(key)) is None:
            cfg.insert_json5(key, value)
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    # no shared-memory transport: the coordinator would keep the pool of a killed worker
    # mapped (ccert.service.zenoh_transport.without_shared_memory)
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return cfg


def open_session(
    make_config: Callable[[], zenoh.Config], stop: threading.Event, deadline: float | None = None
) -> zenoh.Session | None:
    """Open a client session, retrying until it connects, ``stop`` is set (→ None) or the
    monotonic ``deadline`` passes (→ the last error is raised).

    ``make_config()`` builds a fresh config for each attempt."""
    while True:
        try:
            return zenoh.open(make_config())
        except zenoh.ZError as exc:
            if deadline is not None and time.monotonic() > deadline:
                raise
            log.info("no router reachable yet (%s); retrying", str(exc).split(" at ")[0])
        if stop.wait(0.2):
            return None


TOKEN_ENV = "CCERT_WORKER_TOKEN"


def read_credential(token_file: str | None, env: dict[str, str] | None = None) -> str:
    """This worker's API token: from ``token_file`` (its first line), else ``$CCERT_WORKER_TOKEN``
    (never a command-line argument: any local user can read a process's command line).
    ValueError with a one-line reason."""
    if token_file is not None:
        try:
            with open(token_file) as fh:
                token = fh.readline().strip()
        except OSError as exc:
            raise ValueError(f"--token-file {token_file}: {exc.strerror}") from None
        if not token:
            raise ValueError(f"--token-file {token_file}: empty")
        return token
    token = (os.environ if env is None else env).get(TOKEN_ENV, "").strip()
    if not token:
        raise ValueError(
            f"no worker credential: give --token-file FILE or set ${TOKEN_ENV} (a token from "
            "`ccert token create --role worker --label WORKER_ID`)"
        )
    return token


def default_worker_id() -> str:
    """``<host>-<pid>``, made a valid key-expression chunk."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname()) or "worker"
    if not host[0].isalnum():
        host = "w" + host
    return f"{host[:100]}-{os.getpid()}"


# --------------------------------------------------------------------------- compute


class Compute(Protocol):
    """Where a job's numerics run: ``submit`` returns a future of its result."""

    def submit(self, payload: JobPayload) -> Future[JobResult]: ...

    def busy(self) -> bool: ...

    def close(self) -> None: ...


class ThreadCompute:
    """Each job in a daemon thread of this process (its future is what the loop waits on,
    so heartbeats go on while it computes; a daemon thread does not hold up an exit)."""

    def __init__(self) -> None:
        self._threads: list[threading.Thread] = []

    def submit(self, payload: JobPayload) -> Future[JobResult]:
        fut: Future[JobResult] = Future()

        def run() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                fut.set_result(run_job(payload))
            except BaseException as exc:
                fut.set_exception(exc)

        t = threading.Thread(target=run, name="ccert-compute", daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        t.start()
        return fut

    def busy(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def close(self) -> None:
        pass


def _pool_init() -> None:
    """In a pool process: signals are for the worker itself (a terminal's Ctrl-C reaches the
    whole process group); it finishes, releases or abandons the job and ends the pool."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    pin_blas_threads()


def _pool_run(data: dict[str, Any]) -> dict[str, Any]:
    """A job in a pool process (JSON in, JSON out: nothing but plain data is pickled)."""
    try:
        return run_job(_payload_adapter.validate_python(data)).model_dump(mode="json")
    except Exception as exc:  # our exception classes need not unpickle in the parent
        raise RuntimeError(f"{type(exc).__name__}: {exc}") from None


class PoolCompute:
    """Jobs in ``n`` processes started with the ``spawn`` method (never ``fork``), each with
    one BLAS thread."""

    def __init__(self, n: int) -> None:
        for k, v in BLAS_ENV.items():  # inherited by the spawned interpreters
            os.environ.setdefault(k, v)
        self._pool = ProcessPoolExecutor(
            max_workers=n, initializer=_pool_init, mp_context=multiprocessing.get_context("spawn")
        )
        self._pending: set[Future[Any]] = set()
        self._lock = threading.Lock()

    def submit(self, payload: JobPayload) -> Future[JobResult]:
        inner = self._pool.submit(_pool_run, payload.model_dump(mode="json"))
        out: Future[JobResult] = Future()
        out.set_running_or_notify_cancel()
        with self._lock:
            self._pending.add(inner)

        def done(f: Future[Any]) -> None:
            with self._lock:
                self._pending.discard(f)
            try:
                out.set_result(_result_adapter.validate_python(f.result()))
            except BaseException as exc:
                out.set_exception(exc)

        inner.add_done_callback(done)
        return out

    def busy(self) -> bool:
        with self._lock:
            return bool(self._pending)

    def close(self) -> None:
        busy = self.busy()
        procs = list((getattr(self._pool, "_processes", None) or {}).values())
        if busy:  # released or abandoned jobs: their processes are not waited for
            for p in procs:
                p.kill()  # they ignore SIGTERM (see _pool_init)
        self._pool.shutdown(wait=True, cancel_futures=True)


# --------------------------------------------------------------------------- the worker


class Worker:
    """Claim → compute (with heartbeats) → submit loops over an open session.

    ``stop``: finish (within ``grace`` seconds, else release) the current jobs and return;
    ``abort``: abandon them at once (no coordinator left to talk to).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        worker_id: str,
        *,
        credential: str,
        kinds: Sequence[JobKind] | None = None,
        stop: threading.Event | None = None,
        abort: threading.Event | None = None,
        query_timeout: float = 5.0,
        idle_min: float = 0.02,
        idle_max: float = 1.0,
        submit_deadline: float = 120.0,
        grace: float = 10.0,
        compute: Compute | None = None,
        concurrency: int = 1,
        tick: float = 0.1,
    ) -> None:
        self.session = session
        self.keys = keys
        self.worker_id = check_key_chunk(worker_id, "worker id")
        self.credential = credential  # this worker's API token: sent, never logged
        self.kinds = list(kinds) if kinds is not None else None
        self.stop = stop or threading.Event()
        self.abort = abort or threading.Event()
        self.query_timeout = query_timeout
        self.idle_min, self.idle_max = idle_min, idle_max
        self.submit_deadline = submit_deadline
        self.grace = grace
        self.compute: Compute = compute or ThreadCompute()
        self.concurrency = concurrency
        self.tick = tick
        self.info = WorkerInfo(
            host=socket.gethostname()[:200],
            pid=os.getpid(),
            concurrency=concurrency,
            version=__version__,
        )
        self.jobs_done = 0
        self.outcomes: dict[str, int] = {}
        self._count_lock = threading.Lock()
        self._stop_seen: float | None = None

    # ------------------------------------------------------------------ queries

    def _query(self, key: str, payload: bytes, timeout: float | None = None) -> bytes | None:
        """One get; the first ok reply's payload, or None (no coordinator, timeout, error)."""
        replies = self.session.get(
            key,
            payload=payload,
            timeout=self.query_timeout if timeout is None else timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        got: bytes | None = None
        for reply in replies:
            if reply.ok is not None:
                if got is None:
                    got = reply.ok.payload.to_bytes()
            elif reply.err is not None:
                log.info("query %s: error reply %r", key, reply.err.payload.to_string())
        return got

    def claim(self) -> ClaimReply | None:
        req = ClaimRequest(
            worker_id=self.worker_id,
            credential=self.credential,
            kinds=self.kinds,
            capacity=1,
            info=self.info,
        )
        raw = self._query(self.keys.claim, encode(req))
        if raw is None:
            return None
        try:
            reply = decode(raw, ClaimReply)
        except MessageError as exc:
            if exc.code == "protocol":
                raise ProtocolRefused(str(exc)) from None
            log.warning("unusable claim reply: %s", exc)
            return None
        if reply.status == "error" and reply.error is not None:
            if reply.error.code in ("protocol", "unauthorized"):
                raise ProtocolRefused(reply.error.message)
            log.info("claim refused: %s: %s", reply.error.code, reply.error.message)
            return None
        return reply

    def heartbeat(
        self, job: JobAssignment, action: str = "extend", timeout: float | None = None
    ) -> HeartbeatReply | None:
        """Extend (or release) the job's lease; None if no usable reply came."""
        req = HeartbeatRequest(
            worker_id=self.worker_id,
            credential=self.credential,
            job_id=job.job_id,
            lease_token=job.lease_token,
            lease_secret=job.lease_secret,
            action="release" if action == "release" else "extend",
        )
        raw = self._query(self.keys.heartbeat, encode(req), timeout)
        if raw is None:
            return None
        try:
            return decode(raw, HeartbeatReply)
        except MessageError as exc:
            log.warning("unusable heartbeat reply: %s", exc)
            return None

    def submit(self, sub: ResultSubmission) -> ResultAck | None:
        """Send ``sub`` until a reply (the acknowledgement) arrives; None after the deadline
        (or at once on abort, or once the stop grace is over)."""
        data = encode(sub)
        deadline = time.monotonic() + self.submit_deadline
        delay = self.idle_min
        while True:
            raw = self._query(self.keys.result, data)
            if raw is not None:
                try:
                    ack = decode(raw, ResultAck)
                except MessageError as exc:
                    if exc.code == "protocol":
                        raise ProtocolRefused(str(exc)) from None
                    log.warning("unusable result ack: %s", exc)
                    return None
                # "internal": the coordinator could not store it now (e.g. its database is
                # restarting); the result is still good, so it is sent again like a lost reply
                if not (
                    ack.status == "error" and ack.error is not None and ack.error.code == "internal"
                ):
                    return ack
                log.info(
                    "job %d: coordinator error (%s); retrying the submission",
                    sub.job_id,
                    ack.error.message,
                )
            if time.monotonic() > deadline or self.abort.is_set() or self._grace_over():
                log.warning(
                    "job %d: no acknowledgement; giving up (the lease will expire)", sub.job_id
                )
                return None
            time.sleep(delay)
            delay = min(2 * delay, self.idle_max)

    # ------------------------------------------------------------------ one job

    def _grace_over(self) -> bool:
        if not self.stop.is_set():
            return False
        if self._stop_seen is None:
            self._stop_seen = time.monotonic()
        return time.monotonic() - self._stop_seen > self.grace

    @staticmethod
    def beat_interval(job: JobAssignment) -> float:
        """A third of the lease (so two heartbeats may be lost before it runs out)."""
        lease = job.lease_seconds
        if lease is None:
            lease = (job.lease_expires_at - datetime.now(UTC)).total_seconds()
        return max(0.2, lease / 3)

    def process(self, job: JobAssignment) -> str:
        """Compute ``job`` with heartbeats and submit it.  Returns what became of it: the
        acknowledgement's status, ``abandoned`` (lease lost or aborted), ``released`` or
        ``unacknowledged``."""
        log.info("job %d (%s) attempt %d: start", job.job_id, job.payload.kind, job.attempt)
        fut = self.compute.submit(job.payload)
        interval = self.beat_interval(job)
        next_beat = time.monotonic() + interval
        while not fut.done():
            wait_futures([fut], timeout=max(0.0, min(self.tick, next_beat - time.monotonic())))
            if fut.done():
                break
            if self.abort.is_set():
                log.warning("job %d: abandoned (the coordinator is gone)", job.job_id)
                return self._count("abandoned")
            if self._grace_over():
                hb = self.heartbeat(job, "release", timeout=2.0)
                log.warning(
                    "job %d: not finished within the %g s grace; release: %s",
                    job.job_id,
                    self.grace,
                    "no reply" if hb is None else hb.status,
                )
                return self._count("released")
            if time.monotonic() >= next_beat:
                # a result that is just arriving (e.g. after SIGCONT) goes before a heartbeat
                wait_futures([fut], timeout=0.05)
                if fut.done():
                    break
                # the next beat is due one interval after this one was sent, not after its
                # reply: a slow reply must not stretch the gap between beats toward the lease
                next_beat = time.monotonic() + interval
                hb = self.heartbeat(job, timeout=min(self.query_timeout, max(0.5, interval)))
                if hb is not None and hb.status == "stale":
                    log.warning(
                        "job %d: lease lost (%s); abandoned without submitting",
                        job.job_id,
                        hb.detail,
                    )
                    return self._count("abandoned")
                if hb is not None and hb.status == "error" and hb.error is not None:
                    log.info(
                        "job %d: heartbeat error %s: %s",
                        job.job_id,
                        hb.error.code,
                        hb.error.message,
                    )
        exc = fut.exception()
        if exc is None:
            sub = ResultSubmission(
                job_id=job.job_id,
                lease_token=job.lease_token,
                lease_secret=job.lease_secret,
                worker_id=self.worker_id,
                credential=self.credential,
                result=fut.result(),
            )
        else:  # numerics failed: report it, the queue retries or fails it
            log.warning("job %d failed: %s: %s", job.job_id, type(exc).__name__, exc)
            sub = ResultSubmission(
                job_id=job.job_id,
                lease_token=job.lease_token,
                lease_secret=job.lease_secret,
                worker_id=self.worker_id,
                credential=self.credential,
                error=f"{type(exc).__name__}: {exc}"[:20_000],
            )
        ack = self.submit(sub)
        if ack is None:
            return self._count("unacknowledged")
        if ack.status == "stale":
            log.warning("job %d: result refused as stale (%s)", job.job_id, ack.detail)
        else:
            log.info(
                "job %d: %s%s",
                job.job_id,
                ack.status,
                f" ({ack.error.message})" if ack.error is not None else "",
            )
        return self._count(ack.status)

    def _count(self, outcome: str) -> str:
        with self._count_lock:
            self.jobs_done += 1
            self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1
        return outcome

    # ------------------------------------------------------------------ the loops

    def run(self, *, once: bool = False) -> None:
        """One claim loop until ``stop`` is set (or, with ``once``, one job is done)."""
        idle = self.idle_min
        while not self.stop.is_set():
            reply = self.claim()
            if reply is None or reply.status != "job":
                self.stop.wait(idle)
                idle = min(2 * idle, self.idle_max)
                continue
            idle = self.idle_min
            for job in reply.jobs:
                self.process(job)
            if once:
                return

    def run_loops(self) -> None:
        """``concurrency`` claim loops in threads; returns when they all have."""
        if self.concurrency == 1:
            self.run()
            return
        errors: list[BaseException] = []

        def loop() -> None:
            try:
                self.run()
            except BaseException as exc:  # e.g. ProtocolRefused: stop the other loops too
                errors.append(exc)
                self.stop.set()

        threads = [
            threading.Thread(target=loop, name=f"ccert-claim-{k}", daemon=True)
            for k in range(self.concurrency)
        ]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():
                t.join(0.2)
        if errors:
            raise errors[0]


# --------------------------------------------------------------------------- process


def watch_parent(
    pid: int, stop: threading.Event, abort: threading.Event, period: float = 0.25
) -> threading.Thread:
    """Set ``abort`` and ``stop`` once ``pid`` is no longer our parent (it died: we were
    re-parented)."""

    def watch() -> None:
        while not stop.is_set():
            if os.getppid() != pid:
                log.warning("parent process %d is gone: stopping", pid)
                abort.set()
                stop.set()
                return
            time.sleep(period)

    t = threading.Thread(target=watch, name="ccert-parent-watch", daemon=True)
    t.start()
    return t


def _parse_kinds(text: str | None) -> list[JobKind] | None:
    if not text:
        return None
    out: list[JobKind] = []
    for k in text.split(","):
        k = k.strip()
        for known in JOB_KINDS:
            if k == known:
                out.append(known)
                break
        else:
            raise argparse.ArgumentTypeError(
                f"unknown job kind {k!r} (known: {', '.join(JOB_KINDS)})"
            )
    return out


def _concurrency(text: str) -> int:
    n = int(text)
    if not 1 <= n <= 64:
        raise argparse.ArgumentTypeError(f"{n} is not in 1..64")
    return n


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The worker's options (shared with ``ccert worker``)."""
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; "
        "default: the endpoints of --config)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="Zenoh client config (JSON5: credentials, TLS), e.g. deploy/zenoh/worker.json5",
    )
    p.add_argument(
        "--deployment",
        default=os.environ.get("CCERT_DEPLOYMENT", "default"),
        help="key prefix ccert/<deployment>/ (default: $CCERT_DEPLOYMENT or default)",
    )
    p.add_argument(
        "--worker-id",
        default=None,
        help="unique worker id: the label of its worker token (default: <host>-<pid>)",
    )
    p.add_argument(
        "--token-file",
        metavar="FILE",
        default=None,
        help="this worker's API token (ccert token create --role worker --label ID), "
        f"mode 0600 (default: ${TOKEN_ENV})",
    )
    p.add_argument(
        "--concurrency",
        type=_concurrency,
        default=1,
        metavar="N",
        help="claim loops, i.e. jobs computed at once (N > 1: a pool of spawned processes)",
    )
    p.add_argument(
        "--kinds",
        type=_parse_kinds,
        default=None,
        help="comma-separated job kinds to accept (default: all)",
    )
    p.add_argument("--once", action="store_true", help="exit after one job")
    p.add_argument(
        "--grace",
        type=float,
        default=10.0,
        help="on SIGTERM, how long to finish the current job before releasing it (s, default 10)",
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        help="Zenoh link lease (how soon a hung worker's token drops)",
    )
    p.add_argument("--query-timeout", type=float, default=5.0)
    p.add_argument(
        "--idle-max",
        type=float,
        default=1.0,
        help="longest pause between claims when there is no job (s)",
    )
    p.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        help="stop when this process dies (local workers of a coordinator)",
    )
    p.add_argument("-v", "--verbose", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ccert-worker", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return p


def run(args: argparse.Namespace) -> tuple[int, bool]:
    """Run a worker with parsed ``args``; returns (exit code, compute still busy)."""
    worker_id = args.worker_id or default_worker_id()
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format=f"%(asctime)s worker {worker_id}: %(message)s",
    )
    try:
        keys = Keys(args.deployment)
        token_key = keys.worker(worker_id)
        credential = read_credential(args.token_file)
        if args.once and args.concurrency != 1:
            raise ValueError("--once needs --concurrency 1")
        client_config(args.connect or [], config_file=args.config)  # fail early on a bad one
    except (ValueError, zenoh.ZError) as exc:
        print(f"ccert worker: {str(exc).split(' at /')[0]}", file=sys.stderr)
        return 1, False

    stop, abort = threading.Event(), threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    if args.parent_pid is not None:
        watch_parent(args.parent_pid, stop, abort)
    compute: Compute = ThreadCompute() if args.concurrency == 1 else PoolCompute(args.concurrency)
    session: zenoh.Session | None = None
    try:
        session = open_session(
            lambda: client_config(
                args.connect or [], lease_ms=args.lease_ms, config_file=args.config
            ),
            stop,
        )
        if session is None:
            return 0, False
        token = session.liveliness().declare_token(token_key)
        try:
            worker = Worker(
                session,
                keys,
                worker_id,
                credential=credential,
                kinds=args.kinds,
                stop=stop,
                abort=abort,
                query_timeout=args.query_timeout,
                idle_max=args.idle_max,
                grace=args.grace,
                compute=compute,
                concurrency=args.concurrency,
            )
            if args.once:
                worker.run(once=True)
            else:
                worker.run_loops()
        finally:
            token.undeclare()  # type: ignore[no-untyped-call]
        return 0, compute.busy()
    except ProtocolRefused as exc:
        print(f"ccert worker {worker_id}: refused by the coordinator: {exc}", file=sys.stderr)
        return 2, compute.busy()
    finally:
        compute.close()
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        for s, h in previous.items():
            signal.signal(s, h)


def main(argv: Sequence[str] | None = None) -> int:
    pin_blas_threads()
    code, _busy = run(build_parser().parse_args(argv))
    return code


def exit_now(code: int, busy: bool) -> None:
    """Exit the process; with a computation still running in a thread (a released or
    abandoned job), without waiting for it."""
    sys.stdout.flush()
    sys.stderr.flush()
    if busy:
        logging.shutdown()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    pin_blas_threads()
    exit_now(*run(build_parser().parse_args()))
