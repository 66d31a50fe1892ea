"""Request dependencies: the service, and bearer-token auth with roles.

Tokens are looked up by their sha256 (``api_tokens.token_hash``); a revoked or unknown
token is 401, a known token without the needed role 403.  ``admin`` may do everything.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select

from ccert.service.campaigns import CampaignService
from ccert.service.db.models import ApiToken, hash_token

bearer = HTTPBearer(auto_error=False, description="a ccert API token")


@dataclass(frozen=True)
class Principal:
    token_id: int
    role: str
    label: str | None

    @property
    def actor(self) -> str:
        """Who made a change, for the audit log."""
        return f"{self.role}:{self.label or f'token-{self.token_id}'}"


def get_service(request: Request) -> CampaignService:
    return request.app.state.service  # type: ignore[no-any-return]


def _unauthorized(msg: str) -> HTTPException:
    return HTTPException(status_code=401, detail=msg, headers={"WWW-Authenticate": "Bearer"})


def require(*roles: str) -> Callable[..., Principal]:
    """A dependency admitting tokens with one of ``roles`` (and ``admin``)."""
    allowed = set(roles) | {"admin"}

    def dep(
        request: Request, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
    ) -> Principal:
        if cred is None or cred.scheme.lower() != "bearer" or not cred.credentials:
            raise _unauthorized("missing bearer token: send 'Authorization: Bearer <token>'")
        service = get_service(request)
        with service.session_factory() as s:
            row = s.scalars(
                select(ApiToken).where(ApiToken.token_hash == hash_token(cred.credentials))
            ).first()
        if row is None or row.revoked_at is not None:
            raise _unauthorized("unknown or revoked token")
        if row.role not in allowed:
            raise HTTPException(
                status_code=403,
                detail=(
                    f"a {row.role!r} token may not do this; needs role "
                    f"{' or '.join(sorted(allowed))}"
                ),
            )
        return Principal(row.id, row.role, row.label)

    return dep


any_role = require("team", "worker")
team = require("team")
admin = require("admin")

AnyRole = Annotated[Principal, Depends(any_role)]
Team = Annotated[Principal, Depends(team)]
Admin = Annotated[Principal, Depends(admin)]
Service = Annotated[CampaignService, Depends(get_service)]

# Row ids are 32-bit integers on both backends; a larger id is refused (422), not a 500.
MAX_ID = 2**31 - 1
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
