"""Request dependencies: the service, and bearer-token auth with roles and projects.

Tokens are looked up by their sha256 (``api_tokens.token_hash``,
:func:`ccert.service.tokens.authenticate`); an unknown, revoked or expired token is 401, a
valid token without the needed role 403.  ``admin`` may do everything.

**Project scope, in one place.**  The same dependency confines every route with a
``{campaign_id}`` path parameter: unless the token is admin, the campaign must belong to
the token's project, otherwise the answer is the 404 of a campaign that does not exist
(not 403: another project's campaign ids are not revealed).  A new campaign route is
covered without doing anything; tests/service/test_api_roles.py checks every route of the
app's route table.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import Field, TypeAdapter, ValidationError

from ccert.service.campaigns import CampaignService
from ccert.service.errors import Unauthenticated

bearer = HTTPBearer(auto_error=False, description="a ccert API token")


@dataclass(frozen=True)
class Principal:
    token_id: int
    role: str
    label: str | None
    project_id: int | None = None  # team tokens: their project; admin, worker: none

    @property
    def actor(self) -> str:
        """Who made a change, for the audit log."""
        return f"{self.role}:{self.label or f'token-{self.token_id}'}"

    @property
    def project_scope(self) -> int | None:
        """The project whose campaigns and jobs this token may see; None: all of them
        (admin; a worker token on the job and worker lists, the only lists it may read)."""
        return self.project_id if self.role == "team" else None


def get_service(request: Request) -> CampaignService:
    return request.app.state.service  # type: ignore[no-any-return]


async def service_dependency(request: Request) -> CampaignService:
    # async: FastAPI runs a sync dependency in a worker thread, a hop per request
    return get_service(request)


def _unauthorized(msg: str) -> HTTPException:
    return HTTPException(status_code=401, detail=msg, headers={"WWW-Authenticate": "Bearer"})


def require(*roles: str) -> Callable[..., Awaitable[Principal]]:
    """A dependency admitting tokens with one of ``roles`` (and ``admin``)."""
    allowed = set(roles) | {"admin"}

    async def dep(
        request: Request, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
    ) -> Principal:
        # async, with the database only off the event loop: a token and a campaign owner
        # known in memory are checked here, without the worker-thread hop a sync dependency
        # costs every request; a miss is looked up in the threadpool
        if cred is None or cred.scheme.lower() != "bearer" or not cred.credentials:
            raise _unauthorized("missing bearer token: send 'Authorization: Bearer <token>'")
        service = get_service(request)
        who = service.cached_identity(cred.credentials)
        if who is None:
            try:
                who = await run_in_threadpool(service.authenticate, cred.credentials)
            except Unauthenticated as exc:
                raise _unauthorized(exc.message) from None
        if who.role not in allowed:
            raise HTTPException(
                status_code=403,
                detail=(
                    f"a {who.role!r} token may not do this; needs role "
                    f"{' or '.join(sorted(allowed))}"
                ),
            )
        principal = Principal(who.token_id, who.role, who.label, who.project_id)
        if principal.role != "admin":  # deny by default: only admin crosses projects
            cid = _path_campaign_id(request)
            if cid is not None:  # NotFound: 404
                if service.owner_known(cid):
                    service.check_campaign_project(cid, principal.project_id)
                else:
                    await run_in_threadpool(
                        service.check_campaign_project, cid, principal.project_id
                    )
        return principal

    return dep


# Row ids are 32-bit integers on both backends; a larger id is refused (422), not a 500.
MAX_ID = 2**31 - 1
_CAMPAIGN_ID: TypeAdapter[int] = TypeAdapter(Annotated[int, Field(ge=1, le=MAX_ID)])


def _path_campaign_id(request: Request) -> int | None:
    """The request's ``{campaign_id}`` path parameter, validated as the routes validate it;
    None if the route has none, or it is invalid (the route's validation answers 422)."""
    raw = request.path_params.get("campaign_id")
    if raw is None:
        return None
    try:
        return _CAMPAIGN_ID.validate_python(raw)
    except ValidationError:
        return None


any_role = require("team", "worker")
team = require("team")
admin = require("admin")

AnyRole = Annotated[Principal, Depends(any_role)]
Team = Annotated[Principal, Depends(team)]
Admin = Annotated[Principal, Depends(admin)]
Service = Annotated[CampaignService, Depends(service_dependency)]

CampaignId = Annotated[int, Path(ge=1, le=MAX_ID, description="a campaign id")]


def no_unknown_query(request: Request) -> None:
    """422 for a query parameter the route does not declare: a misspelt filter
    (``/jobs?campain=3``) must not silently return everything."""
    route = request.scope.get("route")
    dependant = getattr(route, "dependant", None)
    if dependant is None or not request.query_params:
        return
    known: set[str] = set()
    stack = [dependant]
    while stack:  # the route's own parameters and those of its dependencies
        d = stack.pop()
        known |= {p.alias for p in d.query_params}
        stack.extend(d.dependencies)
    unknown = sorted(set(request.query_params.keys()) - known)
    if unknown:
        raise HTTPException(
            status_code=422,
            detail=(
                f"unknown query parameter(s): {', '.join(repr(k) for k in unknown)}; this "
                f"endpoint takes {', '.join(sorted(known)) or 'none'}"
            ),
        )
