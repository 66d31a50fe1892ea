"""Test results in: precomputed bounds and raw records (their ``campaign.estimate`` jobs),
and the stored tests read back.

Part of :class:`~ccert.service.campaigns.service.CampaignService` (its methods delegate here).
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from pydantic import (
    ValidationError,
)
from sqlalchemy import event, func, select
from sqlalchemy.orm import Session

from ccert.schemas.bound_kind import kind_label
from ccert.schemas.bounds_upload import BoundsUpload
from ccert.schemas.documents import (
    SchemaError,
    format_validation_error,
    parse_system,
)
from ccert.schemas.messages import EstimateJob

from ..db.models import (
    Controller,
    Estimate,
    Job,
    TestRecord,
    add_audited,
    audit,
    store_test_record,
)
from ..db.session import write_transaction
from ..encoding import enc, jsonable
from ..errors import BadInput, Conflict, NotFound
from ..job_kinds import (
    KIND_ESTIMATE,
    PRIORITY_ESTIMATE,
)
from ..queue import QueueError, add_queued_job
from . import create, decisions, precompute
from .inputs import (
    check_idempotency_key,
    parse_test_result,
    parse_test_upload,
)

if TYPE_CHECKING:
    from .service import CampaignService


def _next_test_id(s: Session, campaign_id: int, controller_id: str) -> str:
    """``T<k>:<controller>``: k counts the campaign's stored tests (in the writer's lock)."""
    k = (
        s.scalar(
            select(func.count())
            .select_from(TestRecord)
            .where(TestRecord.campaign_id == campaign_id)
        )
        or 0
    ) + 1
    return f"T{k}:{controller_id}"


def record_test(
    svc: CampaignService,
    campaign_id: int,
    data: Any,
    actor: str,
    idempotency_key: str | None = None,
) -> tuple[dict[str, Any], bool]:
    """Store a test result (idempotent on its content and on ``idempotency_key``), then
    re-plan.  Returns the response and whether the result is new."""
    from ccert.workers.nugap import graph_basis, kappa_from_bases

    check_idempotency_key(idempotency_key)
    body = data if isinstance(data, BoundsUpload) else parse_test_result(data)
    p = precompute.prepare(svc, campaign_id)
    kind = body.stored_kind  # "exact" (simulated truth) or "asserted" (the uploader's word)
    if kind == "asserted" and not p.spec.accept_asserted_bounds:
        raise BadInput(
            f"test result: campaign {campaign_id} takes raw test records only: precomputed "
            "bounds without a record (or a simulated truth in evidence.truth) are the "
            "uploader's assertion, not a derived fact. Upload the raw record with its priors "
            "(ccert campaign upload-record; a test-upload/1 body), or create the campaign "
            'with "accept_asserted_bounds": true to store such bounds as kind "asserted" '
            "(labelled so everywhere, never under a certificate)"
        )
    idx = p.index.get(body.controller_id)
    if idx is None:
        raise BadInput(
            f"test result: controller_id: {body.controller_id!r} is not a "
            f"controller of campaign {campaign_id}"
        )
    if body.points is not None and len(body.points) > p.points.size:
        # κ is computed at every upload point for every controller and kept with the test
        raise BadInput(
            f"test result: points: {len(body.points)} probe points, at most the campaign's "
            f"{p.points.size} (see points)"
        )
    nb = p.band_edges.size - 1
    if body.band_lower is not None and len(body.band_lower) != nb:
        raise BadInput(
            f"test result: band_lower: {len(body.band_lower)} values, the "
            f"campaign has {nb} bands (see band_edges)"
        )
    if body.plant_frf is not None:
        shape = np.shape(body.plant_frf.re)
        ny, nu = p.controllers[0].n_inputs, p.controllers[0].n_outputs
        want = (p.points.size, ny, nu)
        if shape != want or np.shape(body.plant_frf.im) != want:
            raise BadInput(
                f"test result: plant_frf: shape {shape}, expected {want} "
                "(campaign points × outputs × inputs)"
            )
    if "truth" in body.evidence:
        try:
            parse_system(body.evidence["truth"], "test result: evidence.truth")
        except SchemaError as exc:
            raise BadInput(str(exc)) from None
    raw = body.canonical()
    asserted = {"claimed_kind": body.kind, "asserted_by": actor} if kind == "asserted" else {}
    kp = None
    if body.points is not None:
        pts = np.array(body.points, dtype=float)
        Qi = graph_basis(p.controllers[idx], pts)
        same = pts.shape == p.points.shape and bool(np.all(pts == p.points))
        bases = p.bases() if same else [graph_basis(c, pts) for c in p.controllers]
        kp = np.stack([kappa_from_bases(Qi, Q) for Q in bases])
    with svc._lock(campaign_id):
        with write_transaction(svc._sf) as s:
            c = create.get_campaign(svc, s, campaign_id)
            test_id = _next_test_id(s, c.id, body.controller_id)
            rec, new = store_test_record(
                s,
                campaign_id=c.id,
                controller_id=p.db_ids[idx],
                raw=raw,
                meta={"test_id": test_id, "kind": kind, **asserted},
                idempotency_key=idempotency_key,
                actor=actor,
            )
            if not new and (
                rec.sha256 != hashlib.sha256(raw).hexdigest()
                or (rec.meta or {}).get("source") == "record"
            ):
                raise Conflict(
                    "test result: this Idempotency-Key was used before for test "
                    f"{(rec.meta or {}).get('test_id')!r} with a different body; a key names "
                    "one upload (send a new key for a new result)"
                )
            if new:
                est = Estimate(
                    campaign_id=c.id,
                    controller_id=p.db_ids[idx],
                    test_record_id=rec.id,
                    b_lower=body.b_lower,
                    b_upper=body.b_upper,
                    bound_kind=kind,
                    confidence=body.confidence,
                    detail={
                        **asserted,
                        "test_id": test_id,
                        "index": idx,
                        "stable": body.stable,
                        "band_lower": body.band_lower,
                        "points": body.points,
                        "point_upper": body.point_upper,
                        "kappa_points": None if kp is None else kp.tolist(),
                        "plant_frf": None
                        if body.plant_frf is None
                        else body.plant_frf.model_dump(),
                        "evidence": body.evidence,
                    },
                )
                add_audited(
                    s,
                    est,
                    actor=actor,
                    action="estimate.create",
                    entity="estimate",
                    after={
                        "test_id": test_id,
                        "b_lower": body.b_lower,
                        "b_upper": body.b_upper,
                        "kind": kind,
                        **asserted,
                    },
                )
            else:
                est = s.scalars(select(Estimate).where(Estimate.test_record_id == rec.id)).one()
                test_id = (est.detail or {})["test_id"]
            out = {
                "test_id": test_id,
                "test_record_id": rec.id,
                "sha256": rec.sha256,
                "duplicate": not new,
                "estimate": {
                    "b_lower": est.b_lower,
                    "b_upper": est.b_upper,
                    "kind": est.bound_kind,
                    "kind_label": kind_label(est.bound_kind),
                    "confidence": est.confidence,
                    **{k: (est.detail or {}).get(k) for k in asserted},
                },
            }
    loaded, pl = decisions.plan_campaign(svc, campaign_id, actor)
    counts = {"certified": 0, "rejected": 0}
    for d in pl.decisions.values():
        counts[d.status] += 1
    counts["undecided"] = len(p.ids) - counts["certified"] - counts["rejected"]
    out["decisions"] = counts
    out["next"] = decisions.next_out(svc, loaded, pl)
    if body.band_lower is None and p.spec.strategy == "ccert":
        out["warnings"] = [
            "no band facts (band_lower, points, point_upper): the ccert strategy can use "
            "only this test's b bounds, as Park's ranking does; upload the frequency-wise "
            "bounds (or the raw record) for the frequency-wise inference"
        ]
    return out, new


def _check_experiments(design: Any, n_plant_inputs: int, through_controller: bool) -> None:
    """Refuse a standard-design record whose experiments cannot determine T(P, C): fewer
    than p + m need the campaign's estimate_through_controller, and then at least m (a
    zippered design's one experiment sees a column of T per bin: Regan §2.1)."""
    q, n = design.n_experiments, design.n_inputs
    if q >= n or design.method != "standard":
        return
    if not through_controller:
        raise BadInput(
            f"test record: record.meta.design: {q} experiments for {n} injected channels do "
            f"not determine T(P, C) (Park (4.18) needs {n}); record every experiment of the "
            "design, or create the campaign with estimate_through_controller (the rig runs "
            "C exactly; then m experiments suffice)"
        )
    if q < n_plant_inputs:
        raise BadInput(
            f"test record: record.meta.design: {q} experiments; an estimate through the "
            f"controller needs {n_plant_inputs} (one per plant input)"
        )


def upload_record(
    svc: CampaignService,
    campaign_id: int,
    data: Any,
    actor: str,
    idempotency_key: str | None = None,
) -> tuple[dict[str, Any], bool]:
    """Store a raw test record (``test-upload/1``) and queue its ``campaign.estimate``
    job; returns the response and whether the record is new.

    The record is validated completely first (a refused record stores nothing); its
    canonical bytes are stored content-addressed (``test_blobs``) with the test record
    row and the job, in one transaction.  Idempotent on the content and on
    ``idempotency_key``: a repeat with the same controller and priors returns the
    original test and job (and queues that job again if it failed for good); the same
    record (or key) with anything else is a conflict.
    """
    from ccert.schemas.record_meta import RecordError
    from ccert.schemas.record_upload import canonical_record, decode_record, record_bytes
    from ccert.workers.nugap import graph_basis, kappa_from_bases
    from ccert.workers.record_facts import recorded_amplitude

    from ..record_priors import PriorsError, resolve_priors

    check_idempotency_key(idempotency_key)
    body = parse_test_upload(data)
    p = precompute.prepare(svc, campaign_id)
    dt = p.spec.plant.dt
    if dt is None:
        raise BadInput(
            f"test record: campaign {campaign_id} is continuous-time: a record bounds the "
            "sampled loop T_d(e^{jω·dt}), which the engine cannot combine with the "
            "continuous-time κ(ω) of this campaign; create the campaign discretized at "
            "the record's sample time (`ccert discretize CAMPAIGN --dt DT -o OUT.json`: "
            "ZOH of P̂ and every controller) and upload the record there, or upload "
            "precomputed bounds of the continuous loop"
        )
    name = body.controller
    idx = p.index.get(name)
    if idx is None:
        raise BadInput(
            f"test record: controller_id: {name!r} is not a controller of campaign {campaign_id}"
        )
    try:
        rec = decode_record(body.record)
    except RecordError as exc:
        raise BadInput(f"test record: {exc}") from None
    meta = rec.meta
    if abs(meta.dt - dt) > 1e-12 * dt:
        raise BadInput(
            f"test record: record.meta.dt: {meta.dt:g} s differs from the "
            f"campaign's sample time {dt:g} s"
        )
    ny, nu = p.controllers[0].n_inputs, p.controllers[0].n_outputs
    for field_name, got, want in (
        ("output_names", len(meta.output_names), ny),
        ("input_names", len(meta.input_names), nu),
    ):
        if got != want:
            raise BadInput(
                f"test record: record.meta.{field_name}: {got} channels, the "
                f"campaign's plant has {want}"
            )
    _check_experiments(rec.meta.design.to_design(), nu, p.spec.estimate_through_controller)
    try:
        priors = resolve_priors(
            body.priors, p.spec.priors, rec.meta, allow_statistical=p.spec.allow_statistical
        )
    except PriorsError as exc:
        raise BadInput(f"test record: {exc}") from None
    amp = recorded_amplitude(rec.injected, meta.design.to_design())
    if amp > priors.u_max * (1 + 1e-9):
        raise BadInput(
            f"test record: priors.u_max: {priors.u_max:g} is below the recorded "
            f"per-channel amplitude {amp:.6g}; the deterministic bound would "
            "not hold"
        )
    doc = canonical_record(rec)
    raw = record_bytes(doc)
    Qi = graph_basis(p.controllers[idx], p.points)
    kp = np.stack([kappa_from_bases(Qi, Q) for Q in p.bases()])
    request = {
        "controller_id": name,
        "priors": body.priors.model_dump(mode="json", exclude_none=True),
    }
    requeued = False
    with svc._lock(campaign_id):
        with write_transaction(svc._sf) as s:
            c = create.get_campaign(svc, s, campaign_id)
            test_id = _next_test_id(s, c.id, name)
            row, new = store_test_record(
                s,
                campaign_id=c.id,
                controller_id=p.db_ids[idx],
                raw=raw,
                meta={
                    "test_id": test_id,
                    "index": idx,
                    "kind": "deterministic",
                    "source": "record",
                    "request": request,
                    "priors": priors.model_dump(mode="json"),
                    "kappa_points": kp.tolist(),
                },
                idempotency_key=idempotency_key,
                actor=actor,
            )
            if not new:
                m = row.meta or {}
                if (
                    m.get("source") != "record"
                    or m.get("request") != request
                    or row.sha256 != hashlib.sha256(raw).hexdigest()
                ):
                    what = (
                        "Idempotency-Key"
                        if row.sha256 != hashlib.sha256(raw).hexdigest()
                        else "record"
                    )
                    raise Conflict(
                        f"test record: this {what} was uploaded before as test "
                        f"{m.get('test_id')!r} with a different record, controller or "
                        "priors; a record is estimated once (upload a new record for new "
                        "priors)"
                    )
                job_id = m.get("job_id")
                test_id = str(m["test_id"])
                requeued = requeue_failed_estimate(s, job_id, row.id, actor)
            else:
                payload = EstimateJob(
                    campaign_id=c.id,
                    test_id=test_id,
                    sha256=row.sha256,
                    record=doc,
                    controller=p.systems[idx],
                    model=c.spec["plant"] if priors.envelope == "model" else None,
                    W_i=p.W_i,
                    W_o=p.W_o,
                    priors=priors,
                    band_edges=[cast(Any, enc(float(x))) for x in p.band_edges],
                    points=[float(x) for x in p.points],
                    dt=float(dt),
                    through_controller=p.spec.estimate_through_controller,
                ).model_dump(mode="json", exclude={"kind"})
                job = Job(
                    kind=KIND_ESTIMATE,
                    status="queued",
                    priority=PRIORITY_ESTIMATE,
                    payload=payload,
                    campaign_id=c.id,
                    max_attempts=3,
                    dedup_key=f"campaign:{c.id}:estimate:{row.sha256}",
                )
                job_id = add_queued_job(s, job, actor, {"test_id": test_id})
                row.meta = {**(row.meta or {}), "job_id": job_id}
            out = {
                "test_id": test_id,
                "test_record_id": row.id,
                "job_id": job_id,
                "sha256": row.sha256,
                "duplicate": not new,
            }
    if new or requeued:
        out["status"] = "estimating"
        svc.executor.notify()
    else:
        out["status"] = get_test(svc, campaign_id, test_id)["status"]
    if requeued:
        out["requeued"] = True
    return out, new


def requeue_failed_estimate(s: Session, job_id: Any, record_id: int, actor: str) -> bool:
    """A repeated upload of a record whose estimate job failed for good (e.g. its workers
    died) queues that job again; nothing else changes."""
    from ..db.models import utcnow

    job = None if job_id is None else s.get(Job, int(job_id))
    if (
        job is None
        or job.status != "failed"
        or s.scalars(select(Estimate.id).where(Estimate.test_record_id == record_id)).first()
    ):
        return False
    before = {
        "status": job.status,
        "attempts": job.attempts,
        "lease_losses": job.lease_losses,
        "error": job.last_error,
    }
    job.status, job.attempts, job.lease_losses, job.run_after = "queued", 0, 0, utcnow()
    job.lease_owner = job.lease_expires_at = job.finished_at = None
    audit(
        s,
        actor=actor,
        action="job.requeue",
        entity="job",
        entity_id=job.id,
        before=before,
        after={"status": "queued", "attempts": 0, "lease_losses": 0},
    )
    return True


def await_estimates(svc: CampaignService, campaign_id: int) -> None:
    with svc._sf() as s:
        ids = list(
            s.scalars(
                select(Job.id).where(
                    Job.campaign_id == campaign_id,
                    Job.kind == KIND_ESTIMATE,
                    Job.status.in_(("queued", "running")),
                )
            )
        )
    if ids:
        svc.executor.notify()
        svc.executor.wait(ids)


def commit_estimate(
    svc: CampaignService,
    s: Session,
    job_id: int,
    payload: dict[str, Any],
    actor: str,
    result: dict[str, Any],
) -> dict[str, Any]:
    """Store an estimate job's fact as an ``Estimate`` (with the detail ``_load`` reads), in
    the transaction that completes the job; a second completion stores nothing."""
    from ccert.schemas.messages import EstimateOutcome

    cid, sha, tid = int(payload["campaign_id"]), str(payload["sha256"]), payload["test_id"]
    row = s.scalars(
        select(TestRecord).where(TestRecord.campaign_id == cid, TestRecord.sha256 == sha)
    ).first()
    if row is None:
        raise QueueError(
            f"estimate job {job_id}: test record {sha[:12]} of campaign {cid} does not exist"
        )
    if s.scalars(select(Estimate.id).where(Estimate.test_record_id == row.id)).first():
        return {**result, "stored": False}
    try:
        out = EstimateOutcome.model_validate(result)
    except ValidationError as err:
        raise QueueError(format_validation_error(err, f"estimate job {job_id} result")) from None
    if len(out.band_lower) != len(payload["band_edges"]) - 1 or out.points != payload["points"]:
        raise QueueError(
            f"estimate job {job_id}: the result's bands or points are not the campaign's"
        )
    meta = row.meta or {}
    warnings = list(out.warnings)
    level = float(create.campaign_levels(svc, create.get_campaign(svc, s, cid))[0])
    if out.status == "ok" and out.stable and out.b_lower < level <= (out.b_nominal or 0.0):
        warnings.append(
            f"record too short to certify at the campaign's level {level:g}: b⁻ = "
            f"{out.b_lower:.4g} although the data's nominal b is {out.b_nominal:.4g}; "
            "a longer pre-experiment, more periods, a larger amplitude or a shorter "
            "period tightens the bound (ccert excite --plan; GET /next's test_design)"
        )
    frf = (
        None
        if out.plant_frf_re is None or out.plant_frf_im is None
        else {"re": out.plant_frf_re, "im": out.plant_frf_im}
    )
    evidence = {
        "source": "record",
        "sha256": sha,
        "record_format": "test-record/1",
        "loop": f"sampled discrete T(P, C) at dt = {payload['dt']:g} s",
        "bound": "deterministic",
        "derivation": "ETFE Park (4.18); bin error Park (4.19) (transient term "
        "ρ̃^{N_r+1}); between the bins the tighter of Park's Lipschitz "
        "cones (4.20) / Cor. 4.2.1 / Thm 4.3.1 and the periodic "
        "interpolation bound (docs/estimation.md), per band; "
        "ccert.workers.record_facts",
        "interpolation": out.interpolation,
        "band_interpolation": out.band_interpolation,
        "priors": payload["priors"],
        "priors_used": out.priors_used,
        "status": out.status,
        "reason": out.reason,
        "warnings": warnings,
        "growth_ratio": out.growth_ratio,
        "b_nominal": out.b_nominal,
        "omega_peak": out.omega_peak,
        "estimate_b_lower": out.estimate_b_lower,
        "estimate_b_upper": out.estimate_b_upper,
        "n_bins": out.n_bins,
        "job_id": job_id,
        "computed_by": actor,
    }
    est = Estimate(
        campaign_id=cid,
        controller_id=row.controller_id,
        test_record_id=row.id,
        b_lower=out.b_lower,
        b_upper=out.b_upper,
        bound_kind=out.bound_kind,
        confidence=out.confidence,
        job_id=job_id,
        detail={
            "test_id": tid,
            "index": int(meta["index"]),
            "stable": out.stable,
            "band_lower": out.band_lower,
            "points": out.points,
            "point_upper": out.point_upper,
            "kappa_points": meta.get("kappa_points"),
            "plant_frf": frf,
            "warnings": warnings,
            "evidence": evidence,
        },
    )
    add_audited(
        s,
        est,
        actor=actor,
        action="estimate.create",
        entity="estimate",
        after={
            "test_id": tid,
            "b_lower": out.b_lower,
            "b_upper": out.b_upper,
            "kind": out.bound_kind,
            "status": out.status,
            "job_id": job_id,
        },
    )
    # the decisions this estimate proves are stored once the estimate is committed
    event.listen(s, "after_commit", lambda _s: svc.replanner.mark(cid), once=True)
    return {k: v for k, v in result.items() if k not in ("plant_frf_re", "plant_frf_im")}


def test_views(
    svc: CampaignService, campaign_id: int, test_id: str | None = None
) -> list[dict[str, Any]]:
    with svc._sf() as s:
        create.get_campaign(svc, s, campaign_id)
        rows = s.execute(
            select(TestRecord, Controller.name, Estimate)
            .join(Controller, Controller.id == TestRecord.controller_id)
            .join(Estimate, Estimate.test_record_id == TestRecord.id, isouter=True)
            .where(TestRecord.campaign_id == campaign_id)
            .order_by(TestRecord.id)
        ).all()
        if test_id is not None:
            rows = [r for r in rows if (r[0].meta or {}).get("test_id") == test_id] or [
                r for r in rows if test_id.isdigit() and r[0].id == int(test_id)
            ]
            if not rows:
                raise NotFound(f"campaign {campaign_id} has no test {test_id!r}")
        job_ids = [int(j) for r in rows if (j := (r[0].meta or {}).get("job_id"))]
        jobs = (
            {j.id: j for j in s.scalars(select(Job).where(Job.id.in_(job_ids)))} if job_ids else {}
        )
        out = []
        for rec, name, est in rows:
            m = rec.meta or {}
            job = jobs.get(int(m["job_id"])) if m.get("job_id") else None
            status = (
                "done"
                if est is not None
                else "failed"
                if job is not None and job.status == "failed"
                else "estimating"
            )
            v: dict[str, Any] = {
                "test_id": m.get("test_id"),
                "test_record_id": rec.id,
                "controller": name,
                "sha256": rec.sha256,
                "source": m.get("source", "result"),
                "status": status,
                "job_id": None if job is None else job.id,
                "kind": (kind := est.bound_kind if est is not None else m.get("kind")),
                "kind_label": kind_label(kind),
                "b_lower": None if est is None else est.b_lower,
                "b_upper": None if est is None else est.b_upper,
                "confidence": None if est is None else est.confidence,
                "created_at": rec.created_at.isoformat(),
            }
            if kind == "asserted":  # whose word it is, and what they called it
                v["claimed_kind"] = m.get("claimed_kind")
                v["asserted_by"] = m.get("asserted_by")
            if test_id is not None:
                d = (est.detail or {}) if est is not None else {}
                ev = d.get("evidence") or {}
                v.update(
                    {
                        "stable": d.get("stable"),
                        "band_lower": d.get("band_lower"),
                        "points": d.get("points"),
                        "point_upper": d.get("point_upper"),
                        "warnings": d.get("warnings", ev.get("warnings", [])),
                        "estimate_status": ev.get("status"),
                        "reason": ev.get("reason"),
                        "priors": m.get("priors"),
                        "evidence": jsonable(ev),
                        "job": None
                        if job is None
                        else {
                            "id": job.id,
                            "kind": job.kind,
                            "status": job.status,
                            "priority": job.priority,
                            "attempts": job.attempts,
                            "max_attempts": job.max_attempts,
                            "worker": job.lease_owner,
                            "error": job.last_error,
                        },
                        "error": job.last_error if job is not None and status == "failed" else None,
                    }
                )
            out.append(v)
        return out


def list_tests(svc: CampaignService, campaign_id: int) -> dict[str, Any]:
    """The campaign's tests: uploaded results and records, their status and bounds."""
    views = test_views(svc, campaign_id)
    counts = {"estimating": 0, "done": 0, "failed": 0}
    for v in views:
        counts[v["status"]] += 1
    return {"campaign": campaign_id, "counts": counts, "tests": views}


def get_test(svc: CampaignService, campaign_id: int, test_id: str) -> dict[str, Any]:
    """One test: its estimate and bounds, warnings, and the estimate job."""
    return test_views(svc, campaign_id, test_id)[0]
