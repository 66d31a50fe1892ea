"""``GET /healthz``: liveness, without a token."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="liveness (no token needed)")
async def healthz() -> dict[str, Any]:
    return {"ok": True}  # async: nothing here blocks, and no threadpool hop per probe
