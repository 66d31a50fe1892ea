"""Excitation design format (``excitation/1``), JSON.

Describes a periodic excitation exactly (bins, amplitudes, phases per
channel, experiment matrix Q), so the time series can be regenerated
bit-for-bit by :func:`ccert.workers.excitation.signals`.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ccert.workers.excitation import DesignError, ExcitationDesign, design_from_spec


class ChannelSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    bins: list[int]
    amplitudes: list[float]
    phases: list[float]

    @model_validator(mode="after")
    def _lengths(self) -> ChannelSpec:
        if not (len(self.bins) == len(self.amplitudes) == len(self.phases)):
            raise ValueError(f"channel {self.name}: bins, amplitudes and phases differ in length")
        if not all(math.isfinite(x) for x in self.amplitudes + self.phases):
            raise ValueError(f"channel {self.name}: amplitudes and phases must be finite")
        return self


class ExcitationDesignModel(BaseModel):
    """Wire form of an :class:`ExcitationDesign`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal["excitation/1"] = "excitation/1"
    method: Literal["standard", "zippered"]
    dt: float = Field(gt=0, description="sample time (s)")
    n_period: int = Field(ge=4, description="samples per period N")
    periods: int = Field(ge=1, description="recorded periods K")
    n_pre: int = Field(ge=0, description="pre-experiment samples N_r (Park Def. 4.2.1)")
    channels: list[ChannelSpec]
    Q: list[list[float]]
    q_kind: str
    cond_Q: float
    null_bins: list[int] = Field(default_factory=list)
    peak_factor: list[float]
    u_max: list[float]
    plant_outputs: int | None = None
    controller_id: str | None = None

    @model_validator(mode="after")
    def _check(self) -> ExcitationDesignModel:
        n = len(self.channels)
        if n == 0:
            raise ValueError("channels: at least one input channel is needed")
        if len(self.Q) != n or any(len(r) != len(self.Q[0]) for r in self.Q):
            raise ValueError(f"Q must be {n} rows (one per channel) of equal length")
        if not all(math.isfinite(x) for r in self.Q for x in r):
            raise ValueError("Q must be finite")
        try:
            self.to_design()
        except DesignError as exc:
            raise ValueError(str(exc)) from None
        return self

    def to_design(self) -> ExcitationDesign:
        """The numerics' design, validated (:func:`ccert.workers.excitation.design_from_spec`)."""
        return design_from_spec(
            method=self.method,
            dt=self.dt,
            n_period=self.n_period,
            periods=self.periods,
            n_pre=self.n_pre,
            channel_names=tuple(c.name for c in self.channels),
            bins=[c.bins for c in self.channels],
            amplitudes=[c.amplitudes for c in self.channels],
            phases=[c.phases for c in self.channels],
            Q=np.asarray(self.Q, dtype=float),
            q_kind=self.q_kind,
            null_bins=self.null_bins,
            peak_factor=tuple(self.peak_factor),
            u_max=tuple(self.u_max),
        )


def design_to_model(
    d: ExcitationDesign, *, plant_outputs: int | None = None, controller_id: str | None = None
) -> ExcitationDesignModel:
    return ExcitationDesignModel(
        method="zippered" if d.method == "zippered" else "standard",
        dt=d.dt,
        n_period=d.n_period,
        periods=d.periods,
        n_pre=d.n_pre,
        channels=[
            ChannelSpec(
                name=d.channel_names[j],
                bins=list(d.bins[j]),
                amplitudes=list(d.amplitudes[j]),
                phases=list(d.phases[j]),
            )
            for j in range(d.n_inputs)
        ],
        Q=d.Q.tolist(),
        q_kind=d.q_kind,
        cond_Q=d.cond_Q,
        null_bins=list(d.null_bins),
        peak_factor=list(d.peak_factor),
        u_max=list(d.u_max),
        plant_outputs=plant_outputs,
        controller_id=controller_id,
    )


def design_summary(m: ExcitationDesignModel) -> dict[str, Any]:
    """A short description for humans and the CLI."""
    return {
        "method": m.method,
        "dt": m.dt,
        "n_period": m.n_period,
        "periods": m.periods,
        "n_pre": m.n_pre,
        "n_inputs": len(m.channels),
        "n_experiments": len(m.Q[0]),
        "q_kind": m.q_kind,
        "cond_Q": m.cond_Q,
        "n_bins": sum(len(c.bins) for c in m.channels),
        "null_bins": len(m.null_bins),
        "peak_factor": max(m.peak_factor),
    }
