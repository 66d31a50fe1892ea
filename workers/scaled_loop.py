"""The scaled loop under constant (possibly complex) scalings, evaluated pointwise (Park ch.3).

Scaled loop, Park (3.1): the plant is W_o P̂ W_i, the controller W_i⁻¹ C W_o⁻¹, and
pointwise T(W_o P̂ W_i, W_i⁻¹ C W_o⁻¹)(jω) = D T(P̂, C)(jω) D⁻¹ with D = diag(W_o, W_i⁻¹).
This module holds that evaluation (closed-loop responses, scaled b and κ at a frequency, the
scaled WNC) and the small Hermitian algebra that turns the LMI variables X, Y of Park
(3.3)/(3.5) into weights W.  The scaling problems themselves are :mod:`ccert.workers.scaling`
(pointwise) and :mod:`ccert.workers.constant_scaling` (over all frequencies).
"""

from __future__ import annotations

import numpy as np

from .coprime import right_graph_symbol
from .hinf import NumericalError, stability
from .lti import ComplexArray, FloatArray, StateSpace, freqresp
from .margin import closed_loop
from .nugap import (
    WncResult,
    kappa_from_bases,
    wnc_from_symbols,
)

# A closed-loop response with σ̄(T) above this is treated as ill-conditioned.
ILL_CONDITIONED = 1e10


class ScalingError(NumericalError):
    """A scaling problem could not be solved or its result not verified."""


# ---------------------------------------------------------------------------
# small linear algebra


def hermitian_part(X: ComplexArray) -> ComplexArray:
    """(X + X*)/2.

    Parameters
    ----------
    X : ComplexArray
        A square matrix.

    Returns
    -------
    ComplexArray
        Its Hermitian part, the same shape.
    """
    return np.asarray(0.5 * (X + X.conj().T), dtype=complex)


def hermitian_power(X: ComplexArray, power: float, *, what: str = "matrix") -> ComplexArray:
    """X^power for Hermitian positive definite X (eigen-decomposition).

    Raises ScalingError if X is not positive definite.

    Parameters
    ----------
    X : ComplexArray
        (k, k), Hermitian positive definite (only its Hermitian part is used).
    power : float
        The exponent, e.g. 1/2 or −1/2.
    what : str, optional
        The name of X in the error message (default "matrix").

    Returns
    -------
    ComplexArray
        (k, k) complex, the Hermitian positive definite X^power.

    Raises
    ------
    ScalingError
        If X is not positive definite (or has non-finite eigenvalues).
    """
    w, V = np.linalg.eigh(hermitian_part(np.asarray(X, dtype=complex)))
    if not (w[0] > 0 and np.all(np.isfinite(w))):
        raise ScalingError(f"{what} is not positive definite (λ_min = {w[0]:.3g})")
    return np.asarray((V * w**power) @ V.conj().T, dtype=complex)


def blockdiag(A: ComplexArray, B: ComplexArray) -> ComplexArray:
    """diag(A, B), complex: the block-diagonal D or weight of Park (3.1)–(3.5).

    Parameters
    ----------
    A : ComplexArray
        (p, p) upper-left block.
    B : ComplexArray
        (m, m) lower-right block.

    Returns
    -------
    ComplexArray
        (p + m, p + m) complex, zero off the diagonal blocks.
    """
    p, m = A.shape[0], B.shape[0]
    out = np.zeros((p + m, p + m), dtype=complex)
    out[:p, :p] = A
    out[p:, p:] = B
    return out


def weights_from_x_o_y_i(X_o: ComplexArray, Y_i: ComplexArray) -> tuple[ComplexArray, ComplexArray]:
    """(W_i, W_o) = (Y_i^{-1/2}, X_o^{1/2}): X_o = W_o*W_o, Y_i = (W_iW_i*)⁻¹, Park Thm 3.2.1.

    Parameters
    ----------
    X_o : ComplexArray
        (p, p) Hermitian positive definite, X_o.
    Y_i : ComplexArray
        (m, m) Hermitian positive definite, Y_i.

    Returns
    -------
    W_i : ComplexArray
        (m, m) complex, Y_i^{-1/2}.
    W_o : ComplexArray
        (p, p) complex, X_o^{1/2}.

    Raises
    ------
    ScalingError
        If X_o or Y_i is not positive definite.
    """
    return (hermitian_power(Y_i, -0.5, what="Y_i"), hermitian_power(X_o, 0.5, what="X_o"))


def weights_from_x(X_i: ComplexArray, X_o: ComplexArray) -> tuple[ComplexArray, ComplexArray]:
    """(W_i, W_o) = (X_i^{1/2}, X_o^{1/2}): X_i = W_iW_i*, X_o = W_o*W_o (X branch).

    Parameters
    ----------
    X_i : ComplexArray
        (m, m) Hermitian positive definite, X_i.
    X_o : ComplexArray
        (p, p) Hermitian positive definite, X_o.

    Returns
    -------
    W_i : ComplexArray
        (m, m) complex, X_i^{1/2}.
    W_o : ComplexArray
        (p, p) complex, X_o^{1/2}.

    Raises
    ------
    ScalingError
        If X_i or X_o is not positive definite.
    """
    return (hermitian_power(X_i, 0.5, what="X_i"), hermitian_power(X_o, 0.5, what="X_o"))


def weights_from_y(Y_i: ComplexArray, Y_o: ComplexArray) -> tuple[ComplexArray, ComplexArray]:
    """(W_i, W_o) = (Y_i^{-1/2}, Y_o^{-1/2}) (Y branch of Park Thm 3.4.1).

    Parameters
    ----------
    Y_i : ComplexArray
        (m, m) Hermitian positive definite, Y_i.
    Y_o : ComplexArray
        (p, p) Hermitian positive definite, Y_o.

    Returns
    -------
    W_i : ComplexArray
        (m, m) complex, Y_i^{-1/2}.
    W_o : ComplexArray
        (p, p) complex, Y_o^{-1/2}.

    Raises
    ------
    ScalingError
        If Y_i or Y_o is not positive definite.
    """
    return (hermitian_power(Y_i, -0.5, what="Y_i"), hermitian_power(Y_o, -0.5, what="Y_o"))


def as_complex_weight(W: object | None, k: int) -> ComplexArray:
    """A constant scaling as a complex matrix; None is no scaling (the k×k identity).

    Parameters
    ----------
    W : array_like or None
        The scaling W_i or W_o (a scalar is a 1×1 matrix).
    k : int
        Its size when ``W`` is None.

    Returns
    -------
    ComplexArray
        (k, k) complex (at least 2-d).
    """
    if W is None:
        return np.eye(k, dtype=complex)
    return np.atleast_2d(np.asarray(W, dtype=complex))


# ---------------------------------------------------------------------------
# pointwise evaluation with complex scalings


def closed_loop_response(P: StateSpace, C: StateSpace, omega: FloatArray) -> ComplexArray:
    """T(P, C)(jω) for each ω, shape (F, p+m, p+m), from the closed-loop realization.

    Raises ScalingError if the loop is not internally stable (then b = 0
    under every scaling, and no scaling problem is meaningful) or if T is
    ill-conditioned.

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C : StateSpace
        The controller C, m×p, on P's time base.
    omega : FloatArray
        (F,) float, frequencies ω in rad/s (a scalar is taken as one frequency).

    Returns
    -------
    ComplexArray
        (F, p+m, p+m) complex, T(P, C) at each ω.

    Raises
    ------
    ScalingError
        If the loop is not internally stable, ω hits a closed-loop pole, or T is
        ill-conditioned (|T| above 1e10 or non-finite).
    IncompatibleSystemsError
        As :func:`~ccert.workers.margin.closed_loop`.
    """
    Tss = closed_loop(P, C)
    st = stability(Tss.A, Tss.dt)
    if not st.stable:
        raise ScalingError("the loop (P, C) is not internally stable: b = 0 under every scaling")
    try:
        T = freqresp(Tss, np.atleast_1d(np.asarray(omega, dtype=float)))
    except np.linalg.LinAlgError as exc:
        raise ScalingError(f"closed-loop response is singular: {exc}") from None
    big = float(np.max(np.abs(T))) if T.size else 0.0
    if not np.isfinite(big) or big > ILL_CONDITIONED:
        raise ScalingError(
            f"closed-loop response is ill-conditioned (|T| up to {big:.3g}); "
            "no scaling bound is reported"
        )
    return T


def scale_response(T: ComplexArray, W_i: ComplexArray, W_o: ComplexArray) -> ComplexArray:
    """D T D⁻¹ with D = diag(W_o, W_i⁻¹): the scaled loop at ω, Park (3.1).

    Parameters
    ----------
    T : ComplexArray
        (..., p+m, p+m) complex, T(P̂, C) at one or more frequencies.
    W_i : ComplexArray
        (m, m), the input scaling W_i (invertible).
    W_o : ComplexArray
        (p, p), the output scaling W_o (invertible).

    Returns
    -------
    ComplexArray
        T(W_o P̂ W_i, W_i⁻¹ C W_o⁻¹), the shape of T.

    Raises
    ------
    numpy.linalg.LinAlgError
        If W_i or W_o is singular.
    """
    p = W_o.shape[0]
    Wi_inv = np.linalg.inv(W_i)
    S = np.asarray(T, dtype=complex).copy()
    S[..., :p, :] = W_o @ S[..., :p, :]
    S[..., p:, :] = Wi_inv @ S[..., p:, :]
    S[..., :, :p] = S[..., :, :p] @ np.linalg.inv(W_o)
    S[..., :, p:] = S[..., :, p:] @ W_i
    return S


def scaled_b_from_response(
    T: ComplexArray, W_i: ComplexArray | None, W_o: ComplexArray | None, p: int
) -> float:
    """b(W_o P̂ W_i, W_i⁻¹ C W_o⁻¹)(ω) = 1/σ̄(D T D⁻¹) for one response matrix T.

    Parameters
    ----------
    T : ComplexArray
        (p+m, p+m) complex, T(P̂, C) at ω.
    W_i : ComplexArray or None
        (m, m), the input scaling W_i, or ``None`` (identity).
    W_o : ComplexArray or None
        (p, p), the output scaling W_o, or ``None`` (identity).
    p : int
        The number of plant outputs.

    Returns
    -------
    float
        The scaled pointwise margin, capped at 1.

    Raises
    ------
    numpy.linalg.LinAlgError
        If W_i or W_o is singular.
    """
    m = T.shape[-1] - p
    S = scale_response(T, as_complex_weight(W_i, m), as_complex_weight(W_o, p))
    smax = float(np.linalg.norm(S, 2))
    return min(1.0, 1.0 / smax) if smax > 0 else 1.0


def scaled_b_point(
    P: StateSpace,
    C: StateSpace,
    omega: float,
    *,
    W_i: ComplexArray | None = None,
    W_o: ComplexArray | None = None,
) -> float:
    """Pointwise scaled margin at ω by direct evaluation (complex W allowed).

    Parameters
    ----------
    P : StateSpace
        The plant P̂, p×m.
    C : StateSpace
        The controller C, m×p.
    omega : float
        ω in rad/s.
    W_i : ComplexArray or None, optional
        (m, m), the input scaling W_i (default ``None``, identity).
    W_o : ComplexArray or None, optional
        (p, p), the output scaling W_o (default ``None``, identity).

    Returns
    -------
    float
        b(W_o P̂ W_i, W_i⁻¹ C W_o⁻¹)(ω).

    Raises
    ------
    ScalingError
        As :func:`closed_loop_response`.
    """
    T = closed_loop_response(P, C, np.array([omega]))[0]
    return scaled_b_from_response(T, W_i, W_o, P.n_outputs)


def scaled_graph_basis(
    G: StateSpace, omega: FloatArray, W_i: ComplexArray | None, W_o: ComplexArray | None
) -> ComplexArray:
    """Orthonormal graph basis of the controller W_i⁻¹ G W_o⁻¹ at each ω.

    G maps p (plant outputs) to m (plant inputs); its normalized symbol
    [N; M] is mapped to [W_i⁻¹N; W_oM], a right coprime factorization of the
    scaled controller, and re-orthonormalized.

    Parameters
    ----------
    G : StateSpace
        The controller, m×p.
    omega : FloatArray
        (F,) float, frequencies ω in rad/s.
    W_i : ComplexArray or None
        (m, m), the input scaling W_i, or ``None`` (identity).
    W_o : ComplexArray or None
        (p, p), the output scaling W_o, or ``None`` (identity).

    Returns
    -------
    ComplexArray
        (F, m+p, p) complex, orthonormal columns spanning the graph of the scaled
        controller at each ω.

    Raises
    ------
    NumericalError
        If G has no normalized coprime factorization.
    """
    m, p = G.n_outputs, G.n_inputs
    Gam = freqresp(right_graph_symbol(G), np.atleast_1d(np.asarray(omega, dtype=float)))
    S = blockdiag(
        np.asarray(np.linalg.inv(as_complex_weight(W_i, m)), dtype=complex),
        as_complex_weight(W_o, p),
    )
    Q, _ = np.linalg.qr(S @ Gam)
    return np.asarray(Q, dtype=complex)


def scaled_kappa_point(
    C0: StateSpace,
    C1: StateSpace,
    omega: float,
    *,
    W_i: ComplexArray | None = None,
    W_o: ComplexArray | None = None,
) -> float:
    """κ(W_i⁻¹C0W_o⁻¹, W_i⁻¹C1W_o⁻¹)(ω), Park (3.14) at one ω, by direct evaluation.

    Parameters
    ----------
    C0, C1 : StateSpace
        Two controllers, m×p, on one time base.
    omega : float
        ω in rad/s.
    W_i : ComplexArray or None, optional
        (m, m), the input scaling W_i (default ``None``, identity).
    W_o : ComplexArray or None, optional
        (p, p), the output scaling W_o (default ``None``, identity).

    Returns
    -------
    float
        The chordal distance of the scaled controllers at ω, in [0, 1].

    Raises
    ------
    NumericalError
        If a graph symbol cannot be computed.
    """
    w = np.array([float(omega)])
    return float(
        kappa_from_bases(scaled_graph_basis(C0, w, W_i, W_o), scaled_graph_basis(C1, w, W_i, W_o))[
            0
        ]
    )


def scaled_wnc(
    C0: StateSpace,
    C1: StateSpace,
    *,
    W_i: ComplexArray | None = None,
    W_o: ComplexArray | None = None,
) -> WncResult:
    """The WNC (Park (2.1)) for constant, possibly complex, scalings of two controllers.

    The scaled controllers W_i⁻¹C_kW_o⁻¹ have the (non-normalized) right
    coprime factors diag(W_i⁻¹, W_o)Γ_k, so the WNC is that of
    Θ = Γ1~ Q Γ0 with Q = diag(Y_i, X_o), Y_i = (W_iW_i*)⁻¹, X_o = W_o*W_o
    (normalization multiplies det Θ by units, which do not wind).  It is
    decided by counting zeros of det Θ with ``nugap.wnc``'s own zero count
    (:func:`~ccert.workers.nugap.wnc_from_symbols` with the weight Q).  Q = I reproduces
    the unscaled WNC.

    Parameters
    ----------
    C0, C1 : StateSpace
        Two controllers, m×p, on one time base.
    W_i : ComplexArray or None, optional
        (m, m), the input scaling W_i (default ``None``, identity).
    W_o : ComplexArray or None, optional
        (p, p), the output scaling W_o (default ``None``, identity).

    Returns
    -------
    WncResult
        The winding-number condition of the scaled pair.

    Raises
    ------
    NumericalError
        If a graph symbol cannot be computed.
    numpy.linalg.LinAlgError
        If W_i is singular.
    """
    m, p = C0.n_outputs, C0.n_inputs
    Wi, Wo = as_complex_weight(W_i, m), as_complex_weight(W_o, p)
    Wi_inv = np.linalg.inv(Wi)
    Q = blockdiag(Wi_inv.conj().T @ Wi_inv, Wo.conj().T @ Wo)
    return wnc_from_symbols(right_graph_symbol(C0), right_graph_symbol(C1), Q)
