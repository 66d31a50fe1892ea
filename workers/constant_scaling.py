"""Constant scalings over all frequencies for the margin b(P̂, C), Park §2.6.2, ch. 3.

One real diagonal (or, by KYP, full) pair W_i, W_o for every ω: either optimized on a
frequency grid and then checked exactly in state space (``b_scaling_diagonal``, the
practical choice), or from the KYP form of Park Cor. 3.2.1, (3.6)/(3.7)
(``b_scaling_kyp``).  The pointwise problems and the verification rule are those of
:mod:`ccert.workers.scaling`; a campaign's choice is :func:`constant_scaling`.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cvxpy as _cvxpy
import numpy as np

from .hinf import NumericalError
from .lti import ComplexArray, FloatArray, StateSpace, default_grid
from .margin import b_margin, closed_loop, scale_controller, scale_plant
from .scaled_loop import (
    ScalingError,
    closed_loop_response,
    hermitian_power,
)
from .scaling import (
    DEFAULT_SOLVER,
    VERIFY_RTOL,
    Mode,
    Structure,
    b_scaling_freq_grid,
    solve_gevp,
)

# cvxpy's re-exported names are not visible to mypy; use it untyped.
cp: Any = _cvxpy


@dataclass(frozen=True)
class ConstantScalingResult:
    """A constant real scaling over all ω, checked exactly in state space.

    ``bound_claimed`` is the LMI's γ₁⁻¹: on a grid (method "grid") it is only
    the grid value; for KYP (method "kyp") a claimed lower bound.  ``b`` is
    the exact b(W_oP̂W_i, W_i⁻¹CW_o⁻¹) from ``margin.b_margin`` (H∞ norm in
    state space), ``b_lower`` its guaranteed lower bound.
    """

    mode: str
    omega: None
    W_i: FloatArray
    W_o: FloatArray
    bound_claimed: float
    b: float
    b_lower: float
    b_unscaled: float
    solver: str
    status: str
    method: str
    structure: str
    consistent: bool
    omega_peak: float | None
    grid_size: int
    rounds: int
    solve_time: float
    flags: tuple[str, ...] = field(default_factory=tuple)


def _normalize_diag(d_o: FloatArray, d_i: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Fix the common factor: geometric mean of (W_o, W_i⁻¹) diagonals equal to 1."""
    c = float(np.exp(np.mean(np.log(np.concatenate([d_o, 1.0 / d_i])))))
    return d_o / c, d_i * c


def b_scaling_diagonal(
    P: StateSpace,
    C: StateSpace,
    *,
    omega: FloatArray | None = None,
    n_grid: int = 400,
    n_active: int = 12,
    solver: str = DEFAULT_SOLVER,
    max_rounds: int = 12,
    rtol: float = VERIFY_RTOL,
) -> ConstantScalingResult:
    """Constant positive diagonal W_o, W_i maximizing b(W_oP̂W_i, W_i⁻¹CW_o⁻¹), Park §3.2.2.

    (3.3) with M = diag(d) is imposed at a set of grid frequencies (one M for
    all).  Active set: the LMIs are imposed only where the currently scaled
    σ̄(T(jω)) is largest on the dense grid (``n_active`` local maxima at a
    time), and at the exact H∞ peak of the scaled loop, which is computed in
    state space after every solve.  Rounds continue until the exact margin
    confirms the grid claim to ``rtol`` (cutting planes).  The reported b is
    always the exact state-space value; a remaining gap is flagged.

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C : StateSpace
        The controller C, m×p, with (P̂, C) internally stable.
    omega : FloatArray or None, optional
        (F,) float, the dense grid ω in rad/s (default ``None``: ``default_grid`` of P̂ and
        C with ``n_grid`` points).
    n_grid : int, optional
        The size of the default grid (default 400).
    n_active : int, optional
        Local maxima of the scaled σ̄ added to the active set per round (default 12).
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").
    max_rounds : int, optional
        Maximum number of cutting-plane rounds (default 12).
    rtol : float, optional
        Relative tolerance for the exact margin to confirm the grid claim (default 1e-6).

    Returns
    -------
    ConstantScalingResult
        Diagonal W_i (m, m) and W_o (p, p), the grid claim, the exact scaled b and its
        guaranteed lower bound, the unscaled b, and whether the claim was confirmed.

    Raises
    ------
    ScalingError
        If (P̂, C) is not internally stable, the scaled loop is reported unstable, or a
        pointwise problem fails.
    """
    t0 = time.perf_counter()
    p, m = P.n_outputs, P.n_inputs
    n = p + m
    base = b_margin(P, C)
    if not base.stable:
        raise ScalingError("the loop (P, C) is not internally stable: b = 0 under every scaling")
    dense = np.asarray(omega, dtype=float) if omega is not None else default_grid([P, C], n_grid)
    T_dense = closed_loop_response(P, C, dense)
    extra: list[float] = [] if base.omega_peak is None else [float(base.omega_peak)]
    d = np.ones(n)
    active: set[int] = set()
    best: tuple[float, FloatArray, Any, float] | None = None
    status = "optimal"
    rounds = 0
    for rounds in range(1, max_rounds + 1):  # noqa: B007
        # scaled σ̄ on the dense grid with the current d: add its largest local maxima
        Dh = np.sqrt(d)
        sig = np.linalg.norm(Dh[None, :, None] * T_dense / Dh[None, None, :], ord=2, axis=(1, 2))
        peaks = [
            k
            for k in range(len(sig))
            if (k == 0 or sig[k] >= sig[k - 1]) and (k == len(sig) - 1 or sig[k] >= sig[k + 1])
        ]
        peaks.sort(key=lambda k: -sig[k])
        active.update(k for k in peaks[:n_active] if sig[k] >= 0.5 * sig[peaks[0]])
        om = np.unique(np.concatenate([dense[sorted(active)], np.asarray(extra)]))
        Ts = closed_loop_response(P, C, om)
        Tc = Dh[None, :, None] * Ts / Dh[None, None, :]
        Mr, g = solve_gevp(
            Tc, p, structure="diagonal", solver=solver, rtol=0.1 * rtol, balance=False
        )
        status = g.status
        d = d * np.real(np.diag(Mr))
        d = d / float(np.exp(np.mean(np.log(d))))
        claimed = min(1.0, 1.0 / g.gamma_claimed)
        w = np.sqrt(d)
        d_o, d_i = _normalize_diag(w[:p], 1.0 / w[p:])
        r = b_margin(P, C, W_i=np.diag(d_i), W_o=np.diag(d_o))
        if not r.stable:
            raise ScalingError("scaled loop reported unstable: scaling must not change stability")
        cur = (r.b, np.concatenate([d_o, d_i]), r, claimed)
        if r.b >= claimed * (1.0 - rtol):
            # confirmed: report this round (its exact value is within rtol of
            # the best seen, or better)
            if best is None or r.b >= best[0] * (1.0 - rtol):
                best = cur
            break
        if best is None or r.b > best[0]:
            best = cur
        if r.omega_peak is not None:
            extra.append(float(r.omega_peak))
    assert best is not None
    b_exact, dd, r, claimed_best = best
    consistent = b_exact >= claimed_best * (1.0 - rtol)
    flags: tuple[str, ...] = (
        ()
        if consistent
        else (f"grid claim {claimed_best:.9g} above the exact scaled margin {b_exact:.9g}",)
    )
    return ConstantScalingResult(
        "diagonal",
        None,
        np.diag(dd[p:]),
        np.diag(dd[:p]),
        claimed_best,
        b_exact,
        r.b_lower,
        base.b,
        solver,
        status,
        "grid",
        "diagonal",
        consistent,
        r.omega_peak,
        len(active) + len(extra),
        rounds,
        time.perf_counter() - t0,
        flags,
    )


def b_scaling_kyp(
    P: StateSpace,
    C: StateSpace,
    *,
    structure: Structure = "full",
    solver: str = DEFAULT_SOLVER,
    rtol: float = 1e-7,
    W_i0: FloatArray | None = None,
    W_o0: FloatArray | None = None,
) -> ConstantScalingResult:
    """Constant scaling over all ω by the KYP form, Park Cor. 3.2.1 (3.6)/(3.7).

    With (A, B, C, D) a realization of T(P̂, C) and M = diag(X_o, Y_i) real,
    find Q = Qᵀ with

        [[AᵀQ + QA + CᵀMC, QB + CᵀMD], [BᵀQ + DᵀMC, DᵀMD − γ²M]] ≺ 0     (3.7)

    (thesis prints PB and Q*P̂ for the off-diagonal blocks; QB and BᵀQ are
    correct).  Bisection on γ with tr M = p + m and maximal margin t; each
    accepted step is verified exactly in state space with ``b_margin``.
    ``W_i0, W_o0``: an initial constant scaling (e.g. the diagonal one) the
    KYP problem refines; it improves the conditioning for badly scaled
    units.  The realization is balanced first.  Continuous time only.

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m, continuous time.
    C : StateSpace
        The controller C, m×p, with (P̂, C) internally stable.
    structure : {"full", "diagonal"}, optional
        Real symmetric blocks diag(X_o, Y_i) or a positive diagonal M (default "full").
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").
    rtol : float, optional
        Relative bisection tolerance on γ (default 1e-7).
    W_i0 : FloatArray or None, optional
        (m, m) float, the initial input scaling (default ``None``, identity).
    W_o0 : FloatArray or None, optional
        (p, p) float, the initial output scaling (default ``None``, identity).

    Returns
    -------
    ConstantScalingResult
        Real W_i, W_o, the KYP claim, the exact scaled b and its guaranteed lower bound, the
        unscaled b, and whether the claim was confirmed.

    Raises
    ------
    ScalingError
        If P̂ is discrete-time or (P̂, C) is not internally stable.
    """
    import scipy.linalg as sla

    t0 = time.perf_counter()
    if P.dt is not None:
        raise ScalingError("the KYP form (3.7) is implemented for continuous time only")
    p, m = P.n_outputs, P.n_inputs
    n = p + m
    Wi0 = np.eye(m) if W_i0 is None else np.asarray(W_i0, dtype=float)
    Wo0 = np.eye(p) if W_o0 is None else np.asarray(W_o0, dtype=float)
    base = b_margin(P, C)
    start = b_margin(P, C, W_i=Wi0, W_o=Wo0)
    if not base.stable:
        raise ScalingError("the loop (P, C) is not internally stable: b = 0 under every scaling")
    Tss = closed_loop(scale_plant(P, Wi0, Wo0), scale_controller(C, Wi0, Wo0))
    Ab, (sc, _perm) = sla.matrix_balance(Tss.A, permute=False, separate=True)
    A = np.asarray(Ab, dtype=float)
    B = Tss.B / sc[:, None]
    Cc = Tss.C * sc[None, :]
    D = Tss.D
    k = A.shape[0]
    g2 = cp.Parameter(nonneg=True)
    Qv = cp.Variable((k, k), symmetric=True)
    if structure == "diagonal":
        dv = cp.Variable(n)
        M = cp.diag(dv)
    else:
        Xo = cp.Variable((p, p), symmetric=True)
        Yi = cp.Variable((m, m), symmetric=True)
        M = cp.bmat([[Xo, np.zeros((p, m))], [np.zeros((m, p)), Yi]])
    t = cp.Variable()
    L = cp.bmat(
        [
            [A.T @ Qv + Qv @ A + Cc.T @ M @ Cc, Qv @ B + Cc.T @ M @ D],
            [B.T @ Qv + D.T @ M @ Cc, D.T @ M @ D - g2 * M],
        ]
    )
    L = 0.5 * (L + L.T)
    prob = cp.Problem(cp.Maximize(t), [L << -t * np.eye(k + n), cp.trace(M) == float(n)])

    def exact(Mv: FloatArray) -> tuple[float, Any, FloatArray, FloatArray]:
        Mv = 0.5 * (Mv + Mv.T)
        Mc = Mv.astype(complex)
        W_o = np.real(hermitian_power(Mc[:p, :p], 0.5, what="X_o")) @ Wo0
        W_i = Wi0 @ np.real(hermitian_power(Mc[p:, p:], -0.5, what="Y_i"))
        r = b_margin(P, C, W_i=W_i, W_o=W_o)
        return r.b, r, W_i, W_o

    lo, hi = 1.0, 1.0 / start.b
    best: tuple[float, Any, FloatArray, FloatArray] = (start.b, start, Wi0, Wo0)
    claimed_gamma = hi
    n_fail = 0
    it = 0
    while hi / lo - 1.0 > rtol and it < 80:
        it += 1
        g = float(np.sqrt(lo * hi))
        g2.value = g * g
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=solver, warm_start=False)
            st = str(prob.status)
        except cp.error.SolverError:
            st = "solver_error"
            n_fail += 1
        ok = False
        if st in ("optimal", "optimal_inaccurate") and t.value is not None and float(t.value) > 0:
            try:
                bx, r, W_i, W_o = exact(np.asarray(M.value, dtype=float))
                if bx >= (1.0 / g) * (1.0 - 1e-12):
                    ok = True
                    hi = 1.0 / bx
                    if bx > best[0]:
                        best = (bx, r, W_i, W_o)
                        claimed_gamma = g
            except NumericalError:
                ok = False
        if not ok:
            lo = g
    # polish: re-solve just above the best exact value so that the claim of
    # the returned scaling matches its exact margin
    for delta in (0.1, 0.3, 0.6, 0.9):
        if claimed_gamma * best[0] <= 1.0 + VERIFY_RTOL:
            break
        g = (1.0 / best[0]) * (1.0 + delta * VERIFY_RTOL)
        g2.value = g * g
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=solver, warm_start=False)
        except cp.error.SolverError:
            continue
        if (
            str(prob.status) in ("optimal", "optimal_inaccurate")
            and t.value is not None
            and float(t.value) > 0
        ):
            try:
                bx, r, W_i, W_o = exact(np.asarray(M.value, dtype=float))
            except NumericalError:
                continue
            if bx >= best[0] * (1.0 - 1e-12):
                best = (bx, r, W_i, W_o)
                claimed_gamma = g
    status = "optimal" if not n_fail else f"optimal ({n_fail} failed steps rejected)"
    if it and n_fail == it:
        status = "no SDP step succeeded; starting scaling kept"
    b_exact, r, W_i, W_o = best
    claimed = min(1.0, 1.0 / claimed_gamma)
    consistent = b_exact >= claimed * (1.0 - VERIFY_RTOL)
    flags: tuple[str, ...] = (
        ()
        if consistent
        else (f"KYP claim {claimed:.9g} not confirmed by the exact margin {b_exact:.9g}",)
    )
    return ConstantScalingResult(
        "kyp",
        None,
        W_i,
        W_o,
        claimed,
        b_exact,
        r.b_lower,
        base.b,
        solver,
        status,
        "kyp",
        structure,
        consistent,
        r.omega_peak,
        0,
        it,
        time.perf_counter() - t0,
        flags,
    )


# ---------------------------------------------------------------------------
# scaling modes (issue item 5)


@dataclass(frozen=True)
class ScalingChoice:
    """The scaling to use for margins, gap tables and certification, with its record.

    mode "none": W_i = W_o = None.  "diagonal": constant real positive
    diagonal W_i, W_o (pass them to ``b_margin``/``nugap``/``gap_table``).
    "frequency": per-frequency Hermitian W_i(ω_k), W_o(ω_k) on ``omega``
    (shape (F, m, m) and (F, p, p)), meaningful pointwise only.
    """

    mode: Mode
    W_i: FloatArray | ComplexArray | None
    W_o: FloatArray | ComplexArray | None
    omega: FloatArray | None
    record: dict[str, Any]


def scaling_for_mode(
    P: StateSpace,
    C: StateSpace,
    mode: Mode,
    *,
    omega: FloatArray | None = None,
    solver: str = DEFAULT_SOLVER,
) -> ScalingChoice:
    """Compute the scaling for ``mode`` ("none" | "diagonal" | "frequency").

    The record states what was used (mode, solver, claimed and verified b,
    the kind of the bound), to be stored with every margin and gap computed
    under it (docs/design.md §1).

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C : StateSpace
        The controller C, m×p.
    mode : {"none", "diagonal", "frequency"}
        No scaling, a constant diagonal scaling (:func:`b_scaling_diagonal`), or Hermitian
        scalings per frequency (:func:`~ccert.workers.scaling.b_scaling_freq_grid`).
    omega : FloatArray or None, optional
        (F,) float, the grid ω in rad/s; required for "frequency", the dense grid for
        "diagonal" (default ``None``).
    solver : str, optional
        The cvxpy solver name (default "CLARABEL").

    Returns
    -------
    ScalingChoice
        W_i, W_o (None, (m, m) and (p, p) float, or (F, m, m) and (F, p, p) complex), the
        grid for "frequency", and the record.

    Raises
    ------
    ValueError
        If the mode is unknown, or "frequency" has no grid.
    ScalingError
        If the scaling problem cannot be solved (e.g. (P̂, C) not internally stable).
    """
    if mode == "none":
        return ScalingChoice("none", None, None, None, {"mode": "none", "W_i": None, "W_o": None})
    if mode == "diagonal":
        r = b_scaling_diagonal(P, C, omega=omega, solver=solver)
        return ScalingChoice(
            "diagonal",
            r.W_i,
            r.W_o,
            None,
            {
                "mode": "diagonal",
                "W_i": np.diag(r.W_i).tolist(),
                "W_o": np.diag(r.W_o).tolist(),
                "solver": r.solver,
                "status": r.status,
                "b_claimed": r.bound_claimed,
                "b_exact": r.b,
                "b_unscaled": r.b_unscaled,
                "bound_kind": "exact",
                "consistent": r.consistent,
                "flags": list(r.flags),
            },
        )
    if mode == "frequency":
        if omega is None:
            raise ValueError("mode 'frequency' needs a frequency grid")
        om = np.asarray(omega, dtype=float)
        rs = b_scaling_freq_grid(P, C, om, structure="full", solver=solver)
        Wi = np.stack([r.W_i for r in rs])
        Wo = np.stack([r.W_o for r in rs])
        return ScalingChoice(
            "frequency",
            Wi,
            Wo,
            om,
            {
                "mode": "frequency",
                "omega": om.tolist(),
                "solver": solver,
                "b_pointwise": [r.b for r in rs],
                "bound_kind": "pointwise",
                "consistent": all(r.consistent for r in rs),
                "flags": [f for r in rs for f in r.flags],
            },
        )
    raise ValueError(f"unknown scaling mode {mode!r}")


def constant_scaling(
    spec: Literal["none", "diagonal"] | tuple[Sequence[float], Sequence[float]],
    plant: StateSpace,
    controllers: list[StateSpace],
) -> tuple[FloatArray | None, FloatArray | None, str]:
    """The constant scaling (W_i, W_o) of a controller set, and how it was chosen.

    ``spec``: "none"; "diagonal", one diagonal scaling for the whole set (Park §2.6.2),
    optimized for the controller with the largest unscaled model margin; or the given
    diagonals (W_i entries, W_o entries).

    Parameters
    ----------
    spec : {"none", "diagonal"} or tuple of two sequences of float
        How to choose the scaling, as above.
    plant : StateSpace
        The plant model P̂, p×m.
    controllers : list of StateSpace
        The controller set, each m×p.

    Returns
    -------
    W_i : FloatArray or None
        (m, m) float diagonal, or ``None`` for "none".
    W_o : FloatArray or None
        (p, p) float diagonal, or ``None`` for "none".
    how : str
        A description of the choice.

    Raises
    ------
    ValueError
        If no controller stabilizes the model ("diagonal") or the given diagonals do not
        match the plant's size.
    ScalingError
        If the diagonal scaling problem fails.
    """
    s = spec
    if s == "none":
        return None, None, "none"
    if s == "diagonal":
        margins = [b_margin(plant, c).b for c in controllers]
        ref = int(np.argmax(margins))
        if margins[ref] <= 0:
            raise ValueError("scaling 'diagonal': no controller stabilizes the model")
        r = b_scaling_diagonal(plant, controllers[ref])
        return r.W_i, r.W_o, f"diagonal (optimized for controller {ref}, b = {r.b:.4g})"
    W_i, W_o = np.diag(np.asarray(s[0], dtype=float)), np.diag(np.asarray(s[1], dtype=float))
    if W_i.shape[0] != plant.n_inputs or W_o.shape[0] != plant.n_outputs:
        raise ValueError(f"scaling: W_i needs {plant.n_inputs} and W_o {plant.n_outputs} entries")
    return W_i, W_o, "diagonal (given)"
