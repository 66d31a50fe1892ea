"""ν-gap tables for whole controller sets, docs/design.md §2.3 (Park §2.5.1 precomputation).

The table engine never loops over pairs in Python:

1. each controller's orthonormal graph basis Q_i(ω) and its orthogonal
   complement Q̃_i(ω) are computed once on a frequency grid, one block of
   frequencies at a time;
2. κ_ij(ω) = σ̄(Q̃_jᴴ Q_i) for a block of rows of the upper triangle at a
   frequency comes from one matrix product (a closed form for SISO, with
   the loop over ω inside each row block), with a running max over ω; for
   MIMO bases with min(r, c) ≥ 2, ``kappa_gram`` bounds every pair by one
   real GEMM of projector vectors and forms σ̄ only where the bound could
   matter (the same max; ``kernel="dense"`` keeps the reference kernel);
3. the WNC is settled (``table_wnc``) by Park Lemma 3.3.1 on the grid where a
   plant model is given (both loops stable and κ_ij(ω) < b(P̂,C_i)(ω) at every
   grid point), through one pivot by the triangle inequality for large MIMO
   sets, and by batched zero counting (``nugap.wnc_batch``) for the rest.

A grid maximum is only a LOWER bound on δν.  Entries are flagged: ``exact``
is True only where the value is an exact δν (or 1 from a counted WNC
failure), i.e. usable as an upper bound.  ``exact_gap(i, j)`` turns any
entry into an exact value on demand; the scheduler uses it for every
decision.  The Lemma 3.3.1 shortcut is itself grid-based, so it only ever
labels entries that stay flagged as grid lower bounds.

Memory: besides the n×n result arrays and O(n·F) per-controller data, every
block of the computation (bases, κ kernel, WNC batches) is sized to stay
within ``max_block_bytes`` (256 MiB by default); the block sizes change no
result beyond rounding.

Chunks: ``gap_block`` computes rows [r0, r1) of the table against its columns
[r0, n) with the same kernels and row blocks, so that a table assembled from chunks
(``table_chunks`` lays them out; the coordinator's ``campaign.gap_chunk`` jobs) is the
one ``gap_table`` gives, value for value and flag for flag.

One concept, one module (about 1250 lines with its numpydoc): the table kernel's
per-controller data, its frequency blocks and its chunk and tile layout must stay
value-for-value identical between ``gap_table`` and the chunk jobs, so they are kept
together; the MIMO Gram kernel (``kappa_gram``) and the WNC pass (``table_wnc``) have
their own modules.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .coprime import right_graph_symbol
from .hinf import stability
from .kappa_gram import BasesBlocks, gram_applies, kappa_sup_gram
from .kappa_siso import SisoRatios
from .lti import (
    ComplexArray,
    FloatArray,
    StateSpace,
    boundary_points,
    common_dt,
    default_grid,
)
from .margin import (
    MarginResult,
    b_margin,
    closed_loop,
    scale_controller,
    scale_plant,
)
from .nugap import (
    WNC_FAILS,
    WNC_HOLDS,
    WNC_INDETERMINATE,
    NugapResult,
    as_continuous_symbol,
    nugap,
)
from .table_wnc import (
    WNC_SRC_COUNTED,
    WNC_SRC_LEMMA,
    WNC_SRC_TRIANGLE,
    count_wnc,
    pivot_uppers,
    settle_wnc,
    stack_by_order,
    triangle_applies,
    triangle_mask,
    triangle_pivot,
)

ProgressFn = Callable[[int, int], None]

# Default bound on the working memory of one block of the table computation.
DEFAULT_MAX_BLOCK_BYTES = 256 * 2**20
# Default grid size and WNC batch of ``gap_table``.
DEFAULT_N_OMEGA = 256
DEFAULT_WNC_CHUNK = 50_000
# SISO kernel: rows per block (at most) and working bytes per entry of a block
# (a complex temporary, κ, its running max, two Lemma masks and a scratch mask).
SISO_BLOCK_ROWS = 64
SISO_BYTES_PER_ENTRY = 16 + 2 * 8 + 3
# MIMO kernel: rows per block (at most).  Blocks of the upper triangle halve the
# GEMM work; about 32 rows measured fastest for the F100 set (81 controllers).
MIMO_BLOCK_ROWS = 32
# Frequencies per block of graph bases (at most): larger blocks only cost memory.
BASIS_BLOCK_FREQS = 32
# Controllers per block of graph bases when b(P̂, C)(ω) is computed without them.
B_FREQ_BLOCK = 256
# How often (in frequencies) a kernel checks whether any Lemma 3.3.1 candidate is left.
LEMMA_CHECK_EVERY = 16


@dataclass
class GapTable:
    """Symmetric n×n table of ν-gaps for a controller set.

    nugap[i, j]   δν value: exact where ``exact`` is True, otherwise a grid
                  lower bound (κ-sup over ``omega``, or 1 when the WNC is
                  unresolved/indeterminate).
    exact[i, j]   entry is an exact δν (up to the H∞ tolerance, upper bound used).
    kappa_grid    max over the grid of κ_ij(ω) (always a lower bound on sup κ).
    wnc[i, j]     1 holds, 0 fails, -1 indeterminate.
    wnc_source    0 none, 1 counted in state space, 2 Park Lemma 3.3.1 on the grid,
                  3 the triangle inequality through a pivot (``pivot_uppers``).
    b_model       exact b(P̂, C_i) when a plant was given, else None.
    """

    ids: list[str]
    controllers: list[StateSpace]
    omega: FloatArray
    nugap: FloatArray
    exact: NDArray[np.bool_]
    kappa_grid: FloatArray
    wnc: NDArray[np.int8]
    wnc_source: NDArray[np.int8]
    b_model: FloatArray | None
    margins: list[MarginResult] | None
    W_i: FloatArray | None = None
    W_o: FloatArray | None = None
    exact_results: dict[tuple[int, int], NugapResult] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.controllers)

    def exact_gap(self, i: int, j: int) -> NugapResult:
        """Exact δν(C_i, C_j) in state space; the entry becomes exact (upper bound).

        The result is cached; the table entry (both halves) is set to its certified upper bound
        (0 on the diagonal), flagged exact, and its WNC marked as counted.

        Parameters
        ----------
        i, j : int
            Indices of the two controllers in the table.

        Returns
        -------
        NugapResult
            δν(C_i, C_j) of the scaled controllers (:func:`~ccert.workers.nugap.nugap`).

        Raises
        ------
        NumericalError
            If a graph symbol or the H∞ norm cannot be computed.
        """
        key = (min(i, j), max(i, j))
        if key in self.exact_results:
            return self.exact_results[key]
        if i == j:
            r = nugap(self.controllers[i], self.controllers[i], W_i=self.W_i, W_o=self.W_o)
        else:
            r = nugap(
                self.controllers[key[0]], self.controllers[key[1]], W_i=self.W_i, W_o=self.W_o
            )
        self.exact_results[key] = r
        value = 0.0 if i == j else r.nugap_upper
        self.nugap[i, j] = self.nugap[j, i] = value
        self.exact[i, j] = self.exact[j, i] = True
        code = {"holds": WNC_HOLDS, "fails": WNC_FAILS}.get(r.wnc.status, WNC_INDETERMINATE)
        self.wnc[i, j] = self.wnc[j, i] = code
        self.wnc_source[i, j] = self.wnc_source[j, i] = WNC_SRC_COUNTED
        return r


def _complete_bases(
    order: NDArray[np.intp], stacks: dict[int, list[FloatArray]], pts: ComplexArray, q: int, c: int
) -> ComplexArray:
    """Complete unitary factors (n, len(pts), q, q) of the graph symbols at the points ``pts``.

    The first c columns span the graph, the remaining q − c its orthogonal complement.
    """
    n = order.size
    H = np.empty((n, pts.size, q, c), dtype=complex)
    for k, (A, B, C, D) in stacks.items():
        members = np.flatnonzero(order == k)
        Hk = np.broadcast_to(D[:, None].astype(complex), (members.size, pts.size, q, c)).copy()
        if k:
            # one batched solve per order group: (zI − A)⁻¹B for all members and points
            M = pts[None, :, None, None] * np.eye(k) - A[:, None]
            X = np.linalg.solve(
                M, np.broadcast_to(B[:, None].astype(complex), (members.size, pts.size, k, c))
            )
            Hk += C[:, None] @ X
        H[members] = Hk
    full, _ = np.linalg.qr(H, mode="complete")
    return np.asarray(full, dtype=complex)


def _bases_blocks(
    symbols: Sequence[StateSpace], omega: FloatArray, max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES
) -> Iterator[tuple[int, int, ComplexArray, ComplexArray]]:
    """(f0, f1, Q, Q̃) for consecutive blocks of frequencies omega[f0:f1].

    Q is (n, f1 − f0, q, c), Q̃ (n, f1 − f0, q, q − c); a block's working set
    (responses, solves, complete QR) stays within about ``max_block_bytes``.
    """
    n = len(symbols)
    q, c = symbols[0].D.shape
    pts = boundary_points(omega, symbols[0].dt)
    order, _, stacks = stack_by_order(symbols)
    k = int(order.max()) if n else 0
    per_freq = 16 * n * (3 * q * q + 2 * q * c + k * k + 2 * k * c + 8)
    fb = max(1, min(omega.size, BASIS_BLOCK_FREQS, max_block_bytes // max(per_freq, 1)))
    for f0 in range(0, omega.size, fb):
        f1 = min(omega.size, f0 + fb)
        full = _complete_bases(order, stacks, pts[f0:f1], q, c)
        yield f0, f1, full[..., :c], full[..., c:]


def _graph_bases(
    symbols: Sequence[StateSpace], omega: FloatArray, max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES
) -> tuple[ComplexArray, ComplexArray]:
    """Q (n, F, q, c) orthonormal graph bases and Q̃ (n, F, q, q−c) complements, whole grid.

    Holds everything at once; the table engine itself streams ``_bases_blocks``.
    """
    n = len(symbols)
    q, c = symbols[0].D.shape
    Q = np.empty((n, omega.size, q, c), dtype=complex)
    Qc = np.empty((n, omega.size, q, q - c), dtype=complex)
    for f0, f1, Qb, Qcb in _bases_blocks(symbols, omega, max_block_bytes):
        Q[:, f0:f1] = Qb
        Qc[:, f0:f1] = Qcb
    return Q, Qc


def _stacked_adjoints(Qcf: ComplexArray) -> ComplexArray:
    """(n·r, q): the rows of Q̃_jᴴ for every j at one frequency, stacked (``_mimo_kappa``)."""
    n, q, r = Qcf.shape
    return np.ascontiguousarray(np.conj(Qcf).transpose(0, 2, 1).reshape(n * r, q))


def _mimo_kappa(
    Qf: ComplexArray,
    Qcf: ComplexArray,
    rows: slice,
    cols: slice,
    skip_below: FloatArray | None = None,
    adjoints: ComplexArray | None = None,
) -> FloatArray:
    """κ_ij = σ̄(Q̃_jᴴ Q_i) at one frequency for i in ``rows``, j in ``cols`` → array [i, j].

    Where the Frobenius norm (an upper bound on σ̄) is ≤ skip_below[i, j],
    that bound is returned instead of σ̄; the caller only uses such entries
    where an upper bound suffices (the running max is already above them).
    ``adjoints``: ``_stacked_adjoints(Qcf)``, when the caller made it once for the
    frequency (the row blocks of a table share it).
    """
    q, c = Qf.shape[1], Qf.shape[2]
    r = Qcf.shape[2]
    Qi = Qf[rows]
    ni = Qi.shape[0]
    j0, j1, _ = cols.indices(Qcf.shape[0])
    nj = j1 - j0
    QjH = adjoints[j0 * r : j1 * r] if adjoints is not None else _stacked_adjoints(Qcf[cols])
    # M[j, :, i, :] = Q̃_jᴴ Q_i, one GEMM for the whole block of pairs
    M = (QjH @ Qi.transpose(1, 0, 2).reshape(q, ni * c)).reshape(nj, r, ni, c)
    # ‖M_ij‖_F² summed in one pass over the float view (no |M|² temporaries)
    Mf = M.view(np.float64).reshape(nj, r, ni, 2 * c)
    frob = np.sqrt(np.einsum("jrik,jrik->ij", Mf, Mf))  # [i, j]
    if min(r, c) == 1:
        return np.ascontiguousarray(frob, dtype=float)
    out = np.array(frob, dtype=float)
    need = np.ones_like(out, dtype=bool) if skip_below is None else out > skip_below
    ii, jj = np.nonzero(need)
    if ii.size:
        Mn = M[jj, :, ii, :]  # (pairs, r, c)
        G = (
            np.conj(np.swapaxes(Mn, -1, -2)) @ Mn
            if c <= r
            else Mn @ np.conj(np.swapaxes(Mn, -1, -2))
        )
        lam = np.linalg.eigvalsh(G)[..., -1]
        out[ii, jj] = np.sqrt(np.maximum(lam, 0.0))
    return out


def _kappa_block(
    Qf: ComplexArray, Qcf: ComplexArray, skip_below: FloatArray | None = None
) -> FloatArray:
    """κ_ij at one frequency for all ordered pairs: σ̄(Q̃_jᴴ Q_i) → array [i, j].

    A whole-set reference kernel (benchmarks, tests); the table engine works
    on row blocks of the upper triangle instead (``_kappa_sup``).
    """
    n, _, c = Qf.shape
    r = Qcf.shape[2]
    if c == 1 and r == 1:
        # SISO closed form: |det [Q_i Q_j]| = sine of the angle between the lines
        a, b = Qf[:, 0, 0], Qf[:, 1, 0]
        return np.asarray(np.abs(a[:, None] * b[None, :] - b[:, None] * a[None, :]), dtype=float)
    return _mimo_kappa(Qf, Qcf, slice(0, n), slice(0, n), skip_below)


def _block_rows(n: int, bytes_per_entry: int, max_block_bytes: int, cap: int) -> int:
    """Rows per block so that a (rows × n) block of entries fits in max_block_bytes."""
    return int(max(1, min(cap, n, max_block_bytes // max(1, bytes_per_entry * n))))


def kernel_rows(n: int, q: int, c: int, max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES) -> int:
    """Rows per block of the κ kernel of an n-controller table of q×c graph bases.

    ``gap_table`` runs its kernel on row blocks of this size; a chunk of the table
    (``gap_block``) uses the same size so that its blocks are the same computations.

    Parameters
    ----------
    n : int
        The number of controllers in the whole table.
    q, c : int
        The graph bases are q×c (q = p + m, c = the controllers' inputs).
    max_block_bytes : int, optional
        Bound on the working memory of one block (default 256 MiB).

    Returns
    -------
    int
        The number of rows per block, at least 1.
    """
    if c == 1 and q == 2:
        return _block_rows(n, SISO_BYTES_PER_ENTRY, max_block_bytes, SISO_BLOCK_ROWS)
    r = q - c
    return _block_rows(n, 16 * (4 * r * c + 2 * c * c) + 64, max_block_bytes, MIMO_BLOCK_ROWS)


def _siso_sup(
    a: ComplexArray,
    b: ComplexArray,
    bT: FloatArray | None,
    kup: FloatArray,
    lemma: NDArray[np.bool_] | None,
    max_block_bytes: int,
    tick: Callable[[int, int], None],
    row_stop: int | None = None,
    rows: int | None = None,
) -> None:
    """SISO κ-sup (and Lemma 3.3.1 masks) over the upper triangle, row block by row block.

    a, b: (F, n) entries of the graph bases, frequency-major.  For each row
    block i ∈ [i0, i1) and columns j ≥ i0 the loop over frequencies runs
    inside the block, so every temporary is a small (rows × n) array reused
    in place.  ``lemma[i, j]`` (i < j) becomes
    [∀ω κ_ij < b_i(ω)] or [∀ω κ_ij < b_j(ω)], with bT (F, n) = b(P̂, C_i)(ω).

    κ_ij = |a_i b_j − b_i a_j| (the sine of the angle between the graphs' lines) is
    evaluated by ``SisoRatios.kappa``.

    ``row_stop``: only the rows i < row_stop (kup, lemma are then (row_stop, n));
    ``rows``: the row-block size (default: ``kernel_rows`` of n).
    """
    F, n = a.shape
    stop = n if row_stop is None else row_stop
    if rows is None:
        rows = kernel_rows(n, 2, 1, max_block_bytes)
    ratios = SisoRatios.of(a, b)
    for i0 in range(0, stop, rows):
        i1 = min(stop, i0 + rows)
        h, m = i1 - i0, n - i0
        det = np.empty((h, m), dtype=complex)
        kf = np.empty((h, m))
        km = np.zeros((h, m))
        alive = bT is not None and lemma is not None
        shape = (h, m) if alive else (0, 0)
        # candidates: the pairs j > i of the block (so that dead blocks are seen as dead)
        Li = (
            (np.arange(i0, n)[None, :] > np.arange(i0, i1)[:, None])
            if alive
            else np.zeros(shape, dtype=bool)
        )
        Lj = Li.copy()
        tb = np.empty(shape, dtype=bool)
        for f in range(F):
            ratios.kappa(f, slice(i0, i1), slice(i0, n), det, kf)
            np.maximum(km, kf, out=km)
            if alive and bT is not None:
                np.less(kf, bT[f, i0:i1, None], out=tb)
                np.logical_and(Li, tb, out=Li)
                np.less(kf, bT[f, None, i0:], out=tb)
                np.logical_and(Lj, tb, out=Lj)
                if f % LEMMA_CHECK_EVERY == LEMMA_CHECK_EVERY - 1:
                    alive = bool(Li.any() or Lj.any())
        kup[i0:i1, i0:] = km
        if lemma is not None:
            lemma[i0:i1, i0:] = (Li | Lj) if alive else False
        tick(i1 * n - (i1 * (i1 - 1)) // 2, n * (n + 1) // 2)  # pairs done, upper triangle


def _mimo_sup(
    symbols: Sequence[StateSpace],
    omega: FloatArray,
    b_freq: FloatArray | None,
    kup: FloatArray,
    lemma: NDArray[np.bool_] | None,
    max_block_bytes: int,
    tick: Callable[[int, int], None],
    row_stop: int | None = None,
    rows: int | None = None,
    bases: BasesBlocks | None = None,
) -> None:
    """MIMO κ-sup (and Lemma 3.3.1 masks) over the upper triangle, the dense kernel.

    Frequencies in natural order, bases computed per frequency block, pairs
    in row blocks of the upper triangle so that the GEMM block and its
    temporaries stay within ``max_block_bytes``.  The running max decides
    the Frobenius skip exactly as the whole-set kernel does.

    ``row_stop``, ``rows``: as for ``_siso_sup``; ``bases``: the (f0, f1, Q, Q̃)
    frequency blocks when they are computed already (default ``_bases_blocks``).
    """
    n = len(symbols)
    q, c = symbols[0].D.shape
    stop = n if row_stop is None else row_stop
    if rows is None:
        rows = kernel_rows(n, q, c, max_block_bytes)
    Li = Lj = None
    if lemma is not None and b_freq is not None:
        Li = np.triu(np.ones((stop, n), dtype=bool), 1)  # candidates: the pairs i < j
        Lj = Li.copy()
    alive = Li is not None
    blocks = bases if bases is not None else _bases_blocks(symbols, omega, max_block_bytes)
    for f0, f1, Qb, Qcb in blocks:
        for f in range(f0, f1):
            Qf, Qcf = Qb[:, f - f0], Qcb[:, f - f0]
            adjoints = _stacked_adjoints(Qcf)
            for i0 in range(0, stop, rows):
                i1 = min(stop, i0 + rows)
                km = kup[i0:i1, i0:]
                kf = _mimo_kappa(Qf, Qcf, slice(i0, i1), slice(i0, n), km, adjoints)
                np.maximum(km, kf, out=km)
                if alive and Li is not None and Lj is not None and b_freq is not None:
                    Li[i0:i1, i0:] &= kf < b_freq[i0:i1, f, None]
                    Lj[i0:i1, i0:] &= kf < b_freq[None, i0:, f]
            if alive and Li is not None and Lj is not None and f % LEMMA_CHECK_EVERY == 0:
                alive = bool(Li.any() or Lj.any())
            tick(f + 1, omega.size)
    if lemma is not None:
        if alive and Li is not None and Lj is not None:
            np.logical_or(Li, Lj, out=lemma)
        else:
            lemma[...] = False


def _kappa_sup(
    symbols: Sequence[StateSpace],
    omega: FloatArray,
    b_freq: FloatArray | None = None,
    *,
    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
    tick: Callable[[int, int], None] | None = None,
    row_stop: int | None = None,
    rows: int | None = None,
    bases: Callable[[], BasesBlocks] | None = None,
    kernel: str = "auto",
) -> tuple[FloatArray, NDArray[np.bool_] | None]:
    """Grid max of κ_ij over ω for all pairs, and the Park Lemma 3.3.1 mask.

    Returns (kmax, lemma): kmax symmetric, clipped to [0, 1], zero diagonal;
    lemma[i, j] for i < j (None without b_freq) is True where κ_ij(ω) <
    b_i(ω) at every grid point or κ_ij(ω) < b_j(ω) at every grid point.
    ``tick(done, total)`` reports progress.

    ``row_stop``: only rows i < row_stop, (row_stop, n) arrays whose left square
    is mirrored; ``rows``: see ``_mimo_sup``; ``bases``: returns a fresh iterator of
    the (f0, f1, Q, Q̃) frequency blocks when they are computed already (default
    ``_bases_blocks``).  ``kernel``: "auto" (the Gram kernel of ``kappa_gram`` for
    MIMO bases with min(r, c) ≥ 2) or "dense" (``_mimo_sup``, the reference).
    """
    n = len(symbols)
    q, c = symbols[0].D.shape
    stop = n if row_stop is None else row_stop
    step: Callable[[int, int], None] = tick if tick is not None else (lambda d, t: None)
    if kernel not in ("auto", "dense"):
        raise ValueError(f"kernel must be 'auto' or 'dense', got {kernel!r}")

    def blocks() -> BasesBlocks:
        return bases() if bases is not None else _bases_blocks(symbols, omega, max_block_bytes)

    kup = np.zeros((stop, n))
    lemma = np.zeros((stop, n), dtype=bool) if b_freq is not None else None
    if c == 1 and q == 2:
        a = np.empty((omega.size, n), dtype=complex)
        b = np.empty((omega.size, n), dtype=complex)
        for f0, f1, Qb, _ in blocks():
            a[f0:f1] = Qb[:, :, 0, 0].T
            b[f0:f1] = Qb[:, :, 1, 0].T
        bT = None if b_freq is None else np.ascontiguousarray(b_freq.T)
        _siso_sup(a, b, bT, kup, lemma, max_block_bytes, step, stop, rows)
    elif kernel == "auto" and gram_applies(q, c):
        Li = Lj = None
        if lemma is not None:
            Li = np.triu(np.ones((stop, n), dtype=bool), 1)  # candidates: the pairs i < j
            Lj = Li.copy()
        alive = kappa_sup_gram(
            blocks,
            omega.size,
            row_stop=stop,
            triangle=True,
            b_freq_T=None if b_freq is None else np.ascontiguousarray(b_freq.T),
            kup=kup,
            Li=Li,
            Lj=Lj,
            max_block_bytes=max_block_bytes,
            tick=step,
        )
        if lemma is not None and alive and Li is not None and Lj is not None:
            np.logical_or(Li, Lj, out=lemma)
    else:
        _mimo_sup(symbols, omega, b_freq, kup, lemma, max_block_bytes, step, stop, rows, blocks())
    _mirror_upper(kup if stop == n else kup[:, :stop], max_block_bytes)
    np.minimum(kup, 1.0, out=kup)
    np.fill_diagonal(kup, 0.0)
    return kup, lemma


def _mirror_upper(X: NDArray[Any], max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES) -> None:
    """X[j, i] = X[i, j] for i < j, in place, one block of rows at a time."""
    n = X.shape[0]
    rows = _block_rows(n, 2 * X.itemsize + 2, max_block_bytes, n)
    for i0 in range(0, n, rows):
        i1 = min(n, i0 + rows)
        lower = np.arange(n)[None, :] < np.arange(i0, i1)[:, None]
        np.copyto(X[i0:i1], X[:, i0:i1].T, where=lower)


def _b_freq(
    Ps: StateSpace,
    scaled: Sequence[StateSpace],
    omega: FloatArray,
    stable: NDArray[np.bool_],
    bases: tuple[ComplexArray, ComplexArray] | None = None,
) -> FloatArray:
    """b(P̂, C_i)(ω) for all controllers, (n, F); −inf where (P̂, C_i) is unstable.

    An unstable loop never satisfies Lemma 3.3.1, so its row is −inf, which
    no κ is below.  From the normalized graph bases (``bases``: the controllers'
    (Q, Q̃) on the grid when they are computed already): ``_b_freq_siso``, and
    ``_b_freq_mimo`` (was ``b_margin_freq`` per loop, a closed-loop response and an SVD
    per frequency, about 6 ms per 5×5 controller on 256 points).
    """
    if bases is None:
        # by blocks of controllers, so that no whole-set bases are held (gap_table streams them)
        out = np.empty((len(scaled), omega.size))
        for k0 in range(0, len(scaled), B_FREQ_BLOCK):
            k1 = min(len(scaled), k0 + B_FREQ_BLOCK)
            part = _graph_bases([right_graph_symbol(c) for c in scaled[k0:k1]], omega)
            out[k0:k1] = _b_freq(Ps, scaled[k0:k1], omega, stable[k0:k1], part)
        return out
    if Ps.n_inputs == 1 and Ps.n_outputs == 1:
        return _b_freq_siso(Ps, bases[0], omega, stable)
    return _b_freq_mimo(Ps, bases[1], omega, stable)


def _b_freq_mimo(
    Ps: StateSpace, complements: ComplexArray, omega: FloatArray, stable: NDArray[np.bool_]
) -> FloatArray:
    """MIMO b(P̂, C_i)(ω) from normalized graph bases, all controllers at once.

    P̂ = N_P D_P⁻¹ with graph basis Q_P spanning [N_P; D_P] (y above u); C_i's symbol
    [N_i; M_i] has u above y, and its complement Q̃_i spans the kernel of its normalized
    left factorization [M̃_i, −Ñ_i] up to a unitary factor.  For u = −C y,
    1/σ̄(T(P̂, C_i)) = σ_min(M̃_i D_P + Ñ_i N_P) (Park (2.4), normalized factors), that is
    σ_min(Q̃_iᴴ J Q_P) with J [y; u] = [u; −y].  Equal to ``b_margin_freq`` to rounding
    (tests/workers/test_gaptable.py).
    """
    p = Ps.n_outputs
    Qp, _ = _graph_bases([right_graph_symbol(Ps)], omega)  # (1, F, p + m, m)
    JQp = np.concatenate([Qp[0, :, p:, :], -Qp[0, :, :p, :]], axis=1)  # (F, m + p, m)
    out = np.full((complements.shape[0], omega.size), -np.inf)
    for k in np.flatnonzero(stable):
        X = np.conj(np.swapaxes(complements[int(k)], -1, -2)) @ JQp  # (F, m, m)
        out[k] = np.minimum(np.linalg.svd(X, compute_uv=False)[:, -1], 1.0)
    return out


def _b_freq_siso(
    Ps: StateSpace, bases: ComplexArray, omega: FloatArray, stable: NDArray[np.bool_]
) -> FloatArray:
    """SISO b(P̂, C_i)(ω) from normalized graph bases, all controllers at once.

    With P̂ = n_P/d_P and C_i = N_i/M_i, |n_P|² + |d_P|² = |N_i|² + |M_i|² = 1 at each ω,
    1/σ̄(T(P̂, C_i)) = |1 + P̂C_i| / (√(1 + |P̂|²) √(1 + |C_i|²)) = |d_P M_i + n_P N_i|
    (T is rank one, Park (2.4)), phase-free and finite at poles of P̂ or C_i on the
    boundary.  Equal to ``b_margin_freq`` to rounding (tests/workers/test_gaptable.py).
    """
    Qp, _ = _graph_bases([right_graph_symbol(Ps)], omega)  # (1, F, 2, 1): [n_P; d_P]
    nP, dP = Qp[0, :, 0, 0], Qp[0, :, 1, 0]
    N, M = bases[:, :, 0, 0], bases[:, :, 1, 0]
    out = np.minimum(np.abs(dP[None, :] * M + nP[None, :] * N), 1.0)
    out[~np.asarray(stable, dtype=bool)] = -np.inf
    return np.asarray(out, dtype=float)


def gap_table(
    controllers: Sequence[StateSpace],
    *,
    ids: Sequence[str] | None = None,
    plant: StateSpace | None = None,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
    omega: FloatArray | None = None,
    n_omega: int = DEFAULT_N_OMEGA,
    wnc_chunk: int = DEFAULT_WNC_CHUNK,
    progress: ProgressFn | None = None,
    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
    kernel: str = "auto",
) -> GapTable:
    """The ν-gap table of a controller set (and b(P̂, C_i) if ``plant`` is given).

    Scalings follow Park (3.1): controllers enter as W_i⁻¹ C W_o⁻¹ and the
    plant as W_o P̂ W_i.  ``progress(done, total)`` is called as frequencies
    (or, for SISO sets, blocks of rows) and WNC chunks complete.
    ``max_block_bytes`` bounds the working memory of each block of the
    computation (bases, κ kernel, WNC batches) beyond the n×n result arrays
    and O(n·F) per-controller data; it changes no result.

    Parameters
    ----------
    controllers : sequence of StateSpace
        The n controllers C_i, of one size and time base.
    ids : sequence of str or None, optional
        Their names (default "0", "1", …).
    plant : StateSpace or None, optional
        The plant model P̂ (default ``None``: no margins, no Lemma 3.3.1 shortcut).
    W_i : FloatArray or None, optional
        The input scaling W_i (default ``None``, identity).
    W_o : FloatArray or None, optional
        The output scaling W_o (default ``None``, identity).
    omega : FloatArray or None, optional
        (F,) float, the grid ω in rad/s (default ``None``: ``default_grid`` of the scaled
        controllers and the plant with ``n_omega`` points).
    n_omega : int, optional
        The size of the default grid (default 256).
    wnc_chunk : int, optional
        Pairs per WNC batch, at most (default 50000).
    progress : callable or None, optional
        ``progress(done, total)``, called as the work completes (default ``None``).
    max_block_bytes : int, optional
        Bound on the working memory of one block (default 256 MiB).
    kernel : str, optional
        The MIMO κ kernel: "auto" (default; the Gram kernel of ``kappa_gram`` where
        min(r, c) ≥ 2) or "dense" (every Q̃_jᴴ Q_i formed, the reference for tests and
        benchmarks).  Both give the same values to rounding.

    Returns
    -------
    GapTable
        The n×n δν values (exact or grid lower bounds, flagged), the grid κ maxima, the WNC
        outcomes and their sources, and b(P̂, C_i) with the margin results when a plant was
        given.

    Raises
    ------
    ValueError
        If there is no controller, ``max_block_bytes`` is not positive or ``kernel`` is
        unknown.
    IncompatibleSystemsError
        If the controllers and the plant do not share one time base.
    NumericalError
        If a graph symbol or a margin cannot be computed.
    """
    ctrls = list(controllers)
    n = len(ctrls)
    if n == 0:
        raise ValueError("gap_table needs at least one controller")
    if max_block_bytes < 1:
        raise ValueError("max_block_bytes must be positive")
    if kernel not in ("auto", "dense"):
        raise ValueError(f"kernel must be 'auto' or 'dense', got {kernel!r}")
    names = list(ids) if ids is not None else [str(k) for k in range(n)]
    common_dt(*ctrls, *([plant] if plant is not None else []))
    scaled = [scale_controller(c, W_i, W_o) for c in ctrls]
    symbols = [right_graph_symbol(c) for c in scaled]
    om = np.asarray(
        omega
        if omega is not None
        else default_grid(scaled + ([plant] if plant is not None else []), n_omega),
        dtype=float,
    )

    margins: list[MarginResult] | None = None
    b_model: FloatArray | None = None
    b_freq: FloatArray | None = None
    stable: NDArray[np.bool_] | None = None
    if plant is not None:
        margins = [b_margin(plant, c, W_i=W_i, W_o=W_o) for c in ctrls]
        b_model = np.array([r.b for r in margins])
        stable = np.array([r.stable for r in margins], dtype=bool)
        b_freq = _b_freq(scale_plant(plant, W_i, W_o), scaled, om, stable)  # (n, F)

    total = om.size + 1

    def tick(done: int, of: int) -> None:
        if progress is not None:
            progress(min(om.size, (done * om.size) // max(of, 1)), total)

    kmax, lemma = _kappa_sup(
        symbols, om, b_freq, max_block_bytes=max_block_bytes, tick=tick, kernel=kernel
    )

    wnc = np.full((n, n), WNC_INDETERMINATE, dtype=np.int8)
    src = np.zeros((n, n), dtype=np.int8)
    np.fill_diagonal(wnc, WNC_HOLDS)
    np.fill_diagonal(src, WNC_SRC_COUNTED)
    uppers = None
    if triangle_applies(n, *symbols[0].D.shape):
        uppers = pivot_uppers(ctrls, triangle_pivot(n), W_i=W_i, W_o=W_o)
    settle_wnc(symbols, lemma, stable, wnc, src, wnc_chunk, max_block_bytes, uppers=uppers)
    # only the upper triangle was filled; mirror it
    _mirror_upper(wnc, max_block_bytes)
    _mirror_upper(src, max_block_bytes)
    if progress is not None:
        progress(total, total)

    values = kmax.copy()
    values[wnc != WNC_HOLDS] = 1.0
    np.fill_diagonal(values, 0.0)
    exact = (wnc == WNC_FAILS) & (src == WNC_SRC_COUNTED)
    np.fill_diagonal(exact, True)
    return GapTable(names, ctrls, om, values, exact, kmax, wnc, src, b_model, margins, W_i, W_o)


# --------------------------------------------------------------------------- table chunks
#
# A table can be computed as row blocks ("chunks") of its upper triangle, each by its own job
# (the coordinator's ``campaign.gap_chunk``).  ``gap_block`` computes one: rows
# [r0, r1) against the columns [r0, n), with the same kernels, row blocks and per-entry
# operations as ``gap_table``, so every value and exact flag is the one ``gap_table`` gives.
# The per-controller part (graph symbols, bases on the grid, stability and b(P̂, C_i)(ω)) is
# ``controller_data``: a caller running many chunks of one table computes it once per
# controller and reuses it.

# Target entries per chunk: about 1 s of SISO work (~5–10 µs per entry with the Lemma masks
# and WNC counting on 2 cores) and an 8 B value per entry, so a result stays about 1 MiB.
DEFAULT_CHUNK_ENTRIES = 131_072
# Target SISO-equivalent entries per square tile of a table computed by workers: a SISO
# tile of 2048 × 2048 pairs is about 9 s of work (2 µs a pair), against about 6 s for the
# per-controller data of its 4096 controllers when a worker computes them first (then from
# its cache); an F100-style 5×5 tile is 647 × 647 pairs, about 8 s against 3 s for one
# block's data (the row block stays in the worker's cache along a row of tiles).
DEFAULT_TILE_ENTRIES = 4_194_304
# Controllers per model-margin job (exact b(P̂, C): ~2–4 ms per SISO controller).
MARGIN_JOB_CONTROLLERS = 256


@dataclass(frozen=True)
class ControllerData:
    """What the table needs of one controller (scaled as in ``gap_table``) on one grid.

    symbol      normalized right graph symbol of the controller
    continuous  its continuous-time form (WNC zero counting)
    Q, Qc       (F, q, c) graph basis and (F, q, q − c) complement on the grid
    stable      (P̂, C) internally stable (None without a plant)
    b_freq      b(P̂, C)(ω) on the grid, −inf where unstable (None without a plant)
    """

    symbol: StateSpace
    continuous: StateSpace
    Q: ComplexArray
    Qc: ComplexArray
    stable: bool | None
    b_freq: FloatArray | None

    @property
    def nbytes(self) -> int:
        extra = 0 if self.b_freq is None else int(self.b_freq.nbytes)
        sys_bytes = sum(
            int(getattr(g, a).nbytes) for g in (self.symbol, self.continuous) for a in "ABCD"
        )
        return int(self.Q.nbytes + self.Qc.nbytes) + extra + sys_bytes + 512


def controller_data(
    controllers: Sequence[StateSpace],
    omega: FloatArray,
    *,
    plant: StateSpace | None = None,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
) -> list[ControllerData]:
    """Per-controller data of ``gap_table(controllers, plant=plant, W_i=W_i, W_o=W_o)``.

    The same functions on the same inputs as ``gap_table`` (stability as in ``b_margin``,
    b(P̂, C)(ω) as in its Lemma pass, bases as its kernel streams them), so the values are
    identical for any subset of a set.

    Parameters
    ----------
    controllers : sequence of StateSpace
        The controllers C_i, of one size and time base.
    omega : FloatArray
        (F,) float, the table's grid ω in rad/s.
    plant : StateSpace or None, optional
        The plant model P̂ (default ``None``).
    W_i : FloatArray or None, optional
        The input scaling W_i (default ``None``, identity).
    W_o : FloatArray or None, optional
        The output scaling W_o (default ``None``, identity).
    max_block_bytes : int, optional
        Bound on the working memory of one block of bases (default 256 MiB).

    Returns
    -------
    list of ControllerData
        One per controller: its graph symbol and continuous-time form, the (F, q, c) basis
        and (F, q, q − c) complement, and, with a plant, stability and b(P̂, C)(ω).

    Raises
    ------
    NumericalError
        If a graph symbol cannot be computed.
    """
    scaled = [scale_controller(c, W_i, W_o) for c in controllers]
    symbols = [right_graph_symbol(c) for c in scaled]
    om = np.asarray(omega, dtype=float)
    Q, Qc = _graph_bases(symbols, om, max_block_bytes)
    stable: list[bool | None] = [None] * len(scaled)
    bf: FloatArray | None = None
    if plant is not None:
        Ps = scale_plant(plant, W_i, W_o)
        # as b_margin decides it: the eigenvalues of the scaled closed loop
        st = np.array(
            [stability(T.A, T.dt).stable for T in (closed_loop(Ps, c) for c in scaled)], dtype=bool
        )
        bf = _b_freq(Ps, scaled, om, st, (Q, Qc))
        stable = [bool(x) for x in st]
    return [
        ControllerData(
            g,
            as_continuous_symbol(g),
            np.ascontiguousarray(Q[k]),
            np.ascontiguousarray(Qc[k]),
            stable[k],
            None if bf is None else np.ascontiguousarray(bf[k]),
        )
        for k, g in enumerate(symbols)
    ]


def _stacked_bases(data: Sequence[ControllerData], n_freq: int) -> BasesBlocks:
    """(f0, f1, Q, Q̃) frequency blocks of the controllers' stored bases, stacked."""
    for f0 in range(0, n_freq, BASIS_BLOCK_FREQS):
        f1 = min(n_freq, f0 + BASIS_BLOCK_FREQS)
        yield (
            f0,
            f1,
            np.stack([d.Q[f0:f1] for d in data]),
            np.stack([d.Qc[f0:f1] for d in data]),
        )


@dataclass
class GapBlock:
    """Rows [row_start, row_start + h) of a gap table against its columns
    [row_start, row_start + m), as ``gap_table`` gives them (fields as in ``GapTable``;
    the entries left of the diagonal are the mirror of the block's own upper part)."""

    row_start: int
    nugap: FloatArray
    exact: NDArray[np.bool_]
    kappa_grid: FloatArray
    wnc: NDArray[np.int8]
    wnc_source: NDArray[np.int8]

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.nugap.shape[0]), int(self.nugap.shape[1]))


def gap_block(
    data: Sequence[ControllerData],
    omega: FloatArray,
    *,
    rows: int,
    n: int,
    row_start: int = 0,
    wnc_chunk: int = DEFAULT_WNC_CHUNK,
    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
    uppers: FloatArray | None = None,
) -> GapBlock:
    """One chunk of an n-controller table, from the controllers' ``controller_data``.

    One chunk of an n-controller table: rows [row_start, row_start + rows) against the
    columns [row_start, n), from ``controller_data`` of controllers row_start … n − 1.

    Equal, value for value and flag for flag, to that block of ``gap_table`` over the whole
    set with the same grid, plant and scaling (the kernels run the same row blocks,
    ``kernel_rows(n, …)``; a MIMO chunk must start on a multiple of it, see
    ``table_chunks``).

    Parameters
    ----------
    data : sequence of ControllerData
        ``controller_data`` of controllers row_start … n − 1 (n − row_start of them).
    omega : FloatArray
        (F,) float, the table's grid ω in rad/s.
    rows : int
        The number of rows of the chunk, 1 ≤ rows ≤ n − row_start.
    n : int
        The number of controllers in the whole table.
    row_start : int, optional
        The first row of the chunk (default 0).
    wnc_chunk : int, optional
        Pairs per WNC batch, at most (default 50000).
    max_block_bytes : int, optional
        Bound on the working memory of one block (default 256 MiB).
    uppers : FloatArray or None, optional
        (n − row_start,) float, ``pivot_uppers`` of the table for these controllers (default
        ``None``: the WNC is not settled through a pivot).

    Returns
    -------
    GapBlock
        The (rows, n − row_start) block of δν values, flags, κ maxima and WNC outcomes.

    Raises
    ------
    ValueError
        If ``data`` does not hold n − row_start controllers, ``rows`` is out of range or
        ``uppers`` has another length.
    """
    m = len(data)
    if m != n - row_start:
        raise ValueError(f"gap_block: {m} controllers for the columns [{row_start}, {n})")
    if not 0 < rows <= m:
        raise ValueError(f"gap_block: rows must be in 1..{m}, got {rows}")
    if uppers is not None and len(uppers) != m:
        raise ValueError(f"gap_block: {len(uppers)} pivot bounds for {m} controllers")
    om = np.asarray(omega, dtype=float)
    symbols = [d.symbol for d in data]
    q, c = symbols[0].D.shape
    with_plant = all(d.b_freq is not None and d.stable is not None for d in data)
    b_freq = np.stack([np.asarray(d.b_freq) for d in data]) if with_plant else None
    stable = np.array([bool(d.stable) for d in data], dtype=bool) if with_plant else None

    kmax, lemma = _kappa_sup(
        symbols,
        om,
        b_freq,
        max_block_bytes=max_block_bytes,
        row_stop=rows,
        rows=kernel_rows(n, q, c, max_block_bytes),
        bases=lambda: _stacked_bases(data, om.size),
    )
    wnc = np.full((rows, m), WNC_INDETERMINATE, dtype=np.int8)
    src = np.zeros((rows, m), dtype=np.int8)
    np.fill_diagonal(wnc, WNC_HOLDS)
    np.fill_diagonal(src, WNC_SRC_COUNTED)
    settle_wnc(
        symbols,
        lemma,
        stable,
        wnc,
        src,
        wnc_chunk,
        max_block_bytes,
        row_stop=rows,
        continuous=[d.continuous for d in data],
        uppers=None if uppers is None else np.asarray(uppers, dtype=float),
    )
    _mirror_upper(wnc[:, :rows], max_block_bytes)
    _mirror_upper(src[:, :rows], max_block_bytes)
    values = kmax.copy()
    values[wnc != WNC_HOLDS] = 1.0
    np.fill_diagonal(values, 0.0)
    exact = (wnc == WNC_FAILS) & (src == WNC_SRC_COUNTED)
    np.fill_diagonal(exact, True)
    return GapBlock(row_start, values, exact, kmax, wnc, src)


def gap_tile(
    rows: Sequence[ControllerData],
    cols: Sequence[ControllerData],
    omega: FloatArray,
    *,
    row_start: int = 0,
    wnc_chunk: int = DEFAULT_WNC_CHUNK,
    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
    uppers: FloatArray | None = None,
) -> GapBlock:
    """An off-diagonal tile of a table: every pair (row i, column j) of two disjoint sets.

    The same per-entry operations as ``gap_table`` (κ-sup over the grid, Park Lemma
    3.3.1 where it applies, else the WNC counted), on a rectangle instead of an upper
    triangle: the SISO closed form is elementwise, so its values and flags are those of
    ``gap_table`` bit for bit; a MIMO tile runs its GEMMs on other block shapes, so its
    values may differ from ``gap_table``'s in the last bits.  A worker computing square
    tiles needs the data of 2·side controllers per tile, not of a whole column range.

    Parameters
    ----------
    rows, cols : sequence of ControllerData
        ``controller_data`` of the tile's row and column controllers (no controller in
        both), on one grid with one plant (or none).
    omega : FloatArray
        (F,) float, the table's grid ω in rad/s.
    row_start : int, optional
        The tile's first row in the table (recorded in the result; default 0).
    wnc_chunk : int, optional
        Pairs per WNC batch, at most (default 50000).
    max_block_bytes : int, optional
        Bound on the working memory of one block (default 256 MiB).
    uppers : FloatArray or None, optional
        (len(rows) + len(cols),) float, ``pivot_uppers`` of the table for the rows, then the
        columns (default ``None``: the WNC is not settled through a pivot).

    Returns
    -------
    GapBlock
        The (len(rows), len(cols)) δν values, flags, κ maxima and WNC outcomes.

    Raises
    ------
    ValueError
        If either set is empty, the bases differ in shape or ``uppers`` has another length.
    """
    R, C = len(rows), len(cols)
    if R == 0 or C == 0:
        raise ValueError("gap_tile needs at least one row and one column controller")
    if uppers is not None and len(uppers) != R + C:
        raise ValueError(f"gap_tile: {len(uppers)} pivot bounds for {R + C} controllers")
    om = np.asarray(omega, dtype=float)
    both = [*rows, *cols]
    q, c = both[0].symbol.D.shape
    if any(d.Q.shape != both[0].Q.shape for d in both):
        raise ValueError("gap_tile: the controllers' bases differ in shape")
    with_plant = all(d.b_freq is not None and d.stable is not None for d in both)
    kup = np.zeros((R, C))
    Li = Lj = None
    bT: FloatArray | None = None
    if with_plant:
        bT = np.stack([np.asarray(d.b_freq) for d in both], axis=1)  # (F, R + C)
        Li, Lj = np.ones((R, C), dtype=bool), np.ones((R, C), dtype=bool)
    if c == 1 and q == 2:
        a = np.stack([d.Q[:, 0, 0] for d in both], axis=1)  # (F, R + C)
        b = np.stack([d.Q[:, 1, 0] for d in both], axis=1)
        ratios = SisoRatios.of(a, b)
        step = _block_rows(C, SISO_BYTES_PER_ENTRY, max_block_bytes, SISO_BLOCK_ROWS)
        for i0 in range(0, R, step):
            i1 = min(R, i0 + step)
            km = kup[i0:i1]
            det = np.empty((i1 - i0, C), dtype=complex)
            kf = np.empty((i1 - i0, C))
            for f in range(om.size):
                ratios.kappa(f, slice(i0, i1), slice(R, R + C), det, kf)  # as _siso_sup
                np.maximum(km, kf, out=km)
                if Li is not None and Lj is not None and bT is not None:
                    Li[i0:i1] &= kf < bT[f, i0:i1, None]
                    Lj[i0:i1] &= kf < bT[f, None, R:]
    elif gram_applies(q, c):
        alive = kappa_sup_gram(
            lambda: _stacked_bases(both, om.size),
            om.size,
            row_stop=R,
            triangle=False,
            b_freq_T=bT,
            kup=kup,
            Li=Li,
            Lj=Lj,
            max_block_bytes=max_block_bytes,
        )
        if not alive and Li is not None and Lj is not None:
            Li[...] = Lj[...] = False
    else:
        step = kernel_rows(C, q, c, max_block_bytes)
        for f0 in range(0, om.size, BASIS_BLOCK_FREQS):
            f1 = min(om.size, f0 + BASIS_BLOCK_FREQS)
            Qb = np.stack([d.Q[f0:f1] for d in both])
            Qcb = np.stack([d.Qc[f0:f1] for d in both])
            for f in range(f0, f1):
                Qf, Qcf = Qb[:, f - f0], Qcb[:, f - f0]
                adjoints = _stacked_adjoints(Qcf)
                for i0 in range(0, R, step):
                    i1 = min(R, i0 + step)
                    km = kup[i0:i1]
                    kf = _mimo_kappa(Qf, Qcf, slice(i0, i1), slice(R, R + C), km, adjoints)
                    np.maximum(km, kf, out=km)
                    if Li is not None and Lj is not None and bT is not None:
                        Li[i0:i1] &= kf < bT[f, i0:i1, None]
                        Lj[i0:i1] &= kf < bT[f, None, R:]
    np.minimum(kup, 1.0, out=kup)
    # WNC over the combined set: (R, R + C) arrays, the tile is their right part
    wnc = np.full((R, R + C), WNC_INDETERMINATE, dtype=np.int8)
    src = np.zeros((R, R + C), dtype=np.int8)
    todo = np.ones((R, C), dtype=bool)
    if Li is not None and Lj is not None:
        st = np.array([bool(d.stable) for d in both], dtype=bool)
        by_lemma = (Li | Lj) & st[:R, None] & st[None, R:]
        wnc[:, R:][by_lemma] = WNC_HOLDS
        src[:, R:][by_lemma] = WNC_SRC_LEMMA
        todo &= ~by_lemma
    if uppers is not None:
        u = np.asarray(uppers, dtype=float)
        by_triangle = todo & triangle_mask(u[:R], u[R:])
        wnc[:, R:][by_triangle] = WNC_HOLDS
        src[:, R:][by_triangle] = WNC_SRC_TRIANGLE
        todo &= ~by_triangle
    order, pos, stacks = stack_by_order([d.continuous for d in both])
    I, J = np.nonzero(todo)
    count_wnc(order, pos, stacks, I, J + R, wnc, src, wnc_chunk, max_block_bytes)
    wnc_t, src_t = wnc[:, R:].copy(), src[:, R:].copy()
    values = kup.copy()
    values[wnc_t != WNC_HOLDS] = 1.0
    exact = (wnc_t == WNC_FAILS) & (src_t == WNC_SRC_COUNTED)
    return GapBlock(row_start, values, exact, kup, wnc_t, src_t)


def tile_edges(
    n: int, q: int, c: int, target_entries: int = DEFAULT_TILE_ENTRIES, min_blocks: int = 4
) -> list[tuple[int, int]]:
    """Equal blocks [e_k, e_k+1) of 0 … n − 1 whose square tiles (k ≤ l) cover a table.

    The side is about √(target_entries / entry_weight(q, c)) controllers (a tile of about
    ``target_entries`` SISO-equivalent entries), at most ⌈n / min_blocks⌉ so that a small
    table still has several tiles to spread over workers.  A tile job needs the data of
    2·side controllers; a strip of rows against all later columns needed up to n.

    Parameters
    ----------
    n : int
        The number of controllers, n ≥ 1.
    q, c : int
        The graph bases are q×c.
    target_entries : int, optional
        SISO-equivalent entries per tile, about (default 4,194,304).
    min_blocks : int, optional
        Blocks at least, where n allows (default 4).

    Returns
    -------
    list of tuple of int
        Consecutive (e_k, e_k+1) from 0 to n.

    Raises
    ------
    ValueError
        If n < 1.
    """
    if n < 1:
        raise ValueError("tile_edges needs n ≥ 1")
    side = max(1, math.isqrt(max(1, target_entries // entry_weight(q, c))))
    side = max(1, min(side, -(-n // max(1, min_blocks))))
    return [(k, min(n, k + side)) for k in range(0, n, side)]


def entry_weight(q: int, c: int) -> int:
    """Work per table entry relative to a SISO entry.

    The Gram kernel (min(r, c) ≥ 2): about q²/10, measured ≈ 10 for F100's 10×5 bases
    (≈ 20 µs a pair with the WNC settled through the pivot, against ≈ 2 µs for SISO).
    The dense kernel: its GEMM's flops per pair and frequency, 8·q·r·c + 4·r·c, against
    ~50 for the SISO closed form with its masks.

    Parameters
    ----------
    q, c : int
        The graph bases are q×c; r = q − c.

    Returns
    -------
    int
        The weight, 1 for SISO (q = 2, c = 1) and at least 1 otherwise.
    """
    if c == 1 and q == 2:
        return 1
    if gram_applies(q, c):
        return max(1, round(q * q / 10))
    r = q - c
    return max(1, (8 * q * r * c + 4 * r * c) // 50)


def table_chunks(
    n: int,
    q: int,
    c: int,
    target_entries: int = DEFAULT_CHUNK_ENTRIES,
    max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
) -> list[tuple[int, int]]:
    """Row ranges [r0, r1) covering an n-controller table's upper triangle.

    Each has at most about ``target_entries`` SISO-equivalent entries (``entry_weight``) and
    at least one row block.

    SISO chunks start anywhere (the closed-form kernel is elementwise); MIMO chunks start on
    multiples of ``kernel_rows`` so that their GEMM blocks are those of ``gap_table``.

    Parameters
    ----------
    n : int
        The number of controllers, n ≥ 1.
    q, c : int
        The graph bases are q×c.
    target_entries : int, optional
        SISO-equivalent entries per chunk, about (default 131072).
    max_block_bytes : int, optional
        Bound on the working memory of one block (default 256 MiB).

    Returns
    -------
    list of tuple of int
        Consecutive (r0, r1) from 0 to n.

    Raises
    ------
    ValueError
        If n < 1.
    """
    if n < 1:
        raise ValueError("table_chunks needs n ≥ 1")
    align = 1 if (c == 1 and q == 2) else kernel_rows(n, q, c, max_block_bytes)
    target = max(1, target_entries // entry_weight(q, c))

    def entries(r0: int, r1: int) -> int:
        return (r1 - r0) * (2 * n - r0 - r1 + 1) // 2

    out: list[tuple[int, int]] = []
    r0 = 0
    while r0 < n:
        r1 = min(n, r0 + align)
        while r1 < n and entries(r0, min(n, r1 + align)) <= target:
            r1 = min(n, r1 + align)
        out.append((r0, r1))
        r0 = r1
    return out


def margin_blocks(n: int, per_job: int = MARGIN_JOB_CONTROLLERS) -> list[tuple[int, int]]:
    """Controller ranges [k0, k1) of at most ``per_job`` controllers covering 0 … n − 1.

    Parameters
    ----------
    n : int
        The number of controllers.
    per_job : int, optional
        Controllers per range, at most (default 256).

    Returns
    -------
    list of tuple of int
        Consecutive (k0, k1) from 0 to n (empty for n = 0).
    """
    step = max(1, per_job)
    return [(k, min(n, k + step)) for k in range(0, n, step)]
