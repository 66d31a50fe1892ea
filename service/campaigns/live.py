"""Live tests streamed by labs (ccert.schemas.lab_stream): the coordinator's side.

A stream is stored as it arrives (``lab_streams``, ``lab_stream_batches``): batch ``seq`` is
stored exactly once, in order, so a lab that resends from the last acknowledged batch after a
dropped link loses and duplicates nothing, and a coordinator restarted mid-stream rebuilds
the running estimate from the stored batches.

While it runs, the test is estimated by :class:`~ccert.workers.live_test.LiveTest`
(Holzel–Morelli recursive least squares per sample; Park Thm 4.3.1's deterministic bound at
every completed period) and each reply carries the stop rule:

* **unsafe**: output growth, or the live margin under the margin floor (the stricter of the
  stream's ``margin_floor`` and the campaign's)
  (:func:`~ccert.workers.live_test.stop_rule`);
* **useless**: at a completed period, the deterministic bound of the whole planned record,
  predicted from the estimate so far (:func:`~ccert.workers.live_test.useless_rule`), can
  neither certify (b⁻ ≤ a_c) nor reject (b⁺ ≥ a_r) anything; the reason says what test
  would;
* **decided**: at a completed period with the deterministic bound b⁻ ≤ b ≤ b⁺, more data
  cannot change what the scheduler decides from this test.  A longer record's bounds stay
  within [b⁻', b⁺'] with b⁻' ≤ b ≤ b⁺, so the engine is planned three times with this test's
  fact: as measured [b⁻, b⁺], at its best for certification [b⁺, b⁺] and at its best for
  rejection [b⁻, b⁻].  The exact gaps δν⁺ the three plans ask for are computed on the spot
  (as the jobs would); when no fact is missing and the three give the same decisions, the
  test stops.  (The what-if facts are scalar: the record's band-wise facts, computed by
  the estimate job, can settle more than they; they never settle less than what is stored.)
  In a campaign with ``allow_statistical`` the same test runs on the cut's statistical
  bound (V̄ from the data) where the deterministic one does not settle, each look at
  1 − (1 − 0.95)/L for the test's L looks (Bonferroni); such a stop keeps the look's
  level, and the record is uploaded with ``noise_from_data`` 0.95 over the L looks
  (``noise_from_data_looks``): estimated at that level, a statistical fact labelled 0.95.
  A stream whose own priors give ``noise_from_data`` c has statistical bounds at every
  cut, each at 1 − (1 − c)/L, stops decided on them, and is useless when the planned
  length predicted with the cut's V̄ settles nothing; its record is uploaded at c over the
  L looks too.  There a test is useless only if the statistical bound of the planned
  length is predicted to settle nothing too.

The first stop is stored with its reason and sample count (audited ``lab_stream.stop``); a
lab that keeps sending is still acknowledged.  :meth:`LiveStreams.finish` cuts the stored
samples to whole periods (at an unsafe stop, if any) and uploads them as an ordinary record
(``test-upload/1`` through :func:`~ccert.service.campaigns.records.upload_record`, with the
idempotency key ``lab-stream:<stream_id>``): the same sha256 storage, estimate job and
certificate path as ``POST /campaigns/{id}/tests``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import select

from ccert.schemas.lab_stream import (
    LabBatch,
    LabFinish,
    LabOpen,
    LabReply,
    LabTest,
    LiveBound,
    LiveFrequencyPoint,
    LiveStreamView,
    LiveView,
    StopState,
)
from ccert.schemas.record_meta import RecordMeta
from ccert.schemas.record_upload import make_upload

from .. import engine
from ..db.models import LabStream, LabStreamBatch, PlantModel, TestRecord, audit, utcnow
from ..db.session import write_transaction
from ..errors import BadInput, Conflict, NotFound
from ..tokens import Identity
from . import precompute, records

if TYPE_CHECKING:
    from ccert.workers.live_test import LiveTest

    from .service import CampaignService

__all__ = ["IDLE_SECONDS", "LiveStreams"]

# An open stream's estimator (all its samples) is dropped from memory after this long
# without a request; its next batch rebuilds it from the stored batches, as after a restart.
IDLE_SECONDS = 900.0
# The coverage a statistical decided stop keeps over all the looks of one test (Bonferroni).
STATISTICAL_CONFIDENCE = 0.95


@dataclass
class _Running:
    """A stream's estimator, fed with the stored samples in order."""

    test: LiveTest
    index: int  # the tested controller's index in the campaign
    floor: float | None  # the stricter of the lab's and the campaign's margin floor
    certify_level: float  # the campaign's a_c and a_r (the useless rule)
    reject_level: float
    allow_statistical: bool = False  # the campaign's: a statistical decided stop is offered
    fed: int = 0
    used: float = 0.0  # time.monotonic() of the last request (idle ones are dropped)
    planned_end: int = 0  # the stream sample of the last cut the stop rules looked at
    planned_stop: StopState | None = None  # decided or useless at that period


def longer_record_changes_nothing(
    facts: engine.Facts,
    index: int,
    b_lower: float,
    b_upper: float,
    exact_gap: Callable[[int, int], tuple[float, bool]] | None = None,
) -> int | None:
    """Whether a longer test of controller ``index``, now bounded by b⁻ ≤ b ≤ b⁺, could
    change what the engine decides: None if it could, else how many controllers are
    decided with the test as it is.

    A longer record's valid bounds satisfy b⁻' ≤ b ≤ b⁺ and b⁺' ≥ b ≥ b⁻, so no fact it
    gives certifies more than [b⁺, b⁺] nor rejects more than [b⁻, b⁻]; when the plans with
    [b⁻, b⁺], [b⁺, b⁺] and [b⁻, b⁻] need no fact that is still missing and have the same
    decisions, more data changes nothing (a pure function of the facts, like
    ``engine.plan``).

    Parameters
    ----------
    facts : Facts
        The campaign's stored facts (without the running test).
    index : int
        The tested controller.
    b_lower, b_upper : float
        The running test's deterministic bound.
    exact_gap : callable or None
        (i, j) → (δν⁺, WNC holds), the exact gap the engine would ask a job for: the pairs
        the what-if plans need are filled in with it (the same numbers the jobs compute
        once the record is stored), so that a need does not by itself mean "keep testing".

    Returns
    -------
    int or None
        The number of controllers decided with the test, or None (keep testing).
    """

    def outcome(lo: float, hi: float) -> tuple[Any, ...]:
        fact = engine.TestFact("live", index, lo, hi, "deterministic", True)
        pl = engine.plan(dataclasses.replace(facts, tests=[*facts.tests, fact]))
        return (
            {j: d.status for j, d in pl.decisions.items()},
            set(pl.need_exact_gaps),
            set(pl.need_kappa_bands),
        )

    cases = ((b_lower, b_upper), (b_upper, b_upper), (b_lower, b_lower))
    plans = [outcome(lo, hi) for lo, hi in cases]
    for _ in range(3):  # a filled gap can make the engine ask for the next one
        need = set().union(*(pl[1] for pl in plans)) - set(facts.exact_gaps)
        if exact_gap is None or not need:
            break
        facts = dataclasses.replace(
            facts, exact_gaps={**facts.exact_gaps, **{ij: exact_gap(*ij) for ij in sorted(need)}}
        )
        plans = [outcome(lo, hi) for lo, hi in cases]
    if any(pl[1] or pl[2] for pl in plans):
        return None  # a fact still missing could decide differently in one of them
    if plans[0] != plans[1] or plans[0] != plans[2]:
        return None
    return len(plans[0][0])


def _stored_stop(row: LabStream) -> StopState | None:
    """The stop rule stored with a stream, if it was stopped."""
    if row.stop_rule is None:
        return None
    return StopState(
        rule=row.stop_rule,
        reason=row.stop_reason or "",
        samples=int(row.stop_samples or 0),
        confidence=row.stop_confidence,
    )


def _geometry(design: dict[str, Any]) -> tuple[int, int, int]:
    """(N, K, E) of a design document: period, periods, experiments (the columns of Q)."""
    return int(design["n_period"]), int(design["periods"]), len(design["Q"][0])


class LiveStreams:
    """The live streams of a coordinator (module docstring).  Thread-safe: one stream's
    requests are handled one at a time."""

    def __init__(self, svc: CampaignService, idle_seconds: float = IDLE_SECONDS) -> None:
        self.svc = svc
        self.idle_seconds = idle_seconds
        self._running: dict[int, _Running] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        # the live view: a version per campaign, bumped at every change of one of its
        # streams; watchers poll it
        self._versions_lock = threading.Lock()
        self._versions: dict[int, int] = {}

    def _lock(self, stream_id: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(stream_id, threading.Lock())

    # ------------------------------------------------------------------ requests

    def handle(self, req: LabOpen | LabBatch | LabFinish, who: Identity) -> LabReply:
        """Answer one lab request of identity ``who`` (raises the service's errors)."""
        if who.role not in ("admin", "team"):
            raise BadInput(f"a {who.role} token cannot stream tests: use the lab's team token")
        actor = f"lab:{who.label or who.token_id}"
        with self._lock(req.stream_id):
            if isinstance(req, LabOpen):
                reply = self.open(req, who, actor)
            elif isinstance(req, LabBatch):
                reply = self.batch(req, who, actor)
            else:
                reply = self.finish(req, who, actor)
        with self.svc._sf() as s:
            cid = s.scalar(
                select(LabStream.campaign_id).where(LabStream.stream_id == req.stream_id)
            )
        if cid is not None:
            self._bump(int(cid))
        self.drop_idle(time.monotonic())
        return reply

    def drop_idle(self, now: float) -> list[int]:
        """Drop the estimators of streams idle for more than ``idle_seconds`` (a lab that
        left without finishing); returns their stream keys."""
        with self._guard:
            idle = [k for k, r in self._running.items() if now - r.used > self.idle_seconds]
            for k in idle:
                del self._running[k]
        return idle

    # ------------------------------------------------------------------ the live view

    def _bump(self, campaign_id: int) -> None:
        with self._versions_lock:
            self._versions[campaign_id] = self._versions.get(campaign_id, 0) + 1

    def version(self, campaign_id: int) -> int:
        """The campaign's view version: it grows at every change of one of its streams (the
        Server-Sent Events poll it without a thread, so that a watcher holds none)."""
        with self._versions_lock:
            return self._versions.get(campaign_id, 0)

    def view(self, campaign_id: int) -> LiveView:
        """The campaign's streams now (``GET /campaigns/{id}/live``)."""
        version = self.version(campaign_id)
        p = precompute.prepare(self.svc, campaign_id)
        names = dict(zip(p.db_ids, p.ids, strict=True))
        with self.svc._sf() as s:
            rows = list(
                s.scalars(
                    select(LabStream)
                    .where(LabStream.campaign_id == campaign_id)
                    .order_by(LabStream.id)
                )
            )
            records = {
                r.id: str((r.meta or {}).get("test_id"))
                for r in s.scalars(
                    select(TestRecord).where(
                        TestRecord.id.in_([x.test_record_id for x in rows if x.test_record_id])
                    )
                )
            }
            s.expunge_all()
        return LiveView(
            campaign_id=campaign_id,
            alpha=float(p.spec.alpha),
            version=version,
            streams=[
                self._stream_view(row, names, records.get(row.test_record_id or -1)) for row in rows
            ],
        )

    def _stream_view(
        self, row: LabStream, names: dict[int, str], test_id: str | None
    ) -> LiveStreamView:
        design = row.request["meta"]["design"]
        N, K, E = _geometry(design)
        dt = float(design["dt"])
        run = self._running.get(row.id)
        bounds = [LiveBound.model_validate(b) for b in row.bounds]
        freq: list[LiveFrequencyPoint] = []
        rule: Any = row.stop_rule or "continue"
        if run is not None:
            stat = run.test.status().statistical
            if stat is not None:
                r = np.abs(stat.response)  # (channels, bins)
                gain = np.sqrt(np.sum(r**2, axis=0))
                sig = np.sqrt(np.sum((r * stat.magnitude_sigma) ** 2, axis=0)) / np.maximum(
                    gain, 1e-300
                )
                omega = 2 * np.pi * run.test.bins / (N * dt)
                freq = [
                    LiveFrequencyPoint(omega=float(w), gain=float(g), sigma=float(x))
                    for w, g, x in zip(omega, gain, sig, strict=True)
                    if np.isfinite(g) and np.isfinite(x)
                ]
        stop = _stored_stop(row)
        return LiveStreamView(
            stream_id=row.stream_id,
            controller=names.get(row.controller_id, str(row.controller_id)),
            state="finished" if row.state == "finished" else "open",
            samples=row.samples,
            planned=E * K * N,
            periods=row.samples // N,
            n_period=N,
            bounds=bounds,
            stop=stop,
            rule=rule,
            frequency=freq,
            test_id=test_id,
        )

    def open(self, req: LabOpen, who: Identity, actor: str) -> LabReply:
        """Open stream ``req.stream_id``, or re-open it (resume) with the same content."""
        cid = req.campaign_id
        self._check_project(cid, who)
        p = precompute.prepare(self.svc, cid)  # NotFound, Conflict while precomputing
        name = req.meta.controller_id
        idx = p.index.get(name)
        if idx is None:
            raise BadInput(f"lab stream: controller {name!r} is not in campaign {cid}")
        dt = p.spec.plant.dt
        if dt is None or abs(req.meta.dt - dt) > 1e-12 * dt:
            raise BadInput(
                f"lab stream: campaign {cid} is "
                + ("continuous-time" if dt is None else f"sampled at {dt:g} s")
                + f"; the record's dt is {req.meta.dt:g} s (a record bounds the sampled loop)"
            )
        ny, nu = p.controllers[0].n_inputs, p.controllers[0].n_outputs
        if (len(req.meta.output_names), len(req.meta.input_names)) != (ny, nu):
            raise BadInput(
                f"lab stream: the record has {len(req.meta.output_names)} outputs and "
                f"{len(req.meta.input_names)} inputs, the campaign's plant {ny} and {nu}"
            )
        if req.priors.noise_from_data_looks is not None:
            raise BadInput(
                "lab stream: priors.noise_from_data_looks: the coordinator counts a live "
                "test's looks itself; give noise_from_data alone"
            )
        self._estimator(req, p, idx)  # refuses a design that cannot be estimated live
        doc = {
            "meta": req.meta.model_dump(mode="json"),
            "priors": req.priors.model_dump(mode="json", exclude_none=True),
            "margin_floor": req.margin_floor,
        }
        with write_transaction(self.svc._sf) as s:
            row = s.scalars(select(LabStream).where(LabStream.stream_id == req.stream_id)).first()
            if row is not None:
                if row.campaign_id != cid or row.request != doc:
                    raise Conflict(
                        f"lab stream {req.stream_id!r} was opened with other content: choose "
                        "a new stream id for a new test"
                    )
            else:
                row = LabStream(
                    stream_id=req.stream_id,
                    campaign_id=cid,
                    controller_id=p.db_ids[idx],
                    actor=actor,
                    request=doc,
                )
                s.add(row)
                s.flush()
                audit(
                    s,
                    actor=actor,
                    action="lab_stream.open",
                    entity="lab_stream",
                    entity_id=row.id,
                    after={"stream_id": req.stream_id, "campaign": cid, "controller": name},
                )
            return self._reply(row)

    def batch(self, req: LabBatch, who: Identity, actor: str) -> LabReply:
        """Store batch ``seq`` if it is the next one; answer with the stop rule."""
        with write_transaction(self.svc._sf) as s:
            row = self._row(s, req.stream_id, who)
            meta = RecordMeta.model_validate(row.request["meta"])
            if req.seq == row.next_seq and row.state == "open":
                channels = 2 * len(meta.design.channels)
                N, K, E = _geometry(row.request["meta"]["design"])
                n_record = E * K * N
                if req.channels != channels:
                    raise BadInput(
                        f"lab stream {req.stream_id!r}: a batch has {channels} channels "
                        f"(injected, y, u), this one {req.channels}"
                    )
                if req.start != row.samples:
                    raise Conflict(
                        f"lab stream {req.stream_id!r}: batch {req.seq} starts at sample "
                        f"{req.start}, the stream has {row.samples}"
                    )
                if row.samples + req.samples > n_record:
                    raise BadInput(
                        f"lab stream {req.stream_id!r}: the design records {n_record} "
                        f"samples; batch {req.seq} would make {row.samples + req.samples}"
                    )
                s.add(
                    LabStreamBatch(
                        stream_pk=row.id,
                        seq=req.seq,
                        start=req.start,
                        samples=req.samples,
                        channels=req.channels,
                        data=np.ascontiguousarray(req.array(), dtype="<f8").tobytes(),
                    )
                )
                row.next_seq += 1
                row.samples += req.samples
                row.updated_at = utcnow()
            # an earlier seq is a duplicate, a later one is answered with next_seq: either
            # way nothing is stored and the reply says where the stream is
        return self._advance(req.stream_id, who, actor)

    def finish(self, req: LabFinish, who: Identity, actor: str) -> LabReply:
        """Make the stored samples (whole periods, cut at the stop) an ordinary record."""
        with self.svc._sf() as s:
            row = self._row(s, req.stream_id, who)
            if row.state == "finished":  # a finish sent again (its reply was lost)
                N, _K, _E = _geometry(row.request["meta"]["design"])
                e, k = self._cut(row)
                if k == 0:
                    return self._reply(row)  # it ended without a whole period: no record
                rec = s.get(TestRecord, row.test_record_id) if row.test_record_id else None
                if rec is None:
                    raise NotFound(f"lab stream {req.stream_id!r}: its record was deleted")
                return self._reply(row).model_copy(
                    update={
                        "test": LabTest(
                            test_id=str((rec.meta or {}).get("test_id")),
                            sha256=rec.sha256,
                            samples=k * N * e,
                            duplicate=True,
                        )
                    }
                )
            if req.batches != row.next_seq:
                raise Conflict(
                    f"lab stream {req.stream_id!r}: {req.batches} batches sent, "
                    f"{row.next_seq} stored: resend from batch {row.next_seq}"
                )
            cid, stream_pk = row.campaign_id, row.id
            doc = dict(row.request)
            cut = self._cut(row)
            stop_confidence = row.stop_confidence if row.stop_rule == "decided" else None
            data = self._samples(s, row.id)
        meta = RecordMeta.model_validate(doc["meta"])
        N, K, _E = _geometry(doc["meta"]["design"])
        e, k = cut
        if k < 1:  # stopped (or ended) before one whole period: nothing to record
            with write_transaction(self.svc._sf) as s:
                row2 = s.get(LabStream, stream_pk)
                assert row2 is not None
                row2.state, row2.updated_at = "finished", utcnow()
                audit(
                    s,
                    actor=actor,
                    action="lab_stream.finish",
                    entity="lab_stream",
                    entity_id=stream_pk,
                    after={"test_id": None, "samples": 0, "why": "no whole period"},
                )
                reply = self._reply(row2)
            with self._guard:
                self._running.pop(stream_pk, None)
            return reply
        Q = [row_q[:e] for row_q in meta.design.Q]  # the first e experiments' columns
        short = meta.model_copy(
            update={"design": meta.design.model_copy(update={"periods": k, "Q": Q})}
        )
        ch = len(meta.design.channels)
        p = len(meta.output_names)
        # experiment i is rows [i·K·N, (i+1)·K·N) of the stream; the record keeps k periods
        # of the first e
        x = np.stack([data[i * K * N : i * K * N + k * N] for i in range(e)])
        priors = dict(doc["priors"])
        if stop_confidence is not None and "noise_from_data" not in priors:
            # stopped on a statistical bound of a deterministic stream: estimated so
            for name in ("noise_bound", "noise_amplitude"):
                priors.pop(name, None)
            priors["noise_from_data"] = STATISTICAL_CONFIDENCE
        if "noise_from_data" in priors:  # its bounds were looked at L times
            priors["noise_from_data_looks"] = self._looks(cid, meta)
        body = make_upload(
            RecordMeta.model_validate(short.model_dump()),
            x[:, :, :ch],
            x[:, :, ch : ch + p],
            x[:, :, ch + p :],
            priors,
        )
        out, new = records.upload_record(
            self.svc, cid, body, actor, idempotency_key=f"lab-stream:{req.stream_id}"
        )
        with write_transaction(self.svc._sf) as s:
            row2 = s.get(LabStream, stream_pk)
            assert row2 is not None
            row2.state = "finished"
            row2.test_record_id = out.get("test_record_id")
            row2.updated_at = utcnow()
            audit(
                s,
                actor=actor,
                action="lab_stream.finish",
                entity="lab_stream",
                entity_id=stream_pk,
                after={"test_id": out["test_id"], "sha256": out["sha256"], "samples": e * k * N},
            )
            reply = self._reply(row2)
        with self._guard:
            self._running.pop(stream_pk, None)
        return reply.model_copy(
            update={
                "test": LabTest(
                    test_id=out["test_id"],
                    sha256=out["sha256"],
                    samples=e * k * N,
                    duplicate=not new,
                )
            }
        )

    # ------------------------------------------------------------------ estimation

    def _advance(self, stream_id: str, who: Identity, actor: str) -> LabReply:
        """Feed the stored samples not yet estimated, decide the stop rule, store a stop."""
        from ccert.workers.live_test import stop_rule
        from ccert.workers.margin_from_data import GROWTH_RATIO

        with self.svc._sf() as s:
            row = self._row(s, stream_id, who)
            stream_pk, fed_to = row.id, row.samples
            run = self._running.get(stream_pk)
            if run is None:
                req = LabOpen.model_validate(
                    {
                        "credential": "-",
                        "campaign_id": row.campaign_id,
                        "stream_id": row.stream_id,
                        **{k: v for k, v in row.request.items() if v is not None},
                    }
                )
                p = precompute.prepare(self.svc, row.campaign_id)
                idx = p.index[req.meta.controller_id]
                floors = [f for f in (req.margin_floor, p.spec.margin_floor) if f is not None]
                run = _Running(
                    self._estimator(req, p, idx),
                    idx,
                    max(floors) if floors else None,
                    float(p.spec.certify_level),
                    float(p.spec.reject_level),
                    allow_statistical=bool(p.spec.allow_statistical),
                )
                with self._guard:
                    self._running[stream_pk] = run
            run.used = time.monotonic()
            if run.fed < fed_to:
                data = self._samples(s, stream_pk, from_sample=run.fed)
                ch = run.test.design.n_inputs
                run.test.add(data[:, :ch], data[:, ch:])
                run.fed += data.shape[0]
            cid, stored_rule = row.campaign_id, row.stop_rule
        status = run.test.status()
        stop = None
        rule = stop_rule(run.test, status, margin_floor=run.floor)
        new_period = status.bound is not None and status.bound.end > run.planned_end
        if rule.stop:
            stop = StopState(rule=rule.rule, reason=rule.reason, samples=status.samples)
        elif new_period:
            assert status.bound is not None
            run.planned_stop = None
            if status.bound.growth_ratio <= GROWTH_RATIO:
                # a record cut here that the estimate job flags for growth would be a
                # "not stable" fact, not the one the what-if plans assume: no planned stop
                run.planned_stop = (
                    self._decided(cid, run, status.bound)
                    or self._decided_statistical(cid, run, status.bound)
                    or self._useless(run, status.bound)
                )
        if status.bound is not None:
            run.planned_end = max(run.planned_end, status.bound.end)
        if stop is None:
            stop = run.planned_stop
        supersedes = stop is not None and (
            stored_rule is None or (stop.rule == "unsafe" and stored_rule != "unsafe")
        )  # an unsafe stop after a decided one (--until-end) is stored: it cuts the record
        if supersedes or new_period:
            with write_transaction(self.svc._sf) as s:
                row = self._row(s, stream_id, who)
                row.bounds = [b.model_dump() for b in self._bounds(run)]
                if supersedes and stop is not None:
                    row.stop_rule, row.stop_reason = stop.rule, stop.reason
                    row.stop_samples, row.stop_confidence = stop.samples, stop.confidence
                    audit(
                        s,
                        actor="coordinator",
                        action="lab_stream.stop",
                        entity="lab_stream",
                        entity_id=row.id,
                        after={
                            "rule": stop.rule,
                            "reason": stop.reason,
                            "samples": stop.samples,
                            "confidence": stop.confidence,
                        },
                    )
        with self.svc._sf() as s:
            return self._reply(self._row(s, stream_id, who))

    @staticmethod
    def _bounds(run: _Running) -> list[LiveBound]:
        """The deterministic bound of every completed period so far."""
        out = []
        for b in run.test.bounds:
            if b.estimate is not None:
                e = b.estimate.bound
                out.append(
                    LiveBound(
                        periods=b.periods,
                        experiments=b.experiments,
                        b_lower=e.b_lower,
                        b_upper=e.b_upper,
                        kind=e.kind,
                    )
                )
        return out

    def _decided(self, campaign_id: int, run: _Running, bound: Any) -> StopState | None:
        """``decided`` when a longer record cannot change the plan (module docstring).  A
        stream whose priors estimate V̄ from the data (``noise_from_data`` c) has
        statistical bounds at every cut, each at 1 − (1 − c)/L."""
        est = bound.estimate
        if est is None:
            return None
        if est.bound.kind == "deterministic":
            return self._decided_on(campaign_id, run, bound, est.bound, "", None)
        c = run.test.confidence
        if c is None:
            return None
        conf = run.test.look_confidence()
        what = (
            f" the statistical bound (V̄ from the data, confidence {conf:.4g} at this look, "
            f"≥ {c:g} over the test's {len(run.test.cuts)} looks)"
        )
        return self._decided_on(campaign_id, run, bound, est.bound, what, conf)

    def _decided_statistical(self, campaign_id: int, run: _Running, bound: Any) -> StopState | None:
        """In a campaign that allows statistical bounds: ``decided`` when the statistical
        bound of the same cut (V̄ from the data, :meth:`LiveTest.statistical_bound`) settles
        what a longer record could, at the per-look confidence that keeps
        :data:`STATISTICAL_CONFIDENCE` over all the test's looks.  The stop carries that
        level; the record is uploaded with ``noise_from_data`` over the looks (finish)."""
        if not run.allow_statistical or run.test.priors is None:
            return None
        if run.test.confidence is not None:
            return None  # the stream's own bounds are statistical already (_decided)
        conf = run.test.look_confidence(STATISTICAL_CONFIDENCE)
        est = run.test.statistical_bound(bound, conf)
        if est is None or est.bound.b_lower > est.bound.b_upper:
            return None
        what = (
            f" the statistical bound (V̄ from the data, confidence {conf:.4g} at this look, "
            f"≥ {STATISTICAL_CONFIDENCE:g} over the test's {len(run.test.cuts)} looks)"
        )
        return self._decided_on(campaign_id, run, bound, est.bound, what, conf)

    def _decided_on(
        self,
        campaign_id: int,
        run: _Running,
        bound: Any,
        b: Any,
        what: str,
        confidence: float | None,
    ) -> StopState | None:
        """``decided`` on the bound ``b`` (b⁻, b⁺) of the cut ``bound``, or None."""
        lo, hi = float(b.b_lower), float(b.b_upper)
        settled = self._settled(campaign_id, run, lo, hi)
        if settled is None:
            return None
        return StopState(
            rule="decided",
            reason=f"after {bound.where()}{what} b⁻ = {lo:.4g}, b⁺ = {hi:.4g}: a longer "
            f"record cannot change the campaign's decisions ({settled} decided with it)",
            samples=bound.end,
            confidence=confidence,
        )

    def _settled(self, campaign_id: int, run: _Running, lo: float, hi: float) -> int | None:
        """How many decisions a fact b ∈ [lo, hi] of the tested controller settles for
        good (:func:`longer_record_changes_nothing`), or None."""
        loaded = precompute.load(self.svc, campaign_id)
        ctrls = loaded.prepared.controllers  # scaled, as the exact-gap jobs scale them

        def exact_gap(i: int, j: int) -> tuple[float, bool]:
            from ccert.workers.nugap import nugap

            r = nugap(ctrls[i], ctrls[j])
            return float(r.nugap_upper), bool(r.wnc.holds)

        return longer_record_changes_nothing(loaded.facts(), run.index, lo, hi, exact_gap)

    @staticmethod
    def _useless(run: _Running, bound: Any) -> StopState | None:
        """``useless`` when the planned length is predicted to settle nothing
        (:func:`~ccert.workers.live_test.useless_rule`)."""
        from ccert.workers.live_test import useless_rule

        rule = useless_rule(
            run.test,
            bound,
            certify_level=run.certify_level,
            reject_level=run.reject_level,
            statistical_confidence=run.test.look_confidence(STATISTICAL_CONFIDENCE)
            if run.allow_statistical and run.test.confidence is None
            else None,
        )
        if rule is None:
            return None
        return StopState(rule="useless", reason=rule.reason, samples=bound.end)

    def _estimator(self, req: LabOpen, p: Any, idx: int) -> LiveTest:
        """The live estimator of the stream's design with the upload's resolved priors."""
        from ccert.workers.live_test import LiveTest
        from ccert.workers.runtime.estimate_job import controller_at_bins, loop_priors

        from ..record_priors import PriorsError, resolve_priors

        try:
            pr = resolve_priors(
                req.priors, p.spec.priors, req.meta, allow_statistical=p.spec.allow_statistical
            )
        except PriorsError as exc:
            raise BadInput(f"lab stream: {exc}") from None
        with self.svc._sf() as s:
            model = s.scalars(
                select(PlantModel.system).where(PlantModel.campaign_id == req.campaign_id)
            ).one()
        priors, why = loop_priors(pr, model, p.systems[idx], p.W_i, p.W_o, float(req.meta.dt))
        if priors is None:
            raise BadInput(f"lab stream: {why}")
        design = req.meta.design.to_design()
        try:
            through = None
            if p.spec.estimate_through_controller:
                through = controller_at_bins(p.systems[idx], design)
            return LiveTest(
                design,
                n_outputs=len(req.meta.output_names),
                priors=priors,
                controller_bins=through,
                confidence=pr.confidence,
            )
        except ValueError as exc:
            raise BadInput(f"lab stream: {exc}") from None

    # ------------------------------------------------------------------ storage

    def _check_project(self, campaign_id: int, who: Identity) -> None:
        if who.role != "admin":
            self.svc.check_campaign_project(campaign_id, who.project_id)

    def _row(self, s: Any, stream_id: str, who: Identity) -> LabStream:
        row: LabStream | None = s.scalars(
            select(LabStream).where(LabStream.stream_id == stream_id)
        ).first()
        if row is None:
            raise NotFound(f"no lab stream {stream_id!r}: open it first (lab.open)")
        try:
            self._check_project(row.campaign_id, who)
        except NotFound:
            raise NotFound(f"no lab stream {stream_id!r}: open it first (lab.open)") from None
        return row

    @staticmethod
    def _samples(s: Any, stream_pk: int, from_sample: int = 0) -> Any:
        """The stored samples (rows [w, y, u]) from ``from_sample`` on, in order."""
        batches = list(
            s.scalars(
                select(LabStreamBatch)
                .where(
                    LabStreamBatch.stream_pk == stream_pk,
                    LabStreamBatch.start + LabStreamBatch.samples > from_sample,
                )
                .order_by(LabStreamBatch.seq)
            )
        )
        if not batches:
            return np.zeros((0, 0))
        return np.concatenate([b.array() for b in batches])[from_sample - batches[0].start :]

    def _cut(self, row: LabStream) -> tuple[int, int]:
        """(e, k): the record keeps k periods of the first e experiments, the latest whole
        periods stored (:func:`~ccert.workers.live_test.record_cut`; e = every experiment,
        or from m on through the controller), up to an unsafe stop if there was one ((0, 0):
        no record).  Samples a lab recorded after a decided or useless stop
        (``--until-end``) are kept."""
        from ccert.workers.live_test import experiments_needed, record_cut

        meta = RecordMeta.model_validate(row.request["meta"])
        design = meta.design.to_design()
        through = precompute.prepare(self.svc, row.campaign_id).spec.estimate_through_controller
        needed = experiments_needed(design, len(meta.output_names), through)
        cut_at = row.stop_samples if row.stop_rule == "unsafe" else None
        last = row.samples if cut_at is None else min(cut_at, row.samples)
        return record_cut(design, needed, last)

    def _looks(self, campaign_id: int, meta: RecordMeta) -> int:
        """L, the cuts at which the stream's stop rules looked at a bound
        (:func:`~ccert.workers.live_test.look_count`)."""
        from ccert.workers.live_test import look_count

        through = precompute.prepare(self.svc, campaign_id).spec.estimate_through_controller
        return look_count(meta.design.to_design(), len(meta.output_names), through)

    @staticmethod
    def _reply(row: LabStream) -> LabReply:
        periods = row.samples // max(1, int(row.request["meta"]["design"]["n_period"]))
        bound = LiveBound.model_validate(row.bounds[-1]) if row.bounds else None
        stop = _stored_stop(row)
        return LabReply(
            status="finished" if row.state == "finished" else "ok",
            stream_id=row.stream_id,
            next_seq=row.next_seq,
            samples=row.samples,
            periods=periods,
            bound=bound,
            stop=stop,
        )
