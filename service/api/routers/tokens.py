"""``POST /tokens`` (admin): create an API token for a role."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field

from ccert.schemas.api import TokenCreated

from ..deps import Admin, Service
from .errors import AUTH, responses

router = APIRouter(tags=["tokens"])


class TokenIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    role: Literal["team", "worker", "admin"]
    label: str | None = Field(default=None, max_length=200)


@router.post(
    "/tokens",
    status_code=201,
    response_model=TokenCreated,
    responses=responses(400, *AUTH, 413, 422),
    summary="create an API token (admin)",
)
def create_token(body: TokenIn, who: Admin, service: Service) -> TokenCreated:
    return TokenCreated(**service.create_token(body.role, body.label, who.actor))
