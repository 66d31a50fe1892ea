"""Closed-loop test record format (``test-record/1``) and its validation.

Per experiment: the injected signals w = [r; d], the measured plant outputs
y and plant inputs u (z = [y; u], the signals T(P, C) maps to), the sample
time, channel names and units, the design it used and the controller id.
Arrays live in NPZ (or CSV) files; the metadata is this model.

Validation: shapes, finite values, consistent sample times, the record is
long enough for the design, and every excited bin carries energy in the
injected data.  A record either validates completely or is refused.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .excitation_design import ExcitationDesignModel

FloatArray = NDArray[np.float64]


class RecordMeta(BaseModel):
    """Metadata of a test record (everything but the arrays)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal["test-record/1"] = "test-record/1"
    dt: float = Field(gt=0)
    controller_id: str
    output_names: list[str]
    input_names: list[str]
    injected_names: list[str]
    output_units: list[str] | None = None
    input_units: list[str] | None = None
    design: ExcitationDesignModel
    actuator_limit: float | None = None
    notes: str | None = None

    @model_validator(mode="after")
    def _check(self) -> RecordMeta:
        if not math.isfinite(self.dt):
            raise ValueError("dt must be finite")
        if abs(self.dt - self.design.dt) > 1e-12 * self.dt:
            raise ValueError(f"dt {self.dt:g} differs from the design's dt {self.design.dt:g}")
        p, m = len(self.output_names), len(self.input_names)
        if p == 0 or m == 0:
            raise ValueError("output_names and input_names must be non-empty")
        if len(self.injected_names) != p + m:
            raise ValueError(
                f"injected_names: {len(self.injected_names)} names, T(P,C) has "
                f"{p + m} inputs [r; d]"
            )
        if len(self.design.channels) != p + m:
            raise ValueError(
                f"design has {len(self.design.channels)} channels, the record needs {p + m}"
            )
        for nm, u in (("output_units", self.output_units), ("input_units", self.input_units)):
            want = p if nm == "output_units" else m
            if u is not None and len(u) != want:
                raise ValueError(f"{nm}: {len(u)} units for {want} channels")
        return self


class RecordError(ValueError):
    """A test record is refused; one line, names the field."""


def validate_arrays(
    meta: RecordMeta,
    injected: FloatArray,
    y: FloatArray,
    u: FloatArray,
    time: FloatArray | None = None,
) -> None:
    """Check the arrays against the metadata; raise RecordError on the first problem."""
    d = meta.design
    p, m = len(meta.output_names), len(meta.input_names)
    q = len(d.Q[0])
    L = d.n_period * d.periods
    for name, arr, ch in (("injected", injected, p + m), ("y", y, p), ("u", u, m)):
        if arr.ndim != 3:
            raise RecordError(
                f"{name}: expected (experiments, samples, channels), got shape {arr.shape}"
            )
        if arr.shape[0] != q:
            raise RecordError(f"{name}: {arr.shape[0]} experiments, the design has {q}")
        if arr.shape[2] != ch:
            raise RecordError(f"{name}: {arr.shape[2]} channels, expected {ch}")
        if arr.shape[1] < L:
            raise RecordError(f"{name}: {arr.shape[1]} samples, the design needs K·N = {L}")
        if arr.shape[1] != L:
            raise RecordError(
                f"{name}: {arr.shape[1]} samples, expected exactly K·N = {L} "
                "(trim the pre-experiment)"
            )
        if not np.all(np.isfinite(arr)):
            raise RecordError(f"{name}: contains non-finite values")
    if time is not None:
        if time.shape != (L,):
            raise RecordError(f"time: shape {time.shape}, expected ({L},)")
        steps = np.diff(time)
        if steps.size and np.max(np.abs(steps - meta.dt)) > 1e-6 * meta.dt:
            raise RecordError(f"time: sample spacing is not the declared dt = {meta.dt:g}")
    # excited bins must carry energy in the injected data
    W = np.abs(np.fft.rfft(injected, axis=1))
    K = d.periods
    for j, c in enumerate(d.channels):
        if not c.bins:
            continue
        e = W[:, np.asarray(c.bins) * K, j].max(axis=0)
        ref = float(W[:, :, j].max())
        if ref == 0 or np.any(e < 1e-6 * ref):
            bad = c.bins[int(np.argmin(e))]
            raise RecordError(
                f"injected channel {c.name}: excited bin {bad} has no energy in "
                "the data (wrong design or not the recorded signal)"
            )
