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
    the system is stable iff abscissa < boundary − tol.  ``ambiguous``: the abscissa is
    within ``tol`` of the boundary, so rounding cannot tell a stable system from an
    unstable one (a pole on or next to the boundary); it is then reported unstable,
    the safe side, and callers should say so rather than claim instability.
    """

    stable: bool
    abscissa: float
    tol: float
    discrete: bool
    ambiguous: bool = False


def stability(A: FloatArray, dt: float | None) -> Stability:
    """Decide asymptotic stability with a scale-aware tolerance.

    The tolerance scales with ‖A‖₁ because eigenvalues of A are computed with an absolute
    error of order eps·‖A‖; a fixed absolute threshold would be wrong for fast (large ‖A‖)
    or slow (small ‖A‖) systems.  A is balanced first (exact diagonal similarity by
    powers of 2, LAPACK gebal): the eigenvalues are unchanged and their error is of order
    eps·‖balanced A‖, which for a badly scaled realization is far smaller than eps·‖A‖.

    Parameters
    ----------
    A : FloatArray
        (n, n) float, the state matrix of x' = A x (or x[k+1] = A x[k]); n may be 0.
    dt : float or None
        Sample time, ``None`` for continuous time (boundary Re λ = 0; else |λ| = 1).

    Returns
    -------
    Stability
        The verdict, the abscissa (max Re λ or max |λ|), the tolerance used and whether the
        abscissa is within it of the boundary (``ambiguous``).
    """
    n = A.shape[0]
    discrete = dt is not None
    if n == 0:
        return Stability(True, 0.0 if discrete else -np.inf, 0.0, discrete)
    if n == 1:
        # balanced already, its eigenvalue its entry (a first-order controller set of 1,000
        # skips 1,000 LAPACK calls and the scipy import of `ccert gaps`)
        Ab, ev = A, A[0]
    else:
        import scipy.linalg

        Ab, _ = scipy.linalg.matrix_balance(A, permute=False)
        ev = np.linalg.eigvals(Ab)
    normA = float(np.linalg.norm(Ab, 1))
    if discrete:
        tol = STABILITY_RTOL * max(1.0, normA)
        rho = float(np.max(np.abs(ev)))
        return Stability(rho < 1.0 - tol, rho, tol, True, abs(rho - 1.0) <= tol)
    tol = STABILITY_RTOL * normA
    alpha = float(np.max(ev.real))
    return Stability(alpha < -tol, alpha, tol, False, abs(alpha) <= tol)


def sigma_max(G: StateSpace, omega: FloatArray) -> FloatArray:
    """σ̄(G) at each frequency (rad/s); inf where ω hits a pole.

    Parameters
    ----------
    G : StateSpace
        The system G, continuous or discrete.
    omega : FloatArray
        (F,) float, frequencies ω in rad/s.

    Returns
    -------
    FloatArray
        (F,) float, the largest singular value σ̄(G(jω)) (or σ̄(G(e^{jωdt}))) at each ω,
        ``inf`` at a pole on the boundary.
    """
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
    """‖G‖∞ ≈ value (attained at omega_peak, rad/s; None means ω = ∞).

    ``upper`` is a certified upper bound when ``certified``; otherwise it
    is +inf and callers must fall back to the trivial bound.
    """

    value: float
    upper: float
    omega_peak: float | None
    certified: bool = True
    note: str = ""


# An AB13DD result γ gets a certified upper bound γ·(1 + r) from the first r
# in HAM_RTOLS at which the Hamiltonian has no imaginary-axis eigenvalue.
# Larger r are needed when the peak is at ω = ∞ (γ ≈ σ̄(D) makes the
# Hamiltonian ill-conditioned close to γ).
HAM_RTOLS = (1e-6, 1e-5, 1e-4, 1e-3)
# AB13DD tolerances tried in turn; a tight tolerance can fail when the lower
# bound equals σ̄(D) (the Hamiltonian is then nearly singular).
AB13DD_TOLS = (HINF_TOL, 1e-7, 1e-5)


def hinf_norm(G: StateSpace, *, verify: bool = True) -> HinfNorm:
    """Exact H∞ norm of a stable system (SLICOT AB13DD), independently checked.

    Each AB13DD value γ is checked three ways: σ̄ at the reported peak
    reproduces γ (γ is attained, so a lower bound); no grid value exceeds
    γ; and the Hamiltonian level test at γ·(1 + r) finds no imaginary
    eigenvalue (so ``upper`` = γ·(1 + r) is certified).  If the lower-bound
    checks fail for every tolerance, NumericalError is raised rather than a
    number returned; if only the upper-bound certificate fails, the result
    says so (``certified=False``, ``upper=inf``).

    Parameters
    ----------
    G : StateSpace
        A stable system G, continuous or discrete.
    verify : bool, optional
        Run the checks (default ``True``); with ``False`` the AB13DD value is returned as is,
        with ``upper`` = γ·(1 + 2·tol) and ``certified=False``.

    Returns
    -------
    HinfNorm
        ‖G‖∞ ≈ ``value``, the peak frequency ``omega_peak`` (rad/s; ``None`` for ω = ∞) and
        the upper bound ``upper``, certified when ``certified`` is true.

    Raises
    ------
    NumericalError
        If G is not stable, or if no AB13DD tolerance gives a value that passes the
        lower-bound checks.
    """
    st = stability(G.A, G.dt)
    if not st.stable:
        raise NumericalError("H∞ norm requested for a system that is not stable")
    n, m, p = G.n_states, G.n_inputs, G.n_outputs
    if n == 0:
        g = float(np.linalg.norm(G.D, 2)) if G.D.size else 0.0
        return HinfNorm(g, g, None)
    dico = "D" if G.dt is not None else "C"
    failures: list[str] = []
    uncertified: HinfNorm | None = None
    for tol in AB13DD_TOLS:
        try:
            gpeak, fpeak = slycot.ab13dd(
                dico, "I", "S", "D", n, m, p, G.A, np.eye(n), G.B, G.C, G.D, tol
            )
        except Exception as exc:  # slycot raises its own error hierarchy
            failures.append(f"AB13DD(tol={tol:g}) failed: {exc}")
            continue
        g, f = float(gpeak), float(fpeak)
        if G.dt is not None:
            omega_peak: float | None = f / G.dt
        else:
            omega_peak = f if np.isfinite(f) and f < 1e300 else None
        if not verify:
            return HinfNorm(g, g * (1.0 + 2.0 * tol), omega_peak, False, "not verified")
        if g <= 1e4 * _rounding_floor(G):
            # A norm at rounding level (e.g. δν(G, G) through a non-minimal
            # realization): direct evaluation and the Hamiltonian test are
            # noise there; the Hankel bound ‖G‖∞ ≤ ‖D‖ + 2Σσᵢ still holds.
            return HinfNorm(g, max(g, _hankel_upper(G)), omega_peak, True, "Hankel bound")
        problem = _verify_peak(G, g, omega_peak)
        if problem is not None:
            failures.append(f"AB13DD(tol={tol:g}) → {g:.12g}: {problem}")
            continue
        floor = _rounding_floor(G)
        for r in HAM_RTOLS:
            upper = max(g * (1.0 + max(r, 2.0 * tol)), floor)
            if not _hamiltonian_has_imaginary_eig(G, upper):
                return HinfNorm(g, upper, omega_peak)
        failures.append(
            f"AB13DD(tol={tol:g}) → {g:.12g}: no Hamiltonian certificate "
            f"up to {g * (1 + HAM_RTOLS[-1]):.12g}"
        )
        if uncertified is None:
            uncertified = HinfNorm(g, np.inf, omega_peak, False, failures[-1])
    if uncertified is not None:
        return uncertified
    # one line: SLICOT's messages span several
    raise NumericalError("H∞ norm could not be verified: " + " ".join("; ".join(failures).split()))


def _hankel_upper(G: StateSpace) -> float:
    """‖G‖∞ ≤ σ̄(D) + 2 Σ σᵢ(Hankel), from the controllability/observability Gramians."""
    import scipy.linalg as sla

    if G.dt is None:
        Wc = sla.solve_continuous_lyapunov(G.A, -G.B @ G.B.T)
        Wo = sla.solve_continuous_lyapunov(G.A.T, -G.C.T @ G.C)
    else:
        Wc = sla.solve_discrete_lyapunov(G.A, G.B @ G.B.T)
        Wo = sla.solve_discrete_lyapunov(G.A.T, G.C.T @ G.C)
    hsv = np.sqrt(np.abs(np.linalg.eigvals(Wc @ Wo)))
    return float(np.linalg.norm(G.D, 2) + 2.0 * np.sum(hsv))


def _rounding_floor(G: StateSpace) -> float:
    """Gains below this are rounding noise for G's realization (e.g. δν(G, G)).

    The typical gain ‖B‖‖C‖/‖A‖ + ‖D‖ times 1e-10: a norm this small cannot
    be certified more tightly than that in floating point.
    """
    if G.n_states == 0:
        return 1e-10 * float(np.linalg.norm(G.D, 2))
    nA = max(float(np.linalg.norm(G.A, 2)), 1e-300)
    typical = float(np.linalg.norm(G.B, 2) * np.linalg.norm(G.C, 2)) / nA
    return 1e-10 * (typical + float(np.linalg.norm(G.D, 2)))


def _verify_peak(G: StateSpace, gpeak: float, omega_peak: float | None) -> str | None:
    """Direct evaluation must reproduce the peak and never exceed it."""
    slack = VERIFY_RTOL * max(gpeak, 1e-300) + 1e-14
    if omega_peak is None:
        at_peak = float(np.linalg.norm(G.D, 2))
    else:
        at_peak = float(sigma_max(G, np.array([omega_peak]))[0])
    if abs(at_peak - gpeak) > slack:
        return f"σ̄ at the reported peak is {at_peak:.12g}"
    grid = default_grid([G], 200)
    gmax = float(np.max(sigma_max(G, grid)))
    if gmax > gpeak + slack:
        return f"σ̄ on the grid reaches {gmax:.12g}"
    return None


def _hamiltonian_has_imaginary_eig(G: StateSpace, gamma: float) -> bool:
    """Bruinsma–Steinbuch level test: does σ̄(G(jω)) = γ for some ω?

    For γ > σ̄(D), σ̄(G(jω)) = γ iff jω is an eigenvalue of
        H = [[A − B R⁻¹DᵀC, −γ B R⁻¹Bᵀ], [γ CᵀS⁻¹C, −Aᵀ + CᵀD R⁻¹Bᵀ]],
    R = DᵀD − γ²I, S = DDᵀ − γ²I.  Discrete systems are mapped by the
    bilinear transform, which preserves boundary values.  Eigenvalues
    within a generous band of the axis count as imaginary (safe side).
    """
    from .coprime import bilinear_to_continuous

    Gc = bilinear_to_continuous(G) if G.dt is not None else G
    A, B, C, D = Gc.A, Gc.B, Gc.C, Gc.D
    if np.linalg.norm(D, 2) >= gamma:
        return True
    R = D.T @ D - gamma**2 * np.eye(D.shape[1])
    S = D @ D.T - gamma**2 * np.eye(D.shape[0])
    RiB = np.linalg.solve(R, B.T)
    H = np.block(
        [
            [A - B @ np.linalg.solve(R, D.T @ C), -gamma * B @ RiB],
            [gamma * C.T @ np.linalg.solve(S, C), -A.T + C.T @ D @ RiB],
        ]
    )
    ev = np.linalg.eigvals(H)
    # numerically on the axis: relative to |λ|, plus the eigenvalue error
    # scale eps·‖H‖ (‖H‖ grows like 1/(γ² − σ̄(D)²) near a peak at ω = ∞)
    band = 1e-7 * np.abs(ev) + 1e3 * np.finfo(float).eps * np.linalg.norm(H, 1)
    return bool(np.any(np.abs(ev.real) <= band))


def _imaginary_crossings(G: StateSpace, gamma: float) -> tuple[bool, FloatArray]:
    """Frequencies ν ≥ 0 (continuous time) where σ̄(G(jν)) = γ, from the Hamiltonian.

    The equivalence holds whenever γ is not a singular value of D (R and S
    invertible), also below σ̄(D).  Returns (reliable, crossings);
    ``reliable`` is False when γ is too close to a singular value of D.
    """
    A, B, C, D = G.A, G.B, G.C, G.D
    sv = np.linalg.svd(D, compute_uv=False)
    if sv.size and np.min(np.abs(sv - gamma)) <= 1e-8 * gamma:
        return False, np.zeros(0)
    R = D.T @ D - gamma**2 * np.eye(D.shape[1])
    S = D @ D.T - gamma**2 * np.eye(D.shape[0])
    try:
        RiB = np.linalg.solve(R, B.T)
        H = np.block(
            [
                [A - B @ np.linalg.solve(R, D.T @ C), -gamma * B @ RiB],
                [gamma * C.T @ np.linalg.solve(S, C), -A.T + C.T @ D @ RiB],
            ]
        )
    except np.linalg.LinAlgError:
        return False, np.zeros(0)
    ev = np.linalg.eigvals(H)
    band = 1e-7 * np.abs(ev) + 1e3 * np.finfo(float).eps * np.linalg.norm(H, 1)
    on_axis = ev[np.abs(ev.real) <= band]
    return True, np.unique(np.abs(on_axis.imag))


def band_sup(
    G: StateSpace, lo: float, hi: float, *, rtol: float = 1e-6, max_iter: int = 60
) -> float:
    """Certified upper bound on sup σ̄(G(jω)) over ω ∈ [lo, hi] (rad/s; hi may be inf).

    A band-limited Bruinsma–Steinbuch iteration (AB13DD has no band
    option, hence hand-written): the level γ is raised to the largest σ̄ at
    the midpoints between level crossings inside the band until the
    Hamiltonian at γ·(1 + rtol) has no crossing inside the band and σ̄ at
    the band edges is below it.  Discrete systems are mapped by the
    bilinear transform (ν = tan(ω·dt/2)).  Raises NumericalError if it does
    not converge; never returns a value below a computed σ̄ in the band.

    Parameters
    ----------
    G : StateSpace
        A stable system G, continuous or discrete.
    lo, hi : float
        The band [lo, hi] in rad/s, lo ≤ hi; ``hi`` may be ``inf`` (in discrete time it is
        capped at the Nyquist frequency π/dt).
    rtol : float, optional
        Relative slack of the certified level γ·(1 + rtol) above the largest σ̄ found
        (default 1e-6).
    max_iter : int, optional
        Maximum number of level raises (default 60).

    Returns
    -------
    float
        An upper bound of sup σ̄(G) over the band.

    Raises
    ------
    NumericalError
        If G is not stable or the iteration does not converge within ``max_iter`` steps.
    ValueError
        If the band is empty (lo > hi).
    """
    from .coprime import bilinear_to_continuous

    if not stability(G.A, G.dt).stable:
        raise NumericalError("band_sup needs a stable system")
    if G.dt is not None:
        nyq = np.pi / G.dt
        hi = min(hi, nyq)
        Gc = bilinear_to_continuous(G)
        a, b = np.tan(lo * G.dt / 2), (np.inf if hi >= nyq else np.tan(hi * G.dt / 2))
    else:
        Gc, a, b = G, lo, hi
    if not a <= b:
        raise ValueError(f"empty band [{lo}, {hi}]")

    def smax(nu: FloatArray) -> FloatArray:
        vals = sigma_max(Gc, np.where(np.isinf(nu), 0.0, nu))
        if np.any(np.isinf(nu)):
            vals = np.where(np.isinf(nu), float(np.linalg.norm(Gc.D, 2)), vals)
        return vals

    probe = np.array([a, b]) if np.isfinite(b) else np.array([a, np.inf])
    inner_hi = b if np.isfinite(b) else max(10.0 * max(a, 1.0), 1e6)
    probe = np.concatenate([probe, np.linspace(a, inner_hi, 9)[1:-1]])
    gamma = float(np.max(smax(probe)))
    if gamma <= 1e4 * _rounding_floor(Gc):
        # rounding-level gains (e.g. κ between identical controllers): the
        # level test is noise; the Hankel bound holds on every band
        return max(gamma, _hankel_upper(Gc) if Gc.n_states else float(np.linalg.norm(Gc.D, 2)))
    for _ in range(max_iter):
        level = max(gamma * (1.0 + rtol), _rounding_floor(Gc), 1e-300)
        ok, cross = _imaginary_crossings(Gc, level)
        if not ok:  # level at a singular value of D: test slightly above it
            gamma = gamma * (1.0 + 10 * rtol)
            continue
        inside = cross[(cross >= a) & (cross <= b)]
        if inside.size == 0:
            return level
        pts = np.unique(np.concatenate([[a], inside, [b] if np.isfinite(b) else []]))
        mids = (pts[:-1] + pts[1:]) / 2 if pts.size > 1 else pts
        if not np.isfinite(b):
            mids = np.concatenate([mids, [pts[-1] * 2 + 1.0]])
        new = float(np.max(smax(np.concatenate([mids, inside]))))
        if new <= gamma * (1.0 + rtol / 10):
            # crossings without a higher value: numerically tangent; step up
            gamma = gamma * (1.0 + 10 * rtol)
        else:
            gamma = new
    raise NumericalError(f"band_sup did not converge on [{lo}, {hi}]")
