"""The labs' Zenoh endpoint: live-test requests on ``ccert/<deployment>/lab`` answered by
:class:`~ccert.service.campaigns.live.LiveStreams` (ccert.schemas.lab_stream).

The router lets the ``lab`` Zenoh user query only this key (service/zenoh_access.py); each
request carries the lab's API token, which decides which campaigns it may stream to.  Every
answer is a :class:`LabReply`; a refused request gets ``status: error`` with a code
(``malformed`` / ``protocol`` / ``invalid`` / ``unauthorized`` / ``not-found`` /
``conflict`` / ``internal``) and a one-line message, and changes nothing.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Any

import zenoh

from ccert.schemas.lab_stream import LabReply, decode_lab_request
from ccert.schemas.messages import ErrorCode, ErrorInfo, Keys, MessageError, encode

from .errors import BadInput, ComputeFailed, Conflict, NotFound, Unauthenticated

if TYPE_CHECKING:
    from .campaigns.live import LiveStreams
    from .campaigns.service import CampaignService

log = logging.getLogger("ccert.lab")

__all__ = ["LabEndpoint", "answer"]

_CODES: tuple[tuple[type[Exception], ErrorCode], ...] = (
    (Unauthenticated, "unauthorized"),
    (BadInput, "invalid"),
    (NotFound, "not-found"),
    (Conflict, "conflict"),
    (ComputeFailed, "internal"),
)


def answer(svc: CampaignService, streams: LiveStreams, data: bytes | None) -> LabReply:
    """The reply to one lab request's bytes (never raises)."""

    def refuse(code: ErrorCode, message: str, stream_id: str | None = None) -> LabReply:
        return LabReply(
            status="error", stream_id=stream_id, error=ErrorInfo(code=code, message=message)
        )

    try:
        req = decode_lab_request(data)
    except MessageError as exc:
        return refuse(exc.code, str(exc))
    try:
        who = svc.authenticate(req.credential)
        return streams.handle(req, who)
    except Exception as exc:
        for cls, code in _CODES:
            if isinstance(exc, cls):
                return refuse(code, str(exc), req.stream_id)
        log.exception("lab request %s of stream %s failed", req.kind, req.stream_id)
        return refuse("internal", f"{req.kind} failed: {type(exc).__name__}", req.stream_id)


class LabEndpoint:
    """The queryable on ``keys.lab`` over an open session, with its own thread."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, svc: CampaignService, streams: LiveStreams
    ) -> None:
        self.session, self.keys, self.svc, self.streams = session, keys, svc, streams
        self._queryable: Any = None
        self._thread: threading.Thread | None = None

    def start(self) -> LabEndpoint:
        self._queryable = self.session.declare_queryable(
            self.keys.lab, zenoh.handlers.FifoChannel(256), complete=True
        )
        self._thread = threading.Thread(target=self._drain, name="ccert-lab", daemon=True)
        self._thread.start()
        return self

    def _drain(self) -> None:
        assert self._queryable is not None
        handler = self._queryable.handler
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:  # undeclared, or the session closed
                return
            with query:
                data = query.payload.to_bytes() if query.payload is not None else None
                reply = encode(answer(self.svc, self.streams, data))
                try:
                    query.reply(self.keys.lab, reply)
                except zenoh.ZError:  # the lab gave up waiting: it resends, which is safe
                    log.info("a lab reply could not be sent")

    def stop(self) -> None:
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except zenoh.ZError:
                pass
            self._queryable = None
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
