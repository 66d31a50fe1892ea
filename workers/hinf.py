"""Stability and exact H∞ norms of state-space systems.

The H∞ norm uses the Hamiltonian / level-set method of Bruinsma–Steinbuch
as implemented in SLICOT AB13DD (through slycot), which returns a value γ
with γ ≤ ‖G‖∞ ≤ (1 + 2·tol)·γ.  Every value is re-verified by direct
evaluation of σ̄(G) at the reported peak and on a frequency grid: a grid
value above the claimed norm means the routine failed, and we refuse to
return a number rather than return a wrong one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import slycot

from .lti import FloatArray, StateSpace, default_grid, freqresp

HINF_TOL = 1e-10
# Relative slack allowed between the exact norm and a direct evaluation
# (rounding in the frequency response of badly scaled systems).
VERIFY_RTOL = 1e-7
# Eigenvalues within this many multiples of eps·‖A‖ of the boundary are
# treated as on it (marginal = not stable).
STABILITY_RTOL = 1e-9


class NumericalError(RuntimeError):
    """A computation could not be completed or failed its own verification."""


@dataclass(frozen=True)
class Stability:
    """Eigenvalue test of x' = A x (or x[k+1] = A x[k]).

    ``abscissa`` is max Re λ (continuous) or max |λ| (discrete);
    the system is stable iff abscissa < boundary − tol.
    """

    stable: bool
    abscissa: float
    tol: float
    discrete: bool


def stability(A: FloatArray, dt: float | None) -> Stability:
    """Decide asymptotic stability with a scale-aware tolerance.

    The tolerance scales with ‖A‖₁ because eigenvalues of A are computed
    with an absolute error of order eps·‖A‖; a fixed absolute threshold
    would be wrong for fast (large ‖A‖) or slow (small ‖A‖) systems.
    """
    n = A.shape[0]
    discrete = dt is not None
    if n == 0:
        return Stability(True, 0.0 if discrete else -np.inf, 0.0, discrete)
    ev = np.linalg.eigvals(A)
    normA = float(np.linalg.norm(A, 1))
    if discrete:
        tol = STABILITY_RTOL * max(1.0, normA)
        rho = float(np.max(np.abs(ev)))
        return Stability(rho < 1.0 - tol, rho, tol, True)
    tol = STABILITY_RTOL * normA
    alpha = float(np.max(ev.real))
    return Stability(alpha < -tol, alpha, tol, False)


def sigma_max(G: StateSpace, omega: FloatArray) -> FloatArray:
    """σ̄(G) at each frequency (rad/s); inf where ω hits a pole."""
    try:
        H = freqresp(G, omega)
        return np.asarray(np.linalg.norm(H, ord=2, axis=(1, 2)), dtype=float)
    except np.linalg.LinAlgError:
        out = np.empty(len(omega))
        for k, w in enumerate(omega):
            try:
                out[k] = np.linalg.norm(freqresp(G, np.array([w]))[0], 2)
            except np.linalg.LinAlgError:
                out[k] = np.inf
        return out


@dataclass(frozen=True)
class HinfNorm:
    """‖G‖∞ with γ ≤ ‖G‖∞ ≤ upper; omega_peak in rad/s (None: at ω = ∞)."""

    value: float
    upper: float
    omega_peak: float | None


def hinf_norm(G: StateSpace, *, tol: float = HINF_TOL, verify: bool = True) -> HinfNorm:
    """Exact H∞ norm of a stable system (SLICOT AB13DD), verified.

    Raises NumericalError if G is not stable or verification fails.
    """
    st = stability(G.A, G.dt)
    if not st.stable:
        raise NumericalError("H∞ norm requested for a system that is not stable")
    n, m, p = G.n_states, G.n_inputs, G.n_outputs
    if n == 0:
        g = float(np.linalg.norm(G.D, 2)) if G.D.size else 0.0
        return HinfNorm(g, g, None)
    dico = "D" if G.dt is not None else "C"
    try:
        gpeak, fpeak = slycot.ab13dd(
            dico, "I", "S", "D", n, m, p, G.A, np.eye(n), G.B, G.C, G.D, tol)
    except Exception as exc:  # slycot raises its own error hierarchy
        raise NumericalError(f"AB13DD failed: {exc}") from exc
    gpeak = float(gpeak)
    fpeak = float(fpeak)
    if G.dt is not None:
        omega_peak: float | None = fpeak / G.dt
    else:
        omega_peak = fpeak if np.isfinite(fpeak) and fpeak < 1e300 else None
    if verify:
        _verify_peak(G, gpeak, omega_peak)
    return HinfNorm(gpeak, gpeak * (1.0 + 2.0 * tol), omega_peak)


def _verify_peak(G: StateSpace, gpeak: float, omega_peak: float | None) -> None:
    """Direct evaluation must reproduce the peak and never exceed it."""
    slack = VERIFY_RTOL * max(gpeak, 1e-300) + 1e-14
    if omega_peak is None:
        at_peak = float(np.linalg.norm(G.D, 2))
    else:
        at_peak = float(sigma_max(G, np.array([omega_peak]))[0])
    if abs(at_peak - gpeak) > slack:
        raise NumericalError(
            f"H∞ verification failed: σ̄ at the reported peak is {at_peak:.12g}, "
            f"AB13DD claims {gpeak:.12g}")
    grid = default_grid([G], 200)
    gmax = float(np.max(sigma_max(G, grid)))
    if gmax > gpeak + slack:
        raise NumericalError(
            f"H∞ verification failed: σ̄ on the grid reaches {gmax:.12g} "
            f"above the claimed norm {gpeak:.12g}")
