"""The MIMO κ-sup kernel of the ν-gap table by projector Gram products (docs/design.md §2.3).

κ_ij(ω) = σ̄(Q̃_jᴴ Q_i) for orthonormal graph bases Q_i (q×c) and complements Q̃_j
(q×r), r = q − c.  The dense kernel (``gaptable._mimo_kappa``) forms every r×c product
M_ij, 8·q·r·c real flops and r·c complex numbers per pair and frequency, and then needs
σ̄ wherever ‖M_ij‖_F exceeds the running max.  This kernel never forms M_ij for most
pairs.  With Π_i = Q_i Q_iᴴ,

    ‖Q̃_jᴴ Q_i‖_F² = tr(Π_i (I − Π_j)) = c − ⟨Π_i, Π_j⟩_F,

and ⟨Π_i, Π_j⟩_F is the dot product of two real vectors of q² numbers (the Hermitian
Π's diagonal and √2 × the real and imaginary parts of its upper triangle), so the upper
bound ‖M_ij‖_F ≥ κ_ij(ω) of every pair at a frequency is one real GEMM, 2q² flops and
one number per pair.  Three passes over the grid:

A. the Frobenius bound φ_ij(ω)² at every ω; its arg max ω_A(i, j);
B. the exact κ_ij(ω_A) of every pair (one small product and one eigenvalue each): a
   lower bound on the grid max, close to it when M_ij is nearly of rank one, as it is
   for controllers that differ in a few gains;
C. the bound again at every ω; the exact κ_ij(ω) only where φ_ij(ω)² + tol could exceed
   the running max², or where Park Lemma 3.3.1's κ < b(P̂, C)(ω) is still open and the
   bound does not settle it.

Every frequency skipped has κ_ij(ω) ≤ φ_ij(ω) below the running max (or below b), so
the grid max and the Lemma masks are those of the dense kernel: the max is attained at
a frequency that is evaluated exactly, by the same per-pair σ̄ at every block shape (up
to ties within rounding).  ``tol`` covers the rounding of c − ⟨Π_i, Π_j⟩, whose terms
sum to at most c in magnitude: GRAM_TOL_SCALE·ε·q²·c.

Pure functions on arrays; ``gaptable`` lays out the blocks and streams the bases.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np
from numpy.typing import NDArray

from .lti import ComplexArray, FloatArray

# (f0, f1, Q, Q̃) for consecutive frequency blocks over the stacked controllers
BasesBlocks = Iterable[tuple[int, int, ComplexArray, ComplexArray]]

# Margin on the rounding of the Gram bound, in units of ε·q²·c (measured error about 1e-14
# for q = 10, c = 5, against the bound's 7e-12).
GRAM_TOL_SCALE = 64
# Rows per block of the bound's GEMM (a (rows × columns) block of doubles and masks).
GRAM_BLOCK_ROWS = 256
GRAM_BYTES_PER_ENTRY = 40
# Pairs per batch of exact σ̄ (about 2.4 KB each for 5×5 controllers).
EXACT_BATCH_PAIRS = 65_536
# Frequencies between checks for whether any Lemma 3.3.1 candidate is left.
LEMMA_CHECK_EVERY = 16


def gram_applies(q: int, c: int) -> bool:
    """Whether the Gram kernel is the one to use for q×c graph bases.

    For min(r, c) = 1 the Frobenius norm is σ̄ itself and the dense kernel needs no
    eigenvalue; the Gram kernel's c − ⟨Π_i, Π_j⟩ would only add rounding.

    Parameters
    ----------
    q, c : int
        The bases are q×c (q = p + m, c = the controllers' inputs).

    Returns
    -------
    bool
        True when both c and q − c are at least 2.
    """
    return min(c, q - c) >= 2


def gram_tolerance(q: int, c: int) -> float:
    """The margin added to the Gram bound φ² before it may skip a pair (module docstring).

    Parameters
    ----------
    q, c : int
        The bases are q×c.

    Returns
    -------
    float
        GRAM_TOL_SCALE·ε·q²·c.
    """
    return float(GRAM_TOL_SCALE * np.finfo(float).eps * q * q * c)


def projector_features(Q: ComplexArray) -> FloatArray:
    """Real vectors φ with φ_i · φ_j = ⟨Π_i, Π_j⟩_F for Π_i = Q_i Q_iᴴ.

    Parameters
    ----------
    Q : ComplexArray
        (n, q, c) complex, orthonormal bases at one frequency.

    Returns
    -------
    FloatArray
        (n, q²) float: Π's diagonal, then √2·Re and √2·Im of its strict upper triangle.
    """
    n, q, _ = Q.shape
    P = Q @ np.conj(np.swapaxes(Q, -1, -2))
    iu, ju = np.triu_indices(q, 1)
    out = np.empty((n, q * q))
    d = q + iu.size
    out[:, :q] = P[:, np.arange(q), np.arange(q)].real
    off = P[:, iu, ju] * np.sqrt(2.0)
    out[:, q:d] = off.real
    out[:, d:] = off.imag
    return out


def sigma_max_pairs(
    Q: ComplexArray, QcH: ComplexArray, ii: NDArray[np.intp], jj: NDArray[np.intp]
) -> FloatArray:
    """κ_ij = σ̄(Q̃_jᴴ Q_i) for the pairs (ii[k], jj[k]) at one frequency.

    Each pair is its own small product and Hermitian eigenvalue problem, so a value does
    not depend on the batch it is computed in.

    Parameters
    ----------
    Q : ComplexArray
        (n, q, c) complex, the bases at the frequency.
    QcH : ComplexArray
        (n, r, q) complex, the complements' adjoints Q̃_jᴴ at the frequency.
    ii, jj : NDArray[np.intp]
        (N,) indices of the pairs' rows (into Q) and columns (into QcH).

    Returns
    -------
    FloatArray
        (N,) float, κ of each pair.
    """
    out = np.empty(ii.size)
    c, r = Q.shape[2], QcH.shape[1]
    for s in range(0, ii.size, EXACT_BATCH_PAIRS):
        sl = slice(s, s + EXACT_BATCH_PAIRS)
        M = QcH[jj[sl]] @ Q[ii[sl]]  # (N, r, c)
        MH = np.conj(np.swapaxes(M, -1, -2))
        G = MH @ M if c <= r else M @ MH
        out[sl] = np.sqrt(np.maximum(np.linalg.eigvalsh(G)[:, -1], 0.0))
    return out


def kappa_sup_gram(
    blocks: Callable[[], BasesBlocks],
    n_freq: int,
    *,
    row_stop: int,
    triangle: bool,
    b_freq_T: FloatArray | None,
    kup: FloatArray,
    Li: NDArray[np.bool_] | None,
    Lj: NDArray[np.bool_] | None,
    max_block_bytes: int,
    tick: Callable[[int, int], None] | None = None,
) -> bool:
    """Grid max of κ_ij over ω and the Park Lemma 3.3.1 masks, by the three passes above.

    The controllers are stacked (N of them); the rows are controllers 0 … row_stop − 1.
    ``triangle``: the columns of row i are i + 1 … N − 1 (the upper triangle of one set;
    arrays (row_stop, N), entries j ≤ i untouched); otherwise the columns are controllers
    row_stop … N − 1 (a tile; arrays (row_stop, N − row_stop)).

    Parameters
    ----------
    blocks : callable
        Returns a fresh iterator of (f0, f1, Q, Q̃) frequency blocks of the stacked bases,
        Q (N, f1 − f0, q, c) and Q̃ (N, f1 − f0, q, r); called once per pass.
    n_freq : int
        The number of grid points.
    row_stop : int
        The number of row controllers.
    triangle : bool
        Upper triangle of one set (True) or a rectangle of two (False).
    b_freq_T : FloatArray or None
        (F, N) float, b(P̂, C_k)(ω), −inf where unstable; ``None``: no Lemma masks.
    kup : FloatArray
        Zeros, the output grid max κ (updated in place).
    Li, Lj : NDArray[np.bool_] or None
        The Lemma candidates (True where the pair is one), updated in place:
        Li[i, j] &= [κ_ij(ω) < b_i(ω)], Lj[i, j] &= [κ_ij(ω) < b_j(ω)] at every ω.
    max_block_bytes : int
        Bound on the working memory of one block of pairs.
    tick : callable or None, optional
        ``tick(done, total)`` as the passes advance (default ``None``).

    Returns
    -------
    bool
        Whether any Lemma candidate is left (False without masks).
    """
    ncols = kup.shape[1]
    n_all = row_stop + ncols if not triangle else ncols
    base = 0 if triangle else row_stop
    lemma = b_freq_T is not None and Li is not None and Lj is not None
    step: Callable[[int, int], None] = tick if tick is not None else (lambda d, t: None)
    rows = int(
        max(1, min(GRAM_BLOCK_ROWS, max_block_bytes // max(1, GRAM_BYTES_PER_ENTRY * ncols)))
    )
    starts = list(range(0, row_stop, rows))

    def cols(i0: int) -> tuple[int, int]:
        return (i0, n_all) if triangle else (row_stop, n_all)

    def valid(i0: int, i1: int) -> NDArray[np.bool_]:
        # the block's pairs: j > i in the upper triangle, all in a tile
        j0, j1 = cols(i0)
        if not triangle:
            return np.ones((i1 - i0, j1 - j0), dtype=bool)
        return np.arange(j0, j1)[None, :] > np.arange(i0, i1)[:, None]

    q, c = 0, 0
    # pass A: arg max over ω of the Gram bound φ²
    best = np.full(kup.shape, -np.inf)
    arg = np.full(kup.shape, -1, dtype=np.int16 if n_freq < 2**15 else np.int32)
    for f0, f1, Qb, _ in blocks():
        q, c = Qb.shape[2], Qb.shape[3]
        for f in range(f0, f1):
            phi = projector_features(Qb[:, f - f0])
            for i0 in starts:
                i1 = min(row_stop, i0 + rows)
                j0, j1 = cols(i0)
                bound = c - phi[i0:i1] @ phi[j0:j1].T
                bb, ab = best[i0:i1, j0 - base : j1 - base], arg[i0:i1, j0 - base : j1 - base]
                better = bound > bb
                np.copyto(bb, bound, where=better)
                np.copyto(ab, f, where=better)
            step(f + 1, 3 * n_freq)
    for i0 in starts:
        i1 = min(row_stop, i0 + rows)
        j0, j1 = cols(i0)
        arg[i0:i1, j0 - base : j1 - base][~valid(i0, i1)] = -1
    tol = gram_tolerance(q, c)

    # pass B: the exact κ at each pair's arg max
    for f0, f1, Qb, Qcb in blocks():
        for f in range(f0, f1):
            Qf = Qb[:, f - f0]
            QcH = np.conj(np.swapaxes(Qcb[:, f - f0], -1, -2))
            for i0 in starts:
                i1 = min(row_stop, i0 + rows)
                j0, j1 = cols(i0)
                ii, jj = np.nonzero(arg[i0:i1, j0 - base : j1 - base] == f)
                if ii.size:
                    v = sigma_max_pairs(Qf, QcH, ii + i0, jj + j0)
                    kup[i0:i1, j0 - base : j1 - base][ii, jj] = v
            step(n_freq + f + 1, 3 * n_freq)

    # pass C: the exact κ wherever the bound does not rule out a new max (or settle Lemma)
    thresh = best  # reused: κ_max² − tol, +inf off the block's pairs
    np.multiply(kup, kup, out=thresh)
    thresh -= tol
    thresh[arg < 0] = np.inf
    alive = lemma
    for f0, f1, Qb, Qcb in blocks():
        for f in range(f0, f1):
            Qf = Qb[:, f - f0]
            phi = projector_features(Qf)
            QcH = np.conj(np.swapaxes(Qcb[:, f - f0], -1, -2))
            if alive and b_freq_T is not None:
                bf = b_freq_T[f]
                b2 = np.where(bf > 0, np.square(np.maximum(bf, 0.0)), -np.inf)
            for i0 in starts:
                i1 = min(row_stop, i0 + rows)
                j0, j1 = cols(i0)
                o = slice(j0 - base, j1 - base)
                bound = c - phi[i0:i1] @ phi[j0:j1].T
                need = (bound > thresh[i0:i1, o]) & (arg[i0:i1, o] != f)
                if alive and Li is not None and Lj is not None:
                    bound += tol
                    need |= Li[i0:i1, o] & (bound >= b2[i0:i1, None])
                    need |= Lj[i0:i1, o] & (bound >= b2[None, j0:j1])
                ii, jj = np.nonzero(need)
                if not ii.size:
                    continue
                v = sigma_max_pairs(Qf, QcH, ii + i0, jj + j0)
                kb, tb = kup[i0:i1, o], thresh[i0:i1, o]
                up = v > kb[ii, jj]
                iu, ju, vu = ii[up], jj[up], v[up]
                kb[iu, ju] = vu
                tb[iu, ju] = vu * vu - tol
                if alive and Li is not None and Lj is not None and b_freq_T is not None:
                    bf = b_freq_T[f]
                    Li[i0:i1, o][ii, jj] &= v < bf[ii + i0]
                    Lj[i0:i1, o][ii, jj] &= v < bf[jj + j0]
            if alive and Li is not None and Lj is not None and f % LEMMA_CHECK_EVERY == 0:
                alive = bool(Li.any() or Lj.any())
            step(2 * n_freq + f + 1, 3 * n_freq)
    return bool(alive and Li is not None and Lj is not None and (Li.any() or Lj.any()))
