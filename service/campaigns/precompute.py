"""Precomputation: the model margins and the gap table as job results, stored chunk by chunk;
the prepared (loaded, immutable) facts of a ready campaign.

Part of :class:`~ccert.service.campaigns.service.CampaignService` (its methods delegate here).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from sqlalchemy import Text, event, func, select
from sqlalchemy import cast as sql_cast
from sqlalchemy.orm import Session, defer

from ccert.schemas.campaign import Campaign as CampaignSpec
from ccert.schemas.lti import STORED
from ccert.schemas.messages import JobResult
from ccert.workers.lti import FloatArray

from ..db.models import (
    Campaign,
    Controller,
    Estimate,
    GapTableChunk,
    Job,
    ModelMargin,
    PlantModel,
    audit,
)
from ..db.session import write_transaction
from ..engine import TestFact
from ..errors import Conflict
from ..executor import EmbeddedExecutor
from ..job_kinds import (
    FACT_KINDS,
    KIND_ESTIMATE,
    KIND_EXACT_GAP,
    KIND_GAP_CHUNK,
    KIND_KCELL,
    KIND_MARGINS,
    KIND_PRECOMPUTE,
    KINDS,
    PRECOMPUTE_KINDS,
    PRIORITY_BULK,
)
from ..queue import ClaimedJob, QueueError, add_queued_job
from . import create, kcell, records
from .prepared import (
    Loaded,
    Prepared,
    ScaledControllers,
    WireSystems,
    compact_table,
    failure,
    floats,
)

if TYPE_CHECKING:
    from .service import CampaignService


# the prepared data (systems, gap table) of ready campaigns kept in memory, least recently
# used out, within a byte budget (a 20,000-controller table alone is 3.2 GB of float64); the
# campaign being prepared always stays, whatever its size
PREPARED_CACHE_BYTES = 1 << 30
# Done campaigns are dropped from the cache when they finish (CampaignService.forget); one
# loaded again later (a report, a duplicate upload, GET /next) is kept among the few most
# recent only, or a long-running coordinator keeps every finished campaign it was asked
# about until the byte budget is full (the soak's +2.8 MB per campaign).
MAX_FINISHED_PREPARED = 4


def store_result(
    svc: CampaignService, s: Session, job: ClaimedJob, result: dict[str, Any]
) -> dict[str, Any]:
    """The embedded executor's result writer (inside the completing transaction)."""
    if job.kind == KIND_ESTIMATE:
        return records.commit_estimate(
            svc, s, job.id, job.payload, EmbeddedExecutor.WORKER_ID, result
        )
    return commit_result(
        svc,
        s,
        job.kind,
        job.campaign_id,
        EmbeddedExecutor.WORKER_ID,
        result,
        job_id=job.id,
        payload=job.payload,
    )


def store_worker_result(
    svc: CampaignService, s: Session, job: Job, result: JobResult
) -> dict[str, Any] | None:
    """The Dispatcher's result writer: campaign kinds go through the embedded executor's
    writer (:meth:`_commit_result`), in the transaction ``queue.complete`` opened after
    checking the fencing token; the protocol's other kinds keep the default."""
    from ..zenoh_transport import ResultKindError, default_store_result

    if job.kind not in KINDS:
        return default_store_result(s, job, result)
    if result.kind != job.kind:
        raise ResultKindError(
            f"job {job.id} is a {job.kind!r} job, the result is a {result.kind!r} result"
        )
    if job.kind == KIND_ESTIMATE:
        return records.commit_estimate(
            svc,
            s,
            job.id,
            job.payload,
            job.lease_owner or "unknown",
            result.model_dump(mode="json"),
        )
    return commit_result(
        svc,
        s,
        job.kind,
        job.campaign_id,
        job.lease_owner or "unknown",
        result.model_dump(mode="json"),
        job_id=job.id,
        payload=job.payload,
    )


def commit_result(
    svc: CampaignService,
    s: Session,
    kind: str,
    cid: int | None,
    actor: str,
    result: dict[str, Any],
    *,
    job_id: int | None = None,
    payload: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Store a campaign job's result (the JSON form of its wire result) in the
    transaction that completes the job; returns the ``jobs.result`` summary.

    The queue runs this only for the job's current lease and only once (a stale or
    duplicate submission is refused before), so every stored row exists exactly once."""
    if kind in (KIND_MARGINS, KIND_GAP_CHUNK):
        assert cid is not None and job_id is not None and payload is not None
        return commit_part(svc, s, kind, cid, actor, result, job_id, payload)
    if kind == KIND_KCELL:
        return kcell.commit_kcell(s, cid, actor, result)
    if kind != KIND_PRECOMPUTE:
        return result
    assert cid is not None
    c = s.get(Campaign, cid, options=[defer(Campaign.spec)])
    if c is None:
        raise QueueError(f"campaign {cid} vanished")
    ctrl_ids = list(
        s.scalars(
            select(Controller.id).where(Controller.campaign_id == cid).order_by(Controller.index)
        )
    )
    pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == cid)).one()
    scaling = {"W_i": result["W_i"], "W_o": result["W_o"], "how": result["scaling"]}
    pm.scaling = scaling
    if result.get("chunks") is not None:
        return enqueue_parts(svc, s, c, pm, len(ctrl_ids), actor, result)
    for k, (db_id, mr) in enumerate(zip(ctrl_ids, result["margins"], strict=True)):
        peak = mr["omega_peak"]
        s.add(
            ModelMargin(
                campaign_id=cid,
                controller_id=db_id,
                plant_model_id=pm.id,
                b=float(result["b_model"][k]),
                b_lower=float(mr["b_lower"]),
                stable=bool(mr["stable"]),
                omega_peak=None if peak is None or not math.isfinite(peak) else float(peak),
                bound_kind=mr["bound_kind"],
                scaling=scaling,
            )
        )
    nug = np.asarray(result["nugap"], dtype=float)
    exact = np.asarray(result["exact"], dtype=bool)
    n = nug.shape[0]
    rows = max(1, 65_536 // max(n, 1))
    for r0 in range(0, n, rows):
        s.add(
            GapTableChunk.pack(
                campaign_id=cid,
                row_start=r0,
                col_start=0,
                values=nug[r0 : r0 + rows],
                exact=exact[r0 : r0 + rows],
            )
        )
    warm_after_commit(svc, s, cid)
    audit(
        s,
        actor=actor,
        action="campaign.ready",
        entity="campaign",
        entity_id=cid,
        before={"state": c.state},
        after={"state": "ready"},
    )
    c.state = "ready"
    return {k: result[k] for k in ("band_edges", "points", "W_i", "W_o", "scaling", "n_omega")}


def tiles(edges: Iterable[Sequence[int]]) -> list[tuple[int, int, int, int]]:
    """The square tiles (r0, r1, c0, c1) of a table with block edges ``edges``: every
    block pair k ≤ l, by rows then columns (a worker running them in order keeps reusing
    its row block's controller data)."""
    e = [(int(a), int(b)) for a, b in edges]
    return [(r0, r1, c0, c1) for k, (r0, r1) in enumerate(e) for c0, c1 in e[k:]]


def enqueue_parts(
    svc: CampaignService,
    s: Session,
    c: Campaign,
    pm: PlantModel,
    n: int,
    actor: str,
    result: dict[str, Any],
) -> dict[str, Any]:
    """A chunked precompute result: enqueue its ``campaign.margins`` and
    ``campaign.gap_chunk`` jobs (svc-contained payloads, dedup keys
    ``campaign:<id>:margins:<k0>`` / ``campaign:<id>:chunk:<r0>:<c0>``) in the transaction
    that completes the precompute job.

    With a ``pivot`` (a MIMO table's WNC triangle rule), the margin jobs also compute the
    pivot's bounds and the tiles wait for them: the transaction that stores the last margin
    job enqueues the tiles (``enqueue_tiles``)."""
    from ..zenoh_transport import ResultKindError

    if result.get("n_controllers") != n:
        raise ResultKindError(
            f"campaign {c.id} has {n} controllers, the precompute "
            f"result lays out {result.get('n_controllers')}"
        )
    systems = _systems(s, c.id)
    common = _common(c.id, pm, result["W_i"], result["W_o"])
    pivot = result.get("pivot")
    with_pivot = {} if pivot is None else {"pivot": systems[pivot], "pivot_index": pivot}
    jobs = [
        Job(
            kind=KIND_MARGINS,
            payload={**common, **with_pivot, "start": k0, "controllers": systems[k0:k1]},
            dedup_key=f"campaign:{c.id}:margins:{k0}",
        )
        for k0, k1 in result["margin_blocks"]
    ]
    layout = {
        "chunks": result["chunks"],
        "margin_blocks": result["margin_blocks"],
        "pivot_uppers": result.get("pivot_uppers"),
        "pivot": pivot,
        "omega": result["omega"],
    }
    if pivot is None:
        jobs += _tile_jobs(c.id, n, systems, common, layout, result.get("pivot_uppers"))
    _add_parts(svc, s, c.id, jobs, actor)
    return {
        **{k: result[k] for k in ("band_edges", "points", "W_i", "W_o", "scaling", "n_omega")},
        "layout": layout,
    }


def enqueue_tiles(
    svc: CampaignService, s: Session, c: Campaign, uppers: list[float], actor: str
) -> None:
    """The tile jobs of a layout whose pivot bounds came from its margin jobs, once the
    last of those is stored (in its transaction, under the campaign's row lock)."""
    done = s.scalars(
        select(Job.result)
        .where(Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE, Job.status == "done")
        .order_by(Job.id.desc())
    ).first()
    pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == c.id)).one()
    if done is None or pm.scaling is None:
        raise QueueError(f"campaign {c.id}: margins stored before its precompute's layout")
    layout = done["layout"]
    systems = _systems(s, c.id)
    common = _common(c.id, pm, pm.scaling["W_i"], pm.scaling["W_o"])
    _add_parts(svc, s, c.id, _tile_jobs(c.id, len(systems), systems, common, layout, uppers), actor)


def _systems(s: Session, cid: int) -> list[dict[str, Any]]:
    return list(
        s.scalars(
            select(Controller.system)
            .where(Controller.campaign_id == cid)
            .order_by(Controller.index)
        )
    )


def _common(cid: int, pm: PlantModel, W_i: Any, W_o: Any) -> dict[str, Any]:
    return {"campaign_id": cid, "plant": pm.system, "W_i": W_i, "W_o": W_o}


def _tile_jobs(
    cid: int,
    n: int,
    systems: list[dict[str, Any]],
    common: dict[str, Any],
    layout: dict[str, Any],
    uppers: list[float] | None,
) -> list[Job]:
    jobs = []
    for r0, r1, c0, c1 in tiles(layout["chunks"]):
        # a tile job carries its own controllers only: 2·side systems, not n − r0
        cols = (c0, c1) if c0 != r0 else (0, 0)
        payload: dict[str, Any] = {
            **common,
            "row_start": r0,
            "row_stop": r1,
            "col_start": c0,
            "col_stop": c1,
            "n": n,
            "controllers": systems[r0:r1] + systems[cols[0] : cols[1]],
            "omega": layout["omega"],
        }
        if uppers is not None:  # the tiles' WNC triangle rule through the table's pivot
            payload["uppers"] = uppers[r0:r1] + uppers[cols[0] : cols[1]]
        jobs.append(
            Job(kind=KIND_GAP_CHUNK, payload=payload, dedup_key=f"campaign:{cid}:chunk:{r0}:{c0}")
        )
    return jobs


def _add_parts(svc: CampaignService, s: Session, cid: int, jobs: list[Job], actor: str) -> None:
    have = set(s.scalars(select(Job.dedup_key).where(Job.campaign_id == cid)))
    for job in jobs:
        if job.dedup_key in have:
            continue
        job.priority, job.campaign_id, job.max_attempts = PRIORITY_BULK, cid, 3
        add_queued_job(s, job, actor)
    svc.executor.notify()


def commit_part(
    svc: CampaignService,
    s: Session,
    kind: str,
    cid: int,
    actor: str,
    result: dict[str, Any],
    job_id: int,
    payload: dict[str, Any],
) -> dict[str, Any]:
    """Store a ``campaign.margins`` or ``campaign.gap_chunk`` result; the transaction that
    stores the campaign's last part makes it ``ready``."""
    from ccert.schemas.messages import MarginsOutcome, TableChunkOutcome

    from ..zenoh_transport import ResultKindError

    # serializes the parts of one campaign (PostgreSQL; SQLite has one writer), so that
    # exactly one transaction sees the last part stored
    # without the spec: parsing every controller system per stored part was most of the
    # coordinator's CPU in a 2,000-controller F100 precompute
    c = s.scalars(
        select(Campaign).options(defer(Campaign.spec)).where(Campaign.id == cid).with_for_update()
    ).first()
    if c is None:
        raise QueueError(f"campaign {cid} vanished")
    if kind == KIND_MARGINS:
        mo = MarginsOutcome.model_validate(result)
        k0, count = int(payload["start"]), len(payload["controllers"])
        if mo.start != k0 or len(mo.b) != count:
            raise ResultKindError(
                f"job {job_id} computes the margins of controllers "
                f"{k0}…{k0 + count - 1}, the result has {len(mo.b)} "
                f"from {mo.start}"
            )
        if "pivot" in payload and mo.pivot_uppers is None:
            raise ResultKindError(
                f"job {job_id} was sent the table's pivot, the result has no pivot bounds"
            )
        pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == cid)).one()
        ctrl_ids = list(
            s.scalars(
                select(Controller.id)
                .where(
                    Controller.campaign_id == cid,
                    Controller.index >= k0,
                    Controller.index < k0 + count,
                )
                .order_by(Controller.index)
            )
        )
        stored = set(
            s.scalars(
                select(ModelMargin.controller_id).where(
                    ModelMargin.campaign_id == cid, ModelMargin.controller_id.in_(ctrl_ids)
                )
            )
        )
        for db_id, b, mr in zip(ctrl_ids, mo.b, mo.margins, strict=True):
            if db_id in stored:
                continue
            s.add(
                ModelMargin(
                    campaign_id=cid,
                    controller_id=db_id,
                    plant_model_id=pm.id,
                    b=float(b),
                    b_lower=float(mr.b_lower),
                    stable=bool(mr.stable),
                    omega_peak=mr.omega_peak,
                    bound_kind=mr.bound_kind,
                    scaling=pm.scaling,
                )
            )
        summary: dict[str, Any] = {"start": k0, "stop": k0 + count}
        if "pivot" in payload:
            summary["pivot_uppers"] = mo.pivot_uppers
    else:
        co = TableChunkOutcome.model_validate(result)
        r0, r1, n = int(payload["row_start"]), int(payload["row_stop"]), int(payload["n"])
        c0, c1 = int(payload.get("col_start", r0)), int(payload.get("col_stop", n))
        if (co.row_start, co.row_stop, co.col_start, co.col_stop) != (r0, r1, c0, c1):
            raise ResultKindError(
                f"job {job_id} computes rows [{r0}, {r1}) × columns [{c0}, {c1}), the "
                f"result has [{co.row_start}, {co.row_stop}) × [{co.col_start}, "
                f"{co.col_stop})"
            )
        found = s.scalars(
            select(GapTableChunk.id).where(
                GapTableChunk.campaign_id == cid,
                GapTableChunk.row_start == r0,
                GapTableChunk.col_start == c0,
            )
        ).first()
        if found is None:
            values, exact = co.arrays()
            s.add(
                GapTableChunk.pack(
                    campaign_id=cid,
                    row_start=r0,
                    col_start=c0,
                    values=values,
                    exact=exact,
                    job_id=job_id,
                )
            )
            # into the engine's table once stored (before the ready hook, registered below)
            event.listen(
                s,
                "after_commit",
                lambda _s: svc._assemblies.put(cid, n, r0, c0, values),
                once=True,
            )
        summary = {
            "row_start": r0,
            "row_stop": r1,
            "col_start": c0,
            "col_stop": c1,
            "lemma_pairs": co.lemma_pairs,
            "counted_pairs": co.counted_pairs,
        }
    s.flush()
    if "pivot_uppers" in summary:
        tiles_after_margins(svc, s, c, job_id, summary, actor)
    ready_if_complete(svc, s, c, actor)
    return summary


def tiles_after_margins(
    svc: CampaignService,
    s: Session,
    c: Campaign,
    job_id: int,
    summary: dict[str, Any],
    actor: str,
) -> None:
    """Once every margin job of a pivot layout is stored (this one, job ``job_id`` with
    ``summary``, being stored now), enqueue the tiles with the pivot bounds they gathered."""
    parts = {job_id: summary}
    for jid, res in s.execute(
        select(Job.id, Job.result).where(
            Job.campaign_id == c.id, Job.kind == KIND_MARGINS, Job.status == "done"
        )
    ):
        parts.setdefault(jid, res)
    n = int(
        s.scalar(select(func.count()).select_from(Controller).where(Controller.campaign_id == c.id))
        or 0
    )
    if sum(p["stop"] - p["start"] for p in parts.values()) < n:
        return  # margin jobs still to come
    uppers = [1.0] * n
    for p in parts.values():
        uppers[p["start"] : p["stop"]] = p["pivot_uppers"]
    enqueue_tiles(svc, s, c, uppers, actor)


def warm_after_commit(svc: CampaignService, s: Session, campaign_id: int) -> None:
    """Warm the prepared cache once the transaction that makes the campaign ready commits."""
    event.listen(s, "after_commit", lambda _s: svc.warm(campaign_id), once=True)


def ready_if_complete(svc: CampaignService, s: Session, c: Campaign, actor: str) -> None:
    """``ready`` once every chunk job's chunk and every controller's margin is stored."""
    if c.state != "precomputing":
        return

    def count(q: Any) -> int:
        return int(s.scalar(q) or 0)

    n = count(select(func.count()).select_from(Controller).where(Controller.campaign_id == c.id))
    chunk_jobs = count(
        select(func.count())
        .select_from(Job)
        .where(Job.campaign_id == c.id, Job.kind == KIND_GAP_CHUNK)
    )
    chunks = count(
        select(func.count()).select_from(GapTableChunk).where(GapTableChunk.campaign_id == c.id)
    )
    margins = count(
        select(func.count()).select_from(ModelMargin).where(ModelMargin.campaign_id == c.id)
    )
    if chunk_jobs and chunks == chunk_jobs and margins == n:
        warm_after_commit(svc, s, c.id)
        audit(
            s,
            actor=actor,
            action="campaign.ready",
            entity="campaign",
            entity_id=c.id,
            before={"state": c.state},
            after={"state": "ready"},
        )
        c.state = "ready"


def precompute_progress(s: Session, c: Campaign) -> dict[str, Any]:
    """Progress of the precomputation's jobs (precompute, margins, table chunks)."""
    by = dict(
        s.execute(
            select(Job.status, func.count())
            .where(Job.campaign_id == c.id, Job.kind.in_(PRECOMPUTE_KINDS))
            .group_by(Job.status)
        ).all()
    )
    chunks = int(
        s.scalar(
            select(func.count())
            .select_from(Job)
            .where(Job.campaign_id == c.id, Job.kind == KIND_GAP_CHUNK)
        )
        or 0
    )
    stored = int(
        s.scalar(
            select(func.count())
            .select_from(GapTableChunk)
            .where(GapTableChunk.campaign_id == c.id, GapTableChunk.job_id.is_not(None))
        )
        or 0
    )
    if chunks == 0 and c.state == "precomputing":
        # a pivot layout's tiles are enqueued after its margin jobs: count them already
        done = s.scalars(
            select(Job.result).where(
                Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE, Job.status == "done"
            )
        ).first()
        layout = (done or {}).get("layout")
        if layout is not None:
            chunks = len(tiles(layout["chunks"]))
    out: dict[str, Any] = {
        "jobs_total": int(sum(by.values())),
        "jobs_done": int(by.get("done", 0)),
        "jobs_failed": int(by.get("failed", 0)),
        "jobs_running": int(by.get("running", 0)),
        "chunks_total": chunks,
        "chunks_stored": stored,
    }
    if c.state == "failed":
        bad = s.scalars(
            select(Job)
            .where(Job.campaign_id == c.id, Job.kind.in_(PRECOMPUTE_KINDS), Job.status == "failed")
            .order_by(Job.finished_at, Job.id)
        ).first()
        if bad is not None:
            out["error"] = failure(bad)
    return out


def mark_failed_precomputes(svc: CampaignService, actor: str = "coordinator") -> list[int]:
    """Campaigns still precomputing one of whose precompute, margin or table-chunk jobs
    failed for good → ``failed`` with that job's error (the embedded executor does this
    itself; the workers' path calls it)."""
    out: list[int] = []
    with write_transaction(svc._sf) as s:
        rows = s.execute(
            select(Campaign, Job)
            .join(Job, Job.campaign_id == Campaign.id)
            .where(
                Campaign.state == "precomputing",
                Job.kind.in_(PRECOMPUTE_KINDS),
                Job.status == "failed",
            )
            .order_by(Campaign.id, Job.finished_at, Job.id)
        ).all()
        for c, job in rows:
            if c.id in out:
                continue
            audit(
                s,
                actor=actor,
                action="campaign.precompute_failed",
                entity="campaign",
                entity_id=c.id,
                before={"state": c.state},
                after={
                    "state": "failed",
                    "error": job.last_error,
                    "job": job.id,
                    "kind": job.kind,
                },
            )
            c.state = "failed"
            out.append(c.id)
    for cid in out:  # committed: its partial table is no longer needed
        svc._assemblies.drop(cid)
    return out


def _cached(svc: CampaignService, campaign_id: int) -> Prepared | None:
    with svc._prepared_guard:
        got = svc._prepared.get(campaign_id)
        if got is not None:
            svc._prepared.move_to_end(campaign_id)
        return got


def prepare(svc: CampaignService, campaign_id: int) -> Prepared:
    got = _cached(svc, campaign_id)
    if got is not None:
        return got
    # one load per campaign at a time: a second request waits for the first one's table
    # rather than reading (and holding) another copy of it
    with svc._load_lock(campaign_id):
        got = _cached(svc, campaign_id)
        return got if got is not None else _load_prepared(svc, campaign_id)


def _load_prepared(svc: CampaignService, campaign_id: int) -> Prepared:
    with svc._sf() as s:
        c = create.get_campaign(svc, s, campaign_id)
        if kcell.is_kcell_spec(c.spec):
            raise kcell.not_finite(campaign_id)
        if c.state == "precomputing":
            raise Conflict(
                f"campaign {campaign_id} is still precomputing; poll "
                f"GET /campaigns/{campaign_id} until its status is ready"
            )
        if c.state == "failed":
            bad = s.scalars(
                select(Job)
                .where(
                    Job.campaign_id == c.id,
                    Job.kind.in_(PRECOMPUTE_KINDS),
                    Job.status == "failed",
                )
                .order_by(Job.finished_at, Job.id)
            ).first()
            if bad is None:
                bad = s.scalars(
                    select(Job).where(Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE)
                ).first()
            raise Conflict(
                f"campaign {campaign_id}: precomputation failed: "
                f"{failure(bad) if bad else 'unknown error'}"
            )
        spec = CampaignSpec.model_validate(c.spec, context=STORED)  # checked when stored
        done = c.state == "done"
        # plain rows, not ORM objects (20,000 of them for a large campaign), the systems as
        # their JSON text (parsed when used: WireSystems)
        ctrl = s.execute(
            select(Controller.id, Controller.name, sql_cast(Controller.system, Text).label("text"))
            .where(Controller.campaign_id == c.id)
            .order_by(Controller.index)
        ).all()
        pre = s.scalars(
            select(Job).where(Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE)
        ).one()
        res = pre.result or {}
        margins = {
            int(cid): b
            for cid, b in s.execute(
                select(ModelMargin.controller_id, ModelMargin.b).where(
                    ModelMargin.campaign_id == c.id
                )
            )
        }
        n = len(ctrl)
        assembled = svc._assemblies.take(c.id, n)  # filled as the tiles committed
        if assembled is not None:
            table = assembled
        else:
            chunks = s.scalars(
                select(GapTableChunk)
                .where(GapTableChunk.campaign_id == c.id)
                .execution_options(yield_per=1)  # one chunk's bytes in memory at a time
            )
            table = compact_table(n, chunks)
    W_i, W_o = res.get("W_i"), res.get("W_o")
    systems = WireSystems([x.text for x in ctrl])
    prepared = Prepared(
        campaign_id=campaign_id,
        spec=spec,
        ids=[x.name for x in ctrl],
        systems=systems,
        controllers=ScaledControllers(systems, W_i, W_o),
        db_ids=[x.id for x in ctrl],
        W_i=W_i,
        W_o=W_o,
        b_model=np.array([margins[x.id] for x in ctrl], dtype=float),
        nugap=table,
        band_edges=floats(res["band_edges"]),
        points=floats(res["points"]),
        finished=done,
    )
    with svc._prepared_guard:
        svc._prepared[campaign_id] = prepared
        finished = [cid for cid, p in svc._prepared.items() if p.finished]  # oldest first
        for cid in finished[: max(0, len(finished) - MAX_FINISHED_PREPARED)]:
            del svc._prepared[cid]
        sizes = {cid: p.nbytes() for cid, p in svc._prepared.items()}
        total = sum(sizes.values())
        while total > PREPARED_CACHE_BYTES and len(svc._prepared) > 1:
            cid, _ = svc._prepared.popitem(last=False)
            total -= sizes[cid]
    return prepared


def load(svc: CampaignService, campaign_id: int) -> Loaded:
    p = prepare(svc, campaign_id)
    tests: list[TestFact] = []
    kappa_points: dict[str, FloatArray] = {}
    frf: dict[str, np.ndarray] = {}
    truths: dict[str, Any] = {}
    exact_gaps: dict[tuple[int, int], tuple[float, bool]] = {}
    kappa_bands: dict[tuple[str, int], FloatArray] = {}
    with svc._sf() as s:
        for e in s.scalars(
            select(Estimate).where(Estimate.campaign_id == campaign_id).order_by(Estimate.id)
        ):
            d = e.detail or {}
            tid = d["test_id"]
            tests.append(
                TestFact(
                    tid,
                    int(d["index"]),
                    float(e.b_lower or 0.0),
                    float(e.b_upper or 0.0),
                    cast(Any, e.bound_kind),
                    bool(d["stable"]),
                    e.confidence,
                    None if d.get("band_lower") is None else floats(d["band_lower"]),
                    None if d.get("points") is None else floats(d["points"]),
                    None if d.get("point_upper") is None else floats(d["point_upper"]),
                )
            )
            if d.get("kappa_points") is not None:
                kappa_points[tid] = np.array(d["kappa_points"], dtype=float)
            if d.get("plant_frf") is not None:
                frf[tid] = np.array(d["plant_frf"]["re"], dtype=float) + 1j * np.array(
                    d["plant_frf"]["im"], dtype=float
                )
            truths[tid] = d.get("evidence", {}).get("truth")
        jobs = s.execute(
            select(Job.kind, Job.payload, Job.result).where(
                Job.campaign_id == campaign_id, Job.status == "done", Job.kind.in_(FACT_KINDS)
            )
        ).all()
    for kind, payload, result in jobs:
        if kind == KIND_EXACT_GAP:
            exact_gaps[(payload["i"], payload["j"])] = (
                float(result["nugap_upper"]),
                bool(result["wnc"]),
            )
        else:
            kappa_bands[(payload["test_id"], payload["j"])] = floats(result["kappa_bands"])
    return Loaded(p, tests, exact_gaps, kappa_bands, kappa_points, frf, truths)
