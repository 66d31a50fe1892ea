"""The worker process: pull jobs over Zenoh, compute, return results (issue 6, DESIGN §4).

    python -m ccert.workers.worker --connect tcp/127.0.0.1:7447 --deployment NAME \\
        --worker-id ID [--kinds margin,nugap] [--once]

A Zenoh *client* with explicit endpoints (multicast scouting off).  It declares its liveliness
token ``ccert/<deployment>/workers/<id>``, then loops: claim by query → :func:`run_job`
(pure numerics, :mod:`ccert.workers.jobs`) → submit the result by query, retrying the same
submission (same lease token) until a reply arrives; the reply is the acknowledgement.

Safe to kill at any moment: the lease lives in the coordinator's database; a vanished
token revokes it at once and lease expiry is the backstop.  SIGTERM/SIGINT stop the loop
after the current job is computed and submitted.  The session is closed in ``finally``.

Exit codes: 0 stopped, 2 refused by the coordinator (protocol version mismatch), 1 other
fatal error.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from types import FrameType
from typing import Any

import zenoh

from ccert.schemas.messages import (
    JOB_KINDS,
    ClaimReply,
    ClaimRequest,
    JobAssignment,
    JobKind,
    Keys,
    MessageError,
    ResultAck,
    ResultSubmission,
    check_key_chunk,
    decode,
    encode,
)

from .jobs import run_job

log = logging.getLogger("ccert.worker")


class ProtocolRefused(RuntimeError):
    """The coordinator refused this worker (protocol version mismatch)."""


def client_config(connect: Sequence[str], *, open_timeout_ms: int = 1000,
                  lease_ms: int | None = None) -> zenoh.Config:
    """A Zenoh client config with explicit ``connect`` endpoints and multicast scouting off.

    ``open_timeout_ms`` bounds one connection attempt (the caller retries, see
    :func:`open_session`); ``lease_ms`` (``transport/link/tx/lease``) is how soon the router
    notices a hung (SIGSTOPped) worker and drops its liveliness token.
    """
    if not connect:
        raise ValueError("at least one connect endpoint is required")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", _json5_list(connect))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/timeout_ms", str(int(open_timeout_ms)))
    cfg.insert_json5("connect/exit_on_failure", "false")
    cfg.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 2000, '
                                      '"period_increase_factor": 2}')
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return cfg


def _json5_list(items: Sequence[str]) -> str:
    import json

    return json.dumps(list(items))


def open_session(make_config: Any, stop: threading.Event,
                 deadline: float | None = None) -> zenoh.Session | None:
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


class Worker:
    """The claim → compute → submit loop over an open session."""

    def __init__(self, session: zenoh.Session, keys: Keys, worker_id: str, *,
                 kinds: Sequence[JobKind] | None = None, stop: threading.Event | None = None,
                 query_timeout: float = 5.0, idle_min: float = 0.02, idle_max: float = 1.0,
                 submit_deadline: float = 120.0) -> None:
        self.session = session
        self.keys = keys
        self.worker_id = check_key_chunk(worker_id, "worker id")
        self.kinds = list(kinds) if kinds is not None else None
        self.stop = stop or threading.Event()
        self.query_timeout = query_timeout
        self.idle_min, self.idle_max = idle_min, idle_max
        self.submit_deadline = submit_deadline
        self.jobs_done = 0

    # ------------------------------------------------------------------ queries

    def _query(self, key: str, payload: bytes) -> bytes | None:
        """One get; the first ok reply's payload, or None (no coordinator, timeout, error)."""
        replies = self.session.get(key, payload=payload, timeout=self.query_timeout,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        got: bytes | None = None
        for reply in replies:
            if reply.ok is not None:
                if got is None:
                    got = reply.ok.payload.to_bytes()
            elif reply.err is not None:
                log.info("query %s: error reply %r", key, reply.err.payload.to_string())
        return got

    def claim(self) -> ClaimReply | None:
        req = ClaimRequest(worker_id=self.worker_id, kinds=self.kinds, capacity=1)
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
            if reply.error.code == "protocol":
                raise ProtocolRefused(reply.error.message)
            log.info("claim refused: %s: %s", reply.error.code, reply.error.message)
            return None
        return reply

    def submit(self, sub: ResultSubmission) -> ResultAck | None:
        """Send ``sub`` until a reply (the acknowledgement) arrives; None after the deadline."""
        data = encode(sub)
        deadline = time.monotonic() + self.submit_deadline
        delay = self.idle_min
        while True:
            raw = self._query(self.keys.result, data)
            if raw is not None:
                try:
                    return decode(raw, ResultAck)
                except MessageError as exc:
                    if exc.code == "protocol":
                        raise ProtocolRefused(str(exc)) from None
                    log.warning("unusable result ack: %s", exc)
                    return None
            if time.monotonic() > deadline:
                log.warning("job %d: no acknowledgement within %.0f s; giving up (the lease "
                            "will expire)", sub.job_id, self.submit_deadline)
                return None
            time.sleep(delay)
            delay = min(2 * delay, self.idle_max)

    # ------------------------------------------------------------------ the loop

    def process(self, job: JobAssignment) -> ResultAck | None:
        log.info("job %d (%s) attempt %d: start", job.job_id, job.payload.kind, job.attempt)
        try:
            result = run_job(job.payload)
            sub = ResultSubmission(job_id=job.job_id, lease_token=job.lease_token,
                                   worker_id=self.worker_id, result=result)
        except Exception as exc:  # numerics failed: report it, the queue retries or fails it
            log.warning("job %d failed: %s: %s", job.job_id, type(exc).__name__, exc)
            sub = ResultSubmission(job_id=job.job_id, lease_token=job.lease_token,
                                   worker_id=self.worker_id,
                                   error=f"{type(exc).__name__}: {exc}"[:20_000])
        ack = self.submit(sub)
        self.jobs_done += 1
        if ack is not None:
            log.info("job %d: %s%s", job.job_id, ack.status,
                     f" ({ack.error.message})" if ack.error is not None else "")
        return ack

    def run(self, *, once: bool = False) -> None:
        """Claim and process jobs until ``stop`` is set (or, with ``once``, one job is done)."""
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
            raise argparse.ArgumentTypeError(f"unknown job kind {k!r} (known: "
                                             f"{', '.join(JOB_KINDS)})")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ccert-worker", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--deployment", default="default", help="key prefix ccert/<deployment>/")
    p.add_argument("--worker-id", required=True)
    p.add_argument("--kinds", type=_parse_kinds, default=None,
                   help="comma-separated job kinds to accept (default: all)")
    p.add_argument("--once", action="store_true", help="exit after one job")
    p.add_argument("--lease-ms", type=int, default=None,
                   help="Zenoh link lease (how soon a hung worker's token drops)")
    p.add_argument("--query-timeout", type=float, default=5.0)
    p.add_argument("--idle-max", type=float, default=1.0,
                   help="longest pause between claims when there is no job (s)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        stream=sys.stderr,
                        format=f"%(asctime)s worker {args.worker_id}: %(message)s")
    try:
        keys = Keys(args.deployment)
        token_key = keys.worker(args.worker_id)
    except ValueError as exc:
        print(f"ccert worker: {exc}", file=sys.stderr)
        return 1

    stop = threading.Event()

    def _on_signal(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    session: zenoh.Session | None = None
    try:
        session = open_session(lambda: client_config(args.connect, lease_ms=args.lease_ms),
                               stop)
        if session is None:
            return 0
        token = session.liveliness().declare_token(token_key)
        try:
            worker = Worker(session, keys, args.worker_id, kinds=args.kinds, stop=stop,
                            query_timeout=args.query_timeout, idle_max=args.idle_max)
            worker.run(once=args.once)
        finally:
            token.undeclare()  # type: ignore[no-untyped-call]
        return 0
    except ProtocolRefused as exc:
        print(f"ccert worker {args.worker_id}: refused by the coordinator: {exc}",
              file=sys.stderr)
        return 2
    finally:
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        for s, h in previous.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
