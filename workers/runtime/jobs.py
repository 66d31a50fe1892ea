"""Run one job payload with the pure numerics: :func:`run_job` (no I/O, no Zenoh).

The worker process (:mod:`ccert.workers.runtime.worker`) calls it between claiming a job and
submitting the result; tests call it to get the expected results directly.

The coordinator's campaign jobs (``campaign.precompute``, ``campaign.exact_gap``,
``campaign.kappa_bands``) are computed here too, by :func:`run_campaign_job`: the embedded
executor of :mod:`ccert.service.campaigns` and the remote workers call the same function.
A large campaign's table and model margins come from ``campaign.gap_chunk`` and
``campaign.margins`` jobs (the layout is the precompute job's result): each computes
exactly its part of what the one-shot ``gap_table`` gives.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import time
from collections import OrderedDict
from typing import Any, Literal

import numpy as np

from ccert.schemas.campaign import Campaign
from ccert.schemas.documents import parse_campaign, parse_system
from ccert.schemas.lti import SSSystem, TFSystem, ZPKSystem
from ccert.schemas.messages import (
    BandEdge,
    CampaignJob,
    CampaignOutcome,
    EstimateJob,
    ExactGapJob,
    ExactGapOutcome,
    GapChunkJob,
    GapChunkOutcome,
    GapEntry,
    JobPayload,
    JobResult,
    KappaBandsJob,
    KappaBandsOutcome,
    KCellCellOutcome,
    KCellJob,
    KCellOutcome,
    KCellTestOutcome,
    MarginJob,
    MarginOutcome,
    MarginsJob,
    MarginsOutcome,
    ModelMarginEntry,
    NugapJob,
    NugapOutcome,
    PrecomputeJob,
    PrecomputeOutcome,
    SleepJob,
    SleepOutcome,
    TableChunkJob,
    TableChunkOutcome,
    WncOutcome,
)

from ..bands import band_partition, band_points, kappa_band_sups
from ..constant_scaling import constant_scaling
from ..gaptable import (
    DEFAULT_CHUNK_ENTRIES,
    DEFAULT_N_OMEGA,
    DEFAULT_TILE_ENTRIES,
    MARGIN_JOB_CONTROLLERS,
    ControllerData,
    controller_data,
    entry_weight,
    gap_block,
    gap_table,
    gap_tile,
    margin_blocks,
    tile_edges,
)
from ..lti import FloatArray, StateSpace, common_dt, default_grid
from ..margin import (
    MarginResult,
    b_margin,
    diag_scaling,
    scale_controller,
    scale_plant,
    scaling_entries,
)
from ..nugap import WNC_FAILS, WNC_HOLDS, NugapResult, nugap
from ..table_wnc import (
    WNC_SRC_COUNTED,
    WNC_SRC_LEMMA,
    pivot_bounds,
    triangle_applies,
    triangle_pivot,
)

_WNC_NAMES: dict[int, Literal["holds", "fails"]] = {WNC_HOLDS: "holds", WNC_FAILS: "fails"}


def _nugap_outcome(r: NugapResult) -> NugapOutcome:
    w = r.wnc
    return NugapOutcome(
        nugap=r.nugap,
        nugap_upper=r.nugap_upper,
        kappa_max=r.kappa_max,
        omega_peak=r.omega_peak,
        bound_kind=r.bound_kind,
        wnc=WncOutcome(
            status=w.status,
            rhp_zeros=w.rhp_zeros,
            required=w.required,
            boundary_zeros=w.boundary_zeros,
            reason=w.reason,
        ),
    )


def _margin(job: MarginJob) -> MarginOutcome:
    r = b_margin(
        job.plant.to_state_space(),
        job.controller.to_state_space(),
        W_i=diag_scaling(job.W_i),
        W_o=diag_scaling(job.W_o),
    )
    return MarginOutcome(
        b=r.b, b_lower=r.b_lower, stable=r.stable, omega_peak=r.omega_peak, bound_kind=r.bound_kind
    )


def _nugap(job: NugapJob) -> NugapOutcome:
    g0, g1 = (s.to_state_space() for s in job.systems)
    return _nugap_outcome(
        nugap(g0, g1, W_i=diag_scaling(job.W_i), W_o=diag_scaling(job.W_o), role=job.role)
    )


def _gap_chunk(job: GapChunkJob) -> GapChunkOutcome:
    ctrls = [c.to_state_space() for c in job.controllers]
    W_i, W_o = diag_scaling(job.W_i), diag_scaling(job.W_o)
    entries: list[GapEntry] = []
    if job.method == "exact":
        for i, j in job.pairs:
            r = nugap(ctrls[i], ctrls[j], W_i=W_i, W_o=W_o)
            entries.append(
                GapEntry(
                    i=i, j=j, nugap=r.nugap, nugap_upper=r.nugap_upper, exact=True, wnc=r.wnc.status
                )
            )
    else:
        t = gap_table(ctrls, W_i=W_i, W_o=W_o, n_omega=job.n_omega)
        for i, j in job.pairs:
            wnc = _WNC_NAMES.get(int(t.wnc[i, j]), "indeterminate")
            exact = bool(t.exact[i, j])
            value = float(t.nugap[i, j])
            entries.append(
                GapEntry(
                    i=i,
                    j=j,
                    nugap=value,
                    nugap_upper=value if exact else None,
                    exact=exact,
                    wnc=wnc,
                )
            )
    return GapChunkOutcome(method=job.method, entries=entries)


# --------------------------------------------------------------------------- campaign jobs


def resolve_scaling(
    campaign: Campaign, plant: StateSpace, controllers: list[StateSpace]
) -> tuple[FloatArray | None, FloatArray | None, str]:
    """The constant scaling (W_i, W_o) the campaign asks for (:func:`constant_scaling`)."""
    s = campaign.scaling
    spec = s if isinstance(s, str) else (s.W_i, s.W_o)
    return constant_scaling(spec, plant, controllers)


def _edge(x: float) -> BandEdge:
    return "inf" if math.isinf(x) else float(x)


def _scaled(system: dict[str, Any], W_i: list[float] | None, W_o: list[float] | None) -> StateSpace:
    return scale_controller(
        parse_system(system, "controller"), diag_scaling(W_i), diag_scaling(W_o)
    )


def _margin_entry(m: MarginResult) -> ModelMarginEntry:
    return ModelMarginEntry(
        b_lower=float(m.b_lower),
        stable=bool(m.stable),
        omega_peak=None
        if m.omega_peak is None or not math.isfinite(m.omega_peak)
        else float(m.omega_peak),
        bound_kind=m.bound_kind,
    )


def _precompute(job: PrecomputeJob) -> PrecomputeOutcome:
    """Scaling, grid and bands, as ``run_campaign`` prepares them; then the whole gap table
    and the model margins if the table is one chunk, else the layout of the chunk and
    margin jobs that compute them (``_table_chunk``, ``_margins``)."""
    spec = parse_campaign(job.spec, "campaign")
    plant = spec.plant
    assert isinstance(plant, SSSystem | TFSystem | ZPKSystem)
    P_hat = plant.to_state_space()
    cs = spec.controller_set()
    ids = [e.id for e in cs.controllers]
    ctrls = [e.system.to_state_space() for e in cs.controllers]
    W_i, W_o, how = resolve_scaling(spec, P_hat, ctrls)
    Ps = scale_plant(P_hat, W_i, W_o)
    Cs = [scale_controller(c, W_i, W_o) for c in ctrls]
    n, c_in = len(Cs), Cs[0].n_inputs
    q = Cs[0].n_outputs + c_in  # the controllers' graph bases are q × c_in
    # a table larger than one chunk is laid out in square tiles, one job each
    entries = n * (n + 1) // 2 * entry_weight(q, c_in)
    if entries > (job.chunk_entries or DEFAULT_CHUNK_ENTRIES):
        chunks = tile_edges(n, q, c_in, job.chunk_entries or DEFAULT_TILE_ENTRIES)
        common_dt(*Cs, Ps)
        om = default_grid([*Cs, Ps], DEFAULT_N_OMEGA)  # the grid gap_table(Cs, plant=Ps) uses
        edges = band_partition(om, job.n_bands, P_hat.dt)
        per_job = job.margin_block or (
            MARGIN_JOB_CONTROLLERS if entry_weight(q, c_in) == 1 else MARGIN_JOB_CONTROLLERS // 4
        )
        # the tiles settle the WNC of a MIMO table through one pivot, as gap_table does; the
        # margin jobs compute the pivot's bounds in parallel (n exact gaps: serial here,
        # they were a fifth of a 2,000-controller F100 precompute's work)
        pivot = triangle_pivot(n) if triangle_applies(n, q, c_in) else None
        return PrecomputeOutcome(
            band_edges=[_edge(float(x)) for x in edges],
            points=[float(x) for x in band_points(edges)],
            W_i=scaling_entries(W_i),
            W_o=scaling_entries(W_o),
            scaling=how,
            n_omega=int(om.size),
            n_controllers=n,
            chunks=chunks,
            margin_blocks=margin_blocks(n, per_job),
            omega=[float(x) for x in om],
            pivot=pivot,
        )
    table = gap_table(Cs, ids=ids, plant=Ps)
    assert table.b_model is not None and table.margins is not None
    edges = band_partition(table.omega, job.n_bands, P_hat.dt)
    return PrecomputeOutcome(
        nugap=np.asarray(table.nugap, dtype=float).tolist(),
        exact=np.asarray(table.exact, dtype=bool).tolist(),
        b_model=[float(x) for x in table.b_model],
        margins=[_margin_entry(m) for m in table.margins],
        band_edges=[_edge(float(x)) for x in edges],
        points=[float(x) for x in band_points(edges)],
        W_i=scaling_entries(W_i),
        W_o=scaling_entries(W_o),
        scaling=how,
        n_omega=int(table.omega.size),
    )


def _margins(job: MarginsJob) -> MarginsOutcome:
    """b(P̂, C_k) exactly as the whole-table precomputation gets them (scaled plant and
    controllers, ``b_margin``); with a pivot, also the controllers' part of the table's
    ``pivot_uppers`` (``pivot_bounds`` of the scaled systems, as ``_precompute`` would)."""
    Ps = scale_plant(parse_system(job.plant, "plant"), diag_scaling(job.W_i), diag_scaling(job.W_o))
    Cs = [_scaled(doc, job.W_i, job.W_o) for doc in job.controllers]
    res = [b_margin(Ps, c) for c in Cs]
    uppers = None
    if job.pivot is not None:
        pivot = _scaled(job.pivot, job.W_i, job.W_o)
        uppers = [float(x) for x in pivot_bounds(pivot, Cs, at_pivot=job.at_pivot)]
    return MarginsOutcome(
        start=job.start,
        b=[float(r.b) for r in res],
        margins=[_margin_entry(r) for r in res],
        pivot_uppers=uppers,
    )


class _DataCache:
    """A bounded LRU of :class:`~ccert.workers.gaptable.ControllerData` by content.

    A chunk job needs the per-controller data (graph symbol, bases on the grid, stability and
    b(P̂, C)(ω)) of every column controller, and the chunks of one table share most of their
    columns; a worker (or the embedded executor) computes it once per controller and table.
    Memoization only: the key is the content of everything the data depends on (controller
    and plant documents, scaling, grid), so a chunk's result is the same with or without it.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[str, str], ControllerData] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: tuple[str, str]) -> ControllerData | None:
        with self._lock:
            got = self._items.get(key)
            if got is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return got

    def put(self, key: tuple[str, str], value: ControllerData) -> None:
        size = value.nbytes
        if size > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old.nbytes
            self._items[key] = value
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._items.popitem(last=False)
                self._bytes -= dropped.nbytes

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
            self.hits = self.misses = 0


# per process: about 18 KiB per SISO controller on a 256-point grid, 410 KiB for F100
CONTROLLER_CACHE = _DataCache(1024 * 2**20)


def _digest(obj: Any, extra: bytes = b"") -> str:
    h = hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode())
    h.update(extra)
    return h.hexdigest()


def _table_chunk(job: TableChunkJob) -> TableChunkOutcome:
    """Rows [row_start, row_stop) × columns [col_start, col_stop) of the table
    ``gap_table(Cs, plant=Ps)`` of the campaign's scaled controllers and plant
    (``gaptable.gap_block`` for a strip or a diagonal tile, ``gap_tile`` off the diagonal)."""
    P_hat = parse_system(job.plant, "plant")
    Ps = scale_plant(P_hat, diag_scaling(job.W_i), diag_scaling(job.W_o))
    om = np.array(job.omega, dtype=float)
    context = _digest([job.plant, job.W_i, job.W_o], om.tobytes())
    keys = [(context, _digest(doc)) for doc in job.controllers]
    data: list[ControllerData | None] = [CONTROLLER_CACHE.get(k) for k in keys]
    missing = [k for k, d in enumerate(data) if d is None]
    if missing:
        Cs = [_scaled(job.controllers[k], job.W_i, job.W_o) for k in missing]
        common_dt(*Cs, Ps)
        for k, d in zip(missing, controller_data(Cs, om, plant=Ps), strict=True):
            data[k] = d
            CONTROLLER_CACHE.put(keys[k], d)
    full = [d for d in data if d is not None]
    h = job.row_stop - job.row_start
    c0, c1 = job.columns
    uppers = None if job.uppers is None else np.array(job.uppers, dtype=float)
    if job.diagonal:  # a strip, or a diagonal tile: the strip of a table of c1 controllers
        blk = gap_block(full, om, rows=h, n=c1, row_start=job.row_start, uppers=uppers)
        upper = np.arange(blk.shape[1])[None, :] > np.arange(h)[:, None]
    else:
        blk = gap_tile(full[:h], full[h:], om, row_start=job.row_start, uppers=uppers)
        upper = np.ones(blk.shape, dtype=bool)
    return TableChunkOutcome.pack(
        row_start=job.row_start,
        col_start=c0,
        values=blk.nugap,
        exact=blk.exact,
        lemma_pairs=int(np.count_nonzero(upper & (blk.wnc_source == WNC_SRC_LEMMA))),
        counted_pairs=int(np.count_nonzero(upper & (blk.wnc_source == WNC_SRC_COUNTED))),
    )


def _kcell(job: KCellJob) -> KCellOutcome:
    """A k-cell campaign's run: :func:`ccert.workers.kcell_cover.kcell_cover` on its family
    and box, the tests simulated exactly on its ``simulated_truth`` (as ``ccert certify``)."""
    from ccert.schemas.kcell import parse_kcell_campaign

    from ..kcell_cover import FamilyCoefficients, kcell_cover

    kc = parse_kcell_campaign(job.document, "campaign.kcell")
    if kc.simulated_truth is None:
        raise ValueError("campaign.kcell: the document has no simulated_truth to test on")
    fam, o = kc.family, kc.kcell
    res = kcell_cover(
        FamilyCoefficients(list(fam.grid), fam.num, fam.den, fam.dt),
        list(o.box),
        kc.campaign.plant.to_state_space(),
        kc.simulated_truth.to_state_space(),
        kc.campaign.alpha,
        cell=o.cell,
        min_radius=o.min_radius,
        max_tests=o.max_tests,
        strategy=kc.campaign.strategy,
        cover=o.cover,
    )
    return KCellOutcome(
        names=res.names,
        alpha=res.alpha,
        box=[(float(lo), float(hi)) for lo, hi in res.box],
        cells=[
            KCellCellOutcome(
                center=c.center.tolist(),
                half=c.half,
                status=c.status,
                by_test=c.by_test,
                via=c.via,
                evidence=c.evidence,
            )
            for c in res.cells
        ],
        tests=[
            KCellTestOutcome(
                theta=t.theta.tolist(),
                b_lower=t.b_lower,
                radius=t.radius,
                planned_radius=t.planned_radius,
                certified_cells=t.certified_cells,
            )
            for t in res.tests
        ],
        log=res.log,
    )


def run_campaign_job(payload: CampaignJob) -> CampaignOutcome:
    """The numerics of one campaign job: a pure function of its self-contained payload."""
    if isinstance(payload, ExactGapJob):
        a = _scaled(payload.a, payload.W_i, payload.W_o)
        b = _scaled(payload.b, payload.W_i, payload.W_o)
        r = nugap(a, b)
        return ExactGapOutcome(
            nugap_upper=float(r.nugap_upper),
            wnc=bool(r.wnc.holds),
            nugap=float(r.nugap),
            bound=r.bound_kind,
        )
    if isinstance(payload, KappaBandsJob):
        a = _scaled(payload.a, payload.W_i, payload.W_o)
        b = _scaled(payload.b, payload.W_i, payload.W_o)
        edges = np.array([float(x) for x in payload.band_edges], dtype=float)
        return KappaBandsOutcome(kappa_bands=[float(x) for x in kappa_band_sups(a, b, edges)])
    if isinstance(payload, PrecomputeJob):
        return _precompute(payload)
    if isinstance(payload, MarginsJob):
        return _margins(payload)
    if isinstance(payload, TableChunkJob):
        return _table_chunk(payload)
    if isinstance(payload, EstimateJob):
        from .estimate_job import run_estimate_job

        return run_estimate_job(payload)
    if isinstance(payload, KCellJob):
        return _kcell(payload)
    raise TypeError(f"unknown campaign job payload {type(payload).__name__}")


# --------------------------------------------------------------------------- dispatch


def run_job(payload: JobPayload) -> JobResult:
    """The result of one job.  Raises on numerical failure (the worker reports the error)."""
    if isinstance(
        payload,
        PrecomputeJob
        | ExactGapJob
        | KappaBandsJob
        | EstimateJob
        | MarginsJob
        | TableChunkJob
        | KCellJob,
    ):
        return run_campaign_job(payload)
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
