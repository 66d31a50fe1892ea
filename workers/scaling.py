"""Input/output scaling of the margin b(P̂, C), Park ch.3 (docs/design.md §2.4).

Scaled loop, Park (3.1): the plant is W_o P̂ W_i, the controller
W_i⁻¹ C W_o⁻¹, and pointwise

    T(W_o P̂ W_i, W_i⁻¹ C W_o⁻¹)(jω) = D T(P̂, C)(jω) D⁻¹,   D = diag(W_o, W_i⁻¹).

With X_o = W_o*W_o and Y_i = (W_i W_i*)⁻¹, σ̄(D T D⁻¹) < γ iff

    γ² diag(X_o, Y_i) − T* diag(X_o, Y_i) T ≻ 0                 Park (3.3)

and, with X_i = W_i W_i*, Y_o = X_o⁻¹, iff

    γ² diag(Y_o, X_i) − T diag(Y_o, X_i) T* ≻ 0                 Park (3.5).

Both are generalized eigenvalue problems in γ²; we solve them by bisection
on γ over SDP feasibility problems (cvxpy, Clarabel by default).  This module holds the
pointwise (frequency-wise) problems and the scaled-loop evaluations; constant scalings
over all frequencies (a frequency grid with an exact state-space check, or the KYP form of
Park Cor. 3.2.1, (3.6)/(3.7)) are :mod:`ccert.workers.constant_scaling`.

Verification rule: a bound the solver claims is never reported as such.
Every result carries the claimed bound and the value obtained by direct
evaluation with the returned W (σ̄ of the scaled closed-loop response at ω,
or the exact H∞ norm in state space for constant scalings); ``b`` is the
verified value, and ``consistent`` says whether it confirms the claim to
``VERIFY_RTOL``.

Notes on the thesis text (checked against the derivation):
- in (3.7) the off-diagonal blocks print as "PB" and "Q* P̂"; the KYP lemma
  (Rantzer 1996) gives QB and BᵀQ, which is what is implemented;
- T(P̂, C) is idempotent (T² = T), so σ̄(T) ≥ 1 and b ≤ 1 under every scaling;
  block-diagonal structure of D is essential (a full D makes b = 1).

One concept, one module (about 690 lines with its numpydoc): the pointwise scaling
problem, Park (3.3)/(3.5) as a GEVP solved by SDP bisection, and its verified results.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

import cvxpy as _cvxpy
import numpy as np

from .lti import ComplexArray, FloatArray, StateSpace
from .scaled_loop import (
    ScalingError,
    blockdiag,
    closed_loop_response,
    hermitian_part,
    hermitian_power,
    scaled_b_from_response,
    weights_from_x_o_y_i,
)

# cvxpy's re-exported names are not visible to mypy; use it untyped.
cp: Any = _cvxpy

DEFAULT_SOLVER = "CLARABEL"
# A claimed bound is confirmed if the directly evaluated value is within this
# relative distance of it (or better).
VERIFY_RTOL = 1e-6
# Bisection stops when γ_hi/γ_lo − 1 is below this.
BISECTION_RTOL = 1e-9
# If the optimal diag(X_o, Y_i) of one SDP has a condition number above
# MAX_COND/10, the responses are re-centred by it and the SDP re-solved.
MAX_COND = 1e4
# ... but never beyond this total condition number of diag(X_o, Y_i).
MAX_TOTAL_COND = 1e12

Structure = Literal["full", "diagonal"]
Form = Literal["3.3", "3.5"]
Mode = Literal["none", "diagonal", "frequency"]


# ---------------------------------------------------------------------------
# the pointwise GEVP (3.3) by bisection


@dataclass(frozen=True)
class _Gevp:
    """Outcome of a bisection: best verified M and its directly evaluated γ."""

    M: ComplexArray
    gamma_claimed: float  # the γ at which the SDP returned M (solver's claim σ̄ < γ)
    gamma_eval: float  # max_k σ̄(M^{1/2} T_k M^{-1/2}) evaluated directly
    gamma_lower: float  # bisection lower end (solver infeasibility; never reported)
    iterations: int
    status: str
    solve_time: float


class BScalingSDP:
    """The feasibility SDP of (3.3) for fixed responses T_k, compiled once per T.

    For fixed γ (a cvxpy Parameter, so the bisection re-uses the compiled
    problem) it maximizes t subject to

        γ²M − T_k* M T_k ⪰ tI  (every k),   tr M = p + m,

    with M = diag(X_o, Y_i) (Hermitian blocks) or a positive diagonal.  (3.3)
    is homogeneous in M, the trace fixes the free scale, and t > 0 certifies
    strict feasibility and M ≻ 0 (cond M ≤ (p+m)γ²/t).  Several responses
    constrained together give one M for all: a constant scaling on a grid.
    cvxpy hands Clarabel the real form of these complex LMIs.
    """

    def __init__(
        self,
        Ts: ComplexArray,
        p: int,
        *,
        structure: Structure = "full",
        solver: str = DEFAULT_SOLVER,
    ) -> None:
        Ts = np.asarray(Ts, dtype=complex)
        if Ts.ndim == 2:
            Ts = Ts[None]
        self.Ts = Ts
        n = Ts.shape[-1]
        m = n - p
        self.p, self.m, self.n = p, m, n
        self.structure = structure
        self.solver = solver
        self.g2 = cp.Parameter(nonneg=True, value=1.0)
        self.d: Any = None
        self.X: Any = None
        self.Y: Any = None
        self.t = cp.Variable()
        cons: list[Any] = []
        if structure == "diagonal":
            self.d = cp.Variable(n)
            M = cp.diag(self.d)
            cons.append(cp.sum(self.d) == float(n))
            for T in Ts:
                # T*MT = Σ_k d_k t_kᴴ t_k with t_k the rows of T
                TMT = sum(
                    (self.d[k] * np.outer(T[k].conj(), T[k]) for k in range(n)),
                    start=cp.Constant(np.zeros((n, n), dtype=complex)),
                )
                cons.append(self.g2 * M - TMT >> self.t * np.eye(n))
        else:
            self.X = cp.Variable((p, p), hermitian=True)
            self.Y = cp.Variable((m, m), hermitian=True)
            M = cp.bmat([[self.X, np.zeros((p, m))], [np.zeros((m, p)), self.Y]])
            cons.append(cp.real(cp.trace(self.X) + cp.trace(self.Y)) == float(n))
            for T in Ts:
                cons.append(self.g2 * M - T.conj().T @ M @ T >> self.t * np.eye(n))
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        self.last_failed = 0

    def M_value(self) -> ComplexArray | None:
        """The solver's current M = diag(X_o, Y_i) (or diag(d)), if it has one.

        Returns
        -------
        ComplexArray or None
            (p+m, p+m) complex, M from the last solve, or ``None`` before a successful one.
        """
        if self.structure == "diagonal":
            if self.d.value is None:
                return None
            return np.diag(np.asarray(self.d.value, dtype=float)).astype(complex)
        if self.X.value is None or self.Y.value is None:
            return None
        return blockdiag(
            np.asarray(self.X.value, dtype=complex), np.asarray(self.Y.value, dtype=complex)
        )

    def solve(self, gamma: float) -> tuple[str, float | None, ComplexArray | None]:
        """(status, t, M) at γ; status is the solver's, or 'solver_error: ...'.

        Parameters
        ----------
        gamma : float
            The level γ of (3.3).

        Returns
        -------
        status : str
            The solver's status, or "solver_error: ..." when it raised.
        t : float or None
            The optimal t (t > 0: strictly feasible at γ).
        M : ComplexArray or None
            (p+m, p+m) complex, the optimal M.
        """
        self.g2.value = gamma * gamma
        self.last_failed = 0
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                # no solver warm start: data updates of a cached Clarabel
                # instance were observed to fail on these problems
                self.problem.solve(solver=self.solver, warm_start=False)
        except cp.error.SolverError as exc:
            self.last_failed = 1
            first = str(exc).splitlines()[0] if str(exc) else "failed"
            return f"solver_error: {first}", None, None
        status = str(self.problem.status)
        if status not in ("optimal", "optimal_inaccurate", "infeasible", "unbounded"):
            self.last_failed = 1
        tv = self.t.value
        return status, (None if tv is None else float(tv)), self.M_value()

    def accept(self, gamma: float) -> tuple[float, ComplexArray] | None:
        """Solve at γ; (verified γ, M) if t > 0 and direct evaluation confirms σ̄ ≤ γ.

        Parameters
        ----------
        gamma : float
            The level γ of (3.3).

        Returns
        -------
        tuple of (float, ComplexArray) or None
            The directly evaluated γ (:func:`gamma_of_M`) and M, or ``None`` if the step is
            rejected.
        """
        status, t, M = self.solve(gamma)
        if status not in ("optimal", "optimal_inaccurate") or t is None or t <= 0 or M is None:
            return None
        try:
            ge = gamma_of_M(self.Ts, M)
        except ScalingError:
            return None
        return (ge, M) if ge <= gamma * (1.0 + 1e-12) else None


def gamma_of_M(Ts: ComplexArray, M: ComplexArray) -> float:
    """max_k σ̄(M^{1/2} T_k M^{-1/2}): the exact scaled σ̄ at the given responses.

    Parameters
    ----------
    Ts : ComplexArray
        (K, p+m, p+m) complex (or one matrix), the responses T_k.
    M : ComplexArray
        (p+m, p+m), Hermitian positive definite M = diag(X_o, Y_i).

    Returns
    -------
    float
        The largest scaled σ̄ over the responses.

    Raises
    ------
    ScalingError
        If M is not positive definite.
    """
    H = hermitian_power(M, 0.5, what="diag(X_o, Y_i)")
    Hi = hermitian_power(M, -0.5, what="diag(X_o, Y_i)")
    S = H[None] @ np.asarray(Ts, dtype=complex).reshape(-1, *M.shape) @ Hi[None]
    return float(np.max(np.linalg.norm(S, ord=2, axis=(1, 2))))


def _bisect(
    sdp: BScalingSDP,
    *,
    gamma_lo: float,
    gamma_hi: float,
    M_hi: ComplexArray,
    rtol: float = BISECTION_RTOL,
    max_iter: int = 80,
) -> _Gevp:
    """Bisection on γ in log scale; every accepted step is verified directly.

    gamma_hi must be a verified value for M_hi.  A step at γ counts as
    feasible only if the solver reports t > 0 *and* direct evaluation of its
    M gives σ̄ ≤ γ; the upper end of the bracket then moves to that
    evaluated value, so it is always a verified value.  Rejected steps
    (infeasible, or a solver failure near the optimum) move the lower end,
    which is never reported as a bound.  A final polish re-solves just above
    the best verified value so that the claim of the returned M (the γ it was
    solved at) matches its evaluation.
    """
    t0 = time.perf_counter()
    best_M, best_eval, claim = M_hi, gamma_hi, gamma_hi
    failures = 0
    it = 0
    lo, hi = gamma_lo, gamma_hi
    while hi / lo - 1.0 > rtol and it < max_iter:
        it += 1
        g = float(np.sqrt(lo * hi))
        acc = sdp.accept(g)
        if acc is None:
            failures += sdp.last_failed
            lo = g
            continue
        ge, M = acc
        hi = ge
        if ge <= best_eval:
            best_eval, best_M, claim = ge, M, g
    for delta in (0.1, 0.3, 0.6, 0.9):
        if claim <= best_eval * (1.0 + VERIFY_RTOL):
            break
        it += 1
        g = best_eval * (1.0 + delta * VERIFY_RTOL)
        acc = sdp.accept(g)
        if acc is None:
            failures += sdp.last_failed
            continue
        ge, M = acc
        if ge <= best_eval * (1.0 + 1e-12):
            best_eval, best_M, claim = min(ge, best_eval), M, g
    if it and failures == it:
        status = f"no SDP step succeeded ({failures} solver failures); starting point kept"
    elif failures:
        status = f"optimal ({failures} failed steps rejected)"
    else:
        status = "optimal"
    return _Gevp(best_M, claim, best_eval, lo, it, status, time.perf_counter() - t0)


def osborne_balance(Ts: ComplexArray, *, iters: int = 30, max_cond: float = 1e8) -> FloatArray:
    """Positive diagonal d making d_k-scaled rows and columns of Σ|T|² balanced.

    Osborne's iteration (minimizes the Frobenius norm of D T D⁻¹ over
    diagonal D); used only as a starting point: every bound is from the SDP
    and direct evaluation.  Returns d with D = diag(d).

    Parameters
    ----------
    Ts : ComplexArray
        (K, n, n) complex (or one matrix), the responses T_k.
    iters : int, optional
        Number of sweeps (default 30).
    max_cond : float, optional
        Bound on max d / min d squared: d is clipped to [max_cond^{−1/2}, max_cond^{1/2}]
        after normalizing its geometric mean to 1 (default 1e8).

    Returns
    -------
    FloatArray
        (n,) float, the positive diagonal d.
    """
    A = np.sum(np.abs(np.asarray(Ts).reshape(-1, *np.asarray(Ts).shape[-2:])) ** 2, axis=0)
    n = A.shape[0]
    A = A - np.diag(np.diag(A))
    d = np.ones(n)
    for _ in range(iters):
        for k in range(n):
            r = float(np.sum(A[k, :] * d[k] ** 2 / d**2))
            c = float(np.sum(A[:, k] * d**2 / d[k] ** 2))
            if r > 0 and c > 0:
                d[k] *= (c / r) ** 0.25
        d = np.clip(d / np.exp(np.mean(np.log(d))), max_cond**-0.5, max_cond**0.5)
    return d


def solve_gevp(
    Ts: ComplexArray,
    p: int,
    *,
    structure: Structure,
    solver: str,
    rtol: float = BISECTION_RTOL,
    hint: float | None = None,
    max_rounds: int = 6,
    balance: bool = True,
) -> tuple[ComplexArray, _Gevp]:
    """min over block-diagonal M of max_k σ̄(M^{1/2}T_kM^{-1/2}), Park (3.3), by bisection.

    The responses are first Osborne-balanced (a diagonal, hence admissible,
    scaling).  When the optimal M of one round is badly conditioned the
    responses are re-centred by it and the problem solved again, so badly
    scaled data (engineering units) is handled.  ``hint`` (warm start) is a
    nearby previous optimum: the bracket starts around it and is widened to
    the full one if the optimum lies below it.
    Returns (M, result) with M the total scaling of the original ``Ts``.

    Parameters
    ----------
    Ts : ComplexArray
        (K, p+m, p+m) complex, the responses T_k, constrained together (one M for all).
    p : int
        The size of the first diagonal block of M (the plant outputs).
    structure : {"full", "diagonal"}
        Hermitian blocks diag(X_o, Y_i) or a positive diagonal M.
    solver : str
        The cvxpy solver name (e.g. "CLARABEL").
    rtol : float, optional
        Relative bisection tolerance on γ (default 1e-9).
    hint : float or None, optional
        A nearby previous optimum γ (default ``None``).
    max_rounds : int, optional
        Maximum number of re-centring rounds (default 6).
    balance : bool, optional
        Osborne-balance the responses first (default ``True``).

    Returns
    -------
    M : ComplexArray
        (p+m, p+m) complex, the block-diagonal Hermitian total scaling of ``Ts``.
    result : _Gevp
        The claimed and directly evaluated γ, the bisection's lower end, iterations, status
        and solve time.

    Raises
    ------
    ScalingError
        If an optimal M is not positive definite.
    """
    Ts = np.asarray(Ts, dtype=complex)
    n = Ts.shape[-1]
    # ρ(DTD⁻¹) = ρ(T) ≤ σ̄(DTD⁻¹) for every D; ρ(T) = 1 as T(P̂, C) is idempotent.
    rho = max(1.0, float(np.max(np.abs(np.linalg.eigvals(Ts)))))
    D_tot = np.eye(n, dtype=complex)
    if balance:
        dbal = osborne_balance(Ts)
        Tb = dbal[None, :, None] * Ts / dbal[None, None, :]
        if np.max(np.linalg.norm(Tb, ord=2, axis=(1, 2))) < np.max(
            np.linalg.norm(Ts, ord=2, axis=(1, 2))
        ):
            D_tot = np.diag(dbal).astype(complex)
    Tc = D_tot[None] @ Ts @ np.linalg.inv(D_tot)[None]
    total_it, total_time, status = 0, 0.0, "optimal"
    res: _Gevp | None = None
    for _rnd in range(max_rounds):
        sdp = BScalingSDP(Tc, p, structure=structure, solver=solver)
        g_hi = float(np.max(np.linalg.norm(Tc, ord=2, axis=(1, 2))))
        M_hi = np.eye(n, dtype=complex)
        lo, assumed = rho, False
        if hint is not None:
            h = min(hint * (1.0 + 1e-3), g_hi)
            if h > rho * (1.0 + rtol):
                acc = sdp.accept(h)
                total_it += 1
                if acc is not None:
                    g_hi, M_hi = acc
                lo_try = hint / (1.0 + 1e-3)
                if rho < lo_try < g_hi:
                    lo, assumed = lo_try, True
        if g_hi / rho - 1.0 <= rtol:
            r = _Gevp(M_hi, g_hi, g_hi, rho, 0, "optimal", 0.0)
        else:
            r = _bisect(sdp, gamma_lo=lo, gamma_hi=g_hi, M_hi=M_hi, rtol=rtol)
            if assumed and r.gamma_claimed <= lo * (1.0 + 4.0 * rtol):
                total_it += r.iterations
                total_time += r.solve_time
                r = _bisect(sdp, gamma_lo=rho, gamma_hi=r.gamma_eval, M_hi=r.M, rtol=rtol)
        total_it += r.iterations
        total_time += r.solve_time
        status = r.status
        M = r.M / float(np.min(np.linalg.eigvalsh(hermitian_part(r.M))))
        cond = float(np.linalg.cond(M))
        H = hermitian_power(M, 0.5)
        D_tot = H @ D_tot
        res = _Gevp(
            D_tot.conj().T @ D_tot,
            r.gamma_claimed,
            r.gamma_eval,
            r.gamma_lower,
            total_it,
            status,
            total_time,
        )
        if cond < 0.1 * MAX_COND or r.iterations == 0 or np.linalg.cond(res.M) > MAX_TOTAL_COND:
            break
        # badly conditioned optimum: re-centre and solve again around it
        Tc = H[None] @ Tc @ np.linalg.inv(H)[None]
        hint = r.gamma_eval
    assert res is not None
    M_tot = res.M.copy()
    p_ = p
    M_tot[:p_, p_:] = 0  # exact block-diagonal structure (rounding only)
    M_tot[p_:, :p_] = 0
    return hermitian_part(M_tot), res


@dataclass(frozen=True)
class BScalingResult:
    """A frequency-wise scaling of b at ω (Park Thm 3.2.1).

    ``bound_claimed`` = γ₁⁻¹ from the bisection, ``b`` the verified value
    1/σ̄(D T D⁻¹) with the returned W; ``consistent`` is True when b
    confirms the claim to VERIFY_RTOL (b ≥ claim·(1 − rtol)).
    """

    mode: str
    omega: float | None
    W_i: ComplexArray
    W_o: ComplexArray
    bound_claimed: float
    b: float
    b_unscaled: float
    solver: str
    status: str
    formulation: str
    structure: str
    consistent: bool
    iterations: int
    solve_time: float
    flags: tuple[str, ...] = field(default_factory=tuple)


def b_scaling_at_response(
    T: ComplexArray,
    p: int,
    *,
    form: Form = "3.3",
    structure: Structure = "full",
    solver: str = DEFAULT_SOLVER,
    omega: float | None = None,
    hint: float | None = None,
) -> BScalingResult:
    """Optimal scaling of one response matrix T = T(P̂, C)(jω), Park (3.3) or (3.5).

    (3.5) is (3.3) applied to T*: its variable is diag(Y_o, X_i) and
    W_o = Y_o^{-1/2}, W_i = X_i^{1/2}.

    Parameters
    ----------
    T : ComplexArray
        (p+m, p+m) complex, T(P̂, C) at ω.
    p : int
        The number of plant outputs.
    form : {"3.3", "3.5"}, optional
        Which of Park (3.3) and (3.5) to solve (default "3.3").
    structure : {"full", "diagonal"}, optional
        Hermitian positive definite or positive diagonal W_i, W_o (default "full").
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").
    omega : float or None, optional
        ω in rad/s, recorded in the result (default ``None``).
    hint : float or None, optional
        A nearby previous optimum γ, as a warm start (default ``None``).

    Returns
    -------
    BScalingResult
        W_i, W_o (normalized to σ_min(W_o) = 1), the claimed bound γ₁⁻¹, the verified b,
        the unscaled b and whether they agree.

    Raises
    ------
    ScalingError
        If T is not finite or an optimal M is not positive definite.
    ValueError
        If ``form`` is unknown.
    """
    T = np.asarray(T, dtype=complex)
    if not np.all(np.isfinite(T)):
        raise ScalingError("closed-loop response is not finite")
    if form == "3.3":
        M, g = solve_gevp(T[None], p, structure=structure, solver=solver, hint=hint)
        W_i, W_o = weights_from_x_o_y_i(M[:p, :p], M[p:, p:])
    elif form == "3.5":
        M, g = solve_gevp(T.conj().T[None], p, structure=structure, solver=solver, hint=hint)
        W_o = hermitian_power(M[:p, :p], -0.5, what="Y_o")
        W_i = hermitian_power(M[p:, p:], 0.5, what="X_i")
    else:
        raise ValueError(f"unknown form {form!r}")
    # normalize so that the smallest singular value of W_o is 1 (scale-free)
    # D = diag(W_o, W_i⁻¹) matters up to one common factor (it cancels in
    # D T D⁻¹ and in W_i⁻¹CW_o⁻¹): normalize σ_min(W_o) = 1.
    s = float(np.linalg.svd(W_o, compute_uv=False)[-1])
    W_i, W_o = W_i * s, W_o / s
    b = scaled_b_from_response(T, W_i, W_o, p)
    claimed = min(1.0, 1.0 / g.gamma_claimed)
    consistent = b >= claimed * (1.0 - VERIFY_RTOL)
    flags: tuple[str, ...] = (
        ()
        if consistent
        else (f"claimed bound {claimed:.9g} not confirmed by evaluation ({b:.9g})",)
    )
    return BScalingResult(
        "frequency",
        omega,
        W_i,
        W_o,
        claimed,
        b,
        min(1.0, 1.0 / float(np.linalg.norm(T, 2))),
        solver,
        g.status,
        f"Park ({form})",
        structure,
        consistent,
        g.iterations,
        g.solve_time,
        flags,
    )


def b_scaling_freq(
    P: StateSpace,
    C: StateSpace,
    omega: float,
    *,
    form: Form = "3.3",
    structure: Structure = "full",
    solver: str = DEFAULT_SOLVER,
) -> BScalingResult:
    """Frequency-wise scaling of b(P̂, C) at ω, Park Thm 3.2.1 ((3.3) or (3.5)).

    W_i, W_o are Hermitian positive definite (``structure="full"``) or positive
    diagonal; the returned b is 1/σ̄(T(W_oP̂W_i, W_i⁻¹CW_o⁻¹)(jω)) evaluated
    directly, and is a lower bound ≥ the claimed γ₁⁻¹ (up to VERIFY_RTOL).

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C : StateSpace
        The controller C, m×p.
    omega : float
        ω in rad/s.
    form : {"3.3", "3.5"}, optional
        Which of Park (3.3) and (3.5) to solve (default "3.3").
    structure : {"full", "diagonal"}, optional
        Hermitian positive definite or positive diagonal W_i, W_o (default "full").
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").

    Returns
    -------
    BScalingResult
        The scaling at ω and its verified margin.

    Raises
    ------
    ScalingError
        As :func:`closed_loop_response` and :func:`b_scaling_at_response`.
    """
    T = closed_loop_response(P, C, np.array([float(omega)]))[0]
    return b_scaling_at_response(
        T, P.n_outputs, form=form, structure=structure, solver=solver, omega=float(omega)
    )


def b_scaling_freq_grid(
    P: StateSpace,
    C: StateSpace,
    omega: FloatArray,
    *,
    structure: Structure = "diagonal",
    solver: str = DEFAULT_SOLVER,
    warm: bool = True,
) -> list[BScalingResult]:
    """Frequency-wise optimal scaling at every ω of a grid.

    ``warm``: each bisection starts from the previous frequency's optimum
    (the responses change smoothly), widening to the full bracket when the
    optimum lies below it.  ``min(r.b for r in result)`` over the grid is, for diagonal
    structure, an upper limit (up to grid resolution) on the margin any
    constant diagonal scaling can reach.

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C : StateSpace
        The controller C, m×p.
    omega : FloatArray
        (F,) float, the grid ω in rad/s.
    structure : {"full", "diagonal"}, optional
        Hermitian positive definite or positive diagonal W_i, W_o (default "diagonal").
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").
    warm : bool, optional
        Warm-start each frequency from the previous one (default ``True``).

    Returns
    -------
    list of BScalingResult
        One per ω, in grid order.

    Raises
    ------
    ScalingError
        As :func:`closed_loop_response` and :func:`b_scaling_at_response`.
    """
    om = np.asarray(omega, dtype=float)
    Ts = closed_loop_response(P, C, om)
    p = P.n_outputs
    out: list[BScalingResult] = []
    prev: BScalingResult | None = None
    for w, T in zip(om, Ts, strict=True):
        hint = 1.0 / prev.b if (warm and prev is not None) else None
        r = b_scaling_at_response(
            T, p, structure=structure, solver=solver, omega=float(w), hint=hint
        )
        out.append(r)
        prev = r
    return out
