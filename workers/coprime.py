"""Normalized coprime factorizations (graph symbols), docs/design.md §2.2.1.

For G = (A, B, C, D) the normalized right graph symbol is the stable inner
system Γ = [N; M] with G = N M⁻¹ and Γ~Γ = I.  With R = I + DᵀD:

continuous:  X solves AᵀX + XA − (XB + CᵀD) R⁻¹ (BᵀX + DᵀC) + CᵀC = 0,
             F = −R⁻¹(BᵀX + DᵀC),  Γ = (A + BF, B R^{-1/2}, [C + DF; F], [D; I] R^{-1/2});
discrete:    X solves the DARE with the same Q = CᵀC, S = CᵀD, R,
             H = R + BᵀXB,  F = −H⁻¹(BᵀXA + DᵀC),
             Γ = (A + BF, B H^{-1/2}, [C + DF; F], [D; I] H^{-1/2}).

The left symbol Γ̃ = [−M̃, Ñ] (G = M̃⁻¹Ñ, Γ̃Γ̃~ = I) is obtained from the
right symbol of Gᵀ.  Both are finite on the boundary even where G has poles
on it (integrators), which is why all pointwise quantities use them.
"""

from __future__ import annotations

import numpy as np

from .hinf import NumericalError, stability
from .lti import FloatArray, StateSpace, transpose


def _inv_sqrt_spd(R: FloatArray) -> FloatArray:
    w, V = np.linalg.eigh(R)
    return np.asarray((V / np.sqrt(w)) @ V.T, dtype=float)


def _are(
    A: FloatArray,
    B: FloatArray,
    Q: FloatArray,
    R: FloatArray,
    S: FloatArray,
    discrete: bool,
    slicot: bool = True,
) -> FloatArray:
    """The stabilizing solution X of the CARE / DARE of the module docstring.

    SLICOT's SB02OD (slycot) first: the same deflating-subspace method as scipy's
    solvers, about 35× faster on the small systems of a controller set (16 µs against
    580 µs for a first-order discrete one), which dominates a large SISO table's
    per-controller cost.  Where SLICOT refuses (e.g. hidden modes on the boundary), or with
    ``slicot=False``, scipy decides, raising as the caller expects."""
    import slycot
    from slycot.exceptions import SlycotError

    n, m = B.shape
    if slicot:
        try:
            X = slycot.sb02od(n, m, A, B, Q, R, "D" if discrete else "C", L=S, fact="N")[0]
            if np.all(np.isfinite(X)):
                return np.asarray(0.5 * (X + X.T), dtype=float)
        except (SlycotError, ValueError, ArithmeticError):
            pass
    import scipy.linalg as sla  # only here: `ccert gaps` on first-order sets never needs it

    solve = sla.solve_discrete_are if discrete else sla.solve_continuous_are
    return np.asarray(solve(A, B, Q, R, s=S), dtype=float)


def _riccati_feedback(G: StateSpace, slicot: bool = True) -> tuple[FloatArray, FloatArray]:
    """(F, R^{-1/2}) or (F, H^{-1/2}) of the normalized factorization."""
    A, B, C, D = G.A, G.B, G.C, G.D
    m = G.n_inputs
    R = np.eye(m) + D.T @ D
    Q = C.T @ C
    S = C.T @ D
    if G.dt is None:
        X = _are(A, B, Q, R, S, discrete=False, slicot=slicot)
        F = -np.linalg.solve(R, B.T @ X + D.T @ C)
        return np.asarray(F, dtype=float), _inv_sqrt_spd(R)
    X = _are(A, B, Q, R, S, discrete=True, slicot=slicot)
    H = R + B.T @ X @ B
    F = -np.linalg.solve(H, B.T @ X @ A + D.T @ C)
    return np.asarray(F, dtype=float), _inv_sqrt_spd(H)


def _minimal(G: StateSpace) -> StateSpace:
    import control  # deferred: python-control is only needed for this fallback

    sys = control.ss(G.A, G.B, G.C, G.D, 0 if G.dt is None else G.dt)
    r = control.minreal(sys, verbose=False)
    return StateSpace(
        np.asarray(r.A, float).reshape(r.nstates, r.nstates),
        np.asarray(r.B, float).reshape(r.nstates, G.n_inputs),
        np.asarray(r.C, float).reshape(G.n_outputs, r.nstates),
        np.asarray(r.D, float).reshape(G.n_outputs, G.n_inputs),
        G.dt,
        G.name,
    )


def right_graph_symbol(G: StateSpace) -> StateSpace:
    """Γ = [N; M]: stable, inner, (p+m)×m, with G = N M⁻¹.

    The normalized right coprime factorization of G from the Riccati equations of the module
    docstring; a realization with hidden boundary modes is reduced to a minimal one first.

    Parameters
    ----------
    G : StateSpace
        The system G = (A, B, C, D) with p outputs and m inputs, continuous or discrete.

    Returns
    -------
    StateSpace
        Γ = [N; M], with p + m outputs (N above M) and m inputs, on G's time base.

    Raises
    ------
    NumericalError
        If G has modes on the stability boundary that are uncontrollable or unobservable
        (no normalized coprime factorization), or if the Riccati solution does not give a
        stable A + BF.
    """
    p, m = G.n_outputs, G.n_inputs
    if G.n_states == 0:
        R = np.eye(m) + G.D.T @ G.D
        Dg = np.vstack([G.D, np.eye(m)]) @ _inv_sqrt_spd(R)
        return StateSpace(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((p + m, 0)), Dg, G.dt)
    try:
        F, Rh = _riccati_feedback(G)
    except (np.linalg.LinAlgError, ValueError):
        # A realization with hidden boundary modes (e.g. an unobservable
        # integrator) has no stabilizing Riccati solution; its minimal
        # realization has the same graph.
        Gm = _minimal(G)
        if Gm.n_states == G.n_states:
            raise NumericalError(
                "no normalized coprime factorization: the system has modes on the "
                "stability boundary that are uncontrollable or unobservable"
            ) from None
        return right_graph_symbol(Gm)
    Af = G.A + G.B @ F
    if not stability(Af, G.dt).stable:
        # SLICOT's solution not stabilizing to the certified test: scipy's, before giving up
        try:
            F, Rh = _riccati_feedback(G, slicot=False)
        except (np.linalg.LinAlgError, ValueError):
            F = np.full_like(F, np.nan)
        Af = G.A + G.B @ F
        if not np.all(np.isfinite(Af)) or not stability(Af, G.dt).stable:
            raise NumericalError("normalized coprime factorization is not stable (Riccati failed)")
    Bf = G.B @ Rh
    Cf = np.vstack([G.C + G.D @ F, F])
    Df = np.vstack([G.D, np.eye(m)]) @ Rh
    return StateSpace(Af, Bf, Cf, Df, G.dt)


def left_graph_symbol(G: StateSpace) -> StateSpace:
    """Γ̃ = [−M̃, Ñ]: stable, co-inner, p×(p+m), with Γ̃ Γ = 0 for G's right symbol.

    Obtained from the right graph symbol of Gᵀ.

    Parameters
    ----------
    G : StateSpace
        The system G with p outputs and m inputs, continuous or discrete.

    Returns
    -------
    StateSpace
        Γ̃ = [−M̃, Ñ], with p outputs and p + m inputs (−M̃ on the first p), on G's time base.

    Raises
    ------
    NumericalError
        As :func:`right_graph_symbol`, for Gᵀ.
    """
    m = G.n_inputs
    Gd = right_graph_symbol(transpose(G))  # [N_d; M_d], rows: m then p
    Gt = transpose(Gd)  # columns: Ñ (m) then M̃ (p)
    B = np.hstack([-Gt.B[:, m:], Gt.B[:, :m]])
    D = np.hstack([-Gt.D[:, m:], Gt.D[:, :m]])
    return StateSpace(Gt.A, B, Gt.C, D, G.dt)


def bilinear_to_continuous(G: StateSpace) -> StateSpace:
    """G_c(s) = G((1 + s)/(1 − s)): maps the unit disc onto the left half-plane.

    Needs no eigenvalue of A at z = −1; graph symbols are stable, so this
    always holds for them.  Values on the boundary are preserved
    (G_c(jν) = G(e^{jθ}) with ν = tan(θ/2)), hence H∞ norms and winding
    numbers are too.

    Parameters
    ----------
    G : StateSpace
        A discrete-time system G(z) (its ``dt`` is not used) with no eigenvalue of A at −1.

    Returns
    -------
    StateSpace
        The continuous-time system G_c(s) (``dt`` is ``None``), with G's state dimension.
    """
    n = G.n_states
    if n == 0:
        return StateSpace(G.A, G.B, G.C, G.D, None)
    Api = G.A + np.eye(n)
    Ac = np.linalg.solve(Api, G.A - np.eye(n))
    Bc = np.sqrt(2.0) * np.linalg.solve(Api, G.B)
    Cc = np.sqrt(2.0) * np.linalg.solve(Api.T, G.C.T).T
    Dc = G.D - G.C @ np.linalg.solve(Api, G.B)
    return StateSpace(np.asarray(Ac, dtype=np.float64), Bc, Cc, Dc, None)
