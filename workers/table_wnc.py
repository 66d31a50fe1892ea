"""The winding-number condition (WNC) of a gap table's pairs (docs/design.md §2.3, docs/tables.md).

A table entry is κ-sup on the grid where the WNC holds and 1 where it fails, so every pair
needs its WNC settled.  In order of cost:

1. Park Lemma 3.3.1 on the grid: both loops with P̂ stable and κ_ij(ω) < b(P̂, C_i)(ω) at
   every grid point (the masks come from the κ kernels, ``gaptable`` / ``kappa_gram``);
2. the triangle rule through one pivot k (MIMO tables of n ≥ TRIANGLE_MIN_CONTROLLERS):
   δν⁺(C_k, C_i) + δν⁺(C_k, C_j) < 1 proves the WNC of (i, j), since δν is a metric and a
   failed WNC would make δν(C_i, C_j) = 1 (``pivot_uppers``: n exact gaps);
3. batched zero counting in state space (``nugap.wnc_batch``) for the rest.

Pure functions on arrays and systems; ``gaptable`` calls them for whole tables, chunks
and tiles alike, so their flags agree.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .lti import FloatArray, StateSpace
from .nugap import WNC_HOLDS, as_continuous_symbol, nugap, wnc_batch

# WNC provenance codes in GapTable.wnc_source
WNC_SRC_NONE, WNC_SRC_COUNTED, WNC_SRC_LEMMA, WNC_SRC_TRIANGLE = 0, 1, 2, 3
# A MIMO table of at least this many controllers settles the WNC through a pivot
# (``pivot_uppers``) before counting: n exact gaps instead of up to n²/2 zero counts.
TRIANGLE_MIN_CONTROLLERS = 64
# Margin below 1 for the triangle rule's sum of two certified upper bounds.
TRIANGLE_MARGIN = 1e-9
# Working bytes per pair of a WNC batch, in units of (k0 + k1 + m)² (measured about
# 25 for the F100 symbols; 64 leaves room).
WNC_BYTES_PER_PAIR_SCALE = 64


def stack_by_order(
    symbols: Sequence[StateSpace],
) -> tuple[NDArray[np.intp], NDArray[np.intp], dict[int, list[FloatArray]]]:
    """Group symbols by state order, for batched work on systems of one order.

    Parameters
    ----------
    symbols : sequence of StateSpace
        The systems (graph symbols).

    Returns
    -------
    order : NDArray[np.intp]
        (n,) the state order of each system.
    pos : NDArray[np.intp]
        (n,) each system's position within its order's group.
    stacks : dict of int to list of FloatArray
        For each order, the stacked [A, B, C, D] of its group.
    """
    order = np.array([g.n_states for g in symbols], dtype=np.intp)
    pos = np.zeros(len(symbols), dtype=np.intp)
    stacks: dict[int, list[FloatArray]] = {}
    for k in np.unique(order):
        members = np.flatnonzero(order == k)
        pos[members] = np.arange(members.size)
        stacks[int(k)] = [np.stack([getattr(symbols[int(i)], a) for i in members]) for a in "ABCD"]
    return order, pos, stacks


def triangle_applies(n: int, q: int, c: int) -> bool:
    """Whether a table of n controllers with q×c graph bases settles the WNC through a pivot.

    MIMO only (a SISO zero count is a closed-form 2×2 eigenvalue problem, cheaper than an
    exact gap), and n ≥ TRIANGLE_MIN_CONTROLLERS.

    Parameters
    ----------
    n : int
        The number of controllers in the table.
    q, c : int
        The graph bases are q×c.

    Returns
    -------
    bool
        True where ``pivot_uppers`` should be computed.
    """
    return n >= TRIANGLE_MIN_CONTROLLERS and (q, c) != (2, 1)


def triangle_mask(rows: FloatArray, cols: FloatArray) -> NDArray[np.bool_]:
    """The pairs whose WNC the triangle rule proves: δν⁺(C_k, C_i) + δν⁺(C_k, C_j) < 1.

    Parameters
    ----------
    rows, cols : FloatArray
        ``pivot_uppers`` of the row and the column controllers.

    Returns
    -------
    NDArray[np.bool_]
        (len(rows), len(cols)): the sum is below 1 − TRIANGLE_MARGIN.
    """
    return np.asarray(rows[:, None] + cols[None, :] < 1.0 - TRIANGLE_MARGIN)


def triangle_pivot(n: int) -> int:
    """The pivot of the WNC's triangle rule: the middle controller of the set.

    Any pivot is sound; a central one settles the most pairs, and a family listed on a
    grid has its middle entry near its center.  ``gap_table`` and the coordinator's
    precompute job choose it alike, so tiles and the whole table agree flag for flag.

    Parameters
    ----------
    n : int
        The number of controllers, n ≥ 1.

    Returns
    -------
    int
        n // 2.
    """
    return n // 2


def pivot_uppers(
    controllers: Sequence[StateSpace],
    pivot: int,
    *,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
) -> FloatArray:
    """Certified upper bounds δν⁺(C_pivot, C_i) for every controller, for the WNC's
    triangle rule (``settle_wnc``).

    n − 1 exact gaps (:func:`~ccert.workers.nugap.nugap`, about 5 ms each for 5×5
    controllers) instead of zero counts for up to n²/2 pairs.  Where the WNC of (pivot, i)
    fails or is indeterminate the bound is 1, the largest δν (the rule then never applies
    to i).  ``pivot_bounds`` gives the same bounds for any part of the set.

    Parameters
    ----------
    controllers : sequence of StateSpace
        The controllers C_i (unscaled).
    pivot : int
        The index of the pivot controller C_k.
    W_i : FloatArray or None, optional
        The input scaling W_i (default ``None``, identity).
    W_o : FloatArray or None, optional
        The output scaling W_o (default ``None``, identity).

    Returns
    -------
    FloatArray
        (n,) float in [0, 1]: δν⁺(C_k, C_i), 0 at the pivot, 1 where the WNC does not hold.

    Raises
    ------
    NumericalError
        If a graph symbol or an H∞ norm cannot be computed.
    """
    return pivot_bounds(controllers[pivot], controllers, at_pivot=pivot, W_i=W_i, W_o=W_o)


def pivot_bounds(
    pivot: StateSpace,
    controllers: Sequence[StateSpace],
    *,
    at_pivot: int | None = None,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
) -> FloatArray:
    """``pivot_uppers`` of some of a set's controllers: δν⁺(C_k, C_i) to the pivot C_k.

    The bounds of a set's controllers do not depend on one another, so a set's bounds can
    be computed in parts (the coordinator's ``campaign.margins`` jobs each take one part)
    and equal ``pivot_uppers`` of the whole set entry for entry.

    Parameters
    ----------
    pivot : StateSpace
        The pivot controller C_k (unscaled).
    controllers : sequence of StateSpace
        The controllers C_i (unscaled).
    at_pivot : int or None, optional
        The position of C_k itself in ``controllers`` (its bound is 0), if it is there
        (default ``None``).
    W_i : FloatArray or None, optional
        The input scaling W_i (default ``None``, identity).
    W_o : FloatArray or None, optional
        The output scaling W_o (default ``None``, identity).

    Returns
    -------
    FloatArray
        (len(controllers),) float in [0, 1]: δν⁺(C_k, C_i), 0 at ``at_pivot``, 1 where the
        WNC of (C_k, C_i) does not hold.

    Raises
    ------
    NumericalError
        If a graph symbol or an H∞ norm cannot be computed.
    """
    out = np.ones(len(controllers))
    for i, c in enumerate(controllers):
        if i == at_pivot:
            out[i] = 0.0
            continue
        r = nugap(pivot, c, W_i=W_i, W_o=W_o)
        if r.wnc.holds:
            out[i] = min(1.0, r.nugap_upper)
    return out


def settle_wnc(
    symbols: Sequence[StateSpace],
    lemma: NDArray[np.bool_] | None,
    stable: NDArray[np.bool_] | None,
    wnc: NDArray[np.int8],
    src: NDArray[np.int8],
    chunk: int,
    max_block_bytes: int,
    row_stop: int | None = None,
    continuous: Sequence[StateSpace] | None = None,
    uppers: FloatArray | None = None,
) -> None:
    """The WNC for every pair i < j: Park Lemma 3.3.1 where it applies, else the triangle
    inequality through a pivot where ``uppers`` is given and settles it, else counted.

    Lemma 3.3.1: (P̂,C_i) stable, κ_ij(ω) < b(P̂,C_i)(ω) ∀ω, (P̂,C_j) stable ⇒ WNC
    (``lemma`` holds the κ < b part, either way round).  Triangle: ``uppers`` (n,) are
    certified upper bounds δν⁺(C_k, C_i) to one pivot k (``pivot_uppers``); where
    δν⁺(C_k, C_i) + δν⁺(C_k, C_j) < 1, the WNC of (i, j) holds, since a failed WNC would
    make δν(C_i, C_j) = 1 and break the triangle inequality of the metric δν.
    Pairs go row block by row block, about ``chunk`` pairs at a time, so no O(n²) index
    arrays exist.

    Parameters
    ----------
    symbols : sequence of StateSpace
        The n normalized graph symbols of the table's columns (rows are the first ones).
    lemma : NDArray[np.bool_] or None
        (row_stop, n) the κ < b part of Lemma 3.3.1 for pairs i < j, or ``None``.
    stable : NDArray[np.bool_] or None
        (n,) whether (P̂, C_i) is stable, or ``None`` without a plant.
    wnc, src : NDArray[np.int8]
        (row_stop, n) the WNC outcomes and their provenance, filled in place for i < j.
    chunk : int
        Pairs per counting batch, at most.
    max_block_bytes : int
        Bound on the working memory of one batch.
    row_stop : int or None, optional
        Only the rows i < row_stop (default ``None``: all n).
    continuous : sequence of StateSpace or None, optional
        The symbols' ``as_continuous_symbol`` forms when they are known already.
    uppers : FloatArray or None, optional
        (n,) ``pivot_uppers`` of these controllers (default ``None``: no triangle rule).

    Returns
    -------
    None
        ``wnc`` and ``src`` are filled in place.
    """
    n = len(symbols)
    if n < 2:
        return
    cont = continuous if continuous is not None else [as_continuous_symbol(g) for g in symbols]
    order, pos, stacks = stack_by_order(cont)
    rows = max(1, min(n, chunk // n))
    cols = np.arange(n)
    last = n - 1 if row_stop is None else min(row_stop, n - 1)
    for i0 in range(0, last, rows):
        i1 = min(last, i0 + rows)
        upper = cols[None, :] > np.arange(i0, i1)[:, None]
        if lemma is not None and stable is not None:
            by_lemma = upper & lemma[i0:i1] & stable[i0:i1, None] & stable[None, :]
            wnc[i0:i1][by_lemma] = WNC_HOLDS
            src[i0:i1][by_lemma] = WNC_SRC_LEMMA
            upper &= ~by_lemma
        if uppers is not None:
            by_triangle = upper & triangle_mask(uppers[i0:i1], uppers)
            wnc[i0:i1][by_triangle] = WNC_HOLDS
            src[i0:i1][by_triangle] = WNC_SRC_TRIANGLE
            upper &= ~by_triangle
        I, J = np.nonzero(upper)
        count_wnc(order, pos, stacks, I + i0, J, wnc, src, chunk, max_block_bytes)


def count_wnc(
    order: NDArray[np.intp],
    pos: NDArray[np.intp],
    stacks: dict[int, list[FloatArray]],
    I: NDArray[np.intp],
    J: NDArray[np.intp],
    wnc: NDArray[np.int8],
    src: NDArray[np.int8],
    chunk: int,
    max_block_bytes: int,
) -> None:
    """Explicit WNC by zero counting for pairs (I, J), batched by symbol orders.

    (order, pos, stacks) are ``stack_by_order`` of the continuous-time symbols.
    A batch holds at most ``chunk`` pairs, fewer if its working set (about
    WNC_BYTES_PER_PAIR_SCALE·(k0 + k1 + m)² bytes per pair) would exceed
    ``max_block_bytes``.

    Parameters
    ----------
    order, pos, stacks : arrays and dict
        ``stack_by_order`` of the continuous-time symbols.
    I, J : NDArray[np.intp]
        (N,) the pairs' row and column indices.
    wnc, src : NDArray[np.int8]
        The WNC outcomes and their provenance, set in place at (I, J).
    chunk : int
        Pairs per batch, at most.
    max_block_bytes : int
        Bound on the working memory of one batch.

    Returns
    -------
    None
        ``wnc[I, J]`` and ``src[I, J]`` are set (``WNC_SRC_COUNTED``).
    """
    if I.size == 0:
        return
    for k0 in np.unique(order[I]):
        for k1 in np.unique(order[J]):
            sel = (order[I] == k0) & (order[J] == k1)
            if not np.any(sel):
                continue
            Ig, Jg = I[sel], J[sel]
            m = stacks[int(k0)][3].shape[2]
            per_pair = WNC_BYTES_PER_PAIR_SCALE * (int(k0) + int(k1) + m) ** 2
            step = max(1, min(chunk, max_block_bytes // per_pair))
            for s in range(0, Ig.size, step):
                Ic, Jc = Ig[s : s + step], Jg[s : s + step]
                st, _, _ = wnc_batch(
                    *(X[pos[Ic]] for X in stacks[int(k0)]), *(X[pos[Jc]] for X in stacks[int(k1)])
                )
                wnc[Ic, Jc] = st
                src[Ic, Jc] = WNC_SRC_COUNTED
