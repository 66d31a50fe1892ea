"""Guaranteed and statistical bounds on b(P, C) from an ETFE (Park §4.2–4.3).

Deterministic bound.  With the priors

* σ̄(H(n)) ≤ M̃ ρ̃ⁿ for the impulse response of the tested (discrete) T (Park (4.17)),
* per-channel injected amplitude |s_j(t)| ≤ u_max in the record and ≤ ū before
  the pre-experiment (Park Thm 4.2.2, injected matrix diag(s(t))·Q),
* σ̄(𝕍^l) ≤ V̄ for the noise DFT matrix (Park Thm 4.2.2),

the bin error is (Park (4.19), with the index slip of Park (4.32) corrected:
the transient sum runs over t = 0 … N−1, which gives ρ̃^{N_r+1}, not ρ̃^{N_r+2})

    ε_l = σ̄(Q)(u_max + ū) M̃ ρ̃^{N_r+1} (1 − ρ̃^N) / ((1 − ρ̃)² √N σ_min(𝕌^l))
          + V̄ / σ_min(𝕌^l),

where N is the record length K·N_p and σ_min(𝕌^l) = σ_min(Q)|U_N^l| for the
standard design.  Between frequencies, σ̄(T) is Lipschitz in θ = ω·dt with
constant Λ = M̃ρ̃/(1 − ρ̃)² (Park (4.20)), and σ̄(T) ≤ M̃/(1 − ρ̃) everywhere.
Hence (Park Cor. 4.2.1 and Thm 4.3.1, generalized to bins that are not
adjacent)

    ‖T‖∞ ≤ sup_θ min( M̃/(1−ρ̃), min_k σ̄(T̂_k) + ε_k + Λ|θ − θ_k| )  ⇒  b_lower,
    ‖T‖∞ ≥ max_k σ̄(T̂_k) − ε_k                                      ⇒  b_upper.

With every bin of a K·N record excited the sup reduces to Park's
max_k [σ̄(T̂_k) + ΔT_k] with interpolation term Λπ/N.  All of this assumes
the tested loop is stable (ρ̃ < 1): data cannot prove that (docs/design.md §2.5).

Statistical bound.  From the scatter of the per-period estimates (Steinert
§3.5, Pintelon–Schoukens), pooled over neighbouring bins: element radii
W_ij at confidence c (F distribution, Regan's element-wise W), and a matrix
radius from a χ² bound with Bonferroni over bins.  Labelled "statistical".

One concept, one module (about 860 lines with its numpydoc): Park's deterministic bound and
its statistical companion over one ETFE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.stats as st

from .etfe import ComplexArray, Etfe, FloatArray, sigma_max_bins
from .lti import StateSpace
from .periodic_interpolation import PeriodicEnvelope, fill_bins, periodic_envelope

# Allowance for floating-point rounding in the DFTs and the solve (relative).
ROUNDING_RTOL = 1e-10


@dataclass(frozen=True)
class Priors:
    """Park's M̃, ρ̃, ū, u_max and V̄; where they came from.

    ``noise_amplitude``: v with |v_i(t)| ≤ v on every measured channel, when V̄ was derived
    from it (:func:`noise_bound_from_amplitude`).  That stronger, time-domain prior lets the
    periodic interpolation bound its noise part without the Lebesgue factor
    (docs/estimation.md).
    """

    M: float
    rho: float
    u_bar: float
    u_max: float
    noise_bound: float | None  # None: estimate from the data
    source: str = "request"  # "request" | "model"
    safety: float | None = None
    rho_model: float | None = None
    noise_amplitude: float | None = None

    def __post_init__(self) -> None:
        if not (self.M > 0 and math.isfinite(self.M)):
            raise ValueError(f"M must be positive and finite, got {self.M}")
        if not 0 < self.rho < 1:
            raise ValueError(f"rho must be in (0, 1), got {self.rho}")
        if not (self.u_bar >= 0 and self.u_max >= 0):
            raise ValueError("u_bar and u_max must be non-negative")
        if self.noise_bound is not None and not self.noise_bound >= 0:
            raise ValueError("noise_bound must be non-negative or None")
        if self.noise_amplitude is not None and not (
            self.noise_amplitude >= 0 and math.isfinite(self.noise_amplitude)
        ):
            raise ValueError("noise_amplitude must be non-negative and finite, or None")

    @property
    def lipschitz(self) -> float:
        """Λ = M̃ρ̃/(1 − ρ̃)², Park (4.20)."""
        return self.M * self.rho / (1 - self.rho) ** 2

    @property
    def hinf_cap(self) -> float:
        """Σ M̃ρ̃ⁿ = M̃/(1 − ρ̃) ≥ ‖T‖∞."""
        return self.M / (1 - self.rho)


# --------------------------------------------------------------------------- envelopes


def _tail_constant(A: FloatArray, r: float) -> float:
    """c with ‖Aᵏ‖₂ ≤ c·rᵏ for all k ≥ 0 (discrete Lyapunov for A/r), or inf."""
    n = A.shape[0]
    if n == 0:
        return 0.0
    As = A / r
    if np.max(np.abs(np.linalg.eigvals(As))) >= 1:
        return math.inf
    X = sla.solve_discrete_lyapunov(As.T, np.eye(n))
    X = (X + X.T) / 2
    ev = np.linalg.eigvalsh(X)
    if ev[0] <= 0:
        return math.inf
    return float(math.sqrt(ev[-1] / ev[0]))


def envelope_M(T: StateSpace, rho: float, max_steps: int = 200000) -> float:
    """The least M with σ̄(H(n)) ≤ M ρⁿ for all n ≥ 0 (rigorous tail), inf if none.

    H(0) = D, H(n) = C Aⁿ⁻¹ B.  Terms are evaluated until a Lyapunov tail
    bound ‖C‖‖B‖ c r^{n−1}/ρⁿ (r between the spectral radius and ρ) is below
    the running maximum.

    Parameters
    ----------
    T : StateSpace
        A discrete-time system T = (A, B, C, D) (its ``dt`` is not used).
    rho : float
        The decay rate ρ of the envelope.
    max_steps : int, optional
        The largest n evaluated before giving up (default 200000).

    Returns
    -------
    float
        The least M, or ``inf`` when the spectral radius of A is ≥ ρ or the tail bound does
        not fall below the maximum within ``max_steps`` terms.
    """
    A, B, C, D = T.A, T.B, T.C, T.D
    n = A.shape[0]
    best = float(np.linalg.norm(D, 2)) if D.size else 0.0
    if n == 0:
        return best
    srad = float(np.max(np.abs(np.linalg.eigvals(A))))
    if srad >= rho:
        return math.inf
    r = (srad + rho) / 2
    c = _tail_constant(A, r) * float(np.linalg.norm(C, 2) * np.linalg.norm(B, 2))
    As = A / rho
    X = B / rho  # X_k = A^{k-1} B / ρ^k, kept scaled to avoid underflow
    q = r / rho
    tail = c / rho
    k = 1
    block = 64  # σ̄ of a block of impulse-response samples in one batched call
    while k < max_steps:
        Xs = []
        for _ in range(block):
            Xs.append(X)
            X = As @ X
        sig = sigma_max_bins(C @ np.stack(Xs))
        for j in range(block):
            best = max(best, float(sig[j]))
            tail *= q  # bound on σ̄(H(n))/ρⁿ for every n > k + j, decreasing in n
            if tail <= best:
                return best
        k += block
    return math.inf


def envelope_holds(T: StateSpace, M: float, rho: float) -> bool:
    """True iff σ̄(H(n)) ≤ M ρⁿ for every n (checked rigorously).

    Parameters
    ----------
    T : StateSpace
        A discrete-time system T.
    M, rho : float
        The envelope M ρⁿ to check.

    Returns
    -------
    bool
        Whether the impulse response of T lies within the envelope (:func:`envelope_M`).
    """
    return envelope_M(T, rho) <= M


def priors_from_model(
    T_model: StateSpace,
    *,
    safety: float,
    u_max: float,
    u_bar: float | None = None,
    noise_bound: float | None = None,
    n_candidates: int = 24,
    noise_amplitude: float | None = None,
) -> Priors:
    """M̃, ρ̃ derived from the model loop T(P̂, C) (discrete) with a safety factor S ≥ 1.

    ρ₀ minimizes Λ(ρ) = M(ρ)ρ/(1−ρ)² over ρ ∈ (ρ_model, 1) with M(ρ) the model's
    least envelope; then ρ̃ = 1 − (1 − ρ₀)/S and M̃ = S·M_model(ρ̃).  The priors
    hold for the truth only if it is within that margin of the model: the
    certificate records S and the model's spectral radius.  ū defaults to u_max
    (consecutive experiments, Park §4.5.3).

    Parameters
    ----------
    T_model : StateSpace
        The discrete model loop T(P̂, C) (ZOH at the sample time for a continuous loop).
    safety : float
        The safety factor S ≥ 1.
    u_max : float
        u_max, the per-channel amplitude bound in the record.
    u_bar : float or None, optional
        ū, the amplitude bound before the pre-experiment (default ``None``: u_max).
    noise_bound : float or None, optional
        V̄, or ``None`` (the default) to estimate it from the data.
    n_candidates : int, optional
        Number of candidate ρ on (ρ_model, 1) searched for ρ₀ (default 24).
    noise_amplitude : float or None, optional
        The amplitude prior v of the noise, if V̄ came from it (default ``None``).

    Returns
    -------
    Priors
        M̃, ρ̃, ū, u_max, V̄, with source "model", S and the model's spectral radius.

    Raises
    ------
    ValueError
        If T_model is continuous or not stable, S < 1, or no envelope is found.
    """
    if T_model.dt is None:
        raise ValueError("priors_from_model needs the discrete loop (ZOH at the sample time)")
    if not safety >= 1:
        raise ValueError(f"safety factor must be ≥ 1, got {safety}")
    n = T_model.n_states
    srad = float(np.max(np.abs(np.linalg.eigvals(T_model.A)))) if n else 0.0
    if srad >= 1:
        raise ValueError(f"the model loop is not stable (spectral radius {srad:.6g})")
    best: tuple[float, float] | None = None
    for f in np.linspace(0.05, 0.95, n_candidates):
        rho = srad + (1 - srad) * float(f)
        if rho <= 0:
            continue
        M = envelope_M(T_model, rho)
        if not math.isfinite(M):
            continue
        lam = M * rho / (1 - rho) ** 2
        if best is None or lam < best[0]:
            best = (lam, rho)
    if best is None:
        raise ValueError("no impulse-response envelope found for the model loop")
    rho_t = 1 - (1 - best[1]) / safety
    M_t = safety * envelope_M(T_model, rho_t)
    return Priors(
        M=M_t,
        rho=rho_t,
        u_bar=u_max if u_bar is None else u_bar,
        u_max=u_max,
        noise_bound=noise_bound,
        source="model",
        safety=safety,
        rho_model=srad,
        noise_amplitude=noise_amplitude,
    )


def noise_bound_from_amplitude(v_max: float, n_record: int, n_out: int, n_exp: int) -> float:
    """Deterministic V̄ for noise with |v_i(t)| ≤ v_max: σ̄(𝕍) ≤ ‖𝕍‖_F ≤ √(p·q)·√N·v_max.

    Parameters
    ----------
    v_max : float
        The amplitude bound v_max of the noise on every measured channel.
    n_record : int
        N, the length of the record whose DFT (1/√N) forms 𝕍.
    n_out : int
        p, the number of measured channels.
    n_exp : int
        q, the number of experiments.

    Returns
    -------
    float
        V̄ = √(p·q)·√N·v_max.
    """
    return float(v_max * math.sqrt(n_out * n_exp) * math.sqrt(n_record))


# --------------------------------------------------------------------------- bounds


@dataclass(frozen=True)
class MarginBound:
    """Bounds on b(P, C) and b(P, C)(ω) from one test record.

    ``kind``: "deterministic" (holds whenever the priors hold) or
    "statistical" (holds with probability ≥ ``confidence``).
    ``b_lower_bins``/``b_upper_bins``: bounds on b(ω_k) = 1/σ̄(T(ω_k)).
    """

    kind: str
    confidence: float | None
    b_lower: float
    b_upper: float
    b_nominal: float
    omega_peak: float
    omega: FloatArray
    sigma_hat: FloatArray
    eps: FloatArray
    b_lower_bins: FloatArray
    b_upper_bins: FloatArray
    bias_term: float
    interpolation_vacuous: bool
    noise_source: str
    details: dict[str, float] = field(default_factory=dict)
    # the periodic-interpolation envelope (standard designs), None for Park's cones only
    periodic: PeriodicEnvelope | None = None

    @property
    def interpolation(self) -> str:
        """Which between-bin bound gave ``b_lower``: "periodic", "lipschitz" or "cap"."""
        d = self.details
        park, per = d.get("hinf_upper_lipschitz", math.inf), d.get("hinf_upper_periodic", math.inf)
        if min(park, per) >= d.get("hinf_cap", math.inf):
            return "cap"
        return "periodic" if per < park else "lipschitz"

    def sigma_upper_at(self, omega: FloatArray, lipschitz: float, cap: float) -> FloatArray:
        """Upper bound on σ̄(T(e^{jω dt})) at any ω (Park (4.20) cones, capped).

        Parameters
        ----------
        omega : FloatArray
            (F,) float, frequencies ω in rad/s.
        lipschitz : float
            Λ, the Lipschitz constant of σ̄(T) in θ = ω·dt.
        cap : float
            An upper bound of ‖T‖∞ (e.g. M̃/(1 − ρ̃)).

        Returns
        -------
        FloatArray
            (F,) float, min(cap, min_k σ̄(T̂_k) + ε_k + Λ|θ − θ_k|) at each ω.
        """
        dt = self.details.get("dt", 1.0)
        th = np.abs(np.asarray(omega, dtype=float)) * dt
        thk = self.omega * dt
        cones = (self.sigma_hat + self.eps)[None, :] + lipschitz * np.abs(th[:, None] - thk)
        mirror = (self.sigma_hat + self.eps)[None, :] + lipschitz * np.abs(th[:, None] + thk)
        m = np.minimum(cones.min(axis=1), mirror.min(axis=1))
        return np.asarray(np.minimum(m, cap), dtype=float)


def _sup_of_cones(theta: FloatArray, top: FloatArray, lam: float) -> float:
    """sup over θ ∈ [0, π] of min_k (top_k + Λ|θ − θ_k|), bins mirrored at 0 and π."""
    order = np.argsort(theta)
    th = np.concatenate([[-theta[order][0]], theta[order], [2 * np.pi - theta[order][-1]]])
    v = np.concatenate([[top[order][0]], top[order], [top[order][-1]]])
    best = float(np.max(top))
    a, b = v[:-1], v[1:]
    gap = th[1:] - th[:-1]
    # the meeting point of two cones inside a gap: (a + b + Λ·gap)/2 if it lies inside
    meet = (a + b + lam * gap) / 2
    inside = np.abs(a - b) <= lam * gap
    cand = np.where(inside, meet, np.maximum(a, b))
    return max(best, float(np.max(cand)))


def _bias(priors: Priors, e: Etfe, q_sigma_max: float) -> float:
    """Transient term of Park (4.19) before division by σ_min(𝕌) (slip of (4.32) fixed)."""
    N = e.n_record
    rho = priors.rho
    return float(
        q_sigma_max
        * (priors.u_max + priors.u_bar)
        * priors.M
        * rho ** (e.n_pre + 1)
        * (1 - rho**N)
        / ((1 - rho) ** 2 * math.sqrt(N))
    )


def _zippered_assemble(e: Etfe, eps_col: FloatArray, lam: float) -> tuple[ComplexArray, FloatArray]:
    """Full matrices at every excited bin from the nearest bin of each column.

    Error at θ_k: sqrt(Σ_j (ε_j + Λ|θ_k − θ_{l_j}|)²) (columns are Λ-Lipschitz too).
    """
    assert e.column is not None
    th = e.theta
    nb, nout, nin = e.T.shape
    Tm = np.zeros((nb, nout, nin), dtype=np.complex128)
    err2 = np.zeros(nb)
    for j in range(nin):
        idx = np.flatnonzero(e.column == j)
        if idx.size == 0:
            raise ValueError(f"zippered record: column {j + 1} was never excited")
        d = np.abs(th[:, None] - th[idx][None, :])
        near = idx[np.argmin(d, axis=1)]
        Tm[:, :, j] = e.T[near, :, j]
        err2 += (eps_col[near] + lam * np.abs(th - th[near])) ** 2
    return Tm, np.sqrt(err2)


def full_matrices(
    e: Etfe, eps_col: FloatArray | None = None, lam: float = 0.0
) -> tuple[ComplexArray, FloatArray]:
    """T̂ as full matrices at each excited bin and the error radius (0 if not given).

    A zippered record's columns are taken from the nearest bin l_j that measured them; the
    error at θ_k is then sqrt(Σ_j (ε_j + Λ|θ_k − θ_{l_j}|)²) (columns are Λ-Lipschitz too).

    Parameters
    ----------
    e : Etfe
        The estimate.
    eps_col : FloatArray or None, optional
        (n_bins,) float, the error radius at each bin (of the column a zippered bin
        measures), or ``None`` (the default) for 0.
    lam : float, optional
        Λ, the Lipschitz constant in θ (default 0).

    Returns
    -------
    T : ComplexArray
        (n_bins, n_out, n_in) complex, T̂ at each excited bin.
    eps : FloatArray
        (n_bins,) float, a bound on σ̄(T − T̂) at each bin.

    Raises
    ------
    ValueError
        If a column of a zippered record was never excited.
    """
    if eps_col is None:
        eps_col = np.zeros(e.bins.size)
    if e.method == "zippered":
        return _zippered_assemble(e, eps_col, lam)
    return e.T, eps_col


def periodic_bound(
    e: Etfe, eps: FloatArray, priors: Priors, *, noise_eps: FloatArray | None = None
) -> PeriodicEnvelope | None:
    """The periodic-interpolation envelope of the bins (standard designs; None otherwise).

    ``eps``: the guaranteed σ̄ error at each excited bin (Park (4.19)); ``noise_eps`` its
    noise part V̄/σ_min(𝕌_l).  With an amplitude prior (``priors.noise_amplitude``) the noise
    part of the interpolation error is at most V̄_v/min_l σ_min(𝕌_l) at every θ, V̄_v the
    amplitude's V̄ (docs/estimation.md, step 2b); each cell takes the
    smaller of that and the Lebesgue sum of the whole ``eps``.  Non-finite or huge bins (a
    diverged record) leave Park's bound alone.  A zippered record sees each column at
    different bins, so its missing columns would have to be filled by Park's Lipschitz
    step, which gains nothing: it keeps Park's bound alone as well.

    Parameters
    ----------
    e : Etfe
        The estimate.
    eps : FloatArray
        (n_bins,) float, the guaranteed σ̄ error at each excited bin.
    priors : Priors
        M̃, ρ̃ and, if given, the noise amplitude prior.
    noise_eps : FloatArray or None, optional
        (n_bins,) float, the noise part of ``eps`` (default ``None``).

    Returns
    -------
    PeriodicEnvelope or None
        The envelope, or ``None`` for a zippered or diverged record.
    """
    if e.method != "standard" or not (np.all(np.isfinite(e.T)) and np.all(np.isfinite(eps))):
        return None
    uniform = math.inf
    if priors.noise_amplitude is not None and noise_eps is not None:
        V_v = noise_bound_from_amplitude(
            priors.noise_amplitude, e.n_record, e.T.shape[1], e.n_experiments
        )
        uniform = V_v / float(np.min(e.s_min_U)) * (1 + ROUNDING_RTOL)
    try:
        filled = fill_bins(
            e.bins,
            e.T,
            eps,
            n_period=e.n_period,
            M=priors.M,
            rho=priors.rho,
            noise_eps=noise_eps,
            noise_uniform=uniform,
        )
        return periodic_envelope(filled, M=priors.M, rho=priors.rho)
    except ValueError:  # bins beyond the arithmetic's range (a diverged record), or none
        return None


def _combined_norm_bounds(
    theta: FloatArray,
    s: FloatArray,
    eps: FloatArray,
    lam: float,
    cap: float,
    env: PeriodicEnvelope | None,
) -> tuple[float, float, dict[str, float]]:
    """(upper, lower) bounds on ‖T‖∞ from Park's cones and the periodic envelope."""
    park = min(_sup_of_cones(theta, s + eps, lam), cap) if lam > 0 else float(np.max(s + eps))
    per = env.sup if env is not None else math.inf
    low = float(np.max(s - eps))
    if env is not None:
        low = max(low, env.max_lower())
    return min(park, per, cap), low, {"hinf_upper_lipschitz": park, "hinf_upper_periodic": per}


def deterministic_bound(
    e: Etfe,
    priors: Priors,
    q_sigma_max: float,
    *,
    noise_bound: float | None = None,
    noise_source: str = "prior",
    kind: str = "deterministic",
    confidence: float | None = None,
    periodic: bool = True,
) -> MarginBound:
    """Park Thm 4.3.1 (with Cor. 4.2.1 and (4.19)): b_lower ≤ b(P, C) ≤ b_upper.

    ``q_sigma_max``: σ̄(Q) of the design (√n_inputs for the zippered column of ones).
    ``noise_bound`` overrides ``priors.noise_bound`` (e.g. estimated from the data,
    in which case pass kind="statistical" and its confidence).  ``periodic=False``: Park's
    Lipschitz cones alone (benchmarks compare the two).

    Parameters
    ----------
    e : Etfe
        The estimate.
    priors : Priors
        M̃, ρ̃, ū, u_max and V̄.
    q_sigma_max : float
        σ̄(Q) of the design.
    noise_bound : float or None, optional
        V̄ to use instead of ``priors.noise_bound`` (default ``None``).
    noise_source : str, optional
        Where V̄ came from, recorded in the result (default "prior").
    kind : str, optional
        "deterministic" (the default) or "statistical".
    confidence : float or None, optional
        The confidence of a data-estimated V̄ (default ``None``).
    periodic : bool, optional
        Also use the periodic interpolation (default ``True``).

    Returns
    -------
    MarginBound
        b_lower, b_upper, the nominal b, the per-bin σ̄(T̂_k), ε_k and bounds on b(ω_k).

    Raises
    ------
    ValueError
        If there is no noise bound (neither given nor in the priors).
    """
    V = priors.noise_bound if noise_bound is None else noise_bound
    if V is None:
        raise ValueError("no noise bound: give one in the priors or estimate it from the data")
    beta = _bias(priors, e, q_sigma_max)
    lam_theta = priors.lipschitz
    eps_col = (beta + V) / e.s_min_U
    Tm, eps = full_matrices(e, eps_col, lam_theta)
    s = sigma_max_bins(Tm)
    eps = eps + ROUNDING_RTOL * (s + 1.0)
    top = s + eps
    cap = priors.hinf_cap
    # the uniform noise term of the periodic interpolation rests on 𝕌's design structure,
    # which T̂ = X̂·[C, I] does not have: its noise part is left to the bins' Lebesgue sum
    noise_eps = V / e.s_min_U if e.method == "standard" and not e.through_controller else None
    env = (
        periodic_bound(e, eps, priors, noise_eps=noise_eps if noise_bound is None else None)
        if periodic
        else None
    )
    upper_norm, low_norm, norms = _combined_norm_bounds(e.theta, s, eps, lam_theta, cap, env)
    vacuous = upper_norm >= cap
    b_lower = min(1.0, 1.0 / upper_norm)
    b_upper = 1.0 if low_norm <= 1.0 else 1.0 / low_norm
    kpk = int(np.argmax(s))
    with np.errstate(divide="ignore"):
        bl_bins = np.minimum(1.0, 1.0 / top)
        bu_bins = np.where(s - eps > 1.0, 1.0 / np.maximum(s - eps, 1e-300), 1.0)
    return MarginBound(
        kind=kind,
        confidence=confidence,
        b_lower=float(b_lower),
        b_upper=float(b_upper),
        b_nominal=float(min(1.0, 1.0 / s[kpk])),
        omega_peak=float(e.omega[kpk]),
        omega=e.omega,
        sigma_hat=s,
        eps=eps,
        b_lower_bins=np.asarray(bl_bins, dtype=float),
        b_upper_bins=np.asarray(bu_bins, dtype=float),
        bias_term=float(np.max(beta / e.s_min_U)),
        interpolation_vacuous=bool(vacuous),
        noise_source=noise_source,
        details={
            "dt": e.dt,
            "lipschitz": lam_theta,
            "hinf_cap": cap,
            "hinf_upper": upper_norm,
            "noise_bound": float(V),
            "transient_bound": float(beta),  # β of Park (4.19), before division
            **norms,
        },
        periodic=env,
    )


# --------------------------------------------------------------------------- noise and statistics


def _pool(x: FloatArray, half: int) -> FloatArray:
    """Moving average along axis 0 (bins) over ±half neighbours (edge-truncated)."""
    if half <= 0:
        return x
    c = np.cumsum(np.concatenate([np.zeros((1, *x.shape[1:])), x], axis=0), axis=0)
    n = x.shape[0]
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    cnt = (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    return np.asarray((c[hi] - c[lo]) / cnt, dtype=float)


@dataclass(frozen=True)
class ScatterStats:
    """Per-element variance of the period-mean estimate, pooled over bins."""

    var_mean: FloatArray  # (nb, nout, nin): estimated Var(T̂_ij) of the K-period mean
    dof: int  # real degrees of freedom of each variance estimate


def period_scatter(e: Etfe, pool_half: int = 4) -> ScatterStats:
    """Sample variance of the per-period ETFEs (Steinert (2.104)), pooled over ±pool_half bins.

    Parameters
    ----------
    e : Etfe
        The estimate, with K ≥ 2 periods.
    pool_half : int, optional
        Half-width of the pooling window in bins (default 4).

    Returns
    -------
    ScatterStats
        The (n_bins, n_out, n_in) variance of the K-period mean and its real degrees of
        freedom 2(K − 1)·(bins pooled).

    Raises
    ------
    ValueError
        If the record has fewer than 2 periods.
    """
    K = e.periods
    if K < 2:
        raise ValueError("period scatter needs at least 2 periods")
    d = e.T_periods - e.T[None]
    s2 = np.sum(np.abs(d) ** 2, axis=0) / (K - 1)  # per-period variance
    s2p = _pool(s2, pool_half)
    n_pool = min(2 * pool_half + 1, e.bins.size)
    return ScatterStats(np.asarray(s2p / K, dtype=float), 2 * (K - 1) * n_pool)


def element_radii(stats: ScatterStats, confidence: float) -> FloatArray:
    """Regan-style element-wise W: |T_ij − T̂_ij| ≤ W_ij with probability ≈ confidence.

    For circular complex Gaussian errors, |ē|²/ŝ² ~ F(2, ν) (ν = dof), so
    W = sqrt(F_c(2, ν) · ŝ²) with ŝ² the estimated variance of the mean.

    Parameters
    ----------
    stats : ScatterStats
        The pooled variances and their degrees of freedom (:func:`period_scatter`).
    confidence : float
        c, the confidence level.

    Returns
    -------
    FloatArray
        (n_bins, n_out, n_in) float, W_ij at each bin.
    """
    f = float(st.f.ppf(confidence, 2, stats.dof))
    return np.asarray(np.sqrt(f * stats.var_mean), dtype=float)


def statistical_bound(
    e: Etfe,
    confidence: float,
    *,
    priors: Priors | None = None,
    q_sigma_max: float = 1.0,
    pool_half: int = 4,
    periodic: bool = True,
) -> MarginBound:
    """Period-variance confidence bound on b(P, C), probability ≥ confidence (approx.).

    Matrix radius at each bin: σ̄(E) ≤ ‖E‖_F with ‖E‖_F² ≤ σ²_max χ²_{2n}/2,
    σ²_max an upper confidence limit of the largest element variance; Bonferroni
    over bins and over the two steps.  If priors are given, Park's transient
    term is added (deterministic part) and the between-bin bounds (Park's Λ cones and,
    with ``periodic``, the periodic interpolation) are used for b_lower; without priors
    b_lower only covers the excited bins' maximum.

    Parameters
    ----------
    e : Etfe
        The estimate, with K ≥ 2 periods.
    confidence : float
        The confidence level, in (0, 1).
    priors : Priors or None, optional
        M̃, ρ̃, ū, u_max for the transient term and the between-bin bounds (default ``None``).
    q_sigma_max : float, optional
        σ̄(Q) of the design (default 1).
    pool_half : int, optional
        Half-width of the pooling window in bins (default 4).
    periodic : bool, optional
        With priors, also use the periodic interpolation (default ``True``).

    Returns
    -------
    MarginBound
        The bounds, of kind "statistical".

    Raises
    ------
    ValueError
        If ``confidence`` is not in (0, 1) or the record has fewer than 2 periods.
    """
    if not 0 < confidence < 1:
        raise ValueError("confidence must be in (0, 1)")
    stats = period_scatter(e, pool_half)
    nb = e.bins.size
    alpha = (1 - confidence) / (2 * nb)
    nel = int(np.prod(e.T.shape[1:])) if e.method == "standard" else e.T.shape[1]
    vmax = stats.var_mean.reshape(nb, -1).max(axis=1)
    if e.method == "zippered":
        assert e.column is not None
        vmax = np.array([stats.var_mean[k, :, e.column[k]].max() for k in range(nb)])
    nu = stats.dof
    v_up = vmax * nu / float(st.chi2.ppf(alpha, nu))
    rad = np.sqrt(v_up * float(st.chi2.ppf(1 - alpha, 2 * nel)) / 2)
    beta = 0.0
    lam = 0.0
    cap = math.inf
    if priors is not None:
        beta = _bias(priors, e, q_sigma_max)
        lam = priors.lipschitz
        cap = priors.hinf_cap
    eps_col = rad + beta / e.s_min_U
    Tm, eps = full_matrices(e, eps_col, lam)
    s = sigma_max_bins(Tm)
    top = s + eps
    env = periodic_bound(e, eps, priors) if priors is not None and periodic else None
    if priors is not None:
        upper_norm, low_norm, norms = _combined_norm_bounds(e.theta, s, eps, lam, cap, env)
    else:
        upper_norm, low_norm, norms = float(np.max(top)), float(np.max(s - eps)), {}
    kpk = int(np.argmax(s))
    with np.errstate(divide="ignore"):
        bu_bins = np.where(s - eps > 1.0, 1.0 / np.maximum(s - eps, 1e-300), 1.0)
    return MarginBound(
        kind="statistical",
        confidence=confidence,
        b_lower=float(min(1.0, 1.0 / upper_norm)),
        b_upper=float(1.0 if low_norm <= 1.0 else 1.0 / low_norm),
        b_nominal=float(min(1.0, 1.0 / s[kpk])),
        omega_peak=float(e.omega[kpk]),
        omega=e.omega,
        sigma_hat=s,
        eps=eps,
        b_lower_bins=np.asarray(np.minimum(1.0, 1.0 / top), dtype=float),
        b_upper_bins=np.asarray(bu_bins, dtype=float),
        bias_term=float(np.max(beta / e.s_min_U)),
        interpolation_vacuous=bool(priors is not None and upper_norm >= cap),
        noise_source="period_scatter",
        details={
            "dt": e.dt,
            "lipschitz": lam,
            "hinf_cap": cap,
            "hinf_upper": upper_norm,
            "dof": float(nu),
            "covers_between_bins": float(priors is not None),
            **norms,
        },
        periodic=env,
    )


# noise-only bins on each side of an excited bin that estimate its noise level
LOCAL_NOISE_BINS = 16


def look_level(confidence: float, looks: int) -> float:
    """The level of each of ``looks`` looks at the data that keeps ``confidence`` for the
    one a sequential stop picks: 1 − (1 − confidence)/looks.

    A statistical bound checked at each of L cuts of a running test, the test stopped at
    the first that settles, covers with probability ≥ 1 − L·(1 − level) = ``confidence``
    (Bonferroni over the looks).  Checked at ``confidence`` itself it would not: stopping
    where it happens to settle selects its lucky draws.

    Parameters
    ----------
    confidence : float
        The confidence the chosen look's bound is claimed at, in (0, 1).
    looks : int
        L ≥ 1, the looks the stop could have chosen from.

    Returns
    -------
    float
        The level each look's bound is computed at.
    """
    if not 0.0 < confidence < 1.0 or looks < 1:
        raise ValueError(f"need 0 < confidence < 1 and looks ≥ 1: {confidence}, {looks}")
    return 1.0 - (1.0 - confidence) / looks


def noise_bound_from_data(
    measured: FloatArray, e: Etfe, null_bins: tuple[int, ...], confidence: float, n_exp: int
) -> tuple[float, str]:
    """A V̄ (bound on σ̄(𝕍^l), K·N-record DFT) at ``confidence``, from non-excited bins.

    Non-excited bins of the K·N record (bins that are not multiples of K, and the
    design's null bins) carry only noise and transients (Regan §2.2).  The noise level at
    an excited bin is estimated *locally*: from the :data:`LOCAL_NOISE_BINS` nearest
    noise-only bins on each side, the larger of the two sides, per output channel (so a
    coloured noise spectrum is followed, and on a slope the higher side is taken; near DC
    or Nyquist, where a side is short, also the 2·LOCAL_NOISE_BINS nearest; one
    average over all bins under-estimates coloured noise where it is strong: 100 % misses
    at AR(1) 0.8 on Park's loop).  Then σ̄(𝕍^l) ≤ ‖𝕍^l‖_F and ‖𝕍^l‖_F² ≤ σ²_l χ²_{2·p·q}/2
    with an upper confidence limit on σ²_l; Bonferroni over the excited bins, the two sides
    and the channels.  Transient energy only inflates it.  Statistical: it assumes the
    noise spectrum is smooth over the window (Gaussian-like noise DFTs).

    Parameters
    ----------
    measured : FloatArray
        (q, K·N, p) float, the measured signals z of the q experiments.
    e : Etfe
        The estimate from the same record (its excited bins and K).
    null_bins : tuple of int
        The design's null bins (of one period).
    confidence : float
        The confidence level, in (0, 1).
    n_exp : int
        q, the number of experiments.

    Returns
    -------
    V : float
        V̄ (the largest over the excited bins).
    source : str
        "null_bins" when the design has null bins, else "period_null_bins".

    Raises
    ------
    ValueError
        If the record has no noise-only bins (one period and no null bins).
    """
    z = np.asarray(measured, dtype=float)
    _, L, nout = z.shape
    Zf = np.fft.rfft(z, axis=1) / np.sqrt(L)  # (e, F, nout)
    K = e.periods
    F = Zf.shape[1]
    idx = np.arange(1, F - 1)
    excited = set(int(b) * K for b in e.bins)
    mask = (
        np.array([(i % K != 0) and (i not in excited) for i in idx])
        if K > 1
        else np.zeros(idx.size, dtype=bool)
    )
    source = "period_null_bins"
    if null_bins:
        nb_full = {int(b) * K for b in null_bins}
        mask = mask | np.array([i in nb_full for i in idx])
        source = "null_bins"
    if not np.any(mask):
        raise ValueError(
            "no null bins in the record (one period, no null bins): "
            "give a noise bound or record more periods"
        )
    sel = idx[mask]  # increasing
    power = (np.abs(Zf[:, sel, :]) ** 2).sum(axis=0)  # (nsel, nout), 2q dof per entry
    cum = np.vstack([np.zeros((1, nout)), np.cumsum(power, axis=0)])
    nb = e.bins.size
    a_var = (1 - confidence) / (2 * nb * 2 * nout)  # per bin, window (≤ 2) and channel
    a_norm = (1 - confidence) / (2 * nb)
    q_norm = float(st.chi2.ppf(1 - a_norm, 2 * nout * n_exp))
    w = LOCAL_NOISE_BINS
    v_up = 0.0
    for b in np.asarray(e.bins, dtype=int) * K:
        pos = int(np.searchsorted(sel, b))
        windows = [(s0, s0 + w) for s0 in (pos - w, pos) if 0 <= s0 and s0 + w <= sel.size]
        if len(windows) < 2:  # near DC or Nyquist: also the 2w nearest, shifted to fit
            m = min(2 * w, sel.size)
            s0 = min(max(pos - w, 0), sel.size - m)
            windows.append((s0, s0 + m))
        for s0, s1 in windows:
            n = s1 - s0
            nu = 2 * n_exp * n
            mean = (cum[s1] - cum[s0]) / (n * n_exp)  # per channel E|V|²
            v_up = max(v_up, float(mean.max()) * nu / float(st.chi2.ppf(a_var, nu)))
    V = math.sqrt(v_up * q_norm / 2)
    return V, source
