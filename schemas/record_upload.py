"""Uploading a raw closed-loop test record to a campaign (``test-upload/1``), JSON.

``POST /campaigns/{id}/tests`` with this body (instead of precomputed bounds)::

    {"format": "test-upload/1",               (optional)
     "controller_id": "C3",                   (optional: default record.meta.controller_id)
     "record": {"meta": <test-record/1 metadata, RecordMeta>,
                "injected": <array>, "y": <array>, "u": <array>},
     "priors": {"M": .., "rho": .. | "from_model_safety": ..,
                "u_max": .., "u_bar": .., "noise_bound": .. | "noise_amplitude": ..}}

An ``<array>`` has shape (experiments, K·N samples, channels) and is either nested JSON
lists of numbers or ``{"encoding": "f8le-base64", "shape": [q, L, c], "data": "<base64 of
the little-endian float64 values, C order>"}``.  ``injected`` is w = [r; d], ``y`` the plant
outputs, ``u`` the plant inputs, recorded after the pre-experiment (test-record/1).

The record is stored in its *canonical* form (:func:`canonical_record`: every array
base64-encoded, keys sorted, compact JSON) and addressed by the sha256 of those bytes, so
the same record is the same content however it was spelled.  At most
:data:`MAX_RECORD_VALUES` samples in all.

Priors (Park Thm 4.2.2 / 4.3.1; what the deterministic bound needs beyond the data):

* the impulse-response envelope σ̄(H(n)) ≤ M̃ρ̃ⁿ of the tested loop: ``M`` and ``rho``, or
  ``from_model_safety`` S (derived from the campaign's model loop T(P̂, C) with safety S,
  ``priors_from_model``);
* ``u_bar``: |s_j(t)| ≤ ū before the pre-experiment (0 if the loop was at rest);
* ``u_max``: |s_j(t)| ≤ u_max during the experiment (default: the design's u_max; never
  below the recorded amplitude);
* the noise: ``noise_bound`` V̄ ≥ σ̄(𝕍^l) of the K·N-record noise DFT matrix, or
  ``noise_amplitude`` v with |v_i(t)| ≤ v on every measured channel (then
  V̄ = √(channels·experiments)·√(K·N)·v, ``noise_bound_from_amplitude``); or, in a campaign
  with ``allow_statistical``, ``noise_from_data`` c: V̄ estimated from the record's
  noise-only bins at confidence c (``noise_bound_from_data``), and the fact is
  *statistical*.  ``noise_from_data_looks`` L (default 1): the record was chosen by a
  sequential stop among L looks at the data (a live test, ccert.schemas.lab_stream); V̄
  is then estimated at 1 − (1 − c)/L, so that c still holds for the look that stopped
  (Bonferroni over the looks).

Fields missing from the upload are taken from the campaign's ``priors``; a prior that is
still missing refuses the upload (:func:`ccert.service.record_priors.resolve_priors`).
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .record_io import ValidatedRecord
from .record_meta import FloatArray, RecordError, RecordMeta, validate_arrays

FORMAT: Literal["test-upload/1"] = "test-upload/1"
ARRAY_ENCODING = "f8le-base64"
MAX_RECORD_VALUES = 2_097_152  # samples over injected, y and u together (16 MiB as float64)

Dim = Annotated[int, Field(ge=0)]


class EncodedArray(BaseModel):
    """A float64 array, little-endian, C order, base64-encoded."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    encoding: Literal["f8le-base64"]
    shape: tuple[Dim, Dim, Dim] = Field(description="(experiments, samples, channels)")
    data: str


ArrayIn = EncodedArray | list[list[list[float]]]


class RecordDoc(BaseModel):
    """A test-record/1 record on the wire: metadata and the three arrays."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    meta: RecordMeta
    injected: ArrayIn = Field(description="w = [r; d], (experiments, K·N, p + m)")
    y: ArrayIn = Field(description="plant outputs, (experiments, K·N, p)")
    u: ArrayIn = Field(description="plant inputs, (experiments, K·N, m)")

    @field_validator("injected", "y", "u", mode="before")
    @classmethod
    def _numeric(cls, v: Any, info: Any) -> Any:
        # a nested list is checked in C (numpy) before pydantic looks at each element: a
        # million wrong elements would otherwise be a million errors
        if not isinstance(v, list):
            return v
        try:
            a = np.asarray(v)
        except (ValueError, TypeError, OverflowError):
            a = None
        if a is None or a.ndim != 3 or a.dtype.kind not in "fi":
            raise ValueError(
                f"{info.field_name}: must be a 3-D array of numbers "
                "(experiments × samples × channels)"
            )
        if a.size > MAX_RECORD_VALUES:
            raise ValueError(
                f"{info.field_name}: {a.size} values, at most {MAX_RECORD_VALUES} are accepted"
            )
        return v

    @model_validator(mode="before")
    @classmethod
    def _bounded(cls, data: Any) -> Any:
        # before the design is built (that allocates a period): K·N within the size limit
        meta = data.get("meta") if isinstance(data, dict) else None
        design = meta.get("design") if isinstance(meta, dict) else None
        if isinstance(design, dict):
            n, k = design.get("n_period"), design.get("periods")
            if isinstance(n, int) and isinstance(k, int) and n * k > MAX_RECORD_VALUES:
                raise ValueError(
                    f"meta.design: K·N = {k}·{n} samples per experiment, at most "
                    f"{MAX_RECORD_VALUES} are accepted"
                )
        return data


class UploadPriors(BaseModel):
    """The priors of Park's deterministic bound, as the test team states them."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    M: float | None = Field(default=None, gt=0, description="M̃ of σ̄(H(n)) ≤ M̃ρ̃ⁿ")
    rho: float | None = Field(default=None, gt=0, lt=1, description="ρ̃ of σ̄(H(n)) ≤ M̃ρ̃ⁿ")
    from_model_safety: float | None = Field(
        default=None,
        ge=1,
        description="derive M̃, ρ̃ from the model loop T(P̂, C) with this safety factor",
    )
    u_max: float | None = Field(
        default=None, gt=0, description="|s_j(t)| ≤ u_max during the experiment"
    )
    u_bar: float | None = Field(
        default=None, ge=0, description="|s_j(t)| ≤ ū before the pre-experiment"
    )
    noise_bound: float | None = Field(
        default=None, ge=0, description="V̄ ≥ σ̄ of the noise DFT matrix"
    )
    noise_amplitude: float | None = Field(
        default=None, ge=0, description="|v_i(t)| ≤ this on every measured channel"
    )
    noise_from_data: float | None = Field(
        default=None,
        gt=0,
        lt=1,
        description="estimate V̄ from the record's noise-only bins near each excited bin "
        "at this confidence instead of a noise prior: the bound is then statistical "
        "(Regan §2.2; needs two periods or null bins), accepted only where the campaign "
        "allows statistical bounds",
    )
    noise_from_data_looks: int | None = Field(
        default=None,
        ge=1,
        description="with noise_from_data c: the record was chosen by a sequential stop "
        "among this many looks at the data (a live test); V̄ is estimated at "
        "1 − (1 − c)/looks so that c holds for the look that stopped (Bonferroni)",
    )

    @model_validator(mode="after")
    def _consistent(self) -> UploadPriors:
        if self.noise_from_data_looks is not None and self.noise_from_data is None:
            raise ValueError("noise_from_data_looks needs noise_from_data")
        if (self.M is None) != (self.rho is None):
            raise ValueError("give M and rho together")
        if self.M is not None and self.from_model_safety is not None:
            raise ValueError("give either M and rho or from_model_safety, not both")
        given = [
            n
            for n in ("noise_bound", "noise_amplitude", "noise_from_data")
            if getattr(self, n) is not None
        ]
        if len(given) > 1:
            raise ValueError(f"give one of noise_bound, noise_amplitude, noise_from_data: {given}")
        return self


class RecordUpload(BaseModel):
    """``POST /campaigns/{id}/tests`` with a raw record (module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal["test-upload/1"] = FORMAT
    controller_id: str | None = Field(
        default=None, min_length=1, max_length=200, description="default: record.meta.controller_id"
    )
    record: RecordDoc
    priors: UploadPriors = Field(default_factory=UploadPriors)

    @model_validator(mode="after")
    def _controller(self) -> RecordUpload:
        if self.controller_id is not None and self.controller_id != self.record.meta.controller_id:
            raise ValueError(
                f"controller_id {self.controller_id!r} differs from "
                f"record.meta.controller_id {self.record.meta.controller_id!r}"
            )
        return self

    @property
    def controller(self) -> str:
        return self.controller_id or self.record.meta.controller_id


class EstimatePriors(BaseModel):
    """The resolved priors an estimate job uses (``sources`` says where each came from)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    envelope: Literal["explicit", "model"]
    M: float | None = Field(default=None, gt=0)
    rho: float | None = Field(default=None, gt=0, lt=1)
    safety: float | None = Field(default=None, ge=1)
    u_max: float = Field(gt=0)
    u_bar: float = Field(ge=0)
    noise_bound: float | None = Field(default=None, ge=0)
    noise_amplitude: float | None = Field(default=None, ge=0)
    # set instead of noise_bound: V̄ is estimated from the record, and the fact is
    # statistical at this confidence (UploadPriors.noise_from_data) ...
    confidence: float | None = Field(default=None, gt=0, lt=1)
    # ... over this many looks at the data (UploadPriors.noise_from_data_looks): V̄ is
    # estimated at look_level(confidence, looks)
    looks: int = Field(default=1, ge=1)
    sources: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _envelope(self) -> EstimatePriors:
        if (self.noise_bound is None) == (self.confidence is None):
            raise ValueError("give noise_bound, or confidence for a V̄ estimated from the data")
        if self.looks != 1 and self.confidence is None:
            raise ValueError("looks: only for a V̄ estimated from the data (confidence)")
        if self.envelope == "explicit" and (self.M is None or self.rho is None):
            raise ValueError("an explicit envelope needs M and rho")
        if self.envelope == "model" and self.safety is None:
            raise ValueError("an envelope from the model needs its safety factor")
        return self


# --------------------------------------------------------------------------- arrays


def encode_array(x: FloatArray) -> EncodedArray:
    a = np.ascontiguousarray(np.asarray(x, dtype="<f8"))
    if a.ndim != 3:
        raise ValueError(f"expected a 3-D array, got shape {a.shape}")
    return EncodedArray(
        encoding="f8le-base64",
        shape=(a.shape[0], a.shape[1], a.shape[2]),
        data=base64.b64encode(a.tobytes(order="C")).decode("ascii"),
    )


def _size(a: ArrayIn) -> int:
    if isinstance(a, EncodedArray):
        return math.prod(a.shape)
    return sum(len(row) for exp in a for row in exp)


def _decode(name: str, a: ArrayIn) -> FloatArray:
    if isinstance(a, EncodedArray):
        try:
            raw = base64.b64decode(a.data, validate=True)
        except (binascii.Error, ValueError):
            raise RecordError(f"record.{name}: data is not valid base64") from None
        n = math.prod(a.shape)
        if len(raw) != 8 * n:
            raise RecordError(
                f"record.{name}: {len(raw)} bytes of data, shape {list(a.shape)} needs {8 * n}"
            )
        return np.frombuffer(raw, dtype="<f8").reshape(a.shape).astype(np.float64)
    try:
        arr = np.asarray(a, dtype=np.float64)
    except ValueError:
        raise RecordError(
            f"record.{name}: ragged nested lists (expected experiments × samples × channels)"
        ) from None
    if arr.ndim != 3:
        raise RecordError(
            f"record.{name}: expected (experiments, samples, channels), got shape {arr.shape}"
        )
    return arr


def decode_record(doc: RecordDoc) -> ValidatedRecord:
    """The validated record of a wire record; :class:`RecordError` names the field."""
    total = sum(_size(a) for a in (doc.injected, doc.y, doc.u))
    if total > MAX_RECORD_VALUES:
        raise RecordError(
            f"record: {total} samples in injected, y and u, at most "
            f"{MAX_RECORD_VALUES} are accepted"
        )
    arrs = {name: _decode(name, getattr(doc, name)) for name in ("injected", "y", "u")}
    try:
        validate_arrays(doc.meta, arrs["injected"], arrs["y"], arrs["u"])
    except RecordError as exc:
        raise RecordError(f"record.{exc}") from None
    return ValidatedRecord(doc.meta, arrs["injected"], arrs["y"], arrs["u"])


def canonical_record(rec: ValidatedRecord) -> RecordDoc:
    """The stored form: every array base64-encoded."""
    return RecordDoc(
        meta=rec.meta,
        injected=encode_array(rec.injected),
        y=encode_array(rec.y),
        u=encode_array(rec.u),
    )


def record_bytes(doc: RecordDoc) -> bytes:
    """Canonical JSON bytes of a (canonical) record: what is hashed and stored."""
    return json.dumps(
        doc.model_dump(mode="json"),
        sort_keys=True,
        separators=(",", ":"),
        ensure_ascii=False,
        allow_nan=False,
    ).encode()


def make_upload(
    meta: RecordMeta,
    injected: FloatArray,
    y: FloatArray,
    u: FloatArray,
    priors: UploadPriors | dict[str, Any],
    *,
    controller_id: str | None = None,
    lists: bool = False,
) -> dict[str, Any]:
    """The JSON body of an upload (arrays base64-encoded, or nested lists with ``lists``)."""
    pr = priors if isinstance(priors, UploadPriors) else UploadPriors.model_validate(priors)

    def arr(x: FloatArray) -> Any:
        if lists:
            return np.asarray(x, dtype=float).tolist()
        return encode_array(x).model_dump(mode="json")

    body: dict[str, Any] = {
        "format": FORMAT,
        "record": {
            "meta": meta.model_dump(mode="json"),
            "injected": arr(injected),
            "y": arr(y),
            "u": arr(u),
        },
        "priors": pr.model_dump(mode="json", exclude_none=True),
    }
    if controller_id is not None:
        body["controller_id"] = controller_id
    return body
