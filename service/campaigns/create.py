"""Campaigns in: validate and store a spec, queue its precomputation; list and status.

Part of :class:`~ccert.service.campaigns.service.CampaignService` (its methods delegate here).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sqlalchemy import func, insert, select
from sqlalchemy.orm import Session, defer

from ccert.schemas.campaign import Campaign as CampaignSpec
from ccert.schemas.documents import (
    SchemaError,
    parse_campaign,
)
from ccert.schemas.kcell import is_kcell_document
from ccert.schemas.lti import STORED, SSSystem, TFSystem, ZPKSystem
from ccert.workers.lti import common_dt

from .. import projects
from ..db.models import (
    DEFAULT_PROJECT_NAME,
    Campaign,
    Controller,
    Decision,
    Estimate,
    Job,
    PlantModel,
    audit,
)
from ..db.session import write_transaction
from ..errors import BadInput, NotFound
from ..job_kinds import (
    KIND_KCELL,
    KIND_PRECOMPUTE,
)
from ..queue import add_queued_job
from . import precompute
from .inputs import (
    MAX_CONTROLLERS,
    MAX_NAME,
    reject_nonfinite,
)

if TYPE_CHECKING:
    from .service import CampaignService


def create_campaign(
    svc: CampaignService,
    data: Any,
    actor: str,
    *,
    project_id: int | None = None,
    project: str | None = None,
) -> dict[str, Any]:
    """Validate a campaign spec, store it and queue its precomputation (one transaction).

    Its project: ``project_id`` (a team token's own), else the one named ``project``
    (admin; unknown: :class:`BadInput`), else ``default``."""
    if project_id is not None and project is not None:
        raise BadInput(
            "project: a team token's campaigns belong to its own project; only an admin "
            "token may name one"
        )
    if project is not None:
        projects.check_name(project)
    if is_kcell_document(data):
        from .kcell import create_kcell_campaign

        return create_kcell_campaign(svc, data, actor, project_id=project_id, project=project)
    reject_nonfinite(data, "campaign")
    try:
        spec = parse_campaign(data, "campaign")
    except SchemaError as exc:
        raise BadInput(str(exc)) from None
    plant = spec.plant
    assert isinstance(plant, SSSystem | TFSystem | ZPKSystem)
    entries = spec.controller_entries()
    if len(entries) > MAX_CONTROLLERS:
        raise BadInput(
            f"campaign: controllers: {len(entries)} controllers, at most {MAX_CONTROLLERS} allowed"
        )
    name = spec.name or "campaign"
    if len(name) > MAX_NAME:
        raise BadInput(f"campaign: name: longer than {MAX_NAME} characters")
    long = next((e.id for e in entries if len(e.id) > MAX_NAME), None)
    if long is not None:
        raise BadInput(
            f"campaign: controllers: id {long[:40]!r}… is longer than {MAX_NAME} characters"
        )
    P_hat = plant.to_state_space()
    ctrls = [e.system.to_state_space() for e in entries]
    try:
        common_dt(P_hat, *ctrls)
    except ValueError as exc:
        raise BadInput(f"campaign: {exc}") from None
    p, m = P_hat.n_outputs, P_hat.n_inputs
    if (ctrls[0].n_outputs, ctrls[0].n_inputs) != (m, p):
        raise BadInput(
            f"campaign: controllers are {ctrls[0].n_outputs}x"
            f"{ctrls[0].n_inputs}, the {p}x{m} plant needs {m}x{p}"
        )
    stored_spec = spec.model_dump(mode="json")
    with write_transaction(svc._sf) as s:
        c, project = add_campaign_row(
            s, project_id=project_id, project=project, name=name, spec=spec, stored=stored_spec
        )
        # one executemany INSERT, not 20,000 ORM objects through the unit of work (3 s of a
        # large campaign's POST); the rows are read back as needed
        s.execute(
            insert(Controller),
            [
                {
                    "campaign_id": c.id,
                    "name": e.id,
                    "index": k,
                    "system": e.system.model_dump(mode="json"),
                }
                for k, e in enumerate(entries)
            ],
        )
        layout = {
            k: v
            for k, v in (
                ("chunk_entries", svc.chunk_entries),
                ("margin_block", svc.margin_block),
            )
            if v is not None
        }
        job = Job(
            kind=KIND_PRECOMPUTE,
            status="queued",
            priority=10,
            payload={
                "campaign_id": c.id,
                "spec": stored_spec,
                "n_bands": svc.n_bands,
                **layout,
            },
            dedup_key=f"campaign:{c.id}:precompute",
            campaign_id=c.id,
            max_attempts=2,
        )
        audit(
            s,
            actor=actor,
            action="campaign.create",
            entity="campaign",
            entity_id=c.id,
            after={
                "name": name,
                "controllers": len(entries),
                "alpha": spec.alpha,
                "strategy": spec.strategy,
                "state": "precomputing",
                "project": project,
            },
        )
        add_queued_job(s, job, actor)
        cid = c.id
    svc.executor.notify()
    return {
        "id": cid,
        "status": "precomputing",
        "name": name,
        "controllers": len(entries),
        "project": project,
    }


def add_campaign_row(
    s: Session,
    *,
    project_id: int | None,
    project: str | None,
    name: str,
    spec: CampaignSpec,
    stored: dict[str, Any],
) -> tuple[Campaign, str | None]:
    """A new ``precomputing`` campaign with its plant model, flushed, in the caller's
    transaction: of project ``project_id``, else of the one named ``project``, else of
    ``default``.  ``stored`` is the document kept as its spec.  Returns the row and the
    project's name."""
    if project_id is None:
        project = project if project is not None else DEFAULT_PROJECT_NAME
        project_id = projects.project_id(s, project)
    elif project is None:
        project = projects.project_names(s, {project_id}).get(project_id)
    c = Campaign(
        project_id=project_id,
        name=name,
        state="precomputing",
        alpha=spec.alpha,
        strategy=spec.strategy,
        spec=stored,
    )
    s.add(c)
    s.flush()
    s.add(PlantModel(campaign_id=c.id, name="model", system=spec.plant.model_dump(mode="json")))
    return c, project


def list_campaigns(svc: CampaignService, project_id: int | None = None) -> list[dict[str, Any]]:
    """The campaigns of project ``project_id`` (None: all), oldest first."""
    with svc._sf() as s:
        q = select(Campaign).options(defer(Campaign.spec)).order_by(Campaign.id)
        if project_id is not None:
            q = q.where(Campaign.project_id == project_id)
        rows = s.scalars(q).all()
        names = projects.project_names(s, {c.project_id for c in rows})
        return [
            {
                "id": c.id,
                "name": c.name,
                "project": names.get(c.project_id),
                "status": c.state,
                "alpha": c.alpha,
                "strategy": c.strategy,
            }
            for c in rows
        ]


def campaign_project(svc: CampaignService, campaign_id: int) -> int | None:
    """The id of the project that owns campaign ``campaign_id`` (None: no such campaign)."""
    with svc._sf() as s:
        return s.scalar(select(Campaign.project_id).where(Campaign.id == campaign_id))


def get_campaign(svc: CampaignService, s: Session, campaign_id: int) -> Campaign:
    """The campaign row; its spec (every controller system: 2.8 MB of JSON for 20,000
    controllers, 0.7 s to parse) is loaded only if read (each GET /next writes the state)."""
    c = s.get(Campaign, campaign_id, options=[defer(Campaign.spec)])
    if c is None:
        raise NotFound(f"campaign {campaign_id} does not exist")
    return c


def campaign_levels(svc: CampaignService, c: Campaign) -> tuple[float, float, bool, bool]:
    """(certify level, reject level, accept_asserted_bounds, is a k-cell campaign) of a
    campaign row, from memory after the first time (the spec never changes; validating a
    20,000-controller one takes a second)."""
    levels = svc._levels.get(c.id)
    if levels is None:
        doc = c.spec
        is_kcell = is_kcell_document(doc)
        spec = CampaignSpec.model_validate(doc["campaign"] if is_kcell else doc, context=STORED)
        levels = svc._levels[c.id] = (
            spec.certify_level,
            spec.reject_level,
            spec.accept_asserted_bounds,
            is_kcell,
        )
    return levels


def status(svc: CampaignService, campaign_id: int) -> dict[str, Any]:
    svc.replanner.settle(campaign_id)  # include the decisions of committed estimates
    with svc._sf() as s:
        # the spec (all controller systems) is loaded only the first time: its levels are
        # cached, the spec never changes
        c = s.get(Campaign, campaign_id, options=[defer(Campaign.spec)])
        if c is None:
            raise NotFound(f"campaign {campaign_id} does not exist")
        n = (
            s.scalar(
                select(func.count()).select_from(Controller).where(Controller.campaign_id == c.id)
            )
            or 0
        )
        dec = dict(
            s.execute(
                select(Decision.outcome, func.count())
                .where(Decision.campaign_id == c.id)
                .group_by(Decision.outcome)
            ).all()
        )
        tests = (
            s.scalar(select(func.count()).select_from(Estimate).where(Estimate.campaign_id == c.id))
            or 0
        )
        jobs = dict(
            s.execute(
                select(Job.status, func.count()).where(Job.campaign_id == c.id).group_by(Job.status)
            ).all()
        )
        pre = s.scalars(
            select(Job)
            .where(Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE)
            .options(defer(Job.payload))
        ).first()  # the payload is the spec
        progress = precompute.precompute_progress(s, c) if pre is not None else {}
        ids = list(
            s.scalars(
                select(Controller.name)
                .where(Controller.campaign_id == c.id)
                .order_by(Controller.index)
            )
        )
        completed_by: dict[str, dict[str, int]] = {}
        for owner, kind, cnt in s.execute(
            select(Job.lease_owner, Job.kind, func.count())
            .where(Job.campaign_id == c.id, Job.status == "done")
            .group_by(Job.lease_owner, Job.kind)
        ).all():
            completed_by.setdefault(str(owner), {})[str(kind)] = int(cnt)
        certified, rejected = int(dec.get("certified", 0)), int(dec.get("rejected", 0))
        out: dict[str, Any] = {
            "id": c.id,
            "name": c.name,
            "status": c.state,
            "alpha": c.alpha,
            "strategy": c.strategy,
            "certify_level": None,
            "reject_level": None,
            "counts": {
                "controllers": int(n),
                "tests": int(tests),
                "certified": certified,
                "rejected": rejected,
                "undecided": int(n) - certified - rejected,
            },
            "jobs": {str(k): int(v) for k, v in jobs.items()},
            "completed_by": completed_by,
            "precompute": None
            if pre is None
            else {
                "status": pre.status,
                "attempts": pre.attempts,
                "lease_losses": pre.lease_losses,
                "error": pre.last_error,
                **progress,
            },
            "controller_ids": ids,
            "band_edges": None,
            "points": None,
            "scaling": None,
        }
        levels = campaign_levels(svc, c)
        out["certify_level"], out["reject_level"], out["accept_asserted_bounds"] = levels[:3]
        if levels[3]:  # a k-cell campaign: its one job is its precomputation and run
            from .kcell import status_of

            job = s.scalars(
                select(Job).where(Job.campaign_id == c.id, Job.kind == KIND_KCELL)
            ).first()
            if job is not None:
                out["precompute"] = {
                    "status": job.status,
                    "attempts": job.attempts,
                    "lease_losses": job.lease_losses,
                    "error": job.last_error,
                }
            out["kcell"] = status_of(s, c)
        if pre is not None and pre.status == "done" and pre.result is not None:
            out["band_edges"] = pre.result["band_edges"]
            out["points"] = pre.result["points"]
            out["scaling"] = {
                "W_i": pre.result["W_i"],
                "W_o": pre.result["W_o"],
                "how": pre.result["scaling"],
            }
        return out
