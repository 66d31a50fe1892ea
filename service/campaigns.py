"""The coordinator's service layer: campaigns, precomputation, tests, decisions, certificates.

The HTTP routers only translate HTTP to these calls.  Every number the engine uses is a
stored fact:

- the spec, plant model and controllers (``campaigns``, ``plant_models``, ``controllers``);
- the model margins b(P̂, C) (``model_margins``) and the gap table (``gap_table_chunks``),
  written by the ``campaign.precompute`` job, or for a table of more than one chunk by the
  ``campaign.margins`` and ``campaign.gap_chunk`` jobs its result enqueues (row blocks of the
  upper triangle, each equal to that block of the one-shot table; the campaign is ready in
  the transaction that stores the last of them);
- exact ν-gaps δν⁺ with their WNC outcome and band-wise κ⁺, written as the results of
  ``campaign.exact_gap`` / ``campaign.kappa_bands`` jobs (``jobs.result``);
- test results (``test_records`` content-addressed by sha256, with an ``estimates`` row):
  precomputed bounds are stored at once; a raw record (``test-upload/1``) is stored with a
  ``campaign.estimate`` job (priority 30) whose result, Park's deterministic bound and the
  band / point facts of ``ccert.workers.record_facts``, becomes the ``estimates`` row in
  the transaction that completes the job;
- decisions with their evidence (``decisions``), a cache of ``engine.plan`` over the above.

**The compute seam.**  All numerics the engine asks for are durable job rows with
self-contained payloads (systems, scaling, band edges; their wire form is
:mod:`ccert.schemas.messages`), executed by :func:`ccert.workers.runtime.jobs.run_campaign_job`, a
pure function.  In embedded mode (:class:`EmbeddedExecutor`) the coordinator claims and
completes those rows itself through :class:`~ccert.service.queue.JobQueue` (a background
thread for the precomputation; the request thread for the exact facts a plan needs).  Zenoh
workers claim the same kinds through the Dispatcher (``Settings.zenoh_listen``; the embedded
background thread is then off): their results go through :meth:`CampaignService.
store_worker_result`, which commits them with the same writer as the embedded executor, in
the transaction that completes the job under its fencing token.  (The pointwise κ at a
test's probe points is cheap and is computed by the coordinator when the test is recorded.)
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)
from sqlalchemy import Engine, event, func, select
from sqlalchemy.orm import Session, defer, sessionmaker

from ccert.schemas.campaign import Campaign as CampaignSpec
from ccert.schemas.documents import (
    SchemaError,
    find_nonfinite,
    format_validation_error,
    parse_campaign,
    parse_system,
)
from ccert.schemas.lti import SSSystem, TFSystem
from ccert.schemas.messages import CampaignJob, EstimateJob, JobResult
from ccert.schemas.record_upload import TestUpload
from ccert.workers.lti import FloatArray, StateSpace, common_dt

from .db.models import (
    ApiToken,
    Campaign,
    Controller,
    Decision,
    Estimate,
    GapTableChunk,
    Job,
    ModelMargin,
    PlantModel,
    TestRecord,
    audit,
    hash_token,
    store_test_record,
)
from .db.session import begin_immediate
from .engine import Facts, Plan, TestFact, plan
from .planning import proposal_design
from .queue import ClaimedJob, JobQueue, QueueError, _writer_lock
from .replanner import Replanner

KIND_PRECOMPUTE = "campaign.precompute"
KIND_EXACT_GAP = "campaign.exact_gap"
KIND_KAPPA_BANDS = "campaign.kappa_bands"
KIND_ESTIMATE = "campaign.estimate"
KIND_MARGINS = "campaign.margins"
KIND_GAP_CHUNK = "campaign.gap_chunk"
KINDS = (
    KIND_PRECOMPUTE,
    KIND_EXACT_GAP,
    KIND_KAPPA_BANDS,
    KIND_ESTIMATE,
    KIND_MARGINS,
    KIND_GAP_CHUNK,
)
# the precomputation: the precompute job, then (for a table of more than one chunk) the
# model-margin and gap-table chunk jobs its result enqueues; the campaign is ready once all
# are stored and failed if one of them fails for good
PRECOMPUTE_KINDS = (KIND_PRECOMPUTE, KIND_MARGINS, KIND_GAP_CHUNK)
# claim priority of the bulk precompute jobs (margins, chunks): below everything a request
# or the planner waits for
PRIORITY_BULK = 0
FACT_KINDS = (KIND_EXACT_GAP, KIND_KAPPA_BANDS)
# what a request that waits for facts may run itself: the exact facts, and the estimates of
# uploaded records (the next plan must see them)
WAIT_KINDS = (*FACT_KINDS, KIND_ESTIMATE)
# claim order: estimates of uploaded records (the test team waits) ahead of the planner's
# exact facts (20), the precomputation (10) and bulk work (0)
PRIORITY_ESTIMATE = 30

MAX_CONTROLLERS = 20_000
MAX_NAME = 200
ROLES = ("team", "worker", "admin")


# --------------------------------------------------------------------------- errors


PREPARED_CACHE = 16  # campaigns whose prepared data (systems, gap table) stay in memory


class ServiceError(Exception):
    """A refused request: ``status`` is the HTTP status, the message one line."""

    status = 400

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class BadInput(ServiceError):
    status = 422


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class ComputeFailed(ServiceError):
    status = 503


# --------------------------------------------------------------------------- wire models


class PlantFRF(BaseModel):
    """P(jω) at the campaign's probe points, shape (K, p, m), as real and imaginary parts."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    re: list[list[list[float]]]
    im: list[list[list[float]]]


class TestResultIn(BaseModel):
    """The outcome of one closed-loop test of a controller (the bounds of kind ``kind``)."""

    __test__ = False
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    controller_id: str = Field(
        min_length=1, max_length=MAX_NAME, description="the controller's id in the campaign"
    )
    b_lower: float = Field(ge=0.0, le=1.0, description="b⁻ ≤ b(P, C)")
    b_upper: float = Field(ge=0.0, le=1.0, description="b(P, C) ≤ b⁺")
    kind: Literal["exact", "deterministic", "statistical"]
    stable: bool
    confidence: float | None = Field(default=None, gt=0.0, lt=1.0)
    band_lower: list[float] | None = Field(
        default=None, description="β_k ≤ b(P,C)(ω) on band k of the campaign's band_edges"
    )
    points: list[float] | None = Field(default=None, description="probe frequencies (rad/s)")
    point_upper: list[float] | None = Field(
        default=None, description="b(P,C)(ω) ≤ point_upper[k] at points[k]"
    )
    plant_frf: PlantFRF | None = Field(
        default=None,
        description="plant response seen by the test at the campaign's points; "
        "ranks the next tests only, never decides",
    )
    evidence: dict[str, Any] = Field(
        default_factory=dict,
        description="what the bounds were derived from; "
        "{'truth': <lti system>} for simulated exact tests (needed for a certificate)",
    )

    @field_validator("evidence")
    @classmethod
    def _finite_evidence(cls, v: dict[str, Any]) -> dict[str, Any]:
        try:
            reject_nonfinite(v, "evidence")
        except BadInput as exc:
            raise ValueError(exc.message.removeprefix("evidence: ")) from None
        return v

    @model_validator(mode="after")
    def _consistent(self) -> TestResultIn:
        if self.b_lower > self.b_upper:
            raise ValueError(f"b_lower {self.b_lower} exceeds b_upper {self.b_upper}")
        if (self.points is None) != (self.point_upper is None):
            raise ValueError("give points and point_upper together")
        if self.points is not None and self.point_upper is not None:
            if len(self.points) != len(self.point_upper) or not self.points:
                raise ValueError("points and point_upper must be non-empty and equally long")
            if any(w < 0 for w in self.points):
                raise ValueError("points must be ≥ 0")
            if any(not 0.0 <= x <= 1.0 for x in self.point_upper):
                raise ValueError("point_upper values must be in [0, 1]")
        if self.band_lower is not None and any(not 0.0 <= x <= 1.0 for x in self.band_lower):
            raise ValueError("band_lower values must be in [0, 1]")
        if self.kind == "statistical" and self.confidence is None:
            raise ValueError("a statistical bound needs its confidence")
        return self

    def canonical(self) -> bytes:
        """Canonical JSON: the content that is hashed and stored."""
        return json.dumps(
            self.model_dump(mode="json"),
            sort_keys=True,
            separators=(",", ":"),
            ensure_ascii=False,
            allow_nan=False,
        ).encode()


def reject_nonfinite(data: Any, where: str) -> None:
    """Refuse NaN and ±inf anywhere in decoded JSON (Python's json accepts them)."""
    found = find_nonfinite(data)
    if found is not None:
        raise BadInput(f"{where}: {found[0]}: non-finite number {found[1]} is not allowed")


def parse_test_result(data: Any) -> TestResultIn:
    reject_nonfinite(data, "test result")
    try:
        return TestResultIn.model_validate(data)
    except ValidationError as err:
        raise BadInput(format_validation_error(err, "test result")) from None


def parse_test_upload(data: Any) -> TestUpload:
    """A raw-record upload (``test-upload/1``); NaN/inf are refused outside the arrays here
    and inside them by the record's validation (naming the array)."""
    if isinstance(data, TestUpload):
        return data
    if isinstance(data, dict):
        reject_nonfinite({k: v for k, v in data.items() if k != "record"}, "test record")
        rec = data.get("record")
        if isinstance(rec, dict):
            reject_nonfinite(rec.get("meta"), "test record: record.meta")
    try:
        return TestUpload.model_validate(data)
    except ValidationError as err:
        raise BadInput(format_validation_error(err, "test record")) from None


def is_record_upload(data: Any) -> bool:
    """Does a ``POST /campaigns/{id}/tests`` body carry a raw record (not bounds)?"""
    return isinstance(data, TestUpload) or (isinstance(data, dict) and "record" in data)


# --------------------------------------------------------------------------- helpers


def enc(x: float) -> float | str:
    """JSON-safe float: ±inf as the strings "inf"/"-inf" (band edges of continuous time)."""
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _floats(xs: Sequence[float | str]) -> FloatArray:
    return np.array([float(x) for x in xs], dtype=float)


def _scaled_controller(
    system: dict[str, Any], W_i: list[float] | None, W_o: list[float] | None
) -> StateSpace:
    from ccert.workers.margin import diag_scaling, scale_controller

    return scale_controller(
        parse_system(system, "controller"), diag_scaling(W_i), diag_scaling(W_o)
    )


def _jsonable(x: Any) -> Any:
    """Evidence as plain JSON: numpy values unwrapped, ±inf as "inf"/"-inf", NaN as null."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and math.isnan(x):
        return None  # enc would call it -inf
    if isinstance(x, float) and not math.isfinite(x):
        return enc(x)
    return x


# --------------------------------------------------------------------------- job numerics


_campaign_job: TypeAdapter[CampaignJob] = TypeAdapter(CampaignJob)


def run_job(kind: str, payload: dict[str, Any]) -> dict[str, Any]:
    """The numerics of one campaign job, as the JSON form of its wire result.

    :func:`ccert.workers.runtime.jobs.run_campaign_job`, which the Zenoh workers run too."""
    from ccert.workers.runtime.jobs import run_campaign_job

    if kind not in KINDS:
        raise ValueError(f"unknown job kind {kind!r}")
    job = _campaign_job.validate_python({**payload, "kind": kind})
    return run_campaign_job(job).model_dump(mode="json")


# --------------------------------------------------------------------------- executors


class Executor:
    """Where campaign jobs run.  ``notify`` says new jobs are queued; ``wait`` returns once
    the given jobs are done or failed."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def notify(self) -> None: ...

    def wait(self, job_ids: Sequence[int], timeout: float = 600.0) -> None: ...


class EmbeddedExecutor(Executor):
    """Runs the jobs in this process, through the durable queue (claim → compute → complete).

    A background thread takes the precomputation jobs; ``wait`` runs the exact-fact jobs in
    the caller's thread, so a request that needs them gets them at once.
    """

    WORKER_ID = "embedded"

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        on_done: Callable[[Session, ClaimedJob, dict[str, Any]], dict[str, Any]],
        *,
        background: bool = True,
    ) -> None:
        # background=False: no precompute thread (Zenoh workers take those jobs); ``wait``
        # still runs the exact-fact jobs a request needs in the caller's thread, or waits
        # for a worker that claimed them first
        self.background = background
        self._queue = JobQueue(session_factory, backoff_base=0.5, backoff_max=5.0)
        self._sf = session_factory
        self._on_done = on_done
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stopping.clear()
        if not self.background:
            return
        self._thread = threading.Thread(target=self._loop, name="ccert-embedded", daemon=True)
        self._thread.start()
        self.notify()

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None

    def notify(self) -> None:
        self._wake.set()

    def _loop(self) -> None:
        while not self._stopping.is_set():
            self._wake.wait(timeout=1.0)
            self._wake.clear()
            while not self._stopping.is_set() and self.run_one(KINDS):
                pass

    def run_one(self, kinds: Sequence[str]) -> bool:
        """Claim and run one job of ``kinds``; False if none is ready."""
        try:
            self._queue.expire_leases()
            job = self._queue.claim(self.WORKER_ID, kinds, lease_seconds=300.0)
        except Exception:  # the database is unavailable: try again later
            return False
        if job is None:
            return False
        try:
            result = run_job(job.kind, job.payload)
        except Exception as exc:  # a numerical failure: recorded on the job, retried
            msg = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            try:
                self._queue.fail(job.id, job.fencing_token, msg)
                if job.kind in PRECOMPUTE_KINDS and job.attempt >= job.max_attempts:
                    self._mark_failed(job, msg)
            except QueueError:
                pass
            return True
        try:
            self._queue.complete(
                job.id, job.fencing_token, lambda s, _row: self._on_done(s, job, result)
            )
        except QueueError:  # our lease was lost (expired and re-claimed): the other run wins
            pass
        return True

    def _mark_failed(self, job: ClaimedJob, msg: str) -> None:
        if job.campaign_id is None:
            return
        with _writer(self._sf) as s:
            c = s.get(Campaign, job.campaign_id)
            if c is not None and c.state == "precomputing":
                audit(
                    s,
                    actor=self.WORKER_ID,
                    action="campaign.precompute_failed",
                    entity="campaign",
                    entity_id=c.id,
                    before={"state": c.state},
                    after={"state": "failed", "error": msg, "job": job.id, "kind": job.kind},
                )
                c.state = "failed"

    def wait(self, job_ids: Sequence[int], timeout: float = 600.0) -> None:
        import time

        deadline = time.monotonic() + timeout
        pending = set(job_ids)
        while pending:
            with self._sf() as s:
                rows = s.execute(select(Job.id, Job.status).where(Job.id.in_(pending))).all()
            pending = {i for i, st in rows if st not in ("done", "failed")}
            if not pending:
                return
            if not self.run_one(WAIT_KINDS):
                if time.monotonic() > deadline:
                    raise ComputeFailed(f"{len(pending)} computations did not finish in time")
                time.sleep(0.05)


class CampaignJobQueue(JobQueue):
    """The queue the Zenoh Dispatcher serves: when a worker's failure, an expired or a
    revoked lease fails a precompute job for good, its campaign is marked ``failed`` (as the
    embedded executor does for its own attempts)."""

    def __init__(self, service: CampaignService, **kw: Any) -> None:
        super().__init__(service.session_factory, **kw)
        self._service = service

    def fail(self, job_id: int, fencing_token: int, error: str) -> str:
        status = super().fail(job_id, fencing_token, error)
        if status == "failed":
            self._service.mark_failed_precomputes()
        return status

    def expire_leases(self, now: Any = None) -> list[int]:
        ids = super().expire_leases(now)
        if ids:
            self._service.mark_failed_precomputes()
        return ids

    def revoke_worker(self, worker_id: str, reason: str = "worker revoked") -> list[int]:
        ids = super().revoke_worker(worker_id, reason)
        if ids:
            self._service.mark_failed_precomputes()
        return ids


@contextmanager
def _writer(sf: sessionmaker[Session]) -> Iterator[Session]:
    """One write transaction (serialized in-process and BEGIN IMMEDIATE on SQLite)."""
    engine = sf.kw["bind"]
    assert isinstance(engine, Engine)
    lock = _writer_lock(engine) if engine.dialect.name == "sqlite" else None
    with lock or nullcontext(), sf() as s, s.begin():
        begin_immediate(s)
        yield s


def _failure(job: Job) -> str:
    """A failed precompute-stage job's error, naming the part for margins and chunks."""
    err = job.last_error or "unknown error"
    p = job.payload or {}
    if job.kind == KIND_GAP_CHUNK:
        return f"gap-table chunk rows [{p.get('row_start')}, {p.get('row_stop')}): {err}"
    if job.kind == KIND_MARGINS:
        k0 = int(p.get("start", 0))
        return f"model margins of controllers [{k0}, {k0 + len(p.get('controllers', []))}): {err}"
    return err


def assemble_table(n: int, chunks: Iterable[GapTableChunk]) -> FloatArray:
    """The full n×n ν-gap table from its stored chunks: each block where it was computed,
    the rest of the symmetric table from the transpose (a chunked table stores row blocks of
    its upper triangle).  Raises if an entry is missing."""
    table = np.full((n, n), np.nan)
    for ch in chunks:
        v, _e = ch.unpack()
        table[ch.row_start : ch.row_stop, ch.col_start : ch.col_stop] = v
    missing = np.isnan(table)
    if missing.any():
        table[missing] = table.T[missing]
        if np.isnan(table).any():
            raise ComputeFailed(f"the gap table has {int(np.isnan(table).sum())} missing entries")
    return table


# --------------------------------------------------------------------------- prepared data


@dataclass
class Prepared:
    """A ready campaign's immutable facts, loaded once (spec, systems, margins, table)."""

    campaign_id: int
    spec: CampaignSpec
    ids: list[str]
    systems: list[dict[str, Any]]  # unscaled controller systems (wire form)
    controllers: list[StateSpace]  # scaled
    db_ids: list[int]
    W_i: list[float] | None
    W_o: list[float] | None
    b_model: FloatArray
    nugap: FloatArray
    band_edges: FloatArray
    points: FloatArray
    _bases: Any = None

    @property
    def index(self) -> dict[str, int]:
        return {c: k for k, c in enumerate(self.ids)}

    def bases(self) -> list[Any]:
        from ccert.workers.nugap import graph_basis

        if self._bases is None:
            self._bases = [graph_basis(c, self.points) for c in self.controllers]
        return cast(list[Any], self._bases)


@dataclass
class Loaded:
    prepared: Prepared
    tests: list[TestFact]
    exact_gaps: dict[tuple[int, int], tuple[float, bool]]
    kappa_bands: dict[tuple[str, int], FloatArray]
    kappa_points: dict[str, FloatArray]
    frf: dict[str, np.ndarray]
    truths: dict[str, Any]

    def facts(self) -> Facts:
        from .offline import _predict

        p = self.prepared
        predicted = _predict(p.controllers, p.points, self.frf, p.b_model) if self.frf else None
        return Facts(
            p.ids,
            p.b_model,
            p.nugap,
            self.tests,
            p.spec.certify_level,
            p.spec.reject_level,
            p.spec.strategy,
            p.spec.allow_statistical,
            self.exact_gaps,
            p.band_edges,
            self.kappa_bands,
            self.kappa_points,
            predicted,
        )


# --------------------------------------------------------------------------- the service


class CampaignService:
    def __init__(
        self,
        session_factory: sessionmaker[Session],
        *,
        n_bands: int = 24,
        executor: Executor | None = None,
        background: bool = True,
        chunk_entries: int | None = None,
        margin_block: int | None = None,
    ) -> None:
        """``background=False``: no embedded precompute thread (Zenoh workers run those
        jobs); exact gaps / κ bands a request needs are still computed in the request
        thread unless a worker claimed them first.

        ``chunk_entries``: target (SISO-equivalent) entries per gap-table chunk job, and
        ``margin_block``: controllers per model-margin job (None: the workers' defaults,
        ``ccert.workers.gaptable.DEFAULT_CHUNK_ENTRIES`` / ``MARGIN_JOB_CONTROLLERS``).  A
        table of one chunk is computed by the precompute job itself."""
        self._sf = session_factory
        self.session_factory = session_factory
        self.n_bands = n_bands
        self.chunk_entries = chunk_entries
        self.margin_block = margin_block
        self.executor: Executor = executor or EmbeddedExecutor(
            session_factory, self._store_result, background=background
        )
        # ready campaigns' prepared data (immutable once ready), least recently used last out:
        # unbounded, a long-running coordinator grew by megabytes per campaign
        self._prepared: OrderedDict[int, Prepared] = OrderedDict()
        self._prepared_guard = threading.Lock()
        self._levels: dict[int, tuple[float, float]] = {}  # certify/reject levels by campaign
        self._locks: dict[int, threading.Lock] = {}
        self._locks_guard = threading.Lock()
        # the recommended test length of a proposal (campaign, controller) → test_design
        self._designs: dict[tuple[int, int], dict[str, Any]] = {}
        # decisions of an uploaded record's estimate are stored when its job commits
        self.replanner = Replanner(lambda cid: self._plan(cid, "coordinator"))

    def _lock(self, campaign_id: int) -> threading.Lock:
        with self._locks_guard:
            return self._locks.setdefault(campaign_id, threading.Lock())

    # ------------------------------------------------------------------ tokens

    def create_token(self, role: str, label: str | None, actor: str) -> dict[str, Any]:
        import secrets

        if role not in ROLES:
            raise BadInput(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
        token = secrets.token_urlsafe(32)
        with _writer(self._sf) as s:
            row = ApiToken(token_hash=hash_token(token), role=role, label=label)
            s.add(row)
            s.flush()
            audit(
                s,
                actor=actor,
                action="token.create",
                entity="api_token",
                entity_id=row.id,
                after={"role": role, "label": label},
            )
        return {"id": row.id, "role": role, "label": label, "token": token}

    def ensure_token(self, token: str, role: str, label: str, actor: str = "bootstrap") -> None:
        """Store ``token`` with ``role`` unless it is already known (start-up bootstrap)."""
        with _writer(self._sf) as s:
            h = hash_token(token)
            if s.scalars(select(ApiToken).where(ApiToken.token_hash == h)).first() is None:
                row = ApiToken(token_hash=h, role=role, label=label)
                s.add(row)
                s.flush()
                audit(
                    s,
                    actor=actor,
                    action="token.create",
                    entity="api_token",
                    entity_id=row.id,
                    after={"role": role, "label": label},
                )

    # ------------------------------------------------------------------ campaigns

    def create_campaign(self, data: Any, actor: str) -> dict[str, Any]:
        """Validate a campaign spec, store it and queue its precomputation (one transaction)."""
        reject_nonfinite(data, "campaign")
        try:
            spec = parse_campaign(data, "campaign")
        except SchemaError as exc:
            raise BadInput(str(exc)) from None
        plant = spec.plant
        assert isinstance(plant, SSSystem | TFSystem)
        entries = spec.controller_entries()
        if len(entries) > MAX_CONTROLLERS:
            raise BadInput(
                f"campaign: controllers: {len(entries)} controllers, at most "
                f"{MAX_CONTROLLERS} allowed"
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
        with _writer(self._sf) as s:
            c = Campaign(
                name=name,
                state="precomputing",
                alpha=spec.alpha,
                strategy=spec.strategy,
                spec=stored_spec,
            )
            s.add(c)
            s.flush()
            s.add(PlantModel(campaign_id=c.id, name="model", system=plant.model_dump(mode="json")))
            s.add_all(
                [
                    Controller(
                        campaign_id=c.id,
                        name=e.id,
                        index=k,
                        system=e.system.model_dump(mode="json"),
                    )
                    for k, e in enumerate(entries)
                ]
            )
            layout = {
                k: v
                for k, v in (
                    ("chunk_entries", self.chunk_entries),
                    ("margin_block", self.margin_block),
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
                    "n_bands": self.n_bands,
                    **layout,
                },
                dedup_key=f"campaign:{c.id}:precompute",
                campaign_id=c.id,
                max_attempts=2,
            )
            s.add(job)
            s.flush()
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
                },
            )
            audit(
                s,
                actor=actor,
                action="job.enqueue",
                entity="job",
                entity_id=job.id,
                after={"kind": job.kind, "status": "queued", "priority": job.priority},
            )
            cid = c.id
        self.executor.notify()
        return {"id": cid, "status": "precomputing", "name": name, "controllers": len(entries)}

    def list_campaigns(self) -> list[dict[str, Any]]:
        with self._sf() as s:
            rows = s.scalars(select(Campaign).order_by(Campaign.id)).all()
            return [
                {
                    "id": c.id,
                    "name": c.name,
                    "status": c.state,
                    "alpha": c.alpha,
                    "strategy": c.strategy,
                }
                for c in rows
            ]

    def _campaign(self, s: Session, campaign_id: int) -> Campaign:
        c = s.get(Campaign, campaign_id)
        if c is None:
            raise NotFound(f"campaign {campaign_id} does not exist")
        return c

    def status(self, campaign_id: int) -> dict[str, Any]:
        self.replanner.settle(campaign_id)  # include the decisions of committed estimates
        with self._sf() as s:
            # the spec (all controller systems) is loaded only the first time: its levels are
            # cached, the spec never changes
            c = s.get(Campaign, campaign_id, options=[defer(Campaign.spec)])
            if c is None:
                raise NotFound(f"campaign {campaign_id} does not exist")
            n = (
                s.scalar(
                    select(func.count())
                    .select_from(Controller)
                    .where(Controller.campaign_id == c.id)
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
                s.scalar(
                    select(func.count()).select_from(Estimate).where(Estimate.campaign_id == c.id)
                )
                or 0
            )
            jobs = dict(
                s.execute(
                    select(Job.status, func.count())
                    .where(Job.campaign_id == c.id)
                    .group_by(Job.status)
                ).all()
            )
            pre = s.scalars(
                select(Job)
                .where(Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE)
                .options(defer(Job.payload))
            ).first()  # the payload is the spec
            progress = self._precompute_progress(s, c) if pre is not None else {}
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
                    "error": pre.last_error,
                    **progress,
                },
                "controller_ids": ids,
                "band_edges": None,
                "points": None,
                "scaling": None,
            }
            levels = self._levels.get(c.id)
            if levels is None:
                spec = CampaignSpec.model_validate(c.spec)
                levels = self._levels[c.id] = (spec.certify_level, spec.reject_level)
            out["certify_level"], out["reject_level"] = levels
            if pre is not None and pre.status == "done" and pre.result is not None:
                out["band_edges"] = pre.result["band_edges"]
                out["points"] = pre.result["points"]
                out["scaling"] = {
                    "W_i": pre.result["W_i"],
                    "W_o": pre.result["W_o"],
                    "how": pre.result["scaling"],
                }
            return out

    # ------------------------------------------------------------------ precompute results

    def _store_result(self, s: Session, job: ClaimedJob, result: dict[str, Any]) -> dict[str, Any]:
        """The embedded executor's result writer (inside the completing transaction)."""
        if job.kind == KIND_ESTIMATE:
            return self._commit_estimate(s, job.id, job.payload, EmbeddedExecutor.WORKER_ID, result)
        return self._commit_result(
            s,
            job.kind,
            job.campaign_id,
            EmbeddedExecutor.WORKER_ID,
            result,
            job_id=job.id,
            payload=job.payload,
        )

    def store_worker_result(self, s: Session, job: Job, result: JobResult) -> dict[str, Any] | None:
        """The Dispatcher's result writer: campaign kinds go through the embedded executor's
        writer (:meth:`_commit_result`), in the transaction ``queue.complete`` opened after
        checking the fencing token; the protocol's other kinds keep the default."""
        from .zenoh_transport import ResultKindError, default_store_result

        if job.kind not in KINDS:
            return default_store_result(s, job, result)
        if result.kind != job.kind:
            raise ResultKindError(
                f"job {job.id} is a {job.kind!r} job, the result is a {result.kind!r} result"
            )
        if job.kind == KIND_ESTIMATE:
            return self._commit_estimate(
                s, job.id, job.payload, job.lease_owner or "unknown", result.model_dump(mode="json")
            )
        return self._commit_result(
            s,
            job.kind,
            job.campaign_id,
            job.lease_owner or "unknown",
            result.model_dump(mode="json"),
            job_id=job.id,
            payload=job.payload,
        )

    def _commit_result(
        self,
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
            return self._commit_part(s, kind, cid, actor, result, job_id, payload)
        if kind != KIND_PRECOMPUTE:
            return result
        assert cid is not None
        c = s.get(Campaign, cid)
        if c is None:
            raise QueueError(f"campaign {cid} vanished")
        ctrl_ids = list(
            s.scalars(
                select(Controller.id)
                .where(Controller.campaign_id == cid)
                .order_by(Controller.index)
            )
        )
        pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == cid)).one()
        scaling = {"W_i": result["W_i"], "W_o": result["W_o"], "how": result["scaling"]}
        pm.scaling = scaling
        if result.get("chunks") is not None:
            return self._enqueue_parts(s, c, pm, len(ctrl_ids), actor, result)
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

    # ------------------------------------------------------------------ chunked precompute

    def _enqueue_parts(
        self, s: Session, c: Campaign, pm: PlantModel, n: int, actor: str, result: dict[str, Any]
    ) -> dict[str, Any]:
        """A chunked precompute result: enqueue its ``campaign.margins`` and
        ``campaign.gap_chunk`` jobs (self-contained payloads, dedup keys
        ``campaign:<id>:margins:<k0>`` / ``campaign:<id>:chunk:<r0>:<c0>``) in the transaction
        that completes the precompute job."""
        from .zenoh_transport import ResultKindError

        if result.get("n_controllers") != n:
            raise ResultKindError(
                f"campaign {c.id} has {n} controllers, the precompute "
                f"result lays out {result.get('n_controllers')}"
            )
        systems = [
            x.system
            for x in s.scalars(
                select(Controller).where(Controller.campaign_id == c.id).order_by(Controller.index)
            )
        ]
        common = {
            "campaign_id": c.id,
            "plant": pm.system,
            "W_i": result["W_i"],
            "W_o": result["W_o"],
        }
        have = set(s.scalars(select(Job.dedup_key).where(Job.campaign_id == c.id)))
        jobs: list[Job] = []
        for k0, k1 in result["margin_blocks"]:
            jobs.append(
                Job(
                    kind=KIND_MARGINS,
                    payload={**common, "start": k0, "controllers": systems[k0:k1]},
                    dedup_key=f"campaign:{c.id}:margins:{k0}",
                )
            )
        for r0, r1 in result["chunks"]:
            jobs.append(
                Job(
                    kind=KIND_GAP_CHUNK,
                    payload={
                        **common,
                        "row_start": r0,
                        "row_stop": r1,
                        "n": n,
                        "controllers": systems[r0:],
                        "omega": result["omega"],
                    },
                    dedup_key=f"campaign:{c.id}:chunk:{r0}:{r0}",
                )
            )
        for job in jobs:
            if job.dedup_key in have:
                continue
            job.status, job.priority, job.campaign_id, job.max_attempts = (
                "queued",
                PRIORITY_BULK,
                c.id,
                3,
            )
            s.add(job)
            s.flush()
            audit(
                s,
                actor=actor,
                action="job.enqueue",
                entity="job",
                entity_id=job.id,
                after={"kind": job.kind, "status": "queued", "priority": job.priority},
            )
        self.executor.notify()
        return {
            **{k: result[k] for k in ("band_edges", "points", "W_i", "W_o", "scaling", "n_omega")},
            "layout": {"chunks": result["chunks"], "margin_blocks": result["margin_blocks"]},
        }

    def _commit_part(
        self,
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

        from .zenoh_transport import ResultKindError

        # serializes the parts of one campaign (PostgreSQL; SQLite has one writer), so that
        # exactly one transaction sees the last part stored
        c = s.scalars(select(Campaign).where(Campaign.id == cid).with_for_update()).first()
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
        else:
            co = TableChunkOutcome.model_validate(result)
            r0, r1, n = int(payload["row_start"]), int(payload["row_stop"]), int(payload["n"])
            if (co.row_start, co.row_stop, co.col_start, co.col_stop) != (r0, r1, r0, n):
                raise ResultKindError(
                    f"job {job_id} computes rows [{r0}, {r1}) × columns [{r0}, {n}), the "
                    f"result has [{co.row_start}, {co.row_stop}) × [{co.col_start}, "
                    f"{co.col_stop})"
                )
            found = s.scalars(
                select(GapTableChunk.id).where(
                    GapTableChunk.campaign_id == cid,
                    GapTableChunk.row_start == r0,
                    GapTableChunk.col_start == r0,
                )
            ).first()
            if found is None:
                s.add(
                    GapTableChunk(
                        campaign_id=cid,
                        row_start=r0,
                        row_stop=r1,
                        col_start=r0,
                        col_stop=n,
                        encoding=GapTableChunk.ENCODING,
                        values=co.value_bytes(),
                        exact_flags=co.exact_bytes(),
                        job_id=job_id,
                    )
                )
            summary = {
                "row_start": r0,
                "row_stop": r1,
                "col_start": r0,
                "col_stop": n,
                "lemma_pairs": co.lemma_pairs,
                "counted_pairs": co.counted_pairs,
            }
        s.flush()
        self._ready_if_complete(s, c, actor)
        return summary

    @staticmethod
    def _ready_if_complete(s: Session, c: Campaign, actor: str) -> None:
        """``ready`` once every chunk job's chunk and every controller's margin is stored."""
        if c.state != "precomputing":
            return

        def count(q: Any) -> int:
            return int(s.scalar(q) or 0)

        n = count(
            select(func.count()).select_from(Controller).where(Controller.campaign_id == c.id)
        )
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

    @staticmethod
    def _precompute_progress(s: Session, c: Campaign) -> dict[str, Any]:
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
                .where(
                    Job.campaign_id == c.id, Job.kind.in_(PRECOMPUTE_KINDS), Job.status == "failed"
                )
                .order_by(Job.finished_at, Job.id)
            ).first()
            if bad is not None:
                out["error"] = _failure(bad)
        return out

    def mark_failed_precomputes(self, actor: str = "coordinator") -> list[int]:
        """Campaigns still precomputing one of whose precompute, margin or table-chunk jobs
        failed for good → ``failed`` with that job's error (the embedded executor does this
        itself; the workers' path calls it)."""
        out: list[int] = []
        with _writer(self._sf) as s:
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
        return out

    # ------------------------------------------------------------------ loading facts

    def _prepare(self, campaign_id: int) -> Prepared:
        with self._prepared_guard:
            got = self._prepared.get(campaign_id)
            if got is not None:
                self._prepared.move_to_end(campaign_id)
                return got
        with self._sf() as s:
            c = self._campaign(s, campaign_id)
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
                    f"{_failure(bad) if bad else 'unknown error'}"
                )
            spec = CampaignSpec.model_validate(c.spec)
            ctrl = s.scalars(
                select(Controller).where(Controller.campaign_id == c.id).order_by(Controller.index)
            ).all()
            pre = s.scalars(
                select(Job).where(Job.campaign_id == c.id, Job.kind == KIND_PRECOMPUTE)
            ).one()
            res = pre.result or {}
            margins = {
                m.controller_id: m.b
                for m in s.scalars(select(ModelMargin).where(ModelMargin.campaign_id == c.id))
            }
            n = len(ctrl)
            table = assemble_table(
                n, s.scalars(select(GapTableChunk).where(GapTableChunk.campaign_id == c.id))
            )
        W_i, W_o = res.get("W_i"), res.get("W_o")
        systems = [x.system for x in ctrl]
        prepared = Prepared(
            campaign_id=campaign_id,
            spec=spec,
            ids=[x.name for x in ctrl],
            systems=systems,
            controllers=[_scaled_controller(sy, W_i, W_o) for sy in systems],
            db_ids=[x.id for x in ctrl],
            W_i=W_i,
            W_o=W_o,
            b_model=np.array([margins[x.id] for x in ctrl], dtype=float),
            nugap=table,
            band_edges=_floats(res["band_edges"]),
            points=_floats(res["points"]),
        )
        with self._prepared_guard:
            self._prepared[campaign_id] = prepared
            while len(self._prepared) > PREPARED_CACHE:
                self._prepared.popitem(last=False)
        return prepared

    def _load(self, campaign_id: int) -> Loaded:
        p = self._prepare(campaign_id)
        tests: list[TestFact] = []
        kappa_points: dict[str, FloatArray] = {}
        frf: dict[str, np.ndarray] = {}
        truths: dict[str, Any] = {}
        exact_gaps: dict[tuple[int, int], tuple[float, bool]] = {}
        kappa_bands: dict[tuple[str, int], FloatArray] = {}
        with self._sf() as s:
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
                        None if d.get("band_lower") is None else _floats(d["band_lower"]),
                        None if d.get("points") is None else _floats(d["points"]),
                        None if d.get("point_upper") is None else _floats(d["point_upper"]),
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
                kappa_bands[(payload["test_id"], payload["j"])] = _floats(result["kappa_bands"])
        return Loaded(p, tests, exact_gaps, kappa_bands, kappa_points, frf, truths)

    # ------------------------------------------------------------------ planning

    def _fact_jobs(self, p: Prepared, pl: Plan, loaded: Loaded) -> list[Job]:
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

    def _enqueue(self, jobs: list[Job], actor: str) -> list[int]:
        ids: list[int] = []
        with _writer(self._sf) as s:
            for job in jobs:
                found = s.scalars(select(Job).where(Job.dedup_key == job.dedup_key)).first()
                if found is not None:
                    if found.status == "failed":
                        raise ComputeFailed(
                            f"computation {job.dedup_key} failed: {found.last_error}"
                        )
                    ids.append(found.id)
                    continue
                job.status, job.campaign_id = "queued", job.payload["campaign_id"]
                job.max_attempts = 3
                s.add(job)
                s.flush()
                audit(
                    s,
                    actor=actor,
                    action="job.enqueue",
                    entity="job",
                    entity_id=job.id,
                    after={"kind": job.kind, "status": "queued", "priority": job.priority},
                )
                ids.append(job.id)
        return ids

    def _plan(self, campaign_id: int, actor: str) -> tuple[Loaded, Plan]:
        """Plan over the stored facts, computing the exact facts it asks for, then store the
        decisions it proves.  Estimates of uploaded records still queued or running are
        waited for first (run here unless a worker has claimed them)."""
        self._await_estimates(campaign_id)
        with self._lock(campaign_id):
            for _round in range(100):
                loaded = self._load(campaign_id)
                pl = plan(loaded.facts())
                if not (pl.need_exact_gaps or pl.need_kappa_bands):
                    break
                ids = self._enqueue(self._fact_jobs(loaded.prepared, pl, loaded), actor)
                self.executor.notify()
                self.executor.wait(ids)
            else:  # pragma: no cover - the engine asks for finitely many facts
                raise ComputeFailed("planning did not converge")
            self._persist(loaded, pl, actor)
            return loaded, pl

    def _persist(self, loaded: Loaded, pl: Plan, actor: str) -> None:
        p = loaded.prepared
        tested = {t.controller for t in loaded.tests}
        with _writer(self._sf) as s:
            c = self._campaign(s, p.campaign_id)
            have = set(
                s.scalars(
                    select(Decision.controller_id).where(Decision.campaign_id == p.campaign_id)
                )
            )
            ctrl = {
                x.id: x
                for x in s.scalars(
                    select(Controller).where(Controller.campaign_id == p.campaign_id)
                )
            }
            for j, d in sorted(pl.decisions.items()):
                db_id = p.db_ids[j]
                if db_id in have:
                    continue
                ev = {
                    "tests": list(d.tests),
                    "inequality": d.inequality,
                    "bound": d.bound_kind,
                    **_jsonable(d.evidence),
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

    def _next_out(self, loaded: Loaded, pl: Plan) -> dict[str, Any]:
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
        design = self._designs.get(key)
        if design is None:
            design = self._designs[key] = proposal_design(loaded.prepared, top.controller)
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

    def next_test(self, campaign_id: int, actor: str) -> dict[str, Any]:
        loaded, pl = self._plan(campaign_id, actor)
        return self._next_out(loaded, pl)

    # ------------------------------------------------------------------ tests

    def record_test(
        self, campaign_id: int, data: Any, actor: str, idempotency_key: str | None = None
    ) -> tuple[dict[str, Any], bool]:
        """Store a test result (idempotent on its content and on ``idempotency_key``), then
        re-plan.  Returns the response and whether the result is new."""
        from ccert.workers.nugap import graph_basis, kappa_from_bases

        body = data if isinstance(data, TestResultIn) else parse_test_result(data)
        p = self._prepare(campaign_id)
        idx = p.index.get(body.controller_id)
        if idx is None:
            raise BadInput(
                f"test result: controller_id: {body.controller_id!r} is not a "
                f"controller of campaign {campaign_id}"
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
        kp = None
        if body.points is not None:
            pts = np.array(body.points, dtype=float)
            Qi = graph_basis(p.controllers[idx], pts)
            same = pts.shape == p.points.shape and bool(np.all(pts == p.points))
            bases = p.bases() if same else [graph_basis(c, pts) for c in p.controllers]
            kp = np.stack([kappa_from_bases(Qi, Q) for Q in bases])
        with self._lock(campaign_id):
            with _writer(self._sf) as s:
                c = self._campaign(s, campaign_id)
                k = (
                    s.scalar(
                        select(func.count())
                        .select_from(TestRecord)
                        .where(TestRecord.campaign_id == c.id)
                    )
                    or 0
                ) + 1
                test_id = f"T{k}:{body.controller_id}"
                rec, new = store_test_record(
                    s,
                    campaign_id=c.id,
                    controller_id=p.db_ids[idx],
                    raw=raw,
                    meta={"test_id": test_id, "kind": body.kind},
                    idempotency_key=idempotency_key,
                    actor=actor,
                )
                if new:
                    est = Estimate(
                        campaign_id=c.id,
                        controller_id=p.db_ids[idx],
                        test_record_id=rec.id,
                        b_lower=body.b_lower,
                        b_upper=body.b_upper,
                        bound_kind=body.kind,
                        confidence=body.confidence,
                        detail={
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
                    s.add(est)
                    s.flush()
                    audit(
                        s,
                        actor=actor,
                        action="estimate.create",
                        entity="estimate",
                        entity_id=est.id,
                        after={
                            "test_id": test_id,
                            "b_lower": body.b_lower,
                            "b_upper": body.b_upper,
                            "kind": body.kind,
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
                        "confidence": est.confidence,
                    },
                }
        loaded, pl = self._plan(campaign_id, actor)
        counts = {"certified": 0, "rejected": 0}
        for d in pl.decisions.values():
            counts[d.status] += 1
        counts["undecided"] = len(p.ids) - counts["certified"] - counts["rejected"]
        out["decisions"] = counts
        out["next"] = self._next_out(loaded, pl)
        if body.band_lower is None and p.spec.strategy == "ccert":
            out["warnings"] = [
                "no band facts (band_lower, points, point_upper): the ccert strategy can use "
                "only this test's b bounds, as Park's ranking does; upload the frequency-wise "
                "bounds (or the raw record) for the frequency-wise inference"
            ]
        return out, new

    # ------------------------------------------------------------------ raw test records

    def upload_record(
        self, campaign_id: int, data: Any, actor: str, idempotency_key: str | None = None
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

        from .record_priors import PriorsError, resolve_priors

        body = parse_test_upload(data)
        p = self._prepare(campaign_id)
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
                f"test record: controller_id: {name!r} is not a controller of "
                f"campaign {campaign_id}"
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
        try:
            priors = resolve_priors(body.priors, p.spec.priors, rec)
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
        with self._lock(campaign_id):
            with _writer(self._sf) as s:
                c = self._campaign(s, campaign_id)
                k = (
                    s.scalar(
                        select(func.count())
                        .select_from(TestRecord)
                        .where(TestRecord.campaign_id == c.id)
                    )
                    or 0
                ) + 1
                test_id = f"T{k}:{name}"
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
                    requeued = self._requeue_failed_estimate(s, job_id, row.id, actor)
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
                    s.add(job)
                    s.flush()
                    row.meta = {**(row.meta or {}), "job_id": job.id}
                    audit(
                        s,
                        actor=actor,
                        action="job.enqueue",
                        entity="job",
                        entity_id=job.id,
                        after={
                            "kind": job.kind,
                            "status": "queued",
                            "priority": job.priority,
                            "test_id": test_id,
                        },
                    )
                    job_id = job.id
                out = {
                    "test_id": test_id,
                    "test_record_id": row.id,
                    "job_id": job_id,
                    "sha256": row.sha256,
                    "duplicate": not new,
                }
        if new or requeued:
            out["status"] = "estimating"
            self.executor.notify()
        else:
            out["status"] = self.test(campaign_id, test_id)["status"]
        if requeued:
            out["requeued"] = True
        return out, new

    @staticmethod
    def _requeue_failed_estimate(s: Session, job_id: Any, record_id: int, actor: str) -> bool:
        """A repeated upload of a record whose estimate job failed for good (e.g. its workers
        died) queues that job again; nothing else changes."""
        from .db.models import utcnow

        job = None if job_id is None else s.get(Job, int(job_id))
        if (
            job is None
            or job.status != "failed"
            or s.scalars(select(Estimate.id).where(Estimate.test_record_id == record_id)).first()
        ):
            return False
        before = {"status": job.status, "attempts": job.attempts, "error": job.last_error}
        job.status, job.attempts, job.run_after = "queued", 0, utcnow()
        job.lease_owner = job.lease_expires_at = job.finished_at = None
        audit(
            s,
            actor=actor,
            action="job.requeue",
            entity="job",
            entity_id=job.id,
            before=before,
            after={"status": "queued", "attempts": 0},
        )
        return True

    def _await_estimates(self, campaign_id: int) -> None:
        with self._sf() as s:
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
            self.executor.notify()
            self.executor.wait(ids)

    def _commit_estimate(
        self, s: Session, job_id: int, payload: dict[str, Any], actor: str, result: dict[str, Any]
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
            raise QueueError(
                format_validation_error(err, f"estimate job {job_id} result")
            ) from None
        if len(out.band_lower) != len(payload["band_edges"]) - 1 or out.points != payload["points"]:
            raise QueueError(
                f"estimate job {job_id}: the result's bands or points are not the campaign's"
            )
        meta = row.meta or {}
        warnings = list(out.warnings)
        level = float(CampaignSpec.model_validate(self._campaign(s, cid).spec).certify_level)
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
            confidence=None,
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
        s.add(est)
        s.flush()
        audit(
            s,
            actor=actor,
            action="estimate.create",
            entity="estimate",
            entity_id=est.id,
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
        event.listen(s, "after_commit", lambda _s: self.replanner.mark(cid), once=True)
        return {k: v for k, v in result.items() if k not in ("plant_frf_re", "plant_frf_im")}

    # ------------------------------------------------------------------ reading tests

    def _test_views(self, campaign_id: int, test_id: str | None = None) -> list[dict[str, Any]]:
        with self._sf() as s:
            self._campaign(s, campaign_id)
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
                {j.id: j for j in s.scalars(select(Job).where(Job.id.in_(job_ids)))}
                if job_ids
                else {}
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
                    "kind": est.bound_kind if est is not None else m.get("kind"),
                    "b_lower": None if est is None else est.b_lower,
                    "b_upper": None if est is None else est.b_upper,
                    "confidence": None if est is None else est.confidence,
                    "created_at": rec.created_at.isoformat(),
                }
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
                            "evidence": _jsonable(ev),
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
                            "error": job.last_error
                            if job is not None and status == "failed"
                            else None,
                        }
                    )
                out.append(v)
            return out

    def tests(self, campaign_id: int) -> dict[str, Any]:
        """The campaign's tests: uploaded results and records, their status and bounds."""
        views = self._test_views(campaign_id)
        counts = {"estimating": 0, "done": 0, "failed": 0}
        for v in views:
            counts[v["status"]] += 1
        return {"campaign": campaign_id, "counts": counts, "tests": views}

    def test(self, campaign_id: int, test_id: str) -> dict[str, Any]:
        """One test: its estimate and bounds, warnings, and the estimate job."""
        return self._test_views(campaign_id, test_id)[0]

    def decisions(self, campaign_id: int) -> dict[str, Any]:
        self.replanner.settle(campaign_id)  # include the decisions of committed estimates
        with self._sf() as s:
            c = self._campaign(s, campaign_id)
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
                    "evidence": ev,
                }
            )
        return {"campaign": campaign_id, "counts": counts, "controllers": out}

    # ------------------------------------------------------------------ certificate

    def certificate(self, campaign_id: int, actor: str) -> dict[str, Any]:
        """The certificate of the stored facts (``service.certificate`` format).

        Every test must have a derivation the verifier can recompute: kind ``exact`` with
        the simulated truth in ``evidence.truth`` (the same truth for all such tests), or an
        uploaded raw record (its canonical record and priors go into the certificate, and
        ``ccert verify`` re-runs the estimate).  Precomputed data-derived bounds have no
        verifiable derivation and are refused (409)."""
        from ccert.workers.margin import diag_scaling

        from .certificate import build_certificate, record_derivation
        from .offline import CampaignRun

        loaded, pl = self._plan(campaign_id, actor)
        if not loaded.tests:
            raise Conflict(f"campaign {campaign_id} has no tests yet: nothing to certify")
        derivations = self._record_derivations(campaign_id, record_derivation)
        exact = [t for t in loaded.tests if t.test_id not in derivations]
        truths = {json.dumps(loaded.truths.get(t.test_id), sort_keys=True) for t in exact}
        bad = [
            t.test_id for t in exact if t.kind != "exact" or loaded.truths.get(t.test_id) is None
        ]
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
            controllers=p.controllers,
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

    def _record_derivations(
        self, campaign_id: int, derive: Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]]
    ) -> dict[str, dict[str, Any]]:
        """test_id → derivation of every estimate made from an uploaded record."""
        from .db.models import TestBlob

        out: dict[str, dict[str, Any]] = {}
        with self._sf() as s:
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
