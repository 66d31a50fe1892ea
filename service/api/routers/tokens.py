"""``POST /tokens`` (admin): create an API token for a role."""

from __future__ import annotations

from fastapi import APIRouter

from ccert.schemas.api import TokenCreate, TokenCreated

from ..deps import Admin, Service
from .errors import AUTH, responses

router = APIRouter(tags=["tokens"])


@router.post(
    "/tokens",
    status_code=201,
    response_model=TokenCreated,
    responses=responses(400, *AUTH, 413, 422),
    summary="create an API token (admin)",
)
def create_token(body: TokenCreate, who: Admin, service: Service) -> TokenCreated:
    return service.create_token(body.role, body.label, who.actor)
