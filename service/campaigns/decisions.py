"""Decisions: the engine's plan over the stored facts, the exact facts it asks for as jobs,
the next test, the persisted decisions and the certificate.

Part of :class:`~ccert.service.campaigns.service.CampaignService` (its methods delegate here).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import event, select

from ccert.schemas.bound_kind import kind_label
from ccert.schemas.documents import (
    parse_system,
)

from ..db.models import (
    Controller,
    Decision,
    Estimate,
    Job,
    TestRecord,
    audit,
)
from ..db.session import write_transaction
from ..encoding import enc, jsonable
from ..engine import Plan, plan
from ..errors import ComputeFailed, Conflict
from ..job_kinds import (
    KIND_ESTIMATE,
    KIND_EXACT_GAP,
    KIND_KAPPA_BANDS,
)
from ..planning import proposal_design
from ..queue import add_queued_job
from . import create, kcell, precompute, records
from .prepared import (
    Loaded,
    Prepared,
)

if TYPE_CHECKING:
    from .service import CampaignService


def fact_jobs(svc: CampaignService, p: Prepared, pl: Plan, loaded: Loaded) -> list[Job]:
    by_test = {t.test_id: t for t in loaded.tests}
    common = {"campaign_id": p.campaign_id, "W_i": p.W_i, "W_o": p.W_o}
    out = []
    for i, j in pl.need_exact_gaps:
        out.append(
            Job(
                kind=KIND_EXACT_GAP,
                priority=20,
                payload={**common, "i": i, "j": j, "a": p.systems[i], "b": p.systems[j]},
                dedup_key=f"campaign:{p.campaign_id}:gap:{i}:{j}",
            )
        )
    for tid, j in pl.need_kappa_bands:
        i = by_test[tid].controller
        out.append(
            Job(
                kind=KIND_KAPPA_BANDS,
                priority=20,
                payload={
                    **common,
                    "test_id": tid,
                    "i": i,
                    "j": j,
                    "a": p.systems[i],
                    "b": p.systems[j],
                    "band_edges": [enc(float(x)) for x in p.band_edges],
                },
                dedup_key=f"campaign:{p.campaign_id}:kappa:{tid}:{j}",
            )
        )
    return out


def enqueue(svc: CampaignService, jobs: list[Job], actor: str) -> list[int]:
    ids: list[int] = []
    with write_transaction(svc._sf) as s:
        for job in jobs:
            found = s.scalars(select(Job).where(Job.dedup_key == job.dedup_key)).first()
            if found is not None:
                if found.status == "failed":
                    raise ComputeFailed(f"computation {job.dedup_key} failed: {found.last_error}")
                ids.append(found.id)
                continue
            job.campaign_id, job.max_attempts = job.payload["campaign_id"], 3
            ids.append(add_queued_job(s, job, actor))
    return ids


def plan_campaign(svc: CampaignService, campaign_id: int, actor: str) -> tuple[Loaded, Plan]:
    """Plan over the stored facts, computing the exact facts it asks for, then store the
    decisions it proves.  Estimates of uploaded records still queued or running are
    waited for first (run here unless a worker has claimed them)."""
    records.await_estimates(svc, campaign_id)
    with svc._lock(campaign_id):
        for _round in range(100):
            loaded = precompute.load(svc, campaign_id)
            pl = plan(loaded.facts())
            if not (pl.need_exact_gaps or pl.need_kappa_bands):
                break
            ids = enqueue(svc, fact_jobs(svc, loaded.prepared, pl, loaded), actor)
            svc.executor.notify()
            svc.executor.wait(ids)
        else:  # pragma: no cover - the engine asks for finitely many facts
            raise ComputeFailed("planning did not converge")
        persist(svc, loaded, pl, actor)
        return loaded, pl


def persist(svc: CampaignService, loaded: Loaded, pl: Plan, actor: str) -> None:
    p = loaded.prepared
    tested = {t.controller for t in loaded.tests}
    with write_transaction(svc._sf) as s:
        c = create.get_campaign(svc, s, p.campaign_id)
        have = set(
            s.scalars(select(Decision.controller_id).where(Decision.campaign_id == p.campaign_id))
        )
        # only the rows whose status may change (not the whole set: a plan of a
        # 20,000-controller campaign would load 20,000 ORM rows per GET /next)
        new = {p.db_ids[j] for j in pl.decisions if p.db_ids[j] not in have}
        touched = new | {p.db_ids[j] for j in tested}
        rows = select(Controller).where(Controller.campaign_id == p.campaign_id)
        if len(touched) <= 2000:  # beyond, one scan beats a huge IN list
            rows = rows.where(Controller.id.in_(touched))
        ctrl = {x.id: x for x in s.scalars(rows)} if touched else {}
        for j, d in sorted(pl.decisions.items()):
            db_id = p.db_ids[j]
            if db_id in have:
                continue
            ev = {
                "tests": list(d.tests),
                "inequality": d.inequality,
                "bound": d.bound_kind,
                **jsonable(d.evidence),
            }
            s.add(
                Decision(
                    campaign_id=p.campaign_id,
                    controller_id=db_id,
                    outcome=d.status,
                    alpha=p.spec.alpha,
                    evidence=ev,
                )
            )
            audit(
                s,
                actor=actor,
                action="decision.create",
                entity="controller",
                entity_id=db_id,
                before={"status": ctrl[db_id].status},
                after={"status": d.status, "tests": list(d.tests)},
            )
            ctrl[db_id].status = d.status
        for j in tested:
            row = ctrl[p.db_ids[j]]
            if row.status == "undecided":
                row.status = "tested"
        state = "done" if pl.done else "ready"
        if c.state != state:
            audit(
                s,
                actor=actor,
                action=f"campaign.{state}",
                entity="campaign",
                entity_id=c.id,
                before={"state": c.state},
                after={"state": state},
            )
            c.state = state
            if state == "done":
                # its prepared data (tables, bases) is not needed any more: free it once
                # this commits, so that a long-running coordinator does not keep every
                # finished campaign until the byte budget evicts it
                cid = c.id
                event.listen(s, "after_commit", lambda _s: svc.forget(cid), once=True)


def next_out(svc: CampaignService, loaded: Loaded, pl: Plan) -> dict[str, Any]:
    if not pl.proposals:
        return {
            "done": True,
            "controller": None,
            "reason": "no undecided candidate with b(P̂,C) above the certify level remains",
            "score": None,
        }
    ids = loaded.prepared.ids
    top = pl.proposals[0]
    key = (loaded.prepared.campaign_id, top.controller)
    design = svc._designs.get(key)
    if design is None:
        design = svc._designs[key] = proposal_design(loaded.prepared, top.controller)
    return {
        "done": False,
        "controller": ids[top.controller],
        "index": top.controller,
        "reason": top.reason,
        "score": top.score,
        "predicted_b": top.predicted_b,
        "test_design": design,
        "ranked": [
            {"controller": ids[q.controller], "score": q.score, "predicted_b": q.predicted_b}
            for q in pl.proposals[:10]
        ],
    }


def next_test(svc: CampaignService, campaign_id: int, actor: str) -> dict[str, Any]:
    loaded, pl = plan_campaign(svc, campaign_id, actor)
    return next_out(svc, loaded, pl)


def decisions(svc: CampaignService, campaign_id: int) -> dict[str, Any]:
    svc.replanner.settle(campaign_id)  # include the decisions of committed estimates
    if kcell.is_kcell_campaign(svc, campaign_id):  # a query, not the spec
        raise kcell.not_finite(campaign_id)
    with svc._sf() as s:
        c = create.get_campaign(svc, s, campaign_id)
        rows = s.execute(
            select(Controller.name, Controller.status, Decision.outcome, Decision.evidence)
            .join(Decision, Decision.controller_id == Controller.id, isouter=True)
            .where(Controller.campaign_id == c.id)
            .order_by(Controller.index)
        ).all()
    out = []
    counts = {"certified": 0, "rejected": 0, "undecided": 0}
    for name, status, outcome, ev in rows:
        counts[outcome or "undecided"] += 1
        out.append(
            {
                "controller": name,
                "status": status,
                "outcome": outcome,
                "tests": None if ev is None else ev.get("tests"),
                "inequality": None if ev is None else ev.get("inequality"),
                "bound": None if ev is None else ev.get("bound"),
                "bound_label": None if ev is None else kind_label(ev.get("bound")),
                "evidence": ev,
            }
        )
    return {"campaign": campaign_id, "counts": counts, "controllers": out}


def certificate(svc: CampaignService, campaign_id: int, actor: str) -> dict[str, Any]:
    """The certificate of the stored facts (``service.certificate`` format).

    Every test must have a derivation the verifier can recompute: kind ``exact`` with
    the simulated truth in ``evidence.truth`` (the same truth for all such tests), or an
    uploaded raw record (its canonical record and priors go into the certificate, and
    ``ccert verify`` re-runs the estimate).  Asserted bounds (precomputed, uploaded without
    a record) have no verifiable derivation: a campaign with any is refused (409, naming
    them)."""
    from ccert.workers.margin import diag_scaling

    from ..certificate import build_certificate, record_derivation
    from ..offline import CampaignRun

    loaded, pl = plan_campaign(svc, campaign_id, actor)
    if not loaded.tests:
        raise Conflict(f"campaign {campaign_id} has no tests yet: nothing to certify")
    asserted = [t.test_id for t in loaded.tests if t.kind == "asserted"]
    if asserted:
        raise Conflict(
            f"certificate: campaign {campaign_id} has asserted bounds (uploaded without a raw "
            f"record: {', '.join(asserted)}); an assertion never stands under a certificate. "
            "Certify a campaign whose tests are uploaded raw records"
        )
    derivations = record_derivations(svc, campaign_id, record_derivation)
    exact = [t for t in loaded.tests if t.test_id not in derivations]
    truths = {json.dumps(loaded.truths.get(t.test_id), sort_keys=True) for t in exact}
    bad = [t.test_id for t in exact if t.kind != "exact" or loaded.truths.get(t.test_id) is None]
    if bad or len(truths) > 1:
        raise Conflict(
            "certificate: every test must be an uploaded record or of kind "
            "'exact' with the same simulated truth system in evidence.truth; "
            f"not so for {', '.join(bad) or 'tests with differing truths'}"
        )
    truth = parse_system(loaded.truths[exact[0].test_id], "evidence.truth") if exact else None
    p = loaded.prepared
    run = CampaignRun(
        ids=p.ids,
        controllers=list(p.controllers),
        plant=cast(Any, None),
        table=cast(Any, None),
        facts=loaded.facts(),
        final=pl,
        tested=[p.ids[t.controller] for t in loaded.tests],
        W_i=diag_scaling(p.W_i),
        W_o=diag_scaling(p.W_o),
        log=[],
        alpha=p.spec.alpha,
        lab=None,
    )
    return build_certificate(run, p.spec, truth, derivations)


def record_derivations(
    svc: CampaignService,
    campaign_id: int,
    derive: Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]],
) -> dict[str, dict[str, Any]]:
    """test_id → derivation of every estimate made from an uploaded record."""
    from ..db.models import TestBlob

    out: dict[str, dict[str, Any]] = {}
    with svc._sf() as s:
        rows = s.execute(
            select(Estimate, Job.payload, TestBlob.content)
            .join(Job, Job.id == Estimate.job_id)
            .join(TestRecord, TestRecord.id == Estimate.test_record_id)
            .join(TestBlob, TestBlob.sha256 == TestRecord.sha256)
            .where(Estimate.campaign_id == campaign_id, Job.kind == KIND_ESTIMATE)
        ).all()
        for est, payload, content in rows:
            d = est.detail or {}
            ev = d.get("evidence") or {}
            if ev.get("source") == "record":
                out[str(d["test_id"])] = {
                    **derive(payload, json.loads(content)),
                    "priors_used": ev.get("priors_used"),
                    "interpolation": ev.get("interpolation"),
                    "band_interpolation": ev.get("band_interpolation", []),
                }
    return out
