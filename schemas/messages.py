"""Wire messages between the coordinator and workers over Zenoh (issue 6, DESIGN §4).

One definition, used by the coordinator's dispatcher (``ccert.service.zenoh_transport``) and
the worker process (``ccert.workers.worker``).  Every message is a JSON object carrying
``"protocol": PROTOCOL_VERSION``; :func:`decode` checks that field *before* the shape, so a
worker or coordinator of another version gets a clear "protocol" error rather than a
confusing validation error.

Exchanges (workers pull; the reply is the acknowledgement):

- ``ccert/<deployment>/claim``: :class:`ClaimRequest` → :class:`ClaimReply`
  (``job`` with up to ``capacity`` leased jobs, ``no-job``, or ``error``).
- ``ccert/<deployment>/result``: :class:`ResultSubmission` → :class:`ResultAck`
  (``accepted``, ``stale``, ``duplicate`` or ``error``).
- ``ccert/<deployment>/workers/<worker_id>``: the worker's liveliness token.

Systems travel in the ``lti/1`` format (:mod:`ccert.schemas.lti`); scalings W_i, W_o as
positive diagonals.  Numbers must be finite (NaN/Infinity are refused on both sides).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .io import format_validation_error
from .lti import System

PROTOCOL_VERSION = 1

# one key-expression chunk: no '/', no wildcards or '$' / '?' / '#'
_CHUNK = r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}"
_CHUNK_RE = re.compile(rf"^{_CHUNK}$")

WorkerId = Annotated[str, Field(pattern=rf"^{_CHUNK}$")]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Diagonal = Annotated[list[Annotated[float, Field(gt=0, allow_inf_nan=False)]],
                     Field(min_length=1)]

JobKind = Literal["margin", "nugap", "gap_chunk", "sleep", "campaign.precompute",
                  "campaign.exact_gap", "campaign.kappa_bands"]
JOB_KINDS: tuple[JobKind, ...] = ("margin", "nugap", "gap_chunk", "sleep",
                                  "campaign.precompute", "campaign.exact_gap",
                                  "campaign.kappa_bands")
CAMPAIGN_JOB_KINDS: tuple[JobKind, ...] = ("campaign.precompute", "campaign.exact_gap",
                                           "campaign.kappa_bands")

# a band edge: a finite frequency, or "inf" (the last edge of a continuous-time partition)
BandEdge = Literal["inf"] | Annotated[float, Field(ge=0, allow_inf_nan=False)]
# an lti/1 system document exactly as the coordinator stores it (validated when it is run)
SystemDoc = dict[str, Any]

ErrorCode = Literal["malformed", "protocol", "invalid", "unknown-worker", "not-found",
                    "internal"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _Message(_Model):
    protocol: int = PROTOCOL_VERSION


class ErrorInfo(_Model):
    code: ErrorCode
    message: str


# --------------------------------------------------------------------------- job payloads


class MarginJob(_Model):
    """b(P, C) of a plant and a controller, optionally under scalings W_i, W_o."""

    kind: Literal["margin"] = "margin"
    plant: System
    controller: System
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None


class NugapJob(_Model):
    """Exact δν(G0, G1) in state space."""

    kind: Literal["nugap"] = "nugap"
    systems: tuple[System, System]
    role: Literal["controller", "plant"] = "controller"
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None


class GapChunkJob(_Model):
    """ν-gaps of controller pairs; ``pairs`` index into ``controllers`` (local indices).

    ``method="exact"``: each pair in state space (an upper bound, usable for decisions).
    ``method="grid"``: the gap-table engine over ``controllers`` on an ``n_omega`` grid;
    entries not marked exact are lower bounds.
    """

    kind: Literal["gap_chunk"] = "gap_chunk"
    controllers: list[System] = Field(min_length=1)
    pairs: list[tuple[int, int]] = Field(min_length=1)
    method: Literal["exact", "grid"] = "exact"
    n_omega: int = Field(default=256, ge=8, le=100_000)
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None

    @model_validator(mode="after")
    def _pairs_in_range(self) -> GapChunkJob:
        n = len(self.controllers)
        for k, (i, j) in enumerate(self.pairs):
            if not (0 <= i < n and 0 <= j < n):
                raise ValueError(f"pairs[{k}] = ({i}, {j}) is out of range for "
                                 f"{n} controllers")
        return self


class SleepJob(_Model):
    """Diagnostic job: holds its lease for ``seconds`` (fault tests, transport benchmarks)."""

    kind: Literal["sleep"] = "sleep"
    seconds: float = Field(ge=0, le=300, allow_inf_nan=False)


class PrecomputeJob(_Model):
    """A campaign's precomputation: scaling, model margins b(P̂, C), ν-gap table, bands.

    The coordinator's ``campaign.precompute`` job row, verbatim (``spec`` is the stored
    campaign specification)."""

    kind: Literal["campaign.precompute"] = "campaign.precompute"
    campaign_id: int
    spec: dict[str, Any]
    n_bands: int = Field(ge=2, le=10_000)


class ExactGapJob(_Model):
    """Exact δν⁺(C_i, C_j) with the WNC outcome, under the campaign's scaling (unscaled
    systems ``a``, ``b`` as stored; the worker applies W_i, W_o)."""

    kind: Literal["campaign.exact_gap"] = "campaign.exact_gap"
    campaign_id: int
    i: int
    j: int
    a: SystemDoc
    b: SystemDoc
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None


class KappaBandsJob(_Model):
    """Certified upper bounds of sup κ(C_i, C_j)(ω) over each band of ``band_edges``."""

    kind: Literal["campaign.kappa_bands"] = "campaign.kappa_bands"
    campaign_id: int
    test_id: str = Field(min_length=1, max_length=500)
    i: int
    j: int
    a: SystemDoc
    b: SystemDoc
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None
    band_edges: list[BandEdge] = Field(min_length=2)


CampaignJob = PrecomputeJob | ExactGapJob | KappaBandsJob

JobPayload = Annotated[MarginJob | NugapJob | GapChunkJob | SleepJob | PrecomputeJob
                       | ExactGapJob | KappaBandsJob, Field(discriminator="kind")]


# --------------------------------------------------------------------------- results


class MarginOutcome(_Model):
    kind: Literal["margin"] = "margin"
    b: FiniteFloat
    b_lower: FiniteFloat
    stable: bool
    omega_peak: FiniteFloat | None = Field(description="rad/s; null means ω = ∞ or unstable")
    bound_kind: str


class WncOutcome(_Model):
    status: Literal["holds", "fails", "indeterminate"]
    rhp_zeros: int
    required: int
    boundary_zeros: int
    reason: str


class NugapOutcome(_Model):
    kind: Literal["nugap"] = "nugap"
    nugap: FiniteFloat
    nugap_upper: FiniteFloat
    kappa_max: FiniteFloat
    omega_peak: FiniteFloat | None
    bound_kind: str
    wnc: WncOutcome


class GapEntry(_Model):
    i: int
    j: int
    nugap: FiniteFloat
    nugap_upper: FiniteFloat | None = Field(
        description="a guaranteed upper bound on δν, or null if the value is a grid lower bound")
    exact: bool
    wnc: Literal["holds", "fails", "indeterminate"]


class GapChunkOutcome(_Model):
    kind: Literal["gap_chunk"] = "gap_chunk"
    method: Literal["exact", "grid"]
    entries: list[GapEntry]


class SleepOutcome(_Model):
    kind: Literal["sleep"] = "sleep"
    seconds: FiniteFloat


class ModelMarginEntry(_Model):
    b_lower: FiniteFloat
    stable: bool
    omega_peak: FiniteFloat | None = Field(description="rad/s; null means ω = ∞ or unknown")
    bound_kind: str


class PrecomputeOutcome(_Model):
    """Everything the coordinator stores for a ready campaign (in controller order)."""

    kind: Literal["campaign.precompute"] = "campaign.precompute"
    nugap: list[list[FiniteFloat]]
    exact: list[list[bool]]
    b_model: list[FiniteFloat]
    margins: list[ModelMarginEntry]
    band_edges: list[BandEdge]
    points: list[FiniteFloat]
    W_i: list[FiniteFloat] | None
    W_o: list[FiniteFloat] | None
    scaling: str
    n_omega: int

    @model_validator(mode="after")
    def _square(self) -> PrecomputeOutcome:
        n = len(self.b_model)
        if len(self.margins) != n or len(self.nugap) != n or len(self.exact) != n or any(
                len(r) != n for r in self.nugap) or any(len(r) != n for r in self.exact):
            raise ValueError(f"nugap, exact and margins must match {n} controllers")
        return self


class ExactGapOutcome(_Model):
    kind: Literal["campaign.exact_gap"] = "campaign.exact_gap"
    nugap_upper: FiniteFloat
    wnc: bool = Field(description="the winding-number condition holds")
    nugap: FiniteFloat
    bound: str


class KappaBandsOutcome(_Model):
    kind: Literal["campaign.kappa_bands"] = "campaign.kappa_bands"
    kappa_bands: list[FiniteFloat]


CampaignOutcome = PrecomputeOutcome | ExactGapOutcome | KappaBandsOutcome

JobResult = Annotated[MarginOutcome | NugapOutcome | GapChunkOutcome | SleepOutcome
                      | PrecomputeOutcome | ExactGapOutcome | KappaBandsOutcome,
                      Field(discriminator="kind")]


# --------------------------------------------------------------------------- exchanges


class JobAssignment(_Model):
    job_id: int
    lease_token: int = Field(description="the fencing token; submit the result with it")
    attempt: int
    lease_expires_at: datetime
    payload: JobPayload


class ClaimRequest(_Message):
    type: Literal["claim"] = "claim"
    worker_id: WorkerId
    kinds: list[JobKind] | None = Field(default=None, description="null: any kind")
    capacity: int = Field(default=1, ge=1, le=64, description="at most this many jobs")


class ClaimReply(_Message):
    type: Literal["claim_reply"] = "claim_reply"
    status: Literal["job", "no-job", "error"]
    jobs: list[JobAssignment] = Field(default_factory=list)
    error: ErrorInfo | None = None

    @model_validator(mode="after")
    def _consistent(self) -> ClaimReply:
        if (self.status == "job") != bool(self.jobs):
            raise ValueError("jobs must be non-empty exactly when status is 'job'")
        if (self.status == "error") != (self.error is not None):
            raise ValueError("error must be set exactly when status is 'error'")
        return self


class ResultSubmission(_Message):
    """A job's result (or its error) under the lease token it was claimed with."""

    type: Literal["result"] = "result"
    job_id: int
    lease_token: int
    worker_id: WorkerId
    result: JobResult | None = None
    error: str | None = Field(default=None, max_length=20_000)

    @model_validator(mode="after")
    def _one_of(self) -> ResultSubmission:
        if (self.result is None) == (self.error is None):
            raise ValueError("exactly one of result and error must be given")
        return self


class ResultAck(_Message):
    """``accepted``: committed (``job_status`` is the job's new status); ``stale``: the token
    is not the current lease; ``duplicate``: already completed with this token; ``error``:
    not processed (``error`` says why)."""

    type: Literal["result_ack"] = "result_ack"
    job_id: int | None = None
    status: Literal["accepted", "stale", "duplicate", "error"]
    job_status: str | None = None
    detail: str | None = Field(default=None, description="why (stale, duplicate)")
    error: ErrorInfo | None = None

    @model_validator(mode="after")
    def _consistent(self) -> ResultAck:
        if (self.status == "error") != (self.error is not None):
            raise ValueError("error must be set exactly when status is 'error'")
        return self


# --------------------------------------------------------------------------- encoding

M = TypeVar("M", bound=_Message)


class MessageError(ValueError):
    """A message that cannot be used; ``code`` is malformed | protocol | invalid."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code: ErrorCode = code

    def info(self) -> ErrorInfo:
        return ErrorInfo(code=self.code, message=str(self))


def encode(msg: _Message) -> bytes:
    return msg.model_dump_json().encode()


def _reject_constant(token: str) -> Any:
    raise ValueError(f"non-finite number {token} is not allowed")


def decode(data: bytes | None, cls: type[M]) -> M:
    """Parse ``data`` as a ``cls`` message; raises :class:`MessageError`."""
    what = cls.__name__
    if not data:
        raise MessageError("malformed", f"{what}: empty message")
    try:
        obj = json.loads(data, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MessageError("malformed", f"{what}: not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise MessageError("malformed", f"{what}: a message must be a JSON object")
    version = obj.get("protocol")
    if isinstance(version, bool) or version != PROTOCOL_VERSION:
        raise MessageError(
            "protocol",
            f"protocol version mismatch: this side speaks ccert wire protocol "
            f"{PROTOCOL_VERSION}, the message has {version!r}; run the same ccert version on "
            "the coordinator and the workers")
    try:
        return cls.model_validate(obj)
    except ValidationError as err:
        raise MessageError("invalid", format_validation_error(err, what)) from None


# --------------------------------------------------------------------------- key layout


def check_key_chunk(value: str, what: str) -> str:
    if not _CHUNK_RE.match(value):
        raise ValueError(f"{what} {value!r} must match {_CHUNK} (one key-expression chunk)")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one deployment, all under ``ccert/<deployment>/``."""

    deployment: str

    def __post_init__(self) -> None:
        check_key_chunk(self.deployment, "deployment")

    @property
    def prefix(self) -> str:
        return f"ccert/{self.deployment}"

    @property
    def claim(self) -> str:
        return f"{self.prefix}/claim"

    @property
    def result(self) -> str:
        return f"{self.prefix}/result"

    @property
    def workers(self) -> str:
        """The liveliness pattern matching every worker's token."""
        return f"{self.prefix}/workers/*"

    def worker(self, worker_id: str) -> str:
        return f"{self.prefix}/workers/{check_key_chunk(worker_id, 'worker id')}"

    def worker_id_of(self, key: str) -> str | None:
        head = f"{self.prefix}/workers/"
        if not key.startswith(head):
            return None
        rest = key[len(head):]
        return rest if _CHUNK_RE.match(rest) else None
