"""Simultaneous scaling of b(P̂, C_i) and the ν-gap at one frequency, Park §3.3–3.4.

At ω_n, with T = T(P̂, C_i)(jω_n), C_i = C_i(jω_n), C_j = C_j(jω_n),
X_i = Y_i⁻¹ = W_iW_i*, X_o = Y_o⁻¹ = W_o*W_o:

    φ(Y_i, X_o, γ1) = γ1² diag(X_o, Y_i) − T* diag(X_o, Y_i) T                 Park (3.9)
    ψ(X_i, Y_i, X_o, Y_o, γ2) =
        [[γ2²(X_i + C_j Y_o C_j*), C_j − C_i], [(C_j − C_i)*, X_o + C_i* Y_i C_i]]   (3.10)

φ ≻ 0 with consistent W means b(W_oP̂W_i, W_i⁻¹C_iW_o⁻¹)(ω_n) > 1/γ1 (Thm 3.2.1),
ψ ≻ 0 with consistent W means κ(W_i⁻¹C_iW_o⁻¹, W_i⁻¹C_jW_o⁻¹)(ω_n) < γ2
(Thm 3.3.1, by the Schur complement (3.15)–(3.16) of (3.14)).  The coupling
X = Y⁻¹ is relaxed to [[X, I], [I, Y]] ≻ 0 (3.17) and driven back by the
XY-centring algorithm of §3.4.1 (Iwasaki & Skelton 1995); Thm 3.4.1 lets
either the X branch (W from X_i, X_o) or the Y branch (W from Y_i, Y_o)
supply the scaling.

``simultaneous_scaling_park`` is Park's algorithm (Steps 1–5) as published;
``simultaneous_scaling_local`` is a local method that maximizes the
certified quantity arcsin b − arcsin κ directly over Hermitian W (started
from Park's result among others).  Both report only directly evaluated
values; the scaled WNC (Step 4) is checked with ``scaled_loop.scaled_wnc``.

Notes on the thesis text: the definition of the analytic centre before the
algorithm writes X_o^{1/2}Y_oX_o^{1/2} in the X-step, which is not linear in
the variable X_o; Step 3's Y_o^{1/2}X_oY_o^{1/2} (⇔ Y_o⁻¹ ≺ X_o ≺ βY_o⁻¹) is
used.  Step 5's tests γ_{k+1} − γ_k < ε are read as |γ_{k+1} − γ_k| < ε.
§3.5 states the unscaled implied bound as 0.0088 in the text and 0.0105 in
Table 3.1; sin(arcsin 0.5495 − arcsin 0.5407) = 0.0106.

One concept, one module (about 680 lines with its numpydoc): Park's simultaneous
scaling of a controller pair (§3.3), its alternation and its verification.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import cvxpy as _cvxpy
import numpy as np
import scipy.optimize as sopt

from .coprime import right_graph_symbol
from .lti import ComplexArray, FloatArray, StateSpace, freqresp
from .nugap import WncResult, kappa_from_bases
from .scaled_loop import (
    ScalingError,
    closed_loop_response,
    hermitian_part,
    hermitian_power,
    scaled_b_from_response,
    scaled_kappa_point,
    scaled_wnc,
    weights_from_x,
    weights_from_y,
)
from .scaling import (
    DEFAULT_SOLVER,
    VERIFY_RTOL,
    gamma_of_M,
)

# cvxpy's re-exported names are not visible to mypy; use it untyped.
cp: Any = _cvxpy


def implied_margin(b: float, kappa: float) -> float:
    """sin(arcsin b − arcsin κ) if b > κ, else 0: the bound on b(P̂, C_j) (Park (2.16), (3.20)).

    Parameters
    ----------
    b : float
        b(P̂, C_i) (or its pointwise value at ω); values above 1 are taken as 1.
    kappa : float
        κ(C_i, C_j) (or δν), clipped to [0, 1].

    Returns
    -------
    float
        The implied lower bound on b(P̂, C_j), in [0, 1].
    """
    if not b > kappa:
        return 0.0
    return math.sin(math.asin(min(1.0, b)) - math.asin(min(1.0, max(0.0, kappa))))


@dataclass(frozen=True)
class SimultaneousResult:
    """A simultaneous scaling at ω with both bounds, verified directly.

    ``b_claimed`` = 1/γ1 and ``nugap_claimed`` = γ2 are the algorithm's
    claims for the returned branch; ``b`` and ``nugap`` are the directly
    evaluated scaled b(P̂, C_i)(ω) and κ(C_i, C_j)(ω) with the returned W
    (pointwise values, as in Park Table 3.1); ``implied_b`` is the resulting
    lower bound on b(P̂, C_j)(ω).  ``consistent``: the evaluation confirms
    both claims (b ≥ 1/γ1, κ ≤ γ2, to VERIFY_RTOL).  A result with a WNC
    that does not hold is not usable for certification (``usable``).
    """

    mode: str
    method: str
    omega: float
    W_i: ComplexArray
    W_o: ComplexArray
    branch: str
    b_claimed: float
    nugap_claimed: float
    b: float
    nugap: float
    implied_b: float
    b_unscaled: float
    nugap_unscaled: float
    implied_b_unscaled: float
    wnc: WncResult
    solver: str
    status: str
    consistent: bool
    iterations: int
    solve_time: float
    history: tuple[tuple[float, float, float, float], ...] = ()
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def usable(self) -> bool:
        return self.wnc.holds and self.consistent


@dataclass(frozen=True)
class _Point:
    """Frequency-response data at ω_n (graph responses Γ(jω_n) of the normalized symbols)."""

    T: ComplexArray
    Ci: ComplexArray
    Cj: ComplexArray
    Gi: ComplexArray
    Gj: ComplexArray
    p: int
    m: int


def _point(P: StateSpace, C_i: StateSpace, C_j: StateSpace, omega: float) -> _Point:
    w = np.array([float(omega)])
    T = closed_loop_response(P, C_i, w)[0]
    try:
        Ci = freqresp(C_i, w)[0]
        Cj = freqresp(C_j, w)[0]
    except np.linalg.LinAlgError:
        raise ScalingError(
            f"a controller has a pole at ω = {omega:g}: (3.10) is not "
            "defined there; choose another frequency"
        ) from None
    if not (np.all(np.isfinite(Ci)) and np.all(np.isfinite(Cj))):
        raise ScalingError(f"controller response is not finite at ω = {omega:g}")
    Gi = freqresp(right_graph_symbol(C_i), w)[0]
    Gj = freqresp(right_graph_symbol(C_j), w)[0]
    return _Point(T, Ci, Cj, Gi, Gj, P.n_outputs, P.n_inputs)


def omega_phi(pt: _Point, X_o: ComplexArray, Y_i: ComplexArray) -> float:
    """Ω_φ = min{γ1 : φ(Y_i, X_o, γ1) ⪰ 0} = σ̄(M^{1/2}TM^{-1/2}), M = diag(X_o, Y_i).

    Parameters
    ----------
    pt : _Point
        The responses at ω_n (T(P̂, C_i), C_i, C_j and their graph responses).
    X_o : ComplexArray
        (p, p) Hermitian positive definite, X_o.
    Y_i : ComplexArray
        (m, m) Hermitian positive definite, Y_i.

    Returns
    -------
    float
        Ω_φ.

    Raises
    ------
    ScalingError
        If diag(X_o, Y_i) is not positive definite.
    """
    M = np.zeros((pt.p + pt.m,) * 2, dtype=complex)
    M[: pt.p, : pt.p] = X_o
    M[pt.p :, pt.p :] = Y_i
    return gamma_of_M(pt.T[None], M)


def omega_psi(
    pt: _Point, X_i: ComplexArray, Y_i: ComplexArray, X_o: ComplexArray, Y_o: ComplexArray
) -> float:
    """Ω_ψ = min{γ2 : ψ ⪰ 0} = σ̄(A^{-1/2} ΔC B^{-1/2}), Park (3.15)–(3.16).

    A = X_i + C_jY_oC_j*, B = X_o + C_i*Y_iC_i, ΔC = C_j − C_i.

    Parameters
    ----------
    pt : _Point
        The responses at ω_n (T(P̂, C_i), C_i, C_j and their graph responses).
    X_i, Y_i : ComplexArray
        (m, m) Hermitian positive definite, X_i and Y_i.
    X_o, Y_o : ComplexArray
        (p, p) Hermitian positive definite, X_o and Y_o.

    Returns
    -------
    float
        Ω_ψ.

    Raises
    ------
    ScalingError
        If A or B is not positive definite.
    """
    A = X_i + pt.Cj @ Y_o @ pt.Cj.conj().T
    B = X_o + pt.Ci.conj().T @ Y_i @ pt.Ci
    dC = pt.Cj - pt.Ci
    S = (
        hermitian_power(A, -0.5, what="X_i + C_j Y_o C_j*")
        @ dC
        @ hermitian_power(B, -0.5, what="X_o + C_i* Y_i C_i")
    )
    return float(np.linalg.norm(S, 2))


def _phi_expr(pt: _Point, g1: float, X_o: Any, Y_i: Any) -> Any:
    p, m = pt.p, pt.m
    Mx = cp.bmat([[X_o, np.zeros((p, m))], [np.zeros((m, p)), Y_i]])
    E = g1 * g1 * Mx - pt.T.conj().T @ Mx @ pt.T
    return 0.5 * (E + E.H)


def _psi_expr(pt: _Point, g2: float, X_i: Any, Y_i: Any, X_o: Any, Y_o: Any) -> Any:
    dC = pt.Cj - pt.Ci
    E = cp.bmat(
        [
            [g2 * g2 * (X_i + pt.Cj @ Y_o @ pt.Cj.conj().T), dC],
            [dC.conj().T, X_o + pt.Ci.conj().T @ Y_i @ pt.Ci],
        ]
    )
    return 0.5 * (E + E.H)


def _hlogdet(E: Any) -> Any:
    return cp.log_det(0.5 * (E + E.H))


def _const(X: ComplexArray) -> Any:
    return cp.Constant(hermitian_part(X))


def _analytic_centre(
    pt: _Point,
    fixed_i: ComplexArray,
    fixed_o: ComplexArray,
    g1: float,
    g2: float,
    alpha: float,
    beta: float,
    which: str,
    solver: str,
) -> tuple[ComplexArray, ComplexArray]:
    """Step 3: the analytic centre over (X_i, X_o) with Y fixed ('X'), or over (Y_i, Y_o)."""
    p, m = pt.p, pt.m
    Vi = cp.Variable((m, m), hermitian=True)
    Vo = cp.Variable((p, p), hermitian=True)
    Fi_inv = np.asarray(np.linalg.inv(fixed_i), dtype=complex)
    Fo_inv = np.asarray(np.linalg.inv(fixed_o), dtype=complex)
    aFi = np.asarray(alpha * Fi_inv, dtype=complex)
    bFo = np.asarray(beta * Fo_inv, dtype=complex)
    terms = [
        _hlogdet(Vi - _const(Fi_inv)),
        _hlogdet(_const(aFi) - Vi),
        _hlogdet(Vo - _const(Fo_inv)),
        _hlogdet(_const(bFo) - Vo),
    ]
    if which == "X":  # variables X_i, X_o; fixed Y_i, Y_o
        terms.append(cp.log_det(_phi_expr(pt, g1, Vo, _const(fixed_i))))
        terms.append(cp.log_det(_psi_expr(pt, g2, Vi, _const(fixed_i), Vo, _const(fixed_o))))
    else:  # variables Y_i, Y_o; fixed X_i, X_o
        terms.append(cp.log_det(_phi_expr(pt, g1, _const(fixed_o), Vi)))
        terms.append(cp.log_det(_psi_expr(pt, g2, _const(fixed_i), Vi, _const(fixed_o), Vo)))
    prob = cp.Problem(cp.Maximize(cp.sum(cp.hstack(terms))))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=solver, warm_start=False)
    except cp.error.SolverError as exc:
        raise ScalingError(f"analytic centre ({which} step) failed: {exc}") from None
    if prob.status not in ("optimal", "optimal_inaccurate") or Vi.value is None:
        raise ScalingError(f"analytic centre ({which} step): solver status {prob.status}")
    return (
        hermitian_part(np.asarray(Vi.value, dtype=complex)),
        hermitian_part(np.asarray(Vo.value, dtype=complex)),
    )


def _evaluate(
    P: StateSpace,
    C_i: StateSpace,
    C_j: StateSpace,
    omega: float,
    pt: _Point,
    W_i: ComplexArray,
    W_o: ComplexArray,
) -> tuple[float, float]:
    """Directly evaluated scaled b(P̂, C_i)(ω) and κ(C_i, C_j)(ω) (as scaled_kappa_point)."""
    b = scaled_b_from_response(pt.T, W_i, W_o, pt.p)
    S = np.zeros((pt.m + pt.p,) * 2, dtype=complex)
    S[: pt.m, : pt.m] = np.linalg.inv(W_i)
    S[pt.m :, pt.m :] = W_o
    Qi, _ = np.linalg.qr(S @ pt.Gi)
    Qj, _ = np.linalg.qr(S @ pt.Gj)
    k = float(kappa_from_bases(Qi[None], Qj[None])[0])
    return b, k


def _lam_max(X: ComplexArray, Y: ComplexArray) -> float:
    return float(np.max(np.real(np.linalg.eigvals(X @ Y))))


def simultaneous_scaling_park(
    P: StateSpace,
    C_i: StateSpace,
    C_j: StateSpace,
    omega: float,
    *,
    theta_lambda: float = 0.3,
    theta_gamma: float = 0.7,
    alpha0: float = 1.5,
    beta0: float = 1.5,
    gamma1_0: float | None = None,
    gamma2_0: float | None = None,
    eps: float = 1e-4,
    max_iter: int = 60,
    max_retries: int = 5,
    solver: str = DEFAULT_SOLVER,
) -> SimultaneousResult:
    """Park's XY-centring algorithm for simultaneous scaling (§3.4.1, Thm 3.4.1).

    Defaults are Park's §3.5.2 choices: θ_λ = 0.3, θ_γ = 0.7, γ1 = √2/b,
    γ2 = √10·κ (unscaled, at ω), X = Y = I, α = β = 1.5.  At every iteration
    the X and the Y branch are evaluated directly (b, κ and the scaled WNC,
    Step 4); the returned scaling is the valid branch with the best implied
    bound sin(arcsin b − arcsin κ) seen, and ``branch`` says which.  When an
    analytic-centre solve fails numerically, α, β and γ are relaxed slightly
    and the step retried (at most ``max_retries`` times; not in the thesis).

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C_i, C_j : StateSpace
        The two controllers, m×p, with (P̂, C_i) internally stable.
    omega : float
        ω_n in rad/s (not a pole of C_i or C_j).
    theta_lambda : float, optional
        θ_λ, the update weight of α and β (default 0.3).
    theta_gamma : float, optional
        θ_γ, the update weight of γ1 and γ2 (default 0.7).
    alpha0, beta0 : float, optional
        The initial α and β (default 1.5).
    gamma1_0 : float or None, optional
        The initial γ1 (default ``None``: √2/b).
    gamma2_0 : float or None, optional
        The initial γ2 (default ``None``: √10·κ).
    eps : float, optional
        ε of the stopping test of Step 5 (default 1e-4).
    max_iter : int, optional
        Maximum number of iterations (default 60).
    max_retries : int, optional
        Maximum number of relaxed retries after a failed solve (default 5).
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").

    Returns
    -------
    SimultaneousResult
        W_i, W_o of the best valid branch, the claims 1/γ1 and γ2, the directly evaluated
        b(P̂, C_i)(ω) and κ(C_i, C_j)(ω), the implied bound, the unscaled values, the scaled
        WNC and the iteration history.

    Raises
    ------
    ScalingError
        If the loop or the controllers' responses are not usable at ω, or no branch
        satisfies Step 4 (both bounds and the scaled WNC).
    """
    t0 = time.perf_counter()
    pt = _point(P, C_i, C_j, omega)
    p, m = pt.p, pt.m
    b0 = scaled_b_from_response(pt.T, None, None, p)
    k0 = scaled_kappa_point(C_i, C_j, omega)
    g1 = gamma1_0 if gamma1_0 is not None else math.sqrt(2.0) / b0
    g2 = gamma2_0 if gamma2_0 is not None else math.sqrt(10.0) * k0
    Xi, Yi = np.eye(m, dtype=complex), np.eye(m, dtype=complex)
    Xo, Yo = np.eye(p, dtype=complex), np.eye(p, dtype=complex)
    alpha, beta = alpha0, beta0
    best: (
        tuple[float, str, ComplexArray, ComplexArray, float, float, float, float, WncResult] | None
    ) = None
    history: list[tuple[float, float, float, float]] = [(g1, g2, alpha, beta)]
    status = "max_iter"
    it = 0
    retries = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        try:
            Xi_n, Xo_n = _analytic_centre(pt, Yi, Yo, g1, g2, alpha, beta, "X", solver)
            Yi_n, Yo_n = _analytic_centre(pt, Xi_n, Xo_n, g1, g2, alpha, beta, "Y", solver)
        except ScalingError as exc:
            # numerical failure on a thin feasible set: widen it a little and
            # retry (a deviation from the published algorithm, recorded)
            retries += 1
            if retries > max_retries:
                status = f"stopped after {retries - 1} retries: {exc}"
                break
            alpha, beta = 1 + 1.5 * (alpha - 1), 1 + 1.5 * (beta - 1)
            g1, g2 = g1 * 1.01, g2 * 1.01
            history.append((g1, g2, alpha, beta))
            continue
        Xi, Xo = Xi_n, Xo_n
        valid_any = False
        for name, ws in (("X", (Xi, Xo)), ("Y", (Yi_n, Yo_n))):
            try:
                W_i, W_o = weights_from_x(*ws) if name == "X" else weights_from_y(*ws)
            except ScalingError:
                continue
            b, k = _evaluate(P, C_i, C_j, omega, pt, W_i, W_o)
            if not (b > 1.0 / g1 and k < g2):
                continue
            w = scaled_wnc(C_i, C_j, W_i=W_i, W_o=W_o)
            if not w.holds:
                continue
            valid_any = True
            f = implied_margin(b, k)
            if best is None or f > best[0]:
                best = (f, name, W_i, W_o, b, k, 1.0 / g1, g2, w)
        g1_old, g2_old = g1, g2
        if valid_any:
            g1 = (1 - theta_gamma) * omega_phi(pt, Xo, Yi_n) + theta_gamma * g1
            g2 = (1 - theta_gamma) * omega_psi(pt, Xi, Yi_n, Xo, Yo_n) + theta_gamma * g2
        else:
            alpha = (1 - theta_lambda) * _lam_max(Xi, Yi_n) + theta_lambda * alpha
            beta = (1 - theta_lambda) * _lam_max(Xo, Yo_n) + theta_lambda * beta
        Yi, Yo = Yi_n, Yo_n
        history.append((g1, g2, alpha, beta))
        if alpha - 1 < eps and beta - 1 < eps and abs(g1 - g1_old) < eps and abs(g2 - g2_old) < eps:
            status = "converged"
            break
    if best is None:
        raise ScalingError(
            "simultaneous scaling found no branch satisfying Step 4 "
            "(both bounds and the scaled WNC)"
        )
    f, name, W_i, W_o, b, k, b_cl, k_cl, w = best
    consistent = b >= b_cl * (1 - VERIFY_RTOL) and k <= k_cl * (1 + VERIFY_RTOL)
    return SimultaneousResult(
        "simultaneous",
        "park-xy",
        float(omega),
        W_i,
        W_o,
        name,
        b_cl,
        k_cl,
        b,
        k,
        f,
        b0,
        k0,
        implied_margin(b0, k0),
        w,
        solver,
        status,
        consistent,
        it,
        time.perf_counter() - t0,
        tuple(history),
    )


# ---------------------------------------------------------------------------
# local method


def _herm_from_params(x: FloatArray, k: int) -> ComplexArray:
    """X = LLᴴ with L lower triangular, diag exp(x[:k]), strict lower part complex."""
    L = np.diag(np.exp(x[:k])).astype(complex)
    idx = np.tril_indices(k, -1)
    nl = len(idx[0])
    L[idx] = x[k : k + nl] + 1j * x[k + nl : k + 2 * nl]
    return np.asarray(L @ L.conj().T, dtype=complex)


def _params_from_herm(X: ComplexArray) -> FloatArray:
    k = X.shape[0]
    L = np.linalg.cholesky(hermitian_part(X))
    d = np.real(np.diag(L))
    L = L * (1.0 / d)[None, :] * d[None, :]  # real positive diagonal already
    idx = np.tril_indices(k, -1)
    return np.concatenate([np.log(d), L[idx].real, L[idx].imag])


def simultaneous_scaling_local(
    P: StateSpace,
    C_i: StateSpace,
    C_j: StateSpace,
    omega: float,
    *,
    starts: list[tuple[ComplexArray, ComplexArray]] | None = None,
    max_iter: int = 4000,
) -> SimultaneousResult:
    """Maximize arcsin b − arcsin κ over Hermitian W_i, W_o directly (local method).

    Not Park's algorithm: a derivative-free local search (Nelder–Mead on
    Cholesky factors of X_i = W_iW_i*, X_o = W_o*W_o) on the directly
    evaluated pointwise b(P̂, C_i)(ω) and κ(C_i, C_j)(ω), from the identity
    and from each given start (e.g. Park's result).  The result is the best
    point whose scaled WNC holds; its values are evaluations, not claims.

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C_i, C_j : StateSpace
        The two controllers, m×p, with (P̂, C_i) internally stable.
    omega : float
        ω in rad/s (not a pole of C_i or C_j).
    starts : list of tuple of ComplexArray or None, optional
        Further starting scalings (W_i, W_o), (m, m) and (p, p) (default ``None``).
    max_iter : int, optional
        Maximum Nelder–Mead iterations per run (default 4000).

    Returns
    -------
    SimultaneousResult
        W_i, W_o (normalized to σ_min(W_o) = 1), the evaluated b(P̂, C_i)(ω) and
        κ(C_i, C_j)(ω), the implied bound, the unscaled values and the scaled WNC (flagged
        when it does not hold).

    Raises
    ------
    ScalingError
        If the loop or the controllers' responses are not usable at ω.
    """
    t0 = time.perf_counter()
    pt = _point(P, C_i, C_j, omega)
    p, m = pt.p, pt.m
    b0 = scaled_b_from_response(pt.T, None, None, p)
    k0 = scaled_kappa_point(C_i, C_j, omega)
    nm = m * m

    def unpack(x: FloatArray) -> tuple[ComplexArray, ComplexArray]:
        Xi = _herm_from_params(x[:nm], m)
        Xo = _herm_from_params(x[nm:], p)
        return hermitian_power(Xi, 0.5), hermitian_power(Xo, 0.5)

    def objective(x: FloatArray) -> float:
        try:
            W_i, W_o = unpack(x)
            b, k = _evaluate(P, C_i, C_j, omega, pt, W_i, W_o)
        except (ScalingError, np.linalg.LinAlgError):
            return 10.0
        return -(math.asin(min(1.0, b)) - math.asin(min(1.0, k)))

    x_starts = [np.concatenate([np.zeros(nm), np.zeros(p * p)])]
    for W_i, W_o in starts or []:
        Xi = W_i @ W_i.conj().T
        Xo = W_o.conj().T @ W_o
        x_starts.append(np.concatenate([_params_from_herm(Xi), _params_from_herm(Xo)]))
    best_x, best_f = x_starts[0], objective(x_starts[0])
    n_eval = 0
    for x0 in x_starts:
        x = x0
        for _ in range(3):  # restarts refresh the simplex
            r = sopt.minimize(
                objective,
                x,
                method="Nelder-Mead",
                options={"maxiter": max_iter, "xatol": 1e-10, "fatol": 1e-12, "adaptive": True},
            )
            n_eval += int(r.nfev)
            x = np.asarray(r.x, dtype=float)
            if float(r.fun) < best_f - 1e-12:
                best_f, best_x = float(r.fun), x
            else:
                break
    W_i, W_o = unpack(best_x)
    # fix the common factor: σ_min(W_o) = 1 (D = diag(W_o, W_i⁻¹) matters up to a scalar)
    s = float(np.linalg.svd(W_o, compute_uv=False)[-1])
    W_i, W_o = W_i * s, W_o / s
    b, k = _evaluate(P, C_i, C_j, omega, pt, W_i, W_o)
    w = scaled_wnc(C_i, C_j, W_i=W_i, W_o=W_o)
    flags: tuple[str, ...] = () if w.holds else (f"scaled WNC {w.status}: not usable",)
    return SimultaneousResult(
        "simultaneous",
        "local",
        float(omega),
        W_i,
        W_o,
        "local",
        b,
        k,
        b,
        k,
        implied_margin(b, k),
        b0,
        k0,
        implied_margin(b0, k0),
        w,
        "scipy Nelder-Mead",
        "converged",
        True,
        n_eval,
        time.perf_counter() - t0,
        (),
        flags,
    )


def simultaneous_scaling(
    P: StateSpace,
    C_i: StateSpace,
    C_j: StateSpace,
    omega: float,
    *,
    method: str = "best",
    solver: str = DEFAULT_SOLVER,
) -> SimultaneousResult:
    """Simultaneous scaling at ω by ``method``: "park-xy", "local", or "best".

    "best" runs Park's algorithm, then the local method started from Park's
    scaling, and returns whichever usable result certifies the larger
    implied bound on b(P̂, C_j)(ω).

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C_i, C_j : StateSpace
        The two controllers, m×p, with (P̂, C_i) internally stable.
    omega : float
        ω in rad/s.
    method : str, optional
        "park-xy", "local" or "best" (the default).
    solver : str, optional
        The cvxpy solver name for Park's algorithm (default "CLARABEL").

    Returns
    -------
    SimultaneousResult
        The chosen scaling and its directly evaluated bounds.

    Raises
    ------
    ValueError
        If the method is unknown.
    ScalingError
        If the chosen method fails, or ("best") neither result is usable.
    """
    if method == "park-xy":
        return simultaneous_scaling_park(P, C_i, C_j, omega, solver=solver)
    if method == "local":
        return simultaneous_scaling_local(P, C_i, C_j, omega)
    if method != "best":
        raise ValueError(f"unknown method {method!r}")
    park: SimultaneousResult | None
    try:
        park = simultaneous_scaling_park(P, C_i, C_j, omega, solver=solver)
        starts = [(park.W_i, park.W_o)]
    except ScalingError:
        park, starts = None, []
    loc = simultaneous_scaling_local(P, C_i, C_j, omega, starts=starts)
    cands = [r for r in (park, loc) if r is not None and r.usable]
    if not cands:
        raise ScalingError("no simultaneous scaling with the scaled WNC holding was found")
    return max(cands, key=lambda r: r.implied_b)
