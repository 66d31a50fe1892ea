"""The lab's side of a live test (ccert.schemas.lab_stream): send a running test's samples
to the coordinator in numbered batches, follow its stop rule, and finish the stream.

Every request is a Zenoh query on ``ccert/<deployment>/lab``; the reply is the
acknowledgement.  A request that gets no reply (the link dropped, the coordinator restarts)
is sent again, unchanged, until ``retry_for`` seconds pass: the coordinator stores batch
``seq`` once, so a resent batch is a no-op, and its ``next_seq`` says where to go on.  A
stream is resumed the same way by a new process: ``lab.open`` with the same stream id and
content answers with the first batch not stored.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from ccert.schemas.lab_stream import LabBatch, LabFinish, LabOpen, LabReply
from ccert.schemas.messages import Keys, MessageError, decode, encode

__all__ = ["LabError", "LabStreamer", "StreamOutcome"]


class LabError(RuntimeError):
    """The coordinator refused a request, or never answered within the retry time."""


@dataclass
class StreamOutcome:
    """What a streamed test came to."""

    stream_id: str
    sent_batches: int = 0  # batch requests sent (resends included)
    resent: int = 0  # requests sent again after no reply
    samples: int = 0  # samples stored by the coordinator
    stop: dict[str, Any] | None = None
    bound: dict[str, Any] | None = None
    test: dict[str, Any] | None = None
    replies: list[LabReply] = field(default_factory=list, repr=False)


class LabStreamer:
    """Streams one test over an open Zenoh session (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        A client session with the ``lab`` credential.
    keys : Keys
        The deployment's key layout.
    credential : str
        The lab's API token.
    timeout : float
        Seconds to wait for one reply.
    retry_for : float
        Seconds to keep resending a request that gets no reply.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        credential: str,
        *,
        timeout: float = 10.0,
        retry_for: float = 120.0,
    ) -> None:
        self.session, self.keys, self.credential = session, keys, credential
        self.timeout, self.retry_for = timeout, retry_for
        self.resent = 0

    def request(self, msg: LabOpen | LabBatch | LabFinish) -> LabReply:
        """Send ``msg`` until a reply comes; raises :class:`LabError` on a refusal."""
        payload = encode(msg)
        deadline = time.monotonic() + self.retry_for
        while True:
            got = self._query(payload)
            if got is not None:
                try:
                    reply = decode(got, LabReply)
                except MessageError as exc:
                    raise LabError(f"the coordinator's reply: {exc}") from None
                if reply.status == "error":
                    assert reply.error is not None
                    raise LabError(
                        f"{msg.kind} refused ({reply.error.code}): {reply.error.message}"
                    )
                return reply
            if time.monotonic() > deadline:
                raise LabError(
                    f"no reply to {msg.kind} on {self.keys.lab} for {self.retry_for:g} s: is "
                    "the coordinator running, and is this the lab credential of its router?"
                )
            self.resent += 1
            time.sleep(0.2)

    def _query(self, payload: bytes) -> bytes | None:
        try:
            replies = self.session.get(
                self.keys.lab,
                payload=payload,
                timeout=self.timeout,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
        except zenoh.ZError:
            return None
        return None

    def stream(
        self,
        opening: LabOpen,
        samples: NDArray[np.float64],
        *,
        batch: int,
        seconds_per_sample: float,
        on_reply: Callable[[LabReply], None] | None = None,
        stop_after_batches: int | None = None,
        until_end: bool = False,
    ) -> StreamOutcome:
        """Open (or resume) the stream and send ``samples`` (rows [w, y, u]) in batches of
        ``batch``, paced at ``seconds_per_sample`` (the rig's dt / speed), until the data end
        or the coordinator says stop; then finish it.  ``stop_after_batches``: leave the
        stream open after that many batches (the lab's link or process is gone).
        ``until_end``: go on after a ``decided`` or ``useless`` stop (an ``unsafe`` one
        always stops the test)."""
        out = StreamOutcome(opening.stream_id)
        r = self.request(opening)
        out.replies.append(r)
        seq = r.next_seq
        t0, first = time.monotonic(), seq * batch
        n = samples.shape[0]

        def go_on(r: LabReply) -> bool:
            return r.stop is None or (until_end and r.stop.rule != "unsafe")

        while r.status == "ok" and go_on(r) and seq * batch < n:
            if stop_after_batches is not None and out.sent_batches >= stop_after_batches:
                out.samples, out.resent = r.samples, self.resent
                return out
            start = seq * batch
            chunk = samples[start : start + batch]
            wait = t0 + (start + chunk.shape[0] - first) * seconds_per_sample - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # the rig records in real time (× speed)
            r = self.request(
                LabBatch.pack(
                    credential=self.credential,
                    stream_id=opening.stream_id,
                    seq=seq,
                    start=start,
                    data=chunk,
                )
            )
            out.sent_batches += 1
            out.replies.append(r)
            if on_reply is not None:
                on_reply(r)
            seq = r.next_seq
        fin = self.request(
            LabFinish(credential=self.credential, stream_id=opening.stream_id, batches=seq)
        )
        out.replies.append(fin)
        out.samples = fin.samples
        out.resent = self.resent
        last = fin if fin.stop is not None else r
        out.stop = None if last.stop is None else last.stop.model_dump()
        out.bound = None if r.bound is None else r.bound.model_dump()
        out.test = None if fin.test is None else fin.test.model_dump()
        return out
