"""A ready campaign's facts as the engine reads them: the prepared (immutable) part, loaded
once and kept in a bounded cache, and the loaded part that grows with tests and jobs."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, cast, overload

import numpy as np
from numpy.typing import NDArray

from ccert.schemas.campaign import Campaign as CampaignSpec
from ccert.schemas.documents import parse_system
from ccert.workers.lti import FloatArray, StateSpace

from ..db.models import GapTableChunk, Job, floor_float32
from ..engine import Facts, TestFact
from ..errors import ComputeFailed
from ..gap_matrix import ROW_BLOCK, QuantizedGaps
from ..job_kinds import KIND_GAP_CHUNK, KIND_MARGINS


def floats(xs: Sequence[float | str]) -> FloatArray:
    return np.array([float(x) for x in xs], dtype=float)


def scaled_controller(
    system: dict[str, Any], W_i: list[float] | None, W_o: list[float] | None
) -> StateSpace:
    from ccert.workers.margin import diag_scaling, scale_controller

    return scale_controller(
        parse_system(system, "controller"), diag_scaling(W_i), diag_scaling(W_o)
    )


class WireSystems(Sequence[dict[str, Any]]):
    """The controllers' stored systems (wire form), parsed from their JSON text on first
    use, one by one: a plan needs none of them, a test or an exact gap two, the graph bases
    all.  Parsing all 20,000 of a large campaign took a second that the first GET /next
    after a load waited for."""

    def __init__(self, texts: Sequence[str]) -> None:
        self._texts = list(texts)
        self._parsed: list[dict[str, Any] | None] = [None] * len(self._texts)

    def __len__(self) -> int:
        return len(self._texts)

    @overload
    def __getitem__(self, k: int) -> dict[str, Any]: ...
    @overload
    def __getitem__(self, k: slice) -> list[dict[str, Any]]: ...
    def __getitem__(self, k: int | slice) -> dict[str, Any] | list[dict[str, Any]]:
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        got = self._parsed[k]
        if got is None:  # two threads may parse the same one: equal results
            got = self._parsed[k] = json.loads(self._texts[k])
        return got


class ScaledControllers(Sequence[StateSpace]):
    """The campaign's scaled controllers, realized on first use, one by one: planning
    (``GET /next``) needs none of them, a test or a live stream one, the graph bases all.
    Realizing all 20,000 of a large campaign (parse, tf→ss, scale) takes seconds that the
    first request after a load would otherwise wait for."""

    def __init__(
        self, systems: Sequence[dict[str, Any]], W_i: list[float] | None, W_o: list[float] | None
    ) -> None:
        self._systems, self._W_i, self._W_o = systems, W_i, W_o
        self._done: list[StateSpace | None] = [None] * len(systems)

    def __len__(self) -> int:
        return len(self._systems)

    @overload
    def __getitem__(self, k: int) -> StateSpace: ...
    @overload
    def __getitem__(self, k: slice) -> list[StateSpace]: ...
    def __getitem__(self, k: int | slice) -> StateSpace | list[StateSpace]:
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        got = self._done[k]
        if got is None:  # two threads may realize the same one: the same pure result
            got = self._done[k] = scaled_controller(self._systems[k], self._W_i, self._W_o)
        return got

    def realized(self) -> list[StateSpace]:
        """The ones realized so far (their memory)."""
        return [c for c in self._done if c is not None]


def failure(job: Job) -> str:
    """A failed precompute-stage job's error, naming the part for margins and chunks."""
    err = job.last_error or "unknown error"
    p = job.payload or {}
    if job.kind == KIND_GAP_CHUNK:
        r0, r1 = p.get("row_start"), p.get("row_stop")
        c0, c1 = p.get("col_start", r0), p.get("col_stop", p.get("n"))
        return f"gap-table chunk rows [{r0}, {r1}) × columns [{c0}, {c1}): {err}"
    if job.kind == KIND_MARGINS:
        k0 = int(p.get("start", 0))
        return f"model margins of controllers [{k0}, {k0 + len(p.get('controllers', []))}): {err}"
    return err


def stored_table(n: int, chunks: Iterable[GapTableChunk]) -> FloatArray:
    """The full n×n ν-gap table as stored (float64, 8n² bytes: reports, benchmarks): each
    chunk's block where it was computed, the rest of the symmetric table from the transpose
    (a chunked table stores row blocks of its upper triangle).  Raises if an entry is
    missing."""
    table = np.full((n, n), np.nan)
    for ch in chunks:
        v, _e = ch.unpack()
        table[ch.row_start : ch.row_stop, ch.col_start : ch.col_stop] = v
    missing = np.isnan(table)
    if missing.any():
        table[missing] = table.T[missing]
        if np.isnan(table).any():
            raise ComputeFailed(f"the gap table has {int(np.isnan(table).sum())} missing entries")
    return table


IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def stored_block(
    n: int, chunks: Iterable[GapTableChunk], idx: IntArray
) -> tuple[FloatArray, BoolArray]:
    """The stored ν-gap values and exact flags of the sub-table ``idx`` × ``idx`` (as
    :func:`stored_table` has them, entries a chunked table does not store taken from the
    transpose), without an n×n copy: a report of a large campaign shows a decimated table.
    Raises if an entry is missing."""
    idx = np.asarray(idx, dtype=np.int64)
    m = idx.size
    pos = np.full(n, -1, dtype=np.int64)
    pos[idx] = np.arange(m)
    values = np.full((m, m), np.nan)
    exact = np.zeros((m, m), dtype=bool)
    for ch in chunks:
        rows = idx[(idx >= ch.row_start) & (idx < ch.row_stop)]
        cols = idx[(idx >= ch.col_start) & (idx < ch.col_stop)]
        if rows.size == 0 or cols.size == 0:
            continue
        v, e = ch.unpack()
        at = np.ix_(pos[rows], pos[cols])
        here = np.ix_(rows - ch.row_start, cols - ch.col_start)
        values[at] = v[here]
        exact[at] = e[here]
    missing = np.isnan(values)
    if missing.any():
        values[missing] = values.T[missing]
        exact[missing] = exact.T[missing]
        if np.isnan(values).any():
            raise ComputeFailed(f"the gap table has {int(np.isnan(values).sum())} missing entries")
    return values, exact


def exact_offdiagonal(chunks: Iterable[GapTableChunk]) -> int:
    """How many off-diagonal entries of the full symmetric table are exact (each stored
    entry counts once, and once more where its transpose is not stored), chunk by chunk.
    The chunks do not overlap (each entry is stored once)."""
    chunks = list(chunks)
    rects = [(c.row_start, c.row_stop, c.col_start, c.col_stop) for c in chunks]
    total = 0
    for ch, (r0, r1, c0, c1) in zip(chunks, rects, strict=True):
        _v, e = ch.unpack()
        e = np.array(e, dtype=bool)
        i = np.arange(r0, r1)[:, None]
        j = np.arange(c0, c1)[None, :]
        e &= i != j
        total += 2 * int(np.count_nonzero(e))
        for s0, s1, t0, t1 in rects:  # entries whose transpose another chunk stores
            a0, a1, b0, b1 = max(r0, t0), min(r1, t1), max(c0, s0), min(c1, s1)
            if a0 < a1 and b0 < b1:
                total -= int(np.count_nonzero(e[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0]))
    return total


def compact_table(n: int, chunks: Iterable[GapTableChunk]) -> QuantizedGaps:
    """The engine's table from its stored chunks: 16-bit lower bounds (``QuantizedGaps``,
    2n² bytes), filled chunk by chunk so that no float64 n×n copy exists.  Raises if an
    entry is missing."""
    table = QuantizedGaps(n)
    for ch in chunks:
        v, _e = ch.unpack()  # float32 rounded down as stored (float64 in older rows)
        table.put_block(ch.row_start, ch.col_start, v)
    missing = table.missing()
    if missing:
        raise ComputeFailed(f"the gap table has {missing} missing entries")
    return table


class TableAssemblies:
    """The engine tables of precomputing campaigns, filled tile by tile as their results
    commit, so that a campaign turning ready needs no read of its stored table (at 20,000
    controllers that read is 800 MB from the database, about half a minute).

    Each entry is the 16-bit table that :func:`compact_table` would load from the stored
    chunks, code for code: the blocks are rounded down to float32 first, as stored.  It is
    a cache: a campaign not assembled here (a coordinator restart mid-precompute, another
    process, the byte budget) is loaded from the database as before.  Thread-safe: results
    commit on the transport's threads.
    """

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self._tables: dict[int, QuantizedGaps] = {}
        self._refused: set[int] = set()
        self._guard = threading.Lock()
        self.hits = 0  # tables handed out complete (the rest were loaded from the database)

    def put(
        self, campaign_id: int, n: int, row_start: int, col_start: int, values: FloatArray
    ) -> None:
        """Add one committed tile of campaign ``campaign_id`` (n controllers); a campaign
        whose table would exceed the budget is not assembled (it loads from the database).

        Parameters
        ----------
        campaign_id, n : int
            The campaign and its number of controllers (the table is n×n).
        row_start, col_start : int
            Where the tile lies; its mirror is filled too.
        values : ndarray
            The tile's computed values (float64, as the worker sent them).
        """
        with self._guard:
            table = self._tables.get(campaign_id)
            if table is None:
                if campaign_id in self._refused:
                    return
                used = sum(t.nbytes for t in self._tables.values())
                if used + 2 * n * n > self.budget_bytes:
                    self._refused.add(campaign_id)
                    return
                table = self._tables[campaign_id] = QuantizedGaps(n)
            if table.n != n:
                self._tables.pop(campaign_id)
                self._refused.add(campaign_id)
                return
        # disjoint tiles of one table: written outside the guard (numpy releases no
        # element twice; a tile delivered twice writes the same codes); rounded to the
        # stored float32 row block by row block (no tile-sized temporaries)
        for a in range(0, values.shape[0], ROW_BLOCK):
            rows = floor_float32(values[a : a + ROW_BLOCK]).astype(np.float64)
            table.put_block(row_start + a, col_start, rows)

    def take(self, campaign_id: int, n: int) -> QuantizedGaps | None:
        """The assembled table of a campaign, removed from here, if it is complete (an
        incomplete one, e.g. a tile whose commit hook still runs, is loaded from the
        database instead).  Later tiles of the campaign are ignored until :meth:`drop`."""
        with self._guard:
            table = self._tables.pop(campaign_id, None)
            self._refused.add(campaign_id)
        if table is None or table.n != n or table.missing():
            return None
        with self._guard:
            self.hits += 1
        return table

    def drop(self, campaign_id: int) -> None:
        with self._guard:
            self._tables.pop(campaign_id, None)
            self._refused.discard(campaign_id)

    @property
    def nbytes(self) -> int:
        with self._guard:
            return sum(t.nbytes for t in self._tables.values())


@dataclass
class Prepared:
    """A ready campaign's immutable facts, loaded once (spec, systems, margins, table)."""

    campaign_id: int
    spec: CampaignSpec
    ids: list[str]
    systems: Sequence[dict[str, Any]]  # unscaled controller systems (wire form)
    controllers: Sequence[StateSpace]  # scaled (ScaledControllers: realized on first use)
    db_ids: list[int]
    W_i: list[float] | None
    W_o: list[float] | None
    b_model: FloatArray
    nugap: QuantizedGaps  # lower bounds of the stored table (the engine screens and ranks)
    band_edges: FloatArray
    points: FloatArray
    finished: bool = False  # loaded after the campaign was done (a report, a late request)
    _bases: Any = None

    @property
    def index(self) -> dict[str, int]:
        return {c: k for k, c in enumerate(self.ids)}

    def nbytes(self) -> int:
        """Its memory, roughly: the arrays (the n×n table dominates a large campaign), the
        graph bases once computed, the scaled systems, and a per-controller allowance for
        the wire-form systems and ids."""
        arrays: list[Any] = [self.b_model, self.nugap.codes, self.band_edges, self.points]
        if self._bases is not None:
            arrays.extend(self._bases)
        realized = (
            self.controllers.realized()
            if isinstance(self.controllers, ScaledControllers)
            else self.controllers
        )
        for G in realized:
            arrays.extend((G.A, G.B, G.C, G.D))
        return sum(int(a.nbytes) for a in arrays) + 2048 * len(self.ids)

    def bases(self) -> list[Any]:
        from ccert.workers.nugap import graph_basis

        if self._bases is None:
            self._bases = [graph_basis(c, self.points) for c in self.controllers]
        return cast(list[Any], self._bases)


@dataclass
class Loaded:
    prepared: Prepared
    tests: list[TestFact]
    exact_gaps: dict[tuple[int, int], tuple[float, bool]]
    kappa_bands: dict[tuple[str, int], FloatArray]
    kappa_points: dict[str, FloatArray]
    frf: dict[str, np.ndarray]
    truths: dict[str, Any]

    def facts(self) -> Facts:
        from ..offline import _predict

        p = self.prepared
        predicted = _predict(p.controllers, p.points, self.frf, p.b_model) if self.frf else None
        return Facts(
            p.ids,
            p.b_model,
            p.nugap,
            self.tests,
            p.spec.certify_level,
            p.spec.reject_level,
            p.spec.strategy,
            p.spec.allow_statistical,
            self.exact_gaps,
            p.band_edges,
            self.kappa_bands,
            self.kappa_points,
            predicted,
            allow_asserted=p.spec.accept_asserted_bounds,
        )
