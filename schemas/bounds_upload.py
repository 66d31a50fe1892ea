"""Precomputed bounds of one closed-loop test, uploaded to a campaign (``POST
/campaigns/{id}/tests`` with bounds instead of a raw record; the record form is
:mod:`ccert.schemas.record_upload`)."""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .documents import find_nonfinite

MAX_NAME = 200  # longest campaign name or controller id


class PlantFRF(BaseModel):
    """P(jω) at the campaign's probe points, shape (K, p, m), as real and imaginary parts."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    re: list[list[list[float]]]
    im: list[list[list[float]]]


class BoundsUpload(BaseModel):
    """The outcome of one closed-loop test of a controller (the bounds of kind ``kind``)."""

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
        found = find_nonfinite(v)
        if found is not None:
            raise ValueError(f"{found[0]}: non-finite number {found[1]} is not allowed")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> BoundsUpload:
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
