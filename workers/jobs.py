"""Run one job payload with the pure numerics: :func:`run_job` (no I/O, no Zenoh).

The worker process (:mod:`ccert.workers.worker`) calls it between claiming a job and
submitting the result; tests call it to get the expected results directly.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np

from ccert.schemas.messages import (
    GapChunkJob,
    GapChunkOutcome,
    GapEntry,
    JobPayload,
    JobResult,
    MarginJob,
    MarginOutcome,
    NugapJob,
    NugapOutcome,
    SleepJob,
    SleepOutcome,
    WncOutcome,
)

from .gaptable import gap_table
from .lti import FloatArray
from .margin import b_margin
from .nugap import WNC_FAILS, WNC_HOLDS, NugapResult, nugap

_WNC_NAMES: dict[int, Literal["holds", "fails"]] = {WNC_HOLDS: "holds", WNC_FAILS: "fails"}


def _diag(d: list[float] | None) -> FloatArray | None:
    return None if d is None else np.diag(np.asarray(d, dtype=float))


def _nugap_outcome(r: NugapResult) -> NugapOutcome:
    w = r.wnc
    return NugapOutcome(
        nugap=r.nugap, nugap_upper=r.nugap_upper, kappa_max=r.kappa_max,
        omega_peak=r.omega_peak, bound_kind=r.bound_kind,
        wnc=WncOutcome(status=w.status, rhp_zeros=w.rhp_zeros, required=w.required,
                       boundary_zeros=w.boundary_zeros, reason=w.reason))


def _margin(job: MarginJob) -> MarginOutcome:
    r = b_margin(job.plant.to_state_space(), job.controller.to_state_space(),
                 W_i=_diag(job.W_i), W_o=_diag(job.W_o))
    return MarginOutcome(b=r.b, b_lower=r.b_lower, stable=r.stable, omega_peak=r.omega_peak,
                         bound_kind=r.bound_kind)


def _nugap(job: NugapJob) -> NugapOutcome:
    g0, g1 = (s.to_state_space() for s in job.systems)
    return _nugap_outcome(nugap(g0, g1, W_i=_diag(job.W_i), W_o=_diag(job.W_o),
                                role=job.role))


def _gap_chunk(job: GapChunkJob) -> GapChunkOutcome:
    ctrls = [c.to_state_space() for c in job.controllers]
    W_i, W_o = _diag(job.W_i), _diag(job.W_o)
    entries: list[GapEntry] = []
    if job.method == "exact":
        for i, j in job.pairs:
            r = nugap(ctrls[i], ctrls[j], W_i=W_i, W_o=W_o)
            entries.append(GapEntry(i=i, j=j, nugap=r.nugap, nugap_upper=r.nugap_upper,
                                    exact=True, wnc=r.wnc.status))
    else:
        t = gap_table(ctrls, W_i=W_i, W_o=W_o, n_omega=job.n_omega)
        for i, j in job.pairs:
            wnc = _WNC_NAMES.get(int(t.wnc[i, j]), "indeterminate")
            exact = bool(t.exact[i, j])
            value = float(t.nugap[i, j])
            entries.append(GapEntry(i=i, j=j, nugap=value,
                                    nugap_upper=value if exact else None,
                                    exact=exact, wnc=wnc))
    return GapChunkOutcome(method=job.method, entries=entries)


def run_job(payload: JobPayload) -> JobResult:
    """The result of one job.  Raises on numerical failure (the worker reports the error)."""
    if isinstance(payload, MarginJob):
        return _margin(payload)
    if isinstance(payload, NugapJob):
        return _nugap(payload)
    if isinstance(payload, GapChunkJob):
        return _gap_chunk(payload)
    if isinstance(payload, SleepJob):
        time.sleep(payload.seconds)
        return SleepOutcome(seconds=payload.seconds)
    raise TypeError(f"unknown job payload {type(payload).__name__}")
