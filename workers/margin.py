"""The generalized stability margin b(P, C), Park (2.4)–(2.5).

Negative feedback, u = −C y (docs/design.md §1):

    T(P, C) = [P; I] (I + C P)⁻¹ [C, I],                      Park (2.4)
    b(P, C) = 1 / ‖T(P, C)‖∞ if (P, C) is internally stable, else 0.   (2.5)

T maps [r; d] (r at the controller input, d added at the plant input) to
[y; u].  With constant scalings (Park (1.2), (3.1)) the margin is
b(W_o P W_i, W_i⁻¹ C W_o⁻¹); the scaled loop is stable iff the unscaled is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .hinf import HinfNorm, Stability, hinf_norm, sigma_max, stability
from .lti import FloatArray, IncompatibleSystemsError, StateSpace, common_dt, scale

WELLPOSED_RTOL = 1e-12


def diag_scaling(entries: Sequence[float] | None) -> FloatArray | None:
    """The constant diagonal scaling W = diag(entries) of Park (1.2), or None (no scaling).

    Jobs and stored campaigns carry W_i, W_o as their diagonals; this is the one place that
    turns them back into matrices (:func:`scaling_entries` is the inverse).

    Parameters
    ----------
    entries : sequence of float or None
        The diagonal of W, or ``None``.

    Returns
    -------
    FloatArray or None
        (k, k) float, W = diag(entries), or ``None`` when ``entries`` is ``None``.
    """
    return None if entries is None else np.diag(np.asarray(entries, dtype=float))


def scaling_entries(W: FloatArray | None) -> list[float] | None:
    """The diagonal of a constant scaling W as plain floats (None stays None).

    Parameters
    ----------
    W : FloatArray or None
        (k, k) float, a diagonal scaling W, or ``None``.

    Returns
    -------
    list of float or None
        The k diagonal entries of W, or ``None``.
    """
    return None if W is None else [float(x) for x in np.diag(W)]


def scale_plant(P: StateSpace, W_i: FloatArray | None, W_o: FloatArray | None) -> StateSpace:
    """W_o P W_i (Park (3.1)).

    Parameters
    ----------
    P : StateSpace
        The plant P, p×m.
    W_i : FloatArray or None
        (m, m) float, the input scaling W_i, or ``None`` (identity).
    W_o : FloatArray or None
        (p, p) float, the output scaling W_o, or ``None`` (identity).

    Returns
    -------
    StateSpace
        The scaled plant W_o P W_i.
    """
    return scale(P, W_o, W_i)


def scale_controller(C: StateSpace, W_i: FloatArray | None, W_o: FloatArray | None) -> StateSpace:
    """W_i⁻¹ C W_o⁻¹ (Park (3.1)).

    Parameters
    ----------
    C : StateSpace
        The controller C, m×p.
    W_i : FloatArray or None
        (m, m) float, the plant's input scaling W_i, or ``None`` (identity).
    W_o : FloatArray or None
        (p, p) float, the plant's output scaling W_o, or ``None`` (identity).

    Returns
    -------
    StateSpace
        The scaled controller W_i⁻¹ C W_o⁻¹.

    Raises
    ------
    numpy.linalg.LinAlgError
        If W_i or W_o is singular.
    """
    left = None if W_i is None else np.asarray(np.linalg.inv(W_i), dtype=np.float64)
    right = None if W_o is None else np.asarray(np.linalg.inv(W_o), dtype=np.float64)
    return scale(C, left, right)


def closed_loop(P: StateSpace, C: StateSpace) -> StateSpace:
    """State-space realization of T(P, C), Park (2.4), state x = [x_P; x_C].

    Finite even when C has integrators or P has boundary poles, because it
    never forms P(s) or C(s) separately.

    Parameters
    ----------
    P : StateSpace
        The plant P, p×m.
    C : StateSpace
        The controller C, m×p, on P's time base (negative feedback, u = −C y).

    Returns
    -------
    StateSpace
        T(P, C) from [r; d] (p + m inputs) to [y; u] (p + m outputs).

    Raises
    ------
    IncompatibleSystemsError
        If the time bases or dimensions do not match, or the loop is not well posed
        (I + D_C D_P singular).
    """
    dt = common_dt(P, C)
    p, m = P.n_outputs, P.n_inputs
    if C.n_inputs != p or C.n_outputs != m:
        raise IncompatibleSystemsError(
            f"controller is {C.n_outputs}x{C.n_inputs} but the plant is {p}x{m}: "
            f"the controller must be {m}x{p}"
        )
    E = np.eye(m) + C.D @ P.D
    if np.linalg.cond(E) > 1.0 / WELLPOSED_RTOL:
        raise IncompatibleSystemsError("feedback loop is not well posed: I + D_C D_P is singular")
    Einv = np.linalg.inv(E)
    npx, nc = P.n_states, C.n_states
    # u = E⁻¹(−D_C C_P x_P + C_C x_C + D_C w1 + w2), with w = [w1; w2]
    Ux = Einv @ np.hstack([-C.D @ P.C, C.C])
    Uw = Einv @ np.hstack([C.D, np.eye(m)])
    # y = C_P x_P + D_P u
    Yx = np.hstack([P.C, np.zeros((p, nc))]) + P.D @ Ux
    Yw = P.D @ Uw
    # controller input e = w1 − y
    Ex = -Yx
    Ew = np.hstack([np.eye(p), np.zeros((p, m))]) - Yw
    A = np.block([[P.A, np.zeros((npx, nc))], [np.zeros((nc, npx)), C.A]])
    A = A + np.vstack([P.B @ Ux, C.B @ Ex])
    B = np.vstack([P.B @ Uw, C.B @ Ew])
    Cc = np.vstack([Yx, Ux])
    D = np.vstack([Yw, Uw])
    return StateSpace(A, B, Cc, D, dt)


@dataclass(frozen=True)
class MarginResult:
    """b(P, C) and how it was obtained.

    ``b`` is exact up to the relative tolerance of the H∞ routine;
    ``b_lower`` = 1/upper(‖T‖∞) is a guaranteed lower bound (kind "exact");
    it is 0 if the H∞ upper bound could not be certified (see ``hinf``).
    Both are 0 for an unstable loop.
    """

    b: float
    b_lower: float
    stable: bool
    omega_peak: float | None
    stability: Stability
    hinf: HinfNorm | None
    bound_kind: str = "exact"


def b_margin(
    P: StateSpace,
    C: StateSpace,
    *,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
) -> MarginResult:
    """b(W_o P W_i, W_i⁻¹ C W_o⁻¹), exactly, Park (2.5).

    Parameters
    ----------
    P : StateSpace
        The plant P, p×m.
    C : StateSpace
        The controller C, m×p, on P's time base.
    W_i : FloatArray or None, optional
        (m, m) float, the input scaling W_i (default ``None``, identity).
    W_o : FloatArray or None, optional
        (p, p) float, the output scaling W_o (default ``None``, identity).

    Returns
    -------
    MarginResult
        b, its guaranteed lower bound ``b_lower``, the stability verdict, the peak frequency
        and the H∞ norm it came from; b = b_lower = 0 for an unstable loop.

    Raises
    ------
    IncompatibleSystemsError
        As :func:`closed_loop`.
    NumericalError
        If the H∞ norm of T could not be verified.
    """
    T = closed_loop(scale_plant(P, W_i, W_o), scale_controller(C, W_i, W_o))
    st = stability(T.A, T.dt)
    if not st.stable:
        return MarginResult(0.0, 0.0, False, None, st, None)
    h = hinf_norm(T)
    b = min(1.0, 1.0 / h.value)
    # without a certified upper bound on ‖T‖∞ the only safe lower bound is 0
    b_lower = min(1.0, 1.0 / h.upper) if h.certified else 0.0
    return MarginResult(b, b_lower, True, h.omega_peak, st, h)


def b_margin_freq(
    P: StateSpace,
    C: StateSpace,
    omega: FloatArray,
    *,
    W_i: FloatArray | None = None,
    W_o: FloatArray | None = None,
) -> FloatArray:
    """Pointwise b(P, C)(ω) = 1/σ̄(T(P, C)(jω)), from the closed-loop response.

    At a closed-loop pole on the boundary the value is 0.

    Parameters
    ----------
    P : StateSpace
        The plant P, p×m.
    C : StateSpace
        The controller C, m×p, on P's time base.
    omega : FloatArray
        (F,) float, frequencies ω in rad/s.
    W_i : FloatArray or None, optional
        (m, m) float, the input scaling W_i (default ``None``, identity).
    W_o : FloatArray or None, optional
        (p, p) float, the output scaling W_o (default ``None``, identity).

    Returns
    -------
    FloatArray
        (F,) float, b(W_o P W_i, W_i⁻¹ C W_o⁻¹)(ω), capped at 1.

    Raises
    ------
    IncompatibleSystemsError
        As :func:`closed_loop`.
    """
    T = closed_loop(scale_plant(P, W_i, W_o), scale_controller(C, W_i, W_o))
    smax = sigma_max(T, np.asarray(omega, dtype=float))
    with np.errstate(divide="ignore"):
        return np.asarray(np.minimum(1.0, 1.0 / smax), dtype=float)
