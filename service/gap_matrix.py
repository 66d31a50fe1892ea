"""The ν-gap table as the engine reads it: lower bounds of δν(C_i, C_j), by row.

The engine never decides on a table value (docs/design.md §3): a table entry only screens
which exact gaps δν⁺ to compute and ranks the next tests.  So the table may be stored in
any form whose entries are *lower bounds* of the computed values: a screen "entry < r"
then passes every pair that the float64 table passes (a superset, so no decision is lost;
at most a few more exact gaps are computed), and rankings move only where two values lie
within the rounding of each other.

Two forms, one interface:

* :class:`DenseGaps`: the n×n float64 table as computed (the offline path, small
  campaigns).  8 n² bytes: 3.2 GB for 20,000 controllers.
* :class:`QuantizedGaps`: 16-bit fixed point, q = ⌊δν·Q⌋ with Q = 65,534, so q/Q ≤ δν
  and δν − q/Q < 1/Q ≈ 1.5e-5.  2 n² bytes: 800 MB for 20,000 controllers, filled block by
  block so that no float64 copy of the whole table ever exists.  (float16 would keep only
  11 bits for the values near 1 that matter most; fixed point keeps 16 everywhere.)
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

#: rows per block of a within-radius count (bounds the temporaries to ~ROW_BLOCK·n bytes)
ROW_BLOCK = 256

#: the fixed-point scale: codes 0 … Q, and Q + 1 = 65,535 is still a uint16 threshold
Q = 65534


class GapMatrix(Protocol):
    """What the engine reads of a gap table (entries are lower bounds of δν)."""

    @property
    def n(self) -> int: ...

    def row(self, i: int) -> FloatArray:
        """Row i as float64 lower bounds of δν(C_i, C_j), j = 0 … n−1."""
        ...

    def value(self, i: int, j: int) -> float: ...

    def count_within(
        self, rows: IntArray, radius: FloatArray, inclusive: BoolArray, mask: BoolArray
    ) -> tuple[IntArray, FloatArray]:
        """For each k: how many j with ``mask[j]`` have entry (rows[k], j) < radius[k]
        (≤ where ``inclusive[k]``), and the largest such entry (0 where none)."""
        ...


class DenseGaps:
    """The n×n float64 table (entries as computed)."""

    def __init__(self, table: FloatArray) -> None:
        t = np.asarray(table, dtype=float)
        if t.ndim != 2 or t.shape[0] != t.shape[1]:
            raise ValueError(f"a gap table must be square, got shape {t.shape}")
        self.table = t

    @property
    def n(self) -> int:
        return int(self.table.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes)

    def row(self, i: int) -> FloatArray:
        out: FloatArray = self.table[i]
        return out

    def value(self, i: int, j: int) -> float:
        return float(self.table[i, j])

    def count_within(
        self, rows: IntArray, radius: FloatArray, inclusive: BoolArray, mask: BoolArray
    ) -> tuple[IntArray, FloatArray]:
        score = np.zeros(rows.size, dtype=np.intp)
        cover = np.zeros(rows.size)
        for a in range(0, rows.size, ROW_BLOCK):
            sl = slice(a, a + ROW_BLOCK)
            vals = self.table[rows[sl]]
            r = radius[sl, None]
            w = np.where(inclusive[sl, None], vals <= r, vals < r) & mask[None, :]
            score[sl] = np.count_nonzero(w, axis=1)
            cover[sl] = np.where(w, vals, 0.0).max(axis=1, initial=0.0)
        return score, cover


class QuantizedGaps:
    """Symmetric 16-bit fixed-point lower bounds q = ⌊δν·Q⌋ of a gap table.

    Filled with :meth:`put_block` (each block and its mirror); entries not yet filled hold
    ``MISSING`` and :meth:`check_complete` refuses them.
    """

    MISSING = Q + 1

    def __init__(self, n: int) -> None:
        self.codes = np.full((n, n), self.MISSING, dtype=np.uint16)
        np.fill_diagonal(self.codes, 0)

    @staticmethod
    def quantize(values: FloatArray) -> NDArray[np.uint16]:
        """⌊v·Q⌋ for v in [0, 1], so that q/Q ≤ v; NaN is refused."""
        v = np.asarray(values, dtype=float)
        if np.isnan(v).any():
            raise ValueError("a gap table block has missing (NaN) entries")
        # one ulp down first: the rounded product may exceed v·Q, the code must not
        q: NDArray[np.uint16] = (
            np.floor(np.nextafter(np.clip(v, 0.0, 1.0) * Q, -1.0)).clip(0).astype(np.uint16)
        )
        return q

    @classmethod
    def from_dense(cls, table: FloatArray) -> QuantizedGaps:
        t = np.asarray(table, dtype=float)
        out = cls(t.shape[0])
        for a in range(0, t.shape[0], ROW_BLOCK):
            out.codes[a : a + ROW_BLOCK] = cls.quantize(t[a : a + ROW_BLOCK])
        return out

    def put_block(self, row_start: int, col_start: int, values: FloatArray) -> None:
        """Store the block at (row_start, col_start) and its mirror (a stored table holds
        row blocks of its upper triangle), ``ROW_BLOCK`` rows at a time: the quantization's
        float64 temporaries of a 2,048² tile were ~100 MB of a coordinator's peak."""
        c1 = col_start + values.shape[1]
        for a in range(0, values.shape[0], ROW_BLOCK):
            q = self.quantize(values[a : a + ROW_BLOCK])
            r0 = row_start + a
            r1 = r0 + q.shape[0]
            self.codes[r0:r1, col_start:c1] = q
            self.codes[col_start:c1, r0:r1] = q.T

    def missing(self) -> int:
        """How many entries are not filled yet (counted by row blocks, no n² temporary)."""
        return sum(
            int(np.count_nonzero(self.codes[a : a + ROW_BLOCK] == self.MISSING))
            for a in range(0, self.n, ROW_BLOCK)
        )

    def dequantize(self, codes: NDArray[np.uint16]) -> FloatArray:
        """q/Q, rounded down so that it stays a lower bound of the value it came from."""
        return np.nextafter(codes.astype(float) / Q, -1.0).clip(0.0)

    @property
    def n(self) -> int:
        return int(self.codes.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.codes.nbytes)

    def row(self, i: int) -> FloatArray:
        return self.dequantize(self.codes[i])

    def value(self, i: int, j: int) -> float:
        return float(self.dequantize(self.codes[i, j : j + 1])[0])

    def count_within(
        self, rows: IntArray, radius: FloatArray, inclusive: BoolArray, mask: BoolArray
    ) -> tuple[IntArray, FloatArray]:
        # q ≤ vQ, so v < r ⇒ q < ⌈rQ⌉ and v ≤ r ⇒ q < ⌊rQ⌋ + 1 (rQ rounded up one ulp so
        # that no pair the float64 table passes is lost).  One integer comparison per
        # entry; the largest threshold, Q + 1, passes every code.
        rq = np.nextafter(np.clip(np.asarray(radius, dtype=float), 0.0, 1.0) * Q, np.inf)
        thr = np.where(inclusive, np.floor(rq) + 1, np.ceil(rq)).clip(0, Q + 1).astype(np.uint16)
        score = np.zeros(rows.size, dtype=np.intp)
        cover = np.zeros(rows.size)
        mask = np.asarray(mask, dtype=bool)
        # the columns that count: all of them (no mask pass), or, once few controllers are
        # undecided, only theirs (gathered: fewer comparisons than masking every entry)
        every = bool(mask.all())
        cols = np.flatnonzero(mask) if not every and mask.sum() * 4 < mask.size else None
        for a in range(0, rows.size, ROW_BLOCK):
            sl = slice(a, a + ROW_BLOCK)
            block = self.codes[rows[sl]]
            if cols is not None:
                block = block[:, cols]
            w = block < thr[sl, None]
            if not every and cols is None:
                w &= mask[None, :]
            # sum and product-max: one fast pass each (count_nonzero(axis) and np.where
            # are several times slower on 20,000-wide rows, measured)
            score[sl] = w.sum(axis=1)
            top = (block * w).max(axis=1, initial=0)
            cover[sl] = self.dequantize(top.astype(np.uint16))
        return score, cover


def as_gap_matrix(table: FloatArray | GapMatrix) -> GapMatrix:
    """A gap matrix as is; an array as :class:`DenseGaps`."""
    if isinstance(table, DenseGaps | QuantizedGaps):
        return table
    return DenseGaps(np.asarray(table, dtype=float))
