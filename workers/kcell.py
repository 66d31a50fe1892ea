"""Parameter-space certification radius for SISO controller families, Park Thm 2.7.1.

For C(θ) = n(θ)/d(θ) with coefficients (in powers of z⁻¹) affine in θ, a
plant model P̂ = X Y⁻¹ (normalized coprime, X = N, Y = M of the graph
symbol) and U₀ = n₀X + d₀Y (a unit when (P̂, C(θ₀)) is stable), Park
(2.25)–(2.27) give the Youla parameter between C(θ₀) and C(θ₁):

    Q = U₀⁻² S_C Δθ / (1 + U₀⁻¹ r⁻¹S_P Δθ),   Δθ = θ₁ − θ₀,

with S_C[k] = n₀ ∂d/∂θ_k − d₀ ∂n/∂θ_k and r⁻¹S_P[k] = ∂n/∂θ_k X + ∂d/∂θ_k Y.
Since δν(C₀, C₁) ≤ ‖T(P̂,C₀) − T(P̂,C₁)‖∞ = ‖Q‖∞ (Park (2.8), (2.10)),

    |Δθ| ≤ γ / (‖U₀⁻²S_C‖∞ + γ ‖U₀⁻¹r⁻¹S_P‖∞)  ⇒  δν(C₀, C₁) ≤ γ.      Park (2.28)

Two slips in the source are corrected here: (i) to conclude
arcsin δν ≤ arcsin b − arcsin α one needs γ = sin(arcsin b − arcsin α), as
Park's algorithm (Step 1, Step 3) writes, not γ̂ = arcsin b − arcsin α as
the theorem states (δν ≤ γ̂ does not imply arcsin δν ≤ γ̂); (ii) the proof's
step ‖a/b‖∞ ≤ ‖a‖∞/‖b‖∞ is not valid, but the bound follows from
|1 + x| ≥ 1 − ‖x‖∞ directly.  Both norms are exact, certified H∞ norms of
row systems (sup over the unit circle of the Euclidean norm), never grid
values.  Discrete time only, as in Park §2.7.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .coprime import right_graph_symbol
from .hinf import hinf_norm, stability
from .lti import FloatArray, StateSpace, series


def fir(c: FloatArray, dt: float) -> StateSpace:
    """Σ c_k z^{-k} as a state-space system (shift register).

    Parameters
    ----------
    c : FloatArray
        (L,) float, the coefficients c_0, …, c_{L−1} in powers of z⁻¹.
    dt : float
        Sample time.

    Returns
    -------
    StateSpace
        The SISO FIR system, L − 1 states (the delayed inputs), D = c_0.
    """
    c = np.atleast_1d(np.asarray(c, dtype=float))
    n = c.size - 1
    if n == 0:
        return StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), c.reshape(1, 1), dt)
    A = np.eye(n, k=-1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    return StateSpace(A, B, c[1:].reshape(1, n), c[:1].reshape(1, 1), dt)


def hstack(systems: list[StateSpace]) -> StateSpace:
    """[G₁, G₂, …]: separate inputs, outputs summed (block-diagonal states).

    Parameters
    ----------
    systems : list of StateSpace
        G₁, G₂, …, with the same number of outputs and time base (not checked; the first
        system's are used).

    Returns
    -------
    StateSpace
        The row system [G₁, G₂, …], whose inputs are the inputs of G₁, G₂, … in turn.
    """
    dt = systems[0].dt
    n = sum(s.n_states for s in systems)
    p = systems[0].n_outputs
    m = sum(s.n_inputs for s in systems)
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    C = np.zeros((p, n))
    D = np.zeros((p, m))
    i = j = 0
    for s in systems:
        A[i : i + s.n_states, i : i + s.n_states] = s.A
        B[i : i + s.n_states, j : j + s.n_inputs] = s.B
        C[:, i : i + s.n_states] = s.C
        D[:, j : j + s.n_inputs] = s.D
        i += s.n_states
        j += s.n_inputs
    return StateSpace(A, B, C, D, dt)


def inverse(G: StateSpace) -> StateSpace:
    """G⁻¹ for a square system with invertible D.

    Parameters
    ----------
    G : StateSpace
        A square system G = (A, B, C, D) with D invertible.

    Returns
    -------
    StateSpace
        G⁻¹ = (A − B D⁻¹ C, B D⁻¹, −D⁻¹C, D⁻¹), on G's time base.

    Raises
    ------
    numpy.linalg.LinAlgError
        If D is singular.
    """
    Di = np.asarray(np.linalg.inv(G.D), dtype=np.float64)
    return StateSpace(G.A - G.B @ Di @ G.C, G.B @ Di, -Di @ G.C, Di, G.dt)


def _pad(c: FloatArray, n: int) -> FloatArray:
    out = np.zeros(n)
    out[: c.size] = c
    return out


@dataclass(frozen=True)
class CellRadius:
    """Radius of Park (2.28) at θ₀ with the norms it used (certified upper bounds)."""

    radius: float
    gamma: float
    norm_sc: float
    norm_sp: float


def certification_radius(
    plant: StateSpace,
    num0: FloatArray,
    den0: FloatArray,
    dnum: FloatArray,
    dden: FloatArray,
    b: float,
    alpha: float,
) -> CellRadius:
    """Park (2.28) with γ = sin(arcsin b − arcsin α).

    ``num0``, ``den0``: coefficients of n(θ₀), d(θ₀) in powers of z⁻¹;
    ``dnum[k]``, ``dden[k]``: ∂n/∂θ_k, ∂d/∂θ_k (rows, same convention).
    ``b`` is the margin the radius rests on: b(P, C(θ₀)) from a test to
    certify, b(P̂, C(θ₀)) to plan.  Returns radius 0 when b ≤ α.

    Parameters
    ----------
    plant : StateSpace
        The plant model P̂, discrete-time SISO.
    num0, den0 : FloatArray
        Coefficients of n(θ₀) and d(θ₀) in powers of z⁻¹.
    dnum, dden : FloatArray
        (K, L) float, row k holds ∂n/∂θ_k and ∂d/∂θ_k in powers of z⁻¹.
    b : float
        The margin the radius rests on: b(P, C(θ₀)) or b(P̂, C(θ₀)).
    alpha : float
        α, the margin to be guaranteed inside the cell.

    Returns
    -------
    CellRadius
        The radius of Park (2.28) in the Euclidean norm of Δθ, with γ and the two certified
        norms ‖U₀⁻²S_C‖∞ and ‖U₀⁻¹r⁻¹S_P‖∞; radius 0 when b ≤ α or when a norm could not be
        certified.

    Raises
    ------
    ValueError
        If the plant is not discrete-time SISO (Park Thm 2.7.1), or if (P̂, C(θ₀)) is not
        stable (U₀ is not a unit).
    """
    if plant.dt is None or plant.n_inputs != 1 or plant.n_outputs != 1:
        raise ValueError("Park Thm 2.7.1 is for discrete-time SISO plants")
    if b <= alpha:
        return CellRadius(0.0, 0.0, np.inf, np.inf)
    dt = plant.dt
    gamma = float(np.sin(np.arcsin(b) - np.arcsin(alpha)))
    L = max(len(num0), len(den0), dnum.shape[1], dden.shape[1])
    n0, d0 = _pad(np.asarray(num0, float), L), _pad(np.asarray(den0, float), L)
    Gam = right_graph_symbol(plant)  # [X; Y], P̂ = X Y⁻¹
    U0 = series(hstack([fir(n0, dt), fir(d0, dt)]), Gam)
    if not stability(inverse(U0).A, dt).stable:
        raise ValueError("(P̂, C(θ₀)) is not stable: U₀ is not a unit")
    U0i = inverse(U0)
    K = dnum.shape[0]
    sc = [
        fir(np.convolve(n0, _pad(dden[k], L)) - np.convolve(d0, _pad(dnum[k], L)), dt)
        for k in range(K)
    ]
    H1 = series(U0i, series(U0i, hstack(sc)))
    sp = [
        series(hstack([fir(_pad(dnum[k], L), dt), fir(_pad(dden[k], L), dt)]), Gam)
        for k in range(K)
    ]
    H2 = series(U0i, hstack(sp))
    n1, n2 = hinf_norm(H1), hinf_norm(H2)
    if not (n1.certified and n2.certified):
        return CellRadius(0.0, gamma, np.inf, np.inf)
    return CellRadius(float(gamma / (n1.upper + gamma * n2.upper)), gamma, n1.upper, n2.upper)


def park_siso_radius(
    plant: StateSpace, rho1: float, rho2: float, b: float, alpha: float
) -> CellRadius:
    """Park (2.17) C(z) = ρ₁z/(z + ρ₂) = ρ₁/(1 + ρ₂z⁻¹), θ = (ρ₁, ρ₂).

    Parameters
    ----------
    plant : StateSpace
        The plant model P̂, discrete-time SISO.
    rho1, rho2 : float
        θ₀ = (ρ₁, ρ₂), the centre of the cell.
    b : float
        The margin the radius rests on: b(P, C(θ₀)) or b(P̂, C(θ₀)).
    alpha : float
        α, the margin to be guaranteed inside the cell.

    Returns
    -------
    CellRadius
        The radius of Park (2.28) around θ₀ (see :func:`certification_radius`).

    Raises
    ------
    ValueError
        As :func:`certification_radius`.
    """
    return certification_radius(
        plant,
        np.array([rho1]),
        np.array([1.0, rho2]),
        dnum=np.array([[1.0, 0.0], [0.0, 0.0]]),
        dden=np.array([[0.0, 0.0], [0.0, 1.0]]),
        b=b,
        alpha=alpha,
    )
