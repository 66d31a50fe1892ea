"""Campaign endpoints: create, list, status, next test, test results, decisions, certificate."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Response
from pydantic import BaseModel

from ccert.service.campaigns import TestResultIn

from ..deps import AnyRole, Service, Team
from .errors import AUTH, responses

router = APIRouter(tags=["campaigns"])


class CampaignCreated(BaseModel):
    id: int
    status: str
    name: str
    controllers: int


class NextTest(BaseModel):
    done: bool
    controller: str | None
    reason: str
    score: int | None
    index: int | None = None
    predicted_b: float | None = None
    ranked: list[dict[str, Any]] | None = None


CAMPAIGN_BODY = Body(description="a campaign/1 spec (schemas/json/campaign.v1.json): plant, "
                     "controllers, alpha, strategy, …",
                     examples=[{"plant": {"type": "tf", "num": [1], "den": [1, 1]},
                                "controllers": [{"id": "c0", "system": {
                                    "type": "tf", "num": [0.5], "den": [1]}}],
                                "alpha": 0.3}])


@router.post("/campaigns", status_code=201, response_model=CampaignCreated,
             responses=responses(400, *AUTH, 413, 422),
             summary="create a campaign; its precomputation starts at once")
def create_campaign(spec: Annotated[dict[str, Any], CAMPAIGN_BODY], who: Team,
                    service: Service) -> CampaignCreated:
    return CampaignCreated(**service.create_campaign(spec, who.actor))


@router.get("/campaigns", responses=responses(*AUTH), summary="list campaigns")
def list_campaigns(_who: AnyRole,
                   service: Service) -> list[dict[str, Any]]:
    return service.list_campaigns()


@router.get("/campaigns/{campaign_id}", responses=responses(*AUTH, 404),
            summary="status (precomputing | ready | done | failed), counts, band edges and "
            "probe points for building test results")
def get_campaign(campaign_id: int, _who: AnyRole,
                 service: Service) -> dict[str, Any]:
    return service.status(campaign_id)


@router.get("/campaigns/{campaign_id}/next", response_model=NextTest,
            responses=responses(*AUTH, 404, 409, 503),
            summary="the proposed next test (engine.plan over the stored facts)")
def next_test(campaign_id: int, who: AnyRole,
              service: Service) -> NextTest:
    return NextTest(**service.next_test(campaign_id, who.actor))


@router.post("/campaigns/{campaign_id}/tests", status_code=201,
             responses={200: {"description": "the same result was uploaded before; the "
                              "original is returned"},
                        **responses(400, *AUTH, 404, 409, 413, 422, 503)},
             summary="record a test result (idempotent on its content and Idempotency-Key)")
def record_test(campaign_id: int, body: TestResultIn, response: Response, who: Team,
                service: Service,
                idempotency_key: Annotated[str | None, Header(max_length=200)] = None
                ) -> dict[str, Any]:
    out, new = service.record_test(campaign_id, body, who.actor,
                                   idempotency_key)
    if not new:
        response.status_code = 200
    return out


@router.get("/campaigns/{campaign_id}/decisions", responses=responses(*AUTH, 404),
            summary="status and evidence per controller")
def decisions(campaign_id: int, _who: AnyRole,
              service: Service) -> dict[str, Any]:
    return service.decisions(campaign_id)


@router.get("/campaigns/{campaign_id}/certificate", responses=responses(*AUTH, 404, 409, 503),
            summary="the certificate (ccert verify recomputes it); needs tests of kind "
            "exact with evidence.truth")
def certificate(campaign_id: int, who: AnyRole,
                service: Service) -> dict[str, Any]:
    return service.certificate(campaign_id, who.actor)
