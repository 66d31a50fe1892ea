"""``create_app(settings) -> FastAPI``: the coordinator's HTTP API, versioned under /api/v1.

The lifespan opens the database and refuses to start unless it is at the Alembic head
(``ensure_migrated``), stores the bootstrap admin token, and in embedded mode starts the
in-process executor of campaign jobs.  Errors are JSON ``{"error": "<one line>"}``:
400 malformed JSON, 401/403 auth, 404 unknown, 409 wrong state, 413 body too large,
422 invalid content (naming the field), 503 a computation failed; never a traceback.
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from ccert.service.campaigns import CampaignService
from ccert.service.db.session import (
    DatabaseError,
    ensure_migrated,
    make_engine,
    make_session_factory,
)
from ccert.service.errors import (
    BadInput,
    ComputeFailed,
    Conflict,
    NotFound,
    ServiceError,
    Unauthenticated,
)
from ccert.service.queue import JobQueue
from ccert.service.settings import Settings

from .deps import no_unknown_query
from .routers import campaigns, health, inspection, live, reports, tokens

log = logging.getLogger("ccert.api")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class BodyTooLarge(Exception):
    def __init__(self, limit: int) -> None:
        super().__init__(f"request body exceeds the limit of {limit} bytes")
        self.limit = limit


class BodyLimit:
    """413 for a body over the limit, before the app sees any of it.

    A declared Content-Length over the limit is refused at once.  A body without one
    (``Transfer-Encoding: chunked``) is read here, at most ``limit`` bytes of it, and refused
    with 413 the moment it passes the limit; a body within it is handed to the app in one
    piece.  (Cutting the stream off inside the app would surface as the framework's generic
    400 "error parsing the body".)"""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    def _too_large(self) -> JSONResponse:
        return JSONResponse(
            status_code=413,
            content={"error": f"request body exceeds the limit of {self.limit} bytes"},
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared: int | None = None
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    declared = int(v)
                except ValueError:
                    declared = -1
                if declared > self.limit or declared < 0:
                    resp = (
                        self._too_large()
                        if declared > 0
                        else JSONResponse(
                            status_code=400, content={"error": "invalid Content-Length"}
                        )
                    )
                    await resp(scope, receive, send)
                    return
        if declared is None:  # chunked (or no body): read it here, within the limit
            chunks: list[bytes] = []
            seen = 0
            last: Message | None = None
            while True:
                msg = await receive()
                if msg["type"] != "http.request":  # the client went away
                    last = msg
                    break
                body = msg.get("body", b"")
                seen += len(body)
                if seen > self.limit:
                    await self._too_large()(scope, receive, send)
                    return
                chunks.append(body)
                if not msg.get("more_body", False):
                    break
            first: Message = last or {
                "type": "http.request",
                "body": b"".join(chunks),
                "more_body": False,
            }
            replayed = False

            async def replay() -> Message:
                nonlocal replayed
                if not replayed:
                    replayed = True
                    return first
                return await receive()

            await self.app(scope, replay, send)
            return
        seen_declared = 0

        async def counted() -> Message:
            nonlocal seen_declared
            msg = await receive()
            if msg["type"] == "http.request":
                seen_declared += len(msg.get("body", b""))
                if seen_declared > self.limit:  # more than declared: the server cuts it
                    raise BodyTooLarge(self.limit)
            return msg

        await self.app(scope, counted, send)


# the service's refusals as HTTP statuses (the service layer knows nothing of HTTP)
_HTTP_STATUS: dict[type[ServiceError], int] = {
    BadInput: 422,
    NotFound: 404,
    Conflict: 409,
    ComputeFailed: 503,
    Unauthenticated: 401,
}


def _one_line(errors: list[dict[str, Any]]) -> str:
    first = errors[0]
    loc = ".".join(str(x) for x in first.get("loc", ()) if x != "body")
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{loc + ': ' if loc else ''}{first.get('msg', 'invalid')}{more}"


def _start_workers(settings: Settings, service: CampaignService) -> Any:
    """The in-process Zenoh router + Dispatcher and the local worker processes (spawned
    before the session is opened; no fork of this process)."""
    from ccert.schemas.messages import Keys
    from ccert.service.executor import CampaignJobQueue
    from ccert.service.lab_transport import LabEndpoint
    from ccert.service.zenoh_transport import LocalWorkers

    def path(p: Any) -> str | None:
        return None if p is None else str(p)

    workers = LocalWorkers(
        settings.zenoh_listen,
        CampaignJobQueue(service),
        Keys(settings.deployment),
        n_workers=settings.workers,
        store_result=service.store_worker_result,
        lease_seconds=settings.worker_lease_seconds,
        log_dir=path(settings.worker_log_dir),
        connect=settings.zenoh_connect,
        zenoh_config=path(settings.zenoh_config),
        worker_config=path(settings.worker_zenoh_config),
        reap_interval=min(5.0, settings.worker_lease_seconds / 3),
        # live tests streamed by labs (ccert lab run) on the same session
        endpoints=[
            lambda session: LabEndpoint(
                session, Keys(settings.deployment), service, service.live
            ).start()
        ],
    )
    for wid in workers.worker_ids:  # leases held by this coordinator's previous workers
        JobQueue(service.session_factory).revoke_worker(wid, "coordinator restarted")
    return workers.start()


def _allowed_methods(app: FastAPI, request: Request) -> list[str]:
    """Every method some route serves at the request's path (for a 405's Allow header)."""
    methods: set[str] = set()
    for route in app.router.routes:
        match, _child = route.matches(request.scope)
        if match != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings.from_env()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.database_url is None:
            settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(settings.url)
        try:
            try:
                ensure_migrated(engine)  # refuses an empty or outdated database
            except DatabaseError as exc:
                app.state.startup_error = str(exc)
                log.error("refusing to start: %s", exc)
                raise
            sf = make_session_factory(engine)
            # with Zenoh workers the precompute jobs are theirs: no embedded background thread
            service = CampaignService(
                sf,
                n_bands=settings.n_bands,
                background=not settings.zenoh,
                signing_key=settings.signing_key_file,
            )
            if settings.admin_token:
                service.ensure_token(settings.admin_token, "admin", "bootstrap")
            app.state.service = service
            app.state.settings = settings
            app.state.workers = None
            if settings.embedded:
                # leases of a previous coordinator process go back to the queue at once
                JobQueue(sf).revoke_worker("embedded", "coordinator restarted")
                service.executor.start()
            service.replanner.start()
            # what start-up made (modules, the app, its routes) lives as long as the process:
            # out of the collector's generations, so collections during requests stop
            # re-scanning it (the tail of GET latencies under load)
            gc.freeze()
            try:
                if settings.zenoh:
                    try:
                        app.state.workers = _start_workers(settings, service)
                    except Exception as exc:  # e.g. the Zenoh port is taken: say so, in one line
                        app.state.startup_error = (
                            f"Zenoh: {type(exc).__name__}: {str(exc).split(' at /')[0]}"
                        )
                        log.error("refusing to start: %s", app.state.startup_error)
                        raise
                yield
            finally:
                if app.state.workers is not None:
                    app.state.workers.stop()
                service.replanner.stop()
                service.executor.stop()
        finally:
            engine.dispose()

    app = FastAPI(
        title="ccert coordinator",
        version="1",
        description="Certification campaigns: create a campaign, follow the proposed next "
        "test, upload test results, read decisions and the certificate. Every endpoint "
        "except /healthz needs `Authorization: Bearer <token>` (roles team, worker, admin).",
        lifespan=lifespan,
    )

    @app.exception_handler(ServiceError)
    async def _service_error(_r: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse(
            status_code=_HTTP_STATUS.get(type(exc), 400), content={"error": exc.message}
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(_r: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        if errors and errors[0].get("type") == "json_invalid":
            return JSONResponse(
                status_code=400,
                content={
                    "error": f"malformed JSON: {errors[0].get('ctx', {}).get('error', 'invalid')}"
                },
            )
        return JSONResponse(
            status_code=422,
            content={
                "error": _one_line(errors),
                "detail": jsonable_encoder(
                    [{k: e[k] for k in ("type", "loc", "msg") if k in e} for e in errors]
                ),
            },
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(r: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            # Starlette's Allow names only the first route matching the path; list them all
            headers["Allow"] = ", ".join(_allowed_methods(app, r))
        return JSONResponse(
            status_code=exc.status_code, content={"error": str(exc.detail)}, headers=headers or None
        )

    @app.exception_handler(BodyTooLarge)
    async def _too_large(_r: Request, exc: BodyTooLarge) -> JSONResponse:
        return JSONResponse(status_code=413, content={"error": str(exc)})

    @app.exception_handler(OperationalError)
    async def _db_down(_r: Request, exc: OperationalError) -> JSONResponse:
        # the database is unreachable or restarting (the pool reconnects by pre-ping):
        # nothing was committed, the client should retry
        log.warning("database unavailable: %s", str(exc).splitlines()[0])
        return JSONResponse(
            status_code=503,
            headers={"Retry-After": "2"},
            content={"error": "database unavailable; nothing was changed, retry shortly"},
        )

    @app.exception_handler(Exception)
    async def _internal(_r: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error", exc_info=exc)
        return JSONResponse(
            status_code=500,
            content={"error": f"internal error ({type(exc).__name__}); see the coordinator log"},
        )

    strict_query = [Depends(no_unknown_query)]
    app.include_router(health.router, dependencies=strict_query)
    app.include_router(campaigns.router, prefix="/api/v1", dependencies=strict_query)
    app.include_router(tokens.router, prefix="/api/v1", dependencies=strict_query)
    app.include_router(inspection.router, prefix="/api/v1", dependencies=strict_query)
    app.include_router(reports.router, prefix="/api/v1", dependencies=strict_query)
    app.include_router(live.router, prefix="/api/v1", dependencies=strict_query)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    from .dashboard import mount_dashboard

    mount_dashboard(app)  # the static dashboard at / (its data calls carry the token)
    return app
