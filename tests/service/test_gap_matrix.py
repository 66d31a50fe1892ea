"""The compact gap table: 16-bit lower bounds that lose no screened pair and no decision."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ccert.schemas.documents import load_campaign, load_system
from ccert.service.gap_matrix import DenseGaps, Q, QuantizedGaps, as_gap_matrix
from ccert.service.offline import run_campaign

EX = Path(__file__).resolve().parents[2] / "examples"

unit = st.floats(0.0, 1.0, allow_nan=False)


def symmetric(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.0, 1.0, (n, n))
    t = np.triu(a, 1)
    return t + t.T


@settings(max_examples=300, deadline=None)
@given(st.lists(unit, min_size=1, max_size=64))
def test_codes_and_their_values_are_lower_bounds(vs: list[float]) -> None:
    v = np.array(vs)
    q = QuantizedGaps.quantize(v)
    assert np.all(q.astype(float) <= v * Q)  # q ≤ vQ exactly (both sides are exact here)
    back = QuantizedGaps(1).dequantize(q)
    assert np.all(back <= v)
    assert np.all(v - back < 2.0 / Q)


@settings(max_examples=200, deadline=None)
@given(st.lists(unit, min_size=4, max_size=4), unit, st.booleans())
def test_a_screen_passes_every_pair_the_float64_table_passes(
    vs: list[float], r: float, inclusive: bool
) -> None:
    t = np.zeros((5, 5))
    t[0, 1:] = t[1:, 0] = vs
    dense, comp = DenseGaps(t), QuantizedGaps.from_dense(t)
    rows, radius = np.array([0]), np.array([r])
    incl, mask = np.array([inclusive]), np.ones(5, dtype=bool)
    sd, _ = dense.count_within(rows, radius, incl, mask)
    sq, _ = comp.count_within(rows, radius, incl, mask)
    passed = (t[0] <= r) if inclusive else (t[0] < r)
    assert sd[0] == np.count_nonzero(passed)
    assert sq[0] >= sd[0]  # a superset ...
    near = np.count_nonzero(np.abs(t[0] - r) < 2.0 / Q)
    assert sq[0] <= sd[0] + near  # ... larger only by entries within the rounding of r
    assert np.all(comp.row(0)[passed] <= r)  # the row screen of the engine, too


@pytest.mark.parametrize("undecided", [1.0, 0.7, 0.1])  # all, masked, gathered columns
def test_counts_and_cover_follow_the_dense_table_on_a_random_table(undecided: float) -> None:
    t = symmetric(700, 1)  # more rows than one block
    dense, comp = DenseGaps(t), QuantizedGaps.from_dense(t)
    rng = np.random.default_rng(2)
    rows = rng.permutation(700)[:600]
    radius = rng.uniform(0.0, 1.0, rows.size)
    incl = rng.uniform(size=rows.size) < 0.5
    mask = rng.uniform(size=700) < undecided
    sd, cd = dense.count_within(rows, radius, incl, mask)
    sq, cq = comp.count_within(rows, radius, incl, mask)
    close = np.count_nonzero((np.abs(t[rows] - radius[:, None]) < 2.0 / Q) & mask, axis=1)
    assert np.all(sq >= sd) and np.all(sq <= sd + close)
    assert np.array_equal(sd[close == 0], sq[close == 0]) and (close == 0).mean() > 0.9
    assert sd.max() > 0
    same = sd == sq
    assert np.all(cq[same] <= cd[same]) and np.all(cd[same] - cq[same] < 2.0 / Q)


def test_blocks_and_their_mirrors_fill_the_table_and_gaps_are_refused() -> None:
    t = symmetric(9, 3)
    comp = QuantizedGaps(9)
    assert comp.missing() == 72
    comp.put_block(0, 0, t[0:4, 0:])  # row blocks of the upper triangle, as stored
    assert comp.missing() == 72 - (4 * 9 - 4) - (4 * 5)
    comp.put_block(4, 4, t[4:9, 4:])
    assert comp.missing() == 0
    assert np.array_equal(comp.codes, QuantizedGaps.from_dense(t).codes)
    assert np.array_equal(comp.codes, comp.codes.T)
    bad = t[0:2].copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="missing"):
        comp.put_block(0, 0, bad)


def test_an_array_is_planned_as_the_dense_table() -> None:
    t = symmetric(4, 4)
    m = as_gap_matrix(t)
    assert isinstance(m, DenseGaps) and m.value(1, 2) == t[1, 2]
    comp = QuantizedGaps.from_dense(t)
    assert as_gap_matrix(comp) is comp
    assert comp.nbytes == 4 * 4 * 2


slow = pytest.mark.slow
CAMPAIGNS = [
    ("park_siso_campaign.json", "park_siso_plant_true.json", 0.3, "park"),
    pytest.param("park_siso_campaign.json", "park_siso_plant_true.json", 0.3, "ccert", marks=slow),
    pytest.param("park_siso_campaign.json", "park_siso_plant_true.json", 0.0, "ccert", marks=slow),
    pytest.param("regan_2x2.yaml", "regan_2x2.truth.yaml", None, "ccert", marks=slow),
    pytest.param("f100_campaign.json", "f100_plant.json", 0.02, "ccert", marks=slow),
]


@pytest.mark.parametrize(("campaign", "truth", "alpha", "strategy"), CAMPAIGNS)
def test_the_compact_table_loses_no_decision_on_the_bundled_campaigns(
    campaign: str, truth: str, alpha: float | None, strategy: str
) -> None:
    c = load_campaign(EX / campaign)
    if alpha is not None:
        c = c.model_copy(update={"alpha": alpha})
    P = load_system(EX / truth)
    dense = run_campaign(c, P, strategy=strategy)  # type: ignore[arg-type]
    comp = run_campaign(c, P, strategy=strategy, compact_table=True)  # type: ignore[arg-type]
    assert comp.tested == dense.tested
    assert {j: d.status for j, d in comp.final.decisions.items()} == {
        j: d.status for j, d in dense.final.decisions.items()
    }
    assert dense.final.decisions  # the campaign decides something


def test_a_table_assembled_tile_by_tile_equals_the_one_loaded_from_the_stored_chunks() -> None:
    from ccert.service.campaigns.prepared import TableAssemblies, compact_table
    from ccert.service.db.models import GapTableChunk

    n, edges = 23, [(0, 8), (8, 16), (16, 23)]
    t = symmetric(n, 5)
    tiles = [(r, c) for k, r in enumerate(edges) for c in edges[k:]]
    chunks = [
        GapTableChunk.pack(
            campaign_id=1,
            row_start=r0,
            col_start=c0,
            values=t[r0:r1, c0:c1],
            exact=np.zeros((r1 - r0, c1 - c0), dtype=bool),
        )
        for (r0, r1), (c0, c1) in tiles
    ]
    loaded = compact_table(n, chunks)
    asm = TableAssemblies(budget_bytes=2 * n * n)
    for (r0, r1), (c0, c1) in reversed(tiles):  # in any order
        asm.put(7, n, r0, c0, t[r0:r1, c0:c1])
    assert asm.nbytes == 2 * n * n
    got = asm.take(7, n)
    assert got is not None and asm.hits == 1 and asm.nbytes == 0
    np.testing.assert_array_equal(got.codes, loaded.codes)  # code for code
    asm.put(7, n, 0, 0, t[:8, :8])  # a late tile after the take is ignored
    assert asm.nbytes == 0 and asm.take(7, n) is None


def test_an_incomplete_or_over_budget_assembly_is_not_used() -> None:
    from ccert.service.campaigns.prepared import TableAssemblies

    t = symmetric(10, 6)
    asm = TableAssemblies(budget_bytes=2 * 10 * 10)
    asm.put(1, 10, 0, 0, t[:5, :5])
    assert asm.take(1, 10) is None  # missing entries: loaded from the database instead
    asm.put(2, 10, 0, 0, t)
    asm.put(3, 10, 0, 0, t)  # a second table would exceed the budget
    assert asm.nbytes == 200 and asm.take(3, 10) is None
    got = asm.take(2, 10)
    assert got is not None and got.missing() == 0 and asm.hits == 1


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=1, max_value=23), st.integers(min_value=1, max_value=7), st.data())
def test_a_report_s_sub_table_read_from_chunks_is_the_stored_table_s(
    n: int, tile: int, data: st.DataObject
) -> None:
    """stored_block (a report's decimated sub-table, read chunk by chunk) equals the same
    entries of the whole stored table with its transposes filled in, and exact_offdiagonal
    counts the exact off-diagonal entries of that whole table: chunks are the upper
    triangle's tiles, diagonal tiles whole (as a tiled precompute stores them)."""
    from ccert.service.campaigns.prepared import exact_offdiagonal, stored_block, stored_table
    from ccert.service.db import GapTableChunk

    rng = np.random.default_rng(n * 31 + tile)
    full = rng.random((n, n))
    full = (full + full.T) / 2
    flags = rng.random((n, n)) < 0.5
    flags = flags | flags.T
    chunks = []
    for r in range(0, n, tile):
        for c in range(r, n, tile):
            rs, cs = slice(r, min(n, r + tile)), slice(c, min(n, c + tile))
            chunks.append(
                GapTableChunk.pack(
                    campaign_id=1,
                    row_start=r,
                    col_start=c,
                    values=full[rs, cs],
                    exact=flags[rs, cs],
                )
            )
    table = stored_table(n, chunks)
    # the reference: every stored flag, the rest from the transpose
    exact = np.zeros((n, n), dtype=bool)
    covered = np.zeros((n, n), dtype=bool)
    for ch in chunks:
        _v, e = ch.unpack()
        exact[ch.row_start : ch.row_stop, ch.col_start : ch.col_stop] = e
        covered[ch.row_start : ch.row_stop, ch.col_start : ch.col_stop] = True
    exact[~covered] = exact.T[~covered]
    assert exact_offdiagonal(chunks) == int(np.count_nonzero(exact & ~np.eye(n, dtype=bool)))
    idx = np.array(
        sorted(data.draw(st.sets(st.integers(0, n - 1), min_size=1, max_size=n))), dtype=np.int64
    )
    v, e = stored_block(n, chunks, idx)
    np.testing.assert_array_equal(v, table[np.ix_(idx, idx)])
    np.testing.assert_array_equal(e, exact[np.ix_(idx, idx)])


def test_tiles_taller_than_a_row_block_are_stored_row_block_by_row_block() -> None:
    """A tile of more than ``ROW_BLOCK`` rows (a worker's 2,048² tile) is quantized in row
    blocks: the same codes as the whole table's, mirror included, assembled or put."""
    from ccert.service.campaigns.prepared import TableAssemblies
    from ccert.service.db.models import floor_float32
    from ccert.service.gap_matrix import ROW_BLOCK

    n = 2 * ROW_BLOCK + 90
    edges = [(0, ROW_BLOCK + 45), (ROW_BLOCK + 45, n)]
    t = symmetric(n, 11)
    tiles = [(r, c) for k, r in enumerate(edges) for c in edges[k:]]
    comp = QuantizedGaps(n)
    asm = TableAssemblies(budget_bytes=2 * n * n)
    for (r0, r1), (c0, c1) in tiles:
        comp.put_block(r0, c0, t[r0:r1, c0:c1])
        asm.put(3, n, r0, c0, t[r0:r1, c0:c1])
    assert comp.missing() == 0
    np.testing.assert_array_equal(comp.codes, QuantizedGaps.from_dense(t).codes)
    got = asm.take(3, n)
    assert got is not None
    stored = floor_float32(t).astype(np.float64)  # what the database keeps
    np.testing.assert_array_equal(got.codes, QuantizedGaps.from_dense(stored).codes)
