"""``GET /campaigns/{id}/live``: the campaign's live tests (docs/live-tests.md), as one JSON
snapshot or, with ``Accept: text/event-stream``, as Server-Sent Events: an ``live`` event with
the whole view at once and after every change of a stream (a batch stored, a stop, a
finish), and a comment every 15 s so that proxies keep the connection."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request, Response
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from ccert.schemas.lab_stream import LiveView

from ..deps import CampaignId, Service, Team
from .errors import AUTH, responses

router = APIRouter(tags=["live tests"])

KEEPALIVE_SECONDS = 15.0
# The event loop polls the view's version rather than a worker thread waiting on it: a
# waiting thread per watcher would exhaust the thread pool (40 threads) and hold a
# disconnected watcher, and the server's shutdown, up to KEEPALIVE_SECONDS.
POLL_SECONDS = 0.2


@router.get(
    "/campaigns/{campaign_id}/live",
    response_model=LiveView,
    responses=responses(*AUTH, 404, 409),
    summary="the campaign's live tests (streamed by labs with ccert lab run): samples, the "
    "bound at every period, the stop rule; Server-Sent Events with Accept: text/event-stream",
)
async def get_live(
    campaign_id: CampaignId, _who: Team, service: Service, request: Request
) -> Response:
    first = await run_in_threadpool(service.live.view, campaign_id)  # 404 / 409 now
    if "text/event-stream" not in request.headers.get("accept", ""):
        return Response(first.model_dump_json(), media_type="application/json")

    async def events() -> AsyncIterator[str]:
        view = first
        while True:
            yield f"event: live\nid: {view.version}\ndata: {view.model_dump_json()}\n\n"
            seen, quiet = view.version, 0.0
            while service.live.version(campaign_id) <= seen:
                if await request.is_disconnected():
                    return
                await asyncio.sleep(POLL_SECONDS)
                quiet += POLL_SECONDS
                if quiet >= KEEPALIVE_SECONDS:
                    yield ": keep-alive\n\n"
                    quiet = 0.0
            view = await run_in_threadpool(service.live.view, campaign_id)

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
