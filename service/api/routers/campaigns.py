"""Campaign endpoints: create, list, status, next test, test results, decisions, certificate."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, Query, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel

from ccert.schemas.api import (
    CampaignCreated,
    CampaignStatus,
    CampaignSummary,
    Decisions,
    NextTest,
)
from ccert.schemas.bounds_upload import BoundsUpload
from ccert.schemas.record_upload import RecordUpload
from ccert.service.campaigns.inputs import is_record_upload

from ..deps import CampaignId, Service, Team
from .errors import AUTH, responses

router = APIRouter(tags=["campaigns"])


CAMPAIGN_BODY = Body(
    description="a campaign/1 spec (schemas/json/campaign.v1.json): plant, "
    "controllers, alpha, strategy, …; or a kcell-campaign/1 document with its "
    "simulated_truth (a parameter box certified by k-cells, Park §2.7.2)",
    examples=[
        {
            "plant": {"type": "tf", "num": [1], "den": [1, 1]},
            "controllers": [{"id": "c0", "system": {"type": "tf", "num": [0.5], "den": [1]}}],
            "alpha": 0.3,
        }
    ],
)


@router.post(
    "/campaigns",
    status_code=201,
    response_model=CampaignCreated,
    responses=responses(400, *AUTH, 413, 422),
    summary="create a campaign in the team token's project (admin: in ?project=NAME, "
    "default 'default'); its precomputation starts at once",
)
def create_campaign(
    spec: Annotated[dict[str, Any], CAMPAIGN_BODY],
    who: Team,
    service: Service,
    project: Annotated[
        str | None,
        Query(max_length=200, description="admin only: the project that owns it"),
    ] = None,
) -> CampaignCreated:
    return service.create_campaign(spec, who.actor, project_id=who.project_scope, project=project)


@router.get(
    "/campaigns",
    response_model=list[CampaignSummary],
    responses=responses(*AUTH),
    summary="list campaigns (a team token: its project's; admin: all)",
)
def list_campaigns(who: Team, service: Service) -> list[CampaignSummary]:
    return service.list_campaigns(who.project_scope)


@router.get(
    "/campaigns/{campaign_id}",
    response_model=CampaignStatus,
    responses=responses(*AUTH, 404),
    summary="status (precomputing | ready | done | failed), counts, band edges and "
    "probe points for building test results",
)
async def get_campaign(campaign_id: CampaignId, _who: Team, service: Service) -> Response:
    # the cached status's JSON as is (a CampaignStatus, serialized once per change), on the
    # event loop when current; building it reads the database, in the threadpool
    body = service.cached_status_json(campaign_id)
    if body is None:
        body = await run_in_threadpool(service.status_json, campaign_id)
    return Response(body, media_type="application/json")


@router.get(
    "/campaigns/{campaign_id}/next",
    response_model=NextTest,
    responses=responses(*AUTH, 404, 409, 503),
    summary="the proposed next test (engine.plan over the stored facts)",
)
def next_test(campaign_id: CampaignId, who: Team, service: Service) -> NextTest:
    return service.next_test(campaign_id, who.actor)


def _inline(model: type[BaseModel]) -> dict[str, Any]:
    """A model's JSON Schema with its $defs inlined (an OpenAPI request body cannot carry
    $defs of its own)."""
    doc = model.model_json_schema()
    defs = doc.pop("$defs", {})

    def walk(x: Any) -> Any:
        if isinstance(x, dict):
            ref = x.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return walk(defs[ref.removeprefix("#/$defs/")])
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    out: dict[str, Any] = walk(doc)
    return out


TESTS_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {"oneOf": [_inline(BoundsUpload), _inline(RecordUpload)]}
            }
        },
    }
}


@router.post(
    "/campaigns/{campaign_id}/tests",
    status_code=201,
    responses={
        200: {
            "description": "the same result or record was uploaded before; the original is returned"
        },
        201: {"description": "bounds recorded (precomputed-bounds body)"},
        202: {
            "description": "raw record stored; its campaign.estimate job "
            "is queued: {test_id, job_id, status: estimating, sha256}"
        },
        **responses(400, *AUTH, 404, 409, 413, 422, 503),
    },
    openapi_extra=TESTS_BODY,
    summary="record a test: precomputed bounds (BoundsUpload, 201) or a raw test "
    "record with its priors (test-upload/1, 202 with the estimate job); idempotent "
    "on the content and on Idempotency-Key",
)
def record_test(
    campaign_id: CampaignId,
    body: Annotated[dict[str, Any], Body()],
    response: Response,
    who: Team,
    service: Service,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> dict[str, Any]:
    if is_record_upload(body):
        out, new = service.upload_record(campaign_id, body, who.actor, idempotency_key)
        response.status_code = 202 if new else 200
        return out
    out, new = service.record_test(campaign_id, body, who.actor, idempotency_key)
    if not new:
        response.status_code = 200
    return out


@router.get(
    "/campaigns/{campaign_id}/tests",
    responses=responses(*AUTH, 404),
    summary="the campaign's tests: controller, sha256, status (estimating | done | "
    "failed), bounds and their kind when done",
)
def list_tests(campaign_id: CampaignId, _who: Team, service: Service) -> dict[str, Any]:
    return service.tests(campaign_id)


@router.get(
    "/campaigns/{campaign_id}/tests/{test_id:path}",
    responses=responses(*AUTH, 404),
    summary="one test (by test id, e.g. T3:C7, or test record id): its estimate, "
    "bounds and kind, warnings, and the estimate job's status and error",
)
def get_test(campaign_id: CampaignId, test_id: str, _who: Team, service: Service) -> dict[str, Any]:
    return service.test(campaign_id, test_id)


@router.get(
    "/campaigns/{campaign_id}/decisions",
    response_model=Decisions,
    responses=responses(*AUTH, 404),
    summary="status and evidence per controller",
)
def decisions(campaign_id: CampaignId, _who: Team, service: Service) -> Decisions:
    return service.decisions(campaign_id)


@router.get(
    "/campaigns/{campaign_id}/cells",
    responses=responses(*AUTH, 404, 409),
    summary="a done k-cell campaign's run: its cells (centre, half side, status, the test "
    "it rests on, ball or chained with its numbers) and its tests",
)
def cells(campaign_id: CampaignId, _who: Team, service: Service) -> dict[str, Any]:
    return service.cells(campaign_id)


@router.get(
    "/campaigns/{campaign_id}/certificate",
    responses=responses(*AUTH, 404, 409, 503),
    summary="the certificate (ccert verify recomputes it); needs every test to be "
    "an uploaded raw record (verify re-runs its estimate) or of kind exact with "
    "evidence.truth; a k-cell campaign's: ccert-kcell-certificate/1",
)
def certificate(campaign_id: CampaignId, who: Team, service: Service) -> dict[str, Any]:
    return service.certificate(campaign_id, who.actor)
