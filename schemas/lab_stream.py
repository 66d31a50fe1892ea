"""Wire messages of a live test streamed from a lab to the coordinator over Zenoh.

A lab (``ccert lab run``) runs one closed-loop test and sends its recorded samples while the
test runs; the coordinator estimates as they arrive (Holzel & Morelli's recursive least
squares, workers/live_test.py), recomputes the deterministic bound at every completed
period, and answers each batch with its stop rule.  At the end the stream becomes an
ordinary test record (``test-upload/1``: the same sha256 storage, estimate job and
certificate path as ``POST /campaigns/{id}/tests``).

One exchange, request → reply, on ``ccert/<deployment>/lab`` (:attr:`Keys.lab
<ccert.schemas.messages.Keys>`): the reply is the acknowledgement.

- :class:`LabOpen` opens (or re-opens) stream ``stream_id``: the campaign, the record's
  metadata (design inside) and the priors of the upload it will become.  Re-opening an open
  stream with the same content is how a lab resumes after a dropped link: the reply's
  ``next_seq`` is the first batch not stored.
- :class:`LabBatch` carries batch ``seq`` = 0, 1, 2, … of consecutive samples.  The
  coordinator stores batch ``next_seq`` only: an earlier one is a duplicate (acknowledged,
  not stored again), a later one is answered with the ``next_seq`` to resend from.  So a
  lab that resends everything from the last acknowledged batch loses and duplicates
  nothing.
- :class:`LabFinish` ends the stream (all planned samples sent, or the stop rule said
  stop): the coordinator turns the stored samples (whole periods) into the test record.

Every reply is a :class:`LabReply`: ``next_seq``, the samples and periods stored, the latest
deterministic bound, the stop rule (``continue``, ``decided``, ``unsafe`` or ``useless``)
and, once finished, the test record.

``credential`` is the lab's API token (a team token of the campaign's project, or admin):
a lab can stream only to its own project's campaigns.  Samples travel as base64 of
little-endian float64, row-major (samples × channels), exactly as measured: the stored
record's bytes do not depend on how the samples were batched.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from .documents import reject_json_constant
from .messages import Credential, ErrorInfo, MessageError, _Message, _Model, decode
from .record_meta import RecordMeta
from .record_upload import UploadPriors

#: the largest batch a lab may send (samples × channels values)
MAX_BATCH_VALUES = 1 << 20

StreamId = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")]
StopRule = Literal["continue", "decided", "unsafe", "useless"]


class LabOpen(_Message):
    """Open stream ``stream_id`` for a test of ``meta.controller_id`` in a campaign."""

    kind: Literal["lab.open"] = "lab.open"
    credential: Credential
    campaign_id: int = Field(ge=1)
    stream_id: StreamId
    meta: RecordMeta
    priors: UploadPriors = Field(default_factory=UploadPriors)
    margin_floor: float | None = Field(
        default=None,
        gt=0,
        lt=1,
        allow_inf_nan=False,
        description="stop the test (unsafe) once the live margin is under this",
    )


class LabBatch(_Message):
    """Batch ``seq`` of a stream: ``samples`` consecutive samples of w, y and u."""

    kind: Literal["lab.batch"] = "lab.batch"
    credential: Credential
    stream_id: StreamId
    seq: int = Field(ge=0)
    start: int = Field(ge=0, description="the index of the batch's first sample in the test")
    samples: int = Field(ge=1)
    channels: int = Field(ge=3, description="injected (p + m), then y (p), then u (m)")
    data: str = Field(description="base64 of float64 LE, samples × channels, row-major")

    def array(self) -> NDArray[np.float64]:
        """The batch as a (samples, channels) array."""
        raw = base64.b64decode(self.data, validate=True)
        return np.frombuffer(raw, dtype="<f8").reshape(self.samples, self.channels).astype(float)

    @classmethod
    def pack(
        cls, *, credential: str, stream_id: str, seq: int, start: int, data: NDArray[np.float64]
    ) -> LabBatch:
        a = np.ascontiguousarray(data, dtype="<f8")
        if a.ndim != 2:
            raise ValueError("a batch is a (samples, channels) array")
        return cls(
            credential=credential,
            stream_id=stream_id,
            seq=seq,
            start=start,
            samples=a.shape[0],
            channels=a.shape[1],
            data=base64.b64encode(a.tobytes()).decode(),
        )

    @model_validator(mode="after")
    def _decodes(self) -> LabBatch:
        if self.samples * self.channels > MAX_BATCH_VALUES:
            raise ValueError(
                f"a batch holds at most {MAX_BATCH_VALUES} values; this one "
                f"{self.samples}×{self.channels}"
            )
        try:
            raw = base64.b64decode(self.data, validate=True)
        except (binascii.Error, ValueError):
            raise ValueError("data must be base64") from None
        if len(raw) != 8 * self.samples * self.channels:
            raise ValueError(f"data does not hold {self.samples}×{self.channels} float64 values")
        if not np.all(np.isfinite(np.frombuffer(raw, dtype="<f8"))):
            raise ValueError("data must be finite numbers")
        return self


class LabFinish(_Message):
    """End stream ``stream_id`` after ``batches`` batches: the record is made and stored."""

    kind: Literal["lab.finish"] = "lab.finish"
    credential: Credential
    stream_id: StreamId
    batches: int = Field(ge=0, description="how many batches the lab sent (a check)")


LabRequest = Annotated[LabOpen | LabBatch | LabFinish, Field(discriminator="kind")]


class LiveBound(_Model):
    """The deterministic bound on the first ``periods`` periods (Park Thm 4.3.1) of the
    first ``experiments`` experiments (every one, unless estimated through the controller)."""

    periods: int
    experiments: int | None = None
    b_lower: float
    b_upper: float
    kind: str


class StopState(_Model):
    """The stop rule after the samples stored so far."""

    rule: StopRule
    reason: str
    samples: int = Field(description="the samples stored when the rule was decided")
    confidence: float | None = Field(
        default=None,
        gt=0,
        lt=1,
        description="a statistical decided stop (campaigns with allow_statistical): the "
        "confidence of its bound at this look, V̄ estimated from the data; the record is "
        "estimated the same way and its fact is statistical, labelled with the confidence "
        "over all the test's looks (noise_from_data_looks)",
    )


class LabTest(_Model):
    """The test record a finished stream became."""

    test_id: str
    sha256: str
    samples: int = Field(description="the samples in the record (whole periods)")
    duplicate: bool


class LabReply(_Message):
    """The coordinator's answer to every lab request."""

    status: Literal["ok", "finished", "error"]
    stream_id: str | None = None
    next_seq: int = 0
    samples: int = 0
    periods: int = 0
    bound: LiveBound | None = None
    stop: StopState | None = None
    test: LabTest | None = None
    error: ErrorInfo | None = None


_REQUESTS: dict[str, type[LabOpen] | type[LabBatch] | type[LabFinish]] = {
    "lab.open": LabOpen,
    "lab.batch": LabBatch,
    "lab.finish": LabFinish,
}


def decode_lab_request(data: bytes | None) -> LabOpen | LabBatch | LabFinish:
    """Parse a lab request (its ``kind`` picks the message); raises ``MessageError``."""
    try:
        obj = json.loads(data or b"null", parse_constant=reject_json_constant)
    except (ValueError, UnicodeDecodeError):
        obj = None  # decode() below names the problem
    kind = obj.get("kind") if isinstance(obj, dict) else None
    cls = _REQUESTS.get(kind) if isinstance(kind, str) else None
    if cls is None and isinstance(obj, dict):
        raise MessageError(
            "invalid", f"lab request: kind must be one of {sorted(_REQUESTS)}, got {kind!r}"
        )
    return decode(data, cls or LabOpen)


# --------------------------------------------------------------------------- the live view


class LiveFrequencyPoint(_Model):
    """The statistical estimate at one excited bin: ‖T̂(ω) e_j‖ of the column the bin's
    channel excites (a lower estimate of σ̄(T̂(ω))) and its 1σ."""

    omega: float = Field(description="rad/s")
    gain: float
    sigma: float


class LiveStreamView(_Model):
    """One stream as the dashboard and ``ccert campaign watch`` show it."""

    stream_id: str
    controller: str
    state: Literal["open", "finished"]
    samples: int = Field(description="samples received and stored")
    planned: int = Field(description="samples the design records")
    periods: int
    n_period: int
    bounds: list[LiveBound] = Field(description="the deterministic bound at every period")
    stop: StopState | None
    rule: StopRule = Field(description="the stop rule's state now")
    frequency: list[LiveFrequencyPoint] = Field(
        default_factory=list, description="the latest statistical estimate (statistical)"
    )
    test_id: str | None = None


class LiveView(_Model):
    """``GET /campaigns/{id}/live`` (Server-Sent Events ``live``: one per change)."""

    campaign_id: int
    alpha: float = Field(description="the campaign's certification level")
    version: int = Field(description="increases with every change of a stream")
    streams: list[LiveStreamView]
