"""SQLAlchemy 2 typed ORM for the coordinator (docs/design.md §4).

The schema changes only through Alembic migrations (migrations/); a test checks that the
models and the head revision do not drift apart.

Conventions:
- Integer surrogate keys (autoincrement on SQLite and PostgreSQL); workers use their own
  string id.
- Timestamps are timezone-aware UTC in Python (:class:`UTCDateTime`), on both backends.
- JSON columns use SQLAlchemy's JSON type (JSONB on PostgreSQL).
- A campaign's gap table is stored as compact chunks (one row per block of pairs, values and
  exact-flags packed as blobs), never one row per pair.
- Raw test data is content-addressed by sha256 and stored once (:class:`TestBlob`).
"""

from __future__ import annotations

import hashlib
from datetime import UTC, datetime
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    select,
)
from sqlalchemy.dialects import postgresql
from sqlalchemy.engine import Dialect
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column
from sqlalchemy.types import TypeDecorator

# Deterministic constraint names: needed by Alembic batch mode on SQLite and for drift checks.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

JSONType = JSON().with_variant(postgresql.JSONB(), "postgresql")


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes on both backends (SQLite stores naive UTC text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime: use an aware UTC datetime")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        datetime: UTCDateTime(),
        dict[str, Any]: JSONType,
    }


def _fk(target: str, *, nullable: bool = False, ondelete: str | None = "CASCADE") -> Any:
    return mapped_column(ForeignKey(target, ondelete=ondelete), nullable=nullable, index=True)


# --------------------------------------------------------------------------- projects

# Migration 0002 creates this project and moves every earlier campaign and team token into it.
DEFAULT_PROJECT_ID = 1
DEFAULT_PROJECT_NAME = "default"


class Project(Base):
    """A tenant: it owns campaigns; a team token belongs to one project and sees only its
    campaigns (admin and worker tokens belong to none)."""

    __tablename__ = "projects"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


# --------------------------------------------------------------------------- campaigns


class Campaign(Base):
    __tablename__ = "campaigns"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="RESTRICT"),
        index=True,
        default=DEFAULT_PROJECT_ID,
        server_default=str(DEFAULT_PROJECT_ID),
    )
    name: Mapped[str] = mapped_column(String(200))
    state: Mapped[str] = mapped_column(String(32), default="created")
    alpha: Mapped[float | None] = mapped_column(Float)
    strategy: Mapped[str | None] = mapped_column(String(32))
    spec: Mapped[dict[str, Any]] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class PlantModel(Base):
    __tablename__ = "plant_models"
    __table_args__ = (UniqueConstraint("campaign_id", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    name: Mapped[str] = mapped_column(String(200))
    system: Mapped[dict[str, Any]] = mapped_column(JSONType)
    scaling: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Controller(Base):
    __tablename__ = "controllers"
    __table_args__ = (UniqueConstraint("campaign_id", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    name: Mapped[str] = mapped_column(String(200))
    index: Mapped[int] = mapped_column(Integer)  # position in the campaign's set / gap table
    system: Mapped[dict[str, Any]] = mapped_column(JSONType)
    # undecided | tested | certified | rejected
    status: Mapped[str] = mapped_column(String(32), default="undecided")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ModelMargin(Base):
    """b(P̂, C) for one controller against one plant model, under a recorded scaling."""

    __tablename__ = "model_margins"
    __table_args__ = (UniqueConstraint("controller_id", "plant_model_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    controller_id: Mapped[int] = _fk("controllers.id")
    plant_model_id: Mapped[int] = _fk("plant_models.id")
    b: Mapped[float] = mapped_column(Float)
    b_lower: Mapped[float | None] = mapped_column(Float)
    stable: Mapped[bool] = mapped_column(Boolean)
    omega_peak: Mapped[float | None] = mapped_column(Float)
    bound_kind: Mapped[str] = mapped_column(String(32))
    scaling: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), unique=True
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class GapTableChunk(Base):
    """One rectangular block [row_start,row_stop) × [col_start,col_stop) of a campaign's
    pairwise gap table, indexed by ``Controller.index``.

    ``values``, by ``encoding``:

    * ``f4le-floor+bits`` (written since Dec 2026): float32 little-endian, row-major, each
      the largest float32 ≤ the computed float64 value, so a stored entry is still a lower
      bound of the grid value (relative rounding < 2⁻²³; the engine reads 16-bit codes of
      them anyway, service/gap_matrix.py).  Half the bytes of float64: a 20,000-controller
      table's upper triangle is 800 MB, not 1.6 GB.
    * ``f8le-rowmajor+bits`` (older rows, still read): float64 little-endian, row-major.

    ``exact_flags``: one bit per entry (numpy ``packbits``, big bit order), set where the
    computed value was an exact δν rather than a grid lower bound (stored rounded down as
    above: an upper bound from it is value·(1 + 2⁻²³)).  NaN marks an entry not computed.
    """

    __tablename__ = "gap_table_chunks"
    __table_args__ = (
        UniqueConstraint(
            "campaign_id", "scaling_key", "row_start", "col_start", name="uq_gap_table_chunks_block"
        ),
    )

    ENCODING = "f4le-floor+bits"
    #: encoding → little-endian dtype of the values
    VALUE_DTYPES: ClassVar[dict[str, str]] = {
        "f4le-floor+bits": "<f4",
        "f8le-rowmajor+bits": "<f8",
    }

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    scaling_key: Mapped[str] = mapped_column(String(64), default="unscaled")
    row_start: Mapped[int] = mapped_column(Integer)
    row_stop: Mapped[int] = mapped_column(Integer)
    col_start: Mapped[int] = mapped_column(Integer)
    col_stop: Mapped[int] = mapped_column(Integer)
    encoding: Mapped[str] = mapped_column(String(32), default=ENCODING)
    values: Mapped[bytes] = mapped_column(LargeBinary)
    exact_flags: Mapped[bytes] = mapped_column(LargeBinary)
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), unique=True
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    @classmethod
    def pack(
        cls,
        *,
        campaign_id: int,
        row_start: int,
        col_start: int,
        values: NDArray[np.float64],
        exact: NDArray[np.bool_],
        scaling_key: str = "unscaled",
        job_id: int | None = None,
    ) -> GapTableChunk:
        v = np.asarray(values, dtype=float)
        e = np.asarray(exact, dtype=bool)
        if v.ndim != 2 or v.shape != e.shape:
            raise ValueError("values and exact must be 2-D arrays of the same shape")
        return cls(
            campaign_id=campaign_id,
            scaling_key=scaling_key,
            row_start=row_start,
            row_stop=row_start + v.shape[0],
            col_start=col_start,
            col_stop=col_start + v.shape[1],
            encoding=cls.ENCODING,
            values=floor_float32(v).astype("<f4").tobytes(order="C"),
            exact_flags=np.packbits(e.ravel()).tobytes(),
            job_id=job_id,
        )

    def unpack(self) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """(values, exact) as float64 and bool (rows, cols) arrays, whatever the encoding."""
        dtype = self.VALUE_DTYPES.get(self.encoding)
        if dtype is None:
            raise ValueError(f"unknown gap chunk encoding {self.encoding!r}")
        shape = (self.row_stop - self.row_start, self.col_stop - self.col_start)
        v = np.frombuffer(self.values, dtype=dtype).reshape(shape).astype(np.float64)
        n = shape[0] * shape[1]
        e = np.unpackbits(np.frombuffer(self.exact_flags, dtype=np.uint8), count=n)
        return v, e.astype(bool).reshape(shape)


def floor_float32(values: NDArray[np.float64]) -> NDArray[np.float32]:
    """The largest float32 ≤ each value (a stored gap must stay a lower bound of the
    computed one; numpy's cast rounds to nearest, so the entries it rounded up step down
    one float32 ulp)."""
    v = np.asarray(values, dtype=np.float64)
    f = v.astype(np.float32)
    up = f.astype(np.float64) > v
    f[up] = np.nextafter(f[up], np.float32(-np.inf))
    return f


# --------------------------------------------------------------------------- test data


class TestBlob(Base):
    """Raw test data, content-addressed: stored once however often it is uploaded."""

    __tablename__ = "test_blobs"
    __test__ = False  # not a pytest class

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(Integer)
    content: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class TestRecord(Base):
    __tablename__ = "test_records"
    __test__ = False
    __table_args__ = (
        UniqueConstraint("campaign_id", "sha256"),
        UniqueConstraint("campaign_id", "idempotency_key"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    controller_id: Mapped[int] = _fk("controllers.id")
    sha256: Mapped[str] = mapped_column(
        ForeignKey("test_blobs.sha256", ondelete="RESTRICT"), index=True
    )
    idempotency_key: Mapped[str | None] = mapped_column(String(200))
    meta: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class LabStream(Base):
    """A live test a lab streams (``ccert lab run``, ccert.schemas.lab_stream): what it
    will become (``request``: the record's metadata, the priors, the margin floor), how far
    it got, and the stop rule the coordinator sent back with its reason."""

    __tablename__ = "lab_streams"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    stream_id: Mapped[str] = mapped_column(String(128), unique=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    controller_id: Mapped[int] = _fk("controllers.id")
    actor: Mapped[str] = mapped_column(String(200))
    request: Mapped[dict[str, Any]] = mapped_column(JSONType)
    state: Mapped[str] = mapped_column(String(16), default="open")  # open | finished
    next_seq: Mapped[int] = mapped_column(Integer, default=0)
    samples: Mapped[int] = mapped_column(Integer, default=0)
    stop_rule: Mapped[str | None] = mapped_column(String(16))  # decided | unsafe | useless
    stop_reason: Mapped[str | None] = mapped_column(Text)
    stop_samples: Mapped[int | None] = mapped_column(Integer)
    # a statistical decided stop: the confidence its record is estimated at
    stop_confidence: Mapped[float | None] = mapped_column(Float)
    # the deterministic bound at every completed period: [{periods, b_lower, b_upper, kind}]
    bounds: Mapped[list[dict[str, Any]]] = mapped_column(JSONType, default=list)
    test_record_id: Mapped[int | None] = mapped_column(
        ForeignKey("test_records.id", ondelete="SET NULL")
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


class LabStreamBatch(Base):
    """Batch ``seq`` of a live test: ``samples`` rows of [w, y, u] as float64 LE, row-major
    (stored once: the unique key makes a resent batch a no-op)."""

    __tablename__ = "lab_stream_batches"
    __table_args__ = (UniqueConstraint("stream_pk", "seq", name="uq_lab_stream_batches_seq"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    stream_pk: Mapped[int] = _fk("lab_streams.id")
    seq: Mapped[int] = mapped_column(Integer)
    start: Mapped[int] = mapped_column(Integer)
    samples: Mapped[int] = mapped_column(Integer)
    channels: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    def array(self) -> NDArray[np.float64]:
        return (
            np.frombuffer(self.data, dtype="<f8")
            .reshape(self.samples, self.channels)
            .astype(np.float64)
        )


class Estimate(Base):
    """Bounds on the true b(P, C) from one test record."""

    __tablename__ = "estimates"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    controller_id: Mapped[int] = _fk("controllers.id")
    test_record_id: Mapped[int] = _fk("test_records.id")
    b_lower: Mapped[float | None] = mapped_column(Float)
    b_upper: Mapped[float | None] = mapped_column(Float)
    bound_kind: Mapped[str] = mapped_column(String(32))  # deterministic | statistical
    confidence: Mapped[float | None] = mapped_column(Float)
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), unique=True
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Decision(Base):
    __tablename__ = "decisions"
    __table_args__ = (UniqueConstraint("campaign_id", "controller_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = _fk("campaigns.id")
    controller_id: Mapped[int] = _fk("controllers.id")
    outcome: Mapped[str] = mapped_column(String(16))  # certified | rejected
    alpha: Mapped[float] = mapped_column(Float)
    evidence: Mapped[dict[str, Any]] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


# --------------------------------------------------------------------------- queue, workers

DEFAULT_MAX_LEASE_LOSSES = 10  # leases a job may lose (expired, revoked) before it fails


class Job(Base):
    """A durable job.  status: queued | running | done | failed."""

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_claim", "status", "priority", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(64), index=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    priority: Mapped[int] = mapped_column(Integer, default=0)
    payload: Mapped[dict[str, Any]] = mapped_column(JSONType)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    dedup_key: Mapped[str | None] = mapped_column(String(200), unique=True)
    campaign_id: Mapped[int | None] = _fk("campaigns.id", nullable=True)
    # two budgets: attempts counts the claims that ended in the job's own failure (or are
    # running); lease_losses the leases lost to the worker's link or death (expired,
    # revoked), so a healthy job on flapping links does not use up max_attempts, while a
    # job that kills every worker still ends failed after max_lease_losses
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=5)
    lease_losses: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    max_lease_losses: Mapped[int] = mapped_column(
        Integer, default=DEFAULT_MAX_LEASE_LOSSES, server_default=str(DEFAULT_MAX_LEASE_LOSSES)
    )
    fencing_token: Mapped[int] = mapped_column(Integer, default=0)
    # ≥ 128 random bits drawn at each claim, beside the fencing counter: a lease is proven by
    # (fencing_token, lease_secret), so a guessed job id and counter prove nothing
    lease_secret: Mapped[str | None] = mapped_column(String(64))
    lease_owner: Mapped[str | None] = mapped_column(String(200), index=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column()
    run_after: Mapped[datetime] = mapped_column(default=utcnow)
    last_error: Mapped[str | None] = mapped_column(Text)
    completed_token: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column()


class Worker(Base):
    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="alive")  # alive | revoked
    host: Mapped[str | None] = mapped_column(String(200))
    protocol_version: Mapped[str | None] = mapped_column(String(32))
    info: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    registered_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(default=utcnow)
    # the worker token this id is bound to (at its first authenticated hello or claim)
    token_id: Mapped[int | None] = _fk("api_tokens.id", nullable=True, ondelete="SET NULL")


class ApiToken(Base):
    """Bearer tokens are stored only as their sha256 (``hash_token``)."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))  # team | worker | admin
    label: Mapped[str | None] = mapped_column(String(200))
    # team tokens belong to one project; admin and worker tokens to none
    project_id: Mapped[int | None] = _fk("projects.id", nullable=True, ondelete="RESTRICT")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime | None] = mapped_column()
    revoked_at: Mapped[datetime | None] = mapped_column()


class AuditLog(Base):
    __tablename__ = "audit_log"
    __table_args__ = (Index("ix_audit_log_entity", "entity", "entity_id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(String(200))
    action: Mapped[str] = mapped_column(String(64))
    entity: Mapped[str] = mapped_column(String(64))
    entity_id: Mapped[str] = mapped_column(String(200))
    before: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    after: Mapped[dict[str, Any] | None] = mapped_column(JSONType)


# --------------------------------------------------------------------------- helpers


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def audit(
    session: Session,
    *,
    actor: str,
    action: str,
    entity: str,
    entity_id: object,
    before: dict[str, Any] | None = None,
    after: dict[str, Any] | None = None,
    at: datetime | None = None,
) -> AuditLog:
    """Add an audit row to the caller's transaction (committed with the change itself)."""
    row = AuditLog(
        actor=actor,
        action=action,
        entity=entity,
        entity_id=str(entity_id),
        before=before,
        after=after,
        at=at or utcnow(),
    )
    session.add(row)
    return row


class _HasId(Protocol):
    @property
    def id(self) -> int: ...


def add_audited(
    session: Session, row: _HasId, *, actor: str, action: str, entity: str, after: dict[str, Any]
) -> int:
    """Insert ``row`` (flushed, so it has its id) and audit its creation, in the caller's
    transaction; returns the id."""
    session.add(row)
    session.flush()
    row_id = int(row.id)
    audit(session, actor=actor, action=action, entity=entity, entity_id=row_id, after=after)
    return row_id


def store_test_record(
    session: Session,
    *,
    campaign_id: int,
    controller_id: int,
    raw: bytes,
    meta: dict[str, Any] | None = None,
    idempotency_key: str | None = None,
    actor: str = "system",
) -> tuple[TestRecord, bool]:
    """Store a test record; the raw bytes go to ``test_blobs`` once, keyed by sha256.

    Idempotent: the same content (or the same idempotency key) in the same campaign returns
    the original record and ``False``.  Runs inside the caller's transaction.
    """
    digest = hashlib.sha256(raw).hexdigest()
    conds = [TestRecord.sha256 == digest]
    if idempotency_key is not None:
        conds.append(TestRecord.idempotency_key == idempotency_key)
    for cond in conds:
        found = session.scalars(
            select(TestRecord).where(TestRecord.campaign_id == campaign_id, cond)
        ).first()
        if found is not None:
            return found, False
    if session.get(TestBlob, digest) is None:
        try:
            with session.begin_nested():
                session.add(TestBlob(sha256=digest, size=len(raw), content=raw))
        except IntegrityError:  # stored concurrently by another transaction
            pass
    rec = TestRecord(
        campaign_id=campaign_id,
        controller_id=controller_id,
        sha256=digest,
        idempotency_key=idempotency_key,
        meta=meta,
    )
    session.add(rec)
    session.flush()
    audit(
        session,
        actor=actor,
        action="test_record.create",
        entity="test_record",
        entity_id=rec.id,
        after={"sha256": digest, "controller_id": controller_id, "size": len(raw)},
    )
    return rec, True
