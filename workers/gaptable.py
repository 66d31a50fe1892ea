"""ν-gap tables for whole controller sets, DESIGN §2.3 (Park §2.5.1 precomputation).

The table engine never loops over pairs in Python:

1. each controller's orthonormal graph basis Q_i(ω) and its orthogonal
   complement Q̃_i(ω) are computed once on a frequency grid;
2. κ_ij(ω) = σ̄(Q̃_jᴴ Q_i) for all pairs at a frequency comes from one
   matrix product (a closed form for SISO), with a running max over ω;
3. the WNC is settled by Park Lemma 3.3.1 on the grid where a plant model
   is given (both loops stable and κ_ij(ω) < b(P̂,C_i)(ω) at every grid
   point), and by batched zero counting (``nugap.wnc_batch``) for the rest.

A grid maximum is only a LOWER bound on δν.  Entries are flagged: ``exact``
is True only where the value is an exact δν (or 1 from a counted WNC
failure), i.e. usable as an upper bound.  ``exact_gap(i, j)`` turns any
entry into an exact value on demand; the scheduler uses it for every
decision.  The Lemma 3.3.1 shortcut is itself grid-based, so it only ever
labels entries that stay flagged as grid lower bounds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .coprime import right_graph_symbol
from .lti import (
    ComplexArray,
    FloatArray,
    StateSpace,
    boundary_points,
    common_dt,
    default_grid,
)
from .margin import MarginResult, b_margin, b_margin_freq, scale_controller, scale_plant
from .nugap import (
    WNC_FAILS,
    WNC_HOLDS,
    WNC_INDETERMINATE,
    NugapResult,
    as_continuous_symbol,
    nugap,
    wnc_batch,
)

ProgressFn = Callable[[int, int], None]

# WNC provenance codes in GapTable.wnc_source
WNC_SRC_NONE, WNC_SRC_COUNTED, WNC_SRC_LEMMA = 0, 1, 2


@dataclass
class GapTable:
    """Symmetric n×n table of ν-gaps for a controller set.

    nugap[i, j]   δν value: exact where ``exact`` is True, otherwise a grid
                  lower bound (κ-sup over ``omega``, or 1 when the WNC is
                  unresolved/indeterminate).
    exact[i, j]   entry is an exact δν (up to the H∞ tolerance, upper bound used).
    kappa_grid    max over the grid of κ_ij(ω) (always a lower bound on sup κ).
    wnc[i, j]     1 holds, 0 fails, -1 indeterminate.
    wnc_source    0 none, 1 counted in state space, 2 Park Lemma 3.3.1 on the grid.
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
        """Exact δν(C_i, C_j) in state space; the entry becomes exact (upper bound)."""
        key = (min(i, j), max(i, j))
        if key in self.exact_results:
            return self.exact_results[key]
        if i == j:
            r = nugap(self.controllers[i], self.controllers[i], W_i=self.W_i, W_o=self.W_o)
        else:
            r = nugap(self.controllers[key[0]], self.controllers[key[1]],
                      W_i=self.W_i, W_o=self.W_o)
        self.exact_results[key] = r
        value = 0.0 if i == j else r.nugap_upper
        self.nugap[i, j] = self.nugap[j, i] = value
        self.exact[i, j] = self.exact[j, i] = True
        code = {"holds": WNC_HOLDS, "fails": WNC_FAILS}.get(r.wnc.status, WNC_INDETERMINATE)
        self.wnc[i, j] = self.wnc[j, i] = code
        self.wnc_source[i, j] = self.wnc_source[j, i] = WNC_SRC_COUNTED
        return r


def _stack_by_order(symbols: Sequence[StateSpace]
                    ) -> tuple[NDArray[np.intp], NDArray[np.intp], dict[int, list[FloatArray]]]:
    """Group symbols by state order: (order, position in group, {order: [A, B, C, D] stacks})."""
    order = np.array([g.n_states for g in symbols], dtype=np.intp)
    pos = np.zeros(len(symbols), dtype=np.intp)
    stacks: dict[int, list[FloatArray]] = {}
    for k in np.unique(order):
        members = np.flatnonzero(order == k)
        pos[members] = np.arange(members.size)
        stacks[int(k)] = [np.stack([getattr(symbols[int(i)], a) for i in members])
                          for a in "ABCD"]
    return order, pos, stacks


def _graph_bases(symbols: Sequence[StateSpace], omega: FloatArray
                 ) -> tuple[ComplexArray, ComplexArray]:
    """Q (n, F, q, c) orthonormal graph bases and Q̃ (n, F, q, q−c) complements."""
    n = len(symbols)
    q, c = symbols[0].D.shape
    Q = np.empty((n, omega.size, q, c), dtype=complex)
    pts = boundary_points(omega, symbols[0].dt)
    order, _, stacks = _stack_by_order(symbols)
    for k, (A, B, C, D) in stacks.items():
        members = np.flatnonzero(order == k)
        H = np.broadcast_to(D[:, None].astype(complex), (members.size, omega.size, q, c)).copy()
        if k:
            # one batched solve per order group: (zI − A)⁻¹B for all members and ω
            M = pts[None, :, None, None] * np.eye(k) - A[:, None]
            X = np.linalg.solve(M, np.broadcast_to(B[:, None].astype(complex),
                                                   (members.size, omega.size, k, c)))
            H += C[:, None] @ X
        Q[members] = H
    full, _ = np.linalg.qr(Q, mode="complete")
    return full[..., :c], full[..., c:]


def _kappa_block(Qf: ComplexArray, Qcf: ComplexArray,
                 skip_below: FloatArray | None = None) -> FloatArray:
    """κ_ij at one frequency for all pairs: σ̄(Q̃_jᴴ Q_i) → array [i, j].

    MIMO: where the Frobenius norm (an upper bound on σ̄) is ≤ skip_below,
    that bound is returned instead of σ̄; the caller only uses such entries
    where an upper bound suffices (the running max is already above them).
    """
    n, q, c = Qf.shape
    r = Qcf.shape[2]
    if c == 1 and r == 1:
        # SISO closed form: |det [Q_i Q_j]| = sine of the angle between the lines
        a, b = Qf[:, 0, 0], Qf[:, 1, 0]
        return np.asarray(np.abs(a[:, None] * b[None, :] - b[:, None] * a[None, :]), dtype=float)
    # M[j, :, i, :] = Q̃_jᴴ Q_i, one GEMM for all pairs
    M = (np.conj(Qcf).transpose(0, 2, 1).reshape(n * r, q)
         @ Qf.transpose(1, 0, 2).reshape(q, n * c))
    M = M.reshape(n, r, n, c).transpose(2, 0, 1, 3)  # [i, j, r, c]
    frob = np.asarray(np.sqrt(np.sum(M.real**2 + M.imag**2, axis=(2, 3))), dtype=float)
    if min(r, c) == 1:
        return frob
    out = frob.copy()
    need = np.ones((n, n), dtype=bool) if skip_below is None else frob > skip_below
    Mn = M[need]
    G = np.conj(np.swapaxes(Mn, -1, -2)) @ Mn if c <= r else Mn @ np.conj(np.swapaxes(Mn, -1, -2))
    lam = np.linalg.eigvalsh(G)[..., -1]
    out[need] = np.sqrt(np.maximum(lam, 0.0))
    return out


def gap_table(
    controllers: Sequence[StateSpace],
    *,
    ids: Sequence[str] | None = None,
    plant: StateSpace | None = None,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
    omega: FloatArray | None = None,
    n_omega: int = 256,
    wnc_chunk: int = 50_000,
    progress: ProgressFn | None = None,
) -> GapTable:
    """The ν-gap table of a controller set (and b(P̂, C_i) if ``plant`` is given).

    Scalings follow Park (3.1): controllers enter as W_i⁻¹ C W_o⁻¹ and the
    plant as W_o P̂ W_i.  ``progress(done, total)`` is called as frequencies
    and WNC chunks complete.
    """
    ctrls = list(controllers)
    n = len(ctrls)
    if n == 0:
        raise ValueError("gap_table needs at least one controller")
    names = list(ids) if ids is not None else [str(k) for k in range(n)]
    common_dt(*ctrls, *([plant] if plant is not None else []))
    scaled = [scale_controller(c, W_i, W_o) for c in ctrls]
    symbols = [right_graph_symbol(c) for c in scaled]
    om = np.asarray(omega if omega is not None else
                    default_grid(scaled + ([plant] if plant is not None else []), n_omega),
                    dtype=float)

    margins: list[MarginResult] | None = None
    b_model: FloatArray | None = None
    b_freq: FloatArray | None = None
    if plant is not None:
        margins = [b_margin(plant, c, W_i=W_i, W_o=W_o) for c in ctrls]
        b_model = np.array([r.b for r in margins])
        Ps = scale_plant(plant, W_i, W_o)
        b_freq = np.stack([b_margin_freq(Ps, c, om) for c in scaled])  # (n, F)

    Q, Qc = _graph_bases(symbols, om)
    kmax = np.zeros((n, n))
    lemma = np.ones((n, n), dtype=bool) if b_freq is not None else None
    total = om.size + 1
    for f in range(om.size):
        kf = _kappa_block(Q[:, f], Qc[:, f], kmax)
        np.maximum(kmax, kf, out=kmax)
        if lemma is not None and b_freq is not None:
            lemma &= kf < b_freq[:, f][:, None]
        if progress is not None:
            progress(f + 1, total)
    kmax = np.minimum(np.maximum(kmax, kmax.T), 1.0)  # symmetrize rounding
    np.fill_diagonal(kmax, 0.0)

    wnc = np.full((n, n), WNC_INDETERMINATE, dtype=np.int8)
    src = np.zeros((n, n), dtype=np.int8)
    np.fill_diagonal(wnc, WNC_HOLDS)
    np.fill_diagonal(src, WNC_SRC_COUNTED)
    iu, ju = np.triu_indices(n, 1)
    todo = np.ones(iu.size, dtype=bool)
    if lemma is not None and margins is not None:
        stable = np.array([r.stable for r in margins])
        # Park Lemma 3.3.1: (P̂,C_i) stable, κ_ij(ω) < b(P̂,C_i)(ω) ∀ω, (P̂,C_j) stable ⇒ WNC.
        by_lemma = stable[iu] & stable[ju] & (lemma[iu, ju] | lemma[ju, iu])
        wnc[iu[by_lemma], ju[by_lemma]] = WNC_HOLDS
        src[iu[by_lemma], ju[by_lemma]] = WNC_SRC_LEMMA
        todo &= ~by_lemma
    _count_wnc(symbols, iu[todo], ju[todo], wnc, src, wnc_chunk)
    # only the upper triangle was filled; mirror it
    wnc = np.triu(wnc, 1) + np.triu(wnc, 1).T + np.diag(np.diag(wnc))
    src = np.triu(src, 1) + np.triu(src, 1).T + np.diag(np.diag(src))
    if progress is not None:
        progress(total, total)

    values = np.where(wnc == WNC_HOLDS, kmax, 1.0)
    np.fill_diagonal(values, 0.0)
    exact = (wnc == WNC_FAILS) & (src == WNC_SRC_COUNTED)
    np.fill_diagonal(exact, True)
    return GapTable(names, ctrls, om, values, exact, kmax, wnc.astype(np.int8),
                    src.astype(np.int8), b_model, margins, W_i, W_o)


def _count_wnc(symbols: Sequence[StateSpace], I: NDArray[np.intp], J: NDArray[np.intp],
               wnc: NDArray[np.int8], src: NDArray[np.int8], chunk: int) -> None:
    """Explicit WNC by zero counting for pairs (I, J), batched by symbol orders."""
    if I.size == 0:
        return
    order, pos, stacks = _stack_by_order([as_continuous_symbol(g) for g in symbols])
    for k0 in np.unique(order[I]):
        for k1 in np.unique(order[J]):
            sel = (order[I] == k0) & (order[J] == k1)
            if not np.any(sel):
                continue
            Ig, Jg = I[sel], J[sel]
            for s in range(0, Ig.size, chunk):
                Ic, Jc = Ig[s:s + chunk], Jg[s:s + chunk]
                st, _, _ = wnc_batch(*(X[pos[Ic]] for X in stacks[int(k0)]),
                                     *(X[pos[Jc]] for X in stacks[int(k1)]))
                wnc[Ic, Jc] = st
                src[Ic, Jc] = WNC_SRC_COUNTED
