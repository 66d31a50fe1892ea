"""Wire messages between the coordinator and workers over Zenoh (docs/design.md §4).

One definition, used by the coordinator's dispatcher (``ccert.service.zenoh_transport``) and
the worker process (``ccert.workers.runtime.worker``).  Every message is a JSON object carrying
``"protocol": PROTOCOL_VERSION``; :func:`decode` checks that field *before* the shape, so a
worker or coordinator of another version gets a clear "protocol" error rather than a
confusing validation error.

Exchanges (workers pull; the reply is the acknowledgement):

- ``ccert/<deployment>/claim``: :class:`ClaimRequest` → :class:`ClaimReply`
  (``job`` with up to ``capacity`` leased jobs, ``no-job``, or ``error``).
- ``ccert/<deployment>/result``: :class:`ResultSubmission` → :class:`ResultAck`
  (``accepted``, ``stale``, ``duplicate`` or ``error``).
- ``ccert/<deployment>/heartbeat``: :class:`HeartbeatRequest` → :class:`HeartbeatReply`
  (``extended``, ``released``, ``stale`` or ``error``): a worker extends the lease of a job it
  is computing every ``lease_seconds / 3``; ``stale`` tells it the lease is lost (expired,
  revoked, re-claimed) and it must abandon the job without submitting.  ``release`` gives a
  job back (clean shutdown).
- ``ccert/<deployment>/workers/<worker_id>``: the worker's liveliness token.

Protocol 2 added the heartbeat exchange, ``JobAssignment.lease_seconds`` and
``ClaimRequest.info`` (a protocol-1 worker sends no heartbeats and would lose every job longer
than the lease, so it is refused by the version check).

Protocol 3 authenticates every request: ``credential`` is the worker's own API token (role
``worker``, label = its worker id; never logged, never in a repr), and a lease is proven by
(``job_id``, ``lease_token``, ``lease_secret``): the secret is drawn at each claim (≥ 128
random bits) and only the claimer receives it, in its :class:`JobAssignment`.  A refused
request gets the error code ``unauthorized`` (docs/security.md).

Systems travel in the ``lti/1`` format (:mod:`ccert.schemas.lti`); scalings W_i, W_o as
positive diagonals.  Numbers must be finite (NaN/Infinity are refused on both sides).

One concept, one module (about 830 lines): the coordinator ↔ worker protocol.  Every
message and job payload of one protocol version is defined here, so that a version change
is one reviewable file.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .documents import format_validation_error, reject_json_constant
from .lti import System
from .record_upload import EstimatePriors, RecordDoc

# 4: a MIMO layout names its pivot and the margin jobs return its bounds (25 Dec 2026)
# 5: estimate jobs may estimate through the controller (through_controller, 25 Dec 2026)
# 6: an estimate job's priors may carry a confidence instead of a noise bound (a statistical
#    fact with V̄ from the record, 25 Dec 2026)
# 7: an estimate job's priors carry the looks a sequential stop chose the record from
#    (EstimatePriors.looks: V̄ at 1 − (1 − confidence)/looks, 25 Dec 2026)
PROTOCOL_VERSION = 7

# one key-expression chunk: no '/', no wildcards or '$' / '?' / '#'
_CHUNK = r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}"
_CHUNK_RE = re.compile(rf"^{_CHUNK}$")

WorkerId = Annotated[str, Field(pattern=rf"^{_CHUNK}$")]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
# δν⁺(C_pivot, C_i) of the WNC's triangle rule (workers/gaptable.py ``pivot_uppers``); 1: none
PivotUpper = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Diagonal = Annotated[list[Annotated[float, Field(gt=0, allow_inf_nan=False)]], Field(min_length=1)]

JobKind = Literal[
    "margin",
    "nugap",
    "gap_chunk",
    "sleep",
    "campaign.precompute",
    "campaign.exact_gap",
    "campaign.kappa_bands",
    "campaign.estimate",
    "campaign.margins",
    "campaign.gap_chunk",
    "campaign.kcell",
]
JOB_KINDS: tuple[JobKind, ...] = (
    "margin",
    "nugap",
    "gap_chunk",
    "sleep",
    "campaign.precompute",
    "campaign.exact_gap",
    "campaign.kappa_bands",
    "campaign.estimate",
    "campaign.margins",
    "campaign.gap_chunk",
    "campaign.kcell",
)
CAMPAIGN_JOB_KINDS: tuple[JobKind, ...] = (
    "campaign.precompute",
    "campaign.exact_gap",
    "campaign.kappa_bands",
    "campaign.estimate",
    "campaign.margins",
    "campaign.gap_chunk",
    "campaign.kcell",
)

# a band edge: a finite frequency, or "inf" (the last edge of a continuous-time partition)
BandEdge = Literal["inf"] | Annotated[float, Field(ge=0, allow_inf_nan=False)]
# an lti/1 system document exactly as the coordinator stores it (validated when it is run)
SystemDoc = dict[str, Any]

ErrorCode = Literal[
    "malformed",
    "protocol",
    "invalid",
    "unknown-worker",
    "not-found",
    "internal",
    "unauthorized",
    "conflict",
]

# a worker's API token (secrets.token_urlsafe(32) is 43 characters)
Credential = Annotated[str, Field(min_length=1, max_length=512, repr=False)]
# the lease secret of a claim: hex of ≥ 16 random bytes
LeaseSecret = Annotated[str, Field(pattern=r"^[0-9a-f]{32,64}$", repr=False)]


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
                raise ValueError(f"pairs[{k}] = ({i}, {j}) is out of range for {n} controllers")
        return self


class SleepJob(_Model):
    """Diagnostic job: holds its lease for ``seconds`` (fault tests, transport benchmarks)."""

    kind: Literal["sleep"] = "sleep"
    seconds: float = Field(ge=0, le=300, allow_inf_nan=False)


class PrecomputeJob(_Model):
    """A campaign's precomputation: scaling, frequency grid and bands, and either the whole
    ν-gap table with the model margins b(P̂, C) (a table of one chunk) or the layout of the
    ``campaign.margins`` / ``campaign.gap_chunk`` jobs that compute them.

    The coordinator's ``campaign.precompute`` job row, verbatim (``spec`` is the stored
    campaign specification).  ``chunk_entries``: target SISO-equivalent entries per table
    chunk (null: the default, ``ccert.workers.gaptable.DEFAULT_CHUNK_ENTRIES``)."""

    kind: Literal["campaign.precompute"] = "campaign.precompute"
    campaign_id: int
    spec: dict[str, Any]
    n_bands: int = Field(ge=2, le=10_000)
    chunk_entries: int | None = Field(default=None, ge=1, le=2**26)
    margin_block: int | None = Field(default=None, ge=1, le=100_000)


class MarginsJob(_Model):
    """Exact model margins b(P̂, C_k) for the controllers ``start`` … ``start + len − 1`` of a
    campaign, under its scaling (unscaled systems as stored; the worker applies W_i, W_o)."""

    kind: Literal["campaign.margins"] = "campaign.margins"
    campaign_id: int
    start: int = Field(ge=0)
    plant: SystemDoc
    controllers: list[SystemDoc] = Field(min_length=1)
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None
    pivot: SystemDoc | None = Field(
        default=None,
        description="the table's pivot controller (unscaled): the result then has "
        "δν⁺(C_pivot, C_k) for these controllers (``workers.table_wnc.pivot_bounds``)",
    )
    pivot_index: int | None = Field(default=None, ge=0, description="the pivot's index")

    @model_validator(mode="after")
    def _pivot(self) -> MarginsJob:
        if (self.pivot is None) != (self.pivot_index is None):
            raise ValueError("pivot and pivot_index come together")
        return self

    @property
    def at_pivot(self) -> int | None:
        """The pivot's position among ``controllers``, if it is one of them."""
        if self.pivot_index is None:
            return None
        k = self.pivot_index - self.start
        return k if 0 <= k < len(self.controllers) else None


class TableChunkJob(_Model):
    """A block of a campaign's n×n ν-gap table, as the whole-table engine gives it: rows
    [row_start, row_stop) against columns [col_start, col_stop).

    Three shapes: a strip of rows against every later column (col_start = row_start,
    col_stop = n, the default), a diagonal tile (col_start = row_start, col_stop =
    row_stop), or an off-diagonal tile (col_start ≥ row_stop).  Self-contained:
    ``controllers`` are the unscaled systems of the rows' and the columns' controllers, in
    index order and each once (a strip: row_start … n − 1; a diagonal tile: its rows; an
    off-diagonal tile: its rows, then its columns), ``plant`` the model P̂ (for the Park
    Lemma 3.3.1 pruning of the WNC), W_i / W_o the scaling and ``omega`` the table's grid
    (rad/s).  ``uppers``: the precompute's ``pivot_uppers`` for ``controllers`` (same
    order), with which the WNC of a MIMO table is settled through its pivot before
    counting (``workers.table_wnc.settle_wnc``)."""

    kind: Literal["campaign.gap_chunk"] = "campaign.gap_chunk"
    campaign_id: int
    row_start: int = Field(ge=0)
    row_stop: int = Field(ge=1)
    col_start: int | None = Field(default=None, ge=0, description="default: row_start")
    col_stop: int | None = Field(default=None, ge=1, description="default: n")
    n: int = Field(ge=1)
    plant: SystemDoc
    controllers: list[SystemDoc] = Field(min_length=1)
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None
    omega: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]] = Field(min_length=2)
    uppers: list[PivotUpper] | None = None

    @property
    def columns(self) -> tuple[int, int]:
        """[col_start, col_stop) with the defaults filled in."""
        c0 = self.row_start if self.col_start is None else self.col_start
        return c0, self.n if self.col_stop is None else self.col_stop

    @property
    def diagonal(self) -> bool:
        """The rows are the first controllers of the columns (a strip or a diagonal tile)."""
        return self.columns[0] == self.row_start

    @model_validator(mode="after")
    def _ranges(self) -> TableChunkJob:
        if not self.row_start < self.row_stop <= self.n:
            raise ValueError(
                f"rows [{self.row_start}, {self.row_stop}) are not a non-empty "
                f"range of the {self.n} rows"
            )
        c0, c1 = self.columns
        if not c0 < c1 <= self.n:
            raise ValueError(f"columns [{c0}, {c1}) are not a non-empty range of {self.n}")
        if self.diagonal:
            if c1 < self.row_stop:
                raise ValueError(
                    f"columns [{c0}, {c1}) end before the rows [{self.row_start}, {self.row_stop})"
                )
            need = c1 - c0
        elif c0 < self.row_stop:
            raise ValueError(
                f"columns [{c0}, {c1}) overlap the rows [{self.row_start}, {self.row_stop}) "
                "without starting with them"
            )
        else:
            need = (self.row_stop - self.row_start) + (c1 - c0)
        if len(self.controllers) != need:
            raise ValueError(
                f"{len(self.controllers)} controllers, rows [{self.row_start}, "
                f"{self.row_stop}) × columns [{c0}, {c1}) need {need}"
            )
        if self.uppers is not None and len(self.uppers) != need:
            raise ValueError(f"{len(self.uppers)} pivot bounds for {need} controllers")
        return self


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


class EstimateJob(_Model):
    """A raw test record's fact (Park Thm 4.3.1 with the campaign's band and probe facts),
    :func:`ccert.workers.runtime.estimate_job.run_estimate_job`.

    ``record`` is the canonical record (:mod:`ccert.schemas.record_upload`, sha256 ``sha256``);
    ``controller`` (and ``model``, the campaign's P̂, when the envelope is derived from the
    model loop) are unscaled as stored: the worker applies W_i, W_o."""

    kind: Literal["campaign.estimate"] = "campaign.estimate"
    campaign_id: int
    test_id: str = Field(min_length=1, max_length=500)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    record: RecordDoc
    controller: SystemDoc
    model: SystemDoc | None = None
    W_i: Diagonal | None = None
    W_o: Diagonal | None = None
    priors: EstimatePriors
    band_edges: list[BandEdge] = Field(min_length=2)
    points: list[Annotated[float, Field(ge=0, allow_inf_nan=False)]]
    dt: float = Field(gt=0, allow_inf_nan=False)
    # the campaign's estimate_through_controller: a record of fewer experiments than inputs
    # is estimated through ``controller`` (T = X·[C, I], Park (2.4))
    through_controller: bool = False


class KCellJob(_Model):
    """A k-cell campaign's whole run (Park §2.7.2): ``document`` is its ``kcell-campaign/1``
    document, with the ``simulated_truth`` its tests run on exactly;
    :func:`ccert.workers.kcell_cover.kcell_cover`, as ``ccert certify`` runs it."""

    kind: Literal["campaign.kcell"] = "campaign.kcell"
    campaign_id: int
    document: dict[str, Any]


CampaignJob = (
    PrecomputeJob
    | ExactGapJob
    | KappaBandsJob
    | EstimateJob
    | MarginsJob
    | TableChunkJob
    | KCellJob
)

JobPayload = Annotated[
    MarginJob
    | NugapJob
    | GapChunkJob
    | SleepJob
    | PrecomputeJob
    | ExactGapJob
    | KappaBandsJob
    | EstimateJob
    | MarginsJob
    | TableChunkJob
    | KCellJob,
    Field(discriminator="kind"),
]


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
        description="a guaranteed upper bound on δν, or null if the value is a grid lower bound"
    )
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


Ranges = list[tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=1)]]]


def _covers(ranges: Ranges, n: int, what: str) -> None:
    at = 0
    for a, b in ranges:
        if a != at or b <= a:
            raise ValueError(f"{what} must cover 0 … {n - 1} in consecutive ranges")
        at = b
    if at != n:
        raise ValueError(f"{what} must cover 0 … {n - 1} in consecutive ranges")


class PrecomputeOutcome(_Model):
    """Everything the coordinator stores for a campaign (in controller order).

    A table of one chunk comes whole: ``nugap``, ``exact``, ``b_model``, ``margins``.  A
    larger one comes as a layout: ``chunks`` (the block edges of the table: one
    ``campaign.gap_chunk`` job per square tile, blocks k ≤ l),
    ``margin_blocks`` (controller ranges of ``campaign.margins`` jobs) and the grid
    ``omega`` the chunks use; the table fields are then null."""

    kind: Literal["campaign.precompute"] = "campaign.precompute"
    nugap: list[list[FiniteFloat]] | None = None
    exact: list[list[bool]] | None = None
    b_model: list[FiniteFloat] | None = None
    margins: list[ModelMarginEntry] | None = None
    band_edges: list[BandEdge]
    points: list[FiniteFloat]
    W_i: list[FiniteFloat] | None
    W_o: list[FiniteFloat] | None
    scaling: str
    n_omega: int
    n_controllers: int | None = Field(default=None, ge=1)
    chunks: Ranges | None = None
    margin_blocks: Ranges | None = None
    omega: list[FiniteFloat] | None = None
    pivot_uppers: list[PivotUpper] | None = Field(
        default=None,
        description="a chunked MIMO table: δν⁺(C_pivot, C_i) for every controller, "
        "for the tiles' WNC triangle rule (as protocol 3 sent it; now ``pivot``)",
    )
    pivot: int | None = Field(
        default=None,
        ge=0,
        description="a chunked MIMO table: the index of the pivot controller; the margin "
        "jobs compute δν⁺(C_pivot, C_i) for their controllers, and the tile jobs are "
        "enqueued with them once every margin job is stored",
    )

    @property
    def chunked(self) -> bool:
        return self.chunks is not None

    @model_validator(mode="after")
    def _square(self) -> PrecomputeOutcome:
        table = (self.nugap, self.exact, self.b_model, self.margins)
        layout = (self.chunks, self.margin_blocks, self.omega, self.n_controllers)
        if all(x is None for x in layout):
            if self.pivot_uppers is not None or self.pivot is not None:
                raise ValueError("pivot_uppers and pivot belong to a chunk layout")
            if (
                self.nugap is None
                or self.exact is None
                or self.b_model is None
                or self.margins is None
            ):
                raise ValueError(
                    "nugap, exact, b_model and margins are required without a chunk layout"
                )
            n = len(self.b_model)
            if (
                len(self.margins) != n
                or len(self.nugap) != n
                or len(self.exact) != n
                or any(len(r) != n for r in self.nugap)
                or any(len(r) != n for r in self.exact)
            ):
                raise ValueError(f"nugap, exact and margins must match {n} controllers")
            return self
        if any(x is None for x in layout) or any(x is not None for x in table):
            raise ValueError(
                "a chunk layout needs chunks, margin_blocks, omega and "
                "n_controllers, and no table fields"
            )
        assert self.chunks is not None and self.margin_blocks is not None
        assert self.n_controllers is not None and self.omega is not None
        _covers(self.chunks, self.n_controllers, "chunks")
        _covers(self.margin_blocks, self.n_controllers, "margin_blocks")
        if len(self.omega) != self.n_omega:
            raise ValueError(f"omega has {len(self.omega)} points, n_omega is {self.n_omega}")
        if self.pivot_uppers is not None and len(self.pivot_uppers) != self.n_controllers:
            raise ValueError(
                f"pivot_uppers has {len(self.pivot_uppers)} entries for "
                f"{self.n_controllers} controllers"
            )
        if self.pivot is not None:
            if self.pivot_uppers is not None:
                raise ValueError("a layout has the pivot's bounds or the pivot, not both")
            if self.pivot >= self.n_controllers:
                raise ValueError(
                    f"pivot {self.pivot} is not one of the {self.n_controllers} controllers"
                )
        return self


class MarginsOutcome(_Model):
    """b(P̂, C_k) for the controllers ``start`` … of a ``campaign.margins`` job."""

    kind: Literal["campaign.margins"] = "campaign.margins"
    start: int = Field(ge=0)
    b: list[Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]] = Field(min_length=1)
    margins: list[ModelMarginEntry]
    pivot_uppers: list[PivotUpper] | None = Field(
        default=None, description="δν⁺(C_pivot, C_k) for the job's controllers, if asked"
    )

    @model_validator(mode="after")
    def _lengths(self) -> MarginsOutcome:
        if len(self.margins) != len(self.b):
            raise ValueError(f"{len(self.b)} margins b, {len(self.margins)} margin entries")
        if self.pivot_uppers is not None and len(self.pivot_uppers) != len(self.b):
            raise ValueError(f"{len(self.b)} margins b, {len(self.pivot_uppers)} pivot bounds")
        return self


GAP_CHUNK_ENCODING = "f8le-rowmajor+bits"


class TableChunkOutcome(_Model):
    """One chunk of a ν-gap table: rows [row_start, row_stop) × columns [col_start, col_stop).

    ``values``: base64 of the float64 little-endian row-major values (each in [0, 1]);
    ``exact``: base64 of one bit per entry (numpy ``packbits``, big bit order), set where the
    value is an exact δν (usable as an upper bound) rather than a grid lower bound.  The
    coordinator stores the values rounded down to float32 (``GapTableChunk``).
    ``lemma_pairs`` / ``counted_pairs``: how the WNC was settled for the chunk's pairs."""

    kind: Literal["campaign.gap_chunk"] = "campaign.gap_chunk"
    row_start: int = Field(ge=0)
    row_stop: int = Field(ge=1)
    col_start: int = Field(ge=0)
    col_stop: int = Field(ge=1)
    encoding: Literal["f8le-rowmajor+bits"] = "f8le-rowmajor+bits"
    values: str
    exact: str
    lemma_pairs: int = Field(default=0, ge=0)
    counted_pairs: int = Field(default=0, ge=0)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.row_stop - self.row_start, self.col_stop - self.col_start)

    def value_bytes(self) -> bytes:
        return base64.b64decode(self.values, validate=True)

    def exact_bytes(self) -> bytes:
        return base64.b64decode(self.exact, validate=True)

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """(values, exact) as (rows, cols) arrays."""
        h, w = self.shape
        v = np.frombuffer(self.value_bytes(), dtype="<f8").reshape(h, w).astype(np.float64)
        e = np.unpackbits(np.frombuffer(self.exact_bytes(), dtype=np.uint8), count=h * w)
        return v, e.astype(bool).reshape(h, w)

    @classmethod
    def pack(
        cls,
        *,
        row_start: int,
        col_start: int,
        values: NDArray[np.float64],
        exact: NDArray[np.bool_],
        lemma_pairs: int = 0,
        counted_pairs: int = 0,
    ) -> TableChunkOutcome:
        v = np.ascontiguousarray(values, dtype="<f8")
        e = np.asarray(exact, dtype=bool)
        if v.ndim != 2 or v.shape != e.shape:
            raise ValueError("values and exact must be 2-D arrays of the same shape")
        return cls(
            row_start=row_start,
            row_stop=row_start + v.shape[0],
            col_start=col_start,
            col_stop=col_start + v.shape[1],
            values=base64.b64encode(v.tobytes(order="C")).decode(),
            exact=base64.b64encode(np.packbits(e.ravel()).tobytes()).decode(),
            lemma_pairs=lemma_pairs,
            counted_pairs=counted_pairs,
        )

    @model_validator(mode="after")
    def _decodes(self) -> TableChunkOutcome:
        h, w = self.shape
        if h < 1 or w < 1:
            raise ValueError("rows and columns must be non-empty ranges")
        try:
            vb, eb = self.value_bytes(), self.exact_bytes()
        except (binascii.Error, ValueError):
            raise ValueError("values and exact must be base64") from None
        if len(vb) != 8 * h * w or len(eb) != (h * w + 7) // 8:
            raise ValueError(f"values / exact do not hold {h}×{w} entries")
        v = np.frombuffer(vb, dtype="<f8")
        if not np.all(np.isfinite(v)) or np.any(v < 0.0) or np.any(v > 1.0):
            raise ValueError("values must be finite ν-gaps in [0, 1]")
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


Unit = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Interpolation = Literal["periodic", "lipschitz", "cap"]


class EstimateOutcome(_Model):
    """The fact of one test record: bounds of kind ``bound_kind`` on the sampled loop.

    ``status`` "ok": from Park's bound; otherwise the bounds are the trivial ones
    (b ∈ [0, 1], not known stable) and ``reason`` says why.  ``plant_frf_re/_im``: the plant
    response seen at the probe points (ranking only)."""

    kind: Literal["campaign.estimate"] = "campaign.estimate"
    b_lower: Unit
    b_upper: Unit
    bound_kind: Literal["deterministic", "statistical"]
    # a statistical fact's confidence (V̄ estimated from the record, EstimatePriors.confidence)
    confidence: float | None = Field(default=None, gt=0, lt=1)
    stable: bool
    band_lower: list[Unit]
    points: list[FiniteFloat]
    point_upper: list[Unit]
    plant_frf_re: list[list[list[FiniteFloat]]] | None = None
    plant_frf_im: list[list[list[FiniteFloat]]] | None = None
    status: Literal["ok", "estimation_failed", "withdrawn", "saturated", "leakage", "no_priors"]
    reason: str | None = None
    warnings: list[str] = Field(default_factory=list)
    growth_ratio: FiniteFloat | None = None
    b_nominal: FiniteFloat | None = None
    omega_peak: FiniteFloat | None = None
    estimate_b_lower: FiniteFloat | None = None
    estimate_b_upper: FiniteFloat | None = None
    n_bins: int | None = None
    priors_used: dict[str, Any] | None = None
    interpolation: Interpolation | None = Field(
        default=None, description="the between-bin bound that gave b_lower"
    )
    band_interpolation: list[Interpolation] = Field(
        default_factory=list,
        description="the between-bin bound that gave each band_lower "
        "(periodic interpolation, Park's Lipschitz cones, or the envelope cap M̃/(1−ρ̃))",
    )

    @model_validator(mode="after")
    def _ordered(self) -> EstimateOutcome:
        if self.b_lower > self.b_upper:
            raise ValueError(f"b_lower {self.b_lower} exceeds b_upper {self.b_upper}")
        if len(self.points) != len(self.point_upper):
            raise ValueError("points and point_upper differ in length")
        return self


class KCellCellOutcome(_Model):
    center: list[FiniteFloat]
    half: float = Field(gt=0, allow_inf_nan=False, description="half the cell's side")
    status: Literal["certified", "excluded", "undecided", "untestable"]
    by_test: int | None = Field(ge=0, description="index of the test it rests on")
    via: Literal["ball", "chained"] | None
    evidence: dict[str, FiniteFloat] | None = Field(
        description="chained: nugap_upper δν⁺ from the test, b_center, radius r_c"
    )


class KCellTestOutcome(_Model):
    theta: list[FiniteFloat]
    b_lower: Unit = Field(description="the test's guaranteed b(P, C(θ₀)) (exact, simulated)")
    radius: FiniteFloat = Field(ge=0, description="Park (2.28) radius around θ₀; 0 if none")
    planned_radius: FiniteFloat = Field(description="the radius planned with b(P̂, C(θ₀))")
    certified_cells: int = Field(ge=0)


class KCellOutcome(_Model):
    """A k-cell run: the cells of the box with their status, and the tests."""

    kind: Literal["campaign.kcell"] = "campaign.kcell"
    names: list[str] = Field(min_length=1)
    alpha: Unit
    box: list[tuple[FiniteFloat, FiniteFloat]] = Field(min_length=1)
    cells: list[KCellCellOutcome]
    tests: list[KCellTestOutcome]
    log: list[str]


CampaignOutcome = (
    PrecomputeOutcome
    | ExactGapOutcome
    | KappaBandsOutcome
    | EstimateOutcome
    | MarginsOutcome
    | TableChunkOutcome
    | KCellOutcome
)

JobResult = Annotated[
    MarginOutcome
    | NugapOutcome
    | GapChunkOutcome
    | SleepOutcome
    | PrecomputeOutcome
    | ExactGapOutcome
    | KappaBandsOutcome
    | EstimateOutcome
    | MarginsOutcome
    | TableChunkOutcome
    | KCellOutcome,
    Field(discriminator="kind"),
]


# --------------------------------------------------------------------------- exchanges


class JobAssignment(_Model):
    job_id: int
    lease_token: int = Field(description="the fencing token; submit the result with it")
    lease_secret: LeaseSecret = Field(
        description="the claim's secret: heartbeats, the result and a release must present it"
    )
    attempt: int
    lease_expires_at: datetime
    lease_seconds: float | None = Field(
        default=None,
        gt=0,
        allow_inf_nan=False,
        description="the lease length; heartbeat every lease_seconds / 3 (null: derive it "
        "from lease_expires_at)",
    )
    payload: JobPayload


class WorkerInfo(_Model):
    """What a worker tells the coordinator about itself (kept in the ``workers`` table)."""

    host: str = Field(max_length=200)
    pid: int = Field(ge=0)
    concurrency: int = Field(default=1, ge=1, le=64)
    version: str | None = Field(default=None, max_length=64, description="ccert version")


class ClaimRequest(_Message):
    type: Literal["claim"] = "claim"
    worker_id: WorkerId
    credential: Credential = Field(description="the worker's API token (role worker)")
    kinds: list[JobKind] | None = Field(default=None, description="null: any kind")
    capacity: int = Field(default=1, ge=1, le=64, description="at most this many jobs")
    info: WorkerInfo | None = None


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
    lease_secret: LeaseSecret
    worker_id: WorkerId
    credential: Credential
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


class HeartbeatRequest(_Message):
    """``extend``: the worker is still computing ``job_id`` under ``lease_token``; ``release``:
    it gives the job back without counting the attempt (clean shutdown)."""

    type: Literal["heartbeat"] = "heartbeat"
    worker_id: WorkerId
    credential: Credential
    job_id: int
    lease_token: int
    lease_secret: LeaseSecret
    action: Literal["extend", "release"] = "extend"


class HeartbeatReply(_Message):
    """``extended`` (the new ``lease_expires_at``), ``released``, ``stale`` (the lease is not
    this worker's any more: abandon the job, do not submit) or ``error``."""

    type: Literal["heartbeat_reply"] = "heartbeat_reply"
    job_id: int | None = None
    status: Literal["extended", "released", "stale", "error"]
    lease_expires_at: datetime | None = None
    detail: str | None = None
    error: ErrorInfo | None = None

    @model_validator(mode="after")
    def _consistent(self) -> HeartbeatReply:
        if (self.status == "error") != (self.error is not None):
            raise ValueError("error must be set exactly when status is 'error'")
        if (self.status == "extended") != (self.lease_expires_at is not None):
            raise ValueError("lease_expires_at must be set exactly when status is 'extended'")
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


def decode(data: bytes | None, cls: type[M]) -> M:
    """Parse ``data`` as a ``cls`` message; raises :class:`MessageError`."""
    what = cls.__name__
    if not data:
        raise MessageError("malformed", f"{what}: empty message")
    try:
        obj = json.loads(data, parse_constant=reject_json_constant)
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
            "the coordinator and the workers",
        )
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
    def heartbeat(self) -> str:
        return f"{self.prefix}/heartbeat"

    @property
    def lab(self) -> str:
        """Live tests streamed by labs (ccert.schemas.lab_stream)."""
        return f"{self.prefix}/lab"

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
        rest = key[len(head) :]
        return rest if _CHUNK_RE.match(rest) else None
