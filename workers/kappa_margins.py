"""Regan's closed-loop MIMO stability margins with uncertainty (Regan §4.2–4.4).

In the T(P, C) convention of docs/design.md §1 the block of T from d (injected at the
plant input) to the total plant input u is the input sensitivity
S_i = (I + C P)⁻¹.  Regan's T̄_i = −Θ(u_ex → u_ctrl) (sign restored,
docs/design.md §0) and S̄_i = I − T̄_i give the same matrix.

* κ_NS(ω) = σ_min(I + L̄) = 1/σ̄(S̄)            Regan (4.4)–(4.5)
* κ_RS_U(ω) = 1/(σ̄(S̄) + C·σ̄(W_S))            Regan (4.9), C = number of channels
* κ_RS_S(ω) = 1/max_{|Δ_ij| ≤ 1} σ̄(S̄ + Δ∘W_S)   Regan (4.10)–(4.11)

with κ_RS_U ≤ κ_RS_S ≤ κ_NS.  σ̄(Δ∘W) ≤ σ̄(Δ)σ̄(W) ≤ C·σ̄(W) for |Δ_ij| ≤ 1
(Schur), so (4.9) is a valid lower bound of (4.10).  The maximization in
(4.11) is done by alternating singular-vector phase alignment (monotone
ascent; Regan uses L-BFGS-B), so the computed κ_RS_S is an upper estimate of
the exact one but never below κ_RS_U (clamped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .etfe import ComplexArray, FloatArray


def input_sensitivity(T: ComplexArray, n_outputs: int) -> ComplexArray:
    """S_i = (I + C P)⁻¹, the d → u block of T(P, C) (stack (n, p+m, p+m)).

    Parameters
    ----------
    T : ComplexArray
        (n, p+m, p+m) complex, T(P, C) at n frequencies.
    n_outputs : int
        p, the number of plant outputs.

    Returns
    -------
    ComplexArray
        (n, m, m) complex, S_i at each frequency.
    """
    p = n_outputs
    return np.asarray(T[:, p:, p:], dtype=np.complex128)


def output_sensitivity(T: ComplexArray, n_outputs: int) -> ComplexArray:
    """S_o = (I + P C)⁻¹ = I − (r → y block), from T(P, C) = [P;I](I+CP)⁻¹[C, I].

    Parameters
    ----------
    T : ComplexArray
        (n, p+m, p+m) complex, T(P, C) at n frequencies.
    n_outputs : int
        p, the number of plant outputs.

    Returns
    -------
    ComplexArray
        (n, p, p) complex, S_o at each frequency.
    """
    p = n_outputs
    Tyr = T[:, :p, :p]
    return np.asarray(np.eye(p)[None] - Tyr, dtype=np.complex128)


def kappa_ns(S: ComplexArray) -> FloatArray:
    """κ_NS(ω) = 1/σ̄(S(ω)), Regan (4.5).

    Parameters
    ----------
    S : ComplexArray
        (n, c, c) complex, the sensitivity S̄ at n frequencies.

    Returns
    -------
    FloatArray
        (n,) float, κ_NS at each frequency.
    """
    return np.asarray(1.0 / np.linalg.svd(S, compute_uv=False)[:, 0], dtype=float)


def kappa_rs_u(S: ComplexArray, W: FloatArray) -> FloatArray:
    """κ_RS_U(ω) = 1/(σ̄(S̄) + C σ̄(W_S)), Regan (4.9).

    Parameters
    ----------
    S : ComplexArray
        (n, c, c) complex, the sensitivity S̄ at n frequencies; C = c channels.
    W : FloatArray
        (n, c, c) float, the uncertainty weight W_S at the same frequencies.

    Returns
    -------
    FloatArray
        (n,) float, κ_RS_U at each frequency.
    """
    c = S.shape[1]
    sS = np.linalg.svd(S, compute_uv=False)[:, 0]
    sW = np.linalg.svd(W, compute_uv=False)[:, 0]
    return np.asarray(1.0 / (sS + c * sW), dtype=float)


def worst_sigma(S: ComplexArray, W: FloatArray, iters: int = 30) -> FloatArray:
    """max over |Δ_ij| ≤ 1 of σ̄(S + Δ∘W) per frequency (batched phase alignment).

    For fixed singular vectors u, v the best Δ_ij aligns conj(u_i)W_ij v_j with
    uᴴSv; then u, v are refreshed from the SVD.  Each step cannot decrease σ̄.

    Parameters
    ----------
    S : ComplexArray
        (n, c, c) complex, the sensitivity S̄ at n frequencies.
    W : FloatArray
        (n, c, c) float, the uncertainty weight W_S at the same frequencies.
    iters : int, optional
        Number of alignment steps (default 30).

    Returns
    -------
    FloatArray
        (n,) float, the largest σ̄(S + Δ∘W) found at each frequency (a lower estimate of the
        maximum).
    """
    U0, s0, Vh0 = np.linalg.svd(S)
    best = s0[:, 0].copy()
    u = U0[:, :, 0]
    v = Vh0[:, 0, :].conj()
    for _ in range(iters):
        g = np.einsum("ki,kij,kj->k", u.conj(), S, v)
        ph = np.angle(g)
        D = np.exp(1j * (ph[:, None, None] - np.angle(u.conj()[:, :, None] * v[:, None, :])))
        M = S + D * W
        Uu, s, Vh = np.linalg.svd(M)
        best = np.maximum(best, s[:, 0])
        u, v = Uu[:, :, 0], Vh[:, 0, :].conj()
    return np.asarray(best, dtype=float)


def kappa_rs_s(S: ComplexArray, W: FloatArray) -> FloatArray:
    """κ_RS_S(ω), Regan (4.10)–(4.11), clamped to [κ_RS_U, κ_NS].

    Parameters
    ----------
    S : ComplexArray
        (n, c, c) complex, the sensitivity S̄ at n frequencies.
    W : FloatArray
        (n, c, c) float, the uncertainty weight W_S at the same frequencies.

    Returns
    -------
    FloatArray
        (n,) float, 1/:func:`worst_sigma` at each frequency, clamped to [κ_RS_U, κ_NS].
    """
    out = 1.0 / worst_sigma(S, W)
    return np.asarray(np.clip(out, kappa_rs_u(S, W), kappa_ns(S)), dtype=float)


@dataclass(frozen=True)
class KappaResult:
    """Minimum over frequency of Regan's margins and where it occurs (rad/s)."""

    kappa_ns: float
    omega_ns: float
    kappa_rs_u: float
    omega_rs_u: float
    kappa_rs_s: float
    omega_rs_s: float
    kind: str
    confidence: float | None


def kappa_summary(
    omega: FloatArray, S: ComplexArray, W: FloatArray, *, kind: str, confidence: float | None
) -> KappaResult:
    """κ_NS, κ_RS_U, κ_RS_S minimized over the given frequencies.

    κ_RS_S ≥ κ_RS_U pointwise, so κ_RS_S is evaluated in order of increasing
    κ_RS_U, stopping once κ_RS_U exceeds the smallest κ_RS_S found: the same
    minimum as evaluating every frequency, far cheaper.

    Parameters
    ----------
    omega : FloatArray
        (n,) float, the frequencies ω in rad/s.
    S : ComplexArray
        (n, c, c) complex, the sensitivity S̄ at ω.
    W : FloatArray
        (n, c, c) float, the uncertainty weight W_S at ω.
    kind : str
        How the data were obtained, carried into the result.
    confidence : float or None
        The confidence level of the data, if statistical, carried into the result.

    Returns
    -------
    KappaResult
        The three minima and the frequencies (rad/s) where they occur.
    """
    kn, ku = kappa_ns(S), kappa_rs_u(S, W)
    i, j = int(np.argmin(kn)), int(np.argmin(ku))
    order = np.argsort(ku)
    best, kbest = np.inf, int(order[0])
    chunk = 32
    for start in range(0, order.size, chunk):
        idx = order[start : start + chunk]
        if ku[idx[0]] > best:
            break
        ks = kappa_rs_s(S[idx], W[idx])
        m = int(np.argmin(ks))
        if ks[m] < best:
            best, kbest = float(ks[m]), int(idx[m])
    return KappaResult(
        float(kn[i]),
        float(omega[i]),
        float(ku[j]),
        float(omega[j]),
        best,
        float(omega[kbest]),
        kind,
        confidence,
    )
