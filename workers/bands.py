"""Frequency bands of a campaign and κ bounds over them (Park §2.6.3, frequency-wise inference).

The engine's frequency-wise inference works band by band: the table grid's positive range
is cut into log-spaced bands, each has one probe point, and κ(C_i, C_j)(ω) = σ̄(Γ̃_j Γ_i)
(Park (2.12)) is bounded above over each band by a certified band supremum.  The offline
loop (:mod:`ccert.service.offline`) and the campaign jobs use these same functions.
"""

from __future__ import annotations

import itertools

import numpy as np

from .coprime import left_graph_symbol, right_graph_symbol
from .hinf import band_sup
from .lti import FloatArray, StateSpace, series


def band_partition(omega: FloatArray, n_bands: int, dt: float | None) -> FloatArray:
    """Band edges [0, ω₁, …, ω_B−1, ∞], log-spaced over the table grid (continuous time).

    In discrete time the inner edges stop below min(ω_max, π/dt) and the last edge is π/dt:
    [0, ω₁, …, ω_B−2, π/dt], one band fewer than asked for (stored campaigns depend on this
    layout, so it is kept and stated here).

    Parameters
    ----------
    omega : FloatArray
        (F,) float, the table grid ω in rad/s; only its positive points set the range.
    n_bands : int
        B, the number of bands asked for.
    dt : float or None
        Sample time of the campaign's systems, ``None`` for continuous time; in discrete time
        the last edge is the Nyquist frequency π/dt.

    Returns
    -------
    FloatArray
        The increasing band edges (duplicates removed), from 0 to ∞ (continuous) or π/dt
        (discrete).
    """
    pos = omega[omega > 0]
    lo, hi = float(pos.min()), float(pos.max())
    if dt is not None:
        hi = min(hi, np.pi / dt)
    inner = np.logspace(np.log10(lo), np.log10(hi), n_bands - 1)
    last = np.pi / dt if dt is not None else np.inf
    edges = np.concatenate([[0.0], inner[:-1] if dt is not None else inner, [last]])
    return np.asarray(np.unique(edges), dtype=float)


def band_points(edges: FloatArray) -> FloatArray:
    """One probe frequency inside each band (geometric midpoint; ends handled).

    The first band [0, ω₁] is probed at ω₁/10, an unbounded last band [ω, ∞] at 10 ω.

    Parameters
    ----------
    edges : FloatArray
        (B+1,) float, increasing band edges as returned by :func:`band_partition`.

    Returns
    -------
    FloatArray
        (B,) float, one frequency in rad/s strictly inside each band.
    """
    pts = []
    for lo, hi in itertools.pairwise(edges):
        if lo == 0.0:
            pts.append(hi / 10)
        elif np.isinf(hi):
            pts.append(lo * 10)
        else:
            pts.append(float(np.sqrt(lo * hi)))
    return np.asarray(pts, dtype=float)


def kappa_band_sups(Ci: StateSpace, Cj: StateSpace, edges: FloatArray) -> FloatArray:
    """Certified upper bounds of sup κ(C_i, C_j)(ω) over each band, κ = σ̄(Γ̃_j Γ_i).

    Each bound is the certified band supremum of Γ̃_j Γ_i (Park (2.12)), capped at 1 (κ ≤ 1).

    Parameters
    ----------
    Ci, Cj : StateSpace
        The controllers C_i and C_j, on one time base.
    edges : FloatArray
        (B+1,) float, increasing band edges in rad/s as returned by :func:`band_partition`.

    Returns
    -------
    FloatArray
        (B,) float, an upper bound of sup κ(C_i, C_j)(ω) over each band, in [0, 1].

    Raises
    ------
    NumericalError
        If a graph symbol of C_i or C_j cannot be computed.
    """
    Psi = series(left_graph_symbol(Cj), right_graph_symbol(Ci))
    return np.array([min(1.0, band_sup(Psi, lo, hi)) for lo, hi in itertools.pairwise(edges)])
