"""The coordinator's service layer: campaigns, precomputation, tests, decisions, certificates.

The HTTP routers only translate HTTP to these calls.  Every number the engine uses is a
stored fact:

- the spec, plant model and controllers (``campaigns``, ``plant_models``, ``controllers``);
- the model margins b(P̂, C) (``model_margins``) and the gap table (``gap_table_chunks``),
  written by the ``campaign.precompute`` job;
- exact ν-gaps δν⁺ with their WNC outcome and band-wise κ⁺, written as the results of
  ``campaign.exact_gap`` / ``campaign.kappa_bands`` jobs (``jobs.result``);
- test results (``test_records`` content-addressed by sha256, with an ``estimates`` row);
- decisions with their evidence (``decisions``), a cache of ``engine.plan`` over the above.

**The compute seam.**  All numerics the engine asks for are durable job rows with
self-contained payloads (systems, scaling, band edges; their wire form is
:mod:`ccert.schemas.messages`), executed by :func:`ccert.workers.jobs.run_campaign_job`, a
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

import json
import math
import threading
from collections.abc import Callable, Iterator, Sequence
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
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, sessionmaker

from ccert.schemas.campaign import Campaign as CampaignSpec
from ccert.schemas.io import SchemaError, format_validation_error, parse_campaign, parse_system
from ccert.schemas.lti import SSSystem, TFSystem
from ccert.schemas.messages import CampaignJob, JobResult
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
from .queue import ClaimedJob, JobQueue, QueueError, _writer_lock

KIND_PRECOMPUTE = "campaign.precompute"
KIND_EXACT_GAP = "campaign.exact_gap"
KIND_KAPPA_BANDS = "campaign.kappa_bands"
KINDS = (KIND_PRECOMPUTE, KIND_EXACT_GAP, KIND_KAPPA_BANDS)
FACT_KINDS = (KIND_EXACT_GAP, KIND_KAPPA_BANDS)

MAX_CONTROLLERS = 20_000
MAX_NAME = 200
ROLES = ("team", "worker", "admin")


# --------------------------------------------------------------------------- errors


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

    controller_id: str = Field(min_length=1, max_length=MAX_NAME,
                               description="the controller's id in the campaign")
    b_lower: float = Field(ge=0.0, le=1.0, description="b⁻ ≤ b(P, C)")
    b_upper: float = Field(ge=0.0, le=1.0, description="b(P, C) ≤ b⁺")
    kind: Literal["exact", "deterministic", "statistical"]
    stable: bool
    confidence: float | None = Field(default=None, gt=0.0, lt=1.0)
    band_lower: list[float] | None = Field(
        default=None, description="β_k ≤ b(P,C)(ω) on band k of the campaign's band_edges")
    points: list[float] | None = Field(default=None, description="probe frequencies (rad/s)")
    point_upper: list[float] | None = Field(
        default=None, description="b(P,C)(ω) ≤ point_upper[k] at points[k]")
    plant_frf: PlantFRF | None = Field(
        default=None, description="plant response seen by the test at the campaign's points; "
        "ranks the next tests only, never decides")
    evidence: dict[str, Any] = Field(
        default_factory=dict, description="what the bounds were derived from; "
        "{'truth': <lti system>} for simulated exact tests (needed for a certificate)")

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
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"),
                          ensure_ascii=False, allow_nan=False).encode()


def reject_nonfinite(data: Any, where: str) -> None:
    """Refuse NaN and ±inf anywhere in decoded JSON (Python's json accepts them)."""
    stack: list[tuple[Any, str]] = [(data, "")]
    while stack:
        x, path = stack.pop()
        if isinstance(x, float) and not math.isfinite(x):
            raise BadInput(f"{where}: {path.lstrip('.') or 'value'}: non-finite number {x} "
                           "is not allowed")
        if isinstance(x, dict):
            stack.extend((v, f"{path}.{k}") for k, v in x.items())
        elif isinstance(x, list):
            stack.extend((v, f"{path}[{k}]") for k, v in enumerate(x))


def parse_test_result(data: Any) -> TestResultIn:
    reject_nonfinite(data, "test result")
    try:
        return TestResultIn.model_validate(data)
    except ValidationError as err:
        raise BadInput(format_validation_error(err, "test result")) from None


# --------------------------------------------------------------------------- helpers


def enc(x: float) -> float | str:
    """JSON-safe float: ±inf as the strings "inf"/"-inf" (band edges of continuous time)."""
    return x if math.isfinite(x) else ("inf" if x > 0 else "-inf")


def _floats(xs: Sequence[float | str]) -> FloatArray:
    return np.array([float(x) for x in xs], dtype=float)


def _diag(d: Sequence[float] | None) -> FloatArray | None:
    return None if d is None else np.diag(np.asarray(d, dtype=float))


def _scaled_controller(system: dict[str, Any], W_i: list[float] | None,
                       W_o: list[float] | None) -> StateSpace:
    from ccert.workers.margin import scale_controller

    return scale_controller(parse_system(system, "controller"), _diag(W_i), _diag(W_o))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return enc(x)
    return x


# --------------------------------------------------------------------------- job numerics


_campaign_job: TypeAdapter[CampaignJob] = TypeAdapter(CampaignJob)


def run_job(kind: str, payload: dict[str, Any]) -> dict[str, Any]:
    """The numerics of one campaign job (:func:`ccert.workers.jobs.run_campaign_job`, which the
    Zenoh workers run too), as the JSON form of its wire result."""
    from ccert.workers.jobs import run_campaign_job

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

    def __init__(self, session_factory: sessionmaker[Session],
                 on_done: Callable[[Session, ClaimedJob, dict[str, Any]], dict[str, Any]],
                 *, background: bool = True) -> None:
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
                if job.kind == KIND_PRECOMPUTE and job.attempt >= job.max_attempts:
                    self._mark_failed(job, msg)
            except QueueError:
                pass
            return True
        try:
            self._queue.complete(job.id, job.fencing_token,
                                 lambda s, _row: self._on_done(s, job, result))
        except QueueError:  # our lease was lost (expired and re-claimed): the other run wins
            pass
        return True

    def _mark_failed(self, job: ClaimedJob, msg: str) -> None:
        if job.campaign_id is None:
            return
        with _writer(self._sf) as s:
            c = s.get(Campaign, job.campaign_id)
            if c is not None and c.state == "precomputing":
                audit(s, actor=self.WORKER_ID, action="campaign.precompute_failed",
                      entity="campaign", entity_id=c.id, before={"state": c.state},
                      after={"state": "failed", "error": msg})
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
            if not self.run_one(FACT_KINDS):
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
        from .runner import _predict

        p = self.prepared
        predicted = (_predict(p.controllers, p.points, self.frf, p.b_model)
                     if self.frf else None)
        return Facts(p.ids, p.b_model, p.nugap, self.tests, p.spec.certify_level,
                     p.spec.reject_level, p.spec.strategy, p.spec.allow_statistical,
                     self.exact_gaps, p.band_edges, self.kappa_bands, self.kappa_points,
                     predicted)


# --------------------------------------------------------------------------- the service


class CampaignService:
    def __init__(self, session_factory: sessionmaker[Session], *, n_bands: int = 24,
                 executor: Executor | None = None, background: bool = True) -> None:
        """``background=False``: no embedded precompute thread (Zenoh workers run those
        jobs); exact gaps / κ bands a request needs are still computed in the request
        thread unless a worker claimed them first."""
        self._sf = session_factory
        self.session_factory = session_factory
        self.n_bands = n_bands
        self.executor: Executor = executor or EmbeddedExecutor(
            session_factory, self._store_result, background=background)
        self._prepared: dict[int, Prepared] = {}
        self._locks: dict[int, threading.Lock] = {}
        self._locks_guard = threading.Lock()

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
            audit(s, actor=actor, action="token.create", entity="api_token", entity_id=row.id,
                  after={"role": role, "label": label})
        return {"id": row.id, "role": role, "label": label, "token": token}

    def ensure_token(self, token: str, role: str, label: str, actor: str = "bootstrap") -> None:
        """Store ``token`` with ``role`` unless it is already known (start-up bootstrap)."""
        with _writer(self._sf) as s:
            h = hash_token(token)
            if s.scalars(select(ApiToken).where(ApiToken.token_hash == h)).first() is None:
                row = ApiToken(token_hash=h, role=role, label=label)
                s.add(row)
                s.flush()
                audit(s, actor=actor, action="token.create", entity="api_token",
                      entity_id=row.id, after={"role": role, "label": label})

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
            raise BadInput(f"campaign: controllers: {len(entries)} controllers, at most "
                           f"{MAX_CONTROLLERS} allowed")
        name = spec.name or "campaign"
        if len(name) > MAX_NAME:
            raise BadInput(f"campaign: name: longer than {MAX_NAME} characters")
        long = next((e.id for e in entries if len(e.id) > MAX_NAME), None)
        if long is not None:
            raise BadInput(f"campaign: controllers: id {long[:40]!r}… is longer than "
                           f"{MAX_NAME} characters")
        P_hat = plant.to_state_space()
        ctrls = [e.system.to_state_space() for e in entries]
        try:
            common_dt(P_hat, *ctrls)
        except ValueError as exc:
            raise BadInput(f"campaign: {exc}") from None
        p, m = P_hat.n_outputs, P_hat.n_inputs
        if (ctrls[0].n_outputs, ctrls[0].n_inputs) != (m, p):
            raise BadInput(f"campaign: controllers are {ctrls[0].n_outputs}x"
                           f"{ctrls[0].n_inputs}, the {p}x{m} plant needs {m}x{p}")
        stored_spec = spec.model_dump(mode="json")
        with _writer(self._sf) as s:
            c = Campaign(name=name, state="precomputing", alpha=spec.alpha,
                         strategy=spec.strategy, spec=stored_spec)
            s.add(c)
            s.flush()
            s.add(PlantModel(campaign_id=c.id, name="model", system=plant.model_dump(mode="json")))
            s.add_all([Controller(campaign_id=c.id, name=e.id, index=k,
                                  system=e.system.model_dump(mode="json"))
                       for k, e in enumerate(entries)])
            job = Job(kind=KIND_PRECOMPUTE, status="queued", priority=10,
                      payload={"campaign_id": c.id, "spec": stored_spec,
                               "n_bands": self.n_bands},
                      dedup_key=f"campaign:{c.id}:precompute", campaign_id=c.id,
                      max_attempts=2)
            s.add(job)
            s.flush()
            audit(s, actor=actor, action="campaign.create", entity="campaign", entity_id=c.id,
                  after={"name": name, "controllers": len(entries), "alpha": spec.alpha,
                         "strategy": spec.strategy, "state": "precomputing"})
            audit(s, actor=actor, action="job.enqueue", entity="job", entity_id=job.id,
                  after={"kind": job.kind, "status": "queued", "priority": job.priority})
            cid = c.id
        self.executor.notify()
        return {"id": cid, "status": "precomputing", "name": name,
                "controllers": len(entries)}

    def list_campaigns(self) -> list[dict[str, Any]]:
        with self._sf() as s:
            rows = s.scalars(select(Campaign).order_by(Campaign.id)).all()
            return [{"id": c.id, "name": c.name, "status": c.state, "alpha": c.alpha,
                     "strategy": c.strategy} for c in rows]

    def _campaign(self, s: Session, campaign_id: int) -> Campaign:
        c = s.get(Campaign, campaign_id)
        if c is None:
            raise NotFound(f"campaign {campaign_id} does not exist")
        return c

    def status(self, campaign_id: int) -> dict[str, Any]:
        with self._sf() as s:
            c = self._campaign(s, campaign_id)
            n = s.scalar(select(func.count()).select_from(Controller)
                         .where(Controller.campaign_id == c.id)) or 0
            dec = dict(s.execute(select(Decision.outcome, func.count())
                                 .where(Decision.campaign_id == c.id)
                                 .group_by(Decision.outcome)).all())
            tests = s.scalar(select(func.count()).select_from(Estimate)
                             .where(Estimate.campaign_id == c.id)) or 0
            jobs = dict(s.execute(select(Job.status, func.count())
                                  .where(Job.campaign_id == c.id)
                                  .group_by(Job.status)).all())
            pre = s.scalars(select(Job).where(Job.campaign_id == c.id,
                                              Job.kind == KIND_PRECOMPUTE)).first()
            ids = list(s.scalars(select(Controller.name).where(Controller.campaign_id == c.id)
                                 .order_by(Controller.index)))
            completed_by: dict[str, dict[str, int]] = {}
            for owner, kind, cnt in s.execute(
                    select(Job.lease_owner, Job.kind, func.count())
                    .where(Job.campaign_id == c.id, Job.status == "done")
                    .group_by(Job.lease_owner, Job.kind)).all():
                completed_by.setdefault(str(owner), {})[str(kind)] = int(cnt)
            certified, rejected = int(dec.get("certified", 0)), int(dec.get("rejected", 0))
            out: dict[str, Any] = {
                "id": c.id, "name": c.name, "status": c.state, "alpha": c.alpha,
                "strategy": c.strategy,
                "certify_level": None, "reject_level": None,
                "counts": {"controllers": int(n), "tests": int(tests), "certified": certified,
                           "rejected": rejected, "undecided": int(n) - certified - rejected},
                "jobs": {str(k): int(v) for k, v in jobs.items()},
                "completed_by": completed_by,
                "precompute": None if pre is None else {
                    "status": pre.status, "attempts": pre.attempts, "error": pre.last_error},
                "controller_ids": ids, "band_edges": None, "points": None,
                "scaling": None,
            }
            spec = CampaignSpec.model_validate(c.spec)
            out["certify_level"], out["reject_level"] = spec.certify_level, spec.reject_level
            if pre is not None and pre.status == "done" and pre.result is not None:
                out["band_edges"] = pre.result["band_edges"]
                out["points"] = pre.result["points"]
                out["scaling"] = {"W_i": pre.result["W_i"], "W_o": pre.result["W_o"],
                                  "how": pre.result["scaling"]}
            return out

    # ------------------------------------------------------------------ precompute results

    def _store_result(self, s: Session, job: ClaimedJob, result: dict[str, Any]
                      ) -> dict[str, Any]:
        """The embedded executor's result writer (inside the completing transaction)."""
        return self._commit_result(s, job.kind, job.campaign_id, EmbeddedExecutor.WORKER_ID,
                                   result)

    def store_worker_result(self, s: Session, job: Job, result: JobResult
                            ) -> dict[str, Any] | None:
        """The Dispatcher's result writer: campaign kinds go through the embedded executor's
        writer (:meth:`_commit_result`), in the transaction ``queue.complete`` opened after
        checking the fencing token; the protocol's other kinds keep the default."""
        from .zenoh_transport import ResultKindError, default_store_result

        if job.kind not in KINDS:
            return default_store_result(s, job, result)
        if result.kind != job.kind:
            raise ResultKindError(f"job {job.id} is a {job.kind!r} job, the result is a "
                                  f"{result.kind!r} result")
        return self._commit_result(s, job.kind, job.campaign_id, job.lease_owner or "unknown",
                                   result.model_dump(mode="json"))

    def _commit_result(self, s: Session, kind: str, cid: int | None, actor: str,
                       result: dict[str, Any]) -> dict[str, Any]:
        """Store a campaign job's result (the JSON form of its wire result) in the
        transaction that completes the job; returns the ``jobs.result`` summary."""
        if kind != KIND_PRECOMPUTE:
            return result
        assert cid is not None
        c = s.get(Campaign, cid)
        if c is None:
            raise QueueError(f"campaign {cid} vanished")
        ctrl_ids = list(s.scalars(select(Controller.id).where(Controller.campaign_id == cid)
                                  .order_by(Controller.index)))
        pm = s.scalars(select(PlantModel).where(PlantModel.campaign_id == cid)).one()
        scaling = {"W_i": result["W_i"], "W_o": result["W_o"], "how": result["scaling"]}
        pm.scaling = scaling
        for k, (db_id, mr) in enumerate(zip(ctrl_ids, result["margins"], strict=True)):
            peak = mr["omega_peak"]
            s.add(ModelMargin(campaign_id=cid, controller_id=db_id, plant_model_id=pm.id,
                              b=float(result["b_model"][k]), b_lower=float(mr["b_lower"]),
                              stable=bool(mr["stable"]),
                              omega_peak=None if peak is None or not math.isfinite(peak)
                              else float(peak),
                              bound_kind=mr["bound_kind"], scaling=scaling))
        nug = np.asarray(result["nugap"], dtype=float)
        exact = np.asarray(result["exact"], dtype=bool)
        n = nug.shape[0]
        rows = max(1, 65_536 // max(n, 1))
        for r0 in range(0, n, rows):
            s.add(GapTableChunk.pack(campaign_id=cid, row_start=r0, col_start=0,
                                     values=nug[r0:r0 + rows], exact=exact[r0:r0 + rows]))
        audit(s, actor=actor, action="campaign.ready", entity="campaign",
              entity_id=cid, before={"state": c.state}, after={"state": "ready"})
        c.state = "ready"
        return {k: result[k] for k in ("band_edges", "points", "W_i", "W_o", "scaling",
                                       "n_omega")}

    def mark_failed_precomputes(self, actor: str = "coordinator") -> list[int]:
        """Campaigns still precomputing whose precompute job failed for good → ``failed``
        (the embedded executor does this itself; the workers' path calls it)."""
        out: list[int] = []
        with _writer(self._sf) as s:
            rows = s.execute(select(Campaign, Job.last_error).join(
                Job, Job.campaign_id == Campaign.id).where(
                Campaign.state == "precomputing", Job.kind == KIND_PRECOMPUTE,
                Job.status == "failed")).all()
            for c, err in rows:
                audit(s, actor=actor, action="campaign.precompute_failed", entity="campaign",
                      entity_id=c.id, before={"state": c.state},
                      after={"state": "failed", "error": err})
                c.state = "failed"
                out.append(c.id)
        return out

    # ------------------------------------------------------------------ loading facts

    def _prepare(self, campaign_id: int) -> Prepared:
        got = self._prepared.get(campaign_id)
        if got is not None:
            return got
        with self._sf() as s:
            c = self._campaign(s, campaign_id)
            if c.state == "precomputing":
                raise Conflict(f"campaign {campaign_id} is still precomputing; poll "
                               f"GET /campaigns/{campaign_id} until its status is ready")
            if c.state == "failed":
                pre = s.scalars(select(Job).where(Job.campaign_id == c.id,
                                                  Job.kind == KIND_PRECOMPUTE)).first()
                raise Conflict(f"campaign {campaign_id}: precomputation failed: "
                               f"{pre.last_error if pre else 'unknown error'}")
            spec = CampaignSpec.model_validate(c.spec)
            ctrl = s.scalars(select(Controller).where(Controller.campaign_id == c.id)
                             .order_by(Controller.index)).all()
            pre = s.scalars(select(Job).where(Job.campaign_id == c.id,
                                              Job.kind == KIND_PRECOMPUTE)).one()
            res = pre.result or {}
            margins = {m.controller_id: m.b for m in s.scalars(
                select(ModelMargin).where(ModelMargin.campaign_id == c.id))}
            n = len(ctrl)
            table = np.full((n, n), np.nan)
            for ch in s.scalars(select(GapTableChunk).where(GapTableChunk.campaign_id == c.id)):
                v, _e = ch.unpack()
                table[ch.row_start:ch.row_stop, ch.col_start:ch.col_stop] = v
        W_i, W_o = res.get("W_i"), res.get("W_o")
        systems = [x.system for x in ctrl]
        prepared = Prepared(
            campaign_id=campaign_id, spec=spec, ids=[x.name for x in ctrl], systems=systems,
            controllers=[_scaled_controller(sy, W_i, W_o) for sy in systems],
            db_ids=[x.id for x in ctrl], W_i=W_i, W_o=W_o,
            b_model=np.array([margins[x.id] for x in ctrl], dtype=float), nugap=table,
            band_edges=_floats(res["band_edges"]), points=_floats(res["points"]))
        self._prepared[campaign_id] = prepared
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
            for e in s.scalars(select(Estimate).where(Estimate.campaign_id == campaign_id)
                               .order_by(Estimate.id)):
                d = e.detail or {}
                tid = d["test_id"]
                tests.append(TestFact(
                    tid, int(d["index"]), float(e.b_lower or 0.0), float(e.b_upper or 0.0),
                    cast(Any, e.bound_kind), bool(d["stable"]), e.confidence,
                    None if d.get("band_lower") is None else _floats(d["band_lower"]),
                    None if d.get("points") is None else _floats(d["points"]),
                    None if d.get("point_upper") is None else _floats(d["point_upper"])))
                if d.get("kappa_points") is not None:
                    kappa_points[tid] = np.array(d["kappa_points"], dtype=float)
                if d.get("plant_frf") is not None:
                    frf[tid] = (np.array(d["plant_frf"]["re"], dtype=float)
                                + 1j * np.array(d["plant_frf"]["im"], dtype=float))
                truths[tid] = d.get("evidence", {}).get("truth")
            jobs = s.execute(select(Job.kind, Job.payload, Job.result).where(
                Job.campaign_id == campaign_id, Job.status == "done",
                Job.kind.in_(FACT_KINDS))).all()
        for kind, payload, result in jobs:
            if kind == KIND_EXACT_GAP:
                exact_gaps[(payload["i"], payload["j"])] = (float(result["nugap_upper"]),
                                                            bool(result["wnc"]))
            else:
                kappa_bands[(payload["test_id"], payload["j"])] = _floats(
                    result["kappa_bands"])
        return Loaded(p, tests, exact_gaps, kappa_bands, kappa_points, frf, truths)

    # ------------------------------------------------------------------ planning

    def _fact_jobs(self, p: Prepared, pl: Plan, loaded: Loaded) -> list[Job]:
        by_test = {t.test_id: t for t in loaded.tests}
        common = {"campaign_id": p.campaign_id, "W_i": p.W_i, "W_o": p.W_o}
        out = []
        for i, j in pl.need_exact_gaps:
            out.append(Job(kind=KIND_EXACT_GAP, priority=20,
                           payload={**common, "i": i, "j": j, "a": p.systems[i],
                                    "b": p.systems[j]},
                           dedup_key=f"campaign:{p.campaign_id}:gap:{i}:{j}"))
        for tid, j in pl.need_kappa_bands:
            i = by_test[tid].controller
            out.append(Job(kind=KIND_KAPPA_BANDS, priority=20,
                           payload={**common, "test_id": tid, "i": i, "j": j,
                                    "a": p.systems[i], "b": p.systems[j],
                                    "band_edges": [enc(float(x)) for x in p.band_edges]},
                           dedup_key=f"campaign:{p.campaign_id}:kappa:{tid}:{j}"))
        return out

    def _enqueue(self, jobs: list[Job], actor: str) -> list[int]:
        ids: list[int] = []
        with _writer(self._sf) as s:
            for job in jobs:
                found = s.scalars(select(Job).where(Job.dedup_key == job.dedup_key)).first()
                if found is not None:
                    if found.status == "failed":
                        raise ComputeFailed(f"computation {job.dedup_key} failed: "
                                            f"{found.last_error}")
                    ids.append(found.id)
                    continue
                job.status, job.campaign_id = "queued", job.payload["campaign_id"]
                job.max_attempts = 3
                s.add(job)
                s.flush()
                audit(s, actor=actor, action="job.enqueue", entity="job", entity_id=job.id,
                      after={"kind": job.kind, "status": "queued", "priority": job.priority})
                ids.append(job.id)
        return ids

    def _plan(self, campaign_id: int, actor: str) -> tuple[Loaded, Plan]:
        """Plan over the stored facts, computing the exact facts it asks for, then store the
        decisions it proves."""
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
            have = set(s.scalars(select(Decision.controller_id)
                                 .where(Decision.campaign_id == p.campaign_id)))
            ctrl = {x.id: x for x in s.scalars(select(Controller).where(
                Controller.campaign_id == p.campaign_id))}
            for j, d in sorted(pl.decisions.items()):
                db_id = p.db_ids[j]
                if db_id in have:
                    continue
                ev = {"tests": list(d.tests), "inequality": d.inequality,
                      "bound": d.bound_kind, **_jsonable(d.evidence)}
                s.add(Decision(campaign_id=p.campaign_id, controller_id=db_id,
                               outcome=d.status, alpha=p.spec.alpha, evidence=ev))
                audit(s, actor=actor, action="decision.create", entity="controller",
                      entity_id=db_id, before={"status": ctrl[db_id].status},
                      after={"status": d.status, "tests": list(d.tests)})
                ctrl[db_id].status = d.status
            for j in tested:
                row = ctrl[p.db_ids[j]]
                if row.status == "undecided":
                    row.status = "tested"
            state = "done" if pl.done else "ready"
            if c.state != state:
                audit(s, actor=actor, action=f"campaign.{state}", entity="campaign",
                      entity_id=c.id, before={"state": c.state}, after={"state": state})
                c.state = state

    @staticmethod
    def _next_out(loaded: Loaded, pl: Plan) -> dict[str, Any]:
        if not pl.proposals:
            return {"done": True, "controller": None, "reason": "no undecided candidate "
                    "with b(P̂,C) above the certify level remains", "score": None}
        ids = loaded.prepared.ids
        top = pl.proposals[0]
        return {"done": False, "controller": ids[top.controller], "index": top.controller,
                "reason": top.reason, "score": top.score, "predicted_b": top.predicted_b,
                "ranked": [{"controller": ids[q.controller], "score": q.score,
                            "predicted_b": q.predicted_b} for q in pl.proposals[:10]]}

    def next_test(self, campaign_id: int, actor: str) -> dict[str, Any]:
        loaded, pl = self._plan(campaign_id, actor)
        return self._next_out(loaded, pl)

    # ------------------------------------------------------------------ tests

    def record_test(self, campaign_id: int, data: Any, actor: str,
                    idempotency_key: str | None = None) -> tuple[dict[str, Any], bool]:
        """Store a test result (idempotent on its content and on ``idempotency_key``), then
        re-plan.  Returns the response and whether the result is new."""
        from ccert.workers.nugap import graph_basis, kappa_from_bases

        body = data if isinstance(data, TestResultIn) else parse_test_result(data)
        p = self._prepare(campaign_id)
        idx = p.index.get(body.controller_id)
        if idx is None:
            raise BadInput(f"test result: controller_id: {body.controller_id!r} is not a "
                           f"controller of campaign {campaign_id}")
        nb = p.band_edges.size - 1
        if body.band_lower is not None and len(body.band_lower) != nb:
            raise BadInput(f"test result: band_lower: {len(body.band_lower)} values, the "
                           f"campaign has {nb} bands (see band_edges)")
        if body.plant_frf is not None:
            shape = np.shape(body.plant_frf.re)
            ny, nu = p.controllers[0].n_inputs, p.controllers[0].n_outputs
            want = (p.points.size, ny, nu)
            if shape != want or np.shape(body.plant_frf.im) != want:
                raise BadInput(f"test result: plant_frf: shape {shape}, expected {want} "
                               "(campaign points × outputs × inputs)")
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
                k = (s.scalar(select(func.count()).select_from(TestRecord)
                              .where(TestRecord.campaign_id == c.id)) or 0) + 1
                test_id = f"T{k}:{body.controller_id}"
                rec, new = store_test_record(
                    s, campaign_id=c.id, controller_id=p.db_ids[idx], raw=raw,
                    meta={"test_id": test_id, "kind": body.kind}, idempotency_key=idempotency_key,
                    actor=actor)
                if new:
                    est = Estimate(
                        campaign_id=c.id, controller_id=p.db_ids[idx], test_record_id=rec.id,
                        b_lower=body.b_lower, b_upper=body.b_upper, bound_kind=body.kind,
                        confidence=body.confidence,
                        detail={"test_id": test_id, "index": idx, "stable": body.stable,
                                "band_lower": body.band_lower, "points": body.points,
                                "point_upper": body.point_upper,
                                "kappa_points": None if kp is None else kp.tolist(),
                                "plant_frf": None if body.plant_frf is None
                                else body.plant_frf.model_dump(),
                                "evidence": body.evidence})
                    s.add(est)
                    s.flush()
                    audit(s, actor=actor, action="estimate.create", entity="estimate",
                          entity_id=est.id, after={"test_id": test_id, "b_lower": body.b_lower,
                                                   "b_upper": body.b_upper, "kind": body.kind})
                else:
                    est = s.scalars(select(Estimate).where(
                        Estimate.test_record_id == rec.id)).one()
                    test_id = (est.detail or {})["test_id"]
                out = {"test_id": test_id, "test_record_id": rec.id, "sha256": rec.sha256,
                       "duplicate": not new,
                       "estimate": {"b_lower": est.b_lower, "b_upper": est.b_upper,
                                    "kind": est.bound_kind, "confidence": est.confidence}}
        loaded, pl = self._plan(campaign_id, actor)
        counts = {"certified": 0, "rejected": 0}
        for d in pl.decisions.values():
            counts[d.status] += 1
        counts["undecided"] = len(p.ids) - counts["certified"] - counts["rejected"]
        out["decisions"] = counts
        out["next"] = self._next_out(loaded, pl)
        return out, new

    def decisions(self, campaign_id: int) -> dict[str, Any]:
        with self._sf() as s:
            c = self._campaign(s, campaign_id)
            rows = s.execute(select(Controller.name, Controller.status, Decision.outcome,
                                    Decision.evidence)
                             .join(Decision, Decision.controller_id == Controller.id,
                                   isouter=True)
                             .where(Controller.campaign_id == c.id)
                             .order_by(Controller.index)).all()
        out = []
        counts = {"certified": 0, "rejected": 0, "undecided": 0}
        for name, status, outcome, ev in rows:
            counts[outcome or "undecided"] += 1
            out.append({"controller": name, "status": status, "outcome": outcome,
                        "tests": None if ev is None else ev.get("tests"),
                        "inequality": None if ev is None else ev.get("inequality"),
                        "bound": None if ev is None else ev.get("bound"), "evidence": ev})
        return {"campaign": campaign_id, "counts": counts, "controllers": out}

    # ------------------------------------------------------------------ certificate

    def certificate(self, campaign_id: int, actor: str) -> dict[str, Any]:
        """The certificate of the stored facts (``service.certificate`` format).

        Supported only when every test is of kind ``exact`` and carries the simulated
        truth system in ``evidence.truth`` (the same for all tests): the verifier recomputes
        those bounds from the truth.  Data-derived bounds have no verifiable derivation
        stored yet."""
        from .certificate import build_certificate
        from .runner import CampaignRun

        loaded, pl = self._plan(campaign_id, actor)
        if not loaded.tests:
            raise Conflict(f"campaign {campaign_id} has no tests yet: nothing to certify")
        truths = {json.dumps(t, sort_keys=True) if t is not None else None
                  for t in loaded.truths.values()}
        bad = [t.test_id for t in loaded.tests
               if t.kind != "exact" or loaded.truths.get(t.test_id) is None]
        if bad or len(truths) != 1:
            raise Conflict("certificate: supported only when every test is of kind 'exact' "
                           "with the same simulated truth system in evidence.truth; "
                           f"not so for {', '.join(bad) or 'tests with differing truths'}")
        truth = parse_system(loaded.truths[loaded.tests[0].test_id], "evidence.truth")
        p = loaded.prepared
        run = CampaignRun(
            ids=p.ids, controllers=p.controllers, plant=cast(Any, None), table=cast(Any, None),
            facts=loaded.facts(), final=pl, tested=[p.ids[t.controller] for t in loaded.tests],
            W_i=_diag(p.W_i), W_o=_diag(p.W_o), log=[], alpha=p.spec.alpha, lab=None)
        return build_certificate(run, p.spec, truth)
